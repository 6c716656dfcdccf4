"""``scale=paper_dryrun``: the paper's networks, resolutions and tiling on a few 4K frames, and the per-stage
figures ``make paper-dryrun`` prints (memory, disk, seconds per step, crop and frame).

The default tier checks the shape of every arm's config and the figures on a hand-made sweep folder; the slow
tier runs the dry run itself (``pytest -m slow tests/test_paper_dryrun.py``, at most 20 minutes)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from synloc_exp.orchestration.config import compose, flatten
from synloc_exp.orchestration.validation import validate_config
from synloc_exp.reporting.dryrun import main, mlflow_fit_seconds, render, stage_figures
from synloc_exp.training.trainer import trainer_config

ROOT = Path(__file__).resolve().parents[1]
ARMS = sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml"))
# What the dry run changes in the trained models' nodes against `scale=paper` (loader workers aside): no
# published weights, one epoch, small batches, and the pose model validated in that epoch (its recipe: every
# 5). Everything else is the paper's.
DRYRUN_CHANGES = {
    "detector": {
        "init_checkpoint",
        "epochs",
        "trainer.max_epochs",
        "batch_size",
        "data.batch_size",
        "data.val_batch_size",
    },
    "pose": {
        "init_checkpoint",
        "trainer.max_epochs",
        "trainer.check_val_every_n_epoch",
        "data.batch_size",
        "data.val_batch_size",
    },
}


def _dryrun(arm: str):
    return compose([f"+experiment={arm}", "scale=paper_dryrun"])


def _plain(cfg, key: str) -> dict:
    return OmegaConf.to_container(cfg[key], resolve=True)


@pytest.mark.parametrize("arm", ARMS)
def test_every_arm_runs_the_papers_networks_and_tiling_on_4k_frames_on_the_cpu(arm):
    cfg = _dryrun(arm)
    validate_config(cfg, [])
    assert cfg.scale_name == "paper_dryrun"
    data = _plain(cfg, "data")
    assert (data["name"], data["width"], data["height"], data["supersample"]) == ("synthetic", 3840, 2160, 1)
    assert data["num_images"] == {"train": 2, "val": 2, "test": 2, "challenge": 2}
    assert (cfg.grid.slice_size, cfg.grid.overlap) == (1280, 0.2)
    tiling = _plain(cfg, "tiling")
    assert (tiling["slice_size"], tiling["overlap"], tiling["delta"], tiling["max_iter"]) == (1280, 0.2, 5, 100)
    assert (tiling["coarse_score"], tiling["steer_threshold"]) == (0.001, None)
    detector, pose = _plain(cfg, "detector"), _plain(cfg, "pose")
    assert detector["name"] == "rtmdet_m" and detector["input_size"] == 1280
    assert (detector["net"]["deepen_factor"], detector["net"]["widen_factor"]) == (0.67, 0.75)
    assert pose["name"] == "rtmpose_x" and pose["input_size"] == [288, 384]
    assert (pose["net"]["deepen_factor"], pose["net"]["widen_factor"]) == (1.33, 1.25)
    assert pose["module"]["flip_test"] and pose["inference"]["decode"] == "argmax"
    assert detector["init_checkpoint"] is None and pose["init_checkpoint"] is None
    for model in ("detector", "pose"):
        trainer = OmegaConf.to_container(trainer_config(cfg, cfg[model]))
        assert (trainer["accelerator"], trainer["precision"], trainer["max_epochs"]) == ("cpu", "32-true", 1)
        assert (trainer["limit_train_batches"], trainer["limit_val_batches"]) == (2, 1)
        assert trainer["check_val_every_n_epoch"] == 1, model
        assert cfg[model].data.num_workers == 0
    assert (detector["epochs"], detector["batch_size"], pose["data"]["batch_size"]) == (1, 2, 8)
    pipeline = _plain(cfg, "pipeline")
    assert (pipeline["device"], pipeline["autocast"], pipeline["num_workers"]) == ("cpu", False, 0)


def test_the_dryrun_differs_from_the_paper_scale_only_where_it_says():
    dryrun, paper = _dryrun("A1"), compose(["+experiment=A1", "scale=paper"])
    for model, changed in DRYRUN_CHANGES.items():
        ours, theirs = flatten(_plain(dryrun, model)), flatten(_plain(paper, model))
        assert set(ours) == set(theirs), model
        differ = {k for k in ours if ours[k] != theirs[k]} - {"data.num_workers"}
        assert differ == changed, model
    for node in ("grid", "tiling"):
        assert _plain(dryrun, node) == _plain(paper, node)


def test_the_ablation_sweep_composes_at_this_scale_with_every_arm():
    cfg = compose(["+sweeps=ablations", "scale=paper_dryrun"], return_hydra_config=True)
    assert sorted(str(cfg.hydra.sweeper.params["+experiment"]).split(",")) == ARMS


def _write(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))
    return path


def _stage(cache: Path, name: str, key: str, spec: dict, metrics: dict, wall_s: float, rss: float, files: dict):
    """A finished stage folder: its manifest and files of the given sizes; returns the folder's bytes."""
    folder = cache / "stages" / name / key
    for file, size in files.items():
        (folder / file).parent.mkdir(parents=True, exist_ok=True)
        (folder / file).write_bytes(b"x" * size)
    manifest = {"name": name, "key": key, "spec": spec, "outputs": {}, "metrics": metrics}
    _write(folder / "stage.json", {**manifest, "wall_s": wall_s, "peak_rss_mb": rss})
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def _job(sweep: Path, name: str, stages: list[tuple[str, str, bool]], root: Path | None) -> None:
    (sweep / name / ".hydra").mkdir(parents=True)
    experiment = name.split("_", 1)[1]
    used = [
        {"experiment": experiment, "stage": s, "key": k, "cached": c, "wall_s": 0.0, "peak_rss_mb": 0.0}
        for s, k, c in stages
    ]
    outputs = {"root": str(root)} if root else {}
    _write(sweep / name / "result.json", {"experiment": experiment, "metrics": {}, "stages": used, "outputs": outputs})


