"""Top-down person crops for the pose model: the on-disk crop cache, augmentation, datasets.

The crop geometry (mmpose's top-down centre/scale and 2x3 affines) is :mod:`synloc_exp.boxes`'.

The cache cuts every person once from its frame, with a margin around the padded box for the scale,
shift and rotation augmentations, at a fixed size, and stores the crops as JPEG bytes in one file beside an
index (``.npz``) of the geometry, keypoints, world positions and cameras. A training epoch reads only the
small crops; it never decodes a full frame. The cache key is the split's dataset fingerprint plus the crop
settings, so changed data or settings build a new cache. A build cuts fixed shards of frames, in a pool of
processes where asked, each shard written atomically on its own: a killed build resumes from its finished
shards, and the shards are joined in frame order, so the cache's bytes do not depend on the number of workers.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import shutil
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import lightning as L
import numpy as np
import torch
from filelock import FileLock
from torch.utils.data import Dataset
from tqdm import tqdm

from synloc_exp.boxes import apply_affine, box_to_center_scale, compose_affine, invert_affine, warp_matrices
from synloc_exp.data import SynLocDataset, dataset_fingerprint
from synloc_exp.io import atomic_write, config_hash, read_json, write_json
from synloc_exp.training.sampling import pins_memory, train_loader

log = logging.getLogger(__name__)

CACHE_VERSION = 1
NUM_KEYPOINTS = 2
# Frames a build cuts as one unit: one task of the pool, one pair of files that a resumed build reuses. Fixed
# rather than derived from the worker count, so the shards, and the cache joined from them, are the same for
# any pool.
SHARD_FRAMES = 256
# The most cutting processes ``cache_worker_count(None)`` gives, as loader_workers caps the loader's: each one
# holds its own copy of the split's annotations.
MAX_CACHE_WORKERS = 8
# The index's members, in file order: one row per crop, then one row per frame.
CROP_FIELDS = (
    "ann_id",
    "image_id",
    "bbox",
    "area",
    "keypoints",
    "position_on_pitch",
    "center",
    "scale",
    "cache_from_frame",
    "offset",
    "length",
)
IMAGE_FIELDS = (
    "image_id_list",
    "image_width",
    "image_height",
    "image_camera_matrix",
    "image_dist_poly",
    "image_undist_poly",
    "image_file_name",
)
# np.savez stamps each member with the time of writing; a fixed stamp makes equal arrays equal bytes.
ZIP_DATE_TIME = (1980, 1, 1, 0, 0, 0)


# The crop cache
# ----------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CropSettings:
    """How crops are cut: network input (w, h), box padding, cache margin and cache pixel density.

    The cache holds ``margin`` times the padded box, at ``density`` cache pixels per input pixel at scale 1.
    """

    input_size: tuple[int, int] = (96, 128)
    padding: float = 1.25
    margin: float = 1.6
    density: float = 1.0
    jpeg_quality: int = 95

    def __post_init__(self) -> None:
        if len(self.input_size) != 2 or min(self.input_size) <= 0:
            raise ValueError(f"CropSettings.input_size must be (w, h) > 0, got {self.input_size}")
        if self.padding <= 0 or self.margin < 1 or self.density <= 0:
            raise ValueError(
                f"CropSettings: padding > 0, margin >= 1 and density > 0 expected, got {self.padding}, "
                f"{self.margin}, {self.density}"
            )
        object.__setattr__(self, "input_size", (int(self.input_size[0]), int(self.input_size[1])))

    @property
    def aspect(self) -> float:
        return self.input_size[0] / self.input_size[1]

    @property
    def cache_size(self) -> tuple[int, int]:
        w, h = self.input_size
        return (round(w * self.margin * self.density), round(h * self.margin * self.density))


@dataclass(frozen=True)
class SplitSource:
    """The arguments that open a split as a :class:`~synloc_exp.data.SynLocDataset`: what a cutting process
    is sent instead of the dataset, so that it loads the annotations once itself."""

    root: str
    split: str
    scale: float = 1.0
    images_root: str | None = None
    annotation_files: dict[str, str] | None = None

    @classmethod
    def of(cls, dataset: SynLocDataset) -> SplitSource:
        files = {dataset.split: dataset.ann_file.name}
        return cls(str(dataset.root), dataset.split, dataset.scale, str(dataset.images_root), files)

    def open(self) -> SynLocDataset:
        return SynLocDataset(
            self.root,
            self.split,
            scale=self.scale,
            images_root=self.images_root,
            annotation_files=self.annotation_files,
        )


@dataclass
class CropCache:
    """A built cache: per-crop arrays (index order) and the JPEG blob, read lazily."""

    path: Path
    settings: CropSettings
    arrays: dict[str, np.ndarray] = field(repr=False)

    def __len__(self) -> int:
        return len(self.arrays["ann_id"])

    def read(self, index: int) -> np.ndarray:
        """The cached crop ``index`` as (Hc, Wc, 3) uint8 RGB."""
        start, length = int(self.arrays["offset"][index]), int(self.arrays["length"][index])
        with open(self.path / "crops.bin", "rb") as handle:
            handle.seek(start)
            data = np.frombuffer(handle.read(length), dtype=np.uint8)
        bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{self.path / 'crops.bin'}: crop {index} is not a readable JPEG (delete the cache)")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def coco(self) -> dict[str, Any]:
        """Ground truth of the cached split as a COCO dict (every annotation has a crop)."""
        a = self.arrays
        images = [
            {
                "id": int(image_id),
                "width": int(a["image_width"][i]),
                "height": int(a["image_height"][i]),
                "camera_matrix": a["image_camera_matrix"][i].tolist(),
                "dist_poly": a["image_dist_poly"][i].tolist(),
                "undist_poly": a["image_undist_poly"][i].tolist(),
                "file_name": str(a["image_file_name"][i]),
            }
            for i, image_id in enumerate(a["image_id_list"])
        ]
        annotations = [
            {
                "id": int(a["ann_id"][i]),
                "image_id": int(a["image_id"][i]),
                "category_id": 1,
                "bbox": a["bbox"][i].tolist(),
                "area": float(a["area"][i]),
                "iscrowd": 0,
                "keypoints": a["keypoints"][i].reshape(-1).tolist(),
                "position_on_pitch": a["position_on_pitch"][i].tolist(),
            }
            for i in range(len(self))
        ]
        return {"images": images, "annotations": annotations, "categories": [{"id": 1, "name": "person"}]}


def cache_key(fingerprint: str, settings: CropSettings, scale: float = 1.0) -> str:
    """The crops of a split: its content, the crop settings and the pixel scale the frames are read at."""
    return config_hash(
        {"fingerprint": fingerprint, "settings": asdict(settings), "scale": float(scale), "version": CACHE_VERSION}
    )


def cache_worker_count(requested: int | None) -> int:
    """The processes that cut a cache: ``requested``, or for None the cores this process may run on, at most
    :data:`MAX_CACHE_WORKERS`. 0 and 1 cut in this process."""
    if requested is None:
        try:
            cores = len(os.sched_getaffinity(0))
        except AttributeError:  # no affinity masks (macOS, Windows)
            cores = os.cpu_count() or 1
        return min(cores, MAX_CACHE_WORKERS)
    if isinstance(requested, bool) or not isinstance(requested, int) or requested < 0:
        raise ValueError(
            f"pose crop cache: field 'cache_workers': expected a non-negative int or null, got {requested!r}"
        )
    return requested


def build_crop_cache(
    dataset: SynLocDataset,
    cache_root: str | os.PathLike,
    fingerprint: str,
    settings: CropSettings,
    workers: int | None = 0,
    progress: bool | None = None,
) -> CropCache:
    """Cut (once) or open the crop cache of a :class:`~synloc_exp.data.SynLocDataset` split.

    The cache lives in ``cache_root/pose_crops/<split>-<key>``; concurrent builders wait on a file lock. A
    build cuts shards of :data:`SHARD_FRAMES` frames into ``.<split>-<key>.build/``, each written atomically,
    in ``workers`` processes (:func:`cache_worker_count`; 0 or 1: in this one). A killed build leaves its finished
    shards there and the next build cuts only the others. The shards are joined in frame order into a folder
    renamed into place when complete, so the cache's bytes are the same whatever the number of workers.
    ``progress``: a bar over the frames on stderr (None: on a terminal, while this module logs at INFO).
    The workers are spawned: a script that asks for them needs the ``if __name__ == "__main__":`` guard.
    """
    workers = cache_worker_count(workers)
    root = Path(cache_root) / "pose_crops"
    path = root / f"{dataset.split}-{cache_key(fingerprint, settings, dataset.scale)}"
    build = root / f".{path.name}.build"
    root.mkdir(parents=True, exist_ok=True)
    with FileLock(str(path) + ".lock"):
        if not (path / "index.npz").is_file():
            _build(dataset, path, build, fingerprint, settings, workers, progress)
        # What a build killed between renaming the cache into place and this removal left behind.
        shutil.rmtree(build, ignore_errors=True)
    return open_crop_cache(path)


def open_crop_cache(path: str | os.PathLike) -> CropCache:
    path = Path(path)
    meta = read_json(path / "meta.json")
    settings = CropSettings(**{**meta["settings"], "input_size": tuple(meta["settings"]["input_size"])})
    with np.load(path / "index.npz", allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    return CropCache(path, settings, arrays)


def _build(
    dataset: SynLocDataset,
    path: Path,
    build: Path,
    fingerprint: str,
    settings: CropSettings,
    workers: int,
    progress: bool | None,
) -> None:
    """Cut the shards ``build/shards/`` lacks, join them all into ``build/cache/`` and rename that to ``path``."""
    started = time.monotonic()
    shards = [range(start, min(start + SHARD_FRAMES, len(dataset))) for start in range(0, len(dataset), SHARD_FRAMES)]
    shard_dir = build / "shards"
    shard_dir.mkdir(parents=True, exist_ok=True)
    pending = [i for i, frames in enumerate(shards) if _read_shard(shard_dir, i, frames) is None]
    processes = min(workers, len(pending))
    _log_plan(dataset, settings, path, len(shards), len(pending), processes)
    disable = (None if log.isEnabledFor(logging.INFO) else True) if progress is None else not progress
    bar = tqdm(
        total=sum(len(shards[i]) for i in pending), desc=f"pose crops {dataset.split}", unit="frame", disable=disable
    )
    with bar:
        _cut_shards(dataset, shard_dir, {i: shards[i] for i in pending}, settings, processes, bar.update)
    out = build / "cache"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    crops, size = _join_shards(shard_dir, shards, out)
    write_json(out / "meta.json", {"fingerprint": fingerprint, "settings": asdict(settings)})
    if path.exists():
        shutil.rmtree(path)
    os.replace(out, path)
    log.info(
        "pose crop cache built: %s (%d crops, %s, %.0f s)", path, crops, _size_text(size), time.monotonic() - started
    )


def _cut_shards(
    dataset: SynLocDataset,
    shard_dir: Path,
    shards: Mapping[int, range],
    settings: CropSettings,
    processes: int,
    done: Callable[[int], Any],
) -> None:
    """Cut the shards ``{index: frames}`` in this process (``processes`` <= 1) or in a pool of that many;
    ``done(frames)`` after each."""
    if processes <= 1:
        for shard, frames in shards.items():
            done(_cut_shard(dataset, shard_dir, shard, frames, settings))
        return
    # spawn: the workers start clean whatever this process holds (CUDA, Lightning's threads). An executor rather
    # than a Pool: a worker that dies (out of memory) fails the build instead of hanging it.
    pool = ProcessPoolExecutor(
        processes,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_open_worker_dataset,
        initargs=(SplitSource.of(dataset),),
    )
    with pool:
        futures = [pool.submit(_cut_shard_task, (shard_dir, i, frames, settings)) for i, frames in shards.items()]
        try:
            for future in as_completed(futures):
                done(future.result())
        except BaseException:
            pool.shutdown(cancel_futures=True)  # the shards being cut still finish, for the next build
            raise


def _log_plan(
    dataset: SynLocDataset, settings: CropSettings, path: Path, shards: int, pending: int, processes: int
) -> None:
    """One line before a build: the split, its frames and crops (from the annotations), the crop size, the size
    on disk estimated from the crops of the first frame with people, and who cuts how many shards."""
    crops = sum(len(dataset.annotations(i)) for i in range(len(dataset)))
    sample = next((i for i in range(len(dataset)) if dataset.annotations(i)), None)
    encoded = [] if sample is None else _cut_frame(dataset.read_image(sample), dataset.annotations(sample), settings)[0]
    per_crop = sum(map(len, encoded)) / max(len(encoded), 1)
    w, h = settings.cache_size
    log.info(
        "pose crop cache of split %r: %d frames, %d crops of %dx%d px at JPEG quality %d, about %s on disk "
        "(%.1f kB a crop, measured on the %d crops of frame %s); cutting %d of %d shards (%d frames each) in %s "
        "into %s",
        dataset.split,
        len(dataset),
        crops,
        w,
        h,
        settings.jpeg_quality,
        _size_text(crops * per_crop),
        per_crop / 1e3,
        len(encoded),
        sample,
        pending,
        shards,
        SHARD_FRAMES,
        f"{processes} worker processes" if processes > 1 else "this process",
        path,
    )


def _size_text(size: float) -> str:
    return f"{size / 1e9:.2f} GB" if size >= 1e9 else f"{size / 1e6:.1f} MB"


def _cut_frame(
    frame: np.ndarray, anns: Sequence[Mapping[str, Any]], settings: CropSettings
) -> tuple[list[bytes], np.ndarray, np.ndarray, np.ndarray]:
    """The JPEG bytes of each person's crop of ``frame`` (H, W, 3) uint8 RGB, with its centre (N, 2), scale
    (N, 2) and frame -> cache affine (N, 2, 3)."""
    cache_w, cache_h = settings.cache_size
    boxes = np.array([a["bbox"] for a in anns], dtype=np.float64)
    center, scale = box_to_center_scale(boxes, settings.aspect, settings.padding)
    matrices = warp_matrices(center, scale * settings.margin, (cache_w, cache_h))
    encoded = []
    for ann, m in zip(anns, matrices, strict=True):
        crop = cv2.warpAffine(frame, m, (cache_w, cache_h), flags=cv2.INTER_LINEAR)
        ok, data = cv2.imencode(
            ".jpg", cv2.cvtColor(crop, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, settings.jpeg_quality]
        )
        if not ok:
            raise RuntimeError(f"could not encode the crop of annotation {ann['id']}")
        encoded.append(data.tobytes())
    return encoded, center, scale, matrices


def _shard_paths(shard_dir: Path, shard: int) -> tuple[Path, Path]:
    """The shard's index (``.npz``, written last: its presence marks the shard done) and its JPEG bytes."""
    return shard_dir / f"{shard:05d}.npz", shard_dir / f"{shard:05d}.bin"


