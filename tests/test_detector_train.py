"""Detector training: a smoke run lowers the loss, the stage resumes after an interruption, checkpoints load
for inference, and every shipped detector config composes and builds."""

from __future__ import annotations

from functools import partial
from pathlib import Path

import lightning as L
import numpy as np
import pytest
import torch

from synloc_exp.evaluation import BOX_KEYS
from synloc_exp.inference.detector import detect, load_detector
from synloc_exp.models.rtmdet import RTMDet
from synloc_exp.orchestration.config import compose
from synloc_exp.training.detector.data import DetectorDataModule
from synloc_exp.training.detector.module import DetectorModule
from synloc_exp.training.optim import warmup_cosine
from test_detector import make_fake_dataset, randomized, save_as_mmdet  # tests/ is on sys.path under pytest

CONF = Path(__file__).resolve().parents[1] / "conf" / "detector"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def fake_root(tmp_path_factory) -> Path:
    return make_fake_dataset(tmp_path_factory.mktemp("fake_train"), {"train": 4, "val": 2, "test": 2}, people=8)


class LossRecorder(L.Callback):
    def __init__(self) -> None:
        self.losses: list[float] = []
        self.val_losses: list[float] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.losses.append(float(outputs["loss"]))

    def on_validation_epoch_end(self, trainer, pl_module) -> None:
        self.val_losses.append(float(trainer.callback_metrics["val/loss"]))


def test_smoke_training_lowers_the_loss(fake_root, tmp_path):
    torch.manual_seed(0)
    datamodule = DetectorDataModule(
        fake_root,
        tmp_path,
        "sahi_crops",
        input_size=96,
        slice_size=96,
        overlap=0.2,
        batch_size=8,
        val_batch_size=48,
        scale_range=(1.0, 1.0),
        seed=0,
    )
    module = DetectorModule(
        RTMDet(0.167, 0.125, exp_on_reg=True),  # trained from scratch as the demo's (conf/detector/default.yaml)
        partial(torch.optim.AdamW, lr=4e-3),
        partial(warmup_cosine, warmup_steps=5, min_lr_ratio=0.05),
        ema_momentum=0.05,
        ema_gamma=10,
    )
    recorder = LossRecorder()
    trainer = L.Trainer(
        max_epochs=6,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        callbacks=[recorder],
    )
    trainer.fit(module, datamodule=datamodule)
    losses = recorder.losses
    assert len(losses) >= 60
    assert np.mean(losses[-8:]) < 0.85 * np.mean(losses[:8])
    # Validation ran every epoch on finite losses (on 2 frames its trend is noise, so it is not asserted).
    assert len(recorder.val_losses) == 6 and np.isfinite(recorder.val_losses).all()
    assert set(BOX_KEYS) <= {k.removeprefix("val/") for k in trainer.callback_metrics}
    predictions = trainer.predict(module, datamodule=datamodule)
    first = predictions[0][0]
    assert first["boxes"].shape[1] == 4 and len(first["boxes"]) == len(first["scores"])
    meta = datamodule.dataset("test")[0]["meta"]
    assert (first["boxes"][:, 2] <= meta["width"] + 1e-3).all()


def smoke_overrides(root: Path, tmp_path: Path, **extra: str) -> list[str]:
    values = {
        "data": "synloc",
        "data.root": str(root),
        "data.splits": "[train,val,test]",
        "data.scale": "1.0",
        "paths.cache_dir": str(tmp_path / "cache"),
        "grid.slice_size": "96",
        "detector.input_size": "96",
        "detector.epochs": "1",
        "detector.batch_size": "8",
        "detector.net.widen_factor": "0.125",
        "detector.data.num_workers": "0",
        "detector.data.val_batch_size": "16",
        "trainer.accelerator": "cpu",
        "+trainer.enable_progress_bar": "false",
        "trainer.enable_model_summary": "false",
    }
    values.update(extra)
    return [f"{k}={v}" for k, v in values.items()]


