"""Load mmpose RTMPose checkpoints (e.g. RTMPose-X Body-7) into :class:`~synloc_exp.models.rtmpose.RTMPose`.

The module tree mirrors mmpose's, so the key map is: take ``state_dict`` (or the raw dict), strip a
``module.`` prefix, keep ``backbone.*`` and ``head.*`` unchanged, drop everything else (``data_preprocessor``
and training leftovers). Three kinds of tensors need more than a copy:

- ``head.final_layer.{weight,bias}`` has one row per source keypoint. The two SynLoc keypoints are built from
  COCO-17 body keypoints (the Body-7 models predict COCO's 17): ``pelvis`` = mean of the rows of left_hip (11)
  and right_hip (12), the mid-hip being the pelvis; ``pelvis_ground`` = mean of left_ankle (15) and
  right_ankle (16), the ankles being the body points nearest the pelvis' ground projection for a standing
  person. Averaging a left/right pair also makes the initial head mirror-symmetric, as the flip indices
  ``[0, 1]`` require.
- ``head.mlp.1.weight`` (hidden, Hf*Wf) depends on the input size through the feature-map size, and
  ``head.cls_x/cls_y.weight`` (W*split or H*split, hidden) through the bin count. With ``resize=True`` they
  are resampled (bilinear over the feature grid, linear over the bins) when the target input size differs
  from the checkpoint's; otherwise a shape mismatch raises.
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
from torch import nn

from synloc_exp.io import atomic_path
from synloc_exp.models.checkpoint_io import extract_state_dict, read_checkpoint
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
# Target keypoint k <- mean of these COCO-17 rows (see the module docstring for why).
SYNLOC_FROM_COCO17: tuple[tuple[int, ...], ...] = ((11, 12), (15, 16))

KEPT_PREFIXES = ("backbone.", "head.")
KEYPOINT_ROW_KEYS = ("head.final_layer.weight", "head.final_layer.bias")
TOKEN_KEY = "head.mlp.1.weight"
BIN_KEYS = ("head.cls_x.weight", "head.cls_y.weight")


@dataclass
class ConversionReport:
    """What the conversion did: keys copied, rebuilt per keypoint, resampled, dropped and missing."""

    copied: list[str] = field(default_factory=list)
    keypoint_rows: list[str] = field(default_factory=list)
    resized: list[str] = field(default_factory=list)
    dropped: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)

    @property
    def coverage(self) -> float:
        """Share of the target's keys that were filled from the checkpoint."""
        filled = len(self.copied) + len(self.keypoint_rows) + len(self.resized)
        return filled / max(filled + len(self.missing), 1)


def map_key(mmpose_key: str) -> str | None:
    """mmpose checkpoint key -> this project's key (the same names), or None for keys to drop."""
    key = mmpose_key.removeprefix("module.")
    return key if key.startswith(KEPT_PREFIXES) else None


def select_keypoint_rows(tensor: torch.Tensor, sources: Sequence[Sequence[int]], key: str) -> torch.Tensor:
    """(K_src, ...) -> (len(sources), ...): row k is the mean of the source rows ``sources[k]``."""
    rows = []
    for k, group in enumerate(sources):
        if not group or max(group) >= tensor.shape[0] or min(group) < 0:
            raise ValueError(
                f"{key}: target keypoint {k} takes source rows {list(group)}, but the checkpoint has "
                f"{tensor.shape[0]} keypoints"
            )
        rows.append(tensor[list(group)].mean(dim=0))
    return torch.stack(rows)


