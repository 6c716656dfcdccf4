"""Load mmpose RTMPose checkpoints (e.g. RTMPose-X Body-7) into :class:`~synloc_exp.models.rtmpose.RTMPose`.

The module tree mirrors mmpose's, so the key map is: take ``state_dict`` (or the raw dict), strip a DDP
``module.`` prefix, drop the keys under :data:`DROPPED_PREFIXES` (the data preprocessor's mean/std, which
this network builds into its forward pass), and keep every other key's name. The result must then fit the
model exactly: a missing, unexpected or mis-shaped key is an error naming the file, the key and both shapes
(:func:`~synloc_exp.models.checkpoint_io.check_state_dict`). Two kinds of tensors need more than a copy:

- ``head.final_layer.{weight,bias}`` has one row per source keypoint; target keypoint ``k`` is the mean of the
  rows ``keypoint_sources[k]``. ``keypoint_sources=[(i,) for i in range(17)]`` keeps COCO's 17 rows as they are
  (a 17-keypoint model then computes exactly what mmpose does). By default the rows become the two SynLoc
  keypoints (pelvis, pelvis_ground), by the checkpoint's row count:

  - 17 rows, COCO (the Body-7 COCO models): ``pelvis`` = mean of left_hip (11) and right_hip (12), the pelvis
    being the mid-hip; ``pelvis_ground`` = mean of left_ankle (15) and right_ankle (16), the body points COCO
    has nearest the pelvis' ground projection for a standing person.
  - 26 rows, Halpe26 (ids 0-16 COCO's, 17 head, 18 neck, 19 hip, 20/21 left/right big toe, 22/23 small toes,
    24/25 heels: mmpose's ``configs/_base_/datasets/halpe26.py``), which the only published RTMPose-X Body-7
    384x288 checkpoint has: ``pelvis`` = hip (19), Halpe's own mid-hip point between left_hip and right_hip,
    that is the pelvis itself rather than a mean standing in for it; ``pelvis_ground`` = mean of the big toes
    (20, 21) and heels (24, 25). SynLoc's ground point is the pelvis dropped onto the ground plane, which for
    a standing athlete lies between the feet on the ground; toes and heels lie on the ground where the ankles
    sit several centimetres above it, and the mean of the two front and two back contact points is the
    centre of the feet's support. The small toes are left out so that forefoot and heel weigh the same.

  Each default takes left/right pairs (or a point of the body's midline), so the initial head is
  mirror-symmetric, as the flip indices ``[0, 1]`` require. Another row count needs ``keypoint_sources``.
  The GAU then attends over 2 tokens instead of 17 or 26, so the converted logits are not the mean of mmpose's
  outputs: a starting point for fine-tuning, as in the paper, not an inference-ready model.
- ``head.mlp.1.weight`` (hidden, Hf*Wf) depends on the input size through the feature-map size, and
  ``head.cls_x/cls_y.weight`` (W*split or H*split, hidden) through the bin count. Given ``src_input_size``
  (the checkpoint's (w, h)) different from the model's, they are resampled (bilinear over the feature grid,
  linear over the bins); without it a different size is a shape mismatch, and the error says which size the
  checkpoint's head was trained at.
"""

from __future__ import annotations

import argparse
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F

from synloc_exp.io import atomic_path
from synloc_exp.models.checkpoint_io import check_state_dict, extract_state_dict, read_checkpoint
from synloc_exp.models.rtmpose import RTMPose

log = logging.getLogger(__name__)

COCO17_KEYPOINTS = (
    "nose",
    "left_eye",
    "right_eye",
    "left_ear",
    "right_ear",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
)
HALPE26_KEYPOINTS = COCO17_KEYPOINTS + (
    "head",
    "neck",
    "hip",
    "left_big_toe",
    "right_big_toe",
    "left_small_toe",
    "right_small_toe",
    "left_heel",
    "right_heel",
)
SYNLOC_KEYPOINTS = ("pelvis", "pelvis_ground")
# Target keypoint k <- mean of these source rows (see the module docstring for why).
SYNLOC_FROM_COCO17: tuple[tuple[int, ...], ...] = ((11, 12), (15, 16))
SYNLOC_FROM_HALPE26: tuple[tuple[int, ...], ...] = ((19,), (20, 21, 24, 25))
# The default keypoint_sources per number of rows of the checkpoint's head.
SYNLOC_FROM_ROWS: dict[int, tuple[tuple[int, ...], ...]] = {17: SYNLOC_FROM_COCO17, 26: SYNLOC_FROM_HALPE26}

# Checkpoint keys that are not part of the network, dropped by name: the data preprocessor's mean/std (mmengine
# keeps them out of the state dict, older or custom preprocessors may not; this network normalises itself).
DROPPED_PREFIXES = ("data_preprocessor.",)
KEYPOINT_ROW_KEYS = ("head.final_layer.weight", "head.final_layer.bias")
TOKEN_KEY = "head.mlp.1.weight"
BIN_KEYS = ("head.cls_x.weight", "head.cls_y.weight")
# mmpose's RTMPose heads read the stride-32 map.
SOURCE_STRIDE = 32


