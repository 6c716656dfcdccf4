"""``task=fetch_weights``: download the published starting weights the config names (``scale=paper``: RTMDet-m
on COCO and RTMPose-X on Body-7), or ``task.names=[...]``, checked against their SHA-256 prefixes."""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig

from synloc_exp.orchestration.weights import PUBLISHED, by_names, configured, fetch, published_for

log = logging.getLogger(__name__)


def targets(cfg: DictConfig) -> list[tuple[str, Path]]:
    """``(name, path)`` of each file to fetch: ``task.names`` into ``task.out_dir``, else the published files
    the config's ``init_checkpoint`` keys name, at those paths."""
    task = cfg.task
    if task.names is not None:
        return [(w.name, Path(task.out_dir) / w.file_name) for w in by_names(task.names)]
    found = []
    for key, path in configured(cfg).items():
        weights = published_for(path)
        if weights is None:
            log.warning("%s=%s is not a published file; not fetched", key, path)
        else:
            found.append((weights.name, path))
    if not found:
        raise ValueError(
            "task=fetch_weights: the config starts no model from published weights (detector.init_checkpoint and "
            f"pose.init_checkpoint name none); use scale=paper or task.names=[...] of {', '.join(PUBLISHED)}"
        )
    return found


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    task = cfg.task
    wanted = targets(cfg)
    downloaded = 0
    for name, path in wanted:
        base = task.base_url
        url = task.urls.get(name) or (f"{base.rstrip('/')}/{PUBLISHED[name].file_name}" if base else None)
        fetched = fetch(PUBLISHED[name], path, url=url, progress=bool(task.progress))
        downloaded += fetched
        log.info("%s: %s %s", name, "downloaded to" if fetched else "already present at", path)
        tracker.set_tags({f"weights.{name}": str(path)})
    return {"weights/downloaded": float(downloaded), "weights/present": float(len(wanted) - downloaded)}
