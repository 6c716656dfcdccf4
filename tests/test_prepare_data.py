"""``task=prepare_data``: the download's zips extracted (idempotent, nothing lost or overwritten), bad archives
named, the extracted root verified (annotation files, frames, pixel scale), the SoccerNet downloader driven
with credentials from the environment (mocked: no network)."""

from __future__ import annotations

import hashlib
import shutil
import sys
import types
import zipfile
from pathlib import Path

import cv2
import pytest

from conftest import SMALL_SYNTHETIC
from synloc_exp.data.release import (
    ReleaseError,
    download_release,
    extract_archives,
    find_archives,
    verify_release,
)
from synloc_exp.data.synthetic import MANIFEST, ensure_dataset
from synloc_exp.data.synthetic.release import PRIVATE_DIR, archive_dir
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.tracking import NullTracker
from synloc_exp.tasks import prepare_data

SMALL = SMALL_SYNTHETIC


def _release(base: Path, frames: str) -> Path:
    release = {"layout": True, "frames": frames, "zips": True, "mini": 2}
    return ensure_dataset({**SMALL, "root": str(base), "release": release}, progress=False)


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("generated")
    return {frames: _release(base, frames) for frames in ("full", "half")}


@pytest.fixture
def zips(generated, tmp_path) -> Path:
    """A private copy of the 4K release's archives."""
    return Path(shutil.copytree(archive_dir(generated["full"]), tmp_path / "SpiideoSynLoc"))


