"""Resume equals no interruption: a stage killed (SIGKILL) or stopped (SIGINT, SIGTERM) part-way and trained
again in the same ``out_dir`` ends with the weights, EMA included, of the same stage trained without a stop,
bit for bit (CPU, one thread); a finished stage is never trained again. Also the sampler these rest on."""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch

from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.models import train_model
from synloc_exp.training.detector.module import DetectorModule
from synloc_exp.training.pose.module import PoseModule
from synloc_exp.training.sampling import EpochSampler
from test_detector import make_fake_dataset  # tests/ is on sys.path under pytest
from test_detector_train import smoke_overrides
from test_pose_data import make_fake_root

EPOCHS = 3
MODULES = {"detector": DetectorModule, "pose": PoseModule}

# Trains a stage (its steps drawing as in this file) and SIGKILLs itself in the given training step: what a
# killed job leaves on disk.
KILLED = """
import json, os, signal, sys
sys.path.insert(0, os.path.dirname(sys.argv[1]))
import torch
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.models import train_model
from test_resume import MODULES, drawing

model, out_dir, overrides, epoch, batch = json.loads(sys.argv[2])
module = MODULES[model]
original = drawing(module.training_step)

def training_step(self, batch_, batch_idx):
    if (self.current_epoch, batch_idx) == (epoch, batch):
        os.kill(os.getpid(), signal.SIGKILL)
    return original(self, batch_, batch_idx)

module.training_step = training_step
torch.set_num_threads(1)
train_model(compose(overrides), model, out_dir, None)
"""


def drawing(training_step):
    """The training step, also drawing from torch's, numpy's and Python's global generators (as dropout or
    a user's augmentation would), so the random states a resumed run restores are tested too."""

    def step(self, batch, batch_idx):
        noise = torch.rand(()) + float(np.random.rand()) + random.random()  # noqa: NPY002 - the global state
        return training_step(self, batch, batch_idx) * (1 + 1e-3 * noise)

    return step


@pytest.fixture(autouse=True)
def global_draws(monkeypatch):
    for module in MODULES.values():
        monkeypatch.setattr(module, "training_step", drawing(module.training_step))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def detector_root(tmp_path_factory) -> Path:
    return make_fake_dataset(tmp_path_factory.mktemp("resume_det"), {"train": 4, "val": 2, "test": 2}, people=8)


@pytest.fixture(scope="module")
def pose_root(tmp_path_factory) -> Path:
    return make_fake_root(tmp_path_factory.mktemp("resume_pose"))


def overrides(model: str, root: Path, tmp: Path) -> list[str]:
    """A smoke stage of EPOCHS epochs validated every second epoch (``last.ckpt`` must not wait for it)."""
    if model == "detector":
        return smoke_overrides(
            root,
            tmp,
            **{"detector.epochs": str(EPOCHS), "detector.trainer.check_val_every_n_epoch": "2"},
        )
    return [
        "data=synloc",
        f"data.root={root}",
        "data.scale=1.0",
        "logger=none",
        f"paths.cache_dir={tmp / 'cache'}",
        "pose.input_size=[64,96]",
        "pose.data.batch_size=8",
        "pose.data.num_workers=1",  # a persistent worker: its random state must not matter
        "pose.data.test_split=val",
        "pose.module.scheduler.warmup_steps=2",
        f"pose.trainer.max_epochs={EPOCHS}",
        "pose.trainer.check_val_every_n_epoch=2",
        "+pose.trainer.enable_progress_bar=false",
        "+pose.trainer.num_sanity_val_steps=0",
        "trainer.accelerator=cpu",
        "trainer.enable_model_summary=false",
    ]


