"""The SynLoc annotation format: load (nested or flat keypoints), validate, write atomically.

A loaded annotation dict is the release's COCO dict with two normalizations that every consumer relies on:
``keypoints`` is flat ``[u, v, vis, u, v, vis]`` (pelvis, pelvis_ground) and every annotation has
``iscrowd = 0`` (pycocotools needs it; the release omits it). Writing restores the release's nested form.
"""

from __future__ import annotations

import copy
import math
import numbers
import os
from collections import Counter
from collections.abc import Mapping
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import numpy as np

from synloc_exp.io import read_json, write_json

KEYPOINT_NAMES = ("pelvis", "pelvis_ground")
NUM_KEYPOINTS = len(KEYPOINT_NAMES)
POLY_LENGTH = 9
_NESTED_FORM = "nested [[u, v, visibility], [u, v, visibility]]"  # the release's form
VISIBILITIES = (0, 1, 2)  # COCO: not labelled, labelled but hidden, visible (the release writes 1)
# The release's cameras are pure [R | t] with det R = -1 (stored as float32: |det R| is 1 to about 1e-7).
DET_TOLERANCE = 1e-3
CATEGORIES = [{"id": 1, "name": "person", "keypoints": list(KEYPOINT_NAMES), "skeleton": [[1, 2]]}]
# The release publishes the challenge split without ground truth under this name (the devkit's
# split_challenge.py deletes the `annotations` key of challenge_private.json); other splits are <split>.json.
RELEASE_ANNOTATION_FILES = {"challenge": "challenge_public.json"}
GROUND_TRUTH_KEY = "has_ground_truth"  # set on load: whether the file carries an `annotations` field


class SynLocFormatError(ValueError):
    """An annotation file that does not follow the SynLoc format; the message names file, entry and field."""


def _fail(source: str, where: str, field: str, expected: str, got: Any = None) -> SynLocFormatError:
    shown = "" if got is None else f", got {_short(got)}"
    return SynLocFormatError(f"{source}: {where}: field {field!r}: expected {expected}{shown}")


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _entry(kind: str, index: int, entry: Mapping) -> str:
    """``images[3] (id 7)``; a string id is quoted so that it is not taken for an integer."""
    if "id" not in entry:
        return f"{kind}[{index}] (id ?)"
    key = entry["id"]
    return f"{kind}[{index}] (id {key!r})" if isinstance(key, str) else f"{kind}[{index}] (id {key})"


def _number(x: Any) -> float:
    # float() would also take "1.5" and True: a number in the file must be a number.
    if not isinstance(x, numbers.Real) or isinstance(x, bool):
        raise TypeError(f"not a number: {x!r}")
    return float(x)


def flatten_keypoints(keypoints: Any) -> list[float]:
    """Nested ``[[u, v, s], ...]`` or a dict by keypoint name, or already flat -> flat ``[u, v, s, ...]``.

    Nested points must be ``[u, v, s]`` triples: pairs ``[[u, v], ...]`` would flatten into a list of the
    right length with every value in the wrong place. Raises ``TypeError``/``ValueError``/``KeyError``.
    """
    if isinstance(keypoints, Mapping):
        keypoints = [keypoints[name] for name in KEYPOINT_NAMES]
    if isinstance(keypoints, str | bytes):
        raise TypeError("keypoints are a string")
    if len(keypoints) and not isinstance(keypoints[0], numbers.Real):
        for point in keypoints:
            if isinstance(point, str | bytes) or len(point) != 3:
                raise ValueError(f"a nested keypoint is not [u, v, s]: {point!r}")
        return [_number(x) for point in keypoints for x in point]
    return [_number(x) for x in keypoints]


def nest_keypoints(flat: list[float]) -> list[list[float]]:
    return [list(flat[i : i + 3]) for i in range(0, len(flat), 3)]


def _finite_numbers(value: Any, length: int | None) -> bool:
    if not isinstance(value, list | tuple) or (length is not None and len(value) != length):
        return False
    return all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in value)


def _check_numbers(value, length, source, where, field, expected):
    if not _finite_numbers(value, length):
        raise _fail(source, where, field, expected, value)


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def inside_folder(file_name: str) -> bool:
    """A relative path that stays inside the folder it is joined to (on POSIX and Windows alike)."""
    posix, windows = PurePosixPath(file_name), PureWindowsPath(file_name)
    return bool(file_name) and not posix.is_absolute() and not windows.anchor and ".." not in windows.parts


