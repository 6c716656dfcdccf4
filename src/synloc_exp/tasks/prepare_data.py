"""``task=prepare_data task.archives=<folder of zips>``: the downloaded release extracted into ``task.out``,
verified, and the command line that runs on it printed.

``task.download=true`` first fetches the archives with the SoccerNet package (the ``[synloc]`` extra).
"""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig

from synloc_exp.data.release import download_release, extract_archives, find_archives, verify_release

log = logging.getLogger(__name__)


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    task = cfg.task
    archives, out = Path(task.archives), Path(task.out)
    if task.download:
        download_release(archives, splits=list(task.splits), version=task.version)
    written = extract_archives(find_archives(archives), out, check=task.check)
    summary = verify_release(out, splits=list(task.splits), sample=int(task.sample_frames))
    command = summary.command(task.command)
    log.info("%s: the SynLoc release, verified:\n%s", out, summary.describe())
    print(f"run on it with:\n  {command}")
    tracker.set_tags({"data_root": str(out.resolve()), "command": command})
    metrics = {f"{split}/frames": float(count) for split, count in summary.frames.items()}
    metrics["pixel_scale"] = summary.scale
    metrics["files_extracted"] = float(sum(written.values()))
    return metrics
