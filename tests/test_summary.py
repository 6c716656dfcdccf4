"""The sweep summary: the paper's layouts filled with this run's numbers, next to the published ones."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf

from conftest import synthetic_coco
from synloc_exp.evaluation.bootstrap import BootstrapSettings, PairedBootstrap
from synloc_exp.evaluation.claims import claims_report
from synloc_exp.evaluation.inputs import EvaluationInputError
from synloc_exp.io import read_json, write_json
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.sweep import assess_claims, collect_results, result_label
from synloc_exp.orchestration.validation import config_claims
from synloc_exp.reporting.summary import render

RESULTS = {
    "C": {"test/map_locsim": 0.80, "test/box_AP": 0.61, "test/box_AP_S": 0.40},
    "A1": {
        "test/map_locsim": 0.91,
        "test/map_locsim_tau5": 0.97,
        "test/box_AP": 0.72,
        "test/box_AP_S": 0.55,
        "challenge/map_locsim": 0.90,
        "test/gc_curve_mae_px": 1.5,
        "test/detect_windows_per_frame": 8.0,
    },
    "GT": {"test/map_locsim": 0.95},
    "bbox_bottom": {"test/map_locsim": 0.30},
}
STAGES = [{"experiment": "A1", "stage": "train_pose", "key": "k1", "cached": False, "wall_s": 61.0, "peak_rss_mb": 900}]


def test_ablation_summary_has_the_paper_tables_with_both_numbers():
    text = render(RESULTS, STAGES, {"sweep": "ablations"})
    assert "Table 1" in text and "Table 2" in text and "upper bound" in text
    assert "| test | A1 (this run) | 0.7200 | 91.00 | 97.00 |" in text
    assert "| challenge | A1 (this run) | -- | 90.00 | -- |" in text
    assert "| A1 (paper) | 0.9895 | 0.9128 |" in text
    assert "| ground-truth boxes (GT) | 95.00 | +4.00 | 98.86 | +1.42 |" in text
    assert "bbox-bottom position (surrogate) | 30.00 | -61.00" in text
    assert "| A1 | train_pose | k1 | built | 61.0 | 900 |" in text
    assert "| A1 | 8.00 |" in text


def test_a_tuning_sweep_gets_the_generic_tables_only():
    text = render({"A1 (tiling.delta=2)": {"test/map_locsim": 0.9}}, [], {"sweep": "baat_tuning"})
    assert "Table 2" not in text and "A1 (tiling.delta=2)" in text


def test_results_are_labelled_by_their_swept_values(tmp_path):
    from synloc_exp.io import write_json

    for i, delta in enumerate((2, 5)):
        write_json(
            tmp_path / f"{i}_A1" / "result.json",
            {
                "experiment": "A1",
                "overrides": ["+experiment=A1", f"tiling.delta={delta}", "scale=smoke"],
                "metrics": {"test/map_locsim": 0.5 + i / 10},
                "stages": [],
                "outputs": {},
            },
        )
    metrics, _, _ = collect_results(tmp_path, ["tiling.delta"])
    assert metrics == {"A1 (tiling.delta=2)": {"test/map_locsim": 0.5}, "A1 (tiling.delta=5)": {"test/map_locsim": 0.6}}
    assert result_label({"experiment": "GT"}, ["tiling.delta"]) == "GT"


# ---- claims: verdicts from a paired bootstrap, in summary.md, claims.json, MLflow and task=evaluate ----------
SPREAD = np.linspace(-1.0, 1.0, 401)  # its 2.5 % and 97.5 % quantiles are -0.95 and +0.95 exactly


def test_the_summary_shows_each_claim_and_each_arms_interval_from_the_bootstrap():
    # A1 and B1 move together over the resamples: A1 - B1 on box AP_L is 0.04 on every one; C's AP_S is
    # 0.30 +- 0.095 (the interval of 0.30 + 0.1 spread) and B2's 0.28 flat, so B2 - C spans 0.
    shared = np.random.default_rng(0).permutation(0.2 * SPREAD)
    samples = {
        "A1": {"box_AP_L": 0.24 + shared, "map_locsim": np.full(401, 0.457)},
        "B1": {"box_AP_L": 0.20 + shared},
        "C": {"box_AP_S": 0.30 + 0.1 * SPREAD},
        "B2": {"box_AP_S": np.full(401, 0.28)},
    }
    point = {"A1": {"box_AP_L": 0.24, "map_locsim": 0.457}, "B1": {"box_AP_L": 0.20}, "C": {"box_AP_S": 0.30}}
    point["B2"] = {"box_AP_S": 0.28}
    settings = BootstrapSettings(resamples=401, seed=7, level=0.95)
    bootstrap = PairedBootstrap(tuple(samples), ("box_AP_L", "map_locsim", "box_AP_S"), point, samples, settings)
    claims = config_claims(compose([], return_hydra_config=True))
    report = claims_report(claims, bootstrap, split="test", settings=settings, skipped={"GT": "no predictions"})
    text = render(RESULTS, STAGES, {"sweep": "ablations"}, claims=report)
    lines = text.splitlines()
    assert (
        "| A1 above B1 on AP_L | box_AP_L | A1 - B1 | 0.2400, 0.2000 | 0.9728, 0.1808 | +0.0400 [+0.0400, +0.0400] "
        "| > 0.0000 | holds |" in lines
    )
    assert (
        "| C weakest on small athletes (below B2) | box_AP_S | B2 - C | 0.2800, 0.3000 | 0.8220, 0.7668 | "
        "-0.0200 [-0.1150, +0.0750] | > 0.0000 | not resolved |" in lines
    )
    assert (
        "| GT boxes only slightly above A1 (within 5 points) | map_locsim | GT - A1 | --, 45.70 | 98.86, 97.44 | -- "
        "| < 5.00 | not run (GT: no predictions) |" in lines
    )
    assert any(line.startswith("| A1 above B1 on AP | box_AP | A1 - B1 |") and "not measured" in line for line in lines)
    assert "| C | -- | -- | 0.3000 [0.2050, 0.3950] |" in lines
    assert "| A1 | 0.2400 [0.0500, 0.4300] | 45.70 [45.70, 45.70] | -- |" in lines
    assert "401 resamples (seed 7)" in text and "95 % percentile intervals" in text
    assert "- GT: left out (no predictions)" in lines


def _job(sweep: Path, num: int, name: str, root: Path, predictions: list | None, logged: float, unscored=()) -> Path:
    """A job folder as an experiment leaves it: result.json, config.yaml, metrics.json, predictions_test.json."""
    job = sweep / f"{num}_{name}"
    job.mkdir(parents=True)
    if predictions is not None:
        write_json(job / "predictions_test.json", predictions)
    write_json(job / "metrics.json", {"val/score_threshold": 0.5})
    (job / "config.yaml").write_text(
        OmegaConf.to_yaml({"data": {"name": "synloc", "root": str(root)}, "task": {"box_area_reference_width": None}})
    )
    outputs = {"root": str(root), "split": "test", "predictions": {"test": str(job / "predictions_test.json")}}
    outputs |= {"threshold": 0.5, "data": {"name": "synloc"}, "frames": 0}
    result = {"experiment": name, "overrides": [f"+experiment={name}"], "metrics": {"test/map_locsim": logged}}
    result |= {"threshold": 0.5, "unscored": list(unscored), "stages": [], "outputs": {**outputs, "submissions": {}}}
    write_json(job / "result.json", result)
    return job


def shifted_detections(gt: dict, shift: float, boxes: bool = True) -> list:
    """One detection per athlete of ``gt`` at score 0.9, ``shift`` metres off in x, with its box or without."""
    return [
        {
            "image_id": a["image_id"],
            "category_id": 1,
            "score": 0.9,
            "position_on_pitch": [a["position_on_pitch"][0] + shift, a["position_on_pitch"][1]],
            **({"bbox": a["bbox"]} if boxes else {}),
        }
        for a in gt["annotations"]
    ]


def fake_sweep(tmp_path: Path) -> Path:
    """A sweep of four jobs on a 6-frame test split: A1 places every athlete exactly, with its box; B1 the same
    boxes 3 m off (LocSim 0.05^9, no match at any LocSim threshold); GT exact, without boxes (its result.json
    says 0.5, not the 1.0 its predictions score); X localized a split without ground truth."""
    root = tmp_path / "data"
    gt = synthetic_coco(sizes=[(64, 48)] * 6, people=3)
    write_json(root / "annotations" / "test.json", gt)

    sweep = tmp_path / "sweep"
    arms = {
        "A1": (shifted_detections(gt, 0.0), 1.0),
        "B1": (shifted_detections(gt, 3.0), 0.0),
        "GT": (shifted_detections(gt, 0.0, boxes=False), 0.5),
        "X": (None, float("nan")),
    }
    for num, (name, (predictions, logged)) in enumerate(arms.items()):
        _job(sweep, num, name, root, predictions, logged, unscored=["test"] if name == "X" else [])
    return sweep


CLAIMS = {
    "a1_above_b1_locsim": {
        "finding": "A1 above B1",
        "metric": "map_locsim",
        "arms": ["A1", "B1"],
        "direction": "greater",
    },
    "a1_above_b1_ap": {
        "finding": "A1 above B1 on AP",
        "metric": "box_AP",
        "arms": ["A1", "B1"],
        "direction": "greater",
    },
    "gt_above_a1_ap": {
        "finding": "GT above A1 on AP",
        "metric": "box_AP",
        "arms": ["GT", "A1"],
        "direction": "greater",
    },
    "x_above_a1": {"finding": "X above A1", "metric": "map_locsim", "arms": ["X", "A1"], "direction": "greater"},
    "c_above_a1": {"finding": "C above A1", "metric": "map_locsim", "arms": ["C", "A1"], "direction": "greater"},
}


def test_the_sweep_judges_the_claims_from_its_jobs_files_into_summary_claims_json_and_mlflow(
    tmp_path, monkeypatch, caplog
):
    from synloc_exp.orchestration.sweep import PARENT_ENV, SweepTracking
    from synloc_exp.orchestration.tracking import MlflowTracker

    sweep = fake_sweep(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    parent = MlflowTracker.start(uri, "synloc-exp", run_name="sweep:ablations")
    monkeypatch.setenv(PARENT_ENV, parent.run_id)
    config = OmegaConf.create(
        {
            "hydra": {"sweep": {"dir": str(sweep)}, "sweeper": {"params": {"+experiment": "A1,B1,GT,X"}}},
            "bootstrap": {"enabled": True, "split": "test", "resamples": 50, "seed": 0, "level": 0.95},
            "claims": CLAIMS,
        }
    )
    tracking = SweepTracking("ablations", uri, "synloc-exp", str(tmp_path / "latest"))
    tracking.write_summary(config, final=True)
    report = read_json(sweep / "claims.json")
    verdicts = {c["id"]: c for c in report["claims"]}
    mismatch = [r.getMessage() for r in caplog.records if "in the bootstrap" in r.getMessage()]
    assert mismatch == ["GT test/map_locsim: 1.000000 in the bootstrap, 0.500000 in its result.json"]
    # Every resample of the frames: A1 scores 1, B1 0 on mAP-LocSim; both have perfect boxes (box AP 1).
    assert verdicts["a1_above_b1_locsim"]["verdict"] == "holds"
    assert (verdicts["a1_above_b1_locsim"]["diff"], verdicts["a1_above_b1_locsim"]["lo"]) == (1.0, 1.0)
    assert verdicts["a1_above_b1_ap"]["verdict"] == "contradicted"
    assert (verdicts["a1_above_b1_ap"]["lo"], verdicts["a1_above_b1_ap"]["hi"]) == (0.0, 0.0)
    assert (
        verdicts["gt_above_a1_ap"]["verdict"] == "not measured"
        and verdicts["gt_above_a1_ap"]["note"] == "GT has no box_AP"
    )
    assert verdicts["x_above_a1"]["note"] == "X: test has no ground truth, not scored"
    assert verdicts["c_above_a1"]["note"] == "C: not in this run"
    assert report["skipped"] == {"X": "test has no ground truth, not scored"}
    assert report["intervals"]["B1"]["map_locsim"] == {"point": 0.0, "lo": 0.0, "hi": 0.0}
    summary = (sweep / "summary.md").read_text().splitlines()
    assert (
        "| A1 above B1 | map_locsim | A1 - B1 | 100.00, 0.00 | --, -- | +100.00 [+100.00, +100.00] | > 0.00 | holds |"
        in summary
    )
    assert any(line.startswith("| A1 | 100.00 [100.00, 100.00] |") for line in summary)
    assert "- X: left out (test has no ground truth, not scored)" in summary
    client = MlflowClient(uri)
    logged = client.get_run(parent.run_id).data.metrics
    assert logged["claim/a1_above_b1_locsim/diff"] == 1.0 and logged["claim/a1_above_b1_ap/hi"] == 0.0
    assert "claim/c_above_a1/diff" not in logged
    assert "claims.json" in {a.path for a in client.list_artifacts(parent.run_id)}


def test_task_evaluate_judges_the_claims_of_a_sweep_folder_or_of_named_run_folders(tmp_path, capsys):
    from synloc_exp.orchestration.tracking import NullTracker
    from synloc_exp.tasks.evaluate import run

    sweep = fake_sweep(tmp_path)
    for arms in (str(sweep), {"A1": str(sweep / "0_A1"), "B1": str(sweep / "1_B1")}):
        out = tmp_path / "evaluate"
        cfg = compose(["task=evaluate", "bootstrap.resamples=20", f"paths.output_dir={out}"])
        OmegaConf.update(cfg, "task.arms", arms)
        OmegaConf.update(cfg, "claims", {k: CLAIMS[k] for k in ("a1_above_b1_locsim", "c_above_a1")}, merge=False)
        metrics = run(cfg, NullTracker())
        assert metrics == {
            "claim/a1_above_b1_locsim/diff": 1.0,
            "claim/a1_above_b1_locsim/lo": 1.0,
            "claim/a1_above_b1_locsim/hi": 1.0,
        }
        verdicts = [c["verdict"] for c in read_json(out / "claims.json")["claims"]]
        assert verdicts == ["holds", "not run"]
        assert "+100.00 [+100.00, +100.00] | > 0.00 | holds |" in (out / "claims.md").read_text()
        assert "| A1 above B1 | map_locsim | A1 - B1 |" in capsys.readouterr().out


def test_an_arm_folder_without_its_result_file_is_named():
    with pytest.raises(EvaluationInputError, match="no result.json: expected an experiment's output folder"):
        assess_claims({"A1": Path("/nonexistent/run")}, (), BootstrapSettings(resamples=2), "test")


def test_task_evaluate_names_a_bad_arms_value(tmp_path):
    from synloc_exp.orchestration.tracking import NullTracker
    from synloc_exp.orchestration.validation import ConfigError
    from synloc_exp.tasks.evaluate import run

    cfg = compose(["task=evaluate", "task.arms={A1: null}", f"paths.output_dir={tmp_path}"])
    with pytest.raises(
        ConfigError, match=r"config key 'task.arms': expected a sweep folder, or a map .* got \{'A1': None\}"
    ):
        run(cfg, NullTracker())
