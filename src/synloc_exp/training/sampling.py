"""Training randomness that a resumed run replays exactly: each epoch's sample order and each sample's
augmentation draws are pure functions of (seed, epoch, sample), never of what ran before in the process or
of the data-loader workers' random states (persistent workers keep theirs across epochs, a resumed run starts
new ones).

:class:`EpochSampler` shuffles and hands every sample ``(index, augmentation seed)``; the datasets draw their
augmentations from ``np.random.default_rng(augmentation seed)``. :class:`ResumableLoader` is the training
DataLoader, which a resumed run starts where the trainer's restored progress says inside the epoch.
:func:`loader_workers` is the worker count from the machine (``${synloc_workers:}`` in the configs) and
:func:`pins_memory` whether a trainer's loaders pin their batches; neither changes what a loader yields.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator, Sized
from typing import Any

import numpy as np
import torch
from lightning.pytorch.accelerators import CUDAAccelerator
from torch.utils.data import DataLoader, DistributedSampler

# The streams of epoch_seeds: an epoch's sample order, each sample's augmentation draws.
ORDER, SAMPLE = 0, 1


def epoch_seeds(seed: int, stream: int, epoch: int, count: int = 1) -> np.ndarray:
    """(count,) uint64 seeds of one use (``ORDER``, ``SAMPLE``) in one epoch of a run."""
    sequence = np.random.SeedSequence(int(seed) % 2**64, spawn_key=(stream, int(epoch)))
    return sequence.generate_state(count, np.uint64)


def loader_workers(cap: int = 14) -> int:
    """Data-loader workers for this machine: the cores this process may run on, one left to the main process
    (which steps the model and collates), at most ``cap`` (more rarely pay for their memory and start-up)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity masks (macOS, Windows)
        cores = os.cpu_count() or 1
    return max(0, min(cores - 1, int(cap)))


def pins_memory(trainer) -> bool:
    """Whether the loaders of ``trainer`` (None outside one) pin their batches: on CUDA only, where page-locked
    batches let Lightning's non-blocking copy to the GPU overlap with the step."""
    return trainer is not None and isinstance(trainer.accelerator, CUDAAccelerator)


def global_seed() -> int:
    """The run's seed as :func:`synloc_exp.training.trainer.seed_all` (or Lightning's ``seed_everything``) left
    it in ``PL_GLOBAL_SEED``; 0 when unset, as Lightning's own distributed sampler assumes."""
    return int(os.environ.get("PL_GLOBAL_SEED", 0))


class EpochSampler(DistributedSampler):
    """Shuffles a dataset in an order set by (seed, epoch) and yields ``(index, augmentation seed)``.

    A ``DistributedSampler`` so that Lightning uses it as it is under DDP (each of ``num_replicas`` ranks gets
    its shard, padded with repeats to equal length) and calls :meth:`set_epoch` at every epoch start.
    ``skip(n)`` makes the next pass start ``n`` samples into the shard.
    """

    def __init__(self, dataset: Sized, seed: int, num_replicas: int = 1, rank: int = 0) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed)
        self._skip = 0

    def skip(self, samples: int) -> None:
        self._skip = int(samples)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        generator = torch.Generator().manual_seed(int(epoch_seeds(self.seed, ORDER, self.epoch)[0]))
        order = torch.randperm(len(self.dataset), generator=generator).tolist()
        padding = self.total_size - len(order)
        if padding:
            order += (order * math.ceil(padding / len(order)))[:padding]
        seeds = epoch_seeds(self.seed, SAMPLE, self.epoch, len(self.dataset)).tolist()
        skip, self._skip = self._skip, 0
        for index in order[self.rank : self.total_size : self.num_replicas][skip:]:
            yield index, seeds[index]


class ResumableLoader(DataLoader):
    """A DataLoader over an :class:`EpochSampler` that Lightning resumes inside an epoch.

    A pass starts at its first batch, not when the iterator is made: when ``configure_optimizers`` asks for
    ``estimated_stepping_batches``, Lightning makes the first iterator before it restores a checkpoint or
    sets the epoch, and workers would prefetch from it at once. The pass then skips the batches of the epoch
    the trainer has already done (its ``ready`` count: 0 at an epoch start, the restored count in a resumed
    epoch, the offset Lightning itself gives that epoch). So the position comes from the trainer's restored
    progress, and :meth:`load_state_dict`, which Lightning does not call on a loader made that early, has
    nothing to do; :meth:`state_dict` records the position in the checkpoint.
    """

    def __init__(self, *args, trainer=None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.trainer = trainer

    def _progress(self):
        return self.trainer.fit_loop.epoch_loop.batch_progress.current

    def __iter__(self) -> Iterator:
        if self.trainer is not None and self.trainer.training:
            self.sampler.skip(self._progress().ready * self.batch_size)
        yield from super().__iter__()

    def state_dict(self) -> dict[str, Any]:
        done = self._progress().completed if self.trainer is not None else 0
        return {"epoch": self.sampler.epoch, "batches": done}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        return None


def train_loader(
    dataset: Sized,
    batch_size: int,
    num_workers: int = 0,
    collate_fn: Callable | None = None,
    seed: int | None = None,
    trainer=None,
) -> ResumableLoader:
    """The shuffled training loader of ``dataset`` (the last partial batch dropped when there is a full one).

    ``seed``: None takes :func:`global_seed`. ``trainer``: the Lightning Trainer about to use it (a data
    module's ``self.trainer``; None outside one), for the DDP rank, the position in a resumed epoch and
    whether batches are pinned (:func:`pins_memory`).
    """
    seed = global_seed() if seed is None else int(seed)
    replicas, rank = (1, 0) if trainer is None else (trainer.world_size, trainer.global_rank)
    sampler = EpochSampler(dataset, seed, replicas, rank)
    return ResumableLoader(
        dataset,
        batch_size=batch_size,
        sampler=sampler,
        drop_last=len(sampler) > batch_size,  # this rank's shard: a small one still trains
        num_workers=num_workers,
        persistent_workers=num_workers > 0,
        collate_fn=collate_fn,
        pin_memory=pins_memory(trainer),
        # Worker seeds come from here rather than from torch's global generator, which stays the training's.
        generator=torch.Generator().manual_seed(seed),
        trainer=trainer,
    )
