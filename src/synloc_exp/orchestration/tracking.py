"""Experiment tracking: a small tracker over one MLflow run, and a no-op twin for tests and notebooks.

The tracker talks to MLflow through an explicit ``MlflowClient(tracking_uri)``: no global active run, no
implicit ``./mlruns``; child runs (training stages, sweep members) are ordinary runs tagged with
``mlflow.parentRunId``. Artifacts go to ``<project root>/mlartifacts`` unless the experiment already exists
on a server with its own artifact store.

Every run records the process that owns it (``synloc.pid``, ``synloc.host``, ``synloc.process_start``). A run
ends FINISHED, FAILED on an error, or KILLED on Ctrl+C or SIGTERM; one whose process died without a word
(SIGKILL, out of memory) is marked KILLED by the next start of the same stage or sweep, which links it as
``synloc.previous_run_id``.

Under DDP every rank runs the task (Lightning re-launches the script per rank); only global rank 0 records it:
on the other ranks :meth:`MlflowTracker.start` and :meth:`MlflowTracker.attach` give a :class:`NullTracker`.

For the UI, the project's experiments are model-training experiments (``mlflow.experimentKind``), and a run
records the splits it reads as dataset inputs (the runs table's Dataset column). MLflow 3.18's UI picks its
view from a per-browser GenAI / Model training switch rather than from that tag: :func:`ui_url` is the
address that opens the runs table.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import socket
import subprocess
import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from filelock import FileLock

from synloc_exp.orchestration.stages import is_global_zero

log = logging.getLogger(__name__)

PARAM_VALUE_LIMIT = 6000
BATCH = 100
PARENT_TAG = "mlflow.parentRunId"
PID_TAG = "synloc.pid"
HOST_TAG = "synloc.host"
START_TAG = "synloc.process_start"
PREVIOUS_TAG = "synloc.previous_run_id"
# MLflow's experiment kind, set from its UI's kind selector (values: custom_model_development, genai_development, ...).
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
MODEL_TRAINING = "custom_model_development"
DATASET_CONTEXT_TAG = "mlflow.data.context"
DESCRIPTION_TAG = "mlflow.note.content"  # the run's description in the UI

_prepared_stores: set[str] = set()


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


def _sqlite_path(tracking_uri: str) -> Path | None:
    prefix = "sqlite:///"
    return Path(tracking_uri[len(prefix) :]) if tracking_uri.startswith(prefix) else None


def _local_artifact_root(tracking_uri: str) -> str | None:
    """``file://<db folder>/mlartifacts`` for a sqlite tracking URI, None for servers."""
    db = _sqlite_path(tracking_uri)
    return None if db is None else (db.parent / "mlartifacts").resolve().as_uri()


def prepare_tracking_store(tracking_uri: str) -> None:
    """Create (and migrate to the current schema) a SQLite tracking database, once per process.

    MLflow builds the schema when a process first opens an empty database; processes doing it at the same
    time (parallel jobs on a fresh database) crash in alembic's migration, so it happens under ``<db>.lock``.
    Servers and other databases are left to MLflow.
    """
    if tracking_uri in _prepared_stores:
        return
    db = _sqlite_path(tracking_uri)
    if db is not None:
        from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore

        with FileLock(f"{db}.lock"):
            SqlAlchemyStore(tracking_uri, _local_artifact_root(tracking_uri))
    _prepared_stores.add(tracking_uri)


def _client(tracking_uri: str):
    """An ``MlflowClient`` on a prepared store: every client of this module is opened here."""
    from mlflow.tracking import MlflowClient

    prepare_tracking_store(tracking_uri)
    return MlflowClient(tracking_uri)


def interrupted(error: BaseException | None) -> bool:
    """Whether ``error`` is Ctrl+C or SIGTERM, or was raised while handling one (Lightning answers Ctrl+C
    with ``SystemExit(1)``)."""
    while error is not None:
        if isinstance(error, KeyboardInterrupt):
            return True
        error = error.__cause__ or error.__context__
    return False


