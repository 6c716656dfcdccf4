"""mAP-LocSim evaluation time on 2,000 images x 20 people x 30 detections, against the SynLoc devkit.

From the files, side by side in one run: ``json.load`` of the ground truth (in the release's form: calibrated
4K images, nested keypoints, ``keypoints_3d``, no ``iscrowd``) and of the results, and ``evaluate_locsim``
given the two paths (parsing, validation and the metric); their ratio is the cost of everything but the
parse (target: at most 2). Each is the best of three, interleaved.

The devkit's scorer (``sskit.coco.LocSimCOCOeval``) needs xtcocotools, which does not work with numpy 2,
so it cannot be imported in the project's venv. When a devkit venv exists (``SYNLOC_DEVKIT_PYTHON``,
default ``/tmp/venv-devkit/bin/python``; see tools/make_locsim_fixtures.py for how to make one), it is
timed in a subprocess on the same two files through ``tools/make_locsim_fixtures.py --score`` (its clock
starts from the loaded json: ``COCO()``, ``loadRes``, evaluate, accumulate, summarize), and the speed-ups
(ours from the loaded json and ours from the files, target at least 10) and the largest difference between
the two sets of statistics are reported; otherwise it is skipped. Keypoint mode (ray casting keypoint 1
with the real example camera of the golden fixtures) is timed for ours only, from the loaded json.
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from synloc_exp.evaluation import evaluate_locsim
from synloc_exp.evaluation.locsim import DEVKIT_STATS_INDEX

ROOT = Path(__file__).resolve().parents[1]
DEVKIT_PYTHON = Path(os.environ.get("SYNLOC_DEVKIT_PYTHON", "/tmp/venv-devkit/bin/python"))
N_IMAGES, N_PEOPLE, N_DETECTIONS = 2000, 20, 30


def synthetic_case(seed: int = 0) -> tuple[dict, list[dict]]:
    """Ground truth on half a pitch; per image 18 of 20 people detected with 0.05-1.5 m noise, the rest
    of the 30 detections false positives, scores loosely tied to the error (two decimals, so ties)."""
    rng = np.random.default_rng(seed)
    images, annotations, results = [], [], []
    for image_id in range(N_IMAGES):
        images.append({"id": image_id, "file_name": f"{image_id:06d}.jpg", "width": 3840, "height": 2160})
        people = np.stack([rng.uniform(-5, 52.5, N_PEOPLE), rng.uniform(-34, 34, N_PEOPLE)], axis=1)
        for xy in people:
            annotations.append(
                {
                    "id": len(annotations),
                    "image_id": image_id,
                    "category_id": 1,
                    "iscrowd": 0,
                    "bbox": [0.0, 0.0, 40.0, 100.0],
                    "area": 2000.0,
                    "position_on_pitch": xy.tolist(),
                }
            )
        found = rng.permutation(N_PEOPLE)[:18]
        sigma = rng.uniform(0.05, 1.5, len(found))
        positions = people[found] + rng.normal(0, 1, (len(found), 2)) * sigma[:, None]
        scores = np.clip(1 - sigma / 2 + rng.normal(0, 0.15, len(found)), 0, 1)
        n_fp = N_DETECTIONS - len(found)
        positions = np.concatenate([positions, np.stack([rng.uniform(-5, 52.5, n_fp), rng.uniform(-34, 34, n_fp)], 1)])
        scores = np.round(np.concatenate([scores, rng.uniform(0, 0.7, n_fp)]), 2)
        for xy, score in zip(positions, scores, strict=True):
            results.append(
                {"image_id": image_id, "category_id": 1, "score": float(score), "position_on_pitch": xy.tolist()}
            )
    return {"images": images, "annotations": annotations, "categories": [{"id": 1, "name": "person"}]}, results


def calibrated_images(gt: dict) -> list[dict]:
    """The case's images with the real example camera of the golden fixtures (4K)."""
    camera = json.loads((ROOT / "tests" / "fixtures" / "locsim" / "gt.json").read_text())["images"][0]
    return [dict(camera, id=im["id"], file_name=im["file_name"]) for im in gt["images"]]


def release_form(gt: dict) -> dict:
    """The case's ground truth as the release writes it: calibrated images, nested keypoints (pelvis,
    pelvis_ground), ``keypoints_3d``, no ``iscrowd``; what a ``task=evaluate`` reads from disk."""
    annotations = []
    for ann in gt["annotations"]:
        x, y = ann["position_on_pitch"]
        entry = {k: v for k, v in ann.items() if k != "iscrowd"}
        entry["keypoints"] = [[20.0, 40.0, 1], [20.0, 100.0, 1]]
        entry["keypoints_3d"] = [[x, y, 1.0, 1], [x, y, 0.0, 1]]
        annotations.append(entry)
    return dict(gt, images=calibrated_images(gt), annotations=annotations)


