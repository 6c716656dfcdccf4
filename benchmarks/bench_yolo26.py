"""YOLO26 against RTMDet of the same parameter class, side by side in one run: YOLO26-n
(``detector=yolo26_n``, ultralytics' network and E2E loss) and the demo's small RTMDet (``detector=default``:
RTMDet-tiny's depth at widen 0.25), both with one class. Crops/s of a training step (forward, loss with
assignment, backward, AdamW) and of inference through ``detect`` (letterbox, forward, decode, NMS) at the demo
input, 320, on the demo's SAHI crops; the parameter counts are reported with them. Both networks run unfused,
as the project trains and serves them (ultralytics' predictor would fold the BatchNorms and drop YOLO26's
unused head). Needs the ``[yolo26]`` extra; without it this file says so and measures nothing.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import torch
from bench_detector import detect_rate, train_step_rate
from fake_frames import write_fake_split

from synloc_exp.models.yolo26 import INSTALL_COMMAND, ultralytics_available
from synloc_exp.training.detector.window_cache import WindowCacheSettings, build_window_cache
from synloc_exp.training.detector.windows import WindowDataset, collate

SIZE = 320  # the demo's input and SAHI slice
BATCH = 8
# (label, conf/detector/<name>.yaml)
DETECTORS = [("YOLO26-n", "yolo26_n"), ("RTMDet demo", "default")]


def build(name: str):
    """The untrained network and training loss of ``conf/detector/<name>.yaml``."""
    from hydra.utils import instantiate

    from synloc_exp.orchestration.config import compose

    node = compose([f"detector={name}"]).detector
    net = instantiate(node.net)
    loss = instantiate(node.module.loss)
    if hasattr(loss, "bind"):
        loss.bind(net)
    return net, loss


def run(report) -> None:
    if not ultralytics_available():
        print(f"  skipped: YOLO26 needs the optional [yolo26] extra (ultralytics, AGPL-3.0): {INSTALL_COMMAND}")
        return
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "demo"
        write_fake_split(root, 960, 540, 2, 20, (0.02 * 540, 0.15 * 540), np.random.default_rng(0))
        folder = build_window_cache(
            root, "train", Path(tmp) / "cache", WindowCacheSettings("sahi_crops", SIZE, SIZE, 0.2)
        )
        dataset = WindowDataset(folder, SIZE, train=True)
        batch = collate([dataset[i] for i in range(BATCH)])
        crops = [dataset.load(i)[0] for i in range(min(len(dataset), 8))]
        rates = {}
        for label, name in DETECTORS:
            net, criterion = build(name)
            report(f"parameters {label} (detector={name}, 1 class)", net.num_parameters() / 1e6, "M")
            rates[label] = train_step_rate(batch, net, criterion), detect_rate(net, crops, SIZE, BATCH, 3)
            report(f"train step {label} {SIZE}px, batch {BATCH} (fwd+loss+bwd+AdamW)", rates[label][0], "crops/s")
            report(f"inference {label} {SIZE}px, batch {BATCH} (detect)", rates[label][1], "crops/s")
        (yolo, rtmdet) = (rates[label] for label, _ in DETECTORS)
        report("train step YOLO26-n / RTMDet demo", yolo[0] / rtmdet[0], "x")
        report("inference YOLO26-n / RTMDet demo", yolo[1] / rtmdet[1], "x")
