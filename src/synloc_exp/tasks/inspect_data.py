"""``task=inspect_data``: validate one split, print its statistics (4K-equivalent sizes, distances, cameras) and
log them with its plots."""

from __future__ import annotations

import logging

import numpy as np
from omegaconf import DictConfig

from synloc_exp.data.sources import data_root, open_split, split_fingerprint
from synloc_exp.data.statistics import split_statistics, statistics_table, summarize
from synloc_exp.reporting.figures import statistics_figure
from synloc_exp.reporting.visualize import montage

log = logging.getLogger(__name__)


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    split = cfg.task.split
    root = data_root(cfg, [split])
    dataset = open_split(cfg, split, root)
    checks = cfg.task.check_images
    if checks == "all":
        dataset.check_images()
    elif checks == "sample" and len(dataset):
        picks = np.linspace(0, len(dataset) - 1, min(cfg.task.num_image_checks, len(dataset))).astype(int)
        dataset.check_images(sorted(set(picks.tolist())))
    tracker.set_tags({"data_fingerprint": split_fingerprint(cfg, split, root), "data_root": str(root)})
    stats = split_statistics(dataset)
    metrics = summarize(stats, split)
    tracker.log_figure(statistics_figure(stats, f"{cfg.data.name} / {split}"), f"inspect_{split}.png")
    if len(dataset):
        tracker.log_figure(montage(dataset, n=min(4, len(dataset))), f"montage_{split}.png")
    log.info("%s / %s, sizes in 4K-equivalent pixels:\n%s", cfg.data.name, split, statistics_table({split: metrics}))
    return metrics
