"""Generate golden values from SAHI for tests/test_tiling.py.

SAHI is NOT a project dependency. Run this in a throwaway virtual environment:

    python3 -m venv /tmp/sahi-venv && /tmp/sahi-venv/bin/pip install sahi==0.12.8
    /tmp/sahi-venv/bin/python tools/make_sahi_fixtures.py

It writes tests/fixtures/sahi/grids.json (``sahi.slicing.get_slice_bboxes`` for many image sizes, slice
sizes and overlaps) and tests/fixtures/sahi/merge.json (``sahi.postprocess.combine`` GREEDYNMM and NMS with
IOS and IOU, class-agnostic and per class, on hand-made and random detections).
"""

from __future__ import annotations

import itertools
import json
import random
from pathlib import Path

import numpy as np
import sahi
from sahi.postprocess.backends import set_postprocess_backend
from sahi.postprocess.combine import GreedyNMMPostprocess, NMSPostprocess
from sahi.prediction import ObjectPrediction
from sahi.slicing import get_slice_bboxes

OUT_DIR = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "sahi"

# The sizes the project runs at, plus edge cases: images smaller than, equal to and exact multiples of the
# slice, one pixel more or less than a multiple, non-square slices and per-axis overlaps.
NAMED_GRIDS = [
    (3840, 2160, 1280, 0.2),
    (960, 540, 320, 0.2),
    (480, 270, 160, 0.2),
    (100, 80, 160, 0.2),
    (160, 160, 160, 0.2),
    (159, 161, 160, 0.2),
    (1, 1, 160, 0.2),
    (1280, 1280, 1280, 0.2),
    (1024 * 3 + 256, 1280, 1280, 0.2),
    (640, 640, 320, 0.0),
    (641, 639, 320, 0.0),
    (960, 540, [320, 160], 0.2),
    (960, 540, 320, [0.2, 0.5]),
    (1920, 1080, [640, 360], [0.25, 0.1]),
    (3840, 2160, 1280, 0.5),
    (1000, 1000, 100, 0.29),
    (50, 40, 7, 0.9),
]

SIZES = [1, 37, 100, 159, 160, 161, 256, 270, 300, 320, 480, 512, 540, 640, 720, 960, 1024, 1080, 1280, 1920]
SLICES = [64, 128, 160, 200, 256, 320, 512, 640, 1280, [320, 160], [160, 320], [300, 200]]
OVERLAPS = [0.0, 0.1, 0.15, 0.2, 0.25, 0.3, 0.33, 0.5, 0.75, 0.9, [0.2, 0.1], [0.0, 0.5]]
N_RANDOM_GRIDS = 400
# Keeps the fixture small: a tiny slice with a large overlap on a big image gives thousands of windows.
MAX_RANDOM_WINDOWS = 300


def sahi_grid(width: int, height: int, slice_size, overlap) -> list[list[int]]:
    slice_w, slice_h = (slice_size, slice_size) if isinstance(slice_size, int) else slice_size
    ratio_w, ratio_h = (overlap, overlap) if isinstance(overlap, float) else overlap
    return get_slice_bboxes(
        image_height=height,
        image_width=width,
        slice_height=slice_h,
        slice_width=slice_w,
        auto_slice_resolution=False,
        overlap_height_ratio=ratio_h,
        overlap_width_ratio=ratio_w,
    )


def grid_cases(rng: random.Random) -> list[dict]:
    combos = list(itertools.product(SIZES, SIZES, SLICES, OVERLAPS))
    rng.shuffle(combos)
    cases = []
    for i, (width, height, slice_size, overlap) in enumerate(NAMED_GRIDS + combos):
        windows = sahi_grid(width, height, slice_size, overlap)
        if i >= len(NAMED_GRIDS) and len(windows) > MAX_RANDOM_WINDOWS:
            continue
        cases.append(
            {
                "width": width,
                "height": height,
                "slice_size": slice_size,
                "overlap": overlap,
                "windows": [[int(v) for v in w] for w in windows],
            }
        )
        if len(cases) == len(NAMED_GRIDS) + N_RANDOM_GRIDS:
            break
    return cases