def _check_image(image: Mapping, source: str, index: int) -> None:
    where = _entry("images", index, image)
    for field in ("id", "file_name", "width", "height", "camera_matrix", "dist_poly", "undist_poly"):
        if field not in image:
            raise _fail(source, where, field, "present")
    if not _is_int(image["id"]):
        raise _fail(source, where, "id", "an integer", image["id"])
    if not isinstance(image["file_name"], str) or not inside_folder(image["file_name"]):
        raise _fail(source, where, "file_name", "a relative path inside the split folder", image["file_name"])
    for field in ("width", "height"):
        if not _is_int(image[field]) or image[field] <= 0:
            raise _fail(source, where, field, "a positive integer", image[field])
    camera = image["camera_matrix"]
    if not isinstance(camera, list) or len(camera) != 3 or not all(_finite_numbers(row, 4) for row in camera):
        shape = np.shape(camera) if isinstance(camera, list) else type(camera).__name__
        raise _fail(source, where, "camera_matrix", "a 3x4 matrix of finite numbers", shape)
    det = float(np.linalg.det(np.asarray(camera, dtype=np.float64)[:, :3]))
    if not abs(abs(det) - 1.0) <= DET_TOLERANCE:
        raise _fail(
            source, where, "camera_matrix", "a pure [R | t] with R a rotation (|det R| = 1)", f"det R = {det:.6g}"
        )
    for field in ("dist_poly", "undist_poly"):
        _check_numbers(image[field], POLY_LENGTH, source, where, field, f"{POLY_LENGTH} finite coefficients")


def _check_annotation(ann: Mapping, images: Mapping[int, Mapping], source: str, index: int) -> None:
    where = _entry("annotations", index, ann)
    for field in ("id", "image_id", "category_id", "bbox", "keypoints", "position_on_pitch"):
        if field not in ann:
            raise _fail(source, where, field, "present")
    for field in ("id", "image_id", "category_id"):
        if not _is_int(ann[field]):
            raise _fail(source, where, field, "an integer", ann[field])
    if ann["image_id"] not in images:
        raise _fail(source, where, "image_id", "the id of an image in images[]", ann["image_id"])
    if ann["category_id"] != 1:
        raise _fail(source, where, "category_id", "1 (person)", ann["category_id"])
    _check_numbers(ann["bbox"], 4, source, where, "bbox", "[x, y, w, h] of 4 finite numbers")
    x, y, w, h = ann["bbox"]
    image = images[ann["image_id"]]
    tolerance = 1.0
    if w <= 0 or h <= 0:
        raise _fail(source, where, "bbox", "[x, y, w, h] with positive width and height", ann["bbox"])
    if x < -tolerance or y < -tolerance:
        raise _fail(source, where, "bbox", "a box inside the image", ann["bbox"])
    if x + w > image["width"] + tolerance or y + h > image["height"] + tolerance:
        raise _fail(source, where, "bbox", f"a box inside the {image['width']}x{image['height']} image", ann["bbox"])
    if "area" in ann:
        _check_numbers([ann["area"]], 1, source, where, "area", "a finite number")
    _check_numbers(
        ann["keypoints"],
        3 * NUM_KEYPOINTS,
        source,
        where,
        "keypoints",
        f"{NUM_KEYPOINTS} x [u, v, visibility]",
    )
    visibility = ann["keypoints"][2::3]
    if any(v not in VISIBILITIES for v in visibility):
        raise _fail(source, where, "keypoints", f"visibility 0, 1 or 2 in {_NESTED_FORM} or flat", visibility)
    _check_numbers(ann["position_on_pitch"], 2, source, where, "position_on_pitch", "[x, y] in metres")
    if "keypoints_3d" in ann:
        points = ann["keypoints_3d"]
        if not isinstance(points, list) or len(points) != NUM_KEYPOINTS:
            raise _fail(source, where, "keypoints_3d", f"{NUM_KEYPOINTS} x [x, y, z, 1]", points)
        for point in points:
            _check_numbers(point, 4, source, where, "keypoints_3d", f"{NUM_KEYPOINTS} x [x, y, z, 1]")


