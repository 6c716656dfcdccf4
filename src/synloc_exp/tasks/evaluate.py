"""``task=evaluate``: score one predictions file, print a table, log metrics, curves and artifacts.

Metric names: ``locsim_tau{1,5}/<key>`` (:data:`~synloc_exp.evaluation.LOCSIM_KEYS`), ``box/<AP...>``,
``bbox_surrogate_tau{1,5}/<key>`` and ``consistency/<key>``. The threshold protocol: a threshold given or
taken from a val evaluation is applied unchanged; otherwise the best-F1 threshold at the first tau is
chosen here and reused for the other taus (as the server applies one submitted threshold to both).
"""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig

from synloc_exp.evaluation import (
    LOCSIM_KEYS,
    REPORTED_KEYS,
    evaluate_bbox_surrogate,
    evaluate_boxes,
    evaluate_locsim,
    export_submission,
    geometric_consistency,
    load_results,
    metrics_table,
    plot_geometric_consistency,
    val_score_threshold,
)
from synloc_exp.io import write_json

log = logging.getLogger(__name__)


def _enabled(option, available: bool, name: str) -> bool:
    if option == "auto":
        return available
    if option and not available:
        raise ValueError(f"task.{name}=true but the predictions or ground truth do not allow it")
    return bool(option)


def _has_keypoints(items: list[dict], n: int) -> bool:
    return bool(items) and all(len(r.get("keypoints") or []) in (n, 3 * n) for r in items)


def _ground_truth(cfg: DictConfig) -> dict:
    from synloc_exp.data import annotation_path, load_annotations

    path = cfg.task.gt
    if path is None:
        from synloc_exp.data.sources import data_root

        path = annotation_path(data_root(cfg, [cfg.task.split]), cfg.task.split)
    log.info("ground truth: %s", path)
    return load_annotations(path)


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    task = cfg.task
    if task.predictions is None:
        raise ValueError("task=evaluate needs task.predictions=<results json>")
    gt = _ground_truth(cfg)
    results, source = load_results(str(task.predictions))
    kp = task.position_from_keypoint_index
    threshold = task.score_threshold
    if threshold is None and task.val_metrics is not None:
        threshold = val_score_threshold(str(task.val_metrics))
    tracker.set_tags(
        {
            "threshold_from": "given"
            if task.score_threshold is not None
            else "val"
            if task.val_metrics is not None
            else "best_f1"
        }
    )
    out_dir = Path(cfg.paths.output_dir)
    metrics: dict[str, float] = {}
    rows: dict[str, dict] = {}
    for tau in task.taus:
        stats = evaluate_locsim(gt, results, tau=float(tau), score_threshold=threshold, position_from_keypoint_index=kp)
        threshold = stats["score_threshold"] if threshold is None else threshold
        rows[f"LocSim tau={tau:g}"] = stats
        metrics.update({f"locsim_tau{tau:g}/{k}": float(v) for k, v in stats.items() if k in LOCSIM_KEYS})
    has_boxes = bool(results) and all(len(r.get("bbox") or []) == 4 for r in results)
    if _enabled(task.bbox_surrogate, has_boxes, "bbox_surrogate"):
        for tau in task.taus:
            stats = evaluate_bbox_surrogate(gt, results, tau=float(tau), score_threshold=threshold)
            rows[f"bbox surrogate tau={tau:g}"] = stats
            metrics.update({f"bbox_surrogate_tau{tau:g}/{k}": float(v) for k, v in stats.items()})
    if _enabled(task.boxes, has_boxes, "boxes"):
        metrics.update({f"box/{k}": v for k, v in evaluate_boxes(gt, results).items()})
    has_3d = bool(gt["annotations"]) and all("keypoints_3d" in a for a in gt["annotations"])
    if _enabled(task.geometric_consistency, has_3d and _has_keypoints(results, 2), "geometric_consistency"):
        consistency = geometric_consistency(
            gt,
            results,
            tau=1.0,
            position_from_keypoint_index=kp,
            bin_width=float(task.consistency_bin_width),
            near_field=tuple(task.near_field),
        )
        metrics.update({f"consistency/{k}": v for k, v in consistency.metrics.items()})
        tracker.log_figure(plot_geometric_consistency(consistency), "geometric_consistency.png")
        tracker.log_dict(
            {
                "bin_centres": consistency.bin_centres.tolist(),
                "count": consistency.bin_count.tolist(),
                "predicted_median": consistency.predicted_median.tolist(),
                "reference_median": consistency.reference_median.tolist(),
            },
            "geometric_consistency_curves.json",
        )
    if task.submission is not None:
        zip_path = export_submission(
            results, task.submission, score_threshold=float(threshold), position_from_keypoint_index=kp, gt=gt
        )
        tracker.log_artifact(zip_path)
        log.info("submission written to %s", zip_path)
    metrics_path = write_json(out_dir / "metrics.json", metrics, indent=1)
    tracker.log_artifact(metrics_path)
    tracker.log_params({"evaluate.predictions_file": source, "evaluate.num_predictions": len(results)})
    table = metrics_table(rows, REPORTED_KEYS)
    extra = [
        f"{name}: " + ", ".join(f"{k.split('/', 1)[1]} {v:.4f}" for k, v in metrics.items() if k.startswith(prefix))
        for name, prefix in (("box AP", "box/"), ("geometric consistency", "consistency/"))
        if any(k.startswith(prefix) for k in metrics)
    ]
    print("\n".join([f"evaluation of {source}", table, *extra]))
    return metrics
