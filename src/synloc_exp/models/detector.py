"""The detector network: CSPNeXt backbone, PAN neck over strides 8/16/32, decoupled anchor-free head.

The layout follows RTMDet (mmdet's ``CSPNeXtPAFPN`` and ``RTMDetSepBNHead``): the neck fuses the stride
8/16/32 backbone maps top-down then bottom-up with CSP layers; the head has separate classification and
regression towers whose 3x3 convolutions are shared across levels while each level keeps its own
BatchNorm (the statistics of a stride-8 map differ from a stride-32 one). Every location of every level is
one anchor point; the regression branch predicts the distances from that point to the four box edges in
units of the level's stride.

Sizes are (deepen, widen) factors of the CSPNeXt backbone, neck and head together. They are chosen so that
the parameter counts land in the YOLO26 classes (n 2.4M, s 9.5M, m 20.4M, l 24.8M, x 55.7M): here n 2.3M,
s 9.3M, m 17.5M, l 25.6M, x 53.9M. ``l`` at (0.67, 0.75) is the paper's YOLO26-L class (RTMDet-m's layout).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from synloc_exp.models.cspnext import ConvModule, CSPLayer, CSPNeXt

log = logging.getLogger(__name__)

# (deepen_factor, widen_factor) per size preset; see the module docstring for the parameter classes.
PRESETS: dict[str, tuple[float, float]] = {
    "n": (0.167, 0.25),
    "s": (0.33, 0.5),
    "m": (0.5, 0.625),
    "l": (0.67, 0.75),
    "x": (1.0, 1.0),
}

# RGB ImageNet statistics in 0..255, as RTMDet/RTMPose normalize.
PIXEL_MEAN = (123.675, 116.28, 103.53)
PIXEL_STD = (58.395, 57.12, 57.375)


class DetectorOutput(NamedTuple):
    """Raw dense predictions over all ``A`` anchor points of all levels, finest level first.

    cls_logits (B, A, C); boxes (B, A, 4) xyxy in network-input pixels; points (A, 2) anchor centres in
    input pixels; strides (A,) the stride of each anchor's level.
    """

    cls_logits: torch.Tensor
    boxes: torch.Tensor
    points: torch.Tensor
    strides: torch.Tensor


class PANNeck(nn.Module):
    """CSP path-aggregation neck (RTMDet's ``CSPNeXtPAFPN``).

    Input: maps of ``in_channels`` at increasing strides (C3, C4, C5). Top-down, each coarser map is reduced
    by a 1x1 to the finer map's width, upsampled 2x, concatenated and fused by a CSP layer; bottom-up, a
    3x3 stride-2 conv brings the finer result down and another CSP layer fuses it with the top-down map.
    A 3x3 conv per level maps every output to ``out_channels``.
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int, num_blocks: int = 3) -> None:
        super().__init__()
        in_channels = list(in_channels)
        n = len(in_channels)
        self.reduce_layers = nn.ModuleList(
            ConvModule(in_channels[i], in_channels[i - 1], 1) for i in range(n - 1, 0, -1)
        )
        self.top_down_blocks = nn.ModuleList(
            CSPLayer(2 * in_channels[i - 1], in_channels[i - 1], num_blocks, add_identity=False)
            for i in range(n - 1, 0, -1)
        )
        self.downsamples = nn.ModuleList(ConvModule(in_channels[i], in_channels[i], 3, stride=2) for i in range(n - 1))
        self.bottom_up_blocks = nn.ModuleList(
            CSPLayer(2 * in_channels[i], in_channels[i + 1], num_blocks, add_identity=False) for i in range(n - 1)
        )
        self.out_convs = nn.ModuleList(ConvModule(c, out_channels, 3) for c in in_channels)

    def forward(self, feats: Sequence[torch.Tensor]) -> tuple[torch.Tensor, ...]:
        n = len(feats)
        inner = [feats[-1]]
        for k, i in enumerate(range(n - 1, 0, -1)):
            high = self.reduce_layers[k](inner[0])
            inner[0] = high
            up = F.interpolate(high, size=feats[i - 1].shape[-2:], mode="nearest")
            inner.insert(0, self.top_down_blocks[k](torch.cat([up, feats[i - 1]], dim=1)))
        outs = [inner[0]]
        for i in range(n - 1):
            down = self.downsamples[i](outs[-1])
            outs.append(self.bottom_up_blocks[i](torch.cat([down, inner[i + 1]], dim=1)))
        return tuple(conv(x) for conv, x in zip(self.out_convs, outs, strict=True))


