"""The optimisation recipe both models share: parameter groups without decay on norms and biases, and the
per-step warm-up + cosine learning-rate schedule."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn


def parameter_groups(net: nn.Module, weight_decay: float | None = None, no_decay_norm_bias: bool = True) -> list[dict]:
    """Optimizer groups: conv/linear weights decay, norms, biases and other 1-D parameters do not (the
    RTMDet/RTMPose practice). ``weight_decay=None`` leaves the decaying group at the optimizer's own value."""
    decay, no_decay = [], []
    for param in net.parameters():
        if param.requires_grad:
            (no_decay if no_decay_norm_bias and param.ndim <= 1 else decay).append(param)
    groups = [{"params": decay} if weight_decay is None else {"params": decay, "weight_decay": weight_decay}]
    if no_decay:
        groups.append({"params": no_decay, "weight_decay": 0.0})
    return groups


def warmup_cosine(
    optimizer: torch.optim.Optimizer,
    total_steps: int,
    warmup_steps: int = 0,
    warmup_start_factor: float | None = None,
    min_lr: float | None = None,
    min_lr_ratio: float | None = None,
    cosine_start: float = 0.0,
) -> torch.optim.lr_scheduler.LambdaLR:
    """Per-step schedule: a linear warm-up, flat, then a cosine down to a floor at ``total_steps``.

    Args:
        warmup_steps: length of the warm-up (at most ``total_steps - 1``).
        warmup_start_factor: the factor at step 0, rising linearly to 1 (mmengine's ``LinearLR``); None: the
            ramp ``(step + 1) / (warmup_steps + 1)``, which never multiplies the learning rate by 0.
        min_lr, min_lr_ratio: the floor, absolute or as a fraction of each group's learning rate (at most one).
        cosine_start: where the cosine starts, as a fraction of the run (0: right after the warm-up, the
            paper's schedule; 0.5: mmpose's second-half cosine).
    """
    if min_lr is not None and min_lr_ratio is not None:
        raise ValueError("warmup_cosine: give min_lr or min_lr_ratio, not both")
    total_steps = max(int(total_steps), 1)
    warmup_steps = min(int(warmup_steps), total_steps - 1)
    start = max(int(cosine_start * total_steps), warmup_steps)

    def factor_fn(base_lr: float) -> Callable[[int], float]:
        if min_lr is not None:
            floor = min(min_lr / base_lr, 1.0) if base_lr > 0 else 0.0
        else:
            floor = float(min_lr_ratio or 0.0)

        def factor(step: int) -> float:
            if step < warmup_steps:
                if warmup_start_factor is None:
                    return (step + 1) / (warmup_steps + 1)
                return warmup_start_factor + (1 - warmup_start_factor) * step / warmup_steps
            if step <= start:
                return 1.0
            t = min((step - start) / max(total_steps - start, 1), 1.0)
            return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * t))

        return factor

    return torch.optim.lr_scheduler.LambdaLR(optimizer, [factor_fn(g["lr"]) for g in optimizer.param_groups])