def _resize_tokens(weight: torch.Tensor, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> torch.Tensor:
    grid = weight.reshape(1, weight.shape[0], *src_hw)
    out = F.interpolate(grid, size=dst_hw, mode="bilinear", align_corners=False)
    # The token MLP sums over positions: keep the total weight mass per hidden unit.
    out = out * (src_hw[0] * src_hw[1]) / (dst_hw[0] * dst_hw[1])
    return out.reshape(weight.shape[0], -1)


def _resize_bins(weight: torch.Tensor, bins: int) -> torch.Tensor:
    return F.interpolate(weight.T[None], size=bins, mode="linear", align_corners=False)[0].T


def convert_mmpose_state_dict(
    source: Mapping[str, torch.Tensor],
    target: Mapping[str, torch.Tensor],
    keypoint_sources: Sequence[Sequence[int]] = SYNLOC_FROM_COCO17,
    src_featuremap_hw: tuple[int, int] | None = None,
    dst_featuremap_hw: tuple[int, int] | None = None,
    resize: bool = True,
) -> tuple[dict[str, torch.Tensor], ConversionReport]:
    """Map an mmpose RTMPose state dict onto ``target`` (a state dict of the model to fill).

    ``src/dst_featuremap_hw`` are the (h, w) of the stride-32 maps, needed only when ``head.mlp.1.weight``
    must be resampled; they default to the target's map when the token counts match.
    Returns the converted dict (every key of ``target`` that the checkpoint covers) and a report.
    """
    report = ConversionReport()
    out: dict[str, torch.Tensor] = {}
    for src_key, value in source.items():
        key = map_key(src_key)
        if key is None or key not in target:
            report.dropped.append(src_key)
            continue
        want = tuple(target[key].shape)
        if key in KEYPOINT_ROW_KEYS:
            value = select_keypoint_rows(value, keypoint_sources, key)
            report.keypoint_rows.append(key)
        elif tuple(value.shape) != want and resize and key == TOKEN_KEY:
            if src_featuremap_hw is None or dst_featuremap_hw is None:
                raise ValueError(
                    f"{key}: checkpoint has {value.shape[1]} tokens, model {want[1]}; give src_featuremap_hw "
                    "and dst_featuremap_hw to resample"
                )
            value = _resize_tokens(value, src_featuremap_hw, dst_featuremap_hw)
            report.resized.append(key)
        elif tuple(value.shape) != want and resize and key in BIN_KEYS and value.shape[1:] == want[1:]:
            value = _resize_bins(value, want[0])
            report.resized.append(key)
        else:
            report.copied.append(key)
        if tuple(value.shape) != want:
            raise ValueError(
                f"{src_key}: checkpoint shape {tuple(value.shape)} does not fit the model's {want} "
                "(another model size?)"
            )
        out[key] = value.to(target[key].dtype)
    report.missing = sorted(k for k in target if k not in out)
    return out, report


def load_mmpose_weights(
    model: nn.Module,
    path: str | os.PathLike,
    keypoint_sources: Sequence[Sequence[int]] = SYNLOC_FROM_COCO17,
    src_input_size: Sequence[int] | None = None,
    strict: bool = True,
    trusted: bool = False,
) -> ConversionReport:
    """Fill an :class:`RTMPose` from a local mmpose checkpoint file (no download ever happens).

    ``src_input_size`` (w, h) is the checkpoint's input size, needed when it differs from the model's.
    ``strict``: every model key must come from the checkpoint. The file is read with torch's safe loader, numpy
    arrays allowed (:func:`safe_load`); ``trusted``: unpickle arbitrary objects (only for a file you trust).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mmpose checkpoint not found: {path}")
    checkpoint = read_checkpoint(path, trusted=trusted)
    target = model.state_dict()
    w, h = model.input_size
    src_w, src_h = src_input_size or (w, h)
    converted, report = convert_mmpose_state_dict(
        extract_state_dict(checkpoint),
        target,
        keypoint_sources,
        src_featuremap_hw=(src_h // 32, src_w // 32),
        dst_featuremap_hw=(h // 32, w // 32),
    )
    if strict and report.missing:
        raise ValueError(f"{path}: the checkpoint lacks {len(report.missing)} model keys, e.g. {report.missing[:5]}")
    model.load_state_dict(converted, strict=strict)
    log.info(
        "loaded %s: %d copied, %d keypoint rows, %d resized, %d dropped, %d missing",
        path,
        len(report.copied),
        len(report.keypoint_rows),
        len(report.resized),
        len(report.dropped),
        len(report.missing),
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
