"""Paired bootstrap over a split's frames: an interval for every metric of every arm, and for the difference
of two arms, from the predictions an ablation already wrote (no retraining, no re-detection).

A resample draws the split's F frames with replacement (:func:`resample_counts`: frame f drawn c_f times).
One draw serves every arm, so a difference between two arms is paired. Each resample is scored as
:func:`~synloc_exp.evaluation.evaluate` scores the *materialized* resampled split: every drawn copy of a
frame a new image (the copies of a frame consecutive, in the frames' order), its ground truth and detections
copied. Nothing is matched again: COCO's greedy matching (box IoU and LocSim alike) is per image, so each
frame's matches are computed once and a resample only re-accumulates them, each detection weighted by its
frame's count:

- COCO's ``accumulate`` (pycocotools' and the devkit's): detections sorted by score (mergesort over the
  frames' detections in frame order, so equal scores keep frame order), the non-ignored ground truths the
  count-weighted sum, precision made monotone from the right and read at the 101 recall points (searchsorted
  left), AR the last recall; the 100-per-image cap, the area ranges and the ignore flags come with the
  matches. Interpolated precision at recall r is the best precision of the curve's points of recall >= r,
  so a point another one dominates (higher recall and precision) changes nothing: the c adjacent copies of
  a detection add points its last copy (a true positive) or the point before them (a false positive)
  dominates, so one detection weighted c gives COCO's numbers exactly; so does keeping only the last of a
  run of true positives with no false positive between (:class:`_Curve`). Equal scores within one frame are
  not adjacent once copied (each copy's run comes whole): such a run is expanded into its copies
  (:func:`rank_detections`).
- The devkit's thresholded statistics (precision, recall, F1 at the arm's val-chosen threshold) from those
  curves, the frame accuracy from each frame's fixed verdict.
- The geometric consistency: the matched athletes weighted by their frame's count, per-bin weighted medians.
  The bins are the real split's ``bin_width``-metre grid; a resample's own grid starts at the multiple of
  ``bin_width`` below its nearest athlete, the same edges (exactly so for 1 m, the default).

The box matching is pycocotools' own (:func:`~synloc_exp.evaluation.cocoeval.box_cocoeval`), the LocSim one
the vectorized evaluator's (:func:`~synloc_exp.evaluation.locsim.greedy_match`). Values are fractions, as in
``metrics.json``. A resample with nothing COCO can score (no non-ignored ground truth in a range: COCO's -1)
gives NaN for that family in :attr:`PairedBootstrap.samples`; intervals are over the resamples where it is
defined.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from synloc_exp.evaluation.cocoeval import box_cocoeval
from synloc_exp.evaluation.consistency import GeometricConsistency, geometric_consistency
from synloc_exp.evaluation.evaluate import BOX_METRIC_NAMES, box_area_scale, split_inputs, tau_suffix
from synloc_exp.evaluation.inputs import EvaluationInputError, load_gt
from synloc_exp.evaluation.locsim import LOCSIM_THRESHOLDS, RECALL_THRESHOLDS, Prepared, greedy_match

# The LocSim statistics a resample gives (evaluate()'s REPORTED_KEYS but the threshold, which is fixed).
LOCSIM_METRICS = ("map_locsim", "ap50_locsim", "ap75_locsim", "precision", "recall", "f1", "frame_accuracy")
# The geometric consistency's figures (GeometricConsistency.metrics less its counts), logged as gc_<key>.
CONSISTENCY_METRICS = ("curve_mae_px", "pearson", "curve_pearson", "bias_px", "near_field_mae_px")
# COCO's statistics by (area range, max detections): AP from the precision, AR from the recall.
BOX_STATISTICS = {
    "AP": ("all", 100, None),
    "AP50": ("all", 100, 0.5),
    "AP75": ("all", 100, 0.75),
    "APs": ("small", 100, None),
    "APm": ("medium", 100, None),
    "APl": ("large", 100, None),
    "AR1": ("all", 1, None),
    "AR10": ("all", 10, None),
    "AR100": ("all", 100, None),
    "ARs": ("small", 100, None),
    "ARm": ("medium", 100, None),
    "ARl": ("large", 100, None),
}
# evaluate()'s options a bootstrap takes, with its defaults; the families default to "auto" (every metric the
# predictions allow).
OPTIONS = {
    "taus": (1.0, 5.0),
    "position_from_keypoint_index": None,
    "boxes": "auto",
    "box_area_reference_width": None,
    "bbox_surrogate": "auto",
    "consistency": "auto",
    "consistency_bin_width": 1.0,
    "near_field": (7.0, 12.0),
}
# Elements (resamples x slots) of a batch: a curve's arrays stay in the CPU's cache (several times faster than
# one batch of all resamples).
BATCH_ELEMENTS = 1 << 16
EPS = np.spacing(1)


@dataclass(frozen=True)
class BootstrapSettings:
    """``resamples`` draws of the split's frames with replacement from ``seed``; intervals are central at
    ``level``: the (1 - level) / 2 and 1 - (1 - level) / 2 percentiles."""

    resamples: int = 1000
    seed: int = 0
    level: float = 0.95

    def __post_init__(self):
        def bad(field: str, expected: str) -> ValueError:
            return ValueError(f"BootstrapSettings: field {field!r}: expected {expected}, got {getattr(self, field)!r}")

        if not _is_int(self.resamples) or self.resamples < 1:
            raise bad("resamples", "an integer >= 1")
        if not _is_int(self.seed) or self.seed < 0:
            raise bad("seed", "an integer >= 0")
        if not _is_real(self.level) or not 0 < self.level < 1:
            raise bad("level", "a number strictly between 0 and 1 (0.95: a 95 % interval)")


def _is_int(value) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def _is_real(value) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)


@dataclass(frozen=True)
class PairedBootstrap:
    """Every arm's metrics on the real split (``point``, equal to :func:`evaluate`'s) and on each resample
    (``samples``, (resamples,) float64, NaN where a resample leaves the metric undefined). A metric an arm's
    predictions cannot give (no boxes, no keypoints) is absent from its dicts. Names are ``metrics.json``'s
    without the split prefix (``map_locsim``, ``box_AP_L``, ``gc_near_field_mae_px``)."""

    arms: tuple[str, ...]
    metrics: tuple[str, ...]
    point: dict[str, dict[str, float]]
    samples: dict[str, dict[str, np.ndarray]]
    settings: BootstrapSettings

    def has(self, arm: str, metric: str) -> bool:
        return metric in self.samples.get(arm, {})

    def _samples(self, arm: str, metric: str) -> np.ndarray:
        if arm not in self.samples:
            raise KeyError(f"paired bootstrap: no arm {arm!r}; the arms are {list(self.arms)}")
        if metric not in self.samples[arm]:
            raise KeyError(
                f"paired bootstrap: arm {arm!r} has no metric {metric!r} (its predictions cannot give it); "
                f"it has {sorted(self.samples[arm])}"
            )
        return self.samples[arm][metric]

    def interval(self, arm: str, metric: str) -> tuple[float, float]:
        """The central ``settings.level`` percentile interval of ``metric`` of ``arm``."""
        return _percentiles(self._samples(arm, metric), self.settings.level)

    def difference(self, arm_a: str, arm_b: str, metric: str) -> tuple[float, float, float]:
        """(point a-b, lo, hi) of the paired difference: the same resample for both arms."""
        diff = self._samples(arm_a, metric) - self._samples(arm_b, metric)
        lo, hi = _percentiles(diff, self.settings.level)
        return float(self.point[arm_a][metric] - self.point[arm_b][metric]), lo, hi

    def to_dict(self) -> dict:
        """JSON-able: the settings, every arm's point and interval per metric, and (where any) how many
        resamples left a metric undefined. Not the samples."""
        undefined = {
            arm: {m: int(np.isnan(s).sum()) for m, s in by_metric.items() if np.isnan(s).any()}
            for arm, by_metric in self.samples.items()
        }
        return {
            "settings": {
                "resamples": self.settings.resamples,
                "seed": self.settings.seed,
                "level": self.settings.level,
            },
            "arms": list(self.arms),
            "metrics": list(self.metrics),
            "point": {arm: dict(values) for arm, values in self.point.items()},
            "interval": {arm: {m: list(self.interval(arm, m)) for m in self.samples[arm]} for arm in self.arms},
            "undefined": {arm: values for arm, values in undefined.items() if values},
        }


def _percentiles(samples: np.ndarray, level: float) -> tuple[float, float]:
    defined = samples[~np.isnan(samples)]
    if not len(defined):
        return float("nan"), float("nan")
    lo, hi = np.quantile(defined, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)


def resample_counts(num_frames: int, settings: BootstrapSettings = BootstrapSettings()) -> np.ndarray:
    """(resamples, num_frames) int64: how often each frame is drawn in each resample (num_frames draws with
    replacement each, from ``settings.seed``). Columns follow the ground truth's image ids, sorted."""
    rng = np.random.default_rng(settings.seed)
    draws = rng.integers(0, num_frames, size=(settings.resamples, num_frames))
    offset = np.arange(settings.resamples)[:, None] * num_frames
    return np.bincount((draws + offset).ravel(), minlength=settings.resamples * num_frames).reshape(
        settings.resamples, num_frames
    )


