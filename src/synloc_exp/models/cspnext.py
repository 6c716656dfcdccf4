"""CSPNeXt: the backbone of RTMDet and RTMPose, in plain PyTorch.

The module tree mirrors mmdet's ``CSPNeXt`` (as used by mmpose's RTMPose configs), so the state-dict keys of
an mmpose/mmdet checkpoint map onto this model one to one after the ``backbone.`` prefix:

- ``stem.{0,1,2}.{conv,bn}``: three 3x3 ConvModules (the first with stride 2);
- ``stage{i}.0``: the 3x3 stride-2 ConvModule opening each stage;
- ``stage4.1``: the SPP bottleneck (``conv1``, ``poolings``, ``conv2``) in the last P5 stage;
- ``stage{i}.{1|2}``: the CSP layer (``main_conv``, ``short_conv``, ``final_conv``, ``blocks.{j}``,
  ``attention.fc``), each block a ``CSPNeXtBlock`` (``conv1`` 3x3, ``conv2`` depthwise-separable 5x5 with
  ``depthwise_conv`` / ``pointwise_conv``).

Output indices count the stem as 0 and the stages as 1..4 (P5), so ``out_indices=(2, 3, 4)`` gives the
stride 8/16/32 maps a detector neck wants and ``out_indices=(4,)`` the single stride-32 map of RTMPose.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

# (in_channels, out_channels, num_blocks, add_identity, use_spp) per stage, before the width/depth factors.
ARCH_SETTINGS: dict[str, list[tuple[int, int, int, bool, bool]]] = {
    "P5": [
        (64, 128, 3, True, False),
        (128, 256, 6, True, False),
        (256, 512, 6, True, False),
        (512, 1024, 3, False, True),
    ],
    "P6": [
        (64, 128, 3, True, False),
        (128, 256, 6, True, False),
        (256, 512, 6, True, False),
        (512, 768, 3, True, False),
        (768, 1024, 3, False, True),
    ],
}

# (deepen_factor, widen_factor) of the released RTMDet/RTMPose sizes.
PRESETS: dict[str, tuple[float, float]] = {
    "t": (0.167, 0.375),
    "s": (0.33, 0.5),
    "m": (0.67, 0.75),
    "l": (1.0, 1.0),
    "x": (1.33, 1.25),
}

# mmpose's RTMPose and mmdet's RTMDet configs build every BatchNorm as ``SyncBN`` with PyTorch's defaults
# (checked against mmpose 1.3.2 and mmdet 3.3.0 in tests/test_upstream_*.py); mmyolo's 0.03 / 1e-3 would
# change what a published checkpoint computes.
BN_MOMENTUM = 0.1
BN_EPS = 1e-5


class ConvModule(nn.Module):
    """Conv2d (no bias) -> BatchNorm2d -> SiLU, named ``conv`` / ``bn`` / ``activate`` like mmcv's."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        stride: int = 1,
        groups: int = 1,
        act: bool = True,
    ) -> None:
        super().__init__()
        self.conv = nn.Conv2d(
            in_channels,
            out_channels,
            kernel_size,
            stride=stride,
            padding=kernel_size // 2,
            groups=groups,
            bias=False,
        )
        self.bn = nn.BatchNorm2d(out_channels, eps=BN_EPS, momentum=BN_MOMENTUM)
        self.activate = nn.SiLU(inplace=True) if act else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.activate(self.bn(self.conv(x)))

    def fuse(self) -> None:
        """Fold the (eval-mode) BatchNorm into the convolution: one conv with a bias, ``bn`` an identity. For
        inference only: the folded module no longer trains its norm, and a conv shared with another module
        (RTMDet's head shares each level's with level 0) becomes this module's own."""
        if isinstance(self.bn, nn.BatchNorm2d):
            self.conv = torch.nn.utils.fusion.fuse_conv_bn_eval(self.conv.eval(), self.bn.eval())
            self.bn = nn.Identity()