class DecoupledHead(nn.Module):
    """Separate classification and box towers per level; tower convs shared across levels, BN per level.

    Outputs per level: class logits (B, C, h, w) and edge distances (B, 4, h, w) in stride units (softplus,
    so positive and never dead at init).
    """

    def __init__(
        self,
        in_channels: int,
        num_classes: int = 1,
        feat_channels: int | None = None,
        stacked_convs: int = 2,
        num_levels: int = 3,
        prior_prob: float = 0.01,
    ) -> None:
        super().__init__()
        feat = feat_channels or in_channels
        self.num_classes = num_classes

        def tower() -> nn.ModuleList:
            return nn.ModuleList(
                nn.Sequential(*(ConvModule(in_channels if j == 0 else feat, feat, 3) for j in range(stacked_convs)))
                for _ in range(num_levels)
            )

        self.cls_convs = tower()
        self.reg_convs = tower()
        # Share the conv weights of every level with level 0; each level keeps its own BatchNorm.
        for convs in (self.cls_convs, self.reg_convs):
            for level in convs[1:]:
                for j, module in enumerate(level):
                    module.conv = convs[0][j].conv
        self.cls_preds = nn.ModuleList(nn.Conv2d(feat, num_classes, 1) for _ in range(num_levels))
        self.reg_preds = nn.ModuleList(nn.Conv2d(feat, 4, 1) for _ in range(num_levels))
        bias = -math.log((1 - prior_prob) / prior_prob)
        for conv in (*self.cls_preds, *self.reg_preds):
            nn.init.normal_(conv.weight, std=0.01)
        for conv in self.cls_preds:
            nn.init.constant_(conv.bias, bias)
        for conv in self.reg_preds:
            nn.init.constant_(conv.bias, 0.0)

    def forward(self, feats: Sequence[torch.Tensor]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return [
            (self.cls_preds[i](self.cls_convs[i](x)), F.softplus(self.reg_preds[i](self.reg_convs[i](x))))
            for i, x in enumerate(feats)
        ]


class YOLODetector(nn.Module):
    """One-stage anchor-free person detector (YOLO family, RTMDet layout).

    Args:
        deepen_factor, widen_factor: size factors (see ``PRESETS`` / ``from_preset``).
        num_classes: 1 (person) for SynLoc.
        neck_channels: output width of the neck and head towers; default ``int(256 * widen_factor)``.
        stacked_convs: convs per head tower.
        backbone_weights: optional local path to a backbone checkpoint (a ``state_dict`` or a dict holding
            one; keys may carry a ``backbone.`` prefix, as in mmdet/mmpose checkpoints). Never downloaded.

    ``forward`` takes (B, 3, H, W) RGB pixels in 0..255 (uint8 or float), H and W multiples of 32, and returns
    a ``DetectorOutput``.
    """

    strides: tuple[int, ...] = (8, 16, 32)

    def __init__(
        self,
        deepen_factor: float = 0.33,
        widen_factor: float = 0.5,
        num_classes: int = 1,
        neck_channels: int | None = None,
        stacked_convs: int = 2,
        backbone_weights: str | os.PathLike | None = None,
    ) -> None:
        super().__init__()
        self.backbone = CSPNeXt(deepen_factor=deepen_factor, widen_factor=widen_factor, out_indices=(2, 3, 4))
        out_channels = neck_channels or int(256 * widen_factor)
        num_blocks = max(round(3 * deepen_factor), 1)
        self.neck = PANNeck(self.backbone.out_channels, out_channels, num_blocks=num_blocks)
        self.head = DecoupledHead(out_channels, num_classes, stacked_convs=stacked_convs, num_levels=3)
        self.num_classes = num_classes
        # What ``load_detector`` rebuilds the network from (the weights come from the checkpoint).
        self.config = {
            "deepen_factor": deepen_factor,
            "widen_factor": widen_factor,
            "num_classes": num_classes,
            "neck_channels": neck_channels,
            "stacked_convs": stacked_convs,
        }
        self.register_buffer("pixel_mean", torch.tensor(PIXEL_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(PIXEL_STD).view(1, 3, 1, 1), persistent=False)
        self._points_cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}
        if backbone_weights:
            load_backbone_weights(self.backbone, backbone_weights)
        # NHWC runs the convolutions ~1.5x faster on the CPU (oneDNN) and suits tensor cores on GPUs.
        self.to(memory_format=torch.channels_last)

    @classmethod
    def from_preset(cls, size: str, **kwargs) -> YOLODetector:
        """``YOLODetector.from_preset("l")``: one of ``PRESETS`` (n, s, m, l, x)."""
        if size not in PRESETS:
            raise ValueError(f"YOLODetector preset must be one of {sorted(PRESETS)}, got {size!r}")
        deepen, widen = PRESETS[size]
        return cls(deepen_factor=deepen, widen_factor=widen, **kwargs)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def anchor_points(self, height: int, width: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """Anchor centres (A, 2) at cell centres ``(i + 0.5) * stride`` and their strides (A,)."""
        key = (height, width, str(device))
        if key not in self._points_cache:
            points, strides = [], []
            for s in self.strides:
                h, w = math.ceil(height / s), math.ceil(width / s)
                ys, xs = torch.meshgrid(
                    torch.arange(h, device=device, dtype=torch.float32),
                    torch.arange(w, device=device, dtype=torch.float32),
                    indexing="ij",
                )
                points.append(torch.stack([xs, ys], dim=-1).reshape(-1, 2).add_(0.5).mul_(s))
                strides.append(torch.full((h * w,), float(s), device=device))
            self._points_cache[key] = (torch.cat(points), torch.cat(strides))
        return self._points_cache[key]

    def forward(self, images: torch.Tensor) -> DetectorOutput:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"YOLODetector expects (B, 3, H, W) images, got shape {tuple(images.shape)}")
        height, width = images.shape[-2:]
        if height % 32 or width % 32:
            raise ValueError(f"YOLODetector input height and width must be multiples of 32, got {height}x{width}")
        x = (images.to(self.pixel_mean.dtype) - self.pixel_mean) / self.pixel_std
        x = x.contiguous(memory_format=torch.channels_last)
        levels = self.head(self.neck(self.backbone(x)))
        cls_logits = torch.cat([c.flatten(2) for c, _ in levels], dim=2).transpose(1, 2)
        distances = torch.cat([r.flatten(2) for _, r in levels], dim=2).transpose(1, 2)
        points, strides = self.anchor_points(height, width, images.device)
        distances = distances * strides[None, :, None]
        boxes = torch.cat([points - distances[..., :2], points + distances[..., 2:]], dim=-1)
        return DetectorOutput(cls_logits, boxes, points, strides)


def load_backbone_weights(backbone: nn.Module, path: str | os.PathLike) -> None:
    """Load a local backbone checkpoint into ``backbone``; mismatched or missing keys are an error.

    Accepts a plain ``state_dict``, or a dict with ``state_dict`` / ``model`` holding one. Keys under a
    ``backbone.`` prefix are taken when present (a whole-detector checkpoint), else all keys.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"detector backbone_weights: {path} does not exist (weights are never downloaded)")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    state = ckpt
    for key in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict):
        raise ValueError(f"{path}: expected a state_dict (a dict of tensors), got {type(state).__name__}")
    if any(k.startswith("backbone.") for k in state):
        state = {k[len("backbone.") :]: v for k, v in state.items() if k.startswith("backbone.")}
    result = backbone.load_state_dict(state, strict=False)
    if result.missing_keys or result.unexpected_keys:
        raise ValueError(
            f"{path}: backbone state_dict does not match CSPNeXt: missing {result.missing_keys[:5]}"
            f" ({len(result.missing_keys)}), unexpected {result.unexpected_keys[:5]} ({len(result.unexpected_keys)})"
        )
    log.info("loaded backbone weights from %s (%d tensors)", path, len(state))


__all__ = ["PRESETS", "DecoupledHead", "DetectorOutput", "PANNeck", "YOLODetector"]
