"""What an experiment leaves behind: MLflow artifacts, the submission zips and the sweep's result file."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from synloc_exp.data.dataset import SynLocDataset
from synloc_exp.data.sources import open_split, split_annotation_path
from synloc_exp.evaluation import (
    Evaluation,
    export_submission,
    match_locsim,
    plot_geometric_consistency,
    submission_server,
)
from synloc_exp.evaluation.inputs import load_gt
from synloc_exp.io import read_json, write_json
from synloc_exp.reporting.figures import keypoint_figure, pr_curve_figure, strategy_comparison

log = logging.getLogger(__name__)


def pr_curve(gt_path: Path, results: list[dict], tau: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(recall, precision, score) along the score order, from the metric's own matching at LocSim 0.5."""
    gt = load_gt(gt_path)
    matched_results, _ = match_locsim(gt, results, tau=tau, locsim_threshold=0.5)
    num_gt = len(gt.data["annotations"])
    scores = np.array([r["score"] for r in results], dtype=np.float64)
    hit = np.zeros(len(results), dtype=bool)
    hit[matched_results] = True
    order = np.argsort(-scores, kind="stable")
    true_positives = np.cumsum(hit[order])
    recall = true_positives / max(num_gt, 1)
    precision = true_positives / np.arange(1, len(order) + 1)
    return recall, precision, scores[order]


def pick_frames(dataset, count: int) -> list[dict]:
    """The ``count`` frames with the most people (the busiest far touchlines), decoded."""
    if count <= 0 or not len(dataset):
        return []
    crowd = np.array([len(dataset.annotations(i)) for i in range(len(dataset))])
    return [dataset[int(i)] for i in np.argsort(-crowd, kind="stable")[:count]]


def log_experiment(
    cfg: DictConfig,
    tracker,
    root: Path,
    predictions: Mapping[str, Path],
    evaluation: Evaluation,
    stages: list[dict],
    out_dir: Path,
    unscored: Sequence[str] = (),
) -> None:
    """Artifacts of one experiment, plus ``result.json`` in the job folder for the sweep summary.

    Submission zips are written for ``task.submit_splits`` and for every split without ground truth
    (``unscored``: localized, never scored; the log and the summary name the server that scores it)."""
    task = cfg.task
    threshold = evaluation.threshold
    for path in predictions.values():
        tracker.log_artifact(path, "predictions")
    submissions = {}
    for split in dict.fromkeys([*task.submit_splits, *unscored]):
        if split in predictions:
            path = export_submission(
                read_json(predictions[split]), out_dir / f"submission_{split}.zip", score_threshold=threshold
            )
            tracker.log_artifact(path, "submission")
            submissions[split] = {"zip": str(path), "server": submission_server(split), "scored": split not in unscored}
            if split in unscored:
                log.info(
                    "%s has no ground truth: not scored; submit %s to %s",
                    split,
                    path,
                    submission_server(split) or "the benchmark's evaluation server",
                )
    curves = {
        split: pr_curve(split_annotation_path(cfg, root, split), read_json(path))
        for split, path in predictions.items()
        if split not in unscored
    }
    tracker.log_figure(pr_curve_figure(curves, threshold), "pr_curve.png")
    for split, consistency in evaluation.consistency.items():
        tracker.log_figure(plot_geometric_consistency(consistency), f"geometric_consistency_{split}.png")
    split = task.consistency_splits[0] if task.consistency_splits else task.splits[-1]
    frames = pick_frames(open_split(cfg, split, root), task.qualitative_frames)
    results = read_json(predictions[split])
    if frames:
        tracker.log_figure(
            strategy_comparison(frames, {task.experiment: results}, threshold), f"far_touchline_{split}.png"
        )
        if cfg.pipeline.position == "keypoint":
            tracker.log_figure(keypoint_figure(frames, results, threshold), f"keypoints_{split}.png")
    write_json(out_dir / "stages.json", stages, indent=1)
    tracker.log_artifact(out_dir / "stages.json")
    tracker.log_artifact(out_dir / "metrics.json")
    write_json(
        out_dir / "result.json",
        {
            "experiment": task.experiment,
            "overrides": job_overrides(),
            "metrics": evaluation.metrics,
            "threshold": threshold,
            "unscored": list(unscored),
            "stages": stages,
            "outputs": {
                "root": str(root),
                "split": split,
                "predictions": {k: str(v) for k, v in predictions.items()},
                "threshold": threshold,
                "data": {"name": cfg.data.name},
                "frames": task.qualitative_frames,
                "submissions": submissions,
            },
        },
        indent=1,
    )


def job_overrides() -> list[str]:
    """The command-line (and sweep) overrides of this Hydra job; empty outside Hydra."""
    from hydra.core.hydra_config import HydraConfig

    return list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []


def comparison_figure(outputs: Mapping[str, Mapping]):
    """Figure 3 across experiments from their result files (None when there is nothing to compare)."""
    if not outputs:
        return None
    first = next(iter(outputs.values()))
    split = first["split"]
    dataset = SynLocDataset(first["root"], split)
    frames = pick_frames(dataset, first["frames"])
    if not frames:
        return None
    results = {
        name: read_json(out["predictions"][split]) for name, out in outputs.items() if split in out["predictions"]
    }
    return strategy_comparison(frames, results, first["threshold"])
