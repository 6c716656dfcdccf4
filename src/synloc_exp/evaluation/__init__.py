"""Evaluation: mAP-LocSim equal to the SynLoc devkit, COCO box AP, the val-to-test protocol, Codabench
submissions and the geometric consistency of two-keypoint predictions."""

from synloc_exp.evaluation.cocoeval import BOX_KEYS, PycocoLocSimEval, evaluate_boxes
from synloc_exp.evaluation.consistency import (
    GeometricConsistency,
    displacement_curves,
    geometric_consistency,
    plot_geometric_consistency,
)
from synloc_exp.evaluation.locsim import (
    LOCSIM_KEYS,
    LOCSIM_THRESHOLDS,
    MAX_DETECTIONS,
    REPORTED_KEYS,
    EvaluationInputError,
    evaluate_bbox_surrogate,
    evaluate_locsim,
    load_results,
    locsim,
    match_locsim,
    metrics_table,
)
from synloc_exp.evaluation.protocol import (
    apply_val_threshold,
    export_submission,
    read_submission,
    submission_results,
    val_score_threshold,
)

__all__ = [
    "BOX_KEYS",
    "LOCSIM_KEYS",
    "LOCSIM_THRESHOLDS",
    "REPORTED_KEYS",
    "MAX_DETECTIONS",
    "EvaluationInputError",
    "GeometricConsistency",
    "PycocoLocSimEval",
    "apply_val_threshold",
    "displacement_curves",
    "evaluate_bbox_surrogate",
    "evaluate_boxes",
    "evaluate_locsim",
    "export_submission",
    "geometric_consistency",
    "load_results",
    "locsim",
    "match_locsim",
    "metrics_table",
    "plot_geometric_consistency",
    "read_submission",
    "submission_results",
    "val_score_threshold",
]
