"""Generate golden mAP-LocSim values from the SynLoc devkit for tests/test_evaluation_golden.py.

The devkit's scorer (``sskit.coco``) runs on xtcocotools, which needs numpy < 2, and ``import sskit`` needs
torch, torchvision and scipy. Run this in a throwaway virtual environment (never committed) that borrows
torch from the project's venv through a ``.pth`` file placed after its own numpy:

    python3.11 -m venv /tmp/venv-devkit
    /tmp/venv-devkit/bin/pip install "numpy<2" xtcocotools==1.14.3 sskit==0.6.0 scipy pillow
    echo "$PWD/.venv/lib/python3.11/site-packages" > /tmp/venv-devkit/lib/python3.11/site-packages/zz_main.pth
    /tmp/venv-devkit/bin/python tools/make_locsim_fixtures.py

It writes tests/fixtures/locsim/gt.json (a small ground truth in the release's format on the real example
camera of shared/synloc-example: nested keypoints, no iscrowd, image and annotation ids from 0) and
tests/fixtures/locsim/cases.json: per case the results, the evaluation settings and the devkit's
``stats`` (12 COCO values with LocSim in place of IoU, then precision, recall, F1, score threshold and
frame accuracy at LocSim 0.5), plus xtcocotools' 12 box statistics for the box case.

It also writes, from a generator of its own (``CROWD_SEED``, so the first two files stay as they are),
tests/fixtures/locsim/gt_crowd.json and cases_crowd.json: the same format with ground truth the devkit
ignores: ``iscrowd: 1`` annotations (frames of crowds only, crowds absorbing several detections) and an
area outside COCO's "all" range; people with an ``ignore: 1`` field (which xtcocotools overwrites with
``iscrowd``: they count as people); frames without people, with and without detections.

``--score GT RESULTS [--tau T]`` instead times the devkit on one ground truth / results pair (json files;
the clock runs from the loaded dicts, as benchmarks/bench_evaluation.py times ours) and prints
``{"seconds": ..., "stats": [...]}``: the benchmark calls it this way through a subprocess.
``--score-cases CASES`` prints the stats of a json list of cases in one process (tests/test_evaluation.py
scores its random cases so).
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import random
import sys
import time
from pathlib import Path

import numpy as np
import sskit
import torch
import xtcocotools
from sskit.coco import BBoxLocSimCOCOeval, LocSimCOCOeval
from xtcocotools.coco import COCO
from xtcocotools.cocoeval import COCOeval

ROOT = Path(__file__).resolve().parents[1]
OUT_DIR = ROOT / "tests" / "fixtures" / "locsim"
EXAMPLE = ROOT.parent / "shared" / "synloc-example"
SEED = 20261207
# The crowd fixtures (gt_crowd.json, cases_crowd.json) have their own RNG: the first ones stay as they are.
CROWD_SEED = 20261208
PERSON, CROWD, IGNORE_FIELD, NO_AREA = "person", "crowd", "ignore", "no_area"
RELEASE_SIZES = [(3840, 2160)] * 5 + [(960, 540)] * 4
# people per image: a crowded frame, ordinary ones, one with a single person, and two without people.
RELEASE_KINDS = [[PERSON] * count for count in [24, 18, 0, 1, 15, 12, 0, 9, 20]]


def camera():
    camera_matrix, dist_poly, undist_poly = sskit.load_camera(EXAMPLE)
    return np.asarray(camera_matrix, float)[:3], np.asarray(dist_poly, float), np.asarray(undist_poly, float)


def project(camera_matrix, dist_poly, xyz, width, height):
    uv = sskit.world_to_image(
        torch.tensor(camera_matrix), torch.tensor(dist_poly), torch.tensor(xyz, dtype=torch.float64)
    )
    return sskit.unnormalize(uv, (3, height, width)).numpy()


def rounded(values, digits: int = 6) -> list[float]:
    """Short json; the devkit sees the same rounded numbers as the tests."""
    return [round(float(v), digits) for v in values]


def make_gt(rng: random.Random, sizes=RELEASE_SIZES, kinds=RELEASE_KINDS):
    """Images of ``sizes`` and per image the kind of each annotation: ``person``; ``crowd`` (``iscrowd: 1``,
    a box three people wide, no keypoints); ``ignore`` (a person with ``ignore: 1`` and an explicit
    ``iscrowd: 0``); ``no_area`` (a person with area -1, outside COCO's "all" range)."""
    cam, dist, undist = camera()
    images, annotations = [], []
    for image_id, ((width, height), image_kinds) in enumerate(zip(sizes, kinds, strict=True)):
        images.append(
            {
                "id": image_id,
                "file_name": f"{image_id:06d}.jpg",
                "width": width,
                "height": height,
                "camera_matrix": cam.tolist(),
                "dist_poly": dist.tolist(),
                "undist_poly": undist.tolist(),
            }
        )
        placed = 0
        while placed < len(image_kinds):
            x, y = rng.uniform(-30, 30), rng.uniform(-50, 50)
            z = rng.uniform(0.85, 1.05)
            uv = project(cam, dist, [[x, y, z], [x, y, 0.0]], width, height)
            if not ((uv >= 20).all() and (uv[:, 0] < width - 20).all() and (uv[:, 1] < height - 20).all()):
                continue
            disp = float(np.linalg.norm(uv[1] - uv[0]))
            kind = image_kinds[placed]
            h = 2.2 * disp
            w = (1.35 if kind == CROWD else 0.45) * h
            x0, y0 = max(0.0, float(uv[0, 0] - w / 2)), max(0.0, float(uv[1, 1] - h))
            x1, y1 = min(float(width), float(uv[0, 0] + w / 2)), min(float(height), float(uv[1, 1] + 0.05 * h))
            bx, by, bw, bh = x0, y0, x1 - x0, y1 - y0
            ann = {
                "id": len(annotations),
                "image_id": image_id,
                "category_id": 1,
                "bbox": rounded([bx, by, bw, bh]),
                "area": round(0.55 * bw * bh, 2),
                "keypoints": [rounded(uv[0]) + [1], rounded(uv[1]) + [1]],
                "keypoints_3d": [rounded([x, y, z]) + [1], rounded([x, y]) + [0.0, 1]],
                "position_on_pitch": rounded([x, y]),
            }
            if kind == CROWD:
                del ann["keypoints"], ann["keypoints_3d"]
                ann |= {"iscrowd": 1, "area": round(0.4 * bw * bh, 2)}
            elif kind == IGNORE_FIELD:
                ann |= {"iscrowd": 0, "ignore": 1}
            elif kind == NO_AREA:
                ann["area"] = -1.0
            annotations.append(ann)
            placed += 1
    return {"images": images, "annotations": annotations, "categories": [{"id": 1, "name": "person"}]}


def noisy_results(
    gt,
    rng: random.Random,
    *,
    kind: str,
    with_bbox: bool = True,
    spread=(0.02, 1.6),
    miss: float = 0.1,
    false_positives: int = 4,
    shift: float = 0.0,
    heavy_image: int = 0,
    crowd_hits: int = 0,
):
    """Detections near most ground truths (position noise of varying size), false positives, rounded
    scores (ties), one image with more than 100 detections, and one detection of another category;
    ``crowd_hits`` more near each crowd annotation."""
    images = {img["id"]: img for img in gt["images"]}
    out = []

    def emit(ann_like, image, x, y, score, category=1):
        cam = np.asarray(image["camera_matrix"])
        dist = np.asarray(image["dist_poly"])
        z = ann_like["keypoints_3d"][0][2] if ann_like and "keypoints_3d" in ann_like else 0.95
        uv = project(cam, dist, [[x, y, z], [x, y, 0.0]], image["width"], image["height"])
        r = {"image_id": image["id"], "category_id": category, "score": score}
        if kind == "position":
            r["position_on_pitch"] = rounded([x, y])
        else:
            r["keypoints"] = rounded([uv[0, 0], uv[0, 1], 0.9, uv[1, 0], uv[1, 1], 0.8])
        if with_bbox:
            disp = float(np.linalg.norm(uv[1] - uv[0]))
            h, w = 2.2 * disp, 0.99 * disp
            r["bbox"] = rounded([uv[0, 0] - w / 2, uv[1, 1] - h, w, h])
        out.append(r)

    for ann in gt["annotations"]:
        for _ in range(1 + (crowd_hits if ann.get("iscrowd") else 0)):
            if rng.random() < miss:
                continue
            sigma = rng.uniform(*spread)
            x = ann["position_on_pitch"][0] + rng.gauss(0, sigma) + shift
            y = ann["position_on_pitch"][1] + rng.gauss(0, sigma)
            score = round(max(0.0, min(1.0, 1.0 - sigma / 2 + rng.gauss(0, 0.15))), 2)
            emit(ann, images[ann["image_id"]], x, y, score)
    for image in gt["images"]:
        extra = 110 if image["id"] == heavy_image else false_positives
        for _ in range(extra):
            emit(None, image, rng.uniform(-25, 25), rng.uniform(-45, 45), round(rng.uniform(0, 0.7), 2))
    emit(None, gt["images"][1], 0.0, 0.0, 0.99, category=2)
    rng.shuffle(out)
    return out


def devkit_gt(gt):
    """The ground truth as the scorer loads it: flat keypoints and iscrowd = 0 where absent (xtcocotools
    needs it)."""
    data = copy.deepcopy(gt)
    for ann in data["annotations"]:
        if ann.get("keypoints") and isinstance(ann["keypoints"][0], list):
            ann["keypoints"] = [v for point in ann["keypoints"] for v in point]
        ann.setdefault("iscrowd", 0)
    return data


def devkit_results(results):
    res = copy.deepcopy(results)
    if res and "bbox" not in res[0] and "keypoints" not in res[0]:
        # loadRes gives ids and areas only to box, segmentation and keypoint results.
        for j, r in enumerate(res):
            r["id"], r["area"] = j + 1, 0.0
    return res


def run_devkit(gt, results, *, tau, score_threshold=None, keypoint_index=None, surrogate=False):
    return devkit_stats(
        devkit_gt(gt),
        devkit_results(results),
        tau=tau,
        score_threshold=score_threshold,
        keypoint_index=keypoint_index,
        surrogate=surrogate,
    )


def devkit_stats(gt, res, *, tau, score_threshold=None, keypoint_index=None, surrogate=False):
    """The devkit's stats on inputs already in its format (it mutates them)."""
    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = COCO()
        coco_gt.dataset = gt
        coco_gt.createIndex()
        coco_dt = coco_gt.loadRes(res) if res else COCO()
        ev = (BBoxLocSimCOCOeval if surrogate else LocSimCOCOeval)(coco_gt, coco_dt, "bbox")
        ev.locsim_tau = tau
        if surrogate or keypoint_index is not None:
            ev.params.position_from_keypoint_index = keypoint_index if keypoint_index is not None else 0
        if score_threshold is not None:
            ev.params.score_threshold = score_threshold
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return [float(s) for s in ev.stats]


def run_devkit_boxes(gt, results):
    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = COCO()
        coco_gt.dataset = devkit_gt(gt)
        coco_gt.createIndex()
        ev = COCOeval(coco_gt, coco_gt.loadRes(copy.deepcopy(results)), "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return [float(s) for s in ev.stats]


def release_cases(rng: random.Random):
    """The ground truth in the release's form and its cases: ``(gt, [(name, results, settings)], boxes)``."""
    gt = make_gt(rng)
    position = noisy_results(gt, rng, kind="position", with_bbox=False)
    keypoints = noisy_results(gt, rng, kind="keypoints", with_bbox=True)
    keypoints_plain = noisy_results(gt, rng, kind="keypoints", with_bbox=False, heavy_image=4)
    boxes = noisy_results(gt, rng, kind="keypoints", with_bbox=True, spread=(0.01, 0.5))
    wide = noisy_results(gt, rng, kind="position", with_bbox=False, spread=(0.5, 6.0), heavy_image=7)
    good = noisy_results(gt, rng, kind="position", with_bbox=False, spread=(0.01, 0.35), miss=0.03)
    perfect = at_annotations(gt["annotations"])
    hopeless = noisy_results(
        gt, rng, kind="position", with_bbox=False, shift=60.0, miss=0.0, false_positives=0, heavy_image=-1
    )
    cases = [
        ("position_tau1", position, {"tau": 1}),
        ("position_tau5", position, {"tau": 5}),
        ("position_tau1_threshold", position, {"tau": 1, "score_threshold": 0.3}),
        ("position_tau5_threshold", position, {"tau": 5, "score_threshold": 0.62}),
        ("position_good_tau1", good, {"tau": 1}),
        ("position_good_tau5", good, {"tau": 5}),
        ("position_wide_tau1", wide, {"tau": 1}),
        ("position_wide_tau5", wide, {"tau": 5}),
        ("keypoint_tau1", keypoints, {"tau": 1, "keypoint_index": 1}),
        ("keypoint_tau5_threshold", keypoints, {"tau": 5, "keypoint_index": 1, "score_threshold": 0.45}),
        ("keypoint_nobbox_tau1", keypoints_plain, {"tau": 1, "keypoint_index": 1}),
        ("keypoint_pelvis_tau5", keypoints_plain, {"tau": 5, "keypoint_index": 0}),
        ("bbox_surrogate_tau1", boxes, {"tau": 1, "surrogate": True}),
        ("bbox_surrogate_tau5", boxes, {"tau": 5, "surrogate": True}),
        ("perfect_tau1", perfect, {"tau": 1}),
        ("hopeless_tau1", hopeless, {"tau": 1}),
        ("empty_tau1", [], {"tau": 1}),
        ("empty_tau1_threshold", [], {"tau": 1, "score_threshold": 0.5}),
    ]
    return gt, cases, [("boxes", boxes)]


# The crowd ground truth, per image: people mixed with crowds, a frame of crowds only (detected), two frames
# without people (one without detections: not evaluated; one with false positives only), a frame with an
# annotation outside COCO's "all" area range, a frame with one crowd and no detections (a wrong frame: the
# devkit counts the crowd among the people), a crowd and one person, people with an ``ignore: 1`` field.
P, C, IGN, OUT = PERSON, CROWD, IGNORE_FIELD, NO_AREA
CROWD_SIZES = [(3840, 2160)] * 4 + [(960, 540)] * 2 + [(3840, 2160), (960, 540)]
CROWD_KINDS = [
    [P] * 5 + [C] + [P] * 5 + [IGN] + [P] * 4 + [C],
    [C, C],
    [],
    [],
    [P] * 6 + [OUT] + [P] * 3 + [C],
    [C],
    [C, P],
    [P] * 4 + [IGN, IGN] + [P] * 2,
]
SILENT_IMAGES = (2, 5)  # images without any detection in the noisy cases


def at_annotations(annotations, score: float = 0.9, offset: float = 0.0):
    """One detection at every annotation (crowds and ignored ones too), ``offset`` metres to the side."""
    return [
        {
            "image_id": a["image_id"],
            "category_id": 1,
            "score": score,
            "position_on_pitch": rounded([a["position_on_pitch"][0] + offset, a["position_on_pitch"][1]]),
        }
        for a in annotations
    ]


def crowd_cases(rng: random.Random):
    """The crowd ground truth (its own seed) and its cases: ``(gt, [(name, results, settings)], boxes)``."""
    gt = make_gt(rng, CROWD_SIZES, CROWD_KINDS)

    def noisy(**kwargs):
        return [r for r in noisy_results(gt, rng, **kwargs) if r["image_id"] not in SILENT_IMAGES]

    position = noisy(kind="position", with_bbox=False, crowd_hits=3)
    keypoints = noisy(kind="keypoints", with_bbox=True, crowd_hits=2, heavy_image=3)
    crowds = [a for a in gt["annotations"] if a.get("iscrowd")]
    perfect = at_annotations(gt["annotations"])
    absorbed = perfect + at_annotations(crowds, 0.8, 0.1) + at_annotations(crowds, 0.7, -0.1)
    on_ignored = at_annotations([a for a in gt["annotations"] if a.get("iscrowd") or a["area"] < 0])
    cases = [
        ("crowd_position_tau1", position, {"tau": 1}),
        ("crowd_position_tau5", position, {"tau": 5}),
        ("crowd_position_tau1_threshold", position, {"tau": 1, "score_threshold": 0.3}),
        ("crowd_keypoint_tau1", keypoints, {"tau": 1, "keypoint_index": 1}),
        ("crowd_keypoint_tau5_threshold", keypoints, {"tau": 5, "keypoint_index": 1, "score_threshold": 0.45}),
        ("crowd_bbox_surrogate_tau1", keypoints, {"tau": 1, "surrogate": True}),
        ("crowd_perfect_tau1", perfect, {"tau": 1}),
        ("crowd_absorbed_tau1", absorbed, {"tau": 1}),
        ("crowd_absorbed_tau1_threshold", absorbed, {"tau": 1, "score_threshold": 0.75}),
        ("crowd_on_ignored_tau1", on_ignored, {"tau": 1}),
        ("crowd_empty_tau1", [], {"tau": 1}),
    ]
    return gt, cases, [("crowd_boxes", keypoints)]


def write_fixtures(gt_name: str, cases_name: str, seed: int, gt, cases, box_cases) -> None:
    out = []
    for name, results, settings in cases:
        stats = run_devkit(gt, results, **settings)
        out.append(
            {
                "name": name,
                "tau": settings["tau"],
                "score_threshold": settings.get("score_threshold"),
                "position_from_keypoint_index": settings.get("keypoint_index"),
                "bbox_surrogate": settings.get("surrogate", False),
                "results": results,
                "stats": stats,
            }
        )
        print(
            f"{name:32s} mAP-LocSim {stats[0]:.4f} P {stats[12]:.3f} R {stats[13]:.3f} "
            f"thr {stats[15]:.3f} FA {stats[16]:.3f}",
            file=sys.stderr,
        )
    for name, results in box_cases:
        out.append({"name": name, "results": results, "box_stats": run_devkit_boxes(gt, results)})
    assert all(math.isfinite(s) or math.isnan(s) for c in out for s in c.get("stats", []))
    OUT_DIR.mkdir(parents=True, exist_ok=True)
    meta = {
        "sskit": sskit.__version__,
        "xtcocotools": getattr(xtcocotools, "__version__", "1.14.3"),
        "numpy": np.__version__,
        "seed": seed,
    }
    (OUT_DIR / gt_name).write_text(json.dumps(gt, separators=(",", ":")))
    (OUT_DIR / cases_name).write_text(json.dumps({"meta": meta, "cases": out}, separators=(",", ":"), allow_nan=True))


def main() -> None:
    write_fixtures("gt.json", "cases.json", SEED, *release_cases(random.Random(SEED)))
    write_fixtures("gt_crowd.json", "cases_crowd.json", CROWD_SEED, *crowd_cases(random.Random(CROWD_SEED)))


def score(argv: list[str]) -> None:
    import argparse

    parser = argparse.ArgumentParser(description="time the devkit's LocSimCOCOeval on one gt/results pair")
    parser.add_argument("gt")
    parser.add_argument("results")
    parser.add_argument("--tau", type=float, default=1.0)
    args = parser.parse_args(argv)
    gt = json.loads(Path(args.gt).read_text())
    results = json.loads(Path(args.results).read_text())
    gt, results = devkit_gt(gt), devkit_results(results)
    start = time.perf_counter()
    stats = devkit_stats(gt, results, tau=args.tau)
    print(json.dumps({"seconds": time.perf_counter() - start, "stats": stats}))


def score_cases(argv: list[str]) -> None:
    """The devkit's stats of many cases in one process (its imports take seconds): a json file holding a list
    of ``{"gt", "results", "tau", "score_threshold"}`` -> one json line, the list of their ``stats``."""
    import argparse

    parser = argparse.ArgumentParser(description="the devkit's LocSimCOCOeval stats of a json list of cases")
    parser.add_argument("cases")
    args = parser.parse_args(argv)
    cases = json.loads(Path(args.cases).read_text())
    stats = [run_devkit(c["gt"], c["results"], tau=c["tau"], score_threshold=c.get("score_threshold")) for c in cases]
    print(json.dumps(stats))


if __name__ == "__main__":
    if sys.argv[1:2] == ["--score"]:
        score(sys.argv[2:])
    elif sys.argv[1:2] == ["--score-cases"]:
        score_cases(sys.argv[2:])
    else:
        main()
