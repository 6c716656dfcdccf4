"""SimCC coordinate classification: Gaussian 1-D labels, the KL loss, decoding and flip averaging.

Coordinates are in input (crop) pixels; bin ``b`` of an axis is the pixel coordinate ``b / split_ratio``.
All functions are vectorized torch code over (N, K) keypoints.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

# mmpose's RTMPose sigmas (x, y) for its two body input sizes (w, h).
KNOWN_SIGMAS: dict[tuple[int, int], tuple[float, float]] = {
    (192, 256): (4.9, 5.66),
    (288, 384): (6.0, 6.93),
}


def simcc_sigma(input_size: Sequence[int]) -> tuple[float, float]:
    """Label sigma (x, y) in bins for an input (w, h): mmpose's values at 192x256 and 288x384.

    Other sizes scale the 192x256 values by the size ratio (so the label covers the same share of the crop),
    e.g. (2.45, 2.83) at 96x128.
    """
    size = (int(input_size[0]), int(input_size[1]))
    if size in KNOWN_SIGMAS:
        return KNOWN_SIGMAS[size]
    ref_w, ref_h = 192, 256
    sx, sy = KNOWN_SIGMAS[(ref_w, ref_h)]
    return (round(sx * size[0] / ref_w, 3), round(sy * size[1] / ref_h, 3))


DECODE_MODES = ("argmax", "expectation")


class SimCCCodec:
    """Encode keypoints as Gaussian SimCC labels and decode logits back to keypoints.

    Args:
        input_size: (width, height) of the network input in pixels.
        sigma: label standard deviation (x, y) in bins; ``None`` picks :func:`simcc_sigma`.
        simcc_split_ratio: bins per pixel (2.0 in RTMPose).
        decode: ``"argmax"`` (RTMPose: the best bin) or ``"expectation"``: the mean bin under the
            distribution the loss trains, ``softmax(decode_beta * logits)``, which resolves below a bin. That
            distribution keeps the labels' floor (weight 1 per bin against e^beta at the peak), so the mean
            leans slightly towards the middle of the axis (at 64x96, under 0.25 px for a label at the edge).
        decode_beta: the softmax temperature of ``"expectation"``; the loss's beta (10) matches training.
    """

    def __init__(
        self,
        input_size: Sequence[int],
        sigma: Sequence[float] | None = None,
        simcc_split_ratio: float = 2.0,
        decode: str = "argmax",
        decode_beta: float = 10.0,
    ) -> None:
        if decode not in DECODE_MODES:
            raise ValueError(f"SimCCCodec: decode must be one of {DECODE_MODES}, got {decode!r}")
        if decode_beta <= 0:
            raise ValueError(f"SimCCCodec: decode_beta must be positive, got {decode_beta}")
        self.decode_mode = decode
        self.decode_beta = float(decode_beta)
        self.input_size = (int(input_size[0]), int(input_size[1]))
        self.sigma = tuple(float(s) for s in (sigma if sigma is not None else simcc_sigma(self.input_size)))
        if len(self.sigma) != 2 or min(self.sigma) <= 0:
            raise ValueError(f"SimCCCodec: sigma must be two positive numbers (x, y), got {sigma}")
        self.split = float(simcc_split_ratio)
        self.bins = (int(self.input_size[0] * self.split), int(self.input_size[1] * self.split))

    def encode(self, keypoints: torch.Tensor, visible: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """keypoints (N, K, 2) input pixels, visible (N, K) -> target_x (N, K, Wb), target_y (N, K, Hb),
        weight (N, K).

        ``target(b) = exp(-(b - mu)^2 / (2 sigma^2))`` with ``mu = round(kpt * split)`` (peak 1). The weight is
        0 for invisible keypoints and where the +-3 sigma window lies entirely outside the bins.
        """
        if keypoints.shape[-1] != 2 or keypoints.shape[:-1] != visible.shape:
            raise ValueError(
                f"SimCCCodec.encode: keypoints (N, K, 2) and visible (N, K) expected, got "
                f"{tuple(keypoints.shape)} and {tuple(visible.shape)}"
            )
        mu = torch.floor(keypoints.float() * self.split + 0.5)  # (N, K, 2) integer bins, as mmpose rounds
        sigma = keypoints.new_tensor(self.sigma, dtype=torch.float32)
        bins = keypoints.new_tensor(self.bins, dtype=torch.float32)
        radius = 3 * sigma
        inside = ((mu - radius) < bins).all(-1) & ((mu + radius + 1) >= 0).all(-1)
        weight = (visible > 0) & inside
        targets = []
        for axis in range(2):
            b = torch.arange(self.bins[axis], dtype=torch.float32, device=keypoints.device)
            d = b - mu[..., axis : axis + 1]
            targets.append(torch.exp(-(d**2) / (2 * self.sigma[axis] ** 2)))
        w = weight.to(torch.float32)
        return targets[0] * w[..., None], targets[1] * w[..., None], w

    def decode(self, logits_x: torch.Tensor, logits_y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """logits (N, K, Wb), (N, K, Hb) -> keypoints (N, K, 2) input pixels, scores (N, K).

        The location per axis is the argmax bin of the raw logits, or with ``decode="expectation"`` the mean
        bin under ``softmax(decode_beta * logits)``; the score is ``min(max_x, max_y)`` of the raw logits in
        both modes; a keypoint with score <= 0 is marked invalid by the score alone (its location is kept).
        """
        max_x, idx_x = logits_x.max(dim=-1)
        max_y, idx_y = logits_y.max(dim=-1)
        if self.decode_mode == "expectation":
            location = torch.stack([self._expected_bin(logits_x), self._expected_bin(logits_y)], dim=-1)
        else:
            location = torch.stack([idx_x, idx_y], dim=-1).to(torch.float32)
        return location / self.split, torch.minimum(max_x, max_y)

    def probability(self, logits_x: torch.Tensor, logits_y: torch.Tensor) -> torch.Tensor:
        """logits (N, K, Wb), (N, K, Hb) -> (N, K) in [0, 1]: the probability of the best bin under the
        distribution the loss trains, ``softmax(decode_beta * logits)``, the smaller of the two axes'.

        Unlike the raw-logit score of :meth:`decode` (unanchored: the loss sees logits only up to a constant),
        it is comparable between crops and can scale a detection score.
        """
        p_x = torch.softmax(logits_x.float() * self.decode_beta, dim=-1).amax(-1)
        p_y = torch.softmax(logits_y.float() * self.decode_beta, dim=-1).amax(-1)
        return torch.minimum(p_x, p_y)

    def _expected_bin(self, logits: torch.Tensor) -> torch.Tensor:
        """(N, K, bins) logits -> (N, K) mean bin under ``softmax(decode_beta * logits)``."""
        probs = torch.softmax(logits.float() * self.decode_beta, dim=-1)
        bins = torch.arange(logits.shape[-1], dtype=torch.float32, device=logits.device)
        return probs @ bins


FLIP_MODES = ("exact", "mmpose")


def flip_back_x(logits_x: torch.Tensor, split_ratio: float, mode: str = "exact") -> torch.Tensor:
    """(N, K, Wb) x logits of a horizontally mirrored crop -> the same distribution on the unmirrored crop.

    The image flip maps pixel ``x`` to ``W - 1 - x`` and bin ``b`` is pixel ``b / split_ratio``, so bin ``b`` of
    the crop is bin ``split_ratio * (W - 1) - b`` of the mirror. ``"exact"`` reads the mirror there (linearly
    between bins where ``split_ratio`` is not whole; the last ``split_ratio - 1`` bins, beyond the mirror's
    first, get its lowest logit), so a keypoint at ``x`` decodes to ``x`` by argmax and by expectation.
    ``"mmpose"`` reverses the bins, as mmpose's SimCC flip test does: that reads bin ``Wb - 1 - b``,
    ``split_ratio - 1`` bins (half an input pixel at split 2) to the right. Assumes ``Wb == W * split_ratio``.
    """
    if mode not in FLIP_MODES:
        raise ValueError(f"flip_back_x: mode must be one of {FLIP_MODES}, got {mode!r}")
    reversed_x = logits_x.flip(-1)
    if mode == "mmpose":
        return reversed_x
    bins = logits_x.shape[-1]
    # Bin b of the crop is bin b + (split - 1) of the reversed mirror (a whole shift at split 2).
    source = torch.arange(bins, dtype=torch.float64, device=logits_x.device) + (float(split_ratio) - 1.0)
    outside = (source < 0) | (source > bins - 1)
    source = source.clamp(0, bins - 1)
    low = source.floor().long()
    high = (low + 1).clamp(max=bins - 1)
    frac = (source - low).to(logits_x.dtype)
    back = reversed_x[..., low] * (1 - frac) + reversed_x[..., high] * frac
    # Bins the mirror never saw (the crop's last split - 1) get its lowest logit: "not here".
    return torch.where(outside, reversed_x.amin(-1, keepdim=True), back)


def flip_average(
    logits: tuple[torch.Tensor, torch.Tensor],
    flipped_logits: tuple[torch.Tensor, torch.Tensor],
    flip_indices: Sequence[int],
    split_ratio: float = 2.0,
    mode: str = "mmpose",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Average the logits of a crop and of its horizontal mirror (each (N, K, bins)).

    The mirror's x logits are mapped back by :func:`flip_back_x` (``mode``) and both axes' channels swapped by
    ``flip_indices`` (for pelvis / pelvis_ground, ``[0, 1]``: both map to themselves). ``mode="mmpose"``, the
    default, is mmpose's flip test (the bins reversed, half an input pixel off at split 2) and what the pose
    models' validation selected their checkpoints with; inference passes ``pose.inference.flip_mode``.
    """
    index = torch.as_tensor(list(flip_indices), device=logits[0].device)
    fx = flip_back_x(flipped_logits[0].index_select(1, index), split_ratio, mode)
    fy = flipped_logits[1].index_select(1, index)
    return (logits[0] + fx) * 0.5, (logits[1] + fy) * 0.5