def keypoint_case(gt: dict, results: list[dict], seed: int = 1) -> tuple[dict, list[dict]]:
    """The same case with calibrated 4K images and keypoint results instead of positions."""
    rng = np.random.default_rng(seed)
    images = calibrated_images(gt)
    uv = np.stack([rng.uniform(200, 3600, len(results)), rng.uniform(900, 2100, len(results))], axis=1)
    keypoints = [[u, v - 60.0, 1.0, u, v, 1.0] for u, v in uv.tolist()]
    out = [
        {k: r[k] for k in ("image_id", "category_id", "score")} | {"keypoints": kp}
        for r, kp in zip(results, keypoints, strict=True)
    ]
    return dict(gt, images=images), out


def best_of(fn, n: int = 3) -> tuple[float, dict]:
    times, out = [], None
    for _ in range(n):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return min(times), out


def json_load(*paths: Path) -> list:
    out = []
    for path in paths:
        with open(path, encoding="utf-8") as handle:
            out.append(json.load(handle))
    return out


def from_files(gt_path: Path, res_path: Path, n: int = 3) -> tuple[float, float, dict]:
    """Best-of-``n`` seconds of ``json.load`` of both files and of ``evaluate_locsim`` on the two paths,
    interleaved so that both see the same machine load; and our statistics."""
    parse, ours, stats = [], [], None
    for _ in range(n):
        start = time.perf_counter()
        json_load(gt_path, res_path)
        parse.append(time.perf_counter() - start)
        start = time.perf_counter()
        stats = evaluate_locsim(gt_path, res_path, tau=1.0)
        ours.append(time.perf_counter() - start)
    return min(parse), min(ours), stats


def devkit(gt_path: Path, res_path: Path, tau: float) -> dict | None:
    if not DEVKIT_PYTHON.exists():
        return None
    out = subprocess.run(
        [
            str(DEVKIT_PYTHON),
            str(ROOT / "tools" / "make_locsim_fixtures.py"),
            "--score",
            str(gt_path),
            str(res_path),
            "--tau",
            str(tau),
        ],
        capture_output=True,
        text=True,
        check=True,
        timeout=600,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(report) -> None:
    gt, results = synthetic_case()
    case = f"{N_IMAGES}x{N_PEOPLE}x{N_DETECTIONS}"
    ours_s, ours = best_of(lambda: evaluate_locsim(gt, results, tau=1.0))
    report(f"evaluate_locsim {case} tau=1 (loaded json)", ours_s, "s")
    kp_gt, kp_results = keypoint_case(gt, results)
    kp_s, _ = best_of(lambda: evaluate_locsim(kp_gt, kp_results, tau=1.0, position_from_keypoint_index=1))
    report(f"evaluate_locsim {case} keypoint mode tau=1 (loaded json)", kp_s, "s")
    with tempfile.TemporaryDirectory() as tmp:
        gt_path, res_path = Path(tmp) / "gt.json", Path(tmp) / "results.json"
        gt_path.write_text(json.dumps(release_form(gt)))
        res_path.write_text(json.dumps(results))
        parse_s, files_s, from_disk = from_files(gt_path, res_path)
        report(f"json.load of the two files {case}", parse_s, "s")
        report(f"evaluate_locsim {case} tau=1 from the files", files_s, "s")
        report("ours from the files / json.load of them (target <= 2)", files_s / parse_s, "x")
        diff = max(abs(from_disk[k] - ours[k]) for k in DEVKIT_STATS_INDEX)
        report("max |from the files - from loaded json| over the stats", diff, "abs")
        reference = devkit(gt_path, res_path, 1.0)
    if reference is None:
        print("  (devkit not timed: no devkit venv at SYNLOC_DEVKIT_PYTHON)")
        return
    report(f"devkit LocSimCOCOeval {case} tau=1 (loaded json)", reference["seconds"], "s")
    report("speed-up over the devkit, tau=1, ours from loaded json", reference["seconds"] / ours_s, "x")
    report("speed-up over the devkit, tau=1, ours from the files (target >= 10)", reference["seconds"] / files_s, "x")
    diff = max(abs(ours[k] - reference["stats"][i]) for k, i in DEVKIT_STATS_INDEX.items())
    report("max |ours - devkit| over the stats, tau=1", diff, "abs")