@dataclass
class ConversionReport:
    """What the conversion did: keys copied, rebuilt per keypoint, resampled, and dropped (by
    :data:`DROPPED_PREFIXES`), and the keypoint rows used."""

    copied: list[str] = field(default_factory=list)
    keypoint_rows: list[str] = field(default_factory=list)
    resized: list[str] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)
    keypoint_sources: tuple[tuple[int, ...], ...] = ()


def map_key(mmpose_key: str) -> str | None:
    """mmpose checkpoint key -> this project's key (the same name, without a ``module.`` prefix), or None for the
    keys of :data:`DROPPED_PREFIXES`."""
    key = mmpose_key.removeprefix("module.")
    return None if key.startswith(DROPPED_PREFIXES) else key


def default_keypoint_sources(num_rows: int, path: str | os.PathLike) -> tuple[tuple[int, ...], ...]:
    """The SynLoc rows for a head of ``num_rows`` keypoints (17: COCO, 26: Halpe26), else an error."""
    if num_rows not in SYNLOC_FROM_ROWS:
        raise ValueError(
            f"{path}: the checkpoint's head predicts {num_rows} keypoints, and only COCO-17 and Halpe-26 heads "
            f"have a default map to {list(SYNLOC_KEYPOINTS)}; pass keypoint_sources (one tuple of source rows "
            "per model keypoint)"
        )
    return SYNLOC_FROM_ROWS[num_rows]


def select_keypoint_rows(tensor: torch.Tensor, sources: Sequence[Sequence[int]], key: str) -> torch.Tensor:
    """(K_src, ...) -> (len(sources), ...): row k is the mean of the source rows ``sources[k]``."""
    rows = []
    for k, group in enumerate(sources):
        group = [int(i) for i in group]
        if not group or max(group) >= tensor.shape[0] or min(group) < 0:
            raise ValueError(
                f"{key}: target keypoint {k} takes source rows {group}, but the checkpoint has "
                f"{tensor.shape[0]} keypoints"
            )
        rows.append(tensor[group].mean(dim=0))
    return torch.stack(rows)


