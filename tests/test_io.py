"""synloc_exp.io: atomic writes leave the old file or the new one, never a part; hashes and fingerprints."""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest
from omegaconf import OmegaConf

from synloc_exp.io import atomic_path, atomic_write, config_hash, read_json, write_json


class Boom(RuntimeError):
    pass


def _listing(folder):
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("mode", ["w", "wb"])
def test_atomic_write_replaces_on_success(tmp_path, mode):
    target = tmp_path / "out.json"
    target.write_text("old")
    with atomic_write(target, mode) as handle:
        handle.write("new" if mode == "w" else b"new")
        # Until the block ends, readers still see the previous content.
        assert target.read_text() == "old"
    assert target.read_text() == "new"
    assert _listing(tmp_path) == ["out.json"]


def test_atomic_write_keeps_old_file_on_exception(tmp_path):
    target = tmp_path / "out.txt"
    target.write_bytes(b"precious")
    with pytest.raises(Boom):
        with atomic_write(target) as handle:
            handle.write("half written")
            raise Boom
    assert target.read_bytes() == b"precious"
    assert _listing(tmp_path) == ["out.txt"], "a .part file was left behind"


def test_atomic_write_creates_nothing_on_exception(tmp_path):
    target = tmp_path / "sub" / "new.txt"
    with pytest.raises(Boom):
        with atomic_write(target) as handle:
            handle.write("x")
            raise Boom
    assert not target.exists()
    assert _listing(target.parent) == []


def test_atomic_write_rejects_append_mode(tmp_path):
    with pytest.raises(ValueError, match="mode"):
        with atomic_write(tmp_path / "x", "a"):
            pass


def test_atomic_path_renames_on_success_only(tmp_path):
    target = tmp_path / "arr.npy"
    with atomic_path(target) as tmp:
        assert tmp.parent == tmp_path and tmp != target
        with open(tmp, "wb") as handle:
            np.save(handle, np.arange(3))
    np.testing.assert_array_equal(np.load(target), np.arange(3))
    with pytest.raises(Boom):
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"garbage")
            raise Boom
    np.testing.assert_array_equal(np.load(target), np.arange(3))
    assert _listing(tmp_path) == ["arr.npy"]


def test_write_json_converts_numpy_and_read_json_names_the_file(tmp_path):
    path = write_json(tmp_path / "a.json", {"x": np.float64(1.5), "v": np.arange(3), "n": np.int64(2)})
    assert read_json(path) == {"x": 1.5, "v": [0, 1, 2], "n": 2}
    bad = tmp_path / "bad.json"
    bad.write_text('{"a": 1,,}')
    with pytest.raises(ValueError, match=r"bad\.json.*line 1"):
        read_json(bad)


def test_write_json_of_unserializable_leaves_old_file(tmp_path):
    path = tmp_path / "a.json"
    path.write_text('{"old": true}')
    with pytest.raises(TypeError):
        write_json(path, {"x": object()})
    assert json.loads(path.read_text()) == {"old": True}
    assert _listing(tmp_path) == ["a.json"]


def test_config_hash_ignores_key_order_but_not_values():
    a = {"model": {"depth": 3, "width": 0.5}, "lr": 0.1, "tags": ["x", "y"]}
    b = {"lr": 0.1, "tags": ["x", "y"], "model": {"width": 0.5, "depth": 3}}
    assert config_hash(a) == config_hash(b)
    assert config_hash(OmegaConf.create(b)) == config_hash(a)
    assert config_hash(a) != config_hash({**a, "lr": 0.2})
    assert config_hash(a) != config_hash({**a, "model": {"depth": 4, "width": 0.5}})
    # List order is content, not layout.
    assert config_hash(a) != config_hash({**a, "tags": ["y", "x"]})
    assert len(config_hash(a)) == 12 and len(config_hash(a, length=20)) == 20


def test_config_hash_resolves_interpolations():
    cfg = OmegaConf.create({"a": 1, "b": "${a}"})
    assert config_hash(cfg) == config_hash({"a": 1, "b": 1})


def test_atomic_write_gives_the_usual_permissions(tmp_path):
    umask = os.umask(0)
    os.umask(umask)
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    target = tmp_path / "atomic.txt"
    with atomic_write(target) as handle:
        handle.write("x")
    assert stat.S_IMODE(target.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode) == 0o666 & ~umask
