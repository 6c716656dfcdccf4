"""Pose inference for the pipeline: every box of many frames in chunked, batched forward passes.

``estimate(model, frames, boxes)`` cuts one top-down crop per box (padding 1.25, the network's aspect),
runs the network over all crops of all frames in chunks of ``batch_size`` (with flip test, exact by default:
:func:`~synloc_exp.models.simcc.flip_back_x`), decodes the SimCC logits and maps the keypoints back to frame
pixels through each crop's inverse affine. On CUDA the network may run under autocast
(:func:`~synloc_exp.inference.detector.inference_autocast`), its logits cast to float32 before the flip test
and the decoding.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import cv2
import numpy as np
import torch
from torch import nn

from synloc_exp.boxes import apply_affine, box_to_center_scale, invert_affine, warp_matrices, xyxy_to_xywh
from synloc_exp.inference.checkpoints import read_network
from synloc_exp.inference.detector import inference_autocast
from synloc_exp.models.rtmpose import RTMPose
from synloc_exp.models.simcc import FLIP_MODES, SimCCCodec, flip_average


def load_pose_net(checkpoint_path: str | os.PathLike, use_ema: bool = True) -> RTMPose:
    """An :class:`RTMPose` in eval mode from a ``train_pose`` checkpoint (its EMA weights when present)."""
    config, state = read_network(checkpoint_path, "net_config", "pose", use_ema=use_ema)
    net = RTMPose(**config)
    net.load_state_dict(state)
    return net.eval()


def crop_boxes(
    frame: np.ndarray, boxes_xywh: np.ndarray, input_size: Sequence[int], padding: float = 1.25
) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) frame and (N, 4) boxes -> crops (N, h, w, 3) uint8 and crop -> frame affines (N, 2, 3)."""
    w, h = int(input_size[0]), int(input_size[1])
    center, scale = box_to_center_scale(boxes_xywh, w / h, padding)
    matrices = warp_matrices(center, scale, (w, h))
    crops = np.empty((len(matrices), h, w, 3), dtype=np.uint8)
    for i, m in enumerate(matrices):
        crops[i] = cv2.warpAffine(frame, m, (w, h), flags=cv2.INTER_LINEAR)
    return crops, invert_affine(matrices)


def _float32(logits: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
    return tuple(t.float() for t in logits)


@torch.no_grad()
def estimate(
    model: nn.Module,
    frames: Sequence[np.ndarray],
    boxes: Sequence[np.ndarray],
    batch_size: int = 64,
    flip_test: bool = True,
    box_format: str = "xyxy",
    padding: float = 1.25,
    flip_indices: Sequence[int] = (0, 1),
    sigma: Sequence[float] | None = None,
    decode: str = "argmax",
    decode_beta: float = 10.0,
    flip_mode: str = "exact",
    autocast: bool = False,
) -> list[dict[str, np.ndarray]]:
    """Keypoints of every box of every frame.

    Args:
        model: an :class:`RTMPose` or a ``PoseModule`` (its EMA weights are used).
        frames: F images (H, W, 3) uint8 RGB.
        boxes: F arrays (N_f, 4) in ``box_format`` ("xyxy" or "xywh"), frame pixels.
        batch_size: crops per forward pass; crops of different frames share a pass.
        decode, decode_beta: how keypoints are read from the logits (``"argmax"`` or ``"expectation"``,
            :class:`~synloc_exp.models.simcc.SimCCCodec`).
        flip_mode: how the mirrored crop's x logits are mapped back (:func:`~synloc_exp.models.simcc.flip_back_x`):
            ``"exact"``, or ``"mmpose"``'s reversed bins (half an input pixel to the right at split 2).
        autocast: run the network under :func:`~synloc_exp.inference.detector.inference_autocast` (on CUDA
            only).

    Returns F dicts: ``keypoints`` (N_f, K, 2) float64 frame pixels, ``scores`` (N_f, K) float32 SimCC
    confidences (``min`` of the x and y raw logit maxima, as RTMPose; <= 0 means invalid) and
    ``probabilities`` (N_f, K) float32 in [0, 1] (:meth:`~synloc_exp.models.simcc.SimCCCodec.probability`).
    """
    if len(frames) != len(boxes):
        raise ValueError(f"estimate: {len(frames)} frames but {len(boxes)} box arrays")
    if box_format not in ("xyxy", "xywh"):
        raise ValueError(f"estimate: box_format must be 'xyxy' or 'xywh', got {box_format!r}")
    if flip_mode not in FLIP_MODES:
        raise ValueError(f"estimate: flip_mode must be one of {FLIP_MODES}, got {flip_mode!r}")
    net = getattr(model, "inference_net", model)
    codec = SimCCCodec(net.input_size, sigma, net.simcc_split_ratio, decode, decode_beta)
    device = next(net.parameters()).device
    was_training = net.training
    net.eval()
    crops, affines, counts = [], [], []
    for frame, frame_boxes in zip(frames, boxes, strict=True):
        b = np.asarray(frame_boxes, dtype=np.float64).reshape(-1, 4)
        if box_format == "xyxy":
            b = xyxy_to_xywh(b)
        c, a = crop_boxes(frame, b, net.input_size, padding)
        crops.append(c)
        affines.append(a)
        counts.append(len(b))
    all_crops = np.concatenate(crops) if crops else np.empty((0,))
    all_affines = np.concatenate(affines) if affines else np.empty((0, 2, 3))
    keypoints = np.empty((len(all_affines), net.num_keypoints, 2))
    scores = np.empty((len(all_affines), net.num_keypoints), dtype=np.float32)
    probabilities = np.empty_like(scores)
    try:
        for start in range(0, len(all_affines), batch_size):
            chunk = torch.from_numpy(all_crops[start : start + batch_size]).to(device, non_blocking=True)
            images = chunk.permute(0, 3, 1, 2).float()
            with inference_autocast(device, autocast):
                logits = _float32(net(images))
                flipped = _float32(net(images.flip(-1))) if flip_test else None
            if flipped is not None:
                logits = flip_average(logits, flipped, flip_indices, net.simcc_split_ratio, flip_mode)
            kp, sc = codec.decode(*logits)
            keypoints[start : start + len(chunk)] = kp.cpu().numpy()
            scores[start : start + len(chunk)] = sc.float().cpu().numpy()
            probabilities[start : start + len(chunk)] = codec.probability(*logits).cpu().numpy()
    finally:
        net.train(was_training)
    if len(all_affines):
        keypoints = apply_affine(all_affines, keypoints)
    out, start = [], 0
    for n in counts:
        out.append(
            {
                "keypoints": keypoints[start : start + n],
                "scores": scores[start : start + n],
                "probabilities": probabilities[start : start + n],
            }
        )
        start += n
    return out
