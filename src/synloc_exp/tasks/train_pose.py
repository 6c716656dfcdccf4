"""``task=train_pose``: train the two-keypoint RTMPose on ground-truth person crops, then test it."""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig

from synloc_exp.orchestration.models import evaluate_model, train_model

log = logging.getLogger(__name__)


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    out_dir = Path(cfg.task.get("out_dir") or cfg.paths.output_dir)
    checkpoint = train_model(cfg, "pose", out_dir, tracker)
    log.info("pose checkpoint: %s", checkpoint)
    tracker.set_tags({"pose_checkpoint": str(checkpoint)})
    metrics: dict[str, float] = {}
    for split in cfg.task.evaluate_splits or []:
        metrics.update(evaluate_model(cfg, "pose", checkpoint, split))
    for key, value in sorted(metrics.items()):
        log.info("%s = %.4g", key, value)
    return metrics
