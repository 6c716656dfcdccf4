"""Trainer plumbing shared by the detector and pose training stages.

A stage's config node (``cfg.detector``, ``cfg.pose``) carries its Trainer overrides, checkpoint monitor and an
optional thread count; this module merges them over the top-level ``trainer`` node, builds a Trainer whose
checkpoints are written atomically, and fits resuming from ``last.ckpt``.

The schedule's horizon (``max_epochs``, the cosine's length) is separate from where training stops: early
stopping on the stage's ``monitor`` after ``early_stopping.patience`` validation rounds without improvement, or
the wall-clock budget ``max_time``. Either stop ends the stage as the horizon does: every checkpoint records
whether its training stopped (:class:`StopRecord`), so a stopped training is finished and never resumed, and
``training.json`` beside the checkpoints says how it ended (:func:`training_outcome`).

Resuming equals not stopping: ``last.ckpt`` is written at the end of every epoch, validated or not, and at
the batch where SIGINT or SIGTERM stopped the training, never inside a step; with it go the random states
(:class:`TrainingRandomState`) and the position of the training loader (:mod:`synloc_exp.training.sampling`),
so a resumed stage trains on to the weights of an uninterrupted one. A finished stage is not trained again.
"""

from __future__ import annotations

import contextlib
import logging
import os
import random
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint, Timer
from lightning.pytorch.callbacks.early_stopping import EarlyStoppingReason
from lightning.pytorch.plugins.io import TorchCheckpointIO
from omegaconf import DictConfig, OmegaConf

from synloc_exp.io import atomic_path, write_json

log = logging.getLogger(__name__)

