"""COCO evaluation on pycocotools: box AP, and mAP-LocSim as the devkit's ``LocSimCOCOeval`` port.

The devkit runs on xtcocotools, which does not work with numpy 2. Porting it to pycocotools falls into
two traps that give wrong numbers without any error:

1. the release numbers annotations from 0, and pycocotools' ``accumulate`` tests ``dtMatches`` for
   truthiness, so a match to ground-truth id 0 counts as a false positive: ids are renumbered from 1;
2. pycocotools marks unmatched detections with 0 in ``dtMatches`` where xtcocotools uses -1, and the
   devkit's frame accuracy counts ``dtMatches > -1``: here it counts ``dtMatches > 0``.

The LocSim port is the loop-based reference the vectorized :func:`~synloc_exp.evaluation.evaluate_locsim`
is tested against (``backend="pycocotools"``). Crowd and ignored ground truth need nothing of their own:
pycocotools' ``_prepare`` and ``evaluateImg`` treat them as xtcocotools' do (``ignore = iscrowd``, crowds
sorted last and matched again, a detection on an ignored ground truth ignored).
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Mapping, Sequence

import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from synloc_exp.evaluation.inputs import (
    GroundTruth,
    Results,
    annotation_where,
    box_column,
    check_image_ids,
    crowd_column,
    gt_image_ids,
    integer_column,
    load_gt,
    load_results,
    numeric_column,
    result_where,
)
from synloc_exp.evaluation.locsim import (
    AREA_ALL,
    POSITION_PITCH,
    Accumulated,
    detection_positions,
    locsim,
    result_areas,
    summarize,
)

BOX_KEYS = ("AP", "AP50", "AP75", "APs", "APm", "APl", "AR1", "AR10", "AR100", "ARs", "ARm", "ARl")


def _quiet():
    return contextlib.redirect_stdout(io.StringIO())


def _coco(dataset: dict) -> COCO:
    coco = COCO()
    coco.dataset = dataset
    with _quiet():
        coco.createIndex()
    return coco


def _gt_coco(gt: Mapping) -> COCO:
    """pycocotools ground truth with annotation ids renumbered from 1 (trap 1) and ``iscrowd`` present."""
    anns = [dict(a, id=k + 1, iscrowd=a.get("iscrowd", 0)) for k, a in enumerate(gt["annotations"])]
    categories = gt.get("categories") or [{"id": 1, "name": "person"}]
    return _coco({"images": list(gt["images"]), "annotations": anns, "categories": list(categories)})


def _dt_coco(
    gt_coco: COCO, results: Sequence[Mapping], extra: Sequence[dict] | None = None, source: str = "<results>"
) -> COCO:
    """Results as ``loadRes`` makes them (ids from 1, area as COCO sets it), without mutating the input."""
    areas = result_areas(results, results[0] if results else None, source)
    anns = [
        dict(r, id=j + 1, area=float(areas[j]), iscrowd=0, **(extra[j] if extra else {})) for j, r in enumerate(results)
    ]
    return _coco(
        {
            "images": list(gt_coco.dataset["images"]),
            "annotations": anns,
            "categories": list(gt_coco.dataset["categories"]),
        }
    )


class PycocoLocSimEval(COCOeval):
    """The devkit's ``LocSimCOCOeval`` on pycocotools: the IoU matrix replaced by LocSim of ground distances.

    Detections carry their ground position in ``_xy`` (computed beforehand, as the devkit computes it).
    Ground-truth ids must not be 0 (see the module docstring).
    """

    def __init__(self, coco_gt: COCO, coco_dt: COCO, tau: float):
        super().__init__(coco_gt, coco_dt, "bbox")
        self.locsim_tau = tau

    def computeIoU(self, imgId, catId):  # noqa: N802 - pycocotools' name
        p = self.params
        gt, dt = self._gts[imgId, catId], self._dts[imgId, catId]
        if len(gt) == 0 or len(dt) == 0:
            return []
        inds = np.argsort([-d["score"] for d in dt], kind="mergesort")
        dt = [dt[i] for i in inds][: p.maxDets[-1]]
        bev_dt = np.array([d["_xy"] for d in dt])
        bev_gt = np.array([g["position_on_pitch"] for g in gt])
        aa, bb = np.meshgrid(bev_gt[:, 0], bev_dt[:, 0])
        dist2 = (aa - bb) ** 2
        aa, bb = np.meshgrid(bev_gt[:, 1], bev_dt[:, 1])
        dist2 += (aa - bb) ** 2
        return locsim(dist2, self.locsim_tau)

    def frame_accuracy(self, threshold: float) -> float:
        rng = list(AREA_ALL)
        at50 = self.params.iouThrs == 0.5
        ok = bad = 0
        for e in self.evalImgs:
            if e is None or list(e["aRng"]) != rng:
                continue
            matches = (e["dtMatches"][at50] > 0)[0]  # trap 2: pycocotools' "unmatched" is 0
            if (np.array(e["dtScores"])[matches] > threshold).sum() == len(e["gtIds"]):
                ok += 1
            else:
                bad += 1
        return ok / (ok + bad) if ok + bad else float("nan")


def evaluate_locsim_pycocotools(
    gt: Mapping,
    results: Sequence[Mapping],
    *,
    tau: float = 1.0,
    score_threshold: float | None = None,
    position: str = POSITION_PITCH,
    keypoint_index: int | None = None,
    gt_source: str = "<ground truth>",
    results_source: str = "<results>",
) -> dict[str, float]:
    """mAP-LocSim with pycocotools' loops; same keys and numbers as the vectorized evaluator."""
    ids = gt_image_ids(gt, gt_source)
    crowd_column(gt["annotations"], gt_source)
    result_ids = check_image_ids(results, ids, results_source, gt_source)
    integer_column(results, "category_id", results_source, "an integer category id", result_where)
    numeric_column(results, "score", None, results_source, "a finite number", result_where)
    used, image_index = np.unique(result_ids, return_inverse=True)
    entry = {int(i): image for i, image in zip(ids.tolist(), gt["images"], strict=True)}
    xy = detection_positions(
        results,
        None if position == POSITION_PITCH else [entry[int(i)] for i in used],
        image_index=image_index,
        position=position,
        keypoint_index=keypoint_index,
        source=results_source,
        gt_source=gt_source,
    )
    coco_gt = _gt_coco(gt)
    coco_dt = _dt_coco(coco_gt, results, [{"_xy": xy[j]} for j in range(len(results))], results_source)
    ev = PycocoLocSimEval(coco_gt, coco_dt, tau)
    with _quiet():
        ev.evaluate()
        ev.accumulate()
    p = ev.params
    area = p.areaRngLbl.index("all")
    dets = int(np.argmax(p.maxDets))
    acc = Accumulated(
        precision=ev.eval["precision"][:, :, 0, area, dets],
        recall=ev.eval["recall"][:, 0, area, dets],
        scores=ev.eval["scores"][:, :, 0, area, dets],
    )
    stats = summarize(acc, ev.frame_accuracy, score_threshold, iou_thrs=p.iouThrs, rec_thrs=p.recThrs)
    evaluated = [e for e in ev.evalImgs if e is not None and list(e["aRng"]) == list(AREA_ALL)]
    stats["num_gt"] = float(sum(len(e["gtIds"]) for e in evaluated))
    stats["num_detections"] = float(sum(len(e["dtIds"]) for e in evaluated))
    return stats


