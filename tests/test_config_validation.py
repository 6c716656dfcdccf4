"""The composed config is validated before any work: a bad value composes (Hydra checks no values) and is then
reported by its dotted key, with the value and what the key allows, one line per problem."""

from __future__ import annotations

import pytest
from omegaconf import OmegaConf, open_dict

from synloc_exp.inference.localizer import POSITIONS
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.paths import config_dir
from synloc_exp.orchestration.validation import RULES, ConfigError, config_problems, validate_config
from synloc_exp.orchestration.weights import PUBLISHED

EXPERIMENTS = sorted(p.stem for p in (config_dir() / "experiment").glob("*.yaml"))
SCALES = sorted(p.stem for p in (config_dir() / "scale").glob("*.yaml"))
TASKS = sorted(p.stem for p in (config_dir() / "task").glob("*.yaml"))


def _error(overrides: list[str]) -> ConfigError:
    cfg = compose(overrides)  # composes: the value is wrong, not the override
    with pytest.raises(ConfigError) as info:
        validate_config(cfg)
    return info.value


def _line(error: ConfigError, key: str) -> str:
    lines = [line for line in str(error).splitlines() if line.startswith(f"config key '{key}'")]
    assert lines, f"no line names {key!r} in:\n{error}"
    return lines[0]


# (overrides, the key named, the value as the message shows it). Each of these composes today and, without
# the check, fails only where the value is used: after training for the tiling keys, inside Lightning or
# the data module for the training keys, as a bare TypeError for the seed.
BAD = [
    (["+experiment=A1", "tiling.delta=-5"], "tiling.delta", "-5"),
    (["+experiment=A1", "tiling.merge_method=foo"], "tiling.merge_method", "'foo'"),
    (["seed=abc"], "seed", "'abc'"),
    (["seed=1.5"], "seed", "1.5"),
    (["seed=true"], "seed", "True"),
    (["detector.epochs=abc"], "detector.epochs", "'abc'"),
    (["detector.epochs=0"], "detector.epochs", "0"),
    (["detector.epochs=2.5"], "detector.epochs", "2.5"),
    (["grid.slice_size=0"], "grid.slice_size", "0"),
    (["grid.slice_size=0"], "tiling.slice_size", "0"),  # the tiling's interpolation of it, shown as such
    (["grid.overlap=1.0"], "grid.overlap", "1.0"),
    (["grid.overlap=-0.1"], "grid.overlap", "-0.1"),
    (["tiling=baat", "tiling.strategy=grid"], "tiling.strategy", "'grid'"),
    (["tiling.merge_metric=dice"], "tiling.merge_metric", "'dice'"),
    (["tiling.merge_threshold=1.5"], "tiling.merge_threshold", "1.5"),
    (["tiling.score_threshold=-0.1"], "tiling.score_threshold", "-0.1"),
    (["tiling.coarse_score=2"], "tiling.coarse_score", "2"),
    (["tiling.steer_threshold=1.5"], "tiling.steer_threshold", "1.5"),
    (["tiling.max_iter=-1"], "tiling.max_iter", "-1"),
    (["tiling.max_iter=2.5"], "tiling.max_iter", "2.5"),
    (["tiling.max_detections=0"], "tiling.max_detections", "0"),
    (["tiling.full_frame_pass=maybe"], "tiling.full_frame_pass", "'maybe'"),
    (["pipeline.position=foot"], "pipeline.position", "'foot'"),
    (["pipeline.score_mode=max"], "pipeline.score_mode", "'max'"),
    (["pipeline.frames_per_batch=0"], "pipeline.frames_per_batch", "0"),
    (["pipeline.num_workers=-1"], "pipeline.num_workers", "-1"),
    (["pipeline.device=gpu0"], "pipeline.device", "'gpu0'"),
    (["detector.input_size=300"], "detector.input_size", "300"),
    (["detector.train_domain=crops"], "detector.train_domain", "'crops'"),
    (["detector.inference.nms_iou_threshold=2"], "detector.inference.nms_iou_threshold", "2"),
    (["pose.input_size=[64,95]"], "pose.input_size", "[64, 95]"),
    (["pose.input_size=[64]"], "pose.input_size", "[64]"),
    (["pose.input_size=64"], "pose.input_size", "64"),
    (["pose.sigma=[0,1]"], "pose.sigma", "[0, 1]"),
    (["pose.net.feature_stride=4"], "pose.net.feature_stride", "4"),
    (["pose.inference.decode=mean"], "pose.inference.decode", "'mean'"),
    (["pose.trainer.max_epochs=0"], "pose.trainer.max_epochs", "0"),
    (["trainer.precision=half"], "trainer.precision", "'half'"),
    (["trainer=gpu", "trainer.precision=8"], "trainer.precision", "8"),
    (["data=synloc", "data.scale=0"], "data.scale", "0"),
    (["data=synloc", "data.scale=big"], "data.scale", "'big'"),
    (["data.width=0"], "data.width", "0"),
]


