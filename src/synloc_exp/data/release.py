"""The downloaded release: its zip archives extracted into a dataset root, and the root verified before any run.

The SoccerNet downloader (``downloadDataTask(task="SpiideoSynLoc", ...)``) writes ``train.zip``, ``val.zip``,
``test.zip``, ``challenge.zip`` and ``annotations.zip`` into ``<LocalDirectory>/SpiideoSynLoc``; their members
are the release's layout (``<split>/NNNNNN.jpg``, ``annotations/<file>.json``), possibly under one top folder
such as ``SpiideoSynLoc/``, which is dropped. :func:`extract_archives` unpacks them idempotently (a member
already there with its size is kept, one that differs is an error, nothing is overwritten);
:func:`verify_release` checks every split's annotation file and frames and reads the frames' pixel scale from a
sample of headers. Every problem is a :class:`ReleaseError` naming the archive or file and what was expected.

``download_release`` drives the SoccerNet downloader (the optional ``[synloc]`` extra) with credentials from
the environment.
"""

from __future__ import annotations

import logging
import os
import re
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np
from tqdm import tqdm

from synloc_exp.data.format import (
    RELEASE_ANNOTATION_FILES,
    annotation_path,
    has_ground_truth,
    image_dir,
    image_size,
    inside_folder,
    load_annotations,
)
from synloc_exp.io import atomic_path

log = logging.getLogger(__name__)

RELEASE_SPLITS = ("train", "val", "test", "challenge")
OPTIONAL_SPLITS = ("mini",)  # the release's small split: verified when its annotation file is there
# Frame pixels per annotation pixel that the release has: its 4K frames, and the full-HD download's frames
# beside the 4K annotation files.
RELEASE_SCALES = {1.0: "4K frames at the annotation files' size", 0.5: "full-HD frames with the 4K annotation files"}
EXPECTED_MEMBERS = (
    "annotations/<file>.json and <split>/NNNNNN.jpg (splits train, val, test, challenge, mini), "
    "optionally under one top folder such as SpiideoSynLoc/"
)
SOCCERNET_TASK = "SpiideoSynLoc"
CREDENTIALS = ("SPIIDEO_RESEARCH_USER", "SPIIDEO_RESEARCH_PASSWORD")  # environment variables, never stored
INSTALL_EXTRA = "pip install -e '.[synloc]'"
RUN_PREFIX = "python -m synloc_exp +sweeps=ablations scale=paper"
CHECKS = ("size", "crc")
_SPLIT_FOLDERS = RELEASE_SPLITS + OPTIONAL_SPLITS
_FRAME = re.compile(rf"^({'|'.join(_SPLIT_FOLDERS)})/\d{{6}}\.jpg$")
_ANNOTATION = re.compile(r"^annotations/[^/]+\.json$")
_CHUNK = 1 << 20


class ReleaseError(ValueError):
    """Downloaded archives or an extracted root that are not the SynLoc release; the message names the file."""


@dataclass(frozen=True)
class Member:
    """A file of an archive: its name in the archive and the path it extracts to, relative to the root."""

    info: zipfile.ZipInfo
    target: str

    @property
    def size(self) -> int:
        return self.info.file_size


def find_archives(folder: str | os.PathLike) -> list[Path]:
    """The ``*.zip`` files of ``folder``, sorted; a missing folder or one without archives is an error."""
    folder = Path(folder)
    expected = (
        f"the downloaded SpiideoSynLoc archives ({', '.join(f'{s}.zip' for s in RELEASE_SPLITS)}, annotations.zip)"
    )
    if not folder.is_dir():
        raise ReleaseError(f"task.archives={folder}: no such folder; expected the folder of {expected}")
    archives = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".zip" and p.is_file())
    if not archives:
        raise ReleaseError(f"task.archives={folder}: no .zip archive in it; expected {expected}")
    return archives


