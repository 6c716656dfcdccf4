"""Experiment tracking: a small tracker over one MLflow run, and a no-op twin for tests and notebooks.

The tracker talks to MLflow through an explicit ``MlflowClient(tracking_uri)``: no global active run, no
implicit ``./mlruns``; child runs (training stages, sweep members) are ordinary runs tagged with
``mlflow.parentRunId``. Artifacts go to ``<project root>/mlartifacts`` unless the experiment already exists
on a server with its own artifact store.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import subprocess
import time
import traceback
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

PARAM_VALUE_LIMIT = 6000
BATCH = 100


def git_commit(root: str | os.PathLike) -> str:
    """The checkout's commit, with ``-dirty`` when tracked files differ; ``unknown`` outside git."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=root, capture_output=True, text=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"{commit}-dirty" if dirty else commit


def _local_artifact_root(tracking_uri: str) -> str | None:
    """``file://<db folder>/mlartifacts`` for a sqlite tracking URI, None for servers."""
    prefix = "sqlite:///"
    if not tracking_uri.startswith(prefix):
        return None
    return (Path(tracking_uri[len(prefix) :]).parent / "mlartifacts").resolve().as_uri()


def ensure_experiment(tracking_uri: str, name: str) -> str:
    """Create the database (schema migration in this process) and the experiment; return its id."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri)
    experiment = client.get_experiment_by_name(name)
    if experiment is not None:
        return experiment.experiment_id
    try:
        return client.create_experiment(name, artifact_location=_local_artifact_root(tracking_uri))
    except Exception:  # another process created it between the two calls
        experiment = client.get_experiment_by_name(name)
        if experiment is None:
            raise
        return experiment.experiment_id


class NullTracker:
    """Same interface as :class:`MlflowTracker`; records metrics in memory, writes nothing."""

    run_id: str | None = None

    def __init__(self) -> None:
        self.metrics: dict[str, float] = {}
        self.params: dict[str, Any] = {}
        self.tags: dict[str, str] = {}
        self.artifacts: list[str] = []

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        self.metrics.update({k: float(v) for k, v in metrics.items()})

    def log_params(self, params: Mapping[str, Any]) -> None:
        self.params.update(params)

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        self.tags.update({k: str(v) for k, v in tags.items()})

    def log_artifact(self, local_path: str | os.PathLike, artifact_path: str | None = None) -> None:
        self.artifacts.append(str(Path(artifact_path or "") / Path(local_path).name))

    def log_artifacts(self, local_dir: str | os.PathLike, artifact_path: str | None = None) -> None:
        self.artifacts.append(str(Path(artifact_path or "") / Path(local_dir).name))

    def log_figure(self, figure, name: str) -> None:
        import matplotlib.pyplot as plt

        self.artifacts.append(name)
        plt.close(figure)

    def log_dict(self, obj: Any, name: str) -> None:
        self.artifacts.append(name)

    def log_text(self, text: str, name: str) -> None:
        self.artifacts.append(name)

    @contextlib.contextmanager
    def child(self, run_name: str, tags: Mapping[str, Any] | None = None) -> Iterator[NullTracker]:
        yield NullTracker()

    def lightning_logger(self):
        return None

    def finish(self, status: str = "FINISHED") -> None:
        return None

    def fail(self, error: BaseException) -> None:
        return None


class MlflowTracker:
    """One MLflow run. Create with :meth:`start` (a new run) or :meth:`attach` (an existing run id)."""

    def __init__(self, tracking_uri: str, experiment_id: str, run_id: str):
        from mlflow.tracking import MlflowClient

        self.tracking_uri = tracking_uri
        self.experiment_id = experiment_id
        self.run_id = run_id
        self.client = MlflowClient(tracking_uri)

    @classmethod
    def start(
        cls,
        tracking_uri: str,
        experiment_name: str,
        run_name: str | None = None,
        tags: Mapping[str, Any] | None = None,
        parent_run_id: str | None = None,
    ) -> MlflowTracker:
        from mlflow.tracking import MlflowClient

        experiment_id = ensure_experiment(tracking_uri, experiment_name)
        all_tags = {k: str(v) for k, v in (tags or {}).items()}
        if parent_run_id:
            all_tags["mlflow.parentRunId"] = parent_run_id
        run = MlflowClient(tracking_uri).create_run(experiment_id, tags=all_tags, run_name=run_name)
        return cls(tracking_uri, experiment_id, run.info.run_id)

    @classmethod
    def attach(cls, tracking_uri: str, run_id: str) -> MlflowTracker:
        from mlflow.tracking import MlflowClient

        run = MlflowClient(tracking_uri).get_run(run_id)
        return cls(tracking_uri, run.info.experiment_id, run_id)

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        entries = []
        for key, value in metrics.items():
            value = float(value)
            if not math.isfinite(value):
                log.warning("metric %s is %s; logged as NaN", key, value)
                value = float("nan")
            entries.append(Metric(key, value, now, step or 0))
        for i in range(0, len(entries), BATCH):
            self.client.log_batch(self.run_id, metrics=entries[i : i + BATCH])

    def log_params(self, params: Mapping[str, Any]) -> None:
        from mlflow.entities import Param

        entries = []
        for key, value in params.items():
            text = "None" if value is None else str(value)
            if len(text) > PARAM_VALUE_LIMIT:
                text = text[: PARAM_VALUE_LIMIT - 3] + "..."
            entries.append(Param(key, text))
        for i in range(0, len(entries), BATCH):
            self.client.log_batch(self.run_id, params=entries[i : i + BATCH])

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        from mlflow.entities import RunTag

        entries = [RunTag(k, str(v)) for k, v in tags.items()]
        for i in range(0, len(entries), BATCH):
            self.client.log_batch(self.run_id, tags=entries[i : i + BATCH])

    def log_artifact(self, local_path: str | os.PathLike, artifact_path: str | None = None) -> None:
        self.client.log_artifact(self.run_id, str(local_path), artifact_path)

    def log_artifacts(self, local_dir: str | os.PathLike, artifact_path: str | None = None) -> None:
        self.client.log_artifacts(self.run_id, str(local_dir), artifact_path)

    def log_figure(self, figure, name: str) -> None:
        import matplotlib.pyplot as plt

        self.client.log_figure(self.run_id, figure, name)
        plt.close(figure)

    def log_dict(self, obj: Any, name: str) -> None:
        self.client.log_dict(self.run_id, obj, name)

    def log_text(self, text: str, name: str) -> None:
        self.client.log_text(self.run_id, text, name)

    @contextlib.contextmanager
    def child(self, run_name: str, tags: Mapping[str, Any] | None = None) -> Iterator[MlflowTracker]:
        """A nested run under this one, FINISHED on success and FAILED (with the error) on exception."""
        run = self.client.create_run(
            self.experiment_id,
            tags={**{k: str(v) for k, v in (tags or {}).items()}, "mlflow.parentRunId": self.run_id},
            run_name=run_name,
        )
        child = MlflowTracker(self.tracking_uri, self.experiment_id, run.info.run_id)
        try:
            yield child
        except BaseException as err:
            child.fail(err)
            raise
        child.finish()

    def lightning_logger(self, log_model: bool = False):
        """Lightning's MLFlowLogger writing into this run (explicit URI: never ``./mlruns``)."""
        experiment = self.client.get_experiment(self.experiment_id)
        return _run_preserving_logger_class()(
            experiment_name=experiment.name,
            tracking_uri=self.tracking_uri,
            run_id=self.run_id,
            log_model=log_model,
        )

    def finish(self, status: str = "FINISHED") -> None:
        self.client.set_terminated(self.run_id, status)

    def fail(self, error: BaseException) -> None:
        text = "".join(traceback.format_exception(error))
        try:
            self.set_tags({"error": f"{type(error).__name__}: {error}"[:5000]})
            self.log_text(text, "error.txt")
        finally:
            self.client.set_terminated(self.run_id, "FAILED")


def _run_preserving_logger_class():
    from lightning.pytorch.loggers import MLFlowLogger

    class RunPreservingMLFlowLogger(MLFlowLogger):
        """Leaves the run's status to the tracker: Lightning would mark it FINISHED after ``fit``."""

        def finalize(self, status: str = "success") -> None:
            return None

    return RunPreservingMLFlowLogger
