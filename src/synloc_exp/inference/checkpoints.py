"""A trained network out of a Lightning checkpoint of the training layer's modules, without Lightning or Hydra,
and the weights-only export a training stage keeps for inference (:func:`export_weights`)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from synloc_exp.io import atomic_path

# Where the modules keep the network and its weight average (``training.ema.ExpMomentumEMA.average``).
NET_PREFIX = "net."
EMA_PREFIX = "ema.average."
# What a Lightning checkpoint holds only to resume a training (with the trainer's stop record): not exported.
TRAINING_STATE = ("optimizer_states", "lr_schedulers", "loops", "callbacks", "stop")
# The export's entry naming the weights it serves ("ema" or "net"), and the one saying how the training ended.
SERVED = "served_weights"
TRAINING = "training"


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
    if not use_ema and ckpt.get(SERVED) == "ema":
        raise ValueError(f"{path}: this {kind} export keeps the EMA weights only (its stage serves those)")
    prefix = EMA_PREFIX if use_ema and any(k.startswith(EMA_PREFIX) for k in weights) else NET_PREFIX
    return dict(ckpt[config_key]), {k.removeprefix(prefix): v for k, v in weights.items() if k.startswith(prefix)}


def export_weights(
    checkpoint: str | os.PathLike, out: str | os.PathLike, training: dict[str, Any] | None = None
) -> Path:
    """Write to ``out`` (atomically) what inference needs of a module's Lightning checkpoint: the network's
    config and the weights it serves, the EMA when the module kept one, without the optimizer, loop and callback
    states. The state dict keeps the module's keys, the network's (``net.``) holding the served weights as
    the same tensors as the EMA's, so torch stores them once; :func:`read_network` reads the export as a
    checkpoint and ``LightningModule.load_state_dict`` takes it. ``training``: how the training ended, kept as
    the export's ``training`` entry."""
    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    state = ckpt["state_dict"]
    net = [k for k in state if k.startswith(NET_PREFIX)]
    served = "ema" if any(k.startswith(EMA_PREFIX) for k in state) else "net"
    if served == "ema":
        missing = [k for k in net if EMA_PREFIX + k.removeprefix(NET_PREFIX) not in state]
        if missing:
            raise ValueError(f"{checkpoint}: the EMA lacks {len(missing)} of the network's tensors, e.g. {missing[:3]}")
        state = {**state, **{k: state[EMA_PREFIX + k.removeprefix(NET_PREFIX)] for k in net}}
    export = {k: v for k, v in ckpt.items() if k not in TRAINING_STATE}
    export.update({"state_dict": state, SERVED: served, TRAINING: dict(training or {})})
    with atomic_path(out) as tmp:
        torch.save(export, tmp)
    return Path(out)


def exported_training(path: str | os.PathLike) -> dict[str, Any] | None:
    """The ``training`` entry of an :func:`export_weights` file; None when ``path`` does not read whole as one
    (missing, truncated or overwritten)."""
    try:
        export = torch.load(path, map_location="cpu", weights_only=False, mmap=True)
    except Exception:  # noqa: BLE001 - torch reports damage as RuntimeError, EOFError, UnpicklingError, ...
        return None
    valid = isinstance(export, dict) and "state_dict" in export and SERVED in export
    return dict(export[TRAINING]) if valid else None
