"""The detector's training samples: whole frames or fixed SAHI-grid crops, listed once in an on-disk index.

Two training domains (``train_domain``):

- ``full``: every frame is one sample, resized to fit the detector input (the paper's C/B2/A2 detector);
- ``sahi_crops``: every frame is cut into the fixed SAHI grid (:func:`synloc_exp.tiling.sahi_grid`) and each
  window is one sample (the paper's B1/A1 detector, trained on the crops it sees at inference).

Where a sample's pixels come from (``pixels``):

- ``cache``: cut from the frame, resized to fit ``input_size`` (the function inference uses), encoded once as
  JPEG under ``images/`` and listed with their boxes in ``index.json``, so a training epoch decodes one small
  JPEG per sample and never a full frame;
- ``frames``: the folder holds ``index.json`` only, built from the annotations without decoding a frame; each
  item names its frame file, which the loader worker decodes to cut and resize the window itself
  (:class:`~synloc_exp.training.detector.windows.WindowDataset`). At paper scale this saves a 200-320 GB
  cache and the hours it takes to cut, and the samples are the very pixels inference feeds the network
  (no JPEG re-encoding); it is also the only mode that keeps a frame's native pixels, which the zoom
  augmentation of whole frames needs.

The folder is keyed by the dataset fingerprint and every setting that changes its content.

Boxes cut by a window edge (the visible-fraction rule, :func:`clip_to_window`): a person is kept with the
box clipped to the window when at least ``min_visible_fraction`` of the box area lies inside it and the
clipped box is at least ``min_size`` pixels wide and tall. A person cut harder becomes an *ignore* region
(its clipped box): anchors inside it are left out of the classification loss and detections on it are
neither matches nor false positives in the evaluation (COCO ``iscrowd=1``). The default 0.25 drops
slivers (an arm or a leg) whose box says nothing about the person; SAHI's ``slice_coco`` drops below 0.1.
The cache applies the rule in frame pixels; the training augmentations apply it again, in network-input
pixels, to the canvas edges they create, so a person shrunk below ``min_size`` input pixels (a far-field
player in a 3x-downsampled whole frame) is an ignore region rather than a positive nobody can learn.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from filelock import FileLock

from synloc_exp.boxes import fit_scale, resize_to_fit, xywh_to_xyxy
from synloc_exp.data import SynLocDataset, dataset_fingerprint
from synloc_exp.io import config_hash, write_json
from synloc_exp.tiling import sahi_grid

log = logging.getLogger(__name__)

DOMAINS = ("full", "sahi_crops")
PIXELS = ("cache", "frames")
CACHE_VERSION = 1
INDEX_FILE = "index.json"


def clip_to_window(
    boxes: np.ndarray, window: Sequence[float], min_visible_fraction: float = 0.25, min_size: float = 2.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply the visible-fraction rule of the module docstring to the boxes of one window.

    Args:
        boxes: (N, 4) xyxy in the frame.
        window: (x1, y1, x2, y2) in the frame.
        min_visible_fraction: least fraction of a box's area inside the window for it to be kept.
        min_size: least width and height of a kept clipped box, in pixels.

    Returns:
        ``kept (K, 4)`` clipped boxes relative to the window origin, ``kept_index (K,)`` into ``boxes``,
        ``ignored (J, 4)`` clipped boxes (window-relative) of people visible but cut harder.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    x1, y1, x2, y2 = (float(v) for v in window)
    clipped = np.stack(
        [boxes[:, 0].clip(x1, x2), boxes[:, 1].clip(y1, y2), boxes[:, 2].clip(x1, x2), boxes[:, 3].clip(y1, y2)],
        axis=1,
    )
    wh = clipped[:, 2:] - clipped[:, :2]
    area = (boxes[:, 2:] - boxes[:, :2]).clip(min=0).prod(1)
    visible = wh.prod(1)
    present = visible > 0
    kept = present & (visible >= min_visible_fraction * area) & (wh >= min_size).all(1)
    origin = np.array([x1, y1, x1, y1])
    return clipped[kept] - origin, np.flatnonzero(kept), clipped[present & ~kept] - origin


def frame_windows(width: int, height: int, domain: str, slice_size: int, overlap: float) -> np.ndarray:
    """(K, 4) int windows of one frame: the whole frame (``full``) or the SAHI grid (``sahi_crops``)."""
    if domain == "full":
        return np.array([[0, 0, width, height]], dtype=np.int64)
    if domain == "sahi_crops":
        return sahi_grid(int(width), int(height), int(slice_size), float(overlap))
    raise ValueError(f"detector train_domain must be one of {DOMAINS}, got {domain!r}")


@dataclass(frozen=True)
class WindowCacheSettings:
    """What the cut samples of a split depend on besides its files: the domain, the detector input side, the
    SAHI grid in frame pixels (``sahi_crops`` only), the visible-fraction rule, the JPEG quality (``cache``
    only), the frames' pixel scale, for a fixed subset (a paper-scale validation split) ``max_frames`` evenly
    strided, and where the pixels come from (``pixels``, module docstring)."""

    domain: str = "sahi_crops"
    input_size: int = 320
    slice_size: int = 320
    overlap: float = 0.2
    min_visible_fraction: float = 0.25
    min_size: float = 2.0
    jpeg_quality: int = 95
    scale: float = 1.0
    max_frames: int | None = None
    pixels: str = "cache"

    def __post_init__(self):
        if self.domain not in DOMAINS:
            raise ValueError(f"detector train_domain must be one of {DOMAINS}, got {self.domain!r}")
        if self.pixels not in PIXELS:
            raise ValueError(f"detector data pixels must be one of {PIXELS}, got {self.pixels!r}")


def cache_key(fingerprint: str, settings: WindowCacheSettings) -> dict[str, Any]:
    """Everything that changes a cache's content (the slice and overlap only matter for crops; ``max_frames``
    only when set; ``pixels`` only when ``frames``, which encodes nothing, so the JPEG quality leaves it out:
    every key of a ``cache`` folder is the one it had before ``pixels`` existed)."""
    c = settings
    key: dict[str, Any] = {
        "version": CACHE_VERSION,
        "fingerprint": fingerprint,
        "scale": float(c.scale),
        "domain": c.domain,
        "input_size": int(c.input_size),
        "min_visible_fraction": float(c.min_visible_fraction),
        "min_size": float(c.min_size),
    }
    if c.pixels == "cache":
        key["jpeg_quality"] = int(c.jpeg_quality)
    else:
        key["pixels"] = c.pixels
    if c.domain == "sahi_crops":
        key.update(slice_size=int(c.slice_size), overlap=float(c.overlap))
    if c.max_frames is not None:
        key["max_frames"] = int(c.max_frames)
    return key


def strided_frames(count: int, max_frames: int | None) -> list[int]:
    """Indices of at most ``max_frames`` of ``count`` frames, evenly strided from the first to the last (all
    of them when ``max_frames`` is None or not smaller): a fixed subset, the same on every run."""
    if max_frames is None or max_frames >= count:
        return list(range(count))
    return sorted(set(np.linspace(0, count - 1, int(max_frames)).round().astype(int).tolist()))


def build_window_cache(
    data_root: str | os.PathLike,
    split: str,
    cache_dir: str | os.PathLike,
    settings: WindowCacheSettings,
    images_root: str | os.PathLike | None = None,
    annotation_files: Mapping[str, str] | None = None,
) -> Path:
    """Cut (or reuse) the cache of one split; returns its folder (``index.json``, and ``images/`` when
    ``settings.pixels`` is ``cache``).

    ``images_root`` and ``annotation_files`` are ``SynLocDataset``'s (frames in another folder than the
    annotations, annotation files of other names); the frames' pixel scale is ``settings.scale``.

    Each item of ``index.json`` lists one sample: its window of the frame, the resize factors ``scale``
    (sx, sy) from window to sample pixels, the kept boxes and ignore regions in window pixels, the frame's id
    and file (``frame_file``, relative to the split's image folder) and, in ``cache`` mode, the sample's JPEG
    (``file``). In ``frames`` mode an item has instead the frame's position in the split (``frame_index``), by
    which the loader reads it (``SynLocDataset.read_image``).

    The folder is ``<cache_dir>/detector/<split>-<domain>-<hash of cache_key>``. Building happens under a
    file lock in a temporary sibling folder renamed into place at the end, so concurrent runs build it once
    and a killed build leaves nothing a later run would trust.
    """
    c = settings
    fingerprint = dataset_fingerprint(data_root, split, images_root=images_root, annotation_files=annotation_files)
    key = cache_key(fingerprint, c)
    folder = Path(cache_dir) / "detector" / f"{split}-{c.domain}-{config_hash(key)}"
    if (folder / INDEX_FILE).is_file():
        return folder
    folder.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(folder) + ".lock"):
        if (folder / INDEX_FILE).is_file():
            return folder
        dataset = SynLocDataset(
            data_root, split, scale=c.scale, images_root=images_root, annotation_files=annotation_files
        ).require_ground_truth("train or evaluate the detector on")
        tmp = folder.with_name(folder.name + f".tmp{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        cached = c.pixels == "cache"
        (tmp / "images" if cached else tmp).mkdir(parents=True)
        items = []
        for index in strided_frames(len(dataset), c.max_frames):
            # Only "cache" reads the pixels here; "frames" lists the windows from the annotations alone.
            frame = dataset[index] if cached else dataset.meta(index)
            anns = frame["annotations"]
            boxes = xywh_to_xyxy([a["bbox"] for a in anns]) if anns else np.zeros((0, 4))
            ann_ids = [a["id"] for a in anns]
            windows = frame_windows(frame["width"], frame["height"], c.domain, c.slice_size, c.overlap)
            for w_index, window in enumerate(windows):
                x1, y1, x2, y2 = (int(v) for v in window)
                kept, kept_index, ignored = clip_to_window(boxes, window, c.min_visible_fraction, c.min_size)
                item: dict[str, Any] = {}
                if cached:
                    pixels, (sx, sy) = resize_to_fit(frame["image"][y1:y2, x1:x2], c.input_size)
                    item["file"] = name = f"{len(items):07d}.jpg"
                    ok, data = cv2.imencode(
                        ".jpg", cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(c.jpeg_quality)]
                    )
                    if not ok:
                        raise RuntimeError(f"cannot encode crop {name} of {dataset.image_path(index)}")
                    (tmp / "images" / name).write_bytes(data.tobytes())
                else:
                    sx, sy = fit_scale(x2 - x1, y2 - y1, c.input_size)[:2]
                item.update(
                    {
                        "image_id": len(items) + 1,
                        "frame_id": frame["image_id"],
                        "frame_file": frame["file_name"],
                        "window_index": w_index,
                        "window": [x1, y1, x2, y2],
                        "width": x2 - x1,
                        "height": y2 - y1,
                        "scale": [sx, sy],
                        "boxes": kept.round(3).tolist(),
                        "ann_ids": [ann_ids[i] for i in kept_index],
                        "ignore": ignored.round(3).tolist(),
                    }
                )
                if not cached:
                    item["frame_index"] = index
                items.append(item)
        write_json(tmp / INDEX_FILE, {"key": key, "split": split, "data_root": str(data_root), "items": items})
        shutil.rmtree(folder, ignore_errors=True)
        os.replace(tmp, folder)
        log.info("detector cache %s: %d %s samples from %d frames", folder, len(items), c.domain, len(dataset))
    return folder