@pytest.fixture
def sweep(tmp_path):
    """Two finished arms (C, A1) and one without a result (B1), over a cache with known stage figures."""
    cache, sweep = tmp_path / "cache", tmp_path / "sweep"
    sizes = {
        "det": _stage(
            cache, "train_detector", "kdet", {}, {"detector/global_step": 4.0}, 10.0, 3000.0, {"weights.pt": 4000}
        ),
        "pose": _stage(cache, "train_pose", "kpose", {}, {"pose/global_step": 5.0}, 20.0, 5000.0, {"weights.pt": 8000}),
        "full": _stage(
            cache,
            "detect",
            "kfull",
            {"split": "val", "tiling": {"strategy": "full"}},
            {"frames": 2.0, "windows_per_frame": 1.0, "seconds": 1.0},
            1.5,
            3100.0,
            {},
        ),
        "baat": _stage(
            cache,
            "detect",
            "kbaat",
            {"split": "val", "tiling": {"strategy": "baat", "full_frame_pass": True}},
            {"frames": 2.0, "windows_per_frame": 8.0, "seconds": 9.0},
            9.5,
            3200.0,
            {},
        ),
        "loc": _stage(
            cache,
            "localize",
            "kloc",
            {"split": "val", "detections": "kbaat", "pose": "kpose"},
            {"frames": 2.0, "seconds": 4.0, "seconds_pose": 2.5},
            4.2,
            5500.0,
            {},
        ),
    }
    # The detections the localize stage posed: 3 + 2 boxes.
    detections = [{"image_id": 0, "boxes": [[0, 0, 1, 1]] * 3}, {"image_id": 1, "boxes": [[0, 0, 1, 1]] * 2}]
    _write(cache / "stages" / "detect" / "kbaat" / "detections_val.json", detections)
    manifest = json.loads((cache / "stages" / "detect" / "kbaat" / "stage.json").read_text())
    manifest["outputs"] = {"detections": {"path": "detections_val.json", "sha256": ""}}
    _write(cache / "stages" / "detect" / "kbaat" / "stage.json", manifest)
    sizes["baat"] = sum(p.stat().st_size for p in (cache / "stages" / "detect" / "kbaat").rglob("*") if p.is_file())
    crops = cache / "detector" / "train-sahi_crops-abc"
    crops.mkdir(parents=True)
    (crops / "crops.npy").write_bytes(b"x" * 2048)
    (cache / "detector" / "train-sahi_crops-abc.lock").write_bytes(b"")
    data = tmp_path / "data" / "3840x2160-x"
    data.mkdir(parents=True)
    (data / "frame.jpg").write_bytes(b"x" * 500)
    _job(
        sweep,
        "0_C",
        [("train_detector", "kdet", False), ("train_pose", "kpose", False), ("detect", "kfull", False)],
        data,
    )
    _job(sweep, "1_A1", [("train_pose", "kpose", True), ("detect", "kbaat", False), ("localize", "kloc", False)], data)
    (sweep / "2_B1" / ".hydra").mkdir(parents=True)
    return sweep, cache, sizes


