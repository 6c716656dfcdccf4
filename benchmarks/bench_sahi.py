"""The B1 arm's sliced detection against SAHI 0.12.8's own ``get_sliced_prediction``, side by side in one run.

Ours: ``Localizer.detect_frames`` of ``+experiment=B1`` (the SAHI grid, the full-frame pass, NMS/IOU 0.5
class-agnostic, the best 100 per frame), one frame per call. SAHI's: ``get_sliced_prediction`` in the side venv of
``make sahi-venv`` (``SYNLOC_SAHI_PYTHON``, default ``/tmp/venv-sahi/bin/python``) through a ``DetectionModel``
that runs the same network with the same letterbox and decode, with the same slices, full-frame pass
(``perform_standard_pred``) and merge (``tools/sahi/reference.py``), at SAHI's default ``batch_size=1`` and, at demo
size, at the arm's detector batch size. Frames, network and results go through files (``tools/sahi/bridge.py``).

Cases: demo (the first frames of the demo test split, 960x540, slice 320 / 0.2, input 320, the demo RTMDet) and 4K
(the synthetic 3840x2160 frames of ``scale=paper_dryrun``: the paper's 1280 / 0.2 grid, input 1280, RTMDet-m; one
frame, as it is slow on a CPU). The detector is the B1 demo detector from the stage cache when one was trained, else
the config's network from seed 0 with BatchNorm statistics of the frames, at a score threshold lowered so that it
gives detections (which one is printed). Each side times its own loop over decoded frames after one warm-up on a
slice-sized image: neither process start, model load nor decoding is in the figures; each is the best of a few
rounds over the frames, ours timed before and after SAHI's process (the machine may be shared).

Reported: frames/s of both and their ratio (target: ours >= 3x SAHI's at demo size), the share of SAHI's boxes
matched by ours (IoU >= 0.99, score within 1e-4) and the other way round, and whether SAHI's slices were
``sahi_grid``'s. Without the side venv only ours is reported.
"""

from __future__ import annotations

import importlib.util
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BRIDGE = ROOT / "tools" / "sahi" / "bridge.py"


class Case(NamedTuple):
    name: str
    overrides: tuple[str, ...]
    frames: int
    rounds: int
    batched_sahi: bool  # also time SAHI at the arm's detector batch size
    target: float | None  # the least ratio over SAHI at its default batch size


CASES = (
    Case("demo", ("+experiment=B1", "pipeline.num_workers=0"), frames=8, rounds=2, batched_sahi=True, target=3.0),
    Case(
        "4K",
        ("+experiment=B1", "scale=paper_dryrun", "pipeline.num_workers=0"),
        frames=1,
        rounds=1,
        batched_sahi=False,
        target=None,
    ),
)


