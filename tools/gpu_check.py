"""``make gpu-check``: the paper's networks and BAAT at paper sizes on one GPU, each figure beside the same figure
measured on this machine's CPU in the same run (issue 25, "a prepared GPU check").

Figures, on random weights and synthetic inputs (what the weights are changes the work only through the boxes
they find, see ``baat_4k``):

- ``detector_train``: RTMDet-m (``RTMDet.from_preset("m", num_classes=1)``) at input 1280, batch 8 on the GPU and
  1 on the CPU: ``DetectorModule``'s own training step (the project's ``DetectionLoss``, AdamW, the EMA) in a
  Lightning Trainer, on batches of the shape ``training.detector.windows.collate`` yields (16 people-sized boxes per
  1280 crop), collated in loader workers and copied to the device every step as in training.
- ``pose_train``: RTMPose-X at 288x384 (two keypoints), batch 128 / 2: ``PoseModule``'s training step (SimCC
  labels, the KL loss, AdamW, the EMA, gradient clipping at 35 as ``conf/pose/rtmpose_t.yaml``).
- ``baat_4k``: frames/s of the real ``Localizer`` end to end (decode in loader workers, BAAT's coarse pass at
  0.001, windows grown from a 1280 / 0.2 grid with delta 5 and max_iter 100, detection on every window, merging,
  RTMPose-X with flip test on every box, ray casting) on synthetic 3840x2160 frames, the pipeline batch sizes
  of ``conf/scale/paper.yaml``. Random weights score every anchor at the head's prior, 0.01, so
  ``tiling.score_threshold`` is lowered to the coarse pass's 0.001 (at 0.05 no box would reach the pose model)
  and ``tiling.max_detections`` (100, the config's) caps the boxes per frame: the pose work per frame is the
  cap, an upper bound of a trained model's. Random weights also give tiny boxes (two strides wide), which rarely
  cut a window, so BAAT grows little (windows per frame stay near the grid's 8); every window is letterboxed to
  the detector's input whatever its size, so the detector's work per window is a trained model's. The printed
  windows, BAAT iterations and milliseconds, and boxes per frame say what was run.
- ``dryrun`` (``--dryrun``, off by default): ``python -m synloc_exp +sweeps=ablations scale=paper_dryrun
  trainer=gpu pipeline.device=cuda``, its wall time from an empty stage cache (outputs, cache and MLflow database
  in a temporary folder; the log goes beside the JSON report). The CPU's figure is ``make paper-dryrun``'s.

The GPU trains in ``bf16-mixed`` where the GPU computes in bfloat16, else ``16-mixed`` (Lightning's GradScaler),
as ``trainer=gpu``; the localizer runs under autocast there (``pipeline.autocast``). The CPU column is float32,
as ``trainer=cpu``, with few steps. Warm-up steps and frames are outside the timed region, which is
bracketed by ``torch.cuda.synchronize()``; the GPU's peak memory is that of the timed region. A batch that does
not fit the GPU is halved until it does (said in the row).

The table is printed and written, with the device and the settings, to ``outputs/gpu_check/latest.json``
(``--out``). Without a CUDA device the GPU column is empty, a message says so and the exit status is 2;
``--cpu-only`` measures the CPU column alone and exits 0.

    .venv/bin/python tools/gpu_check.py                 # both columns (make gpu-check)
    .venv/bin/python tools/gpu_check.py --dryrun --out "$OUT/gpu_check.json"      # and the dry run
    .venv/bin/python tools/gpu_check.py --cpu-only --cpu-steps 1 --max-detections 4   # a quick check on a CPU
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import logging
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict
from functools import partial
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from synloc_exp.data import SynLocDataset
from synloc_exp.data.synthetic import generate
from synloc_exp.inference.detector import autocast_dtype
from synloc_exp.inference.localizer import Localizer, LocalizerStats, TilingSettings
from synloc_exp.io import write_json
from synloc_exp.models.rtmdet import RTMDet
from synloc_exp.models.rtmpose import RTMPose
from synloc_exp.training.detector.module import DetectorModule
from synloc_exp.training.detector.windows import collate
from synloc_exp.training.pose.module import PoseModule
from synloc_exp.training.sampling import loader_workers

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "outputs" / "gpu_check" / "latest.json"
DRYRUN = ["+sweeps=ablations", "scale=paper_dryrun", "trainer=gpu", "pipeline.device=cuda"]
PEOPLE_PER_CROP = 16
POSE_GRADIENT_CLIP = 35.0  # conf/pose/rtmpose_t.yaml


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--cpu-only", action="store_true", help="measure the CPU column only (exit 0 without a GPU)")
    p.add_argument("--steps", type=int, default=20, help="timed training steps on the GPU")
    p.add_argument("--warmup", type=int, default=5, help="untimed training steps before them on the GPU (>= 1)")
    p.add_argument("--cpu-steps", type=int, default=2, help="timed training steps on the CPU")
    # Two: the CPU's second step still pays for oneDNN's set-up.
    p.add_argument("--cpu-warmup", type=int, default=2, help="untimed training steps on the CPU (>= 1)")
    p.add_argument("--det-preset", default="m", help="RTMDet preset")
    p.add_argument("--det-size", type=int, default=1280, help="detector input (training and inference)")
    p.add_argument("--det-batch", type=int, default=8, help="detector training batch on the GPU")
    p.add_argument("--det-cpu-batch", type=int, default=1)
    p.add_argument("--pose-preset", default="x", help="RTMPose preset")
    p.add_argument("--pose-size", default="288x384", help="pose input WxH")
    p.add_argument("--pose-batch", type=int, default=128, help="pose training batch on the GPU")
    p.add_argument("--pose-cpu-batch", type=int, default=2)
    p.add_argument("--frames", type=int, default=8, help="timed 4K frames on the GPU")
    p.add_argument("--warmup-frames", type=int, default=1, help="untimed frames before them (GPU and CPU)")
    p.add_argument("--cpu-frames", type=int, default=1, help="timed frames on the CPU")
    p.add_argument("--frame-size", default="3840x2160", help="synthetic frame WxH")
    p.add_argument("--slice", type=int, default=1280, help="BAAT's grid slice (frame pixels)")
    p.add_argument("--max-detections", type=int, default=100, help="tiling.max_detections: boxes per frame")
    p.add_argument("--dryrun", action="store_true", help="also time the seven-arm dry run on the GPU")
    p.add_argument("--dryrun-timeout", type=int, default=480, help="seconds before the dry run is stopped")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="the JSON report")
    args = p.parse_args(argv)
    if args.warmup < 1 or args.cpu_warmup < 1:
        p.error("--warmup and --cpu-warmup must be at least 1 (the timed region starts after a finished step)")
    args.pose_size = tuple(int(v) for v in args.pose_size.lower().split("x"))
    args.frame_size = tuple(int(v) for v in args.frame_size.lower().split("x"))
    return args


# -- the machine -----------------------------------------------------------------------------------------------
def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def device_info() -> dict[str, Any]:
    info: dict[str, Any] = {
        "torch": torch.__version__,
        "lightning": L.__version__,
        "cuda_build": torch.version.cuda,
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "cuda_available": torch.cuda.is_available(),
    }
    if torch.cuda.is_available():
        props = torch.cuda.get_device_properties(0)
        info.update(
            gpu=props.name,
            gpu_memory_gib=round(props.total_memory / 2**30, 1),
            gpu_capability=f"{props.major}.{props.minor}",
            bf16_supported=torch.cuda.is_bf16_supported(),
            gpu_precision="bf16-mixed" if autocast_dtype() == torch.bfloat16 else "16-mixed",
        )
    return info


def synchronize(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def reset_peak(device: str) -> None:
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()


def peak_mib(device: str) -> float | None:
    return torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else None


# -- training steps/s ------------------------------------------------------------------------------------------
class RepeatedSamples(Dataset):
    """``length`` samples cycling over a few fixed ones: a loader that costs what collation and the copy cost."""

    def __init__(self, samples: list[dict[str, Any]], length: int) -> None:
        self.samples = samples
        self.length = length

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.samples[index % len(self.samples)]


def people_boxes(rng: np.random.Generator, size: int, count: int) -> np.ndarray:
    """(count, 4) xyxy boxes of standing people in a ``size`` square (width / height 0.38, as the benchmark's)."""
    h = rng.uniform(0.03, 0.3, count) * size
    w = 0.38 * h
    x1 = rng.uniform(0, size - w)
    y1 = rng.uniform(0, size - h)
    return np.stack([x1, y1, x1 + w, y1 + h], axis=1).astype(np.float32)


def detector_samples(size: int, count: int, seed: int = 0) -> list[dict[str, Any]]:
    """Samples as ``WindowDataset`` yields them (image (3, S, S) uint8, boxes, ignore, meta)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        boxes = people_boxes(rng, size, PEOPLE_PER_CROP)
        image = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
        out.append(
            {
                "image": torch.from_numpy(image).permute(2, 0, 1),
                "boxes": torch.from_numpy(boxes),
                "ignore": torch.zeros(0, 4),
                "meta": {
                    "image_id": i,
                    "width": size,
                    "height": size,
                    "scale": (1.0, 1.0),
                    "gt_boxes": boxes,
                    "gt_ignore": np.zeros((0, 4), np.float32),
                },
            }
        )
    return out


def pose_samples(input_size: tuple[int, int], count: int, seed: int = 0) -> list[dict[str, torch.Tensor]]:
    """Samples as ``PoseCropDataset`` yields them: a pelvis in the middle of the crop, its ground point below."""
    rng = np.random.default_rng(seed)
    w, h = input_size
    out = []
    for i in range(count):
        pelvis = [w * rng.uniform(0.4, 0.6), h * rng.uniform(0.45, 0.55)]
        ground = [pelvis[0] + rng.uniform(-0.05, 0.05) * w, h * rng.uniform(0.8, 0.9)]
        out.append(
            {
                "image": torch.from_numpy(rng.integers(0, 256, (3, h, w), dtype=np.uint8)),
                "keypoints": torch.tensor([pelvis, ground], dtype=torch.float32),
                "visible": torch.ones(2),
                "crop_to_frame": torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64),
                "index": torch.tensor(i),
            }
        )
    return out


class StepTimer(L.Callback):
    """Times the steps after the first ``warmup``: from the end of step ``warmup`` (synchronized) to the end of the
    last, so the timed region holds every timed batch's loading, copy, forward, backward, optimizer and EMA."""

    def __init__(self, warmup: int, device: str) -> None:
        self.warmup = warmup
        self.device = device
        self.start: float | None = None
        self.end: float | None = None
        self.steps = 0
        self.loss = math.nan

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int) -> None:
        synchronize(self.device)
        now = time.perf_counter()
        if batch_idx == self.warmup - 1:
            reset_peak(self.device)
            self.start = now
        elif batch_idx >= self.warmup:
            self.end, self.steps = now, batch_idx + 1 - self.warmup
            self.loss = float(outputs["loss"]) if isinstance(outputs, dict) else float(outputs)


