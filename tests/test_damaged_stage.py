"""A damaged training stage is rebuilt from what still loads, never from its damaged leftovers: each file a
finished stage keeps (weights.pt, run.json, training.json, stage.json; its resume checkpoints are deleted once it
is finished) is damaged in a copy of a finished smoke stage, and the next run must give the weights of the
undamaged training, which the next stage (the pose model's loader) reads. A damaged checkpoint of an unfinished
stage is covered by tests/test_stage_checkpoints.py."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from synloc_exp.inference.pose import load_pose_net
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.experiment import model_stage
from synloc_exp.orchestration.stages import MANIFEST, StageCache
from synloc_exp.orchestration.tracking import NullTracker
from synloc_exp.training import trainer as trainer_module
from test_pose_data import make_fake_root
from test_resume import overrides as resume_overrides

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FINGERPRINTS = {"train": "fingerprint-train", "val": "fingerprint-val", "test": "fingerprint-test"}


def _cfg(root: Path, tmp: Path):
    # test_resume's smoke pose stage: 3 epochs, validated at epoch 2, so best.ckpt and last.ckpt differ.
    return compose([*resume_overrides("pose", root, tmp), f"paths.output_dir={tmp / 'run'}"])


def _stage(cfg, cache_root: Path):
    return model_stage(cfg, "pose", StageCache(cache_root), NullTracker(), FINGERPRINTS)


def _weights(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One finished stage, trained once: (its config, its cache root, its result, the training runs it took)."""
    tmp = tmp_path_factory.mktemp("damaged_stage")
    root = make_fake_root(tmp / "data")
    cfg = _cfg(root, tmp)
    result = _stage(cfg, tmp / "stages")
    return cfg, tmp / "stages", result


def _damage(path: Path) -> None:
    """What a full disk or a killed copy leaves: the file cut to its first half, or garbage where it was short."""
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if len(data) > 64 else b"\x00garbage")


# The files damaged, and whether the rebuild must train again (its best weights are gone) or can reuse them.
CASES = {
    "weights": (["weights.pt"], True),
    "run": (["run.json"], False),
    "training": (["training.json"], False),
    "manifest": ([MANIFEST], False),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_damaged_stage_is_rebuilt_from_what_loads(built, case, tmp_path, monkeypatch):
    cfg, cache_root, original = built
    copy_root = tmp_path / "stages"
    shutil.copytree(cache_root, copy_root)
    folder = copy_root / original.dir.relative_to(cache_root)
    files, retrains = CASES[case]
    for name in files:
        _damage(folder / name)

    fits = []
    fit = trainer_module.L.Trainer.fit
    monkeypatch.setattr(trainer_module.L.Trainer, "fit", lambda self, *a, **k: (fits.append(k), fit(self, *a, **k)))
    rebuilt = _stage(cfg, copy_root)

    assert not rebuilt.cached
    assert len(fits) == int(retrains) and all(k.get("ckpt_path") is None for k in fits)
    expected, found = _weights(original["checkpoint"]), _weights(rebuilt["checkpoint"])
    assert expected.keys() == found.keys()
    assert all(torch.equal(expected[k], found[k]) for k in expected), "the rebuilt model is not the trained one"
    load_pose_net(rebuilt["checkpoint"])  # what the localize stage does with it
    again = _stage(cfg, copy_root)
    assert again.cached and again["checkpoint"] == rebuilt["checkpoint"]
