"""One experiment end to end, as cached stages: data -> detector -> pose model -> detect -> localize ->
evaluate -> report.

Each stage is keyed by its spec (:mod:`~synloc_exp.orchestration.specs`), so the arms of the ablation share
what they have in common: `make ablations` trains the full-image detector, the SAHI-crop detector and the
pose model once each, and a finished experiment reruns in seconds.

Under DDP (``trainer=ddp``) every rank runs the experiment; the ranks other than 0 take part in its trainings
only, and rank 0 alone records, detects, localizes and evaluates.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Mapping
from pathlib import Path

from filelock import FileLock
from omegaconf import DictConfig

from synloc_exp.data.sources import (
    data_root,
    open_split,
    split_annotation_path,
    split_fingerprint,
    split_has_ground_truth,
)
from synloc_exp.evaluation import Evaluation, evaluate
from synloc_exp.inference.checkpoints import export_weights, exported_training
from synloc_exp.io import atomic_path, read_json, write_json
from synloc_exp.orchestration.models import build_localizer, train_model
from synloc_exp.orchestration.specs import (
    detect_spec,
    localize_spec,
    model_spec,
    needs_detector,
    needs_pose,
    required_splits,
    training_splits,
)
from synloc_exp.orchestration.stages import StageCache, StageResult, is_global_zero
from synloc_exp.orchestration.tracking import DESCRIPTION_TAG
from synloc_exp.orchestration.validation import ConfigError
from synloc_exp.reporting.experiment_report import log_experiment
from synloc_exp.training.trainer import CHECKPOINT_DIR, OUTCOME, outcome_metrics, torch_threads

log = logging.getLogger(__name__)


def split_datasets(cfg: DictConfig, root: Path, fingerprints: Mapping[str, str]) -> list[dict[str, str]]:
    """The splits of ``fingerprints`` as a run's MLflow dataset inputs (the runs table's Dataset column):
    ``<data.name>/<split>``, the fingerprint as in the ``data_fingerprint.<split>`` tags, the annotation file,
    the split as context."""
    return [
        {
            "name": f"{cfg.data.name}/{split}",
            "digest": fingerprint[:16],
            "source": str(split_annotation_path(cfg, root, split)),
            "context": split,
        }
        for split, fingerprint in fingerprints.items()
    ]


# What a training stage keeps for inference: the served weights alone (export_weights).
EXPORT = "weights.pt"


def model_stage(cfg: DictConfig, model: str, cache: StageCache, tracker, fingerprints) -> StageResult:
    """The trained ``model`` (``detector`` or ``pose``), trained in a child run of the experiment that first
    needs it and reused from the cache after.

    The finished stage keeps ``weights.pt`` (the weights it serves, the EMA where the module kept one, without
    optimizer state: :func:`~synloc_exp.inference.checkpoints.export_weights`), ``training.json`` (how the
    training ended: horizon, early stopping or budget) and ``run.json``. Its resume checkpoints
    (``checkpoints/last.ckpt``, ``best.ckpt``) exist only while it is unfinished: they are deleted once the
    manifest has registered the export with its checksum. Rebuilt after a damaged manifest or run record, the
    stage reuses an export that loads (one is written only when its training has finished); a damaged export
    is trained again, resuming from ``last.ckpt`` while that remains."""
    name = f"train_{model}"
    spec = model_spec(cfg, model, fingerprints)

    def build(folder: Path):
        export = folder / EXPORT
        with tracker.child(name, tags={"stage": name, "stage_key": folder.name}) as child:
            splits = training_splits(cfg[model])
            child.log_datasets(split_datasets(cfg, data_root(cfg, splits), {s: fingerprints[s] for s in splits}))
            outcome = exported_training(export)
            if outcome is None:
                checkpoint = Path(train_model(cfg, model, folder, child))
                if not is_global_zero():
                    return {}, {}  # this rank took part in the training; rank 0 keeps its result
                outcome = read_json(folder / OUTCOME)
                export_weights(checkpoint, export, outcome)
            else:
                log.info("%s: %s holds the finished training's weights: not training again", name, export)
                write_json(folder / OUTCOME, outcome, indent=1)
                child.set_tags({f"{model}.stop_reason": outcome["stop_reason"]})
                child.log_metrics(outcome_metrics(model, outcome))
            child.log_artifact(export, "checkpoints")
            write_json(folder / "run.json", {"run_id": child.run_id})
        outputs = {"checkpoint": export, "training": folder / OUTCOME, "run": folder / "run.json"}
        return outputs, outcome_metrics(model, outcome)

    # Every DDP rank of this run trains (the output folder names the run on all of them).
    result = cache.get_or_build(name, spec, build, job=str(cfg.paths.output_dir))
    if is_global_zero():
        discard_resume_checkpoints(cache, name, spec)
    return result


def discard_resume_checkpoints(cache: StageCache, name: str, spec: Mapping) -> None:
    """Delete a training stage's ``checkpoints/`` once the stage is finished: under the stage's lock (as
    :meth:`StageCache.get_or_build` takes it, so a forced rebuild in another process keeps its own), only
    while its manifest lists the export with a matching checksum. Also clears what a process killed between
    the manifest and this deletion left."""
    folder = cache.stage_dir(name, spec)
    checkpoints = folder / CHECKPOINT_DIR
    if not checkpoints.is_dir():
        return
    with FileLock(str(folder) + ".lock"):
        if cache.lookup(name, spec, repair=False) is not None:
            log.info("stage %s/%s is finished: deleting its resume checkpoints %s", name, folder.name, checkpoints)
            shutil.rmtree(checkpoints)


def model_stages(cfg: DictConfig, cache: StageCache, tracker, fingerprints):
    """``(detector, pose)`` stages, None where the config needs no such model."""
    detector = model_stage(cfg, "detector", cache, tracker, fingerprints) if needs_detector(cfg) else None
    pose = model_stage(cfg, "pose", cache, tracker, fingerprints) if needs_pose(cfg) else None
    return detector, pose


def detect_stage(
    cfg, cache: StageCache, split: str, root: Path, fingerprint: str, detector: StageResult | None
) -> StageResult:
    def build(folder: Path):
        localizer = build_localizer(cfg, detector["checkpoint"] if detector else None)
        # At the detector's thread count, as it trained (part of its key): the same boxes on any core count.
        with torch_threads(cfg.detector.get("num_threads") if detector else None):
            detections = localizer.run_detection(open_split(cfg, split, root))
        out = write_json(folder / f"detections_{split}.json", detections)
        return {"detections": out}, localizer.stats.detection_summary()

    return cache.get_or_build("detect", detect_spec(cfg, split, fingerprint, detector), build)


def localize_stage(
    cfg, cache: StageCache, split: str, root: Path, fingerprint: str, detections: StageResult, pose: StageResult | None
) -> StageResult:
    def build(folder: Path):
        localizer = build_localizer(cfg, None, pose["checkpoint"] if pose else None)
        with torch_threads(cfg.pose.get("num_threads") if pose else None):
            results = localizer.run_localization(open_split(cfg, split, root), read_json(detections["detections"]))
        out = write_json(folder / f"predictions_{split}.json", results)
        return {"predictions": out}, localizer.stats.localization_summary()

    return cache.get_or_build("localize", localize_spec(cfg, split, fingerprint, detections, pose), build)


def evaluate_experiment(cfg: DictConfig, root: Path, predictions: Mapping[str, Path]) -> Evaluation:
    """Every given split's metrics at the threshold chosen on ``task.threshold_split`` (best F1 at tau 1):
    LocSim at tau 1 and 5, the box-bottom surrogate's, box AP where a detector ran, the geometric consistency
    on ``task.consistency_splits`` where the pose model placed the athletes. ``predictions`` holds the splits
    with ground truth only; their pixels are the annotation files' (see ``Localizer.run_localization``)."""
    task = cfg.task
    return evaluate(
        {split: split_annotation_path(cfg, root, split) for split in predictions},
        predictions,
        threshold_split=task.threshold_split,
        taus=(1.0, 5.0),
        boxes=needs_detector(cfg),
        box_area_reference_width=task.get("box_area_reference_width"),
        bbox_surrogate="auto",
        consistency="auto" if needs_pose(cfg) else False,
        consistency_splits=list(task.consistency_splits),
    )