def archive_members(archive: str | os.PathLike) -> list[Member]:
    """The files of a release archive with their paths in the dataset root (its top folder dropped).

    Raises :class:`ReleaseError` for an archive that is not a readable zip (truncated, not a zip), holds a
    path leaving the root, or holds anything but the SynLoc layout (another dataset's archive).
    """
    archive = Path(archive)
    try:
        with zipfile.ZipFile(archive) as handle:
            infos = handle.infolist()
    except (zipfile.BadZipFile, OSError) as err:
        raise ReleaseError(
            f"{archive}: not a readable zip archive ({err}); expected a complete SpiideoSynLoc download: "
            "delete it and download it again"
        ) from err
    for info in infos:
        if not inside_folder(info.filename):  # zip-slip: absolute, a drive or ".."
            raise ReleaseError(f"{archive}: member {info.filename!r} would be written outside the dataset root")
    files = [info for info in infos if not info.is_dir()]
    if not files:
        raise ReleaseError(f"{archive}: no files in it; expected {EXPECTED_MEMBERS}")
    tops = {PurePosixPath(info.filename).parts[0] for info in files}
    top = tops.pop() if len(tops) == 1 else None
    strip = (
        top is not None
        and top not in (*_SPLIT_FOLDERS, "annotations")
        and all(len(PurePosixPath(info.filename).parts) > 1 for info in files)
    )
    members = []
    for info in files:
        target = "/".join(PurePosixPath(info.filename).parts[1:]) if strip else info.filename
        if not (_FRAME.match(target) or _ANNOTATION.match(target)):
            raise ReleaseError(
                f"{archive}: member {info.filename!r} is not of the SynLoc release; expected {EXPECTED_MEMBERS} "
                "(an archive of another dataset?)"
            )
        members.append(Member(info, target))
    return members


def _file_crc(path: Path) -> int:
    crc = 0
    with open(path, "rb") as handle:
        while block := handle.read(_CHUNK):
            crc = zlib.crc32(block, crc)
    return crc


def _pending(archive: Path, members: Sequence[Member], out: Path, check: str) -> list[Member]:
    """The members not extracted yet; one whose file is there but differs is an error naming both."""
    pending = []
    for member in members:
        target = out / member.target
        if not target.exists():
            pending.append(member)
            continue
        where = f"{archive}: member {member.info.filename!r}"
        if not target.is_file():
            raise ReleaseError(f"{where}: {target} exists and is not a file; nothing was overwritten")
        size = target.stat().st_size
        if size != member.size:
            raise ReleaseError(
                f"{where} ({member.size} bytes) differs from the existing {target} ({size} bytes); nothing was "
                "overwritten: move one of them away"
            )
        if check == "crc" and _file_crc(target) != member.info.CRC:
            raise ReleaseError(
                f"{where} differs from the existing {target} (CRC-32); nothing was overwritten: move one of them away"
            )
    return pending


def _write_members(archive: Path, pending: Sequence[Member], out: Path, progress: bool) -> None:
    """Each member to a temporary file, renamed into place once zipfile has checked its CRC-32 (at its end).

    That check is the one ``ZipFile.testzip`` makes; a separate testzip pass would read every archive twice.
    """
    bar = tqdm(total=sum(m.size for m in pending), unit="B", unit_scale=True, desc=archive.name, disable=not progress)
    try:
        with zipfile.ZipFile(archive) as handle:
            for member in pending:
                try:
                    with (
                        atomic_path(out / member.target) as tmp,
                        handle.open(member.info) as src,
                        open(tmp, "wb") as dst,
                    ):
                        while block := src.read(_CHUNK):
                            dst.write(block)
                            bar.update(len(block))
                except (zipfile.BadZipFile, zlib.error, EOFError) as err:
                    raise ReleaseError(
                        f"{archive}: member {member.info.filename!r} is corrupt ({err}); expected a complete "
                        "download: delete the archive and download it again"
                    ) from err
    finally:
        bar.close()


