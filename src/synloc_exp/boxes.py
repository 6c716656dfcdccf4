"""Box and crop transforms on arrays: box formats, the detector's letterbox and the top-down crop affines of
the pose model (the detector's output decoding, torch code, is :mod:`synloc_exp.models.detection`).

Letterboxing is resize-to-fit then pad at the bottom and right (the image stays at the top-left corner), so
mapping a box back to the image is a division by the per-axis resize factors and never needs an offset.
Training (the crop and frame caches) and inference resize with this same function, so the two see
identically interpolated pixels.

Crop geometry follows mmpose's top-down pipeline: a box ``[x, y, w, h]`` becomes a centre and a ``scale``
(w, h) padded by 1.25 and stretched to the input aspect; an affine warp maps the centre to ``(W / 2, H / 2)``
and the scaled box onto the ``W x H`` input. All of it is in frame pixels and composed as 2x3 matrices, so
the crop cache, the augmentation and decoding share one convention. Pure functions; imports no other layer.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np


def xywh_to_xyxy(boxes: np.ndarray) -> np.ndarray:
    """(N, 4) [x, y, w, h] -> (N, 4) [x1, y1, x2, y2]."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    return np.concatenate([boxes[:, :2], boxes[:, :2] + boxes[:, 2:]], axis=1)


def xyxy_to_xywh(boxes: np.ndarray) -> np.ndarray:
    """(N, 4) [x1, y1, x2, y2] -> (N, 4) [x, y, w, h], in the input's float dtype (float64 for any other): a
    float32 detector box gets the width float32 arithmetic gives it."""
    boxes = np.asarray(boxes).reshape(-1, 4)
    if not np.issubdtype(boxes.dtype, np.floating):
        boxes = boxes.astype(np.float64)
    return np.concatenate([boxes[:, :2], boxes[:, 2:] - boxes[:, :2]], axis=1)


PAD_VALUE = 114


def fit_scale(width: int, height: int, size: int) -> tuple[float, float, int, int]:
    """Per-axis factors (sx, sy) and the resized (w, h) that fit a (width, height) image in size x size."""
    ratio = size / max(width, height)
    new_w, new_h = max(1, min(size, round(width * ratio))), max(1, min(size, round(height * ratio)))
    return new_w / width, new_h / height, new_w, new_h


def resize_to_fit(image: np.ndarray, size: int) -> tuple[np.ndarray, tuple[float, float]]:
    """Resize (H, W, 3) so the long side is ``size`` (area filter when shrinking) -> (image, (sx, sy))."""
    height, width = image.shape[:2]
    sx, sy, new_w, new_h = fit_scale(width, height, size)
    if (new_w, new_h) == (width, height):
        return image, (1.0, 1.0)
    interp = cv2.INTER_AREA if new_w < width else cv2.INTER_LINEAR
    return cv2.resize(image, (new_w, new_h), interpolation=interp), (sx, sy)


def letterbox(image: np.ndarray, size: int) -> tuple[np.ndarray, tuple[float, float]]:
    """(H, W, 3) uint8 -> (size, size, 3) uint8 canvas with the resized image at the top-left, and (sx, sy)."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"letterbox expects an (H, W, 3) image, got shape {image.shape}")
    resized, scale = resize_to_fit(image, size)
    canvas = np.full((size, size, 3), PAD_VALUE, dtype=np.uint8)
    canvas[: resized.shape[0], : resized.shape[1]] = resized
    return canvas, scale


def box_to_center_scale(boxes_xywh: np.ndarray, aspect: float, padding: float = 1.25) -> tuple[np.ndarray, ...]:
    """(N, 4) boxes ``[x, y, w, h]`` -> centre (N, 2), scale (N, 2) padded and widened/heightened to
    ``scale_w / scale_h == aspect`` (mmpose's ``bbox_xyxy2cs`` + ``fix_aspect_ratio``)."""
    boxes = np.asarray(boxes_xywh, dtype=np.float64).reshape(-1, 4)
    center = boxes[:, :2] + boxes[:, 2:] * 0.5
    scale = boxes[:, 2:] * padding
    w, h = scale[:, 0], scale[:, 1]
    wide = w > h * aspect
    scale = np.stack([np.where(wide, w, h * aspect), np.where(wide, w / aspect, h)], axis=1)
    # A degenerate box still gets a crop (a pixel-sized one), so every annotation has a crop.
    return center, np.maximum(scale, [aspect, 1.0])


def warp_matrices(
    center: np.ndarray,
    scale: np.ndarray,
    output_size: Sequence[int],
    rotation_deg: np.ndarray | None = None,
    flip: np.ndarray | None = None,
) -> np.ndarray:
    """(N, 2) centres and (N, 2) scales (frame px) -> (N, 2, 3) affine matrices frame -> output pixels.

    The centre goes to ``(W / 2, H / 2)``, ``scale`` spans the output, the content is rotated by
    ``rotation_deg`` (counter-clockwise in the image) and, where ``flip``, mirrored as ``x -> W - 1 - x``
    (the same mapping as flipping the output array).
    """
    center = np.asarray(center, dtype=np.float64).reshape(-1, 2)
    scale = np.asarray(scale, dtype=np.float64).reshape(-1, 2)
    n = len(center)
    out_w, out_h = float(output_size[0]), float(output_size[1])
    theta = np.deg2rad(np.zeros(n) if rotation_deg is None else np.asarray(rotation_deg, dtype=np.float64))
    sx, sy = out_w / scale[:, 0], out_h / scale[:, 1]
    cos, sin = np.cos(theta), np.sin(theta)
    m = np.zeros((n, 2, 3))
    # out = R(theta) @ diag(sx, sy) @ (p - c) + (W/2, H/2); image y points down, so "counter-clockwise on
    # screen" is the matrix [[cos, sin], [-sin, cos]].
    m[:, 0, 0], m[:, 0, 1] = cos * sx, sin * sy
    m[:, 1, 0], m[:, 1, 1] = -sin * sx, cos * sy
    m[:, :, 2] = np.array([out_w / 2, out_h / 2]) - np.einsum("nij,nj->ni", m[:, :, :2], center)
    if flip is not None:
        f = np.asarray(flip, dtype=bool)
        m[f, 0, :] *= -1
        m[f, 0, 2] += out_w - 1
    return m


def invert_affine(m: np.ndarray) -> np.ndarray:
    """(..., 2, 3) -> (..., 2, 3) inverse affine maps."""
    a = np.linalg.inv(m[..., :2])
    return np.concatenate([a, -np.einsum("...ij,...j->...i", a, m[..., 2])[..., None]], axis=-1)


def compose_affine(outer: np.ndarray, inner: np.ndarray) -> np.ndarray:
    """(..., 2, 3) x (..., 2, 3) -> the map ``outer(inner(p))``."""
    a = outer[..., :2] @ inner[..., :2]
    t = np.einsum("...ij,...j->...i", outer[..., :2], inner[..., 2]) + outer[..., 2]
    return np.concatenate([a, t[..., None]], axis=-1)


def apply_affine(m: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 2, 3) maps applied to (N, K, 2) points -> (N, K, 2)."""
    return np.einsum("nij,nkj->nki", m[..., :2], points) + m[:, None, :, 2]


# ----------------------------------------------------------------------------------------------------------
