"""``task=evaluate`` on an experiment's run folder gives the experiment's own metrics: one evaluation
function behind every metric name (smoke experiments end to end through the CLI)."""

from __future__ import annotations

import json
import math

import pytest
from mlflow.tracking import MlflowClient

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
    return root, run, MlflowClient(uri)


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
    assert {f"predictions_{s}.json" for s in ("val", "test", "challenge")} <= {p.name for p in run_dir.iterdir()}
    assert json.loads((run_dir / "predictions_test.json").read_text())
    experiment = json.loads((run_dir / "metrics.json").read_text())
    expected = _test_metrics(experiment)
    assert {"test/map_locsim", "test/map_locsim_tau5", "test/bbox_surrogate_map_locsim", "test/gc_pearson"} <= set(
        expected
    )
    assert ("test/box_AP_S" in expected) == (arm == "A1")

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


def test_the_gt_arm_scores_something(workspace):
    root, _, _ = workspace
    metrics = json.loads((root / "GT" / "metrics.json").read_text())
    # The one-epoch smoke pose model may match no athlete above the val-chosen threshold; the geometric
    # consistency is reported all the same (its values: tests/test_evaluation_consistency.py).
    assert metrics["test/map_locsim"] > 0
    assert {"test/gc_num_matched", "test/gc_pearson", "test/gc_near_field_mae_px"} <= metrics.keys()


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
