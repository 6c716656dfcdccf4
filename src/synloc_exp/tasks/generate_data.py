"""``task=generate_data``: generate the synthetic benchmark of ``data=synthetic`` (or reuse it) and log stats.

With ``data.release`` it is written in the release's published form; the task then prints the command that
runs on it as released data (``data=synloc data.root=<root>``), and where the download's zips are.
"""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from synloc_exp.data.dataset import SynLocDataset, dataset_fingerprint
from synloc_exp.data.statistics import split_statistics, statistics_table, summarize
from synloc_exp.data.synthetic import MANIFEST, ensure_dataset
from synloc_exp.data.synthetic.release import MINI, ReleaseSettings, archive_dir, release_settings
from synloc_exp.reporting.visualize import montage

log = logging.getLogger(__name__)


def released_data_command(root: Path, release: ReleaseSettings) -> str:
    """The overrides that read ``root`` as released data (``data=synloc``)."""
    command = f"data=synloc data.root={root.resolve()}"
    if not release.layout:
        # The project's own layout: the challenge's file is challenge.json, with ground truth.
        command += " ++data.annotation_files.challenge=challenge.json"
    return command


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    if cfg.data.name != "synthetic":
        raise ValueError(f"task=generate_data needs data=synthetic, got data={cfg.data.name}")
    splits = list(cfg.task.splits)
    data = OmegaConf.to_container(cfg.data, resolve=True)
    release = release_settings(data)
    root = ensure_dataset(data, cfg.paths.data_dir, splits=splits, overwrite=bool(cfg.task.overwrite))
    if release.mini and "train" in splits and MINI not in splits:
        splits.append(MINI)
    tracker.set_tags({"data_root": str(root)})
    tracker.log_artifact(root / MANIFEST)
    metrics: dict[str, float] = {}
    columns: dict[str, dict[str, float]] = {}
    files = release.annotation_files
    for split in splits:
        dataset = SynLocDataset(root, split, scale=release.frame_scale, annotation_files=files)
        columns[split] = summarize(split_statistics(dataset), split)
        metrics.update(columns[split])
        tracker.set_tags({f"data_fingerprint.{split}": dataset_fingerprint(root, split, annotation_files=files)})
        if len(dataset) and cfg.task.montage_frames:
            tracker.log_figure(
                montage(dataset, n=min(int(cfg.task.montage_frames), len(dataset))), f"montage_{split}.png"
            )
    log.info("synthetic benchmark: %s; sizes in 4K-equivalent pixels:\n%s", root, statistics_table(columns))
    print(
        f"run on it as released data (frames at pixel scale {release.frame_scale:g} of the annotation files):\n"
        f"  python -m synloc_exp {released_data_command(root, release)}"
    )
    if release.zips:
        zips = archive_dir(root).resolve()
        print(f"the download's archives: {zips}\n  python -m synloc_exp task=prepare_data task.archives={zips}")
    return metrics
