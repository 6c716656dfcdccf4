"""The generated benchmark in the release's published form (``data.release``): the challenge without ground
truth beside its private file kept aside, half-size frames with the unscaled annotation files, the mini
split, the download's zips; and a config without release options keeps its dataset hash."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from omegaconf import OmegaConf

from conftest import SMALL_SYNTHETIC
from synloc_exp.data.format import frame_scale, image_size, load_annotations
from synloc_exp.data.synthetic import MANIFEST, dataset_root, ensure_dataset
from synloc_exp.data.synthetic.release import (
    PRIVATE_CHALLENGE,
    ReleaseSettings,
    archive_dir,
    private_annotation_path,
)
from synloc_exp.orchestration.config import compose

SPLITS = ["train", "val", "test", "challenge"]
SMALL = SMALL_SYNTHETIC
RELEASE = {"layout": True, "frames": "full", "zips": True, "mini": 2}
PUBLISHED = {"train.json", "val.json", "test.json", "challenge_public.json", "mini.json"}


def _make(base: Path, **release) -> Path:
    return ensure_dataset({**SMALL, "root": str(base), "release": {**RELEASE, **release}}, progress=False)


@pytest.fixture(scope="module")
def roots(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("release")
    return {
        "own": ensure_dataset({**SMALL, "root": str(base)}, progress=False),
        "full": _make(base),
        "half": _make(base, frames="half", zips=False),
    }


def _annotation_bytes(root: Path) -> dict[str, bytes]:
    files = [*sorted((root / "annotations").glob("*.json")), private_annotation_path(root)]
    return {str(p.relative_to(root)): p.read_bytes() for p in files}


def test_release_options_enter_the_hash_only_when_set():
    # The default synthetic node against a copy without the release key: the key must not enter the hash,
    # so the roots (and the ablation's caches) made before it existed stay valid.
    data = OmegaConf.to_container(compose([]).data, resolve=True)
    assert data["release"] == ReleaseSettings().as_dict()
    without = {k: v for k, v in data.items() if k != "release"}
    assert dataset_root(data) == dataset_root(without)
    assert dataset_root({**data, "release": {}}) == dataset_root(without)
    changed = {"layout": True, "frames": "half", "zips": True, "mini": 1}
    roots = {dataset_root({**data, "release": {**data["release"], key: value}}) for key, value in changed.items()}
    assert len(roots) == len(changed) and dataset_root(without) not in roots


@pytest.mark.parametrize(
    "release, message",
    [
        ({"frames": "quarter"}, "data.release.frames"),
        ({"layout": "yes"}, "data.release.layout"),
        ({"mini": -1}, "data.release.mini"),
        ({"zip": True}, "unknown key"),
    ],
)
def test_bad_release_values_are_named(release, message):
    with pytest.raises(ValueError, match=message):
        dataset_root({**SMALL, "root": "/nonexistent", "release": release})


def test_half_frames_need_an_even_size(tmp_path):
    with pytest.raises(ValueError, match="even frame size"):
        ensure_dataset({**SMALL, "width": 481, "root": str(tmp_path), "release": {"frames": "half"}}, progress=False)


def test_challenge_public_is_the_private_file_without_annotations(roots):
    root = roots["full"]
    public = json.loads((root / "annotations" / "challenge_public.json").read_text())
    private_path = private_annotation_path(root)
    private = json.loads(private_path.read_text())
    assert "annotations" not in public and private["annotations"]
    assert public == {k: v for k, v in private.items() if k != "annotations"}
    # The private file is nowhere a run reads from: not under annotations/.
    assert private_path.name == PRIVATE_CHALLENGE and (root / "annotations") not in private_path.parents
    assert {p.name for p in (root / "annotations").iterdir()} == PUBLISHED
    loaded = load_annotations(root / "annotations" / "challenge_public.json")
    assert loaded["has_ground_truth"] is False and loaded["annotations"] == []
    assert len(loaded["images"]) == SMALL["num_images"]["challenge"]


def test_layout_keeps_the_other_splits_and_the_scenes(roots):
    own, full = roots["own"], roots["full"]
    for split in ("train", "val", "test"):
        assert (full / "annotations" / f"{split}.json").read_bytes() == (
            own / "annotations" / f"{split}.json"
        ).read_bytes()
    # The private file is the project layout's challenge.json.
    private = load_annotations(private_annotation_path(full))
    assert private == load_annotations(own / "annotations" / "challenge.json")
    for split in SPLITS:
        for frame in sorted((own / split).iterdir()):
            assert (full / split / frame.name).read_bytes() == frame.read_bytes()


def test_half_frames_are_exactly_half_beside_the_same_annotation_files(roots):
    full, half = roots["full"], roots["half"]
    assert _annotation_bytes(half) == _annotation_bytes(full)
    for split in [*SPLITS, "mini"]:
        name = "challenge_public.json" if split == "challenge" else f"{split}.json"
        source = full / "annotations" / name
        data = load_annotations(source)
        assert data["images"] and all((im["width"], im["height"]) == (480, 270) for im in data["images"])
        assert frame_scale(data, str(source), full / split) == 1.0
        assert frame_scale(data, str(source), half / split) == 0.5
        for image in data["images"]:
            assert image_size(half / split / image["file_name"]) == (240, 135)
            assert image_size(full / split / image["file_name"]) == (480, 270)
            # The same scene: the half frame is the full one area-downsampled (up to JPEG noise).
            big = cv2.imread(str(full / split / image["file_name"])).astype(np.float64)
            small = cv2.imread(str(half / split / image["file_name"])).astype(np.float64)
            expected = cv2.resize(big, (240, 135), interpolation=cv2.INTER_AREA)
            assert np.abs(small - expected).mean() < 3.0


def test_mini_is_the_first_train_frames(roots):
    root = roots["full"]
    mini = load_annotations(root / "annotations" / "mini.json")
    train = load_annotations(root / "annotations" / "train.json")
    assert [im["id"] for im in mini["images"]] == [0, 1]
    assert mini["images"] == [im for im in train["images"] if im["id"] in (0, 1)]
    people = [a for a in train["annotations"] if a["image_id"] in (0, 1)]
    assert [a["id"] for a in mini["annotations"]] == list(range(len(people)))
    assert [{**a, "id": 0} for a in mini["annotations"]] == [{**a, "id": 0} for a in people]
    for image in mini["images"]:
        name = image["file_name"]
        assert (root / "mini" / name).read_bytes() == (root / "train" / name).read_bytes()


def test_zips_are_the_download_archives(roots):
    root = roots["full"]
    zips = archive_dir(root)
    assert zips == root.parent / f"{root.name}-zips"
    names = {p.name for p in zips.iterdir()}
    assert names == {"train.zip", "val.zip", "test.zip", "challenge.zip", "mini.zip", "annotations.zip"}
    with zipfile.ZipFile(zips / "annotations.zip") as archive:
        assert sorted(archive.namelist()) == sorted(f"annotations/{name}" for name in PUBLISHED)
    for split in [*SPLITS, "mini"]:
        with zipfile.ZipFile(zips / f"{split}.zip") as archive:
            assert archive.testzip() is None
            members = sorted(archive.namelist())
            assert members == sorted(f"{split}/{p.name}" for p in (root / split).iterdir())
            assert all(archive.read(m) == (root / m).read_bytes() for m in members)
    # No archive carries the organizers' file.
    for path in zips.iterdir():
        with zipfile.ZipFile(path) as archive:
            assert not any(PRIVATE_CHALLENGE in name for name in archive.namelist())


def test_a_finished_release_root_is_reused_and_repaired(roots):
    root = roots["full"]
    stamps = {p: p.stat().st_mtime_ns for p in [*archive_dir(root).iterdir(), root / MANIFEST]}
    assert _make(root.parent) == root
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    # The completeness check knows the challenge's file in this layout: without it the split is redone.
    public = root / "annotations" / "challenge_public.json"
    content = public.read_bytes()
    public.unlink()
    assert _make(root.parent) == root
    assert public.read_bytes() == content
