"""The pose crop cache cut in shards (issue 25): the same bytes for any number of worker processes and any
shard size, a killed build resumed from its finished shards (a truncated shard cut again), the plan logged
before the first crop, a progress bar on request, the worker count in no key, no cache of a split the stage
does not read.

The fake split is test_pose_data's: 4 frames of 6 people; one frame per shard gives 4 shards."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np
import pytest

from synloc_exp.data import SynLocDataset, dataset_fingerprint
from synloc_exp.data.format import SynLocFormatError
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.specs import model_spec
from synloc_exp.orchestration.validation import config_problems
from synloc_exp.training.pose import data as pose_data
from test_pose_data import SETTINGS, make_fake_root

CROPS = 24  # 4 frames x 6 people
CUT_SHARD = pose_data._cut_shard


class Killed(BaseException):
    """A kill as the build sees it: not an Exception (as KeyboardInterrupt or SystemExit from SIGTERM)."""


@pytest.fixture(scope="module")
def fake_root(tmp_path_factory) -> Path:
    return make_fake_root(tmp_path_factory.mktemp("synloc_fake"))


@pytest.fixture
def one_frame_shards(monkeypatch):
    monkeypatch.setattr(pose_data, "SHARD_FRAMES", 1)


def _build(root: Path, cache_root: Path, **kwargs) -> pose_data.CropCache:
    dataset = SynLocDataset(root, "train")
    return pose_data.build_crop_cache(dataset, cache_root, dataset_fingerprint(root, "train"), SETTINGS, **kwargs)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


class _CountedShards:
    """Wraps ``_cut_shard``: records the shards it cuts and raises once ``fail_after`` of them are done."""

    def __init__(self, monkeypatch, fail_after: int | None = None) -> None:
        self.cut: list[int] = []
        self.fail_after = fail_after
        monkeypatch.setattr(pose_data, "_cut_shard", self)

    def __call__(self, dataset, shard_dir, shard, frames, settings):
        if self.fail_after is not None and len(self.cut) == self.fail_after:
            raise Killed
        self.cut.append(shard)
        return CUT_SHARD(dataset, shard_dir, shard, frames, settings)


@pytest.fixture(scope="module")
def reference(fake_root, tmp_path_factory) -> dict[str, bytes]:
    """The files of the cache cut as one shard in this process (the shard size of the code, 256 frames)."""
    return _files(_build(fake_root, tmp_path_factory.mktemp("reference")).path)


@pytest.mark.slow  # spawns 2 worker processes that import torch: ~25 s on the 2-core machine
def test_the_cache_has_the_same_bytes_for_any_workers_and_shards(
    fake_root, tmp_path, reference, one_frame_shards, caplog
):
    caplog.set_level(logging.INFO, logger=pose_data.__name__)
    in_process = _build(fake_root, tmp_path / "one", workers=1)
    pooled = _build(fake_root, tmp_path / "two", workers=2)
    plans = [r.getMessage() for r in caplog.records if r.getMessage().startswith("pose crop cache of split")]
    cutters = [re.search(r"frames each\) in (.+?) into ", plan).group(1) for plan in plans]
    assert cutters == ["this process", "2 worker processes"]
    assert in_process.path.name == pooled.path.name
    assert set(reference) == {"crops.bin", "index.npz", "meta.json"}
    assert _files(in_process.path) == reference
    assert _files(pooled.path) == reference
    assert len(pooled) == CROPS
    # The joined offsets run through the whole blob: each crop starts where the one before ends.
    lengths = pooled.arrays["length"]
    np.testing.assert_array_equal(pooled.arrays["offset"], np.concatenate([[0], np.cumsum(lengths)[:-1]]))
    assert lengths.sum() == len(reference["crops.bin"])
    # Nothing of the builds is left beside the caches.
    assert sorted(p.name for p in (tmp_path / "two" / "pose_crops").iterdir()) == sorted(
        [pooled.path.name, pooled.path.name + ".lock"]
    )


def test_a_killed_build_resumes_from_its_finished_shards(fake_root, tmp_path, reference, one_frame_shards, monkeypatch):
    killed = _CountedShards(monkeypatch, fail_after=2)
    with pytest.raises(Killed):
        _build(fake_root, tmp_path)
    assert killed.cut == [0, 1]
    (build,) = (tmp_path / "pose_crops").glob(".train-*.build")
    assert not (tmp_path / "pose_crops" / build.name.removeprefix(".").removesuffix(".build")).exists()
    assert sorted(p.name for p in (build / "shards").iterdir()) == ["00000.bin", "00000.npz", "00001.bin", "00001.npz"]

    resumed = _CountedShards(monkeypatch)
    cache = _build(fake_root, tmp_path)
    assert resumed.cut == [2, 3]
    assert _files(cache.path) == reference
    assert not build.exists()


@pytest.mark.slow  # spawns 2 worker processes: ~15 s
def test_a_worker_error_fails_the_build_and_keeps_the_finished_shards(tmp_path, one_frame_shards):
    root = make_fake_root(tmp_path / "root")
    (root / "train" / "000004.jpg").write_bytes(b"not a jpeg")  # frame 3, the last shard
    with pytest.raises(SynLocFormatError, match=r"images\[3\]: cannot read image file .*000004\.jpg"):
        _build(root, tmp_path / "cache", workers=2)
    (build,) = (tmp_path / "cache" / "pose_crops").glob(".train-*.build")
    assert sorted(p.name for p in (build / "shards").glob("*.npz")) == ["00000.npz", "00001.npz", "00002.npz"]


def test_a_truncated_shard_is_cut_again(fake_root, tmp_path, reference, one_frame_shards, monkeypatch):
    _CountedShards(monkeypatch, fail_after=3)
    with pytest.raises(Killed):
        _build(fake_root, tmp_path)
    (build,) = (tmp_path / "pose_crops").glob(".train-*.build")
    blob = build / "shards" / "00001.bin"
    blob.write_bytes(blob.read_bytes()[:-10])  # the crops' bytes cut short
    index = build / "shards" / "00002.npz"
    index.write_bytes(index.read_bytes()[:100])  # the index cut short

    resumed = _CountedShards(monkeypatch)
    cache = _build(fake_root, tmp_path)
    assert resumed.cut == [1, 2, 3]
    assert _files(cache.path) == reference


def test_shards_of_another_size_are_not_reused(fake_root, tmp_path, reference, monkeypatch):
    monkeypatch.setattr(pose_data, "SHARD_FRAMES", 1)
    _CountedShards(monkeypatch, fail_after=2)
    with pytest.raises(Killed):
        _build(fake_root, tmp_path)
    monkeypatch.setattr(pose_data, "SHARD_FRAMES", 2)
    resumed = _CountedShards(monkeypatch)
    cache = _build(fake_root, tmp_path)
    # Shard 0 now spans frames 0-1 and shard 1 frames 2-3: neither finished file holds them.
    assert resumed.cut == [0, 1]
    assert _files(cache.path) == reference


def test_the_plan_is_logged_before_the_first_crop(fake_root, tmp_path, one_frame_shards, monkeypatch, caplog):
    caplog.set_level(logging.INFO, logger=pose_data.__name__)
    seen_at_first_cut = []

    class _Watch(_CountedShards):
        def __call__(self, *args):
            seen_at_first_cut.append([r.getMessage() for r in caplog.records])
            return super().__call__(*args)

    _Watch(monkeypatch)
    cache = _build(fake_root, tmp_path, workers=0)
    (plan,) = [m for m in seen_at_first_cut[0] if m.startswith("pose crop cache of split")]
    w, h = round(64 * 1.6), round(96 * 1.6)  # the input (64, 96) times the margin 1.6
    assert f"split 'train': 4 frames, {CROPS} crops of {w}x{h} px at JPEG quality 95" in plan
    assert "cutting 4 of 4 shards (1 frames each) in this process" in plan
    # The estimate is the mean size of frame 0's six crops, which the cache then holds as its first six.
    per_crop = cache.arrays["length"][cache.arrays["image_id"] == cache.arrays["image_id_list"][0]]
    assert len(per_crop) == 6
    logged = float(re.search(r"\(([\d.]+) kB a crop, measured on the 6 crops of frame 0\)", plan).group(1))
    assert logged == pytest.approx(per_crop.mean() / 1e3, abs=0.05)  # printed to 0.1 kB
    assert f"about {CROPS * per_crop.mean() / 1e6:.1f} MB on disk" in plan


def test_the_progress_bar_counts_frames_on_request_only(fake_root, tmp_path, one_frame_shards, capsys):
    _build(fake_root, tmp_path / "quiet")  # progress=None: stderr is no terminal under pytest
    assert "pose crops" not in capsys.readouterr().err
    _build(fake_root, tmp_path / "shown", progress=True)
    assert re.search(r"pose crops train: 100%.*4/4", capsys.readouterr().err)


@pytest.mark.parametrize("bad", [-1, 1.5, "4", True])
def test_cache_workers_must_be_a_count(fake_root, tmp_path, bad):
    with pytest.raises(ValueError, match=r"field 'cache_workers': expected a non-negative int or null, got"):
        pose_data.PoseDataModule(fake_root, tmp_path, cache_workers=bad)


@pytest.mark.parametrize("bad", ["-1", "1.5", "four", "true"])
def test_the_config_check_names_a_bad_cache_workers(bad):
    cfg = compose(["+experiment=A1", f"+pose.data.cache_workers={bad}"])
    (problem,) = [p for p in config_problems(cfg) if "cache_workers" in p]
    assert problem.startswith("config key 'pose.data.cache_workers': expected a non-negative int or null, got")


def test_cache_workers_from_the_cores_and_in_no_stage_key():
    assert 1 <= pose_data.cache_worker_count(None) <= pose_data.MAX_CACHE_WORKERS
    assert pose_data.cache_worker_count(3) == 3
    fingerprints = {"train": "t", "val": "v"}
    paper = compose(["+experiment=A1", "scale=paper"])
    assert paper.pose.data.cache_workers is None
    assert not [p for p in config_problems(paper) if "cache_workers" in p]
    three = compose(["+experiment=A1", "scale=paper", "pose.data.cache_workers=3"])
    assert model_spec(paper, "pose", fingerprints) == model_spec(three, "pose", fingerprints)


def test_fitting_cuts_the_train_and_val_caches_only(fake_root, tmp_path):
    module = pose_data.PoseDataModule(fake_root, tmp_path, input_size=(64, 96))
    module.setup("fit")
    built = sorted(p.name.split("-")[0] for p in (tmp_path / "pose_crops").iterdir() if p.is_dir())
    assert built == ["train", "val"]