def _cut_shard(dataset: SynLocDataset, shard_dir: Path, shard: int, frames: range, settings: CropSettings) -> int:
    """Cut the crops of ``frames`` into the files of ``shard``; returns the number of frames."""
    rows: dict[str, list] = {k: [] for k in CROP_FIELDS}
    images: dict[str, list] = {k: [] for k in IMAGE_FIELDS}
    index_path, blob_path = _shard_paths(shard_dir, shard)
    offset = 0
    with atomic_write(blob_path, "wb") as blob:
        for index in frames:
            meta = dataset.meta(index)
            images["image_id_list"].append(meta["image_id"])
            images["image_width"].append(meta["width"])
            images["image_height"].append(meta["height"])
            images["image_camera_matrix"].append(meta["camera_matrix"])
            images["image_dist_poly"].append(meta["dist_poly"])
            images["image_undist_poly"].append(meta["undist_poly"])
            images["image_file_name"].append(meta["file_name"])
            anns = meta["annotations"]
            if not anns:
                continue
            encoded, center, scale, matrices = _cut_frame(dataset.read_image(index), anns, settings)
            for ann, data, c, s, m in zip(anns, encoded, center, scale, matrices, strict=True):
                blob.write(data)
                rows["offset"].append(offset)
                rows["length"].append(len(data))
                offset += len(data)
                rows["ann_id"].append(ann["id"])
                rows["image_id"].append(meta["image_id"])
                rows["bbox"].append(ann["bbox"])
                rows["area"].append(ann.get("area", ann["bbox"][2] * ann["bbox"][3]))
                rows["keypoints"].append(np.asarray(ann["keypoints"], dtype=np.float64).reshape(-1, 3))
                rows["position_on_pitch"].append(ann["position_on_pitch"])
                rows["center"].append(c)
                rows["scale"].append(s)
                rows["cache_from_frame"].append(m)
    span = np.array([frames.start, frames.stop], dtype=np.int64)
    _save_npz(index_path, {**_index_arrays(rows, images), "frames": span})
    return len(frames)


