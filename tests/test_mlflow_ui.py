"""What `make ui` opens on: model-training experiments, each run's splits as dataset inputs, each arm's
description; the slow tier looks at the page in headless Chromium."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf

from conftest import mlflow_server, run_in_workspace
from synloc_exp.orchestration import experiment
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.experiment import run_experiment, split_datasets
from synloc_exp.orchestration.paths import config_dir
from synloc_exp.orchestration.tracking import (
    DESCRIPTION_TAG,
    EXPERIMENT_KIND_TAG,
    MODEL_TRAINING,
    MlflowTracker,
    NullTracker,
    ensure_experiment,
    ui_url,
)

EXPERIMENTS = sorted(p.stem for p in (config_dir() / "experiment").glob("*.yaml"))
CHROMIUM = Path("/usr/bin/chromium")


def _datasets(client: MlflowClient, run_id: str) -> dict[str, tuple[str, str, str]]:
    """context -> (name, digest, source path) of a run's dataset inputs."""
    found = {}
    for entry in client.get_run(run_id).inputs.dataset_inputs:
        context = {tag.key: tag.value for tag in entry.tags}["mlflow.data.context"]
        found[context] = (entry.dataset.name, entry.dataset.digest, json.loads(entry.dataset.source)["uri"])
    return found


@pytest.fixture
def uri(tmp_path) -> str:
    return f"sqlite:///{tmp_path / 'mlflow.db'}"


def test_a_new_experiment_is_a_model_training_one(uri):
    experiment_id = ensure_experiment(uri, "synloc-ui")
    assert MlflowClient(uri).get_experiment(experiment_id).tags[EXPERIMENT_KIND_TAG] == MODEL_TRAINING


def test_an_existing_experiment_without_a_kind_becomes_one(uri):
    client = MlflowClient(uri)
    experiment_id = client.create_experiment("synloc-ui")  # as an older version of the project made it
    assert ensure_experiment(uri, "synloc-ui") == experiment_id
    assert client.get_experiment(experiment_id).tags[EXPERIMENT_KIND_TAG] == MODEL_TRAINING


@pytest.mark.parametrize("kind", ["genai_development", ""])
def test_a_kind_someone_chose_is_kept(uri, kind):
    client = MlflowClient(uri)
    experiment_id = client.create_experiment("synloc-ui", tags={EXPERIMENT_KIND_TAG: kind})
    ensure_experiment(uri, "synloc-ui")
    assert client.get_experiment(experiment_id).tags[EXPERIMENT_KIND_TAG] == kind


SPLITS = [
    {
        "name": "synthetic/train",
        "digest": "0123456789abcdef",
        "source": "/data/annotations/train.json",
        "context": "train",
    },
    {"name": "synthetic/val", "digest": "fedcba9876543210", "source": "/data/annotations/val.json", "context": "val"},
]


def test_the_splits_a_run_reads_are_its_dataset_inputs(uri):
    tracker = MlflowTracker.start(uri, "synloc-ui", run_name="A1")
    tracker.log_datasets(SPLITS)
    tracker.finish()
    found = _datasets(MlflowClient(uri), tracker.run_id)
    assert set(found) == {"train", "val"}
    for split in SPLITS:
        name, digest, source = found[split["context"]]
        assert (name, digest) == (split["name"], split["digest"])
        assert source == split["source"]


def test_the_null_tracker_keeps_the_datasets():
    tracker = NullTracker()
    tracker.log_datasets(SPLITS)
    assert tracker.datasets == SPLITS


def test_split_datasets_name_each_split_with_its_fingerprint_and_annotation_file(tmp_path):
    cfg = OmegaConf.create({"data": {"name": "synloc", "annotation_files": {"challenge": "challenge_public.json"}}})
    datasets = split_datasets(cfg, tmp_path, {"val": "a" * 64, "challenge": "b" * 64})
    assert datasets == [
        {
            "name": "synloc/val",
            "digest": "a" * 16,
            "source": str(tmp_path / "annotations" / "val.json"),
            "context": "val",
        },
        {
            "name": "synloc/challenge",
            "digest": "b" * 16,
            "source": str(tmp_path / "annotations" / "challenge_public.json"),
            "context": "challenge",
        },
    ]


