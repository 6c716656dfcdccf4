"""Tests for synloc_exp.tiling: SAHI golden grids and merges, BAAT invariants, coordinate maps."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from synloc_exp.tiling import (
    baat_windows,
    expand_windows,
    merge_detections,
    pairwise_overlap,
    partial_containment,
    sahi_grid,
    shift_boxes,
)

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "sahi"
GRID_CASES = json.loads((FIXTURES / "grids.json").read_text())["cases"]
MERGE_CASES = json.loads((FIXTURES / "merge.json").read_text())["cases"]


def _case_id(case: dict) -> str:
    return f"{case['width']}x{case['height']}-s{case['slice_size']}-o{case['overlap']}"


# --- SAHI grid -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", GRID_CASES, ids=_case_id)
def test_sahi_grid_matches_sahi(case):
    windows = sahi_grid(case["width"], case["height"], case["slice_size"], case["overlap"])
    assert windows.dtype == np.int64
    np.testing.assert_array_equal(windows, np.asarray(case["windows"], dtype=np.int64).reshape(-1, 4))


def test_fixtures_cover_the_project_scales_and_edge_cases():
    keys = {(c["width"], c["height"], str(c["slice_size"]), str(c["overlap"])) for c in GRID_CASES}
    for key in [(3840, 2160, "1280", "0.2"), (960, 540, "320", "0.2"), (480, 270, "160", "0.2")]:
        assert key in keys
    slice_w = [c["slice_size"] if isinstance(c["slice_size"], int) else c["slice_size"][0] for c in GRID_CASES]
    assert any(c["width"] < s for c, s in zip(GRID_CASES, slice_w, strict=True)), "no image smaller than a slice"


def test_sahi_grid_paper_scale():
    expected = [
        [0, 0, 1280, 1280],
        [1024, 0, 2304, 1280],
        [2048, 0, 3328, 1280],
        [2560, 0, 3840, 1280],
        [0, 880, 1280, 2160],
        [1024, 880, 2304, 2160],
        [2048, 880, 3328, 2160],
        [2560, 880, 3840, 2160],
    ]
    np.testing.assert_array_equal(sahi_grid(3840, 2160, 1280, 0.2), expected)


@settings(max_examples=200, deadline=None)
@given(
    width=st.integers(1, 3000),
    height=st.integers(1, 3000),
    slice_w=st.integers(32, 1500),
    slice_h=st.integers(32, 1500),
    ratio=st.floats(0.0, 0.6),
)
def test_sahi_grid_covers_the_image(width, height, slice_w, slice_h, ratio):
    windows = sahi_grid(width, height, (slice_w, slice_h), ratio)
    assert np.all(windows[:, :2] >= 0) and np.all(windows[:, 2] <= width) and np.all(windows[:, 3] <= height)
    np.testing.assert_array_equal(windows[:, 2] - windows[:, 0], min(slice_w, width))
    np.testing.assert_array_equal(windows[:, 3] - windows[:, 1], min(slice_h, height))
    # The grid is a product of one column and one row layout; each must cover its axis without gaps.
    for lo, hi, length in ((windows[:, 0], windows[:, 2], width), (windows[:, 1], windows[:, 3], height)):
        starts, ends = np.unique(lo), np.unique(hi)
        assert starts[0] == 0 and ends[-1] == length
        assert np.all(starts[1:] <= ends[:-1])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"overlap": 1.0}, "overlap"),
        ({"overlap": -0.1}, "overlap"),
        ({"slice_size": 0}, "slice_size"),
        ({"slice_size": (320, 160, 3)}, "slice_size"),
        ({"width": 0}, "width"),
        ({"height": 12.5}, "height"),
    ],
)
def test_sahi_grid_rejects_bad_input(kwargs, match):
    args = {"width": 960, "height": 540, "slice_size": 320, "overlap": 0.2} | kwargs
    with pytest.raises(ValueError, match=match):
        sahi_grid(**args)


# --- BAAT ----------------------------------------------------------------------------------------------


@st.composite
def frames_with_boxes(draw):
    width = draw(st.integers(40, 1200))
    height = draw(st.integers(40, 800))
    slice_size = draw(st.integers(20, 400))
    overlap = draw(st.sampled_from([0.0, 0.1, 0.2, 0.3]))
    n = draw(st.integers(0, 40))
    x1 = draw(st.lists(st.floats(0, width, allow_nan=False), min_size=n, max_size=n))
    y1 = draw(st.lists(st.floats(0, height, allow_nan=False), min_size=n, max_size=n))
    bw = draw(st.lists(st.floats(0, 250, allow_nan=False), min_size=n, max_size=n))
    bh = draw(st.lists(st.floats(0, 250, allow_nan=False), min_size=n, max_size=n))
    boxes = np.stack([x1, y1, np.add(x1, bw), np.add(y1, bh)], axis=1) if n else np.zeros((0, 4))
    boxes = np.clip(boxes, 0.0, [width, height, width, height])
    scores = np.asarray(draw(st.lists(st.floats(0, 1), min_size=n, max_size=n)))
    return width, height, slice_size, overlap, boxes, scores


@settings(max_examples=150, deadline=None)
@given(frame=frames_with_boxes(), delta=st.sampled_from([0.0, 1.5, 5.0]))
def test_baat_invariants(frame, delta):
    width, height, slice_size, overlap, boxes, _ = frame
    grid = sahi_grid(width, height, slice_size, overlap)
    windows, iterations = baat_windows(width, height, boxes, slice_size, overlap, delta=delta)
    assert windows.shape == grid.shape and windows.dtype == np.int64
    assert 0 <= iterations <= 100
    assert not partial_containment(windows, boxes).any(), "a steering box is still partially inside"
    assert np.all(windows[:, :2] >= 0) and np.all(windows[:, 2] <= width) and np.all(windows[:, 3] <= height)
    assert np.all(windows[:, :2] <= grid[:, :2]) and np.all(windows[:, 2:] >= grid[:, 2:]), "a window shrank"


def _paper_rule(window, boxes, width: int, height: int, delta: float, max_iter: int = 100):
    """One window grown by the paper's rule, a box at a time: while some box is cut by the window (intersects
    it without being inside it), take the smallest whole-pixel window holding the current one and every cut
    box grown by ``delta``, clamped to the image."""
    x1, y1, x2, y2 = (float(v) for v in window)
    clipped = np.clip(boxes, 0.0, [width, height, width, height])
    for _ in range(max_iter + 1):
        cut = [
            b
            for b in clipped
            if b[0] < x2
            and b[2] > x1
            and b[1] < y2
            and b[3] > y1
            and (b[0] < x1 or b[1] < y1 or b[2] > x2 or b[3] > y2)
        ]
        if not cut:
            return np.array([x1, y1, x2, y2], dtype=np.int64)
        for b in cut:
            x1, y1 = min(x1, max(0.0, np.floor(b[0] - delta))), min(y1, max(0.0, np.floor(b[1] - delta)))
            x2, y2 = max(x2, min(width, np.ceil(b[2] + delta))), max(y2, min(height, np.ceil(b[3] + delta)))
    return None


@settings(max_examples=150, deadline=None)
@given(frame=frames_with_boxes(), delta=st.sampled_from([0.0, 1.5, 5.0]))
def test_baat_windows_are_the_fixed_point_of_the_paper_rule(frame, delta):
    """Each converged window is the smallest window holding its grid window and every box it cut on the way
    (grown by delta), as the paper's rule iterates: a whole-frame answer or an over-grown window fails."""
    width, height, slice_size, overlap, boxes, _ = frame
    grid = sahi_grid(width, height, slice_size, overlap)
    windows, _ = baat_windows(width, height, boxes, slice_size, overlap, delta=delta)
    for start, window in zip(grid, windows, strict=True):
        expected = _paper_rule(start, boxes, width, height, delta)
        if expected is not None:
            np.testing.assert_array_equal(window, expected)