# The dataset of a cutting process, opened once by the pool's initializer.
_worker: dict[str, SynLocDataset] = {}


def _open_worker_dataset(source: SplitSource) -> None:
    cv2.setNumThreads(1)  # the pool is the parallelism; a crop's pixels do not depend on the thread count
    _worker["dataset"] = source.open()


def _cut_shard_task(task: tuple[Path, int, range, CropSettings]) -> int:
    return _cut_shard(_worker["dataset"], *task)


def _read_shard(shard_dir: Path, shard: int, frames: range) -> dict[str, np.ndarray] | None:
    """The index arrays of a finished shard of ``frames``; None when it is missing, truncated or of other frames
    (reading every member checks its CRC; the JPEG file must hold exactly the bytes the index counts)."""
    index_path, blob_path = _shard_paths(shard_dir, shard)
    try:
        with np.load(index_path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        span, lengths = arrays.pop("frames"), arrays["length"]
        complete = blob_path.stat().st_size == int(lengths.sum())
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    return arrays if complete and span.tolist() == [frames.start, frames.stop] else None


def _join_shards(shard_dir: Path, shards: Sequence[range], out: Path) -> tuple[int, int]:
    """Concatenate the shards in order into ``out/crops.bin`` and ``out/index.npz`` (offsets shifted by the
    bytes before each shard); returns the number of crops and the bytes of ``crops.bin``."""
    parts, offset = [], 0
    with atomic_write(out / "crops.bin", "wb") as blob:
        for shard, frames in enumerate(shards):
            arrays = _read_shard(shard_dir, shard, frames)
            if arrays is None:
                raise RuntimeError(
                    f"{_shard_paths(shard_dir, shard)[0]}: shard {shard} (frames {frames.start} to {frames.stop - 1}) "
                    "is missing or incomplete after it was cut; is another process writing this build folder?"
                )
            with open(_shard_paths(shard_dir, shard)[1], "rb") as part:
                shutil.copyfileobj(part, blob, 1 << 20)
            arrays["offset"] = arrays["offset"] + offset
            offset += int(arrays["length"].sum())
            parts.append(arrays)
    if parts:
        index = {k: np.concatenate([p[k] for p in parts]) for k in CROP_FIELDS + IMAGE_FIELDS}
    else:
        index = _index_arrays({k: [] for k in CROP_FIELDS}, {k: [] for k in IMAGE_FIELDS})
    _save_npz(out / "index.npz", index)
    return len(index["ann_id"]), offset


def _index_arrays(rows: Mapping[str, list], images: Mapping[str, list]) -> dict[str, np.ndarray]:
    """The index members from per-crop ``rows`` and per-frame ``images`` lists, in file order."""
    return {
        "ann_id": np.asarray(rows["ann_id"], dtype=np.int64),
        "image_id": np.asarray(rows["image_id"], dtype=np.int64),
        "bbox": np.asarray(rows["bbox"], dtype=np.float64).reshape(-1, 4),
        "area": np.asarray(rows["area"], dtype=np.float64),
        "keypoints": np.asarray(rows["keypoints"], dtype=np.float64).reshape(-1, NUM_KEYPOINTS, 3),
        "position_on_pitch": np.asarray(rows["position_on_pitch"], dtype=np.float64).reshape(-1, 2),
        "center": np.asarray(rows["center"], dtype=np.float64).reshape(-1, 2),
        "scale": np.asarray(rows["scale"], dtype=np.float64).reshape(-1, 2),
        "cache_from_frame": np.asarray(rows["cache_from_frame"], dtype=np.float64).reshape(-1, 2, 3),
        "offset": np.asarray(rows["offset"], dtype=np.int64),
        "length": np.asarray(rows["length"], dtype=np.int64),
        "image_id_list": np.asarray(images["image_id_list"], dtype=np.int64),
        "image_width": np.asarray(images["image_width"], dtype=np.int64),
        "image_height": np.asarray(images["image_height"], dtype=np.int64),
        "image_camera_matrix": np.asarray(images["image_camera_matrix"], dtype=np.float64).reshape(-1, 3, 4),
        "image_dist_poly": np.asarray(images["image_dist_poly"], dtype=np.float64),
        "image_undist_poly": np.asarray(images["image_undist_poly"], dtype=np.float64),
        "image_file_name": np.asarray(images["image_file_name"], dtype=str),
    }


def _save_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """``np.savez`` (uncompressed members ``<key>.npy``), written atomically with fixed member timestamps."""
    with atomic_write(path, "wb") as handle, zipfile.ZipFile(handle, "w", zipfile.ZIP_STORED) as archive:
        for key, value in arrays.items():
            member = zipfile.ZipInfo(f"{key}.npy", date_time=ZIP_DATE_TIME)
            with archive.open(member, "w", force_zip64=True) as stream:
                np.lib.format.write_array(stream, np.asanyarray(value), allow_pickle=False)


# ----------------------------------------------------------------------------------------------------------
# Augmentation
# ----------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AugmentSettings:
    """Training augmentation (mmpose's RTMPose pipeline without RandomHalfBody).

    Geometric draws are truncated normals on [-1, 1] as mmpose's RandomBBoxTransform: shift by
    ``shift_factor * scale`` (probability ``shift_prob``), scale in ``scale_range``, rotation up to
    ``rotate_factor`` degrees (``rotate_prob``), horizontal flip (``flip_prob``). Photometric distortion
    (brightness, contrast, saturation, hue), blur (``blur_prob``), and CoarseDropout of one hole with sides
    in ``dropout_size`` of the crop (``dropout_prob``).
    """

    flip_prob: float = 0.5
    shift_factor: float = 0.16
    shift_prob: float = 0.3
    scale_range: tuple[float, float] = (0.75, 1.25)
    rotate_factor: float = 30.0
    rotate_prob: float = 0.6
    color_prob: float = 0.5
    brightness_delta: float = 32.0
    contrast_range: tuple[float, float] = (0.5, 1.5)
    saturation_range: tuple[float, float] = (0.5, 1.5)
    hue_delta: float = 18.0
    blur_prob: float = 0.1
    dropout_prob: float = 0.5
    dropout_size: tuple[float, float] = (0.2, 0.4)


def _truncnorm(rng: np.random.Generator, size: int) -> np.ndarray:
    out = rng.standard_normal(size)
    bad = np.abs(out) > 1
    while bad.any():
        out[bad] = rng.standard_normal(int(bad.sum()))
        bad = np.abs(out) > 1
    return out


def random_box_transform(
    rng: np.random.Generator, center: np.ndarray, scale: np.ndarray, aug: AugmentSettings
) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """One draw of (centre (2,), scale (2,), rotation degrees, flip) around a crop's centre and scale."""
    draws = _truncnorm(rng, 4)
    shift, s, r = draws[:2], draws[2], draws[3]
    if rng.random() < aug.shift_prob:
        center = center + shift * aug.shift_factor * scale
    lo, hi = aug.scale_range
    scale = scale * ((hi + lo) / 2 + s * (hi - lo) / 2)
    rotation = float(r * aug.rotate_factor) if rng.random() < aug.rotate_prob else 0.0
    return center, scale, rotation, bool(rng.random() < aug.flip_prob)


def photometric(rng: np.random.Generator, image: np.ndarray, aug: AugmentSettings) -> np.ndarray:
    """Colour distortion, blur and CoarseDropout on an (H, W, 3) uint8 RGB crop."""
    out = image
    if rng.random() < aug.color_prob:
        img = out.astype(np.float32)
        img += rng.uniform(-aug.brightness_delta, aug.brightness_delta)
        img = (img - 128.0) * rng.uniform(*aug.contrast_range) + 128.0
        hsv = cv2.cvtColor(np.clip(img, 0, 255).astype(np.uint8), cv2.COLOR_RGB2HSV).astype(np.float32)
        hsv[..., 1] *= rng.uniform(*aug.saturation_range)
        # OpenCV's 8-bit hue spans 0..180 (2 degrees per unit).
        hsv[..., 0] = (hsv[..., 0] + rng.uniform(-aug.hue_delta, aug.hue_delta) / 2) % 180
        out = cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB)
    if rng.random() < aug.blur_prob:
        out = cv2.GaussianBlur(out, (3, 3), 0) if rng.random() < 0.5 else cv2.medianBlur(out, 3)
    if rng.random() < aug.dropout_prob:
        h, w = out.shape[:2]
        hole_h = max(int(h * rng.uniform(*aug.dropout_size)), 1)
        hole_w = max(int(w * rng.uniform(*aug.dropout_size)), 1)
        y, x = int(rng.integers(0, h - hole_h + 1)), int(rng.integers(0, w - hole_w + 1))
        out = out.copy() if out is image else out
        out[y : y + hole_h, x : x + hole_w] = 0
    return out


