"""The localizer: frame -> boxes (full | sahi | baat | gt) -> two keypoints per box -> ray casting -> results.

Detector calls are batched over every window of a batch of frames, the pose model over every box of a
batch of frames, and decoding runs ahead of the models in data-loader workers. Results are in the SynLoc
results format: ``image_id``, ``category_id``, ``score``, ``bbox`` [x, y, w, h], ``keypoints`` flat
(pelvis, pelvis_ground) with confidences, ``position_on_pitch`` [x, y] in metres.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from synloc_exp.boxes import xywh_to_xyxy
from synloc_exp.geometry import ray_cast_to_ground
from synloc_exp.inference.detector import detect
from synloc_exp.inference.pose import estimate
from synloc_exp.tiling import baat_windows, merge_detections, sahi_grid, shift_boxes

log = logging.getLogger(__name__)

STRATEGIES = ("full", "sahi", "baat", "gt")
POSITIONS = ("keypoint", "bbox_bottom")
SCORE_MODES = ("detection", "detection_x_keypoint")
GROUND = 1  # keypoint index of pelvis_ground


@dataclass(frozen=True)
class TilingSettings:
    """How boxes are found in a frame (the paper's section 3.1 and its ablation)."""

    strategy: str = "baat"
    slice_size: int = 320
    overlap: float = 0.2
    # sahi: also run the whole frame (SAHI's perform_standard_pred); baat: merge the coarse pass too.
    full_frame_pass: bool = True
    coarse_score: float = 0.001
    # Coarse boxes at or above this score steer BAAT's expansion; None: every coarse box (the paper).
    steer_threshold: float | None = None
    delta: float = 5.0
    max_iter: int = 100
    merge_method: str = "nms"
    merge_metric: str = "iou"
    merge_threshold: float = 0.5
    score_threshold: float = 0.05
    max_detections: int = 100

    def __post_init__(self):
        if self.strategy not in STRATEGIES:
            raise ValueError(f"tiling.strategy must be one of {STRATEGIES}, got {self.strategy!r}")
        if self.merge_method == "greedynmm" and self.score_threshold < 0.1 and self.strategy in ("sahi", "baat"):
            log.warning(
                "tiling.merge_method=greedynmm with tiling.score_threshold=%g: boxes below 0.1 get merged into the "
                "union of the true boxes they overlap (SAHI switches to nms/iou below 0.1); consider "
                "tiling.merge_method=nms tiling.merge_metric=iou",
                self.score_threshold,
            )

    def at_scale(self, scale: float) -> TilingSettings:
        """The settings for frames at ``scale`` times the annotation files' pixels (the config speaks in the
        latter): the grid's slice and BAAT's step scaled, ratios and scores unchanged.

        Raises ``ValueError`` when the slice does not land on a whole number of frame pixels: the grid would
        not be the configured one (e.g. 1280 at 4K is 640 on full-HD frames; 1280 at scale 0.3 is no grid)."""
        if scale == 1.0:
            return self
        size = self.slice_size * scale
        if abs(size - round(size)) > 1e-6 or round(size) < 1:
            raise ValueError(
                f"tiling.slice_size={self.slice_size} (annotation pixels) at frame scale {scale:g} is "
                f"{size:g} frame pixels: expected a whole number (set grid.slice_size so that slice_size x scale "
                "is one)"
            )
        return replace(self, slice_size=round(size), delta=self.delta * scale)


@dataclass
class LocalizerStats:
    """Counters of the two passes: detection (tiling, detector, merging) and localization (pose, rays)."""

    frames: int = 0
    localized_frames: int = 0
    windows: int = 0
    window_area: float = 0.0
    baat_iterations: int = 0
    baat_seconds: float = 0.0
    detections: int = 0
    dropped_rays: int = 0
    seconds: dict[str, float] = field(default_factory=lambda: defaultdict(float))

    def detection_summary(self) -> dict[str, float]:
        frames = max(self.frames, 1)
        out = {
            "frames": float(self.frames),
            "windows_per_frame": self.windows / frames,
            "window_mean_area_px": self.window_area / max(self.windows, 1),
            "detections_per_frame": self.detections / frames,
            "seconds": self.seconds["detect_decode"] + self.seconds["detect"],
        }
        if self.baat_seconds:  # BAAT ran (its iterations may be 0: no coarse box cut by a window)
            out["baat_iterations_per_frame"] = self.baat_iterations / frames
            out["baat_ms_per_frame"] = 1000 * self.baat_seconds / frames
        out["frames_per_second"] = self.frames / out["seconds"] if out["seconds"] else 0.0
        return out

    def localization_summary(self) -> dict[str, float]:
        seconds = self.seconds["localize_decode"] + self.seconds["pose"] + self.seconds["raycast"]
        return {
            "frames": float(self.localized_frames),
            "dropped_rays": float(self.dropped_rays),
            "seconds_pose": self.seconds["pose"],
            "seconds": seconds,
            "frames_per_second": self.localized_frames / seconds if seconds else 0.0,
        }

    def summary(self) -> dict[str, float]:
        return {
            **{f"detect_{k}": v for k, v in self.detection_summary().items()},
            **{f"localize_{k}": v for k, v in self.localization_summary().items()},
        }


class _Frames(Dataset):
    """Decodes frames in data-loader workers so that JPEG decoding overlaps with the models."""

    def __init__(self, dataset, indices: Sequence[int] | None = None):
        self.dataset = dataset
        self.indices = list(range(len(dataset))) if indices is None else list(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict:
        return self.dataset[self.indices[i]]


def _collate(frames: list[dict]) -> list[dict]:
    return frames


def gt_boxes(frame: dict) -> tuple[np.ndarray, np.ndarray]:
    """The ground-truth boxes of a frame with score 1: the upper-bound strategy."""
    boxes = xywh_to_xyxy([ann["bbox"] for ann in frame["annotations"]])
    return boxes, np.ones(len(boxes))


def bbox_bottom_centre(boxes: np.ndarray) -> np.ndarray:
    """(N, 4) xyxy -> (N, 2) bottom centres ``(x1 + x2) / 2, y2`` (the devkit's bbox surrogate)."""
    return np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, boxes[:, 3]], axis=1)


