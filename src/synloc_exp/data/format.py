"""The SynLoc annotation format: load (nested or flat keypoints), validate, write atomically.

A loaded annotation dict is the release's COCO dict with two normalizations that every consumer relies on:
``keypoints`` is flat ``[u, v, vis, u, v, vis]`` (pelvis, pelvis_ground) and every annotation has
``iscrowd = 0`` (pycocotools needs it; the release omits it). Writing restores the release's nested form.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from synloc_exp.io import read_json, write_json

KEYPOINT_NAMES = ("pelvis", "pelvis_ground")
NUM_KEYPOINTS = len(KEYPOINT_NAMES)
POLY_LENGTH = 9
CATEGORIES = [{"id": 1, "name": "person", "keypoints": list(KEYPOINT_NAMES), "skeleton": [[1, 2]]}]


class SynLocFormatError(ValueError):
    """An annotation file that does not follow the SynLoc format; the message names file, entry and field."""


def _fail(source: str, where: str, field: str, expected: str, got: Any = None) -> SynLocFormatError:
    shown = "" if got is None else f", got {_short(got)}"
    return SynLocFormatError(f"{source}: {where}: field {field!r}: expected {expected}{shown}")


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def flatten_keypoints(keypoints: Any) -> list[float]:
    """Nested ``[[u, v, s], ...]`` or a dict by keypoint name, or already flat -> flat ``[u, v, s, ...]``."""
    if isinstance(keypoints, Mapping):
        keypoints = [keypoints[name] for name in KEYPOINT_NAMES]
    if len(keypoints) and isinstance(keypoints[0], list | tuple):
        return [float(x) for point in keypoints for x in point]
    return [float(x) for x in keypoints]


def nest_keypoints(flat: list[float]) -> list[list[float]]:
    return [list(flat[i : i + 3]) for i in range(0, len(flat), 3)]


def _finite_numbers(value: Any, length: int | None) -> bool:
    if not isinstance(value, list | tuple) or (length is not None and len(value) != length):
        return False
    return all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in value)


def _check_numbers(value, length, source, where, field, expected):
    if not _finite_numbers(value, length):
        raise _fail(source, where, field, expected, value)


def _check_image(image: Mapping, source: str, index: int) -> None:
    where = f"images[{index}] (id {image.get('id', '?')})"
    for field in ("id", "file_name", "width", "height", "camera_matrix", "dist_poly", "undist_poly"):
        if field not in image:
            raise _fail(source, where, field, "present")
    if not isinstance(image["id"], int) or isinstance(image["id"], bool):
        raise _fail(source, where, "id", "an integer", image["id"])
    for field in ("width", "height"):
        if not isinstance(image[field], int) or image[field] <= 0:
            raise _fail(source, where, field, "a positive integer", image[field])
    camera = image["camera_matrix"]
    if not isinstance(camera, list) or len(camera) != 3 or not all(_finite_numbers(row, 4) for row in camera):
        shape = np.shape(camera) if isinstance(camera, list) else type(camera).__name__
        raise _fail(source, where, "camera_matrix", "a 3x4 matrix of finite numbers", shape)
    for field in ("dist_poly", "undist_poly"):
        _check_numbers(image[field], POLY_LENGTH, source, where, field, f"{POLY_LENGTH} finite coefficients")


def _check_annotation(ann: Mapping, images: Mapping[int, Mapping], source: str, index: int) -> None:
    where = f"annotations[{index}] (id {ann.get('id', '?')})"
    for field in ("id", "image_id", "category_id", "bbox", "keypoints", "position_on_pitch"):
        if field not in ann:
            raise _fail(source, where, field, "present")
    for field in ("id", "image_id", "category_id"):
        if not isinstance(ann[field], int) or isinstance(ann[field], bool):
            raise _fail(source, where, field, "an integer", ann[field])
    if ann["image_id"] not in images:
        raise _fail(source, where, "image_id", "the id of an image in images[]", ann["image_id"])
    if ann["category_id"] != 1:
        raise _fail(source, where, "category_id", "1 (person)", ann["category_id"])
    _check_numbers(ann["bbox"], 4, source, where, "bbox", "[x, y, w, h] of 4 finite numbers")
    x, y, w, h = ann["bbox"]
    image = images[ann["image_id"]]
    tolerance = 1.0
    if w < 0 or h < 0 or x < -tolerance or y < -tolerance:
        raise _fail(source, where, "bbox", "a non-negative box inside the image", ann["bbox"])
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
    _check_numbers(ann["position_on_pitch"], 2, source, where, "position_on_pitch", "[x, y] in metres")
    if "keypoints_3d" in ann:
        points = ann["keypoints_3d"]
        if not isinstance(points, list) or len(points) != NUM_KEYPOINTS:
            raise _fail(source, where, "keypoints_3d", f"{NUM_KEYPOINTS} x [x, y, z, 1]", points)
        for point in points:
            _check_numbers(point, 4, source, where, "keypoints_3d", f"{NUM_KEYPOINTS} x [x, y, z, 1]")


def normalize_annotations(data: Mapping, source: str = "<annotations>") -> dict:
    """A copy of ``data`` with flat keypoints and ``iscrowd = 0``; raises on unreadable keypoints."""
    if not isinstance(data, Mapping):
        raise SynLocFormatError(f"{source}: expected a COCO dict, got {type(data).__name__}")
    out = copy.deepcopy(dict(data))
    for index, ann in enumerate(out.get("annotations") or []):
        where = f"annotations[{index}] (id {ann.get('id', '?')})"
        if "keypoints" in ann:
            try:
                ann["keypoints"] = flatten_keypoints(ann["keypoints"])
            except (KeyError, TypeError, ValueError) as err:
                raise _fail(
                    source, where, "keypoints", "nested [[u, v, s], [u, v, s]] or flat", ann["keypoints"]
                ) from err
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
    ``image_dir`` must exist and have the declared size (read from the JPEG header, not decoded).
    """
    for field in ("images", "annotations"):
        if not isinstance(data.get(field), list):
            raise SynLocFormatError(f"{source}: top level: field {field!r}: expected a list")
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


def check_image_file(path: Path, image: Mapping, source: str, index: int) -> None:
    where = f"images[{index}] (id {image['id']})"
    if not path.is_file():
        raise _fail(source, where, "file_name", f"an existing image file at {path}", image["file_name"])
    try:
        size = image_size(path)
    except OSError as err:
        raise _fail(source, where, "file_name", f"a readable image at {path} ({err})", image["file_name"]) from err
    if size != (image["width"], image["height"]):
        raise _fail(
            source,
            where,
            "width/height",
            f"the size of {path} ({size[0]}x{size[1]})",
            f"{image['width']}x{image['height']}",
        )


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
    for ann in out["annotations"]:
        ann.pop("iscrowd", None)
        if nested:
            ann["keypoints"] = nest_keypoints(ann["keypoints"])
    return write_json(path, out)


def annotation_path(root: str | os.PathLike, split: str) -> Path:
    return Path(root) / "annotations" / f"{split}.json"


def image_dir(root: str | os.PathLike, split: str) -> Path:
    return Path(root) / split
