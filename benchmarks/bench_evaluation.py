"""mAP-LocSim evaluation time on 2,000 images x 20 people x 30 detections, against the SynLoc devkit.

The devkit's scorer (``sskit.coco.LocSimCOCOeval``) needs xtcocotools, which does not work with numpy 2,
so it cannot be imported in the project's venv. When a devkit venv exists (``SYNLOC_DEVKIT_PYTHON``,
default ``/tmp/venv-devkit/bin/python``; see tools/make_locsim_fixtures.py for how to make one), it is
timed in a subprocess on the same data through ``tools/make_locsim_fixtures.py --score``, and the ratio
and the largest difference between the two sets of statistics are reported; otherwise only our times.
Both clocks start from the loaded json (no file parsing); ours is the best of three runs.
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

ROOT = Path(__file__).resolve().parents[1]
DEVKIT_PYTHON = Path(os.environ.get("SYNLOC_DEVKIT_PYTHON", "/tmp/venv-devkit/bin/python"))
N_IMAGES, N_PEOPLE, N_DETECTIONS = 2000, 20, 30
# Devkit stats index of each of our keys (12 COCO values, then precision, recall, F1, threshold, frame acc.).
DEVKIT_INDEX = {
    "map_locsim": 0,
    "ap50_locsim": 1,
    "ap75_locsim": 2,
    "ar_locsim": 8,
    "precision": 12,
    "recall": 13,
    "f1": 14,
    "score_threshold": 15,
    "frame_accuracy": 16,
}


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


def devkit(gt: dict, results: list[dict], tau: float) -> dict | None:
    if not DEVKIT_PYTHON.exists():
        return None
    with tempfile.TemporaryDirectory() as tmp:
        gt_path, res_path = Path(tmp) / "gt.json", Path(tmp) / "results.json"
        gt_path.write_text(json.dumps(gt))
        res_path.write_text(json.dumps(results))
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
    for tau in (1.0,):
        times = []
        for _ in range(3):
            start = time.perf_counter()
            ours = evaluate_locsim(gt, results, tau=tau)
            times.append(time.perf_counter() - start)
        ours_s = min(times)
        report(f"evaluate_locsim {case} tau={tau:g}", ours_s, "s")
        reference = devkit(gt, results, tau)
        if reference is None:
            continue
        report(f"devkit LocSimCOCOeval {case} tau={tau:g}", reference["seconds"], "s")
        report(f"speed-up over the devkit, tau={tau:g}", reference["seconds"] / ours_s, "x")
        diff = max(abs(ours[k] - reference["stats"][i]) for k, i in DEVKIT_INDEX.items())
        report(f"max |ours - devkit| over the stats, tau={tau:g}", diff, "abs")
