"""The ablation under several seeds (sweeps/seeds.yaml): each arm's mean and spread over the seeds, and the claims
judged per seed, in summary.md, claims.json and on the sweep's parent MLflow run."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient
from omegaconf import DictConfig, OmegaConf

from conftest import run_in_workspace, synthetic_coco
from synloc_exp.io import read_json, write_json
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.sweep import PARENT_ENV, SweepTracking, metric_label, seed_arms
from synloc_exp.orchestration.tracking import MlflowTracker
from synloc_exp.reporting.summary import seed_statistics
from test_summary import _job, shifted_detections

ARMS = ("C", "B1", "B2", "A1", "A2", "GT", "bbox_bottom")
NAN = float("nan")
# The figures each job logged (its result.json), per seed: the seed tables' known answers. A1's AP_S is NaN on
# seed 1 (COCO's -1: no small athlete), so only seed 0's counts; GT has no boxes, so no box rows.
LOGGED = {
    ("A1", "0"): {"map_locsim": 0.90, "map_locsim_tau5": 0.95, "box_AP": 0.70, "box_AP_S": 0.50, "box_AP_L": 0.80},
    ("A1", "1"): {"map_locsim": 0.96, "map_locsim_tau5": 0.97, "box_AP": 0.74, "box_AP_S": NAN, "box_AP_L": 0.80},
    ("B1", "0"): {"map_locsim": 0.10, "map_locsim_tau5": 0.20, "box_AP": 0.60},
    ("B1", "1"): {"map_locsim": 0.30, "map_locsim_tau5": 0.20, "box_AP": 0.64},
    ("GT", "0"): {"map_locsim": 0.98, "map_locsim_tau5": 0.99},
    ("GT", "1"): {"map_locsim": 0.00, "map_locsim_tau5": 0.99},
}
CLAIMS = {
    "a1_above_b1": {"finding": "A1 above B1", "metric": "map_locsim", "arms": ["A1", "B1"], "direction": "greater"},
    "gt_above_b1": {"finding": "GT above B1", "metric": "map_locsim", "arms": ["GT", "B1"], "direction": "greater"},
    "a1_above_b1_ap": {
        "finding": "A1 above B1 on AP",
        "metric": "box_AP",
        "arms": ["A1", "B1"],
        "direction": "greater",
    },
    "c_above_a1": {"finding": "C above A1", "metric": "map_locsim", "arms": ["C", "A1"], "direction": "greater"},
}


def seeds_sweep(tmp_path: Path, seeds: tuple[str, ...] = ("0", "1")) -> Path:
    """Jobs of A1, B1 and GT under each seed, as the real jobs leave them (test_summary's job folders with the
    seed among the overrides), on a 6-frame test split. Predictions: A1 places every athlete exactly with its
    box, B1 the same boxes 3 m off (no match at any LocSim threshold); GT, without boxes, is exact on seed 0 and
    3 m off on seed 1."""
    root = tmp_path / "data"
    gt = synthetic_coco(sizes=[(64, 48)] * 6, people=3)
    write_json(root / "annotations" / "test.json", gt)

    sweep, num = tmp_path / "sweep", 0
    for seed in seeds:
        shifts = {"A1": (0.0, True), "B1": (3.0, True), "GT": (0.0 if seed == "0" else 3.0, False)}
        for name, (shift, boxes) in shifts.items():
            job = _job(sweep, num, f"{name}_seed{seed}", root, shifted_detections(gt, shift, boxes), 0.0)
            result = read_json(job / "result.json")
            result["experiment"] = name
            result["overrides"] = [f"seed={seed}", f"+experiment={name}", "scale=smoke"]
            result["metrics"] = {f"test/{k}": v for k, v in LOGGED[name, seed].items()}
            write_json(job / "result.json", result)
            num += 1
    return sweep


def sweep_config(sweep: Path, seeds: str = "0,1") -> DictConfig:
    return OmegaConf.create(
        {
            "hydra": {"sweep": {"dir": str(sweep)}, "sweeper": {"params": {"seed": seeds, "+experiment": "A1,B1,GT"}}},
            "bootstrap": {"enabled": True, "split": "test", "resamples": 50, "seed": 0, "level": 0.95},
            "claims": CLAIMS,
        }
    )


def _section(lines: list[str], heading: str) -> list[str]:
    """The lines under ``heading`` up to the next heading of any level."""
    start = lines.index(heading) + 1
    end = next((i for i in range(start, len(lines)) if lines[i].startswith("#")), len(lines))
    return lines[start:end]


def test_jobs_are_grouped_by_seed_under_their_arm_names(tmp_path):
    sweep = seeds_sweep(tmp_path)
    assert seed_arms(sweep, ["seed"]) == {
        seed: {arm: f"{arm} (seed={seed})" for arm in ("A1", "B1", "GT")} for seed in ("0", "1")
    }
    assert seed_arms(sweep, []) == {}
    assert metric_label("A1 (seed=1, tiling.delta=2)") == "A1 seed:1 tiling.delta:2"
    assert metric_label("bbox_bottom") == "bbox_bottom"


def test_mean_and_sample_spread_over_seeds_count_only_finite_figures():
    results = {f"{arm} (seed={seed})": {f"test/{k}": v for k, v in m.items()} for (arm, seed), m in LOGGED.items()}
    seeds = {seed: {arm: f"{arm} (seed={seed})" for arm in ("A1", "B1", "GT")} for seed in ("0", "1")}
    stats = seed_statistics(results, seeds)
    # Two figures a and b: mean (a + b) / 2, sample standard deviation |a - b| / sqrt(2).
    assert stats["A1"]["map_locsim"] == pytest.approx(
        {"mean": 0.93, "std": 0.06 / math.sqrt(2), "min": 0.90, "max": 0.96, "n": 2}, abs=1e-12
    )
    assert stats["A1"]["box_AP_L"] == pytest.approx({"mean": 0.8, "std": 0.0, "min": 0.8, "max": 0.8, "n": 2})
    ap_s = stats["A1"]["box_AP_S"]
    assert (ap_s["mean"], ap_s["n"]) == (0.5, 1) and math.isnan(ap_s["std"])
    assert stats["GT"]["map_locsim"]["std"] == pytest.approx(0.98 / math.sqrt(2), abs=1e-12)
    assert "box_AP" not in stats["GT"] and "box_AR_L" not in stats["A1"]


def test_a_seeds_sweep_reports_each_arms_spread_and_each_claim_per_seed(tmp_path, monkeypatch):
    sweep = seeds_sweep(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    parent = MlflowTracker.start(uri, "synloc-exp", run_name="sweep:seeds")
    monkeypatch.setenv(PARENT_ENV, parent.run_id)
    SweepTracking("seeds", uri, "synloc-exp", str(tmp_path / "latest")).write_summary(sweep_config(sweep), final=True)

    lines = (sweep / "summary.md").read_text().splitlines()
    assert "## Over seeds: each arm's mean and spread (test; seeds 0, 1)" in lines
    a1 = _section(lines, "### A1")
    assert "| LocSim t=1 | 93.00 | 4.24 | 90.00 - 96.00 | 2 |" in a1  # 0.06 / sqrt(2) = 4.24 points
    assert "| LocSim t=5 | 96.00 | 1.41 | 95.00 - 97.00 | 2 |" in a1
    assert "| AP@.50:.95 | 0.7200 | 0.0283 | 0.7000 - 0.7400 | 2 |" in a1
    assert "| AP_S | 0.5000 | -- | 0.5000 - 0.5000 | 1 |" in a1
    assert "| AP_L | 0.8000 | 0.0000 | 0.8000 - 0.8000 | 2 |" in a1
    gt = _section(lines, "### GT")
    assert "| LocSim t=1 | 49.00 | 69.30 | 0.00 - 98.00 | 2 |" in gt
    assert not any(line.startswith("| AP") for line in gt)
    # The per-job rows stay, each labelled with its seed.
    assert any(line.startswith("| A1 (seed=1) | 96.00 |") for line in lines)

    # Per seed, one paired bootstrap over that seed's arms: A1 scores 1 and B1 0 on every resample of both
    # seeds; GT scores 1 on seed 0 and 0 (3 m off) on seed 1; both box arms have perfect boxes.
    assert "| finding | metric | arms | seed 0 | seed 1 | mean a - b | claimed | seeds holding |" in lines
    assert "| A1 above B1 | map_locsim | A1 - B1 | holds | holds | +100.00 | > 0.00 | holds on 2 of 2 seeds |" in lines
    assert (
        "| GT above B1 | map_locsim | GT - B1 | holds | contradicted | +50.00 | > 0.00 | holds on 1 of 2 seeds |"
        in lines
    )
    assert (
        "| A1 above B1 on AP | box_AP | A1 - B1 | contradicted | contradicted | +0.0000 | > 0.0000 "
        "| holds on 0 of 2 seeds |" in lines
    )
    assert "| C above A1 | map_locsim | C - A1 | not run | not run | -- | > 0.00 | holds on 0 of 2 seeds |" in lines
    assert not any(line.startswith("## Claims: the paper's findings") for line in lines)

    report = read_json(sweep / "claims.json")
    assert report["seeds"] == ["0", "1"] and list(report["per_seed"]) == ["0", "1"]
    assert report["bootstrap"] == {"resamples": 50, "seed": 0, "level": 0.95}
    seed1 = {c["id"]: c for c in report["per_seed"]["1"]["claims"]}
    assert (seed1["gt_above_b1"]["diff"], seed1["gt_above_b1"]["lo"], seed1["gt_above_b1"]["hi"]) == (0.0, 0.0, 0.0)
    assert report["per_seed"]["0"]["intervals"]["GT"]["map_locsim"] == {"point": 1.0, "lo": 1.0, "hi": 1.0}
    over = {c["id"]: c for c in report["over_seeds"]}
    assert over["gt_above_b1"]["verdicts"] == {"0": "holds", "1": "contradicted"}
    assert (over["gt_above_b1"]["diff_mean"], over["gt_above_b1"]["holds"], over["gt_above_b1"]["seeds"]) == (0.5, 1, 2)
    assert over["c_above_a1"]["diff_mean"] is None

    client = MlflowClient(uri)
    logged = client.get_run(parent.run_id).data.metrics
    assert logged["seeds/A1/test/map_locsim/mean"] == pytest.approx(0.93, abs=1e-12)
    assert logged["seeds/A1/test/map_locsim/std"] == pytest.approx(0.06 / math.sqrt(2), abs=1e-12)
    assert logged["seeds/A1/test/box_AP_S/mean"] == 0.5 and "seeds/A1/test/box_AP_S/std" not in logged
    # A job's own figures under a name MLflow accepts (no parentheses or '=').
    assert logged["A1 seed:1/test/map_locsim"] == 0.96
    assert {"claims.json", "summary.md"} <= {a.path for a in client.list_artifacts(parent.run_id)}


def test_one_seed_finished_keeps_the_single_run_summary(tmp_path):
    sweep = seeds_sweep(tmp_path, seeds=("0",))
    SweepTracking("seeds", "", "synloc-exp", str(tmp_path / "latest"), enabled=False).write_summary(
        sweep_config(sweep, seeds="0,1"), final=True
    )
    text = (sweep / "summary.md").read_text()
    assert "Over seeds" not in text and "Claims per seed" not in text
    assert "## Claims: the paper's findings on test" in text
    assert "per_seed" not in read_json(sweep / "claims.json")


def test_the_seeds_sweep_composes_every_arm_under_three_seeds_at_smoke_scale():
    cfg = compose(["+sweeps=seeds", "scale=smoke"], return_hydra_config=True)
    assert cfg.hydra.mode.name == "MULTIRUN" and cfg.scale_name == "smoke"
    params = cfg.hydra.sweeper.params
    assert set(params) == {"seed", "+experiment"}
    assert str(params.seed).split(",") == ["0", "1", "2"]
    assert sorted(str(params["+experiment"]).split(",")) == sorted(ARMS)
    callback = cfg.hydra.callbacks.sweep
    assert callback._target_ == "synloc_exp.orchestration.sweep.SweepTracking" and callback.name == "seeds"
    outputs = Path(cfg.paths.outputs_dir)
    assert Path(callback.summary_dir) == outputs / "seeds" and Path(cfg.hydra.sweep.dir).parent == outputs / "seeds"
    # One job of the sweep: its folder names its number, arm and seed.
    job = compose(["+sweeps=seeds", "scale=smoke", "+experiment=A1", "seed=2"], return_hydra_config=True)
    OmegaConf.update(job, "hydra.job.num", 5)
    assert job.hydra.sweep.subdir == "5_A1_seed2"


@pytest.mark.slow
def test_smoke_seeds_sweep_end_to_end(tmp_path):
    # Command-line sweeps replace the file's: Hydra refuses `hydra.sweeper.params.seed=0,1` (a sweep of its own
    # config) and cannot parse `hydra.sweeper.params.+experiment=...`.
    run_in_workspace(["+sweeps=seeds", "scale=smoke", "+experiment=A1,GT", "seed=0,1"], tmp_path, timeout=1500)
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    experiment = client.get_experiment_by_name("synloc-exp")
    runs = client.search_runs([experiment.experiment_id], max_results=1000)
    (parent,) = [r for r in runs if r.info.run_name == "sweep:seeds"]
    assert parent.info.status == "FINISHED"
    (sweep,) = [p for p in (tmp_path / "outputs" / "seeds").iterdir() if p.is_dir()]
    results = {}
    for path in sweep.glob("*/result.json"):
        result = json.loads(path.read_text())
        seed = next(o.split("=", 1)[1] for o in result["overrides"] if o.startswith("seed="))
        results[result["experiment"], seed] = result
    assert set(results) == {("A1", "0"), ("A1", "1"), ("GT", "0"), ("GT", "1")}
    # Each seed trains its own pose model, shared by its two arms.
    pose = {k: next(s["key"] for s in r["stages"] if s["stage"] == "train_pose") for k, r in results.items()}
    assert pose["A1", "0"] == pose["GT", "0"] != pose["A1", "1"] == pose["GT", "1"]

    lines = (tmp_path / "outputs" / "seeds" / "summary.md").read_text().splitlines()
    assert "## Over seeds: each arm's mean and spread (test; seeds 0, 1)" in lines
    a1 = [results["A1", s]["metrics"]["test/map_locsim"] for s in ("0", "1")]
    row = f"| LocSim t=1 | {100 * sum(a1) / 2:.2f} |"
    assert any(line.startswith(row) and line.endswith("| 2 |") for line in _section(lines, "### A1"))
    assert "### GT" in lines
    assert "## Claims per seed: the paper's findings on test" in lines
    assert "| finding | metric | arms | seed 0 | seed 1 | mean a - b | claimed | seeds holding |" in lines
    (gt_row,) = [
        line for line in lines if line.startswith("| GT boxes above A1 on mAP-LocSim | map_locsim | GT - A1 |")
    ]
    assert gt_row.endswith(" of 2 seeds |")
    report = json.loads((sweep / "claims.json").read_text())
    assert list(report["per_seed"]) == ["0", "1"] and all(len(r["claims"]) == 12 for r in report["per_seed"].values())
    assert parent.data.metrics["seeds/A1/test/map_locsim/mean"] == pytest.approx(sum(a1) / 2, abs=1e-12)
