"""The GPU settings of issue 25 on a machine without one: loader workers from the CPU count, the mixed precision
the GPU supports, pinned batches on CUDA only, autocast inference on CUDA only, and the stage keys each reaches
(or not). The CUDA side is reached by patching torch's device checks; every CPU result must stay the same bits.
"""

from __future__ import annotations

import contextlib
import os
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from lightning.pytorch.accelerators import CPUAccelerator, CUDAAccelerator

from synloc_exp.boxes import letterbox
from synloc_exp.inference import detector as detector_inference
from synloc_exp.inference import pose as pose_inference
from synloc_exp.inference.detector import autocast_dtype, detect, inference_autocast
from synloc_exp.inference.pose import estimate
from synloc_exp.models.detection import boxes_to_image, postprocess
from synloc_exp.models.rtmdet import RTMDet
from synloc_exp.models.rtmpose import RTMPose
from synloc_exp.orchestration.config import compose, mixed_precision
from synloc_exp.orchestration.specs import NOT_RESULT, detect_spec, localize_spec, model_spec
from synloc_exp.orchestration.stages import StageResult, stage_key
from synloc_exp.orchestration.validation import config_problems
from synloc_exp.training.detector.data import DetectorDataModule
from synloc_exp.training.pose import data as pose_data
from synloc_exp.training.sampling import loader_workers, pins_memory, train_loader


def _cores(monkeypatch, n: int) -> None:
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(n)), raising=False)


