"""Geometric consistency of two-keypoint predictions (the paper's section 5.2).

For every prediction matched to a ground truth (the metric's greedy matching at LocSim >= 0.5), the
predicted pelvis-to-ground pixel displacement ||p_pelvis - p_ground|| is compared with the reference
displacement: the ground truth's 3D pelvis and its ground point (``keypoints_3d``) projected with the
image's calibration. Both are binned by the camera-to-athlete distance (3D, camera centre to the ground
point, metres) and summarized as per-bin medians.

Reported (the paper's figures for its A1 system are MAE 0.333 px, Pearson 0.8963, bias -1.214 px and a
7-12 m near-field MAE of 24.830 px): ``curve_mae_px``, the mean absolute difference of the two median
curves; ``pearson``, the correlation of predicted and reference displacements over the matched athletes;
``curve_pearson``, the same over the bins' medians; ``bias_px``, the mean signed difference
(predicted - reference) over the athletes; ``near_field_mae_px``, the athletes' mean absolute difference
within ``near_field`` metres. The paper does not say which of the per-athlete or per-bin correlations it
reports; a bias larger than the curve MAE (as in the paper) is only possible per athlete.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from synloc_exp.evaluation.inputs import (
    EvaluationInputError,
    annotation_where,
    images_by_id,
    keypoint_column,
    load_gt,
    load_results,
    result_where,
)
from synloc_exp.evaluation.locsim import match_locsim
from synloc_exp.geometry import camera_position, project_to_image

PELVIS, GROUND = 0, 1


@dataclass(frozen=True)
class GeometricConsistency:
    """Per matched athlete (M,) and per distance bin (B,) arrays, and the summary :attr:`metrics`."""

    distance: np.ndarray  # (M,) camera-to-athlete distance, metres
    predicted: np.ndarray  # (M,) predicted displacement, px
    reference: np.ndarray  # (M,) reference displacement, px
    bin_edges: np.ndarray  # (B + 1,) metres
    bin_count: np.ndarray  # (B,)
    predicted_median: np.ndarray  # (B,) px, NaN for bins below min_count
    reference_median: np.ndarray  # (B,) px, NaN for bins below min_count
    near_field: tuple[float, float]

    @property
    def bin_centres(self) -> np.ndarray:
        return (self.bin_edges[:-1] + self.bin_edges[1:]) / 2

    @property
    def metrics(self) -> dict[str, float]:
        used = np.isfinite(self.predicted_median) & np.isfinite(self.reference_median)
        curve_diff = self.predicted_median[used] - self.reference_median[used]
        diff = self.predicted - self.reference
        lo, hi = self.near_field
        near = (self.distance >= lo) & (self.distance < hi)
        return {
            "curve_mae_px": float(np.abs(curve_diff).mean()) if used.any() else float("nan"),
            "pearson": _pearson(self.predicted, self.reference),
            "curve_pearson": _pearson(self.predicted_median[used], self.reference_median[used]),
            "bias_px": float(diff.mean()) if len(diff) else float("nan"),
            "near_field_mae_px": float(np.abs(diff[near]).mean()) if near.any() else float("nan"),
            "num_matched": float(len(diff)),
            "num_bins": float(used.sum()),
        }


def _pearson(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 2 or np.std(a) == 0 or np.std(b) == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def displacement_curves(
    distance: np.ndarray,
    predicted: np.ndarray,
    reference: np.ndarray,
    *,
    bin_width: float = 1.0,
    min_count: int = 1,
    near_field: tuple[float, float] = (7.0, 12.0),
) -> GeometricConsistency:
    """Bin (M,) displacements by (M,) distances into ``bin_width``-metre bins and take per-bin medians."""
    if bin_width <= 0:
        raise ValueError(f"bin_width must be positive, got {bin_width}")
    distance, predicted, reference = (np.asarray(x, dtype=np.float64) for x in (distance, predicted, reference))
    if len(distance):
        lo = np.floor(distance.min() / bin_width) * bin_width
        n_bins = int(np.floor((distance.max() - lo) / bin_width)) + 1
        edges = lo + bin_width * np.arange(n_bins + 1)
    else:
        edges = np.array([0.0, bin_width])
    which = np.clip(np.searchsorted(edges, distance, side="right") - 1, 0, len(edges) - 2)
    count = np.bincount(which, minlength=len(edges) - 1)
    pred_med = np.full(len(count), np.nan)
    ref_med = np.full(len(count), np.nan)
    for b in np.flatnonzero(count >= max(min_count, 1)):
        pred_med[b] = np.median(predicted[which == b])
        ref_med[b] = np.median(reference[which == b])
    return GeometricConsistency(
        distance, predicted, reference, edges, count, pred_med, ref_med, (float(near_field[0]), float(near_field[1]))
    )


def geometric_consistency(
    gt,
    predictions,
    *,
    tau: float = 1.0,
    locsim_threshold: float = 0.5,
    position_from_keypoint_index: int | None = None,
    score_threshold: float | None = None,
    bin_width: float = 1.0,
    min_count: int = 1,
    near_field: tuple[float, float] = (7.0, 12.0),
) -> GeometricConsistency:
    """Predicted vs. reference pelvis-to-ground displacement of matched predictions, binned by distance.

    ``predictions`` need ``keypoints`` (pelvis, pelvis_ground in pixels) and a position (``position_on_pitch``,
    or ray casting of ``position_from_keypoint_index``) for the matching; ``gt`` needs ``keypoints_3d``.
    ``score_threshold``: keep only matches scoring above it (None: every match of the 100 best per image).
    """
    gt_data, gt_source = load_gt(gt)
    items, source = load_results(predictions)
    result_index, ann_index = match_locsim(
        gt_data,
        items,
        tau=tau,
        locsim_threshold=locsim_threshold,
        position_from_keypoint_index=position_from_keypoint_index,
    )
    if score_threshold is not None:
        keep = np.asarray([items[k]["score"] > score_threshold for k in result_index], dtype=bool)
        result_index, ann_index = result_index[keep], ann_index[keep]
    matched = [items[k] for k in result_index]

    def where(j, item):
        return result_where(int(result_index[j]), item)

    pelvis = keypoint_column(matched, PELVIS, source, where) if matched else np.zeros((0, 2))
    ground = keypoint_column(matched, GROUND, source, where) if matched else np.zeros((0, 2))
    predicted = np.linalg.norm(pelvis - ground, axis=1)
    reference, distance = reference_displacement(gt_data, ann_index, gt_source)
    return displacement_curves(
        distance, predicted, reference, bin_width=bin_width, min_count=min_count, near_field=near_field
    )


def reference_displacement(gt: Mapping, ann_index: np.ndarray, source: str = "<ground truth>"):
    """``(displacement_px (M,), distance_m (M,))`` of annotations ``ann_index``: the projected 3D pelvis and
    ground point's pixel distance, and the camera-to-ground-point distance."""
    images = images_by_id(gt)
    anns = gt["annotations"]
    displacement = np.zeros(len(ann_index))
    distance = np.zeros(len(ann_index))
    by_image: dict[int, list[int]] = {}
    for j, k in enumerate(ann_index):
        by_image.setdefault(anns[k]["image_id"], []).append(j)
    for image_id, rows in by_image.items():
        image = images[image_id]
        points = []
        for j in rows:
            ann = anns[ann_index[j]]
            try:
                kp3d = np.asarray(ann["keypoints_3d"], dtype=np.float64).reshape(-1)
                kp3d = kp3d.reshape(-1, 4 if kp3d.size % 3 else 3)[:, :3]
                if kp3d.shape[0] < 2 or not np.isfinite(kp3d[:2]).all():
                    raise ValueError
            except (KeyError, TypeError, ValueError):
                raise EvaluationInputError(
                    f"{source}: {annotation_where(int(ann_index[j]), ann)}: field 'keypoints_3d': "
                    "expected [[x, y, z, 1], [x, y, 0, 1]] (pelvis, ground point) in metres"
                ) from None
            points.append(kp3d[:2])
        pts = np.concatenate(points)  # (2R, 3): pelvis, ground, pelvis, ground, ...
        uv = project_to_image(image["camera_matrix"], image["dist_poly"], pts, image["width"], image["height"])
        displacement[rows] = np.linalg.norm(uv[0::2] - uv[1::2], axis=1)
        ground = pts[1::2].copy()
        ground[:, 2] = 0.0
        distance[rows] = np.linalg.norm(ground - camera_position(image["camera_matrix"]), axis=1)
    return displacement, distance


