"""The detector training stage: ``train_detector(cfg, out_dir, tracker) -> checkpoint`` and its evaluation.

Hydra wiring only: the ``detector`` config group holds ``net``, ``module`` and ``data`` nodes (``_target_``)
and Trainer overrides; the library classes know nothing about it. Training resumes from
``out_dir/checkpoints/last.ckpt`` when present (an interrupted run also saves one on the way out);
checkpoints are written atomically, so a killed run never leaves a truncated ``last.ckpt`` behind.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.utils import instantiate
from lightning.pytorch.callbacks import ModelCheckpoint, OnExceptionCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO
from omegaconf import DictConfig, OmegaConf

from synloc_exp.detector.data import DetectorDataModule
from synloc_exp.detector.module import DetectorModule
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


def detector_cfg(cfg: DictConfig) -> DictConfig:
    if "detector" not in cfg:
        raise ValueError("config has no 'detector' node: add `detector: default` to the defaults (+detector=default)")
    return cfg.detector


def build_module(cfg: DictConfig) -> DetectorModule:
    """The DetectorModule of ``cfg.detector`` (the net, optimizer and scheduler partials, the loss)."""
    detector = detector_cfg(cfg)
    net = instantiate(detector.net)
    module = instantiate(detector.module, net=net, _convert_="all")
    log.info("detector %s: %.2fM parameters", detector.get("name", "?"), net.num_parameters() / 1e6)
    return module


def build_datamodule(cfg: DictConfig, root: Path, domain: str | None = None) -> DetectorDataModule:
    """The DetectorDataModule of ``cfg.detector.data`` on ``root`` (the SAHI grid from ``cfg.grid``), in
    ``domain`` when given instead of ``detector.train_domain``; the pixel scale is read from the frames."""
    from synloc_exp.data.sources import resolve_scale

    data = detector_cfg(cfg).data
    images_root = cfg.data.get("images_root")
    scale = resolve_scale(Path(root), data.train_split or data.val_split, cfg.data.get("scale", 1.0), images_root)
    return instantiate(
        data,
        data_root=str(root),
        train_domain=domain or data.train_domain,
        cache_dir=str(cfg.paths.cache_dir),
        slice_size=int(cfg.grid.slice_size),
        overlap=float(cfg.grid.overlap),
        scale=scale,
        images_root=images_root,
        _convert_="all",
    )


def trainer_config(cfg: DictConfig) -> DictConfig:
    """The top-level ``trainer`` node with ``detector.trainer`` merged over it (new keys allowed)."""
    base = OmegaConf.to_container(cfg.trainer, resolve=True)
    return OmegaConf.merge(base, OmegaConf.to_container(detector_cfg(cfg).get("trainer") or {}, resolve=True))


def build_trainer(cfg: DictConfig, out_dir: Path, tracker, checkpoint_dir: Path | None = None) -> L.Trainer:
    """cfg.trainer merged with cfg.detector.trainer, logging into the tracker's run."""
    detector = detector_cfg(cfg)
    trainer_cfg = trainer_config(cfg)
    callbacks = []
    if checkpoint_dir is not None:
        callbacks += [
            ModelCheckpoint(
                dirpath=checkpoint_dir,
                filename="best",
                monitor=detector.monitor,
                mode=detector.monitor_mode,
                save_last=True,
                enable_version_counter=False,
            ),
            # Ctrl-C or a crash mid-epoch still leaves a last.ckpt to resume from.
            InterruptCheckpoint(checkpoint_dir),
        ]
    logger = tracker.lightning_logger() if tracker is not None else None
    return instantiate(
        trainer_cfg,
        default_root_dir=str(out_dir),
        logger=logger if logger is not None else False,
        callbacks=callbacks,
        plugins=[AtomicCheckpointIO()],
        enable_checkpointing=checkpoint_dir is not None,
    )


def train_detector(cfg: DictConfig, out_dir: Path, tracker) -> Path:
    """Train the detector of ``cfg.detector`` on its training domain; returns the best checkpoint (else last).

    Resumes from ``out_dir/checkpoints/last.ckpt`` when it exists (a finished run returns at once).
    """
    from synloc_exp.data.sources import data_root

    detector = detector_cfg(cfg)
    out_dir = Path(out_dir)
    checkpoint_dir = out_dir / "checkpoints"
    splits = [s for s in (detector.data.train_split, detector.data.val_split) if s]
    datamodule = build_datamodule(cfg, data_root(cfg, splits))
    module = build_module(cfg)
    trainer = build_trainer(cfg, out_dir, tracker, checkpoint_dir)
    last = checkpoint_dir / "last.ckpt"
    resume = last if last.is_file() else None
    if resume:
        log.info("resuming detector training from %s", resume)
    t0 = time.perf_counter()
    trainer.fit(module, datamodule=datamodule, ckpt_path=str(resume) if resume else None)
    if tracker is not None:
        tracker.log_metrics({"detector/train_wall_s": time.perf_counter() - t0})
    best = checkpoint_dir / "best.ckpt"
    return best if best.is_file() else last


def evaluate_detector(
    cfg: DictConfig, checkpoint: Path, split: str, domain: str | None = None, tracker=None
) -> dict[str, float]:
    """The twelve COCO box statistics of a checkpoint on the samples of ``split`` in ``domain`` (SAHI crops
    or whole frames; default the training domain), as ``<split>/<domain>/<stat>``."""
    from synloc_exp.data.sources import data_root

    datamodule = build_datamodule(cfg, data_root(cfg, [split]), domain)
    datamodule.splits["test"] = split
    module = build_module(cfg)
    module.load_state_dict(torch.load(checkpoint, map_location="cpu", weights_only=False)["state_dict"])
    trainer = instantiate(
        trainer_config(cfg),
        logger=False,
        callbacks=[],
        enable_checkpointing=False,
        default_root_dir=str(checkpoint.parent),
    )
    results = trainer.test(module, datamodule=datamodule, verbose=False)[0]
    domain = datamodule.train_domain
    metrics = {f"{split}/{domain}/{k.removeprefix('test/')}": float(v) for k, v in results.items()}
    if tracker is not None:
        tracker.log_metrics(metrics)
    return metrics
