"""Paired bootstrap time (1,000 resamples) beside one plain ``evaluate()`` of the same predictions.

(a) The demo ablation's shape: seven arms on a 60-frame test split, ~15 athletes and ~20 detections per frame
per arm, every metric the ablation logs (LocSim at tau 1 and 5, the bbox surrogate, box AP with the 4K area
ranges, the geometric consistency where an arm has keypoints). Generated here on the golden fixture's real
4K camera, or, when ``SYNLOC_BENCH_SWEEP`` names a finished ablation folder, its jobs' own
``predictions_test.json`` with the thresholds their ``result.json`` recorded and the annotation file their
``config.yaml`` names. Target: seconds, so that the bootstrap can run in every ablation.
(b) Scale: one arm on a 10,000-frame split, twenty detections per frame, ``position_on_pitch`` only (LocSim
at tau 1 and 5: pycocotools' loop-based box matching alone takes minutes at that size, in the plain
evaluation as in the bootstrap).

Each figure is one run (the bootstrap is seconds long); the ratio is bootstrap / one plain evaluation.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from synloc_exp.evaluation import evaluate
from synloc_exp.evaluation.bootstrap import BootstrapSettings, paired_bootstrap
from synloc_exp.geometry import project_to_image

ROOT = Path(__file__).resolve().parents[1]
CAMERA = ROOT / "tests" / "fixtures" / "locsim" / "gt.json"
SETTINGS = BootstrapSettings(resamples=1000, seed=0)
# The ablation's evaluation options (orchestration.experiment.evaluate_experiment).
OPTIONS = {"box_area_reference_width": 3840, "bbox_surrogate": "auto", "consistency": "auto"}
# arm -> (share of the athletes detected, position error in metres, whether it predicts keypoints)
ARMS = {
    "C": (0.70, 0.45, True),
    "B1": (0.78, 0.35, True),
    "B2": (0.82, 0.30, True),
    "A1": (0.88, 0.22, True),
    "A2": (0.86, 0.25, True),
    "GT": (0.97, 0.15, True),
    "bbox_bottom": (0.88, 0.80, False),
}


def demo_split(n_frames: int, n_people: int, seed: int = 0) -> dict:
    """Athletes around the fixture's own (its camera sees them), boxes from their projected height."""
    rng = np.random.default_rng(seed)
    fixture = json.loads(CAMERA.read_text())
    camera = fixture["images"][0]
    anchors = np.asarray([a["position_on_pitch"] for a in fixture["annotations"]])
    images, annotations = [], []
    for image_id in range(n_frames):
        images.append(dict(camera, id=image_id, file_name=f"{image_id:06d}.jpg"))
        xy = anchors[rng.integers(0, len(anchors), n_people)] + rng.normal(0, 3.0, (n_people, 2))
        for (x, y), box in zip(xy.tolist(), _boxes(camera, xy).tolist(), strict=True):
            annotations.append(
                {
                    "id": len(annotations) + 1,
                    "image_id": image_id,
                    "category_id": 1,
                    "bbox": box,
                    "area": 0.6 * box[2] * box[3],
                    "position_on_pitch": [x, y],
                    "keypoints_3d": [[x, y, 0.9, 1], [x, y, 0.0, 1]],
                }
            )
    return {"images": images, "annotations": annotations, "categories": [{"id": 1, "name": "person"}]}


def _project(camera: dict, xy: np.ndarray) -> np.ndarray:
    """(N, 2) pitch positions -> (N, 2, 2) pixels of the pelvis (0.9 m up) and the ground point."""
    points = np.concatenate([np.c_[xy, np.full(len(xy), 0.9)], np.c_[xy, np.zeros(len(xy))]])
    uv = project_to_image(camera["camera_matrix"], camera["dist_poly"], points, camera["width"], camera["height"])
    return np.stack([uv[: len(xy)], uv[len(xy) :]], axis=1)


def _boxes(camera: dict, xy: np.ndarray, pixels: np.ndarray | None = None, scale: np.ndarray | float = 1.0):
    """(N, 4) boxes [x, y, w, h] standing on the ground point, 2.2 pelvis heights tall."""
    pixels = _project(camera, xy) if pixels is None else pixels
    height = 2.2 * np.linalg.norm(pixels[:, 0] - pixels[:, 1], axis=1) * scale
    ground = pixels[:, 1]
    return np.stack([ground[:, 0] - 0.2 * height, ground[:, 1] - height, 0.4 * height, height], axis=1)


