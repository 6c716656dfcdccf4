"""mAP-LocSim, the SynLoc benchmark metric, vectorized and equal to the devkit's ``LocSimCOCOeval``.

The devkit (``sskit.coco.LocSimCOCOeval``, on xtcocotools) is COCO box evaluation with the IoU matrix
replaced by LocSim(d) = exp(ln(0.05) d^2 / tau^2), d the ground-plane distance in metres. This module
reproduces it number for number without its per-image Python loops:

- detections are sorted per image by score (stable, so ties keep the input order) and capped at 100;
- greedy matching runs for all images and all ten LocSim thresholds at once, one detection rank at a time;
  each detection takes, among the still unmatched ground truths with LocSim >= threshold, the one with the
  highest LocSim, the *last* one on ties (COCO's loop replaces its best match on ``>=``);
- ignored ground truths (``iscrowd: 1``, or an area outside COCO's "all" range) are matched only when no
  regular one is eligible, and a detection matched to one is ignored (neither a true nor a false positive);
  a crowd stays available after a match, so it may absorb several detections. As in COCO, an ``ignore``
  field is not read (``_prepare`` overwrites it with ``iscrowd``);
- precision/recall/score arrays over the 101 recall points follow COCO's ``accumulate``, and the threshold,
  precision, recall, F1 and frame accuracy follow the devkit's ``summarize_locsim``.

Only the statistics the benchmark reports are computed: the "all" area range at 100 detections per image.
The pycocotools-based evaluator in :mod:`synloc_exp.evaluation.cocoeval` gives the full COCO table and
serves as the second, loop-based implementation the tests compare against.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from synloc_exp.evaluation.inputs import (
    EvaluationInputError,
    annotation_where,
    box_column,
    calibration,
    check_image_ids,
    crowd_column,
    field_error,
    gt_image_ids,
    integer_column,
    keypoint_arrays,
    keypoint_column,
    load_gt,
    load_results,
    numeric_column,
    result_where,
)

log = logging.getLogger(__name__)

# COCO's evaluation parameters, built exactly as xtcocotools/pycocotools build them (np.linspace, not
# np.arange, so that 0.75 is found by equality).
LOCSIM_THRESHOLDS = np.linspace(0.5, 0.95, int(np.round((0.95 - 0.5) / 0.05)) + 1, endpoint=True)
RECALL_THRESHOLDS = np.linspace(0.0, 1.00, int(np.round((1.00 - 0.0) / 0.01)) + 1, endpoint=True)
MAX_DETECTIONS = 100
# COCO's "all" area range: a ground truth (or unmatched detection) outside it is ignored.
AREA_ALL = (0.0, 1e5**2)

POSITION_PITCH = "position_on_pitch"
POSITION_KEYPOINT = "keypoint"
POSITION_BBOX = "bbox"

# Keys of the dict returned by evaluate_locsim, all floats (fractions like the devkit's stats).
LOCSIM_KEYS = (
    "map_locsim",
    "ap50_locsim",
    "ap75_locsim",
    "ar_locsim",
    "precision",
    "recall",
    "f1",
    "score_threshold",
    "frame_accuracy",
    "num_gt",
    "num_detections",
)
# Our keys -> their index in the devkit's ``stats`` list (12 COCO values, then precision, recall, F1,
# threshold and frame accuracy), for comparing against the devkit's output.
DEVKIT_STATS_INDEX = {
    "map_locsim": 0,
    "ap50_locsim": 1,
    "ap75_locsim": 2,
    "ar_locsim": 8,
    "precision": 12,
    "recall": 13,
    "f1": 14,
    "score_threshold": 15,
    "frame_accuracy": 16,
}
# The statistics a table or a run reports (the devkit's stats at the chosen threshold, and AP at 0.5 / 0.75).
REPORTED_KEYS = (
    "map_locsim",
    "ap50_locsim",
    "ap75_locsim",
    "precision",
    "recall",
    "f1",
    "score_threshold",
    "frame_accuracy",
)


def locsim(dist2: np.ndarray, tau: float = 1.0) -> np.ndarray:
    """LocSim of squared ground distances (any shape): 1 at distance 0, 0.05 at distance ``tau`` metres."""
    # Same expression and operation order as the devkit, so the values are bit for bit equal.
    return np.exp(np.log(0.05) * dist2 / tau**2)


def normalized_pixels_float32(pixels_uv: np.ndarray, width: np.ndarray, height: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of images (N,) wide and high -> (N, 2) width-normalized coordinates cast to float32.

    The devkit computes ``((uv - ((w - 1) / 2, (h - 1) / 2)) / w).astype(np.float32)`` with float32 ``w``
    and ``h`` before ray casting; keeping the cast reproduces its positions to float32 precision.
    """
    w = np.asarray(width, dtype=np.float32)[:, None]
    h = np.asarray(height, dtype=np.float32)[:, None]
    centre = np.concatenate([(w - 1) / 2, (h - 1) / 2], axis=1)
    return ((np.asarray(pixels_uv, dtype=np.float64) - centre) / w).astype(np.float32)