def test_train_stage_resumes_after_an_interruption(fake_root, tmp_path, monkeypatch):
    from synloc_exp.orchestration.models import evaluate_model, train_model

    out_dir = tmp_path / "run"
    cfg = compose(smoke_overrides(fake_root, tmp_path, **{"detector.epochs": "2"}))
    original = DetectorModule.training_step

    def interrupted(self, batch, batch_idx):
        if self.current_epoch == 1 and batch_idx == 1:
            raise RuntimeError("simulated interruption")
        return original(self, batch, batch_idx)

    monkeypatch.setattr(DetectorModule, "training_step", interrupted)
    with pytest.raises(RuntimeError, match="simulated interruption"):
        train_model(cfg, "detector", out_dir, tracker=None)
    last = out_dir / "checkpoints" / "last.ckpt"
    assert last.is_file()
    # A crash inside a step is not a state to resume from: last.ckpt is the end of the first epoch.
    saved = torch.load(last, map_location="cpu", weights_only=False)
    assert saved["loops"]["fit_loop"]["epoch_progress"]["current"]["processed"] == 1
    steps_per_epoch = saved["global_step"]
    assert steps_per_epoch > 1
    monkeypatch.undo()

    calls = []

    def counted(self, batch, batch_idx):
        calls.append(batch_idx)
        return original(self, batch, batch_idx)

    monkeypatch.setattr(DetectorModule, "training_step", counted)
    checkpoint = train_model(cfg, "detector", out_dir, tracker=None)
    state = torch.load(out_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    # The rerun trained the second epoch only (a fresh start would have trained two).
    assert state["global_step"] == 2 * steps_per_epoch
    assert len(calls) == steps_per_epoch
    assert checkpoint.is_file()

    net = load_detector(checkpoint)
    ((boxes, scores),) = detect(net, [np.zeros((80, 120, 3), np.uint8)], input_size=96, score_threshold=0.0)
    assert boxes.shape[1] == 4 and len(boxes) == len(scores)
    metrics = evaluate_model(cfg, "detector", checkpoint, "test", "full")
    assert set(metrics) == {f"test/full/{k}" for k in BOX_KEYS} | {"test/full/loss"}


@pytest.mark.parametrize("name", sorted(p.stem for p in CONF.glob("*.yaml")))
def test_detector_configs_compose_and_build(name):
    from hydra.utils import instantiate

    from synloc_exp.models.yolo26 import INSTALL_COMMAND, ultralytics_available

    if name.startswith("yolo26_") and not ultralytics_available():
        pytest.skip(f"{name} needs the optional [yolo26] extra: {INSTALL_COMMAND}")
    cfg = compose([f"detector={name}"])
    detector = cfg.detector
    assert detector.train_domain in ("full", "sahi_crops") and detector.input_size % 32 == 0
    assert detector.trainer.max_epochs == detector.epochs
    net = instantiate(detector.net)
    module = instantiate(detector.module, net=net, _convert_="all")
    assert isinstance(module, DetectorModule)
    assert detector.init_checkpoint is None
    if name.startswith("rtmdet_"):  # mmdet's sizes, with the paper's recipe
        assert net.config == RTMDet.from_preset(name.removeprefix("rtmdet_")).config
        assert detector.epochs == 20 and detector.input_size == 1280
    if name == "rtmdet_m":
        assert 24.5e6 < net.num_parameters() < 24.8e6  # the paper's YOLO26-L class (24.8M fused)


def test_detector_starts_from_init_checkpoint(tmp_path):
    """``detector.init_checkpoint`` (a local mmdet RTMDet checkpoint) fills the network before training."""
    from hydra.utils import instantiate

    from synloc_exp.orchestration.models import build_module

    source = randomized(instantiate(compose([]).detector.net, num_classes=80))
    path = save_as_mmdet(tmp_path / "rtmdet_coco.pth", source)
    module = build_module(compose([f"detector.init_checkpoint={path}"]), "detector")
    for key, value in module.net.state_dict().items():
        expected = source.state_dict()[key]
        assert torch.equal(value, expected[:1] if key.startswith("head.cls_preds.") else expected), key


def test_train_detector_model_depends_on_the_seed_alone(fake_root, tmp_path, assert_seeded_by_config):
    """What ran before in the process (an earlier stage drawing random numbers) does not change the model."""
    from synloc_exp.orchestration.models import train_model

    def trained(name: str, seed: int) -> dict[str, torch.Tensor]:
        cfg = compose([*smoke_overrides(fake_root, tmp_path), f"seed={seed}"])
        checkpoint = train_model(cfg, "detector", tmp_path / name, tracker=None)
        return torch.load(checkpoint, map_location="cpu", weights_only=False)["state_dict"]

    assert_seeded_by_config(trained)
