"""Validation metrics of the pose model on ground-truth boxes: pixel errors, world error, mAP-LocSim."""

from __future__ import annotations

import logging

import numpy as np

from synloc_exp.data.format import KEYPOINT_NAMES
from synloc_exp.evaluation.evaluate import evaluate_locsim
from synloc_exp.geometry import ray_cast_to_ground

log = logging.getLogger(__name__)

GROUND_KEYPOINT = 1


def ground_positions(cache, indices: np.ndarray, ground_uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast (N, 2) frame pixels of crops ``indices`` with each crop's camera -> xy (N, 2), valid (N,)."""
    a = cache.arrays
    row_of_image = {int(image_id): i for i, image_id in enumerate(a["image_id_list"])}
    image_rows = np.array([row_of_image[int(i)] for i in a["image_id"][indices]], dtype=np.int64)
    xy = np.full((len(indices), 2), np.nan)
    valid = np.zeros(len(indices), dtype=bool)
    for row in np.unique(image_rows):
        sel = np.flatnonzero(image_rows == row)
        xy[sel], valid[sel] = ray_cast_to_ground(
            a["image_camera_matrix"][row],
            a["image_undist_poly"][row],
            ground_uv[sel],
            float(a["image_width"][row]),
            float(a["image_height"][row]),
        )
    return xy, valid


def pose_metrics(
    cache, indices: np.ndarray, keypoints: np.ndarray, scores: np.ndarray, with_locsim: bool = True
) -> dict[str, float]:
    """Metrics of predictions on the crops ``indices`` (N,) of a :class:`~synloc_exp.training.pose.data.CropCache`.

    ``keypoints`` (N, K, 2) frame pixels, ``scores`` (N, K). Returns pixel errors of each keypoint
    (``px_err_<name>_median`` / ``_mean``), the world error of the ray-cast ground keypoint in metres
    (``world_err_median`` counts a ray that misses the pitch as infinitely wrong, ``world_err_mean`` is over
    hits, ``ray_miss_rate``), and, when every crop of the split is predicted, mAP-LocSim (tau = 1 and 5)
    of ground-truth boxes with these keypoints, scored by the ground keypoint's confidence.
    """
    a = cache.arrays
    indices = np.asarray(indices, dtype=np.int64)
    gt = a["keypoints"][indices]
    out: dict[str, float] = {}
    for k, name in enumerate(KEYPOINT_NAMES[: keypoints.shape[1]]):
        labelled = gt[:, k, 2] > 0
        err = np.linalg.norm(keypoints[labelled, k] - gt[labelled, k, :2], axis=-1)
        if len(err):
            out[f"px_err_{name}_median"] = float(np.median(err))
            out[f"px_err_{name}_mean"] = float(err.mean())
    xy, valid = ground_positions(cache, indices, keypoints[:, GROUND_KEYPOINT])
    world = np.linalg.norm(xy - a["position_on_pitch"][indices], axis=-1)
    world[~valid] = np.inf
    if len(world):
        out["world_err_median"] = float(np.median(world))
        out["world_err_mean"] = float(world[valid].mean()) if valid.any() else float("inf")
        out["ray_miss_rate"] = float(1 - valid.mean())
    if with_locsim and len(np.unique(indices)) == len(cache):
        out.update(locsim_metrics(cache, indices, keypoints, scores))
    return out


def locsim_metrics(cache, indices: np.ndarray, keypoints: np.ndarray, scores: np.ndarray) -> dict[str, float]:
    """mAP-LocSim at tau 1 and 5 of ground-truth boxes + predicted keypoints (devkit keypoint mode)."""
    a = cache.arrays
    flat = np.concatenate([keypoints, np.ones(keypoints.shape[:2] + (1,))], axis=-1).reshape(len(indices), -1)
    results = [
        {
            "image_id": int(a["image_id"][i]),
            "category_id": 1,
            "score": float(s),
            "bbox": a["bbox"][i].tolist(),
            "keypoints": kp.tolist(),
        }
        for i, s, kp in zip(indices, scores[:, GROUND_KEYPOINT], flat, strict=True)
    ]
    gt = cache.coco()
    out = {}
    for tau in (1.0, 5.0):
        stats = evaluate_locsim(gt, results, tau=tau, position_from_keypoint_index=GROUND_KEYPOINT)
        out[f"map_locsim_tau{tau:g}"] = float(stats["map_locsim"])
    return out
