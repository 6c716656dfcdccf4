"""``task=localize tiling=baat split=test``: one split -> a predictions file that ``task=evaluate`` scores.

With ``task.detector_checkpoint`` / ``task.pose_checkpoint`` the given models are used; otherwise the
experiment's stage cache provides them (trained on first use under the current config, reused after).
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from synloc_exp.data.sources import data_root, open_split, split_fingerprint
from synloc_exp.io import write_json
from synloc_exp.orchestration.experiment import model_stages
from synloc_exp.orchestration.models import build_localizer
from synloc_exp.orchestration.specs import needs_detector, needs_pose, required_splits
from synloc_exp.orchestration.stages import StageCache


def checkpoints(cfg: DictConfig, tracker) -> tuple[Path | None, Path | None]:
    given_detector, given_pose = cfg.task.detector_checkpoint, cfg.task.pose_checkpoint
    missing_detector = needs_detector(cfg) and not given_detector
    missing_pose = needs_pose(cfg) and not given_pose
    if not (missing_detector or missing_pose):
        return (Path(given_detector) if needs_detector(cfg) else None, Path(given_pose) if needs_pose(cfg) else None)
    root = data_root(cfg, required_splits(cfg))
    fingerprints = {s: split_fingerprint(cfg, s, root) for s in required_splits(cfg)}
    detector, pose = model_stages(
        cfg, StageCache(Path(cfg.paths.cache_dir) / "stages", cfg.get("force")), tracker, fingerprints
    )
    return (
        Path(given_detector) if given_detector else (detector["checkpoint"] if detector else None),
        Path(given_pose) if given_pose else (pose["checkpoint"] if pose else None),
    )


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    split = cfg.task.split
    detector, pose = checkpoints(cfg, tracker)
    root = data_root(cfg, [split])
    tracker.set_tags(
        {
            "data_fingerprint": split_fingerprint(cfg, split, root),
            "tiling": cfg.tiling.strategy,
            "detector_checkpoint": str(detector),
            "pose_checkpoint": str(pose),
        }
    )
    localizer = build_localizer(cfg, detector, pose)
    results = localizer.run(open_split(cfg, split, root))
    out = Path(cfg.task.predictions)
    if out.exists() and not cfg.task.get("overwrite", False):
        raise FileExistsError(f"{out} exists; pass task.overwrite=true or another task.predictions path")
    write_json(out, results)
    tracker.log_artifact(out, "predictions")
    print(f"wrote {out} ({len(results)} detections on {localizer.stats.frames} frames)")
    return {f"{split}/{k}": v for k, v in localizer.stats.summary().items()}