def test_every_experiment_has_its_own_one_line_description():
    descriptions = {}
    for name in EXPERIMENTS:
        description = compose([f"+experiment={name}"]).task.description
        assert isinstance(description, str) and description.strip() and "\n" not in description, name
        descriptions[name] = description
    assert len(set(descriptions.values())) == len(EXPERIMENTS), descriptions


class _Stop(Exception):
    """Raised in place of the model stages: what the run records of its data comes before any training."""


def test_an_experiment_run_records_its_splits_and_its_description(tmp_path, uri, monkeypatch):
    cfg = compose(
        [
            "+experiment=GT",
            "scale=smoke",
            f"paths.data_dir={tmp_path / 'data'}",
            f"paths.cache_dir={tmp_path / 'cache'}",
            f"paths.outputs_dir={tmp_path / 'outputs'}",
        ]
    )

    def stop(*args, **kwargs):
        raise _Stop

    monkeypatch.setattr(experiment, "model_stages", stop)
    tracker = MlflowTracker.start(uri, "synloc-ui", run_name="GT")
    with pytest.raises(_Stop):
        run_experiment(cfg, tracker)
    client = MlflowClient(uri)
    tags = client.get_run(tracker.run_id).data.tags
    assert tags[DESCRIPTION_TAG] == cfg.task.description
    found = _datasets(client, tracker.run_id)
    assert set(found) == {"train", "val", "test", "challenge"}
    for split, (name, digest, source) in found.items():
        assert name == f"synthetic/{split}"
        assert digest == tags[f"data_fingerprint.{split}"]
        assert source.endswith(f"annotations/{split}.json")


def test_the_ui_address_opens_the_model_training_view():
    assert (
        ui_url("http://127.0.0.1:5000/", "3")
        == "http://127.0.0.1:5000/#/experiments/3/runs?workflowType=machine_learning"
    )
    assert ui_url("http://h:1", "3", "abc") == "http://h:1/#/experiments/3/runs/abc?workflowType=machine_learning"


def _browse(url: str, profile: Path, *output: str) -> str:
    """The page at ``url`` once its scripts settled: its DOM (``--dump-dom``) or a ``--screenshot=...``."""
    done = subprocess.run(
        [
            str(CHROMIUM),
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            f"--user-data-dir={profile}",  # a new profile: MLflow's GenAI / Model training switch at its default
            "--window-size=1600,1000",
            "--virtual-time-budget=20000",
            *output,
            url,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


@pytest.mark.slow
def test_mlflow_ui_opens_an_experiment_on_its_runs_table(tmp_path):
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (apt-get install -y chromium)")
    run_in_workspace(["+experiment=GT", "scale=smoke"], tmp_path, timeout=600)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name(compose([]).logger.experiment_name)
    assert experiment.tags[EXPERIMENT_KIND_TAG] == MODEL_TRAINING
    experiment_id = experiment.experiment_id
    (run,) = client.search_runs([experiment_id], "attributes.run_name = 'GT'")
    description = compose(["+experiment=GT"]).task.description
    assert run.data.tags[DESCRIPTION_TAG] == description
    (training,) = client.search_runs([experiment_id], "attributes.run_name = 'train_pose'")
    assert set(_datasets(client, training.info.run_id)) == {"train", "val"}
    digests = {split: run.data.tags[f"data_fingerprint.{split}"] for split in ("train", "val", "test", "challenge")}

    with mlflow_server("ui", uri, tmp_path) as base:
        runs_page = _browse(ui_url(base, experiment_id), tmp_path / "browser-1", "--dump-dom")
        assert "Send your first trace" not in runs_page  # the GenAI view's empty traces page
        assert f"runs/{run.info.run_id}" in runs_page and ">GT<" in runs_page  # the run's name, linked to its page
        assert any(f"synthetic/{split} ({digest})" in runs_page for split, digest in digests.items()), runs_page[-3000:]
        run_page = _browse(ui_url(base, experiment_id, run.info.run_id), tmp_path / "browser-2", "--dump-dom")
        assert description in run_page
        # The first dataset and the count of the others ("+3"), which open on a click.
        assert any(f"synthetic/{split} ({digest})" in run_page for split, digest in digests.items())
        assert f">+{len(digests) - 1}<" in run_page
        screenshot = tmp_path / "runs_table.png"
        _browse(ui_url(base, experiment_id), tmp_path / "browser-3", f"--screenshot={screenshot}")
        assert screenshot.stat().st_size > 0
        print(f"screenshot: {screenshot}")
