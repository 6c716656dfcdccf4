"""One pixel scale end to end: frames at half the annotation files' size (the full-HD download beside the 4K
files) lay the configured windows scaled, and every figure comes out in the annotation files' pixels.

The construction: the same synthetic scenes written once with frames at the annotated size and once with the
frames area-downsampled 2x beside byte-identical annotation files. Whatever the code does to the half-size
frames, its results must be those of the full-size layout with the boxes scaled by 2, exactly where only the
annotations are read (ground-truth boxes, boxes given in frame pixels), and the windows exactly half the
full-size grid (BAAT's within the one pixel of its outward rounding).
"""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from synloc_exp.data.dataset import SynLocDataset
from synloc_exp.data.format import annotation_path, image_dir
from synloc_exp.data.synthetic import generate
from synloc_exp.evaluation import evaluate
from synloc_exp.inference.localizer import Localizer, TilingSettings
from synloc_exp.tiling import baat_windows, sahi_grid

WIDTH, HEIGHT, FRAMES = 480, 270, 4


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    """``(full_root, half_root)``: one split ``test``, the same annotation file, frames at 1x and 0.5x."""
    full = tmp_path_factory.mktemp("full")
    generate(full, "test", FRAMES, WIDTH, HEIGHT, seed=3, progress=False)
    half = tmp_path_factory.mktemp("half")
    annotation_path(half, "test").parent.mkdir(parents=True)
    shutil.copyfile(annotation_path(full, "test"), annotation_path(half, "test"))
    image_dir(half, "test").mkdir()
    for path in sorted(image_dir(full, "test").iterdir()):
        small = cv2.resize(cv2.imread(str(path)), (WIDTH // 2, HEIGHT // 2), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(image_dir(half, "test") / path.name), small)
    return full, half


def _datasets(layouts):
    full, half = layouts
    return SynLocDataset(full, "test"), SynLocDataset(half, "test", scale=0.5)


def test_settings_follow_the_scale():
    tiling = TilingSettings(strategy="baat", slice_size=1280, overlap=0.2, delta=5.0)
    hd = tiling.at_scale(0.5)
    assert (hd.slice_size, hd.delta, hd.overlap, hd.coarse_score) == (640, 2.5, 0.2, tiling.coarse_score)
    assert tiling.at_scale(1.0) is tiling
    with pytest.raises(ValueError, match=r"slice_size=1281.*scale 0.3 is 384.3 frame pixels.*whole"):
        TilingSettings(slice_size=1281).at_scale(0.3)


def test_the_paper_grid_is_eight_windows_on_either_download():
    # 1280 / 0.2 at 4K: 4 x 2 windows. Unscaled on 1920x1080 frames it would be 2 (the finding).
    tiling = TilingSettings(strategy="sahi", slice_size=1280, overlap=0.2)
    four_k = sahi_grid(3840, 2160, tiling.slice_size, tiling.overlap)
    hd = tiling.at_scale(0.5)
    full_hd = sahi_grid(1920, 1080, hd.slice_size, hd.overlap)
    assert len(four_k) == len(full_hd) == 8
    np.testing.assert_array_equal(full_hd * 2, four_k)
    assert len(sahi_grid(1920, 1080, 1280, 0.2)) == 2


def test_baat_windows_scale_within_their_rounding():
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, 0], [3600, 2000], size=(40, 2))
    boxes = np.concatenate([xy, xy + rng.uniform([20, 60], [120, 300], size=(40, 2))], axis=1)
    tiling = TilingSettings(strategy="baat", slice_size=1280, overlap=0.2, delta=5.0)
    hd = tiling.at_scale(0.5)
    four_k, rounds = baat_windows(3840, 2160, boxes, tiling.slice_size, tiling.overlap, delta=tiling.delta)
    full_hd, rounds_hd = baat_windows(1920, 1080, boxes / 2, hd.slice_size, hd.overlap, delta=hd.delta)
    assert rounds > 0 and rounds_hd == rounds
    # Each window is rounded outwards to whole frame pixels: at half scale that is at most one 4K pixel
    # off either way, plus one for the rounding of the 4K window itself.
    assert np.abs(full_hd * 2 - four_k).max() <= 2


