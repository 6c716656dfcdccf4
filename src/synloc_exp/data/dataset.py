"""A split of the released layout as a map-style dataset of RGB frames with calibration and annotations."""

from __future__ import annotations

import copy
import hashlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from synloc_exp.data.format import (
    GROUND_TRUTH_KEY,
    SynLocFormatError,
    annotation_path,
    check_image_file,
    image_dir,
    load_annotations,
)
from synloc_exp.io import sha256_file

LAYOUT_HELP = (
    "expected the released SpiideoSynLoc layout: <root>/annotations/<split>.json (the challenge's: "
    "challenge_public.json) and <root>/<split>/NNNNNN.jpg. Download and extract it with task=prepare_data "
    "(see the README, 'Real data'), or use data=synthetic"
)


def scale_point(value: float, scale: float) -> float:
    """A pixel-centre coordinate of one resolution at another ``scale`` times as large: the camera model
    puts pixel centres at integers (the image centre is ``(w - 1) / 2``), so ``u -> scale (u + 0.5) - 0.5``."""
    return scale * (value + 0.5) - 0.5


def scale_annotation(ann: dict, scale: float) -> dict:
    """Pixel fields of one (flat) annotation at a resolution ``scale`` times as large; world fields unchanged.

    The box is made of pixel edges (scaled by ``scale``), the keypoints are pixel centres (:func:`scale_point`),
    so that they ray-cast to the same ground point at either resolution."""
    if scale == 1.0:
        return ann
    out = dict(ann)
    out["bbox"] = [float(v) * scale for v in ann["bbox"]]
    if "area" in ann:
        out["area"] = float(ann["area"]) * scale * scale
    keypoints = list(ann["keypoints"])
    for i in range(0, len(keypoints), 3):
        keypoints[i] = scale_point(keypoints[i], scale)
        keypoints[i + 1] = scale_point(keypoints[i + 1], scale)
    out["keypoints"] = keypoints
    return out


def scale_coco(data: dict, scale: float) -> dict:
    """The whole annotation dict at another resolution of the same frames (the full-HD variant: 0.5)."""
    if scale == 1.0:
        return data
    out = copy.deepcopy(data)
    for image in out["images"]:
        image["width"] = round(image["width"] * scale)
        image["height"] = round(image["height"] * scale)
    out["annotations"] = [scale_annotation(ann, scale) for ann in out["annotations"]]
    return out


