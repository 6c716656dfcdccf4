"""The RTMCC head of RTMPose: a 7x7 conv to K keypoint maps, a token MLP, one GAU block, SimCC classifiers.

Names mirror mmpose's ``RTMCCHead`` / ``RTMCCBlock`` / ``ScaleNorm`` / ``Scale`` so an mmpose checkpoint's
``head.*`` keys load by name (``final_layer``, ``mlp.0.g``, ``mlp.1``, ``gau.{uv,o,gamma,beta,ln.g}``,
``gau.res_scale.scale``, ``cls_x``, ``cls_y``). Only ``final_layer`` depends on the number of keypoints K:
the GAU here has no relative position bias, so its parameters are the same for any number of tokens.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


class ScaleNorm(nn.Module):
    """``x / clamp(|x| * dim**-0.5, eps) * g`` over the last axis, ``g`` one learned scalar (init 1)."""

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.scale = dim**-0.5
        self.eps = eps
        self.g = nn.Parameter(torch.ones(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        norm = torch.linalg.vector_norm(x, dim=-1, keepdim=True) * self.scale
        return x / norm.clamp(min=self.eps) * self.g


class Scale(nn.Module):
    """A learned per-channel multiplier (init 1): the GAU's residual scale."""

    def __init__(self, dim: int, init: float = 1.0) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.full((dim,), float(init)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale


class RTMCCBlock(nn.Module):
    """Gated attention unit (self-attention over the K keypoint tokens), as configured in RTMPose.

    ``x = ScaleNorm(inp)``; ``u, v, base = split(SiLU(uv(x)), [e, e, s])``; ``q, k = base * gamma + beta``;
    ``A = relu(q k^T / sqrt(s))^2``; ``out = res_scale(inp) + o(u * (A v))``. No dropout, drop path, relative
    bias or rotary encoding (RTMPose's settings). mmpose's code has no 1/n factor on A (the paper writes one).

    Input and output (B, K, dim).
    """

    def __init__(self, dim: int = 256, s: int = 128, expansion_factor: float = 2.0, eps: float = 1e-5) -> None:
        super().__init__()
        self.s = s
        self.e = int(dim * expansion_factor)
        self.ln = ScaleNorm(dim, eps=eps)
        self.uv = nn.Linear(dim, 2 * self.e + s, bias=False)
        self.gamma = nn.Parameter(torch.rand(2, s))
        self.beta = nn.Parameter(torch.rand(2, s))
        self.o = nn.Linear(self.e, dim, bias=False)
        self.act_fn = nn.SiLU()
        self.res_scale = Scale(dim)
        self.sqrt_s = math.sqrt(s)

    def attention(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, K, dim) -> u (B, K, e), v (B, K, e), A (B, K, K)."""
        u, v, base = torch.split(self.act_fn(self.uv(self.ln(x))), [self.e, self.e, self.s], dim=-1)
        qk = base.unsqueeze(2) * self.gamma + self.beta  # (B, K, 2, s)
        q, k = qk.unbind(dim=2)
        kernel = torch.square(F.relu(q @ k.transpose(1, 2) / self.sqrt_s))
        return u, v, kernel

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u, v, kernel = self.attention(x)
        return self.res_scale(x) + self.o(u * (kernel @ v))


class RTMCCHead(nn.Module):
    """RTMPose's SimCC head for K keypoints.

    Args:
        in_channels: channels of the backbone's stride-32 map.
        num_keypoints: K (2 here: pelvis, pelvis_ground).
        input_size: network input (width, height) in pixels.
        in_featuremap_size: (width, height) of the backbone map (input / 32).
        simcc_split_ratio: SimCC bins per input pixel.
        final_layer_kernel_size: the large-kernel conv from features to K maps.
        hidden_dims, s, expansion_factor: the GAU's width, its query/key width and expansion.

    ``forward((B, C, Hf, Wf)) -> (logits_x (B, K, W * split), logits_y (B, K, H * split))``.
    """

    def __init__(
        self,
        in_channels: int,
        num_keypoints: int = 2,
        input_size: Sequence[int] = (192, 256),
        in_featuremap_size: Sequence[int] = (6, 8),
        simcc_split_ratio: float = 2.0,
        final_layer_kernel_size: int = 7,
        hidden_dims: int = 256,
        s: int = 128,
        expansion_factor: float = 2.0,
    ) -> None:
        super().__init__()
        self.num_keypoints = num_keypoints
        self.input_size = (int(input_size[0]), int(input_size[1]))
        self.in_featuremap_size = (int(in_featuremap_size[0]), int(in_featuremap_size[1]))
        self.simcc_split_ratio = float(simcc_split_ratio)
        flatten_dims = self.in_featuremap_size[0] * self.in_featuremap_size[1]
        self.final_layer = nn.Conv2d(
            in_channels,
            num_keypoints,
            final_layer_kernel_size,
            padding=final_layer_kernel_size // 2,
        )
        self.mlp = nn.Sequential(ScaleNorm(flatten_dims), nn.Linear(flatten_dims, hidden_dims, bias=False))
        self.gau = RTMCCBlock(hidden_dims, s=s, expansion_factor=expansion_factor)
        self.cls_x = nn.Linear(hidden_dims, int(self.input_size[0] * self.simcc_split_ratio), bias=False)
        self.cls_y = nn.Linear(hidden_dims, int(self.input_size[1] * self.simcc_split_ratio), bias=False)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """mmpose's head init: conv N(0, 0.001), every Linear N(0, 0.01), biases 0."""
        nn.init.normal_(self.final_layer.weight, std=0.001)
        nn.init.zeros_(self.final_layer.bias)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=0.01)

    def forward(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if tuple(feats.shape[-2:]) != self.in_featuremap_size[::-1]:
            raise ValueError(
                f"RTMCCHead: expected a feature map of (h, w) = {self.in_featuremap_size[::-1]} for input "
                f"size {self.input_size}, got {tuple(feats.shape[-2:])}"
            )
        tokens = self.final_layer(feats).flatten(2)  # (B, K, Hf * Wf)
        tokens = self.gau(self.mlp(tokens))
        return self.cls_x(tokens), self.cls_y(tokens)
