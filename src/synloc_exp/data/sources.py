"""From the ``data`` config node to a dataset root and its splits (synthetic, released 4K, full-HD)."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from synloc_exp.data.dataset import SynLocDataset, check_layout, dataset_fingerprint
from synloc_exp.data.format import annotation_path, frame_scale, image_dir, load_annotations
from synloc_exp.data.synthetic import ensure_dataset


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
    check_layout(root, list(splits or data.splits), images_root=data.get("images_root"))
    return root


def resolve_scale(root: Path, split: str, scale, images_root=None) -> float:
    """``scale: auto`` -> frame size over declared size, the same for every frame of the split.

    The annotation file is validated before any entry is read, and every frame's header is compared with
    its entry, so a bad file or one resized frame is named instead of rescaling the split.
    """
    if scale != "auto":
        return float(scale)
    ann_file = annotation_path(root, split)
    return frame_scale(load_annotations(ann_file), str(ann_file), image_dir(images_root or root, split))


def open_split(cfg: DictConfig, split: str, root: Path | None = None) -> SynLocDataset:
    root = root or data_root(cfg, [split])
    images_root = cfg.data.get("images_root")
    scale = resolve_scale(root, split, cfg.data.get("scale", 1.0), images_root)
    return SynLocDataset(root, split, scale=scale, images_root=images_root)


def split_fingerprint(cfg: DictConfig, split: str, root: Path | None = None) -> str:
    root = root or data_root(cfg, [split])
    return dataset_fingerprint(root, split, images_root=cfg.data.get("images_root"))
