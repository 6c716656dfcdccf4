"""Detection-time tiling: the SAHI grid, Boundary-Aware Adaptive Tiling (BAAT) and merging across windows.

A base-layer module: pure functions on arrays, importing no other module of the package.

Boxes are ``[x1, y1, x2, y2]`` in pixels throughout. Windows are integer pixel rectangles of the frame;
a window ``[x1, y1, x2, y2]`` covers columns ``x1 .. x2 - 1`` and rows ``y1 .. y2 - 1``.

- :func:`sahi_grid` is ``sahi.slicing.get_slice_bboxes`` (SAHI 0.12.8), vectorized.
- :func:`baat_windows` is the paper's section 3.1: the grid's windows grow until no steering coarse box is
  partially inside any of them. The printed update takes min/max over the partially contained boxes
  only, which can move an edge inwards; here every update is united with the current window, so a window
  never shrinks.
- :func:`merge_detections` is SAHI's GREEDYNMM / NMS postprocessing with the IOS or IOU metric.
- :func:`shift_boxes` maps detections from window to frame coordinates (the letterbox's inverse, detector
  input to window, is :func:`synloc_exp.models.detection.boxes_to_image`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence

import numpy as np

log = logging.getLogger(__name__)

MERGE_METHODS = ("greedynmm", "nms", "none")
MERGE_METRICS = ("ios", "iou")


def _pair(value, name: str, kind: type) -> tuple:
    """``value`` or ``(w, h)`` -> ``(w, h)``; ints are accepted where floats are expected."""
    if isinstance(value, Sequence | np.ndarray) and not isinstance(value, str):
        if len(value) != 2:
            raise ValueError(f"{name}: expected a {kind.__name__} or a (width, height) pair, got {value!r}")
        pair = tuple(value)
    else:
        pair = (value, value)
    for v in pair:
        ok = isinstance(v, int | np.integer) if kind is int else isinstance(v, int | float | np.number)
        if not ok or isinstance(v, bool):
            raise ValueError(f"{name}: expected {kind.__name__} values, got {value!r}")
    return tuple(kind(v) for v in pair)


def _axis_starts(length: int, slice_len: int, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Window starts and ends along one axis, exactly as SAHI's loop lays them.

    Windows start at multiples of ``step`` until one reaches ``length``; that last one is moved back to end
    flush with the edge (start ``max(0, length - slice_len)``), so it overlaps its neighbour by more than the
    nominal overlap. Returns ``(starts (n,), ends (n,))``.
    """
    n = 1 if slice_len >= length else math.ceil((length - slice_len) / step) + 1
    starts = np.append(np.arange(n - 1, dtype=np.int64) * step, max(0, length - slice_len))
    return starts, np.minimum(starts + slice_len, length)


def sahi_grid(width: int, height: int, slice_size, overlap) -> np.ndarray:
    """The standard SAHI slicing grid (``sahi.slicing.get_slice_bboxes``).

    Args:
        width, height: image size in pixels.
        slice_size: slice side in pixels, an int or ``(slice_w, slice_h)``.
        overlap: overlap ratio in [0, 1), a float or ``(ratio_w, ratio_h)``; the overlap in pixels is
            ``int(ratio * slice)`` per axis, as SAHI computes it.

    Returns:
        (N, 4) int64 windows ``[x1, y1, x2, y2]``, row by row from the top-left corner. Windows are smaller
        than the slice only where the image is.
    """
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, int | np.integer) or isinstance(v, bool) or v <= 0:
            raise ValueError(f"sahi_grid: {name} must be a positive int, got {v!r}")
    slice_w, slice_h = _pair(slice_size, "sahi_grid: slice_size", int)
    ratio_w, ratio_h = _pair(overlap, "sahi_grid: overlap", float)
    if slice_w <= 0 or slice_h <= 0:
        raise ValueError(f"sahi_grid: slice_size must be positive, got {slice_size!r}")
    if not (0.0 <= ratio_w < 1.0 and 0.0 <= ratio_h < 1.0):
        raise ValueError(f"sahi_grid: overlap must be a ratio in [0, 1), got {overlap!r}")
    # int() truncation of the float product is SAHI's (int(0.29 * 100) == 28).
    step_w = slice_w - int(ratio_w * slice_w)
    step_h = slice_h - int(ratio_h * slice_h)
    x1, x2 = _axis_starts(int(width), slice_w, step_w)
    y1, y2 = _axis_starts(int(height), slice_h, step_h)
    rows = len(y1)
    cols = len(x1)
    return np.stack([np.tile(x1, rows), np.repeat(y1, cols), np.tile(x2, rows), np.repeat(y2, cols)], axis=1).astype(
        np.int64
    )


