"""The one evaluation behind every metric name: predictions of one or more splits, scored as the SynLoc
server scores them, under one naming scheme.

Names (``<split>/<metric>``): the LocSim statistics of :data:`REPORTED_KEYS` at tau 1 (``test/map_locsim``) and
with a ``_tau<t>`` suffix at the other taus (``test/map_locsim_tau5``); COCO box AP as ``box_<stat>``
(``test/box_AP_S``); the bbox surrogate as ``bbox_surrogate_<key>``; the geometric consistency as
``gc_<key>``. The experiment, ``task=evaluate``, MLflow and the ablation summary all read these names.

``evaluate_locsim`` / ``evaluate_bbox_surrogate`` score one split on either backend: the vectorized evaluator
(:mod:`~synloc_exp.evaluation.locsim`) or its loop-based pycocotools reference (:mod:`~synloc_exp.evaluation.cocoeval`).

The protocol: one score threshold for every split and tau, the best-F1 one at tau 1 on the threshold split
(val), unless one is given; as on the evaluation server, it is applied unchanged to test and challenge.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from synloc_exp.evaluation.cocoeval import evaluate_boxes, evaluate_locsim_pycocotools
from synloc_exp.evaluation.consistency import GeometricConsistency, geometric_consistency
from synloc_exp.evaluation.inputs import load_gt, load_results
from synloc_exp.evaluation.locsim import REPORTED_KEYS, locsim_statistics, position_mode

# COCO's box statistics -> the metric names they are logged under.
BOX_METRIC_NAMES = {
    "AP": "box_AP",
    "AP50": "box_AP50",
    "AP75": "box_AP75",
    "APs": "box_AP_S",
    "APm": "box_AP_M",
    "APl": "box_AP_L",
    "AR1": "box_AR1",
    "AR10": "box_AR10",
    "AR100": "box_AR100",
    "ARs": "box_AR_S",
    "ARm": "box_AR_M",
    "ARl": "box_AR_L",
}


BACKENDS = ("vectorized", "pycocotools")


def _locsim(gt, results, *, tau, score_threshold, position_from_keypoint_index, bbox, backend) -> dict[str, float]:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "vectorized":
        return locsim_statistics(
            gt,
            results,
            tau=tau,
            score_threshold=score_threshold,
            position_from_keypoint_index=position_from_keypoint_index,
            bbox=bbox,
        )
    if tau <= 0:
        raise ValueError(f"tau must be a positive distance in metres, got {tau}")
    gt_data, gt_source = load_gt(gt)
    items, source = load_results(results)
    position, k = position_mode(position_from_keypoint_index, bbox)
    return evaluate_locsim_pycocotools(
        gt_data,
        items,
        tau=tau,
        score_threshold=score_threshold,
        position=position,
        keypoint_index=k,
        gt_source=gt_source,
        results_source=source,
    )


def evaluate_locsim(
    gt,
    results,
    *,
    tau: float = 1.0,
    score_threshold: float | None = None,
    position_from_keypoint_index: int | None = None,
    backend: str = "vectorized",
) -> dict[str, float]:
    """mAP-LocSim and the devkit's thresholded statistics, equal to ``sskit.coco.LocSimCOCOeval``.

    ``gt``: an annotation file path or a loaded COCO dict. ``results``: a json file path or a list of
    ``{image_id, category_id, score, position_on_pitch | keypoints}``. ``position_from_keypoint_index``: take
    the position by ray casting that keypoint (flat ``[u, v, s, ...]`` or nested) instead of
    ``position_on_pitch``. ``score_threshold``: None picks the best-F1 threshold as the devkit does.

    Returns :data:`LOCSIM_KEYS` as floats: ``map_locsim`` (AP over LocSim 0.50:0.05:0.95), ``ap50_locsim``,
    ``ap75_locsim``, ``ar_locsim`` (AR at 100 detections), and at LocSim 0.5 and the threshold
    ``precision``, ``recall``, ``f1``, ``score_threshold``, ``frame_accuracy``; plus ``num_gt`` and
    ``num_detections`` (evaluated, after the 100-per-image cap). ``backend="pycocotools"`` runs the slower
    loop-based evaluator built on pycocotools (same numbers).
    """
    return _locsim(
        gt,
        results,
        tau=tau,
        score_threshold=score_threshold,
        position_from_keypoint_index=position_from_keypoint_index,
        bbox=False,
        backend=backend,
    )


def evaluate_bbox_surrogate(
    gt, results, *, tau: float = 1.0, score_threshold: float | None = None, backend: str = "vectorized"
) -> dict[str, float]:
    """The "bbox surrogate" baseline: position = box bottom centre ray-cast (``BBoxLocSimCOCOeval``)."""
    return _locsim(
        gt,
        results,
        tau=tau,
        score_threshold=score_threshold,
        position_from_keypoint_index=None,
        bbox=True,
        backend=backend,
    )


@dataclass
class Evaluation:
    """``metrics``: flat ``<split>/<metric>`` floats; ``threshold``: the score threshold applied everywhere;
    ``locsim``: the full LocSim dict per (split, tau), for tables; ``consistency`` per split where computed."""

    metrics: dict[str, float]
    threshold: float
    locsim: dict[tuple[str, float], dict[str, float]] = field(default_factory=dict)
    consistency: dict[str, GeometricConsistency] = field(default_factory=dict)


def tau_suffix(tau: float) -> str:
    return "" if float(tau) == 1.0 else f"_tau{float(tau):g}"


def box_area_scale(gt: Mapping, reference_width: float | None) -> float:
    """COCO's S/M/L area ranges scaled by ``(frame width / reference_width)^2`` (1 without a reference), so
    small, medium and large keep their 4K meaning on smaller frames."""
    images = gt["images"]
    return (images[0]["width"] / reference_width) ** 2 if reference_width and images else 1.0


# What a set of predictions allows; an empty set allows everything (and scores zero).
def has_keypoints(results: Sequence[Mapping], count: int) -> bool:
    return all(len(r.get("keypoints") or []) in (count, 3 * count) for r in results)


def has_boxes(results: Sequence[Mapping]) -> bool:
    return all(len(r.get("bbox") or []) == 4 for r in results)


def has_keypoints_3d(gt: Mapping) -> bool:
    return bool(gt["annotations"]) and all("keypoints_3d" in a for a in gt["annotations"])


def _enabled(option: bool | str, available: bool, name: str, split: str) -> bool:
    if option == "auto":
        return available
    if option and not available:
        raise ValueError(f"{name}=true but the {split} predictions or ground truth do not allow it")
    return bool(option)


def evaluate(
    ground_truth: Mapping[str, object],
    predictions: Mapping[str, object],
    *,
    threshold: float | None = None,
    threshold_split: str = "val",
    taus: Sequence[float] = (1.0, 5.0),
    position_from_keypoint_index: int | None = None,
    boxes: bool | str = "auto",
    box_area_reference_width: float | None = None,
    bbox_surrogate: bool | str = False,
    consistency: bool | str = "auto",
    consistency_splits: Sequence[str] | None = None,
    consistency_bin_width: float = 1.0,
    near_field: tuple[float, float] = (7.0, 12.0),
) -> Evaluation:
    """Score ``predictions[split]`` (a results file or list) against ``ground_truth[split]`` (an annotation
    file or dict) for every split given, in order.

    Args:
        threshold: the score threshold; None: the best-F1 one at tau 1 on ``threshold_split`` (or, when that
            split has no predictions here, on the first split).
        boxes, bbox_surrogate, consistency: True, False or ``"auto"`` (when the predictions and the ground
            truth allow it: boxes on every prediction; two keypoints and ``keypoints_3d``).
        consistency_splits: the splits the geometric consistency is computed on (None: every split).
    """
    gts = {split: load_gt(ground_truth[split]) for split in predictions}
    results = {split: load_results(path) for split, path in predictions.items()}
    if threshold is None:
        chosen = threshold_split if threshold_split in predictions else next(iter(predictions))
        gt, _ = gts[chosen]
        stats = evaluate_locsim(
            gt, results[chosen][0], tau=1.0, position_from_keypoint_index=position_from_keypoint_index
        )
        threshold = float(stats["score_threshold"])
    out = Evaluation(metrics={}, threshold=float(threshold))
    for split in predictions:
        (gt, _), (items, _) = gts[split], results[split]
        for tau in taus:
            stats = evaluate_locsim(
                gt,
                items,
                tau=float(tau),
                score_threshold=out.threshold,
                position_from_keypoint_index=position_from_keypoint_index,
            )
            out.locsim[(split, float(tau))] = stats
            out.metrics.update({f"{split}/{k}{tau_suffix(tau)}": float(stats[k]) for k in REPORTED_KEYS if k in stats})
        if _enabled(bbox_surrogate, has_boxes(items), "bbox_surrogate", split):
            for tau in taus:
                stats = evaluate_bbox_surrogate(gt, items, tau=float(tau), score_threshold=out.threshold)
                out.metrics.update(
                    {f"{split}/bbox_surrogate_{k}{tau_suffix(tau)}": float(stats[k]) for k in REPORTED_KEYS}
                )
        if _enabled(boxes, has_boxes(items), "boxes", split):
            stats = evaluate_boxes(gt, items, area_scale=box_area_scale(gt, box_area_reference_width))
            out.metrics.update({f"{split}/{BOX_METRIC_NAMES[k]}": float(v) for k, v in stats.items()})
        wanted = consistency_splits is None or split in consistency_splits
        available = has_keypoints_3d(gt) and has_keypoints(items, 2)
        if wanted and _enabled(consistency, available, "geometric_consistency", split):
            result = geometric_consistency(
                gt,
                items,
                tau=1.0,
                score_threshold=out.threshold,
                position_from_keypoint_index=position_from_keypoint_index,
                bin_width=float(consistency_bin_width),
                near_field=tuple(near_field),
            )
            out.consistency[split] = result
            out.metrics.update({f"{split}/gc_{k}": float(v) for k, v in result.metrics.items()})
    return out
