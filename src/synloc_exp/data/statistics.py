"""What a split holds, per annotation and per frame, in 4K-equivalent pixels: box sizes, COCO S/M/L, the
distance to the camera, how the SAHI grid cuts the boxes and how high the cameras stand. ``task=inspect_data``
and ``task=generate_data`` log these figures; ``statistics_table`` prints them side by side for several splits.

Sizes are scaled to a 3840-pixel-wide frame (the release's 4K), so that a demo split (960x540) and a released
split read on one scale; S/M/L use the annotation ``area`` (the visible segmentation, or the box area where a
converted scene had none), as COCO AP_S/M/L and this project's evaluation do. Distances are 3D, from the
camera centre to the athlete's ground point.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from synloc_exp.geometry import camera_position
from synloc_exp.tiling import full_containment, partial_containment, sahi_grid

# COCO's area ranges: small < 32^2 <= medium < 96^2 <= large.
SMALL_AREA, LARGE_AREA = 32**2, 96**2
UHD_WIDTH = 3840  # the release's frame width: sizes are given as if every frame were this wide
# The paper's SAHI grid at 4K, scaled to each frame's width.
UHD_SLICE, SLICE_OVERLAP = 1280, 0.2
NEAR_FIELD = (7.0, 12.0)  # metres: the paper's near field (geometric consistency)
LARGE_RADIUS = 18.0  # metres: within it a real athlete is COCO-large at 4K (area x d^2 = 2.98e6)
LOW_CAMERA = 12.0  # metres: a camera below it sees near athletes large


def _grid(width: int, height: int) -> np.ndarray:
    """The frame's SAHI grid (the paper's 4K grid scaled to its width), float64 xyxy."""
    slice_size = max(1, round(UHD_SLICE * width / UHD_WIDTH))
    return sahi_grid(int(width), int(height), slice_size, SLICE_OVERLAP).astype(np.float64)


def split_statistics(dataset) -> dict[str, np.ndarray]:
    """Per-annotation and per-frame arrays of a split, sizes in 4K-equivalent pixels.

    Per annotation: ``area``, ``height``, ``width`` (box), ``displacement`` (pelvis to ground keypoint),
    ``distance`` (m), ``cut`` (partly inside a SAHI window), ``uncovered`` (inside no window whole),
    ``at_edge`` (the box touches the frame's edge: a person the frame cuts).
    Per frame: ``people`` and ``camera_height`` (m).
    """
    flags = ("cut", "uncovered", "at_edge")
    columns: dict[str, list] = {k: [] for k in ("area", "height", "width", "displacement", "distance", *flags)}
    people, camera_height = [], []
    grids: dict[tuple[int, int], np.ndarray] = {}
    for index in range(len(dataset)):
        meta = dataset.meta(index)
        anns = meta["annotations"]
        scale = UHD_WIDTH / float(meta["width"])
        people.append(len(anns))
        centre = camera_position(meta["camera_matrix"])
        camera_height.append(float(centre[2]))
        boxes = np.array([a["bbox"] for a in anns], dtype=np.float64).reshape(-1, 4)
        xyxy = np.concatenate([boxes[:, :2], boxes[:, :2] + boxes[:, 2:]], axis=1)
        size = (meta["width"], meta["height"])
        if size not in grids:
            grids[size] = _grid(*size)
        windows = grids[size]
        columns["cut"] += partial_containment(windows, xyxy).any(axis=0).tolist()
        columns["uncovered"] += (~full_containment(windows, xyxy).any(axis=0)).tolist()
        frame = np.array([[0.5, 0.5, meta["width"] - 0.5, meta["height"] - 0.5]])
        columns["at_edge"] += (~full_containment(frame, xyxy)[0]).tolist()
        for ann, (_, _, w, h) in zip(anns, boxes, strict=True):
            columns["area"].append(ann.get("area", w * h) * scale**2)
            columns["height"].append(h * scale)
            columns["width"].append(w * scale)
            kp = np.asarray(ann["keypoints"], dtype=np.float64).reshape(-1, 3)
            columns["displacement"].append(float(np.linalg.norm(kp[1, :2] - kp[0, :2])) * scale)
            x, y = ann["position_on_pitch"]
            columns["distance"].append(float(np.linalg.norm(np.array([x, y, 0.0]) - centre)))
    stats = {k: np.asarray(v, dtype=bool if k in flags else np.float64) for k, v in columns.items()}
    stats["people"] = np.asarray(people, dtype=np.int64)
    stats["camera_height"] = np.asarray(camera_height, dtype=np.float64)
    return stats


def summarize(stats: Mapping[str, np.ndarray], prefix: str) -> dict[str, float]:
    """The split's figures as ``<prefix>/<name>`` metrics (NaN where a split has no annotation)."""
    people, area, distance, height = stats["people"], stats["area"], stats["distance"], stats["height"]
    cameras = np.unique(stats["camera_height"].round(3))

    def share(mask) -> float:
        return float(np.mean(mask)) if len(area) else float("nan")

    def pick(values, fn) -> float:
        return float(fn(values)) if len(values) else float("nan")

    lo, hi = NEAR_FIELD
    metrics = {
        "images": float(len(people)),
        "people": float(people.sum()),
        "people_per_image_mean": pick(people, np.mean),
        "people_per_image_min": pick(people, np.min),
        "people_per_image_max": pick(people, np.max),
        "share_images_under_10_people": pick(people < 10, np.mean),
        "share_small": share(area < SMALL_AREA),
        "share_medium": share((area >= SMALL_AREA) & (area < LARGE_AREA)),
        "share_large": share(area >= LARGE_AREA),
        "box_height_p5_px": pick(height, lambda v: np.percentile(v, 5)),
        "box_height_median_px": pick(height, np.median),
        "box_height_p95_px": pick(height, lambda v: np.percentile(v, 95)),
        "box_height_p99_px": pick(height, lambda v: np.percentile(v, 99)),
        "box_height_max_px": pick(height, np.max),
        "width_over_height_median": pick(stats["width"] / np.maximum(height, 1e-9), np.median),
        "area_over_height2_median": pick(area / np.maximum(height, 1e-9) ** 2, np.median),
        "displacement_median_px": pick(stats["displacement"], np.median),
        "distance_min_m": pick(distance, np.min),
        "distance_p1_m": pick(distance, lambda v: np.percentile(v, 1)),
        "distance_median_m": pick(distance, np.median),
        "distance_max_m": pick(distance, np.max),
        f"share_within_{LARGE_RADIUS:g}m": share(distance < LARGE_RADIUS),
        f"share_{lo:g}_{hi:g}m": share((distance >= lo) & (distance < hi)),
        "share_cut_by_window": share(stats["cut"]),
        "share_in_no_window": share(stats["uncovered"]),
        "share_cut_by_frame": share(stats["at_edge"]),
        "cameras": float(len(cameras)),
        "camera_height_min_m": pick(cameras, np.min),
        "camera_height_median_m": pick(stats["camera_height"], np.median),
        "camera_height_max_m": pick(cameras, np.max),
        f"cameras_below_{LOW_CAMERA:g}m": float((cameras < LOW_CAMERA).sum()),
    }
    return {f"{prefix}/{k}": v for k, v in metrics.items()}


def statistics_table(columns: Mapping[str, Mapping[str, float]], names: Sequence[str] | None = None) -> str:
    """A markdown table: one row per figure, one column per summarized split (``{title: summarize(...)}``)."""
    titles = list(columns)
    per_title = {t: {k.split("/", 1)[1]: v for k, v in columns[t].items()} for t in titles}
    keys = list(names) if names else list(dict.fromkeys(k for t in titles for k in per_title[t]))
    lines = ["| | " + " | ".join(titles) + " |", "|---|" + "---|" * len(titles)]
    for key in keys:
        cells = []
        for title in titles:
            value = per_title[title].get(key, float("nan"))
            cells.append("--" if not np.isfinite(value) else f"{value:.4g}")
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
