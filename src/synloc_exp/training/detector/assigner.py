"""Task-aligned label assignment (TOOD, as used by YOLOv6/v8/26), batched over images and padded boxes.

For every ground-truth box the anchors are ranked by the alignment metric ``t = s^alpha * u^beta`` (``s`` the
predicted score of the box's class, ``u`` the IoU of the predicted box with it) and the top ``k`` candidates
become positives. Candidates are the anchors whose centre lies inside the box, or within ``center_radius``
strides of its centre: the second rule keeps far-field players only a few pixels tall (smaller than a
stride-8 cell) from getting no positive at all. An anchor claimed by several boxes goes to the one its
prediction overlaps most (:func:`resolve_claims`, ultralytics' rule). The soft classification target of a
positive is ``t`` rescaled so that each box's best anchor gets that anchor's IoU: a quality (IoU-aware) target
for the classification loss.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

# Scale of the tie-break among zero-metric candidates: far below a metric of any real overlap.
TIE_BREAK = 1e-12


class Assignment(NamedTuple):
    """Targets per anchor. fg_mask (B, A) bool; gt_index (B, A) long (valid where fg); target_boxes (B, A, 4);
    target_scores (B, A, C) soft quality targets, zero for background."""

    fg_mask: torch.Tensor
    gt_index: torch.Tensor
    target_boxes: torch.Tensor
    target_scores: torch.Tensor


def pairwise_box_iou(boxes1: torch.Tensor, boxes2: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """IoU of every box in ``boxes1`` (B, M, 4) with every box in ``boxes2`` (B, A, 4), xyxy -> (B, M, A)."""
    lt = torch.maximum(boxes1[:, :, None, :2], boxes2[:, None, :, :2])
    rb = torch.minimum(boxes1[:, :, None, 2:], boxes2[:, None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    area1 = (boxes1[..., 2:] - boxes1[..., :2]).clamp(min=0).prod(-1)
    area2 = (boxes2[..., 2:] - boxes2[..., :2]).clamp(min=0).prod(-1)
    return inter / (area1[:, :, None] + area2[:, None, :] - inter + eps)


def resolve_claims(pos: torch.Tensor, ious: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """pos (B, M, A) bool top-k picks, ious (B, M, A) (0 where the anchor is no candidate of the box) -> pos
    with every anchor picked by several boxes given to one of them.

    As ultralytics' ``TaskAlignedAssigner.select_highest_overlaps`` (8.4): the anchor goes to the box its
    prediction overlaps most among every box it is a candidate of, and stays a positive of that box even when
    the box did not pick it (an anchor claimed twice never becomes background). Where those IoUs tie at 0 (an
    untrained head), ultralytics takes box 0, which may not even hold the anchor; here the first box that
    picked it.
    """
    multi = pos.sum(1) > 1  # (B, A)
    if not bool(multi.any()):
        return pos
    best = (ious + pos * eps).argmax(1)  # (B, A)
    sole = torch.zeros_like(pos).scatter_(1, best[:, None], True)
    return torch.where(multi[:, None], sole, pos)


class TaskAlignedAssigner:
    """Assign anchors to ground-truth boxes by the task-alignment metric.

    Args:
        topk: positives per box (before resolving anchors claimed twice).
        alpha, beta: exponents of the score and the IoU in the metric.
        center_radius: candidates also include anchors within this many strides of a box centre (per axis).
        eps: numerical floor.
    """

    def __init__(
        self, topk: int = 10, alpha: float = 0.5, beta: float = 6.0, center_radius: float = 2.5, eps: float = 1e-9
    ) -> None:
        if topk < 1:
            raise ValueError(f"TaskAlignedAssigner topk must be >= 1, got {topk}")
        self.topk = int(topk)
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.center_radius = float(center_radius)
        self.eps = float(eps)

    @torch.no_grad()
    def __call__(
        self,
        pred_scores: torch.Tensor,
        pred_boxes: torch.Tensor,
        points: torch.Tensor,
        strides: torch.Tensor,
        gt_boxes: torch.Tensor,
        gt_labels: torch.Tensor,
        gt_mask: torch.Tensor,
    ) -> Assignment:
        """pred_scores (B, A, C) probabilities; pred_boxes (B, A, 4) xyxy; points (A, 2); strides (A,);
        gt_boxes (B, M, 4) xyxy padded; gt_labels (B, M) long; gt_mask (B, M) bool (False for padding)."""
        batch, num_anchors, num_classes = pred_scores.shape
        num_gt = gt_boxes.shape[1]
        device = pred_scores.device
        if num_gt == 0 or not bool(gt_mask.any()):
            return Assignment(
                torch.zeros(batch, num_anchors, dtype=torch.bool, device=device),
                torch.zeros(batch, num_anchors, dtype=torch.long, device=device),
                torch.zeros(batch, num_anchors, 4, dtype=pred_boxes.dtype, device=device),
                torch.zeros_like(pred_scores),
            )
        pred_scores = pred_scores.float()
        pred_boxes = pred_boxes.float()
        gt_boxes = gt_boxes.float()

        px, py = points[:, 0], points[:, 1]
        x1, y1, x2, y2 = (gt_boxes[..., i, None] for i in range(4))  # each (B, M, 1)
        in_box = (px > x1) & (px < x2) & (py > y1) & (py < y2)
        radius = self.center_radius * strides
        in_center = ((px - (x1 + x2) / 2).abs() < radius) & ((py - (y1 + y2) / 2).abs() < radius)
        candidate = (in_box | in_center) & gt_mask[..., None]  # (B, M, A)

        ious = pairwise_box_iou(gt_boxes, pred_boxes) * candidate
        labels = gt_labels.long().clamp(0, num_classes - 1)
        scores = pred_scores.transpose(1, 2).gather(1, labels[..., None].expand(-1, -1, num_anchors))
        metric = scores.pow(self.alpha) * ious.pow(self.beta) * candidate

        k = min(self.topk, num_anchors)
        # An untrained head gives many candidates a zero metric; a bonus far below any meaningful metric
        # ranks those candidates inside the box first, then by closeness to its centre, so small boxes get
        # positives on and near them rather than arbitrary ones.
        distance = torch.hypot(px - (x1 + x2) / 2, py - (y1 + y2) / 2) / strides
        ranking = metric + TIE_BREAK * candidate * (1.0 + in_box + 1.0 / (1.0 + distance))
        top = ranking.topk(k, dim=-1).indices
        pos = torch.zeros_like(candidate).scatter_(-1, top, True) & candidate
        pos = resolve_claims(pos, ious, self.eps)

        fg_mask = pos.any(1)
        gt_index = pos.to(torch.uint8).argmax(1)
        target_boxes = gt_boxes.gather(1, gt_index[..., None].expand(-1, -1, 4))

        metric = metric * pos
        best_metric = metric.amax(-1, keepdim=True)
        best_iou = (ious * pos).amax(-1, keepdim=True)
        quality = (metric * best_iou / (best_metric + self.eps)).amax(1)  # (B, A)
        target_labels = labels.gather(1, gt_index)
        target_scores = torch.zeros_like(pred_scores)
        target_scores.scatter_(-1, target_labels[..., None], (quality * fg_mask)[..., None])
        return Assignment(fg_mask, gt_index, target_boxes, target_scores)