def checkpoint(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def assert_same_training(ours: Path, reference: Path) -> None:
    """Two checkpoints of the same training: step, weights, EMA weights and optimizer state all equal."""
    a, b = checkpoint(ours), checkpoint(reference)
    assert a["global_step"] == b["global_step"]
    assert a["state_dict"].keys() == b["state_dict"].keys()
    assert any(k.startswith("ema.") for k in a["state_dict"])
    differing = [k for k in a["state_dict"] if not torch.equal(a["state_dict"][k], b["state_dict"][k])]
    assert not differing, f"{len(differing)} of {len(a['state_dict'])} tensors differ, e.g. {differing[:3]}"
    optimizer_a, optimizer_b = a["optimizer_states"][0]["state"], b["optimizer_states"][0]["state"]
    for x, y in zip(optimizer_a.values(), optimizer_b.values(), strict=True):
        assert all(torch.equal(x[k], y[k]) for k in x)


@pytest.fixture(scope="module")
def uninterrupted(detector_root, pose_root, tmp_path_factory):
    """The reference run of each stage, trained once per module: ``model -> (overrides, out_dir, returned)``."""
    runs = {}

    def get(model: str):
        if model not in runs:
            tmp = tmp_path_factory.mktemp(f"uninterrupted_{model}")
            root = detector_root if model == "detector" else pose_root
            cfg_overrides = overrides(model, root, tmp)
            returned = train_model(compose(cfg_overrides), model, tmp / "run", None)
            runs[model] = cfg_overrides, tmp / "run", returned
        return runs[model]

    return get


@pytest.mark.parametrize("model", ["detector", "pose"])
def test_a_killed_stage_resumes_to_the_uninterrupted_weights(model, uninterrupted, tmp_path):
    cfg_overrides, reference, returned = uninterrupted(model)
    out_dir = tmp_path / "run"
    args = json.dumps([model, str(out_dir), cfg_overrides, 2, 1])  # killed in the last epoch (not validated)
    script = [sys.executable, "-c", KILLED, __file__, args]
    killed = subprocess.run(script, capture_output=True, text=True, timeout=600)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    last = out_dir / "checkpoints" / "last.ckpt"
    # The epoch before the kill is on disk, though nothing was validated in it.
    assert checkpoint(last)["loops"]["fit_loop"]["epoch_progress"]["current"]["processed"] == 2

    resumed = train_model(compose(cfg_overrides), model, out_dir, None)
    assert resumed.name == returned.name
    assert_same_training(last, reference / "checkpoints" / "last.ckpt")
    assert_same_training(resumed, returned)


@pytest.mark.parametrize(
    ("model", "signum", "epoch", "batch"),
    [
        # Inside an epoch that ends with a validation (and best.ckpt) after the resume.
        pytest.param("pose", signal.SIGINT, 1, 1, id="pose-SIGINT-mid-epoch"),
        pytest.param("detector", signal.SIGTERM, 1, 3, id="detector-SIGTERM-mid-epoch"),
        # At an epoch's last batch: the next epoch stops before its first batch, the end of this one is saved.
        pytest.param("detector", signal.SIGINT, 0, "last", id="detector-SIGINT-last-batch"),
    ],
)
def test_a_stopped_stage_resumes_to_the_uninterrupted_weights(model, signum, epoch, batch, uninterrupted, tmp_path):
    cfg_overrides, reference, returned = uninterrupted(model)
    out_dir = tmp_path / "run"
    module = MODULES[model]
    original = module.training_step
    steps = []

    def signalled(self, batch_, batch_idx):
        last = batch_idx == self.trainer.num_training_batches - 1
        if self.current_epoch == epoch and (batch_idx == batch or (batch == "last" and last)) and not steps:
            steps.append(self.global_step)
            signal.raise_signal(signum)
        return original(self, batch_, batch_idx)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(module, "training_step", signalled)
        with pytest.raises(SystemExit) as stopped:
            train_model(compose(cfg_overrides), model, out_dir, None)
    error, interrupted = stopped.value, False
    while error is not None:  # how the run tracker tells an interruption from a failure
        interrupted |= isinstance(error, KeyboardInterrupt)
        error = error.__cause__ or error.__context__
    assert interrupted
    last = out_dir / "checkpoints" / "last.ckpt"
    # The batch in which the signal came was finished and saved.
    assert checkpoint(last)["global_step"] == steps[0] + 1

    resumed = train_model(compose(cfg_overrides), model, out_dir, None)
    assert_same_training(last, reference / "checkpoints" / "last.ckpt")
    assert_same_training(resumed, returned)


def test_a_finished_stage_is_not_trained_again(uninterrupted, monkeypatch):
    cfg_overrides, reference, returned = uninterrupted("pose")
    before = checkpoint(reference / "checkpoints" / "last.ckpt")

    def fit(*args, **kwargs):
        raise AssertionError("a finished stage was fitted again")

    monkeypatch.setattr(L.Trainer, "fit", fit)
    assert train_model(compose(cfg_overrides), "pose", reference, None) == returned
    after = checkpoint(reference / "checkpoints" / "last.ckpt")
    assert after["global_step"] == before["global_step"]
    assert all(torch.equal(after["state_dict"][k], v) for k, v in before["state_dict"].items())


# ---- the sampler -------------------------------------------------------------------------------------------
def keys(sampler: EpochSampler, epoch: int) -> list[tuple[int, int]]:
    sampler.set_epoch(epoch)
    return list(sampler)


def test_each_epoch_draws_a_pure_function_of_seed_and_epoch():
    data = range(10)
    first = keys(EpochSampler(data, seed=3), 1)
    assert sorted(i for i, _ in first) == list(range(10))
    assert keys(EpochSampler(data, seed=3), 1) == first  # a new sampler (a resumed run) draws the same
    sampler = EpochSampler(data, seed=3)
    keys(sampler, 0)
    assert keys(sampler, 1) == first  # whatever ran before
    assert keys(sampler, 2) != first and keys(EpochSampler(data, seed=4), 1) != first
    assert len({s for _, s in first}) == 10  # every sample has its own augmentation seed


def test_the_sampler_resumes_inside_an_epoch_and_shards_for_ddp():
    data = range(11)
    sampler = EpochSampler(data, seed=0)
    whole = keys(sampler, 5)
    sampler.skip(4)
    assert list(sampler) == whole[4:]
    assert list(sampler) == whole  # the next pass is a whole epoch again
    shards = [keys(EpochSampler(data, seed=0, num_replicas=3, rank=r), 5) for r in range(3)]
    assert {len(s) for s in shards} == {4}
    assert {i for s in shards for i, _ in s} == set(range(11))
