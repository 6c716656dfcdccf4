"""Known bad input through the real entry point: the clear message alone on stderr, exit status 2, the run
marked FAILED in MLflow; the traceback only with HYDRA_FULL_ERROR=1."""

from __future__ import annotations

import json

import pytest
from mlflow.tracking import MlflowClient

from conftest import synthetic_coco

MESSAGE = "field 'category_id': expected an integer category id (1: person), got <missing>"


@pytest.fixture(scope="module")
def bad_predictions(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bad_input")
    gt = folder / "gt.json"
    gt.write_text(json.dumps(synthetic_coco()))
    predictions = folder / "bad.json"
    predictions.write_text(json.dumps([{"image_id": synthetic_coco()["images"][0]["id"], "score": 0.5}]))
    return folder, gt, predictions


def _evaluate(cli, folder, gt, predictions, name, env=None):
    uri = f"sqlite:///{folder / 'mlflow.db'}"
    result = cli(
        "task=evaluate",
        "split=test",
        f"task.gt={gt}",
        f"task.predictions={predictions}",
        f"paths.outputs_dir={folder / 'outputs'}",
        f"logger.tracking_uri={uri}",
        f"logger.experiment_name={name}",
        cwd=folder,
        env=env,
    )
    client = MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name(name).experiment_id])
    assert len(runs) == 1
    return result, runs[0]


def test_a_bad_predictions_file_prints_its_message_alone_and_exits_2(cli, bad_predictions):
    result, run = _evaluate(cli, *bad_predictions, "bad_input", env={"HYDRA_FULL_ERROR": None})
    assert result.returncode == 2, result.stderr
    # A fresh tracking database makes MLflow log its table creation on stderr; nothing else may be there.
    ours = [line for line in result.stderr.splitlines() if " INFO mlflow." not in line]
    assert ours == [f"error: {bad_predictions[2]}: results[0] (image_id 7001): {MESSAGE}"]
    assert "Traceback" not in result.stdout + result.stderr
    assert run.info.status == "FAILED"
    assert run.data.tags["error"].startswith("EvaluationInputError") and MESSAGE in run.data.tags["error"]


def test_hydra_full_error_keeps_the_traceback(cli, bad_predictions):
    result, run = _evaluate(cli, *bad_predictions, "bad_input_full", env={"HYDRA_FULL_ERROR": "1"})
    assert result.returncode == 1
    assert "Traceback" in result.stderr and f"EvaluationInputError: {bad_predictions[2]}" in result.stderr
    assert run.info.status == "FAILED"
