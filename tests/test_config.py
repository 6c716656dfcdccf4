"""Every shipped config composes and resolves; the experiment form; task files; the tracking URI."""

from __future__ import annotations

import ast
import importlib.util
import shutil
from pathlib import Path

import pytest
from hydra import compose as hydra_compose
from hydra import initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from hydra.errors import ConfigCompositionException
from omegaconf import DictConfig, OmegaConf, open_dict

from synloc_exp.orchestration.config import compose, flatten, register_resolvers
from synloc_exp.orchestration.paths import config_dir, default_tracking_uri, project_root

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
# The groups the foundation issue names; each must have a slot in the primary defaults list.
CORE_GROUPS = ("paths", "data", "trainer", "logger", "hydra", "task", "scale")


def _primary_defaults() -> list:
    return list(OmegaConf.to_container(OmegaConf.load(CONF / "config.yaml"))["defaults"])


def _default_groups() -> set[str]:
    return {next(iter(entry)) for entry in _primary_defaults() if isinstance(entry, dict)}


def _group_files() -> list[tuple[str, str]]:
    """(group, name) of every conf/<group>/**/<name>.yaml, found when the tests are collected."""
    found = []
    for path in sorted(CONF.rglob("*.yaml")):
        if path.parent == CONF:
            continue
        found.append((path.parent.relative_to(CONF).as_posix(), path.stem))
    return found


# Hydra plugin configs that come with an optional extra (pyproject's `slurm`), and the module providing them.
OPTIONAL_PLUGINS = {
    "submitit_slurm": "hydra_plugins.hydra_submitit_launcher",
    "submitit_local": "hydra_plugins.hydra_submitit_launcher",
}


def _skip_without_plugin(group: str, name: str) -> None:
    defaults = OmegaConf.to_container(OmegaConf.load(CONF / group / f"{name}.yaml")).get("defaults", [])
    for entry in defaults:
        module = OPTIONAL_PLUGINS.get(entry if isinstance(entry, str) else "")
        if module:
            try:
                found = importlib.util.find_spec(module) is not None
            except ModuleNotFoundError:
                found = False
            if not found:
                pytest.skip(f"{group}/{name} needs the optional Hydra plugin {module}")


# Groups whose files are included into their parent group's node (`recipe@_here_`): chosen as `group@parent`.
MERGED_INTO_PARENT = {"detector/recipe": "detector"}


def _choice(group: str) -> str:
    return f"{group}@{MERGED_INTO_PARENT[group]}" if group in MERGED_INTO_PARENT else group


def _override(group: str, name: str) -> str:
    return f"+{group}={name}" if group == "experiment" else f"{_choice(group)}={name}"


def _resolved(overrides: list[str], tmp_path: Path) -> tuple[dict, DictConfig]:
    """Compose with the hydra node, give it a runtime output dir, resolve everything but the hydra node."""
    cfg = compose(overrides, return_hydra_config=True)
    cfg.hydra.runtime.output_dir = str(tmp_path / "run")
    HydraConfig.instance().set_config(cfg)
    run_dir = cfg.hydra.run.dir  # resolves ${paths...}, ${now:...} and ${task.name}
    assert isinstance(run_dir, str) and "${" not in run_dir
    choices = OmegaConf.to_container(cfg.hydra.runtime.choices)
    with open_dict(cfg):
        cfg.pop("hydra")
    return OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True), choices


# --- every shipped config -------------------------------------------------------------------------------


def test_group_discovery_finds_the_foundation_files():
    found = set(_group_files())
    for expected in [("data", "synloc"), ("data", "synloc_fullhd"), ("data", "synthetic"), ("logger", "none")]:
        assert expected in found
    assert {("scale", s) for s in ("smoke", "demo", "paper")} <= found
    assert {("task", t) for t in ("inspect_data", "convert_scenes")} <= found


@pytest.mark.parametrize(("group", "name"), _group_files(), ids=[f"{g}={n}" for g, n in _group_files()])
def test_every_group_config_composes_and_resolves(group, name, tmp_path):
    _skip_without_plugin(group, name)
    resolved, choices = _resolved([_override(group, name)], tmp_path)
    assert choices.get(_choice(group)) == name
    assert resolved["paths"]["root"] == str(ROOT)
    assert resolved["paths"]["output_dir"] == str(tmp_path / "run")
    assert resolved["task"]["name"] and resolved["task"]["fn"]


def test_default_config_resolves(tmp_path):
    resolved, choices = _resolved([], tmp_path)
    assert choices["task"] == "inspect_data"
    assert resolved["task"]["split"] == resolved["split"]


# --- the experiment form --------------------------------------------------------------------------------


def test_primary_defaults_have_the_core_groups_and_no_experiment_slot():
    groups = _default_groups()
    assert set(CORE_GROUPS) <= groups
    assert "experiment" not in groups and not any(g.endswith("experiment") for g in groups)
    assert "_self_" in _primary_defaults()