def _as_boxes(boxes, name: str) -> np.ndarray:
    """(M, 4) float64 xyxy with x2 >= x1 and y2 >= y1, or a clear error."""
    arr = np.asarray(boxes, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 4), dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"{name}: expected an (M, 4) array of [x1, y1, x2, y2], got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: boxes must be finite")
    if np.any(arr[:, 2] < arr[:, 0]) or np.any(arr[:, 3] < arr[:, 1]):
        raise ValueError(f"{name}: boxes must be [x1, y1, x2, y2] with x2 >= x1 and y2 >= y1")
    return arr


def full_containment(windows: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N, M) bool, True where box m (xyxy) lies wholly inside window n (xyxy), edges included."""
    w = windows[:, None, :]
    b = boxes[None, :, :]
    return (b[..., 0] >= w[..., 0]) & (b[..., 1] >= w[..., 1]) & (b[..., 2] <= w[..., 2]) & (b[..., 3] <= w[..., 3])


def partial_containment(windows: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Which boxes intersect a window without lying fully inside it (the paper's B(w)).

    Intersection means a shared interior: boxes touching a window's edge from outside do not count.

    Args:
        windows: (N, 4) xyxy.
        boxes: (M, 4) xyxy.

    Returns:
        (N, M) bool, True where box m is partially inside window n.
    """
    w = windows[:, None, :]
    b = boxes[None, :, :]
    intersects = (b[..., 0] < w[..., 2]) & (b[..., 2] > w[..., 0]) & (b[..., 1] < w[..., 3]) & (b[..., 3] > w[..., 1])
    return intersects & ~full_containment(windows, boxes)


def expand_windows(
    windows,
    coarse_boxes,
    width: int,
    height: int,
    delta: float = 5.0,
    max_iter: int = 100,
) -> tuple[np.ndarray, int]:
    """The BAAT expansion loop on given windows (see :func:`baat_windows`).

    Each round, every window w with partially contained boxes B(w) becomes the union of w and the box
    enclosing B(w) grown by ``delta``, rounded outwards to whole pixels and clamped to the image. A window
    therefore never shrinks, and every box of B(w) is fully inside w after the round.

    Args:
        windows: (N, 4) int xyxy, inside the image.
        coarse_boxes: (M, 4) xyxy steering boxes; clipped to the image first (a box sticking out of the
            frame could never be contained otherwise).
        width, height: image size.
        delta: margin in pixels, >= 0.
        max_iter: at most this many rounds (T in the paper).

    Returns:
        windows (N, 4) int64 in the input order, and the number of rounds that expanded a window
        (0 when no box was partially inside a window to begin with).
    """
    if delta < 0:
        raise ValueError(f"expand_windows: delta must be >= 0 (a negative margin can loop forever), got {delta}")
    if max_iter < 0:
        raise ValueError(f"expand_windows: max_iter must be >= 0, got {max_iter}")
    # Windows stay float64 inside the loop (integer-valued, so exact); fewer conversions per round.
    win = np.array(windows, dtype=np.float64).reshape(-1, 4)
    if not np.array_equal(win, np.round(win)):
        raise ValueError("expand_windows: windows must be whole pixels (integer [x1, y1, x2, y2])")
    boxes = _as_boxes(coarse_boxes, "expand_windows: coarse_boxes")
    size = np.array([width, height], dtype=np.float64)
    boxes = np.clip(boxes, 0.0, np.concatenate([size, size]))
    bx1, by1, bx2, by2 = (np.ascontiguousarray(c) for c in boxes.T)
    # The edges each box asks for, grown by delta, rounded outwards and clamped once for all rounds:
    # max(0, min(w, v)) == min(w, max(0, v)) for w >= 0, and floor / ceil commute with min / max.
    ask_lo = np.maximum(np.floor(boxes[:, :2] - delta), 0.0).T.copy()
    ask_hi = np.minimum(np.ceil(boxes[:, 2:] + delta), size).T.copy()
    iterations = 0
    while True:
        wx1, wy1, wx2, wy2 = (win[:, i : i + 1] for i in range(4))
        intersects = (bx1 < wx2) & (bx2 > wx1) & (by1 < wy2) & (by2 > wy1)
        partial = intersects & ((bx1 < wx1) | (by1 < wy1) | (bx2 > wx2) | (by2 > wy2))
        if not partial.any():
            return win.astype(np.int64), iterations
        if iterations == max_iter:
            log.warning(
                "BAAT did not converge within max_iter=%d: %d partially contained box-window pairs remain",
                max_iter,
                int(partial.sum()),
            )
            return win.astype(np.int64), iterations
        # Union with the current window (the printed equation omits it and can shrink a window); windows
        # without partial boxes see +inf / -inf and keep their edges.
        win = np.stack(
            [
                np.minimum(win[:, 0], np.where(partial, ask_lo[0], np.inf).min(axis=1)),
                np.minimum(win[:, 1], np.where(partial, ask_lo[1], np.inf).min(axis=1)),
                np.maximum(win[:, 2], np.where(partial, ask_hi[0], -np.inf).max(axis=1)),
                np.maximum(win[:, 3], np.where(partial, ask_hi[1], -np.inf).max(axis=1)),
            ],
            axis=1,
        )
        iterations += 1


