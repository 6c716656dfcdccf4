"""The detector training stage: ``train_detector(cfg, out_dir, tracker) -> checkpoint`` and its evaluation.

Hydra wiring only: the ``detector`` config group holds ``net``, ``module`` and ``data`` nodes (``_target_``)
and Trainer overrides; the library classes know nothing about it. Training resumes from
``out_dir/checkpoints/last.ckpt`` when present (an interrupted run also saves one on the way out);
checkpoints are written atomically, so a killed run never leaves a truncated ``last.ckpt`` behind.
"""

from __future__ import annotations

import logging
from pathlib import Path

from hydra.utils import instantiate
from omegaconf import DictConfig

from synloc_exp.detector.data import DetectorDataModule
from synloc_exp.detector.module import DetectorModule
from synloc_exp.runner import seed_all
from synloc_exp.training import evaluate_checkpoint, fit_resuming

log = logging.getLogger(__name__)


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


def train_detector(cfg: DictConfig, out_dir: Path, tracker) -> Path:
    """Train the detector of ``cfg.detector`` on its training domain; returns the best checkpoint (else last).

    Resumes from ``out_dir/checkpoints/last.ckpt`` when it exists (a finished run returns at once).
    """
    from synloc_exp.data.sources import data_root

    detector = detector_cfg(cfg)
    splits = [s for s in (detector.data.train_split, detector.data.val_split) if s]
    datamodule = build_datamodule(cfg, data_root(cfg, splits))
    seed_all(cfg.seed)  # the model depends on the seed alone, not on what trained before it in this process
    return fit_resuming(cfg, detector, "detector", build_module(cfg), datamodule, Path(out_dir), tracker)


def evaluate_detector(
    cfg: DictConfig, checkpoint: Path, split: str, domain: str | None = None, tracker=None
) -> dict[str, float]:
    """The twelve COCO box statistics of a checkpoint on the samples of ``split`` in ``domain`` (SAHI crops
    or whole frames; default the training domain), as ``<split>/<domain>/<stat>``."""
    from synloc_exp.data.sources import data_root

    datamodule = build_datamodule(cfg, data_root(cfg, [split]), domain)
    datamodule.splits["test"] = split
    prefix = f"{split}/{datamodule.train_domain}"
    return evaluate_checkpoint(
        cfg, detector_cfg(cfg), build_module(cfg), datamodule, checkpoint, prefix, tracker, weights_only=False
    )
