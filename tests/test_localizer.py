"""The localizer: tilings and merging through the real code path, the gt upper bound, ray casting, results."""

from __future__ import annotations

import numpy as np
import pytest

from synloc_exp.boxes import xywh_to_xyxy
from synloc_exp.data import SynLocDataset, load_annotations
from synloc_exp.data.synthetic import generate
from synloc_exp.evaluation import evaluate_boxes, evaluate_locsim
from synloc_exp.geometry import ray_cast_to_ground
from synloc_exp.inference.localizer import Localizer, TilingSettings, bbox_bottom_centre
from synloc_exp.tiling import sahi_grid

WIDTH, HEIGHT, SLICE = 480, 270, 160


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    generate(root, "test", 3, WIDTH, HEIGHT, seed=3, progress=False)
    return SynLocDataset(root, "test")


class OracleLocalizer(Localizer):
    """Stands in for the models: the detector "sees" the ground-truth boxes cut by each crop, the pose
    model returns the true keypoints of the box it is given. Everything else is the real pipeline."""

    def __init__(self, dataset, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.truth = {}
        for i in range(len(dataset)):
            meta = dataset.meta(i)
            boxes = xywh_to_xyxy([a["bbox"] for a in meta["annotations"]])
            keypoints = np.array([a["keypoints"] for a in meta["annotations"]]).reshape(-1, 2, 3)[:, :, :2]
            self.truth[meta["image_id"]] = (boxes, keypoints)
        self.frame_of = {}
        self.detector = object()

    def detect_frames(self, frames):
        self.frame_of = {id(f["image"]): f["image_id"] for f in frames}
        self.crop_origin = {}
        return super().detect_frames(frames)

    def _detect(self, images, score_threshold):
        out = []
        for image in images:
            base = image.base if image.base is not None else image
            image_id = next(v for k, v in self.frame_of.items() if k in (id(image), id(base)))
            # Crops are views of their frame: their offset is where their first byte lies.
            offset = (image.__array_interface__["data"][0] - base.__array_interface__["data"][0]) // 3
            y0, x0 = divmod(offset, base.shape[1])
            boxes, _ = self.truth[image_id]
            local = boxes - [x0, y0, x0, y0]
            h, w = image.shape[:2]
            clipped = np.clip(local, 0, [w, h, w, h])
            inside = ((clipped[:, 2] - clipped[:, 0]) * (clipped[:, 3] - clipped[:, 1])) / np.maximum(
                (local[:, 2] - local[:, 0]) * (local[:, 3] - local[:, 1]), 1e-9
            )
            keep = inside > 0.05
            out.append((clipped[keep].astype(np.float32), (0.5 + 0.5 * inside[keep]).astype(np.float32)))
        return out

    def keypoints(self, frames, boxes):
        if self.position == "bbox_bottom":
            return super().keypoints(frames, boxes)
        out = []
        for frame, b in zip(frames, boxes, strict=True):
            true_boxes, true_kps = self.truth[frame["image_id"]]
            iou = _iou(b, true_boxes)
            best = iou.argmax(1) if len(true_boxes) else np.zeros(len(b), dtype=int)
            out.append((true_kps[best], np.ones((len(b), 2))))
        return out


def _iou(a, b):
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(-1)
    area = lambda x: (x[:, 2] - x[:, 0]) * (x[:, 3] - x[:, 1])  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None] - inter)


def _settings(strategy, **kw):
    return TilingSettings(strategy=strategy, slice_size=SLICE, overlap=0.2, score_threshold=0.0, **kw)


def test_gt_boxes_with_a_perfect_pose_model_score_one(dataset):
    localizer = OracleLocalizer(dataset, _settings("gt"), num_workers=0, progress=False)
    results = localizer.run(dataset)
    assert len(results) == len(dataset.coco["annotations"])
    stats = evaluate_locsim(dataset.coco, results)
    assert stats["map_locsim"] == pytest.approx(1.0)
    assert stats["frame_accuracy"] == pytest.approx(1.0)
    assert localizer.stats.dropped_rays == 0