def train_rate(
    make_module: Callable[[], L.LightningModule],
    samples: list[dict[str, Any]],
    collate_fn: Callable | None,
    device: str,
    batch: int,
    steps: int,
    warmup: int,
    gradient_clip_val: float | None = None,
) -> dict[str, Any]:
    """Steps/s of ``warmup + steps`` training steps of ``make_module()`` in a Lightning Trainer on ``device``."""
    precision = "32-true"
    if device == "cuda":
        precision = "bf16-mixed" if autocast_dtype() == torch.bfloat16 else "16-mixed"
    workers = min(loader_workers(), 4) if device == "cuda" else 0
    loader = DataLoader(
        RepeatedSamples(samples, (warmup + steps) * batch),
        batch_size=batch,
        collate_fn=collate_fn,
        num_workers=workers,
        pin_memory=device == "cuda",
        persistent_workers=False,
    )
    timer = StepTimer(warmup, device)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = L.Trainer(
            accelerator="gpu" if device == "cuda" else "cpu",
            devices=1,
            precision=precision,
            max_epochs=1,
            max_steps=warmup + steps,
            gradient_clip_val=gradient_clip_val,
            limit_val_batches=0,
            num_sanity_val_steps=0,
            logger=False,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            callbacks=[timer],
            default_root_dir=tmp,
        )
        trainer.fit(make_module(), train_dataloaders=loader)
    seconds = timer.end - timer.start
    return {
        "steps_per_s": timer.steps / seconds,
        "samples_per_s": timer.steps * batch / seconds,
        "seconds": seconds,
        "steps": timer.steps,
        "warmup_steps": warmup,
        "batch": batch,
        "precision": precision,
        "loader_workers": workers,
        "loss": timer.loss,
        "loss_finite": math.isfinite(timer.loss),
        "peak_gpu_mib": peak_mib(device),
    }


