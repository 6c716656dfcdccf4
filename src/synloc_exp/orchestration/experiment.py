"""One experiment end to end, as cached stages: data -> detector -> pose model -> localize -> evaluate.

Each stage is keyed by exactly the config it depends on (plus the data fingerprints), so the arms of
the ablation share what they have in common: `make ablations` trains the full-image detector, the
SAHI-crop detector and the pose model once each, and a finished experiment reruns in seconds.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from synloc_exp.data.sources import data_root, open_split, split_fingerprint
from synloc_exp.io import read_json, write_json
from synloc_exp.stages import StageCache, StageResult

log = logging.getLogger(__name__)

BOX_METRIC_NAMES = {
    "AP": "box_AP",
    "AP50": "box_AP50",
    "AP75": "box_AP75",
    "APs": "box_AP_S",
    "APm": "box_AP_M",
    "APl": "box_AP_L",
    "AR1": "box_AR1",
    "AR10": "box_AR10",
    "AR100": "box_AR100",
    "ARs": "box_AR_S",
    "ARm": "box_AR_M",
    "ARl": "box_AR_L",
}
# Dotted keys of the detector and pose nodes that do not change the trained weights: inference settings and
# data-loader throughput knobs. Changing them retrains nothing.
# ``epochs_by_domain`` is seen through the resolved ``epochs``.
NOT_TRAINING = ("inference", "data.num_workers", "data.val_batch_size", "epochs_by_domain")
# Pipeline keys that change how fast results come, not what they are.
RUNTIME_ONLY = ("num_workers", "device", "frames_per_batch", "detector_batch_size", "pose_batch_size")


def _plain(node) -> Any:
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node


def _without(node: Mapping, keys) -> dict:
    """A plain copy of ``node`` without the given dotted keys."""
    out = _plain(node)
    for key in keys:
        *parents, leaf = key.split(".")
        target = out
        for parent in parents:
            target = target.get(parent) if isinstance(target, dict) else None
        if isinstance(target, dict):
            target.pop(leaf, None)
    return out


# -- stage specs: exactly what each stage depends on --------------------------------------------------
def detector_spec(cfg: DictConfig, fingerprints: Mapping[str, str]) -> dict:
    detector = _without(cfg.detector, NOT_TRAINING)
    spec = {
        "detector": detector,
        "seed": cfg.seed,
        "precision": cfg.trainer.precision,
        "data": {split: fingerprints[split] for split in _train_splits(cfg.detector)},
    }
    if detector.get("train_domain") == "sahi_crops":
        spec["grid"] = _plain(cfg.grid)
    return spec


def pose_spec(cfg: DictConfig, fingerprints: Mapping[str, str]) -> dict:
    return {
        "pose": _without(cfg.pose, NOT_TRAINING),
        "seed": cfg.seed,
        "precision": cfg.trainer.precision,
        "data": {split: fingerprints[split] for split in _train_splits(cfg.pose)},
    }


def _train_splits(node) -> list[str]:
    data = node.get("data") or {}
    splits = [data.get("train_split", "train"), data.get("val_split", "val")]
    return [s for s in splits if s]


def detect_spec(cfg: DictConfig, split: str, fingerprint: str, detector: StageResult | None) -> dict:
    return {
        "split": split,
        "data": fingerprint,
        "tiling": _plain(cfg.tiling),
        "detector": detector.key if detector else None,
        "detector_input_size": cfg.detector.input_size if detector else None,
        "detector_inference": _plain(cfg.detector.get("inference")) if detector else None,
    }


def localize_spec(
    cfg: DictConfig, split: str, fingerprint: str, detections: StageResult, pose: StageResult | None
) -> dict:
    return {
        "split": split,
        "data": fingerprint,
        "detections": detections.key,
        "pipeline": _without(cfg.pipeline, RUNTIME_ONLY),
        "pose": pose.key if pose else None,
        "pose_inference": _plain(cfg.pose.get("inference")) if pose else None,
    }


# -- stages ------------------------------------------------------------------------------------------
def _training_stage(cache: StageCache, name: str, spec: dict, train_fn, cfg: DictConfig, tracker) -> StageResult:
    def build(folder: Path):
        with tracker.child(name, tags={"stage": name, "stage_key": folder.name}) as child:
            checkpoint = Path(train_fn(cfg, folder, child))
            final = folder / "model.ckpt"
            shutil.copyfile(checkpoint, final)
            child.log_artifact(final, "checkpoints")
            write_json(folder / "run.json", {"run_id": child.run_id})
        return {"checkpoint": final, "run": folder / "run.json"}, {}

    return cache.get_or_build(name, spec, build)


def detector_stage(cfg: DictConfig, cache: StageCache, tracker, fingerprints) -> StageResult:
    from synloc_exp.detector.train import train_detector

    return _training_stage(cache, "train_detector", detector_spec(cfg, fingerprints), train_detector, cfg, tracker)


def pose_stage(cfg: DictConfig, cache: StageCache, tracker, fingerprints) -> StageResult:
    from synloc_exp.pose.train import train_pose

    return _training_stage(cache, "train_pose", pose_spec(cfg, fingerprints), train_pose, cfg, tracker)


def build_localizer(cfg: DictConfig, detector_checkpoint: Path | None = None, pose_checkpoint: Path | None = None):
    from synloc_exp.pipeline import Localizer, TilingSettings

    detector = pose = None
    if detector_checkpoint is not None:
        from synloc_exp.detector.inference import load_detector

        detector = load_detector(detector_checkpoint)
    if pose_checkpoint is not None:
        from synloc_exp.pose.inference import load_pose_net

        pose = load_pose_net(pose_checkpoint)
    p = cfg.pipeline
    return Localizer(
        TilingSettings(**_plain(cfg.tiling)),
        detector=detector,
        pose=pose,
        detector_input_size=cfg.detector.input_size,
        detector_batch_size=p.detector_batch_size,
        detector_nms_iou=cfg.detector.inference.nms_iou_threshold,
        detector_max_detections=cfg.detector.inference.max_detections,
        pose_batch_size=p.pose_batch_size,
        pose_decode=cfg.pose.inference.decode,
        pose_decode_beta=cfg.pose.inference.decode_beta,
        position=p.position,
        score_mode=p.score_mode,
        frames_per_batch=p.frames_per_batch,
        num_workers=p.num_workers,
        device=p.device,
    )


def detect_stage(
    cfg, cache: StageCache, split: str, root: Path, fingerprint: str, detector: StageResult | None
) -> StageResult:
    def build(folder: Path):
        localizer = build_localizer(cfg, detector["checkpoint"] if detector else None)
        detections = localizer.run_detection(open_split(cfg, split, root))
        out = write_json(folder / f"detections_{split}.json", detections)
        return {"detections": out}, localizer.stats.detection_summary()

    return cache.get_or_build("detect", detect_spec(cfg, split, fingerprint, detector), build)


def localize_stage(
    cfg, cache: StageCache, split: str, root: Path, fingerprint: str, detections: StageResult, pose: StageResult | None
) -> StageResult:
    def build(folder: Path):
        localizer = build_localizer(cfg, None, pose["checkpoint"] if pose else None)
        results = localizer.run_localization(open_split(cfg, split, root), read_json(detections["detections"]))
        out = write_json(folder / f"predictions_{split}.json", results)
        return {"predictions": out}, localizer.stats.localization_summary()

    return cache.get_or_build("localize", localize_spec(cfg, split, fingerprint, detections, pose), build)


def needs_detector(cfg: DictConfig) -> bool:
    return cfg.tiling.strategy != "gt"


def needs_pose(cfg: DictConfig) -> bool:
    return cfg.pipeline.position == "keypoint"


def model_stages(cfg: DictConfig, cache: StageCache, tracker, fingerprints):
    detector = detector_stage(cfg, cache, tracker, fingerprints) if needs_detector(cfg) else None
    pose = pose_stage(cfg, cache, tracker, fingerprints) if needs_pose(cfg) else None
    return detector, pose


def required_splits(cfg: DictConfig) -> list[str]:
    """The splits a task reads (``task.splits`` of an experiment, ``task.split`` of one-split tasks) and the
    training splits of the models it needs."""
    splits = list(cfg.task.splits) if "splits" in cfg.task else [cfg.task.split]
    for node, needed in ((cfg.detector, needs_detector(cfg)), (cfg.pose, needs_pose(cfg))):
        if needed:
            splits += _train_splits(node)
    return list(dict.fromkeys(splits))


# -- evaluation --------------------------------------------------------------------------------------
def evaluate_splits(cfg: DictConfig, root: Path, predictions: Mapping[str, Path], out_dir: Path) -> dict:
    """Threshold chosen on ``experiment.threshold_split`` at tau 1, applied unchanged to every split."""
    from synloc_exp.data.format import annotation_path
    from synloc_exp.evaluation import REPORTED_KEYS, evaluate_boxes, evaluate_locsim, geometric_consistency

    exp = cfg.task
    metrics: dict[str, float] = {}
    val = exp.threshold_split
    chosen = evaluate_locsim(annotation_path(root, val), predictions[val], tau=1.0)
    threshold = chosen["score_threshold"]
    consistency = {}
    for split, path in predictions.items():
        gt = annotation_path(root, split)
        results = read_json(path)
        for tau, suffix in ((1.0, ""), (5.0, "_tau5")):
            stats = evaluate_locsim(gt, results, tau=tau, score_threshold=threshold)
            metrics.update({f"{split}/{k}{suffix}": float(stats[k]) for k in REPORTED_KEYS if k in stats})
        if cfg.tiling.strategy != "gt":
            boxes = evaluate_boxes(gt, results, area_scale=box_area_scale(cfg, gt))
            metrics.update(
                {f"{split}/{BOX_METRIC_NAMES[k]}": float(v) for k, v in boxes.items() if k in BOX_METRIC_NAMES}
            )
        if needs_pose(cfg) and split in exp.consistency_splits:
            consistency[split] = geometric_consistency(gt, results, tau=1.0, score_threshold=threshold)
            metrics.update({f"{split}/gc_{k}": float(v) for k, v in consistency[split].metrics.items()})
    write_json(out_dir / "metrics.json", metrics, indent=1)
    return {"metrics": metrics, "threshold": threshold, "consistency": consistency}


def box_area_scale(cfg: DictConfig, gt_path: Path) -> float:
    """COCO's S/M/L ranges scaled to the frame width relative to ``task.box_area_reference_width``."""
    reference = cfg.task.get("box_area_reference_width")
    if not reference:
        return 1.0
    images = read_json(gt_path)["images"]
    return (images[0]["width"] / reference) ** 2 if images else 1.0


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    """``+experiment=NAME``: the whole experiment; returns its metrics (also logged by the runner)."""
    from synloc_exp.experiment_report import log_experiment

    exp = cfg.task
    cache = StageCache(Path(cfg.paths.cache_dir) / "stages", force=cfg.get("force"))
    root = data_root(cfg, required_splits(cfg))
    fingerprints = {split: split_fingerprint(cfg, split, root) for split in required_splits(cfg)}
    tracker.set_tags(
        {
            "experiment": exp.experiment,
            "data_root": str(root),
            **{f"data_fingerprint.{s}": fp[:16] for s, fp in fingerprints.items()},
        }
    )
    detector, pose = model_stages(cfg, cache, tracker, fingerprints)
    predictions, throughput = {}, {}
    for split in exp.splits:
        detections = detect_stage(cfg, cache, split, root, fingerprints[split], detector)
        stage = localize_stage(cfg, cache, split, root, fingerprints[split], detections, pose)
        predictions[split] = stage["predictions"]
        throughput.update({f"{split}/detect_{k}": v for k, v in detections.metrics.items()})
        throughput.update({f"{split}/localize_{k}": v for k, v in stage.metrics.items()})
    out_dir = Path(cfg.paths.output_dir)
    evaluation = evaluate_splits(cfg, root, predictions, out_dir)
    evaluation["metrics"].update(throughput)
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
    log_experiment(cfg, tracker, root, predictions, evaluation, stages, out_dir)
    return evaluation["metrics"] | {"threshold": evaluation["threshold"]}