# ----------------------------------------------------------------------------------------------------------
# Dataset
# ----------------------------------------------------------------------------------------------------------
class PoseCropDataset(Dataset):
    """Network inputs from a :class:`CropCache`.

    ``ds[i]`` is a dict of tensors: ``image`` (3, H, W) uint8 RGB, ``keypoints`` (K, 2) input pixels,
    ``visible`` (K,) 1.0 where the keypoint is annotated visible and inside the input, ``crop_to_frame``
    (2, 3) float64 (input pixels -> frame pixels), ``index`` (the crop's index in the cache).
    With ``augment=None`` the crop is the plain padded box (evaluation). The augmentation draws come from
    the seed in ``ds[(i, seed)]`` (what :class:`~synloc_exp.training.sampling.EpochSampler` yields), else
    from torch's global generator.
    """

    def __init__(self, cache: CropCache, augment: AugmentSettings | None = None) -> None:
        self.cache = cache
        self.augment = augment
        self.input_size = cache.settings.input_size

    def __len__(self) -> int:
        return len(self.cache)

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, torch.Tensor]:
        index, seed = key if isinstance(key, tuple) else (key, None)
        a = self.cache.arrays
        center, scale = a["center"][index], a["scale"][index]
        rotation, flip = 0.0, False
        image = self.cache.read(index)
        rng = None
        if self.augment is not None:
            rng = np.random.default_rng(int(torch.randint(0, 2**62, ())) if seed is None else seed)
            center, scale, rotation, flip = random_box_transform(rng, center, scale, self.augment)
        frame_to_input = warp_matrices(center[None], scale[None], self.input_size, [rotation], [flip])[0]
        cache_to_input = compose_affine(frame_to_input, invert_affine(a["cache_from_frame"][index]))
        crop = cv2.warpAffine(image, cache_to_input, self.input_size, flags=cv2.INTER_LINEAR)
        if rng is not None:
            crop = photometric(rng, crop, self.augment)
        keypoints = a["keypoints"][index]
        points = apply_affine(frame_to_input[None], keypoints[None, :, :2])[0]
        w, h = self.input_size
        inside = (points[:, 0] >= 0) & (points[:, 0] <= w - 1) & (points[:, 1] >= 0) & (points[:, 1] <= h - 1)
        visible = (keypoints[:, 2] > 0) & inside
        return {
            "image": torch.from_numpy(np.ascontiguousarray(crop.transpose(2, 0, 1))),
            "keypoints": torch.from_numpy(points.astype(np.float32)),
            "visible": torch.from_numpy(visible.astype(np.float32)),
            "crop_to_frame": torch.from_numpy(invert_affine(frame_to_input)),
            "index": torch.tensor(index, dtype=torch.int64),
        }


