"""RTMPose: CSPNeXt (stride-32 map) + RTMCC head, with mmpose's input normalization built in.

The state dict has mmpose's layout (``backbone.*``, ``head.*``), so a converted RTMPose checkpoint loads with
``load_state_dict``. The network takes RGB crops as float pixels in [0, 255]; the mean/std normalization is
part of the forward pass (non-persistent buffers, so checkpoints stay mmpose-shaped).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from synloc_exp.models.cspnext import PRESETS, CSPNeXt
from synloc_exp.models.rtmcc import RTMCCHead

MEAN_RGB = (123.675, 116.28, 103.53)
STD_RGB = (58.395, 57.12, 57.375)
STAGE_OF_STRIDE = {8: 2, 16: 3, 32: 4}


def featuremap_length(pixels: int, stride: int = 32) -> int:
    """Length of the head's feature map along an input side: every 3x3 stride-2 conv with padding 1 gives
    ``ceil(n / 2)``, so ``ceil(pixels / stride)`` (sides that are multiples of 16, such as 48, are allowed)."""
    return -(-pixels // stride)


class RTMPose(nn.Module):
    """Top-down two-stage pose network.

    Args:
        deepen_factor, widen_factor: CSPNeXt size (see :data:`synloc_exp.models.cspnext.PRESETS`).
        num_keypoints: K.
        input_size: (width, height), multiples of 16 (mmpose uses multiples of 32, e.g. 192x256).
        simcc_split_ratio: SimCC bins per pixel.
        hidden_dims, s, expansion_factor: the GAU block.
        expand_ratio, channel_attention: CSPNeXt's CSP layers.
        feature_stride: the backbone map the head reads: 32 (RTMPose: the last stage) or 16 / 8 (an earlier
            stage, the deeper stages dropped). The head sees ``K x (H / s) * (W / s)`` numbers per crop, so
            at tiny inputs the stride-32 map leaves it almost no spatial information (4 values per keypoint
            at 48x64); the CPU demo's small inputs read the stride-16 map instead.

    ``forward((B, 3, H, W) float RGB 0..255) -> (logits_x (B, K, W * split), logits_y (B, K, H * split))``.
    """

    def __init__(
        self,
        deepen_factor: float = 0.167,
        widen_factor: float = 0.375,
        num_keypoints: int = 2,
        input_size: Sequence[int] = (192, 256),
        simcc_split_ratio: float = 2.0,
        hidden_dims: int = 256,
        s: int = 128,
        expansion_factor: float = 2.0,
        expand_ratio: float = 0.5,
        channel_attention: bool = True,
        feature_stride: int = 32,
    ) -> None:
        super().__init__()
        if feature_stride not in STAGE_OF_STRIDE:
            raise ValueError(f"RTMPose: feature_stride must be one of {sorted(STAGE_OF_STRIDE)}, got {feature_stride}")
        w, h = int(input_size[0]), int(input_size[1])
        if w % 16 or h % 16 or w <= 0 or h <= 0:
            raise ValueError(f"RTMPose: input_size (w, h) must be positive multiples of 16, got {input_size}")
        self.input_size = (w, h)
        # The constructor arguments, stored in training checkpoints so inference can rebuild the network.
        self.config = {
            "deepen_factor": float(deepen_factor),
            "widen_factor": float(widen_factor),
            "num_keypoints": int(num_keypoints),
            "input_size": [w, h],
            "simcc_split_ratio": float(simcc_split_ratio),
            "hidden_dims": int(hidden_dims),
            "s": int(s),
            "expansion_factor": float(expansion_factor),
            "expand_ratio": float(expand_ratio),
            "channel_attention": bool(channel_attention),
            "feature_stride": int(feature_stride),
        }
        self.num_keypoints = num_keypoints
        self.simcc_split_ratio = float(simcc_split_ratio)
        self.backbone = CSPNeXt(
            arch="P5",
            deepen_factor=deepen_factor,
            widen_factor=widen_factor,
            out_indices=(STAGE_OF_STRIDE[feature_stride],),
            expand_ratio=expand_ratio,
            channel_attention=channel_attention,
        )
        self.head = RTMCCHead(
            in_channels=self.backbone.out_channels[-1],
            num_keypoints=num_keypoints,
            input_size=self.input_size,
            in_featuremap_size=(featuremap_length(w, feature_stride), featuremap_length(h, feature_stride)),
            simcc_split_ratio=simcc_split_ratio,
            hidden_dims=hidden_dims,
            s=s,
            expansion_factor=expansion_factor,
        )
        self.register_buffer("mean", torch.tensor(MEAN_RGB).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(STD_RGB).view(1, 3, 1, 1), persistent=False)

    @classmethod
    def from_preset(cls, size: str, **kwargs) -> RTMPose:
        """``RTMPose.from_preset("x", input_size=(288, 384))``: the size's CSPNeXt factors; every other default
        (GAU width, s, expansion, CSP expand ratio and channel attention, split ratio, the stride-32 map) is that
        of mmpose's body8 RTMPose config of that size (checked by tests/test_upstream_rtmpose.py)."""
        if size not in PRESETS:
            raise ValueError(f"RTMPose preset must be one of {sorted(PRESETS)}, got {size!r}")
        deepen, widen = PRESETS[size]
        return cls(deepen_factor=deepen, widen_factor=widen, **kwargs)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if images.ndim != 4 or images.shape[1] != 3 or tuple(images.shape[-2:]) != self.input_size[::-1]:
            raise ValueError(
                f"RTMPose: expected (B, 3, {self.input_size[1]}, {self.input_size[0]}) RGB crops, "
                f"got {tuple(images.shape)}"
            )
        x = (images.to(self.mean.dtype) - self.mean) / self.std
        if x.is_cuda:
            # NHWC suits the tensor cores; on the CPU the layout stays NCHW, so CPU results are the same bits.
            x = x.contiguous(memory_format=torch.channels_last)
        return self.head(self.backbone(x)[-1])
