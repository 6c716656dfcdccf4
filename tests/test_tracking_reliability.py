"""Tracking under real processes: parallel starts on a fresh database, runs closed as KILLED when their process
is interrupted or dies, and found again (and linked) by the next start of the same stage or sweep."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf

from synloc_exp.orchestration.runner import run_task
from synloc_exp.orchestration.tracking import MlflowTracker

EXPERIMENT = "reliability"

# Waits at a start line so that the processes open the brand-new database at the same moment; everything
# slow to import is imported before it.
RACER = """
import sys, time
from pathlib import Path
import alembic.command, mlflow.store.tracking.sqlalchemy_store, mlflow.tracking
from synloc_exp.orchestration.tracking import MlflowTracker

uri, ready, go, name = sys.argv[1:]
Path(ready).touch()
while not Path(go).exists():
    time.sleep(0.001)
MlflowTracker.start(uri, "reliability", run_name=name).finish()
"""

# A sweep parent, one of its jobs and that job's training stage, all RUNNING until the process is killed.
OWNER = """
import json, sys, time
from synloc_exp.orchestration.tracking import MlflowTracker

uri = sys.argv[1]
sweep = MlflowTracker.start(uri, "reliability", run_name="sweep:ablations")
job = MlflowTracker.start(uri, "reliability", run_name="A1", parent_run_id=sweep.run_id)
with job.child("train_detector", tags={"stage_key": "detector-1234"}) as stage:
    print(json.dumps({"sweep": sweep.run_id, "job": job.run_id, "stage": stage.run_id}), flush=True)
    time.sleep(300)
"""

# run_task with a task that opens a training stage and waits there for a signal.
TASK = """
import json, sys, time
from omegaconf import OmegaConf
from synloc_exp.orchestration.runner import run_task
from synloc_exp.orchestration.tracking import MlflowTracker

def waiting_task(cfg, tracker):
    with tracker.child("train_detector", tags={"stage_key": "detector-1234"}) as stage:
        print(json.dumps({"run": tracker.run_id, "stage": stage.run_id}), flush=True)
        time.sleep(300)

uri, out = sys.argv[1:]
cfg = OmegaConf.create({"task": {"name": "wait", "fn": "__main__.waiting_task"}, "seed": 0,
                        "paths": {"output_dir": out}, "logger": {"tracking_uri": uri}})
run_task(cfg, MlflowTracker.start(uri, "reliability", run_name="A1"))
"""

# A sweep's launching process: the parent run is open while the jobs run.
SWEEP = """
import os, pickle, sys, time
from omegaconf import OmegaConf
from synloc_exp.orchestration.sweep import PARENT_ENV, SweepTracking