# Where a training keeps its resumable state (``last.ckpt``, ``best.ckpt``) and how it ended, under its folder.
CHECKPOINT_DIR = "checkpoints"
OUTCOME = "training.json"
# The entry of a Lightning checkpoint that says whether, and why, the training stopped there (StopRecord).
STOP_KEY = "stop"
# How a training ends: its horizon (max_epochs / max_steps), early stopping, or the wall-clock budget.
HORIZON, EARLY_STOPPING, MAX_TIME = "horizon", "early_stopping", "max_time"


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning checkpoints written to a temporary file and renamed into place."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | os.PathLike, storage_options=None) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            torch.save(checkpoint, tmp)


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM stopped the training between two batches (a KeyboardInterrupt, as the run tracker and
    Lightning, which then exits with status 1, treat Ctrl-C)."""


class InterruptCheckpoint(L.Callback):
    """On SIGINT or SIGTERM during training, finishes the batch in progress, saves ``last.ckpt`` and stops with
    :class:`TrainingInterrupted`.

    A second signal stops at once, as does any other exception, and then nothing is saved: a state caught
    inside a step (weights stepped, EMA or schedule not yet) cannot be resumed exactly, so ``last.ckpt`` stays
    the end of the last epoch. Nor is anything saved when no batch of the current epoch has run: the end of
    the last epoch is that state. Under DDP rank 0's signal decides, so every rank stops at the same batch.
    """

    def __init__(self, dirpath: str | os.PathLike) -> None:
        self.path = Path(dirpath) / "last.ckpt"
        self.received: int | None = None
        self._previous: dict[int, Any] = {}

    def _request_stop(self, signum: int, frame) -> None:
        if self.received is not None:
            raise KeyboardInterrupt
        self.received = signum
        log.warning("%s: stopping after this batch (again to stop at once)", signal.Signals(signum).name)

    def _restore_handlers(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}

    def _stop_if_requested(self, trainer: L.Trainer) -> None:
        received = trainer.strategy.broadcast(self.received)
        if received is not None:
            raise TrainingInterrupted(f"training stopped by {signal.Signals(received).name}")

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # Here, after Lightning has set its own SIGTERM handler (restored with the others at its teardown).
        self.received = None
        if threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, self._request_stop) for s in (signal.SIGINT, signal.SIGTERM)}

    def on_train_batch_start(self, trainer: L.Trainer, pl_module: L.LightningModule, batch, batch_idx: int) -> None:
        self._stop_if_requested(trainer)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._restore_handlers()
        self._stop_if_requested(trainer)

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        self._restore_handlers()
        if not isinstance(exception, TrainingInterrupted):
            log.warning("training stopped by %s: it resumes from the end of its last epoch", type(exception).__name__)
        elif trainer.fit_loop.epoch_loop.batch_progress.current.processed:
            trainer.save_checkpoint(self.path)

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        self._restore_handlers()


def _random_states() -> dict[str, Any]:
    """The global generators' states in types a ``weights_only`` checkpoint load accepts."""
    name, keys, position, has_gauss, gauss = np.random.get_state()  # noqa: NPY002 - the legacy global state
    states = {
        "torch": torch.get_rng_state(),
        "numpy": [name, keys.tolist(), position, has_gauss, gauss],
        "python": random.getstate(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["torch.cuda"] = torch.cuda.get_rng_state_all()
    return states


def _set_random_states(states: dict[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    name, keys, position, has_gauss, gauss = states["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), position, has_gauss, gauss))  # noqa: NPY002
    random.setstate(tuple(states["python"]))
    if len(states.get("torch.cuda", ())) == torch.cuda.device_count() > 0:  # the same GPUs
        torch.cuda.set_rng_state_all(states["torch.cuda"])


class TrainingRandomState(L.Callback):
    """Saves the global random generators' states (torch, numpy, Python) in checkpoints and restores them when
    training resumes, so that anything drawing from them during training (dropout, a user's augmentation)
    draws in a resumed run what it drew in an uninterrupted one. The training loaders draw from their own
    (:mod:`synloc_exp.training.sampling`)."""

    def __init__(self) -> None:
        self._loaded: dict[str, Any] | None = None

    def state_dict(self) -> dict[str, Any]:
        return _random_states()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._loaded = state_dict

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # Here, after Lightning has made the first training iterator and run the sanity check.
        if self._loaded is not None:
            _set_random_states(self._loaded)
            self._loaded = None


def _stop_reason(trainer: L.Trainer) -> str | None:
    """Why ``trainer`` is stopping before its horizon (:data:`EARLY_STOPPING`, :data:`MAX_TIME`), else None."""
    if not trainer.should_stop:
        return None
    stopping = (c for c in trainer.callbacks if isinstance(c, EarlyStopping))
    if any(c.stopping_reason != EarlyStoppingReason.NOT_STOPPED for c in stopping):
        return EARLY_STOPPING
    timer = next((c for c in trainer.callbacks if isinstance(c, Timer)), None)
    remaining = timer.time_remaining() if timer is not None else None
    return MAX_TIME if remaining is not None and remaining <= 0 else None


class StopRecord(L.Callback):
    """Writes into every checkpoint whether the training stops there (``checkpoint["stop"]``): early stopping or
    the budget end a training before its horizon, which the loop counters a resume reads cannot tell. A stop's
    ``last.ckpt`` is written after it is decided (at the end of the epoch the early stopping validated, or the
    batch the budget ran out in)."""

    def on_save_checkpoint(self, trainer: L.Trainer, pl_module: L.LightningModule, checkpoint: dict) -> None:
        checkpoint[STOP_KEY] = {
            "reason": _stop_reason(trainer),
            "epoch": trainer.current_epoch + 1,
            "step": trainer.global_step,
        }


def seed_all(seed: int) -> None:
    """Seed Python, numpy and torch, and leave the seed in ``PL_GLOBAL_SEED``, where Lightning and the training
    loaders (:func:`synloc_exp.training.sampling.global_seed`) read it.

    Lightning's own ``seed_everything`` would import all of Lightning in tasks that never train.
    """
    os.environ["PL_GLOBAL_SEED"] = str(seed)
    os.environ["PL_SEED_WORKERS"] = "1"
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - seeds the legacy global state third-party code uses
    torch.manual_seed(seed)


@contextlib.contextmanager
def torch_threads(num_threads: int | None) -> Iterator[None]:
    """Run the block with ``num_threads`` intra-op threads (None: leave torch's setting).

    On a small machine shared with other work, one thread per training process is far faster than two:
    measured on the 2-core demo machine under load, RTMPose-t 64x96 trained at ~110 crops/s with one thread
    and ~8-15 crops/s with two (the threads wait on each other whenever one is descheduled). On the same
    machine idle, two threads are faster (an epoch of the demo pose recipe: 23 s against 33 s on one). The
    count also changes the float arithmetic, so a recipe's trained model belongs to its thread setting.
    """
    if num_threads is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(int(num_threads))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def trainer_config(cfg: DictConfig, stage: DictConfig) -> DictConfig:
    """The top-level ``trainer`` node with the stage node's ``trainer`` values merged on top (new keys allowed)."""
    base = OmegaConf.create(OmegaConf.to_container(cfg.trainer, resolve=True))
    return OmegaConf.merge(base, OmegaConf.to_container(stage.get("trainer") or {}, resolve=True))


def build_trainer(
    cfg: DictConfig, stage: DictConfig, out_dir: Path, tracker, checkpoint_dir: Path | None = None
) -> L.Trainer:
    """The stage's Trainer logging into the tracker's run, its checkpoints holding the random states; with
    ``checkpoint_dir``, keeps ``best.ckpt`` by the stage's ``monitor`` / ``monitor_mode`` and ``last.ckpt``, the
    resumable state, at every epoch end and on SIGINT / SIGTERM. With ``early_stopping.patience``, stops after
    that many validation rounds without an improvement of ``monitor``; the Trainer's ``max_time`` (Lightning's
    ``Timer``, its elapsed time kept in the checkpoints) stops at the batch the budget runs out in."""
    callbacks: list[L.Callback] = [TrainingRandomState(), StopRecord()]
    patience = (stage.get("early_stopping") or {}).get("patience")
    if patience is not None:
        # Checked after each validation, so the patience counts validation rounds, not epochs.
        callbacks.append(
            EarlyStopping(
                monitor=stage.monitor, mode=stage.monitor_mode, patience=int(patience), check_on_train_epoch_end=False
            )
        )
    if checkpoint_dir is not None:
        callbacks += [
            ModelCheckpoint(
                dirpath=checkpoint_dir,
                filename="best",
                monitor=stage.monitor,
                mode=stage.monitor_mode,
                enable_version_counter=False,
            ),
            # Every epoch, validated or not (with save_last, Lightning writes last.ckpt only beside a best).
            ModelCheckpoint(
                dirpath=checkpoint_dir, filename="last", save_on_train_epoch_end=True, enable_version_counter=False
            ),
            InterruptCheckpoint(checkpoint_dir),
        ]
    logger = tracker.lightning_logger() if tracker is not None else None
    return instantiate(
        trainer_config(cfg, stage),
        default_root_dir=str(out_dir),
        logger=logger if logger is not None else False,
        callbacks=callbacks,
        plugins=[AtomicCheckpointIO()],
        enable_checkpointing=checkpoint_dir is not None,
        _convert_="all",  # plain values: Lightning's Timer takes a dict ``max_time``, not a DictConfig
    )


def _end(state: dict, trainer: L.Trainer) -> str | None:
    """How the training of a checkpoint's ``state`` ended under ``trainer``'s horizon; None: it goes on."""
    stopped = (state.get(STOP_KEY) or {}).get("reason")
    if stopped is not None:
        return stopped
    epochs = state["loops"]["fit_loop"]["epoch_progress"]["current"]["processed"]
    steps_done = trainer.max_steps != -1 and state["global_step"] >= trainer.max_steps
    epochs_done = trainer.max_epochs not in (None, -1) and epochs >= trainer.max_epochs
    return HORIZON if steps_done or epochs_done else None


def training_finished(checkpoint: Path, trainer: L.Trainer) -> bool:
    """Whether ``checkpoint`` ends the training ``trainer`` would run: its ``max_epochs`` or ``max_steps``, or a
    stop by early stopping or the budget (a stopped training is finished: it is never trained on)."""
    return _end(torch.load(checkpoint, map_location="cpu", weights_only=True, mmap=True), trainer) is not None


def training_outcome(last: Path, served: Path, trainer: L.Trainer) -> dict[str, Any]:
    """How a finished training ended: ``stop_reason`` (:data:`HORIZON`, :data:`EARLY_STOPPING` or
    :data:`MAX_TIME`), ``stopped_epoch`` (1-based: the epoch it stopped in, or the last of the horizon),
    ``global_step``, the horizon (``max_epochs``, ``max_steps``), and the checkpoint it serves with its epoch."""
    state = torch.load(last, map_location="cpu", weights_only=True, mmap=True)
    reason = _end(state, trainer)
    if reason is None:
        raise ValueError(f"{last}: the training is not finished")
    stop = state.get(STOP_KEY) or {}
    epochs = state["loops"]["fit_loop"]["epoch_progress"]["current"]["processed"]
    served_epoch = torch.load(served, map_location="cpu", weights_only=True, mmap=True)["epoch"] + 1
    return {
        "stop_reason": reason,
        "stopped_epoch": int(stop["epoch"]) if reason != HORIZON else int(epochs),
        "global_step": int(state["global_step"]),
        "max_epochs": trainer.max_epochs,
        "max_steps": trainer.max_steps,
        "served": served.name,
        "served_epoch": int(served_epoch),
    }


def outcome_metrics(name: str, outcome: dict[str, Any]) -> dict[str, float]:
    """The numbers of a :func:`training_outcome` as ``<name>/<key>`` metrics."""
    keys = ("stopped_epoch", "global_step", "served_epoch")
    return {f"{name}/{key}": float(outcome[key]) for key in keys}


def evaluate_checkpoint(
    cfg: DictConfig,
    stage: DictConfig,
    module: L.LightningModule,
    datamodule: L.LightningDataModule,
    checkpoint: Path,
    prefix: str,
    tracker=None,
    weights_only: bool = True,
) -> dict[str, float]:
    """``trainer.test`` of a finished checkpoint loaded into ``module`` on the data module's test split, under
    the stage's Trainer settings (no logger, callbacks or checkpoints) and thread count; the ``test/`` keys
    are returned (and logged to ``tracker``) as ``<prefix>/<key>``."""
    state = torch.load(checkpoint, map_location="cpu", weights_only=weights_only)["state_dict"]
    module.load_state_dict(state)
    trainer = instantiate(
        trainer_config(cfg, stage),
        logger=False,
        callbacks=[],
        enable_checkpointing=False,
        default_root_dir=str(checkpoint.parent),
        _convert_="all",
    )
    with torch_threads(stage.get("num_threads")):
        results = trainer.test(module, datamodule=datamodule, verbose=False)[0]
    metrics = {f"{prefix}/{k.removeprefix('test/')}": float(v) for k, v in results.items()}
    if tracker is not None:
        tracker.log_metrics(metrics)
    return metrics


def checkpoint_loads(checkpoint: Path) -> bool:
    """Whether ``checkpoint`` reads whole as a Lightning checkpoint (a truncated or overwritten file does not)."""
    try:
        state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - torch reports damage as RuntimeError, EOFError, UnpicklingError, ...
        return False
    return isinstance(state, dict) and "state_dict" in state and "loops" in state


def discard_damaged_checkpoints(name: str, checkpoint_dir: Path) -> None:
    """Delete ``last.ckpt`` and ``best.ckpt`` of ``checkpoint_dir`` where they do not load, so that a rebuild
    never reuses them. A damaged best also takes the last with it: a training resumed from the last keeps the
    old best's score (in the checkpoint callback's state) and would not write the best weights again."""
    last, best = checkpoint_dir / "last.ckpt", checkpoint_dir / "best.ckpt"
    damaged = [path for path in (last, best) if path.is_file() and not checkpoint_loads(path)]
    if best in damaged and last.is_file() and last not in damaged:
        damaged.append(last)
    for path in damaged:
        log.warning("%s checkpoint %s is damaged or depends on a damaged one: deleting it", name, path)
        path.unlink()
    if damaged:
        log.warning("%s training in %s starts again from scratch", name, checkpoint_dir.parent)


def fit_resuming(cfg: DictConfig, stage: DictConfig, name: str, module, datamodule, out_dir: Path, tracker) -> Path:
    """Fit ``module`` under the stage's Trainer, resuming from ``out_dir/checkpoints/last.ckpt`` when it exists
    and loads; a finished training (its horizon reached, or stopped early or by the budget) returns at once and
    trains nothing. A checkpoint left there that does not load is deleted first
    (:func:`discard_damaged_checkpoints`). Writes how the training ended to ``out_dir/training.json``
    (:func:`training_outcome`) and logs it (tag ``<name>.stop_reason``, metrics ``<name>/stopped_epoch`` ...) with
    ``<name>/train_wall_s``; returns the best checkpoint (else the last)."""
    checkpoint_dir = Path(out_dir) / CHECKPOINT_DIR
    discard_damaged_checkpoints(name, checkpoint_dir)
    trainer = build_trainer(cfg, stage, Path(out_dir), tracker, checkpoint_dir)
    last, best = checkpoint_dir / "last.ckpt", checkpoint_dir / "best.ckpt"
    resume = last if last.is_file() else None
    if resume and training_finished(resume, trainer):
        log.info("%s training in %s is finished: not training it again", name, out_dir)
    else:
        if resume:
            log.info("resuming %s training from %s", name, resume)
        t0 = time.perf_counter()
        with torch_threads(stage.get("num_threads")):
            trainer.fit(module, datamodule=datamodule, ckpt_path=str(resume) if resume else None)
        if tracker is not None:
            tracker.log_metrics({f"{name}/train_wall_s": time.perf_counter() - t0})
    served = best if best.is_file() else last
    if not trainer.is_global_zero:
        return served  # rank 0 writes the checkpoints and says how the training ended
    outcome = training_outcome(last, served, trainer)
    write_json(Path(out_dir) / OUTCOME, outcome, indent=1)
    log.info("%s training %s at epoch %d (serving %s)", name, outcome["stop_reason"], outcome["stopped_epoch"], served)
    if tracker is not None:
        tracker.set_tags({f"{name}.stop_reason": outcome["stop_reason"]})
        tracker.log_metrics(outcome_metrics(name, outcome))
    return served