def image_to_ground(
    camera_matrix: np.ndarray, undist_poly: np.ndarray, normalized: np.ndarray, camera_index: np.ndarray | None = None
) -> np.ndarray:
    """(C, 3, 4) cameras, (C, K) undistortion polys, (N, 2) normalized points -> (N, 2) metres on the pitch.

    Point ``n`` uses camera ``camera_index[n]`` (default: C == N, camera n). The devkit's ``image_to_ground``:
    undistort, then the inverse of the ground homography (columns 0, 1, 3). Like the devkit (and unlike
    :func:`synloc_exp.geometry.ray_cast_to_ground`) rays that miss the pitch are not flagged: the metric
    scores whatever point the homography gives.
    """
    index = np.arange(len(normalized)) if camera_index is None else np.asarray(camera_index)
    n = np.asarray(normalized, dtype=np.float64)
    r_img = np.sqrt((n**2).sum(-1))
    poly = undist_poly[index]
    angle = np.zeros_like(r_img)
    for column in range(poly.shape[1]):
        angle = angle * r_img + poly[:, column]
    undistorted = n * (np.tan(angle) / np.maximum(r_img, 1e-12))[:, None]
    homography_inv = np.linalg.inv(camera_matrix[:, :, [0, 1, 3]])[index]
    hom = np.concatenate([undistorted, np.ones((len(n), 1))], axis=1)
    ground = np.einsum("nij,nj->ni", homography_inv, hom)
    return ground[:, :2] / ground[:, 2:3]


@dataclass(frozen=True)
class Prepared:
    """Ground truth and detections in the order COCO evaluates them, as flat arrays.

    Ground truths (G) are sorted by image (stable: file order within an image); detections (D) by image,
    then by descending score (stable), capped at :data:`MAX_DETECTIONS` per image. Image indices refer to
    ``image_ids`` (the ground truth's image ids, sorted).
    """

    image_ids: np.ndarray  # (I,) int64
    gt_image: np.ndarray  # (G,) int64
    gt_xy: np.ndarray  # (G, 2) float64
    gt_ignore: np.ndarray  # (G,) bool: crowd, or the area outside COCO's "all" range
    gt_crowd: np.ndarray  # (G,) bool: may be matched by several detections
    gt_index: np.ndarray  # (G,) index into gt["annotations"]
    dt_image: np.ndarray  # (D,) int64
    dt_score: np.ndarray  # (D,) float64
    dt_xy: np.ndarray  # (D, 2) float64
    dt_area_ignore: np.ndarray  # (D,) bool: ignored when unmatched
    dt_index: np.ndarray  # (D,) index into the results list


def _category_id(gt: Mapping, source: str) -> int:
    categories = gt.get("categories") or [{"id": 1}]
    ids = sorted({int(c["id"]) for c in categories})
    if len(ids) != 1:
        raise EvaluationInputError(f"{source}: categories: expected one category (person), got ids {ids}")
    return ids[0]


