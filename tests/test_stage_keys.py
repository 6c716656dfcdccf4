"""A stage's key is everything it reads, resolved, minus a short documented list of settings that cannot
change its result: every leaf of the composed config is mutated in turn, and each stage's key must change
exactly when the stage reads that leaf and the leaf is not on the list.

The expectations below are written from what each stage does, independently of ``specs.NOT_RESULT``."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
from hydra.errors import InstantiationException
from omegaconf import OmegaConf

from synloc_exp.data.synthetic import dataset_root
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.models import build_datamodule
from synloc_exp.orchestration.specs import detect_spec, localize_spec, model_spec
from synloc_exp.orchestration.stages import StageResult, stage_key
from synloc_exp.training.detector import window_cache
from synloc_exp.training.pose import data as pose_data
from synloc_exp.training.trainer import trainer_config


class _Fingerprints(dict):
    """Every split's fingerprint (a split renamed by a mutation has its own)."""

    def __missing__(self, split: str) -> str:
        return f"fingerprint-of-{split}"


FINGERPRINTS = _Fingerprints()
DETECTOR = StageResult("train_detector", "detector-key", None, {})
POSE = StageResult("train_pose", "pose-key", None, {})
DETECTIONS = StageResult("detect", "detections-key", None, {})


def _detector_crops(cfg) -> str:
    """The key of the detector's window cache of a split, from the data module the config builds."""
    dm = build_datamodule(cfg, "detector", Path("/nonexistent"))
    return window_cache.cache_key("f", dm.cache_settings)


def _pose_crops(cfg) -> str:
    dm = build_datamodule(cfg, "pose", Path("/nonexistent"))
    return pose_data.cache_key("f", dm.settings, dm.scale)


STAGES = {
    "data": lambda cfg: dataset_root(OmegaConf.to_container(cfg.data, resolve=True)).name,
    "detector_crops": _detector_crops,
    "pose_crops": _pose_crops,
    "train_detector": lambda cfg: model_spec(cfg, "detector", FINGERPRINTS),
    "train_pose": lambda cfg: model_spec(cfg, "pose", FINGERPRINTS),
    "detect": lambda cfg: detect_spec(cfg, "test", "f", DETECTOR),
    "localize": lambda cfg: localize_spec(cfg, "test", "f", DETECTIONS, POSE),
}
# The synthetic dataset: what is generated, not where it goes, how many processes make it or how it is read.
DATA_LOCATION = ("data.name", "data.root", "data.images_root", "data.splits", "data.workers", "data.scale")
# What each stage reads (resolved config subtrees), and what of it cannot change its result.
CROP_KEYS = ("min_visible_fraction", "min_size", "jpeg_quality", "train_domain", "input_size", "pixels")
READS = {
    "data": (("data",), DATA_LOCATION),
    "detector_crops": (
        (
            "detector.train_domain",
            "detector.input_size",
            *(f"detector.data.{k}" for k in CROP_KEYS),
            "grid",
            "data.scale",
        ),
        (),
    ),
    "pose_crops": (
        (
            "pose.input_size",
            *(f"pose.data.{k}" for k in ("input_size", "padding", "margin", "density", "jpeg_quality")),
            "data.scale",
        ),
        (),
    ),
    # The split files' content reaches the later stages through their fingerprints; of the data node they read
    # the pixel scale.
    "train_detector": (("detector", "seed", "data.scale", "grid", "trainer"), ()),
    "train_pose": (("pose", "seed", "data.scale", "trainer"), ()),
    "detect": (("tiling", "detector.input_size", "detector.inference", "data.scale", "pipeline.autocast"), ()),
    "localize": (("pipeline", "pose.inference", "data.scale"), ()),
}
NOT_TRAINING = ("name", "inference", "data.num_workers", "data.val_batch_size", "epochs_by_domain")
TRAINER_RUNTIME = ("accelerator", "log_every_n_steps", "enable_model_summary", "enable_progress_bar")
PIPELINE_RUNTIME = ("num_workers", "device", "frames_per_batch", "detector_batch_size", "pose_batch_size")


def _leaves(node, prefix=""):
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _leaves(value, f"{prefix}{key}.")
    elif isinstance(node, list) and node and all(isinstance(v, int | float) for v in node):
        yield prefix[:-1], node
    elif not isinstance(node, list):
        yield prefix[:-1], node


# Leaves whose generic mutation is not a value the config accepts get a valid one instead, so that they are
# checked like every other leaf.
VALID_MUTATIONS = {
    # The domain selects one of epochs_by_domain's entries by name: the other domain.
    "detector.train_domain": lambda value: {"full": "sahi_crops", "sahi_crops": "full"}[value],
    # The detector's input is letterboxed to a multiple of 32 (the network's largest stride).
    "detector.input_size": lambda value: value + 32,
    # The released frames come at full or half resolution.
    "data.release.frames": lambda value: {"full": "half", "half": "full"}[value],
    # A sample's pixels come from the JPEG cache or the frames.
    "detector.data.pixels": lambda value: {"cache": "frames", "frames": "cache"}[value],
}
# (leaf, stage) pairs that no mutation leaves meaningful, with why; for these the stage must refuse the mutated
# config with the error named here (checked, not skipped).
REFUSED = {
    # A crop cache's key is computed from the data module the node builds; a _target_ naming another class
    # builds no data module at all.
    ("detector.data._target_", "detector_crops"): (InstantiationException, None),
    ("pose.data._target_", "pose_crops"): (InstantiationException, None),
    # The demo's whole frames are zoomed, which needs the frames' native pixels: the JPEG cache keeps none.
    ("detector.data.pixels", "detector_crops"): (
        InstantiationException,
        lambda cfg: cfg.detector.train_domain == "full" and cfg.detector.data.zoom_prob > 0,
    ),
}


