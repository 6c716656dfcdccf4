"""Letterboxing, decoding and batched inference over many images or crops at once.

Letterboxing here is resize-to-fit then pad at the bottom and right (the image stays at the top-left
corner), so mapping a box back to the image is a division by the per-axis resize factors and never needs an
offset. Training (the crop and frame caches) and inference resize with this same function, so the two see
identically interpolated pixels.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn
from torchvision.ops import batched_nms

from synloc_exp.detector.net import YOLODetector

PAD_VALUE = 114


def fit_scale(width: int, height: int, size: int) -> tuple[float, float, int, int]:
    """Per-axis factors (sx, sy) and the resized (w, h) that fit a (width, height) image in size x size."""
    ratio = size / max(width, height)
    new_w, new_h = max(1, min(size, round(width * ratio))), max(1, min(size, round(height * ratio)))
    return new_w / width, new_h / height, new_w, new_h


def resize_to_fit(image: np.ndarray, size: int) -> tuple[np.ndarray, tuple[float, float]]:
    """Resize (H, W, 3) so the long side is ``size`` (area filter when shrinking) -> (image, (sx, sy))."""
    height, width = image.shape[:2]
    sx, sy, new_w, new_h = fit_scale(width, height, size)
    if (new_w, new_h) == (width, height):
        return image, (1.0, 1.0)
    interp = cv2.INTER_AREA if new_w < width else cv2.INTER_LINEAR
    return cv2.resize(image, (new_w, new_h), interpolation=interp), (sx, sy)


def letterbox(image: np.ndarray, size: int) -> tuple[np.ndarray, tuple[float, float]]:
    """(H, W, 3) uint8 -> (size, size, 3) uint8 canvas with the resized image at the top-left, and (sx, sy)."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"letterbox expects an (H, W, 3) image, got shape {image.shape}")
    resized, scale = resize_to_fit(image, size)
    canvas = np.full((size, size, 3), PAD_VALUE, dtype=np.uint8)
    canvas[: resized.shape[0], : resized.shape[1]] = resized
    return canvas, scale


def postprocess(
    cls_logits: torch.Tensor,
    boxes: torch.Tensor,
    score_threshold: float = 0.001,
    iou_threshold: float = 0.65,
    max_detections: int = 300,
    pre_nms_topk: int = 1000,
) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """Dense predictions -> per image (boxes (N, 4) xyxy, scores (N,), labels (N,)), N <= max_detections.

    cls_logits (B, A, C), boxes (B, A, 4) in network-input pixels. Each anchor keeps its best class; the
    ``pre_nms_topk`` best anchors above ``score_threshold`` go through class-wise NMS.
    """
    scores_all, labels_all = cls_logits.float().sigmoid().max(-1)
    out = []
    for scores, labels, image_boxes in zip(scores_all, labels_all, boxes.float(), strict=True):
        keep = scores > score_threshold
        scores, labels, image_boxes = scores[keep], labels[keep], image_boxes[keep]
        if scores.numel() > pre_nms_topk:
            top = scores.topk(pre_nms_topk).indices
            scores, labels, image_boxes = scores[top], labels[top], image_boxes[top]
        keep = batched_nms(image_boxes, scores, labels, iou_threshold)[:max_detections]
        out.append((image_boxes[keep], scores[keep], labels[keep]))
    return out


def _net(model: nn.Module) -> YOLODetector:
    net = getattr(model, "net", model)
    if not isinstance(net, YOLODetector):
        raise TypeError(f"detect expects a YOLODetector or a module with .net, got {type(model).__name__}")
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
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Run the detector on many images or crops of any sizes; one forward pass per chunk of ``batch_size``.

    Args:
        model: a ``YOLODetector`` (or a ``DetectorModule``); put in eval mode here.
        images_or_crops: (H_i, W_i, 3) uint8 RGB arrays.
        input_size: letterbox size (a multiple of 32).
        device: where to run; default the model's device.

    Returns per input ``(boxes (N, 4) float32 xyxy in that input's pixels, clipped to it, scores (N,)
    float32)``, best score first.
    """
    net = _net(model).eval()
    device = torch.device(device) if device is not None else next(net.parameters()).device
    results: list[tuple[np.ndarray, np.ndarray]] = []
    for start in range(0, len(images_or_crops), batch_size):
        chunk = images_or_crops[start : start + batch_size]
        boxed = [letterbox(np.ascontiguousarray(im), input_size) for im in chunk]
        batch = torch.from_numpy(np.stack([b[0] for b in boxed])).to(device).permute(0, 3, 1, 2)
        output = net(batch)
        dets = postprocess(output.cls_logits, output.boxes, score_threshold, iou_threshold, max_detections)
        for (boxes, scores, _), (_, (sx, sy)), image in zip(dets, boxed, chunk, strict=True):
            boxes = boxes / boxes.new_tensor([sx, sy, sx, sy])
            height, width = image.shape[:2]
            boxes[:, 0::2] = boxes[:, 0::2].clamp(0, width)
            boxes[:, 1::2] = boxes[:, 1::2].clamp(0, height)
            results.append((boxes.cpu().numpy().astype(np.float32), scores.cpu().numpy().astype(np.float32)))
    return results


def load_detector(checkpoint: str | os.PathLike, map_location: str | torch.device = "cpu") -> YOLODetector:
    """The network of a ``DetectorModule`` Lightning checkpoint (its ``detector_net`` config + weights),
    in eval mode. Takes the EMA weights when the module kept an EMA."""
    path = Path(checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"detector checkpoint {path} does not exist")
    ckpt = torch.load(path, map_location=map_location, weights_only=False)
    if "detector_net" not in ckpt:
        raise ValueError(f"{path}: not a DetectorModule checkpoint (no 'detector_net' entry)")
    net = YOLODetector(**ckpt["detector_net"])
    weights = ckpt["state_dict"]
    prefix = "ema_net." if any(k.startswith("ema_net.") for k in weights) else "net."
    state = {k[len(prefix) :]: v for k, v in weights.items() if k.startswith(prefix)}
    net.load_state_dict(state)
    return net.eval()