def fitting_batch(measure: Callable[[int], dict[str, Any]], batch: int, device: str) -> dict[str, Any]:
    """``measure(batch)``, halving the batch while the GPU runs out of memory."""
    requested = batch
    while True:
        try:
            return {**measure(batch), "requested_batch": requested}
        except torch.cuda.OutOfMemoryError:
            if device != "cuda" or batch == 1:
                raise
        # Out of the handler, so that the failed attempt's tensors are no longer referenced by its traceback.
        gc.collect()
        torch.cuda.empty_cache()
        print(f"    batch {batch} does not fit the GPU; trying {batch // 2}", flush=True)
        batch //= 2


def detector_train(args: argparse.Namespace, device: str) -> dict[str, Any]:
    batch = args.det_batch if device == "cuda" else args.det_cpu_batch
    steps, warmup = (args.steps, args.warmup) if device == "cuda" else (args.cpu_steps, args.cpu_warmup)

    def make() -> DetectorModule:
        net = RTMDet.from_preset(args.det_preset, num_classes=1)
        # conf/detector/recipe/paper.yaml's optimizer; the warm-up cosine changes nothing per step.
        return DetectorModule(net, optimizer=partial(torch.optim.AdamW, lr=2e-3, weight_decay=0.05))

    def measure(b: int) -> dict[str, Any]:
        return train_rate(make, detector_samples(args.det_size, min(b, 8)), collate, device, b, steps, warmup)

    return fitting_batch(measure, batch, device)


