"""The detector's samples from a window cache (:mod:`~synloc_exp.training.detector.window_cache`): letterboxed,
augmented for training, batched (``collate``), and as COCO ground truth for the box AP of validation."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from synloc_exp.boxes import PAD_VALUE
from synloc_exp.io import read_json
from synloc_exp.training.detector.window_cache import INDEX_FILE, clip_to_window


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
