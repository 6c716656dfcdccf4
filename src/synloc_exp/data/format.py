"""The SynLoc annotation format: load (nested or flat keypoints), validate, write atomically.

A loaded annotation dict is the release's COCO dict with two normalizations that every consumer relies on:
``keypoints`` is flat ``[u, v, vis, u, v, vis]`` (pelvis, pelvis_ground) and every annotation has
``iscrowd = 0`` (pycocotools needs it; the release omits it). Writing restores the release's nested form.
"""

from __future__ import annotations

import contextlib
import copy
import gc
import math
import numbers
import operator
import os
import re
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from itertools import chain, repeat
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any

import numpy as np

from synloc_exp.io import read_json, sha256_file, write_json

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


# ----------------------------------------------------------------------------------------------------------
# A loaded file as columns, parsed once per process.
#
# The release's train file holds about 680K annotations: as json dicts of lists of floats they take over a
# gigabyte, and a data-loader worker that touches them (reference counts, the garbage collector's passes)
# copies the pages that hold them. As numpy columns they take a fraction of it and stay shared.

_JSON_NUMBERS = frozenset({int, float})
_IMMUTABLE = frozenset({str, int, float, bool, type(None)})
_ABSENT = object()  # a field a record lacks, while its column is built (never stored: pickling loses identity)
_EXACT_INT = 2**53  # the integers float64 holds exactly
_PLAIN_NAME = re.compile(r"[\w.-]+(?:/[\w.-]+)*", re.ASCII)  # inside its folder unless it holds ".."
RACY_SECONDS = 2.0  # a file modified this recently may change again within its timestamp's resolution


