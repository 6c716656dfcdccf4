"""Training data for the detector: whole frames or fixed SAHI-grid crops, cut once into an on-disk cache.

Two training domains (``train_domain``):

- ``full``: every frame is one sample, resized to fit the detector input (the paper's C/B2/A2 detector);
- ``sahi_crops``: every frame is cut into the fixed SAHI grid (:func:`synloc_exp.tiling.sahi_grid`) and each
  window is one sample (the paper's B1/A1 detector, trained on the crops it sees at inference).

Both go through the same cache: each sample's pixels are cut from the frame, resized to fit ``input_size``
(the function inference uses), encoded once as JPEG, and listed with their boxes in ``index.json``. The
cache folder is keyed by the dataset fingerprint and every setting that changes its content, so a training
epoch decodes one small JPEG per sample and never a full frame.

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
from pathlib import Path
from typing import Any

import cv2
import lightning as L
import numpy as np
import torch
from filelock import FileLock
from torch.utils.data import DataLoader, Dataset

from synloc_exp.boxes import PAD_VALUE, resize_to_fit, xywh_to_xyxy
from synloc_exp.data import SynLocDataset, dataset_fingerprint
from synloc_exp.io import config_hash, read_json, write_json
from synloc_exp.tiling import sahi_grid
from synloc_exp.training.sampling import pins_memory, train_loader

log = logging.getLogger(__name__)

DOMAINS = ("full", "sahi_crops")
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


def cache_key(
    fingerprint: str,
    domain: str,
    input_size: int,
    slice_size: int,
    overlap: float,
    min_visible_fraction: float,
    min_size: float,
    jpeg_quality: int,
    scale: float = 1.0,
    max_frames: int | None = None,
) -> dict[str, Any]:
    """Everything that changes a cache's content (the slice and overlap only matter for crops; ``max_frames``
    only when set)."""
    key: dict[str, Any] = {
        "version": CACHE_VERSION,
        "fingerprint": fingerprint,
        "scale": float(scale),
        "domain": domain,
        "input_size": int(input_size),
        "min_visible_fraction": float(min_visible_fraction),
        "min_size": float(min_size),
        "jpeg_quality": int(jpeg_quality),
    }
    if domain == "sahi_crops":
        key.update(slice_size=int(slice_size), overlap=float(overlap))
    if max_frames is not None:
        key["max_frames"] = int(max_frames)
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
    domain: str = "sahi_crops",
    input_size: int = 320,
    slice_size: int = 320,
    overlap: float = 0.2,
    min_visible_fraction: float = 0.25,
    min_size: float = 2.0,
    jpeg_quality: int = 95,
    scale: float = 1.0,
    images_root: str | os.PathLike | None = None,
    annotation_files: Mapping[str, str] | None = None,
    max_frames: int | None = None,
) -> Path:
    """Cut (or reuse) the cache of one split; returns its folder (``index.json`` + ``images/``). ``max_frames``:
    only that many of the split's frames, evenly strided (:func:`strided_frames`), e.g. a fixed validation
    subset at paper scale.

    ``scale``, ``images_root`` and ``annotation_files`` are ``SynLocDataset``'s (frames at another resolution
    or in another folder than the annotations, e.g. the full-HD release). ``slice_size`` is in frame pixels.

    The folder is ``<cache_dir>/detector/<split>-<domain>-<hash of cache_key>``. Building happens under a
    file lock in a temporary sibling folder renamed into place at the end, so concurrent runs build it once
    and a killed build leaves nothing a later run would trust.
    """

    if domain not in DOMAINS:
        raise ValueError(f"detector train_domain must be one of {DOMAINS}, got {domain!r}")
    key = cache_key(
        dataset_fingerprint(data_root, split, images_root=images_root, annotation_files=annotation_files),
        domain,
        input_size,
        slice_size,
        overlap,
        min_visible_fraction,
        min_size,
        jpeg_quality,
        scale,
        max_frames,
    )
    folder = Path(cache_dir) / "detector" / f"{split}-{domain}-{config_hash(key)}"
    if (folder / INDEX_FILE).is_file():
        return folder
    folder.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(folder) + ".lock"):
        if (folder / INDEX_FILE).is_file():
            return folder
        dataset = SynLocDataset(
            data_root, split, scale=scale, images_root=images_root, annotation_files=annotation_files
        ).require_ground_truth("train or evaluate the detector on")
        tmp = folder.with_name(folder.name + f".tmp{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        (tmp / "images").mkdir(parents=True)
        items = []
        for index in strided_frames(len(dataset), max_frames):
            frame = dataset[index]
            anns = frame["annotations"]
            boxes = xywh_to_xyxy([a["bbox"] for a in anns]) if anns else np.zeros((0, 4))
            ann_ids = [a["id"] for a in anns]
            windows = frame_windows(frame["width"], frame["height"], domain, slice_size, overlap)
            for w_index, window in enumerate(windows):
                x1, y1, x2, y2 = (int(v) for v in window)
                pixels, (sx, sy) = resize_to_fit(frame["image"][y1:y2, x1:x2], input_size)
                kept, kept_index, ignored = clip_to_window(boxes, window, min_visible_fraction, min_size)
                name = f"{len(items):07d}.jpg"
                ok, data = cv2.imencode(
                    ".jpg", cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
                )
                if not ok:
                    raise RuntimeError(f"cannot encode crop {name} of {dataset.image_path(index)}")
                (tmp / "images" / name).write_bytes(data.tobytes())
                items.append(
                    {
                        "file": name,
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
        write_json(tmp / INDEX_FILE, {"key": key, "split": split, "data_root": str(data_root), "items": items})
        shutil.rmtree(folder, ignore_errors=True)
        os.replace(tmp, folder)
        log.info("detector cache %s: %d %s samples from %d frames", folder, len(items), domain, len(dataset))
    return folder


def _boxes(values: list, dtype=np.float32) -> np.ndarray:
    return np.asarray(values, dtype=dtype).reshape(-1, 4)


def hsv_jitter(image: np.ndarray, gains: Sequence[float], rng: np.random.Generator) -> np.ndarray:
    """YOLO-style colour jitter: hue shift and saturation/value gains drawn in ``1 +- gains`` (RGB in/out)."""
    if not any(gains):
        return image
    r = rng.uniform(-1, 1, 3) * np.asarray(gains) + 1
    hue, sat, val = cv2.split(cv2.cvtColor(image, cv2.COLOR_RGB2HSV))
    x = np.arange(256, dtype=np.float32)
    lut_hue = ((x * r[0]) % 180).astype(np.uint8)
    lut_sat = np.clip(x * r[1], 0, 255).astype(np.uint8)
    lut_val = np.clip(x * r[2], 0, 255).astype(np.uint8)
    hsv = cv2.merge((cv2.LUT(hue, lut_hue), cv2.LUT(sat, lut_sat), cv2.LUT(val, lut_val)))
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def place(
    image: np.ndarray,
    boxes: np.ndarray,
    ignore: np.ndarray,
    size: int,
    offset: tuple[int, int],
    min_visible_fraction: float,
    min_size: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Paste ``image`` at ``offset`` (may be negative) on a size x size canvas; boxes follow the rule."""
    ox, oy = offset
    canvas = np.full((size, size, 3), PAD_VALUE, dtype=np.uint8)
    h, w = image.shape[:2]
    dx1, dy1, dx2, dy2 = max(ox, 0), max(oy, 0), min(ox + w, size), min(oy + h, size)
    if dx2 > dx1 and dy2 > dy1:
        canvas[dy1:dy2, dx1:dx2] = image[dy1 - oy : dy2 - oy, dx1 - ox : dx2 - ox]
    shift = np.array([ox, oy, ox, oy], dtype=np.float64)
    window = (0, 0, size, size)
    kept, _, cut = clip_to_window(boxes + shift, window, min_visible_fraction, min_size)
    _, _, still = clip_to_window(ignore + shift, window, 1.0, np.inf)
    return canvas, kept, np.concatenate([cut, still])