def test_localizer_lays_the_scaled_grid_on_half_frames(layouts):
    full, half = _datasets(layouts)
    tiling = TilingSettings(strategy="sahi", slice_size=160, overlap=0.2)
    assert half.scale == 0.5 and half.meta(0)["width"] == WIDTH // 2
    windows_full = Localizer(tiling)._windows(tiling.at_scale(1.0), full.meta(0), None)
    windows_half = Localizer(tiling)._windows(tiling.at_scale(0.5), half.meta(0), None)
    np.testing.assert_array_equal(windows_half * 2, windows_full)
    assert len(windows_full) == 8


def _metrics(root, results):
    return evaluate(
        {"test": annotation_path(root, "test")},
        {"test": results},
        threshold=0.3,
        boxes=True,
        box_area_reference_width=3840,
        bbox_surrogate=True,
        consistency=True,
    ).metrics


def test_ground_truth_boxes_give_the_same_results_at_either_scale(layouts):
    full, half = _datasets(layouts)
    localizer = Localizer(TilingSettings(strategy="gt"), position="bbox_bottom", num_workers=0, progress=False)
    results_full = localizer.run(full)
    results_half = localizer.run(half)
    assert len(results_full) == len(full.coco["annotations"]) > 0
    # Boxes and keypoints in the annotation files' pixels: halved by the dataset, doubled back (exact in floats).
    assert results_half == results_full
    metrics = _metrics(layouts[0], results_full)
    assert metrics["test/box_AP"] == pytest.approx(1.0)
    other = _metrics(layouts[1], results_half)
    assert metrics.keys() == other.keys()
    np.testing.assert_array_equal([metrics[k] for k in metrics], [other[k] for k in metrics])  # NaN == NaN here


def test_detections_on_half_frames_score_as_the_same_boxes_doubled(layouts):
    full, half = _datasets(layouts)
    rng = np.random.default_rng(7)
    detections_half, detections_full = [], []
    for index in range(len(half)):
        xywh = np.array([a["bbox"] for a in half.annotations(index)], dtype=np.float64).reshape(-1, 4)
        # Imperfect detections in half-frame pixels: shifted and resized by a fifth of the box.
        xywh[:, :2] += rng.normal(0.0, 0.2, size=(len(xywh), 2)) * xywh[:, 2:]
        xywh[:, 2:] *= rng.uniform(0.8, 1.25, size=(len(xywh), 2))
        boxes = np.concatenate([xywh[:, :2], xywh[:, :2] + xywh[:, 2:]], axis=1)
        scores = rng.uniform(0.2, 1.0, size=len(boxes))
        image_id = half.meta(index)["image_id"]
        detections_half.append({"image_id": image_id, "boxes": boxes.tolist(), "scores": scores.tolist()})
        detections_full.append({"image_id": image_id, "boxes": (boxes * 2).tolist(), "scores": scores.tolist()})
    localizer = Localizer(TilingSettings(strategy="full"), position="bbox_bottom", num_workers=0, progress=False)
    results_half = localizer.run_localization(half, detections_half)
    results_full = localizer.run_localization(full, detections_full)
    metrics_half, metrics_full = _metrics(layouts[1], results_half), _metrics(layouts[0], results_full)
    assert 0.05 < metrics_full["test/box_AP"] < 0.95, "the jitter must leave box AP informative"
    for key in ("test/box_AP", "test/box_AP_S", "test/bbox_surrogate_map_locsim", "test/gc_curve_mae_px"):
        assert metrics_half[key] == pytest.approx(metrics_full[key], abs=1e-12), key


def test_a_grid_the_frames_cannot_hold_fails_before_the_first_frame(layouts):
    _, half = _datasets(layouts)
    localizer = Localizer(TilingSettings(strategy="sahi", slice_size=161), num_workers=0, progress=False)
    with pytest.raises(ValueError, match=r"slice_size=161.*scale 0.5"):
        localizer.run_detection(half)
