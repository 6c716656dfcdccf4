"""``task=inspect_data``: validate one split and log its statistics and plots."""

from __future__ import annotations

import logging

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from synloc_exp.data.sources import data_root, open_split, split_fingerprint  # noqa: E402
from synloc_exp.geometry import camera_position  # noqa: E402
from synloc_exp.reporting.visualize import montage  # noqa: E402

log = logging.getLogger(__name__)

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


def statistics_figure(stats: dict[str, np.ndarray], title: str):
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    people = stats["people"]
    axes[0].hist(people, bins=np.arange(people.min(initial=0), people.max(initial=0) + 2) - 0.5)
    axes[0].set(title="people per image", xlabel="people", ylabel="images")
    area = np.maximum(stats["area"], 1.0)
    bins = np.logspace(0, np.log10(area.max(initial=10)) + 0.1, 40)
    axes[1].hist(area, bins=bins, color="tab:gray")
    for edge, label in ((SMALL_AREA, "S | M"), (LARGE_AREA, "M | L")):
        axes[1].axvline(edge, color="tab:red", linestyle="--")
        axes[1].text(edge, axes[1].get_ylim()[1] * 0.9, label, ha="center", color="tab:red")
    axes[1].set(xscale="log", title="box area (COCO S/M/L)", xlabel="area (px)", ylabel="boxes")
    axes[2].scatter(stats["distance"], stats["displacement"], s=3, alpha=0.4)
    axes[2].set(
        title="pelvis-to-ground displacement",
        xlabel="distance to camera (m)",
        ylabel="displacement (px)",
        yscale="log" if len(stats["displacement"]) and stats["displacement"].min() > 0 else "linear",
    )
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    split = cfg.task.split
    root = data_root(cfg, [split])
    dataset = open_split(cfg, split, root)
    checks = cfg.task.check_images
    if checks == "all":
        dataset.check_images()
    elif checks == "sample" and len(dataset):
        picks = np.linspace(0, len(dataset) - 1, min(cfg.task.num_image_checks, len(dataset))).astype(int)
        dataset.check_images(sorted(set(picks.tolist())))
    tracker.set_tags({"data_fingerprint": split_fingerprint(cfg, split, root), "data_root": str(root)})
    stats = split_statistics(dataset)
    metrics = summarize(stats, split)
    tracker.log_figure(statistics_figure(stats, f"{cfg.data.name} / {split}"), f"inspect_{split}.png")
    if len(dataset):
        tracker.log_figure(montage(dataset, n=min(4, len(dataset))), f"montage_{split}.png")
    for key, value in metrics.items():
        log.info("%s = %.4g", key, value)
    return metrics