def extract_archives(
    archives: Sequence[str | os.PathLike], out: str | os.PathLike, check: str = "size", progress: bool = True
) -> dict[str, int]:
    """Extract the members of ``archives`` missing under ``out``: archive name -> files written (0: all there).

    A member already there with its size (``check="crc"``: and its CRC-32) counts as extracted and is not
    touched, nor is its modification time. Every archive's member list is read and every existing file
    compared before anything is written, so a truncated or foreign archive or a conflicting file leaves
    ``out`` as it was; a member corrupt inside an archive (a CRC error) is never written.
    """
    if check not in CHECKS:
        raise ValueError(f"check: expected one of {CHECKS}, got {check!r}")
    out = Path(out)
    members = {Path(archive): archive_members(archive) for archive in archives}
    pending = {archive: _pending(archive, listed, out, check) for archive, listed in members.items()}
    written = {}
    for archive, todo in pending.items():
        if todo:
            _write_members(archive, todo, out, progress)
        log.info("%s: %d of %d files extracted into %s", archive, len(todo), len(members[archive]), out)
        written[archive.name] = len(todo)
    return written


@dataclass(frozen=True)
class ReleaseSummary:
    """A verified root: frames per split, people per split (None: no ground truth), the pixel scale."""

    root: Path
    frames: dict[str, int]
    people: dict[str, int | None]
    scale: float

    def command(self, prefix: str = RUN_PREFIX) -> str:
        """The command line that runs on this root as released data."""
        return f"{prefix} data=synloc data.root={self.root.resolve()}"

    def describe(self) -> str:
        """One line per split and the scale, for the log."""
        lines = [
            f"  {split}: {count} frames, "
            + ("no ground truth" if self.people[split] is None else f"{self.people[split]} people")
            for split, count in self.frames.items()
        ]
        return "\n".join([*lines, f"  pixel scale {self.scale:g}: {RELEASE_SCALES[self.scale]}"])


def _sample_scale(folder: Path, images: Sequence[Mapping], sample: int, source: Path) -> tuple[float, Path]:
    """The pixel scale of a sample of a split's frames (headers only, at least one), and the first frame."""
    picks = sorted(set(np.linspace(0, len(images) - 1, max(1, min(sample, len(images)))).astype(int).tolist()))
    found: list[tuple[float, Path]] = []
    for index in picks:
        image = images[index]
        path = folder / image["file_name"]
        try:
            width, height = image_size(path)
        except OSError as err:
            raise ReleaseError(f"{path}: not a readable image ({err}); listed in {source}") from err
        declared = f"{image['width']}x{image['height']}"
        scale = width / image["width"]
        fits = (round(image["width"] * scale), round(image["height"] * scale)) == (width, height)
        if scale not in RELEASE_SCALES or not fits:
            raise ReleaseError(
                f"{path}: {width}x{height} for the declared {declared} in {source}; expected the declared size "
                f"(4K frames) or exactly half of it (full-HD frames with the 4K annotation files)"
            )
        if found and scale != found[0][0]:
            raise ReleaseError(
                f"{path}: pixel scale {scale:g} ({width}x{height} for {declared}) but {found[0][1]} has "
                f"{found[0][0]:g}; expected every frame at one scale (do not mix the 4K and full-HD downloads)"
            )
        found.append((scale, path))
    return found[0]


