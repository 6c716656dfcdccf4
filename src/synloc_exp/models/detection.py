"""Decoding a detector's dense output into boxes, shared by RTMDet and YOLO26, by validation and inference.

:func:`postprocess` turns per-anchor class logits and boxes (network-input pixels) into detections;
:func:`boxes_to_image` maps them back through the top-left letterbox (:func:`synloc_exp.boxes.letterbox`:
a division by the per-axis resize factors, no offset) and clamps them to the image. Torch code, batched.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchvision.ops import batched_nms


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
    ``pre_nms_topk`` best anchors at or above ``score_threshold`` go through class-wise NMS. Boxes without
    area (a regression that is not kept positive, RTMDet-tiny/s, can invert them) are dropped, as mmdet's
    ``min_bbox_size=0`` does.
    """
    scores_all, labels_all = cls_logits.float().sigmoid().max(-1)
    out = []
    for scores, labels, image_boxes in zip(scores_all, labels_all, boxes.float(), strict=True):
        width, height = (image_boxes[:, 2:] - image_boxes[:, :2]).unbind(-1)
        # At or above, as every other score floor of the pipeline (the coarse pass, BAAT's steering).
        keep = (scores >= score_threshold) & (width > 0) & (height > 0)
        scores, labels, image_boxes = scores[keep], labels[keep], image_boxes[keep]
        if scores.numel() > pre_nms_topk:
            top = scores.topk(pre_nms_topk).indices
            scores, labels, image_boxes = scores[top], labels[top], image_boxes[top]
        keep = batched_nms(image_boxes, scores, labels, iou_threshold)[:max_detections]
        out.append((image_boxes[keep], scores[keep], labels[keep]))
    return out


def boxes_to_image(boxes: torch.Tensor, scale: Sequence[float], width: float, height: float) -> torch.Tensor:
    """(N, 4) xyxy in the letterboxed input -> (N, 4) xyxy in the image's pixels, clamped to its
    ``width x height``; ``scale`` is the letterbox's per-axis resize factors ``(sx, sy)``."""
    sx, sy = scale
    out = boxes / boxes.new_tensor([sx, sy, sx, sy])
    out[:, 0::2] = out[:, 0::2].clamp(0, width)
    out[:, 1::2] = out[:, 1::2].clamp(0, height)
    return out