def test_stage_figures_of_a_hand_made_sweep(sweep):
    sweep, cache, sizes = sweep
    figures = stage_figures(sweep, cache, fit_seconds={"kdet": 6.0})
    assert figures["experiments"] == ["C", "A1"] and figures["missing_jobs"] == ["2_B1"]
    rows = {row["key"]: row for row in figures["stages"]}
    assert list(rows) == ["kdet", "kpose", "kfull", "kbaat", "kloc"]
    assert rows["kpose"]["built_by"] == "C" and rows["kpose"]["used_by"] == ["C", "A1"]
    assert {k: rows[k]["disk_bytes"] for k in rows} == {
        "kdet": sizes["det"],
        "kpose": sizes["pose"],
        "kfull": sizes["full"],
        "kbaat": sizes["baat"],
        "kloc": sizes["loc"],
    }
    assert (rows["kdet"]["wall_s"], rows["kdet"]["peak_rss_mb"]) == (10.0, 3000.0)  # the manifest's, not the result's
    # Training: the fit's 6 s over 4 steps; without a fit time the stage's 20 s over 5 steps.
    assert (rows["kdet"]["seconds_per_step"], rows["kdet"]["step_basis"]) == (1.5, "fit")
    assert (rows["kpose"]["seconds_per_step"], rows["kpose"]["step_basis"]) == (4.0, "stage")
    # Detect: the whole frame alone (2 inputs), and BAAT's 8 windows plus its coarse pass per frame (18 inputs).
    assert (rows["kfull"]["crops"], rows["kfull"]["seconds_per_crop"], rows["kfull"]["seconds_per_frame"]) == (
        2,
        0.5,
        0.5,
    )
    assert (rows["kbaat"]["crops"], rows["kbaat"]["seconds_per_crop"], rows["kbaat"]["seconds_per_frame"]) == (
        18,
        0.5,
        4.5,
    )
    # Localize: the pose seconds over the 5 boxes of its detections; the localize seconds over 2 frames.
    assert (rows["kloc"]["crops"], rows["kloc"]["seconds_per_crop"], rows["kloc"]["seconds_per_frame"]) == (5, 0.5, 2.0)
    assert rows["kloc"]["split"] == "val" and rows["kdet"]["split"] is None
    assert figures["caches"] == [{"folder": "detector/train-sahi_crops-abc", "disk_bytes": 2048}]
    assert figures["datasets"][0]["disk_bytes"] == 500
    totals = figures["totals"]
    assert totals["built_stages_wall_s"] == pytest.approx(10.0 + 20.0 + 1.5 + 9.5 + 4.2)
    assert totals["peak_rss_mb"] == 5500.0
    assert totals["cache_disk_bytes"] == sum(sizes.values()) + 2048
    text = render(figures, wall_s=60.0)
    assert "| train_pose | -- | kpose | C | C, A1 | 20.0 | 5000 |" in text
    assert "| 4.00 (stage) |" in text and "| 1.50 |" in text
    assert "jobs without a result: 2_B1" in text and "the whole sweep: 60 s" in text


def test_the_cli_prints_the_table_writes_json_and_fails_on_a_missing_job(sweep, capsys):
    sweep, cache, _ = sweep
    assert main([str(sweep), "--cache-dir", str(cache), "--tracking-uri", "", "--wall-s", "12"]) == 1
    out = capsys.readouterr().out
    assert "## Stages: memory, disk and time per step, crop and frame" in out
    written = json.loads((sweep / "dryrun.json").read_text())
    assert written["totals"]["sweep_wall_s"] == 12 and len(written["stages"]) == 5


def test_fit_seconds_come_from_the_training_run_the_stage_names(tmp_path):
    from mlflow.tracking import MlflowClient

    uri = os.environ["MLFLOW_TRACKING_URI"]  # the session's temporary database (conftest)
    client = MlflowClient(uri)
    run = client.create_run(client.create_experiment(f"dryrun-{tmp_path.name}")).info.run_id
    client.log_metric(run, "detector/train_wall_s", 6.5)
    _write(tmp_path / "stages" / "train_detector" / "kdet" / "run.json", {"run_id": run})
    _write(tmp_path / "stages" / "train_pose" / "kpose" / "run.json", {"run_id": run})  # no pose/train_wall_s
    _write(tmp_path / "stages" / "train_pose" / "kgone" / "run.json", {"run_id": "0" * 32})
    assert mlflow_fit_seconds(uri, tmp_path) == {"kdet": 6.5}


@pytest.mark.slow
def test_make_paper_dryrun_runs_all_seven_arms_within_20_minutes(tmp_path):
    """The dry run itself, through its make target, into temporary folders and a temporary MLflow database."""
    out, cache = tmp_path / "outputs", tmp_path / "cache"
    command = [
        "make",
        "-C",
        str(ROOT),
        "-o",
        ".venv/.installed",  # never reinstall from a test
        "paper-dryrun",
        f"PY={sys.executable}",
        f"DRYRUN={out}",
        f"DRYRUN_CACHE={cache}",
        f"ARGS=paths.data_dir={tmp_path / 'data'}",
    ]
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}"}
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=20 * 60)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-5000:]
    assert "## Stages: memory, disk and time per step, crop and frame" in done.stdout
    figures = json.loads((out / "sweep" / "dryrun.json").read_text())
    assert sorted(figures["experiments"]) == ARMS and not figures["missing_jobs"]
    stages = figures["stages"]
    assert {s["stage"] for s in stages} == {"train_detector", "train_pose", "detect", "localize"}
    assert sum(s["stage"].startswith("train_") for s in stages) == 3  # two detectors and the pose model, once each
    for stage in stages:
        assert stage["disk_bytes"] > 0 and stage["peak_rss_mb"] > 0, stage
        if stage["stage"].startswith("train_"):
            assert stage["steps"] >= 1 and stage["step_basis"] == "fit", stage
        else:
            assert stage["seconds_per_frame"] is not None, stage
    assert figures["totals"]["peak_rss_mb"] < 12 * 1024