def _digests(root: Path) -> dict[str, str]:
    """sha256 of every file a user receives (not the organizers' file nor the generator's manifest)."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != MANIFEST and PRIVATE_DIR not in p.relative_to(root).parts
    }


def _mtimes(root: Path) -> dict[Path, int]:
    return {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}


def _zip(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return path


def _task(archives: Path, out: Path, *extra: str):
    return compose(["task=prepare_data", f"task.archives={archives}", f"task.out={out}", "logger=none", *extra])


@pytest.mark.parametrize("frames, scale", [("full", 1.0), ("half", 0.5)])
def test_the_zips_round_trip_to_the_same_files(generated, tmp_path, capsys, frames, scale):
    root = generated[frames]
    out = tmp_path / "SpiideoSynLoc"
    metrics = prepare_data.run(_task(archive_dir(root), out), NullTracker())
    assert _digests(out) == _digests(root)
    assert metrics["pixel_scale"] == scale
    assert {k: v for k, v in metrics.items() if k.endswith("/frames")} == {
        "train/frames": 4,
        "val/frames": 2,
        "test/frames": 2,
        "challenge/frames": 2,
        "mini/frames": 2,
    }
    printed = capsys.readouterr().out
    assert f"python -m synloc_exp +sweeps=ablations scale=paper data=synloc data.root={out.resolve()}" in printed


def test_verify_names_the_splits_people_and_scale(generated):
    summary = verify_release(generated["half"])
    assert summary.frames == {"train": 4, "val": 2, "test": 2, "challenge": 2, "mini": 2}
    assert summary.people["challenge"] is None and summary.people["train"] > 0
    assert summary.scale == 0.5 and "full-HD frames with the 4K annotation files" in summary.describe()


def test_rerun_is_idempotent_and_touches_nothing(zips, tmp_path):
    out = tmp_path / "out"
    first = extract_archives(find_archives(zips), out, progress=False)
    assert first["train.zip"] == 4 and first["annotations.zip"] == 5
    stamps = _mtimes(out)
    again = extract_archives(find_archives(zips), out, progress=False)
    assert set(again.values()) == {0}
    assert _mtimes(out) == stamps
    # A member lost since is extracted again, and only it.
    (out / "val" / "000001.jpg").unlink()
    assert extract_archives(find_archives(zips), out, progress=False)["val.zip"] == 1
    assert {p: t for p, t in _mtimes(out).items() if p.name != "000001.jpg" or p.parent.name != "val"} == {
        p: t for p, t in stamps.items() if p.name != "000001.jpg" or p.parent.name != "val"
    }


def test_a_differing_existing_file_is_an_error_and_is_kept(zips, tmp_path):
    out = tmp_path / "out"
    frame = out / "train" / "000002.jpg"
    frame.parent.mkdir(parents=True)
    frame.write_bytes(b"someone else's frame")
    with pytest.raises(ReleaseError, match=r"train\.zip.*train/000002\.jpg.*differs.*000002\.jpg"):
        extract_archives(find_archives(zips), out, progress=False)
    assert frame.read_bytes() == b"someone else's frame"
    assert sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file()) == [Path("train/000002.jpg")]


def test_same_size_different_content_is_caught_by_the_crc_check(zips, tmp_path):
    out = tmp_path / "out"
    extract_archives(find_archives(zips), out, progress=False)
    frame = out / "test" / "000000.jpg"
    content = bytearray(frame.read_bytes())
    content[len(content) // 2] ^= 0xFF
    frame.write_bytes(bytes(content))
    assert set(extract_archives(find_archives(zips), out, progress=False).values()) == {0}  # sizes agree
    with pytest.raises(ReleaseError, match=r"test\.zip.*differs.*CRC"):
        extract_archives(find_archives(zips), out, check="crc", progress=False)
    assert frame.read_bytes() == bytes(content)


def test_a_truncated_zip_is_named_and_nothing_is_written(zips, tmp_path):
    train = zips / "train.zip"
    train.write_bytes(train.read_bytes()[: train.stat().st_size // 2])
    out = tmp_path / "out"
    with pytest.raises(ReleaseError, match=r"train\.zip: not a readable zip archive.*download it again"):
        prepare_data.run(_task(zips, out), NullTracker())
    assert not out.exists()


def test_a_corrupt_member_is_named_and_not_written(zips, tmp_path):
    # A byte flipped inside a stored frame: the archive opens, the member's CRC-32 fails.
    val = zips / "val.zip"
    with zipfile.ZipFile(val) as archive:
        info = archive.getinfo("val/000001.jpg")
    data = bytearray(val.read_bytes())
    data[info.header_offset + 30 + len(info.filename) + 100] ^= 0xFF
    val.write_bytes(bytes(data))
    out = tmp_path / "out"
    with pytest.raises(ReleaseError, match=r"val\.zip: member 'val/000001\.jpg' is corrupt"):
        extract_archives(find_archives(zips), out, progress=False)
    assert not (out / "val" / "000001.jpg").exists()
    assert not list((out / "val").glob(".*.part"))


@pytest.mark.parametrize(
    "members",
    [
        {"images/cat.png": b"x"},
        {"val2017/000000000139.jpg": b"x"},  # COCO's layout: another dataset
        {"annotations/train.json": b"{}", "README.txt": b"x"},
        {},
    ],
)
def test_a_foreign_zip_is_named(zips, tmp_path, members):
    _zip(zips / "other.zip", members)
    out = tmp_path / "out"
    with pytest.raises(ReleaseError, match=r"other\.zip: .*expected annotations/<file>\.json and <split>/NNNNNN\.jpg"):
        extract_archives(find_archives(zips), out, progress=False)
    assert not out.exists()


@pytest.mark.parametrize("name", ["../escape.jpg", "/tmp/escape.jpg", "train/../../escape.jpg"])
def test_a_path_leaving_the_root_is_refused(tmp_path, name):
    folder = tmp_path / "zips"
    folder.mkdir()
    _zip(folder / "evil.zip", {name: b"x"})
    with pytest.raises(ReleaseError, match=r"evil\.zip: member .* outside the dataset root"):
        extract_archives(find_archives(folder), tmp_path / "out" / "root", progress=False)
    assert not list(tmp_path.rglob("escape.jpg"))


def test_a_top_folder_is_dropped(zips, tmp_path):
    source = zipfile.ZipFile(zips / "test.zip")
    wrapped = _zip(tmp_path / "test.zip", {f"SpiideoSynLoc/{n}": source.read(n) for n in source.namelist()})
    extract_archives([wrapped], tmp_path / "out", progress=False)
    assert sorted(p.name for p in (tmp_path / "out" / "test").iterdir()) == ["000000.jpg", "000001.jpg"]


def test_a_missing_or_empty_archive_folder_is_named(tmp_path):
    with pytest.raises(ReleaseError, match=r"task\.archives=.*nowhere: no such folder.*train\.zip"):
        find_archives(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReleaseError, match=r"task\.archives=.*empty: no \.zip archive"):
        find_archives(tmp_path / "empty")


@pytest.fixture
def extracted(zips, tmp_path) -> Path:
    out = tmp_path / "out"
    extract_archives(find_archives(zips), out, progress=False)
    return out


def test_verify_names_a_missing_split_file_or_frame(extracted):
    (extracted / "test" / "000001.jpg").unlink()
    with pytest.raises(
        ReleaseError, match=r"test: 1 of the 2 frames listed in .*test\.json are missing \(000001\.jpg\)"
    ):
        verify_release(extracted)
    shutil.rmtree(extracted / "test")
    with pytest.raises(ReleaseError, match=r"frame folder of split 'test' not found.*test\.zip"):
        verify_release(extracted)
    (extracted / "annotations" / "challenge_public.json").unlink()
    with pytest.raises(ReleaseError, match=r"challenge_public\.json: annotation file of split 'challenge' not found"):
        verify_release(extracted, splits=["challenge"])


@pytest.mark.parametrize(
    "frames, size, message",
    [
        # A mix of the downloads, in a split and across splits.
        (["000000.jpg"], (240, 135), r"val/000001\.jpg: pixel scale 1 .* but .*val/000000\.jpg has 0\.5"),
        (["000000.jpg", "000001.jpg"], (240, 135), r"val/000000\.jpg: pixel scale 0\.5 but .*train/000000\.jpg has 1"),
        (["000000.jpg"], (360, 202), r"val/000000\.jpg: 360x202 for the declared 480x270 .* exactly half"),
    ],
)
def test_verify_names_a_frame_at_another_scale(extracted, frames, size, message):
    for name in frames:
        frame = extracted / "val" / name
        cv2.imwrite(str(frame), cv2.resize(cv2.imread(str(frame)), size, interpolation=cv2.INTER_AREA))
    with pytest.raises(ReleaseError, match=message):
        verify_release(extracted)


class _Downloader:
    """Records what the SoccerNet downloader was asked for, and the credentials it would use."""

    calls: list[dict] = []

    def __init__(self, LocalDirectory):
        self.local_directory = LocalDirectory

    def getSpiideoCredentials(self):
        raise AssertionError("the downloader's own prompt and credential file must not be used")

    def downloadDataTask(self, task, split, version=None):
        self.calls.append(
            {
                "local": self.local_directory,
                "task": task,
                "split": split,
                "version": version,
                "credentials": self.getSpiideoCredentials(),
            }
        )


@pytest.fixture
def soccernet(monkeypatch):
    package = types.ModuleType("SoccerNet")
    module = types.ModuleType("SoccerNet.Downloader")
    module.SoccerNetDownloader = _Downloader
    package.Downloader = module
    monkeypatch.setitem(sys.modules, "SoccerNet", package)
    monkeypatch.setitem(sys.modules, "SoccerNet.Downloader", module)
    _Downloader.calls = []
    return _Downloader


def test_download_drives_the_soccernet_downloader(soccernet, tmp_path):
    env = {"SPIIDEO_RESEARCH_USER": "someone@example.org", "SPIIDEO_RESEARCH_PASSWORD": "secret"}
    download_release(tmp_path / "SpiideoSynLoc", version="fullhd", environ=env)
    assert soccernet.calls == [
        {
            "local": str(tmp_path),
            "task": "SpiideoSynLoc",
            "split": ["train", "valid", "test", "challenge"],
            "version": "fullhd",
            "credentials": ("someone@example.org", "secret"),
        }
    ]
    with pytest.raises(ReleaseError, match="SPIIDEO_RESEARCH_PASSWORD"):
        download_release(tmp_path / "SpiideoSynLoc", environ={"SPIIDEO_RESEARCH_USER": "someone"})
    with pytest.raises(ReleaseError, match="expected a folder named SpiideoSynLoc"):
        download_release(tmp_path / "zips", environ=env)


def test_the_task_downloads_before_extracting(soccernet, zips, tmp_path, monkeypatch):
    monkeypatch.setenv("SPIIDEO_RESEARCH_USER", "someone")
    monkeypatch.setenv("SPIIDEO_RESEARCH_PASSWORD", "secret")
    prepare_data.run(_task(zips, tmp_path / "out", "task.download=true"), NullTracker())
    assert [call["local"] for call in soccernet.calls] == [str(zips.parent)]
    assert (tmp_path / "out" / "annotations" / "challenge_public.json").is_file()


def test_download_without_the_package_names_the_install_command(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "SoccerNet", None)  # import SoccerNet raises ImportError
    env = {"SPIIDEO_RESEARCH_USER": "a", "SPIIDEO_RESEARCH_PASSWORD": "b"}
    with pytest.raises(ReleaseError, match=r"needs the SoccerNet package: pip install -e '\.\[synloc\]'"):
        download_release(tmp_path / "SpiideoSynLoc", environ=env)