def fuse_conv_bn(net: nn.Module) -> nn.Module:
    """``net`` (in eval mode) with every :class:`ConvModule`'s BatchNorm folded into its convolution, in place:
    the same function up to float rounding, fewer operations per forward. For networks loaded for inference
    (the SAHI comparison in ``docs/results.md`` section 9 has its effect on speed)."""
    net.eval()
    for module in net.modules():
        if isinstance(module, ConvModule):
            module.fuse()
    return net


class DepthwiseSeparableConvModule(nn.Module):
    """Depthwise kxk ConvModule then pointwise 1x1 ConvModule (both with BN and SiLU)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1) -> None:
        super().__init__()
        self.depthwise_conv = ConvModule(in_channels, in_channels, kernel_size, stride, groups=in_channels)
        self.pointwise_conv = ConvModule(in_channels, out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pointwise_conv(self.depthwise_conv(x))


class CSPNeXtBlock(nn.Module):
    """3x3 ConvModule -> depthwise-separable 5x5, with a residual when shapes allow and it is asked for."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        expansion: float = 1.0,
        add_identity: bool = True,
        kernel_size: int = 5,
    ) -> None:
        super().__init__()
        hidden = int(out_channels * expansion)
        self.conv1 = ConvModule(in_channels, hidden, 3)
        self.conv2 = DepthwiseSeparableConvModule(hidden, out_channels, kernel_size)
        self.add_identity = add_identity and in_channels == out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv2(self.conv1(x))
        return out + x if self.add_identity else out


class ChannelAttention(nn.Module):
    """Squeeze-excitation without reduction: global average -> 1x1 conv (bias) -> Hardsigmoid -> scale."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.global_avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Conv2d(channels, channels, 1, bias=True)
        self.act = nn.Hardsigmoid(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.act(self.fc(self.global_avgpool(x)))


class CSPLayer(nn.Module):
    """Cross-stage partial layer: a main branch of CSPNeXt blocks beside a 1x1 shortcut, fused by a 1x1."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        num_blocks: int,
        add_identity: bool = True,
        expand_ratio: float = 0.5,
        channel_attention: bool = True,
    ) -> None:
        super().__init__()
        mid = int(out_channels * expand_ratio)
        self.main_conv = ConvModule(in_channels, mid, 1)
        self.short_conv = ConvModule(in_channels, mid, 1)
        self.final_conv = ConvModule(2 * mid, out_channels, 1)
        self.blocks = nn.Sequential(*(CSPNeXtBlock(mid, mid, 1.0, add_identity) for _ in range(num_blocks)))
        self.attention = ChannelAttention(2 * mid) if channel_attention else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        fused = torch.cat([self.blocks(self.main_conv(x)), self.short_conv(x)], dim=1)
        if self.attention is not None:
            fused = self.attention(fused)
        return self.final_conv(fused)


