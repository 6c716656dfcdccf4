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
    Records,
    SynLocFormatError,
    annotation_path,
    annotation_table,
    check_image_file,
    image_dir,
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

    The split is held as the columns of the process's :func:`~synloc_exp.data.format.annotation_table` (the
    file is parsed once however many datasets open it) plus a few index arrays, and no dict per annotation:
    data-loader workers share it rather than copying it. ``annotations(i)``, ``meta(i)`` and ``coco`` build
    fresh dicts on each call (``coco``: the whole split, as :func:`scale_coco` of the loaded file gives it).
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
        self.annotation_table = annotation_table(self.ann_file)
        self.has_ground_truth = self.annotation_table.has_ground_truth
        self.image_dir = image_dir(self.images_root, split)
        images, annotations = self.annotation_table.images, self.annotation_table.annotations
        ids = _int_column(images, "id")
        self._order = np.argsort(ids, kind="stable")  # file position of the i-th frame by id
        self._ids = ids[self._order]
        self._declared = np.stack([_int_column(images, "width"), _int_column(images, "height")], 1)[self._order]
        self._size = np.array([[round(v * self.scale) for v in row] for row in self._declared.tolist()], np.int64)
        self._size = self._size.reshape(-1, 2)
        names = images.values("file_name")
        self._file_names = () if names is None else names  # a read-only array of the names (or a tuple)
        # frame (by id) of each annotation; a frame's annotations in file order
        frame = np.searchsorted(self._ids, _int_column(annotations, "image_id"))
        self._ann_order = np.argsort(frame, kind="stable")
        self._ann_start = np.concatenate([[0], np.cumsum(np.bincount(frame, minlength=len(ids)))])
        self._images = images
        self._annotations = annotations if self.scale == 1.0 else _scaled_annotations(annotations, self.scale)
        if check_images:
            self.check_images()

    def __len__(self) -> int:
        return len(self._order)

    @property
    def coco(self) -> dict:
        """The split as a COCO dict (fresh on each access): the loaded file at this dataset's pixel scale."""
        images = self._images
        if self.scale != 1.0 and len(self):
            size = np.empty_like(self._size)
            size[self._order] = self._size
            images = images.replace(width=lambda _: size[:, 0], height=lambda _: size[:, 1])
        return self.annotation_table.to_coco(images, self._annotations)

    def require_ground_truth(self, purpose: str) -> SynLocDataset:
        """``self``, or a :class:`SynLocFormatError` naming the file when the split has no ground truth."""
        if not self.has_ground_truth:
            raise SynLocFormatError(
                f"{self.ann_file}: top level: field 'annotations': expected the ground truth to {purpose} "
                f"split {self.split!r}, got a file without it (a split published without ground truth)"
            )
        return self

    def _image(self, index: int) -> dict[str, Any]:
        """The ``id``, ``file_name``, ``width`` and ``height`` (at this scale) of frame ``index``."""
        width, height = self._size[index].tolist()
        file_name = str(self._file_names[self._order[index]])
        return {"id": int(self._ids[index]), "file_name": file_name, "width": width, "height": height}

    def image_path(self, index: int) -> Path:
        return self.image_dir / str(self._file_names[self._order[index]])

    def check_images(self, indices=None) -> None:
        """Every (or the given) image file exists with its declared size and decodes to the end."""
        for index in range(len(self)) if indices is None else indices:
            check_image_file(self.image_path(index), self._image(index), str(self.ann_file), index)

    def calibration(self, index: int) -> dict[str, Any]:
        position = self._order[index]
        return {
            field: np.array(self._images.array(field)[position], dtype=np.float64)
            for field in ("camera_matrix", "dist_poly", "undist_poly")
        }

    def annotations(self, index: int) -> list[dict]:
        """Fresh dicts of frame ``index``'s annotations, in the file's order."""
        return self._annotations.rows(self._ann_order[self._ann_start[index] : self._ann_start[index + 1]])

    def read_image(self, index: int) -> np.ndarray:
        path = self.image_path(index)
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SynLocFormatError(f"{self.ann_file}: images[{index}]: cannot read image file {path}")
        image = self._image(index)
        if bgr.shape[:2] != (image["height"], image["width"]):
            raise SynLocFormatError(
                f"{self.ann_file}: images[{index}] (id {image['id']}): field 'width/height': expected the size "
                f"of {path} ({bgr.shape[1]}x{bgr.shape[0]}), got {image['width']}x{image['height']}"
            )
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def meta(self, index: int) -> dict[str, Any]:
        """Everything of ``self[index]`` except the pixels (no decoding)."""
        image = self._image(index)
        return {
            "image_id": image["id"],
            "file_name": image["file_name"],
            "width": image["width"],
            "height": image["height"],
            "annotation_size": tuple(self._declared[index].tolist()),  # (width, height) in the annotation file
            **self.calibration(index),
            "annotations": self.annotations(index),
        }

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -len(self) <= index < len(self):
            raise IndexError(index)
        index %= len(self)
        return {"image": self.read_image(index), **self.meta(index)}


def _int_column(records: Records, field: str) -> np.ndarray:
    """(N,) int64 field of validated records (an empty file has no columns)."""
    values = records.array(field)
    return np.zeros(0, np.int64) if values is None else values


def _scaled_annotations(annotations: Records, scale: float) -> Records:
    """:func:`scale_annotation` of every annotation, on the columns."""
    if not len(annotations):
        return annotations

    def keypoints(flat: np.ndarray) -> np.ndarray:
        out = flat.astype(np.float64)
        out[:, 0::3] = scale * (out[:, 0::3] + 0.5) - 0.5
        out[:, 1::3] = scale * (out[:, 1::3] + 0.5) - 0.5
        return out

    fields = {"bbox": lambda box: box.astype(np.float64) * scale, "keypoints": keypoints}
    if "area" in annotations:
        fields["area"] = lambda area: area.astype(np.float64) * scale * scale
    return annotations.replace(**fields)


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
