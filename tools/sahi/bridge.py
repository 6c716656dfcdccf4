"""The project venv's side of the comparison with SAHI's own sliced prediction (``tools/sahi/reference.py``).

Used by ``benchmarks/bench_sahi.py`` and ``tests/test_sahi_upstream.py``, which load this file by path. SAHI lives in
the side venv of ``make sahi-venv`` (``SYNLOC_SAHI_PYTHON``, default ``/tmp/venv-sahi/bin/python``); frames, the
network and the settings go to it through files in a job folder, and its detections and timings come back the same
way (see :func:`write_job`, :func:`run_sahi`).

The arm compared is the B1 tiling (``conf/tiling/sahi.yaml``): the SAHI grid, the full-frame pass and NMS/IOU 0.5,
class-agnostic, over ``Localizer.detect_frames``. :data:`DIFFERENCES` lists where SAHI's postprocessing can
differ from the project's merge on the same detections; :func:`agreement` measures it.
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from synloc_exp.boxes import letterbox
from synloc_exp.inference.checkpoints import read_network
from synloc_exp.inference.localizer import Localizer
from synloc_exp.models.cspnext import fuse_conv_bn
from synloc_exp.models.rtmdet import RTMDet
from synloc_exp.orchestration.models import build_localizer
from synloc_exp.tiling import pairwise_overlap, sahi_grid

SAHI_PYTHON = Path(os.environ.get("SYNLOC_SAHI_PYTHON", "/tmp/venv-sahi/bin/python"))
REFERENCE = Path(__file__).resolve().with_name("reference.py")
SAHI_MERGE = {"nms": "NMS", "greedynmm": "GREEDYNMM"}
RTMDET_TARGET = "synloc_exp.models.rtmdet.RTMDet"
# An untrained network's score threshold keeps about this many raw boxes per network input (see score_floor).
BOXES_PER_INPUT = 20

# Where SAHI 0.12.8's get_sliced_prediction, on the same network outputs, can differ from the B1 arm.
DIFFERENCES = (
    "SAHI's NMS compares float32 copies of the shifted boxes (ObjectPredictionList.tonumpy), the project float64: "
    "a pair within ~1e-6 of the 0.5 threshold, or two equal scores whose boxes differ below float32's spacing "
    "(6e-5 px at 960, 2.4e-4 px at 3840), can be resolved the other way",
    "SAHI keeps every merged box; the arm keeps the best tiling.max_detections per frame (SAHI's are cut to as many)",
    "SAHI runs the full-frame pass only when a frame has more than one slice; the arm whenever full_frame_pass is set",
    "SAHI clips each box to the full image's size in slice coordinates and truncates shifts to int: no effect here "
    "(the decode clips boxes to their slice, shifts are whole pixels); it excludes no box at slice borders",
)


def sahi_available() -> bool:
    return SAHI_PYTHON.exists()


def calibrate_batchnorm(
    net: nn.Module, images: Sequence[np.ndarray], input_size: int, batch_size: int = 16
) -> nn.Module:
    """Set every BatchNorm's running statistics to their average over ``images`` (letterboxed to ``input_size``,
    ``batch_size`` at a time).

    An untrained network's BatchNorms hold identity statistics, under which activations fade layer by layer and
    every anchor of every input gets about the prior score; with statistics of real activations the outputs
    depend on the pixels, as a trained detector's do. Inputs unlike the calibration ones drive such a network to
    saturated scores, hence statistics over all the frames compared. Returns ``net`` in eval mode.
    """
    norms = [m for m in net.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    momenta = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # a cumulative average over the batches
    net.train()
    with torch.no_grad():
        for start in range(0, len(images), batch_size):
            chunk = [letterbox(np.ascontiguousarray(im), input_size)[0] for im in images[start : start + batch_size]]
            net(torch.from_numpy(np.stack(chunk)).permute(0, 3, 1, 2))
    for m, momentum in zip(norms, momenta, strict=True):
        m.momentum = momentum
    return net.eval()


def network_inputs(frame: np.ndarray, localizer: Localizer) -> list[np.ndarray]:
    """The images the B1 arm sends through the network for ``frame`` (H, W, 3): its SAHI-grid windows, then the
    whole frame when ``tiling.full_frame_pass``."""
    t = localizer.tiling
    windows = sahi_grid(frame.shape[1], frame.shape[0], t.slice_size, t.overlap)
    crops = [frame[y1:y2, x1:x2] for x1, y1, x2, y2 in windows]
    return crops + [frame] if t.full_frame_pass else crops


@torch.inference_mode()
def score_floor(
    net: nn.Module, images: Sequence[np.ndarray], input_size: int, boxes_per_input: int, batch_size: int = 16
) -> float:
    """The score of the ``boxes_per_input * len(images)``-th best anchor over ``images`` (each letterboxed to
    ``input_size``, ``batch_size`` at a time): a score threshold that keeps about ``boxes_per_input`` raw boxes per
    network input. (The scores of the calibration forwards will not do: each batch is normalized by its own
    statistics there, and they come out lower.)"""
    net = net.eval()
    scores = []
    for start in range(0, len(images), batch_size):
        chunk = [letterbox(np.ascontiguousarray(im), input_size)[0] for im in images[start : start + batch_size]]
        logits = net(torch.from_numpy(np.stack(chunk)).permute(0, 3, 1, 2)).cls_logits
        scores.append(logits.float().sigmoid().amax(-1).reshape(-1).numpy())
    ranked = np.sort(np.concatenate(scores))[::-1]
    return float(ranked[min(boxes_per_input * len(images), len(ranked)) - 1])


@dataclass(frozen=True)
class Arm:
    """The B1 arm set up for the comparison: its localizer (detector in place, score threshold possibly lowered),
    the network with its ``RTMDet`` constructor arguments, and whether the weights are trained ones."""

    localizer: Localizer
    net: RTMDet
    rtmdet_kwargs: dict
    trained: bool


def b1_arm(
    cfg: DictConfig, frames: Sequence[np.ndarray], checkpoint: str | os.PathLike | None = None, seed: int = 0
) -> Arm:
    """``build_localizer(cfg)`` with the detector of ``checkpoint`` (a trained detector stage's), or else the config's
    network from ``seed`` with BatchNorm statistics of the network inputs of ``frames`` (:func:`calibrate_batchnorm`).

    A trained detector runs at the tiling's score threshold. An untrained one scores lower: its threshold is lowered
    to :func:`score_floor` (:data:`BOXES_PER_INPUT` raw boxes per network input of ``frames``), as the comparison
    needs detections."""
    localizer = build_localizer(cfg)
    if checkpoint is not None:
        kwargs, state = read_network(checkpoint, "detector_net", "detector", weights_only=False)
        if kwargs.get("network") is not None:
            raise ValueError(
                f"{checkpoint}: detector_net: expected an RTMDet's settings, got network={kwargs['network']!r}"
            )
        net = RTMDet(**kwargs)
        net.load_state_dict(state)
    else:
        kwargs = OmegaConf.to_container(cfg.detector.net, resolve=True)
        target = kwargs.pop("_target_", None)
        if target != RTMDET_TARGET:
            raise ValueError(f"detector.net._target_: expected {RTMDET_TARGET} for the SAHI comparison, got {target!r}")
        torch.manual_seed(seed)
        net = RTMDet(**kwargs)
    if checkpoint is None:
        inputs = [image for frame in frames for image in network_inputs(frame, localizer)]
        size, batch = localizer.detector_input_size, localizer.detector_batch_size
        calibrate_batchnorm(net, inputs, size, batch_size=batch)
        floor = score_floor(net, inputs, size, BOXES_PER_INPUT, batch_size=batch)
        localizer.tiling = replace(localizer.tiling, score_threshold=min(localizer.tiling.score_threshold, floor))
    # The arm's own inference folds the BatchNorms (build_localizer does); SAHI wraps the network as trained.
    localizer.detector = fuse_conv_bn(copy.deepcopy(net).eval())
    localizer.progress = False
    return Arm(localizer=localizer, net=net, rtmdet_kwargs=kwargs, trained=checkpoint is not None)


def sahi_settings(localizer: Localizer, threads: int | None = None) -> dict:
    """The arguments of SAHI's sliced prediction and of the wrapped detector that reproduce ``localizer``'s tiling."""
    t = localizer.tiling
    if t.strategy != "sahi":
        raise ValueError(f"tiling.strategy: SAHI's sliced prediction is the 'sahi' strategy, got {t.strategy!r}")
    if t.merge_method not in SAHI_MERGE:
        raise ValueError(f"tiling.merge_method: expected one of {sorted(SAHI_MERGE)} for SAHI, got {t.merge_method!r}")
    return {
        "slice_size": int(t.slice_size),
        "overlap": float(t.overlap),
        "perform_standard_pred": bool(t.full_frame_pass),
        "postprocess_type": SAHI_MERGE[t.merge_method],
        "postprocess_match_metric": t.merge_metric.upper(),
        "postprocess_match_threshold": float(t.merge_threshold),
        "postprocess_class_agnostic": True,  # merge_detections' default, as detect_frames calls it
        "score_threshold": float(t.score_threshold),
        "input_size": int(localizer.detector_input_size),
        "nms_iou": float(localizer.detector_nms_iou),
        "max_detections": int(localizer.detector_max_detections),
        "threads": int(threads or torch.get_num_threads()),
        # Untrained weights give denormal activations, whose slow path on x86 would dominate both sides' time.
        "flush_denormal": True,
    }


def write_job(
    job: Path,
    frames: Sequence[np.ndarray],
    warmup: np.ndarray,
    net: RTMDet,
    rtmdet_kwargs: dict,
    settings: dict,
    batch_sizes: Sequence[int],
    rounds: int = 1,
) -> Path:
    """Write what ``reference.py predict`` reads into ``job``: ``frames.npz`` (the frames and the warm-up image),
    ``detector.pt`` (``RTMDet(**rtmdet_kwargs)`` and ``net``'s state dict) and ``settings.json`` (``settings``,
    the frame count, SAHI's ``batch_size`` of each timed loop and how many ``rounds`` each is timed, best kept)."""
    if not isinstance(net, RTMDet):
        raise TypeError(f"write_job: the SAHI side rebuilds an RTMDet, got {type(net).__name__}")
    job.mkdir(parents=True, exist_ok=True)
    np.savez(job / "frames.npz", warmup=warmup, **{f"frame_{i}": f for i, f in enumerate(frames)})
    torch.save({"rtmdet": dict(rtmdet_kwargs), "state_dict": net.state_dict()}, job / "detector.pt")
    full = {**settings, "frames": len(frames), "batch_sizes": [int(b) for b in batch_sizes], "rounds": int(rounds)}
    (job / "settings.json").write_text(json.dumps(full, indent=1))
    return job


def _run(args: Sequence[str], timeout: float) -> None:
    proc = subprocess.run([str(SAHI_PYTHON), str(REFERENCE), *args], capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(
            f"{REFERENCE.name} {' '.join(args)} failed in {SAHI_PYTHON}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
        )


@dataclass(frozen=True)
class SahiRun:
    """What ``reference.py predict`` measured: per SAHI batch size, each frame's ``(boxes (N, 4), scores (N,))``,
    the seconds of the best timed loop over the frames and the network inputs per frame; each frame's slices
    (S, 4); SAHI's version and postprocess backend."""

    detections: dict[int, list[tuple[np.ndarray, np.ndarray]]]
    seconds: dict[int, float]
    inputs_per_frame: dict[int, float]
    slices: list[np.ndarray]
    version: str
    backend: str


def run_sahi(job: Path, timeout: float = 600) -> SahiRun:
    """Run ``reference.py predict`` on a :func:`write_job` folder and read its outputs."""
    _run(["predict", str(job)], timeout)
    settings = json.loads((job / "settings.json").read_text())
    report = json.loads((job / "sahi_run.json").read_text())
    n = int(settings["frames"])
    with np.load(job / "sahi_results.npz") as found, np.load(job / "sahi_slices.npz") as cut:
        detections = {
            int(b): [(found[f"b{b}_f{i}_boxes"], found[f"b{b}_f{i}_scores"]) for i in range(n)]
            for b in settings["batch_sizes"]
        }
        slices = [cut[f"f{i}"] for i in range(n)]
    runs = {int(r["batch_size"]): r for r in report["runs"]}
    return SahiRun(
        detections=detections,
        seconds={b: float(r["seconds"]) for b, r in runs.items()},
        inputs_per_frame={b: float(r["inputs_per_frame"]) for b, r in runs.items()},
        slices=slices,
        version=report["sahi_version"],
        backend=report["postprocess_backend"],
    )


def sahi_grids(cases: Sequence[dict], work: Path, timeout: float = 120) -> list[np.ndarray]:
    """``sahi.slicing.get_slice_bboxes`` for each ``{"width", "height", "slice_size", "overlap"}``: (S, 4) int64."""
    work.mkdir(parents=True, exist_ok=True)
    (work / "grid_cases.json").write_text(json.dumps(list(cases)))
    _run(["grid", str(work / "grid_cases.json"), str(work / "grid_windows.json")], timeout)
    windows = json.loads((work / "grid_windows.json").read_text())
    return [np.asarray(w, dtype=np.int64).reshape(-1, 4) for w in windows]


def agreement(
    ours: Sequence[tuple[np.ndarray, np.ndarray]],
    theirs: Sequence[tuple[np.ndarray, np.ndarray]],
    cap: int | None = None,
    min_iou: float = 0.99,
    score_tolerance: float = 1e-4,
) -> dict[str, float]:
    """How many of SAHI's boxes the arm found, frame by frame.

    SAHI's boxes (the first ``cap`` of each frame, in its order: score descending) are matched one to one, each
    to the unmatched box of ours that overlaps it most among those with IoU >= ``min_iou`` and a score within
    ``score_tolerance``.

    Returns ``matched``, ``sahi_boxes``, ``our_boxes``, ``share_of_sahi``, ``share_of_ours`` (1 where a side has no
    box), and over the matched pairs ``max_box_diff_px`` and ``max_score_diff``.
    """
    if len(ours) != len(theirs):
        raise ValueError(f"agreement: {len(ours)} frames of ours against {len(theirs)} of SAHI's")
    matched = n_ours = n_theirs = 0
    box_diff = score_diff = 0.0
    for (our_boxes, our_scores), (their_boxes, their_scores) in zip(ours, theirs, strict=True):
        their_boxes = np.asarray(their_boxes, dtype=np.float64).reshape(-1, 4)[:cap]
        their_scores = np.asarray(their_scores, dtype=np.float64).reshape(-1)[:cap]
        our_boxes = np.asarray(our_boxes, dtype=np.float64).reshape(-1, 4)
        our_scores = np.asarray(our_scores, dtype=np.float64).reshape(-1)
        n_ours += len(our_boxes)
        n_theirs += len(their_boxes)
        overlap = pairwise_overlap(their_boxes, our_boxes, "iou")
        close = (overlap >= min_iou) & (np.abs(their_scores[:, None] - our_scores[None, :]) < score_tolerance)
        free = np.ones(len(our_boxes), dtype=bool)
        for m in range(len(their_boxes)):
            candidates = np.flatnonzero(close[m] & free)
            if candidates.size == 0:
                continue
            k = candidates[np.argmax(overlap[m, candidates])]
            free[k] = False
            matched += 1
            box_diff = max(box_diff, float(np.abs(their_boxes[m] - our_boxes[k]).max()))
            score_diff = max(score_diff, abs(float(their_scores[m] - our_scores[k])))
    return {
        "matched": float(matched),
        "sahi_boxes": float(n_theirs),
        "our_boxes": float(n_ours),
        "share_of_sahi": matched / n_theirs if n_theirs else 1.0,
        "share_of_ours": matched / n_ours if n_ours else 1.0,
        "max_box_diff_px": box_diff,
        "max_score_diff": score_diff,
    }
