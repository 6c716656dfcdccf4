"""YOLO26 at length (``extras`` and ``slow``: ``make test-extras`` with ``-m 'extras and slow'``, or ``pytest -m
slow``): every size has ultralytics' own parameter count; ``scale=paper detector=yolo26_l`` is the paper's
detector; a smoke training on SAHI crops, interrupted and resumed, ends with the weights of an uninterrupted one
and serves the localizer; ``+experiment=A1 scale=smoke detector=yolo26_n`` through the CLI lands in MLflow."""

from __future__ import annotations

import copy
import json
import re
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from mlflow.tracking import MlflowClient

from conftest import run_in_workspace
from synloc_exp.evaluation import BOX_KEYS
from synloc_exp.models.yolo26 import SCALES
from synloc_exp.orchestration.config import compose
from test_detector import make_fake_dataset  # tests/ is on sys.path under pytest
from test_resume import assert_same_training, checkpoint
from test_yolo26 import needs_extra

pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_torch_thread")]

# Parameters with COCO's 80 classes, fused (BatchNorm folded, the unused head dropped), in millions, as ultralytics
# 8.4.190 reports them (docs: /work/shared/reference/upstream-equivalence.md, README).
FUSED_M = {"n": 2.41, "s": 9.50, "m": 20.41, "l": 24.81, "x": 55.73}
YOLO26_TARGET = "synloc_exp.models.yolo26.YOLO26"