def baat_windows(
    width: int,
    height: int,
    coarse_boxes,
    slice_size,
    overlap,
    delta: float = 5.0,
    max_iter: int = 100,
    scores=None,
    steer_threshold: float | None = None,
) -> tuple[np.ndarray, int]:
    """Boundary-Aware Adaptive Tiling (paper, section 3.1).

    Starts from :func:`sahi_grid` and grows each window until no steering coarse box is partially inside
    it (intersecting but not fully contained), at most ``max_iter`` rounds. Windows never shrink, stay
    inside the image and keep the grid's order; overlapping windows may grow into duplicates.

    Args:
        width, height: image size in pixels.
        coarse_boxes: (M, 4) xyxy boxes of the coarse full-frame pass, in frame pixels.
        slice_size, overlap: the initial SAHI grid (see :func:`sahi_grid`).
        delta: margin in pixels around the boxes a window must enclose (5 in the paper).
        max_iter: at most this many expansion rounds (T = 100 in the paper).
        scores: (M,) coarse scores; needed when ``steer_threshold`` is set.
        steer_threshold: only boxes with ``score >= steer_threshold`` steer the expansion; None: all boxes.

    Returns:
        windows (N, 4) int64, one per initial grid window and in the grid's order, and the number of
        expansion rounds.
    """
    boxes = _as_boxes(coarse_boxes, "baat_windows: coarse_boxes")
    if steer_threshold is not None:
        if scores is None:
            raise ValueError("baat_windows: steer_threshold is set but no scores were given")
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        if len(scores) != len(boxes):
            raise ValueError(f"baat_windows: scores has {len(scores)} entries for {len(boxes)} coarse boxes")
        boxes = boxes[scores >= steer_threshold]
    grid = sahi_grid(width, height, slice_size, overlap)
    return expand_windows(grid, boxes, width, height, delta=delta, max_iter=max_iter)


def _overlap(a: np.ndarray, b: np.ndarray, metric: str) -> np.ndarray:
    """IOU or IOS of broadcastable (..., 4) xyxy arrays; 0 where the denominator is 0, as SAHI does."""
    iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = iw * ih
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    denom = area_a + area_b - inter if metric == "iou" else np.minimum(area_a, area_b)
    return np.divide(inter, denom, out=np.zeros_like(inter), where=denom > 0)


def pairwise_overlap(boxes_a, boxes_b, metric: str = "iou") -> np.ndarray:
    """IOU or IOS (intersection over the smaller box) between two sets of boxes.

    Args:
        boxes_a: (A, 4) xyxy.
        boxes_b: (B, 4) xyxy.
        metric: "iou" or "ios".

    Returns:
        (A, B) float64; 0 where the denominator is 0 (degenerate boxes).
    """
    a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(boxes_b, dtype=np.float64).reshape(-1, 4)
    return _overlap(a[:, None, :], b[None, :, :], metric)


