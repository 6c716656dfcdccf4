"""``task=convert_scenes task.source=<folder of scenes> task.out=<root> task.split=<split>``."""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from synloc_exp.data.convert import convert_scenes, find_scenes
from synloc_exp.data.dataset import dataset_fingerprint
from synloc_exp.io import read_json


def run(cfg: DictConfig, tracker) -> dict[str, float]:
    if not cfg.task.source:
        raise ValueError("task=convert_scenes needs task.source=<a scene folder or a folder of scenes>")
    scenes = find_scenes(cfg.task.source)
    out = Path(cfg.task.out)
    ann_file = convert_scenes(scenes, out, cfg.task.split, overwrite=cfg.task.overwrite)
    data = read_json(ann_file)
    tracker.set_tags({"data_root": str(out), "data_fingerprint": dataset_fingerprint(out, cfg.task.split)})
    tracker.log_artifact(ann_file, "annotations")
    print(f"wrote {ann_file} ({len(data['images'])} images, {len(data['annotations'])} people)")
    return {"images": float(len(data["images"])), "people": float(len(data["annotations"]))}