def verify_release(
    root: str | os.PathLike,
    splits: Sequence[str] = RELEASE_SPLITS,
    sample: int = 16,
    annotation_files: Mapping[str, str] | None = None,
) -> ReleaseSummary:
    """Check an extracted root: each split's annotation file validates, lists frames that all exist, and a
    sample of ``sample`` frame headers per split has the declared size at one pixel scale (1.0 or 0.5) for
    every split. ``mini`` is checked too when ``annotations/mini.json`` is there. ``annotation_files``
    (default: the release's, ``challenge_public.json``) names each split's file.
    """
    root = Path(root)
    files = dict(RELEASE_ANNOTATION_FILES if annotation_files is None else annotation_files)
    wanted = list(splits) + [
        s for s in OPTIONAL_SPLITS if s not in splits and annotation_path(root, s, files).is_file()
    ]
    frames: dict[str, int] = {}
    people: dict[str, int | None] = {}
    scale: tuple[float, Path] | None = None
    for split in wanted:
        source = annotation_path(root, split, files)
        if not source.is_file():
            raise ReleaseError(
                f"{source}: annotation file of split {split!r} not found; expected it from annotations.zip "
                f"(extract the downloaded archives with task=prepare_data)"
            )
        data = load_annotations(source)
        folder = image_dir(root, split)
        if not folder.is_dir():
            raise ReleaseError(
                f"{folder}: frame folder of split {split!r} not found ({len(data['images'])} frames listed in "
                f"{source}); expected it from {split}.zip"
            )
        present = set(os.listdir(folder))
        missing = [im["file_name"] for im in data["images"] if im["file_name"] not in present]
        missing = [name for name in missing if not (folder / name).is_file()]
        if missing:
            shown = ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else "")
            raise ReleaseError(
                f"{folder}: {len(missing)} of the {len(data['images'])} frames listed in {source} are missing "
                f"({shown}); expected every frame of {split}.zip"
            )
        frames[split] = len(data["images"])
        people[split] = len(data["annotations"]) if has_ground_truth(data) else None
        if data["images"]:
            found = _sample_scale(folder, data["images"], sample, source)
            if scale is not None and found[0] != scale[0]:
                raise ReleaseError(
                    f"{found[1]}: pixel scale {found[0]:g} but {scale[1]} has {scale[0]:g}; expected every split's "
                    "frames at one scale (do not mix the 4K and full-HD downloads)"
                )
            scale = scale or found
    return ReleaseSummary(root=root, frames=frames, people=people, scale=scale[0] if scale else 1.0)


def download_release(
    archives: str | os.PathLike,
    splits: Sequence[str] = RELEASE_SPLITS,
    version: str | None = None,
    environ: Mapping[str, str] | None = None,
) -> Path:
    """Download the release's archives with the SoccerNet package into ``archives`` (a folder named
    ``SpiideoSynLoc``: the downloader writes to ``<LocalDirectory>/SpiideoSynLoc``); returns ``archives``.

    ``version``: None for the 4K frames, ``"fullhd"`` for 1920x1080 ones (annotations.zip is the 4K one
    either way). The credentials of research.spiideo.com come from the environment variables
    ``SPIIDEO_RESEARCH_USER`` and ``SPIIDEO_RESEARCH_PASSWORD``; they are handed to the downloader in memory,
    never written or logged (the downloader itself would prompt and store them in ``~/.cache``). An archive
    already there is not downloaded again.
    """
    archives = Path(archives)
    if archives.name != SOCCERNET_TASK:
        raise ReleaseError(
            f"task.archives={archives}: the SoccerNet downloader writes to <LocalDirectory>/{SOCCERNET_TASK}; "
            f"expected a folder named {SOCCERNET_TASK}"
        )
    environ = os.environ if environ is None else environ
    unset = [name for name in CREDENTIALS if not environ.get(name)]
    if unset:
        raise ReleaseError(
            f"task.download=true: set {' and '.join(unset)} to the credentials of your research.spiideo.com account"
        )
    try:
        from SoccerNet.Downloader import SoccerNetDownloader
    except ImportError as err:
        raise ReleaseError(f"task.download=true needs the SoccerNet package: {INSTALL_EXTRA}") from err
    credentials = (environ[CREDENTIALS[0]], environ[CREDENTIALS[1]])
    downloader = SoccerNetDownloader(LocalDirectory=str(archives.parent))
    downloader.getSpiideoCredentials = lambda: credentials
    # The downloader's own split name for val.
    names = ["valid" if split == "val" else split for split in splits]
    log.info("downloading %s %s (%s) into %s", SOCCERNET_TASK, names, version or "4K", archives)
    downloader.downloadDataTask(task=SOCCERNET_TASK, split=names, version=version)
    return archives
