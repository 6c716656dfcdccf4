"""What the modules share under DDP: the evaluation outputs of every rank, gathered."""

from __future__ import annotations

import torch


def gather_objects(trainer, items: list) -> list:
    """Every rank's ``items`` concatenated in rank order (every rank must call it); ``items`` itself in one
    process. The trainer's world size decides, not a process group left open by an earlier DDP fit."""
    if trainer is None or trainer.world_size <= 1:
        return items
    if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
        return items
    gathered: list[list] = [[] for _ in range(torch.distributed.get_world_size())]
    torch.distributed.all_gather_object(gathered, items)
    return [x for part in gathered for x in part]