@settings(max_examples=80, deadline=None)
@given(frame=frames_with_boxes(), delta=st.sampled_from([0.0, 5.0]))
def test_baat_is_idempotent_and_leaves_uncut_windows_alone(frame, delta):
    width, height, slice_size, overlap, boxes, _ = frame
    grid = sahi_grid(width, height, slice_size, overlap)
    windows, _ = baat_windows(width, height, boxes, slice_size, overlap, delta=delta)
    again, rounds = expand_windows(windows, boxes, width, height, delta=delta)
    np.testing.assert_array_equal(again, windows)
    assert rounds == 0
    uncut = ~partial_containment(grid, np.clip(boxes, 0.0, [width, height, width, height])).any(axis=1)
    np.testing.assert_array_equal(windows[uncut], grid[uncut])


@settings(max_examples=60, deadline=None)
@given(frame=frames_with_boxes(), seed=st.integers(0, 2**32 - 1))
def test_baat_is_invariant_to_box_order(frame, seed):
    width, height, slice_size, overlap, boxes, _ = frame
    perm = np.random.default_rng(seed).permutation(len(boxes))
    a = baat_windows(width, height, boxes, slice_size, overlap)
    b = baat_windows(width, height, boxes[perm], slice_size, overlap)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1]


@settings(max_examples=60, deadline=None)
@given(frame=frames_with_boxes(), threshold=st.floats(0, 1), max_iter=st.integers(0, 3))
def test_baat_steer_threshold_and_max_iter(frame, threshold, max_iter):
    width, height, slice_size, overlap, boxes, scores = frame
    steered, it = baat_windows(
        width, height, boxes, slice_size, overlap, scores=scores, steer_threshold=threshold, max_iter=max_iter
    )
    assert it <= max_iter
    filtered, it_filtered = baat_windows(
        width, height, boxes[scores >= threshold], slice_size, overlap, max_iter=max_iter
    )
    np.testing.assert_array_equal(steered, filtered)
    assert it == it_filtered
    grid = sahi_grid(width, height, slice_size, overlap)
    assert np.all(steered[:, :2] <= grid[:, :2]) and np.all(steered[:, 2:] >= grid[:, 2:])


