"""Localizer throughput per tiling strategy at demo scale: frames/s, windows per frame, BAAT time per frame.

Uses the demo detector and pose model from the stage cache when `make ablations` (or an experiment) has
trained them, and untrained networks of the same size otherwise (same compute, fewer boxes); which one
is printed. Frames: the first 12 of the demo test split (generated on first use).
"""

from __future__ import annotations

import time

FRAMES = 12


def _models(cfg, cache, fingerprints):
    from synloc_exp.orchestration.specs import model_spec

    detector = cache.lookup("train_detector", model_spec(cfg, "detector", fingerprints))
    pose = cache.lookup("train_pose", model_spec(cfg, "pose", fingerprints))
    return (detector["checkpoint"] if detector else None), (pose["checkpoint"] if pose else None)


def run(report) -> None:
    from hydra.utils import instantiate

    from synloc_exp.data.sources import data_root, open_split, split_fingerprint
    from synloc_exp.orchestration.config import compose
    from synloc_exp.orchestration.models import build_localizer
    from synloc_exp.orchestration.stages import StageCache

    for strategy, experiment in (("full", "C"), ("sahi", "B1"), ("baat", "A1"), ("gt", "GT")):
        cfg = compose([f"+experiment={experiment}", "pipeline.num_workers=0"])
        root = data_root(cfg, ["train", "val", "test"])
        fingerprints = {s: split_fingerprint(cfg, s, root) for s in ("train", "val")}
        cache = StageCache(f"{cfg.paths.cache_dir}/stages")
        detector_ckpt, pose_ckpt = _models(cfg, cache, fingerprints)
        localizer = build_localizer(cfg, detector_ckpt, pose_ckpt)
        trained = detector_ckpt is not None or strategy == "gt"
        if localizer.detector is None and strategy != "gt":
            localizer.detector = instantiate(cfg.detector.net).eval()
        if localizer.pose is None:
            localizer.pose = instantiate(cfg.pose.net).eval()
            trained = False
        localizer.progress = False
        dataset = open_split(cfg, "test", root)
        indices = list(range(min(FRAMES, len(dataset))))
        start = time.perf_counter()
        localizer.run(dataset, indices)
        elapsed = time.perf_counter() - start
        stats = localizer.stats.detection_summary()
        tag = "trained" if trained else "untrained"
        report(f"{strategy}: frames/s end to end ({tag} demo models)", len(indices) / elapsed, "frames/s")
        if strategy in ("sahi", "baat"):
            report(f"{strategy}: windows per frame", stats["windows_per_frame"], "windows")
            report(f"{strategy}: mean window area", stats["window_mean_area_px"], "px")
        if strategy == "baat":
            report("baat: expansion iterations per frame", stats["baat_iterations_per_frame"], "iterations")
            report("baat: window computation per frame", stats["baat_ms_per_frame"], "ms")
        report(f"{strategy}: detections per frame", stats["detections_per_frame"], "boxes")
