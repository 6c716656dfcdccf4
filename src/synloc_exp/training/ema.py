"""An exponential moving average of a network's weights with mmengine's ``ExpMomentumEMA`` schedule (the one
RTMDet and RTMPose train with): at step ``n`` the average moves towards the weights by
``(1 - m) * exp(-(1 + n) / gamma) + m``, so the first steps nearly copy the weights."""

from __future__ import annotations

import copy
import math

import torch
from torch import nn


class ExpMomentumEMA(nn.Module):
    """``average``: a frozen copy of ``net`` updated by :meth:`update` after each optimizer step.

    Floating tensors (parameters and buffers, BatchNorm statistics included) are averaged; integer buffers
    (counters) are copied. ``parameters()`` and ``buffers()`` list a tensor shared by several modules once,
    so a shared or tied weight is averaged once per step. ``steps`` is a buffer, so the schedule resumes
    with a checkpoint.
    """

    def __init__(self, net: nn.Module, momentum: float = 2e-4, gamma: float = 2000.0) -> None:
        super().__init__()
        if not 0.0 < momentum < 1.0:
            raise ValueError(f"EMA momentum must be in (0, 1), got {momentum}")
        if gamma <= 0:
            raise ValueError(f"EMA gamma must be positive, got {gamma}")
        self.average = copy.deepcopy(net).requires_grad_(False)
        self.momentum = float(momentum)
        self.gamma = float(gamma)
        self.register_buffer("steps", torch.zeros((), dtype=torch.int64))

    def rate(self) -> float:
        """How far the next update moves the average towards the weights."""
        return (1 - self.momentum) * math.exp(-float(1 + self.steps.item()) / self.gamma) + self.momentum

    @torch.no_grad()
    def update(self, net: nn.Module) -> None:
        m = self.rate()
        pairs = list(zip(self.average.parameters(), net.parameters(), strict=True))
        pairs += zip(self.average.buffers(), net.buffers(), strict=True)
        floats = [(a, s) for a, s in pairs if a.dtype.is_floating_point]
        if floats:
            torch._foreach_lerp_([a for a, _ in floats], [s for _, s in floats], m)
        for average, source in pairs:
            if not average.dtype.is_floating_point:
                average.copy_(source)
        self.steps += 1
