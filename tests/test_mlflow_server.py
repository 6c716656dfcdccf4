"""What `make ui` shows: runs logged by the tracker, read back through a real MLflow server's REST API."""

from __future__ import annotations

import json
import urllib.request
from pathlib import Path

import matplotlib.pyplot as plt
import pytest

from conftest import mlflow_server
from synloc_exp.orchestration.tracking import MlflowTracker


def _post(base: str, path: str, body: dict) -> dict:
    request = urllib.request.Request(
        base + path, data=json.dumps(body).encode(), headers={"Content-Type": "application/json"}
    )
    with urllib.request.urlopen(request, timeout=10) as response:
        return json.loads(response.read())


def _get(base: str, path: str) -> dict:
    with urllib.request.urlopen(base + path, timeout=10) as response:
        return json.loads(response.read())


@pytest.fixture
def logged_runs(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    parent = MlflowTracker.start(uri, "synloc-test", run_name="sweep:ablations", tags={"sweep": "ablations"})
    with parent.child("A1", tags={"experiment": "A1"}) as child:
        child.log_params({"tiling.strategy": "baat", "seed": 0})
        child.log_metrics({"test/map_locsim": 0.91, "test/box_AP_S": 0.7})
        fig, ax = plt.subplots()
        ax.plot([0, 1], [0, 1])
        child.log_figure(fig, "pr_curve.png")
        child_id = child.run_id
    try:
        with parent.child("C", tags={"experiment": "C"}) as failing:
            failing_id = failing.run_id
            raise RuntimeError("detector exploded")
    except RuntimeError:
        pass
    parent.finish()
    return uri, tmp_path, parent.run_id, child_id, failing_id


def test_runs_are_served_by_the_mlflow_rest_api(logged_runs):
    uri, tmp_path, parent_id, child_id, failing_id = logged_runs
    with mlflow_server("server", uri, tmp_path) as base:
        experiment = _get(base, "/api/2.0/mlflow/experiments/get-by-name?experiment_name=synloc-test")["experiment"]
        runs = _post(base, "/api/2.0/mlflow/runs/search", {"experiment_ids": [experiment["experiment_id"]]})["runs"]
        by_id = {run["info"]["run_id"]: run for run in runs}
        assert set(by_id) == {parent_id, child_id, failing_id}
        child = by_id[child_id]
        tags = {t["key"]: t["value"] for t in child["data"]["tags"]}
        assert tags["mlflow.parentRunId"] == parent_id and tags["experiment"] == "A1"
        metrics = {m["key"]: m["value"] for m in child["data"]["metrics"]}
        assert metrics["test/map_locsim"] == pytest.approx(0.91)
        params = {p["key"]: p["value"] for p in child["data"]["params"]}
        assert params["tiling.strategy"] == "baat"
        assert child["info"]["status"] == "FINISHED"
        failed = by_id[failing_id]
        assert failed["info"]["status"] == "FAILED"
        assert "detector exploded" in {t["key"]: t["value"] for t in failed["data"]["tags"]}["error"]
        artifacts = _get(base, f"/api/2.0/mlflow/artifacts/list?run_id={child_id}")
        assert "pr_curve.png" in {f["path"] for f in artifacts.get("files", [])}
        assert Path(tmp_path / "mlartifacts").is_dir()
