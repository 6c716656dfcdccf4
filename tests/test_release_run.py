"""The real-data path as a user meets it: the release's published form (the challenge without ground truth, 4K
frames or full-HD frames beside the 4K annotation files) generated at smoke size, then run as released data
(`data=synloc data.root=<root>`) through the real CLI, every arm of the ablation."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from conftest import run_cli, run_in_workspace

pytestmark = pytest.mark.release

ARMS = ("C", "B1", "B2", "A1", "A2", "GT", "bbox_bottom")
GRID_ARMS = ("B1", "B2")  # the fixed SAHI grid: its windows depend on the frame size alone


def _generate(work: Path, frames: str) -> Path:
    """A release-shaped smoke root (480x270 annotation files; frames ``full`` or ``half``; a two-frame ``mini``
    split); returns it."""
    done = run_cli(
        "task=generate_data",
        "scale=smoke",
        "logger=none",
        "data.release.layout=true",
        f"data.release.frames={frames}",
        "data.release.mini=2",
        f"paths.data_dir={work / 'data'}",
        f"paths.outputs_dir={work / 'outputs'}",
        cwd=work,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    printed = [line for line in (done.stdout + done.stderr).splitlines() if "data=synloc data.root=" in line]
    assert printed, "generate_data must print the command that runs on the release-shaped root"
    return Path(printed[-1].split("data.root=")[1].split()[0])


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    work = tmp_path_factory.mktemp("release")
    return {frames: _generate(work, frames) for frames in ("full", "half")}


def _sweep(root: Path, work: Path) -> dict[str, dict]:
    """The smoke ablation on ``root`` as released data; per arm its result.json, with its run folder."""
    run_in_workspace(["+sweeps=ablations", "scale=smoke", "data=synloc", f"data.root={root}"], work, timeout=900)
    sweep = max((work / "outputs" / "ablations").glob("*/"), key=lambda p: p.stat().st_mtime)
    results = {}
    for path in sweep.glob("*/result.json"):
        result = json.loads(path.read_text())
        results[result["experiment"]] = {**result, "folder": path.parent}
    return results


@pytest.fixture(scope="module")
def sweeps(roots, tmp_path_factory):
    works = {frames: tmp_path_factory.mktemp(f"run_{frames}") for frames in roots}
    return {frames: (_sweep(root, works[frames]), works[frames]) for frames, root in roots.items()}


def test_the_release_layout_is_what_the_organizers_publish(roots):
    for root in roots.values():
        public = json.loads((root / "annotations" / "challenge_public.json").read_text())
        assert "annotations" not in public and public["images"]
        assert not (root / "annotations" / "challenge.json").exists()
    # The full-HD download: frames at half size, the 4K annotation files unchanged.
    full, half = (roots[k] / "annotations" / "test.json" for k in ("full", "half"))
    assert full.read_bytes() == half.read_bytes()


@pytest.mark.parametrize("frames", ["full", "half"])
def test_every_arm_runs_on_released_data(sweeps, roots, frames):
    results, work = sweeps[frames]
    assert set(results) == set(ARMS)
    public = json.loads((roots[frames] / "annotations" / "challenge_public.json").read_text())
    challenge_ids = {image["id"] for image in public["images"]}
    for name, result in results.items():
        metrics = json.loads((result["folder"] / "metrics.json").read_text())
        # Scored where there is ground truth, never where there is none: absent, not -1 or 0.
        assert "test/map_locsim" in metrics and "val/score_threshold" in metrics, name
        assert not [k for k in metrics if k.startswith("challenge/")], name
        submission = result["outputs"]["submissions"]["challenge"]
        assert submission["scored"] is False and submission["server"].endswith("/10155/"), name
        with zipfile.ZipFile(submission["zip"]) as archive:
            detections = json.loads(archive.read("results.json"))
            metadata = json.loads(archive.read("metadata.json"))
        assert metadata["score_threshold"] == pytest.approx(metrics["val/score_threshold"]), name
        # Every image id is one of the challenge's (the one-epoch smoke detectors may find nobody above 0.05).
        assert {d["image_id"] for d in detections} <= challenge_ids, name
    summary = (work / "outputs" / "ablations" / "summary.md").read_text()
    challenge_row = next(line for line in summary.splitlines() if line.startswith("| challenge | A1 (this run)"))
    assert "not scored here" in challenge_row and "codabench.org/competitions/10155" in challenge_row
    assert "## Submissions (Codabench)" in summary
    client = MlflowClient(f"sqlite:///{work / 'mlflow.db'}")
    runs = client.search_runs([client.get_experiment_by_name("synloc-exp").experiment_id], max_results=500)
    logged = {k for run in runs if run.data.tags.get("task") == "experiment" for k in run.data.metrics}
    # The challenge's throughput is logged (it was localized); no score of it is.
    scores = [
        k
        for k in logged
        if k.startswith("challenge/") and not k.startswith(("challenge/detect_", "challenge/localize_"))
    ]
    assert "test/map_locsim" in logged and "challenge/detect_frames" in logged and not scores


def test_full_hd_frames_lay_the_same_grid_scaled(sweeps):
    # Smoke grid 160 px of the annotation files: 8 windows on the 480x270 frames, 80 px on the 240x135 ones.
    for name in GRID_ARMS:
        full = sweeps["full"][0][name]["metrics"]
        half = sweeps["half"][0][name]["metrics"]
        for split in ("val", "test"):
            assert full[f"{split}/detect_windows_per_frame"] == half[f"{split}/detect_windows_per_frame"] == 8
            assert half[f"{split}/detect_window_mean_area_px"] == full[f"{split}/detect_window_mean_area_px"] / 4


def test_ground_truth_boxes_score_alike_on_either_download(roots, tmp_path):
    # No model reads the pixels: the box bottom of the ground-truth boxes, scored in the annotation files'
    # pixels, must give the same figures whether the frames are 4K-shaped or half their size.
    metrics = {}
    for frames, root in roots.items():
        run, work = tmp_path / frames, tmp_path / f"work_{frames}"
        work.mkdir()
        args = ["+experiment=GT", "pipeline.position=bbox_bottom", "scale=smoke", "data=synloc", f"data.root={root}"]
        run_in_workspace([*args, f"hydra.run.dir={run}"], work, timeout=300)
        metrics[frames] = json.loads((run / "metrics.json").read_text())
    assert metrics["full"] == metrics["half"]
    assert metrics["full"]["test/map_locsim_tau5"] > 0.3, "the ground-truth box bottoms must localize people"


def test_any_split_the_release_carries_runs(roots, tmp_path):
    # The release's `mini` split (annotations/mini.json, mini/) as the threshold split, beside the challenge.
    run = tmp_path / "run"
    args = [
        "+experiment=GT",
        "pipeline.position=bbox_bottom",
        "scale=smoke",
        "data=synloc",
        f"data.root={roots['full']}",
    ]
    splits = ["task.splits=[mini,challenge]", "task.threshold_split=mini", "task.consistency_splits=[mini]"]
    (tmp_path / "work").mkdir()
    run_in_workspace([*args, *splits, f"hydra.run.dir={run}"], tmp_path / "work", timeout=300)
    metrics = json.loads((run / "metrics.json").read_text())
    # Every ground-truth box scores 1, so the best-F1 threshold is midway to 0 (the devkit's rule): 0.5.
    assert metrics["mini/score_threshold"] == 0.5 and "mini/map_locsim" in metrics
    assert not [k for k in metrics if k.startswith(("challenge/", "val/"))]
    assert (run / "submission_challenge.zip").is_file()