def parameters(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def yaml_summary(scale: str) -> int:
    """The parameter count ultralytics' yolo26.yaml states for ``scale`` (80 classes, unfused)."""
    from synloc_exp.models.yolo26 import model_yaml

    text = model_yaml(scale).with_name("yolo26.yaml").read_text()
    return int(
        re.search(rf"^\s+{scale}: \[.*summary: [\d,]+ layers, ([\d,]+) parameters", text, re.M)[1].replace(",", "")
    )


@needs_extra
@pytest.mark.parametrize("scale", SCALES)
def test_every_size_has_ultralytics_own_parameter_count(scale):
    from synloc_exp.models.yolo26 import YOLO26, import_ultralytics, model_yaml

    import_ultralytics()  # offline, before ultralytics is imported below
    from ultralytics.nn.tasks import DetectionModel, yaml_model_load

    ours = YOLO26(scale, num_classes=80)
    theirs = DetectionModel(yaml_model_load(model_yaml(scale)), nc=80, verbose=False)
    assert ours.num_parameters() == parameters(theirs) == yaml_summary(scale)
    fused = parameters(copy.deepcopy(ours.model).fuse(verbose=False))
    assert fused == parameters(theirs.fuse(verbose=False))
    assert round(fused / 1e6, 2) == FUSED_M[scale]


@needs_extra
def test_scale_paper_detector_yolo26_l_builds_the_papers_24_8m_detector():
    from synloc_exp.orchestration.models import build_module

    cfg = compose(["scale=paper", "detector=yolo26_l", "+experiment=A1", "detector.init_checkpoint=null"])
    assert (cfg.detector.input_size, cfg.detector.epochs, cfg.grid.slice_size) == (1280, 20, 1280)
    module = build_module(cfg, "detector")
    assert module.net.scale == "l" and module.net.num_classes == 1
    coco = instantiate(cfg.detector.net, num_classes=80)
    assert round(parameters(copy.deepcopy(coco.model).fuse(verbose=False)) / 1e6, 2) == 24.81


EPOCHS = 2


@pytest.fixture(scope="module")
def fake_root(tmp_path_factory) -> Path:
    return make_fake_dataset(tmp_path_factory.mktemp("yolo26_data"), {"train": 4, "val": 2, "test": 2}, people=8)


def smoke(root: Path, tmp: Path) -> list[str]:
    """``scale=smoke`` with YOLO26-n on SAHI crops of the fake frames (480x270, like the smoke scale's), EPOCHS
    epochs validated at the last."""
    return [
        "scale=smoke",
        "detector=yolo26_n",
        "data=synloc",
        f"data.root={root}",
        "data.splits=[train,val,test]",
        "data.scale=1.0",
        f"paths.cache_dir={tmp / 'cache'}",
        "detector.train_domain=sahi_crops",
        f"detector.epochs={EPOCHS}",
        f"detector.trainer.check_val_every_n_epoch={EPOCHS}",
        "trainer.accelerator=cpu",
        "+trainer.enable_progress_bar=false",
        "trainer.enable_model_summary=false",
    ]


@needs_extra
def test_smoke_training_on_sahi_crops_resumes_to_the_uninterrupted_weights(fake_root, tmp_path):
    from synloc_exp.inference.detector import detect, load_detector
    from synloc_exp.models.yolo26 import YOLO26
    from synloc_exp.orchestration.models import evaluate_model, train_model
    from synloc_exp.training.detector.module import DetectorModule

    overrides = smoke(fake_root, tmp_path)
    reference = tmp_path / "uninterrupted"
    returned = train_model(compose(overrides), "detector", reference, None)
    state = checkpoint(reference / "checkpoints" / "last.ckpt")
    assert state["detector_net"]["network"] == "yolo26" and state["global_step"] > 2 * EPOCHS

    original, steps = DetectorModule.training_step, []

    def signalled(self, batch, batch_idx):
        if (self.current_epoch, batch_idx) == (1, 1) and not steps:
            steps.append(self.global_step)
            signal.raise_signal(signal.SIGTERM)
        return original(self, batch, batch_idx)

    out_dir = tmp_path / "interrupted"
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(DetectorModule, "training_step", signalled)
        with pytest.raises(SystemExit):
            train_model(compose(overrides), "detector", out_dir, None)
    last = out_dir / "checkpoints" / "last.ckpt"
    assert checkpoint(last)["global_step"] == steps[0] + 1  # stopped inside the last epoch, at the batch's end
    resumed = train_model(compose(overrides), "detector", out_dir, None)
    assert_same_training(last, reference / "checkpoints" / "last.ckpt")
    assert_same_training(resumed, returned)

    net = load_detector(returned)
    assert isinstance(net, YOLO26) and net.scale == "n"
    ((boxes, scores),) = detect(net, [np.zeros((270, 480, 3), np.uint8)], input_size=160, score_threshold=0.0)
    assert boxes.shape[1] == 4 and len(boxes) == len(scores)
    metrics = evaluate_model(compose(overrides), "detector", returned, "test", "sahi_crops")
    assert set(metrics) == {f"test/sahi_crops/{k}" for k in BOX_KEYS} | {"test/sahi_crops/loss"}
    assert all(np.isfinite(v) for v in metrics.values())


@needs_extra
def test_experiment_a1_with_yolo26_n_through_the_cli_lands_in_mlflow(tmp_path):
    run_dir = tmp_path / "run"
    run_in_workspace(
        ["+experiment=A1", "scale=smoke", "detector=yolo26_n", f"hydra.run.dir={run_dir}"], tmp_path, timeout=1200
    )
    result = json.loads((run_dir / "result.json").read_text())
    assert result["experiment"] == "A1" and 0.0 <= result["metrics"]["test/map_locsim"] <= 1.0
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    experiment = client.get_experiment_by_name("synloc-exp")
    runs = client.search_runs([experiment.experiment_id], max_results=100)
    (run,) = [r for r in runs if r.data.tags.get("task") == "experiment"]
    assert run.info.status == "FINISHED" and run.data.params["detector.net._target_"] == YOLO26_TARGET
    for key in ("test/map_locsim", "test/map_locsim_tau5", "test/box_AP50", "val/score_threshold"):
        assert key in run.data.metrics, key
    trained = [r for r in runs if r.data.tags.get("stage") == "train_detector"]
    assert len(trained) == 1 and trained[0].info.status == "FINISHED"
    assert any(k.startswith("val/") for k in trained[0].data.metrics)