def _process_start(pid: int) -> str:
    """When process ``pid`` started (boot id and start tick from /proc), so that a reused pid does not pass
    for the run's owner; empty without /proc, where only the pid is compared."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return ""
    return f"{boot}/{stat.rsplit(')', 1)[1].split()[19]}"


def _owner_tags() -> dict[str, str]:
    pid = os.getpid()
    return {PID_TAG: str(pid), HOST_TAG: socket.gethostname(), START_TAG: _process_start(pid)}


def _owner_gone(tags: Mapping[str, str]) -> bool:
    """Whether the process that owns a run has ended; False when that cannot be known (another host, or a
    run without owner tags)."""
    if PID_TAG not in tags or tags.get(HOST_TAG) != socket.gethostname():
        return False
    pid = int(tags[PID_TAG])
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        pass
    return tags.get(START_TAG, "") != _process_start(pid)


def _close_dead_runs(client, experiment_id: str, run_name: str | None, tags: Mapping[str, str]) -> str | None:
    """Mark KILLED the RUNNING runs of the stage about to start whose process is gone, with the RUNNING runs
    under them whose process is gone too; return the newest of the former.

    The same stage: the same run name and ``stage_key`` tag (a cached stage, whichever experiment builds it),
    or the same run name and parent (a sweep's parent run, an experiment).
    """
    if not run_name:
        return None
    key = "stage_key" if "stage_key" in tags else PARENT_TAG
    running = client.search_runs(
        [experiment_id], "attributes.status = 'RUNNING'", order_by=["attributes.start_time ASC"]
    )
    dead = [
        run
        for run in running
        if run.info.run_name == run_name and run.data.tags.get(key) == tags.get(key) and _owner_gone(run.data.tags)
    ]
    closed = {run.info.run_id for run in dead}
    for run in running:  # oldest first, so a parent is closed before the runs under it
        if run.data.tags.get(PARENT_TAG) in closed and _owner_gone(run.data.tags):
            closed.add(run.info.run_id)
    for run_id in closed:
        client.set_terminated(run_id, "KILLED")
    return dead[-1].info.run_id if dead else None


def _create_run(client, experiment_id: str, run_name: str | None, tags: Mapping[str, Any]) -> str:
    """A new run owned by this process, linked to the dead run of the same stage it replaces."""
    tags = {k: str(v) for k, v in tags.items()}
    previous = _close_dead_runs(client, experiment_id, run_name, tags)
    tags.update(_owner_tags())
    if previous:
        tags[PREVIOUS_TAG] = previous
    return client.create_run(experiment_id, tags=tags, run_name=run_name).info.run_id


def ensure_experiment(tracking_uri: str, name: str) -> str:
    """Create the database (see :func:`prepare_tracking_store`) and the experiment; return its id.

    The experiment is marked a model-training one (:data:`EXPERIMENT_KIND_TAG`), also when it exists without
    a kind (made by an older version); a kind someone set is left as it is.
    """
    client = _client(tracking_uri)
    experiment = client.get_experiment_by_name(name)
    if experiment is None:
        try:
            return client.create_experiment(
                name, artifact_location=_local_artifact_root(tracking_uri), tags={EXPERIMENT_KIND_TAG: MODEL_TRAINING}
            )
        except Exception:  # another process created it between the two calls
            experiment = client.get_experiment_by_name(name)
            if experiment is None:
                raise
    if EXPERIMENT_KIND_TAG not in experiment.tags:
        client.set_experiment_tag(experiment.experiment_id, EXPERIMENT_KIND_TAG, MODEL_TRAINING)
    return experiment.experiment_id


def ui_url(server: str, experiment_id: str, run_id: str | None = None) -> str:
    """The page of an experiment's runs table (or of one run) in the MLflow UI at ``server``
    (``http://127.0.0.1:5000``), in the Model training view. Opened without it, MLflow 3.18 shows every
    experiment in its GenAI view (traces, prompts) until the browser's switch is flipped, whatever its kind."""
    page = f"experiments/{experiment_id}/runs" + (f"/{run_id}" if run_id else "")
    return f"{server.rstrip('/')}/#/{page}?workflowType=machine_learning"


def dataset_inputs(datasets: Sequence[Mapping[str, str]]) -> list:
    """MLflow dataset inputs for ``datasets``: mappings with ``name``, ``digest`` (the data's fingerprint, at
    most 36 characters), ``source`` (a local path) and ``context`` (the split: train, val, test, ...).

    Metadata only (``MetaDataset``): no rows are read or stored.
    """
    from mlflow.data.meta_dataset import MetaDataset
    from mlflow.data.sources import LocalArtifactDatasetSource
    from mlflow.entities import Dataset, DatasetInput, InputTag

    inputs = []
    for entry in datasets:
        source = LocalArtifactDatasetSource(str(entry["source"]))
        dataset = MetaDataset(source, name=entry["name"], digest=entry["digest"])
        inputs.append(DatasetInput(Dataset(**dataset.to_dict()), [InputTag(DATASET_CONTEXT_TAG, entry["context"])]))
    return inputs


class NullTracker:
    """Same interface as :class:`MlflowTracker`; records metrics in memory, writes nothing."""

    run_id: str | None = None

    def __init__(self) -> None:
        self.metrics: dict[str, float] = {}
        self.params: dict[str, Any] = {}
        self.tags: dict[str, str] = {}
        self.datasets: list[dict[str, str]] = []
        self.artifacts: list[str] = []

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        self.metrics.update({k: float(v) for k, v in metrics.items()})

    def log_params(self, params: Mapping[str, Any]) -> None:
        self.params.update(params)

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        self.tags.update({k: str(v) for k, v in tags.items()})

    def log_datasets(self, datasets: Sequence[Mapping[str, str]]) -> None:
        self.datasets.extend(dict(entry) for entry in datasets)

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
        self.tracking_uri = tracking_uri
        self.experiment_id = experiment_id
        self.run_id = run_id
        self.client = _client(tracking_uri)

    @classmethod
    def start(
        cls,
        tracking_uri: str,
        experiment_name: str,
        run_name: str | None = None,
        tags: Mapping[str, Any] | None = None,
        parent_run_id: str | None = None,
    ) -> MlflowTracker | NullTracker:
        if not is_global_zero():
            return NullTracker()
        experiment_id = ensure_experiment(tracking_uri, experiment_name)
        all_tags = dict(tags or {})
        if parent_run_id:
            all_tags[PARENT_TAG] = parent_run_id
        run_id = _create_run(_client(tracking_uri), experiment_id, run_name, all_tags)
        return cls(tracking_uri, experiment_id, run_id)

    @classmethod
    def attach(cls, tracking_uri: str, run_id: str) -> MlflowTracker | NullTracker:
        if not is_global_zero():
            return NullTracker()
        run = _client(tracking_uri).get_run(run_id)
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

    def log_datasets(self, datasets: Sequence[Mapping[str, str]]) -> None:
        """Record the splits the run reads as its dataset inputs (see :func:`dataset_inputs`)."""
        self.client.log_inputs(self.run_id, datasets=dataset_inputs(datasets))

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
        """A nested run under this one, FINISHED on success, else closed by :meth:`fail`."""
        run_id = _create_run(self.client, self.experiment_id, run_name, {**(tags or {}), PARENT_TAG: self.run_id})
        child = MlflowTracker(self.tracking_uri, self.experiment_id, run_id)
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
        """Close the run with ``error`` and its traceback: KILLED after Ctrl+C or SIGTERM, else FAILED."""
        text = "".join(traceback.format_exception(error))
        try:
            self.set_tags({"error": f"{type(error).__name__}: {error}"[:5000]})
            self.log_text(text, "error.txt")
        finally:
            self.client.set_terminated(self.run_id, "KILLED" if interrupted(error) else "FAILED")


def _run_preserving_logger_class():
    from lightning.pytorch.loggers import MLFlowLogger

    class RunPreservingMLFlowLogger(MLFlowLogger):
        """Leaves the run's status to the tracker: Lightning would mark it FINISHED after ``fit``."""

        def finalize(self, status: str = "success") -> None:
            return None

    return RunPreservingMLFlowLogger
