"""Raw SynLoc scenes (``objects.json``, ``camera_matrix.npy``, ``lens.json``, ``rgb.jpg``) -> a released split.

Same fields and meaning as the devkit's ``make_coco.py``: one image per scene, numbered in the given
order as ``NNNNNN.jpg``; one annotation per object of class ``human`` (objects sorted by key), ids counted
from 0 across the split; pelvis keypoint = projection of ``keypoints.pelvis``, pelvis_ground = projection
of the pelvis at z = 0, ``keypoints_3d`` both points, ``position_on_pitch`` the pelvis (x, y); bbox from
``bounding_box_tighter`` or ``bounding_box_tight`` ([u0, u1, v0, v1] -> [u0, v0, u1 - u0, v1 - v0]); area
the pixel count of the person's id in ``segmentations.npy.gz``. Scenes without segmentations get the
box area instead, and the file's ``info.area_source`` says so.
"""

from __future__ import annotations

import gzip
import io
import json
import logging
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from synloc_exp.data.format import (
    CATEGORIES,
    SynLocFormatError,
    annotation_path,
    image_size,
    write_annotations,
)
from synloc_exp.geometry import camera_from_lens, project_to_image

log = logging.getLogger(__name__)

SCENE_FILES = ("objects.json", "camera_matrix.npy", "lens.json", "rgb.jpg")


def find_scenes(source: str | os.PathLike) -> list[Path]:
    """A scene folder itself, or every scene folder below ``source`` (sorted by path)."""
    source = Path(source)
    if (source / "objects.json").is_file():
        return [source]
    scenes = sorted(p.parent for p in source.rglob("objects.json"))
    if not scenes:
        raise FileNotFoundError(f"{source}: no scene folders (with {', '.join(SCENE_FILES)}) found")
    return scenes


def _load_scene(scene: Path) -> tuple[dict, np.ndarray, dict]:
    missing = [name for name in SCENE_FILES if not (scene / name).is_file()]
    if missing:
        raise SynLocFormatError(f"{scene}: scene folder lacks {', '.join(missing)}")
    with open(scene / "objects.json", encoding="utf-8") as handle:
        objects = json.load(handle)
    with open(scene / "lens.json", encoding="utf-8") as handle:
        lens = json.load(handle)
    return objects, np.load(scene / "camera_matrix.npy"), lens


def _segmentation_areas(scene: Path) -> np.ndarray | None:
    path = scene / "segmentations.npy.gz"
    if not path.is_file():
        return None
    return np.load(io.BytesIO(gzip.decompress(path.read_bytes())))


def _box(obj: dict, where: str) -> list[float]:
    for key in ("bounding_box_tighter", "bounding_box_tight"):
        if key in obj:
            u0, u1, v0, v1 = (float(v) for v in obj[key])
            return [u0, v0, u1 - u0, v1 - v0]
    raise SynLocFormatError(f"{where}: field 'bounding_box_tight': expected [u0, u1, v0, v1], missing")


def scene_annotations(scene: Path, image_id: int, first_id: int) -> tuple[dict, list[dict], str]:
    """The image entry and the annotations of one scene; returns the area source too."""
    objects, camera4, lens = _load_scene(scene)
    camera, dist_poly, undist_poly = camera_from_lens(camera4, lens)
    width, height = image_size(scene / "rgb.jpg")
    segmentation = _segmentation_areas(scene)
    image = {
        "id": image_id,
        "file_name": f"{image_id:06d}.jpg",
        "width": width,
        "height": height,
        "camera_matrix": camera.tolist(),
        "dist_poly": dist_poly.tolist(),
        "undist_poly": undist_poly.tolist(),
    }
    annotations = []
    for key, obj in sorted(objects.items()):
        if obj.get("class") != "human":
            continue
        where = f"{scene / 'objects.json'}: object {key!r}"
        try:
            pelvis = np.asarray(obj["keypoints"]["pelvis"], dtype=np.float64)
        except KeyError as err:
            raise SynLocFormatError(f"{where}: field 'keypoints.pelvis': expected [x, y, z], missing") from err
        ground = pelvis * np.array([1.0, 1.0, 0.0])
        pixels = project_to_image(camera, dist_poly, np.stack([pelvis, ground]), width, height)
        bbox = _box(obj, where)
        area = int((segmentation == obj["segmentation_id"]).sum()) if segmentation is not None else bbox[2] * bbox[3]
        annotations.append(
            {
                "id": first_id + len(annotations),
                "image_id": image_id,
                "category_id": 1,
                "bbox": bbox,
                "area": area,
                "keypoints": [[*pixels[0].tolist(), 1], [*pixels[1].tolist(), 1]],
                "keypoints_3d": [[*pelvis.tolist(), 1.0], [*ground.tolist(), 1.0]],
                "position_on_pitch": pelvis[:2].tolist(),
            }
        )
    return image, annotations, "segmentation" if segmentation is not None else "bbox"


def _place_image(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def convert_scenes(
    scenes: Sequence[str | os.PathLike], out_root: str | os.PathLike, split: str, overwrite: bool = False
) -> Path:
    """Write ``<out_root>/<split>/NNNNNN.jpg`` and ``<out_root>/annotations/<split>.json``; returns the json path.

    A finished split is never replaced silently: pass ``overwrite=True``. The annotation file is written
    last and atomically, so an interrupted conversion leaves no file a reader would trust.
    """
    out_root = Path(out_root)
    ann_file = annotation_path(out_root, split)
    if ann_file.exists() and not overwrite:
        raise FileExistsError(f"{ann_file} exists; pass overwrite=true to replace split {split!r}")
    image_folder = out_root / split
    if image_folder.exists() and overwrite:
        # The old annotation file goes first: it must never list frames that are gone.
        ann_file.unlink(missing_ok=True)
        shutil.rmtree(image_folder)
    image_folder.mkdir(parents=True, exist_ok=True)
    images, annotations, sources = [], [], set()
    for image_id, scene in enumerate(Path(s) for s in scenes):
        image, anns, area_source = scene_annotations(scene, image_id, len(annotations))
        images.append(image)
        annotations.extend(anns)
        sources.add(area_source)
        _place_image(scene / "rgb.jpg", image_folder / image["file_name"])
    if "bbox" in sources:
        log.warning("some scenes have no segmentations.npy.gz: their area is the box area")
    data = {
        "info": {"area_source": "+".join(sorted(sources)), "converted_from": [str(s) for s in scenes]},
        "images": images,
        "annotations": annotations,
        "categories": CATEGORIES,
    }
    return write_annotations(ann_file, data)
