"""The detector's samples from a window cache (:mod:`~synloc_exp.training.detector.window_cache`): letterboxed,
augmented for training, batched (``collate``), and as COCO ground truth for the box AP of validation.

The index is held as numpy arrays (:class:`WindowIndex`), not as the list of dicts ``index.json`` holds: the
loader workers are forked, and touching a Python object writes its reference count, so every worker would
end up with its own copy of each page of a 340K-window index (paper scale); arrays are read without a write.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from synloc_exp.boxes import PAD_VALUE, fit_scale, resize_to_fit
from synloc_exp.data import SynLocDataset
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


def _ragged(groups: Sequence[list]) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample box lists -> one (M, 4) float32 array and (N + 1,) int64 offsets (sample i: rows
    ``offsets[i]:offsets[i + 1]``)."""
    counts = np.fromiter((len(g) for g in groups), dtype=np.int64, count=len(groups))
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    flat = [box for group in groups for box in group]
    return _boxes(flat), offsets


class WindowIndex:
    """The items of an ``index.json`` as arrays, N samples (``frames`` mode: F frames):

    ``image_ids`` (N,) int64, ``sizes`` (N, 2) int64 window width and height, ``windows`` (N, 4) int64 in the
    frame, ``scales`` (N, 2) float64 (sx, sy) from window to sample pixels, ``boxes`` / ``ignore`` (M, 4) /
    (J, 4) float32 in window pixels with ``box_offsets`` / ``ignore_offsets`` (N + 1,), ``files`` (N,) str
    (the sample JPEGs, ``cache`` mode; empty otherwise), ``frame`` (N,) int64 position of the sample's frame in
    its split (``frames`` mode; empty otherwise).

    The boxes are float32: ``index.json`` holds them to 3 decimals, which float32 keeps up to 2.4e-4 px on a
    4K frame.
    """

    def __init__(self, items: Sequence[dict], path: Path, frames: bool) -> None:
        def column(field: str, dtype) -> np.ndarray:
            try:
                return np.asarray([item[field] for item in items], dtype=dtype)
            except KeyError:
                index = next(i for i, item in enumerate(items) if field not in item)
                raise ValueError(f"{path}: items[{index}]: field {field!r} is missing") from None

        self.image_ids = column("image_id", np.int64)
        self.sizes = np.stack([column("width", np.int64), column("height", np.int64)], axis=1).reshape(-1, 2)
        self.windows = column("window", np.int64).reshape(-1, 4)
        self.scales = column("scale", np.float64).reshape(-1, 2)
        self.boxes, self.box_offsets = _ragged([item["boxes"] for item in items])
        self.ignore, self.ignore_offsets = _ragged([item["ignore"] for item in items])
        self.files = column("file", str) if not frames else np.zeros(0, dtype=str)
        self.frame = column("frame_index", np.int64) if frames else np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.image_ids)

    def sample_boxes(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (K, 4) and ignore regions (J, 4) of sample ``index``, float32 views in window pixels."""
        b, g = self.box_offsets, self.ignore_offsets
        return self.boxes[b[index] : b[index + 1]], self.ignore[g[index] : g[index + 1]]


def check_frame_source(index: dict, path: Path, source: SynLocDataset | None) -> None:
    """``source`` is the split the ``frames`` index (``index.json`` at ``path``) lists: of its split, at its
    scale, with each item's frame file at the item's position."""
    if source is None:
        raise ValueError(f"{path}: a 'frames' index needs the split it lists: pass frame_source=SynLocDataset(...)")
    key = index["key"]
    if source.split != index["split"] or float(source.scale) != float(key["scale"]):
        raise ValueError(
            f"{path}: field 'split' / 'key.scale': expected the frame source's {source.split!r} at scale "
            f"{source.scale:g}, got {index['split']!r} at scale {key['scale']:g}"
        )
    files = {item["frame_index"]: item["frame_file"] for item in index["items"]}
    for position, name in files.items():
        if not 0 <= position < len(source) or source.image_path(position) != source.image_dir / name:
            raise ValueError(
                f"{path}: field 'frame_file' of frame_index {position}: expected the frame there in "
                f"{source.ann_file}, got {name!r}"
            )


def zoom_view(
    image: np.ndarray,
    boxes: np.ndarray,
    ignore: np.ndarray,
    size: int,
    zoom: float,
    origin: Sequence[float],
    min_visible_fraction: float,
    min_size: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int, int, int]]:
    """The window ``image`` (H, W, 3) seen at ``zoom`` times its fit-to-``size`` scale, as a view of at most
    size x size: the zoom augmentation of whole frames.

    The factors from window to view pixels are ``(kx, ky) = zoom * fit_scale(W, H, size)``: ``zoom`` 1 is the
    whole window fit to the input (exactly :func:`~synloc_exp.boxes.resize_to_fit`), ``zoom = max(W, H) /
    size`` its native pixels (what a SAHI tile of ``size`` shows). The view covers ``cw x ch =
    round(size / kx) x round(size / ky)`` window pixels (at most W x H) from the integer corner ``(x0, y0) =
    floor(origin * (W - cw + 1, H - ch + 1))``, ``origin`` in [0, 1)^2; that crop alone is resized (never the
    whole 4K frame up), by ``cv2.resize(crop, None, fx=kx, fy=ky)`` (area filter when shrinking, bilinear
    otherwise, as resize_to_fit), and cut to at most size x size. A box maps to ``(box - (x0, y0)) * (kx,
    ky)`` and follows the visible-fraction rule at the view's edges, as in :func:`place`.

    Args:
        boxes, ignore: (K, 4), (J, 4) xyxy in window pixels.
        origin: (u, v) in [0, 1): where the view lies along the free range of each axis.

    Returns:
        the view (h, w, 3), its boxes (K', 4) and ignore regions (J', 4) in view pixels, and
        ``(x0, y0, cw, ch)``: the window pixels it covers.
    """
    height, width = image.shape[:2]
    sx, sy = fit_scale(width, height, size)[:2]
    kx, ky = float(zoom) * sx, float(zoom) * sy
    cw, ch = min(width, max(1, round(size / kx))), min(height, max(1, round(size / ky)))
    x0 = min(width - cw, int(float(origin[0]) * (width - cw + 1)))
    y0 = min(height - ch, int(float(origin[1]) * (height - ch + 1)))
    crop = image[y0 : y0 + ch, x0 : x0 + cw]
    if (kx, ky) != (1.0, 1.0):
        interp = cv2.INTER_AREA if kx < 1 else cv2.INTER_LINEAR
        crop = cv2.resize(crop, None, fx=kx, fy=ky, interpolation=interp)
    view = np.ascontiguousarray(crop[:size, :size])
    h, w = view.shape[:2]
    shift, factor = np.array([x0, y0, x0, y0], dtype=np.float64), np.array([kx, ky, kx, ky])
    kept, _, cut = clip_to_window((boxes - shift) * factor, (0, 0, w, h), min_visible_fraction, min_size)
    _, _, still = clip_to_window((ignore - shift) * factor, (0, 0, w, h), 1.0, np.inf)
    return view, kept, np.concatenate([cut, still]), (x0, y0, cw, ch)


class WindowDataset(Dataset):
    """The samples of one cache folder, letterboxed to ``input_size`` (augmented when ``train``).

    ``ds[i]`` is a dict: ``image`` (3, S, S) uint8 tensor, ``boxes`` (K, 4) float32 xyxy in input pixels,
    ``ignore`` (J, 4) float32 ignore regions in input pixels, ``meta`` (image_id, width, height, scale (sx,
    sy) from sample pixels to input pixels, gt_boxes / gt_ignore (K', 4) in sample pixels, unaugmented).

    A ``cache`` folder's sample is its JPEG; a ``frames`` folder's is cut from its frame, decoded by
    ``frame_source`` (the :class:`~synloc_exp.data.SynLocDataset` of the split the index lists, with its
    ``images_root``, ``annotation_files`` and ``scale``), as ``resize_to_fit(frame[y1:y2, x1:x2],
    input_size)``. That is what inference feeds the network for the same window: the localizer decodes the
    frame with the same ``SynLocDataset.read_image``, cuts ``frame[y1:y2, x1:x2]`` over the same windows (the
    whole frame, or ``sahi_grid`` at the frames' scale), and :func:`~synloc_exp.boxes.letterbox` resizes it
    with ``resize_to_fit`` and pads it at the bottom and right as :func:`place` at offset (0, 0) does, so an
    evaluation sample is the network input of inference pixel for pixel.

    Augmentations (train only), suited to a static broadcast camera: mosaic of four samples around a random
    centre at native scale (``mosaic_prob``), else for whole frames the zoom (``zoom_prob``: the frame at a
    zoom drawn in ``zoom_range`` times its fit-to-input scale, a random input-sized view of it,
    :func:`zoom_view`; ``frames`` folders of the ``full`` domain only), then random scale in ``scale_range``
    with a random placement, horizontal flip (``flip_prob``) and HSV colour jitter (``hsv_gains`` for hue,
    saturation, value). No rotation or shear: the camera and the pitch do not roll. The augmentation draws
    come from the seed in ``ds[(i, seed)]`` (what :class:`~synloc_exp.training.sampling.EpochSampler`
    yields), else from torch's global generator; an augmentation whose probability is 0 draws nothing.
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
        zoom_prob: float = 0.0,
        zoom_range: Sequence[float] = (1.0, 1.0),
        frame_source: SynLocDataset | None = None,
    ) -> None:
        self.folder = Path(folder)
        path = self.folder / INDEX_FILE
        index = read_json(path)
        self.key = index["key"]
        if int(self.key["input_size"]) != int(input_size):
            got = self.key["input_size"]
            raise ValueError(f"{path}: field 'key.input_size': expected {input_size}, got {got}")
        self.input_size = int(input_size)
        self.pixels = self.key.get("pixels", "cache")
        frames = self.pixels == "frames"
        self.index = WindowIndex(index["items"], path, frames)
        self.frame_source = frame_source if frames else None
        if frames:
            check_frame_source(index, path, frame_source)
        del index  # the list of dicts: only the arrays stay
        self.zoom_prob = float(zoom_prob)
        self.zoom_range = tuple(float(v) for v in zoom_range)
        if len(self.zoom_range) != 2 or not 1.0 <= self.zoom_range[0] <= self.zoom_range[1]:
            raise ValueError(f"detector zoom_range: expected [low, high] with 1 <= low <= high, got {zoom_range}")
        if not 0.0 <= self.zoom_prob <= 1.0:
            raise ValueError(f"detector zoom_prob: expected a probability in [0, 1], got {zoom_prob}")
        if self.zoom_prob > 0 and (not frames or self.key["domain"] != "full"):
            raise ValueError(
                f"{path}: detector zoom_prob={self.zoom_prob:g} needs the native pixels of whole frames: expected a "
                f"cache of domain 'full' with pixels 'frames', got {self.key['domain']!r} with {self.pixels!r}"
            )
        self.train = train
        self.flip_prob = float(flip_prob)
        self.scale_range = tuple(float(v) for v in scale_range)
        self.hsv_gains = tuple(float(v) for v in hsv_gains)
        self.mosaic_prob = float(mosaic_prob)
        self.min_visible_fraction = float(min_visible_fraction)
        self.min_size = float(min_size)

    def __len__(self) -> int:
        return len(self.index)

    def window(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``frames`` mode: the window's native pixels (h, w, 3) RGB, cut from its decoded frame, and its boxes
        / ignore regions (float64, window pixels)."""
        frame = self.frame_source.read_image(int(self.index.frame[index]))
        x1, y1, x2, y2 = (int(v) for v in self.index.windows[index])
        boxes, ignore = self.index.sample_boxes(index)
        return frame[y1:y2, x1:x2], boxes.astype(np.float64), ignore.astype(np.float64)

    def load(self, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The sample's pixels (h, w, 3) RGB (its JPEG, or its window of the frame resized to fit the input)
        and boxes / ignore regions (float64, scaled to those pixels)."""
        scale = np.tile(self.index.scales[index], 2)
        if self.pixels == "frames":
            window, boxes, ignore = self.window(index)
            # Contiguous, so the sample no longer holds the decoded frame (a window at input size is a view).
            return np.ascontiguousarray(resize_to_fit(window, self.input_size)[0]), boxes * scale, ignore * scale
        path = self.folder / "images" / str(self.index.files[index])
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(f"{self.folder / INDEX_FILE}: items[{index}]: cannot read {path}")
        boxes, ignore = self.index.sample_boxes(index)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), boxes.astype(np.float64) * scale, ignore.astype(np.float64) * scale

    def _zoom(self, index: int, rng: np.random.Generator):
        window, boxes, ignore = self.window(index)
        zoom = rng.uniform(*self.zoom_range)
        view = zoom_view(
            window, boxes, ignore, self.input_size, zoom, rng.random(2), self.min_visible_fraction, self.min_size
        )
        return view[:3]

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
        elif self.zoom_prob > 0 and rng.random() < self.zoom_prob:
            image, boxes, ignore = self._zoom(index, rng)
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
        if self.train:
            rng = np.random.default_rng(int(torch.randint(0, 2**62, ())) if seed is None else seed)
            image, boxes, ignore = self._augment(index, rng)
        else:
            pixels, boxes, ignore = self.load(index)
            image, boxes, ignore = place(pixels, boxes, ignore, self.input_size, (0, 0), 0.0, 0.0)
        gt_boxes, gt_ignore = self.index.sample_boxes(index)
        width, height = (int(v) for v in self.index.sizes[index])
        meta = {
            "image_id": int(self.index.image_ids[index]),
            "width": width,
            "height": height,
            "scale": tuple(float(v) for v in self.index.scales[index]),
            "gt_boxes": gt_boxes.copy(),
            "gt_ignore": gt_ignore.copy(),
        }
        return {
            "image": torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1),
            "boxes": torch.from_numpy(_boxes(boxes)),
            "ignore": torch.from_numpy(_boxes(ignore)),
            "meta": meta,
        }

    def coco_gt(self) -> dict[str, Any]:
        """COCO ground truth of the samples in sample pixels (ignore regions as ``iscrowd=1``)."""
        ix = self.index
        images = [
            {"image_id": int(i), "width": int(w), "height": int(h)}
            for i, (w, h) in zip(ix.image_ids, ix.sizes, strict=True)
        ]
        boxes = [ix.sample_boxes(i) for i in range(len(ix))]
        return coco_ground_truth(images, [b for b, _ in boxes], [g for _, g in boxes])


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
