"""The B1 arm's sliced detection against SAHI 0.12.8's own code (``make sahi-venv``; run by ``pytest -m sahi`` and
``make test-upstream``).

On the same frames and the same network, ``Localizer.detect_frames`` of ``+experiment=B1`` gives SAHI's
``get_sliced_prediction`` (slices 320 / 0.2, ``perform_standard_pred``, NMS/IOU 0.5 class-agnostic, run through
``tools/sahi/reference.py``'s ``DetectionModel``), and ``sahi_grid`` gives ``sahi.slicing.get_slice_bboxes``.
Without the side venv (``SYNLOC_SAHI_PYTHON``, default ``/tmp/venv-sahi/bin/python``) these skip; the known-answer
test of the comparison itself (:func:`bridge.agreement`) runs in the default suite.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from synloc_exp.tiling import sahi_grid

BRIDGE = Path(__file__).resolve().parents[1] / "tools" / "sahi" / "bridge.py"


def _load_bridge():
    spec = importlib.util.spec_from_file_location("sahi_bridge", BRIDGE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


bridge = _load_bridge()
requires_sahi = pytest.mark.skipif(
    not bridge.sahi_available(), reason=f"no SAHI venv at {bridge.SAHI_PYTHON} (make sahi-venv)"
)

# The project's sizes and the grid's edge cases: smaller than, equal to and one pixel off a multiple of the slice,
# non-square slices and per-axis overlaps, an overlap whose pixels SAHI truncates (int(0.29 * 100) == 28).
GRID_CASES = [
    {"width": 3840, "height": 2160, "slice_size": 1280, "overlap": 0.2},
    {"width": 960, "height": 540, "slice_size": 320, "overlap": 0.2},
    {"width": 1920, "height": 1080, "slice_size": 640, "overlap": 0.2},
    {"width": 100, "height": 80, "slice_size": 160, "overlap": 0.2},
    {"width": 160, "height": 160, "slice_size": 160, "overlap": 0.2},
    {"width": 159, "height": 161, "slice_size": 160, "overlap": 0.2},
    {"width": 3329, "height": 1279, "slice_size": 1280, "overlap": 0.2},
    {"width": 1000, "height": 1000, "slice_size": 100, "overlap": 0.29},
    {"width": 960, "height": 540, "slice_size": [320, 160], "overlap": [0.2, 0.5]},
    {"width": 50, "height": 40, "slice_size": 7, "overlap": 0.9},
]
FRAMES = 3


def frame(rng: np.random.Generator, width: int = 960, height: int = 540) -> np.ndarray:
    """A noisy pitch with 15 person-sized rectangles: texture enough for an untrained network to score unevenly."""
    image = np.clip(rng.normal((50, 140, 60), 20, (height, width, 3)), 0, 255).astype(np.uint8)
    for _ in range(15):
        h = int(rng.integers(20, 120))
        w = max(4, int(h * 0.4))
        x, y = int(rng.integers(0, width - w)), int(rng.integers(0, height - h))
        image[y : y + h, x : x + w] = rng.integers(0, 256, 3)
    return image


def test_agreement_known_answer():
    """One box of SAHI's shifted by 1 px on a 10-px box (IoU 0.82), one 2e-4 off in score, one equal; a frame SAHI
    leaves empty; its boxes past the cap are not counted."""
    ours = [
        (np.array([[0.0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50]]), np.array([0.9, 0.8, 0.7])),
        (np.zeros((0, 4)), np.zeros(0)),
    ]
    theirs = [
        (
            np.array([[0.0, 0, 10, 10], [21, 20, 31, 30], [40, 40, 50, 50], [60, 60, 70, 70]]),
            np.array([0.9, 0.8, 0.7002, 0.6]),
        ),
        (np.zeros((0, 4)), np.zeros(0)),
    ]
    found = bridge.agreement(ours, theirs, cap=3)
    assert (found["matched"], found["sahi_boxes"], found["our_boxes"]) == (1, 3, 3)
    assert found["share_of_sahi"] == pytest.approx(1 / 3) and found["share_of_ours"] == pytest.approx(1 / 3)
    assert found["max_box_diff_px"] == 0 and found["max_score_diff"] == 0
    # Within the thresholds: a 0.01-px shift on a 10-px box (IoU 0.998) and a 5e-5 score difference match.
    close = [(theirs[0][0][:3] + [[0.01, 0, 0.01, 0], [-1, 0, -1, 0], [0, 0, 0, 0]], ours[0][1] + [0, 0, 5e-5])]
    found = bridge.agreement(ours[:1], close)
    assert found["matched"] == 3
    assert found["max_box_diff_px"] == pytest.approx(0.01) and found["max_score_diff"] == pytest.approx(5e-5)


@pytest.mark.upstream
@pytest.mark.sahi
@requires_sahi
def test_get_slice_bboxes_is_sahi_grid(tmp_path):
    windows = bridge.sahi_grids(GRID_CASES, tmp_path)
    for case, theirs in zip(GRID_CASES, windows, strict=True):
        ours = sahi_grid(case["width"], case["height"], case["slice_size"], case["overlap"])
        assert np.array_equal(ours, theirs), case


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    """The arm and SAHI on the same frames and seeded network, SAHI at batch sizes 1 (its default) and the arm's
    detector batch (16: a frame's eight slices go through the network in one forward, as ours)."""
    from synloc_exp.orchestration.config import compose

    rng = np.random.default_rng(0)
    images = [frame(rng) for _ in range(FRAMES)]
    torch.set_flush_denormal(True)
    try:
        arm = bridge.b1_arm(compose(["+experiment=B1", "pipeline.num_workers=0"]), images)
        ours = [arm.localizer.detect_frames([{"image": im, "width": 960, "height": 540}])[0] for im in images]
        warmup = np.ascontiguousarray(images[0][:320, :320])
        job = bridge.write_job(
            tmp_path_factory.mktemp("sahi_job"),
            images,
            warmup,
            arm.net,
            arm.rtmdet_kwargs,
            bridge.sahi_settings(arm.localizer),
            [1, arm.localizer.detector_batch_size],
        )
        sahi = bridge.run_sahi(job, timeout=300)
    finally:
        torch.set_flush_denormal(False)
    return arm, images, ours, sahi


@pytest.mark.upstream
@pytest.mark.sahi
@requires_sahi
def test_settings_are_b1s(compared):
    arm, images, ours, sahi = compared
    t = arm.localizer.tiling
    assert (t.strategy, t.slice_size, t.overlap, t.full_frame_pass) == ("sahi", 320, 0.2, True)
    assert (t.merge_method, t.merge_metric, t.merge_threshold) == ("nms", "iou", 0.5)
    assert sahi.version == "0.12.8"
    windows = sahi_grid(960, 540, 320, 0.2)
    assert len(windows) == 8
    for slices in sahi.slices:
        assert np.array_equal(slices, windows)
    # SAHI runs the eight slices and the whole frame through the network, as the arm does.
    batch = arm.localizer.detector_batch_size
    assert batch >= len(windows)
    assert sahi.inputs_per_frame == {1: len(windows) + 1, batch: len(windows) + 1}


@pytest.mark.upstream
@pytest.mark.sahi
@requires_sahi
def test_sliced_detections_equal_sahis(compared):
    """SAHI wraps the network as trained; the arm runs it with its BatchNorms folded into the convolutions
    (``fuse_conv_bn``, as every localize stage does), which rounds differently (~1e-6 relative), so the boxes agree
    within the match thresholds at SAHI's batch sizes of 16 and of 1 (observed: 1e-2 px, 1e-6 in score); one pair
    may then fall the other way at NMS's threshold or a score tie (``bridge.DIFFERENCES``)."""
    arm, images, ours, sahi = compared
    cap = arm.localizer.tiling.max_detections
    assert all(len(boxes) > 10 for boxes, _ in ours), "the comparison needs detections"
    batched = bridge.agreement(ours, sahi.detections[arm.localizer.detector_batch_size], cap=cap)
    assert batched["share_of_sahi"] >= 0.98 and batched["share_of_ours"] >= 0.98, batched
    assert batched["max_box_diff_px"] < 0.05 and batched["max_score_diff"] < 1e-4, batched
    single = bridge.agreement(ours, sahi.detections[1], cap=cap)
    assert single["share_of_sahi"] >= 0.98 and single["share_of_ours"] >= 0.98, single