def _outside(area: np.ndarray, area_range: tuple[float, float]) -> np.ndarray:
    return (area < area_range[0]) | (area > area_range[1])


def result_areas(
    items: Sequence[Mapping],
    first: Mapping | None,
    source: str = "<results>",
    where: Callable[[int, Mapping], str] = result_where,
) -> np.ndarray:
    """Detection areas as COCO's ``loadRes`` sets them (only the "all" range's ignore flag depends on them).

    ``first`` (the first result of the file) decides, as in ``loadRes``: when it has a box, every item's area
    is its box's w * h; else when it has keypoints, the extent of its keypoints; else its ``area`` (0 without).
    An item without the field the rule reads is an error here (``loadRes`` would raise ``KeyError``). The
    numbers need not be finite: a NaN area, like COCO's, does not mark the detection ignored.
    """
    if first is not None and first.get("bbox"):
        expected = "[x, y, w, h] as results[0] has (COCO's loadRes reads every detection's area from its box)"
        box = numeric_column(items, "bbox", 4, source, expected, where, finite=False)
        return box[:, 2] * box[:, 3]
    if first is not None and "keypoints" in first:
        expected = (
            "[u, v, s, ...] (flat or nested) as results[0] has "
            "(COCO's loadRes reads every detection's area from its keypoints)"
        )
        kp = keypoint_arrays(items, source, expected, where)
        if isinstance(kp, np.ndarray):
            return np.ptp(kp[:, :, 0], axis=1) * np.ptp(kp[:, :, 1], axis=1)
        return np.asarray([np.ptp(k[:, 0]) * np.ptp(k[:, 1]) for k in kp], dtype=np.float64)
    return numeric_column(items, "area", None, source, "a number", where, finite=False, default=0.0)


def _stable_group_order(group: np.ndarray, key: np.ndarray | None = None) -> np.ndarray:
    keys = (np.arange(len(group)), group) if key is None else (np.arange(len(group)), key, group)
    return np.lexsort(keys)


def _gt_areas(items: Sequence[Mapping], source: str, where: Callable[[int, Mapping], str]) -> np.ndarray:
    """Annotation areas: ``area``, or, as xtcocotools without it, 0.53 * the box's w * h (0 without a box).
    SynLoc's ground truth always has ``area``: the fallback runs entry by entry."""
    if all("area" in a for a in items):
        return numeric_column(items, "area", None, source, "a finite number", where)
    areas = np.zeros(len(items))
    for j, a in enumerate(items):

        def here(_: int, item: Mapping, j=j) -> str:
            return where(j, item)

        if "area" in a:
            areas[j] = numeric_column([a], "area", None, source, "a finite number", here)[0]
        elif "bbox" in a:
            box = numeric_column([a], "bbox", 4, source, "[x, y, w, h] of 4 finite numbers", here)[0]
            areas[j] = box[2] * box[3] * 0.53
    return areas


