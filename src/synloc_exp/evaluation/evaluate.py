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

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from synloc_exp.evaluation.cocoeval import check_box_inputs, evaluate_boxes, evaluate_locsim_pycocotools
from synloc_exp.evaluation.consistency import GeometricConsistency, geometric_consistency
from synloc_exp.evaluation.inputs import (
    EvaluationInputError,
    GroundTruth,
    Results,
    calibration,
    image_where,
    keypoint_column,
    load_gt,
    load_results,
    numeric_column,
    result_where,
)
from synloc_exp.evaluation.locsim import (
    REPORTED_KEYS,
    Prepared,
    locsim_statistics,
    position_mode,
    prepare_inputs,
    prepared_statistics,
)

log = logging.getLogger(__name__)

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

    ``gt``: an annotation file path, a loaded COCO dict or a :class:`~synloc_exp.evaluation.inputs.GroundTruth`.
    ``results``: a json file path, a list of ``{image_id, category_id, score, position_on_pitch | keypoints}``
    or a :class:`~synloc_exp.evaluation.inputs.Results` (messages name its ``source``).
    ``position_from_keypoint_index``: take the position by ray casting that keypoint (flat ``[u, v, s, ...]``
    or nested) instead of ``position_on_pitch``. ``score_threshold``: None picks the best-F1 threshold as the
    devkit does.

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


def box_area_scale(gt: GroundTruth, reference_width: float | None) -> float:
    """COCO's S/M/L area ranges scaled by ``(frame width / reference_width)^2`` (1 without a reference), so
    small, medium and large keep their 4K meaning on smaller frames."""
    images = gt.data["images"]
    if not reference_width or not images:
        return 1.0
    width = numeric_column(
        images[:1], "width", None, gt.source, "a positive number", image_where, valid=lambda w: w > 0
    )
    return float(width[0] / reference_width) ** 2


# What a split's inputs allow: None when they allow the metric, else why not (naming the file) and whether
# that deserves a warning under "auto" (a field on some predictions only, or present but unusable) rather
# than silence (a field on none of them: those predictions simply do not carry it).
Problem = tuple[str, bool] | None


def box_problem(results: Results) -> Problem:
    items, source = results
    missing = [k for k, r in enumerate(items) if r.get("bbox") is None]
    if not missing:
        return None
    if len(missing) == len(items):
        return f"{source}: the predictions have no bbox", False
    first = result_where(missing[0], items[missing[0]])
    return f"{source}: {len(missing)} of {len(items)} predictions have no bbox (the first: {first})", True


def has_keypoints(results: Sequence[Mapping], count: int) -> bool:
    return all(len(r.get("keypoints") or []) in (count, 3 * count) for r in results)


def has_keypoints_3d(gt: Mapping) -> bool:
    return bool(gt["annotations"]) and all("keypoints_3d" in a for a in gt["annotations"])


def consistency_problem(gt: GroundTruth, results: Results) -> Problem:
    items, source = results
    if not has_keypoints_3d(gt.data):
        return f"{gt.source}: not every annotation has keypoints_3d", False
    if not has_keypoints(items, 2):
        some = any(r.get("keypoints") for r in items)
        return f"{source}: not every prediction has two keypoints (pelvis, pelvis_ground)", some
    try:
        for k in (0, 1):
            keypoint_column(items, k, source)
    except EvaluationInputError as err:
        return str(err), True
    return None


def _enabled(option: bool | str, problem: Problem, name: str, split: str) -> bool:
    if option == "auto":
        if problem is not None and problem[1]:
            log.warning("%s not computed on %s: %s", name, split, problem[0])
        return problem is None
    if option and problem is not None:
        raise EvaluationInputError(f"{name}=true but the {split} inputs do not allow it: {problem[0]}")
    return bool(option)


@dataclass(frozen=True)
class SplitInputs:
    """One split's inputs, loaded once and validated for every requested metric before any is computed:
    the LocSim (and bbox surrogate) detections prepared once for every tau and threshold."""

    gt: GroundTruth
    results: Results
    locsim: Prepared
    surrogate: Prepared | None
    boxes: bool
    consistency: bool