def pose_train(args: argparse.Namespace, device: str) -> dict[str, Any]:
    batch = args.pose_batch if device == "cuda" else args.pose_cpu_batch
    steps, warmup = (args.steps, args.warmup) if device == "cuda" else (args.cpu_steps, args.cpu_warmup)

    def make() -> PoseModule:
        net = RTMPose.from_preset(args.pose_preset, input_size=args.pose_size, num_keypoints=2)
        return PoseModule(net, optimizer=partial(torch.optim.AdamW, lr=1e-4, weight_decay=0.05))

    def measure(b: int) -> dict[str, Any]:
        samples = pose_samples(args.pose_size, min(b, 16))
        return train_rate(make, samples, None, device, b, steps, warmup, POSE_GRADIENT_CLIP)

    return fitting_batch(measure, batch, device)


# -- BAAT frames/s -----------------------------------------------------------------------------------------------
def tiling_settings(args: argparse.Namespace) -> TilingSettings:
    return TilingSettings(
        strategy="baat",
        slice_size=args.slice,
        overlap=0.2,
        full_frame_pass=True,
        coarse_score=0.001,
        steer_threshold=None,
        delta=5.0,
        max_iter=100,
        score_threshold=0.001,  # random weights: see the module docstring
        max_detections=args.max_detections,
    )