def prepare(
    gt: Mapping,
    results: Sequence[Mapping],
    *,
    position: str = POSITION_PITCH,
    keypoint_index: int | None = None,
    gt_source: str = "<ground truth>",
    results_source: str = "<results>",
    max_detections: int = MAX_DETECTIONS,
) -> Prepared:
    """Validate and flatten ground truth and detections (see :class:`Prepared`).

    Validates, vectorized, exactly what the metric reads: the images' ids; the annotations' ``image_id``,
    ``category_id``, ``iscrowd``, ``position_on_pitch`` and ``area``; every result's ``image_id``,
    ``category_id`` and ``score``; and, of the detections evaluated (the 100 best of each image), the
    position source (``position_on_pitch``, keypoint ``keypoint_index`` or the box, with the images'
    calibration for the last two) and the field their area is read from (:func:`result_areas`).
    """
    file_ids = gt_image_ids(gt, gt_source)
    by_id = np.argsort(file_ids, kind="stable")
    image_ids = file_ids[by_id]
    category = _category_id(gt, gt_source)

    annotations = gt["annotations"]
    ann_category = integer_column(annotations, "category_id", gt_source, "an integer", annotation_where)
    gt_all_index = np.flatnonzero(ann_category == category)
    gt_items = [annotations[k] for k in gt_all_index]

    def ann_where(j: int, a: Mapping) -> str:
        return annotation_where(int(gt_all_index[j]), a)

    expected_image = "the id of an image in images[]"
    ann_image_id = integer_column(gt_items, "image_id", gt_source, expected_image, ann_where)
    gt_image = np.searchsorted(image_ids, ann_image_id)
    unknown = np.flatnonzero(~np.isin(ann_image_id, image_ids))
    if len(unknown):
        j = int(unknown[0])
        raise field_error(gt_source, ann_where(j, gt_items[j]), gt_items[j], "image_id", expected_image)
    gt_crowd = crowd_column(gt_items, gt_source, ann_where)
    gt_xy = numeric_column(gt_items, "position_on_pitch", 2, gt_source, "[x, y] in metres", ann_where)
    gt_area = _gt_areas(gt_items, gt_source, ann_where)
    order = _stable_group_order(gt_image)

    result_image_id = check_image_ids(results, image_ids, results_source, gt_source)
    expected_category = f"an integer category id ({category}: person)"
    result_category = integer_column(results, "category_id", results_source, expected_category, result_where)
    kept = np.flatnonzero(result_category == category)
    if len(kept) < len(results):
        log.warning(
            "%s: %d detection(s) of another category than %d are not evaluated",
            results_source,
            len(results) - len(kept),
            category,
        )
    dt_items = [results[k] for k in kept]
    dt_image = np.searchsorted(image_ids, result_image_id[kept])
    score = numeric_column(
        dt_items, "score", None, results_source, "a finite number", lambda j, r: result_where(int(kept[j]), r)
    )
    dt_order = _stable_group_order(dt_image, -score)
    dt_image, score, dt_index = dt_image[dt_order], score[dt_order], kept[dt_order]
    rank = np.arange(len(dt_image)) - np.searchsorted(dt_image, dt_image, side="left")
    keep = rank < max_detections
    dt_image, score, dt_index = dt_image[keep], score[keep], dt_index[keep]
    dt_items = [results[k] for k in dt_index]

    def dt_where(j: int, r: Mapping) -> str:
        return result_where(int(dt_index[j]), r)

    images = None
    camera_index = None
    if position != POSITION_PITCH:
        used, camera_index = np.unique(dt_image, return_inverse=True)
        images = [gt["images"][int(by_id[i])] for i in used]
    dt_xy = detection_positions(
        dt_items,
        images,
        image_index=camera_index,
        position=position,
        keypoint_index=keypoint_index,
        source=results_source,
        gt_source=gt_source,
        where=dt_where,
    )
    first = results[0] if len(results) else None
    return Prepared(
        image_ids=image_ids,
        gt_image=gt_image[order],
        gt_xy=gt_xy[order],
        gt_ignore=(gt_crowd | _outside(gt_area, AREA_ALL))[order],
        gt_crowd=gt_crowd[order],
        gt_index=gt_all_index[order],
        dt_image=dt_image,
        dt_score=score,
        dt_xy=dt_xy,
        dt_area_ignore=_outside(result_areas(dt_items, first, results_source, dt_where), AREA_ALL),
        dt_index=dt_index,
    )


