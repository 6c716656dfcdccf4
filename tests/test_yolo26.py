"""YOLO26 (``detector=yolo26_*``, the optional ``[yolo26]`` extra): without the extra, validation and building
name it (default suite); the configs compose to the paper's recipe; with the extra (marked ``extras``), the
network decodes as ultralytics' head does, trains with ultralytics' own E2E loss, starts from an ultralytics
checkpoint keeping the person row, and nothing opens a network connection. Slower checks (every size's
parameters, training, resume, the CLI): ``test_yolo26_slow.py``."""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf

from synloc_exp.models.yolo26 import INSTALL_COMMAND, SCALES, ultralytics_available
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.paths import config_dir
from synloc_exp.orchestration.specs import model_spec
from synloc_exp.orchestration.validation import ConfigError, validate_config
from synloc_exp.orchestration.weights import PUBLISHED

SIZES = [f"yolo26_{s}" for s in SCALES]

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def needs_extra(test):
    """A test that needs ultralytics: marked ``extras``, skipped with the install command without it."""
    skip = pytest.mark.skipif(not ultralytics_available(), reason=f"needs the [yolo26] extra: {INSTALL_COMMAND}")
    return pytest.mark.extras(skip(test))


@pytest.fixture
def without_ultralytics(monkeypatch):
    """ultralytics made unimportable, as in the default install."""
    monkeypatch.setitem(sys.modules, "ultralytics", None)


def _assert_names_the_extra(message: str) -> None:
    assert "[yolo26]" in message and INSTALL_COMMAND in message and "AGPL-3.0" in message, message


# ---- without the extra (default suite) --------------------------------------------------------------------
@pytest.mark.parametrize(
    "overrides",
    [["+experiment=A1", "detector=yolo26_n"], ["task=train_detector", "detector=yolo26_l"]],
    ids=" ".join,
)
def test_without_the_extra_validation_names_it_before_any_work(overrides, without_ultralytics):
    with pytest.raises(ConfigError) as info:
        validate_config(compose(overrides))
    (line,) = [p for p in info.value.problems if "detector.net._target_" in p]
    _assert_names_the_extra(line)


def test_without_the_extra_a_task_that_builds_no_detector_validates(without_ultralytics):
    validate_config(compose(["task=inspect_data", "detector=yolo26_l"]))
    validate_config(compose(["+experiment=GT", "detector=yolo26_l"]))  # ground-truth boxes: no detector


def test_without_the_extra_building_names_it(without_ultralytics):
    from synloc_exp.models.yolo26 import YOLO26

    with pytest.raises(ImportError) as info:
        YOLO26("n")
    _assert_names_the_extra(str(info.value))
    with pytest.raises(Exception) as info:  # Hydra wraps it, keeping the message
        instantiate(compose(["detector=yolo26_n"]).detector.net)
    _assert_names_the_extra(str(info.value))


def _recipe(name: str, overrides=()) -> dict:
    node = OmegaConf.to_container(compose([f"detector={name}", *overrides]).detector, resolve=True)
    for key in ("name", "net", "published_weights", "init_checkpoint"):  # the network and its own weights
        node.pop(key)
    node["module"].pop("loss")
    return node


@pytest.mark.parametrize("name", SIZES)
def test_yolo26_configs_are_the_paper_recipe_with_ultralytics_network_and_loss(name):
    detector = compose([f"detector={name}"]).detector
    assert detector.name == name and detector.net.scale == name.removeprefix("yolo26_")
    assert detector.net._target_ == "synloc_exp.models.yolo26.YOLO26" and detector.net.branch == "one2many"
    assert detector.module.loss._target_ == "synloc_exp.training.detector.yolo26_loss.YOLO26Loss"
    assert detector.init_checkpoint is None
    # Everything but the network and the loss is the RTMDets' recipe (recipe/paper.yaml), at every scale.
    for overrides in ([], ["scale=smoke"], ["scale=paper"]):
        assert _recipe(name, overrides) == _recipe("rtmdet_tiny", overrides)


def test_scale_paper_with_yolo26_l_is_the_papers_detector_settings():
    cfg = compose(["scale=paper", "detector=yolo26_l", "+experiment=A1"])
    detector = cfg.detector
    assert detector.net.scale == "l" and detector.input_size == 1280 and detector.epochs == 20
    assert detector.trainer.max_epochs == 20 and detector.train_domain == "sahi_crops"
    assert cfg.grid.slice_size == 1280 and cfg.trainer.accelerator == "gpu"


