"""``task=evaluate``: score one predictions file, print a table, log metrics, curves and artifacts.

Metric names and the threshold protocol are :func:`synloc_exp.evaluation.evaluate`'s, the experiment's own:
``<split>/map_locsim``, ``<split>/map_locsim_tau5``, ``<split>/box_AP_S``, ``<split>/gc_curve_mae_px`` ...
The threshold is ``task.score_threshold`` when given, else the one in ``task.val_metrics`` (an experiment's or
this task's ``metrics.json``, or a submission's ``metadata.json``), else the best-F1 one at tau 1 on
``task.val_predictions`` (val scored alongside, exactly as the experiment does), else on the split itself.
"""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig

from synloc_exp.data.format import has_ground_truth
from synloc_exp.data.sources import data_root, split_annotation_path
from synloc_exp.evaluation import (
    REPORTED_KEYS,
    Evaluation,
    evaluate,
    export_submission,
    load_results,
    metrics_table,
    plot_geometric_consistency,
    submission_server,
    val_score_threshold,
)
from synloc_exp.evaluation.inputs import EvaluationInputError, load_gt, no_ground_truth
from synloc_exp.io import write_json

log = logging.getLogger(__name__)


def _ground_truth(cfg: DictConfig, splits: list[str]) -> dict[str, Path]:
    """The annotation files: ``task.gt`` for ``task.split`` when given, the configured data's otherwise."""
    given = {cfg.task.split: Path(cfg.task.gt)} if cfg.task.gt is not None else {}
    missing = [s for s in splits if s not in given]
    root = data_root(cfg, missing) if missing else None
    paths = {s: given.get(s) or split_annotation_path(cfg, root, s) for s in splits}
    for split, path in paths.items():
        log.info("ground truth of %s: %s", split, path)
    return paths


def _threshold(task: DictConfig) -> tuple[float | None, str]:
    if task.score_threshold is not None:
        return float(task.score_threshold), "given"
    if task.val_metrics is not None:
        return val_score_threshold(str(task.val_metrics)), "val_metrics"
    return None, "val" if task.val_predictions is not None else "best_f1"


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    task = cfg.task
    if task.predictions is None:
        raise ValueError("task=evaluate needs task.predictions=<results json>")
    split = task.split
    files = {split: str(task.predictions)}
    if task.val_predictions is not None and split != task.threshold_split:
        files = {task.threshold_split: str(task.val_predictions), **files}
    threshold, threshold_from = _threshold(task)
    tracker.set_tags({"threshold_from": threshold_from})
    kp = task.position_from_keypoint_index
    # Each file is read once: the same parsed data is scored, counted and exported, and every message
    # names its path.
    ground_truth = {s: load_gt(path, scoring=False) for s, path in _ground_truth(cfg, list(files)).items()}
    predictions = {s: load_results(path) for s, path in files.items()}
    results = predictions[split]
    # A split published without ground truth (the challenge) is exported for the server, never scored.
    unscored = [s for s, gt in ground_truth.items() if not has_ground_truth(gt.data)]
    scored = {s: p for s, p in predictions.items() if s not in unscored}
    if task.threshold_split in unscored:
        raise no_ground_truth(ground_truth[task.threshold_split].source)
    if split in unscored and task.submission is None:
        raise no_ground_truth(ground_truth[split].source)
    if split in unscored and threshold is None and not scored:
        raise EvaluationInputError(
            f"{ground_truth[split].source}: no ground truth to choose the submission's score threshold on: "
            "expected task.val_metrics, task.score_threshold or task.val_predictions"
        )
    if not scored:
        result = Evaluation(metrics={}, threshold=float(threshold))
    else:
        result = _score(task, ground_truth, scored, threshold, kp)
    _log_consistency(tracker, result)
    items, source = results
    if task.submission is not None:
        zip_path = export_submission(
            results,
            task.submission,
            score_threshold=result.threshold,
            position_from_keypoint_index=kp,
            gt=ground_truth[split],
        )
        tracker.log_artifact(zip_path)
        server = submission_server(split)
        log.info("submission written to %s%s", zip_path, f"; submit it to {server}" if server else "")
    metrics_path = write_json(Path(cfg.paths.output_dir) / "metrics.json", result.metrics, indent=1)
    tracker.log_artifact(metrics_path)
    tracker.log_params({"evaluate.predictions_file": source, "evaluate.num_predictions": len(items)})
    rows = {f"{s} LocSim tau={tau:g}": stats for (s, tau), stats in result.locsim.items()}
    extra = [
        f"{s} {name}: "
        + ", ".join(f"{k.split('/', 1)[1]} {v:.4f}" for k, v in result.metrics.items() if k.startswith(p))
        for s in predictions
        for name, p in (("box AP", f"{s}/box_"), ("geometric consistency", f"{s}/gc_"))
        if any(k.startswith(p) for k in result.metrics)
    ]
    unscored_lines = [f"{s}: no ground truth, not scored (threshold {result.threshold:.4f})" for s in unscored]
    table = [metrics_table(rows, REPORTED_KEYS)] if rows else []
    print("\n".join([f"evaluation of {source}", *table, *extra, *unscored_lines]))
    return result.metrics


def _score(task: DictConfig, ground_truth, predictions, threshold, kp) -> Evaluation:
    return evaluate(
        ground_truth,
        predictions,
        threshold=threshold,
        threshold_split=task.threshold_split if task.val_predictions is not None else task.split,
        taus=tuple(float(t) for t in task.taus),
        position_from_keypoint_index=kp,
        boxes=task.boxes,
        box_area_reference_width=task.box_area_reference_width,
        bbox_surrogate=task.bbox_surrogate,
        consistency=task.geometric_consistency,
        consistency_bin_width=float(task.consistency_bin_width),
        near_field=tuple(task.near_field),
    )


def _log_consistency(tracker, result: Evaluation) -> None:
    for name, consistency in result.consistency.items():
        tracker.log_figure(plot_geometric_consistency(consistency), f"geometric_consistency_{name}.png")
        tracker.log_dict(
            {
                "bin_centres": consistency.bin_centres.tolist(),
                "count": consistency.bin_count.tolist(),
                "predicted_median": consistency.predicted_median.tolist(),
                "reference_median": consistency.reference_median.tolist(),
            },
            f"geometric_consistency_curves_{name}.json",
        )