@dataclass(frozen=True, eq=False)
class _Column:
    """One field of every record: ``values`` a read-only (N, ...) int64 or float64 array, or the records' own
    values (a tuple) when they are not numbers of one shape. ``ints``: where a float column held json
    integers (handed out as ``int``); ``present``: which records have an object column's field (None: all);
    ``mutable``: object values that are containers, handed out as copies."""

    values: np.ndarray | tuple  # an array: numbers, or distinct strings (a file name each, not one object each)
    ints: np.ndarray | None = None
    present: np.ndarray | None = None
    mutable: bool = False

    @property
    def numeric(self) -> bool:
        return isinstance(self.values, np.ndarray) and self.values.dtype.kind in "if"

    def take(self, rows: np.ndarray | slice) -> list:
        """The values of ``rows`` as the json parser gives them: fresh lists, ``int`` where the file had one."""
        if not isinstance(self.values, np.ndarray):
            picked = self.values[rows] if isinstance(rows, slice) else [self.values[i] for i in rows.tolist()]
            return [copy.deepcopy(v) for v in picked] if self.mutable else list(picked)
        values = self.values[rows]
        if self.ints is None:
            return values.tolist()
        mask = self.ints[rows]
        out = values.astype(object)
        out[mask] = values[mask].astype(np.int64).tolist()
        return out.tolist()


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    """No garbage collection while millions of json containers are made: none of them is garbage, and the
    collector's passes over them would take about as long as the parse."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _frozen(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


def _numeric_column(values: list) -> _Column | None:
    """``values`` (one json value per record) as an array column when they are real numbers, or lists of one
    length of them (up to three levels deep); None otherwise (``bool`` is no number, as in the checks)."""
    n, shape, flat = len(values), (), values
    for _ in range(4):
        types = list(map(type, flat))
        kinds = set(types)
        if kinds <= _JSON_NUMBERS:
            break
        if kinds != {list}:
            return None
        lengths = set(map(len, flat))
        if len(lengths) != 1 or 0 in lengths:
            return None
        shape += (lengths.pop(),)
        flat = list(chain.from_iterable(flat))
    else:
        return None
    if not kinds:
        return None
    try:
        if kinds == {int}:
            return _Column(_frozen(np.fromiter(flat, np.int64, len(flat)).reshape(n, *shape)))
        array = np.fromiter(flat, np.float64, len(flat)).reshape(n, *shape)
    except OverflowError:
        return None
    if int not in kinds:
        return _Column(_frozen(array))
    ints = np.fromiter(map(operator.is_, types, repeat(int)), bool, len(flat)).reshape(n, *shape)
    if np.abs(array[ints]).max() >= _EXACT_INT:
        return None
    return _Column(_frozen(array), ints=_frozen(ints))


def _object_column(values: list) -> _Column:
    present = None
    if any(v is _ABSENT for v in values):
        present = _frozen(np.fromiter((v is not _ABSENT for v in values), bool, len(values)))
        values = [None if v is _ABSENT else v for v in values]
    kinds = set(map(type, values))
    if kinds == {str}:
        distinct = set(values)
        # Strings that outlive the parse would pin the memory around them: file names go into an array (numpy
        # drops trailing NULs: those stay objects), a label such as player_type keeps one object per value.
        if present is None and 2 * len(distinct) > len(values) and not any("\0" in v for v in distinct):
            return _Column(_frozen(np.array(values, dtype=np.str_)))
        canonical = {v: v for v in distinct}
        values = [canonical[v] for v in values]
    return _Column(tuple(values), present=present, mutable=not kinds <= _IMMUTABLE)


def _field(records: Sequence[Mapping], key: str, defaults: Mapping[str, Any]) -> list:
    """Field ``key`` of every record: its default, or ``_ABSENT``, where a record lacks it."""
    if key not in defaults:
        try:
            return list(map(operator.itemgetter(key), records))
        except KeyError:
            pass
    default = defaults.get(key, _ABSENT)
    return [r.get(key, default) for r in records]


def _column(values: list) -> _Column:
    has_all = not any(v is _ABSENT for v in values)
    return (_numeric_column(values) if has_all else None) or _object_column(values)


class Records:
    """The columns of a list of json records (a file's ``images`` or ``annotations``), read-only.

    :meth:`rows` hands out fresh dicts equal to the records (same keys, same values, ``int`` where the file
    had an integer), so that a consumer may change what it gets without changing what the others read.
    """

    def __init__(self, keys: tuple[str, ...], columns: Mapping[str, _Column], length: int):
        self.keys = keys
        self._columns = dict(columns)
        self._length = length

    @classmethod
    def from_dicts(
        cls, records: Sequence[Mapping], defaults: Mapping[str, Any] | None = None, columns: Mapping | None = None
    ) -> Records:
        """Columns of ``records``. A field of ``defaults`` takes its default where a record lacks it (as
        ``dict.setdefault`` would); ``columns``: fields already made into columns."""
        defaults, given = dict(defaults or {}), dict(columns or {})
        keys = tuple(dict.fromkeys([*chain.from_iterable(records), *defaults]))
        built = {key: given[key] if key in given else _column(_field(records, key, defaults)) for key in keys}
        return cls(keys, built, len(records))

    def __len__(self) -> int:
        return self._length

    def __contains__(self, key: object) -> bool:
        return key in self._columns

    @property
    def nbytes(self) -> int:
        """Bytes of the columns: their arrays, and the tuples of the others (not the objects those hold)."""
        return sum(
            (c.values.nbytes if isinstance(c.values, np.ndarray) else sys.getsizeof(c.values))
            + sum(a.nbytes for a in (c.ints, c.present) if a is not None)
            for c in self._columns.values()
        )

    def array(self, key: str) -> np.ndarray | None:
        """The read-only (N, ...) array of field ``key``; None when it is absent or not numbers of one shape."""
        column = self._columns.get(key)
        return column.values if column is not None and column.numeric else None

    def values(self, key: str) -> Sequence | None:
        """Field ``key`` of every record (the read-only array of a numeric or text column); None when some
        record lacks it."""
        column = self._columns.get(key)
        return None if column is None or column.present is not None else column.values

    def replace(self, **fields: Callable[[np.ndarray], np.ndarray]) -> Records:
        """A copy in which field ``k``'s numbers are ``fields[k](values)``: the (M, ...) array of the records
        that have the field, mapped to an array of the same length (its dtype says int or float)."""
        columns = dict(self._columns)
        for key, fn in fields.items():
            column = columns[key]
            if column.numeric:
                columns[key] = _Column(_frozen(np.asarray(fn(column.values))))
                continue
            present = np.ones(self._length, bool) if column.present is None else column.present
            numbers = np.asarray([v for v, p in zip(column.values, present, strict=True) if p])
            mapped = iter(np.asarray(fn(numbers)).tolist())
            columns[key] = _Column(tuple(next(mapped) if p else None for p in present), present=column.present)
        return Records(self.keys, columns, self._length)

    def rows(
        self, indices: Sequence[int] | np.ndarray | None = None, fields: Sequence[str] | None = None
    ) -> list[dict]:
        """Fresh dicts of the records at ``indices`` (all by default), with every field or only ``fields``."""
        rows = slice(None) if indices is None else np.asarray(indices, dtype=np.int64).reshape(-1)
        keys = [k for k in self.keys if fields is None or k in fields]
        columns = [self._columns[k] for k in keys]
        if not keys:
            return [{} for _ in range(self._length if indices is None else len(rows))]
        with _gc_paused():
            values = [c.take(rows) for c in columns]
            if all(c.present is None for c in columns):
                return [dict(zip(keys, row, strict=True)) for row in zip(*values, strict=True)]
            present = [
                np.ones(len(v), bool) if c.present is None else c.present[rows]
                for c, v in zip(columns, values, strict=True)
            ]
            return [
                {k: v for k, v, p in zip(keys, row, has, strict=True) if p}
                for row, has in zip(zip(*values, strict=True), zip(*present, strict=True), strict=True)
            ]


@dataclass(frozen=True, eq=False)
class AnnotationTable:
    """A validated annotation file as :class:`Records` columns: what every reader of the file in a process
    shares (see :func:`annotation_table`). Read-only: its arrays are not writeable, and :meth:`to_coco` and
    :meth:`Records.rows` hand out fresh copies.

    The normalizations of :func:`load_annotations` hold: flat float ``keypoints``, ``iscrowd`` 0 where the
    file has none, ``has_ground_truth`` and the default ``categories`` among the top-level fields.
    """

    source: str
    images: Records
    annotations: Records
    top_level: tuple[tuple[str, Any], ...]  # the top-level fields in the file's order (images, annotations: None)

    @property
    def has_ground_truth(self) -> bool:
        return bool(dict(self.top_level)[GROUND_TRUTH_KEY])

    @property
    def nbytes(self) -> int:
        return self.images.nbytes + self.annotations.nbytes

    def to_coco(self, images: Records | None = None, annotations: Records | None = None) -> dict:
        """A fresh COCO dict equal to what :func:`load_annotations` returns for the file; ``images`` and
        ``annotations``: other columns of the same records (e.g. at another pixel scale)."""
        records = {
            "images": self.images if images is None else images,
            "annotations": self.annotations if annotations is None else annotations,
        }
        return {k: records[k].rows() if k in records else copy.deepcopy(v) for k, v in self.top_level}


def _flat_keypoints(annotations: Sequence[Mapping], source: str) -> _Column:
    """The ``keypoints`` column, flat ``[u, v, s, ...]`` floats (absent where a record has none, for the
    checks to name); unreadable keypoints raise as :func:`normalize_annotations` does, naming the first."""
    values = [ann.get("keypoints", _ABSENT) for ann in annotations]
    column = _numeric_column(values) if values and not any(v is _ABSENT for v in values) else None
    if column is not None and (column.values.ndim == 2 or column.values.shape[2:] == (3,)):
        return _Column(_frozen(column.values.astype(np.float64).reshape(len(values), -1)))
    flat = []
    for index, ann in enumerate(annotations):
        if "keypoints" not in ann:
            flat.append(_ABSENT)
            continue
        try:
            flat.append(flatten_keypoints(ann["keypoints"]))
        except (KeyError, TypeError, ValueError) as err:
            where = _entry("annotations", index, ann)
            raise _fail(source, where, "keypoints", f"{_NESTED_FORM} or flat", ann["keypoints"]) from err
    return _column(flat)


def _finite(array: np.ndarray | None, shape: tuple[int, ...]) -> bool:
    return array is not None and array.shape[1:] == shape and bool(np.isfinite(array).all())


def _integers(array: np.ndarray | None) -> bool:
    return array is not None and array.dtype == np.int64 and array.ndim == 1


def _images_pass(images: Records) -> bool:
    """Whether every image passes :func:`_check_image` and the ids are unique, from the columns (vectorized).
    False may also mean only that the columns do not take the fast path (the checks then run per entry)."""
    if not len(images):
        return True
    ids, width, height = images.array("id"), images.array("width"), images.array("height")
    if not (_integers(ids) and _integers(width) and _integers(height)):
        return False
    camera = images.array("camera_matrix")
    if not (_finite(camera, (3, 4)) and _finite(images.array("dist_poly"), (POLY_LENGTH,))):
        return False
    if not _finite(images.array("undist_poly"), (POLY_LENGTH,)) or (width <= 0).any() or (height <= 0).any():
        return False
    if not (np.abs(np.abs(np.linalg.det(camera[:, :, :3])) - 1.0) <= DET_TOLERANCE).all():
        return False
    names = images.values("file_name")
    names = names.tolist() if isinstance(names, np.ndarray) and names.dtype.kind == "U" else names
    if not isinstance(names, list | tuple) or set(map(type, names)) != {str}:
        return False
    if not all(inside_folder(name) for name in names if not _PLAIN_NAME.fullmatch(name) or ".." in name):
        return False
    return len(np.unique(ids)) == len(ids)


def _annotations_pass(annotations: Records, images: Records) -> bool:
    """Whether every annotation passes :func:`_check_annotation` and the ids are unique, from the columns
    (vectorized; ``images`` have passed :func:`_images_pass`). False may also mean only that the columns do
    not take the fast path."""
    if not len(annotations):
        return True
    ids, image_id = annotations.array("id"), annotations.array("image_id")
    category = annotations.array("category_id")
    if not (len(images) and _integers(ids) and _integers(image_id) and _integers(category)):
        return False
    order = np.argsort(images.array("id"))
    image_ids = images.array("id")[order]
    position = np.minimum(np.searchsorted(image_ids, image_id), len(image_ids) - 1)
    if not (image_ids[position] == image_id).all() or not (category == 1).all():
        return False
    box, keypoints = annotations.array("bbox"), annotations.array("keypoints")
    if not (_finite(box, (4,)) and _finite(keypoints, (3 * NUM_KEYPOINTS,))):
        return False
    if not _finite(annotations.array("position_on_pitch"), (2,)):
        return False
    if "area" in annotations and not _finite(annotations.array("area"), ()):
        return False
    if "keypoints_3d" in annotations and not _finite(annotations.array("keypoints_3d"), (NUM_KEYPOINTS, 4)):
        return False
    if not np.isin(keypoints[:, 2::3], VISIBILITIES).all():
        return False
    x, y, w, h = box.T
    frame = order[position]
    tolerance = 1.0
    inside = (x >= -tolerance) & (y >= -tolerance) & (w > 0) & (h > 0)
    inside &= (x + w <= images.array("width")[frame] + tolerance) & (y + h <= images.array("height")[frame] + tolerance)
    return bool(inside.all()) and len(np.unique(ids)) == len(ids)


def annotations_from_json(data: Any, source: str = "<annotations>") -> AnnotationTable:
    """A parsed annotation file (json as loaded) -> its validated :class:`AnnotationTable`.

    Raises what :func:`normalize_annotations` and :func:`validate_annotations` raise, naming the same first
    problem: the checks run on the columns, and per entry only when those do not pass."""
    _check_top_level(data, source)
    ground_truth = has_ground_truth(data)
    annotations = data.get("annotations", [])
    if not ground_truth and annotations:
        raise SynLocFormatError(
            f"{source}: top level: field 'annotations': expected none in a file without ground truth "
            f"({GROUND_TRUTH_KEY}: false), got {len(annotations)}"
        )
    keypoints = {"keypoints": _flat_keypoints(annotations, source)} if annotations else {}
    top_level = {k: None if k in ("images", "annotations") else v for k, v in data.items()}
    top_level[GROUND_TRUTH_KEY] = ground_truth
    top_level.setdefault("annotations", None)
    top_level.setdefault("categories", copy.deepcopy(CATEGORIES))
    table = AnnotationTable(
        source,
        Records.from_dicts(data["images"]),
        Records.from_dicts(annotations, defaults={"iscrowd": 0}, columns=keypoints),
        tuple(top_level.items()),
    )
    if not (_images_pass(table.images) and _annotations_pass(table.annotations, table.images)):
        validate_annotations(table.to_coco(), source)
    return table


@dataclass(frozen=True)
class _Cached:
    stat: tuple[int, ...]  # size, mtime_ns, ctime_ns, inode, device
    table: AnnotationTable
    digest: str | None  # sha256 of a file read within RACY_SECONDS of its last change, checked on each use


_TABLES: dict[Path, _Cached] = {}
_TABLES_LOCK = threading.Lock()


def _stat(path: Path) -> tuple[tuple[int, ...], float]:
    st = path.stat()
    return (st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino, st.st_dev), st.st_mtime


def _lookup(path: Path) -> AnnotationTable | None:
    entry = _TABLES.get(path)
    if entry is None:
        return None
    try:
        stat, mtime = _stat(path)
    except OSError:
        stat, mtime = None, 0.0
    if stat != entry.stat or (entry.digest is not None and sha256_file(path) != entry.digest):
        del _TABLES[path]
        return None
    if entry.digest is not None and time.time() - mtime >= RACY_SECONDS:
        _TABLES[path] = _Cached(entry.stat, entry.table, None)
    return entry.table


def annotation_table(path: str | os.PathLike) -> AnnotationTable:
    """The validated :class:`AnnotationTable` of an annotation file, parsed once per process: every later call
    for the same file (resolved path, size, mtime_ns, ctime_ns, inode) returns the same read-only object,
    and a file changed on disk is parsed again. A file changed within :data:`RACY_SECONDS` of being read
    is also compared by content on each use, since its timestamps may not have moved."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"annotation file not found: {path}")
    resolved = path.resolve()
    with _TABLES_LOCK:
        table = _lookup(resolved)
        if table is None:
            before, _ = _stat(resolved)
            with _gc_paused():
                table = annotations_from_json(read_json(path), str(path))
            after, mtime = _stat(resolved)
            if after == before:  # not changed while it was read
                racy = time.time() - mtime < RACY_SECONDS
                _TABLES[resolved] = _Cached(after, table, sha256_file(resolved) if racy else None)
        return table


def cached_annotation_table(path: str | os.PathLike) -> AnnotationTable | None:
    """The :class:`AnnotationTable` of ``path`` when this process has already read it (unchanged since), else
    None; never parses."""
    with _TABLES_LOCK:
        return _lookup(Path(path).resolve())


def clear_annotation_cache() -> None:
    """Forget every :class:`AnnotationTable` read so far (their memory goes with their last user)."""
    with _TABLES_LOCK:
        _TABLES.clear()


def load_annotations(path: str | os.PathLike, validate: bool = True) -> dict:
    """Read a SynLoc/COCO annotation file: flat keypoints, ``iscrowd = 0``, validated; a fresh dict the caller
    may change. Validated files come from the process's :func:`annotation_table` (read once); readers that
    only read should use that table."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"annotation file not found: {path}")
    if validate:
        return annotation_table(path).to_coco()
    return normalize_annotations(read_json(path), str(path))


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
