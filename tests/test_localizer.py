"""The localizer: tilings and merging through the real code path, the gt upper bound, ray casting, results."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from synloc_exp.boxes import PAD_VALUE, xywh_to_xyxy
from synloc_exp.data import SynLocDataset, load_annotations
from synloc_exp.data.synthetic import generate
from synloc_exp.evaluation import evaluate_locsim
from synloc_exp.geometry import ray_cast_to_ground
from synloc_exp.inference.localizer import Localizer, TilingSettings, bbox_bottom_centre
from synloc_exp.models.rtmdet import DetectorOutput, RTMDet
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

    def detect_frames(self, frames, *args, **kwargs):
        self.frame_of = {id(f["image"]): f["image_id"] for f in frames}
        self.crop_origin = {}
        return super().detect_frames(frames, *args, **kwargs)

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


def test_baat_statistics_are_reported_when_no_window_grew():
    from synloc_exp.inference.localizer import LocalizerStats

    stats = LocalizerStats(frames=2, windows=16, window_area=16 * 100.0, baat_iterations=0, baat_seconds=0.002)
    summary = stats.detection_summary()
    assert summary["baat_iterations_per_frame"] == 0.0 and summary["baat_ms_per_frame"] == 1.0
    assert "baat_iterations_per_frame" not in LocalizerStats(frames=2, windows=2).detection_summary()


# -- known answer: a drawn frame, a detector that sees its letterboxed input, a pose model that sees its crop --

KA_WIDTH, KA_HEIGHT, KA_INPUT = 480, 270, 320
BACKGROUND, PERSON, MID = 20, 250, 135  # the letterbox pads with 114, below MID: padding is never a person
PERSON_W, PERSON_H = 10, 24  # frame pixels; both under the SAHI overlap (0.2 * 160 = 32), so every person
# lies whole in some window
LENS = 0.6  # equidistant lens r = LENS * angle (normalized by the width): distort and undistort are exact


def _ka_camera() -> np.ndarray:
    """[R | t] with det R = -1 (the release's Blender convention): 10 m high, 30 m behind the pitch centre,
    tilted 35 degrees below the horizon."""
    tilt = np.deg2rad(125.0)
    rotation = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(tilt), -np.sin(tilt)], [0.0, np.sin(tilt), np.cos(tilt)]])
    position = np.array([0.0, -30.0, 10.0])
    return -np.hstack([rotation, (-rotation @ position)[:, None]])


def _pixel_to_ground(camera: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, 2) pixels -> (N, 2) pitch points, written from the camera model alone (not geometry.py's homography):
    the pixel's viewing angle under the equidistant lens, the ray through the camera centre, its Z = 0 hit."""
    n = (uv - [(KA_WIDTH - 1) / 2, (KA_HEIGHT - 1) / 2]) / KA_WIDTH
    r = np.linalg.norm(n, axis=1, keepdims=True)
    pinhole = n * np.tan(r / LENS) / np.maximum(r, 1e-12)
    rotation, t = camera[:, :3], camera[:, 3]
    centre = -np.linalg.solve(rotation, t)
    rays = np.linalg.solve(rotation, np.concatenate([pinhole, np.ones((len(n), 1))], axis=1).T).T
    hit = centre - rays * (centre[2] / rays[:, 2:3])
    return hit[:, :2]


def _metres_per_pixel(camera: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N,) the largest ground displacement per pixel of image displacement at each pixel (the spectral norm
    of the pixel -> ground Jacobian, by central differences of :func:`_pixel_to_ground`)."""
    step = 1e-3
    columns = [
        (_pixel_to_ground(camera, uv + d) - _pixel_to_ground(camera, uv - d)) / (2 * step)
        for d in ([step, 0.0], [0.0, step])
    ]
    jacobian = np.stack(columns, axis=2)  # (N, 2 ground, 2 pixel)
    return np.linalg.norm(jacobian, ord=2, axis=(1, 2))


def _drawn_scene():
    """A 480 x 270 frame of PERSON-bright rectangles on a dark background, away from the frame's edges and each
    other; rectangle ``[c1, r1, c2, r2]`` fills columns c1..c2 and rows r1..r2.

    Returns the frame dict the localizer reads and the truth: boxes (N, 4) xyxy in pixel-edge coordinates
    (``[c1, r1, c2 + 1, r2 + 1]``), ground keypoints (N, 2) (the bottom centre ``((c1 + c2) / 2, r2 + 0.5)``
    in the pixel-centre coordinates of the camera model) and their pitch positions (N, 2)."""
    camera = _ka_camera()
    # Left columns and top rows: people at window corners, edges and centres of the 160-px SAHI grid.
    corners = [
        (30, 30),
        (150, 40),
        (300, 25),
        (420, 60),
        (60, 120),
        (140, 130),
        (235, 110),
        (330, 140),
        (440, 150),
        (20, 200),
        (120, 230),
        (215, 205),
        (310, 225),
        (400, 215),
    ]
    image = np.full((KA_HEIGHT, KA_WIDTH, 3), BACKGROUND, dtype=np.uint8)
    boxes, ground = [], []
    for c1, r1 in corners:
        c2, r2 = c1 + PERSON_W - 1, r1 + PERSON_H - 1
        image[r1 : r2 + 1, c1 : c2 + 1] = PERSON
        boxes.append([c1, r1, c2 + 1, r2 + 1])
        ground.append([(c1 + c2) / 2, r2 + 0.5])
    boxes, ground = np.array(boxes, dtype=np.float64), np.array(ground)
    frame = {
        "image": image,
        "image_id": 1,
        "width": KA_WIDTH,
        "height": KA_HEIGHT,
        "camera_matrix": camera,
        "dist_poly": [0.0] * 7 + [LENS, 0.0],
        "undist_poly": [0.0] * 7 + [1 / LENS, 0.0],
        "annotations": [],
    }
    return frame, boxes, ground, _pixel_to_ground(camera, ground)


def _blobs(gray: np.ndarray) -> list[tuple[slice, slice]]:
    """(H, W) intensities -> the bounding slices of the connected regions brighter than MID."""
    from scipy import ndimage

    labels, _ = ndimage.label(gray > MID)
    return [s for s in ndimage.find_objects(labels) if s is not None]


class BlobDetector(RTMDet):
    """A detector that sees only its (letterboxed) input: one box per bright region, in input pixels, scored
    0.98, or 0.02 (below the tiling's score threshold) when the region touches the edge of the image inside
    the letterbox, where a window cut the person. A wrong letterbox or a wrong inverse gives wrong boxes."""

    SLOTS = 64

    def __init__(self):
        super().__init__(deepen_factor=0.167, widen_factor=0.125, num_classes=1)

    def forward(self, images):
        batch = images.shape[0]
        logits = torch.full((batch, self.SLOTS, 1), -20.0)
        boxes = torch.zeros((batch, self.SLOTS, 4))
        for b, image in enumerate(images.permute(0, 2, 3, 1).cpu().numpy()):
            content = (image != PAD_VALUE).any(-1)
            height, width = content.any(1).sum(), content.any(0).sum()  # the image sits at the top left
            for k, (rows, cols) in enumerate(_blobs(image.mean(-1))):
                cut = cols.start == 0 or rows.start == 0 or cols.stop >= width or rows.stop >= height
                logits[b, k, 0] = -4.0 if cut else 4.0
                boxes[b, k] = torch.tensor([cols.start, rows.start, cols.stop, rows.stop], dtype=torch.float32)
        return DetectorOutput(logits, boxes, torch.zeros((self.SLOTS, 2)), torch.ones(self.SLOTS))


class BlobPose(torch.nn.Module):
    """A pose network that sees only its crop: the bright region nearest the crop's centre, its centre
    (pelvis) and bottom centre (pelvis_ground) in crop pixels, each as a one-bin peak (logit 1) of the SimCC
    axes (bins ``round(coordinate * split)``)."""

    input_size = (32, 64)
    simcc_split_ratio = 2.0
    num_keypoints = 2

    def __init__(self):
        super().__init__()
        self.anchor = torch.nn.Parameter(torch.zeros(1))

    def forward(self, images):
        w, h = self.input_size
        split = self.simcc_split_ratio
        logits_x = torch.zeros((len(images), 2, int(w * split)))
        logits_y = torch.zeros((len(images), 2, int(h * split)))
        for i, image in enumerate(images.mean(1).cpu().numpy()):

            def distance(blob):
                rows, cols = blob
                return abs((cols.start + cols.stop - 1) / 2 - (w - 1) / 2) + abs(
                    (rows.start + rows.stop - 1) / 2 - (h - 1) / 2
                )

            blobs = _blobs(image)
            if not blobs:  # a crop that missed its person: confidence 0
                continue
            rows, cols = min(blobs, key=distance)
            x = (cols.start + cols.stop - 1) / 2
            for k, y in enumerate(((rows.start + rows.stop - 1) / 2, rows.stop - 0.5)):
                logits_x[i, k, round(x * split)] = 1.0
                logits_y[i, k, round(y * split)] = 1.0
        return logits_x, logits_y


@pytest.mark.parametrize("strategy", ["full", "sahi", "baat"])
def test_drawn_people_are_each_found_once_at_their_known_positions(strategy):
    from scipy.optimize import linear_sum_assignment

    frame, true_boxes, true_ground, true_xy = _drawn_scene()
    settings = TilingSettings(strategy=strategy, slice_size=SLICE, overlap=0.2)
    localizer = Localizer(
        settings, detector=BlobDetector(), pose=BlobPose(), detector_input_size=KA_INPUT, num_workers=0, progress=False
    )
    results = localizer.run([frame])

    # Boxes: thresholding at the middle intensity puts each edge within half a pixel of the resized input (area
    # or linear resampling), so within 0.5 / scale frame pixels, scale the smallest letterbox factor in use (the
    # whole frame's 320 / 480; windows are enlarged); 0.05 for the uint8 rounding of the edge pixel.
    box_tol = 0.55 * KA_WIDTH / KA_INPUT
    # Keypoints, in crop pixels: half a pixel for the thresholded edge, a quarter for the SimCC bin (split 2),
    # half a pixel more for the mirrored branch when the flip test averages it in; times frame pixels per crop
    # pixel (the crop spans the box padded by 1.25 at the net's aspect).
    crop_scale = (PERSON_H + 2 * box_tol) * 1.25 / BlobPose.input_size[1]  # the boxes are narrower than 1:2
    pixel_tol = (0.5 + 0.25 + 0.5) * crop_scale
    position_tol = np.sqrt(2) * pixel_tol * _metres_per_pixel(frame["camera_matrix"], true_ground)

    assert len(results) == len(true_boxes), f"{len(results)} results for {len(true_boxes)} people"
    found_xy = np.array([r["position_on_pitch"] for r in results])
    cost = np.linalg.norm(found_xy[:, None] - true_xy[None], axis=-1)
    rows, cols = linear_sum_assignment(cost)
    boxes = xywh_to_xyxy([results[r]["bbox"] for r in rows])
    ground = np.array([results[r]["keypoints"][3:5] for r in rows])
    np.testing.assert_array_less(np.abs(boxes - true_boxes[cols]), box_tol)
    np.testing.assert_array_less(np.abs(ground - true_ground[cols]), pixel_tol)
    np.testing.assert_array_less(cost[rows, cols], position_tol[cols])
    assert localizer.stats.dropped_rays == 0
