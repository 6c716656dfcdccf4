"""From the ``data`` config node to a dataset root and its splits (synthetic, released 4K, full-HD)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from synloc_exp.data.dataset import SynLocDataset, check_layout, dataset_fingerprint
from synloc_exp.data.format import annotation_path, annotation_table, frame_scale, image_dir
from synloc_exp.data.synthetic import ensure_dataset


def annotation_files(cfg: DictConfig) -> dict[str, str]:
    """``data.annotation_files``: split name -> annotation file name (absent: ``<split>.json``)."""
    files = cfg.data.get("annotation_files")
    return dict(OmegaConf.to_container(files, resolve=True)) if files else {}


def split_annotation_path(cfg: DictConfig, root: Path, split: str) -> Path:
    """The annotation file ``split`` is read from under ``root``."""
    return annotation_path(root, split, annotation_files(cfg))


def data_root(cfg: DictConfig, splits=None) -> Path:
    """The root holding ``annotations/`` and the split folders; generates the synthetic benchmark on first use.

    For released data the layout is checked before any work, naming what is missing and how to get it.
    """
    data = cfg.data
    if data.name == "synthetic":
        return Path(
            ensure_dataset(
                OmegaConf.to_container(data, resolve=True), cfg.paths.data_dir, splits=list(splits or data.splits)
            )
        )
    root = Path(data.root)
    check_layout(
        root, list(splits or data.splits), images_root=data.get("images_root"), annotation_files=annotation_files(cfg)
    )
    return root


def resolve_scale(root: Path, split: str, scale, images_root=None, annotation_files=None) -> float:
    """``scale: auto`` -> frame size over declared size, the same for every frame of the split.

    The annotation file is validated before any entry is read, and every frame's header is compared with
    its entry, so a bad file or one resized frame is named instead of rescaling the split.
    """
    if scale != "auto":
        return float(scale)
    ann_file = annotation_path(root, split, annotation_files)
    images = annotation_table(ann_file).images.rows(fields=("id", "file_name", "width", "height"))
    return frame_scale({"images": images}, str(ann_file), image_dir(images_root or root, split))


def split_scale(cfg: DictConfig, root: Path, split: str) -> float:
    """The pixel scale of ``split``'s frames relative to its annotation file under ``cfg.data``
    (``data.scale``: a number, or ``auto`` for the frame headers)."""
    data = cfg.data
    return resolve_scale(root, split, data.get("scale", 1.0), data.get("images_root"), annotation_files(cfg))


def open_split(cfg: DictConfig, split: str, root: Path | None = None) -> SynLocDataset:
    root = root or data_root(cfg, [split])
    return SynLocDataset(
        root,
        split,
        scale=split_scale(cfg, root, split),
        images_root=cfg.data.get("images_root"),
        annotation_files=annotation_files(cfg),
    )


def split_fingerprint(cfg: DictConfig, split: str, root: Path | None = None) -> str:
    root = root or data_root(cfg, [split])
    return dataset_fingerprint(
        root, split, images_root=cfg.data.get("images_root"), annotation_files=annotation_files(cfg)
    )


def split_has_ground_truth(cfg: DictConfig, root: Path, split: str) -> bool:
    """Whether ``split``'s annotation file carries ground truth (an ``annotations`` field). The file is
    validated and kept for the rest of the process (see :func:`~synloc_exp.data.format.annotation_table`)."""
    return annotation_table(split_annotation_path(cfg, root, split)).has_ground_truth
