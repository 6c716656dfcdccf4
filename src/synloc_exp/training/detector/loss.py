"""Detection losses: a quality-aware classification loss and an IoU-family box loss on assigned anchors.

The classification target of a positive anchor is its assignment quality (an IoU-scaled alignment score,
see ``assigner``), 0 for background, so the predicted score ranks boxes by how well they are localized:
what COCO AP rewards and what NMS keeps. Both terms are normalized by the sum of those soft targets, so the
loss scale does not depend on how many people a batch holds.

The box loss of a positive is weighted by its soft target, as mmdet's RTMDet weights its GIoU loss by the
assignment metric. RTMDet-tiny/s regress raw distances, so a predicted box may be inverted (x2 < x1), at
initialization above all: its IoU with every box is 0 (:func:`~synloc_exp.training.detector.assigner.pairwise_box_iou`
clamps its area), so it gets no quality target and no box-loss weight: the IoU-family losses, not meant for
inverted boxes, count for nothing there. Trained from scratch, such boxes start about a pixel wide and the
regression starts slowly; the CPU demo regresses through exp (``exp_on_reg``) for that reason.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torchvision.ops import complete_box_iou_loss, distance_box_iou_loss, generalized_box_iou_loss

from synloc_exp.models.rtmdet import DetectorOutput
from synloc_exp.training.detector.assigner import Assignment, TaskAlignedAssigner

BOX_LOSSES = {
    "giou": generalized_box_iou_loss,
    "ciou": complete_box_iou_loss,
    "diou": distance_box_iou_loss,
}


def quality_focal_loss(logits: torch.Tensor, targets: torch.Tensor, beta: float = 2.0) -> torch.Tensor:
    """Quality focal loss (GFL): ``BCE(p, q) * |q - p|^beta`` elementwise; logits, targets same shape."""
    prob = logits.sigmoid()
    bce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    return bce * (targets - prob).abs().pow(beta)


def varifocal_loss(
    logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.75, gamma: float = 2.0
) -> torch.Tensor:
    """Varifocal loss (VarifocalNet): positives weighted by their target quality ``q``, negatives by
    ``alpha * p^gamma``; elementwise, logits and targets the same shape."""
    prob = logits.sigmoid()
    weight = torch.where(targets > 0, targets, alpha * prob.detach().pow(gamma))
    return F.binary_cross_entropy_with_logits(logits, targets, reduction="none") * weight


CLS_LOSSES = {"quality_focal": quality_focal_loss, "varifocal": varifocal_loss}


def box_iou_loss(pred: torch.Tensor, target: torch.Tensor, kind: str = "giou") -> torch.Tensor:
    """Per-box IoU-family loss of (N, 4) xyxy boxes: 'giou', 'ciou' or 'diou' (torchvision ops) -> (N,)."""
    if kind not in BOX_LOSSES:
        raise ValueError(f"box loss must be one of {sorted(BOX_LOSSES)}, got {kind!r}")
    return BOX_LOSSES[kind](pred.float(), target.float(), reduction="none")


def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Whether each point (A, 2) lies in any valid box of its image: boxes (B, J, 4), mask (B, J) -> (B, A)."""
    px, py = points[:, 0], points[:, 1]
    x1, y1, x2, y2 = (boxes[..., i, None] for i in range(4))
    inside = (px >= x1) & (px <= x2) & (py >= y1) & (py <= y2) & mask[..., None]
    return inside.any(1)


class DetectionLoss:
    """Assign, then score: ``loss = cls_weight * L_cls + box_weight * L_box``.

    Args:
        assigner: the label assigner (default ``TaskAlignedAssigner()``).
        cls_loss: "quality_focal" or "varifocal".
        box_loss: "giou", "ciou" or "diou".
        cls_weight, box_weight: term weights (RTMDet: 1 and 2).
    """

    def __init__(
        self,
        assigner: TaskAlignedAssigner | None = None,
        cls_loss: str = "quality_focal",
        box_loss: str = "giou",
        cls_weight: float = 1.0,
        box_weight: float = 2.0,
    ) -> None:
        if cls_loss not in CLS_LOSSES:
            raise ValueError(f"cls_loss must be one of {sorted(CLS_LOSSES)}, got {cls_loss!r}")
        if box_loss not in BOX_LOSSES:
            raise ValueError(f"box_loss must be one of {sorted(BOX_LOSSES)}, got {box_loss!r}")
        self.assigner = assigner or TaskAlignedAssigner()
        self.cls_loss = cls_loss
        self.box_loss = box_loss
        self.cls_weight = float(cls_weight)
        self.box_weight = float(box_weight)

    def __call__(
        self,
        output: DetectorOutput,
        gt_boxes: torch.Tensor,
        gt_labels: torch.Tensor,
        gt_mask: torch.Tensor,
        ignore_boxes: torch.Tensor | None = None,
        ignore_mask: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """gt_boxes (B, M, 4) xyxy in input pixels, gt_labels (B, M), gt_mask (B, M); optional ignore regions
        ignore_boxes (B, J, 4) / ignore_mask (B, J): background anchors centred in one get no classification
        loss. Returns {loss, loss_cls, loss_box, num_fg}."""
        logits = output.cls_logits.float()
        boxes = output.boxes.float()
        assignment: Assignment = self.assigner(
            logits.detach().sigmoid(), boxes.detach(), output.points, output.strides, gt_boxes, gt_labels, gt_mask
        )
        targets = assignment.target_scores
        normalizer = targets.sum().clamp(min=1.0)
        fg = assignment.fg_mask
        loss_cls = CLS_LOSSES[self.cls_loss](logits, targets)
        if ignore_boxes is not None and ignore_mask is not None and ignore_boxes.shape[1] > 0:
            ignored = points_in_boxes(output.points, ignore_boxes, ignore_mask) & ~fg
            loss_cls = loss_cls * (~ignored)[..., None]
        loss_cls = loss_cls.sum() / normalizer
        if bool(fg.any()):
            weight = targets.sum(-1)[fg]
            loss_box = (box_iou_loss(boxes[fg], assignment.target_boxes[fg], self.box_loss) * weight).sum() / normalizer
        else:
            loss_box = boxes.sum() * 0.0
        loss = self.cls_weight * loss_cls + self.box_weight * loss_box
        return {"loss": loss, "loss_cls": loss_cls.detach(), "loss_box": loss_box.detach(), "num_fg": fg.sum()}
