"""BAAT time per frame (300 coarse boxes, target < 5 ms at 3840x2160), its windows, and merge timings.

Coarse boxes are synthetic athletes under perspective: small near the far touchline (top of the frame),
large near the camera. "clustered": 25 athletes, each returned ~11 times with jitter by a coarse pass at
confidence 0.001, plus 25 clutter boxes (what a YOLO pass capped at 300 detections looks like); "uniform":
300 independent boxes all over the pitch, a stress case where the windows chain into each other.
"""

from __future__ import annotations

import time

import numpy as np

from synloc_exp.tiling import baat_windows, merge_detections, sahi_grid

N_BOXES = 300
N_FRAMES = 40
# (label, width, height, slice, overlap): the paper's scale and the demo scale.
SCALES = [("3840x2160", 3840, 2160, 1280, 0.2), ("960x540", 960, 540, 320, 0.2)]


def athletes(rng: np.random.Generator, width: int, height: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, 4) xyxy athlete-like boxes and (n,) scores; box height grows from the far to the near side."""
    cy = rng.uniform(0.25 * height, height, n)
    cx = rng.uniform(0, width, n)
    h = (0.015 + 0.17 * (cy - 0.25 * height) / (0.75 * height)) * height * rng.uniform(0.7, 1.3, n)
    w = h * rng.uniform(0.3, 0.6, n)
    boxes = np.stack([cx - w / 2, cy - h, cx + w / 2, cy], axis=1)
    boxes = np.clip(boxes, 0, [width, height, width, height])
    return boxes, rng.beta(0.5, 2.0, n)


def coarse_pass(rng: np.random.Generator, width: int, height: int, kind: str) -> tuple[np.ndarray, np.ndarray]:
    """(N_BOXES, 4) coarse boxes and scores of one frame, "clustered" or "uniform" (see the module doc)."""
    if kind == "uniform":
        return athletes(rng, width, height, N_BOXES)
    people, _ = athletes(rng, width, height, 25)
    n_dup = N_BOXES - 25
    which = rng.integers(0, len(people), n_dup)
    size = (people[:, 2:] - people[:, :2])[which]
    centre = (people[:, :2] + people[:, 2:])[which] / 2 + rng.normal(0, 0.1, (n_dup, 2)) * size
    half = size * rng.uniform(0.4, 0.6, (n_dup, 2))
    dups = np.concatenate([centre - half, centre + half], axis=1)
    clutter, _ = athletes(rng, width, height, 25)
    boxes = np.clip(np.concatenate([dups, clutter]), 0, [width, height, width, height])
    scores = np.concatenate([rng.uniform(0.001, 0.9, n_dup), rng.uniform(0.001, 0.05, 25)])
    return boxes, scores


def per_call_seconds(fn, calls: int) -> float:
    """Best of 3 runs of ``calls`` calls, per call."""
    best = np.inf
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - start) / calls)
    return best


def window_stats(windows, iterations: int) -> dict[str, float]:
    win = np.asarray(windows, dtype=np.int64).reshape(-1, 4)
    areas = (win[:, 2] - win[:, 0]) * (win[:, 3] - win[:, 1])
    return {
        "num_windows": float(len(win)),
        "num_unique_windows": float(len(np.unique(win, axis=0))),
        "mean_window_area": float(areas.mean()) if len(win) else 0.0,
        "iterations": float(iterations),
    }


def run(report) -> None:
    rng = np.random.default_rng(0)
    for label, width, height, slice_size, overlap in SCALES:
        for kind, steer, threshold in (
            ("clustered", "all boxes", None),
            ("clustered", "score>=0.1", 0.1),
            ("uniform", "all boxes", None),
        ):
            frames = [coarse_pass(rng, width, height, kind) for _ in range(N_FRAMES)]
            times, stats = [], []
            for boxes, scores in frames:
                start = time.perf_counter()
                windows, iterations = baat_windows(
                    width, height, boxes, slice_size, overlap, scores=scores, steer_threshold=threshold
                )
                times.append(time.perf_counter() - start)
                stats.append(window_stats(windows, iterations))
            tag = f"BAAT {label} {N_BOXES} {kind} coarse boxes, {steer}"
            report(f"{tag}: time per frame (median)", 1e3 * float(np.median(times)), "ms")
            report(f"{tag}: windows per frame", np.mean([s["num_windows"] for s in stats]), "windows")
            report(f"{tag}: unique windows per frame", np.mean([s["num_unique_windows"] for s in stats]), "windows")
            grid_area = slice_size * slice_size
            mean_area = np.mean([s["mean_window_area"] for s in stats])
            report(f"{tag}: mean window area", mean_area, "px^2")
            report(f"{tag}: mean window area / slice area", mean_area / grid_area, "x")
            report(f"{tag}: iterations per frame (mean)", np.mean([s["iterations"] for s in stats]), "iter")
            report(f"{tag}: iterations per frame (max)", np.max([s["iterations"] for s in stats]), "iter")
        grid_s = per_call_seconds(lambda w=width, h=height, s=slice_size, o=overlap: sahi_grid(w, h, s, o), 2000)
        report(f"sahi_grid {label}/{slice_size}/{overlap}", 1e6 * grid_s, "us")

    # Detections of 9 passes (8 windows + full frame): each athlete seen 1-4 times, jittered.
    for n_athletes in (40, 250):
        boxes, _ = athletes(rng, 3840, 2160, n_athletes)
        copies = rng.integers(1, 5, n_athletes)
        dets = np.repeat(boxes, copies, axis=0)
        dets = dets + rng.normal(0, 2.0, dets.shape)
        dets[:, 2:] = np.maximum(dets[:, 2:], dets[:, :2])
        scores = rng.uniform(0.1, 1.0, len(dets))
        for method, metric in (("greedynmm", "ios"), ("nms", "iou")):
            sec = per_call_seconds(lambda d=dets, s=scores, m=method, k=metric: merge_detections(d, s, None, m, k), 20)
            report(f"merge {method}/{metric} {len(dets)} detections", 1e3 * sec, "ms")
