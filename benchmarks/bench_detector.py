"""Detector throughput: training crops/s (data pipeline alone, and with the model's forward + backward +
optimizer step), and inference crops/s through ``detect`` at the demo (320) and paper (1280) input sizes.

The frames are procedural (dark rectangles on green, ~20 people per frame), cut into the SAHI grid once; the
cache build itself is not timed. On a machine with CUDA the inference figures are repeated on the GPU.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from fake_frames import write_fake_split

from synloc_exp.inference.detector import detect
from synloc_exp.models.rtmdet import RTMDet
from synloc_exp.training.detector.loss import DetectionLoss
from synloc_exp.training.detector.window_cache import WindowCacheSettings, build_window_cache
from synloc_exp.training.detector.windows import WindowDataset, collate

# (label, frame width, height, slice = input size, detector config: conf/detector/<name>.yaml)
SCALES = [("demo", 960, 540, 320, "default"), ("paper", 3840, 2160, 1280, "rtmdet_m")]


def network(name: str) -> RTMDet:
    """The (untrained) network of ``conf/detector/<name>.yaml``."""
    from hydra.utils import instantiate

    from synloc_exp.orchestration.config import compose

    return instantiate(compose([f"detector={name}"]).detector.net)


def timed(fn, repeats: int) -> float:
    """Seconds per call of ``fn`` after one warm-up call."""
    fn()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - start) / repeats


def train_step_rate(batch: dict, net: torch.nn.Module, criterion) -> float:
    """Crops/s of one optimizer step (forward, ``criterion`` with its assignment, backward, AdamW) on a fixed
    ``collate`` batch."""
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-3)
    net.train()

    def step():
        out = net(batch["images"])
        loss = criterion(
            out, batch["gt_boxes"], batch["gt_labels"], batch["gt_mask"], batch["ignore_boxes"], batch["ignore_mask"]
        )
        optimizer.zero_grad()
        loss["loss"].backward()
        optimizer.step()

    return len(batch["images"]) / timed(step, 3)


def detect_rate(net: RTMDet, crops: list[np.ndarray], size: int, batch_size: int, repeats: int) -> float:
    """Crops/s of ``detect`` (letterbox, forward, decode, NMS) over ``crops``."""

    def call():
        detect(net, crops, size, batch_size=batch_size)
        if torch.cuda.is_available():
            torch.cuda.synchronize()

    return len(crops) / timed(call, repeats)


def bench_scale(report, tmp: Path, label: str, width: int, height: int, size: int, name: str) -> None:
    root = tmp / label
    write_fake_split(root, width, height, 2, 20, (0.02 * height, 0.15 * height), np.random.default_rng(0))
    folder = build_window_cache(root, "train", tmp / "cache", WindowCacheSettings("sahi_crops", size, size, 0.2))
    dataset = WindowDataset(folder, size, train=True)
    n = len(dataset)
    per_crop = timed(lambda: [dataset[i] for i in range(n)], 1) / n
    report(f"train data pipeline {label} {size}px (decode + augment)", 1 / per_crop, "crops/s")
    net = network(name)
    crops = [dataset.load(i)[0] for i in range(min(n, 8))]
    if label == "demo":
        rate = train_step_rate(collate([dataset[i] for i in range(8)]), net, DetectionLoss())
        report(f"train step detector={name} {size}px, batch 8 (fwd+loss+bwd+AdamW)", rate, "crops/s")
        rate = detect_rate(net, crops, size, 8, 3)
        report(f"inference detector={name} {size}px, batch 8 (detect)", rate, "crops/s")
    else:
        for other in ("default", name):
            rate = detect_rate(network(other), crops[:1], size, 1, 1)
            report(f"inference detector={other} {size}px, batch 1 (detect)", rate, "crops/s")
    if torch.cuda.is_available():
        rate = detect_rate(network(name).cuda(), (crops * 4)[:32], size, 16, 3)
        report(f"inference detector={name} {size}px on cuda, batch 16 (detect)", rate, "crops/s")


def run(report) -> None:
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        for scale in SCALES:
            bench_scale(report, Path(tmp), *scale)
