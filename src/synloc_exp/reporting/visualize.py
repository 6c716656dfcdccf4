"""Ground truth drawn on frames: boxes, pelvis and ground keypoints, and a montage of a few frames."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from synloc_exp.data.format import flatten_keypoints

BOX_COLOUR = (255, 215, 0)
PELVIS_COLOUR = (255, 40, 40)
GROUND_COLOUR = (40, 120, 255)


def draw_ground_truth(image: np.ndarray, annotations: Sequence[Mapping[str, Any]], thickness: int = 1) -> np.ndarray:
    """A copy of ``image`` (H, W, 3) uint8 RGB with each person's box, pelvis (red) and ground point (blue).

    Keypoints may be flat ``[u, v, s, u, v, s]`` or nested; the pelvis-to-ground segment shows the
    perspective displacement the pose model must learn. Sizes follow the frame width so 4K frames stay legible.
    """
    out = np.ascontiguousarray(image).copy()
    scale = max(1, round(out.shape[1] / 960))
    line = thickness * scale
    for ann in annotations:
        x, y, w, h = (float(v) for v in ann["bbox"])
        cv2.rectangle(out, (round(x), round(y)), (round(x + w), round(y + h)), BOX_COLOUR, line, cv2.LINE_AA)
        if "keypoints" not in ann:
            continue
        points = np.asarray(flatten_keypoints(ann["keypoints"]), dtype=np.float64).reshape(-1, 3)
        pelvis, ground = (tuple(int(round(c)) for c in p[:2]) for p in points[:2])
        cv2.line(out, pelvis, ground, (255, 255, 255), line, cv2.LINE_AA)
        cv2.circle(out, pelvis, scale, PELVIS_COLOUR, -1, cv2.LINE_AA)
        cv2.circle(out, ground, scale, GROUND_COLOUR, -1, cv2.LINE_AA)
    return out


def _frames(dataset_or_frames, n: int) -> list[Mapping[str, Any]]:
    count = len(dataset_or_frames)
    picks = np.unique(np.linspace(0, count - 1, min(n, count)).round().astype(int)) if count else []
    return [dataset_or_frames[int(i)] for i in picks]


def montage(dataset_or_frames, n: int = 4, columns: int = 2, width: float = 16.0, zoom: bool = True):
    """A matplotlib Figure of ``n`` evenly spaced frames with their ground truth drawn.

    ``dataset_or_frames`` is a ``SynLocDataset`` or a sequence of dicts with ``image`` and ``annotations``
    (and optionally ``file_name``). With ``zoom``, each frame is followed by a 3x crop around the smallest
    (farthest) person, where the far-field difficulty lives. Boxes in yellow, pelvis red, ground point blue.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = _frames(dataset_or_frames, n)
    panels = []
    for frame in frames:
        drawn = draw_ground_truth(frame["image"], frame["annotations"])
        title = f"{frame.get('file_name', '')}: {len(frame['annotations'])} people"
        panels.append((drawn, title))
        if zoom and frame["annotations"]:
            panels.append((_zoom_on_smallest(frame["image"], frame["annotations"]), "far field (3x)"))
    columns = max(1, min(columns * (2 if zoom else 1), len(panels)))
    rows = max(1, -(-len(panels) // columns))
    aspect = frames[0]["image"].shape[0] / frames[0]["image"].shape[1] if frames else 9 / 16
    fig, axes = plt.subplots(rows, columns, figsize=(width, width / columns * aspect * rows + 0.4 * rows))
    for ax in np.atleast_1d(axes).ravel():
        ax.axis("off")
    for ax, (image, title) in zip(np.atleast_1d(axes).ravel(), panels, strict=False):
        ax.imshow(image)
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return fig


def _zoom_on_smallest(image: np.ndarray, annotations: Sequence[Mapping[str, Any]], factor: int = 3) -> np.ndarray:
    """A ``factor``x crop around the person with the smallest box, ground truth drawn after the zoom."""
    height, width = image.shape[:2]
    smallest = min(annotations, key=lambda a: a["bbox"][3])
    x, y, w, h = smallest["bbox"]
    crop_w, crop_h = width // factor, height // factor
    x0 = int(np.clip(x + w / 2 - crop_w / 2, 0, width - crop_w))
    y0 = int(np.clip(y + h / 2 - crop_h / 2, 0, height - crop_h))
    crop = image[y0 : y0 + crop_h, x0 : x0 + crop_w]
    zoomed = cv2.resize(crop, (crop_w * factor, crop_h * factor), interpolation=cv2.INTER_NEAREST)
    # Pixel centres map as u' = factor * (u - x0) + (factor - 1) / 2; box edges as x' = factor * (x - x0).
    shifted = []
    for ann in annotations:
        bx, by, bw, bh = ann["bbox"]
        moved = {"bbox": [factor * (bx - x0), factor * (by - y0), factor * bw, factor * bh]}
        if "keypoints" in ann:
            points = np.asarray(flatten_keypoints(ann["keypoints"]), dtype=np.float64).reshape(-1, 3)
            points[:, :2] = factor * (points[:, :2] - [x0, y0]) + (factor - 1) / 2
            moved["keypoints"] = points.ravel().tolist()
        shifted.append(moved)
    return draw_ground_truth(zoomed, shifted)