def _printed_update(window: np.ndarray, partial_boxes: np.ndarray, width: int, height: int, delta: float):
    """The equation exactly as printed in the paper: min/max over B(w) only."""
    return np.array(
        [
            max(0, partial_boxes[:, 0].min() - delta),
            max(0, partial_boxes[:, 1].min() - delta),
            min(width, partial_boxes[:, 2].max() + delta),
            min(height, partial_boxes[:, 3].max() + delta),
        ]
    )


def test_baat_avoids_the_printed_equations_shrinking():
    # A box sticking out of the first window's right edge only.
    box = np.array([[300.0, 100.0, 340.0, 150.0]])
    grid = sahi_grid(960, 540, 320, 0.2)
    printed = _printed_update(grid[0], box, 960, 540, 5.0)
    assert printed[0] > grid[0, 0] and printed[1] > grid[0, 1], "the test case must make the printed eq. shrink"
    windows, iterations = baat_windows(960, 540, box, 320, 0.2)
    np.testing.assert_array_equal(windows[0], [0, 0, 345, 320])
    assert iterations == 1
    # The second window [256, 0, 576, 320] already holds the box and is left alone.
    np.testing.assert_array_equal(windows[1:], grid[1:])


def test_baat_chain_needs_several_rounds_and_respects_max_iter(caplog):
    # Each expansion of window 0 reaches the next box of the chain: three rounds.
    chain = np.array([[310, 10, 330, 20], [333, 10, 360, 20], [363, 10, 390, 20]], dtype=float)
    windows, iterations = baat_windows(960, 540, chain, 320, 0.2)
    assert iterations == 3
    np.testing.assert_array_equal(windows[0], [0, 0, 395, 320])
    with caplog.at_level(logging.WARNING, logger="synloc_exp.tiling"):
        capped, capped_iterations = baat_windows(960, 540, chain, 320, 0.2, max_iter=1)
    assert capped_iterations == 1
    np.testing.assert_array_equal(capped[0], [0, 0, 335, 320])
    assert "did not converge" in caplog.text