class WindowDataset(Dataset):
    """The samples of one cache folder, letterboxed to ``input_size`` (augmented when ``train``).

    ``ds[i]`` is a dict: ``image`` (3, S, S) uint8 tensor, ``boxes`` (K, 4) float32 xyxy in input pixels,
    ``ignore`` (J, 4) float32 ignore regions in input pixels, ``meta`` (image_id, width, height, scale (sx,
    sy) from sample pixels to input pixels, gt_boxes / gt_ignore (K', 4) in sample pixels, unaugmented).

    Augmentations (train only), suited to a static broadcast camera: mosaic of four samples around a random
    centre at native scale (``mosaic_prob``), random scale in ``scale_range`` with a random placement,
    horizontal flip (``flip_prob``) and HSV colour jitter (``hsv_gains`` for hue, saturation, value). No
    rotation or shear: the camera and the pitch do not roll. The augmentation draws come from the seed in
    ``ds[(i, seed)]`` (what :class:`~synloc_exp.training.sampling.EpochSampler` yields), else from torch's
    global generator.
    """

    def __init__(
        self,
        folder: str | os.PathLike,
        input_size: int,
        train: bool = False,
        flip_prob: float = 0.5,
        scale_range: Sequence[float] = (0.75, 1.25),
        hsv_gains: Sequence[float] = (0.015, 0.5, 0.3),
        mosaic_prob: float = 0.0,
        min_visible_fraction: float = 0.25,
        min_size: float = 2.0,
    ) -> None:
        self.folder = Path(folder)
        index = read_json(self.folder / INDEX_FILE)
        self.items = index["items"]
        self.key = index["key"]
        if int(self.key["input_size"]) != int(input_size):
            got = self.key["input_size"]
            raise ValueError(f"{self.folder / INDEX_FILE}: field 'key.input_size': expected {input_size}, got {got}")
        self.input_size = int(input_size)
        self.train = train
        self.flip_prob = float(flip_prob)
        self.scale_range = tuple(float(v) for v in scale_range)
        self.hsv_gains = tuple(float(v) for v in hsv_gains)
        self.mosaic_prob = float(mosaic_prob)
        self.min_visible_fraction = float(min_visible_fraction)
        self.min_size = float(min_size)

    def __len__(self) -> int:
        return len(self.items)

    def load(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cached pixels (h, w, 3) RGB and boxes / ignore regions (scaled to those pixels)."""
        item = self.items[index]
        path = self.folder / "images" / item["file"]
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(f"{self.folder / INDEX_FILE}: items[{index}]: cannot read {path}")
        scale = np.array(item["scale"] * 2, dtype=np.float64)
        return (
            cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB),
            _boxes(item["boxes"], np.float64) * scale,
            _boxes(item["ignore"], np.float64) * scale,
        )

    def _mosaic(self, index: int, rng: np.random.Generator):
        s = self.input_size
        indices = [index, *rng.integers(0, len(self), 3)]
        xc, yc = (int(v) for v in rng.uniform(0.5 * s, 1.5 * s, 2))
        canvas = np.full((2 * s, 2 * s, 3), PAD_VALUE, dtype=np.uint8)
        all_boxes, all_ignore = [], []
        for k, i in enumerate(indices):
            image, boxes, ignore = self.load(int(i))
            h, w = image.shape[:2]
            ox = xc - w if k in (0, 2) else xc
            oy = yc - h if k in (0, 1) else yc
            tile, kept, cut = place(image, boxes, ignore, 2 * s, (ox, oy), self.min_visible_fraction, 0.0)
            region = (slice(max(oy, 0), min(oy + h, 2 * s)), slice(max(ox, 0), min(ox + w, 2 * s)))
            canvas[region] = tile[region]
            all_boxes.append(kept)
            all_ignore.append(cut)
        return place(
            canvas,
            np.concatenate(all_boxes),
            np.concatenate(all_ignore),
            s,
            (s // 2 - xc, s // 2 - yc),
            self.min_visible_fraction,
            self.min_size,
        )

    def _augment(self, index: int, rng: np.random.Generator):
        s = self.input_size
        if self.mosaic_prob > 0 and rng.random() < self.mosaic_prob:
            image, boxes, ignore = self._mosaic(index, rng)
        else:
            image, boxes, ignore = self.load(index)
        factor = rng.uniform(*self.scale_range)
        if abs(factor - 1.0) > 1e-3:
            h, w = image.shape[:2]
            size = (max(1, round(w * factor)), max(1, round(h * factor)))
            image = cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)
            fx, fy = size[0] / w, size[1] / h
            boxes = boxes * [fx, fy, fx, fy]
            ignore = ignore * [fx, fy, fx, fy]
        h, w = image.shape[:2]
        ox = int(rng.integers(min(0, s - w), max(0, s - w) + 1))
        oy = int(rng.integers(min(0, s - h), max(0, s - h) + 1))
        image, boxes, ignore = place(image, boxes, ignore, s, (ox, oy), self.min_visible_fraction, self.min_size)
        if rng.random() < self.flip_prob:
            image = np.ascontiguousarray(image[:, ::-1])
            boxes = np.stack([s - boxes[:, 2], boxes[:, 1], s - boxes[:, 0], boxes[:, 3]], axis=1)
            ignore = np.stack([s - ignore[:, 2], ignore[:, 1], s - ignore[:, 0], ignore[:, 3]], axis=1)
        return hsv_jitter(image, self.hsv_gains, rng), boxes, ignore

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        index, seed = key if isinstance(key, tuple) else (key, None)
        item = self.items[index]
        if self.train:
            rng = np.random.default_rng(int(torch.randint(0, 2**62, ())) if seed is None else seed)
            image, boxes, ignore = self._augment(index, rng)
        else:
            pixels, boxes, ignore = self.load(index)
            image, boxes, ignore = place(pixels, boxes, ignore, self.input_size, (0, 0), 0.0, 0.0)
        meta = {
            "image_id": item["image_id"],
            "width": item["width"],
            "height": item["height"],
            "scale": tuple(item["scale"]),
            "gt_boxes": _boxes(item["boxes"]),
            "gt_ignore": _boxes(item["ignore"]),
        }
        return {
            "image": torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1),
            "boxes": torch.from_numpy(_boxes(boxes)),
            "ignore": torch.from_numpy(_boxes(ignore)),
            "meta": meta,
        }

    def coco_gt(self) -> dict[str, Any]:
        """COCO ground truth of the samples in sample pixels (ignore regions as ``iscrowd=1``)."""
        return coco_ground_truth(
            [{k: v for k, v in item.items() if k in ("image_id", "width", "height")} for item in self.items],
            [_boxes(item["boxes"]) for item in self.items],
            [_boxes(item["ignore"]) for item in self.items],
        )


def coco_ground_truth(
    images: Sequence[dict], boxes: Sequence[np.ndarray], ignore: Sequence[np.ndarray]
) -> dict[str, Any]:
    """A one-class (person) COCO dict from per-image xyxy boxes; ignore regions become ``iscrowd=1``."""
    annotations = []
    for image, kept, cut in zip(images, boxes, ignore, strict=True):
        for crowd, group in ((0, kept), (1, cut)):
            for x1, y1, x2, y2 in np.asarray(group, dtype=np.float64).reshape(-1, 4):
                w, h = x2 - x1, y2 - y1
                annotations.append(
                    {
                        "id": len(annotations) + 1,
                        "image_id": int(image["image_id"]),
                        "category_id": 1,
                        "bbox": [x1, y1, w, h],
                        "area": w * h,
                        "iscrowd": crowd,
                    }
                )
    return {
        "images": [
            {"id": int(im["image_id"]), "width": int(im["width"]), "height": int(im["height"])} for im in images
        ],
        "annotations": annotations,
        "categories": [{"id": 1, "name": "person"}],
    }


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack images; pad boxes to the batch maximum. Keys: images (B, 3, S, S) uint8, gt_boxes (B, M, 4),
    gt_labels (B, M) long (all 0: person), gt_mask (B, M) bool, ignore_boxes (B, J, 4), ignore_mask (B, J),
    meta (list of dicts)."""
    batch = len(samples)

    def pad(key: str) -> tuple[torch.Tensor, torch.Tensor]:
        n = max((s[key].shape[0] for s in samples), default=0)
        out = torch.zeros(batch, n, 4)
        mask = torch.zeros(batch, n, dtype=torch.bool)
        for i, s in enumerate(samples):
            k = s[key].shape[0]
            out[i, :k] = s[key]
            mask[i, :k] = True
        return out, mask

    gt_boxes, gt_mask = pad("boxes")
    ignore_boxes, ignore_mask = pad("ignore")
    return {
        "images": torch.stack([s["image"] for s in samples]),
        "gt_boxes": gt_boxes,
        "gt_labels": torch.zeros(gt_mask.shape, dtype=torch.long),
        "gt_mask": gt_mask,
        "ignore_boxes": ignore_boxes,
        "ignore_mask": ignore_mask,
        "meta": [s["meta"] for s in samples],
    }


class DetectorDataModule(L.LightningDataModule):
    """Train / val / test loaders of one training domain over a SynLoc-layout dataset.

    Args:
        data_root: dataset root (``<root>/annotations/<split>.json``, ``<root>/<split>/*.jpg``).
        cache_dir: where the crop/frame caches live (``paths.cache_dir``).
        train_domain: "full" or "sahi_crops".
        input_size: detector input side (multiple of 32).
        slice_size, overlap: the SAHI grid in frame pixels (``grid.slice_size`` times the frames' scale,
            ``grid.overlap``); used by ``sahi_crops``.
        train_split, val_split, test_split: split names.
        batch_size, val_batch_size, num_workers: loader settings.
        min_visible_fraction, min_size: the visible-fraction rule (module docstring).
        jpeg_quality: cache encoding quality.
        flip_prob, scale_range, hsv_gains, mosaic_prob: training augmentations (``WindowDataset``).
        scale, images_root, annotation_files: ``SynLocDataset``'s, for frames at another resolution or in
            another folder, or annotation files of other names.
        val_max_frames: validate on at most that many val frames, evenly strided (a fixed subset: at paper
            scale the whole val split is ~72K crops at 300 boxes each, minutes of pycocotools per epoch); None:
            all of them.
        seed: of the training order and augmentations (:mod:`synloc_exp.training.sampling`); None: the run's
            seed (``PL_GLOBAL_SEED``).
    """

    def __init__(
        self,
        data_root: str | os.PathLike,
        cache_dir: str | os.PathLike,
        train_domain: str = "sahi_crops",
        input_size: int = 320,
        slice_size: int = 320,
        overlap: float = 0.2,
        train_split: str = "train",
        val_split: str = "val",
        test_split: str = "test",
        batch_size: int = 16,
        val_batch_size: int | None = None,
        num_workers: int = 0,
        min_visible_fraction: float = 0.25,
        min_size: float = 2.0,
        jpeg_quality: int = 95,
        flip_prob: float = 0.5,
        scale_range: Sequence[float] = (0.75, 1.25),
        hsv_gains: Sequence[float] = (0.015, 0.5, 0.3),
        mosaic_prob: float = 0.0,
        scale: float = 1.0,
        images_root: str | os.PathLike | None = None,
        annotation_files: Mapping[str, str] | None = None,
        val_max_frames: int | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        if train_domain not in DOMAINS:
            raise ValueError(f"detector train_domain must be one of {DOMAINS}, got {train_domain!r}")
        if input_size % 32:
            raise ValueError(f"detector input_size must be a multiple of 32, got {input_size}")
        self.data_root = Path(data_root)
        self.cache_dir = Path(cache_dir)
        self.train_domain = train_domain
        self.input_size = int(input_size)
        self.slice_size = int(slice_size)
        self.overlap = float(overlap)
        self.splits = {"train": train_split, "val": val_split, "test": test_split}
        self.batch_size = int(batch_size)
        self.val_batch_size = int(val_batch_size or batch_size)
        self.num_workers = int(num_workers)
        self.val_max_frames = None if val_max_frames is None else int(val_max_frames)
        self.min_visible_fraction = float(min_visible_fraction)
        self.min_size = float(min_size)
        self.jpeg_quality = int(jpeg_quality)
        self.scale = float(scale)
        self.images_root = images_root
        self.annotation_files = dict(annotation_files or {})
        self.seed = seed
        self.augment = {
            "flip_prob": flip_prob,
            "scale_range": tuple(scale_range),
            "hsv_gains": tuple(hsv_gains),
            "mosaic_prob": mosaic_prob,
        }
        self.datasets: dict[str, WindowDataset] = {}

    def cache_folder(self, stage: str) -> Path:
        """Build (or reuse) the cache of ``stage`` ("train", "val" or "test")."""
        return build_window_cache(
            self.data_root,
            self.splits[stage],
            self.cache_dir,
            domain=self.train_domain,
            input_size=self.input_size,
            slice_size=self.slice_size,
            overlap=self.overlap,
            min_visible_fraction=self.min_visible_fraction,
            min_size=self.min_size,
            jpeg_quality=self.jpeg_quality,
            scale=self.scale,
            images_root=self.images_root,
            annotation_files=self.annotation_files,
            max_frames=self.val_max_frames if stage == "val" else None,
        )

    def dataset(self, stage: str) -> WindowDataset:
        if stage not in self.datasets:
            self.datasets[stage] = WindowDataset(
                self.cache_folder(stage),
                self.input_size,
                train=stage == "train",
                min_visible_fraction=self.min_visible_fraction,
                min_size=self.min_size,
                **self.augment,
            )
        return self.datasets[stage]

    def setup(self, stage: str | None = None) -> None:
        # Only the splits the stage reads are cut (under a file lock: DDP ranks wait for one builder), never
        # the test split with every training.
        wanted = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("test",)}
        for name in wanted.get(stage, tuple(self.splits)):
            self.dataset(name)

    def _eval_loader(self, stage: str) -> DataLoader:
        return DataLoader(
            self.dataset(stage),
            batch_size=self.val_batch_size,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
            collate_fn=collate,
            pin_memory=pins_memory(self.trainer),
        )

    def train_dataloader(self) -> DataLoader:
        return train_loader(
            self.dataset("train"),
            self.batch_size,
            self.num_workers,
            collate,
            seed=self.seed,
            trainer=self.trainer,
            pin_memory=pins_memory(self.trainer),
        )

    def val_dataloader(self) -> DataLoader:
        return self._eval_loader("val")

    def test_dataloader(self) -> DataLoader:
        return self._eval_loader("test")

    def predict_dataloader(self) -> DataLoader:
        return self._eval_loader("test")
