"""Every stage key in one place: exactly the config (plus the data fingerprints) each cached stage depends on,
and which splits and models a config needs.

A stage's key is the hash of its spec (:class:`~synloc_exp.orchestration.stages.StageCache`), so what a spec
leaves out cannot change the stage's result: inference and throughput settings for the training stages,
runtime settings for the localizer.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from synloc_exp.data.sources import data_root
from synloc_exp.io import sha256_file
from synloc_exp.machine import cpu_kernels
from synloc_exp.orchestration.stages import StageResult
from synloc_exp.training.trainer import trainer_config

# A stage's key is everything it reads, resolved, minus the keys listed here: settings that cannot change its
# result (labels, devices, data-loader workers, inference batch sizes, logging). Anything else, a leaf added
# on the command line included (`+trainer.limit_train_batches=1`), changes the key.
NOT_RESULT = {
    # the model node of a training stage (`detector`, `pose`): inference settings (read by detect /
    # localize instead), throughput knobs (the pose crop cache is the same for any ``cache_workers``), the preset's
    # label; ``epochs_by_domain`` is seen through ``epochs``
    "model": ("name", "inference", "data.num_workers", "data.cache_workers", "data.val_batch_size", "epochs_by_domain"),
    # the effective Trainer node of a training stage (top-level `trainer` with the model's overrides on top)
    "trainer": ("accelerator", "log_every_n_steps", "enable_model_summary", "enable_progress_bar"),
    # the `pipeline` node of the localize stage: how fast results come, not what they are
    "pipeline": ("num_workers", "device", "frames_per_batch", "detector_batch_size", "pose_batch_size"),
}
# What the stages read of the `data` node besides the split files (whose content is in their fingerprints):
# the pixel scale the frames are read at.
DATA_READING = ("scale",)
# Bumped when a stage's outputs change meaning (or its code computes another result from the same config), so
# every cached stage of that name is rebuilt. 2: BatchNorm as mmpose / mmdet build it, and the RTMDet network;
# localize 2: predictions in the annotation files' pixels (they were the frames'); train_detector 3: an anchor
# claimed by two boxes stays a positive of the one it overlaps most (the assigner's ultralytics rule);
# train_detector 4, train_pose 3: the stage keeps a weights-only export (weights.pt) and training.json, its
# resume checkpoints only while unfinished; detect 2, localize 3: both networks run with their BatchNorms folded
# into the convolutions (float rounding), the SAHI arm's full-frame pass in the windows' forward passes. Every key
# also holds the CPU kernels the process computes with (synloc_exp.machine.cpu_kernels).
STAGE_FORMAT = {"train_detector": 4, "train_pose": 3, "detect": 2, "localize": 3}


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
    """Every split a task reads, in order: its own (``task.splits``, ``task.split``, ``task.evaluate_splits``,
    the threshold split of ``task.val_predictions``) and the training splits of the models it trains or needs."""
    task = cfg.task
    splits: list[str] = []
    for key in ("splits", "split", "evaluate_splits"):
        value = task.get(key)
        splits += [value] if isinstance(value, str) else list(value or [])
    if task.get("val_predictions") is not None:
        splits.append(task.threshold_split)
    models = {"train_detector": ["detector"], "train_pose": ["pose"]}.get(task.name, [])
    if task.name == "experiment" or (
        task.name == "localize" and not (task.detector_checkpoint and task.pose_checkpoint)
    ):
        models = [m for m, needed in (("detector", needs_detector(cfg)), ("pose", needs_pose(cfg))) if needed]
    for model in models:
        splits += training_splits(cfg[model])
    return list(dict.fromkeys(splits))


def prepare_data(cfg: DictConfig) -> Path | None:
    """Generate (synthetic) or check (released data) every split the task will read, before any work; None
    for tasks that read no configured data (``convert_scenes``, ``evaluate`` with ``task.gt``)."""
    if task_reads_no_data(cfg):
        return None
    return data_root(cfg, required_splits(cfg))


def task_reads_no_data(cfg: DictConfig) -> bool:
    task = cfg.task
    if "data" not in cfg:  # a config built by hand (a notebook, a test) that names no data
        return True
    return task.name in ("convert_scenes", "fetch_weights", "prepare_data") or (
        task.name == "evaluate" and task.get("gt") is not None
    )


def _data(cfg: DictConfig) -> dict:
    return {key: plain(cfg.data[key]) for key in DATA_READING if key in cfg.data}


def _detector_data(node: dict) -> None:
    """Drop from the detector node the data settings its training does not read: ``pixels`` when "cache" (the
    default; "frames" leaves ``jpeg_quality`` unread instead), the zoom when off or the domain is not ``full``.
    They came after the keys, and so every key of a config that leaves them at their defaults stayed as it was."""
    data = node.get("data")
    if not isinstance(data, dict):
        return
    frames = data.get("pixels", "cache") != "cache"
    data.pop("jpeg_quality" if frames else "pixels", None)
    zoom = data.get("zoom_prob", 0.0)
    if not (isinstance(zoom, int | float) and zoom > 0 and node.get("train_domain") == "full"):
        data.pop("zoom_prob", None)
        data.pop("zoom_range", None)


def model_spec(cfg: DictConfig, model: str, fingerprints: Mapping[str, str]) -> dict:
    """The training stage of ``model`` (``detector`` or ``pose``): its node, the Trainer it runs under, the data
    settings and fingerprints, the seed, and the SAHI grid when the detector trains on crops."""
    node = without(cfg[model], NOT_RESULT["model"])
    node.pop("trainer", None)
    if model == "detector":
        _detector_data(node)
    start = node.get("init_checkpoint")
    if start is not None and Path(str(start)).is_file():
        # The starting weights count by content: a moved checkout keeps the key, another file changes it. (A
        # missing file fails in validation, before any key is needed.)
        node["init_checkpoint"] = {"sha256": sha256_file(str(start))}
    trainer = plain(trainer_config(cfg, cfg[model]))
    spec = {
        "format": STAGE_FORMAT[f"train_{model}"],
        model: node,
        "trainer": {k: v for k, v in trainer.items() if k not in NOT_RESULT["trainer"]},
        "seed": cfg.seed,
        "cpu_kernels": cpu_kernels(),
        "data_settings": _data(cfg),
        "data": {split: fingerprints[split] for split in training_splits(cfg[model])},
    }
    if model == "detector" and node.get("train_domain") == "sahi_crops":
        spec["grid"] = plain(cfg.grid)
    return spec


def detect_spec(cfg: DictConfig, split: str, fingerprint: str, detector: StageResult | None) -> dict:
    return {
        "format": STAGE_FORMAT["detect"],
        "cpu_kernels": cpu_kernels(),
        "split": split,
        "data": fingerprint,
        "data_settings": _data(cfg),
        "tiling": plain(cfg.tiling),
        "detector": detector.key if detector else None,
        "detector_input_size": cfg.detector.input_size if detector else None,
        "detector_inference": plain(cfg.detector.get("inference")) if detector else None,
        # Half-precision inference on a GPU gives other boxes (no effect on the CPU, where it is off).
        "autocast": bool(cfg.pipeline.get("autocast", False)) if detector else None,
    }


def localize_spec(
    cfg: DictConfig, split: str, fingerprint: str, detections: StageResult, pose: StageResult | None
) -> dict:
    return {
        "format": STAGE_FORMAT["localize"],
        "cpu_kernels": cpu_kernels(),
        "split": split,
        "data": fingerprint,
        "data_settings": _data(cfg),
        "detections": detections.key,
        "pipeline": without(cfg.pipeline, NOT_RESULT["pipeline"]),
        "pose": pose.key if pose else None,
        "pose_inference": plain(cfg.pose.get("inference")) if pose else None,
    }
