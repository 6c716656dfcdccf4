"""Trainer plumbing shared by the detector and pose training stages.

A stage's config node (``cfg.detector``, ``cfg.pose``) carries its Trainer overrides, checkpoint monitor and an
optional thread count; this module merges them over the top-level ``trainer`` node, builds a Trainer whose
checkpoints are written atomically, and fits resuming from ``last.ckpt``.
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
from lightning.pytorch.callbacks import ModelCheckpoint, OnExceptionCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO
from omegaconf import DictConfig, OmegaConf

from synloc_exp.io import atomic_path

log = logging.getLogger(__name__)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning checkpoints written to a temporary file and renamed into place."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | os.PathLike, storage_options=None) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            torch.save(checkpoint, tmp)


class InterruptCheckpoint(OnExceptionCheckpoint):
    """Saves ``last.ckpt`` when training stops on an exception (Ctrl-C, a crash) and, unlike Lightning's
    ``OnExceptionCheckpoint``, does not delete that file when a later run finishes cleanly."""

    def __init__(self, dirpath: str | os.PathLike) -> None:
        super().__init__(dirpath=dirpath, filename="last")

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        return None


def seed_all(seed: int) -> None:
    """Seed Python, numpy and torch, and tell Lightning (data-loader workers derive their seeds from it).

    Lightning's own ``seed_everything`` would import all of Lightning in tasks that never train.
    """
    import random

    import numpy as np
    import torch

    os.environ["PL_GLOBAL_SEED"] = str(seed)
    os.environ["PL_SEED_WORKERS"] = "1"
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - seeds the legacy global state third-party code uses
    torch.manual_seed(seed)


@contextlib.contextmanager
def torch_threads(num_threads: int | None) -> Iterator[None]:
    """Run the block with ``num_threads`` intra-op threads (None: leave torch's setting).

    On a small machine shared with other work, one thread per training process is far faster than two:
    measured on the 2-core demo machine under load, RTMPose-t 64x96 trained at ~110 crops/s with one thread
    and ~8-15 crops/s with two (the threads wait on each other whenever one is descheduled). On the same
    machine idle, two threads are faster (an epoch of the demo pose recipe: 23 s against 33 s on one). The
    count also changes the float arithmetic, so a recipe's trained model belongs to its thread setting.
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


def trainer_config(cfg: DictConfig, stage: DictConfig) -> DictConfig:
    """The top-level ``trainer`` node with the stage node's ``trainer`` values merged on top (new keys allowed)."""
    base = OmegaConf.create(OmegaConf.to_container(cfg.trainer, resolve=True))
    return OmegaConf.merge(base, OmegaConf.to_container(stage.get("trainer") or {}, resolve=True))


def build_trainer(
    cfg: DictConfig, stage: DictConfig, out_dir: Path, tracker, checkpoint_dir: Path | None = None
) -> L.Trainer:
    """The stage's Trainer logging into the tracker's run; with ``checkpoint_dir``, keeps ``best.ckpt`` by the
    stage's ``monitor`` / ``monitor_mode``, ``last.ckpt`` every epoch and on an interruption."""
    callbacks = []
    if checkpoint_dir is not None:
        callbacks += [
            ModelCheckpoint(
                dirpath=checkpoint_dir,
                filename="best",
                monitor=stage.monitor,
                mode=stage.monitor_mode,
                save_last=True,
                enable_version_counter=False,
            ),
            InterruptCheckpoint(checkpoint_dir),
        ]
    logger = tracker.lightning_logger() if tracker is not None else None
    return instantiate(
        trainer_config(cfg, stage),
        default_root_dir=str(out_dir),
        logger=logger if logger is not None else False,
        callbacks=callbacks,
        plugins=[AtomicCheckpointIO()],
        enable_checkpointing=checkpoint_dir is not None,
    )


def evaluate_checkpoint(
    cfg: DictConfig,
    stage: DictConfig,
    module: L.LightningModule,
    datamodule: L.LightningDataModule,
    checkpoint: Path,
    prefix: str,
    tracker=None,
    weights_only: bool = True,
) -> dict[str, float]:
    """``trainer.test`` of a finished checkpoint loaded into ``module`` on the data module's test split, under
    the stage's Trainer settings (no logger, callbacks or checkpoints) and thread count; the ``test/`` keys
    are returned (and logged to ``tracker``) as ``<prefix>/<key>``."""
    state = torch.load(checkpoint, map_location="cpu", weights_only=weights_only)["state_dict"]
    module.load_state_dict(state)
    trainer = instantiate(
        trainer_config(cfg, stage),
        logger=False,
        callbacks=[],
        enable_checkpointing=False,
        default_root_dir=str(checkpoint.parent),
    )
    with torch_threads(stage.get("num_threads")):
        results = trainer.test(module, datamodule=datamodule, verbose=False)[0]
    metrics = {f"{prefix}/{k.removeprefix('test/')}": float(v) for k, v in results.items()}
    if tracker is not None:
        tracker.log_metrics(metrics)
    return metrics


def fit_resuming(cfg: DictConfig, stage: DictConfig, name: str, module, datamodule, out_dir: Path, tracker) -> Path:
    """Fit ``module`` under the stage's Trainer, resuming from ``out_dir/checkpoints/last.ckpt`` when it exists
    (a finished run returns at once); logs ``<name>/train_wall_s``; returns the best checkpoint (else last)."""
    checkpoint_dir = Path(out_dir) / "checkpoints"
    trainer = build_trainer(cfg, stage, Path(out_dir), tracker, checkpoint_dir)
    last = checkpoint_dir / "last.ckpt"
    resume = last if last.is_file() else None
    if resume:
        log.info("resuming %s training from %s", name, resume)
    t0 = time.perf_counter()
    with torch_threads(stage.get("num_threads")):
        trainer.fit(module, datamodule=datamodule, ckpt_path=str(resume) if resume else None)
    if tracker is not None:
        tracker.log_metrics({f"{name}/train_wall_s": time.perf_counter() - t0})
    best = checkpoint_dir / "best.ckpt"
    return best if best.is_file() else last
