"""Detection scores: every score floor keeps a box at or above it (decoding, BAAT's steering, the coarse pass)."""

from __future__ import annotations

import numpy as np
import torch

from synloc_exp.inference.localizer import Localizer, TilingSettings
from synloc_exp.models.detection import postprocess
from synloc_exp.tiling import baat_windows


def test_decoding_keeps_a_box_exactly_at_the_score_threshold():
    boxes = torch.tensor([[[0.0, 0, 10, 10], [50, 50, 60, 60], [80, 80, 90, 90]]])
    # sigmoid(0) is 0.5 exactly; sigmoid(-1e-6) a few float32 steps under it.
    logits = torch.tensor([[[0.0], [-1e-6], [2.0]]])
    ((kept, scores, _),) = postprocess(logits, boxes, score_threshold=0.5)
    assert kept.tolist() == [[80, 80, 90, 90], [0, 0, 10, 10]]
    assert scores[-1].item() == 0.5


def test_baat_steers_with_a_box_exactly_at_the_steer_threshold():
    # One 100 x 100 window; a box crossing its right edge grows it only if it steers.
    box = np.array([[90.0, 10, 110, 30]])
    grown, _ = baat_windows(200, 100, box, 100, 0.0, delta=0, scores=[0.5], steer_threshold=0.5)
    kept, _ = baat_windows(200, 100, box, 100, 0.0, delta=0, scores=[np.nextafter(0.5, 0)], steer_threshold=0.5)
    assert grown[0].tolist() == [0, 0, 110, 100] and kept[0].tolist() == [0, 0, 100, 100]


class CoarseOnly(Localizer):
    """The detector finds two boxes in the coarse pass (called with ``tiling.coarse_score``), one at ``score``
    and one a float32 step below it, and nothing in the windows."""

    def __init__(self, score: float, **kwargs):
        super().__init__(**kwargs)
        self.score = score

    def _detect(self, images, score_threshold):
        if score_threshold != self.tiling.coarse_score:
            return [(np.zeros((0, 4), np.float32), np.zeros(0, np.float32))] * len(images)
        boxes = np.array([[10.0, 10, 20, 30], [40, 10, 50, 30]], dtype=np.float32)
        scores = np.array([self.score, np.nextafter(np.float32(self.score), np.float32(0))], dtype=np.float32)
        return [(boxes, scores)] * len(images)


def test_the_coarse_pass_keeps_a_box_exactly_at_the_score_threshold():
    tiling = TilingSettings(strategy="baat", slice_size=64, overlap=0.0, score_threshold=0.25, merge_method="none")
    localizer = CoarseOnly(0.25, tiling=tiling, detector=torch.nn.Identity(), num_workers=0, progress=False)
    frame = {"image": np.zeros((64, 64, 3), np.uint8), "width": 64, "height": 64}
    ((boxes, scores),) = localizer.detect_frames([frame])
    assert boxes.tolist() == [[10, 10, 20, 30]] and scores.tolist() == [0.25]
