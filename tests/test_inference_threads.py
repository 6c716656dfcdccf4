"""Detection and localization run at their model's thread count (``detector.num_threads``, ``pose.num_threads``),
as the model trained: the count changes the float arithmetic, so a fixed one gives the same boxes and positions on
any number of cores; a null count leaves torch's own."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from synloc_exp.orchestration import experiment
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.stages import StageCache, StageResult


class _ThreadRecorder:
    """A localizer that records torch's intra-op thread count when each pass runs."""

    seen: dict[str, int] = {}

    def __init__(self, *args, **kwargs) -> None:
        self.stats = self

    def run_detection(self, dataset):
        self.seen["detect"] = torch.get_num_threads()
        return []

    def run_localization(self, dataset, detections):
        self.seen["localize"] = torch.get_num_threads()
        return []

    def detection_summary(self):
        return {}

    def localization_summary(self):
        return {}


@pytest.mark.parametrize("threads", [1, 3, None])
def test_detection_and_localization_run_at_the_models_thread_count(tmp_path: Path, monkeypatch, threads):
    monkeypatch.setattr(experiment, "build_localizer", _ThreadRecorder)
    monkeypatch.setattr(experiment, "open_split", lambda cfg, split, root: None)
    cfg = compose(["+experiment=A1", "scale=smoke", f"detector.num_threads={threads or 'null'}"])
    cfg.pose.num_threads = threads
    cache = StageCache(tmp_path / "stages")
    model = StageResult("train", "k", tmp_path, {"checkpoint": tmp_path / "weights.pt"})
    before = torch.get_num_threads()
    # 3 is not this process' count on the 2-core machines the suite runs on, so a pass left at torch's setting fails.
    expected = threads or before
    detections = experiment.detect_stage(cfg, cache, "val", tmp_path, "f", model)
    experiment.localize_stage(cfg, cache, "val", tmp_path, "f", detections, model)
    assert _ThreadRecorder.seen == {"detect": expected, "localize": expected}
    assert torch.get_num_threads() == before