def copy_predictions(stages: Mapping[str, StageResult], out_dir: Path) -> dict[str, Path]:
    """The cached predictions copied (atomically) into the run folder, where ``task=evaluate`` can read them."""
    copies = {}
    for split, stage in stages.items():
        copies[split] = out_dir / f"predictions_{split}.json"
        with atomic_path(copies[split]) as tmp:
            shutil.copyfile(stage["predictions"], tmp)
    return copies


def unscored_splits(cfg: DictConfig, root: Path) -> list[str]:
    """The experiment's splits published without ground truth (the challenge): localized and exported as
    submissions, never scored. Fails before any work when a split that must be scored has none: the
    threshold split, or one a model trains or validates on."""
    exp = cfg.task
    unscored = [split for split in exp.splits if not split_has_ground_truth(cfg, root, split)]
    # The training split's own file is checked by the training (reading it here would parse it twice).
    must = {exp.threshold_split: "task.threshold_split"}
    for model, needed in (("detector", needs_detector(cfg)), ("pose", needs_pose(cfg))):
        if needed:
            must.update({split: f"{model}.data (trains or validates on it)" for split in training_splits(cfg[model])})
    problems = [
        f"{key}: split {split!r} has no ground truth ({split_annotation_path(cfg, root, split)} has no "
        "'annotations' field); expected a split with ground truth"
        for split, key in must.items()
        if split in unscored
    ]
    if problems:
        raise ConfigError(problems)
    return unscored


