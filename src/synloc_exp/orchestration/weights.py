"""The published starting weights the paper fine-tunes from, and the one function that downloads them.

:data:`PUBLISHED` is plain data: each file's name, URL, SHA-256 prefix and model-zoo page, as OpenMMLab's
metafiles list them (mmdetection 3.3.0, mmpose 1.3.2; the weights are Apache-2.0). A config starts a model
from one by pointing ``detector.init_checkpoint`` / ``pose.init_checkpoint`` at
``${paths.weights_dir}/<file_name>`` (``scale=paper`` does). Nothing downloads implicitly: :func:`fetch` runs
only from ``task=fetch_weights``, and a training whose file is missing fails in validation, before any
work, naming the command that gets it (:func:`missing_message`).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import torch.hub
from omegaconf import DictConfig

from synloc_exp.io import atomic_path, sha256_file

log = logging.getLogger(__name__)

FETCH_TASK = "python -m synloc_exp task=fetch_weights"
INIT_KEY = "init_checkpoint"  # in the `detector` and `pose` nodes


@dataclass(frozen=True)
class PublishedWeights:
    """One published checkpoint. ``model``: the config node it starts (``detector`` or ``pose``);
    ``sha256_prefix``: the start of the file's SHA-256, the 8 hex digits OpenMMLab puts in its file names; None
    where the publisher gives none (ultralytics)."""

    name: str
    model: str
    description: str
    file_name: str
    url: str
    sha256_prefix: str | None
    zoo_page: str
    licence: str = "Apache-2.0"


MMDET_RTMDET = "https://download.openmmlab.com/mmdetection/v3.0/rtmdet"
# (size, file name) of mmdet 3.3.0's RTMDet COCO checkpoints (its configs/rtmdet/metafile.yml).
RTMDET_COCO = (
    ("tiny", "rtmdet_tiny_8xb32-300e_coco_20220902_112414-78e30dcc.pth"),
    ("s", "rtmdet_s_8xb32-300e_coco_20220905_161602-387a891e.pth"),
    ("m", "rtmdet_m_8xb32-300e_coco_20220719_112220-229f527c.pth"),
    ("l", "rtmdet_l_8xb32-300e_coco_20220719_112030-5a0be7c4.pth"),
    ("x", "rtmdet_x_8xb32-300e_coco_20220715_230555-cc79b9ae.pth"),
)
# Where ultralytics 8.4.190 itself fetches yolo26<size>.pt (``attempt_download_asset``'s default release).
ULTRALYTICS_ASSETS = "https://github.com/ultralytics/assets/releases/download/v8.4.0"

PUBLISHED: dict[str, PublishedWeights] = {
    w.name: w
    for w in (
        *(
            PublishedWeights(
                name=f"rtmdet_{size}_coco",
                model="detector",
                description=f"RTMDet-{size} trained on COCO (mmdetection 3.3.0)",
                file_name=file_name,
                url=f"{MMDET_RTMDET}/{file_name.rsplit('_', 2)[0]}/{file_name}",
                sha256_prefix=file_name.rsplit("-", 1)[1].removesuffix(".pth"),
                zoo_page="https://github.com/open-mmlab/mmdetection/tree/v3.3.0/configs/rtmdet",
            )
            for size, file_name in RTMDET_COCO
        ),
        PublishedWeights(
            name="rtmpose_x_body7_halpe26_384x288",
            model="pose",
            description="RTMPose-X trained on Body-7, Halpe26 keypoints, input 288x384 (w x h) (mmpose 1.3.2)",
            file_name="rtmpose-x_simcc-body7_pt-body7-halpe26_700e-384x288-7fb6e239_20230606.pth",
            url="https://download.openmmlab.com/mmpose/v1/projects/rtmposev1/"
            "rtmpose-x_simcc-body7_pt-body7-halpe26_700e-384x288-7fb6e239_20230606.pth",
            sha256_prefix="7fb6e239",
            zoo_page="https://github.com/open-mmlab/mmpose/tree/v1.3.2/projects/rtmpose",
        ),
        # Ultralytics publishes no hash of its weights: these download unchecked (the hash is logged).
        *(
            PublishedWeights(
                name=f"yolo26{size}_coco",
                model="detector",
                description=f"YOLO26-{size.upper()} trained on COCO (ultralytics; the [yolo26] extra)",
                file_name=f"yolo26{size}.pt",
                url=f"{ULTRALYTICS_ASSETS}/yolo26{size}.pt",
                sha256_prefix=None,
                zoo_page="https://github.com/ultralytics/assets/releases/tag/v8.4.0",
                licence="AGPL-3.0",
            )
            for size in "nsmlx"
        ),
    )
}


def published_path(weights_dir: str | os.PathLike, name: str | None) -> str | None:
    """``weights_dir/<file>`` of the published weights ``name`` (a config's ``published_weights``); None for
    None. The ``synloc_weights`` config resolver."""
    return None if name is None else str(Path(weights_dir) / by_names([name])[0].file_name)


class WeightsMismatch(RuntimeError):
    """A file at a published file's place whose content is not the published file."""


def published_for(path: str | os.PathLike) -> PublishedWeights | None:
    """The published file ``path`` names (by its file name), or None."""
    name = Path(path).name
    return next((w for w in PUBLISHED.values() if w.file_name == name), None)


def by_names(names: Iterable[str]) -> list[PublishedWeights]:
    """The entries of ``names``; an unknown name fails with the list of registered ones."""
    unknown = [n for n in names if n not in PUBLISHED]
    if unknown:
        raise ValueError(f"unknown published weights {unknown}; registered: {', '.join(PUBLISHED)}")
    return [PUBLISHED[n] for n in names]


def configured(cfg: DictConfig) -> dict[str, Path]:
    """``{config key: file}`` of every ``<model>.init_checkpoint`` the config sets (``detector``, ``pose``)."""
    found = {}
    for model in ("detector", "pose"):
        node = cfg.get(model)
        path = node.get(INIT_KEY) if isinstance(node, DictConfig) else None
        if path:
            found[f"{model}.{INIT_KEY}"] = Path(path)
    return found


def fetch_command(weights: PublishedWeights, target: Path, weights_dir: str | os.PathLike | None) -> str:
    """The command line that downloads ``weights`` to ``target`` (``weights_dir``: the config's default folder)."""
    command = f"{FETCH_TASK} task.names=[{weights.name}]"
    if weights_dir is None or target.parent != Path(weights_dir):
        command += f" task.out_dir={target.parent}"
    return command


def missing_message(key: str, target: Path, weights_dir: str | os.PathLike | None) -> str:
    """The validation line for a ``<model>.init_checkpoint`` that names no file: where to get it."""
    weights = published_for(target)
    if weights is None:
        return (
            f"config key '{key}': file not found: {target} (not a published file this project fetches, which are "
            f"{', '.join(w.file_name for w in PUBLISHED.values())}; set the key to null to train from scratch)"
        )
    return (
        f"config key '{key}': file not found: {target} ({weights.description}, from {weights.zoo_page}; "
        f"download it with `{fetch_command(weights, target, weights_dir)}`)"
    )


def fetch(weights: PublishedWeights, target: str | os.PathLike, url: str | None = None, progress: bool = True) -> bool:
    """Download ``weights`` (from ``url``, default its published URL) to ``target``; True when downloaded,
    False when ``target`` already holds it. The SHA-256 prefix is checked while downloading, into a temporary
    file renamed over ``target`` only when it matches, so a failed download leaves nothing behind. A file at
    ``target`` with another hash is never overwritten: :class:`WeightsMismatch`. Weights published without a
    hash (``sha256_prefix`` None) are downloaded unchecked, and a present file kept; their hash is logged."""
    target = Path(target)
    if target.exists():
        digest = sha256_file(target)
        if weights.sha256_prefix is None:
            log.info(
                "%s: %s is present (sha256 %s; its publisher gives no hash to check)", weights.name, target, digest
            )
            return False
        if digest.startswith(weights.sha256_prefix):
            return False
        raise WeightsMismatch(
            f"{target} exists but is not {weights.name}: its SHA-256 is {digest}, the published file's starts with "
            f"{weights.sha256_prefix}; it is left as it is (remove it to download the published file)"
        )
    source = url or weights.url
    log.info("downloading %s from %s to %s", weights.name, source, target)
    with atomic_path(target) as tmp:
        try:
            torch.hub.download_url_to_file(source, str(tmp), hash_prefix=weights.sha256_prefix, progress=progress)
        except RuntimeError as err:  # torch.hub's hash mismatch names neither the file nor the URL
            raise WeightsMismatch(f"{source}: not the published {weights.name} ({err})") from err
        if weights.sha256_prefix is None:
            log.warning("%s: downloaded unchecked (no published hash), sha256 %s", weights.name, sha256_file(tmp))
    return True