def _check_top_level(data: Any, source: str) -> None:
    """A dict whose ``images`` and ``annotations`` are lists of dicts: what every later check indexes into.

    ``annotations`` may be absent (a split published without ground truth), not null or of another type."""
    if not isinstance(data, Mapping):
        article = "an" if type(data).__name__[0] in "aeiou" else "a"
        raise SynLocFormatError(
            f"{source}: top level: expected a COCO dict with 'images' and 'annotations', "
            f"got {article} {type(data).__name__}"
        )
    for field in ("images", "annotations"):
        if field == "annotations" and field not in data:
            continue
        if not isinstance(data.get(field), list):
            got = "missing" if field not in data else f"got {_short(data[field])}"
            raise SynLocFormatError(f"{source}: top level: field {field!r}: expected a list, {got}")
        for index, entry in enumerate(data.get(field, [])):
            if not isinstance(entry, Mapping):
                raise SynLocFormatError(f"{source}: {field}[{index}]: expected a dict, got {_short(entry)}")


def has_ground_truth(data: Mapping) -> bool:
    """Whether a (raw or loaded) annotation dict carries ground truth: the file has an ``annotations`` field."""
    return bool(data.get(GROUND_TRUTH_KEY, "annotations" in data))


def normalize_annotations(data: Mapping, source: str = "<annotations>") -> dict:
    """A copy of ``data`` with flat keypoints and ``iscrowd = 0``; raises on a malformed top level or
    unreadable keypoints. A file without ``annotations`` (no ground truth) gets an empty list and
    ``has_ground_truth = False`` (see :func:`has_ground_truth`)."""
    _check_top_level(data, source)
    out = copy.deepcopy(dict(data))
    out[GROUND_TRUTH_KEY] = has_ground_truth(data)
    out.setdefault("annotations", [])
    if not out[GROUND_TRUTH_KEY] and out["annotations"]:
        raise SynLocFormatError(
            f"{source}: top level: field 'annotations': expected none in a file without ground truth "
            f"({GROUND_TRUTH_KEY}: false), got {len(out['annotations'])}"
        )
    for index, ann in enumerate(out["annotations"]):
        if "keypoints" in ann:
            try:
                ann["keypoints"] = flatten_keypoints(ann["keypoints"])
            except (KeyError, TypeError, ValueError) as err:
                where = _entry("annotations", index, ann)
                raise _fail(source, where, "keypoints", f"{_NESTED_FORM} or flat", ann["keypoints"]) from err
        ann.setdefault("iscrowd", 0)
    out.setdefault("categories", copy.deepcopy(CATEGORIES))
    return out