def detection_positions(
    items: Sequence[Mapping],
    images: Sequence[Mapping] | None,
    *,
    image_index: np.ndarray | None = None,
    position: str = POSITION_PITCH,
    keypoint_index: int | None = None,
    source: str = "<results>",
    gt_source: str = "<ground truth>",
    where: Callable[[int, Mapping], str] = result_where,
) -> np.ndarray:
    """(D, 2) pitch positions of D detections, taken as the devkit takes them.

    ``position``: ``"position_on_pitch"`` (the field itself), ``"keypoint"`` (keypoint ``keypoint_index``
    ray-cast to the ground) or ``"bbox"`` (the box bottom centre (x + w/2, y + h) ray-cast, the devkit's
    ``BBoxLocSimCOCOeval``). ``images``: the C COCO image entries whose calibration the two ray casts use,
    detection d in image ``image_index[d]`` (default: C == D, one entry per detection).
    """
    n = len(items)
    if position == POSITION_PITCH:
        return numeric_column(items, "position_on_pitch", 2, source, "[x, y] in metres", where)
    if n == 0:
        return np.zeros((0, 2))
    if images is None:
        raise ValueError("detection_positions: ray casting needs the image entries")
    if position == POSITION_KEYPOINT:
        if keypoint_index is None or keypoint_index < 0:
            raise ValueError(f"position_from_keypoint_index must be a keypoint index >= 0, got {keypoint_index}")
        uv = keypoint_column(items, int(keypoint_index), source, where)
    elif position == POSITION_BBOX:
        box = box_column(items, source, where)
        uv = np.stack([box[:, 0] + box[:, 2] / 2, box[:, 1] + box[:, 3]], axis=1)
    else:
        raise ValueError(f"unknown position source {position!r}")
    which = np.arange(n) if image_index is None else np.asarray(image_index, dtype=np.int64)
    cameras, polys, width, height = calibration(images, gt_source, f"ray-cast the detections' {position} to the ground")
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = image_to_ground(cameras, polys, normalized_pixels_float32(uv, width[which], height[which]), which)
    bad = np.flatnonzero(~np.isfinite(xy).all(1))
    if len(bad):
        j = int(bad[0])
        field = "keypoints" if position == POSITION_KEYPOINT else "bbox"
        raise field_error(source, where(j, items[j]), items[j], field, "a point whose viewing ray meets the ground")
    return xy


