"""The real entry point in subprocesses: --cfg job, the experiment form, convert_scenes, inspect_data logged to
a temporary MLflow database; and a failing task marked FAILED. Few runs: each costs seconds of imports."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]


def _ok(result: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert result.returncode == 0, f"exit {result.returncode}\nstdout:\n{result.stdout}\nstderr:\n{result.stderr}"
    return result


# --- composing only (no task runs, fast) ----------------------------------------------------------------


def test_cfg_job_prints_the_config(cli, tmp_path):
    result = _ok(cli("task=inspect_data", "--cfg", "job", cwd=tmp_path))
    cfg = yaml.safe_load(result.stdout)
    assert "task:" in result.stdout.splitlines()
    assert cfg["task"]["name"] == "inspect_data" and cfg["task"]["fn"] == "synloc_exp.tasks.inspect_data.run"
    assert "hydra" not in cfg
    assert not (tmp_path / "outputs").exists() and not list(tmp_path.iterdir()), "--cfg must not run anything"


def test_cfg_job_resolves_the_default_tracking_uri_from_any_cwd(cli, tmp_path):
    result = _ok(cli("--cfg", "job", "--resolve", cwd=tmp_path, env={"MLFLOW_TRACKING_URI": None}))
    cfg = yaml.safe_load(result.stdout)
    assert cfg["logger"]["tracking_uri"] == f"sqlite:///{ROOT}/mlflow.db"
    assert cfg["paths"]["root"] == str(ROOT)


def test_cfg_job_tracking_uri_from_environment(cli, tmp_path):
    uri = f"sqlite:///{tmp_path}/other.db"
    result = _ok(cli("--cfg", "job", "--resolve", cwd=tmp_path, env={"MLFLOW_TRACKING_URI": uri}))
    assert yaml.safe_load(result.stdout)["logger"]["tracking_uri"] == uri


def test_experiment_without_plus_is_refused(cli, tmp_path):
    result = cli("experiment=A1", "--cfg", "job", cwd=tmp_path)
    assert result.returncode != 0
    assert "experiment" in result.stderr


# --- real tasks -----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("cli")


@pytest.fixture(scope="module")
def tracking_uri(workdir) -> str:
    return f"sqlite:///{workdir / 'mlflow.db'}"


@pytest.fixture(scope="module")
def cli_converted(cli, workdir, example_dir):
    """``task=convert_scenes`` through the CLI, tracking off; returns (root, completed process)."""
    out = workdir / "converted"
    result = cli(
        "task=convert_scenes",
        f"task.source={example_dir}",
        f"task.out={out}",
        "logger=none",
        f"hydra.run.dir={workdir / 'run_convert'}",
        cwd=workdir,
    )
    return out, result


def test_convert_scenes_cli(cli_converted, converted_example):
    out, result = cli_converted
    _ok(result)
    written = json.loads((out / "annotations" / "val.json").read_text())
    assert written == json.loads((converted_example / "annotations" / "val.json").read_text())
    assert (out / "val" / "000000.jpg").is_file()
    assert "25 people" in result.stdout


def _single_run(uri: str, experiment_name: str):
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name(experiment_name)
    assert experiment is not None, f"no MLflow experiment {experiment_name!r} in {uri}"
    runs = client.search_runs([experiment.experiment_id])
    assert len(runs) == 1, f"expected one run, found {len(runs)}"
    return client, runs[0]


def test_inspect_data_end_to_end(cli, cli_converted, workdir, tracking_uri):
    from synloc_exp.data import dataset_fingerprint

    root, converted = cli_converted
    _ok(converted)
    run_dir = workdir / "run_inspect"
    result = _ok(
        cli(
            "task=inspect_data",
            "data=synloc",
            f"data.root={root}",
            "split=val",
            "logger.experiment_name=inspect",
            f"hydra.run.dir={run_dir}",
            cwd=workdir,
            env={"MLFLOW_TRACKING_URI": tracking_uri},
        )
    )
    client, run = _single_run(tracking_uri, "inspect")
    assert run.info.status == "FINISHED"
    assert run.info.run_id in result.stdout and str(run_dir) in result.stdout
    assert run.data.metrics["val/images"] == 1
    assert run.data.metrics["val/people"] == 25
    assert 0 <= run.data.metrics["val/share_small"] <= 1
    params = run.data.params
    assert params["task.name"] == "inspect_data" and params["data.name"] == "synloc"
    assert params["data.root"] == str(root) and params["seed"] == "0"
    assert params["logger.tracking_uri"] == tracking_uri
    # The checkout's commit (others may commit while the test runs: HEAD or one of its ancestors).
    commit = run.data.tags["git_commit"].removesuffix("-dirty")
    assert re.fullmatch("[0-9a-f]{40}", commit), run.data.tags["git_commit"]
    ancestor = subprocess.run(["git", "merge-base", "--is-ancestor", commit, "HEAD"], cwd=ROOT, capture_output=True)
    assert ancestor.returncode == 0, f"{commit} is not a commit of this checkout"
    assert run.data.tags["task"] == "inspect_data" and run.data.tags["dataset"] == "synloc"
    assert run.data.tags["data_fingerprint"] == dataset_fingerprint(root, "val")
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"inspect_val.png", "config.yaml"} <= artifacts
    plot = Path(client.download_artifacts(run.info.run_id, "inspect_val.png", str(workdir)))
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    config = yaml.safe_load(Path(client.download_artifacts(run.info.run_id, "config.yaml", str(workdir))).read_text())
    assert config["data"]["root"] == str(root) and config["paths"]["output_dir"] == str(run_dir)
    assert (run_dir / "config.yaml").is_file()
    # The artifacts of a local database live beside it, not in the project.
    assert Path(run.info.artifact_uri.removeprefix("file://")).is_relative_to(workdir)


def test_failing_task_marks_the_run_failed(workdir, tracking_uri, capsys):
    """The runner the CLI calls, in process (a second CLI run would cost seconds of imports for no more)."""
    from synloc_exp.orchestration.config import compose
    from synloc_exp.orchestration.runner import run_task

    missing = workdir / "nonexistent"
    run_dir = workdir / "run_fail"
    cfg = compose(
        [
            "task=inspect_data",
            "data=synloc",
            f"data.root={missing}",
            f"logger.tracking_uri={tracking_uri}",
            "logger.experiment_name=failing",
            f"paths.output_dir={run_dir}",
        ]
    )
    with pytest.raises(FileNotFoundError) as info:
        run_task(cfg)
    # The message names what is missing and the layout expected there.
    message = str(info.value)
    assert f"{missing}/annotations/val.json" in message
    assert "<root>/annotations/<split>.json" in message and "<root>/<split>/NNNNNN.jpg" in message
    assert f"output: {run_dir}" in capsys.readouterr().out
    client, run = _single_run(tracking_uri, "failing")
    assert run.info.status == "FAILED"
    assert run.data.tags["error"].startswith("FileNotFoundError")
    assert "<root>/annotations/<split>.json" in run.data.tags["error"]
    assert "error.txt" in {a.path for a in client.list_artifacts(run.info.run_id)}
