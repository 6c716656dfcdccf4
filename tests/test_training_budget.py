"""The schedule's horizon separate from where training stops: early stopping after a patience of validation
rounds, and a wall-clock budget (``trainer.max_time``). Both end a training as finished, say so in
``training.json`` and the run, resume exactly, and are part of the stage key. A toy module whose validation
metric is a known sequence drives the stops."""

from __future__ import annotations

import json
import signal
import time

import lightning as L
import pytest
import torch
from omegaconf import OmegaConf
from torch.utils.data import DataLoader, TensorDataset

from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.specs import model_spec
from synloc_exp.orchestration.stages import stage_key
from synloc_exp.orchestration.tracking import NullTracker
from synloc_exp.orchestration.validation import config_problems
from synloc_exp.training.trainer import (
    EARLY_STOPPING,
    HORIZON,
    MAX_TIME,
    OUTCOME,
    build_trainer,
    fit_resuming,
    training_finished,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

EVERY = 2  # validation every second epoch
BATCHES = 4  # training batches per epoch
# The val metric of each validation round (mode min, patience 2): improves at rounds 0, 1 and 3, then fails to
# at rounds 4 and 5, so early stopping ends the training after round 5, at epoch 6 * EVERY = 12, serving the
# best of round 3 (epoch 8).
ROUNDS = [5.0, 4.0, 4.5, 3.0, 3.5, 3.2, 1.0, 0.5] + [0.1] * 20
STOPPED_EPOCH, BEST_EPOCH = 12, 8


class Controlled(L.LightningModule):
    """A linear model whose ``val/metric`` at validation round r is ``ROUNDS[r]``; each step sleeps ``step_s``."""

    def __init__(self, step_s: float = 0.0) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(2, 1)
        self.step_s = step_s

    def training_step(self, batch, batch_idx):
        time.sleep(self.step_s)
        return self.layer(batch[0]).pow(2).mean()

    def validation_step(self, batch, batch_idx) -> None:
        pass

    def on_validation_epoch_end(self) -> None:
        self.log("val/metric", ROUNDS[(self.current_epoch + 1) // EVERY - 1])

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)


class Data(L.LightningDataModule):
    def train_dataloader(self):
        return DataLoader(TensorDataset(torch.randn(2 * BATCHES, 2)), batch_size=2)

    def val_dataloader(self):
        return DataLoader(TensorDataset(torch.randn(2, 2)), batch_size=2)


class RecordingTracker(NullTracker):
    """A tracker that keeps what the training logged."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: dict = {}
        self.metrics: dict = {}

    def set_tags(self, tags) -> None:
        self.tags.update(tags)

    def log_metrics(self, metrics, step=None) -> None:
        self.metrics.update(metrics)


def configs(max_epochs: int = 40, patience: int | None = 2, max_time=None):
    cfg = OmegaConf.create(
        {
            "trainer": {
                "_target_": "lightning.pytorch.Trainer",
                "accelerator": "cpu",
                "devices": 1,
                "max_epochs": 1,
                "max_time": max_time,
                "check_val_every_n_epoch": EVERY,
                "num_sanity_val_steps": 0,
                "enable_progress_bar": False,
                "enable_model_summary": False,
            }
        }
    )
    stage = OmegaConf.create(
        {
            "monitor": "val/metric",
            "monitor_mode": "min",
            "early_stopping": {"patience": patience},
            "trainer": {"max_epochs": max_epochs},
        }
    )
    return cfg, stage


def outcome(out_dir) -> dict:
    return json.loads((out_dir / OUTCOME).read_text())


def test_early_stopping_stops_at_the_known_epoch_and_keeps_the_horizon(tmp_path, monkeypatch):
    cfg, stage = configs()
    tracker = RecordingTracker()
    served = fit_resuming(cfg, stage, "toy", Controlled(), Data(), tmp_path, tracker)

    assert served.name == "best.ckpt"
    ended = outcome(tmp_path)
    assert ended["stop_reason"] == EARLY_STOPPING
    assert ended["stopped_epoch"] == STOPPED_EPOCH and ended["global_step"] == STOPPED_EPOCH * BATCHES
    assert ended["served_epoch"] == BEST_EPOCH
    assert ended["max_epochs"] == 40  # the schedule's horizon is unchanged
    assert tracker.tags["toy.stop_reason"] == EARLY_STOPPING
    assert tracker.metrics["toy/stopped_epoch"] == STOPPED_EPOCH
    # A stopped training is finished: run again, it trains nothing.
    assert training_finished(tmp_path / "checkpoints" / "last.ckpt", build_trainer(cfg, stage, tmp_path, None))
    monkeypatch.setattr(L.Trainer, "fit", lambda *a, **k: pytest.fail("a stopped training was fitted again"))
    assert fit_resuming(cfg, stage, "toy", Controlled(), Data(), tmp_path, None) == served
    assert outcome(tmp_path) == ended


def test_without_patience_the_horizon_ends_the_training(tmp_path):
    cfg, stage = configs(max_epochs=STOPPED_EPOCH + 4, patience=None)
    fit_resuming(cfg, stage, "toy", Controlled(), Data(), tmp_path, None)
    ended = outcome(tmp_path)
    assert ended["stop_reason"] == HORIZON and ended["stopped_epoch"] == STOPPED_EPOCH + 4


def test_an_interrupted_early_stopping_resumes_to_the_same_stop(tmp_path):
    cfg, stage = configs()
    original = Controlled.training_step

    def signalled(self, batch, batch_idx):
        if (self.current_epoch, batch_idx) == (9, 1):  # after round 3's best, before the stop
            signal.raise_signal(signal.SIGINT)
        return original(self, batch, batch_idx)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Controlled, "training_step", signalled)
        with pytest.raises(SystemExit):
            fit_resuming(cfg, stage, "toy", Controlled(), Data(), tmp_path, None)
    assert not (tmp_path / OUTCOME).exists()
    fit_resuming(cfg, stage, "toy", Controlled(), Data(), tmp_path, None)
    ended = outcome(tmp_path)
    assert (ended["stop_reason"], ended["stopped_epoch"], ended["served_epoch"]) == (
        EARLY_STOPPING,
        STOPPED_EPOCH,
        BEST_EPOCH,
    )


def test_the_budget_stops_the_training_and_is_recorded(tmp_path, monkeypatch):
    cfg, stage = configs(max_epochs=1000, patience=None, max_time={"seconds": 1})
    tracker = RecordingTracker()
    start = time.perf_counter()
    fit_resuming(cfg, stage, "toy", Controlled(step_s=0.02), Data(), tmp_path, tracker)
    assert time.perf_counter() - start < 30
    ended = outcome(tmp_path)
    assert ended["stop_reason"] == MAX_TIME and tracker.tags["toy.stop_reason"] == MAX_TIME
    assert 1 <= ended["stopped_epoch"] < 1000 and ended["global_step"] >= 1
    # Finished: a rerun under the same budget trains nothing.
    monkeypatch.setattr(L.Trainer, "fit", lambda *a, **k: pytest.fail("a budget-stopped training was fitted again"))
    fit_resuming(cfg, stage, "toy", Controlled(step_s=0.02), Data(), tmp_path, None)


FINGERPRINTS = {"train": "fingerprint-train", "val": "fingerprint-val"}


@pytest.mark.parametrize(
    "override", ["pose.early_stopping.patience=3", "trainer.max_time=00:01:00:00", "trainer.max_time={hours:2}"]
)
def test_patience_and_budget_are_part_of_the_stage_key(override):
    base, changed = compose([]), compose([override])
    assert stage_key(model_spec(base, "pose", FINGERPRINTS)) != stage_key(model_spec(changed, "pose", FINGERPRINTS))


def test_the_paper_scale_validates_every_fifth_epoch_and_stops_early():
    cfg = compose(["scale=paper"])
    assert cfg.pose.trainer.max_epochs == 700 and cfg.pose.trainer.check_val_every_n_epoch == 5
    assert cfg.pose.early_stopping.patience == 10
    assert cfg.trainer.max_time is None and compose([]).pose.early_stopping.patience is None


@pytest.mark.parametrize(
    ("value", "valid"),
    [("00:20:00:00", True), ({"hours": 20}, True), (None, True), ("20h", False), ({"hour": 1}, False), (5, False)],
)
def test_the_budget_is_checked(value, valid):
    cfg = compose([])
    cfg.trainer.max_time = value
    problems = [p for p in config_problems(cfg) if "max_time" in p]
    assert (not problems) == valid, problems