def test_baat_clamps_to_the_image_and_handles_boxes_outside_it():
    boxes = np.array([[-30.0, 250.0, 20.0, 330.0], [940.0, 500.0, 990.0, 560.0]])
    windows, iterations = baat_windows(960, 540, boxes, 320, 0.2)
    assert np.all(windows[:, :2] >= 0) and np.all(windows[:, 2] <= 960) and np.all(windows[:, 3] <= 540)
    assert not partial_containment(windows, np.clip(boxes, 0.0, [960, 540, 960, 540])).any()
    assert iterations >= 1


def test_baat_without_boxes_is_the_grid():
    windows, iterations = baat_windows(480, 270, np.zeros((0, 4)), 160, 0.2)
    np.testing.assert_array_equal(windows, sahi_grid(480, 270, 160, 0.2))
    assert iterations == 0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"delta": -1.0}, "delta"),
        ({"steer_threshold": 0.5}, "scores"),
        ({"coarse_boxes": np.zeros((3, 3))}, r"\(M, 4\)"),
        ({"coarse_boxes": np.array([[10.0, 10.0, 5.0, 20.0]])}, "x2 >= x1"),
        ({"scores": [0.5, 0.2], "steer_threshold": 0.3}, "2 entries for 1"),
    ],
)
def test_baat_rejects_bad_input(kwargs, match):
    args = {
        "width": 960,
        "height": 540,
        "coarse_boxes": np.array([[1.0, 2.0, 3.0, 4.0]]),
        "slice_size": 320,
        "overlap": 0.2,
    } | kwargs
    with pytest.raises(ValueError, match=match):
        baat_windows(**args)


def test_expand_windows_on_given_windows():
    windows, iterations = expand_windows(
        [[100, 100, 200, 200]], [[190.0, 150.0, 230.5, 160.0]], width=220, height=300, delta=5
    )
    np.testing.assert_array_equal(windows, [[100, 100, 220, 200]])
    assert iterations == 1
    with pytest.raises(ValueError, match="whole pixels"):
        expand_windows([[0.5, 0, 10, 10]], np.zeros((0, 4)), width=20, height=20)


# --- merging -------------------------------------------------------------------------------------------


def _sorted(boxes, scores, labels):
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(scores, dtype=np.float64)
    order = np.lexsort((boxes[:, 3], boxes[:, 2], boxes[:, 1], boxes[:, 0], -scores))
    return boxes[order], scores[order], np.asarray(labels)[order]


@pytest.mark.parametrize(
    "case",
    MERGE_CASES,
    ids=lambda c: f"{c['name']}-{c['method']}-{c['metric']}-{c['threshold']}-{'agn' if c['class_agnostic'] else 'cls'}",
)
def test_merge_matches_sahi(case):
    boxes, scores, keep = merge_detections(
        case["boxes"],
        case["scores"],
        labels=case["labels"],
        method=case["method"],
        metric=case["metric"],
        threshold=case["threshold"],
        class_agnostic=case["class_agnostic"],
    )
    assert np.all(np.diff(scores) <= 0), "outputs must come by score descending"
    got = _sorted(boxes, scores, np.asarray(case["labels"])[keep])
    exp = case["expected"]
    want = _sorted(exp["boxes"], exp["scores"], exp["labels"])
    assert len(got[0]) == len(want[0])
    np.testing.assert_allclose(got[0], want[0], atol=1e-6)
    np.testing.assert_allclose(got[1], want[1], atol=1e-6)
    np.testing.assert_array_equal(got[2], want[2])


def test_merge_hand_made_boundary_split():
    # One athlete cut by a window edge (two halves) plus the full-frame pass's whole box.
    boxes = np.array([[100, 50, 130, 140], [125, 50, 150, 140], [98, 48, 152, 142]], dtype=float)
    scores = np.array([0.6, 0.55, 0.8])
    merged, merged_scores, keep = merge_detections(boxes, scores)
    np.testing.assert_array_equal(merged, [[98, 48, 152, 142]])
    np.testing.assert_array_equal(merged_scores, [0.8])
    np.testing.assert_array_equal(keep, [2])
    # IOU sees little overlap between each half and the whole: nothing merges at 0.5.
    assert len(merge_detections(boxes, scores, metric="iou")[0]) == 2


