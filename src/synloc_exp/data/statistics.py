"""What a split holds, per annotation and per frame: box areas and heights, the pelvis-to-ground displacement
and the distance to the camera, summarized as the figures ``task=inspect_data`` and ``task=generate_data`` log."""

from __future__ import annotations

import numpy as np

from synloc_exp.geometry import camera_position

# COCO's area ranges: small < 32^2 <= medium < 96^2 <= large.
SMALL_AREA, LARGE_AREA = 32**2, 96**2


def split_statistics(dataset) -> dict[str, np.ndarray]:
    """Per-annotation arrays: area, box height, pelvis-ground pixel displacement, distance to the camera (m)."""
    people, area, height, displacement, distance = [], [], [], [], []
    for index in range(len(dataset)):
        anns = dataset.annotations(index)
        people.append(len(anns))
        centre = camera_position(dataset.calibration(index)["camera_matrix"])
        for ann in anns:
            area.append(ann.get("area", ann["bbox"][2] * ann["bbox"][3]))
            height.append(ann["bbox"][3])
            kp = np.asarray(ann["keypoints"], dtype=np.float64).reshape(-1, 3)
            displacement.append(float(np.linalg.norm(kp[1, :2] - kp[0, :2])))
            x, y = ann["position_on_pitch"]
            distance.append(float(np.linalg.norm(np.array([x, y, 0.0]) - centre)))
    return {
        "people": np.asarray(people, dtype=np.int64),
        "area": np.asarray(area, dtype=np.float64),
        "height": np.asarray(height, dtype=np.float64),
        "displacement": np.asarray(displacement, dtype=np.float64),
        "distance": np.asarray(distance, dtype=np.float64),
    }


def summarize(stats: dict[str, np.ndarray], prefix: str) -> dict[str, float]:
    people, area = stats["people"], stats["area"]
    n = max(len(area), 1)
    metrics = {
        f"{prefix}/images": float(len(people)),
        f"{prefix}/people": float(people.sum()),
        f"{prefix}/people_per_image_mean": float(people.mean()) if len(people) else 0.0,
        f"{prefix}/people_per_image_min": float(people.min()) if len(people) else 0.0,
        f"{prefix}/people_per_image_max": float(people.max()) if len(people) else 0.0,
        f"{prefix}/share_small": float((area < SMALL_AREA).sum() / n),
        f"{prefix}/share_medium": float(((area >= SMALL_AREA) & (area < LARGE_AREA)).sum() / n),
        f"{prefix}/share_large": float((area >= LARGE_AREA).sum() / n),
    }
    if len(area):
        metrics[f"{prefix}/box_height_median_px"] = float(np.median(stats["height"]))
        metrics[f"{prefix}/displacement_median_px"] = float(np.median(stats["displacement"]))
        metrics[f"{prefix}/distance_max_m"] = float(stats["distance"].max())
    return metrics
