"""Known answers through the real ``estimate()``: crop with the real affine, flip test, SimCC decoding and the
inverse affine, with a stub pose network that reads each keypoint off its input.

The frame holds two smooth blobs at known sub-pixel points (keypoint 0 in the red channel, keypoint 1 in the
green). The stub puts each keypoint's SimCC logits at the blob's intensity centroid in the crop it is given,
as a quadratic (a Gaussian log-density) over the bins, so a mirrored crop moves its peak as a real network's
would. The box is 16 x 24 px at the 64 x 96 input's aspect, so the padded crop (x 1.25) is 20 x 30 frame px
and one frame pixel is ``64 / 20 = 3.2`` crop pixels on both axes; tolerances are in crop pixels, divided
by that.

- argmax reads the best bin: at most half a bin (0.25 crop px at split 2) from the centroid;
- expectation reads the mean of a sampled Gaussian (exact to far below 1e-6 bins at these widths);
- both add the centroid's own error (the frame and the crop are uint8), measured under 0.03 crop px, hence
  ``CENTROID_TOL``.

mmpose's flip (bins reversed) puts the mirrored branch one bin, half an input pixel, to the right; the
average then reads a quarter crop pixel to the right with expectation and up to half one with argmax: both
beyond these tolerances.

The same stub feeds ``pipeline.score_mode=detection_x_keypoint``: its logits peak at 0, so the raw-logit
score RTMPose reports is 0 or below, and only a probability keeps the detection scores in [0, 1] and in order.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from synloc_exp.data import SynLocDataset
from synloc_exp.data.synthetic import generate
from synloc_exp.inference.localizer import Localizer, TilingSettings
from synloc_exp.inference.pose import estimate
from synloc_exp.models.simcc import SimCCCodec

INPUT_SIZE = (64, 96)  # (w, h)
SPLIT = 2.0
BOX = np.array([[72.0, 40.0, 88.0, 64.0]])  # xyxy, 16 x 24, centre (80, 52)
CROP_PX_PER_FRAME_PX = INPUT_SIZE[0] / (16 * 1.25)  # == INPUT_SIZE[1] / (24 * 1.25) == 3.2
HALF_BIN = 0.5 / SPLIT  # crop px
CENTROID_TOL = 0.05  # crop px
TOLERANCE = {"argmax": HALF_BIN + CENTROID_TOL, "expectation": CENTROID_TOL}


class CentroidPose(nn.Module):
    """SimCC logits ``-(bin - split * c)^2 / (2 sigma^2)`` with ``c`` the intensity centroid of channel k
    (keypoint k) of each (B, 3, H, W) crop; ``sigma`` in bins."""

    def __init__(self, input_size=INPUT_SIZE, simcc_split_ratio=SPLIT, sigma=4.0):
        super().__init__()
        self.input_size, self.simcc_split_ratio, self.num_keypoints = tuple(input_size), simcc_split_ratio, 2
        self.sigma = sigma
        self.anchor = nn.Parameter(torch.zeros(()))  # estimate() reads the device off the parameters

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        w, h = self.input_size
        bins_x = torch.arange(int(w * self.simcc_split_ratio), dtype=torch.float32)
        bins_y = torch.arange(int(h * self.simcc_split_ratio), dtype=torch.float32)
        out_x, out_y = [], []
        for k in range(self.num_keypoints):
            weight = images[:, k].float()  # (B, H, W)
            total = weight.sum((1, 2))
            u = (weight.sum(1) * torch.arange(w)).sum(-1) / total
            v = (weight.sum(2) * torch.arange(h)).sum(-1) / total
            out_x.append(-((bins_x - u[:, None] * self.simcc_split_ratio) ** 2) / (2 * self.sigma**2))
            out_y.append(-((bins_y - v[:, None] * self.simcc_split_ratio) ** 2) / (2 * self.sigma**2))
        return torch.stack(out_x, 1), torch.stack(out_y, 1)


def blob_frame(points: np.ndarray, size=(160, 120), sigma=1.5) -> np.ndarray:
    """(H, W, 3) uint8, a Gaussian blob of ``sigma`` px at each (x, y) of ``points`` (K <= 3), one channel each."""
    width, height = size
    yy, xx = np.mgrid[0:height, 0:width]
    frame = np.zeros((height, width, 3), np.uint8)
    for k, (x, y) in enumerate(points):
        frame[..., k] = np.round(255 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2)))
    return frame


def random_points(rng, n: int) -> list[np.ndarray]:
    """n draws of two keypoints inside the box, far enough from the crop edge for the blob to lie inside."""
    return [np.stack([80 + rng.uniform(-4, 4, 2), 52 + rng.uniform(-6, 6, 2)], axis=1) for _ in range(n)]


@pytest.mark.parametrize("decode", ["argmax", "expectation"])
@pytest.mark.parametrize("flip_test", [False, True])
def test_a_known_keypoint_comes_back_to_its_frame_pixel(decode, flip_test):
    net = CentroidPose()
    points = random_points(np.random.default_rng(0), 16)
    frames = [blob_frame(p) for p in points]
    found = estimate(net, frames, [BOX] * len(frames), flip_test=flip_test, decode=decode)
    error = np.array([np.abs(f["keypoints"][0] - p) for f, p in zip(found, points, strict=True)])
    assert error.max() < TOLERANCE[decode] / CROP_PX_PER_FRAME_PX


@pytest.mark.parametrize("decode", ["argmax", "expectation"])
def test_mmpose_flip_mode_keeps_mmpose_shift(decode):
    """``flip_mode="mmpose"`` is mmpose's reversed bins: the flip-averaged keypoint lies right of the truth by a
    quarter crop pixel with expectation (the mean of the two branches, one of them a bin off), by 0 to half a
    crop pixel with argmax; y is not mirrored and keeps its tolerance."""
    net = CentroidPose()
    points = random_points(np.random.default_rng(1), 16)
    frames = [blob_frame(p) for p in points]
    found = estimate(net, frames, [BOX] * len(frames), decode=decode, flip_mode="mmpose")
    error = np.array([f["keypoints"][0] - p for f, p in zip(found, points, strict=True)]) * CROP_PX_PER_FRAME_PX
    if decode == "expectation":
        np.testing.assert_allclose(error[..., 0], 0.5 * (SPLIT - 1) / SPLIT, atol=CENTROID_TOL)
    else:
        assert error[..., 0].min() > -CENTROID_TOL and error[..., 0].max() > TOLERANCE["argmax"]
    assert np.abs(error[..., 1]).max() < TOLERANCE[decode]


def test_flip_mode_is_checked():
    with pytest.raises(ValueError, match="flip_mode"):
        estimate(CentroidPose(), [blob_frame(np.zeros((0, 2)))], [BOX], flip_mode="reverse")


def test_keypoint_probabilities_lie_in_0_1_where_raw_scores_do_not():
    found = estimate(CentroidPose(), [blob_frame(p) for p in random_points(np.random.default_rng(2), 4)], [BOX] * 4)
    probabilities = np.concatenate([f["probabilities"] for f in found])
    raw = np.concatenate([f["scores"] for f in found])
    assert ((probabilities > 0) & (probabilities <= 1)).all()
    assert (raw <= 0).all()  # the stub's logits peak at 0: RTMPose's raw score would call every keypoint invalid


def test_probability_is_the_best_bin_under_the_trained_softmax():
    codec = SimCCCodec((4, 4), simcc_split_ratio=1.0, decode_beta=1.0)
    logits_x = torch.log(torch.tensor([[[1.0, 2.0, 1.0, 1e-30]]]))  # softmax: 1/4, 1/2, 1/4, 0
    logits_y = torch.zeros(1, 1, 4)  # uniform: 1/4
    torch.testing.assert_close(codec.probability(logits_x, logits_y), torch.tensor([[0.25]]))
    torch.testing.assert_close(codec.probability(logits_x, logits_x), torch.tensor([[0.5]]))


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    generate(root, "test", 1, 480, 270, seed=3, progress=False)
    return SynLocDataset(root, "test")[0]


def test_detection_x_keypoint_scores_are_probabilities_and_keep_the_detection_order(frame):
    """Three detections of one person, identical crops (equal keypoint confidence), detection scores 0.9, 0.6,
    0.3: the products lie in [0, 1] in the same order. The stub's logits peak at 0, so a raw-logit score (0)
    would zero them all, and a negative one would reverse them."""
    ann = frame["annotations"][0]
    x, y, w, h = ann["bbox"]
    ground = np.asarray(ann["keypoints"], dtype=np.float64).reshape(-1, 3)[1, :2]
    frame = {**frame, "image": blob_frame([ground, ground], size=(frame["width"], frame["height"]))}
    boxes = np.array([[x, y, x + w, y + h]] * 3)
    scores = np.array([0.9, 0.6, 0.3])
    localizer = Localizer(
        TilingSettings(strategy="gt"), pose=CentroidPose(), score_mode="detection_x_keypoint", num_workers=0
    )
    ((keypoints, confidences),) = localizer.keypoints([frame], [boxes])
    assert ((confidences > 0) & (confidences <= 1)).all() and np.ptp(confidences[:, 1]) == 0
    results = localizer.frame_results(frame, boxes, scores, keypoints, confidences)
    assert len(results) == 3
    out = np.array([r["score"] for r in results])
    assert ((out >= 0) & (out <= 1)).all()
    np.testing.assert_allclose(out, scores * confidences[0, 1])
    assert (np.diff(out) < 0).all()


def test_the_flip_mode_reaches_the_pipeline_and_leaves_the_pose_training_key():
    """The flip mode is read by the localizer only: the trained pose models (whose validation keeps mmpose's
    flip) keep their key (the localize stage's holds ``pose.inference``: tests/test_stage_keys.py). A mode
    other than the two is refused before any work."""
    from synloc_exp.orchestration.config import compose
    from synloc_exp.orchestration.models import build_localizer
    from synloc_exp.orchestration.specs import model_spec
    from synloc_exp.orchestration.validation import config_problems

    fingerprints = {"train": "t", "val": "v"}
    base = compose(["+experiment=A1"])
    cfg = compose(["+experiment=A1", "pose.inference.flip_mode=mmpose"])
    assert base.pose.inference.flip_mode == "exact" and build_localizer(base).pose_flip_mode == "exact"
    assert build_localizer(cfg).pose_flip_mode == "mmpose"
    assert model_spec(base, "pose", fingerprints) == model_spec(cfg, "pose", fingerprints)
    problems = config_problems(compose(["+experiment=A1", "pose.inference.flip_mode=reverse"]))
    assert any("'pose.inference.flip_mode'" in p and "'reverse'" in p for p in problems)