def hand_made_detections() -> list[dict]:
    """Overlaps whose merge result is easy to reason about (boxes [x1, y1, x2, y2])."""
    return [
        {"name": "disjoint", "boxes": [[0, 0, 10, 10], [20, 20, 30, 30]], "scores": [0.9, 0.8]},
        {"name": "nested", "boxes": [[0, 0, 100, 100], [10, 10, 20, 20]], "scores": [0.5, 0.9]},
        {"name": "half_split", "boxes": [[0, 0, 20, 40], [10, 0, 30, 40]], "scores": [0.7, 0.6]},
        {
            # A person cut by a window edge: two partial boxes and the full-frame box.
            "name": "boundary_split",
            "boxes": [[100, 50, 130, 140], [125, 50, 150, 140], [98, 48, 152, 142]],
            "scores": [0.6, 0.55, 0.8],
        },
        {
            # With IOU the third box matches the keeper but not the union grown by the second one.
            "name": "chain_recheck",
            "boxes": [[0, 0, 10, 10], [0, 0, 10, 19], [0, 0, 19, 10]],
            "scores": [0.9, 0.8, 0.7],
        },
        {"name": "exact_threshold", "boxes": [[0, 0, 10, 10], [5, 0, 15, 10]], "scores": [0.9, 0.8]},
        {"name": "duplicates", "boxes": [[5, 5, 15, 25], [5, 5, 15, 25], [5, 5, 15, 25]], "scores": [0.3, 0.3, 0.9]},
        {"name": "tied_scores", "boxes": [[0, 0, 10, 10], [2, 0, 12, 10], [4, 0, 14, 10]], "scores": [0.5, 0.5, 0.5]},
        {"name": "single", "boxes": [[3, 4, 5, 6]], "scores": [0.1]},
    ]


def random_detections(rng: np.random.Generator, n_cases: int) -> list[dict]:
    """Clusters of jittered boxes, as detections of one athlete from overlapping windows look."""
    cases = []
    for i in range(n_cases):
        n_objects = int(rng.integers(1, 15))
        centres = rng.uniform(50, 900, size=(n_objects, 2))
        sizes = rng.uniform(8, 120, size=(n_objects, 2))
        boxes = []
        for centre, size in zip(centres, sizes, strict=True):
            for _ in range(int(rng.integers(1, 5))):
                c = centre + rng.normal(0, 0.15, 2) * size
                s = size * rng.uniform(0.5, 1.2, 2)
                boxes.append([c[0] - s[0] / 2, c[1] - s[1] / 2, c[0] + s[0] / 2, c[1] + s[1] / 2])
        boxes = np.round(np.clip(np.asarray(boxes), 0, None), 3)
        scores = np.round(rng.uniform(0.05, 1.0, len(boxes)), 6)
        cases.append({"name": f"random_{i}", "boxes": boxes.tolist(), "scores": scores.tolist()})
    return cases


def sahi_merge(boxes, scores, labels, method: str, metric: str, threshold: float, class_agnostic: bool):
    predictions = [
        ObjectPrediction(bbox=list(b), score=float(s), category_id=int(c), category_name=str(c))
        for b, s, c in zip(boxes, scores, labels, strict=True)
    ]
    cls = {"greedynmm": GreedyNMMPostprocess, "nms": NMSPostprocess}[method]
    merged = cls(match_threshold=threshold, match_metric=metric.upper(), class_agnostic=class_agnostic)(predictions)
    return {
        "boxes": [[float(v) for v in p.bbox.to_xyxy()] for p in merged],
        "scores": [float(p.score.value) for p in merged],
        "labels": [int(p.category.id) for p in merged],
    }


def merge_cases(rng: np.random.Generator) -> list[dict]:
    detections = hand_made_detections() + random_detections(rng, 25)
    settings = [
        ("greedynmm", "ios", 0.5, True),
        ("greedynmm", "iou", 0.5, True),
        ("greedynmm", "ios", 0.8, True),
        ("greedynmm", "iou", 0.3, False),
        ("nms", "iou", 0.5, True),
        ("nms", "ios", 0.5, True),
        ("nms", "iou", 0.7, False),
    ]
    cases = []
    for det in detections:
        labels = rng.integers(0, 2, len(det["scores"])).tolist()
        for method, metric, threshold, class_agnostic in settings:
            expected = sahi_merge(det["boxes"], det["scores"], labels, method, metric, threshold, class_agnostic)
            cases.append(
                {
                    "name": det["name"],
                    "boxes": det["boxes"],
                    "scores": det["scores"],
                    "labels": labels,
                    "method": method,
                    "metric": metric,
                    "threshold": threshold,
                    "class_agnostic": class_agnostic,
                    "expected": expected,
                }
            )
    return cases


def main() -> None:
    # The numpy backend is SAHI's reference path; the others are accelerations of the same loops.
    set_postprocess_backend("numpy")
    OUT_DIR.mkdir(parents=True, exist_ok=True)
    meta = {"sahi_version": sahi.__version__, "generator": "tools/make_sahi_fixtures.py"}
    grids = {"meta": meta, "cases": grid_cases(random.Random(0))}
    merges = {"meta": meta, "cases": merge_cases(np.random.default_rng(0))}
    for name, obj in (("grids.json", grids), ("merge.json", merges)):
        (OUT_DIR / name).write_text(json.dumps(obj, separators=(",", ":")) + "\n")


if __name__ == "__main__":
    main()