def load_bridge():
    spec = importlib.util.spec_from_file_location("sahi_bridge", BRIDGE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def trained_detector(cfg, root):
    """The B1 detector stage's checkpoint when it is in the stage cache, else None."""
    from synloc_exp.data.sources import split_fingerprint
    from synloc_exp.orchestration.specs import model_spec
    from synloc_exp.orchestration.stages import StageCache

    fingerprints = {s: split_fingerprint(cfg, s, root) for s in ("train", "val")}
    found = StageCache(f"{cfg.paths.cache_dir}/stages").lookup(
        "train_detector", model_spec(cfg, "detector", fingerprints)
    )
    return found["checkpoint"] if found else None


def time_ours(localizer, frames: list[dict], rounds: int, per_call: int = 1) -> tuple[float, list]:
    """Best-of-``rounds`` seconds of ``detect_frames`` over ``frames``, ``per_call`` frames per call, and the
    detections."""
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        found = [d for i in range(0, len(frames), per_call) for d in localizer.detect_frames(frames[i : i + per_call])]
        best = min(best, time.perf_counter() - start)
    return best, found


def run_case(report, bridge, case: Case) -> bool:
    from synloc_exp.data.sources import data_root, open_split
    from synloc_exp.orchestration.config import compose
    from synloc_exp.tiling import sahi_grid

    cfg = compose(list(case.overrides))
    root = data_root(cfg, ["train", "val", "test"])
    dataset = open_split(cfg, "test", root)
    frames = [dataset[i] for i in range(min(case.frames, len(dataset)))]
    images = [f["image"] for f in frames]
    arm = bridge.b1_arm(cfg, images, trained_detector(cfg, root))
    localizer, t = arm.localizer, arm.localizer.tiling
    height, width = images[0].shape[:2]
    tag = f"{case.name} {width}x{height}"
    print(
        f"  {tag}: {'trained' if arm.trained else 'untrained (seed 0, BatchNorm statistics of the frames)'} RTMDet "
        f"({arm.net.num_parameters() / 1e6:.2f}M), slice {t.slice_size} / {t.overlap}, input "
        f"{localizer.detector_input_size}, score threshold {t.score_threshold:.4g}, {len(frames)} frames"
    )
    warmup = np.ascontiguousarray(images[0][: t.slice_size, : t.slice_size])
    localizer.detect_frames([{"image": warmup, "width": warmup.shape[1], "height": warmup.shape[0]}])
    if not bridge.sahi_available():
        ours_s, ours = time_ours(localizer, frames, case.rounds)
        report(f"{tag}: ours (B1 Localizer.detect_frames, one frame per call)", len(frames) / ours_s, "frames/s")
        report(f"{tag}: our detections per frame", sum(len(b) for b, _ in ours) / len(frames), "boxes")
        print(f"  (SAHI not run: no side venv at {bridge.SAHI_PYTHON}; make sahi-venv)")
        return False
    # Ours is timed before and after SAHI's process, so that both see the load of the same stretch of time.
    before = max(1, case.rounds // 2)
    ours_s, ours = time_ours(localizer, frames, before)
    batches = [1] + ([localizer.detector_batch_size] if case.batched_sahi else [])
    with tempfile.TemporaryDirectory() as tmp:
        job = bridge.write_job(
            Path(tmp), images, warmup, arm.net, arm.rtmdet_kwargs, bridge.sahi_settings(localizer), batches, case.rounds
        )
        sahi = bridge.run_sahi(job)
    if case.rounds > before:
        ours_s = min(ours_s, time_ours(localizer, frames, case.rounds - before)[0])
    ours_fps = len(frames) / ours_s
    report(f"{tag}: ours (B1 Localizer.detect_frames, one frame per call)", ours_fps, "frames/s")
    report(f"{tag}: our detections per frame", sum(len(b) for b, _ in ours) / len(frames), "boxes")
    per_call = localizer.frames_per_batch
    if per_call > 1 and len(frames) > 1:
        # As run_detection calls it: the windows of pipeline.frames_per_batch frames share the network's batches.
        batched_s, _ = time_ours(localizer, frames, case.rounds, per_call=per_call)
        batched_fps = len(frames) / batched_s
        report(f"{tag}: ours, {per_call} frames per call (as run_detection)", batched_fps, "frames/s")
        report(
            f"{tag}: ours {per_call} frames per call / SAHI batch_size=1",
            batched_fps * sahi.seconds[1] / len(frames),
            "x",
        )
    for batch in batches:
        fps = len(frames) / sahi.seconds[batch]
        report(f"{tag}: SAHI {sahi.version} get_sliced_prediction batch_size={batch}", fps, "frames/s")
        target = f" (target >= {case.target:g})" if batch == 1 and case.target else ""
        report(f"{tag}: ours / SAHI batch_size={batch}{target}", ours_fps / fps, "x")
        match = bridge.agreement(ours, sahi.detections[batch], cap=t.max_detections)
        report(f"{tag}: SAHI batch_size={batch}: its boxes matched by ours", match["share_of_sahi"], "share")
        report(f"{tag}: SAHI batch_size={batch}: our boxes matched by its", match["share_of_ours"], "share")
        report(f"{tag}: SAHI batch_size={batch}: max |box diff| of matched", match["max_box_diff_px"], "px")
        report(f"{tag}: SAHI batch_size={batch}: max |score diff| of matched", match["max_score_diff"], "abs")
    windows = [sahi_grid(im.shape[1], im.shape[0], t.slice_size, t.overlap) for im in images]
    same = np.mean([np.array_equal(s, w) for s, w in zip(sahi.slices, windows, strict=True)])
    report(f"{tag}: frames whose SAHI slices are sahi_grid's", same, "share")
    report(f"{tag}: SAHI network inputs per frame (ours: windows + 1)", sahi.inputs_per_frame[1], "images")
    print(f"  (SAHI postprocess backend: {sahi.backend})")
    return True


def run(report) -> None:
    import torch

    bridge = load_bridge()
    # Both processes flush denormals (bridge.sahi_settings): untrained weights make them, and their slow path would
    # dominate the figures; restored for the benchmark files that run after this one.
    torch.set_flush_denormal(True)
    try:
        ran = [run_case(report, bridge, case) for case in CASES]
    finally:
        torch.set_flush_denormal(False)
    if any(ran):
        print("  where SAHI's merge can differ on the same network outputs (matched shares below 1):")
        for line in bridge.DIFFERENCES:
            print(f"   - {line}")
