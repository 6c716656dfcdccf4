"""A trained network out of a Lightning checkpoint of the training layer's modules, without Lightning or Hydra."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

# Where the modules keep the network and its weight average (``training.ema.ExpMomentumEMA.average``).
NET_PREFIX = "net."
EMA_PREFIX = "ema.average."


def read_network(
    checkpoint: str | os.PathLike,
    config_key: str,
    kind: str,
    use_ema: bool = True,
    map_location: str | torch.device = "cpu",
    weights_only: bool = True,
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """``(network config, network state dict)`` of a checkpoint: the EMA weights when ``use_ema`` and the
    module kept an EMA, else the trained weights. ``config_key``: the entry the module's
    ``on_save_checkpoint`` wrote the network's constructor arguments to; ``kind``: named in errors."""
    path = Path(checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"{kind} checkpoint not found: {path}")
    ckpt = torch.load(path, map_location=map_location, weights_only=weights_only)
    if config_key not in ckpt:
        raise ValueError(f"{path}: not a {kind} checkpoint (no {config_key!r} entry)")
    weights = ckpt["state_dict"]
    prefix = EMA_PREFIX if use_ema and any(k.startswith(EMA_PREFIX) for k in weights) else NET_PREFIX
    return dict(ckpt[config_key]), {k.removeprefix(prefix): v for k, v in weights.items() if k.startswith(prefix)}
