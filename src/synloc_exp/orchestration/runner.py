"""Run one task under a tracker: the fixed shape every CLI invocation goes through."""

from __future__ import annotations

import contextlib
import importlib
import logging
import signal
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from synloc_exp.data.format import SynLocFormatError
from synloc_exp.data.release import ReleaseError
from synloc_exp.evaluation.inputs import EvaluationInputError
from synloc_exp.io import atomic_write
from synloc_exp.machine import machine_tags
from synloc_exp.orchestration.config import flatten
from synloc_exp.orchestration.specs import prepare_data
from synloc_exp.orchestration.tracking import MlflowTracker, NullTracker, git_commit
from synloc_exp.orchestration.validation import ConfigError, validate_config
from synloc_exp.training.trainer import seed_all

log = logging.getLogger(__name__)

TaskFn = Callable[[DictConfig, Any], dict[str, float]]

# Errors whose message says what is wrong with the user's input and where: the entry point prints the message
# alone (the traceback of the code that found it says nothing more); HYDRA_FULL_ERROR=1 shows it.
BAD_INPUT_ERRORS = (SynLocFormatError, EvaluationInputError, ConfigError, ReleaseError, FileNotFoundError)
BAD_INPUT_EXIT_CODE = 2


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the process is, like Ctrl+C: the open runs are closed as KILLED."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated(f"received {signal.Signals(signum).name}")


@contextlib.contextmanager
def sigterm_raises() -> Iterator[None]:
    """Within, SIGTERM raises :class:`Terminated` (by default it ends the process with no cleanup at all)."""
    if threading.current_thread() is not threading.main_thread():  # only the main thread may set handlers
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def resolve_task(dotted: str) -> TaskFn:
    """``package.module.function`` -> the function; a clear error for a wrong name."""
    module_name, _, attr = dotted.rpartition(".")
    try:
        return getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError, ValueError) as err:
        raise ValueError(f"task.fn={dotted!r}: cannot import this function ({err})") from err


def run_tags(cfg: DictConfig) -> dict[str, str]:
    tags = {
        "task": cfg.task.name,
        "scale": cfg.get("scale_name", ""),
        "dataset": cfg.data.name,
        "git_commit": git_commit(cfg.paths.root),
        **machine_tags(),
    }
    tags.update({str(k): str(v) for k, v in (cfg.get("tags") or {}).items()})
    return tags


# Config nodes that are no run's parameters: the claims judge a sweep (its summary and parent run), they do not
# change what a run computes, and they would add ~90 columns to every run.
UNLOGGED_NODES = ("claims",)


def run_params(cfg: DictConfig) -> dict[str, object]:
    """The resolved config as MLflow params, without :data:`UNLOGGED_NODES` (the artifact keeps them)."""
    return {k: v for k, v in flatten(cfg).items() if k.split(".", 1)[0] not in UNLOGGED_NODES}


def open_tracker(cfg: DictConfig):
    if not cfg.logger.enabled:
        return NullTracker()
    return MlflowTracker.start(
        cfg.logger.tracking_uri,
        cfg.logger.experiment_name,
        run_name=cfg.logger.get("run_name") or cfg.task.get("experiment") or cfg.task.name,
        tags=run_tags(cfg),
        parent_run_id=cfg.logger.get("parent_run_id"),
    )


def save_resolved_config(cfg: DictConfig, output_dir: Path) -> Path:
    path = output_dir / "config.yaml"
    with atomic_write(path) as handle:
        handle.write(OmegaConf.to_yaml(cfg, resolve=True))
    return path


def run_task(cfg: DictConfig, tracker=None) -> dict[str, float]:
    """Seed, open the run, call ``cfg.task.fn``, log its metrics; on exception the run ends FAILED with the
    error, or KILLED on Ctrl+C or SIGTERM."""
    with sigterm_raises():
        return _run_task(cfg, tracker)


def _run_task(cfg: DictConfig, tracker) -> dict[str, float]:
    validate_config(cfg)  # a bad value is named before any run opens or any model trains
    fn = resolve_task(cfg.task.fn)
    output_dir = Path(cfg.paths.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    seed_all(cfg.seed)
    tracker = tracker or open_tracker(cfg)
    try:
        tracker.log_params(run_params(cfg))
        tracker.log_artifact(save_resolved_config(cfg, output_dir))
        prepare_data(cfg)  # every split the task will read, generated or checked before any work
        metrics = fn(cfg, tracker) or {}
        tracker.log_metrics(metrics)
    except BaseException as err:
        log.error("task %s failed: %s (output: %s)", cfg.task.name, err, output_dir)
        tracker.fail(err)
        print(f"output: {output_dir}")
        raise
    tracker.finish()
    print(f"output: {output_dir}")
    if tracker.run_id:
        print(f"mlflow run: {tracker.run_id} ({cfg.logger.tracking_uri})")
    return metrics
