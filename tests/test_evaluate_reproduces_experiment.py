"""``task=evaluate`` on an experiment's run folder gives the experiment's own metrics: one evaluation
function behind every metric name (smoke experiments end to end through the CLI). The experiment's numbers are
the devkit's mAP-LocSim of its predictions (tests/locsim_reference.py, computed apart from the package), and
the GT arm's box-bottom surrogate is the one of the ground-truth boxes themselves."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from locsim_reference import devkit_map_locsim

# Logged by the experiment only: how fast its stages ran, not what its predictions score.
THROUGHPUT = ("/detect_", "/localize_")
# A1 keeps every box (threshold 0) so that the smoke detector's predictions are not empty. The GT arm's
# predictions carry the ground-truth boxes, whose box AP the experiment does not report.
ARMS = {"A1": (["tiling.score_threshold=0"], []), "GT": ([], ["task.boxes=false"])}


def _test_metrics(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k.startswith("test/") and not any(t in k for t in THROUGHPUT)}


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(a[k] == b[k] or (math.isnan(a[k]) and math.isnan(b[k])) for k in a)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory, cli):
    root = tmp_path_factory.mktemp("experiments")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    paths = [
        f"paths.data_dir={root / 'data'}",
        f"paths.cache_dir={root / 'cache'}",
        f"paths.outputs_dir={root / 'out'}",
    ]

    def run(*args: str) -> None:
        done = cli(*args, "scale=smoke", *paths, cwd=root, env={"MLFLOW_TRACKING_URI": uri}, timeout=600)
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]

    for arm, (overrides, _) in ARMS.items():
        run(f"+experiment={arm}", *overrides, f"hydra.run.dir={root / arm}")
    # The GT arm placing each athlete at its box's bottom centre: no model at all, so its numbers are known.
    run(
        "+experiment=GT",
        "pipeline.position=bbox_bottom",
        "logger.run_name=GT_bbox",
        f"hydra.run.dir={root / 'GT_bbox'}",
    )
    return root, run, MlflowClient(uri)


def _test_gt(root) -> dict:
    """The test split's annotation file the experiments scored against (the smoke synthetic data)."""
    (path,) = (root / "data").rglob("annotations/test.json")
    return json.loads(path.read_text())


def _logged(client: MlflowClient, run_name: str) -> dict:
    runs = client.search_runs(
        [client.get_experiment_by_name("synloc-exp").experiment_id], f"attributes.run_name = '{run_name}'"
    )
    assert len(runs) == 1, run_name
    return _test_metrics(runs[0].data.metrics)


@pytest.mark.parametrize("arm", sorted(ARMS))
def test_evaluate_with_the_val_predictions_reproduces_the_experiment(workspace, arm):
    root, run, client = workspace
    run_dir = root / arm
    assert {f"predictions_{s}.json" for s in ("val", "test")} <= {p.name for p in run_dir.iterdir()}
    predictions = json.loads((run_dir / "predictions_test.json").read_text())
    assert predictions
    experiment = json.loads((run_dir / "metrics.json").read_text())
    expected = _test_metrics(experiment)
    assert ("test/box_AP_S" in expected) == (arm == "A1")
    # The experiment's numbers are the devkit's on its own predictions (mAP does not depend on the threshold).
    gt = _test_gt(root)
    assert expected["test/map_locsim"] == pytest.approx(devkit_map_locsim(gt, predictions, 1.0), abs=1e-12)
    assert expected["test/map_locsim_tau5"] == pytest.approx(devkit_map_locsim(gt, predictions, 5.0), abs=1e-12)
    surrogate = devkit_map_locsim(gt, predictions, 1.0, surrogate=True)
    assert expected["test/bbox_surrogate_map_locsim"] == pytest.approx(surrogate, abs=1e-6)  # float32 rays
    assert "test/gc_pearson" in expected
    # What the experiment logged to MLflow is what it wrote to metrics.json.
    assert _same(_logged(client, arm), expected)

    name = f"evaluate-{arm}"
    run(
        "task=evaluate",
        "split=test",
        f"task.predictions={run_dir / 'predictions_test.json'}",
        f"task.val_predictions={run_dir / 'predictions_val.json'}",
        *ARMS[arm][1],
        f"logger.run_name={name}",
        f"hydra.run.dir={root / name}",
    )
    got = json.loads((root / name / "metrics.json").read_text())
    assert _same(_test_metrics(got), expected)
    assert got["val/score_threshold"] == experiment["val/score_threshold"]
    # The same names and values land in MLflow for both runs.
    assert _same(_logged(client, name), _logged(client, arm))


def test_the_gt_arm_at_the_box_bottom_scores_the_ground_truth_boxes_surrogate(workspace):
    root, _, client = workspace
    gt = _test_gt(root)
    predictions = json.loads((root / "GT_bbox" / "predictions_test.json").read_text())
    # One result per annotated person, its box the annotation's and its score 1: the upper-bound arm.
    expected_boxes = np.array(sorted((a["image_id"], *a["bbox"]) for a in gt["annotations"]))
    np.testing.assert_allclose(np.array(sorted((r["image_id"], *r["bbox"]) for r in predictions)), expected_boxes)
    assert {r["score"] for r in predictions} == {1.0}
    # Its positions are the box bottoms, so both its mAP-LocSim and its surrogate are the devkit's box-bottom
    # surrogate of the ground-truth boxes themselves (the devkit ray-casts in float32).
    truth = [{"image_id": a["image_id"], "category_id": 1, "bbox": a["bbox"], "score": 1.0} for a in gt["annotations"]]
    known = devkit_map_locsim(gt, truth, 1.0, surrogate=True)
    metrics = json.loads((root / "GT_bbox" / "metrics.json").read_text())
    assert metrics["test/map_locsim"] == pytest.approx(known, abs=1e-6)
    assert metrics["test/bbox_surrogate_map_locsim"] == pytest.approx(known, abs=1e-6)
    assert metrics["test/map_locsim_tau5"] == pytest.approx(devkit_map_locsim(gt, truth, 5.0, surrogate=True), abs=1e-6)
    assert _same(_logged(client, "GT_bbox"), _test_metrics(metrics))


def test_evaluate_accepts_the_experiments_metrics_file_as_val_metrics(workspace):
    root, run, _ = workspace
    run_dir = root / "GT"
    run(
        "task=evaluate",
        "split=test",
        f"task.predictions={run_dir / 'predictions_test.json'}",
        f"task.val_metrics={run_dir / 'metrics.json'}",
        "task.boxes=false",
        f"hydra.run.dir={root / 'evaluate_from_metrics'}",
    )
    got = json.loads((root / "evaluate_from_metrics" / "metrics.json").read_text())
    assert _same(_test_metrics(got), _test_metrics(json.loads((run_dir / "metrics.json").read_text())))
