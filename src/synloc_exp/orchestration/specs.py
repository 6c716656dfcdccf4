"""Every stage key in one place: exactly the config (plus the data fingerprints) each cached stage depends on,
and which splits and models a config needs.

A stage's key is the hash of its spec (:class:`~synloc_exp.orchestration.stages.StageCache`), so what a spec
leaves out cannot change the stage's result: inference and throughput settings for the training stages,
runtime settings for the localizer.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from omegaconf import DictConfig, OmegaConf

from synloc_exp.orchestration.stages import StageResult

# Dotted keys of the detector and pose nodes that do not change the trained weights: inference settings and
# data-loader throughput knobs. ``epochs_by_domain`` is seen through the resolved ``epochs``.
NOT_TRAINING = ("inference", "data.num_workers", "data.val_batch_size", "epochs_by_domain")
# Pipeline keys that change how fast results come, not what they are.
RUNTIME_ONLY = ("num_workers", "device", "frames_per_batch", "detector_batch_size", "pose_batch_size")


def plain(node) -> Any:
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node


def without(node: Mapping, keys) -> dict:
    """A plain copy of ``node`` without the given dotted keys."""
    out = plain(node)
    for key in keys:
        *parents, leaf = key.split(".")
        target = out
        for parent in parents:
            target = target.get(parent) if isinstance(target, dict) else None
        if isinstance(target, dict):
            target.pop(leaf, None)
    return out


def training_splits(node) -> list[str]:
    """The splits a model node (``cfg.detector``, ``cfg.pose``) trains and validates on."""
    data = node.get("data") or {}
    splits = [data.get("train_split", "train"), data.get("val_split", "val")]
    return [s for s in splits if s]


def needs_detector(cfg: DictConfig) -> bool:
    return cfg.tiling.strategy != "gt"


def needs_pose(cfg: DictConfig) -> bool:
    return cfg.pipeline.position == "keypoint"


def required_splits(cfg: DictConfig) -> list[str]:
    """The splits a task reads (``task.splits`` of an experiment, ``task.split`` of one-split tasks) and the
    training splits of the models it needs."""
    splits = list(cfg.task.splits) if "splits" in cfg.task else [cfg.task.split]
    for node, needed in ((cfg.detector, needs_detector(cfg)), (cfg.pose, needs_pose(cfg))):
        if needed:
            splits += training_splits(node)
    return list(dict.fromkeys(splits))


def model_spec(cfg: DictConfig, model: str, fingerprints: Mapping[str, str]) -> dict:
    """The training stage of ``model`` (``detector`` or ``pose``)."""
    node = without(cfg[model], NOT_TRAINING)
    spec = {
        model: node,
        "seed": cfg.seed,
        "precision": cfg.trainer.precision,
        "data": {split: fingerprints[split] for split in training_splits(cfg[model])},
    }
    if model == "detector" and node.get("train_domain") == "sahi_crops":
        spec["grid"] = plain(cfg.grid)
    return spec


def detect_spec(cfg: DictConfig, split: str, fingerprint: str, detector: StageResult | None) -> dict:
    return {
        "split": split,
        "data": fingerprint,
        "tiling": plain(cfg.tiling),
        "detector": detector.key if detector else None,
        "detector_input_size": cfg.detector.input_size if detector else None,
        "detector_inference": plain(cfg.detector.get("inference")) if detector else None,
    }


def localize_spec(
    cfg: DictConfig, split: str, fingerprint: str, detections: StageResult, pose: StageResult | None
) -> dict:
    return {
        "split": split,
        "data": fingerprint,
        "detections": detections.key,
        "pipeline": without(cfg.pipeline, RUNTIME_ONLY),
        "pose": pose.key if pose else None,
        "pose_inference": plain(cfg.pose.get("inference")) if pose else None,
    }