# ---- re-accumulation -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Ranking:
    """Detections in the order COCO accumulates them, as weighted slots (S).

    Slot s stands for detection ``source[s]`` of frame ``frame[s]``. A slot with ``copy`` -1 weighs its frame's
    count c (all c copies of the detection, adjacent in COCO's order); a run of equal scores within one frame
    is expanded into as many copies as the frame is ever drawn, slot ``copy`` k weighing 1 while k < c.
    """

    frame: np.ndarray  # (S,) int64
    copy: np.ndarray  # (S,) int64
    source: np.ndarray  # (S,) int64: index into the detections in frame order
    score: np.ndarray  # (S,) float64

    def weights(self, counts: np.ndarray) -> np.ndarray:
        """(B, F) frame counts -> (B, S) int32 slot weights."""
        weight = counts.astype(np.int32)[:, self.frame]
        copies = np.flatnonzero(self.copy >= 0)
        if len(copies):
            weight[:, copies] = weight[:, copies] > self.copy[copies]
        return weight


def rank_detections(frame: np.ndarray, score: np.ndarray, max_count: np.ndarray) -> Ranking:
    """Detections (D,) in frame order (each frame's own order within it) -> their :class:`Ranking`, for
    resamples that draw frame f at most ``max_count[f]`` times."""
    frame, score = np.asarray(frame, dtype=np.int64), np.asarray(score, dtype=np.float64)
    order = np.argsort(-score, kind="mergesort")
    f, s = frame[order], score[order]
    # Runs of one frame's equal scores (contiguous: the sort is stable and the input in frame order).
    new_run = np.ones(len(order), dtype=bool)
    new_run[1:] = (f[1:] != f[:-1]) | (s[1:] != s[:-1])
    starts = np.flatnonzero(new_run)
    length = np.diff(np.append(starts, len(order)))
    copies = np.asarray(max_count, dtype=np.int64)[f[starts]]
    expanded = (length > 1) & (copies > 1)
    per_run = np.where(expanded, length * copies, length)
    run = np.repeat(np.arange(len(starts)), per_run)
    within = np.arange(len(run)) - np.repeat(np.cumsum(per_run) - per_run, per_run)
    position = starts[run] + within % length[run]
    copy = np.where(expanded[run], within // length[run], -1)
    return Ranking(frame=f[position], copy=copy, source=order[position], score=s[position])


@dataclass(frozen=True)
class _Curve:
    """What one (matching, threshold) curve reads of the slots: the true positives whose precision can be a
    maximum (``kept``), and the running sums that give the true positives and the counted detections up to
    each, from whichever of their slot sets is smaller.

    A true positive followed by another with no false positive between is dominated whatever the weights (the
    next one's point has the higher recall and precision, or the same point at weight 0), so only the last of
    each such run is kept; not where the scores at the recall points are read (the devkit's threshold
    statistics), which need the first true positive to reach each recall.
    """

    kept: np.ndarray  # (K,) slots of the kept true positives
    hits: np.ndarray | None  # (M,) every true positive's slot: tp from their running sum, or None
    hits_at_kept: np.ndarray | None  # (K,) index of each kept one in `hits`
    false: np.ndarray | None  # (P,) false positives: tp = counted - their running sum, or None
    false_before_kept: np.ndarray | None  # (K,) false positives before each kept one
    counted: np.ndarray | None  # (N,) true or false positives: counted from their running sum, or None
    counted_at_kept: np.ndarray | None  # (K,) index of each kept one in `counted`
    ignored: np.ndarray | None  # (I,) ignored: counted = every slot's running sum - theirs, or None
    ignored_before_kept: np.ndarray | None  # (K,) ignored slots before each kept one


def _curve(tp: np.ndarray, ignored: np.ndarray, keep_every_hit: bool) -> _Curve:
    hits = np.flatnonzero(tp)
    false = np.flatnonzero(~tp & ~ignored)
    skipped = np.flatnonzero(ignored)
    if keep_every_hit or not len(hits):
        at = np.arange(len(hits))
    else:
        false_before = np.searchsorted(false, hits)
        at = np.flatnonzero(np.append(false_before[1:] != false_before[:-1], True))
    kept = hits[at]
    tp_parts = (hits, at, None, None) if len(hits) <= len(false) else (None, None, false, np.searchsorted(false, kept))
    if len(skipped) <= len(tp) - len(skipped):
        counted_parts = (None, None, skipped, np.searchsorted(skipped, kept))
    else:
        counted = np.flatnonzero(~ignored)
        counted_parts = (counted, np.searchsorted(counted, kept), None, None)
    return _Curve(kept, *tp_parts, *counted_parts)


def _running(w: np.ndarray, slots: np.ndarray, before: np.ndarray) -> np.ndarray:
    """(B, S) weights -> (B, K): the weight of the first ``before`` (K,) of ``slots`` (sorted)."""
    if not len(slots):
        return np.zeros((len(w), len(before)), dtype=np.int32)
    cum = np.zeros((len(w), len(slots) + 1), dtype=np.int32)
    np.cumsum(w[:, slots], axis=1, out=cum[:, 1:])
    return cum[:, before]


def _first_at_least(cum: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(B, M) integer rows, non-decreasing, and (B, J) integer targets -> (B, J): per row the first index whose
    value is >= the target (M where none). Exact: integers, rows apart by an offset larger than any value."""
    rows, width = cum.shape
    if width == 0:
        return np.zeros(target.shape, dtype=np.int64)
    span = int(max(cum.max(initial=0), target.max(initial=0))) + 1
    offset = np.arange(rows, dtype=np.int64)[:, None] * span
    found = np.searchsorted((cum + offset).ravel(), (target + offset).ravel(), side="left").reshape(target.shape)
    return found - np.arange(rows)[:, None] * width


class Accumulator:
    """COCO's ``accumulate`` of K matchings at T thresholds of one ranking, for any frame counts.

    ``tp`` and ``ignored`` (K, T, D) per detection in frame order, ``regular_gt`` (K, F) non-ignored ground
    truths per frame, ``evaluated`` (F,) frames COCO evaluates (with ground truth or detections). Calling it
    with (B, F) counts gives ``precision`` (B, K, T, R), ``recall`` (B, K, T) and, when ``scores_at`` names a
    threshold index, the ``scores`` (B, K, R) there; -1 where COCO leaves them (nothing evaluated, no
    non-ignored ground truth)."""

    def __init__(self, ranking: Ranking, tp, ignored, regular_gt, evaluated, *, scores_at: int | None = None):
        self.ranking = ranking
        tp, ignored = np.asarray(tp, dtype=bool), np.asarray(ignored, dtype=bool)
        self.shape = tp.shape[:2]
        self.scores_at = scores_at
        self.curves = [
            [
                _curve(tp[k, t][ranking.source], ignored[k, t][ranking.source], keep_every_hit=t == scores_at)
                for t in range(self.shape[1])
            ]
            for k in range(self.shape[0])
        ]
        self.regular_gt = np.asarray(regular_gt, dtype=np.int64)
        self.evaluated = np.asarray(evaluated, dtype=np.int64)
        self.needs_total = any(c.ignored is not None for curves in self.curves for c in curves)

    def __call__(self, counts: np.ndarray):
        counts = np.asarray(counts, dtype=np.int64)
        K, T = self.shape
        n_rec = len(RECALL_THRESHOLDS)
        precision = -np.ones((len(counts), K, T, n_rec))
        recall = -np.ones((len(counts), K, T))
        scores = -np.ones((len(counts), K, n_rec)) if self.scores_at is not None else None
        batch = max(1, BATCH_ELEMENTS // max(len(self.ranking.frame), 1))
        for lo in range(0, len(counts), batch):
            part = slice(lo, lo + batch)
            self._batch(counts[part], precision[part], recall[part], None if scores is None else scores[part])
        return precision, recall, scores

    def _batch(self, counts, precision, recall, scores) -> None:
        weight = self.ranking.weights(counts)
        total = np.cumsum(weight, axis=1, dtype=np.int32) if self.needs_total else None
        present = weight > 0
        first = self.ranking.score[present.argmax(1)] if weight.shape[1] else np.zeros(len(weight))
        first = np.where(present.any(1), first, 0.0)  # the score COCO reads at recall 0: the first detection's
        regular = counts @ self.regular_gt.T  # (B, K)
        valid = (regular > 0) & ((counts @ self.evaluated) > 0)[:, None]
        for k, curves in enumerate(self.curves):
            rows = np.flatnonzero(valid[:, k])
            if not len(rows):
                continue
            every = len(rows) == len(weight)
            w = weight if every else weight[rows]
            cum = total if every or total is None else total[rows]
            for t, curve in enumerate(curves):
                q, ss, found = self._curve(w, cum, curve, regular[rows, k], with_scores=t == self.scores_at)
                precision[rows, k, t] = q
                recall[rows, k, t] = found / regular[rows, k]
                if ss is not None:
                    ss[:, 0] = first[rows]
                    scores[rows, k] = ss

    def _curve(self, w, total, curve: _Curve, regular, with_scores: bool):
        """One curve of B resamples with ``regular`` (B,) non-ignored ground truths: (B, R) precision (and
        scores) at the recall points, (B,) true positives."""
        kept = curve.kept
        n_kept = len(kept)
        n_rec = len(RECALL_THRESHOLDS)
        if not n_kept:
            zeros = np.zeros((len(w), n_rec))
            return zeros, zeros.copy() if with_scores else None, np.zeros(len(w))
        if curve.counted is not None:
            seen = np.cumsum(w[:, curve.counted], axis=1, dtype=np.int32)[:, curve.counted_at_kept]
        else:
            seen = total[:, kept] - _running(w, curve.ignored, curve.ignored_before_kept)
        if curve.hits is not None:
            tp = np.cumsum(w[:, curve.hits], axis=1, dtype=np.int32)[:, curve.hits_at_kept]
        else:
            tp = seen - _running(w, curve.false, curve.false_before_kept)
        # COCO: tp / (fp + tp + eps), fp + tp being the detections counted so far (integers, so exact).
        pr = tp / (seen + EPS)
        best = np.maximum.accumulate(pr[:, ::-1], axis=1)  # the best precision from each one on, reversed
        # COCO reads each recall point at the first detection whose recall tp / npig reaches it (searchsorted
        # left): the number of kept ones reaching fewer points, from each one's count of points reached.
        reached = np.searchsorted(RECALL_THRESHOLDS, tp / regular[:, None], side="right")
        row = np.arange(len(w))[:, None] * (n_rec + 1)
        fewer = np.bincount((reached + row).ravel(), minlength=len(w) * (n_rec + 1)).reshape(len(w), -1)
        at = np.cumsum(fewer, axis=1)[:, :n_rec]  # (B, R)
        inside = at < n_kept
        at = np.minimum(at, n_kept - 1)
        q = np.where(inside, np.take_along_axis(best, n_kept - 1 - at, 1), 0.0)
        ss = np.where(inside, self.ranking.score[kept][at], 0.0) if with_scores else None
        return q, ss, tp[:, -1]


def _mean_valid(values: np.ndarray) -> np.ndarray:
    """(B, ...) -> (B,): COCO's mean of the values > -1 of each row (-1 where none). Rows are all valid or
    all -1 here; a contiguous row reduces as numpy reduces the 1-D array COCO averages (same bits)."""
    flat = np.ascontiguousarray(values.reshape(len(values), -1))
    valid = (flat > -1).all(1)
    return np.where(valid, flat.mean(axis=1), -1.0)


# ---- the metric families ---------------------------------------------------------------------------------
def _max_counts(counts: np.ndarray) -> np.ndarray:
    return counts.max(axis=0) if len(counts) else np.zeros(counts.shape[1], dtype=np.int64)


class _LocSim:
    """mAP-LocSim and the devkit's thresholded statistics of one prepared split at every tau."""

    def __init__(self, prep: Prepared, taus, threshold: float, max_count: np.ndarray, matches, prefix: str = ""):
        n_frames = len(prep.image_ids)
        self.prefix = prefix
        self.taus = [float(t) for t in taus]
        self.threshold = float(threshold)
        tp, ignored, self.right = [], [], []
        gt_count = np.bincount(prep.gt_image, minlength=n_frames)
        dt_count = np.bincount(prep.dt_image, minlength=n_frames)
        self.evaluated = (gt_count > 0) | (dt_count > 0)
        at50 = int(np.flatnonzero(LOCSIM_THRESHOLDS == 0.5)[0])
        for tau in self.taus:
            match = matches(tau)
            matched = match >= 0
            dt_ignore = np.where(matched, np.append(prep.gt_ignore, False)[match], prep.dt_area_ignore[None, :])
            tp.append(matched & ~dt_ignore)
            ignored.append(dt_ignore)
            # The devkit's frame verdict at the fixed threshold (see locsim.prepared_statistics).
            hits = np.bincount(prep.dt_image[matched[at50] & (prep.dt_score > self.threshold)], minlength=n_frames)
            self.right.append((hits == gt_count) & self.evaluated)
        regular = np.bincount(prep.gt_image[~prep.gt_ignore], minlength=n_frames)
        ranking = rank_detections(prep.dt_image, prep.dt_score, max_count)
        self.accumulate = Accumulator(
            ranking, tp, ignored, np.tile(regular, (len(self.taus), 1)), self.evaluated, scores_at=at50
        )

    def __call__(self, counts: np.ndarray) -> dict[str, np.ndarray]:
        precision, recall, scores = self.accumulate(counts)
        total = counts @ self.evaluated.astype(np.int64)
        out = {}
        for k, tau in enumerate(self.taus):
            right = counts @ self.right[k].astype(np.int64)
            with np.errstate(divide="ignore", invalid="ignore"):
                accuracy = np.where(total > 0, right / np.maximum(total, 1), np.nan)
            stats = locsim_summary(precision[:, k], scores[:, k], self.threshold)
            stats["frame_accuracy"] = accuracy
            out.update({f"{self.prefix}{key}{tau_suffix(tau)}": stats[key] for key in LOCSIM_METRICS})
        return out


def locsim_summary(precision, scores50, threshold: float) -> dict[str, np.ndarray]:
    """The devkit's statistics (:func:`synloc_exp.evaluation.locsim.summarize`) of B accumulations at once:
    (B, T, R) precision, (B, R) scores at LocSim 0.5 -> (B,) per key, the given ``threshold`` applied."""
    rec_thrs = RECALL_THRESHOLDS
    at50 = LOCSIM_THRESHOLDS == 0.5
    p50, s50 = precision[:, at50][:, 0], scores50
    with np.errstate(divide="ignore", invalid="ignore"):
        f1 = 2 * p50 * rec_thrs / (p50 + rec_thrs)
    # searchsorted(-scores, -threshold, "right") - 1: a count where the row is sorted, else per row.
    index = (s50 >= threshold).sum(1) - 1
    unsorted = np.flatnonzero((np.diff(s50, axis=1) > 0).any(1))
    for b in unsorted:
        index[b] = np.searchsorted(-s50[b], -threshold, "right") - 1
    index = np.where(index < 0, len(rec_thrs) - 1, index)  # the devkit reads the last recall point then
    rows = np.arange(len(precision))
    return {
        "map_locsim": _mean_valid(precision),
        "ap50_locsim": _mean_valid(precision[:, np.flatnonzero(at50)]),
        "ap75_locsim": _mean_valid(precision[:, np.flatnonzero(LOCSIM_THRESHOLDS == 0.75)]),
        "precision": p50[rows, index],
        "recall": rec_thrs[index],
        "f1": f1[rows, index],
    }


class _Boxes:
    """COCO's twelve box statistics, from pycocotools' per-image matching of the real split."""

    AREAS = ("all", "small", "medium", "large")

    def __init__(self, gt, results, area_scale: float, frame_of: Mapping[int, int], max_count: np.ndarray):
        ev = box_cocoeval(gt, results, area_scale)
        p = ev.params
        if list(p.areaRngLbl) != list(self.AREAS) or len(p.catIds) != 1:
            raise EvaluationInputError(
                f"{results.source}: box AP: expected one category and COCO's area ranges {self.AREAS}, got "
                f"categories {p.catIds} and ranges {p.areaRngLbl}"
            )
        n_images, n_frames = len(p.imgIds), len(max_count)
        T = len(p.iouThrs)
        self.t50, self.t75 = int(np.flatnonzero(p.iouThrs == 0.5)[0]), int(np.flatnonzero(p.iouThrs == 0.75)[0])
        frames = np.asarray([frame_of[int(i)] for i in p.imgIds], dtype=np.int64)
        per_area = [[ev.evalImgs[a * n_images + i] for i in range(n_images)] for a in range(len(self.AREAS))]
        kept = [i for i, e in enumerate(per_area[0]) if e is not None]
        self.evaluated = np.zeros(n_frames, dtype=bool)
        self.evaluated[frames[kept]] = True
        sizes = [len(per_area[0][i]["dtScores"]) for i in kept]
        frame = np.repeat(frames[kept], sizes)
        score = np.concatenate([np.asarray(per_area[0][i]["dtScores"], dtype=np.float64) for i in kept] or [[]])
        rank = np.concatenate([np.arange(n) for n in sizes] or [np.zeros(0, np.int64)])
        tp = np.zeros((len(self.AREAS), T, len(frame)), dtype=bool)
        ignored = np.zeros_like(tp)
        regular = np.zeros((len(self.AREAS), n_frames), dtype=np.int64)
        for a, images in enumerate(per_area):
            evals = [images[i] for i in kept]
            if evals and len(frame):
                matches = np.concatenate([e["dtMatches"] for e in evals], axis=1)
                ignored[a] = np.concatenate([e["dtIgnore"] for e in evals], axis=1).astype(bool)
                tp[a] = (matches != 0) & ~ignored[a]  # COCO tests a match by the id's truth (ids from 1)
            regular[a, frames[kept]] = [int(np.count_nonzero(e["gtIgnore"] == 0)) for e in evals]
        self.accumulate = Accumulator(rank_detections(frame, score, max_count), tp, ignored, regular, self.evaluated)
        # AR at 1 and 10 detections per image: the same matches, each image's first ones (COCO's [0:maxDet]),
        # as (T, F) true positives per frame.
        self.regular_all = regular[0]
        self.capped_hits = {
            max_det: np.stack([np.bincount(frame[(rank < max_det) & row], minlength=n_frames) for row in tp[0]])
            for max_det in (1, 10)
        }

    def __call__(self, counts: np.ndarray) -> dict[str, np.ndarray]:
        precision, recall, _ = self.accumulate(counts)
        evaluated = (counts @ self.evaluated.astype(np.int64)) > 0
        regular = counts @ self.regular_all
        capped = {}
        for max_det, hits in self.capped_hits.items():
            with np.errstate(divide="ignore", invalid="ignore"):
                capped[max_det] = np.where(
                    (evaluated & (regular > 0))[:, None], (counts @ hits.T) / regular[:, None], -1.0
                )
        out = {}
        for key, (area, max_det, iou) in BOX_STATISTICS.items():
            a = self.AREAS.index(area)
            if key.startswith("AP"):
                values = precision[:, a] if iou is None else precision[:, a, [self.t50 if iou == 0.5 else self.t75]]
            else:
                values = recall[:, a] if max_det == 100 else capped[max_det]
            out[BOX_METRIC_NAMES[key]] = _mean_valid(values)
        return out


class _Consistency:
    """The geometric consistency's figures (:attr:`GeometricConsistency.metrics`), the matched athletes weighted
    by their frame's count: weighted means and Pearson correlations, per-bin weighted medians. A resample equal
    to the real split gives ``geometric_consistency``'s own figures; another agrees with it on the materialized
    resample to rounding (the sums run in another order)."""

    def __init__(self, base: GeometricConsistency, frame: np.ndarray):
        self.base, self.frame = base, frame
        edges = base.bin_edges
        self.which = np.clip(np.searchsorted(edges, base.distance, side="right") - 1, 0, len(edges) - 2)
        self.n_bins = len(edges) - 1
        self.orders = [np.lexsort((values, self.which)) for values in (base.predicted, base.reference)]
        sorted_bins = self.which[self.orders[0]]
        self.bin_end = np.searchsorted(sorted_bins, np.arange(self.n_bins), side="right")  # (B,) exclusive
        lo, hi = base.near_field
        self.near = (base.distance >= lo) & (base.distance < hi)
        self.diff = base.predicted - base.reference

    def __call__(self, counts: np.ndarray) -> dict[str, np.ndarray]:
        base = self.base
        out = {f"gc_{key}": np.full(len(counts), np.nan) for key in CONSISTENCY_METRICS}
        if not len(base.distance):
            return out
        batch = max(1, BATCH_ELEMENTS // len(base.distance))
        for lo in range(0, len(counts), batch):
            part = counts[lo : lo + batch]
            weight = part[:, self.frame]
            medians = [
                self._medians(weight, order, values)
                for order, values in zip(self.orders, (base.predicted, base.reference), strict=True)
            ]
            used = np.isfinite(medians[0]) & np.isfinite(medians[1])
            n_used = used.sum(1)
            w = weight.astype(np.float64)
            with np.errstate(divide="ignore", invalid="ignore"):
                curve = np.where(used, np.abs(medians[0] - medians[1]), 0.0).sum(1) / n_used
                near = w[:, self.near]
                values = {
                    "curve_mae_px": np.where(n_used > 0, curve, np.nan),
                    "pearson": _weighted_pearson(w, base.predicted, base.reference),
                    "curve_pearson": _weighted_pearson(used.astype(np.float64), *medians),
                    "bias_px": (w @ self.diff) / w.sum(1),
                    "near_field_mae_px": (near @ np.abs(self.diff[self.near])) / near.sum(1),
                }
            for key, value in values.items():
                out[f"gc_{key}"][lo : lo + batch] = value
        real = np.flatnonzero((counts == 1).all(1))
        for key, value in base.metrics.items():
            if key in CONSISTENCY_METRICS:
                out[f"gc_{key}"][real] = value
        return out

    def _medians(self, weight: np.ndarray, order: np.ndarray, values: np.ndarray) -> np.ndarray:
        """(B, M) athlete weights -> (B, bins) np.median of each bin's athletes repeated by weight."""
        cum = np.cumsum(weight[:, order], axis=1)  # athletes sorted by (bin, value)
        end = np.where(self.bin_end > 0, cum[:, self.bin_end - 1], 0)
        start = np.concatenate([np.zeros((len(weight), 1), np.int64), end[:, :-1]], axis=1)
        size = end - start
        # np.median: the mean of the elements (size - 1) // 2 and size // 2 (one element when size is odd).
        low = _first_at_least(cum, start + (size - 1) // 2 + 1)
        high = _first_at_least(cum, start + size // 2 + 1)
        last = len(order) - 1
        ranked = values[order]
        median = (ranked[np.minimum(low, last)] + ranked[np.minimum(high, last)]) / 2
        return np.where(size > 0, median, np.nan)


def _weighted_pearson(weight: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(B, N) integer weights, (N,) or (B, N) values -> (B,): np.corrcoef of each row's values repeated by
    weight (NaN, as consistency's ``_pearson``, for fewer than two or a constant one). Zero-weight values may
    be NaN."""
    a, b = np.broadcast_to(a, weight.shape), np.broadcast_to(b, weight.shape)
    present = weight > 0
    a, b = np.where(present, a, 0.0), np.where(present, b, 0.0)
    total = weight.sum(1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        da = np.where(present, a - (weight * a).sum(1, keepdims=True) / total, 0.0)
        db = np.where(present, b - (weight * b).sum(1, keepdims=True) / total, 0.0)
        va, vb = (weight * da * da).sum(1), (weight * db * db).sum(1)
        r = np.clip((weight * da * db).sum(1) / np.sqrt(va * vb), -1, 1)
    return np.where((total[:, 0] >= 2) & (va > 0) & (vb > 0), r, np.nan)


# ---- arms ------------------------------------------------------------------------------------------------
def metric_names(taus: Sequence[float] = OPTIONS["taus"]) -> tuple[str, ...]:
    """Every metric a bootstrap can give, in ``metrics.json``'s names without the split prefix."""
    suffixes = [tau_suffix(tau) for tau in taus]
    locsim = [f"{key}{s}" for s in suffixes for key in LOCSIM_METRICS]
    return (
        *locsim,
        *(f"bbox_surrogate_{name}" for name in locsim),
        *BOX_METRIC_NAMES.values(),
        *(f"gc_{key}" for key in CONSISTENCY_METRICS),
    )


def _family(name: str) -> str:
    if name.startswith("bbox_surrogate_"):
        return "bbox_surrogate"
    if name.startswith("box_"):
        return "boxes"
    if name.startswith("gc_"):
        return "consistency"
    return "locsim"


# Where a resample leaves COCO nothing to score, the metric that says so (-1) for each metric's family; the
# consistency says so itself (NaN).
def _guard(name: str) -> str | None:
    if name.startswith("gc_"):
        return None
    if name.startswith("box_"):
        return name
    prefix = "bbox_surrogate_" if name.startswith("bbox_surrogate_") else ""
    key = name.removeprefix(prefix)
    suffix = key[key.rfind("_tau") :] if "_tau" in key else ""
    return f"{prefix}map_locsim{suffix}"


class ArmResampler:
    """One arm's metrics for any frame counts, its matches computed once (see the module docstring)."""

    def __init__(self, arm: str, gt, results, threshold: float, max_count: np.ndarray, families, options):
        inputs = split_inputs(
            arm,
            gt,
            results,
            position_from_keypoint_index=options["position_from_keypoint_index"],
            boxes=options["boxes"] if "boxes" in families else False,
            bbox_surrogate=options["bbox_surrogate"] if "bbox_surrogate" in families else False,
            consistency=options["consistency"] if "consistency" in families else False,
        )
        self.parts = []
        matches = _Matches(inputs.locsim)
        taus = options["taus"]
        if "locsim" in families:
            self.parts.append(_LocSim(inputs.locsim, taus, threshold, max_count, matches))
        if inputs.surrogate is not None:
            matched = _Matches(inputs.surrogate)
            self.parts.append(_LocSim(inputs.surrogate, taus, threshold, max_count, matched, "bbox_surrogate_"))
        if inputs.boxes:
            frame_of = {int(i): f for f, i in enumerate(inputs.locsim.image_ids)}
            scale = box_area_scale(inputs.gt, options["box_area_reference_width"])
            self.parts.append(_Boxes(inputs.gt, inputs.results, scale, frame_of, max_count))
        if inputs.consistency:
            base = geometric_consistency(
                inputs.gt,
                inputs.results,
                tau=1.0,
                score_threshold=threshold,
                position_from_keypoint_index=options["position_from_keypoint_index"],
                bin_width=float(options["consistency_bin_width"]),
                near_field=tuple(options["near_field"]),
            )
            prep = inputs.locsim
            at50 = int(np.flatnonzero(LOCSIM_THRESHOLDS == 0.5)[0])
            match = matches(1.0)[at50]
            # geometric_consistency's athletes: match_locsim's (the regular matches, in prepared order) above
            # the threshold; their frames from the same matching.
            hit = (match >= 0) & ~np.append(prep.gt_ignore, False)[match] & (prep.dt_score > threshold)
            frame = prep.dt_image[hit]
            if len(frame) != len(base.distance):
                raise AssertionError(
                    f"{arm}: {len(frame)} matched athletes here, {len(base.distance)} in geometric_consistency"
                )
            self.parts.append(_Consistency(base, frame))

    def __call__(self, counts: np.ndarray) -> dict[str, np.ndarray]:
        """(B, F) frame counts -> metric -> (B,) the figures evaluate() gives on each materialized resample."""
        return {name: values for part in self.parts for name, values in part(counts).items()}


class _Matches:
    """The LocSim matching of a prepared split per tau, computed once."""

    def __init__(self, prep: Prepared):
        self.prep, self.cache = prep, {}

    def __call__(self, tau: float) -> np.ndarray:
        if tau not in self.cache:
            self.cache[tau] = greedy_match(self.prep, tau)
        return self.cache[tau]


def _options(evaluate_kwargs: Mapping) -> dict:
    unknown = sorted(set(evaluate_kwargs) - set(OPTIONS))
    if unknown:
        raise TypeError(f"paired bootstrap: unknown option(s) {unknown}; it takes evaluate()'s {sorted(OPTIONS)}")
    return {**OPTIONS, **evaluate_kwargs}


def _thresholds(arms: Sequence[str], thresholds: Mapping[str, float]) -> dict[str, float]:
    out = {}
    for arm in arms:
        value = thresholds.get(arm) if isinstance(thresholds, Mapping) else None
        if not _is_real(value) or not math.isfinite(value):
            raise EvaluationInputError(
                f"thresholds: arm {arm!r}: expected the arm's val-chosen score threshold (a finite number), got "
                f"{value!r} (the arms: {list(arms)})"
            )
        out[arm] = float(value)
    return out


def _requested(metrics: Sequence[str] | None, taus: Sequence[float]) -> tuple[tuple[str, ...], set[str]]:
    known = metric_names(taus)
    if metrics is None:
        return known, {_family(name) for name in known}
    if isinstance(metrics, str):
        metrics = [metrics]
    unknown = [name for name in metrics if name not in known]
    if unknown:
        raise ValueError(
            f"metrics: unknown metric(s) {unknown}: expected metrics.json's names without the split prefix, "
            f"one of {list(known)}"
        )
    return tuple(name for name in known if name in set(metrics)), {_family(name) for name in metrics}


def resampled_metrics(
    gt,
    predictions: Mapping[str, object],
    thresholds: Mapping[str, float],
    counts: np.ndarray,
    metrics: Sequence[str] | None = None,
    **evaluate_kwargs,
) -> dict[str, dict[str, np.ndarray]]:
    """arm -> metric -> (B,): the figures :func:`evaluate` gives each arm on each of B resampled splits, given
    as (B, F) frame counts (columns: the ground truth's image ids, sorted), COCO's -1 kept.

    Arguments as :func:`paired_bootstrap`'s. A row of ones is the real split."""
    options = _options(evaluate_kwargs)
    names, families = _requested(metrics, options["taus"])
    gt = load_gt(gt)
    arms = list(predictions)
    chosen = _thresholds(arms, thresholds)
    counts = np.asarray(counts)
    n_frames = len(gt.data["images"])
    if counts.ndim != 2 or counts.shape[1] != n_frames or not np.issubdtype(counts.dtype, np.integer):
        raise ValueError(
            f"counts: expected (resamples, {n_frames}) integers, one column per image of {gt.source}, got "
            f"shape {counts.shape} of {counts.dtype}"
        )
    if (counts < 0).any():
        raise ValueError("counts: expected counts >= 0 (how often each frame is drawn)")
    max_count = np.maximum(_max_counts(counts), 1)
    out = {}
    for arm in arms:
        scored = ArmResampler(arm, gt, predictions[arm], chosen[arm], max_count, families, options)(counts)
        out[arm] = {name: scored[name].astype(np.float64) for name in names if name in scored}
    return out


def paired_bootstrap(
    gt,
    predictions: Mapping[str, object],
    thresholds: Mapping[str, float],
    settings: BootstrapSettings = BootstrapSettings(),
    metrics: Sequence[str] | None = None,
    **evaluate_kwargs,
) -> PairedBootstrap:
    """gt: one split's annotation file/dict/GroundTruth; predictions: arm -> that split's results
    (path/list/Results); thresholds: arm -> the arm's val-chosen score threshold (LocSim precision/recall/F1
    use it). One resample of the split's frames (with replacement, drawn once from settings.seed) is applied
    to every arm at once.

    ``metrics``: the names to bootstrap (default: every one the predictions allow, see :func:`metric_names`).
    ``evaluate_kwargs``: :func:`evaluate`'s options (``taus``, ``position_from_keypoint_index``, ``boxes``,
    ``box_area_reference_width``, ``bbox_surrogate``, ``consistency``, ``consistency_bin_width``,
    ``near_field``), as the arms were evaluated; ``boxes``, ``bbox_surrogate`` and ``consistency`` default to
    "auto". Each arm's inputs are validated as :func:`evaluate` validates them.
    """
    if not isinstance(settings, BootstrapSettings):
        raise TypeError(f"settings: expected a BootstrapSettings, got {type(settings).__name__}")
    gt = load_gt(gt)
    n_frames = len(gt.data["images"])
    if not n_frames:
        raise EvaluationInputError(
            f"{gt.source}: top level: field 'images': expected frames, got no images to resample"
        )
    resamples = resample_counts(n_frames, settings)
    options = _options(evaluate_kwargs)
    names, families = _requested(metrics, options["taus"])
    arms = tuple(predictions)
    chosen = _thresholds(arms, thresholds)
    max_count = np.maximum(_max_counts(resamples), 1)
    point, samples = {}, {}
    for arm in arms:
        score = ArmResampler(arm, gt, predictions[arm], chosen[arm], max_count, families, options)
        real = score(np.ones((1, n_frames), dtype=np.int64))
        drawn = score(resamples)
        point[arm] = {name: float(real[name][0]) for name in names if name in real}
        samples[arm] = {}
        for name in point[arm]:
            guard = _guard(name)
            undefined = drawn[guard] == -1 if guard is not None else np.zeros(len(resamples), dtype=bool)
            samples[arm][name] = np.where(undefined, np.nan, drawn[name])
    present = tuple(name for name in names if any(name in point[arm] for arm in arms))
    return PairedBootstrap(arms=arms, metrics=present, point=point, samples=samples, settings=settings)