def _mutated(value, path: str = ""):
    if path in VALID_MUTATIONS:
        return VALID_MUTATIONS[path](value)
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 3
    if isinstance(value, float):
        return value * 1.5 + 0.125
    if isinstance(value, str):
        return value + "_x"
    if isinstance(value, list):
        return [v * 2 + 1 for v in value]
    return 7


def _resolved(cfg, key: str):
    value = OmegaConf.select(cfg, key)
    return OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value


def _unread_detector_data(detector: dict) -> tuple[str, ...]:
    """What the detector's training does not read of its data node: the pixels' source when the JPEG cache
    (the JPEG quality when the frames), the zoom unless it is on for whole frames."""
    data = detector["data"]
    unread = ("detector.data.jpeg_quality",) if data["pixels"] == "frames" else ("detector.data.pixels",)
    if not (data["zoom_prob"] > 0 and detector["train_domain"] == "full"):
        unread += ("detector.data.zoom_prob", "detector.data.zoom_range")
    return unread


def _inputs(cfg, stage: str) -> dict:
    """The resolved leaves the stage reads that can change its result (the test's own definition)."""
    reads, ignored = READS[stage]
    roots = {r.split(".")[0] for r in reads}
    resolved = {r: _resolved(cfg, r) for r in roots}
    model = {"train_detector": "detector", "train_pose": "pose"}.get(stage)
    if model:
        resolved["trainer"] = OmegaConf.to_container(trainer_config(cfg, cfg[model]), resolve=True)
        resolved[model].pop("trainer", None)
        ignored = ignored + tuple(f"{model}.{k}" for k in NOT_TRAINING) + tuple(f"trainer.{k}" for k in TRAINER_RUNTIME)
        if stage == "train_detector" and resolved["detector"]["train_domain"] != "sahi_crops":
            reads = tuple(r for r in reads if r != "grid")
        if stage == "train_detector":
            ignored = ignored + _unread_detector_data(resolved["detector"])
    if stage == "detector_crops" and _resolved(cfg, "detector.train_domain") != "sahi_crops":
        reads = tuple(r for r in reads if r != "grid")
    if stage == "detector_crops" and _resolved(cfg, "detector.data.pixels") == "frames":
        ignored = ignored + ("detector.data.jpeg_quality",)  # nothing is encoded when the frames are cut
    if stage == "localize":
        ignored = ignored + tuple(f"pipeline.{k}" for k in PIPELINE_RUNTIME)
    return {
        path: value
        for path, value in _leaves(resolved)
        if any(path == r or path.startswith(r + ".") for r in reads)
        and not any(path == i or path.startswith(i + ".") for i in ignored)
    }


@pytest.fixture(scope="module", params=["A1", "C"])
def base(request):
    return compose([f"+experiment={request.param}"])


def test_every_leaf_changes_exactly_the_stages_that_depend_on_it(base):
    keys = {stage: stage_key(spec(base)) for stage, spec in STAGES.items()}
    inputs = {stage: _inputs(base, stage) for stage in STAGES}
    wrong = []
    container = OmegaConf.to_container(base, resolve=False)
    checked = 0
    for path, value in _leaves(container):
        if path.startswith(("hydra", "paths", "logger")) or (isinstance(value, str) and "${" in value):
            continue  # interpolations are checked through the leaves they point to
        cfg = copy.deepcopy(base)
        OmegaConf.update(cfg, path, _mutated(value, path), force_add=True)
        checked += 1
        for stage, spec in STAGES.items():
            error, when = REFUSED.get((path, stage), (None, None))
            if error is not None and (when is None or when(cfg)):
                with pytest.raises(error):
                    stage_key(spec(cfg))
                continue
            changed = stage_key(spec(cfg)) != keys[stage]
            expected = _inputs(cfg, stage) != inputs[stage]
            if changed != expected:
                wrong.append(f"{stage}: {path}={value!r} -> key changed {changed}, expected {expected}")
    assert wrong == []
    assert checked > 100, "the walk over the config's leaves found almost nothing to mutate"


@pytest.mark.parametrize(
    "override, stages",
    [
        ("+trainer.limit_train_batches=1", {"train_detector", "train_pose"}),
        ("+trainer.gradient_clip_val=1.0", {"train_detector"}),  # the pose recipe sets its own clip value
        ("++trainer.accumulate_grad_batches=2", {"train_detector", "train_pose"}),
        ("trainer=ddp", {"train_detector", "train_pose"}),
        ("+data.scale=0.5", {"detector_crops", "pose_crops", "train_detector", "train_pose", "detect", "localize"}),
        ("seed=3", {"train_detector", "train_pose"}),
        ("data.num_images.train=7", {"data"}),
        ("data.workers=5", set()),
        ("pipeline.num_workers=5", set()),
        ("detector.data.num_workers=7", set()),
        ("trainer.enable_model_summary=false", set()),
    ],
)
def test_debug_and_scale_out_settings_reach_the_keys(override, stages):
    """What the issue found leaving the keys unchanged (a one-batch debug run poisoned the cache)."""
    base = compose(["+experiment=A1"])
    cfg = compose(["+experiment=A1", override])
    changed = {stage for stage, spec in STAGES.items() if stage_key(spec(cfg)) != stage_key(spec(base))}
    assert changed == stages