def make_frames(args: argparse.Namespace, folder: Path, count: int) -> SynLocDataset:
    width, height = args.frame_size
    workers = max(1, min(count, loader_workers()))
    generate(folder, "test", count, width, height, supersample=1, workers=workers, progress=False)
    return SynLocDataset(folder, "test")


def baat_rate(args: argparse.Namespace, dataset: SynLocDataset, device: str) -> dict[str, Any]:
    """Frames/s of the Localizer (detection and localization passes) on ``device``, after ``--warmup-frames``."""
    frames = args.frames if device == "cuda" else args.cpu_frames
    detector = RTMDet.from_preset(args.det_preset, num_classes=1)
    pose = RTMPose.from_preset(args.pose_preset, input_size=args.pose_size, num_keypoints=2)
    if device == "cuda":
        pose = pose.to(memory_format=torch.channels_last)  # as orchestration.models builds the localizer
    localizer = Localizer(
        tiling_settings(args),
        detector=detector,
        pose=pose,
        detector_input_size=args.det_size,
        detector_batch_size=16,
        pose_batch_size=256,
        frames_per_batch=4,
        num_workers=max(1, min(loader_workers(), frames)),
        device=device,
        autocast=device == "cuda",
        progress=False,
    )
    if args.warmup_frames:
        localizer.run(dataset, list(range(args.warmup_frames)))
    localizer.stats = LocalizerStats()
    indices = list(range(args.warmup_frames, args.warmup_frames + frames))
    synchronize(device)
    reset_peak(device)
    start = time.perf_counter()
    results = localizer.run(dataset, indices)
    synchronize(device)
    seconds = time.perf_counter() - start
    summary = localizer.stats.summary()
    return {
        "frames_per_s": frames / seconds,
        "seconds": seconds,
        "frames": frames,
        "warmup_frames": args.warmup_frames,
        "autocast": device == "cuda",
        "detect_frames_per_s": summary["detect_frames_per_second"],
        "localize_frames_per_s": summary["localize_frames_per_second"],
        "windows_per_frame": summary["detect_windows_per_frame"],
        "baat_iterations_per_frame": summary.get("detect_baat_iterations_per_frame", 0.0),
        "baat_ms_per_frame": summary.get("detect_baat_ms_per_frame", 0.0),
        "boxes_per_frame": summary["detect_detections_per_frame"],
        "results": len(results),
        "loader_workers": localizer.num_workers,
        "peak_gpu_mib": peak_mib(device),
    }