def _score_order(boxes: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """Score descending, ties broken by (x1, y1, x2, y2) ascending: SAHI's deterministic order."""
    return np.lexsort((boxes[:, 3], boxes[:, 2], boxes[:, 1], boxes[:, 0], -scores))


def _greedy_groups(overlap: np.ndarray, order: np.ndarray, threshold: float, merge: bool):
    """SAHI's greedy pass: keepers in score order and, for GREEDYNMM, the boxes each one claims.

    Returns ``(keepers (K,), members)`` where ``members[k]`` lists the claimed indices in score order
    (empty lists for NMS, whose suppressed boxes are simply dropped).
    """
    suppressed = np.zeros(len(order), dtype=bool)
    keepers: list[int] = []
    members: list[np.ndarray] = []
    for pos, idx in enumerate(order):
        if suppressed[idx]:
            continue
        keepers.append(int(idx))
        if merge:
            rest = order[pos + 1 :]
            claimed = rest[~suppressed[rest] & (overlap[idx, rest] >= threshold)]
            members.append(claimed)
            suppressed[claimed] = True
        else:
            suppressed |= overlap[idx] >= threshold
            members.append(np.zeros(0, dtype=np.int64))
    return np.asarray(keepers, dtype=np.int64), members


def _merge_members(
    boxes: np.ndarray, scores: np.ndarray, keepers: np.ndarray, members: list[np.ndarray], metric: str, threshold: float
) -> tuple[np.ndarray, np.ndarray]:
    """Fold each keeper's claimed boxes into it, one claimed box at a time across all keepers at once.

    As SAHI's ``_apply_merge``: each claimed box is checked again against the keeper as merged so far and
    merged (union box, max score) only if it still matches; one that no longer matches is dropped.
    """
    merged = boxes[keepers].copy()
    merged_scores = scores[keepers].copy()
    depth = max((len(m) for m in members), default=0)
    padded = np.full((len(keepers), depth), -1, dtype=np.int64)
    for k, m in enumerate(members):
        padded[k, : len(m)] = m
    for j in range(depth):
        rows = np.flatnonzero(padded[:, j] >= 0)
        cand = padded[rows, j]
        hit = _overlap(merged[rows], boxes[cand], metric) >= threshold
        rows, cand = rows[hit], cand[hit]
        merged[rows, :2] = np.minimum(merged[rows, :2], boxes[cand, :2])
        merged[rows, 2:] = np.maximum(merged[rows, 2:], boxes[cand, 2:])
        merged_scores[rows] = np.maximum(merged_scores[rows], scores[cand])
    return merged, merged_scores


def merge_detections(
    boxes,
    scores,
    labels=None,
    method: str = "greedynmm",
    metric: str = "ios",
    threshold: float = 0.5,
    class_agnostic: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge detections from overlapping windows (and the full-frame pass), as SAHI's postprocessing.

    - ``greedynmm`` (``sahi.postprocess.combine.GreedyNMMPostprocess``): in score order, each box not yet
      claimed keeps itself and claims every lower unclaimed box whose ``metric`` with it is
      ``>= threshold``; the claimed boxes are then folded in one by one (union box, max score), each only if
      it still matches the keeper as merged so far.
    - ``nms`` (``NMSPostprocess``): each kept box suppresses the lower boxes matching it.
    - ``none``: everything is kept.

    Args:
        boxes: (N, 4) xyxy frame coordinates.
        scores: (N,).
        labels: (N,) int class ids; required when ``class_agnostic`` is False.
        method: "greedynmm", "nms" or "none".
        metric: "ios" (intersection over the smaller box, SAHI's default) or "iou".
        threshold: match threshold (SAHI's default 0.5).
        class_agnostic: True: boxes of any class merge; False: per class.

    Returns:
        ``(boxes (K, 4) float64, scores (K,) float64, keep (K,) int64)``, by score descending; ``keep``
        indexes each output's keeper in the input (for its label, window, ...).
    """
    method = method.lower()
    metric = metric.lower()
    if method not in MERGE_METHODS:
        raise ValueError(f"merge_detections: method must be one of {MERGE_METHODS}, got {method!r}")
    if metric not in MERGE_METRICS:
        raise ValueError(f"merge_detections: metric must be one of {MERGE_METRICS}, got {metric!r}")
    boxes = _as_boxes(boxes, "merge_detections: boxes")
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(scores) != len(boxes):
        raise ValueError(f"merge_detections: {len(scores)} scores for {len(boxes)} boxes")
    order = _score_order(boxes, scores)
    if method == "none" or len(boxes) == 0:
        return boxes[order], scores[order], order.astype(np.int64)
    overlap = pairwise_overlap(boxes, boxes, metric)
    if not class_agnostic:
        if labels is None:
            raise ValueError("merge_detections: class_agnostic=False needs labels")
        labels = np.asarray(labels).reshape(-1)
        if len(labels) != len(boxes):
            raise ValueError(f"merge_detections: {len(labels)} labels for {len(boxes)} boxes")
        # A match across classes is impossible; no threshold reaches -1.
        overlap = np.where(labels[:, None] == labels[None, :], overlap, -1.0)
    keepers, members = _greedy_groups(overlap, order, threshold, merge=method == "greedynmm")
    merged, merged_scores = _merge_members(boxes, scores, keepers, members, metric, threshold)
    return merged, merged_scores, keepers


def shift_boxes(boxes, offsets) -> np.ndarray:
    """Window coordinates -> frame coordinates.

    Args:
        boxes: (N, 4) xyxy relative to their window.
        offsets: the windows, (4,) for all boxes or (N, 4) per box (only x1, y1 are used), or their
            top-left corners, (2,) or (N, 2).

    Returns:
        (N, 4) float64 boxes in frame coordinates.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    o = np.asarray(offsets, dtype=np.float64)
    if o.shape[-1] not in (2, 4):
        raise ValueError(f"shift_boxes: offsets must end in 2 (x, y) or 4 (a window), got shape {o.shape}")
    xy = o[..., :2]
    return b + np.concatenate([xy, xy], axis=-1)
