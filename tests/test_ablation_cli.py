"""The user's workflow through the real CLI: the smoke ablation sweep, what lands in MLflow, the summary, reruns."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from conftest import run_in_workspace
from locsim_reference import devkit_map_locsim

ARMS = {"C", "B1", "B2", "A1", "A2", "GT", "bbox_bottom"}


def _percent(value: float) -> str:
    """LocSim as the summary prints it (x 100, two decimals), "--" for NaN."""
    return "--" if math.isnan(value) else f"{100 * value:.2f}"


def _artifact_json(client: MlflowClient, run_id: str, path: str, dst: Path):
    dst.mkdir(parents=True, exist_ok=True)
    return json.loads(Path(client.download_artifacts(run_id, path, str(dst))).read_text())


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
    # The embedded benchmark's own layout carries the challenge's ground truth, so it is scored here (the
    # release's published form, without it, is tests/test_release_run.py's).
    assert all("challenge/map_locsim" in run.data.metrics for run in arms.values())
    # What each arm logged is its metrics.json, and its mAP-LocSim the devkit's on its own predictions.
    (gt_path,) = (tmp_path / "data").rglob("annotations/test.json")
    gt = json.loads(gt_path.read_text())
    for name, run in arms.items():
        written = _artifact_json(client, run.info.run_id, "metrics.json", tmp_path / "artifacts" / name)
        logged = run.data.metrics
        assert all(logged[k] == v or (math.isnan(v) and math.isnan(logged[k])) for k, v in written.items()), name
        predictions = _artifact_json(
            client, run.info.run_id, "predictions/predictions_test.json", tmp_path / "artifacts" / name
        )
        assert logged["test/map_locsim"] == pytest.approx(devkit_map_locsim(gt, predictions), abs=1e-12), name
        assert logged["test/bbox_surrogate_map_locsim"] == pytest.approx(
            devkit_map_locsim(gt, predictions, surrogate=True), abs=1e-6
        ), name
    # The bbox_bottom arm places each athlete at its box's bottom centre: its mAP-LocSim is its surrogate.
    bottom = arms["bbox_bottom"].data.metrics
    assert bottom["test/map_locsim"] == pytest.approx(bottom["test/bbox_surrogate_map_locsim"], abs=1e-6)
    assert "test/gc_curve_mae_px" in arms["A1"].data.metrics
    # Training stages ran once each, as child runs of the experiment that first needed them.
    training = [r for r in runs if r.data.tags.get("stage") in ("train_detector", "train_pose")]
    assert sorted(r.data.tags["stage"] for r in training) == ["train_detector", "train_detector", "train_pose"]
    summary = (tmp_path / "outputs" / "ablations" / "summary.md").read_text()
    for heading in ("Table 1", "Table 2", "upper bound", "Stages"):
        assert heading in summary
    # The summary prints this run's numbers, not the paper's: Table 1's A1 row is A1's logged metrics.
    a1 = arms["A1"].data.metrics
    row = (
        f"| test | A1 (this run) | {a1['test/box_AP']:.4f} | {_percent(a1['test/map_locsim'])} | "
        f"{_percent(a1['test/map_locsim_tau5'])} |"
    )
    assert row in summary.splitlines()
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
    assert result["experiment"] == "A1"
    (gt_path,) = (tmp_path / "data").rglob("annotations/test.json")
    predictions = json.loads((tmp_path / "run" / "predictions_test.json").read_text())
    expected = devkit_map_locsim(json.loads(gt_path.read_text()), predictions)
    assert result["metrics"]["test/map_locsim"] == pytest.approx(expected, abs=1e-12)
    written = json.loads((tmp_path / "run" / "metrics.json").read_text())
    # metrics.json holds the evaluation; result.json adds the stages' throughput.
    assert written and all(
        result["metrics"][k] == v or (math.isnan(v) and math.isnan(result["metrics"][k])) for k, v in written.items()
    )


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