# -- the dry run ---------------------------------------------------------------------------------------------------
def dryrun(args: argparse.Namespace) -> dict[str, Any]:
    """Wall time of the seven-arm dry run on the GPU, from an empty stage cache (outputs, cache and MLflow database in
    a temporary folder, as ``make paper-dryrun`` empties its own), its log beside the JSON report."""
    if not (ROOT / "conf" / "scale" / "paper_dryrun.yaml").is_file():
        raise FileNotFoundError("conf/scale/paper_dryrun.yaml not found: the dry run's scale is not in this tree")
    log_path = args.out.with_name("dryrun.log")
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp, log_path.open("w") as log_file:
        work = Path(tmp)
        paths = [f"paths.outputs_dir={work / 'outputs'}", f"paths.cache_dir={work / 'cache'}"]
        command = [sys.executable, "-m", "synloc_exp", *DRYRUN, *paths, f"hydra.sweep.dir={work / 'sweep'}"]
        env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{work / 'mlflow.db'}"}
        start = time.perf_counter()
        try:
            rc = subprocess.run(
                command, cwd=ROOT, env=env, stdout=log_file, stderr=subprocess.STDOUT, timeout=args.dryrun_timeout
            ).returncode
        except subprocess.TimeoutExpired:
            rc = None
        seconds = time.perf_counter() - start
        report = ""
        if rc == 0 and importlib.util.find_spec("synloc_exp.reporting.dryrun") is not None:
            # The per-stage figures of `make paper-dryrun`, into the log; the wall time above does not wait for it.
            report_cmd = [sys.executable, "-m", "synloc_exp.reporting.dryrun", str(work / "sweep")]
            report_cmd += ["--cache-dir", str(work / "cache"), "--tracking-uri", env["MLFLOW_TRACKING_URI"]]
            report_cmd += ["--wall-s", str(round(seconds))]
            done = subprocess.run(report_cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
            report = done.stdout + done.stderr
            log_file.write(report)
    if rc != 0:
        tail = "".join(log_path.read_text(errors="replace").splitlines(keepends=True)[-15:])
        reason = f"timed out after {args.dryrun_timeout} s" if rc is None else f"exit status {rc}"
        raise RuntimeError(f"{' '.join(DRYRUN)}: {reason} (log {log_path}):\n{tail}")
    if report:
        print(report, flush=True)
    return {"seconds": seconds, "command": " ".join(DRYRUN), "log": str(log_path), "peak_gpu_mib": None}


# -- the report ------------------------------------------------------------------------------------------------
FIGURES: list[tuple[str, str, list[tuple[str, str]]]] = [
    ("detector_train", "RTMDet training", [("steps_per_s", "steps/s"), ("samples_per_s", "images/s")]),
    ("pose_train", "RTMPose training", [("steps_per_s", "steps/s"), ("samples_per_s", "crops/s")]),
    ("baat_4k", "BAAT end to end", [("frames_per_s", "frames/s"), ("detect_frames_per_s", "frames/s (detect)")]),
    ("dryrun", "dry run (7 arms)", [("seconds", "s")]),
]
LABELS = {name: label for name, label, _ in FIGURES}


def table_rows(figures: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per printed figure: ``figure, metric, unit, gpu, cpu, gpu_over_cpu, gpu_peak_mib``."""
    rows = []
    for name, _, metrics in FIGURES:
        if name not in figures:
            continue
        gpu, cpu = figures[name].get("gpu") or {}, figures[name].get("cpu") or {}
        for key, unit in metrics:
            g, c = gpu.get(key), cpu.get(key)
            ratio = g / c if isinstance(g, float) and isinstance(c, float) and c > 0 else None
            rows.append(
                {
                    "figure": name,
                    "metric": key,
                    "unit": unit,
                    "gpu": g,
                    "cpu": c,
                    "gpu_over_cpu": ratio,
                    "gpu_peak_mib": gpu.get("peak_gpu_mib"),
                }
            )
    return rows


def fmt(value: Any, spec: str = ".4g") -> str:
    return "-" if value is None else format(value, spec)


def print_table(rows: list[dict[str, Any]], info: dict[str, Any]) -> None:
    gpu = f"GPU ({info.get('gpu_precision', 'none')})" if info["cuda_available"] else "GPU (none)"
    header = (
        f"{'figure':<16} {'metric':<20} {'unit':<18} {gpu:>18} {'CPU (fp32)':>12} {'GPU/CPU':>9} {'GPU peak MiB':>13}"
    )
    print("\n" + header + "\n" + "-" * len(header))
    for r in rows:
        print(
            f"{r['figure']:<16} {r['metric']:<20} {r['unit']:<18} {fmt(r['gpu']):>18} {fmt(r['cpu']):>12} "
            f"{fmt(r['gpu_over_cpu'], '.1f'):>9} {fmt(r['gpu_peak_mib'], '.0f'):>13}"
        )


def describe(result: dict[str, Any]) -> str:
    keys = ("batch", "precision", "steps", "loss", "frames", "windows_per_frame", "baat_iterations_per_frame")
    keys += ("baat_ms_per_frame", "boxes_per_frame", "peak_gpu_mib")
    return ", ".join(
        f"{k} {fmt(result[k]) if isinstance(result[k], float) else result[k]}"
        for k in keys
        if result.get(k) is not None
    )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    for name in ("lightning", "lightning.pytorch", "lightning.fabric"):
        logging.getLogger(name).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", ".*does not have many workers.*")
    warnings.filterwarnings("ignore", ".*GPU available but not used.*")
    warnings.filterwarnings("ignore", ".*no `val_dataloader`.*")
    warnings.filterwarnings("ignore", ".*LeafSpec.*is deprecated.*")
    info = device_info()
    print(
        f"torch {info['torch']} (CUDA build {info['cuda_build']}), lightning {info['lightning']}; CPU {info['cpu']}, "
        f"{info['cpu_affinity']} of {info['cpu_count']} cores usable, {info['torch_threads']} torch threads"
    )
    columns = ["cpu"]
    no_gpu = False
    if info["cuda_available"] and not args.cpu_only:
        print(
            f"GPU {info['gpu']}, {info['gpu_memory_gib']} GiB, capability {info['gpu_capability']}, "
            f"bf16 {info['bf16_supported']}: training in {info['gpu_precision']}, inference under autocast"
        )
        columns = ["cuda", "cpu"]
    elif not args.cpu_only:
        no_gpu = True
        print("no CUDA device on this machine: the GPU column is not measured (the CPU column is)")
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    settings["tiling"] = asdict(tiling_settings(args))
    report: dict[str, Any] = {"device": info, "settings": settings, "figures": {}, "table": []}
    failures = 0

    def record(name: str, column: str, measure: Callable[[], dict[str, Any]]) -> None:
        nonlocal failures
        where = "GPU" if column == "cuda" else "CPU"
        print(f"  {LABELS[name]} on the {where} ...", flush=True)
        entry = report["figures"].setdefault(name, {})
        try:
            result = measure()
            print(f"    {describe(result)}", flush=True)
        except Exception as error:  # a row that fails is reported, the others still run
            failures += 1
            result = {"error": f"{type(error).__name__}: {error}"}
            print(f"    failed: {result['error']}", flush=True)
        entry["gpu" if column == "cuda" else "cpu"] = result
        report["table"] = table_rows(report["figures"])
        write_json(args.out, report, indent=1)
        if column == "cuda":
            torch.cuda.empty_cache()

    for column in columns:
        record("detector_train", column, partial(detector_train, args, column))
    for column in columns:
        record("pose_train", column, partial(pose_train, args, column))
    with tempfile.TemporaryDirectory() as tmp:
        count = args.warmup_frames + max(args.frames if "cuda" in columns else 0, args.cpu_frames)
        width, height = args.frame_size
        print(f"  generating {count} synthetic {width}x{height} frames ...", flush=True)
        dataset = make_frames(args, Path(tmp), count)
        for column in columns:
            record("baat_4k", column, partial(baat_rate, args, dataset, column))
    if args.dryrun:
        if "cuda" in columns:
            record("dryrun", "cuda", partial(dryrun, args))
        else:
            print("  dry run: skipped (no GPU; on the CPU it is `make paper-dryrun`)")
        report["figures"].setdefault("dryrun", {})["cpu"] = {"note": "not run here: make paper-dryrun on the CPU"}
    report["table"] = table_rows(report["figures"])
    write_json(args.out, report, indent=1)
    print_table(report["table"], info)
    print(
        f"\nBAAT on random weights: tiling.score_threshold 0.001, at most {args.max_detections} boxes per frame "
        "(tiling.max_detections); CPU figures are float32 with few steps.\n"
        f"wrote {args.out}"
    )
    if failures:
        return 1
    if no_gpu:
        print("no CUDA device: only the CPU column was measured (exit status 2; --cpu-only exits 0)")
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