def run_experiment(cfg: DictConfig, tracker) -> dict[str, float]:
    """``+experiment=NAME``: the whole experiment; returns its metrics (also logged by the runner)."""
    exp = cfg.task
    cache = StageCache(Path(cfg.paths.cache_dir) / "stages", force=cfg.get("force"))
    root = data_root(cfg, required_splits(cfg))
    unscored = unscored_splits(cfg, root)
    fingerprints = {split: split_fingerprint(cfg, split, root) for split in required_splits(cfg)}
    tracker.log_datasets(split_datasets(cfg, root, fingerprints))
    if exp.get("description"):
        tracker.set_tags({DESCRIPTION_TAG: exp.description})
    tracker.set_tags(
        {
            "experiment": exp.experiment,
            "data_root": str(root),
            **{f"data_fingerprint.{s}": fp[:16] for s, fp in fingerprints.items()},
        }
    )
    detector, pose = model_stages(cfg, cache, tracker, fingerprints)
    if not is_global_zero():
        return {}
    localized, throughput = {}, {}
    for split in exp.splits:
        detections = detect_stage(cfg, cache, split, root, fingerprints[split], detector)
        localized[split] = localize_stage(cfg, cache, split, root, fingerprints[split], detections, pose)
        throughput.update({f"{split}/detect_{k}": v for k, v in detections.metrics.items()})
        throughput.update({f"{split}/localize_{k}": v for k, v in localized[split].metrics.items()})
    out_dir = Path(cfg.paths.output_dir)
    predictions = copy_predictions(localized, out_dir)
    evaluation = evaluate_experiment(cfg, root, {s: p for s, p in predictions.items() if s not in unscored})
    write_json(out_dir / "metrics.json", evaluation.metrics, indent=1)
    evaluation.metrics.update(throughput)
    stages = [
        {
            "experiment": exp.experiment,
            "stage": s.name,
            "key": s.key,
            "cached": s.cached,
            "wall_s": s.wall_s,
            "peak_rss_mb": s.peak_rss_mb,
        }
        for s in cache.results
    ]
    tracker.set_tags({f"stage.{s['stage']}": s["key"] for s in stages})
    # Training runs are children of the experiment that built them; later experiments point to them.
    tracker.set_tags(
        {f"stage.{s.name}.run_id": read_json(s["run"])["run_id"] for s in cache.results if "run" in s.outputs}
    )
    log_experiment(cfg, tracker, root, predictions, evaluation, stages, out_dir, unscored)
    return evaluation.metrics | {"threshold": evaluation.threshold}
