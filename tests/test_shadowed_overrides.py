"""An override that another config node replaces is refused (no model it reaches) or warned about (some models),
naming the key that wins; the command line's overrides are read from Hydra in the real CLI."""

from __future__ import annotations

import logging

import pytest

from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.validation import ConfigError, override_problems, validate_config


def _problems(*overrides: str) -> list[str]:
    overrides = ("+experiment=A1", *overrides)
    return override_problems(compose(list(overrides)), overrides)


def test_an_override_every_trained_model_replaces_is_an_error_naming_the_winning_keys():
    (problem,) = _problems("trainer.max_epochs=0")
    # The detector's recipe sets its epochs through detector.epochs (its trainer.max_epochs interpolates it);
    # the pose recipe sets pose.trainer.max_epochs itself.
    assert "'trainer.max_epochs=0' has no effect" in problem
    assert "detector.epochs" in problem and "pose.trainer.max_epochs" in problem
    with pytest.raises(ConfigError, match="detector.epochs"):
        validate_config(compose(["+experiment=A1", "trainer.max_epochs=0"]), ["+experiment=A1", "trainer.max_epochs=0"])


def test_an_override_some_models_replace_is_a_warning_naming_them(caplog):
    with caplog.at_level(logging.WARNING, logger="synloc_exp.orchestration.validation"):
        assert _problems("+trainer.gradient_clip_val=1.0") == []
    assert "'+trainer.gradient_clip_val=1.0' does not reach pose.trainer.gradient_clip_val" in caplog.text


@pytest.mark.parametrize(
    "override",
    ["trainer.accelerator=cpu", "trainer=ddp", "+trainer.limit_train_batches=1", "detector.epochs=2", "seed=3"],
)
def test_overrides_that_reach_every_model_pass(override, caplog):
    with caplog.at_level(logging.WARNING, logger="synloc_exp.orchestration.validation"):
        assert _problems(override) == []
    assert "does not reach" not in caplog.text


def test_a_task_that_trains_no_model_accepts_trainer_overrides():
    overrides = ["task=evaluate", "trainer.max_epochs=0"]
    assert override_problems(compose(overrides), overrides) == []


def test_the_cli_refuses_an_override_without_effect_before_any_work(cli, tmp_path):
    result = cli(
        "+experiment=A1",
        "trainer.max_epochs=0",
        f"paths.outputs_dir={tmp_path / 'outputs'}",
        "logger.enabled=false",
        cwd=tmp_path,
    )
    assert result.returncode == 2, result.stderr
    assert "override 'trainer.max_epochs=0' has no effect" in result.stderr and "detector.epochs" in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "outputs").exists() or not any((tmp_path / "outputs").rglob("*.ckpt"))