uri, folder = sys.argv[1:]
callback = SweepTracking("ablations", uri, "reliability", summary_dir=folder)
callback.on_multirun_start(OmegaConf.create({"paths": {"root": folder}, "hydra": {"sweep": {"dir": folder}}}))
pickle.dumps(callback)  # what the submitit and joblib launchers do with it
print(os.environ[PARENT_ENV], flush=True)
time.sleep(300)
"""


# Ctrl+C reaches a process started from a terminal; one started in the background by a non-interactive shell (as
# a CI script may run the suite) inherits SIGINT ignored, and Python then installs no handler. Every child
# restores Python's, as a terminal would have it.
RESTORE_SIGINT = "import signal; signal.signal(signal.SIGINT, signal.default_int_handler)\n"


def _python(code: str, *args) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", RESTORE_SIGINT + code, *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _first_line(process: subprocess.Popen) -> str:
    line = process.stdout.readline()
    if not line:
        process.wait(30)
        pytest.fail(f"the process ended before it was ready: {process.stderr.read()[-3000:]}")
    return line


def _run(uri: str, run_id: str):
    return MlflowClient(uri).get_run(run_id)


@pytest.fixture
def uri(tmp_path) -> str:
    return f"sqlite:///{tmp_path / 'mlflow.db'}"


def test_parallel_starts_on_a_fresh_database_all_succeed(tmp_path, uri):
    go = tmp_path / "go"
    names = ["A1", "B2", "C"]
    racers = [_python(RACER, uri, tmp_path / f"ready-{name}", go, name) for name in names]
    deadline = time.time() + 120
    while not all((tmp_path / f"ready-{name}").exists() for name in names):
        assert time.time() < deadline and all(r.poll() is None for r in racers), "a racer did not get ready"
        time.sleep(0.01)
    go.touch()
    errors = [racer.communicate(timeout=120)[1] for racer in racers]
    assert [racer.returncode for racer in racers] == [0, 0, 0], "\n".join(e[-2000:] for e in errors)
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name(EXPERIMENT).experiment_id])
    assert sorted(run.info.run_name for run in runs) == names
    assert {run.info.status for run in runs} == {"FINISHED"}
    assert (tmp_path / "mlflow.db.lock").exists()


def test_a_killed_process_leaves_runs_the_next_start_of_the_same_stage_closes_and_links(uri):
    owner = _python(OWNER, uri)
    ids = json.loads(_first_line(owner))
    owner.kill()
    owner.wait(30)
    assert {_run(uri, run_id).info.status for run_id in ids.values()} == {"RUNNING"}

    # Another experiment builds the same cached stage: the dead stage run is closed, the others are not its.
    other = MlflowTracker.start(uri, EXPERIMENT, run_name="B2")
    with other.child("train_detector", tags={"stage_key": "detector-1234"}) as retrain:
        assert _run(uri, ids["stage"]).info.status == "KILLED"
        assert _run(uri, retrain.run_id).data.tags["synloc.previous_run_id"] == ids["stage"]
    assert _run(uri, ids["sweep"]).info.status == _run(uri, ids["job"]).info.status == "RUNNING"

    # The sweep again: its dead parent is closed and linked, and so is the dead job under it.
    again = MlflowTracker.start(uri, EXPERIMENT, run_name="sweep:ablations")
    assert _run(uri, again.run_id).data.tags["synloc.previous_run_id"] == ids["sweep"]
    assert _run(uri, ids["sweep"]).info.status == _run(uri, ids["job"]).info.status == "KILLED"
    tags = _run(uri, again.run_id).data.tags
    assert (tags["synloc.pid"], tags["synloc.host"]) == (str(os.getpid()), socket.gethostname())

    # A run whose process is alive (this one) is left alone.
    twin = MlflowTracker.start(uri, EXPERIMENT, run_name="B2")
    assert _run(uri, other.run_id).info.status == "RUNNING"
    assert "synloc.previous_run_id" not in _run(uri, twin.run_id).data.tags


def test_a_reused_pid_is_not_taken_for_the_owner_and_runs_without_an_owner_are_left_alone(uri):
    MlflowTracker.start(uri, EXPERIMENT, run_name="warm-up").finish()
    client = MlflowClient(uri)
    experiment_id = client.get_experiment_by_name(EXPERIMENT).experiment_id
    owner = {"synloc.pid": str(os.getpid()), "synloc.host": socket.gethostname(), "synloc.process_start": "x/1"}
    reused = client.create_run(experiment_id, tags=owner, run_name="C").info.run_id
    unowned = client.create_run(experiment_id, run_name="GT").info.run_id
    MlflowTracker.start(uri, EXPERIMENT, run_name="C")
    MlflowTracker.start(uri, EXPERIMENT, run_name="GT")
    assert _run(uri, reused).info.status == "KILLED"
    assert _run(uri, unowned).info.status == "RUNNING"


def task_interrupted(cfg, tracker):
    with tracker.child("train_detector", tags={"stage_key": "detector-1234"}):
        raise KeyboardInterrupt


def task_interrupted_in_lightning(cfg, tracker):
    """Lightning's trainer answers Ctrl+C with ``sys.exit(1)``."""
    with tracker.child("train_detector", tags={"stage_key": "detector-1234"}):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            sys.exit(1)


def task_failing(cfg, tracker):
    with tracker.child("train_detector", tags={"stage_key": "detector-1234"}):
        raise RuntimeError("boom")


@pytest.mark.parametrize(
    ("task", "raised", "status"),
    [
        (task_interrupted, KeyboardInterrupt, "KILLED"),
        (task_interrupted_in_lightning, SystemExit, "KILLED"),
        (task_failing, RuntimeError, "FAILED"),
    ],
    ids=["ctrl_c", "ctrl_c_in_lightning", "error"],
)
def test_run_task_ends_killed_on_an_interrupt_and_failed_on_an_error(task, raised, status, uri, tmp_path):
    cfg = OmegaConf.create(
        {
            "task": {"name": task.__name__, "fn": f"{__name__}.{task.__name__}"},
            "seed": 0,
            "paths": {"output_dir": str(tmp_path / "out")},
            "logger": {"tracking_uri": uri},
        }
    )
    tracker = MlflowTracker.start(uri, EXPERIMENT, run_name=task.__name__)
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(raised):
        run_task(cfg, tracker)
    assert signal.getsignal(signal.SIGTERM) is before
    (stage,) = MlflowClient(uri).search_runs([tracker.experiment_id], f"tags.`mlflow.parentRunId` = '{tracker.run_id}'")
    assert (_run(uri, tracker.run_id).info.status, stage.info.status) == (status, status)


def test_sigterm_ends_the_task_and_its_open_stage_killed(uri, tmp_path):
    process = _python(TASK, uri, tmp_path / "out")
    ids = json.loads(_first_line(process))
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 1, stderr[-3000:]  # an exception, not the signal's default death
    for run_id in ids.values():
        run = _run(uri, run_id)
        assert run.info.status == "KILLED"
        assert run.data.tags["error"] == "Terminated: received SIGTERM"


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stopped_sweep_leaves_its_parent_run_killed(signum, uri, tmp_path):
    process = _python(SWEEP, uri, tmp_path)
    parent_id = _first_line(process).strip()
    process.send_signal(signum)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode != 0, stderr[-3000:]
    assert _run(uri, parent_id).info.status == "KILLED", stderr[-3000:]
