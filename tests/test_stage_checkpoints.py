"""A training stage keeps what inference reads: one weights-only export of the weights it serves (the EMA),
loadable by the pipeline's loaders and by ``evaluate_model``; its resume checkpoints live only while it is
unfinished. An interrupted stage still resumes from ``last.ckpt`` to the weights of an uninterrupted one, and a
stage whose manifest or records are damaged reuses an export that loads, while a damaged export trains again."""

from __future__ import annotations

import shutil
import signal
from pathlib import Path

import pytest
import torch

from synloc_exp.inference.checkpoints import EMA_PREFIX, NET_PREFIX, read_network
from synloc_exp.inference.detector import load_detector
from synloc_exp.inference.pose import load_pose_net
from synloc_exp.orchestration import experiment
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.experiment import EXPORT, model_stage
from synloc_exp.orchestration.models import evaluate_model
from synloc_exp.orchestration.stages import MANIFEST, StageCache
from synloc_exp.orchestration.tracking import NullTracker
from synloc_exp.training import trainer as trainer_module
from synloc_exp.training.detector.module import DetectorModule
from synloc_exp.training.pose.module import PoseModule
from synloc_exp.training.trainer import CHECKPOINT_DIR, HORIZON, OUTCOME
from test_detector import make_fake_dataset  # tests/ is on sys.path under pytest
from test_pose_data import make_fake_root
from test_resume import overrides as resume_overrides

pytestmark = pytest.mark.usefixtures("one_torch_thread")

FINGERPRINTS = {"train": "fingerprint-train", "val": "fingerprint-val", "test": "fingerprint-test"}
MODULES = {"detector": DetectorModule, "pose": PoseModule}
LOADERS = {"detector": load_detector, "pose": load_pose_net}
CONFIG_KEYS = {"detector": "detector_net", "pose": "net_config"}


def _cfg(model: str, root: Path, tmp: Path):
    # test_resume's smoke stages: 3 epochs validated at epoch 2, so best.ckpt and last.ckpt differ.
    return compose([*resume_overrides(model, root, tmp), f"paths.output_dir={tmp / 'run'}"])


def _stage(cfg, model: str, cache_root: Path):
    return model_stage(cfg, model, StageCache(cache_root), NullTracker(), FINGERPRINTS)


def _state(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=False)["state_dict"]


