"""The generated benchmark in the release's published form (the ``data.release`` node): what a download holds.

- ``layout``: the challenge is published as ``annotations/challenge_public.json``, its private file without
  the ``annotations`` key (as the devkit's ``split_challenge.py`` makes it); the private file is kept outside
  ``annotations/`` (``<root>/organizers/challenge_private.json``), so a run never reads it and a test can
  score against it.
- ``frames: half``: the frames at half size beside the unscaled annotation files, as the full-HD download
  gives 1920x1080 frames with the 4K files (the SoccerNet downloader fetches ``annotations.zip`` from the 4K
  release whatever the version).
- ``mini``: the release's small ``mini`` split, the first frames of train.
- ``zips``: the root packed as the SoccerNet downloader delivers ``SpiideoSynLoc`` (``SoccerNet/Downloader.py``,
  ``downloadDataTask``): one ``<split>.zip`` per split (``val.zip`` for the downloader's ``valid``) and
  ``annotations.zip``. Members are the split folders (``train/000000.jpg``, ``annotations/train.json``), to be
  unpacked in the dataset root as the devkit's README says; ``mini.zip`` is this project's choice (the
  downloader fetches no mini frames).
"""

from __future__ import annotations

import os
import shutil
import zipfile
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from synloc_exp.data.format import RELEASE_ANNOTATION_FILES, annotation_path, image_dir, load_annotations
from synloc_exp.data.format import write_annotations as write_annotation_file
from synloc_exp.io import atomic_path, read_json, write_json

FRAME_SIZES = {"full": 1.0, "half": 0.5}  # `frames`: the pixel scale of the frames against the annotation files
MINI = "mini"
CHALLENGE = "challenge"
PRIVATE_DIR = "organizers"
PRIVATE_CHALLENGE = "challenge_private.json"
ANNOTATIONS_ARCHIVE = "annotations.zip"
ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # every member's time: the same files give byte-identical archives


@dataclass(frozen=True)
class ReleaseSettings:
    """The ``data.release`` node; the defaults are the project's own layout (every split with ground truth)."""

    layout: bool = False  # the challenge as challenge_public.json, its private file kept aside
    frames: str = "full"  # full: frames at the annotation files' size; half: at half that size
    zips: bool = False  # also pack the root as the download's archives into archive_dir(root)
    mini: int = 0  # frames of the `mini` split (the first frames of train); 0: none

    def __post_init__(self):
        for name in ("layout", "zips"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"data.release.{name}: expected true or false, got {getattr(self, name)!r}")
        if self.frames not in FRAME_SIZES:
            raise ValueError(f"data.release.frames: expected one of {sorted(FRAME_SIZES)}, got {self.frames!r}")
        if not isinstance(self.mini, int) or isinstance(self.mini, bool) or self.mini < 0:
            raise ValueError(f"data.release.mini: expected a frame count >= 0, got {self.mini!r}")

    @classmethod
    def from_config(cls, node: Mapping[str, Any] | None) -> ReleaseSettings:
        """From a plain ``data.release`` mapping (None: the defaults); an unknown key is an error."""
        node = dict(node or {})
        unknown = sorted(set(node) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"data.release: unknown key(s) {unknown}; expected {[f.name for f in fields(cls)]}")
        return cls(**node)

    @property
    def is_default(self) -> bool:
        return self == ReleaseSettings()

    @property
    def frame_scale(self) -> float:
        """Frame pixels per annotation pixel: 1.0 or 0.5."""
        return FRAME_SIZES[self.frames]

    @property
    def annotation_files(self) -> dict[str, str]:
        """Split -> annotation file name where it is not ``<split>.json`` (``data.annotation_files``)."""
        return dict(RELEASE_ANNOTATION_FILES) if self.layout else {}

    def frame_size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) of the written frames for annotation files of ``width`` x ``height``.

        Half frames need an even size: the frames must be exactly round(W/2) x round(H/2), which is what
        ``format.frame_scale`` reads back as 0.5.
        """
        if self.frames == "full":
            return width, height
        if width % 2 or height % 2:
            raise ValueError(f"data.release.frames=half: expected an even frame size, got {width}x{height}")
        return width // 2, height // 2

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def release_settings(data_cfg: Mapping[str, Any]) -> ReleaseSettings:
    """The :class:`ReleaseSettings` of a plain ``data`` node (absent ``release``: the defaults)."""
    return ReleaseSettings.from_config(data_cfg.get("release"))


def private_annotation_path(root: str | os.PathLike) -> Path:
    """Where the challenge's file with ground truth is kept in the release layout (never under annotations/)."""
    return Path(root) / PRIVATE_DIR / PRIVATE_CHALLENGE


