"""The training stage's key counts the starting weights (``<model>.init_checkpoint``) by their content, not
their path: the same file in a moved checkout keeps the key, another file at the same path changes it."""

from __future__ import annotations

import shutil

import pytest

from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.specs import model_spec
from synloc_exp.orchestration.stages import stage_key


class _Fingerprints(dict):
    def __missing__(self, split: str) -> str:
        return f"fingerprint-of-{split}"


def _key(model: str, checkpoint) -> str:
    cfg = compose(["scale=smoke", f"{model}.init_checkpoint={checkpoint}"])
    return stage_key(model_spec(cfg, model, _Fingerprints()))


@pytest.mark.parametrize("model", ["detector", "pose"])
def test_the_key_follows_the_weights_content_not_their_path(tmp_path, model):
    first = tmp_path / "a" / "weights.pth"
    first.parent.mkdir()
    first.write_bytes(b"published weights")
    moved = tmp_path / "b" / "weights.pth"
    moved.parent.mkdir()
    shutil.copy(first, moved)
    assert _key(model, first) == _key(model, moved)
    moved.write_bytes(b"other weights")
    assert _key(model, first) != _key(model, moved)
    assert _key(model, first) != _key(model, "null")