def _gpu(monkeypatch, bf16: bool | None) -> None:
    """A machine with a GPU that has bfloat16 (True) or not (False), or without one (None)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: bf16 is not None)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: bool(bf16))


# -- loader workers -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cores, workers", [(1, 0), (2, 1), (8, 7), (15, 14), (16, 14), (64, 14)])
def test_loader_workers_leave_one_core_and_are_capped(monkeypatch, cores, workers):
    _cores(monkeypatch, cores)
    assert loader_workers() == workers


def test_paper_scale_takes_its_workers_from_the_machine(monkeypatch):
    cfg = compose(["scale=paper"])
    for cores in (4, 32):
        _cores(monkeypatch, cores)
        expected = loader_workers()
        assert cfg.pipeline.num_workers == cfg.detector.data.num_workers == cfg.pose.data.num_workers == expected
    assert cfg.pipeline.autocast is True


def test_the_demo_keeps_its_own_settings():
    """Its models train and infer on two threads with one loader worker, whatever the machine's cores, by design
    (conf/detector/default.yaml, conf/pose/default.yaml); the paper scale leaves the threads to torch."""
    cfg = compose([])
    assert (cfg.pipeline.num_workers, cfg.detector.data.num_workers, cfg.pose.data.num_workers) == (1, 1, 1)
    assert (cfg.detector.num_threads, cfg.pose.num_threads) == (2, 2)
    paper = compose(["scale=paper"])
    assert (paper.detector.num_threads, paper.pose.num_threads) == (None, None)
    assert cfg.trainer.precision == "32-true" and cfg.pipeline.autocast is False


# -- precision ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bf16, precision, dtype",
    [(True, "bf16-mixed", torch.bfloat16), (False, "16-mixed", torch.float16), (None, "16-mixed", torch.float16)],
)
def test_gpu_trainers_take_the_precision_the_gpu_supports(monkeypatch, bf16, precision, dtype):
    _gpu(monkeypatch, bf16)
    assert mixed_precision() == precision and autocast_dtype() == dtype
    for trainer in ("gpu", "ddp", "ddp_multinode"):
        cfg = compose([f"trainer={trainer}"])
        assert cfg.trainer.precision == precision
        assert not [line for line in config_problems(cfg) if "trainer.precision" in line]


@pytest.mark.parametrize("trainer", ["default", "cpu", "ddp_cpu"])
def test_cpu_trainers_keep_full_precision(monkeypatch, trainer):
    _gpu(monkeypatch, True)
    assert compose([f"trainer={trainer}"]).trainer.precision == "32-true"


# -- pinned memory --------------------------------------------------------------------------------------------


def _trainer(accelerator) -> SimpleNamespace:
    return SimpleNamespace(accelerator=accelerator, world_size=1, global_rank=0, training=False)


@pytest.mark.parametrize("accelerator, pinned", [(CUDAAccelerator(), True), (CPUAccelerator(), False), (None, False)])
def test_loaders_pin_their_batches_on_cuda_only(monkeypatch, tmp_path, accelerator, pinned):
    trainer = None if accelerator is None else _trainer(accelerator)
    assert pins_memory(trainer) is pinned
    assert train_loader(list(range(8)), 2, seed=0).pin_memory is False

    detector = DetectorDataModule(tmp_path, tmp_path)
    detector.datasets = {stage: list(range(8)) for stage in ("train", "val", "test")}
    monkeypatch.setattr(pose_data, "PoseCropDataset", lambda cache, augment=None: list(range(8)))
    pose = pose_data.PoseDataModule(tmp_path, tmp_path)
    pose.caches = {"train": None, "val": None, "test": None}
    for module in (detector, pose):
        module.trainer = trainer
        loaders = (module.train_dataloader(), module.val_dataloader(), module.test_dataloader())
        assert [loader.pin_memory for loader in loaders] == [pinned] * 3


# -- what reaches the stage keys ------------------------------------------------------------------------------


class _Fingerprints(dict):
    def __missing__(self, split: str) -> str:
        return f"fingerprint-of-{split}"


def _keys(cfg) -> dict[str, str]:
    detector, detections = StageResult("train_detector", "d", None, {}), StageResult("detect", "t", None, {})
    pose = StageResult("train_pose", "p", None, {})
    return {
        "train_detector": stage_key(model_spec(cfg, "detector", _Fingerprints())),
        "train_pose": stage_key(model_spec(cfg, "pose", _Fingerprints())),
        "detect": stage_key(detect_spec(cfg, "test", "f", detector)),
        "localize": stage_key(localize_spec(cfg, "test", "f", detections, pose)),
    }


def test_the_worker_counts_are_in_no_stage_key(monkeypatch):
    assert "data.num_workers" in NOT_RESULT["model"] and "num_workers" in NOT_RESULT["pipeline"]
    cfg = compose(["scale=paper"])
    _cores(monkeypatch, 4)
    few = _keys(cfg)
    _cores(monkeypatch, 32)
    assert _keys(cfg) == few


def test_the_key_holds_the_concrete_precision(monkeypatch):
    cfg = compose(["scale=paper"])
    keys = {}
    for bf16 in (True, False):
        _gpu(monkeypatch, bf16)
        assert model_spec(cfg, "pose", _Fingerprints())["trainer"]["precision"] == mixed_precision()
        keys[bf16] = _keys(cfg)
    for stage in ("train_detector", "train_pose"):
        assert keys[True][stage] != keys[False][stage]


def test_autocast_is_part_of_the_localize_key():
    assert "autocast" not in NOT_RESULT["pipeline"]
    on, off = _keys(compose(["scale=paper"])), _keys(compose(["scale=paper", "pipeline.autocast=false"]))
    assert on["localize"] != off["localize"]
    assert compose(["pipeline.autocast=1"]).pipeline.autocast == 1
    assert [line for line in config_problems(compose(["pipeline.autocast=1"])) if "pipeline.autocast" in line]


# -- inference ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def nets():
    torch.manual_seed(0)
    detector = RTMDet(0.167, 0.125, num_classes=1).eval()
    pose = RTMPose(input_size=(64, 96), feature_stride=16).eval()
    with torch.no_grad():  # random BatchNorm statistics, so that the outputs depend on every layer
        for module in (*detector.modules(), *pose.modules()):
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.uniform_(-0.5, 0.5)
                module.running_var.uniform_(0.5, 2.0)
    return detector, pose


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for h, w in ((120, 160), (96, 200))]
    boxes = [np.array([[10.0, 12.0, 40.0, 90.0], [60.0, 5.0, 100.0, 110.0]]), np.array([[30.0, 20.0, 70.0, 95.0]])]
    return images, boxes


def _no_autocast(*args, **kwargs):
    raise AssertionError("autocast requested on the CPU")


def test_cpu_inference_is_the_float32_computation_bit_for_bit(monkeypatch, nets, frames):
    """No autocast on the CPU whatever is asked, and the same bits as the plain float32 forward passes."""
    detector, pose = nets
    images, boxes = frames
    monkeypatch.setattr(torch, "autocast", _no_autocast)
    assert isinstance(inference_autocast("cpu"), contextlib.nullcontext)

    found = detect(detector, images, 64, batch_size=1, autocast=True)
    with torch.inference_mode():
        for (got_boxes, got_scores), image in zip(found, images, strict=True):
            batch, scale = letterbox(image, 64)
            output = detector(torch.from_numpy(batch[None]).permute(0, 3, 1, 2))
            ((ref_boxes, ref_scores, _),) = postprocess(output.cls_logits, output.boxes, 0.001, 0.65, 300)
            ref_boxes = boxes_to_image(ref_boxes, scale, image.shape[1], image.shape[0])
            np.testing.assert_array_equal(got_boxes, ref_boxes.numpy().astype(np.float32))
            np.testing.assert_array_equal(got_scores, ref_scores.numpy().astype(np.float32))

    # The forward pass the pose network had before channels_last (NCHW throughout on the CPU).
    crops = torch.rand(3, 3, 96, 64) * 255
    with torch.no_grad():
        before = pose.head(pose.backbone((crops - pose.mean) / pose.std)[-1])
        for got, ref in zip(pose(crops), before, strict=True):
            assert torch.equal(got, ref)
    on, off = estimate(pose, images, boxes, autocast=True), estimate(pose, images, boxes, autocast=False)
    for a, b in zip(on, off, strict=True):
        for key in ("keypoints", "scores", "probabilities"):
            np.testing.assert_array_equal(a[key], b[key])


@pytest.mark.parametrize("bf16, dtype", [(True, torch.bfloat16), (False, torch.float16)])
def test_cuda_inference_runs_under_autocast_and_decodes_float32(monkeypatch, nets, frames, bf16, dtype):
    """With the device check saying CUDA, both networks run inside ``torch.autocast("cuda", dtype)``, here
    stood in for by the CPU's bfloat16 autocast so that the outputs really are half precision, and decoding
    gets float32."""
    detector, pose = nets
    images, boxes = frames
    _gpu(monkeypatch, bf16)
    monkeypatch.setattr(detector_inference, "on_cuda", lambda device: True)
    requested, decoded = [], []
    real_autocast = torch.autocast

    def fake_autocast(device_type, dtype=None, **kwargs):
        requested.append((device_type, dtype))
        return real_autocast("cpu", dtype=torch.bfloat16)

    def recording(fn):
        def wrapped(*args, **kwargs):
            tensors = [t for a in args for t in (a if isinstance(a, tuple) else (a,)) if isinstance(t, torch.Tensor)]
            decoded.extend(t.dtype for t in tensors)
            return fn(*args, **kwargs)

        return wrapped

    monkeypatch.setattr(torch, "autocast", fake_autocast)
    monkeypatch.setattr(detector_inference, "postprocess", recording(postprocess))
    monkeypatch.setattr(pose_inference, "flip_average", recording(pose_inference.flip_average))

    with inference_autocast("cuda"), torch.no_grad():  # the stand-in computes in half precision
        assert {t.dtype for t in pose(torch.rand(1, 3, 96, 64))} == {torch.bfloat16}
    requested.clear()
    detect(detector, images, 64, batch_size=2, autocast=True)
    estimate(pose, images, boxes, autocast=True)
    assert requested == [("cuda", dtype)] * 2
    assert decoded and set(decoded) == {torch.float32}

    requested.clear()
    detect(detector, images, 64, autocast=False)
    estimate(pose, images, boxes, autocast=False)
    assert requested == []


def test_the_localizer_passes_the_setting_on(monkeypatch):
    from synloc_exp.orchestration.models import build_localizer

    assert build_localizer(compose(["pipeline.autocast=true"])).autocast is True
    assert build_localizer(compose([])).autocast is False