class Localizer:
    """Runs one tiling strategy with a detector, the pose model on every box, and ray casting.

    ``detector`` is an ``RTMDet`` (None for ``gt``); ``pose`` the pose network (None for the
    ``bbox_bottom`` position, which needs no keypoints); ``pose_decode``, ``pose_decode_beta`` and
    ``pose_flip_mode`` how its keypoints are read from the logits (``pose.inference`` in the config).
    ``autocast``: both networks under :func:`~synloc_exp.inference.detector.inference_autocast` on a CUDA
    ``device`` (ignored elsewhere).
    """

    def __init__(
        self,
        tiling: TilingSettings,
        detector=None,
        pose=None,
        detector_input_size: int = 320,
        detector_batch_size: int = 16,
        detector_nms_iou: float = 0.65,
        detector_max_detections: int = 300,
        pose_batch_size: int = 64,
        pose_decode: str = "argmax",
        pose_decode_beta: float = 10.0,
        pose_flip_mode: str = "exact",
        position: str = "keypoint",
        score_mode: str = "detection",
        frames_per_batch: int = 4,
        num_workers: int = 1,
        device: str | torch.device = "cpu",
        autocast: bool = False,
        progress: bool = True,
    ):
        if position not in POSITIONS:
            raise ValueError(f"pipeline.position must be one of {POSITIONS}, got {position!r}")
        if score_mode not in SCORE_MODES:
            raise ValueError(f"pipeline.score_mode must be one of {SCORE_MODES}, got {score_mode!r}")
        self.tiling = tiling
        self.detector = detector.eval().to(device) if detector is not None else None
        self.pose = pose.eval().to(device) if pose is not None else None
        self.detector_input_size = detector_input_size
        self.detector_batch_size = detector_batch_size
        self.detector_nms_iou = detector_nms_iou
        self.detector_max_detections = detector_max_detections
        self.pose_batch_size = pose_batch_size
        self.pose_decode = pose_decode
        self.pose_decode_beta = pose_decode_beta
        self.pose_flip_mode = pose_flip_mode
        self.position = position
        self.score_mode = score_mode
        self.frames_per_batch = frames_per_batch
        self.num_workers = num_workers
        self.device = torch.device(device)
        self.autocast = autocast
        self.progress = progress
        self.stats = LocalizerStats()

    # -- detection ---------------------------------------------------------------------------------
    def _detect(self, images: list[np.ndarray], score_threshold: float) -> list[tuple[np.ndarray, np.ndarray]]:

        return detect(
            self.detector,
            images,
            self.detector_input_size,
            score_threshold=score_threshold,
            batch_size=self.detector_batch_size,
            iou_threshold=self.detector_nms_iou,
            max_detections=self.detector_max_detections,
            device=self.device,
            autocast=self.autocast,
        )

    def _windows(self, t: TilingSettings, frame: dict, coarse: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
        width, height = frame["width"], frame["height"]
        if t.strategy == "sahi":
            return sahi_grid(width, height, t.slice_size, t.overlap)
        start = time.perf_counter()
        windows, iterations = baat_windows(
            width,
            height,
            coarse[0],
            t.slice_size,
            t.overlap,
            delta=t.delta,
            max_iter=t.max_iter,
            scores=coarse[1],
            steer_threshold=t.steer_threshold,
        )
        self.stats.baat_seconds += time.perf_counter() - start
        self.stats.baat_iterations += iterations
        # Grown windows can coincide; detecting on a duplicate adds nothing but time.
        _, first = np.unique(windows, axis=0, return_index=True)
        return windows[np.sort(first)]

    def detect_frames(self, frames: list[dict], scale: float = 1.0) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per frame ``(boxes (N, 4) xyxy frame pixels, scores (N,))``, merged across windows, best first.

        ``scale``: of the frames relative to the annotation files' pixels, in which the tiling is configured."""
        t = self.tiling.at_scale(scale)
        if t.strategy == "gt":
            return [gt_boxes(frame) for frame in frames]
        if self.detector is None:
            raise ValueError(f"tiling.strategy={t.strategy!r} needs a detector")
        images = [frame["image"] for frame in frames]
        if t.strategy == "full":
            found = self._detect(images, t.score_threshold)
            self.stats.windows += len(frames)
            self.stats.window_area += sum(im.shape[0] * im.shape[1] for im in images)
            return [self._cap(b.astype(np.float64), s.astype(np.float64)) for b, s in found]
        coarse = self._detect(images, t.coarse_score) if t.strategy == "baat" else [None] * len(frames)
        windows = [self._windows(t, frame, c) for frame, c in zip(frames, coarse, strict=True)]
        crops = [im[y1:y2, x1:x2] for im, ws in zip(images, windows, strict=True) for x1, y1, x2, y2 in ws]
        if t.full_frame_pass and t.strategy == "sahi":
            # The whole frames go through the same forward passes as the windows (all are letterboxed alike).
            found = self._detect(crops + images, t.score_threshold)
            found, full = found[: len(crops)], found[len(crops) :]
        else:
            found = self._detect(crops, t.score_threshold)
            if t.full_frame_pass:  # BAAT: the coarse pass is the full-frame pass
                full = [(b[s >= t.score_threshold], s[s >= t.score_threshold]) for b, s in coarse]
            else:
                full = [(np.zeros((0, 4)), np.zeros(0))] * len(frames)
        out, k = [], 0
        for ws, (full_boxes, full_scores) in zip(windows, full, strict=True):
            boxes, scores = [np.asarray(full_boxes, dtype=np.float64)], [np.asarray(full_scores, dtype=np.float64)]
            for window in ws:
                crop_boxes, crop_scores = found[k]
                k += 1
                boxes.append(shift_boxes(crop_boxes.astype(np.float64), window[:2]))
                scores.append(crop_scores.astype(np.float64))
            self.stats.windows += len(ws)
            self.stats.window_area += float(((ws[:, 2] - ws[:, 0]) * (ws[:, 3] - ws[:, 1])).sum())
            merged, merged_scores, _ = merge_detections(
                np.concatenate(boxes),
                np.concatenate(scores),
                method=t.merge_method,
                metric=t.merge_metric,
                threshold=t.merge_threshold,
            )
            out.append(self._cap(merged, merged_scores))
        return out

    def _cap(self, boxes: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        order = np.argsort(-scores, kind="stable")[: self.tiling.max_detections]
        return boxes[order].reshape(-1, 4), scores[order]

    # -- keypoints and positions -------------------------------------------------------------------
    def keypoints(self, frames: list[dict], boxes: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per frame ``(keypoints (N, 2, 2) frame pixels, confidences (N, 2))``; a confidence is a probability
        in [0, 1] (:meth:`~synloc_exp.models.simcc.SimCCCodec.probability`; 1 for ``bbox_bottom``)."""
        if self.position == "bbox_bottom":
            out = []
            for b in boxes:
                bottom = bbox_bottom_centre(b)
                centre = np.stack([(b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2], axis=1)
                out.append((np.stack([centre, bottom], axis=1), np.ones((len(b), 2))))
            return out

        if self.pose is None:
            raise ValueError("pipeline.position='keypoint' needs a pose model")

        found = estimate(
            self.pose,
            [f["image"] for f in frames],
            boxes,
            batch_size=self.pose_batch_size,
            decode=self.pose_decode,
            decode_beta=self.pose_decode_beta,
            flip_mode=self.pose_flip_mode,
            autocast=self.autocast,
        )
        return [(f["keypoints"], f["probabilities"]) for f in found]

    def frame_results(
        self, frame: dict, boxes: np.ndarray, scores: np.ndarray, keypoints: np.ndarray, confidences: np.ndarray
    ) -> list[dict]:
        xy, valid = ray_cast_to_ground(
            frame["camera_matrix"], frame["undist_poly"], keypoints[:, GROUND], frame["width"], frame["height"]
        )
        self.stats.dropped_rays += int((~valid).sum())
        if self.score_mode == "detection_x_keypoint":
            # Both factors are probabilities, so the product stays in [0, 1] and boxes of equal keypoint
            # confidence keep their order (a raw SimCC logit can be negative and reverse it).
            scores = scores * confidences[:, GROUND]
        results = []
        for i in np.flatnonzero(valid):
            x1, y1, x2, y2 = boxes[i].tolist()
            flat = np.concatenate([keypoints[i], confidences[i][:, None]], axis=1).reshape(-1)
            results.append(
                {
                    "image_id": int(frame["image_id"]),
                    "category_id": 1,
                    "score": float(scores[i]),
                    "bbox": [x1, y1, x2 - x1, y2 - y1],
                    "keypoints": [float(v) for v in flat],
                    "position_on_pitch": [float(xy[i, 0]), float(xy[i, 1])],
                }
            )
        return results

    def _loader(self, dataset, indices: Sequence[int] | None) -> DataLoader:
        # Not pinned: the frames come as numpy arrays, which pinning leaves in pageable memory; what reaches the
        # GPU is built from them in this process (letterboxed batches, pose crops).
        return DataLoader(
            _Frames(dataset, indices),
            batch_size=self.frames_per_batch,
            num_workers=self.num_workers,
            collate_fn=_collate,
            persistent_workers=False,
        )

    def _timed(self, phase: str, start: float) -> float:
        now = time.perf_counter()
        self.stats.seconds[phase] += now - start
        return now

    def run_detection(self, dataset, indices: Sequence[int] | None = None) -> list[dict]:
        """Boxes of every (or the given) frame: ``[{image_id, boxes (N, 4) xyxy frame pixels, scores (N,)}]``,
        with the tiling laid at the dataset's pixel scale (``dataset.scale``, 1 when it has none)."""
        scale = float(getattr(dataset, "scale", 1.0))
        self.tiling.at_scale(scale)  # a grid the frames cannot hold fails before the first frame
        out: list[dict] = []
        clock = time.perf_counter()
        with torch.inference_mode():
            for frames in tqdm(
                self._loader(dataset, indices), desc=f"detect ({self.tiling.strategy})", disable=not self.progress
            ):
                clock = self._timed("detect_decode", clock)
                for frame, (boxes, scores) in zip(frames, self.detect_frames(frames, scale), strict=True):
                    out.append({"image_id": int(frame["image_id"]), "boxes": boxes.tolist(), "scores": scores.tolist()})
                    self.stats.detections += len(boxes)
                self.stats.frames += len(frames)
                clock = self._timed("detect", clock)
        return out

    def run_localization(self, dataset, detections: Sequence[dict], indices: Sequence[int] | None = None) -> list[dict]:
        """Keypoints, ray casting and results for the boxes of :meth:`run_detection`; the results' pixels
        (boxes, keypoints) are the annotation files' (frame pixels / ``dataset.scale``), as the evaluation
        and the server read them."""
        scale = float(getattr(dataset, "scale", 1.0))
        by_image = {d["image_id"]: d for d in detections}
        results: list[dict] = []
        clock = time.perf_counter()
        with torch.inference_mode():
            for frames in tqdm(
                self._loader(dataset, indices), desc=f"localize ({self.position})", disable=not self.progress
            ):
                clock = self._timed("localize_decode", clock)
                found = [by_image.get(int(f["image_id"]), {"boxes": [], "scores": []}) for f in frames]
                boxes = [np.asarray(d["boxes"], dtype=np.float64).reshape(-1, 4) for d in found]
                scores = [np.asarray(d["scores"], dtype=np.float64) for d in found]
                keypoints = self.keypoints(frames, boxes)
                clock = self._timed("pose", clock)
                for frame, b, s, (kps, conf) in zip(frames, boxes, scores, keypoints, strict=True):
                    frame, b, kps = self.annotation_pixels(frame, b, np.asarray(kps), scale)
                    results.extend(self.frame_results(frame, b, s, kps, np.asarray(conf)))
                self.stats.localized_frames += len(frames)
                clock = self._timed("raycast", clock)
        return results

    def annotation_pixels(
        self, frame: dict, boxes: np.ndarray, keypoints: np.ndarray, scale: float
    ) -> tuple[dict, np.ndarray, np.ndarray]:
        """A frame's boxes (N, 4) and keypoints (N, 2, 2) from frame pixels to the annotation files' (frames at
        ``scale`` of those), with the frame's size in the annotation file, so that positions are ray-cast as
        the evaluator casts the results' keypoints.

        Boxes are edges (scaled by 1 / scale); keypoints are pixel centres, as the camera model reads them
        (``(u + 0.5) / scale - 0.5``). The box-bottom position is taken from the rescaled box, as the devkit's
        surrogate takes it."""
        if scale == 1.0:
            return frame, boxes, keypoints
        width, height = frame["annotation_size"]
        boxes = boxes / scale
        if self.position == "bbox_bottom":
            keypoints = self.keypoints([], [boxes])[0][0]
        else:
            keypoints = (keypoints + 0.5) / scale - 0.5
        return {**frame, "width": width, "height": height}, boxes, keypoints

    def run(self, dataset, indices: Sequence[int] | None = None) -> list[dict]:
        """Localize every (or the given) frame of ``dataset``; returns the results list."""
        return self.run_localization(dataset, self.run_detection(dataset, indices), indices)

    def settings(self) -> dict:
        return {**asdict(self.tiling), "position": self.position, "score_mode": self.score_mode}