def test_results_have_the_synloc_results_format(dataset):
    results = OracleLocalizer(dataset, _settings("gt"), num_workers=0, progress=False).run(dataset)
    first = results[0]
    assert set(first) == {"image_id", "category_id", "score", "bbox", "keypoints", "position_on_pitch"}
    assert first["category_id"] == 1 and len(first["bbox"]) == 4 and len(first["keypoints"]) == 6
    gt = {a["id"]: a for a in load_annotations(dataset.ann_file)["annotations"]}
    positions = np.array([a["position_on_pitch"] for a in gt.values()])
    found = np.array([r["position_on_pitch"] for r in results])
    nearest = np.linalg.norm(found[:, None] - positions[None], axis=-1).min(1)
    assert nearest.max() < 0.01


@pytest.mark.parametrize("method,metric", [("greedynmm", "ios"), ("nms", "iou")])
def test_sahi_windows_are_shifted_back_and_merged_into_one_box_per_person(dataset, method, metric):
    settings = _settings("sahi", merge_method=method, merge_metric=metric, full_frame_pass=False)
    localizer = OracleLocalizer(dataset, settings, num_workers=0, progress=False)
    detections = localizer.run_detection(dataset)
    assert localizer.stats.windows == len(dataset) * len(sahi_grid(WIDTH, HEIGHT, SLICE, 0.2))
    for index, found in enumerate(detections):
        truth = xywh_to_xyxy([a["bbox"] for a in dataset.annotations(index)])
        boxes = np.asarray(found["boxes"]).reshape(-1, 4)
        best = _iou(truth, boxes).max(1)
        # Every person is found once (people cut by window edges included), in frame coordinates.
        assert np.median(best) > 0.95
        if method == "greedynmm":
            assert len(boxes) <= len(truth) * 1.2


class NoisyOracleLocalizer(OracleLocalizer):
    """The oracle plus what a real detector also returns at a low threshold: around each true box, a
    low-score box three times its size (a duplicate that NMS at IOU 0.5 removes)."""

    def _detect(self, images, score_threshold):
        out = []
        for boxes, scores in super()._detect(images, score_threshold):
            centre, size = (boxes[:, :2] + boxes[:, 2:]) / 2, boxes[:, 2:] - boxes[:, :2]
            junk = np.concatenate([centre - 1.5 * size, centre + 1.5 * size], axis=1)
            out.append((np.concatenate([boxes, junk]), np.concatenate([scores, np.full(len(junk), 0.06)])))
        return out


def _median_best_iou(dataset, detections):
    best = []
    for index, found in enumerate(detections):
        truth = xywh_to_xyxy([a["bbox"] for a in dataset.annotations(index)])
        best.append(_iou(truth, np.asarray(found["boxes"]).reshape(-1, 4)).max(1))
    return float(np.median(np.concatenate(best)))


def test_default_merge_keeps_true_boxes_among_low_score_duplicates(dataset):
    # The default tiling merge (NMS/IOU, as SAHI below confidence 0.1) leaves each true box as it is;
    # GREEDYNMM/IOS folds the low-score box that contains it into a union three times too large.
    default = NoisyOracleLocalizer(dataset, _settings("sahi", full_frame_pass=False), num_workers=0, progress=False)
    assert _median_best_iou(dataset, default.run_detection(dataset)) > 0.95
    greedy = NoisyOracleLocalizer(
        dataset,
        _settings("sahi", merge_method="greedynmm", merge_metric="ios", full_frame_pass=False),
        num_workers=0,
        progress=False,
    )
    assert _median_best_iou(dataset, greedy.run_detection(dataset)) < 0.5


def test_sahi_without_merging_keeps_the_duplicates(dataset):
    merged = OracleLocalizer(dataset, _settings("sahi", full_frame_pass=False), num_workers=0, progress=False)
    raw = OracleLocalizer(
        dataset, _settings("sahi", merge_method="none", full_frame_pass=False), num_workers=0, progress=False
    )
    assert sum(len(d["boxes"]) for d in raw.run_detection(dataset)) > sum(
        len(d["boxes"]) for d in merged.run_detection(dataset)
    )


def test_baat_runs_the_coarse_pass_and_reports_iterations(dataset):
    localizer = OracleLocalizer(dataset, _settings("baat"), num_workers=0, progress=False)
    results = localizer.run(dataset)
    summary = localizer.stats.detection_summary()
    assert summary["baat_iterations_per_frame"] > 0  # frames where no box crosses a window edge need none
    assert summary["windows_per_frame"] <= len(sahi_grid(WIDTH, HEIGHT, SLICE, 0.2))
    assert evaluate_locsim(dataset.coco, results)["map_locsim"] > 0.9


