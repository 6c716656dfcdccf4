"""``task=train_detector``: train the person detector on its domain (SAHI crops or whole frames), then test it."""

from __future__ import annotations

import logging
import time
from pathlib import Path

from omegaconf import DictConfig

from synloc_exp.orchestration.models import evaluate_model, train_model

log = logging.getLogger(__name__)


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    out_dir = Path(cfg.task.get("out_dir") or cfg.paths.output_dir)
    t0 = time.perf_counter()
    checkpoint = train_model(cfg, "detector", out_dir, tracker)
    metrics: dict[str, float] = {"detector/train_stage_s": time.perf_counter() - t0}
    log.info("detector checkpoint: %s", checkpoint)
    tracker.set_tags({"detector_checkpoint": str(checkpoint)})
    domains = cfg.task.get("evaluate_domains") or [cfg.detector.train_domain]
    for split in cfg.task.get("evaluate_splits") or []:
        for domain in domains:
            metrics.update(evaluate_model(cfg, "detector", checkpoint, split, domain))
    for key, value in sorted(metrics.items()):
        log.info("%s = %.4g", key, value)
    return metrics
