"""RTMDet, the person detector: mmdet 3.3.0's ``RTMDet`` (CSPNeXt backbone, ``CSPNeXtPAFPN`` neck,
``RTMDetSepBNHead``) in plain PyTorch, and the loaders of mmdet checkpoints.

The module tree mirrors mmdet's, so an RTMDet checkpoint maps onto it key by key (:data:`MMDET_KEY_MAP`), and
the loaded network computes what mmdet's does (class logits and decoded boxes to 1e-4 relative in float32, to
rounding in float64: ``tests/test_upstream_rtmdet.py`` against mmdet's own code). The neck fuses the stride
8/16/32 backbone maps top-down then bottom-up with CSP layers (without the backbone's channel attention, as
mmdet builds them); the head has separate classification and regression towers whose 3x3 convolutions are shared
across levels while each level keeps its own BatchNorm. Every location ``(i, j)`` of a level of stride ``s`` is
one anchor point ``(j * s, i * s)`` (mmdet's ``MlvlPointGenerator``, offset 0); the regression branch predicts
the distances from that point to the four box edges in units of ``s``, raw (tiny, s) or through ``exp`` (m, l,
x: ``exp_on_reg``), and the boxes are decoded as mmdet's ``DistancePointBBoxCoder`` does.

Two things differ from mmdet at the edges, both exact under :func:`load_mmdet_weights`: the network takes RGB
pixels and normalizes them with RGB-ordered statistics, while mmdet's RTMDet is trained on BGR (its data
preprocessor: BGR-ordered mean and std, ``bgr_to_rgb=False``), so the loader permutes the input channels of
the stem's first convolution; and COCO's 80 class rows are cut to ``class_rows`` (person is row 0).

Presets (:data:`PRESETS`) are mmdet's ``rtmdet_{tiny,s,m,l,x}_8xb32-300e_coco.py``; with 80 classes they have
4.90M, 8.89M, 24.71M, 52.32M and 94.86M parameters, as mmdet's. RTMDet-m is the parameter class of the paper's
YOLO26-L (24.8M fused).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from synloc_exp.models.checkpoint_io import check_state_dict, extract_state_dict, read_checkpoint
from synloc_exp.models.cspnext import ConvModule, CSPLayer, CSPNeXt

log = logging.getLogger(__name__)

# mmdet's RTMDet configs (rtmdet_<size>_8xb32-300e_coco.py with its _base_ chain), one row per size; every size
# has two stacked convs per head tower.
PRESET_KEYS = ("deepen_factor", "widen_factor", "neck_channels", "num_csp_blocks", "feat_channels", "exp_on_reg")
PRESETS: dict[str, dict[str, Any]] = {
    size: dict(zip(PRESET_KEYS, row, strict=True))
    for size, row in {
        "tiny": (0.167, 0.375, 96, 1, 96, False),
        "s": (0.33, 0.5, 128, 1, 128, False),
        "m": (0.67, 0.75, 192, 2, 192, True),
        "l": (1.0, 1.0, 256, 3, 256, True),
        "x": (1.33, 1.25, 320, 4, 320, True),
    }.items()
}

# RGB ImageNet statistics in 0..255 (mmdet's RTMDet uses the same numbers in BGR order on BGR input).
PIXEL_MEAN = (123.675, 116.28, 103.53)
PIXEL_STD = (58.395, 57.12, 57.375)

# mmdet checkpoint key prefix -> this module's, first match wins; keys under no prefix here are unexpected.
MMDET_KEY_MAP: tuple[tuple[str, str], ...] = (
    ("backbone.", "backbone."),
    ("neck.", "neck."),
    ("bbox_head.rtm_cls.", "head.cls_preds."),
    ("bbox_head.rtm_reg.", "head.reg_preds."),
    ("bbox_head.", "head."),
)
# Checkpoint keys that hold no weights of the network (the data preprocessor's mean and std, when saved).
MMDET_IGNORED_PREFIXES: tuple[str, ...] = ("data_preprocessor.",)
# Said after a mismatch, whose key names are this module's.
KEY_MAP_HINT = " (checkpoint keys as renamed by MMDET_KEY_MAP: bbox_head.rtm_cls -> head.cls_preds, ...)"
# The convolution that sees the input pixels: its input channels are BGR in mmdet's RTMDet, RGB here.
STEM_KEY = "backbone.stem.0.conv.weight"
CLASS_ROW_KEYS = tuple(f"head.cls_preds.{i}.{p}" for i in range(3) for p in ("weight", "bias"))
COCO_PERSON = 0


class DetectorOutput(NamedTuple):
    """Dense predictions over all ``A`` anchor points, level by level (stride 8 first), row-major per level.

    cls_logits (B, A, C); boxes (B, A, 4) xyxy in network-input pixels; points (A, 2) anchor points (x, y) in
    input pixels; strides (A,) the stride of each anchor's level.
    """

    cls_logits: torch.Tensor
    boxes: torch.Tensor
    points: torch.Tensor
    strides: torch.Tensor


class CSPNeXtPAFPN(nn.Module):
    """CSP path-aggregation neck (mmdet's ``CSPNeXtPAFPN``).

    Input: maps of ``in_channels`` at increasing strides (C3, C4, C5). Top-down, each coarser map is reduced
    by a 1x1 to the finer map's width, upsampled 2x, concatenated and fused by a CSP layer; bottom-up, a
    3x3 stride-2 conv brings the finer result down and another CSP layer fuses it with the top-down map.
    A 3x3 conv per level maps every output to ``out_channels``.
    """

    def __init__(self, in_channels: Sequence[int], out_channels: int, num_csp_blocks: int = 3) -> None:
        super().__init__()
        in_channels = list(in_channels)
        n = len(in_channels)

        def csp(c_in: int, c_out: int) -> CSPLayer:
            return CSPLayer(c_in, c_out, num_csp_blocks, add_identity=False, channel_attention=False)

        self.reduce_layers = nn.ModuleList(
            ConvModule(in_channels[i], in_channels[i - 1], 1) for i in range(n - 1, 0, -1)
        )
        self.top_down_blocks = nn.ModuleList(
            csp(2 * in_channels[i - 1], in_channels[i - 1]) for i in range(n - 1, 0, -1)
        )
        self.downsamples = nn.ModuleList(ConvModule(in_channels[i], in_channels[i], 3, stride=2) for i in range(n - 1))
        self.bottom_up_blocks = nn.ModuleList(csp(2 * in_channels[i], in_channels[i + 1]) for i in range(n - 1))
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


class RTMDetSepBNHead(nn.Module):
    """Separate classification and box towers per level; tower convs shared across levels, BN per level.

    Outputs per level: class logits (B, C, h, w) and edge distances (B, 4, h, w) in input pixels: the
    regression output times the level's stride, through ``exp`` first when ``exp_on_reg``. Initialized as
    mmdet's: every conv N(0, 0.01) with zero bias, the class bias at prior probability 0.01.
    """

    def __init__(
        self,
        in_channels: int,
        num_classes: int = 1,
        feat_channels: int | None = None,
        stacked_convs: int = 2,
        strides: Sequence[int] = (8, 16, 32),
        exp_on_reg: bool = False,
        prior_prob: float = 0.01,
    ) -> None:
        super().__init__()
        feat = feat_channels or in_channels
        self.num_classes = num_classes
        self.strides = tuple(int(s) for s in strides)
        self.exp_on_reg = bool(exp_on_reg)

        def tower() -> nn.ModuleList:
            return nn.ModuleList(
                nn.Sequential(*(ConvModule(in_channels if j == 0 else feat, feat, 3) for j in range(stacked_convs)))
                for _ in self.strides
            )

        self.cls_convs = tower()
        self.reg_convs = tower()
        self.cls_preds = nn.ModuleList(nn.Conv2d(feat, num_classes, 1) for _ in self.strides)
        self.reg_preds = nn.ModuleList(nn.Conv2d(feat, 4, 1) for _ in self.strides)
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.normal_(module.weight, std=0.01)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
        for conv in self.cls_preds:
            nn.init.constant_(conv.bias, -math.log((1 - prior_prob) / prior_prob))
        # Share the conv weights of every level with level 0; each level keeps its own BatchNorm.
        for convs in (self.cls_convs, self.reg_convs):
            for level in convs[1:]:
                for j, module in enumerate(level):
                    module.conv = convs[0][j].conv

    def forward(self, feats: Sequence[torch.Tensor]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        levels = []
        for i, (x, stride) in enumerate(zip(feats, self.strides, strict=True)):
            reg = self.reg_preds[i](self.reg_convs[i](x))
            reg = reg.exp() if self.exp_on_reg else reg
            levels.append((self.cls_preds[i](self.cls_convs[i](x)), reg * stride))
        return levels


class RTMDet(nn.Module):
    """RTMDet (mmdet's, see the module docstring) as a one-stage anchor-free person detector.

    Args:
        deepen_factor, widen_factor: size factors of the backbone (see :data:`PRESETS` / ``from_preset``).
        num_classes: 1 (person) for SynLoc; 80 for COCO.
        neck_channels: output width of the neck; default ``int(256 * widen_factor)`` (every mmdet preset's).
        num_csp_blocks: blocks per CSP layer of the neck; default ``max(round(3 * deepen_factor), 1)``.
        feat_channels: width of the head towers; default ``neck_channels``.
        stacked_convs: convs per head tower.
        exp_on_reg: regress ``exp`` of the head's output (positive distances, RTMDet-m/l/x) instead of the
            output itself (RTMDet-tiny/s).
        backbone_weights: optional local path to a backbone checkpoint, loaded by :func:`load_backbone_weights`.
            Never downloaded.

    ``forward`` takes (B, 3, H, W) RGB pixels in 0..255 (uint8 or float), H and W multiples of 32, and returns
    a :class:`DetectorOutput`.
    """

    strides: tuple[int, ...] = (8, 16, 32)

    def __init__(
        self,
        deepen_factor: float = 0.167,
        widen_factor: float = 0.375,
        num_classes: int = 1,
        neck_channels: int | None = None,
        num_csp_blocks: int | None = None,
        feat_channels: int | None = None,
        stacked_convs: int = 2,
        exp_on_reg: bool = False,
        backbone_weights: str | os.PathLike | None = None,
    ) -> None:
        super().__init__()
        self.backbone = CSPNeXt(deepen_factor=deepen_factor, widen_factor=widen_factor, out_indices=(2, 3, 4))
        neck_channels = neck_channels or int(256 * widen_factor)
        num_csp_blocks = num_csp_blocks or max(round(3 * deepen_factor), 1)
        self.neck = CSPNeXtPAFPN(self.backbone.out_channels, neck_channels, num_csp_blocks=num_csp_blocks)
        self.head = RTMDetSepBNHead(
            neck_channels, num_classes, feat_channels, stacked_convs, strides=self.strides, exp_on_reg=exp_on_reg
        )
        self.num_classes = num_classes
        # What ``load_detector`` rebuilds the network from (the weights come from the checkpoint).
        self.config = {
            "deepen_factor": deepen_factor,
            "widen_factor": widen_factor,
            "num_classes": num_classes,
            "neck_channels": neck_channels,
            "num_csp_blocks": num_csp_blocks,
            "feat_channels": feat_channels or neck_channels,
            "stacked_convs": stacked_convs,
            "exp_on_reg": bool(exp_on_reg),
        }
        self.register_buffer("pixel_mean", torch.tensor(PIXEL_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("pixel_std", torch.tensor(PIXEL_STD).view(1, 3, 1, 1), persistent=False)
        self._points_cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}
        if backbone_weights:
            load_backbone_weights(self.backbone, backbone_weights)
        # NHWC runs the convolutions ~1.5x faster on the CPU (oneDNN) and suits tensor cores on GPUs.
        self.to(memory_format=torch.channels_last)

    @classmethod
    def from_preset(cls, size: str, **kwargs) -> RTMDet:
        """``RTMDet.from_preset("m", num_classes=80)``: one of :data:`PRESETS` (tiny, s, m, l, x)."""
        if size not in PRESETS:
            raise ValueError(f"RTMDet preset must be one of {sorted(PRESETS)}, got {size!r}")
        return cls(**{**PRESETS[size], **kwargs})

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def anchor_points(self, height: int, width: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """Anchor points (A, 2) ``(j * stride, i * stride)`` of every level, row-major, and their strides (A,)."""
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
                points.append(torch.stack([xs, ys], dim=-1).reshape(-1, 2).mul_(s))
                strides.append(torch.full((h * w,), float(s), device=device))
            self._points_cache[key] = (torch.cat(points), torch.cat(strides))
        return self._points_cache[key]

    def forward(self, images: torch.Tensor) -> DetectorOutput:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"RTMDet expects (B, 3, H, W) images, got shape {tuple(images.shape)}")
        height, width = images.shape[-2:]
        if height % 32 or width % 32:
            raise ValueError(f"RTMDet input height and width must be multiples of 32, got {height}x{width}")
        x = (images.to(self.pixel_mean.dtype) - self.pixel_mean) / self.pixel_std
        x = x.contiguous(memory_format=torch.channels_last)
        levels = self.head(self.neck(self.backbone(x)))
        cls_logits = torch.cat([c.flatten(2) for c, _ in levels], dim=2).transpose(1, 2)
        distances = torch.cat([r.flatten(2) for _, r in levels], dim=2).transpose(1, 2)
        points, strides = self.anchor_points(height, width, images.device)
        boxes = torch.cat([points - distances[..., :2], points + distances[..., 2:]], dim=-1)
        return DetectorOutput(cls_logits, boxes, points, strides)


def bgr_to_rgb_stem(weight: torch.Tensor) -> torch.Tensor:
    """The first conv's weight (C_out, 3, k, k) of a BGR-input network for RGB input (exact)."""
    return weight[:, [2, 1, 0]]


def map_mmdet_key(key: str) -> str | None:
    """mmdet RTMDet checkpoint key -> this module's key (:data:`MMDET_KEY_MAP`); None for a key to ignore
    (:data:`MMDET_IGNORED_PREFIXES`); an unknown key comes back unchanged (and is then unexpected)."""
    key = key.removeprefix("module.")
    if key.startswith(MMDET_IGNORED_PREFIXES):
        return None
    for prefix, ours in MMDET_KEY_MAP:
        if key.startswith(prefix):
            return ours + key[len(prefix) :]
    return key


def convert_mmdet_state_dict(
    source: Mapping[str, torch.Tensor], class_rows: Sequence[int] | None = (COCO_PERSON,)
) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """An mmdet RTMDet state dict in this module's keys, its stem for RGB input, the class rows cut to
    ``class_rows`` (None: all). Returns (state, {our key: checkpoint key})."""
    state: dict[str, torch.Tensor] = {}
    origin: dict[str, str] = {}
    for src_key, value in source.items():
        key = map_mmdet_key(src_key)
        if key is None:
            continue
        if key == STEM_KEY:
            value = bgr_to_rgb_stem(value)
        if class_rows is not None and key in CLASS_ROW_KEYS:
            rows = list(class_rows)
            if not rows or min(rows) < 0 or max(rows) >= value.shape[0]:
                raise ValueError(f"{src_key}: class_rows {rows} outside the checkpoint's {value.shape[0]} classes")
            value = value[rows]
        state[key] = value
        origin[key] = src_key
    return state, origin


def load_mmdet_weights(
    model: RTMDet, path: str | os.PathLike, class_rows: Sequence[int] | None = (COCO_PERSON,), trusted: bool = False
) -> dict[str, str]:
    """Fill an :class:`RTMDet` from a local mmdet RTMDet checkpoint (as mmdet publishes them; nothing is
    downloaded), exactly: every model key from the checkpoint, every checkpoint key used (but
    :data:`MMDET_IGNORED_PREFIXES`), every shape equal, else a ``ValueError`` naming them.

    ``class_rows``: the COCO class rows kept, in order (default person, row 0; None keeps all 80, for a model
    with ``num_classes=80``). The file is read by :func:`~synloc_exp.models.checkpoint_io.read_checkpoint`
    (torch's safe loader, numpy arrays allowed); ``trusted``: unpickle anything (only for a file you trust).
    Returns {model key: checkpoint key}.
    """
    checkpoint = read_checkpoint(path, trusted=trusted, what="mmdet checkpoint")
    state, origin = convert_mmdet_state_dict(extract_state_dict(checkpoint, path), class_rows)
    check_state_dict(model.state_dict(), state, path, KEY_MAP_HINT)
    model.load_state_dict(state)
    log.info("loaded mmdet RTMDet weights from %s (%d tensors, class rows %s)", path, len(state), class_rows)
    return origin


def load_backbone_weights(backbone: nn.Module, path: str | os.PathLike, trusted: bool = False) -> None:
    """Load a local backbone checkpoint into ``backbone`` exactly; missing, unexpected or mis-shaped keys (a
    checkpoint of another size) are an error naming them.

    Accepts a plain ``state_dict``, or a dict with ``state_dict`` / ``model`` holding one. Keys under a
    ``backbone.`` prefix are taken when present (a whole-network checkpoint), else all keys. A whole mmdet
    detector (keys under ``bbox_head.``) was trained on BGR input: its stem is permuted for RGB as in
    :func:`load_mmdet_weights`.
    """
    ckpt = read_checkpoint(path, trusted=trusted, what="detector backbone_weights")
    if isinstance(ckpt, Mapping) and "state_dict" not in ckpt and isinstance(ckpt.get("model"), Mapping):
        ckpt = ckpt["model"]
    state = {k.removeprefix("module."): v for k, v in extract_state_dict(ckpt, path).items()}
    if any(k.startswith("backbone.") for k in state):
        bgr = any(k.startswith("bbox_head.") for k in state)
        state = {k.removeprefix("backbone."): v for k, v in state.items() if k.startswith("backbone.")}
        stem = STEM_KEY.removeprefix("backbone.")
        if bgr and stem in state:
            state[stem] = bgr_to_rgb_stem(state[stem])
    check_state_dict(backbone.state_dict(), state, path, " (a backbone of another size?)")
    backbone.load_state_dict(state)
    log.info("loaded backbone weights from %s (%d tensors)", path, len(state))


__all__ = [
    "MMDET_IGNORED_PREFIXES",
    "MMDET_KEY_MAP",
    "PRESETS",
    "CSPNeXtPAFPN",
    "DetectorOutput",
    "RTMDet",
    "RTMDetSepBNHead",
    "convert_mmdet_state_dict",
    "load_backbone_weights",
    "load_mmdet_weights",
    "map_mmdet_key",
]
