"""The ablation arms: each composes, is a real delta, sets only keys that exist; the typo guard."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException, MissingConfigException
from omegaconf import OmegaConf

from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.paths import config_dir, project_root

EXPERIMENTS = sorted(p.stem for p in (config_dir() / "experiment").glob("*.yaml"))
PAPER_ARMS = {"C", "B1", "B2", "A1", "A2", "GT", "bbox_bottom"}


def _resolved(overrides):
    cfg = compose(overrides)
    cfg.paths.output_dir = "/unused"  # a hydra runtime value outside a run
    return OmegaConf.to_container(cfg, resolve=True)


def _leaf_paths(node, prefix=""):
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _leaf_paths(value, f"{prefix}.{key}" if prefix else str(key))
    else:
        yield prefix


def test_the_paper_arms_are_shipped():
    assert PAPER_ARMS <= set(EXPERIMENTS)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_composes_into_the_experiment_task(name):
    cfg = _resolved([f"+experiment={name}"])
    assert cfg["task"]["name"] == "experiment"
    assert cfg["task"]["experiment"] == name
    assert cfg["tags"]["experiment"] == name


def test_no_two_experiments_resolve_to_the_same_config():
    resolved = {name: _resolved([f"+experiment={name}"]) for name in EXPERIMENTS}
    for a, b in itertools.combinations(EXPERIMENTS, 2):
        strip = lambda c: {k: v for k, v in c.items() if k not in ("task", "tags")}  # noqa: E731
        assert strip(resolved[a]) != strip(resolved[b]), f"{a} and {b} differ only by their name"


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_key_an_experiment_sets_exists_in_the_config_it_overrides(name):
    raw = OmegaConf.to_container(OmegaConf.load(config_dir() / "experiment" / f"{name}.yaml"))
    choices = []
    for entry in raw.pop("defaults", []):
        ((group, choice),) = entry.items()
        choices.append(f"{group.removeprefix('override ').strip('/')}={choice}")
    base = OmegaConf.create(_resolved(choices))
    for path in _leaf_paths({k: v for k, v in raw.items() if k != "tags"}):
        assert OmegaConf.select(base, path, default="<missing>") != "<missing>", f"{name}.yaml sets unknown key {path}"


def test_the_guard_catches_a_typo(tmp_path):
    raw = {"defaults": [{"override /tiling": "baat"}], "tiling": {"steer_treshold": 0.1}}
    base = OmegaConf.create(_resolved(["tiling=baat"]))
    typo = [p for p in _leaf_paths({"tiling": raw["tiling"]}) if OmegaConf.select(base, p, default="<m>") == "<m>"]
    assert typo == ["tiling.steer_treshold"]


def test_an_unknown_experiment_fails_with_the_list_of_available_ones():
    with pytest.raises((MissingConfigException, ConfigCompositionException)) as err:
        compose(["+experiment=A3"])
    message = str(err.value)
    assert "A3" in message and "A1" in message and "bbox_bottom" in message


def test_the_experiment_form_needs_the_plus():
    """No `experiment` slot in the defaults: `experiment=A1` is rejected, `+experiment=A1` works."""
    with pytest.raises(ConfigCompositionException):
        compose(["experiment=A1"])
    assert compose(["+experiment=A1"]).tiling.strategy == "baat"


@pytest.mark.parametrize("scale", sorted(p.stem for p in (config_dir() / "scale").glob("*.yaml")))
def test_every_experiment_composes_at_every_scale(scale):
    for name in EXPERIMENTS:
        cfg = compose([f"+experiment={name}", f"scale={scale}"])
        assert cfg.scale_name == scale


def test_paper_scale_uses_the_released_data_and_paper_sizes():
    cfg = compose(["+experiment=A1", "scale=paper"])
    assert cfg.data.name == "synloc"
    assert cfg.grid.slice_size == 1280 and cfg.grid.overlap == 0.2
    assert cfg.detector.input_size == 1280
    assert list(cfg.pose.input_size) == [288, 384]


@pytest.mark.parametrize("sweep", sorted(p.stem for p in (project_root() / "sweeps").glob("*.yaml")))
def test_sweeps_compose_from_another_working_directory(sweep, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = compose([f"+sweeps={sweep}"], return_hydra_config=True)
    assert cfg.hydra.mode.name == "MULTIRUN"
    assert "+experiment" in cfg.hydra.sweeper.params
    assert Path(cfg.hydra.searchpath[0].removeprefix("file://")) == project_root()


def test_the_ablation_shares_two_detectors_and_one_pose_model():
    """Stage keys: C, B2, A2 share the full-image detector; B1, A1, bbox_bottom the SAHI-crop one; all one pose."""
    from synloc_exp.orchestration.specs import model_spec, needs_detector, needs_pose
    from synloc_exp.orchestration.stages import stage_key

    fingerprints = {"train": "t", "val": "v"}
    detectors, poses = {}, set()
    for name in PAPER_ARMS:
        cfg = compose([f"+experiment={name}"])
        if needs_detector(cfg):
            detectors[name] = stage_key(model_spec(cfg, "detector", fingerprints))
        if needs_pose(cfg):
            poses.add(stage_key(model_spec(cfg, "pose", fingerprints)))
    assert detectors["C"] == detectors["B2"] == detectors["A2"]
    assert detectors["B1"] == detectors["A1"] == detectors["bbox_bottom"]
    assert detectors["C"] != detectors["A1"]
    assert "GT" not in detectors and len(poses) == 1


def test_throughput_settings_do_not_retrain():
    from synloc_exp.orchestration.specs import model_spec

    fingerprints = {"train": "t", "val": "v"}
    base = compose(["+experiment=A1"])
    tuned = compose(
        [
            "+experiment=A1",
            "detector.data.num_workers=7",
            "pose.data.val_batch_size=3",
            "pipeline.num_workers=5",
            "detector.inference.max_detections=50",
        ]
    )
    for model in ("detector", "pose"):
        assert model_spec(base, model, fingerprints) == model_spec(tuned, model, fingerprints)
    seeded = compose(["+experiment=A1", "seed=1"])
    assert model_spec(base, "detector", fingerprints) != model_spec(seeded, "detector", fingerprints)


def test_the_pose_decode_setting_reaches_validation_and_the_pipeline():
    from synloc_exp.orchestration.models import build_localizer
    from synloc_exp.orchestration.specs import model_spec

    fingerprints = {"train": "t", "val": "v"}
    base = compose(["+experiment=A1", "scale=paper"])
    cfg = compose(["+experiment=A1", "scale=paper", "pose.inference.decode=expectation"])
    assert base.pose.module.decode == "argmax"
    assert cfg.pose.module.decode == "expectation" and cfg.pose.module.decode_beta == cfg.pose.module.loss_beta
    localizer = build_localizer(cfg)
    assert localizer.pose_decode == "expectation" and localizer.pose_decode_beta == cfg.pose.module.loss_beta
    # validation picks the best epoch with it, so the pose stage is trained again
    assert model_spec(base, "pose", fingerprints) != model_spec(cfg, "pose", fingerprints)
