"""``DetectorModule``: the Lightning wrapper of the detector (training, box-AP validation, prediction)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from typing import Any

import lightning as L
import torch

from synloc_exp.boxes import xyxy_to_xywh
from synloc_exp.evaluation import evaluate_boxes
from synloc_exp.models.detection import boxes_to_image, postprocess
from synloc_exp.models.rtmdet import RTMDet
from synloc_exp.models.yolo26 import YOLO26
from synloc_exp.training.detector.loss import DetectionLoss
from synloc_exp.training.detector.windows import coco_ground_truth
from synloc_exp.training.detector.yolo26_loss import YOLO26Loss
from synloc_exp.training.distributed import gather_objects
from synloc_exp.training.ema import ExpMomentumEMA
from synloc_exp.training.optim import parameter_groups

log = logging.getLogger(__name__)


class DetectorModule(L.LightningModule):
    """Train and evaluate an ``RTMDet`` or a ``YOLO26``.

    Args:
        net: the network.
        optimizer: a factory ``optimizer(param_groups) -> Optimizer`` (a Hydra ``_partial_``).
        scheduler: optional factory ``scheduler(optimizer, total_steps=N) -> LRScheduler`` stepped per batch.
        loss: the criterion (default ``DetectionLoss()``). One with ``bind(net)`` is given the network (YOLO26's
            ``YOLO26Loss`` reads its head), one with ``set_epoch(epoch, max_epochs)`` the epoch of every training batch
            (its loss weights follow the epoch).
        score_threshold, nms_iou_threshold, max_detections: decoding for validation, test and predict.
        ema_momentum, ema_gamma: an EMA of the weights with mmengine's ExpMomentumEMA schedule (RTMDet's):
            momentum ``(1 - m) * exp(-(1 + step) / gamma) + m``, so early steps nearly copy the weights;
            ``ema_momentum=None`` disables it. Validation, test, predict and ``load_detector`` use the EMA.

    Batches are ``synloc_exp.training.detector.windows.collate`` dicts. Validation and test log the loss and the twelve
    COCO box statistics (``val/AP50`` ...) in each sample's own pixel frame (the crop for ``sahi_crops``, the
    frame for ``full``). ``predict_step`` returns per sample ``{"image_id", "boxes" (N, 4) xyxy in the
    sample's pixels, "scores" (N,)}``.
    """

    def __init__(
        self,
        net: RTMDet | YOLO26,
        optimizer: Callable[[Iterable], torch.optim.Optimizer],
        scheduler: Callable[..., torch.optim.lr_scheduler.LRScheduler] | None = None,
        loss: DetectionLoss | YOLO26Loss | None = None,
        score_threshold: float = 0.001,
        nms_iou_threshold: float = 0.65,
        max_detections: int = 300,
        ema_momentum: float | None = 2e-4,
        ema_gamma: float = 2000.0,
    ) -> None:
        super().__init__()
        self.net = net
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.loss = loss or DetectionLoss()
        if hasattr(self.loss, "bind"):
            self.loss.bind(net)
        self.score_threshold = float(score_threshold)
        self.nms_iou_threshold = float(nms_iou_threshold)
        self.max_detections = int(max_detections)
        self.ema = ExpMomentumEMA(net, ema_momentum, ema_gamma) if ema_momentum is not None else None
        self._eval_images: list[dict[str, Any]] = []
        self._eval_detections: list[dict[str, Any]] = []
        log.info("%s: %.2fM parameters", type(net).__name__, net.num_parameters() / 1e6)

    @property
    def inference_net(self) -> RTMDet | YOLO26:
        """The weights evaluated and exported: the EMA when enabled."""
        return self.ema.average if self.ema is not None else self.net

    def forward(self, images: torch.Tensor):
        return self.inference_net(images)

    def _losses(self, batch: dict[str, Any], output) -> dict[str, torch.Tensor]:
        return self.loss(
            output,
            batch["gt_boxes"],
            batch["gt_labels"],
            batch["gt_mask"],
            batch.get("ignore_boxes"),
            batch.get("ignore_mask"),
        )

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        losses = self._losses(batch, self.net(batch["images"]))
        size = batch["images"].shape[0]
        self.log("train/loss", losses["loss"], on_step=True, on_epoch=True, prog_bar=True, batch_size=size)
        self.log("train/loss_cls", losses["loss_cls"], on_step=True, on_epoch=True, batch_size=size)
        self.log("train/loss_box", losses["loss_box"], on_step=True, on_epoch=True, batch_size=size)
        if "num_fg" in losses:  # ultralytics' criterion (YOLO26) does not report its positives
            self.log("train/num_fg", losses["num_fg"].float() / size, on_step=False, on_epoch=True, batch_size=size)
        self.log("train/lr", self.optimizers().param_groups[0]["lr"], on_step=True, on_epoch=False, batch_size=size)
        return losses["loss"]

    def on_train_batch_start(self, batch, batch_idx: int) -> None:
        # At every batch: a training resumed inside an epoch does not start that epoch again.
        if hasattr(self.loss, "set_epoch"):
            self.loss.set_epoch(self.current_epoch, self.trainer.max_epochs)

    def on_train_batch_end(self, outputs, batch, batch_idx: int) -> None:
        if self.ema is not None:
            self.ema.update(self.net)

    def _detect(self, output, meta: list[dict[str, Any]]) -> list[dict[str, Any]]:
        dets = postprocess(
            output.cls_logits, output.boxes, self.score_threshold, self.nms_iou_threshold, self.max_detections
        )
        results = []
        for (boxes, scores, _), m in zip(dets, meta, strict=True):
            boxes = boxes_to_image(boxes, m["scale"], m["width"], m["height"])
            results.append({"image_id": m["image_id"], "boxes": boxes.cpu().numpy(), "scores": scores.cpu().numpy()})
        return results

    def _eval_step(self, batch: dict[str, Any], prefix: str) -> None:
        output = self.inference_net(batch["images"])
        losses = self._losses(batch, output)
        self.log(f"{prefix}/loss", losses["loss"], on_epoch=True, batch_size=batch["images"].shape[0])
        for m, det in zip(batch["meta"], self._detect(output, batch["meta"]), strict=True):
            self._eval_images.append(m)
            self._eval_detections.append(det)

    def _eval_epoch_end(self, prefix: str) -> dict[str, float]:
        images = gather_objects(self.trainer, self._eval_images)
        detections = gather_objects(self.trainer, self._eval_detections)
        self._eval_images, self._eval_detections = [], []
        if self.trainer.sanity_checking:
            return {}
        # A distributed sampler pads with repeats: keep the first copy of each image.
        seen: dict[int, int] = {}
        for i, m in enumerate(images):
            seen.setdefault(int(m["image_id"]), i)
        images = [images[i] for i in seen.values()]
        detections = [detections[i] for i in seen.values()]
        gt = coco_ground_truth(images, [m["gt_boxes"] for m in images], [m["gt_ignore"] for m in images])
        results = [
            {"image_id": int(det["image_id"]), "category_id": 1, "bbox": box.tolist(), "score": float(s)}
            for det in detections
            for box, s in zip(xyxy_to_xywh(det["boxes"]), det["scores"], strict=True)
        ]
        stats = evaluate_boxes(gt, results)
        # Every rank evaluated the gathered set, so the values agree and need no reduction.
        self.log_dict({f"{prefix}/{k}": v for k, v in stats.items()})
        return stats

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        self._eval_step(batch, "val")

    def on_validation_epoch_end(self) -> None:
        self._eval_epoch_end("val")

    def test_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        self._eval_step(batch, "test")

    def on_test_epoch_end(self) -> None:
        self._eval_epoch_end("test")

    def predict_step(self, batch: dict[str, Any], batch_idx: int) -> list[dict[str, Any]]:
        return self._detect(self.inference_net(batch["images"]), batch["meta"])

    def configure_optimizers(self):
        optimizer = self.optimizer_factory(parameter_groups(self.net))
        if self.scheduler_factory is None:
            return optimizer
        scheduler = self.scheduler_factory(optimizer, total_steps=int(self.trainer.estimated_stepping_batches))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        # Lets ``load_detector`` rebuild the network without Hydra or this module.
        checkpoint["detector_net"] = dict(self.net.config)