def _segments(group: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Per group id 0..count-1 of a sorted array: (start offsets, sizes)."""
    sizes = np.bincount(group, minlength=count)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    return starts, sizes


def greedy_match(
    prep: Prepared, tau: float, thresholds: np.ndarray = LOCSIM_THRESHOLDS, max_elements: int = 4_000_000
) -> np.ndarray:
    """(T, D) index into the prepared ground truths (-1: unmatched) of each detection at each threshold.

    COCO's greedy matching, vectorized over images and thresholds: detections take turns by score rank;
    each takes the unmatched ground truth of highest LocSim >= threshold (the last one on ties, as COCO's
    ``>=`` update does), non-ignored ground truths before ignored ones; a crowd stays unmatched (COCO's
    ``gtm >= 0 and not iscrowd`` skip), so several detections may take it.
    """
    thresholds = np.minimum(np.asarray(thresholds, dtype=np.float64), 1 - 1e-10)
    n_images = len(prep.image_ids)
    T, D = len(thresholds), len(prep.dt_image)
    out = np.full((T, D), -1, dtype=np.int64)
    gt_start, gt_count = _segments(prep.gt_image, n_images)
    dt_start, dt_count = _segments(prep.dt_image, n_images)
    both = np.flatnonzero((gt_count > 0) & (dt_count > 0))
    if len(both) == 0:
        return out
    g_max, d_max = int(gt_count[both].max()), int(dt_count[both].max())
    # Bound the padded (images, detections, ground truths) block and the per-step (images, T, G) arrays.
    chunk = max(1, max_elements // (g_max * max(d_max, T)))
    for lo in range(0, len(both), chunk):
        sel = both[lo : lo + chunk]
        _match_chunk(prep, tau, thresholds, sel, gt_start[sel], gt_count[sel], dt_start[sel], dt_count[sel], out)
    return out


def _padded(start: np.ndarray, count: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    local = np.arange(width)[None, :]
    valid = local < count[:, None]
    return np.where(valid, start[:, None] + local, 0), valid


def _match_chunk(prep, tau, thresholds, sel, gs, gc, ds, dc, out) -> None:
    g_w, d_w = int(gc.max()), int(dc.max())
    gi, g_valid = _padded(gs, gc, g_w)  # (B, G)
    di, d_valid = _padded(ds, dc, d_w)  # (B, D)
    gxy, dxy = prep.gt_xy[gi], prep.dt_xy[di]  # (B, G, 2), (B, D, 2)
    # Same arithmetic as the devkit's meshgrid: (gx - dx)^2 + (gy - dy)^2.
    dist2 = (gxy[:, None, :, 0] - dxy[:, :, None, 0]) ** 2
    dist2 += (gxy[:, None, :, 1] - dxy[:, :, None, 1]) ** 2
    sim = np.where(g_valid[:, None, :], locsim(dist2, tau), -np.inf)  # (B, D, G)
    ignored = prep.gt_ignore[gi] & g_valid  # (B, G)
    any_ignored = bool(ignored.any())
    # Only non-crowd ground truths are used up by a match.
    consumable = ~(prep.gt_crowd[gi] & g_valid) if bool(prep.gt_crowd.any()) else None
    n_b = len(sel)
    taken = np.zeros((n_b, len(thresholds), g_w), dtype=bool)
    thr = thresholds[None, :, None]
    rows = np.arange(n_b)[:, None]
    cols = np.arange(len(thresholds))[None, :]
    for d in range(d_w):
        s = sim[:, d, None, :]  # (B, 1, G)
        eligible = (s >= thr) & ~taken  # (B, T, G)
        if any_ignored:
            regular = eligible & ~ignored[:, None, :]
            has_regular = regular.any(-1, keepdims=True)
            eligible = np.where(has_regular, regular, eligible)
        candidate = np.where(eligible, s, -np.inf)
        pick = g_w - 1 - np.argmax(candidate[..., ::-1], axis=-1)  # (B, T): last index of the maximum
        ok = eligible.any(-1) & d_valid[:, d, None]
        taken[rows, cols, pick] |= ok if consumable is None else ok & consumable[rows, pick]
        global_gt = gi[rows, pick]
        active = np.flatnonzero(d_valid[:, d])
        out[:, di[active, d]] = np.where(ok[active], global_gt[active], -1).T


@dataclass(frozen=True)
class Accumulated:
    """COCO's accumulate for one area range and max-detections setting: (T, R), (T,), (T, R)."""

    precision: np.ndarray
    recall: np.ndarray
    scores: np.ndarray


def accumulate(
    score: np.ndarray,
    matched: np.ndarray,
    dt_ignore: np.ndarray,
    num_regular_gt: int,
    any_evaluated: bool,
    rec_thrs: np.ndarray = RECALL_THRESHOLDS,
) -> Accumulated:
    """COCO's precision/recall/score arrays from detections in COCO's concatenation order.

    ``score`` (D,), ``matched``/``dt_ignore`` (T, D). ``-1`` everywhere when nothing was evaluated or no
    ground truth counts, as in COCO.
    """
    T, R = matched.shape[0], len(rec_thrs)
    precision, recall, scores = -np.ones((T, R)), -np.ones(T), -np.ones((T, R))
    if not any_evaluated or num_regular_gt == 0:
        return Accumulated(precision, recall, scores)
    inds = np.argsort(-score, kind="mergesort")
    sorted_scores = score[inds]
    matched, dt_ignore = matched[:, inds], dt_ignore[:, inds]
    tp_sum = np.cumsum(matched & ~dt_ignore, axis=1).astype(np.float64)
    fp_sum = np.cumsum(~matched & ~dt_ignore, axis=1).astype(np.float64)
    nd = tp_sum.shape[1]
    for t in range(T):
        tp, fp = tp_sum[t], fp_sum[t]
        rc = tp / num_regular_gt
        pr = tp / (fp + tp + np.spacing(1))
        recall[t] = rc[-1] if nd else 0
        pr = np.maximum.accumulate(pr[::-1])[::-1]
        q, ss = np.zeros(R), np.zeros(R)
        at = np.searchsorted(rc, rec_thrs, side="left")
        inside = at < nd
        q[inside] = pr[at[inside]]
        ss[inside] = sorted_scores[at[inside]]
        precision[t], scores[t] = q, ss
    return Accumulated(precision, recall, scores)


def _mean_valid(values: np.ndarray) -> float:
    valid = values[values > -1]
    return float(np.mean(valid)) if len(valid) else -1.0


def summarize(
    acc: Accumulated,
    frame_accuracy: Callable[[float], float],
    score_threshold: float | None,
    iou_thrs: np.ndarray = LOCSIM_THRESHOLDS,
    rec_thrs: np.ndarray = RECALL_THRESHOLDS,
    label: str | None = None,
) -> dict:
    """The devkit's statistics: COCO AP/AR at "all"/100 and ``summarize_locsim`` at LocSim 0.5.

    A ``score_threshold`` above every detection score leaves no recall point at or above it; the devkit then
    reads the last one (recall 1.0) and so does this, with a warning naming ``label`` (the split) and the
    threshold: a threshold chosen on another split (val) that this one's scores never reach.
    """
    at50 = iou_thrs == 0.5
    precision = np.squeeze(acc.precision[at50])
    scores = np.squeeze(acc.scores[at50])
    with np.errstate(divide="ignore", invalid="ignore"):
        f1 = 2 * precision * rec_thrs / (precision + rec_thrs)
    if score_threshold is None:
        i = f1.argmax()
        # midway to the next (lower) score; 0 when the best F1 is reached at the last recall point
        threshold = (scores[i] + (scores[i + 1] if i + 1 < len(scores) else 0)) / 2
    else:
        threshold = score_threshold
    i = np.searchsorted(-scores, -threshold, "right") - 1
    if i < 0:
        log.warning(
            "%s: score threshold %.6g is above every detection score (best %.6g); precision, recall and F1 are "
            "the devkit's at its last recall point (recall %.2f), not at the threshold",
            label or "LocSim",
            threshold,
            float(scores.max()) if len(scores) else float("nan"),
            rec_thrs[i],
        )
    return {
        "map_locsim": _mean_valid(acc.precision),
        "ap50_locsim": _mean_valid(acc.precision[np.where(iou_thrs == 0.5)[0]]),
        "ap75_locsim": _mean_valid(acc.precision[np.where(iou_thrs == 0.75)[0]]),
        "ar_locsim": _mean_valid(acc.recall),
        "precision": float(precision[i]),
        "recall": float(rec_thrs[i]),
        "f1": float(f1[i]),
        "score_threshold": float(threshold),
        "frame_accuracy": float(frame_accuracy(threshold)),
    }


def prepared_statistics(
    prep: Prepared, tau: float, score_threshold: float | None, label: str | None = None
) -> dict[str, float]:
    """The LocSim statistics (:data:`LOCSIM_KEYS`) of prepared inputs at one ``tau``: one :func:`prepare`
    serves every tau and threshold. ``label`` names the inputs (the split) in warnings."""
    if tau <= 0:
        raise ValueError(f"tau must be a positive distance in metres, got {tau}")
    n_images = len(prep.image_ids)
    match = greedy_match(prep, tau)
    matched = match >= 0
    # A matched detection inherits its ground truth's ignore flag (index -1 reads the appended False).
    gt_ignore = np.append(prep.gt_ignore, False)[match]
    dt_ignore = np.where(matched, gt_ignore, prep.dt_area_ignore[None, :])
    gt_count = np.bincount(prep.gt_image, minlength=n_images)
    dt_count = np.bincount(prep.dt_image, minlength=n_images)
    evaluated = (gt_count > 0) | (dt_count > 0)
    acc = accumulate(prep.dt_score, matched, dt_ignore, int((~prep.gt_ignore).sum()), bool(evaluated.any()))
    at50 = int(np.flatnonzero(LOCSIM_THRESHOLDS == 0.5)[0])

    def frame_accuracy(threshold: float) -> float:
        # The devkit counts, per image with ground truth or detections, the matched detections scoring
        # above the threshold, and calls the frame right when that equals the number of ground truths; both
        # counts include the ignored ones (a crowd counts once, however many detections it absorbed).
        hits = np.bincount(prep.dt_image[matched[at50] & (prep.dt_score > threshold)], minlength=n_images)
        total = int(evaluated.sum())
        return float(((hits == gt_count) & evaluated).sum() / total) if total else float("nan")

    where = f"{label}, tau {tau:g}" if label else f"tau {tau:g}"
    stats = summarize(acc, frame_accuracy, score_threshold, label=where)
    stats["num_gt"] = float(len(prep.gt_image))
    stats["num_detections"] = float(len(prep.dt_image))
    return stats


def position_mode(position_from_keypoint_index: int | None, bbox: bool) -> tuple[str, int | None]:
    if bbox:
        return POSITION_BBOX, None
    if position_from_keypoint_index is None:
        return POSITION_PITCH, None
    return POSITION_KEYPOINT, int(position_from_keypoint_index)


def prepare_inputs(gt, results, *, position_from_keypoint_index: int | None = None, bbox: bool = False) -> Prepared:
    """:func:`prepare` of a ground truth and results given as paths, loaded data or :class:`GroundTruth` /
    :class:`Results` (whose names the messages keep), the position taken as the metric takes it."""
    gt_data, gt_source = load_gt(gt)
    items, source = load_results(results)
    position, k = position_mode(position_from_keypoint_index, bbox)
    return prepare(gt_data, items, position=position, keypoint_index=k, gt_source=gt_source, results_source=source)


def locsim_statistics(
    gt,
    results,
    *,
    tau: float,
    score_threshold: float | None,
    position_from_keypoint_index: int | None,
    bbox: bool,
) -> dict[str, float]:
    """The vectorized LocSim statistics (:func:`synloc_exp.evaluation.evaluate_locsim`'s, its default backend)."""
    if tau <= 0:
        raise ValueError(f"tau must be a positive distance in metres, got {tau}")
    prep = prepare_inputs(gt, results, position_from_keypoint_index=position_from_keypoint_index, bbox=bbox)
    return prepared_statistics(prep, tau, score_threshold)


def match_locsim(
    gt,
    results,
    *,
    tau: float = 1.0,
    locsim_threshold: float = 0.5,
    position_from_keypoint_index: int | None = None,
    keep_ignored: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """The metric's matching at one LocSim threshold: ``(result_index (M,), annotation_index (M,))``.

    Indices refer to the results list and to ``gt["annotations"]``; only the 100 best-scoring detections of
    each image take part, as in the metric. Matches to ignored ground truths (crowds, areas outside the range),
    which the metric counts neither as hits nor as misses, are left out unless ``keep_ignored`` (then a crowd
    may appear several times); without them every annotation appears at most once.
    """
    prep = prepare_inputs(gt, results, position_from_keypoint_index=position_from_keypoint_index)
    match = greedy_match(prep, tau, np.asarray([locsim_threshold]))[0]
    hit = match >= 0
    if not keep_ignored:
        hit[hit] = ~prep.gt_ignore[match[hit]]
    return prep.dt_index[hit], prep.gt_index[match[hit]]


def metrics_table(rows: Mapping[str, Mapping[str, Any]], keys: Sequence[str]) -> str:
    """A fixed-width text table: one row per named metrics dict, one column per key."""
    name_w = max([len(n) for n in rows] + [4])
    widths = [max(len(k), 8) for k in keys]
    lines = [" ".join([f"{'':<{name_w}}"] + [f"{k:>{w}}" for k, w in zip(keys, widths, strict=True)])]
    for name, metrics in rows.items():
        cells = []
        for key, w in zip(keys, widths, strict=True):
            value = metrics.get(key)
            cells.append(f"{'-':>{w}}" if value is None else f"{float(value):>{w}.4f}")
        lines.append(" ".join([f"{name:<{name_w}}"] + cells))
    return "\n".join(lines)