@pytest.mark.parametrize(("overrides", "key", "shown"), BAD, ids=[" ".join(o) + f" [{k}]" for o, k, _ in BAD])
def test_a_bad_value_names_its_key_the_value_and_what_is_allowed(overrides, key, shown):
    line = _line(_error(overrides), key)
    assert line.endswith(f", got {shown}")
    assert ": expected " in line


def test_the_message_reads_as_the_issue_asks():
    assert str(_error(["+experiment=A1", "tiling.delta=-5"])) == (
        "config key 'tiling.delta': expected a non-negative number, got -5"
    )


def test_the_choices_are_the_code_s_own():
    line = _line(_error(["pipeline.position=foot"]), "pipeline.position")
    assert all(repr(position) in line for position in POSITIONS)


def test_every_problem_is_reported_at_once_one_line_each():
    error = _error(["seed=abc", "grid.slice_size=0", "tiling.merge_method=foo", "detector.epochs=abc"])
    lines = str(error).splitlines()
    assert lines == error.problems
    keys = [line.split("'")[1] for line in lines]
    assert {"seed", "grid.slice_size", "tiling.merge_method", "detector.epochs"} <= set(keys)
    assert keys == sorted(keys, key=list(RULES).index)  # in the table's order


def test_an_interpolated_key_shows_where_its_value_came_from():
    line = _line(_error(["detector.epochs_by_domain.full=abc", "detector.train_domain=full"]), "detector.epochs")
    assert line == (
        "config key 'detector.epochs' (${.epochs_by_domain.${.train_domain}}): expected a positive int, got 'abc'"
    )


def test_a_resolution_error_names_the_key():
    error = _error(["detector.train_domain=foo"])
    assert "got 'foo'" in _line(error, "detector.train_domain")
    line = _line(error, "detector.epochs")
    assert "cannot be resolved" in line and "epochs_by_domain.foo" in line
    assert "cannot be resolved" in _line(_error(["tiling.delta=${nope}"]), "tiling.delta")


def test_a_mandatory_value_never_set_is_reported():
    line = _line(_error(["seed=???"]), "seed")
    assert "???" in line


def test_an_unknown_tiling_key_is_reported_before_the_localizer_is_built():
    line = _line(_error(["+tiling.deltaa=3"]), "tiling.deltaa")
    assert "unknown key" in line and "delta" in line


@pytest.mark.parametrize(
    "overrides",
    [
        ["tiling.steer_threshold=null"],
        ["tiling.delta=0", "tiling.max_iter=0", "grid.overlap=0"],
        ["tiling.merge_method=GREEDYNMM", "tiling.merge_metric=IOS"],  # merge_detections lower-cases them
        ["data=synloc", "data.scale=0.5"],
        ["data=synloc", "data.scale=auto"],
        ["trainer.precision=16"],
        ["trainer.precision=bf16-mixed"],
        ["pose.input_size=[48,64]", "pose.sigma=null", "pose.num_threads=null"],
        ["pipeline.device=cuda:1"],
        ["seed=-3"],
    ],
    ids=" ".join,
)
def test_allowed_edge_values_pass(overrides):
    assert config_problems(compose(overrides)) == []


def test_keys_a_config_lacks_are_not_checked():
    cfg = compose(["seed=abc"])
    with open_dict(cfg):
        for group in ("detector", "pose", "tiling", "pipeline", "grid", "trainer", "data"):
            cfg.pop(group)
    assert config_problems(cfg) == ["config key 'seed': expected an int, got 'abc'"]
    validate_config(OmegaConf.create({}))


def test_every_rule_names_a_key_of_some_shipped_config():
    """A typo in the table would check nothing, silently (absent keys are skipped)."""
    configs = [compose([]), compose(["scale=paper"]), compose(["data=synloc"])]
    for key in RULES:
        assert any(OmegaConf.select(cfg, key, default=KeyError) is not KeyError for cfg in configs), key


@pytest.mark.parametrize("scale", SCALES)
@pytest.mark.parametrize("name", EXPERIMENTS)
def test_every_shipped_experiment_validates_at_every_scale(name, scale, tmp_path):
    for weights in PUBLISHED.values():  # the starting weights scale=paper names, as task=fetch_weights leaves them
        (tmp_path / weights.file_name).touch()
    validate_config(compose([f"+experiment={name}", f"scale={scale}", f"paths.weights_dir={tmp_path}"]))


@pytest.mark.parametrize("task", TASKS)
def test_every_shipped_task_validates(task):
    validate_config(compose([f"task={task}"]))


def test_validation_leaves_the_config_as_it_was():
    cfg = compose(["+experiment=A1"])
    before = OmegaConf.to_yaml(cfg)
    validate_config(cfg)
    assert OmegaConf.to_yaml(cfg) == before