def _resize_tokens(weight: torch.Tensor, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> torch.Tensor:
    grid = weight.reshape(1, weight.shape[0], *src_hw)
    out = F.interpolate(grid, size=dst_hw, mode="bilinear", align_corners=False)
    # The token MLP sums over positions: keep the total weight mass per hidden unit.
    out = out * (src_hw[0] * src_hw[1]) / (dst_hw[0] * dst_hw[1])
    return out.reshape(weight.shape[0], -1)


def _resize_bins(weight: torch.Tensor, bins: int) -> torch.Tensor:
    return F.interpolate(weight.T[None], size=bins, mode="linear", align_corners=False)[0].T


def _resize_head(
    state: dict[str, torch.Tensor],
    model: RTMPose,
    src_input_size: tuple[int, int],
    path: str | os.PathLike,
    report: ConversionReport,
) -> None:
    """Resample the input-size-dependent head weights of ``state`` in place from ``src_input_size`` to the
    model's, after checking that the checkpoint was trained at ``src_input_size``."""
    src_w, src_h = src_input_size
    split = model.simcc_split_ratio
    src_hw = (src_h // SOURCE_STRIDE, src_w // SOURCE_STRIDE)
    dst_w, dst_h = model.head.in_featuremap_size
    wanted = {TOKEN_KEY: src_hw[0] * src_hw[1], BIN_KEYS[0]: int(src_w * split), BIN_KEYS[1]: int(src_h * split)}
    present = {key: size for key, size in wanted.items() if key in state}
    misfits = [
        f"{key} has shape {list(state[key].shape)}, not {size} {'tokens' if key == TOKEN_KEY else 'bins'}"
        for key, size in present.items()
        if (state[key].shape[1] if key == TOKEN_KEY else state[key].shape[0]) != size
    ]
    if misfits:
        raise ValueError(
            f"{path}: the head was not trained at src_input_size {src_w}x{src_h} (w x h): " + "; ".join(misfits)
        )
    for key in present:
        value = state[key]
        if key == TOKEN_KEY:
            state[key] = _resize_tokens(value, src_hw, (dst_h, dst_w))
        else:
            state[key] = _resize_bins(value, int(model.input_size[BIN_KEYS.index(key)] * split))
        report.resized.append(key)


def _hint(state: Mapping[str, torch.Tensor], target: Mapping[str, torch.Tensor], model: RTMPose) -> str:
    """Why a converted state dict may not fit: the head's input size, or another backbone."""
    hints = []
    differs = [k for k in (TOKEN_KEY, *BIN_KEYS) if k in state and k in target and state[k].shape != target[k].shape]
    if differs and all(k in state for k in BIN_KEYS):
        split = model.simcc_split_ratio
        w, h = (round(state[k].shape[0] / split) for k in BIN_KEYS)
        hints.append(
            f"the checkpoint's head was trained at {w}x{h} (w x h), the model's input is "
            f"{model.input_size[0]}x{model.input_size[1]}: pass src_input_size=({w}, {h}) to resample it"
        )
    backbone = {k for k in (*state, *target) if k.startswith("backbone.")}
    if any(k not in state or k not in target or state[k].shape != target[k].shape for k in backbone):
        hints.append(
            "the backbones differ: a checkpoint of another RTMPose size, or a model on another feature_stride?"
        )
    return "".join(f"; {h}" for h in hints)


def convert_mmpose_state_dict(
    source: Mapping[str, torch.Tensor],
    model: RTMPose,
    keypoint_sources: Sequence[Sequence[int]] | None = None,
    src_input_size: Sequence[int] | None = None,
    path: str | os.PathLike = "state dict",
) -> tuple[dict[str, torch.Tensor], ConversionReport]:
    """Map an mmpose RTMPose state dict onto ``model``'s keys and shapes (see the module docstring).

    ``keypoint_sources``: per model keypoint, the source rows to average; ``None`` picks the SynLoc default by the
    checkpoint's row count. ``src_input_size``: the checkpoint's (w, h), to resample the head when it differs
    from the model's. ``path`` names the checkpoint in errors. Returns a dict that fits ``model`` exactly (else
    :class:`~synloc_exp.models.checkpoint_io.StateDictMismatch`) and a report.
    """
    report = ConversionReport()
    target = model.state_dict()
    state: dict[str, torch.Tensor] = {}
    for src_key, value in source.items():
        key = map_key(src_key)
        if key is None:
            report.dropped.append(src_key)
        else:
            state[key] = value
    rows = state.get(KEYPOINT_ROW_KEYS[0])
    if rows is not None:
        if keypoint_sources is None:
            keypoint_sources = default_keypoint_sources(rows.shape[0], path)
        keypoint_sources = tuple(tuple(int(i) for i in group) for group in keypoint_sources)
        if len(keypoint_sources) != model.head.num_keypoints:
            raise ValueError(
                f"{path}: keypoint_sources gives {len(keypoint_sources)} keypoints, the model has "
                f"{model.head.num_keypoints}"
            )
        for key in KEYPOINT_ROW_KEYS:
            if key in state:
                state[key] = select_keypoint_rows(state[key], keypoint_sources, f"{path}: {key}")
                report.keypoint_rows.append(key)
        report.keypoint_sources = keypoint_sources
    if src_input_size is not None and tuple(int(s) for s in src_input_size) != model.input_size:
        src_w, src_h = (int(s) for s in src_input_size)
        _resize_head(state, model, (src_w, src_h), path, report)
    check_state_dict(target, state, path, hint=_hint(state, target, model))
    changed = {*report.keypoint_rows, *report.resized}
    report.copied = [k for k in state if k not in changed]
    return {k: v.to(target[k].dtype) for k, v in state.items()}, report


def load_mmpose_weights(
    model: RTMPose,
    path: str | os.PathLike,
    keypoint_sources: Sequence[Sequence[int]] | None = None,
    src_input_size: Sequence[int] | None = None,
    trusted: bool = False,
) -> ConversionReport:
    """Fill an :class:`RTMPose` from a local mmpose checkpoint file (no download ever happens).

    ``keypoint_sources``: per model keypoint, the checkpoint's head rows to average (``[(i,) for i in
    range(17)]`` keeps COCO's 17); by default the two SynLoc keypoints from a COCO-17 or Halpe-26 head (module
    docstring). ``src_input_size`` (w, h): the checkpoint's input size, when it differs from the model's. Every
    model key must come from the checkpoint with its shape, and every checkpoint key must be used (but those of
    :data:`DROPPED_PREFIXES`). The file is read with torch's safe loader, numpy arrays allowed
    (:func:`~synloc_exp.models.checkpoint_io.safe_load`); ``trusted``: unpickle arbitrary objects (only for a
    file you trust).
    """
    path = Path(path)
    source = extract_state_dict(read_checkpoint(path, trusted=trusted, what="mmpose checkpoint"), path)
    converted, report = convert_mmpose_state_dict(source, model, keypoint_sources, src_input_size, path=path)
    model.load_state_dict(converted)
    log.info(
        "loaded %s: %d copied, %d keypoint rows from %s, %d resized, %d dropped",
        path,
        len(report.copied),
        len(report.keypoint_rows),
        report.keypoint_sources,
        len(report.resized),
        len(report.dropped),
    )
    return report


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m synloc_exp.models.convert_mmpose IN.pth OUT.pt --preset x --input-size 288 384``."""

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("output", type=Path)
    parser.add_argument("--preset", default="x", choices=["t", "s", "m", "l", "x"])
    parser.add_argument("--input-size", type=int, nargs=2, default=(288, 384), metavar=("W", "H"))
    parser.add_argument("--src-input-size", type=int, nargs=2, default=None, metavar=("W", "H"))
    parser.add_argument("--trusted", action="store_true", help="allow full unpickling of the checkpoint")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    model = RTMPose.from_preset(args.preset, input_size=tuple(args.input_size))
    load_mmpose_weights(model, args.checkpoint, src_input_size=args.src_input_size, trusted=args.trusted)
    with atomic_path(args.output) as tmp:
        torch.save(model.state_dict(), tmp)


if __name__ == "__main__":
    main()
