"""Figures: far-touchline detections per strategy (the paper's Figure 3), keypoints, PR curves, split statistics."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from synloc_exp.data.statistics import LARGE_AREA, SMALL_AREA  # noqa: E402


def far_region(annotations: Sequence[Mapping], width: int, height: int, frac: float = 0.33) -> tuple[int, ...]:
    """A crop ``(x1, y1, x2, y2)`` of ``frac`` of the frame centred on its smallest (farthest) people."""
    crop_w, crop_h = int(width * frac), int(height * frac * 0.75)
    if annotations:
        boxes = np.array([a["bbox"] for a in annotations], dtype=np.float64)
        far = boxes[np.argsort(boxes[:, 3])[: max(3, len(boxes) // 4)]]
        cx, cy = np.median(far[:, 0] + far[:, 2] / 2), np.median(far[:, 1] + far[:, 3] / 2)
    else:
        cx, cy = width / 2, height * 0.3
    x1 = int(np.clip(cx - crop_w / 2, 0, width - crop_w))
    y1 = int(np.clip(cy - crop_h / 2, 0, height - crop_h))
    return x1, y1, x1 + crop_w, y1 + crop_h


def _results_by_image(results: Sequence[Mapping], score_threshold: float) -> dict[int, list[Mapping]]:
    by_image: dict[int, list[Mapping]] = {}
    for r in results:
        if r["score"] >= score_threshold:
            by_image.setdefault(int(r["image_id"]), []).append(r)
    return by_image


def strategy_comparison(
    frames: Sequence[Mapping], results_by_strategy: Mapping[str, Sequence[Mapping]], score_threshold: float = 0.3
):
    """Rows: frames; columns: strategies; each panel the far-touchline crop with GT (green) and detections."""
    names = list(results_by_strategy)
    indexed = {name: _results_by_image(res, score_threshold) for name, res in results_by_strategy.items()}
    fig, axes = plt.subplots(len(frames), len(names), figsize=(4.2 * len(names), 2.6 * len(frames)), squeeze=False)
    for row, frame in enumerate(frames):
        x1, y1, x2, y2 = far_region(frame["annotations"], frame["width"], frame["height"])
        for col, name in enumerate(names):
            ax = axes[row, col]
            ax.imshow(frame["image"][y1:y2, x1:x2])
            for ann in frame["annotations"]:
                bx, by, bw, bh = ann["bbox"]
                ax.add_patch(Rectangle((bx - x1, by - y1), bw, bh, fill=False, ec="lime", lw=0.8))
            for det in indexed[name].get(int(frame["image_id"]), []):
                bx, by, bw, bh = det["bbox"]
                ax.add_patch(Rectangle((bx - x1, by - y1), bw, bh, fill=False, ec="red", lw=0.8, ls="--"))
            ax.set_xlim(0, x2 - x1)
            ax.set_ylim(y2 - y1, 0)
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(name)
    fig.suptitle(f"far-touchline detections (green: ground truth, red: score >= {score_threshold:.2f})")
    fig.tight_layout()
    return fig


def keypoint_figure(frames: Sequence[Mapping], results: Sequence[Mapping], score_threshold: float = 0.3):
    """Predicted (red: pelvis, orange: ground) against true (green/cyan) keypoints on whole frames."""
    indexed = _results_by_image(results, score_threshold)
    fig, axes = plt.subplots(len(frames), 1, figsize=(12, 6.8 * len(frames)), squeeze=False)
    for ax, frame in zip(axes[:, 0], frames, strict=True):
        ax.imshow(frame["image"])
        true = np.array([a["keypoints"] for a in frame["annotations"]], dtype=np.float64).reshape(-1, 2, 3)
        pred = np.array(
            [r["keypoints"] for r in indexed.get(int(frame["image_id"]), []) if "keypoints" in r], dtype=np.float64
        ).reshape(-1, 2, 3)
        ax.scatter(true[:, 0, 0], true[:, 0, 1], s=10, c="lime", label="true pelvis")
        ax.scatter(true[:, 1, 0], true[:, 1, 1], s=10, c="cyan", label="true ground")
        ax.scatter(pred[:, 0, 0], pred[:, 0, 1], s=6, c="red", marker="x", label="predicted pelvis")
        ax.scatter(pred[:, 1, 0], pred[:, 1, 1], s=6, c="orange", marker="x", label="predicted ground")
        ax.set_axis_off()
    axes[0, 0].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


def pr_curve_figure(curves: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]], threshold: float | None = None):
    """``curves[name] = (recall, precision, scores)`` of the matching at LocSim 0.5, one line each."""
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for name, (recall, precision, scores) in curves.items():
        ax.plot(recall, precision, label=name)
        if threshold is not None and len(scores):
            at = np.searchsorted(-scores, -threshold, side="right") - 1
            if at >= 0:
                ax.plot(recall[at], precision[at], "o", color=ax.lines[-1].get_color())
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1.01), ylim=(0, 1.01), title="PR at LocSim 0.5 (tau = 1)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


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
    axes[1].set(xscale="log", title="area (COCO S/M/L)", xlabel="area (4K-equivalent px)", ylabel="boxes")
    axes[2].scatter(stats["distance"], stats["displacement"], s=3, alpha=0.4)
    axes[2].set(
        title="pelvis-to-ground displacement",
        xlabel="distance to camera (m)",
        ylabel="displacement (4K-equivalent px)",
        yscale="log" if len(stats["displacement"]) and stats["displacement"].min() > 0 else "linear",
    )
    fig.suptitle(title)
    fig.tight_layout()
    return fig
