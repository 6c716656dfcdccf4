"""The user's workflow through the real CLI: the smoke ablation sweep, what lands in MLflow, the summary, reruns."""

from __future__ import annotations

import json

import pytest
from mlflow.tracking import MlflowClient

from conftest import run_in_workspace

ARMS = {"C", "B1", "B2", "A1", "A2", "GT", "bbox_bottom"}


@pytest.mark.slow
def test_smoke_ablation_sweep_end_to_end(tmp_path):
    first = run_in_workspace(["+sweeps=ablations", "scale=smoke"], tmp_path, timeout=1500)
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    experiment = client.get_experiment_by_name("synloc-exp")
    runs = client.search_runs([experiment.experiment_id], max_results=1000)
    parents = [r for r in runs if r.info.run_name == "sweep:ablations"]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    parent_id = parents[0].info.run_id
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent_id]
    arms = {r.data.tags.get("experiment"): r for r in children if r.data.tags.get("task") == "experiment"}
    assert set(arms) == ARMS
    for name, run in arms.items():
        assert run.info.status == "FINISHED", name
        for key in ("test/map_locsim", "test/map_locsim_tau5", "test/frame_accuracy", "val/score_threshold"):
            assert key in run.data.metrics, (name, key)
        assert run.data.params["task.experiment"] == name
        assert run.data.tags["git_commit"] and run.data.tags["scale"] == "smoke"
        artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
        assert {"config.yaml", "predictions", "submission", "pr_curve.png", "metrics.json"} <= artifacts, name
    assert "test/box_AP_S" in arms["A1"].data.metrics and "test/box_AP_S" not in arms["GT"].data.metrics
    assert "test/gc_curve_mae_px" in arms["A1"].data.metrics
    # Training stages ran once each, as child runs of the experiment that first needed them.
    training = [r for r in runs if r.data.tags.get("stage") in ("train_detector", "train_pose")]
    assert sorted(r.data.tags["stage"] for r in training) == ["train_detector", "train_detector", "train_pose"]
    summary = (tmp_path / "outputs" / "ablations" / "summary.md").read_text()
    for heading in ("Table 1", "Table 2", "upper bound", "Stages"):
        assert heading in summary
    assert "A1 (this run)" in summary and "97.44" in summary
    assert "summary.md" in {a.path for a in client.list_artifacts(parent_id)}

    second = run_in_workspace(["+sweeps=ablations", "scale=smoke"], tmp_path, timeout=900)
    latest = max((tmp_path / "outputs" / "ablations").glob("*/"), key=lambda p: p.stat().st_mtime)
    stages = [s for p in latest.glob("*/stages.json") for s in json.loads(p.read_text())]
    assert stages and all(s["cached"] for s in stages)
    assert second < first


@pytest.mark.slow
def test_one_experiment_at_smoke_scale_through_the_cli(tmp_path):
    run_in_workspace(["+experiment=A1", "scale=smoke", f"hydra.run.dir={tmp_path / 'run'}"], tmp_path, timeout=600)
    assert (tmp_path / "run" / "submission_test.zip").is_file()
    result = json.loads((tmp_path / "run" / "result.json").read_text())
    assert result["experiment"] == "A1" and 0.0 <= result["metrics"]["test/map_locsim"] <= 1.0


def test_localize_then_evaluate_through_the_cli(tmp_path):
    # The localizer's documented commands; the models come from the stage cache (trained here at smoke scale,
    # too briefly to score above the default 0.05, hence every box is kept).
    predictions = tmp_path / "predictions_test.json"
    run_in_workspace(
        [
            "task=localize",
            "tiling=baat",
            "split=test",
            "scale=smoke",
            "tiling.score_threshold=0",
            f"task.predictions={predictions}",
        ],
        tmp_path,
        timeout=600,
    )
    results = json.loads(predictions.read_text())
    assert results and {"image_id", "score", "bbox", "keypoints", "position_on_pitch"} <= set(results[0])
    run_dir = tmp_path / "evaluate"
    run_in_workspace(
        ["task=evaluate", f"task.predictions={predictions}", "split=test", "scale=smoke", f"hydra.run.dir={run_dir}"],
        tmp_path,
        timeout=300,
    )
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert 0.0 <= metrics["test/map_locsim"] <= 1.0 and "test/box_AP50" in metrics
