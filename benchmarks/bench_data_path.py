"""The paper-scale data path, per CPU core: frames decoded/s (4K and full-HD), detector training samples/s cut
from the frames on the fly (``detector.data.pixels: frames``), pose training crops/s from the crop cache;
and, from the networks' FLOPs, the GPU's appetite and the loader workers that feed it (an estimate).

The frame is the real SynLoc example scene (``../shared/synloc-example``, a 3840x2160 broadcast JPEG of 1.7
MB); its full-HD version is that frame resized and re-encoded at JPEG quality 90 (the release's own full-HD
quality is not documented). Without ``../shared`` the figures of this file are skipped. Every figure is one
process with OpenCV and torch at one thread: a loader worker's rate.

The GPU side is an estimate, not a measurement: training FLOPs per item (3x the forward's, counted by
``torch.utils.flop_counter`` on the CPU) at :data:`GPU_EFFECTIVE_TFLOPS`, a quarter of an H100's dense bf16
peak (989 TFLOP/s): convolutional networks of this size reach 15-35 % of it. ``make gpu-check`` measures the
real rate when a GPU is at hand.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import cv2
import torch

from synloc_exp.data import SynLocDataset, dataset_fingerprint
from synloc_exp.data.convert import convert_scenes
from synloc_exp.training.detector.window_cache import WindowCacheSettings, build_window_cache
from synloc_exp.training.detector.windows import WindowDataset
from synloc_exp.training.pose.data import AugmentSettings, CropSettings, PoseCropDataset, build_crop_cache

EXAMPLE = Path(__file__).resolve().parents[2] / "shared" / "synloc-example"
GPU_EFFECTIVE_TFLOPS = 989.0 / 4
DETECTOR = ("rtmdet_m", 1280)  # the paper's detector config and input side
POSE = ("rtmpose_x", (288, 384))  # the paper's pose config and input (w, h)
WORKERS = 14  # a 16-core GPU node, one core to the trainer and one to the rest
SECONDS = 4.0  # each rate runs for about this long


def rate(fn, min_seconds: float = SECONDS) -> float:
    """Calls of ``fn`` per second after one warm-up call, over at least ``min_seconds``."""
    fn()
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < min_seconds:
        fn()
        count += 1
    return count / (time.perf_counter() - start)


def training_gflops(config: str, shape: tuple[int, int, int, int], net_key: str) -> float:
    """GFLOPs of one training step per item (3x the forward) of ``conf/<net_key>/<config>.yaml``'s network."""
    from hydra.utils import instantiate
    from torch.utils.flop_counter import FlopCounterMode

    from synloc_exp.orchestration.config import compose

    net = instantiate(compose([f"{net_key}={config}"])[net_key].net).eval()
    counter = FlopCounterMode(display=False)
    with torch.no_grad(), counter:
        net(torch.zeros(shape))
    return 3 * counter.get_total_flops() / shape[0] / 1e9


def run(report) -> None:
    if not EXAMPLE.is_dir():
        print(f"  {EXAMPLE} is absent: no real frame to measure, figures skipped")
        return
    cv2.setNumThreads(1)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            _run(report, Path(tmp), threads)
    finally:
        torch.set_num_threads(threads)


def _run(report, tmp: Path, threads: int) -> None:
    root = tmp / "data"
    convert_scenes([EXAMPLE], root, "train")
    dataset = SynLocDataset(root, "train")
    path = dataset.image_path(0)
    frame = cv2.imread(str(path))
    fullhd = tmp / "fullhd.jpg"
    cv2.imwrite(
        str(fullhd), cv2.resize(frame, (1920, 1080), interpolation=cv2.INTER_AREA), [cv2.IMWRITE_JPEG_QUALITY, 90]
    )
    decode_4k = rate(lambda: cv2.imread(str(path)))
    report("4K frame decoded (cv2.imread, 1.7 MB JPEG)", decode_4k, "frames/s per core")
    report("full-HD frame decoded", rate(lambda: cv2.imread(str(fullhd))), "frames/s per core")

    side = DETECTOR[1]
    settings = WindowCacheSettings("sahi_crops", side, side, 0.2, pixels="frames")
    folder = build_window_cache(root, "train", tmp / "cache", settings)
    windows = WindowDataset(folder, side, train=True, frame_source=dataset)
    seeds = iter(range(10**9))
    det_rate = rate(lambda: windows[(int(next(seeds)) % len(windows), next(seeds))])
    report(f"detector training sample, {side} window cut from the 4K frame", det_rate, "samples/s per core")

    w, h = POSE[1]
    cache = build_crop_cache(dataset, tmp / "cache", dataset_fingerprint(root, "train"), CropSettings((w, h)))
    crops = PoseCropDataset(cache, AugmentSettings())
    pose_rate = rate(lambda: crops[(int(next(seeds)) % len(crops), next(seeds))])
    report(f"pose training crop {w}x{h} from the crop cache", pose_rate, "crops/s per core")

    torch.set_num_threads(max(1, threads))  # the FLOP count is no rate
    det_gflops = training_gflops(DETECTOR[0], (1, 3, side, side), "detector")
    pose_gflops = training_gflops(POSE[0], (1, 3, h, w), "pose")
    report(f"{DETECTOR[0]} {side} training GFLOPs per sample (3x forward)", det_gflops, "GFLOP")
    report(f"{POSE[0]} {w}x{h} training GFLOPs per crop (3x forward)", pose_gflops, "GFLOP")
    for name, gflops, per_core in (("detector", det_gflops, det_rate), ("pose", pose_gflops, pose_rate)):
        appetite = GPU_EFFECTIVE_TFLOPS * 1e3 / gflops
        report(f"{name}: estimated H100 appetite at {GPU_EFFECTIVE_TFLOPS:.0f} TFLOP/s", appetite, "items/s")
        report(f"{name}: loader workers that feed it", appetite / per_core, "workers")
        report(f"{name}: {WORKERS} workers deliver / appetite", WORKERS * per_core / appetite, "x")