class KLDiscretLoss(nn.Module):
    """mmpose's KLDiscretLoss with ``label_softmax``: KL(softmax(beta * gt) || softmax(beta * pred)).

    Per keypoint and axis the KL divergence is averaged over bins, multiplied by the keypoint weight, then
    summed over samples and keypoints; x plus y, divided by K (so the value is per keypoint, summed over the
    batch, exactly as mmpose).
    """

    def __init__(self, beta: float = 10.0, label_softmax: bool = True, use_target_weight: bool = True) -> None:
        super().__init__()
        self.beta = float(beta)
        self.label_softmax = label_softmax
        self.use_target_weight = use_target_weight

    def _axis(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        log_pt = F.log_softmax(pred * self.beta, dim=-1)
        if self.label_softmax:
            target = F.softmax(target * self.beta, dim=-1)
        # xlogy keeps 0 * log 0 = 0 for labels without softmax.
        kl = torch.xlogy(target, target) - target * log_pt
        return kl.mean(dim=-1)  # (N, K)

    def forward(
        self,
        pred: tuple[torch.Tensor, torch.Tensor],
        target: tuple[torch.Tensor, torch.Tensor],
        weight: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """pred, target: ((N, K, Wb), (N, K, Hb)); weight (N, K) -> scalar."""
        num_keypoints = pred[0].shape[1]
        loss = self._axis(pred[0], target[0]) + self._axis(pred[1], target[1])
        if self.use_target_weight and weight is not None:
            loss = loss * weight
        return loss.sum() / num_keypoints
