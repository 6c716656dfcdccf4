"""Batched detector inference over many images or crops at once, and loading a trained detector.

Each input is letterboxed (:func:`synloc_exp.boxes.letterbox`), decoded with the same
:func:`~synloc_exp.models.detection.postprocess` and mapped back with the same
:func:`~synloc_exp.models.detection.boxes_to_image` as validation, so training and inference see identical
pixels and boxes. On CUDA the networks may run under autocast (:func:`inference_autocast`: bfloat16 where the
GPU has it, else float16), their outputs cast to float32 before decoding; elsewhere they run in float32.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from synloc_exp.boxes import letterbox
from synloc_exp.inference.checkpoints import read_network
from synloc_exp.models.detection import boxes_to_image, postprocess
from synloc_exp.models.rtmdet import RTMDet
from synloc_exp.models.yolo26 import NETWORK as YOLO26_NETWORK
from synloc_exp.models.yolo26 import YOLO26


def autocast_dtype() -> torch.dtype:
    """The half-precision type of mixed precision on this machine's GPU: bfloat16 where it computes in it
    (Ampere and later: float32's range, so no loss scaling), else float16."""
    return torch.bfloat16 if torch.cuda.is_available() and torch.cuda.is_bf16_supported() else torch.float16


def on_cuda(device: torch.device | str) -> bool:
    return torch.device(device).type == "cuda"


def inference_autocast(device: torch.device | str, enabled: bool = True) -> contextlib.AbstractContextManager:
    """``torch.autocast("cuda", dtype=autocast_dtype())`` when ``enabled`` and ``device`` is a GPU; else a
    no-op, so that inference elsewhere stays in float32, bit for bit."""
    if enabled and on_cuda(device):
        return torch.autocast("cuda", dtype=autocast_dtype())
    return contextlib.nullcontext()


def _net(model: nn.Module) -> RTMDet | YOLO26:
    net = getattr(model, "net", model)
    if not isinstance(net, RTMDet | YOLO26):
        raise TypeError(f"detect expects an RTMDet, a YOLO26 or a module with .net, got {type(model).__name__}")
    return net


@torch.inference_mode()
def detect(
    model: nn.Module,
    images_or_crops: Sequence[np.ndarray],
    input_size: int,
    score_threshold: float = 0.001,
    batch_size: int = 16,
    iou_threshold: float = 0.65,
    max_detections: int = 300,
    device: torch.device | str | None = None,
    autocast: bool = False,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Run the detector on many images or crops of any sizes; one forward pass per chunk of ``batch_size``.

    Args:
        model: an ``RTMDet`` or a ``YOLO26`` (or a ``DetectorModule``); put in eval mode here.
        images_or_crops: (H_i, W_i, 3) uint8 RGB arrays.
        input_size: letterbox size (a multiple of 32).
        device: where to run; default the model's device.
        autocast: run the network under :func:`inference_autocast` (on CUDA only).

    Returns per input ``(boxes (N, 4) float32 xyxy in that input's pixels, clipped to it, scores (N,)
    float32)``, best score first.
    """
    net = _net(model).eval()
    device = torch.device(device) if device is not None else next(net.parameters()).device
    results: list[tuple[np.ndarray, np.ndarray]] = []
    for start in range(0, len(images_or_crops), batch_size):
        chunk = images_or_crops[start : start + batch_size]
        boxed = [letterbox(np.ascontiguousarray(im), input_size) for im in chunk]
        batch = torch.from_numpy(np.stack([b[0] for b in boxed])).to(device, non_blocking=True).permute(0, 3, 1, 2)
        with inference_autocast(device, autocast):
            output = net(batch)
        logits, predicted = output.cls_logits.float(), output.boxes.float()
        dets = postprocess(logits, predicted, score_threshold, iou_threshold, max_detections)
        for (boxes, scores, _), (_, scale), image in zip(dets, boxed, chunk, strict=True):
            boxes = boxes_to_image(boxes, scale, image.shape[1], image.shape[0])
            results.append((boxes.cpu().numpy().astype(np.float32), scores.cpu().numpy().astype(np.float32)))
    return results


def load_detector(checkpoint: str | os.PathLike, map_location: str | torch.device = "cpu") -> RTMDet | YOLO26:
    """The network of a ``DetectorModule`` Lightning checkpoint (its ``detector_net`` config + weights),
    in eval mode. Takes the EMA weights when the module kept an EMA. A YOLO26 config says so (``network``);
    any other is an RTMDet's."""
    config, state = read_network(checkpoint, "detector_net", "detector", map_location=map_location, weights_only=False)
    net = YOLO26.from_config(config) if config.get("network") == YOLO26_NETWORK else RTMDet(**config)
    net.load_state_dict(state)
    return net.eval()