class SynLocDataset:
    """Frames of one split. ``ds[i]`` is a dict:

    ``image`` (H, W, 3) uint8 RGB, ``image_id``, ``file_name``, ``width``, ``height``, ``camera_matrix`` (3, 4)
    float64, ``dist_poly`` (9,), ``undist_poly`` (9,), ``annotations`` (list of flat-keypoint dicts).

    ``scale`` serves the full-HD release (``0.5``): the cameras are the same because pixels are normalized by
    the width; annotation pixels, widths and heights are scaled. ``images_root`` lets the frames live in
    another folder than the annotations (the full-HD images with the 4K annotation files).
    ``annotation_files`` maps split names to file names (``challenge_public.json``); a file without an
    ``annotations`` field has no ground truth (``has_ground_truth`` False, every frame without people).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str,
        scale: float = 1.0,
        images_root: str | os.PathLike | None = None,
        check_images: bool = False,
        annotation_files: Mapping[str, str] | None = None,
    ):
        self.root = Path(root)
        self.split = split
        self.scale = float(scale)
        self.images_root = Path(images_root) if images_root else self.root
        self.ann_file = annotation_path(self.root, split, annotation_files)
        if not self.ann_file.is_file():
            raise FileNotFoundError(f"{self.ann_file}: annotation file of split {split!r} not found; {LAYOUT_HELP}")
        declared = load_annotations(self.ann_file)
        self._annotation_size = {im["id"]: (im["width"], im["height"]) for im in declared["images"]}
        self.coco = scale_coco(declared, self.scale)
        self.has_ground_truth = bool(self.coco[GROUND_TRUTH_KEY])
        self.image_dir = image_dir(self.images_root, split)
        self.images = sorted(self.coco["images"], key=lambda im: im["id"])
        self._by_image: dict[int, list[dict]] = {im["id"]: [] for im in self.images}
        for ann in self.coco["annotations"]:
            self._by_image[ann["image_id"]].append(ann)
        if check_images:
            self.check_images()

    def __len__(self) -> int:
        return len(self.images)

    def require_ground_truth(self, purpose: str) -> SynLocDataset:
        """``self``, or a :class:`SynLocFormatError` naming the file when the split has no ground truth."""
        if not self.has_ground_truth:
            raise SynLocFormatError(
                f"{self.ann_file}: top level: field 'annotations': expected the ground truth to {purpose} "
                f"split {self.split!r}, got a file without it (a split published without ground truth)"
            )
        return self

    def image_path(self, index: int) -> Path:
        return self.image_dir / self.images[index]["file_name"]

    def check_images(self, indices=None) -> None:
        """Every (or the given) image file exists with its declared size and decodes to the end."""
        for index in range(len(self)) if indices is None else indices:
            check_image_file(self.image_path(index), self.images[index], str(self.ann_file), index)

    def calibration(self, index: int) -> dict[str, Any]:
        image = self.images[index]
        return {
            "camera_matrix": np.asarray(image["camera_matrix"], dtype=np.float64),
            "dist_poly": np.asarray(image["dist_poly"], dtype=np.float64),
            "undist_poly": np.asarray(image["undist_poly"], dtype=np.float64),
        }

    def annotations(self, index: int) -> list[dict]:
        return self._by_image[self.images[index]["id"]]

    def read_image(self, index: int) -> np.ndarray:
        path = self.image_path(index)
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SynLocFormatError(f"{self.ann_file}: images[{index}]: cannot read image file {path}")
        image = self.images[index]
        if bgr.shape[:2] != (image["height"], image["width"]):
            raise SynLocFormatError(
                f"{self.ann_file}: images[{index}] (id {image['id']}): field 'width/height': expected the size "
                f"of {path} ({bgr.shape[1]}x{bgr.shape[0]}), got {image['width']}x{image['height']}"
            )
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def meta(self, index: int) -> dict[str, Any]:
        """Everything of ``self[index]`` except the pixels (no decoding)."""
        image = self.images[index]
        return {
            "image_id": image["id"],
            "file_name": image["file_name"],
            "width": image["width"],
            "height": image["height"],
            "annotation_size": self._annotation_size[image["id"]],  # (width, height) in the annotation file
            **self.calibration(index),
            "annotations": self.annotations(index),
        }

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(index)
        index %= len(self)
        return {"image": self.read_image(index), **self.meta(index)}


def dataset_fingerprint(
    root: str | os.PathLike,
    split: str,
    images_root: str | os.PathLike | None = None,
    annotation_files: Mapping[str, str] | None = None,
) -> str:
    """sha256 of the annotation file's content and the image files' names and sizes (not their pixels)."""
    digest = hashlib.sha256(sha256_file(annotation_path(root, split, annotation_files)).encode())
    folder = image_dir(images_root or root, split)
    if folder.is_dir():
        for entry in sorted(os.scandir(folder), key=lambda e: e.name):
            digest.update(f"{entry.name}:{entry.stat().st_size};".encode())
    return digest.hexdigest()


def check_layout(
    root: str | os.PathLike,
    splits,
    images_root: str | os.PathLike | None = None,
    annotation_files: Mapping[str, str] | None = None,
) -> None:
    """Fail before any work if a split's annotation file or image folder is missing."""
    root = Path(root)
    missing = [
        str(p)
        for split in splits
        for p in (annotation_path(root, split, annotation_files), image_dir(images_root or root, split))
        if not p.exists()
    ]
    if missing:
        present = sorted(p.name for p in (root / "annotations").glob("*.json"))
        found = (
            f" (annotations/ holds {', '.join(present)}: data.annotation_files.<split>=<file> names another)"
            if present
            else ""
        )
        raise FileNotFoundError(f"data.root={root}: missing {', '.join(missing)}{found}; {LAYOUT_HELP}")