def test_merge_two_halves_unite():
    halves = np.array([[0, 0, 20, 40], [10, 0, 30, 40]], dtype=float)
    merged, scores, _ = merge_detections(halves, [0.7, 0.6], metric="ios", threshold=0.5)
    np.testing.assert_array_equal(merged, [[0, 0, 30, 40]])
    np.testing.assert_array_equal(scores, [0.7])
    kept, kept_scores, keep = merge_detections(halves, [0.7, 0.6], method="nms", metric="ios", threshold=0.5)
    np.testing.assert_array_equal(kept, halves[:1])
    np.testing.assert_array_equal(keep, [0])
    everything, _, _ = merge_detections(halves, [0.6, 0.7], method="none")
    np.testing.assert_array_equal(everything, halves[::-1])


def test_merge_rechecks_against_the_grown_box():
    # The third box matches the keeper (IOU 0.53) but not the keeper grown by the second (IOU 0.36).
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 19], [0, 0, 19, 10]], dtype=float)
    merged, _, _ = merge_detections(boxes, [0.9, 0.8, 0.7], metric="iou", threshold=0.5)
    np.testing.assert_array_equal(merged, [[0, 0, 10, 19]])


def test_merge_per_class_keeps_classes_apart():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10]], dtype=float)
    assert len(merge_detections(boxes, [0.9, 0.8], labels=[0, 1], class_agnostic=False)[0]) == 2
    assert len(merge_detections(boxes, [0.9, 0.8], labels=[0, 1], class_agnostic=True)[0]) == 1
    with pytest.raises(ValueError, match="labels"):
        merge_detections(boxes, [0.9, 0.8], class_agnostic=False)


@pytest.mark.parametrize(("kwargs", "match"), [({"method": "lsnms"}, "method"), ({"metric": "giou"}, "metric")])
def test_merge_rejects_bad_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        merge_detections(np.zeros((1, 4)), [0.5], **kwargs)


def test_merge_empty():
    boxes, scores, keep = merge_detections(np.zeros((0, 4)), [])
    assert boxes.shape == (0, 4) and scores.shape == (0,) and keep.shape == (0,)


@settings(max_examples=80, deadline=None)
@given(
    data=st.lists(
        st.tuples(st.floats(0, 200), st.floats(0, 200), st.floats(0, 60), st.floats(0, 60), st.floats(0, 1)),
        max_size=30,
    ),
    metric=st.sampled_from(["ios", "iou"]),
    threshold=st.floats(0.05, 0.95),
)
def test_merge_properties(data, metric, threshold):
    arr = np.asarray(data, dtype=np.float64).reshape(-1, 5)
    boxes = np.concatenate([arr[:, :2], arr[:, :2] + arr[:, 2:4]], axis=1)
    scores = arr[:, 4]
    merged, merged_scores, keep = merge_detections(boxes, scores, metric=metric, threshold=threshold)
    assert len(merged) <= len(boxes) and len(np.unique(keep)) == len(keep)
    # A merged box encloses its keeper and carries its keeper's (the highest) score.
    assert np.all(merged[:, :2] <= boxes[keep, :2]) and np.all(merged[:, 2:] >= boxes[keep, 2:])
    np.testing.assert_array_equal(merged_scores, scores[keep])
    kept, kept_scores, nms_keep = merge_detections(boxes, scores, method="nms", metric=metric, threshold=threshold)
    np.testing.assert_array_equal(kept, boxes[nms_keep])
    # No two NMS survivors match each other.
    ov = pairwise_overlap(kept, kept, metric)
    np.fill_diagonal(ov, 0.0)
    assert np.all(ov < threshold)


# --- coordinate maps -----------------------------------------------------------------------------------


def test_shift_boxes_per_window_and_shared():
    boxes = np.array([[1, 2, 3, 4], [5, 6, 7, 8]], dtype=float)
    windows = np.array([[100, 200, 420, 520], [10, 20, 330, 340]])
    np.testing.assert_array_equal(shift_boxes(boxes, windows), [[101, 202, 103, 204], [15, 26, 17, 28]])
    np.testing.assert_array_equal(shift_boxes(boxes, (10, 20)), boxes + [10, 20, 10, 20])