def split_inputs(
    split: str,
    gt,
    results,
    *,
    position_from_keypoint_index: int | None = None,
    boxes: bool | str = "auto",
    bbox_surrogate: bool | str = False,
    consistency: bool | str = False,
) -> SplitInputs:
    """Load ``gt`` and ``results`` (paths, data, or already loaded) and validate exactly the fields the
    requested metrics read (see :func:`evaluate`); raises :class:`EvaluationInputError` naming the file, the
    entry and the field."""
    gt, results = load_gt(gt), load_results(results)
    if not results.items:
        log.warning(
            "%s: no predictions (an empty list): %s is scored as the devkit scores no detections",
            results.source,
            split,
        )
    locsim = prepare_inputs(gt, results, position_from_keypoint_index=position_from_keypoint_index)
    no_boxes = box_problem(results)
    surrogate = None
    if _enabled(bbox_surrogate, no_boxes, "bbox_surrogate", split):
        surrogate = prepare_inputs(gt, results, bbox=True)
    use_boxes = _enabled(boxes, no_boxes, "boxes", split)
    if use_boxes:
        check_box_inputs(gt, results)
    use_consistency = _enabled(consistency, consistency_problem(gt, results), "geometric_consistency", split)
    if use_consistency:
        calibration(gt.data["images"], gt.source, "measure the geometric consistency", poly_field="dist_poly")
    return SplitInputs(gt, results, locsim, surrogate, use_boxes, use_consistency)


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
    """Score ``predictions[split]`` (a results file, list or :class:`~synloc_exp.evaluation.inputs.Results`)
    against ``ground_truth[split]`` (an annotation file, dict or ``GroundTruth``) for every split given, in
    order.

    Every file is read once and keeps its path in every message. Before any metric is computed, each split's
    inputs are validated for exactly what the requested metrics read (:func:`split_inputs`): ``image_id``,
    ``category_id`` and ``score`` (a finite number, not a string or a bool); the position (``position_on_pitch``,
    or keypoint ``position_from_keypoint_index``, with the images' calibration); for box AP and the bbox
    surrogate, ``bbox`` (finite, w, h >= 0). Fields no requested metric reads are not checked (a NaN keypoint
    passes when positions come from ``position_on_pitch`` and the consistency is not computed).
    An empty predictions list is scored (as the devkit scores it) with a warning naming the file.

    Args:
        threshold: the score threshold; None: the best-F1 one at tau 1 on ``threshold_split`` (or, when that
            split has no predictions here, on the first split).
        boxes, bbox_surrogate, consistency: True, False or ``"auto"``. Under "auto" a metric is computed when
            the inputs allow it: boxes on every prediction; two finite keypoints on every prediction and
            ``keypoints_3d`` in the ground truth. When only some predictions carry the field (or the
            keypoints are not finite), "auto" skips the metric with a logged warning and True raises. As in
            COCO's ``loadRes``, a detection's area (which decides COCO's "all"-range ignore flag) is read
            from the field the first result has: when ``results[0]`` has a bbox, every evaluated result
            needs one, whatever ``boxes`` says (the devkit would raise ``KeyError``).
        consistency_splits: the splits the geometric consistency is computed on (None: every split).
    """
    inputs = {
        split: split_inputs(
            split,
            ground_truth[split],
            results,
            position_from_keypoint_index=position_from_keypoint_index,
            boxes=boxes,
            bbox_surrogate=bbox_surrogate,
            consistency=consistency if consistency_splits is None or split in consistency_splits else False,
        )
        for split, results in predictions.items()
    }
    if threshold is None:
        chosen = threshold_split if threshold_split in inputs else next(iter(inputs))
        threshold = float(prepared_statistics(inputs[chosen].locsim, 1.0, None)["score_threshold"])
    out = Evaluation(metrics={}, threshold=float(threshold))
    for split, split_in in inputs.items():
        for tau in taus:
            stats = prepared_statistics(split_in.locsim, float(tau), out.threshold, label=split)
            out.locsim[(split, float(tau))] = stats
            out.metrics.update({f"{split}/{k}{tau_suffix(tau)}": float(stats[k]) for k in REPORTED_KEYS if k in stats})
        if split_in.surrogate is not None:
            for tau in taus:
                stats = prepared_statistics(
                    split_in.surrogate, float(tau), out.threshold, label=f"{split} bbox surrogate"
                )
                out.metrics.update(
                    {f"{split}/bbox_surrogate_{k}{tau_suffix(tau)}": float(stats[k]) for k in REPORTED_KEYS}
                )
        if split_in.boxes:
            area_scale = box_area_scale(split_in.gt, box_area_reference_width)
            stats = evaluate_boxes(split_in.gt, split_in.results, area_scale=area_scale)
            out.metrics.update({f"{split}/{BOX_METRIC_NAMES[k]}": float(v) for k, v in stats.items()})
        if split_in.consistency:
            result = geometric_consistency(
                split_in.gt,
                split_in.results,
                tau=1.0,
                score_threshold=out.threshold,
                position_from_keypoint_index=position_from_keypoint_index,
                bin_width=float(consistency_bin_width),
                near_field=tuple(near_field),
            )
            out.consistency[split] = result
            out.metrics.update({f"{split}/gc_{k}": float(v) for k, v in result.metrics.items()})
    return out
