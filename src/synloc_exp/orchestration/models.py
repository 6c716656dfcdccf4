"""The models from the config: ``train_model(cfg, "detector" | "pose", out_dir, tracker)``, ``evaluate_model``
of a finished checkpoint, and ``build_localizer`` over trained checkpoints.

Hydra wiring only: the ``detector`` and ``pose`` config groups hold ``net``, ``module`` and ``data`` nodes
(``_target_``) and Trainer overrides; the training layer's classes know nothing about them. Training resumes
from ``out_dir/checkpoints/last.ckpt`` when present (an interrupted run also saves one on the way out);
checkpoints are written atomically, so a killed run never leaves a truncated ``last.ckpt`` behind.

A checkpoint is evaluated on one device by global rank 0, also after a DDP training (as Lightning advises for
``trainer.test``: a distributed sampler would split, and pad, the test set across the ranks).
"""

from __future__ import annotations

import logging
from pathlib import Path

import lightning as L
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf, open_dict

from synloc_exp.data.sources import annotation_files, data_root, split_scale
from synloc_exp.inference.detector import load_detector
from synloc_exp.inference.localizer import Localizer, TilingSettings
from synloc_exp.inference.pose import load_pose_net
from synloc_exp.models.convert_mmpose import load_mmpose_weights
from synloc_exp.models.cspnext import fuse_conv_bn
from synloc_exp.models.rtmdet import load_mmdet_weights
from synloc_exp.models.yolo26 import YOLO26, load_ultralytics_weights
from synloc_exp.orchestration.specs import training_splits
from synloc_exp.orchestration.stages import is_global_zero
from synloc_exp.training.trainer import evaluate_checkpoint, fit_resuming, seed_all

log = logging.getLogger(__name__)

MODELS = ("detector", "pose")


def model_cfg(cfg: DictConfig, model: str) -> DictConfig:
    """The config node of ``model`` (``detector`` or ``pose``)."""
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if model not in cfg:
        raise ValueError(f"config has no {model!r} node: add `{model}: default` to the defaults (+{model}=default)")
    return cfg[model]


def build_module(cfg: DictConfig, model: str) -> L.LightningModule:
    """The Lightning module of ``cfg.<model>`` (network, optimizer and scheduler partials, loss), the pose
    network starting from local mmpose weights when ``pose.init_checkpoint`` is set, the detector from local
    mmdet weights (an RTMDet) or a local ultralytics checkpoint (a YOLO26: unpickled, so a trusted file) when
    ``detector.init_checkpoint`` is."""
    node = model_cfg(cfg, model)
    net = instantiate(node.net, _convert_="all")
    if model == "pose" and node.get("init_checkpoint"):
        src_size = node.get("init_input_size")
        load_mmpose_weights(net, node.init_checkpoint, src_input_size=tuple(src_size) if src_size else None)
    if model == "detector":
        if node.get("init_checkpoint"):
            load = load_ultralytics_weights if isinstance(net, YOLO26) else load_mmdet_weights
            load(net, node.init_checkpoint)
        log.info("detector %s: %.2fM parameters", node.get("name", "?"), net.num_parameters() / 1e6)
    return instantiate(node.module, net=net, _convert_="all")


def build_datamodule(
    cfg: DictConfig, model: str, root: Path, test_split: str | None = None, domain: str | None = None
) -> L.LightningDataModule:
    """The data module of ``cfg.<model>.data`` on ``root``; the pixel scale is read from the frames of its
    first split. ``test_split``: the split ``trainer.test`` reads; ``domain`` (detector): SAHI crops or whole
    frames instead of ``detector.train_domain``."""
    data = model_cfg(cfg, model).data
    scale_split = test_split or data.train_split or data.val_split
    scale = split_scale(cfg, Path(root), scale_split)
    common = {
        "cache_dir": str(cfg.paths.cache_dir),
        "scale": scale,
        "images_root": cfg.data.get("images_root"),
        "annotation_files": annotation_files(cfg),
        "_convert_": "all",
    }
    if test_split is not None:
        common["test_split"] = test_split
    if model == "pose":
        return instantiate(data, root=str(root), **common)
    return instantiate(
        data,
        data_root=str(root),
        train_domain=domain or data.train_domain,
        # The grid is configured in annotation pixels; the crops are cut from the frames at their scale.
        slice_size=grid_tiling(cfg).at_scale(scale).slice_size,
        overlap=float(cfg.grid.overlap),
        **common,
    )


