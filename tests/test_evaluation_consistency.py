"""Geometric consistency (paper section 5.2) and the ``task=evaluate`` command."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

from synloc_exp.evaluation import (  # noqa: E402
    displacement_curves,
    evaluate_locsim,
    geometric_consistency,
    plot_geometric_consistency,
    read_submission,
)

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "locsim"
GT_PATH = FIXTURES / "gt.json"


def exact_predictions(gt: dict, pelvis_scale: float = 1.0) -> list[dict]:
    """Predictions at the ground truth: the 2D keypoints the devkit projected from keypoints_3d (stored in the
    fixture by ``tools/make_locsim_fixtures.py``), the pelvis optionally moved towards the ground point
    (``pelvis_scale`` < 1 shortens the displacement). The reference curve is computed by the project's own
    camera model, so agreement tests it against the devkit's projection."""
    out = []
    for ann in gt["annotations"]:
        pelvis, ground = (np.asarray(p, dtype=np.float64)[:2] for p in ann["keypoints"])
        pelvis = ground + pelvis_scale * (pelvis - ground)
        out.append(
            {
                "image_id": ann["image_id"],
                "category_id": 1,
                "score": 0.9,
                "position_on_pitch": ann["position_on_pitch"],
                "keypoints": [*pelvis.tolist(), 1.0, *ground.tolist(), 1.0],
            }
        )
    return out


@pytest.fixture(scope="module")
def gt() -> dict:
    return json.loads(GT_PATH.read_text())


def test_predictions_at_the_ground_truth_are_consistent(gt):
    result = geometric_consistency(gt, exact_predictions(gt), near_field=(30.0, 45.0))
    m = result.metrics
    assert m["num_matched"] == len(gt["annotations"])
    # The stored keypoints are rounded to 1e-6 px; the two camera models agree to well below a millipixel.
    assert m["curve_mae_px"] < 1e-4 and abs(m["bias_px"]) < 1e-4 and m["near_field_mae_px"] < 1e-4
    assert m["pearson"] == pytest.approx(1.0, abs=1e-9) and m["curve_pearson"] == pytest.approx(1.0, abs=1e-9)
    assert result.distance.min() > 0 and (result.reference > 0).all()


def test_a_shortened_displacement_shows_as_negative_bias(gt):
    result = geometric_consistency(gt, exact_predictions(gt, pelvis_scale=0.8), near_field=(30.0, 45.0))
    m = result.metrics
    assert m["bias_px"] == pytest.approx(-0.2 * result.reference.mean(), rel=1e-6)
    assert m["curve_mae_px"] > 0.5
    near = (result.distance >= 30) & (result.distance < 45)
    assert m["near_field_mae_px"] == pytest.approx(0.2 * result.reference[near].mean(), rel=1e-6)


def test_score_threshold_keeps_only_confident_matches(gt):
    predictions = exact_predictions(gt)
    for k, p in enumerate(predictions):
        p["score"] = 0.2 if k % 2 else 0.9
    result = geometric_consistency(gt, predictions, score_threshold=0.5)
    assert result.metrics["num_matched"] == (len(predictions) + 1) // 2


def test_displacement_curves_are_binned_medians():
    distance = np.array([7.2, 7.9, 8.5, 10.1, 10.2, 10.3])
    predicted = np.array([10.0, 12.0, 9.0, 5.0, 6.0, 100.0])
    reference = np.array([11.0, 11.0, 9.5, 5.0, 5.0, 5.0])
    curves = displacement_curves(distance, predicted, reference, bin_width=1.0, near_field=(7.0, 9.0))
    np.testing.assert_array_equal(curves.bin_edges, [7.0, 8.0, 9.0, 10.0, 11.0])
    np.testing.assert_array_equal(curves.bin_count, [2, 1, 0, 3])
    np.testing.assert_array_equal(curves.predicted_median[[0, 1, 3]], [11.0, 9.0, 6.0])
    m = curves.metrics
    assert m["num_bins"] == 3
    assert m["curve_mae_px"] == pytest.approx((0.0 + 0.5 + 1.0) / 3)
    assert m["bias_px"] == pytest.approx((predicted - reference).mean())
    assert m["near_field_mae_px"] == pytest.approx((1.0 + 1.0 + 0.5) / 3)
    with pytest.raises(ValueError, match="bin_width"):
        displacement_curves(distance, predicted, reference, bin_width=0)


def test_the_plot_draws_both_curves(gt):
    fig = plot_geometric_consistency(geometric_consistency(gt, exact_predictions(gt, 0.9)))
    labels = [line.get_label() for line in fig.axes[0].get_lines()]
    assert labels == ["reference (projected 3D GT)", "predicted"]
    assert "MAE" in fig.axes[0].get_title()