@pytest.fixture
def conf_with_probe_experiment(tmp_path):
    """A copy of conf/ with one more experiment, so the form is pinned whatever experiments exist."""
    conf = tmp_path / "conf"
    shutil.copytree(CONF, conf)
    (conf / "experiment").mkdir(exist_ok=True)
    (conf / "experiment" / "zz_probe.yaml").write_text(
        "# @package _global_\ndefaults:\n  - override /data: synloc\nseed: 1234\ntags:\n  probe: yes\n"
    )
    return conf


def _compose_in(conf: Path, overrides: list[str]) -> DictConfig:
    register_resolvers()
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        return hydra_compose("config", overrides=overrides)


def test_experiment_is_appended_with_plus(conf_with_probe_experiment):
    cfg = _compose_in(conf_with_probe_experiment, ["+experiment=zz_probe"])
    assert cfg.seed == 1234 and cfg.data.name == "synloc" and cfg.tags.probe
    base = _compose_in(conf_with_probe_experiment, [])
    assert base.seed != 1234 and base.data.name != "synloc"


def test_experiment_without_plus_fails(conf_with_probe_experiment):
    with pytest.raises(ConfigCompositionException, match="experiment"):
        _compose_in(conf_with_probe_experiment, ["experiment=zz_probe"])


def _experiments() -> list[str]:
    return sorted(p.stem for p in (CONF / "experiment").glob("*.yaml"))


def _experiment_or_skip(name):
    if name is None:
        pytest.skip("conf/experiment/ has no experiments yet")
    return name


@pytest.mark.parametrize("name", _experiments() or [None])
def test_shipped_experiment_form(name):
    name = _experiment_or_skip(name)
    text = (CONF / "experiment" / f"{name}.yaml").read_text()
    assert "# @package _global_" in text.splitlines()[0:3], "an experiment is a global delta"
    # That `+experiment=NAME` composes is checked with every other group file above.
    with pytest.raises(ConfigCompositionException, match="experiment"):
        compose([f"experiment={name}"])


# --- task files -----------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(p.stem for p in (CONF / "task").glob("*.yaml")))
def test_task_file_contract(name):
    text = (CONF / "task" / f"{name}.yaml").read_text()
    assert text.startswith("# @package task"), "task files start with '# @package task'"
    cfg = compose([f"task={name}"])
    assert cfg.task.name == name
    # The module is found and defines the function, read without importing it (training tasks pull in
    # Lightning, seconds per import; the CLI tests run real tasks).
    module_name, _, attr = cfg.task.fn.rpartition(".")
    spec = importlib.util.find_spec(module_name)
    assert spec is not None and spec.origin, f"task.fn={cfg.task.fn}: no module {module_name}"
    tree = ast.parse(Path(spec.origin).read_text())
    functions = {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}
    assert attr in functions, f"task.fn={cfg.task.fn}: {module_name} defines no function {attr}"


# --- the tracking URI -----------------------------------------------------------------------------------


def test_project_root_is_the_checkout():
    assert project_root() == ROOT and config_dir() == CONF


def test_default_tracking_uri_is_absolute_and_ignores_cwd(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.chdir(tmp_path)
    expected = f"sqlite:///{ROOT}/mlflow.db"
    assert default_tracking_uri() == expected
    cfg = compose([])
    assert cfg.logger.tracking_uri == expected == cfg.paths.tracking_uri
    assert Path(expected.removeprefix("sqlite:///")).is_absolute()
    sub = tmp_path / "deeper"
    sub.mkdir()
    monkeypatch.chdir(sub)
    assert compose(["logger=none"]).logger.tracking_uri == expected


def test_tracking_uri_from_environment(monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:////elsewhere/runs.db")
    assert compose([]).logger.tracking_uri == "sqlite:////elsewhere/runs.db"


def test_tracking_uri_from_config(monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:////elsewhere/runs.db")
    cfg = compose(["logger.tracking_uri=http://127.0.0.1:5000"])
    assert cfg.logger.tracking_uri == "http://127.0.0.1:5000"


def test_logger_none_disables_tracking():
    assert compose(["logger=none"]).logger.enabled is False
    assert compose([]).logger.enabled is True


def test_paths_do_not_depend_on_cwd(tmp_path, monkeypatch):
    here = OmegaConf.to_container(compose(["task=convert_scenes"]).task, resolve=True)
    monkeypatch.chdir(tmp_path)
    assert OmegaConf.to_container(compose(["task=convert_scenes"]).task, resolve=True) == here
    assert Path(here["out"]).is_absolute() and Path(here["out"]).is_relative_to(ROOT)


# --- flatten (MLflow params) ----------------------------------------------------------------------------


def test_flatten_for_params():
    cfg = OmegaConf.create({"a": {"b": 1, "c": [1, 2]}, "d": [{"e": 3}], "f": {}, "g": "${a.b}"})
    assert flatten(cfg) == {"a.b": 1, "a.c": [1, 2], "d.0.e": 3, "f": "{}", "g": 1}
