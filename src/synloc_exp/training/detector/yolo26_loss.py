"""YOLO26's training loss: ultralytics' own end-to-end criterion (``ultralytics.utils.loss.E2ELoss``) on this
project's batches, so that ``DetectorModule`` trains a :class:`~synloc_exp.models.yolo26.YOLO26` as it trains an
RTMDet with :class:`~synloc_exp.training.detector.loss.DetectionLoss`.

``E2ELoss`` adds the losses of YOLO26's two heads, each task-aligned-assigned (BCE classification, CIoU box, L1
on the distances, with ultralytics' gains box 7.5, cls 0.5, dfl 1.5): the one-to-many head (top-10) and the
one-to-one head (top-7, one positive per person), weighted 0.8 : 0.2 in the first epoch, going linearly to
0.1 : 0.9 in the last (``E2ELoss.decay``). Ultralytics' trainer steps that weight at every epoch end; here it is
set from the epoch at every training batch (:meth:`YOLO26Loss.set_epoch`, called by ``DetectorModule``), so a
training resumed inside an epoch weights it as an uninterrupted one.

Two things differ from ultralytics' trainer, on purpose:

- The loss is divided by the batch size: ultralytics' criterion multiplies it by the batch size for its SGD
  recipe. The project's AdamW hardly sees the scale, and a per-image loss reads the same at every batch size.
- Ignore regions (people cut hard by a crop edge, :mod:`~synloc_exp.training.detector.data`) are background, as
  in ultralytics' own training, whose loss has no such regions; the box-AP evaluation still ignores them.
"""

from __future__ import annotations

import torch

from synloc_exp.models.yolo26 import YOLO26, YOLO26Output, import_ultralytics


class YOLO26Loss:
    """Ultralytics' ``E2ELoss`` (module docstring), called as ``DetectionLoss`` is.

    Args:
        box, cls, dfl: ultralytics' loss gains (its defaults; ``dfl`` weights the L1 distance term of YOLO26).

    :meth:`bind` gives it the network whose head it reads (``DetectorModule`` does); the criterion is built on
    the device of the first batch, and again if the network moves.
    """

    def __init__(self, box: float = 7.5, cls: float = 0.5, dfl: float = 1.5) -> None:
        self.gains = {"box": float(box), "cls": float(cls), "dfl": float(dfl)}
        self.net: YOLO26 | None = None
        self.epoch, self.max_epochs = 0, 1
        self._criterion = None

    def bind(self, net: YOLO26) -> None:
        if not isinstance(net, YOLO26):
            raise TypeError(f"YOLO26Loss trains a YOLO26, got {type(net).__name__}")
        self.net, self._criterion = net, None

    def set_epoch(self, epoch: int, max_epochs: int) -> None:
        """The one-to-many weight of epoch ``epoch`` (0-based) of ``max_epochs``."""
        self.epoch, self.max_epochs = int(epoch), int(max_epochs)
        if self._criterion is not None:
            self._schedule(self._criterion)

    def _schedule(self, criterion) -> None:
        # ultralytics' trainer: `updates` counts the finished epochs, the weight follows from it.
        self.net.model.args.epochs = self.max_epochs
        criterion.updates = self.epoch
        criterion.o2m = criterion.decay(self.epoch)
        criterion.o2o = max(criterion.total - criterion.o2m, 0)

    def criterion(self, device: torch.device):
        """Ultralytics' ``E2ELoss`` of the bound network on ``device``."""
        if self.net is None:
            raise RuntimeError("YOLO26Loss: bind(net) first (DetectorModule binds its network)")
        if self._criterion is None or self._criterion.one2many.device != device:
            import_ultralytics()
            from ultralytics.utils.loss import E2ELoss

            args = self.net.model.args  # where ultralytics' criterion reads its gains and epoch count
            for name, value in self.gains.items():
                setattr(args, name, value)
            self._criterion = E2ELoss(self.net.model)
            self._schedule(self._criterion)
        return self._criterion

    def __call__(
        self,
        output: YOLO26Output,
        gt_boxes: torch.Tensor,
        gt_labels: torch.Tensor,
        gt_mask: torch.Tensor,
        ignore_boxes: torch.Tensor | None = None,
        ignore_mask: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """``output`` of a YOLO26 on (B, 3, H, W) inputs; gt_boxes (B, M, 4) xyxy in input pixels, gt_labels (B, M),
        gt_mask (B, M) bool; the ignore regions are not used (module docstring). Returns ``loss`` (the sum) and its
        terms ``loss_box``, ``loss_cls``, ``loss_l1``, per image."""
        feats = output.head["one2many"]["feats"]
        device = feats[0].device
        criterion = self.criterion(device)
        height, width = (int(s) * int(criterion.one2many.stride[0]) for s in feats[0].shape[2:])
        image, slot = gt_mask.nonzero(as_tuple=True)
        boxes = gt_boxes[image, slot].to(device=device, dtype=torch.float32)
        centre, size = (boxes[:, :2] + boxes[:, 2:]) / 2, boxes[:, 2:] - boxes[:, :2]
        batch = {
            "batch_idx": image.to(device=device, dtype=torch.float32),
            "cls": gt_labels[image, slot].to(device=device, dtype=torch.float32)[:, None],
            "bboxes": torch.cat([centre, size], dim=1) / boxes.new_tensor([width, height, width, height]),
        }
        terms, _ = criterion(output.head, batch)
        terms = terms / gt_boxes.shape[0]
        return {"loss": terms.sum(), "loss_box": terms[0], "loss_cls": terms[1], "loss_l1": terms[2]}
