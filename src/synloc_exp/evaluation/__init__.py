"""Evaluation: mAP-LocSim equal to the SynLoc devkit, COCO box AP, the val-to-test protocol, Codabench
submissions and the geometric consistency of two-keypoint predictions.

``inputs`` (loading, validation) <- ``locsim`` (the vectorized metric) <- ``cocoeval`` (pycocotools: box AP and
the loop-based LocSim reference), ``consistency`` <- ``evaluate`` (every metric under one naming scheme, the
one function the experiment and ``task=evaluate`` call) <- ``protocol`` (val threshold, submissions).
May import :mod:`synloc_exp.data`, :mod:`synloc_exp.geometry` and :mod:`synloc_exp.io`.
"""

from synloc_exp.evaluation.cocoeval import BOX_KEYS, PycocoLocSimEval, evaluate_boxes
from synloc_exp.evaluation.consistency import (
    GeometricConsistency,
    displacement_curves,
    geometric_consistency,
    plot_geometric_consistency,
)
from synloc_exp.evaluation.evaluate import (
    BOX_METRIC_NAMES,
    Evaluation,
    evaluate,
    evaluate_bbox_surrogate,
    evaluate_locsim,
)
from synloc_exp.evaluation.inputs import EvaluationInputError, load_results
from synloc_exp.evaluation.locsim import (
    LOCSIM_KEYS,
    LOCSIM_THRESHOLDS,
    MAX_DETECTIONS,
    REPORTED_KEYS,
    locsim,
    match_locsim,
    metrics_table,
)
from synloc_exp.evaluation.protocol import (
    apply_val_threshold,
    export_submission,
    read_submission,
    submission_results,
    submission_server,
    val_score_threshold,
)

__all__ = [
    "BOX_METRIC_NAMES",
    "Evaluation",
    "evaluate",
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
    "submission_server",
    "val_score_threshold",
]
