"""``task=generate_data``: generate the synthetic benchmark of ``data=synthetic`` (or reuse it) and log stats."""

from __future__ import annotations

import logging

from omegaconf import DictConfig, OmegaConf

from synloc_exp.data.dataset import SynLocDataset, dataset_fingerprint
from synloc_exp.data.statistics import split_statistics, statistics_table, summarize
from synloc_exp.data.synthetic import MANIFEST, ensure_dataset
from synloc_exp.reporting.visualize import montage

log = logging.getLogger(__name__)


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    if cfg.data.name != "synthetic":
        raise ValueError(f"task=generate_data needs data=synthetic, got data={cfg.data.name}")
    splits = list(cfg.task.splits)
    data = OmegaConf.to_container(cfg.data, resolve=True)
    root = ensure_dataset(data, cfg.paths.data_dir, splits=splits, overwrite=bool(cfg.task.overwrite))
    tracker.set_tags({"data_root": str(root)})
    tracker.log_artifact(root / MANIFEST)
    metrics: dict[str, float] = {}
    columns: dict[str, dict[str, float]] = {}
    for split in splits:
        dataset = SynLocDataset(root, split)
        columns[split] = summarize(split_statistics(dataset), split)
        metrics.update(columns[split])
        tracker.set_tags({f"data_fingerprint.{split}": dataset_fingerprint(root, split)})
        if len(dataset) and cfg.task.montage_frames:
            tracker.log_figure(
                montage(dataset, n=min(int(cfg.task.montage_frames), len(dataset))), f"montage_{split}.png"
            )
    log.info("synthetic benchmark: %s; sizes in 4K-equivalent pixels:\n%s", root, statistics_table(columns))
    return metrics