class PoseDataModule(L.LightningDataModule):
    """Crop caches and loaders of the train / val / test splits of one SynLoc root.

    Args:
        root: the dataset root (``annotations/<split>.json``, ``<split>/NNNNNN.jpg``).
        cache_dir: where ``pose_crops/`` caches live.
        train_split, val_split, test_split: split names (``None`` skips one).
        scale, images_root, annotation_files: as :class:`~synloc_exp.data.SynLocDataset` (the full-HD variant).
        input_size, padding, margin, density, jpeg_quality: :class:`CropSettings`.
        cache_workers: processes that cut a crop cache (:func:`build_crop_cache`; None: from the cores, 0 or 1:
            in this process). The cache is the same for any count, so it is in no cache or stage key.
        augment: keyword arguments of :class:`AugmentSettings` (``None``: no training augmentation).
        batch_size, val_batch_size, num_workers: loader settings.
        seed: of the training order and augmentations (:mod:`synloc_exp.training.sampling`); None: the run's
            seed (``PL_GLOBAL_SEED``).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        cache_dir: str | os.PathLike,
        train_split: str | None = "train",
        val_split: str | None = "val",
        test_split: str | None = "test",
        scale: float = 1.0,
        images_root: str | os.PathLike | None = None,
        annotation_files: Mapping[str, str] | None = None,
        input_size: Sequence[int] = (96, 128),
        padding: float = 1.25,
        margin: float = 1.6,
        density: float = 1.0,
        jpeg_quality: int = 95,
        cache_workers: int | None = 0,
        augment: dict[str, Any] | None = None,
        batch_size: int = 64,
        val_batch_size: int | None = None,
        num_workers: int = 0,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        self.root = Path(root)
        self.cache_dir = Path(cache_dir)
        self.splits = {"train": train_split, "val": val_split, "test": test_split}
        self.scale = float(scale)
        self.images_root = images_root
        self.annotation_files = dict(annotation_files or {})
        self.settings = CropSettings(tuple(input_size), padding, margin, density, jpeg_quality)
        cache_worker_count(cache_workers)  # a bad value fails here, not when the first cache is cut
        self.cache_workers = cache_workers
        self.augment = None if augment is None else _augment_settings(augment)
        self.batch_size = batch_size
        self.val_batch_size = val_batch_size or batch_size
        self.num_workers = num_workers
        self.seed = seed
        self.caches: dict[str, CropCache] = {}

    def cache(self, stage: str) -> CropCache:
        """The crop cache of ``stage`` ("train", "val" or "test"), built on first use."""
        if stage not in self.caches:
            split = self.splits.get(stage)
            if split is None:
                raise ValueError(f"PoseDataModule: no split configured for stage {stage!r}")
            files = self.annotation_files
            dataset = SynLocDataset(
                self.root, split, scale=self.scale, images_root=self.images_root, annotation_files=files
            ).require_ground_truth(f"train or evaluate the pose model ({stage}) on")
            fingerprint = dataset_fingerprint(self.root, split, images_root=self.images_root, annotation_files=files)
            self.caches[stage] = build_crop_cache(
                dataset, self.cache_dir, fingerprint, self.settings, workers=self.cache_workers
            )
        return self.caches[stage]

    def setup(self, stage: str | None = None) -> None:
        wanted = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",)}.get(stage or "fit", ())
        for name in wanted:
            if self.splits.get(name):
                self.cache(name)

    def train_dataloader(self):
        dataset = PoseCropDataset(self.cache("train"), self.augment)
        return train_loader(dataset, self.batch_size, self.num_workers, seed=self.seed, trainer=self.trainer)

    def _eval_loader(self, stage: str) -> torch.utils.data.DataLoader:
        return torch.utils.data.DataLoader(
            PoseCropDataset(self.cache(stage)),
            batch_size=self.val_batch_size,
            num_workers=self.num_workers,
            persistent_workers=self.num_workers > 0,
            pin_memory=pins_memory(self.trainer),
        )

    def val_dataloader(self):
        return self._eval_loader("val")

    def test_dataloader(self):
        return self._eval_loader("test")


def _augment_settings(augment: dict[str, Any]) -> AugmentSettings:
    known = set(AugmentSettings.__dataclass_fields__)
    unknown = sorted(set(augment) - known)
    if unknown:
        raise ValueError(f"pose augment: unknown keys {unknown}; expected some of {sorted(known)}")
    values = {k: v if isinstance(v, str) or not isinstance(v, Sequence) else tuple(v) for k, v in augment.items()}
    return AugmentSettings(**values)