class SPPBottleneck(nn.Module):
    """Parallel spatial pyramid pooling (max-pools 5/9/13 at stride 1 beside the input), as mmdet's.

    This is the parallel SPP of YOLOv3-SPP, not the sequential SPPF: each pool sees the 1x1-reduced map.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_sizes: Sequence[int] = (5, 9, 13)) -> None:
        super().__init__()
        mid = in_channels // 2
        self.conv1 = ConvModule(in_channels, mid, 1)
        self.poolings = nn.ModuleList(nn.MaxPool2d(k, stride=1, padding=k // 2) for k in kernel_sizes)
        self.conv2 = ConvModule(mid * (len(kernel_sizes) + 1), out_channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv1(x)
        return self.conv2(torch.cat([x, *(pool(x) for pool in self.poolings)], dim=1))


class CSPNeXt(nn.Module):
    """The CSPNeXt backbone.

    Args:
        arch: "P5" (four stages, strides 4..32) or "P6" (five stages, up to stride 64).
        deepen_factor: blocks per stage are ``max(round(n * deepen_factor), 1)``.
        widen_factor: channels are ``int(c * widen_factor)``.
        out_indices: which maps to return; 0 is the stem (stride 2), i the i-th stage (stride 2**(i+1)).
            Stages after the largest index are not built.
        expand_ratio: hidden width of each CSP layer relative to its output.
        channel_attention: the channel attention of each CSP layer (RTMDet/RTMPose use it).
        spp_kernel_sizes: max-pool sizes of the last stage's SPP bottleneck.
        frozen_stages: stem and stages up to this index get ``requires_grad=False`` and stay in eval mode
            (-1 freezes nothing).
        norm_eval: keep every BatchNorm in eval mode during training (for small-batch fine-tuning).

    Input (B, 3, H, W); output a tuple of (B, out_channels[i], H / s_i, W / s_i) maps for ``out_indices``.
    ``out_channels`` lists the channel count of each returned map, in the order returned.
    """

    def __init__(
        self,
        arch: str = "P5",
        deepen_factor: float = 1.0,
        widen_factor: float = 1.0,
        out_indices: Sequence[int] = (2, 3, 4),
        expand_ratio: float = 0.5,
        channel_attention: bool = True,
        spp_kernel_sizes: Sequence[int] = (5, 9, 13),
        frozen_stages: int = -1,
        norm_eval: bool = False,
    ) -> None:
        super().__init__()
        if arch not in ARCH_SETTINGS:
            raise ValueError(f"CSPNeXt arch must be one of {sorted(ARCH_SETTINGS)}, got {arch!r}")
        setting = ARCH_SETTINGS[arch]
        out_indices = tuple(int(i) for i in out_indices)
        if not out_indices or any(i < 0 or i > len(setting) for i in out_indices):
            raise ValueError(f"CSPNeXt {arch} out_indices must lie in 0..{len(setting)}, got {out_indices}")
        if not -1 <= frozen_stages <= len(setting):
            raise ValueError(f"CSPNeXt frozen_stages must lie in -1..{len(setting)}, got {frozen_stages}")
        self.out_indices = out_indices
        self.frozen_stages = frozen_stages
        self.norm_eval = norm_eval

        stem_out = int(setting[0][0] * widen_factor)
        self.stem = nn.Sequential(
            ConvModule(3, stem_out // 2, 3, stride=2),
            ConvModule(stem_out // 2, stem_out // 2, 3),
            ConvModule(stem_out // 2, stem_out, 3),
        )
        self.layers = ["stem"]
        channels = [stem_out]
        # Stages after the last requested output would never be run: they are not built.
        for i, (c_in, c_out, n, add_identity, use_spp) in enumerate(setting[: max(out_indices)]):
            c_in, c_out = int(c_in * widen_factor), int(c_out * widen_factor)
            blocks: list[nn.Module] = [ConvModule(c_in, c_out, 3, stride=2)]
            if use_spp:
                blocks.append(SPPBottleneck(c_out, c_out, spp_kernel_sizes))
            blocks.append(
                CSPLayer(
                    c_out,
                    c_out,
                    max(round(n * deepen_factor), 1),
                    add_identity=add_identity,
                    expand_ratio=expand_ratio,
                    channel_attention=channel_attention,
                )
            )
            name = f"stage{i + 1}"
            self.add_module(name, nn.Sequential(*blocks))
            self.layers.append(name)
            channels.append(c_out)
        self.out_channels = [channels[i] for i in out_indices]
        self.strides = [2 ** (i + 1) for i in out_indices]
        self._freeze_stages()

    @classmethod
    def from_preset(cls, size: str, **kwargs) -> CSPNeXt:
        """``CSPNeXt.from_preset("x", out_indices=(4,))``: the released t/s/m/l/x factors."""
        if size not in PRESETS:
            raise ValueError(f"CSPNeXt preset must be one of {sorted(PRESETS)}, got {size!r}")
        deepen, widen = PRESETS[size]
        return cls(deepen_factor=deepen, widen_factor=widen, **kwargs)

    def _freeze_stages(self) -> None:
        for name in self.layers[: self.frozen_stages + 1]:
            module = getattr(self, name)
            module.eval()
            for p in module.parameters():
                p.requires_grad = False

    def train(self, mode: bool = True) -> CSPNeXt:
        super().train(mode)
        self._freeze_stages()
        if mode and self.norm_eval:
            for m in self.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()
        return self

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        outs = []
        for i, name in enumerate(self.layers):
            x = getattr(self, name)(x)
            if i in self.out_indices:
                outs.append(x)
        return tuple(outs)
