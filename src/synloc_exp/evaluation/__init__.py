"""Evaluation: mAP-LocSim equal to the SynLoc devkit, COCO box AP, submissions, geometric consistency."""

from synloc_exp.evaluation.cocoeval import BOX_KEYS, PycocoLocSimEval, evaluate_boxes
from synloc_exp.evaluation.locsim import (
    LOCSIM_KEYS,
    LOCSIM_THRESHOLDS,
    MAX_DETECTIONS,
    EvaluationInputError,
    evaluate_bbox_surrogate,
    evaluate_locsim,
    load_results,
    locsim,
    match_locsim,
    metrics_table,
)

__all__ = [
    "BOX_KEYS",
    "LOCSIM_KEYS",
    "LOCSIM_THRESHOLDS",
    "MAX_DETECTIONS",
    "EvaluationInputError",
    "PycocoLocSimEval",
    "evaluate_bbox_surrogate",
    "evaluate_boxes",
    "evaluate_locsim",
    "load_results",
    "locsim",
    "match_locsim",
    "metrics_table",
]