def check_box_inputs(gt, results) -> tuple[GroundTruth, Results]:
    """Load and validate what box AP reads: every result's ``image_id`` (an image of the ground truth),
    ``category_id``, ``score`` and ``bbox`` (finite, w, h >= 0); every annotation's ``bbox``, ``area`` and
    ``iscrowd`` (0 or 1, missing: 0)."""
    gt, results = load_gt(gt), load_results(results)
    (gt_data, gt_source), (items, source) = gt, results
    check_image_ids(items, gt_image_ids(gt_data, gt_source), source, gt_source)
    integer_column(items, "category_id", source, "an integer category id", result_where)
    numeric_column(items, "score", None, source, "a finite number", result_where)
    box_column(items, source)
    anns = gt_data["annotations"]
    expected = "[x, y, w, h] of 4 finite numbers (box AP needs the ground-truth boxes)"
    numeric_column(anns, "bbox", 4, gt_source, expected, annotation_where)
    numeric_column(anns, "area", None, gt_source, "a finite number (box AP needs the areas)", annotation_where)
    crowd_column(anns, gt_source)
    return gt, results


def box_cocoeval(gt, results, area_scale: float = 1.0) -> COCOeval:
    """pycocotools' box evaluation of ``gt`` and ``results`` (see :func:`evaluate_boxes`) after its per-image
    matching (``evaluate()``: ``evalImgs`` holds every image's matches), before ``accumulate``: the step the
    paired bootstrap re-accumulates from."""
    (gt_data, _), (items, source) = check_box_inputs(gt, results)
    coco_gt = _gt_coco(gt_data)
    coco_dt = _dt_coco(coco_gt, items, source=source)
    ev = COCOeval(coco_gt, coco_dt, "bbox")
    if area_scale != 1.0:
        ev.params.areaRng = [[lo * area_scale, hi * area_scale] for lo, hi in ev.params.areaRng]
    with _quiet():
        ev.evaluate()
    return ev


def evaluate_boxes(gt, results, area_scale: float = 1.0) -> dict[str, float]:
    """The twelve COCO box statistics (pycocotools), keys :data:`BOX_KEYS`, as fractions.

    ``gt``: path, loaded dict or :class:`~synloc_exp.evaluation.inputs.GroundTruth` (ground-truth ``area`` is
    the release's segmentation area); ``results``: path, list of ``{image_id, category_id, bbox, score}`` or
    :class:`~synloc_exp.evaluation.inputs.Results`. ``area_scale`` multiplies COCO's S/M/L area ranges:
    ``(width / 3840) ** 2`` keeps the paper's 4K meaning of small, medium and large on frames of another
    size (at 960 px every athlete is COCO-small otherwise). Only AP/AR_S/M/L depend on it.
    """
    ev = box_cocoeval(gt, results, area_scale)
    with _quiet():
        ev.accumulate()
        ev.summarize()
    return {key: float(value) for key, value in zip(BOX_KEYS, ev.stats, strict=True)}
