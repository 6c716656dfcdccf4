"""The pose training stage: ``train_pose(cfg, out_dir, tracker) -> checkpoint`` and its evaluation.

Hydra wiring only: the ``pose`` config group holds ``net``, ``module`` and ``data`` nodes (``_target_``) and
Trainer overrides; the library classes know nothing about it. Training resumes from
``out_dir/checkpoints/last.ckpt`` when present; checkpoints are written atomically, so an interrupted run
never leaves a truncated ``last.ckpt`` behind.
"""

from __future__ import annotations

import logging
from pathlib import Path

from hydra.utils import instantiate
from omegaconf import DictConfig

from synloc_exp.pose.data import PoseDataModule
from synloc_exp.pose.module import PoseModule
from synloc_exp.runner import seed_all
from synloc_exp.training import evaluate_checkpoint, fit_resuming

log = logging.getLogger(__name__)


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


def train_pose(cfg: DictConfig, out_dir: Path, tracker) -> Path:
    """Train the pose model on ``cfg.pose.data.train_split``; returns the best checkpoint (else the last).

    Resumes from ``out_dir/checkpoints/last.ckpt`` when it exists (a finished run returns at once).
    """
    from synloc_exp.data.sources import data_root

    pose = _pose_cfg(cfg)
    root = data_root(cfg, [s for s in (pose.data.train_split, pose.data.val_split) if s])
    seed_all(cfg.seed)  # the model depends on the seed alone, not on what trained before it in this process
    return fit_resuming(cfg, pose, "pose", build_module(cfg), build_datamodule(cfg, root), Path(out_dir), tracker)


def evaluate_pose(cfg: DictConfig, checkpoint: Path, split: str, tracker=None) -> dict[str, float]:
    """Metrics of a trained checkpoint on ``split`` with ground-truth boxes (``<split>/...`` keys)."""
    from synloc_exp.data.sources import data_root

    datamodule = build_datamodule(cfg, data_root(cfg, [split]), split)
    datamodule.splits["test"] = split
    return evaluate_checkpoint(cfg, _pose_cfg(cfg), build_module(cfg), datamodule, checkpoint, split, tracker)