def test_scale_paper_starts_a_yolo26_from_its_own_weights_and_refuses_an_mmdet_file(tmp_path):
    for weights in PUBLISHED.values():  # as task=fetch_weights leaves them
        (tmp_path / weights.file_name).touch()
    overrides = ["scale=paper", "detector=yolo26_l", "+experiment=A1", f"paths.weights_dir={tmp_path}"]
    cfg = compose(overrides)
    assert cfg.detector.init_checkpoint == str(tmp_path / "yolo26l.pt")
    try:
        validate_config(cfg)
        problems = []
    except ConfigError as err:  # without the extra, that line alone
        problems = err.problems
    assert not any("detector.init_checkpoint" in p for p in problems), problems
    rtmdet = tmp_path / PUBLISHED["rtmdet_m_coco"].file_name
    with pytest.raises(ConfigError) as info:
        validate_config(compose([*overrides, f"detector.init_checkpoint={rtmdet}"]))
    assert any("detector.init_checkpoint" in p and ".pt" in p for p in info.value.problems), info.value


def test_the_stage_key_of_a_yolo26_differs_from_rtmdets():
    fingerprints = {"train": "a", "val": "b"}
    keys = {name: json.dumps(model_spec(compose([f"detector={name}"]), "detector", fingerprints)) for name in SIZES}
    keys["default"] = json.dumps(model_spec(compose([]), "detector", fingerprints))
    assert len(set(keys.values())) == len(keys)


def test_every_yolo26_size_has_a_config():
    assert sorted(p.stem for p in (config_dir() / "detector").glob("yolo26_*.yaml")) == sorted(SIZES)


# ---- with the extra ---------------------------------------------------------------------------------------
def _batch(num_images: int = 2, height: int = 96, width: int = 128, seed: int = 0) -> dict:
    """Random pixels and three boxes per image (xyxy input pixels), in ``collate``'s form."""
    rng = np.random.default_rng(seed)
    images = torch.from_numpy(rng.integers(0, 256, (num_images, 3, height, width), dtype=np.uint8))
    xy = rng.uniform(0, [width * 0.6, height * 0.6], (num_images, 3, 2))
    wh = rng.uniform(8, [width * 0.4, height * 0.4], (num_images, 3, 2))
    boxes = torch.from_numpy(np.concatenate([xy, xy + wh], axis=-1)).float()
    mask = torch.ones(num_images, 3, dtype=torch.bool)
    mask[1, 2] = False  # padding, as collate leaves it
    return {
        "images": images,
        "gt_boxes": boxes,
        "gt_labels": torch.zeros(num_images, 3, dtype=torch.long),
        "gt_mask": mask,
    }


