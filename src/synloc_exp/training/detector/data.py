"""The detector's data module: train / val / test loaders over the window caches of one training domain
(:mod:`~synloc_exp.training.detector.window_cache` cuts them, :mod:`~synloc_exp.training.detector.windows`
reads, augments and batches their samples)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path

import lightning as L
from torch.utils.data import DataLoader

from synloc_exp.data import SynLocDataset
from synloc_exp.training.detector.window_cache import WindowCacheSettings, build_window_cache
from synloc_exp.training.detector.windows import WindowDataset, collate
from synloc_exp.training.sampling import pins_memory, train_loader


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
        jpeg_quality: cache encoding quality (``pixels="cache"``).
        pixels: "cache" (the samples cut once into JPEGs) or "frames" (cut from the decoded frames in the loader
            workers: no crop cache, the pixels inference sees; :mod:`~synloc_exp.training.detector.window_cache`).
        flip_prob, scale_range, hsv_gains, mosaic_prob: training augmentations (``WindowDataset``).
        zoom_prob, zoom_range: the zoom augmentation of the ``full`` domain (``WindowDataset``): with
            probability ``zoom_prob`` a training frame is seen at a zoom drawn in ``zoom_range`` times its
            fit-to-input scale (1: the whole frame; frame side / input side: native pixels, as a SAHI tile
            shows them). Needs ``pixels="frames"``; no effect on ``sahi_crops``, whose crops are native pixels.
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
        pixels: str = "cache",
        zoom_prob: float = 0.0,
        zoom_range: Sequence[float] = (1.0, 1.0),
        scale: float = 1.0,
        images_root: str | os.PathLike | None = None,
        annotation_files: Mapping[str, str] | None = None,
        val_max_frames: int | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        if input_size % 32:
            raise ValueError(f"detector input_size must be a multiple of 32, got {input_size}")
        if train_domain == "full" and float(zoom_prob) > 0 and pixels != "frames":
            raise ValueError(
                f"detector zoom_prob={zoom_prob}: the zoom cuts the frames' native pixels, so pixels must be "
                f"'frames' (detector.data.pixels), got {pixels!r}"
            )
        self.data_root = Path(data_root)
        self.cache_dir = Path(cache_dir)
        self.train_domain = train_domain
        self.input_size = int(input_size)
        self.cache_settings = WindowCacheSettings(
            train_domain,
            int(input_size),
            int(slice_size),
            float(overlap),
            float(min_visible_fraction),
            float(min_size),
            int(jpeg_quality),
            float(scale),
            pixels=pixels,
        )
        self.val_max_frames = None if val_max_frames is None else int(val_max_frames)
        self.splits = {"train": train_split, "val": val_split, "test": test_split}
        self.batch_size = int(batch_size)
        self.val_batch_size = int(val_batch_size or batch_size)
        self.num_workers = int(num_workers)
        self.images_root = images_root
        self.annotation_files = dict(annotation_files or {})
        self.seed = seed
        self.augment = {
            "flip_prob": flip_prob,
            "scale_range": tuple(scale_range),
            "hsv_gains": tuple(hsv_gains),
            "mosaic_prob": mosaic_prob,
        }
        # The zoom acts on whole frames only: crops are native pixels already.
        self.zoom = {"zoom_prob": float(zoom_prob) if train_domain == "full" else 0.0, "zoom_range": tuple(zoom_range)}
        self.datasets: dict[str, WindowDataset] = {}

    def cache_folder(self, stage: str) -> Path:
        """Build (or reuse) the cache of ``stage`` ("train", "val" or "test"); val's is the fixed subset of
        ``val_max_frames`` frames when set."""
        settings = (
            replace(self.cache_settings, max_frames=self.val_max_frames) if stage == "val" else self.cache_settings
        )
        return build_window_cache(
            self.data_root, self.splits[stage], self.cache_dir, settings, self.images_root, self.annotation_files
        )

    def frame_source(self, stage: str) -> SynLocDataset | None:
        """The split the loader workers decode the frames of (``pixels="frames"``), else None."""
        if self.cache_settings.pixels != "frames":
            return None
        return SynLocDataset(
            self.data_root,
            self.splits[stage],
            scale=self.cache_settings.scale,
            images_root=self.images_root,
            annotation_files=self.annotation_files,
        )

    def dataset(self, stage: str) -> WindowDataset:
        if stage not in self.datasets:
            train = stage == "train"
            self.datasets[stage] = WindowDataset(
                self.cache_folder(stage),
                self.input_size,
                train=train,
                min_visible_fraction=self.cache_settings.min_visible_fraction,
                min_size=self.cache_settings.min_size,
                frame_source=self.frame_source(stage),
                **self.augment,
                **(self.zoom if train else {}),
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
        )

    def val_dataloader(self) -> DataLoader:
        return self._eval_loader("val")

    def test_dataloader(self) -> DataLoader:
        return self._eval_loader("test")

    def predict_dataloader(self) -> DataLoader:
        return self._eval_loader("test")
