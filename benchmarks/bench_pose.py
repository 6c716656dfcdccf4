"""Pose model throughput for the demo recipe's network (``conf/pose/default.yaml``: RTMPose-t, 64x96 input,
stride-16 head): training crops/s (data pipeline alone, and with the model, on the recipe's
``pose.num_threads``), and batched inference against one crop at a time on torch's default threads, as the
pipeline runs it. Runs on a small temporary SynLoc-format split of random 960x540 frames (the crop cache is
built once in the temporary folder, as training does, and is not part of the timings).
"""

from __future__ import annotations

import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np
import torch
from fake_frames import write_fake_split

from synloc_exp.data import SynLocDataset, dataset_fingerprint
from synloc_exp.inference.pose import estimate
from synloc_exp.training.optim import parameter_groups
from synloc_exp.training.pose.data import AugmentSettings, CropSettings, PoseCropDataset, build_crop_cache
from synloc_exp.training.pose.module import PoseModule
from synloc_exp.training.trainer import torch_threads

FRAME_W, FRAME_H = 960, 540
NUM_FRAMES, PEOPLE = 8, 16


def _rate(fn, items: int, repeats: int = 3) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return items / best


def run(report) -> None:
    from hydra.utils import instantiate

    from synloc_exp.orchestration.config import compose

    pose = compose([]).pose
    net = instantiate(pose.net)
    _run(report, net, f"{pose.name} {net.input_size[0]}x{net.input_size[1]}", pose.num_threads)


def _run(report, net, label: str, train_threads: int | None) -> None:
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data"
        boxes = write_fake_split(root, FRAME_W, FRAME_H, NUM_FRAMES, PEOPLE, (30, 90), rng, noise_background=True)
        dataset = SynLocDataset(root, "train")
        cache = build_crop_cache(
            dataset, Path(tmp) / "cache", dataset_fingerprint(root, "train"), CropSettings(net.input_size)
        )
        crops = PoseCropDataset(cache, AugmentSettings())
        loader = torch.utils.data.DataLoader(crops, batch_size=32, shuffle=True, num_workers=0)
        report(
            "train data pipeline (augmented crops, 1 process)",
            _rate(lambda: [b for b in loader], len(crops)),
            "crops/s",
        )

        module = PoseModule(net=net, optimizer=partial(torch.optim.AdamW, lr=1e-3), ema_momentum=2e-4)
        optimizer = torch.optim.AdamW(parameter_groups(net, 0.05), lr=1e-3)
        batches = [b for _, b in zip(range(2), loader, strict=False)]

        def train_steps():
            net.train()
            for batch in batches:
                loss = module.loss(net(batch["image"].float()), batch)
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                module.on_train_batch_end(None, batch, 0)

        with torch_threads(train_threads):
            rate = _rate(train_steps, 64, repeats=2)
            threads = torch.get_num_threads()
        report(f"train step incl. EMA ({label}, batch 32, {threads} threads)", rate, "crops/s")

        frames = [dataset[i]["image"] for i in range(4)]
        frame_boxes = boxes[:4]
        n = sum(len(b) for b in frame_boxes)
        net.eval()
        batched = _rate(lambda: estimate(net, frames, frame_boxes, batch_size=64), n, repeats=5)
        single = _rate(lambda: estimate(net, frames[:1], [frame_boxes[0]], batch_size=1), len(frame_boxes[0]), 5)
        label = f"{label}, {torch.get_num_threads()} threads"
        report(f"inference batched (64 crops / pass, flip test, {label})", batched, "crops/s")
        report(f"inference one crop at a time (flip test, {label})", single, "crops/s")
        report("inference batched vs one at a time", batched / single, "x")