def randomized(model: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Random BatchNorm affines and running statistics, so that loaded weights differ from an initialization."""
    generator = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.weight.data.uniform_(0.5, 1.5, generator=generator)
            m.bias.data.uniform_(-0.2, 0.2, generator=generator)
            m.running_mean.uniform_(-0.1, 0.1, generator=generator)
            m.running_var.uniform_(0.5, 1.5, generator=generator)
    return model


def save_ultralytics_checkpoint(path: Path, scale: str = "n", num_classes: int = 80):
    """A checkpoint as ultralytics releases one (``{"model": half DetectionModel, "ema": None, ...}``); returns
    the float DetectionModel it holds."""
    from synloc_exp.models.yolo26 import YOLO26

    source = randomized(YOLO26(scale, num_classes=num_classes).model)
    saved = copy.deepcopy(source).half()
    saved.args = dict(vars(saved.args))
    torch.save({"model": saved, "ema": None, "train_args": saved.args, "version": "8.4.190", "epoch": -1}, path)
    return source


@needs_extra
def test_forward_decodes_as_ultralytics_head_does():
    from synloc_exp.models.yolo26 import YOLO26

    torch.manual_seed(0)
    net = YOLO26("n").eval()
    head = net.model.model[-1]
    with torch.no_grad():  # the one-to-one head starts as a copy of the other: make them differ
        for p in [*head.one2one_cv2.parameters(), *head.one2one_cv3.parameters()]:
            p.add_(0.05 * torch.randn_like(p))
    images = _batch()["images"]
    with torch.no_grad():
        out = net(images)
        decoded, raw = net.model(images.float() / 255)  # ultralytics' own decoding of the one-to-many head
    anchors = (96 // 8) * (128 // 8) + (96 // 16) * (128 // 16) + (96 // 32) * (128 // 32)
    assert out.cls_logits.shape == (2, anchors, 1) and out.boxes.shape == (2, anchors, 4)
    assert out.points.shape == (anchors, 2) and out.strides.shape == (anchors,)
    assert out.strides[0] == 8 and out.strides[-1] == 32 and torch.equal(out.points[0], torch.tensor([4.0, 4.0]))
    xywh = torch.cat([(out.boxes[..., :2] + out.boxes[..., 2:]) / 2, out.boxes[..., 2:] - out.boxes[..., :2]], -1)
    torch.testing.assert_close(xywh, decoded[:, :4].transpose(1, 2), rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(out.cls_logits.sigmoid(), decoded[:, 4:].transpose(1, 2))
    # The one-to-one (NMS-free) head, as ultralytics decodes it with end2end on.
    one2one = copy.deepcopy(net)
    one2one.branch = "one2one"
    net.model.end2end = True
    with torch.no_grad():
        expected = head._inference(raw["one2one"]).transpose(1, 2)
        got = one2one(images)
    torch.testing.assert_close(got.boxes, expected[..., :4], rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(got.cls_logits.sigmoid(), expected[..., 4:])
    assert not torch.allclose(got.cls_logits, out.cls_logits)
    with pytest.raises(ValueError, match="multiples of 32"):
        net(images[..., :100])


@needs_extra
def test_loss_is_ultralytics_e2e_loss_per_image_and_trains_both_heads():
    from synloc_exp.models.yolo26 import YOLO26
    from synloc_exp.training.detector.yolo26_loss import YOLO26Loss

    torch.manual_seed(0)
    net = YOLO26("n").train()
    criterion = YOLO26Loss()
    criterion.bind(net)
    batch = _batch()
    out = net(batch["images"])
    losses = criterion(out, batch["gt_boxes"], batch["gt_labels"], batch["gt_mask"])
    assert set(losses) == {"loss", "loss_box", "loss_cls", "loss_l1"} and torch.isfinite(losses["loss"])
    # ultralytics' own call: model.loss on normalised xywh targets gives the batch-size-scaled terms.
    image, slot = batch["gt_mask"].nonzero(as_tuple=True)
    boxes = batch["gt_boxes"][image, slot]
    xywh = torch.cat([(boxes[:, :2] + boxes[:, 2:]) / 2, boxes[:, 2:] - boxes[:, :2]], 1) / torch.tensor([128, 96] * 2)
    targets = {"img": batch["images"], "batch_idx": image.float(), "cls": torch.zeros(len(image), 1), "bboxes": xywh}
    terms, items = net.model.loss(targets, preds=out.head)
    assert terms.shape == (3,) and set(items) == {"box_loss", "cls_loss", "l1_loss"}
    torch.testing.assert_close(losses["loss"] * 2, terms.sum())
    losses["loss"].backward()
    head = net.model.model[-1]
    for name, module in (("backbone", net.model.model[0]), ("one2many", head.cv3), ("one2one", head.one2one_cv3)):
        grads = [p.grad for p in module.parameters()]
        assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads), name
    # The one-to-many weight: 0.8 in the first epoch, 0.1 in the last.
    criterion.set_epoch(0, 5)
    assert criterion.criterion(torch.device("cpu")).o2m == pytest.approx(0.8)
    criterion.set_epoch(4, 5)
    assert criterion.criterion(torch.device("cpu")).o2m == pytest.approx(0.1)
    assert criterion.criterion(torch.device("cpu")).o2o == pytest.approx(0.9)


@needs_extra
def test_init_checkpoint_loads_ultralytics_weights_keeping_the_person_row(tmp_path):
    from synloc_exp.models.yolo26 import YOLO26, load_ultralytics_weights
    from synloc_exp.orchestration.models import build_module

    def expected(source) -> dict[str, torch.Tensor]:  # the saved (half) tensors, in float32, under our keys
        return {f"model.{k}": v.half().float() if v.is_floating_point() else v for k, v in source.state_dict().items()}

    path = tmp_path / "yolo26s.pt"
    saved = expected(save_ultralytics_checkpoint(path, "s"))
    module = build_module(compose(["detector=yolo26_s", f"detector.init_checkpoint={path}"]), "detector")
    rows = {k for k in saved if "cv3." in k and k.rsplit(".", 2)[-2] == "2"}
    assert len(rows) == 2 * 2 * 3  # weight and bias of the last conv of 3 levels of both heads
    for key, value in module.net.state_dict().items():
        assert torch.equal(value, saved[key][:1] if key in rows else saved[key]), key
    assert torch.equal(module.ema.average.state_dict()[key], value)  # the EMA starts from the loaded weights
    # YOLO26-n's classification towers are 64 wide with one class, 80 with COCO's: they keep their init.
    path_n = tmp_path / "yolo26n.pt"
    saved = expected(save_ultralytics_checkpoint(path_n, "n"))
    net = YOLO26("n")
    before = copy.deepcopy(net.state_dict())
    load_ultralytics_weights(net, path_n)
    towers = ("model.model.23.cv3.", "model.model.23.one2one_cv3.")
    narrower = {k.rpartition(".")[0] for k, v in before.items() if k.startswith(towers) and saved[k].shape != v.shape}
    assert narrower  # whole layers, a conv's bias with its weight
    for key, value in net.state_dict().items():
        assert torch.equal(value, before[key] if key.rpartition(".")[0] in narrower else saved[key]), key
    with pytest.raises(ValueError, match="YOLO26-n checkpoint, the model is YOLO26-s"):
        load_ultralytics_weights(YOLO26("s"), path_n)
    torch.save({"state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not an ultralytics checkpoint"):
        load_ultralytics_weights(YOLO26("n"), tmp_path / "other.pt")
    with pytest.raises(FileNotFoundError, match="never downloaded"):
        load_ultralytics_weights(YOLO26("n"), tmp_path / "missing.pt")


# Builds, loads a checkpoint, trains a step and predicts with every socket call refused: ultralytics is first
# imported here, in a fresh process, with a home of its own.
GUARDED = r"""
import os, socket, sys, tempfile
from pathlib import Path

attempts = []

def refuse(*args, **kwargs):
    attempts.append(args[:2])
    raise OSError("network access refused by the test")

socket.socket.connect = socket.socket.connect_ex = refuse
socket.create_connection = socket.getaddrinfo = refuse

sys.path.insert(0, os.path.dirname(sys.argv[1]))
import numpy as np
import torch
from test_yolo26 import _batch, save_ultralytics_checkpoint
from synloc_exp.inference.detector import detect
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.models import build_module

torch.set_num_threads(1)
path = Path(sys.argv[2]) / "yolo26n.pt"
save_ultralytics_checkpoint(path)
module = build_module(compose(["detector=yolo26_n", f"detector.init_checkpoint={path}"]), "detector")
optimizer = torch.optim.AdamW(module.net.parameters(), lr=1e-3)
batch = _batch()
losses = module.loss(module.net.train()(batch["images"]), batch["gt_boxes"], batch["gt_labels"], batch["gt_mask"])
losses["loss"].backward()
optimizer.step()
module.ema.update(module.net)
((boxes, scores),) = detect(module, [np.zeros((90, 120, 3), np.uint8)], input_size=96, score_threshold=0.0)
assert boxes.shape[1] == 4 and len(boxes) == len(scores)
assert os.environ["YOLO_OFFLINE"] == "1"
assert Path(os.environ["YOLO_CONFIG_DIR"]).is_relative_to(tempfile.gettempdir()), os.environ["YOLO_CONFIG_DIR"]
print("attempts", attempts)
"""


@needs_extra
def test_no_network_connection_while_building_loading_training_and_predicting(tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("YOLO_")}
    env.update(HOME=str(home), XDG_CONFIG_HOME=str(home / ".config"))
    done = subprocess.run(
        [sys.executable, "-c", GUARDED, __file__, str(tmp_path)], capture_output=True, text=True, env=env, timeout=300
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    assert "attempts []" in done.stdout, done.stdout[-2000:]
    assert not (home / ".config" / "Ultralytics").exists()  # the settings went to a temporary folder
