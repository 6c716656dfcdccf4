"""Loading and validating what is evaluated: ground truth and results files or lists, and the per-field
checks whose messages name the source, the entry and the field."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from synloc_exp.data import load_annotations
from synloc_exp.io import read_json


class EvaluationInputError(ValueError):
    """Ground truth or results that cannot be evaluated; the message names the source, entry and field."""


def load_results(results, source: str | None = None) -> tuple[list[dict], str]:
    """A results file (json list) or an in-memory list -> ``(list of result dicts, source name)``."""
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
    for index, item in enumerate(data):
        if not isinstance(item, Mapping):
            raise EvaluationInputError(f"{source}: results[{index}]: expected a dict, got {type(item).__name__}")
    return list(data), source


def load_gt(gt) -> tuple[Mapping, str]:
    """An annotation file (validated by ``synloc_exp.data.load_annotations``) or a loaded dict."""
    if isinstance(gt, str | os.PathLike):
        return load_annotations(gt), os.fspath(gt)
    if not isinstance(gt, Mapping):
        raise EvaluationInputError(f"ground truth: expected a path or a COCO dict, got {type(gt).__name__}")
    for field in ("images", "annotations"):
        if not isinstance(gt.get(field), list):
            raise EvaluationInputError(f"<ground truth>: top level: field {field!r}: expected a list")
    return gt, "<ground truth>"


def result_where(index: int, item: Mapping) -> str:
    return f"results[{index}] (image_id {item.get('image_id', '?')})"


def annotation_where(index: int, item: Mapping) -> str:
    return f"annotations[{index}] (id {item.get('id', '?')})"


def field_error(source: str, where: str, item: Mapping, field: str, expected: str) -> EvaluationInputError:
    shown = repr(item.get(field, "<missing>"))
    shown = shown if len(shown) <= 80 else shown[:77] + "..."
    return EvaluationInputError(f"{source}: {where}: field {field!r}: expected {expected}, got {shown}")


def numeric_column(
    items: Sequence[Mapping],
    field: str,
    width: int | None,
    source: str,
    expected: str,
    where: Callable[[int, Mapping], str],
) -> np.ndarray:
    """Stack ``item[field]`` of every item into a float64 array (D,) or (D, width) of finite numbers.

    On bad input the first offending entry is named, ``where(position_in_items, item)`` saying where it is.
    """
    if not items:
        return np.zeros((0,) if width is None else (0, width))
    try:
        values = np.asarray([item[field] for item in items], dtype=np.float64)
        if width is not None:
            values = values.reshape(len(items), -1)
        if (values.shape[1] == width if width is not None else values.ndim == 1) and np.isfinite(values).all():
            return values
    except (KeyError, TypeError, ValueError):
        pass
    for index, item in enumerate(items):
        try:
            value = np.asarray(item[field], dtype=np.float64)
            ok = bool(np.isfinite(value).all()) and (value.size == width if width else value.ndim == 0)
        except (KeyError, TypeError, ValueError):
            ok = False
        if not ok:
            raise field_error(source, where(index, item), item, field, expected)
    raise field_error(source, where(0, items[0]), items[0], field, expected)


def images_by_id(gt: Mapping) -> dict[int, Mapping]:
    return {int(image["id"]): image for image in gt["images"]}


def check_image_ids(results: Sequence[Mapping], image_ids, results_source: str, gt_source: str) -> None:
    """Reject results whose ``image_id`` is missing or not an image of the ground truth (as COCO does)."""
    known = set(image_ids)
    unknown = sorted({r.get("image_id") for r in results} - known, key=repr)
    if unknown:
        shown = ", ".join(map(repr, unknown[:5])) + (", ..." if len(unknown) > 5 else "")
        raise EvaluationInputError(
            f"{results_source}: {len(unknown)} image_id value(s) not in the ground truth {gt_source}: {shown}"
        )


def keypoint_column(
    items: Sequence[Mapping], k: int, source: str, where: Callable[[int, Mapping], str] = result_where
) -> np.ndarray:
    """(D, 2) pixels of keypoint ``k`` of each item's ``keypoints`` (flat ``[u, v, s, ...]`` or nested)."""
    expected = f"[u, v, s, ...] (flat or nested) with finite keypoint {k}"
    try:
        flat = np.asarray([item["keypoints"] for item in items], dtype=np.float64).reshape(len(items), -1)
        if flat.shape[1] % 3 == 0 and flat.shape[1] >= 3 * (k + 1):
            uv = flat[:, 3 * k : 3 * k + 2]
            if np.isfinite(uv).all():
                return uv
    except (KeyError, TypeError, ValueError):
        pass
    for j, item in enumerate(items):
        try:
            kp = np.asarray(item["keypoints"], dtype=np.float64).reshape(-1)
            ok = kp.size % 3 == 0 and kp.size >= 3 * (k + 1) and bool(np.isfinite(kp[3 * k : 3 * k + 2]).all())
        except (KeyError, TypeError, ValueError):
            ok = False
        if not ok:
            raise field_error(source, where(j, item), item, "keypoints", expected)
    # Every entry is valid on its own but they differ in length: take them one by one.
    return np.asarray(
        [np.asarray(item["keypoints"], dtype=np.float64).reshape(-1)[3 * k : 3 * k + 2] for item in items]
    )