def plot_geometric_consistency(result: GeometricConsistency, ax=None, title: str | None = None):
    """Both median curves against distance, the athletes as faint points, the near field shaded.

    Returns the matplotlib Figure (a new one unless ``ax`` is given).
    """
    import matplotlib.pyplot as plt

    if ax is None:
        fig, ax = plt.subplots(figsize=(7, 4.5))
    else:
        fig = ax.figure
    ax.scatter(result.distance, result.reference, s=3, alpha=0.15, color="tab:gray", label="athletes (reference)")
    ax.scatter(result.distance, result.predicted, s=3, alpha=0.15, color="tab:orange", label="athletes (predicted)")
    used = np.isfinite(result.reference_median)
    centres = result.bin_centres[used]
    ax.plot(centres, result.reference_median[used], color="black", lw=2, label="reference (projected 3D GT)")
    ax.plot(centres, result.predicted_median[used], color="tab:red", lw=2, ls="--", label="predicted")
    lo, hi = result.near_field
    ax.axvspan(lo, hi, color="tab:blue", alpha=0.08, label=f"near field {lo:g}-{hi:g} m")
    m = result.metrics
    ax.set(
        xlabel="camera-to-athlete distance (m)",
        ylabel="pelvis-to-ground displacement (px)",
        title=title
        or (
            f"MAE {m['curve_mae_px']:.3f} px, Pearson {m['pearson']:.4f}, "
            f"bias {m['bias_px']:.3f} px, near-field MAE {m['near_field_mae_px']:.3f} px"
        ),
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
