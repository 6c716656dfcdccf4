"""mAP-LocSim as the SynLoc devkit computes it, written from its source for tests that need an answer computed
apart from ``synloc_exp.evaluation``: ``sskit.coco.LocSimCOCOeval`` / ``BBoxLocSimCOCOeval`` are COCO's box
evaluation with the IoU replaced by LocSim, ``exp(log(0.05) d^2 / tau^2)`` of the pitch distance (devkit
sskit 0.6.0). That module needs xtcocotools, which the project does not install; pycocotools' COCOeval is the
same box evaluation. tests/test_locsim_reference.py checks this against the devkit's golden fixtures."""

from __future__ import annotations

import contextlib
import copy
import io

import numpy as np


def _positions(dt: list[dict], images: dict, image_id: int, surrogate: bool) -> np.ndarray:
    if not surrogate:
        return np.array([d["position_on_pitch"] for d in dt], dtype=np.float64)
    import torch
    from sskit import image_to_ground

    image = images[image_id]
    w, h = np.float32(image["width"]), np.float32(image["height"])
    # The devkit's BBoxLocSimCOCOeval: the box's bottom centre, normalized in float32, cast by sskit.
    bottom = np.array([(x + bw / 2, y + bh) for x, y, bw, bh in (d["bbox"] for d in dt)])
    normalized = ((bottom - ((w - 1) / 2, (h - 1) / 2)) / w).astype(np.float32)
    ground = image_to_ground(image["camera_matrix"], image["undist_poly"], torch.as_tensor(normalized))
    return ground[:, :2].numpy().astype(np.float64)


def devkit_map_locsim(gt: dict, results: list[dict], tau: float = 1.0, surrogate: bool = False) -> float:
    """The devkit's mAP-LocSim (its ``stats[0]``: AP over LocSim 0.50:0.95, all areas, 100 detections) of
    ``results`` on ``gt`` (release form), from ``position_on_pitch`` or, with ``surrogate``, the box bottom."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    data = copy.deepcopy(gt)
    for k, ann in enumerate(data["annotations"]):
        if ann.get("keypoints") and isinstance(ann["keypoints"][0], list):
            ann["keypoints"] = [v for point in ann["keypoints"] for v in point]
        ann.setdefault("iscrowd", 0)
        # pycocotools marks "unmatched" with id 0 (xtcocotools with -1): the release's ids count from 0.
        ann["id"] = k + 1
    results = copy.deepcopy(results)
    if results and "bbox" not in results[0] and "keypoints" not in results[0]:
        for j, r in enumerate(results):  # loadRes gives ids and areas to box and keypoint results only
            r["id"], r["area"] = j + 1, 0.0
    images = {image["id"]: image for image in data["images"]}

    class LocSimEval(COCOeval):
        def computeIoU(self, image_id, category_id):  # noqa: N802 - COCOeval's name
            gts, dts = self._gts[image_id, category_id], self._dts[image_id, category_id]
            if not gts or not dts:
                return []
            dts = sorted(dts, key=lambda d: -d["score"])[: self.params.maxDets[-1]]
            found = _positions(dts, images, image_id, surrogate)
            truth = np.array([g["position_on_pitch"] for g in gts], dtype=np.float64)
            dist2 = ((found[:, None, :] - truth[None, :, :]) ** 2).sum(-1)
            return np.exp(np.log(0.05) * dist2 / tau**2)

    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = COCO()
        coco_gt.dataset = data
        coco_gt.createIndex()
        if not results:
            return 0.0
        evaluation = LocSimEval(coco_gt, coco_gt.loadRes(results), "bbox")
        evaluation.evaluate()
        evaluation.accumulate()
        evaluation.summarize()
    return float(evaluation.stats[0])