def validate_annotations(
    data: Mapping,
    source: str = "<annotations>",
    image_dir: str | os.PathLike | None = None,
    check_images: bool = False,
) -> None:
    """Raise :class:`SynLocFormatError` naming the file, the entry and the field of the first problem.

    ``data`` must already be normalized (flat keypoints). With ``check_images``, every image file under
    ``image_dir`` must exist, have the declared size and decode completely (see :func:`check_image_file`).
    """
    _check_top_level(data, source)
    images: dict[int, Mapping] = {}
    for index, image in enumerate(data["images"]):
        _check_image(image, source, index)
        if image["id"] in images:
            raise _fail(source, f"images[{index}]", "id", "unique image ids", image["id"])
        images[image["id"]] = image
    seen: set[int] = set()
    for index, ann in enumerate(data["annotations"]):
        _check_annotation(ann, images, source, index)
        if ann["id"] in seen:
            raise _fail(source, f"annotations[{index}]", "id", "unique annotation ids", ann["id"])
        seen.add(ann["id"])
    if check_images:
        if image_dir is None:
            raise ValueError("check_images needs image_dir")
        for index, image in enumerate(data["images"]):
            check_image_file(Path(image_dir) / image["file_name"], image, source, index)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header without decoding the pixels."""
    from PIL import Image

    with Image.open(path) as img:
        return img.size


def _file_size(path: Path, image: Mapping, source: str, index: int) -> tuple[int, int]:
    """(width, height) of an image file from its header; a missing or unreadable file names its entry."""
    where = _entry("images", index, image)
    if not path.is_file():
        raise _fail(source, where, "file_name", f"an existing image file at {path}", image["file_name"])
    try:
        return image_size(path)
    except OSError as err:
        raise _fail(source, where, "file_name", f"a readable image at {path} ({err})", image["file_name"]) from err


def _decode(path: Path) -> None:
    """Decode every byte of the pixel data: a truncated JPEG has an intact header and fails only here.

    OpenCV fills a truncated JPEG with grey and returns it; PIL raises. JPEG frames are decoded at 1/8
    scale (libjpeg still reads all of the entropy-coded data, about 2.5x faster than a full decode).
    """
    from PIL import Image

    with Image.open(path) as img:
        if img.format == "JPEG":
            img.draft("L", (img.size[0] // 8, img.size[1] // 8))
        img.load()


def check_image_file(path: Path, image: Mapping, source: str, index: int) -> None:
    """The image file of ``image`` exists, has the declared size and decodes to the end."""
    where = _entry("images", index, image)
    size = _file_size(path, image, source, index)
    if size != (image["width"], image["height"]):
        raise _fail(
            source,
            where,
            "width/height",
            f"the size of {path} ({size[0]}x{size[1]})",
            f"{image['width']}x{image['height']}",
        )
    try:
        _decode(path)
    except (OSError, SyntaxError) as err:  # PIL reports a broken file as either
        raise _fail(source, where, "file_name", f"a complete image at {path} ({err})", image["file_name"]) from err


def frame_scale(data: Mapping, source: str, folder: str | os.PathLike) -> float:
    """The pixel scale of the frames in ``folder`` relative to the sizes ``data`` declares (validated data).

    Every frame's header is read: the split's scale is the one most frames have (on a tie 1, else that of
    the lowest image id), and a frame at another scale is named rather than rescaling the split for it.
    """
    images, folder = data["images"], Path(folder)
    sizes = [_file_size(folder / image["file_name"], image, source, index) for index, image in enumerate(images)]
    ratios = [size[0] / image["width"] for image, size in zip(images, sizes, strict=True)]
    counts = Counter(ratios)
    by_id = sorted(range(len(images)), key=lambda i: images[i]["id"])
    scale = max((ratios[i] for i in by_id), key=lambda r: (counts[r], r == 1.0), default=1.0)
    for index, (image, size) in enumerate(zip(images, sizes, strict=True)):
        expected = (round(image["width"] * scale), round(image["height"] * scale))
        if size != expected:
            declared = f"{image['width']}x{image['height']}"
            raise _fail(
                source,
                _entry("images", index, image),
                "width/height",
                f"{folder / image['file_name']} at the split's pixel scale {scale:g} ({counts[scale]} of "
                f"{len(images)} frames): {expected[0]}x{expected[1]} for the declared {declared}",
                f"{size[0]}x{size[1]}",
            )
    return scale


def load_annotations(path: str | os.PathLike, validate: bool = True) -> dict:
    """Read a SynLoc/COCO annotation file: flat keypoints, ``iscrowd = 0``, validated."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"annotation file not found: {path}")
    data = normalize_annotations(read_json(path), str(path))
    if validate:
        validate_annotations(data, str(path))
    return data


def write_annotations(path: str | os.PathLike, data: Mapping, nested: bool = True) -> Path:
    """Validate and write atomically; keypoints nested as in the release (``nested=False``: flat)."""
    path = Path(path)
    normalized = normalize_annotations(data, str(path))
    validate_annotations(normalized, str(path))
    out = copy.deepcopy(normalized)
    if not out.pop(GROUND_TRUTH_KEY):
        del out["annotations"]  # the published form of a split without ground truth
    for ann in out.get("annotations", []):
        ann.pop("iscrowd", None)
        if nested:
            ann["keypoints"] = nest_keypoints(ann["keypoints"])
    return write_json(path, out)


def annotation_file_name(split: str, files: Mapping[str, str] | None = None) -> str:
    """The file name of ``split``'s annotations: ``files[split]`` when given, else ``<split>.json``."""
    return (files or {}).get(split) or f"{split}.json"


def annotation_path(root: str | os.PathLike, split: str, files: Mapping[str, str] | None = None) -> Path:
    """``<root>/annotations/<file>`` of ``split`` (see :func:`annotation_file_name`)."""
    return Path(root) / "annotations" / annotation_file_name(split, files)


def image_dir(root: str | os.PathLike, split: str) -> Path:
    return Path(root) / split