def train_model(cfg: DictConfig, model: str, out_dir: Path, tracker) -> Path:
    """Train ``cfg.<model>``; returns the best checkpoint (else the last). Resumes from
    ``out_dir/checkpoints/last.ckpt`` when it exists (a finished run returns at once)."""
    node = model_cfg(cfg, model)
    datamodule = build_datamodule(cfg, model, data_root(cfg, training_splits(node)))
    seed_all(cfg.seed)  # the model depends on the seed alone, not on what trained before it in this process
    return fit_resuming(cfg, node, model, build_module(cfg, model), datamodule, Path(out_dir), tracker)


def evaluate_model(
    cfg: DictConfig, model: str, checkpoint: Path, split: str, domain: str | None = None, tracker=None
) -> dict[str, float]:
    """The test metrics of a checkpoint on ``split``: the detector's twelve COCO box statistics in ``domain``
    as ``<split>/<domain>/<stat>``; the pose model's with ground-truth boxes as ``<split>/<metric>``. On one
    device of ``trainer.accelerator``, by global rank 0 (empty on the other DDP ranks)."""
    leave_process_group()
    if not is_global_zero():
        return {}
    datamodule = build_datamodule(cfg, model, data_root(cfg, [split]), test_split=split, domain=domain)
    prefix = f"{split}/{datamodule.train_domain}" if model == "detector" else split
    node = model_cfg(cfg, model)
    return evaluate_checkpoint(
        one_device(cfg),
        node,
        build_module(cfg, model),
        datamodule,
        checkpoint,
        prefix,
        tracker,
        weights_only=model == "pose",
    )


def one_device(cfg: DictConfig) -> DictConfig:
    """``cfg`` with its Trainer on one device of the same accelerator, in one process."""
    cfg = cfg.copy()
    with open_dict(cfg):
        cfg.trainer = cfg.trainer.copy()
        cfg.trainer.devices, cfg.trainer.num_nodes, cfg.trainer.strategy = 1, 1, "auto"
        cfg.trainer.sync_batchnorm = False
    return cfg


def leave_process_group() -> None:
    """Close the process group a DDP training leaves behind, on every rank once all have reached it: the
    modules gather their evaluation outputs whenever one exists, which would wait for the other ranks."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()


def grid_tiling(cfg: DictConfig) -> TilingSettings:
    """The SAHI grid of ``cfg.grid`` as tiling settings (annotation pixels)."""
    return TilingSettings(strategy="sahi", slice_size=int(cfg.grid.slice_size), overlap=float(cfg.grid.overlap))


def build_localizer(cfg: DictConfig, detector_checkpoint: Path | None = None, pose_checkpoint: Path | None = None):
    """The :class:`~synloc_exp.inference.localizer.Localizer` of ``cfg.tiling`` / ``cfg.pipeline`` over the
    given checkpoints (either may be None where the strategy or the position needs no model). Both networks run
    with their BatchNorms folded into the convolutions (:func:`~synloc_exp.models.cspnext.fuse_conv_bn`). On
    CUDA the pose network's weights are NHWC, as its inputs there (RTMDet keeps NHWC everywhere)."""
    p = cfg.pipeline
    pose = fuse_conv_bn(load_pose_net(pose_checkpoint)) if pose_checkpoint is not None else None
    if pose is not None and torch.device(p.device).type == "cuda":
        pose = pose.to(memory_format=torch.channels_last)
    detector = fuse_conv_bn(load_detector(detector_checkpoint)) if detector_checkpoint is not None else None
    return Localizer(
        TilingSettings(**OmegaConf.to_container(cfg.tiling, resolve=True)),
        detector=detector,
        pose=pose,
        detector_input_size=cfg.detector.input_size,
        detector_batch_size=p.detector_batch_size,
        detector_nms_iou=cfg.detector.inference.nms_iou_threshold,
        detector_max_detections=cfg.detector.inference.max_detections,
        pose_batch_size=p.pose_batch_size,
        pose_decode=cfg.pose.inference.decode,
        pose_decode_beta=cfg.pose.inference.decode_beta,
        pose_flip_mode=cfg.pose.inference.flip_mode,
        position=p.position,
        score_mode=p.score_mode,
        frames_per_batch=p.frames_per_batch,
        num_workers=p.num_workers,
        device=p.device,
        autocast=p.autocast,
    )