def _equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One finished stage per model, trained once: ``model -> (cfg, cache root, result, copy of the checkpoint
    it exported)``."""
    stages = {}

    def get(model: str):
        if model not in stages:
            tmp = tmp_path_factory.mktemp(f"stage_checkpoints_{model}")
            if model == "pose":
                root = make_fake_root(tmp / "data")
            else:
                root = make_fake_dataset(tmp / "data", {"train": 4, "val": 2, "test": 2}, people=8)
            cfg = _cfg(model, root, tmp)
            exported = tmp / "exported.ckpt"
            export = experiment.export_weights

            def spy(checkpoint, out, training=None):
                shutil.copyfile(checkpoint, exported)
                return export(checkpoint, out, training)

            with pytest.MonkeyPatch.context() as patch:
                patch.setattr(experiment, "export_weights", spy)
                result = _stage(cfg, model, tmp / "stages")
            stages[model] = cfg, tmp / "stages", result, exported
        return stages[model]

    return get


@pytest.mark.parametrize("model", ["detector", "pose"])
def test_a_finished_stage_keeps_one_weights_only_export_of_its_ema(model, built):
    cfg, _, result, exported = built(model)
    assert result["checkpoint"].name == EXPORT
    assert not (result.dir / CHECKPOINT_DIR).exists(), "the resume checkpoints outlived the finished stage"
    kept = sorted(p.name for p in result.dir.iterdir())
    assert kept == sorted([EXPORT, OUTCOME, "run.json", "spec.json", MANIFEST])

    source = _state(exported)
    ema = {k.removeprefix(EMA_PREFIX): v for k, v in source.items() if k.startswith(EMA_PREFIX)}
    assert ema, "the smoke module keeps an EMA"
    # The pipeline's loader rebuilds the network with exactly the EMA weights.
    assert _equal(LOADERS[model](result["checkpoint"]).state_dict(), ema)
    config, weights = read_network(result["checkpoint"], CONFIG_KEYS[model], model, weights_only=False)
    assert _equal(weights, ema)
    # The trained (non-averaged) weights are not in it: asking for them is an error, not a silent EMA.
    with pytest.raises(ValueError, match="EMA weights only"):
        read_network(result["checkpoint"], CONFIG_KEYS[model], model, use_ema=False, weights_only=False)
    # No optimizer state and one copy of the weights: the network's entries are the EMA's tensors.
    export = torch.load(result["checkpoint"], map_location="cpu", weights_only=False)
    assert "optimizer_states" not in export and "loops" not in export
    assert result["checkpoint"].stat().st_size < 0.4 * exported.stat().st_size
    net = {k.removeprefix(NET_PREFIX): v for k, v in export["state_dict"].items() if k.startswith(NET_PREFIX)}
    assert _equal(net, ema)
    assert export["training"]["stop_reason"] == HORIZON and result.metrics[f"{model}/stopped_epoch"] == 3


def test_the_export_evaluates_as_the_checkpoint_it_came_from(built):
    cfg, _, result, exported = built("pose")
    assert evaluate_model(cfg, "pose", result["checkpoint"], "val") == evaluate_model(cfg, "pose", exported, "val")


def test_an_interrupted_stage_keeps_its_resume_checkpoint_and_resumes_to_the_same_export(built, tmp_path):
    cfg, _, finished, _ = built("pose")
    original = PoseModule.training_step
    calls = []

    def signalled(self, batch, batch_idx):
        if (self.current_epoch, batch_idx) == (1, 1) and not calls:
            calls.append(batch_idx)
            signal.raise_signal(signal.SIGINT)
        return original(self, batch, batch_idx)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(PoseModule, "training_step", signalled)
        with pytest.raises(SystemExit):
            _stage(cfg, "pose", tmp_path / "stages")
    folder = tmp_path / "stages" / finished.dir.relative_to(finished.dir.parents[1])
    assert (folder / CHECKPOINT_DIR / "last.ckpt").is_file()
    assert not (folder / MANIFEST).exists() and not (folder / EXPORT).exists()

    resumed = _stage(cfg, "pose", tmp_path / "stages")
    assert not resumed.cached and not (folder / CHECKPOINT_DIR).exists()
    assert _equal(_state(resumed["checkpoint"]), _state(finished["checkpoint"]))


def _copy(cache_root: Path, result, tmp_path: Path) -> tuple[Path, Path]:
    copy_root = tmp_path / "stages"
    shutil.copytree(cache_root, copy_root)
    return copy_root, copy_root / result.dir.relative_to(cache_root)


def _damage(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if len(data) > 64 else b"\x00garbage")


@pytest.mark.parametrize("damaged", [MANIFEST, "run.json", OUTCOME])
def test_a_damaged_record_beside_an_intact_export_trains_nothing(built, damaged, tmp_path, monkeypatch):
    cfg, cache_root, original, _ = built("pose")
    copy_root, folder = _copy(cache_root, original, tmp_path)
    _damage(folder / damaged)
    monkeypatch.setattr(trainer_module.L.Trainer, "fit", lambda *a, **k: pytest.fail("the stage was trained again"))
    rebuilt = _stage(cfg, "pose", copy_root)
    assert not rebuilt.cached
    assert _equal(_state(rebuilt["checkpoint"]), _state(original["checkpoint"]))
    assert _stage(cfg, "pose", copy_root).cached


def test_a_damaged_export_is_trained_again_to_the_same_weights(built, tmp_path, monkeypatch):
    cfg, cache_root, original, _ = built("pose")
    copy_root, folder = _copy(cache_root, original, tmp_path)
    _damage(folder / EXPORT)
    fits = []
    fit = trainer_module.L.Trainer.fit
    monkeypatch.setattr(trainer_module.L.Trainer, "fit", lambda self, *a, **k: (fits.append(k), fit(self, *a, **k)))
    rebuilt = _stage(cfg, "pose", copy_root)
    assert len(fits) == 1 and fits[0].get("ckpt_path") is None  # nothing left to resume from
    assert _equal(_state(rebuilt["checkpoint"]), _state(original["checkpoint"]))
    assert not (folder / CHECKPOINT_DIR).exists()


def test_checkpoints_left_beside_a_finished_stage_are_deleted_by_the_next_run(built, tmp_path, monkeypatch):
    """What a process killed between the manifest and the deletion leaves behind."""
    cfg, cache_root, original, exported = built("pose")
    copy_root, folder = _copy(cache_root, original, tmp_path)
    (folder / CHECKPOINT_DIR).mkdir()
    shutil.copyfile(exported, folder / CHECKPOINT_DIR / "last.ckpt")
    again = _stage(cfg, "pose", copy_root)
    assert again.cached and not (folder / CHECKPOINT_DIR).exists()
    # Never while the stage is unfinished: without a valid manifest they stay.
    (folder / CHECKPOINT_DIR).mkdir()
    shutil.copyfile(exported, folder / CHECKPOINT_DIR / "last.ckpt")
    _damage(folder / MANIFEST)
    experiment.discard_resume_checkpoints(StageCache(copy_root), "train_pose", _spec(cfg))
    assert (folder / CHECKPOINT_DIR / "last.ckpt").is_file()


def _spec(cfg) -> dict:
    return experiment.model_spec(cfg, "pose", FINGERPRINTS)
