"""Loading and validating what is evaluated: ground truth and results files or lists, and the per-field
checks whose messages name the source, the entry and the field.

A file is parsed once; :class:`GroundTruth` and :class:`Results` carry the parsed data with the name every
message uses (the file path), and ``load_gt`` / ``load_results`` pass them through unchanged, so a file loaded
once keeps its name through every metric. Nothing is deep-copied and nothing is validated on loading beyond the
top-level structure: each metric validates, vectorized, the fields it reads (see the column functions), so a
field that no requested metric reads is never rejected.

Numbers are strict: a real ``int`` or ``float`` (numpy's too), never ``bool`` or a string such as ``"0.9"``
(which numpy would silently convert).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from itertools import chain
from typing import Any, NamedTuple

import numpy as np

from synloc_exp.data.format import GROUND_TRUTH_KEY, cached_annotation_table, has_ground_truth
from synloc_exp.io import read_json


class EvaluationInputError(ValueError):
    """Ground truth or results that cannot be evaluated; the message names the source, entry and field."""


class GroundTruth(NamedTuple):
    """A COCO ground-truth dict and the name its messages use (the file path, or ``<ground truth>``)."""

    data: Mapping
    source: str


class Results(NamedTuple):
    """A list of detections and the name its messages use (the file path, or ``<results>``)."""

    items: list
    source: str


Where = Callable[[int, Mapping], str]
_MISSING = object()


def _entries_are_dicts(entries: Sequence, source: str, name: str) -> None:
    if all(issubclass(t, Mapping) for t in set(map(type, entries))):
        return
    index = next(k for k, e in enumerate(entries) if not isinstance(e, Mapping))
    raise EvaluationInputError(f"{source}: {name}[{index}]: expected a dict, got {type(entries[index]).__name__}")


def load_results(results, source: str | None = None) -> Results:
    """A results file (json list), an in-memory list or a :class:`Results` -> :class:`Results`."""
    if isinstance(results, Results):
        return results if source is None else Results(results.items, source)
    if isinstance(results, str | os.PathLike):
        path = os.fspath(results)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"results file not found: {path}")
        data = read_json(path)
        source = source or path
    else:
        data = results
        source = source or "<results>"
    if not isinstance(data, list | tuple):
        raise EvaluationInputError(f"{source}: expected a json list of detections, got {type(data).__name__}")
    _entries_are_dicts(data, source, "results")
    return Results(list(data), source)


def load_gt(gt, *, scoring: bool = True) -> GroundTruth:
    """An annotation file (parsed, not copied; or, when this process has already loaded it, rebuilt from its
    :func:`~synloc_exp.data.format.annotation_table`), a loaded COCO dict or a :class:`GroundTruth` ->
    :class:`GroundTruth`.

    Only the structure is checked here (``images`` and ``annotations`` lists of dicts); the metrics check the
    fields they read, so the cost is that of parsing (``synloc_exp.data.load_annotations`` checks every
    field, scored or not, and would refuse a file for a field no requested metric reads). A file without an
    ``annotations`` field (a split published without ground truth) is refused for ``scoring``, naming the
    server that scores it, and read as having no people otherwise (its images for a submission's ids).
    """
    if isinstance(gt, GroundTruth):
        if scoring and not has_ground_truth(gt.data):
            raise no_ground_truth(gt.source)
        return gt
    if isinstance(gt, str | os.PathLike):
        source = os.fspath(gt)
        if not os.path.isfile(source):
            raise FileNotFoundError(f"annotation file not found: {source}")
        # A split this process has already loaded (its dataset) is not parsed again.
        table = cached_annotation_table(source)
        data = read_json(source) if table is None else table.to_coco()
    elif isinstance(gt, Mapping):
        data, source = gt, "<ground truth>"
    else:
        raise EvaluationInputError(f"ground truth: expected a path or a COCO dict, got {type(gt).__name__}")
    if not isinstance(data, Mapping):
        raise EvaluationInputError(f"{source}: expected a COCO dict, got {type(data).__name__}")
    if "annotations" not in data or not has_ground_truth(data):
        if scoring:
            raise no_ground_truth(source)
        data = {**data, "annotations": [], GROUND_TRUTH_KEY: False}
    for field in ("images", "annotations"):
        if not isinstance(data.get(field), list):
            raise EvaluationInputError(f"{source}: top level: field {field!r}: expected a list")
        _entries_are_dicts(data[field], source, field)
    return GroundTruth(data, source)


def no_ground_truth(source: str) -> EvaluationInputError:
    return EvaluationInputError(
        f"{source}: top level: field 'annotations': expected the ground truth of a scored split, got a file "
        "without it (a split published without ground truth, such as the challenge's challenge_public.json): "
        "it is scored only by the evaluation server; export a submission (task.submission=<zip>) and upload it"
    )


def result_where(index: int, item: Mapping) -> str:
    return f"results[{index}] (image_id {item.get('image_id', '?')})"


def annotation_where(index: int, item: Mapping) -> str:
    return f"annotations[{index}] (id {item.get('id', '?')})"


def image_where(index: int, item: Mapping) -> str:
    return f"images[{index}] (id {item.get('id', '?')})"


def field_error(source: str, where: str, item: Mapping, field: str, expected: str) -> EvaluationInputError:
    value = item.get(field, _MISSING)
    shown = "<missing>" if value is _MISSING else repr(value)
    shown = shown if len(shown) <= 80 else shown[:77] + "..."
    return EvaluationInputError(f"{source}: {where}: field {field!r}: expected {expected}, got {shown}")


def _is_real_type(kind: type) -> bool:
    return issubclass(kind, int | float | np.integer | np.floating) and not issubclass(kind, bool | np.bool_)


def _is_int_type(kind: type) -> bool:
    return issubclass(kind, int | np.integer) and not issubclass(kind, bool | np.bool_)


def number_array(values: Sequence, width: int | None = None) -> np.ndarray | None:
    """(N,) or (N, width) float64 of ``values`` when each is a real number (``width`` None) or a sequence of
    ``width`` real numbers; None otherwise. Finiteness is not checked. One pass over the types, no per-value
    Python code."""
    n = len(values)
    try:
        if width is None:
            if all(map(_is_real_type, set(map(type, values)))):
                return np.fromiter(values, np.float64, n)
            return None
        if n and set(map(len, values)) != {width}:
            return None
        flat = list(chain.from_iterable(values))
    except TypeError:  # an entry without a length or not iterable (None, a number)
        return None
    if not all(map(_is_real_type, set(map(type, flat)))):
        return None
    return np.fromiter(flat, np.float64, n * width).reshape(n, width)


def _column(items: Sequence[Mapping], field: str, default: Any) -> list | None:
    if default is _MISSING:
        try:
            return [item[field] for item in items]
        except KeyError:
            return None
    return [item.get(field, default) for item in items]


def numeric_column(
    items: Sequence[Mapping],
    field: str,
    width: int | None,
    source: str,
    expected: str,
    where: Where,
    *,
    finite: bool = True,
    valid: Callable[[np.ndarray], np.ndarray] | None = None,
    default: Any = _MISSING,
) -> np.ndarray:
    """Stack ``item[field]`` of every item into a float64 array (D,) or (D, width) of real numbers.

    ``finite``: reject NaN and infinities; ``valid``: a further per-row test, (D,) or (D, width) -> (D,) bool;
    ``default``: the value of a missing field (default: a missing field is an error). On bad input the first
    offending entry is named, ``where(position_in_items, item)`` saying where it is.
    """
    if not items:
        return np.zeros((0,) if width is None else (0, width))
    values = _column(items, field, default)
    array = None if values is None else number_array(values, width)

    def row_ok(rows: np.ndarray) -> np.ndarray:
        flat = rows.reshape(len(rows), -1)
        ok = np.isfinite(flat).all(1) if finite else np.ones(len(rows), dtype=bool)
        return ok & valid(rows) if valid is not None else ok

    if array is not None and row_ok(array).all():
        return array
    for index, item in enumerate(items):
        value = item.get(field, default)
        row = None if value is _MISSING else number_array([value], width)
        if row is None or not row_ok(row)[0]:
            raise field_error(source, where(index, item), item, field, expected)
    raise AssertionError("unreachable: a column failed as a whole but no entry did")


def integer_column(items: Sequence[Mapping], field: str, source: str, expected: str, where: Where) -> np.ndarray:
    """(D,) int64 of ``item[field]``: integers only (not ``bool``, not ``1.0``, not ``"1"``)."""
    values = _column(items, field, _MISSING)
    if values is not None and all(map(_is_int_type, set(map(type, values)))):
        try:
            return np.fromiter(values, np.int64, len(values))
        except OverflowError:
            pass
    for index, item in enumerate(items):
        value = item.get(field, _MISSING)
        if value is _MISSING or not _is_int_type(type(value)) or not -(2**63) <= value < 2**63:
            raise field_error(source, where(index, item), item, field, expected)
    raise AssertionError("unreachable: a column failed as a whole but no entry did")


CROWD_EXPECTED = "0 or 1 (missing: 0)"


def crowd_column(items: Sequence[Mapping], source: str, where: Where = annotation_where) -> np.ndarray:
    """(N,) bool ``iscrowd`` of annotations: the integer 0 or 1, a missing field 0 (the release has none)."""
    values = [item.get("iscrowd", 0) for item in items]
    if all(map(_is_int_type, set(map(type, values)))) and set(values) <= {0, 1}:
        return np.fromiter(values, np.int64, len(values)).astype(bool)
    for index, item in enumerate(items):
        value = item.get("iscrowd", 0)
        if not _is_int_type(type(value)) or value not in (0, 1):
            raise field_error(source, where(index, item), item, "iscrowd", CROWD_EXPECTED)
    raise AssertionError("unreachable: a column failed as a whole but no entry did")


def gt_image_ids(gt: Mapping, source: str) -> np.ndarray:
    """(I,) int64 ids of ``gt["images"]`` in file order: integers, unique (as the data layer requires)."""
    ids = integer_column(gt["images"], "id", source, "an integer", image_where)
    unique, counts = np.unique(ids, return_counts=True)
    if len(unique) < len(ids):
        dup = int(unique[counts > 1][0])
        index = int(np.flatnonzero(ids == dup)[1])
        raise EvaluationInputError(f"{source}: images[{index}]: field 'id': expected unique image ids, got {dup}")
    return ids


def images_by_id(gt: Mapping) -> dict[int, Mapping]:
    return {int(image["id"]): image for image in gt["images"]}


def check_image_ids(results: Sequence[Mapping], image_ids, results_source: str, gt_source: str) -> np.ndarray:
    """(D,) int64 ``image_id`` of each result; rejects one that is not an integer (naming the entry) or not an
    image of the ground truth (listing the unknown ids, as COCO would fail on them)."""
    ids = integer_column(results, "image_id", results_source, "an integer image id", result_where)
    known = np.fromiter(image_ids, np.int64)
    unknown = np.unique(ids[~np.isin(ids, known)])
    if len(unknown):
        shown = ", ".join(map(str, unknown[:5].tolist())) + (", ..." if len(unknown) > 5 else "")
        raise EvaluationInputError(
            f"{results_source}: {len(unknown)} image_id value(s) not in the ground truth {gt_source}: {shown}"
        )
    return ids


def _keypoints_of(value: Any) -> np.ndarray | None:
    """One entry's keypoints, flat ``[u, v, s, ...]`` or nested ``[[u, v, s], ...]`` -> (K, 3), or None."""
    if not isinstance(value, list | tuple | np.ndarray) or len(value) == 0:
        return None
    if all(isinstance(p, list | tuple | np.ndarray) for p in value):
        return number_array(value, 3)
    flat = number_array(value)
    return flat.reshape(-1, 3) if flat is not None and len(flat) % 3 == 0 else None


def keypoint_arrays(
    items: Sequence[Mapping], source: str, expected: str, where: Where, min_count: int = 1
) -> np.ndarray | list[np.ndarray]:
    """Each item's ``keypoints`` (flat ``[u, v, s, ...]`` or nested ``[[u, v, s], ...]``, real numbers, finite
    or not) as (K, 3) float64: one (D, K, 3) array when every item has the same K, else a list of (K_i, 3)
    arrays. Raises naming the first item without ``min_count`` keypoints."""
    values = _column(items, "keypoints", _MISSING)
    stacked = None
    if values is not None and items:
        try:
            lengths = set(map(len, values))
            flat = list(chain.from_iterable(values))
            if len(lengths) == 1 and all(map(_is_real_type, set(map(type, flat)))):
                length = lengths.pop()
                if length % 3 == 0 and length >= 3 * min_count:
                    stacked = np.fromiter(flat, np.float64, len(flat)).reshape(len(items), -1, 3)
            elif len(lengths) == 1:
                points = number_array(flat, 3)  # nested: every point [u, v, s]
                if points is not None and lengths.pop() >= min_count:
                    stacked = points.reshape(len(items), -1, 3)
        except TypeError:
            stacked = None
    if stacked is not None:
        return stacked
    if not items:
        return np.zeros((0, min_count, 3))
    out = []
    for index, item in enumerate(items):
        kp = _keypoints_of(item.get("keypoints"))
        if kp is None or len(kp) < min_count:
            raise field_error(source, where(index, item), item, "keypoints", expected)
        out.append(kp)
    lengths = {len(kp) for kp in out}
    return np.stack(out) if len(lengths) == 1 else out


def keypoint_column(items: Sequence[Mapping], k: int, source: str, where: Where = result_where) -> np.ndarray:
    """(D, 2) pixels of keypoint ``k`` of each item's ``keypoints`` (flat ``[u, v, s, ...]`` or nested); the
    other keypoints only need to be numbers, keypoint ``k``'s (u, v) must be finite."""
    expected = f"[u, v, s, ...] (flat or nested) with finite keypoint {k}"
    arrays = keypoint_arrays(items, source, expected, where, min_count=k + 1)
    uv = arrays[:, k, :2] if isinstance(arrays, np.ndarray) else np.stack([kp[k, :2] for kp in arrays])
    bad = np.flatnonzero(~np.isfinite(uv).all(1))
    if len(bad):
        j = int(bad[0])
        raise field_error(source, where(j, items[j]), items[j], "keypoints", expected)
    return uv


BOX_EXPECTED = "[x, y, w, h] of finite numbers with w, h >= 0"


def box_column(items: Sequence[Mapping], source: str, where: Where = result_where) -> np.ndarray:
    """(D, 4) boxes ``[x, y, w, h]`` in pixels, finite, with non-negative width and height."""
    return numeric_column(
        items, "bbox", 4, source, BOX_EXPECTED, where, valid=lambda box: (box[:, 2] >= 0) & (box[:, 3] >= 0)
    )


def _finite_rows(value: Any, rows: tuple[int, ...], width: int | None) -> np.ndarray | None:
    """``value`` as (R, width) finite numbers with R in ``rows`` (``width`` None: a vector of R numbers)."""
    array = number_array(value, width) if isinstance(value, list | tuple | np.ndarray) else None
    ok = array is not None and len(array) in rows and bool(np.isfinite(array).all())
    return array if ok else None


def _positive(value: Any) -> bool:
    return _is_real_type(type(value)) and bool(np.isfinite(value)) and value > 0


def calibration(
    images: Sequence[Mapping], source: str, purpose: str, poly_field: str = "undist_poly"
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(camera_matrix (C, 3, 4), poly (C, K), width (C,), height (C,))`` of C image entries, each checked:
    a 3x4 (or 4x4) matrix and K coefficients of ``poly_field`` (``undist_poly`` to ray-cast, ``dist_poly`` to
    project; K the same for all) of finite numbers, a positive width and height. ``purpose`` completes the
    message: "the calibration needed to <purpose>"."""
    cameras, polys = [], []
    for image in images:
        camera = _finite_rows(image.get("camera_matrix"), (3, 4), 4)
        poly = _finite_rows(image.get(poly_field), (len(polys[0]),) if polys else range(1, 100), None)
        checks = {
            "camera_matrix": (camera is not None, "a 3x4 matrix of finite numbers"),
            poly_field: (poly is not None, "the polynomial's coefficients, finite numbers, as many in every image"),
            "width": (_positive(image.get("width")), "a positive number"),
            "height": (_positive(image.get("height")), "a positive number"),
        }
        for field, (ok, expected) in checks.items():
            if not ok:
                where = f"images (id {image.get('id', '?')})"
                raise field_error(source, where, image, field, f"{expected} (the calibration needed to {purpose})")
        cameras.append(camera[:3])
        polys.append(poly)
    width = np.asarray([image["width"] for image in images], dtype=np.float64)
    height = np.asarray([image["height"] for image in images], dtype=np.float64)
    if not images:
        return np.zeros((0, 3, 4)), np.zeros((0, 9)), width, height
    return np.stack(cameras), np.stack(polys), width, height