def split_files(root: str | os.PathLike, split: str, settings: ReleaseSettings) -> list[Path]:
    """The annotation files a finished ``split`` has under ``root`` (the challenge's public and private ones)."""
    files = [annotation_path(root, split, settings.annotation_files)]
    if settings.layout and split == CHALLENGE:
        files.append(private_annotation_path(root))
    return files


def publish_challenge(root: str | os.PathLike) -> Path:
    """Write ``annotations/challenge_public.json``: the private file without its ``annotations`` key.

    Everything else is kept as it is, as the devkit's ``split_challenge.py`` does.
    """
    data = read_json(private_annotation_path(root))
    del data["annotations"]
    return write_json(annotation_path(root, CHALLENGE, RELEASE_ANNOTATION_FILES), data)


def _copy_atomic(source: Path, target: Path) -> None:
    with atomic_path(target) as tmp:
        shutil.copyfile(source, tmp)


def write_mini(root: str | os.PathLike, num_images: int) -> Path:
    """``annotations/mini.json`` and ``mini/``: the first ``num_images`` frames of train (by id) with their people.

    The people are numbered from 0, as the devkit's ``make_coco.py`` numbers those of every split it writes.
    """
    root = Path(root)
    train = load_annotations(annotation_path(root, "train"))
    if num_images > len(train["images"]):
        raise ValueError(f"data.release.mini={num_images}: train has only {len(train['images'])} frames")
    images = sorted(train["images"], key=lambda image: image["id"])[:num_images]
    kept = {image["id"] for image in images}
    people = [ann for ann in train["annotations"] if ann["image_id"] in kept]
    annotations = [{**ann, "id": index} for index, ann in enumerate(people)]
    folder = image_dir(root, MINI)
    if folder.exists():
        shutil.rmtree(folder)  # leftovers of an interrupted run
    folder.mkdir(parents=True)
    for image in images:
        _copy_atomic(image_dir(root, "train") / image["file_name"], folder / image["file_name"])
    return write_annotation_file(annotation_path(root, MINI), {**train, "images": images, "annotations": annotations})


def archive_dir(root: str | os.PathLike) -> Path:
    """``<root>/../<root name>-zips``: beside the root, so that extracting it never writes into itself."""
    root = Path(root)
    return root.parent / f"{root.name}-zips"


def _write_zip(target: Path, members: Iterable[tuple[str, Path]], compression: int) -> Path:
    """A zip of ``(member name, file)`` pairs, written atomically, with fixed times and modes."""
    with atomic_path(target) as tmp, zipfile.ZipFile(tmp, "w") as archive:
        for name, path in members:
            info = zipfile.ZipInfo(name, date_time=ZIP_TIME)
            info.compress_type = compression
            info.external_attr = 0o644 << 16
            with open(path, "rb") as source, archive.open(info, "w") as sink:
                shutil.copyfileobj(source, sink, 1 << 20)
    return target


def pack_release(root: str | os.PathLike, out_dir: str | os.PathLike, splits: Iterable[str]) -> list[Path]:
    """The download's archives of ``root``: ``<split>.zip`` of each split's frames and ``annotations.zip``.

    Frames are stored (JPEG does not compress), annotation files deflated. Only ``annotations/`` and the split
    folders are packed: the organizers' private file stays out, as it does of the release.
    """
    root, out_dir = Path(root), Path(out_dir)
    written = []
    for split in sorted(splits):
        folder = image_dir(root, split)
        frames = sorted(p for p in folder.iterdir() if p.is_file())
        members = [(f"{split}/{p.name}", p) for p in frames]
        written.append(_write_zip(out_dir / f"{split}.zip", members, zipfile.ZIP_STORED))
    files = sorted((root / "annotations").glob("*.json"))
    members = [(f"annotations/{p.name}", p) for p in files]
    written.append(_write_zip(out_dir / ANNOTATIONS_ARCHIVE, members, zipfile.ZIP_DEFLATED))
    return written