def test_bbox_bottom_positions_are_the_ray_cast_box_bottom(dataset):
    localizer = OracleLocalizer(dataset, _settings("gt"), position="bbox_bottom", num_workers=0, progress=False)
    results = localizer.run(dataset)
    meta = dataset.meta(0)
    mine = [r for r in results if r["image_id"] == meta["image_id"]]
    boxes = xywh_to_xyxy([r["bbox"] for r in mine])
    expected, valid = ray_cast_to_ground(
        meta["camera_matrix"], meta["undist_poly"], bbox_bottom_centre(boxes), meta["width"], meta["height"]
    )
    assert valid.all()
    np.testing.assert_allclose([r["position_on_pitch"] for r in mine], expected, atol=1e-9)


def test_rays_that_miss_the_pitch_are_dropped_and_counted(dataset):
    meta = dataset.meta(0)
    top_row = np.stack([np.linspace(0, WIDTH - 1, 50), np.zeros(50)], axis=1)
    _, valid = ray_cast_to_ground(meta["camera_matrix"], meta["undist_poly"], top_row, WIDTH, HEIGHT)
    if valid.all():
        pytest.skip("this camera sees the pitch in its whole top row")
    sky = top_row[~valid][0]
    localizer = Localizer(_settings("gt"), num_workers=0, progress=False)
    boxes = np.array([[sky[0] - 2, 0, sky[0] + 2, 1], [0, HEIGHT - 20, 10, HEIGHT - 1]], dtype=np.float64)
    keypoints = np.stack([boxes[:, [0, 1]], np.stack([sky, [5, HEIGHT - 1]])], axis=1)
    results = localizer.frame_results(meta, boxes, np.ones(2), keypoints, np.ones((2, 2)))
    assert len(results) == 1 and localizer.stats.dropped_rays == 1


def test_strategies_other_than_gt_need_a_detector(dataset):
    with pytest.raises(ValueError, match="needs a detector"):
        Localizer(_settings("sahi"), num_workers=0, progress=False).run_detection(dataset)


def test_unknown_strategy_is_rejected():
    with pytest.raises(ValueError, match="tiling.strategy"):
        TilingSettings(strategy="grid")


@pytest.mark.parametrize("strategy", ["full", "sahi", "baat"])
def test_tiny_untrained_models_end_to_end_give_scoreable_results(dataset, strategy):
    import torch

    from synloc_exp.models.rtmdet import RTMDet
    from synloc_exp.models.rtmpose import RTMPose

    torch.manual_seed(0)
    detector = RTMDet(deepen_factor=0.167, widen_factor=0.125, num_classes=1)
    pose = RTMPose(deepen_factor=0.167, widen_factor=0.125, input_size=(32, 64), hidden_dims=32, s=16)
    settings = TilingSettings(
        strategy=strategy, slice_size=SLICE, overlap=0.2, coarse_score=0.0, score_threshold=0.0, max_detections=20
    )
    localizer = Localizer(
        settings, detector=detector, pose=pose, detector_input_size=160, num_workers=0, progress=False
    )
    results = localizer.run(dataset)
    assert localizer.stats.frames == len(dataset)
    assert len(results) + localizer.stats.dropped_rays == localizer.stats.detections
    if results:
        assert all(np.isfinite(r["position_on_pitch"]).all() for r in results)
    stats = evaluate_locsim(dataset.coco, results)
    assert 0.0 <= stats["map_locsim"] <= 1.0
    boxes = evaluate_boxes(dataset.coco, results)
    assert -1.0 <= boxes["AP"] <= 1.0


def test_baat_statistics_are_reported_when_no_window_grew():
    from synloc_exp.inference.localizer import LocalizerStats

    stats = LocalizerStats(frames=2, windows=16, window_area=16 * 100.0, baat_iterations=0, baat_seconds=0.002)
    summary = stats.detection_summary()
    assert summary["baat_iterations_per_frame"] == 0.0 and summary["baat_ms_per_frame"] == 1.0
    assert "baat_iterations_per_frame" not in LocalizerStats(frames=2, windows=2).detection_summary()
