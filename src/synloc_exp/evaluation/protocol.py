"""The benchmark's protocol: the score threshold is chosen on val and reused unchanged; Codabench zips.

The SynLoc servers score a zip holding ``results.json`` (the detections) and ``metadata.json``
(``{"score_threshold": t}``, plus ``"position_from_keypoint_index": k`` when positions are to be ray-cast
from keypoint ``k`` instead of read from ``position_on_pitch``), both at the top level of the archive.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path

from synloc_exp.evaluation.evaluate import evaluate_locsim
from synloc_exp.evaluation.inputs import (
    EvaluationInputError,
    check_image_ids,
    images_by_id,
    keypoint_column,
    load_gt,
    load_results,
    numeric_column,
    result_where,
)
from synloc_exp.io import atomic_path, read_json

# Where a score threshold is looked for in a metrics dict, in order: evaluate_locsim's own key (and a
# submission's metadata.json), then the val split's in a metrics.json of the experiment or task=evaluate.
THRESHOLD_KEYS = ("score_threshold", "val/score_threshold")
SUBMISSION_FIELDS = ("image_id", "category_id", "score", "position_on_pitch", "keypoints", "bbox")
# Where each split's submission zip is scored (the devkit's README: Codabench 10128 for the public test split,
# 10155 for the challenge, whose ground truth is not published).
SUBMISSION_SERVERS = {
    "test": "https://www.codabench.org/competitions/10128/",
    "challenge": "https://www.codabench.org/competitions/10155/",
}


def submission_server(split: str) -> str | None:
    """The Codabench competition that scores ``split``'s submissions (None for splits it does not score)."""
    return SUBMISSION_SERVERS.get(split)


def val_score_threshold(val_metrics) -> float:
    """The score threshold chosen on val: from a metrics dict, or a json file of one (the evaluate task's
    ``metrics.json``, or a submission's ``metadata.json``)."""
    source = "<val metrics>"
    if isinstance(val_metrics, str | os.PathLike):
        source = os.fspath(val_metrics)
        if not os.path.isfile(source):
            raise FileNotFoundError(f"val metrics file not found: {source}")
        val_metrics = read_json(source)
    if not isinstance(val_metrics, Mapping):
        raise EvaluationInputError(f"{source}: expected a dict of metrics, got {type(val_metrics).__name__}")
    for key in THRESHOLD_KEYS:
        if key in val_metrics:
            value = val_metrics[key]
            if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
                raise EvaluationInputError(f"{source}: field {key!r}: expected a finite number, got {value!r}")
            return float(value)
    raise EvaluationInputError(
        f"{source}: no score threshold: expected one of the fields {list(THRESHOLD_KEYS)}, "
        f"got {sorted(val_metrics)[:10]}"
    )


def apply_val_threshold(
    val_metrics,
    gt,
    results,
    *,
    tau: float = 1.0,
    position_from_keypoint_index: int | None = None,
    backend: str = "vectorized",
) -> dict[str, float]:
    """Evaluate ``results`` on ``gt`` (test or challenge) at the threshold chosen on val, unchanged."""
    return evaluate_locsim(
        gt,
        results,
        tau=tau,
        score_threshold=val_score_threshold(val_metrics),
        position_from_keypoint_index=position_from_keypoint_index,
        backend=backend,
    )


def submission_results(predictions, *, position_from_keypoint_index: int | None = None, gt=None) -> list[dict]:
    """The detections as the server reads them: only :data:`SUBMISSION_FIELDS`, ``category_id`` 1 by
    default, each checked for an ``image_id``, a finite ``score`` and its position field."""
    items, source = load_results(predictions)
    for k, item in enumerate(items):
        if not isinstance(item.get("image_id"), int) or isinstance(item.get("image_id"), bool):
            raise EvaluationInputError(
                f"{source}: {result_where(k, item)}: field 'image_id': expected an integer image id"
            )
    if gt is not None:
        gt_data, gt_source = load_gt(gt, scoring=False)
        check_image_ids(items, images_by_id(gt_data), source, gt_source)
    numeric_column(items, "score", None, source, "a finite number", result_where)
    if position_from_keypoint_index is None:
        numeric_column(items, "position_on_pitch", 2, source, "[x, y] in metres", result_where)
    else:
        keypoint_column(items, int(position_from_keypoint_index), source, result_where)
    out = []
    for item in items:
        entry = {key: item[key] for key in SUBMISSION_FIELDS if key in item}
        entry.setdefault("category_id", 1)
        if "keypoints" in entry:
            entry["keypoints"] = [
                float(v)
                for point in entry["keypoints"]
                for v in (point if isinstance(point, list | tuple) else [point])
            ]
        out.append(entry)
    return out


def export_submission(
    predictions,
    out_path,
    *,
    score_threshold: float,
    position_from_keypoint_index: int | None = None,
    gt=None,
) -> Path:
    """Write the Codabench zip (``results.json`` + ``metadata.json`` at its top level) atomically.

    ``predictions``: a results file or list. ``score_threshold``: the val-chosen threshold (see
    :func:`val_score_threshold`). ``gt``: optional ground truth to check the image ids against.
    """
    if not isinstance(score_threshold, int | float) or not math.isfinite(score_threshold):
        raise ValueError(f"score_threshold must be a finite number, got {score_threshold!r}")
    results = submission_results(predictions, position_from_keypoint_index=position_from_keypoint_index, gt=gt)
    metadata: dict[str, float | int] = {"score_threshold": float(score_threshold)}
    if position_from_keypoint_index is not None:
        metadata["position_from_keypoint_index"] = int(position_from_keypoint_index)
    out_path = Path(out_path)
    with atomic_path(out_path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            archive.writestr("results.json", json.dumps(results, separators=(",", ":")))
            archive.writestr("metadata.json", json.dumps(metadata))
    return out_path


def read_submission(path) -> tuple[list[dict], dict]:
    """``(results, metadata)`` of a submission zip, as the server unpacks it."""
    with zipfile.ZipFile(path) as archive:
        names = set(archive.namelist())
        for name in ("results.json", "metadata.json"):
            if name not in names:
                raise EvaluationInputError(f"{path}: expected {name} at the top level, found {sorted(names)}")
        return json.loads(archive.read("results.json")), json.loads(archive.read("metadata.json"))
