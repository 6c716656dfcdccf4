"""``task=evaluate``: score one predictions file, print a table, log metrics, curves and artifacts.

Metric names and the threshold protocol are :func:`synloc_exp.evaluation.evaluate`'s, the experiment's own:
``<split>/map_locsim``, ``<split>/map_locsim_tau5``, ``<split>/box_AP_S``, ``<split>/gc_curve_mae_px`` ...
The threshold is ``task.score_threshold`` when given, else the one in ``task.val_metrics`` (an experiment's or
this task's ``metrics.json``, or a submission's ``metadata.json``), else the best-F1 one at tau 1 on
``task.val_predictions`` (val scored alongside, exactly as the experiment does), else on the split itself.

``task.arms`` (experiments' output folders by arm name, or one sweep folder) judges the claims (``claims``)
instead, on a paired bootstrap of ``bootstrap.split`` exactly as an ablation's summary does
(:func:`~synloc_exp.orchestration.sweep.assess_claims`): the tables are printed and written to ``claims.md``,
the report to ``claims.json``, and ``claim/<id>/diff|lo|hi`` are the run's metrics.
"""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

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
from synloc_exp.evaluation.claims import claim_metrics
from synloc_exp.evaluation.inputs import EvaluationInputError, load_gt, no_ground_truth
from synloc_exp.io import atomic_write, write_json
from synloc_exp.orchestration.sweep import CLAIMS_FILE, assess_claims, bootstrap_settings, collect_results
from synloc_exp.orchestration.validation import ConfigError, config_claims
from synloc_exp.reporting.summary import claims_sections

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


def _arm_folders(arms) -> dict[str, Path]:
    """``task.arms``: a map of arm names to experiments' output folders, or a sweep folder of them."""
    if isinstance(arms, DictConfig):
        arms = OmegaConf.to_container(arms, resolve=True)
    if not (isinstance(arms, str) and arms) and not (
        isinstance(arms, dict) and arms and all(isinstance(p, str) and p for p in arms.values())
    ):
        raise ConfigError(
            [
                "config key 'task.arms': expected a sweep folder, or a map of arm names to experiments' output "
                f"folders ({{A1: runs/a1, B1: runs/b1}}), got {arms!r}"
            ]
        )
    if isinstance(arms, str):
        if not Path(arms).is_dir():
            raise FileNotFoundError(f"task.arms: sweep folder not found: {arms}")
        _, _, outputs = collect_results(Path(arms))
        if not outputs:
            raise EvaluationInputError(f"task.arms: {arms} holds no job folder with a result.json")
        return {name: Path(out["job_dir"]) for name, out in outputs.items()}
    return {str(name): Path(folder) for name, folder in arms.items()}


def run_claims(cfg: DictConfig, tracker) -> dict[str, float]:
    """``task.arms``: the claims' verdicts and the arms' intervals on ``bootstrap.split``, printed and written."""
    split = str(cfg.bootstrap.split)
    gt = Path(cfg.task.gt) if cfg.task.gt is not None else None
    report = assess_claims(_arm_folders(cfg.task.arms), config_claims(cfg), bootstrap_settings(cfg), split, gt)
    out_dir = Path(cfg.paths.output_dir)
    text = "\n\n".join(claims_sections(report)) + "\n"
    with atomic_write(out_dir / "claims.md") as handle:
        handle.write(text)
    for path in (write_json(out_dir / CLAIMS_FILE, report, indent=1), out_dir / "claims.md"):
        tracker.log_artifact(path)
    print(text)
    return claim_metrics(report)


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    task = cfg.task
    if task.get("arms") is not None:
        return run_claims(cfg, tracker)
    if task.predictions is None:
        raise ValueError(
            "task=evaluate needs task.predictions=<results json>, or task.arms=<sweep folder or {arm: run folder}>"
        )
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
