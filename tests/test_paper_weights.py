"""``scale=paper`` starts RTMDet-m from its COCO weights and RTMPose-X from its Body-7 weights, files under
``paths.weights_dir``; a task that trains a model whose file is missing fails in validation, before any data
work or download, naming the key, the file, the model-zoo page and the command that fetches it."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch.hub

from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.paths import config_dir
from synloc_exp.orchestration.validation import ConfigError, config_problems, trained_models, validate_config
from synloc_exp.orchestration.weights import FETCH_TASK, PUBLISHED

DETECTOR, POSE = PUBLISHED["rtmdet_m_coco"], PUBLISHED["rtmpose_x_body7_halpe26_384x288"]
KEY = {"detector": "detector.init_checkpoint", "pose": "pose.init_checkpoint"}
ENTRY = {"detector": DETECTOR, "pose": POSE}

# (overrides, the models the task trains): the checks apply to these and only these.
TRAINING = [
    (["task=train_detector"], ["detector"]),
    (["task=train_pose"], ["pose"]),
    (["+experiment=A1"], ["detector", "pose"]),
    (["+experiment=C"], ["detector", "pose"]),
    (["+experiment=GT"], ["pose"]),  # ground-truth boxes: no detector
    (["+experiment=bbox_bottom"], ["detector"]),  # the box bottom: no pose model
    (["task=localize"], ["detector", "pose"]),  # trained through the stage cache
    (["task=localize", "task.pose_checkpoint=p.ckpt"], ["detector", "pose"]),  # as localize.checkpoints does
    (["task=localize", "task.detector_checkpoint=d.ckpt", "task.pose_checkpoint=p.ckpt"], []),
    (["task=localize", "tiling=gt", "task.pose_checkpoint=p.ckpt"], []),
    (["task=evaluate", "task.predictions=p.json"], []),
    (["task=inspect_data"], []),
    (["task=fetch_weights"], []),
]


def _paper(overrides, weights_dir: Path, *more: str):
    return compose([*overrides, "scale=paper", f"paths.weights_dir={weights_dir}", *more])


def _with_files(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for entry in PUBLISHED.values():
        (folder / entry.file_name).write_bytes(b"")
    return folder


@pytest.fixture
def no_download(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("a download was attempted")

    monkeypatch.setattr(torch.hub, "download_url_to_file", refuse)


def test_paper_scale_names_both_published_files_under_weights_dir():
    cfg = compose(["+experiment=A1", "scale=paper"])
    weights_dir = cfg.paths.weights_dir
    assert weights_dir == f"{cfg.paths.root}/weights"
    assert cfg.detector.init_checkpoint == f"{weights_dir}/{DETECTOR.file_name}"
    assert cfg.pose.init_checkpoint == f"{weights_dir}/{POSE.file_name}"
    # The Body-7 weights' input is RTMPose-X's own, 288x384 (w, h).
    assert list(cfg.pose.init_input_size) == list(cfg.pose.input_size) == [288, 384]
    assert DETECTOR.model == "detector" and POSE.model == "pose"


def test_paper_scale_fine_tunes_rtmdet_m():
    cfg = compose(["scale=paper"], return_hydra_config=True)
    assert cfg.hydra.runtime.choices.detector == "rtmdet_m"
    assert cfg.hydra.runtime.choices.pose == "rtmpose_x"


@pytest.mark.parametrize("scale", ["demo", "smoke"])
@pytest.mark.parametrize("overrides, models", TRAINING, ids=[" ".join(o) for o, _ in TRAINING])
def test_demo_and_smoke_train_from_scratch(scale, overrides, models, tmp_path):
    cfg = compose([*overrides, f"scale={scale}", f"paths.weights_dir={tmp_path / 'empty'}"])
    assert cfg.pose.init_checkpoint is None and cfg.detector.get("init_checkpoint") is None
    validate_config(cfg)


@pytest.mark.parametrize("overrides, models", TRAINING, ids=[" ".join(o) for o, _ in TRAINING])
def test_a_missing_file_fails_validation_for_the_models_the_task_trains(overrides, models, tmp_path, no_download):
    cfg = _paper(overrides, tmp_path / "weights")
    assert trained_models(cfg) == models
    if not models:
        validate_config(cfg)
        return
    with pytest.raises(ConfigError) as info:
        validate_config(cfg)
    lines = info.value.problems
    assert [line.split("'")[1] for line in lines] == [KEY[m] for m in models]
    for model, line in zip(models, lines, strict=True):
        entry = ENTRY[model]
        assert line.startswith(f"config key '{KEY[model]}': file not found: {tmp_path / 'weights' / entry.file_name}")
        assert entry.zoo_page in line
        assert f"`{FETCH_TASK} task.names=[{entry.name}]`" in line


@pytest.mark.parametrize(
    "overrides, models", [t for t in TRAINING if t[1]], ids=[" ".join(o) for o, m in TRAINING if m]
)
def test_present_files_pass(overrides, models, tmp_path):
    validate_config(_paper(overrides, _with_files(tmp_path / "weights")))


def test_the_check_runs_before_any_data_work_or_download(tmp_path, no_download):
    """The released data is not there either: without the check first, the run would fail on the data."""
    from synloc_exp.orchestration.runner import run_task

    cfg = _paper(
        ["task=train_pose", "logger=none"],
        tmp_path / "weights",
        f"data.root={tmp_path / 'not_downloaded'}",
        f"paths.output_dir={tmp_path / 'run'}",
    )
    with pytest.raises(ConfigError, match="pose.init_checkpoint"):
        run_task(cfg)
    assert not (tmp_path / "run").exists() and not (tmp_path / "weights").exists()


def test_the_fetch_command_of_the_message_gets_the_file_where_the_config_looks(tmp_path, monkeypatch):
    """A file outside ``paths.weights_dir``: the command names the folder."""
    elsewhere = tmp_path / "elsewhere" / POSE.file_name
    cfg = _paper(["task=train_pose"], tmp_path / "weights", f"pose.init_checkpoint={elsewhere}")
    with pytest.raises(ConfigError) as info:
        validate_config(cfg)
    assert f"`{FETCH_TASK} task.names=[{POSE.name}] task.out_dir={elsewhere.parent}`" in str(info.value)


def test_an_unpublished_missing_file_is_named_without_a_fetch_command(tmp_path):
    own = tmp_path / "own_rtmpose.pth"
    with pytest.raises(ConfigError) as info:
        validate_config(compose(["task=train_pose", f"pose.init_checkpoint={own}"]))
    (line,) = info.value.problems
    assert f"config key 'pose.init_checkpoint': file not found: {own}" in line
    assert "not a published file" in line and "null" in line and FETCH_TASK not in line


def test_the_missing_file_is_reported_with_every_other_problem(tmp_path):
    with pytest.raises(ConfigError) as info:
        validate_config(_paper(["task=train_pose"], tmp_path, "seed=abc"))
    assert [line.split("'")[1] for line in info.value.problems] == ["seed", "pose.init_checkpoint"]


@pytest.mark.parametrize(
    "override, key",
    [
        ("pose.init_input_size=[288,380]", "pose.init_input_size"),
        ("pose.init_checkpoint=3", "pose.init_checkpoint"),
        ("++detector.init_checkpoint=''", "detector.init_checkpoint"),
    ],
)
def test_bad_init_values_are_named(override, key):
    assert any(line.startswith(f"config key '{key}'") for line in config_problems(compose([override])))


DETECTOR_CONFIGS = sorted(p.stem for p in (config_dir() / "detector").glob("*.yaml") if p.stem != "default")


@pytest.mark.parametrize("detector", DETECTOR_CONFIGS)
def test_at_paper_scale_every_detector_starts_from_its_own_published_weights(detector):
    """rtmdet_<size> from RTMDet-<size>'s COCO file, yolo26_<size> from yolo26<size>.pt: the file the
    detector config names, of a registered entry for the detector."""
    cfg = compose(["scale=paper", f"detector={detector}"])
    entry = PUBLISHED[cfg.detector.published_weights]
    assert entry.model == "detector"
    assert cfg.detector.init_checkpoint == f"{cfg.paths.weights_dir}/{entry.file_name}"
    family, size = detector.split("_")
    assert entry.file_name.startswith(f"{family}_{size}_" if family == "rtmdet" else f"{family}{size}.")


def test_a_network_without_published_weights_trains_from_scratch_at_paper_scale():
    cfg = compose(["scale=paper", "detector=default", "pose=rtmpose_t"])
    assert cfg.detector.published_weights is None and cfg.detector.init_checkpoint is None
    assert cfg.pose.published_weights is None and cfg.pose.init_checkpoint is None


def test_an_unknown_published_name_lists_the_registered_ones():
    cfg = compose(["scale=paper", "detector.published_weights=rtmdet_q_coco"])
    with pytest.raises(Exception, match="rtmdet_m_coco"):
        cfg.detector.init_checkpoint  # noqa: B018 (resolving is the check)