# ---- task=evaluate -----------------------------------------------------------------------------------------
def _task_cfg(tmp_path: Path, predictions: Path, *extra: str):
    from synloc_exp.orchestration.config import compose

    return compose(
        [
            "task=evaluate",
            f"task.gt={GT_PATH}",
            f"task.predictions={predictions}",
            "logger=none",
            f"paths.output_dir={tmp_path}",
            *extra,
        ]
    )


def test_the_evaluate_task_logs_metrics_figure_and_submission(tmp_path, gt, capsys):
    from synloc_exp.orchestration.tracking import NullTracker
    from synloc_exp.tasks.evaluate import run

    cases = json.loads((FIXTURES / "cases.json").read_text())["cases"]
    case = next(c for c in cases if c["name"] == "keypoint_tau1")
    predictions = tmp_path / "predictions.json"
    predictions.write_text(json.dumps(case["results"]))
    tracker = NullTracker()
    metrics = run(
        _task_cfg(
            tmp_path,
            predictions,
            "task.position_from_keypoint_index=1",
            f"task.submission={tmp_path / 'submission.zip'}",
        ),
        tracker,
    )
    assert metrics["val/map_locsim"] == pytest.approx(case["stats"][0], abs=1e-6)
    assert "val/map_locsim_tau5" in metrics and "val/box_AP" in metrics and "val/bbox_surrogate_map_locsim" in metrics
    assert "val/gc_curve_mae_px" in metrics
    assert json.loads((tmp_path / "metrics.json").read_text()) == pytest.approx(metrics, nan_ok=True)
    assert {"geometric_consistency_val.png", "metrics.json", "submission.zip"} <= {
        Path(a).name for a in tracker.artifacts
    }
    assert tracker.tags["threshold_from"] == "best_f1"
    _, metadata = read_submission(tmp_path / "submission.zip")
    assert metadata == {"score_threshold": metrics["val/score_threshold"], "position_from_keypoint_index": 1}
    printed = capsys.readouterr().out
    assert "LocSim tau=1" in printed and "map_locsim" in printed

    # val -> test: the threshold chosen above is applied unchanged (here to the same file, at tau 5 too)
    test_dir = tmp_path / "test"
    tracker = NullTracker()
    again = run(
        _task_cfg(
            test_dir,
            predictions,
            "task.position_from_keypoint_index=1",
            f"task.val_metrics={tmp_path / 'metrics.json'}",
            "task.boxes=false",
            "task.bbox_surrogate=false",
            "task.geometric_consistency=false",
        ),
        tracker,
    )
    assert tracker.tags["threshold_from"] == "val_metrics"
    assert again["val/score_threshold_tau5"] == metrics["val/score_threshold"]
    expected = evaluate_locsim(
        copy.deepcopy(gt),
        case["results"],
        tau=5.0,
        position_from_keypoint_index=1,
        score_threshold=metrics["val/score_threshold"],
    )
    assert again["val/f1_tau5"] == pytest.approx(expected["f1"], abs=1e-12)
    assert not any(k.startswith("val/box_") for k in again)


def test_the_evaluate_task_needs_predictions(tmp_path):
    from synloc_exp.orchestration.tracking import NullTracker
    from synloc_exp.tasks.evaluate import run

    cfg = _task_cfg(tmp_path, tmp_path / "x.json")
    cfg.task.predictions = None
    with pytest.raises(ValueError, match="task.predictions"):
        run(cfg, NullTracker())


@pytest.mark.slow
def test_the_evaluate_command_logs_to_mlflow(tmp_path, cli):
    from mlflow.tracking import MlflowClient

    cases = json.loads((FIXTURES / "cases.json").read_text())["cases"]
    case = next(c for c in cases if c["name"] == "position_good_tau1")
    predictions = tmp_path / "predictions.json"
    predictions.write_text(json.dumps(case["results"]))
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    done = cli(
        "task=evaluate",
        f"task.gt={GT_PATH}",
        f"task.predictions={predictions}",
        f"paths.output_dir={tmp_path / 'out'}",
        f"logger.tracking_uri={uri}",
        cwd=tmp_path,
        env={"MLFLOW_TRACKING_URI": uri},
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "LocSim tau=1" in done.stdout
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("synloc-exp").experiment_id])
    assert len(runs) == 1
    logged = runs[0].data.metrics
    artifacts = {a.path for a in client.list_artifacts(runs[0].info.run_id)}
    assert "metrics.json" in artifacts and "geometric_consistency_val.png" not in artifacts  # no keypoints
    assert logged["val/map_locsim"] == pytest.approx(case["stats"][0], abs=1e-9)
