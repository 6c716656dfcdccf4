"""The pose training stage: ``train_pose(cfg, out_dir, tracker) -> checkpoint`` and its evaluation.

Hydra wiring only: the ``pose`` config group holds ``net``, ``module`` and ``data`` nodes (``_target_``) and
Trainer overrides; the library classes know nothing about it. Training resumes from
``out_dir/checkpoints/last.ckpt`` when present; checkpoints are written atomically, so an interrupted run
never leaves a truncated ``last.ckpt`` behind.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.utils import instantiate
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO
from omegaconf import DictConfig, OmegaConf

from synloc_exp.io import atomic_path
from synloc_exp.pose.data import PoseDataModule
from synloc_exp.pose.module import PoseModule

log = logging.getLogger(__name__)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning checkpoints written to a temporary file and renamed into place."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | os.PathLike, storage_options=None) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            torch.save(checkpoint, tmp)


@contextlib.contextmanager
def torch_threads(num_threads: int | None) -> Iterator[None]:
    """Run the block with ``num_threads`` intra-op threads (None: leave torch's setting).

    On a small machine shared with other work, one thread per training process is far faster than two:
    measured on the 2-core demo machine under load, RTMPose-t 64x96 trained at ~110 crops/s with one thread
    and ~8-15 crops/s with two (the threads wait on each other whenever one is descheduled).
    """
    if num_threads is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(int(num_threads))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _pose_cfg(cfg: DictConfig) -> DictConfig:
    if "pose" not in cfg:
        raise ValueError("config has no 'pose' node: add `pose: default` to the defaults")
    return cfg.pose


def build_module(cfg: DictConfig) -> PoseModule:
    """The PoseModule of ``cfg.pose`` (with local mmpose initial weights when ``pose.init_checkpoint``)."""
    pose = _pose_cfg(cfg)
    net = instantiate(pose.net, _convert_="all")
    if pose.get("init_checkpoint"):
        from synloc_exp.models.convert_mmpose import load_mmpose_weights

        src_size = pose.get("init_input_size")
        load_mmpose_weights(net, pose.init_checkpoint, src_input_size=tuple(src_size) if src_size else None)
    return instantiate(pose.module, net=net, _convert_="all")


def build_datamodule(cfg: DictConfig, root: Path, split: str | None = None) -> PoseDataModule:
    """The PoseDataModule of ``cfg.pose.data`` on ``root``; the pixel scale is read from ``split``'s frames."""
    from synloc_exp.data.sources import resolve_scale

    data = _pose_cfg(cfg).data
    images_root = cfg.data.get("images_root")
    split = split or data.train_split or data.val_split
    scale = resolve_scale(Path(root), split, cfg.data.get("scale", 1.0), images_root)
    return instantiate(
        data,
        root=str(root),
        cache_dir=str(cfg.paths.cache_dir),
        scale=scale,
        images_root=images_root,
        _convert_="all",
    )


def trainer_config(cfg: DictConfig) -> DictConfig:
    """The top-level ``trainer`` node with this stage's ``pose.trainer`` values on top."""
    base = OmegaConf.create(OmegaConf.to_container(cfg.trainer, resolve=True))
    return OmegaConf.merge(base, _pose_cfg(cfg).get("trainer") or {})


def build_trainer(cfg: DictConfig, out_dir: Path, tracker, checkpoint_dir: Path | None = None) -> L.Trainer:
    """cfg.trainer merged with cfg.pose.trainer, logging into the tracker's run, saving to ``checkpoint_dir``."""
    pose = _pose_cfg(cfg)
    trainer_cfg = trainer_config(cfg)
    callbacks = []
    if checkpoint_dir is not None:
        callbacks.append(
            ModelCheckpoint(
                dirpath=checkpoint_dir,
                filename="best",
                monitor=pose.monitor,
                mode=pose.monitor_mode,
                save_last=True,
                enable_version_counter=False,
            )
        )
    logger = tracker.lightning_logger() if tracker is not None else None
    return instantiate(
        trainer_cfg,
        default_root_dir=str(out_dir),
        logger=logger if logger is not None else False,
        callbacks=callbacks,
        plugins=[AtomicCheckpointIO()],
        enable_checkpointing=checkpoint_dir is not None,
    )


def train_pose(cfg: DictConfig, out_dir: Path, tracker) -> Path:
    """Train the pose model on ``cfg.pose.data.train_split``; returns the best checkpoint (else the last).

    Resumes from ``out_dir/checkpoints/last.ckpt`` when it exists (a finished run returns at once).
    """
    from synloc_exp.data.sources import data_root

    pose = _pose_cfg(cfg)
    out_dir = Path(out_dir)
    checkpoint_dir = out_dir / "checkpoints"
    root = data_root(cfg, [s for s in (pose.data.train_split, pose.data.val_split) if s])
    datamodule = build_datamodule(cfg, root)
    module = build_module(cfg)
    trainer = build_trainer(cfg, out_dir, tracker, checkpoint_dir)
    last = checkpoint_dir / "last.ckpt"
    resume = last if last.is_file() else None
    if resume:
        log.info("resuming pose training from %s", resume)
    t0 = time.perf_counter()
    with torch_threads(pose.get("num_threads")):
        trainer.fit(module, datamodule=datamodule, ckpt_path=str(resume) if resume else None)
    wall = time.perf_counter() - t0
    if tracker is not None:
        tracker.log_metrics({"pose/train_wall_s": wall})
    best = checkpoint_dir / "best.ckpt"
    return best if best.is_file() else last


def evaluate_pose(cfg: DictConfig, checkpoint: Path, split: str, tracker=None) -> dict[str, float]:
    """Metrics of a trained checkpoint on ``split`` with ground-truth boxes (``<split>/...`` keys)."""
    from synloc_exp.data.sources import data_root

    root = data_root(cfg, [split])
    datamodule = build_datamodule(cfg, root, split)
    datamodule.splits["test"] = split
    module = build_module(cfg)
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)["state_dict"]
    module.load_state_dict(state)
    trainer_cfg = trainer_config(cfg)
    trainer = instantiate(
        trainer_cfg, logger=False, callbacks=[], enable_checkpointing=False, default_root_dir=str(checkpoint.parent)
    )
    with torch_threads(_pose_cfg(cfg).get("num_threads")):
        results = trainer.test(module, datamodule=datamodule, verbose=False)[0]
    metrics = {f"{split}/{k.removeprefix('test/')}": float(v) for k, v in results.items()}
    if tracker is not None:
        tracker.log_metrics(metrics)
    return metrics
