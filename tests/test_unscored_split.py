"""A split published without ground truth (the challenge's ``challenge_public.json``): read, localized and
exported, never scored; a split that must be scored and has none fails before any work."""

from __future__ import annotations

import json
import zipfile

import pytest

from synloc_exp.data import SynLocDataset, check_layout
from synloc_exp.evaluation import EvaluationInputError, evaluate
from synloc_exp.evaluation.inputs import load_gt


@pytest.fixture
def release(tmp_path, make_split, coco):
    """A root with ``val.json`` (ground truth) and ``challenge_public.json`` (the same frames, no annotations)."""
    make_split(tmp_path, "val")
    public = coco()
    del public["annotations"]
    make_split(tmp_path, "challenge")
    (tmp_path / "annotations" / "challenge.json").rename(tmp_path / "annotations" / "challenge_public.json")
    (tmp_path / "annotations" / "challenge_public.json").write_text(json.dumps(public))
    return tmp_path


def _results(data) -> list[dict]:
    """One detection per ground-truth person at its own position (a perfect detector)."""
    return [
        {"image_id": a["image_id"], "category_id": 1, "score": 0.9, "position_on_pitch": a["position_on_pitch"]}
        for a in data["annotations"]
    ]


def test_the_dataset_reads_a_split_without_ground_truth(release):
    files = {"challenge": "challenge_public.json"}
    dataset = SynLocDataset(release, "challenge", annotation_files=files)
    assert not dataset.has_ground_truth and len(dataset) == 2
    assert all(dataset.annotations(i) == [] for i in range(len(dataset)))
    assert SynLocDataset(release, "val").has_ground_truth
    with pytest.raises(ValueError, match=r"challenge_public\.json.*'annotations'.*train"):
        dataset.require_ground_truth("train the detector on")


def test_layout_check_names_the_file_it_expects(release):
    check_layout(release, ["val", "challenge"], annotation_files={"challenge": "challenge_public.json"})
    with pytest.raises(FileNotFoundError, match=r"annotations/challenge\.json.*holds challenge_public\.json"):
        check_layout(release, ["challenge"])


def test_scoring_a_split_without_ground_truth_is_refused(release):
    path = release / "annotations" / "challenge_public.json"
    with pytest.raises(EvaluationInputError, match=r"challenge_public\.json.*without it.*server"):
        evaluate({"challenge": path}, {"challenge": []})
    assert load_gt(path, scoring=False).data["annotations"] == []


def test_evaluate_task_exports_the_challenge_at_the_val_threshold_and_scores_val_only(release, cli, tmp_path):
    val = json.loads((release / "annotations" / "val.json").read_text())
    (tmp_path / "val.json").write_text(json.dumps(_results(val)))
    challenge = [{**r, "score": 0.7} for r in _results(val)]  # the same frames: any positions will do
    (tmp_path / "challenge.json").write_text(json.dumps(challenge))
    common = ["task=evaluate", "data=synloc", f"data.root={release}", "logger=none", "split=challenge"]
    refused = cli(*common, f"task.predictions={tmp_path / 'challenge.json'}", cwd=tmp_path)
    assert refused.returncode == 2 and "challenge_public.json" in refused.stderr and "Traceback" not in refused.stderr
    zip_path = tmp_path / "submission.zip"
    run = tmp_path / "run"
    done = cli(
        *common,
        f"task.predictions={tmp_path / 'challenge.json'}",
        f"task.val_predictions={tmp_path / 'val.json'}",
        f"task.submission={zip_path}",
        f"hydra.run.dir={run}",
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    metrics = json.loads((run / "metrics.json").read_text())
    # A perfect detector on val: the threshold is the best F1's, midway below its one score (0.9 -> 0.45).
    assert metrics["val/map_locsim"] == pytest.approx(1.0) and metrics["val/score_threshold"] == pytest.approx(0.45)
    assert not [k for k in metrics if k.startswith("challenge/")]
    with zipfile.ZipFile(zip_path) as archive:
        assert json.loads(archive.read("metadata.json"))["score_threshold"] == pytest.approx(0.45)
        assert len(json.loads(archive.read("results.json"))) == len(challenge)