def predictions(gt: dict, n_detections: int, found: float, error: float, keypoints: bool, boxes: bool, seed: int):
    """``found`` of the athletes detected with ``error`` metres of noise, false positives up to
    ``n_detections`` per frame; scores to three decimals (a few ties), falling with the error."""
    rng = np.random.default_rng(seed)
    camera = gt["images"][0]
    by_image: dict[int, list] = {}
    for ann in gt["annotations"]:
        by_image.setdefault(ann["image_id"], []).append(ann["position_on_pitch"])
    out = []
    for image in gt["images"]:
        people = np.asarray(by_image.get(image["id"], [])).reshape(-1, 2)
        people = people[rng.random(len(people)) < found]
        noise = rng.normal(0, error, people.shape)
        score = np.clip(0.95 - np.linalg.norm(noise, axis=1) / 2 + rng.normal(0, 0.1, len(people)), 0, 1)
        n_fp = max(n_detections - len(people), 0)
        xy = np.concatenate([people + noise, rng.uniform(-40, 40, (n_fp, 2))])
        score = np.round(np.concatenate([score, rng.uniform(0, 0.6, n_fp)]), 3)
        fields = {"score": score.tolist(), "position_on_pitch": xy.tolist()}
        if keypoints or boxes:
            pixels = _project(camera, xy) + rng.normal(0, 2.0, (len(xy), 2, 2))
            fields["keypoints"] = [[*pelvis, 1.0, *ground, 1.0] for pelvis, ground in pixels.tolist()]
            fields["bbox"] = _boxes(camera, xy, pixels, rng.uniform(0.9, 1.1, len(xy))).tolist()
            fields = {k: v for k, v in fields.items() if (k != "keypoints" or keypoints) and (k != "bbox" or boxes)}
        for values in zip(*fields.values(), strict=True):
            out.append({"image_id": image["id"], "category_id": 1, **dict(zip(fields, values, strict=True))})
    return out


def synthetic_arms(n_frames: int, n_people: int, n_detections: int, arms=ARMS, boxes: bool = True):
    gt = demo_split(n_frames, n_people)
    out = {
        arm: predictions(gt, n_detections, found, error, keypoints, boxes, seed=k)
        for k, (arm, (found, error, keypoints)) in enumerate(arms.items())
    }
    return gt, out, dict.fromkeys(out, 0.5)


def sweep_arms(folder: Path, split: str = "test") -> tuple[Path, dict, dict]:
    """A finished ablation's arms: each job folder's predictions of ``split``, the threshold its result.json
    recorded, and the annotation file its config.yaml reads (the same for every job)."""
    from omegaconf import OmegaConf

    from synloc_exp.data.sources import data_root, split_annotation_path

    arms, thresholds, annotation = {}, {}, None
    for job in sorted(p for p in folder.iterdir() if (p / f"predictions_{split}.json").is_file()):
        cfg = OmegaConf.load(job / "config.yaml")
        annotation = split_annotation_path(cfg, data_root(cfg, [split]), split)
        arm = cfg.task.experiment
        arms[arm] = job / f"predictions_{split}.json"
        thresholds[arm] = float(json.loads((job / "result.json").read_text())["threshold"])
    if not arms:
        raise FileNotFoundError(f"SYNLOC_BENCH_SWEEP={folder}: no job folder with predictions_{split}.json")
    return annotation, arms, thresholds


def seconds(fn) -> tuple[float, object]:
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def plain(gt, arms: dict, thresholds: dict, **options) -> dict:
    return {
        arm: evaluate({"test": gt}, {"test": arms[arm]}, threshold=thresholds[arm], **options).metrics for arm in arms
    }


def run(report) -> None:
    sweep = os.environ.get("SYNLOC_BENCH_SWEEP")
    if sweep:
        gt, arms, thresholds = sweep_arms(Path(sweep))
        case = f"{len(arms)} arms of {sweep}"
    else:
        gt, arms, thresholds = synthetic_arms(60, 15, 20)
        case = "7 arms x 60 frames x ~20 detections"
    plain_s, reference = seconds(lambda: plain(gt, arms, thresholds, **OPTIONS))
    report(f"(a) evaluate() of {case}", plain_s, "s")
    boot_s, boot = seconds(lambda: paired_bootstrap(gt, arms, thresholds, SETTINGS, **OPTIONS))
    report(f"(a) paired bootstrap, {SETTINGS.resamples} resamples, {len(boot.metrics)} metrics", boot_s, "s")
    report("(a) bootstrap / one plain evaluation", boot_s / plain_s, "x")
    diff = max(abs(boot.point[a][m] - reference[a][f"test/{m}"]) for a in arms for m in boot.point[a])
    report("(a) max |bootstrap point - evaluate()| over arms and metrics", diff, "abs")

    gt, arms, thresholds = synthetic_arms(10_000, 15, 20, arms={"A1": (0.88, 0.22, False)}, boxes=False)
    plain_s, _ = seconds(lambda: plain(gt, arms, thresholds))
    report("(b) evaluate() of 1 arm x 10,000 frames x 20 detections (LocSim)", plain_s, "s")
    boot_s, _ = seconds(lambda: paired_bootstrap(gt, arms, thresholds, SETTINGS))
    report(f"(b) paired bootstrap, {SETTINGS.resamples} resamples", boot_s, "s")
    report("(b) bootstrap / one plain evaluation", boot_s / plain_s, "x")
