"""The stage cache: hits, locks, interrupted and corrupt stages, forced rebuilds."""

from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path

import pytest

from synloc_exp.io import read_json
from synloc_exp.orchestration.stages import MANIFEST, StageCache, stage_key

SPEC = {"model": {"depth": 2, "width": 8}, "data": "abc"}


def _builder(calls: list, payload: bytes = b"weights"):
    def build(folder: Path):
        calls.append(folder)
        (folder / "model.ckpt").write_bytes(payload)
        return {"checkpoint": folder / "model.ckpt"}, {"loss": 0.5}

    return build


def test_second_call_is_a_cache_hit(tmp_path):
    calls = []
    first = StageCache(tmp_path).get_or_build("train", SPEC, _builder(calls))
    second = StageCache(tmp_path).get_or_build("train", dict(reversed(list(SPEC.items()))), _builder(calls))
    assert len(calls) == 1
    assert not first.cached and second.cached
    assert second["checkpoint"].read_bytes() == b"weights"
    assert second.metrics == {"loss": 0.5}
    manifest = read_json(first.dir / MANIFEST)
    assert manifest["spec"] == SPEC and manifest["wall_s"] >= 0 and manifest["peak_rss_mb"] > 0


def test_a_changed_spec_builds_a_new_stage(tmp_path):
    calls = []
    cache = StageCache(tmp_path)
    a = cache.get_or_build("train", SPEC, _builder(calls))
    b = cache.get_or_build("train", {**SPEC, "data": "other"}, _builder(calls))
    assert len(calls) == 2 and a.dir != b.dir
    assert stage_key(SPEC) != stage_key({**SPEC, "data": "other"})


def test_corrupt_output_is_detected_and_rebuilt(tmp_path):
    calls = []
    first = StageCache(tmp_path).get_or_build("train", SPEC, _builder(calls))
    first["checkpoint"].write_bytes(b"truncat")
    again = StageCache(tmp_path).get_or_build("train", SPEC, _builder(calls))
    assert len(calls) == 2 and not again.cached
    assert again["checkpoint"].read_bytes() == b"weights"


def test_missing_output_is_rebuilt(tmp_path):
    calls = []
    first = StageCache(tmp_path).get_or_build("train", SPEC, _builder(calls))
    first["checkpoint"].unlink()
    assert not StageCache(tmp_path).get_or_build("train", SPEC, _builder(calls)).cached
    assert len(calls) == 2


def test_interrupted_build_leaves_no_trusted_stage_and_resumes_in_place(tmp_path):
    def crash(folder: Path):
        (folder / "partial.ckpt").write_bytes(b"half")
        raise KeyboardInterrupt

    cache = StageCache(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        cache.get_or_build("train", SPEC, crash)
    assert cache.lookup("train", SPEC) is None
    seen = []

    def resume(folder: Path):
        seen.append((folder / "partial.ckpt").read_bytes())
        (folder / "model.ckpt").write_bytes(b"done")
        return {"checkpoint": "model.ckpt"}, {}

    result = cache.get_or_build("train", SPEC, resume)
    assert seen == [b"half"] and result["checkpoint"].read_bytes() == b"done"


def test_force_rebuilds_only_the_named_stage(tmp_path):
    calls = []
    StageCache(tmp_path).get_or_build("train", SPEC, _builder(calls))
    StageCache(tmp_path).get_or_build("other", SPEC, _builder(calls))
    forced = StageCache(tmp_path, force="train")
    assert not forced.get_or_build("train", SPEC, _builder(calls)).cached
    assert forced.get_or_build("other", SPEC, _builder(calls)).cached
    assert len(calls) == 3


def test_force_rebuilds_every_stage_of_the_name_once_each(tmp_path):
    """``+force=detect`` in an experiment rebuilds val's, test's and challenge's detections, each once."""
    specs = [{**SPEC, "split": split} for split in ("val", "test", "challenge")]
    calls = []
    for spec in specs:
        StageCache(tmp_path).get_or_build("detect", spec, _builder(calls))
    assert len(calls) == 3
    forced = StageCache(tmp_path, force="detect")
    assert not any(forced.get_or_build("detect", spec, _builder(calls)).cached for spec in specs)
    assert len(calls) == 6
    # Asked again in the same run (another experiment of the process), each is reused.
    assert all(forced.get_or_build("detect", spec, _builder(calls)).cached for spec in specs)
    assert len(calls) == 6


def test_outputs_outside_the_stage_are_refused(tmp_path):
    outside = tmp_path / "elsewhere.bin"
    outside.write_bytes(b"x")
    with pytest.raises(ValueError, match="not inside"):
        StageCache(tmp_path / "cache").get_or_build("train", SPEC, lambda folder: ({"x": outside}, {}))


def _slow_build(root: str, marker: str) -> None:
    def build(folder: Path):
        with open(marker, "a") as handle:
            handle.write("built\n")
        time.sleep(1.0)
        (folder / "model.ckpt").write_bytes(b"weights")
        return {"checkpoint": folder / "model.ckpt"}, {}

    StageCache(root).get_or_build("train", SPEC, build)


def test_concurrent_builders_wait_for_the_lock_instead_of_duplicating(tmp_path):
    marker = tmp_path / "builds.txt"
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_slow_build, args=(str(tmp_path / "cache"), str(marker))) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert all(p.exitcode == 0 for p in procs)
    assert marker.read_text().count("built") == 1
