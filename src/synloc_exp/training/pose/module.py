"""``PoseModule``: the two-keypoint RTMPose trained top-down with SimCC labels and the KL loss.

The module stays thin: the network, codec, loss, schedule and metrics live in their own functions. Options
follow the paper (AdamW, base lr 1e-4, cosine to 5e-6) and mmpose's RTMPose recipe (linear warm-up, no
weight decay on norms and biases, an EMA of the weights with mmengine's ExpMomentumEMA schedule; gradient
clipping is the Trainer's ``gradient_clip_val``). Validation and test run the EMA weights with flip test.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import lightning as L
import numpy as np
import torch
from torch import nn

from synloc_exp.models.simcc import KLDiscretLoss, SimCCCodec, flip_average
from synloc_exp.training.distributed import gather_objects
from synloc_exp.training.ema import ExpMomentumEMA
from synloc_exp.training.optim import parameter_groups
from synloc_exp.training.pose.metrics import pose_metrics


class PoseModule(L.LightningModule):
    """Lightning module of the two-keypoint RTMPose.

    Args:
        net: an :class:`~synloc_exp.models.rtmpose.RTMPose` (anything with ``input_size``,
            ``simcc_split_ratio`` and ``forward(images) -> (logits_x, logits_y)``).
        optimizer: a partial ``params -> Optimizer`` (Hydra ``_partial_: true``); its ``weight_decay`` applies
            to conv/linear weights only when ``no_decay_norm_bias``.
        scheduler: a partial ``(optimizer, total_steps) -> LRScheduler`` stepped every batch, or None.
        sigma: SimCC label sigma (x, y) in bins; None picks mmpose's value for the input size.
        loss_beta, label_softmax: :class:`KLDiscretLoss`.
        no_decay_norm_bias: no weight decay on norms, biases and other 1-D parameters.
        ema_momentum, ema_gamma: ExpMomentumEMA (momentum ``(1 - m) * exp(-(1 + step) / gamma) + m``);
            ``ema_momentum=None`` disables the EMA.
        flip_test: average with the mirrored crop at validation / test / predict.
        flip_indices: keypoint permutation under a horizontal flip ([0, 1]: both are central).
        decode, decode_beta: how validation / test read keypoints from the logits
            (:class:`~synloc_exp.models.simcc.SimCCCodec`: ``"argmax"`` as RTMPose, or ``"expectation"``).
    """

    def __init__(
        self,
        net: nn.Module,
        optimizer: Callable[..., torch.optim.Optimizer],
        scheduler: Callable[..., torch.optim.lr_scheduler.LRScheduler] | None = None,
        sigma: Sequence[float] | None = None,
        loss_beta: float = 10.0,
        label_softmax: bool = True,
        no_decay_norm_bias: bool = True,
        ema_momentum: float | None = 2e-4,
        ema_gamma: float = 2000.0,
        flip_test: bool = True,
        flip_indices: Sequence[int] = (0, 1),
        decode: str = "argmax",
        decode_beta: float = 10.0,
    ) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=["net", "optimizer", "scheduler"])
        self.net = net
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.codec = SimCCCodec(net.input_size, sigma, net.simcc_split_ratio, decode, decode_beta)
        self.loss_fn = KLDiscretLoss(beta=loss_beta, label_softmax=label_softmax)
        self.no_decay_norm_bias = no_decay_norm_bias
        self.flip_test = flip_test
        self.flip_indices = list(flip_indices)
        self.ema = ExpMomentumEMA(net, ema_momentum, ema_gamma) if ema_momentum is not None else None
        self._outputs: list[dict[str, np.ndarray]] = []
        # Per-epoch throughput; no start time in an epoch resumed part-way (Lightning does not start it again).
        self._epoch_start: float | None = None
        self._epoch_crops = 0

    @property
    def inference_net(self) -> nn.Module:
        """The weights used for evaluation and inference: the EMA when enabled."""
        return self.ema.average if self.ema is not None else self.net

    # ---- training -----------------------------------------------------------------------------------------
    def loss(self, logits: tuple[torch.Tensor, torch.Tensor], batch: dict) -> torch.Tensor:
        target_x, target_y, weight = self.codec.encode(batch["keypoints"], batch["visible"])
        return self.loss_fn(logits, (target_x, target_y), weight)

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        loss = self.loss(self.net(batch["image"].float()), batch)
        self.log("train/loss", loss, prog_bar=True, batch_size=len(batch["image"]))
        self.log("train/lr", self.optimizers().param_groups[0]["lr"], batch_size=len(batch["image"]))
        return loss

    def on_train_epoch_start(self) -> None:
        self._epoch_start = time.perf_counter()
        self._epoch_crops = 0

    def on_train_epoch_end(self) -> None:
        if self._epoch_start is None:
            return  # resumed part-way through this epoch: its throughput is not known
        seconds = time.perf_counter() - self._epoch_start
        self.log_dict({"train/epoch_s": seconds, "train/crops_per_s": self._epoch_crops / max(seconds, 1e-9)})

    @torch.no_grad()
    def on_train_batch_end(self, outputs, batch, batch_idx: int) -> None:
        self._epoch_crops += len(batch["image"])
        if self.ema is not None:
            self.ema.update(self.net)

    def configure_optimizers(self):
        optimizer = self.optimizer_factory(parameter_groups(self.net, self._weight_decay(), self.no_decay_norm_bias))
        if self.scheduler_factory is None:
            return optimizer
        scheduler = self.scheduler_factory(optimizer, total_steps=int(self.trainer.estimated_stepping_batches))
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step"}}

    def _weight_decay(self) -> float:
        keywords = getattr(self.optimizer_factory, "keywords", {}) or {}
        return float(keywords.get("weight_decay", 0.0))

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        if hasattr(self.net, "config"):
            checkpoint["net_config"] = dict(self.net.config)

    # ---- evaluation ---------------------------------------------------------------------------------------
    @torch.no_grad()
    def predict_logits(self, images: torch.Tensor, net: nn.Module | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, H, W) crops -> SimCC logits, flip-averaged when ``flip_test``."""
        net = net or self.inference_net
        images = images.float()
        logits = net(images)
        if self.flip_test:
            logits = flip_average(logits, net(images.flip(-1)), self.flip_indices)
        return logits

    def _eval_step(self, batch: dict, stage: str) -> None:
        logits = self.predict_logits(batch["image"])
        self.log(f"{stage}/loss", self.loss(logits, batch), batch_size=len(batch["image"]))
        keypoints, scores = self.codec.decode(*logits)
        affine = batch["crop_to_frame"].to(torch.float64)
        frame = torch.einsum("nij,nkj->nki", affine[..., :2], keypoints.to(torch.float64)) + affine[:, None, :, 2]
        self._outputs.append(
            {
                "index": batch["index"].cpu().numpy(),
                "keypoints": frame.cpu().numpy(),
                "scores": scores.float().cpu().numpy(),
            }
        )

    def _eval_epoch_end(self, stage: str, loaders) -> None:
        outputs, self._outputs = gather_objects(self.trainer, self._outputs), []
        if not outputs or self.trainer.sanity_checking:
            return
        loader = loaders[0] if isinstance(loaders, list | tuple) else loaders
        index = np.concatenate([o["index"] for o in outputs])
        # A distributed sampler pads with repeats: keep the first copy of each crop.
        _, first = np.unique(index, return_index=True)
        first.sort()
        metrics = pose_metrics(
            loader.dataset.cache,
            index[first],
            np.concatenate([o["keypoints"] for o in outputs])[first],
            np.concatenate([o["scores"] for o in outputs])[first],
        )
        self.log_dict({f"{stage}/{k}": v for k, v in metrics.items()})

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, "val")

    def on_validation_epoch_end(self) -> None:
        self._eval_epoch_end("val", self.trainer.val_dataloaders)

    def test_step(self, batch: dict, batch_idx: int) -> None:
        self._eval_step(batch, "test")

    def on_test_epoch_end(self) -> None:
        self._eval_epoch_end("test", self.trainer.test_dataloaders)
