"""Bad predictions (issue #15 item 9): validated once, up front, for exactly what the requested metrics read,
with messages naming the file, the entry and the field; fields no metric reads are not rejected."""

from __future__ import annotations

import copy
import importlib
import json
import logging
import re
from pathlib import Path

import numpy as np
import pytest

from synloc_exp.evaluation import EvaluationInputError, evaluate, evaluate_boxes, evaluate_locsim

# The modules, not the functions of the same name that the package exports.
evaluate_module = importlib.import_module("synloc_exp.evaluation.evaluate")
inputs_module = importlib.import_module("synloc_exp.evaluation.inputs")

GT_PATH = Path(__file__).resolve().parent / "fixtures" / "locsim" / "gt.json"


def flat(keypoints) -> list[float]:
    return [float(x) for point in keypoints for x in point] if isinstance(keypoints[0], list) else list(keypoints)


@pytest.fixture(scope="module")
def gt() -> dict:
    return json.loads(GT_PATH.read_text())


@pytest.fixture
def predictions(gt) -> list[dict]:
    """One prediction at each ground truth: position, both keypoints and the box (everything allows every metric)."""
    return [
        {
            "image_id": a["image_id"],
            "category_id": 1,
            "score": round(0.5 + 0.4 * (k % 7) / 6, 3),
            "position_on_pitch": list(a["position_on_pitch"]),
            "keypoints": flat(a["keypoints"]),
            "bbox": list(a["bbox"]),
        }
        for k, a in enumerate(gt["annotations"])
    ]


def write(tmp_path: Path, results, name: str = "predictions.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(results))
    return path


def run(path: Path, **kwargs):
    return evaluate({"val": GT_PATH}, {"val": path}, **kwargs)


def message(path: Path, index: int, results: list[dict], field: str, expected: str, got: str) -> str:
    return re.escape(
        f"{path}: results[{index}] (image_id {results[index]['image_id']}): field {field!r}: expected {expected}, "
        f"got {got}"
    )


# ---- messages name the file --------------------------------------------------------------------------------
def test_messages_name_the_predictions_file_not_results(tmp_path, predictions):
    predictions[4]["position_on_pitch"] = None
    path = write(tmp_path, predictions)
    with pytest.raises(
        EvaluationInputError, match="^" + message(path, 4, predictions, "position_on_pitch", "[x, y] in metres", "None")
    ):
        run(path)


def test_a_ground_truth_file_is_named_in_its_messages(tmp_path, gt, predictions):
    broken = copy.deepcopy(gt)
    broken["annotations"][2]["position_on_pitch"] = [1.0, "2"]
    gt_path = write(tmp_path, broken, "gt.json")
    ann_id = broken["annotations"][2]["id"]
    expected = re.escape(
        f"{gt_path}: annotations[2] (id {ann_id}): field 'position_on_pitch': expected [x, y] in metres"
    )
    with pytest.raises(EvaluationInputError, match="^" + expected):
        evaluate({"val": gt_path}, {"val": write(tmp_path, predictions)})


# ---- score ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("score", "shown"), [("0.9", "'0.9'"), (True, "True"), (None, "None"), (float("inf"), "inf")])
def test_a_score_must_be_a_real_finite_number(tmp_path, predictions, score, shown):
    """numpy turns "0.9" into 0.9 and True into 1.0: LocSim scored them while pycocotools failed on the string."""
    predictions[3]["score"] = score
    path = write(tmp_path, predictions)
    with pytest.raises(
        EvaluationInputError, match="^" + message(path, 3, predictions, "score", "a finite number", shown)
    ):
        run(path, boxes=False, bbox_surrogate=False, consistency=False)
    with pytest.raises(EvaluationInputError, match=r"results\[3\].*'score'"):
        evaluate_locsim(GT_PATH, predictions)


@pytest.mark.parametrize("image_id", [True, 1.0, "1"])
def test_an_image_id_must_be_an_integer(tmp_path, predictions, image_id):
    predictions[5]["image_id"] = image_id
    path = write(tmp_path, predictions)
    with pytest.raises(
        EvaluationInputError, match=re.escape(f"{path}: results[5]") + r".*'image_id': expected an integer"
    ):
        run(path)


# ---- boxes -------------------------------------------------------------------------------------------------
def test_a_result_without_bbox_fails_clearly_not_with_key_error(tmp_path, predictions):
    """results[0] has a box, so COCO's loadRes (the devkit) reads every detection's area from its box."""
    del predictions[6]["bbox"]
    path = write(tmp_path, predictions)
    with pytest.raises(EvaluationInputError, match=re.escape(f"{path}: results[6]") + r".*field 'bbox'.*got <missing>"):
        run(path)


def test_boxes_auto_skips_box_metrics_with_a_warning_when_some_results_lack_a_bbox(tmp_path, predictions, caplog):
    del predictions[0]["bbox"]  # the area comes from the keypoints, as in loadRes: LocSim does not need boxes
    path = write(tmp_path, predictions)
    with caplog.at_level(logging.WARNING):
        out = run(path, boxes="auto", bbox_surrogate="auto", consistency=False)
    assert "val/map_locsim" in out.metrics
    assert not any(k.startswith(("val/box_", "val/bbox_surrogate_")) for k in out.metrics)
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("boxes not computed on val" in m and "results[0]" in m for m in warned), warned
    with pytest.raises(EvaluationInputError, match=r"boxes=true.*results\[0\]"):
        run(path, boxes=True, consistency=False)


@pytest.mark.parametrize("box", [[10.0, 10.0, -5.0, 20.0], [10.0, 10.0, 5.0, float("nan")], [10.0, 10.0, 5.0]])
def test_a_bad_box_is_rejected_when_boxes_are_scored(tmp_path, predictions, box):
    predictions[7]["bbox"] = box
    path = write(tmp_path, predictions)
    expected = re.escape(f"{path}: results[7]") + r".*field 'bbox': expected \[x, y, w, h\]"
    with pytest.raises(EvaluationInputError, match=expected):
        run(path, boxes=True, bbox_surrogate=False, consistency=False)
    with pytest.raises(EvaluationInputError, match=expected):
        run(path, boxes=False, bbox_surrogate=True, consistency=False)
    with pytest.raises(EvaluationInputError, match=r"results\[7\].*'bbox'"):
        evaluate_boxes(GT_PATH, predictions)


def test_a_negative_box_is_not_rejected_when_no_box_metric_is_computed(tmp_path, predictions):
    """Its area only sets COCO's ignore flag, as the devkit sets it: nothing to reject."""
    predictions[7]["bbox"] = [10.0, 10.0, -5.0, 20.0]
    out = run(write(tmp_path, predictions), boxes=False, bbox_surrogate=False, consistency=False)
    assert out.metrics["val/map_locsim"] == pytest.approx(1.0)


# ---- empty list ----------------------------------------------------------------------------------------------
def test_an_empty_predictions_list_is_scored_with_a_warning_naming_the_file(tmp_path, caplog):
    path = write(tmp_path, [])
    with caplog.at_level(logging.WARNING):
        out = run(path)
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(str(path) in m and "no predictions" in m for m in warned), warned
    expected = evaluate_locsim(GT_PATH, [], score_threshold=out.threshold)
    assert out.metrics["val/map_locsim"] == expected["map_locsim"] == 0.0
    assert out.metrics["val/recall"] == expected["recall"]  # as the devkit defines it for no detections


# ---- keypoints: only validated where scored ---------------------------------------------------------------
def test_a_nan_keypoint_passes_when_positions_are_scored(tmp_path, predictions, caplog):
    predictions[2]["keypoints"][0] = float("nan")
    path = write(tmp_path, predictions)
    with caplog.at_level(logging.WARNING):
        out = run(path)  # consistency "auto": the pelvis keypoint is not finite, so it is skipped
    assert out.metrics["val/map_locsim"] == pytest.approx(1.0)
    assert not any(k.startswith("val/gc_") for k in out.metrics)
    assert any("geometric_consistency not computed" in r.getMessage() for r in caplog.records)
    assert evaluate_locsim(GT_PATH, predictions)["map_locsim"] == pytest.approx(1.0)
    with pytest.raises(EvaluationInputError, match=r"geometric_consistency=true.*results\[2\].*'keypoints'"):
        run(path, consistency=True)
    expected = re.escape(f"{path}: results[2]") + r".*'keypoints'.*finite keypoint 0"
    with pytest.raises(EvaluationInputError, match=expected):
        run(path, position_from_keypoint_index=0)
    assert run(path, position_from_keypoint_index=1, consistency=False).metrics["val/map_locsim"] > 0.9


# ---- once, up front -----------------------------------------------------------------------------------------
def test_every_input_is_validated_before_any_metric_is_computed(tmp_path, predictions, monkeypatch):
    """A field only the last metric reads (the pelvis keypoint, for the consistency) fails before box AP runs."""
    predictions[9]["keypoints"][1] = float("inf")
    calls = []
    monkeypatch.setattr(evaluate_module, "evaluate_boxes", lambda *a, **k: calls.append(a) or {})
    with pytest.raises(EvaluationInputError, match=r"results\[9\].*'keypoints'"):
        run(write(tmp_path, predictions), boxes=True, consistency=True)
    assert calls == []


def test_the_evaluate_task_reads_each_file_once_and_names_it(tmp_path, predictions, monkeypatch):
    from synloc_exp.orchestration.config import compose
    from synloc_exp.orchestration.tracking import NullTracker
    from synloc_exp.tasks.evaluate import run as run_task

    reads = []
    real = inputs_module.read_json
    monkeypatch.setattr(inputs_module, "read_json", lambda p: reads.append(str(p)) or real(p))

    def cfg(path: Path, out: str):
        overrides = ["task=evaluate", f"task.gt={GT_PATH}", f"task.predictions={path}", "logger=none"]
        return compose(
            [*overrides, f"paths.output_dir={tmp_path / out}", f"task.submission={tmp_path / out / 's.zip'}"]
        )

    path = write(tmp_path, predictions)
    metrics = run_task(cfg(path, "ok"), NullTracker())
    assert metrics["val/map_locsim"] == pytest.approx(1.0) and "val/box_AP" in metrics and "val/gc_pearson" in metrics
    assert reads.count(str(path)) == 1 and reads.count(str(GT_PATH)) == 1, reads

    predictions[1]["score"] = "0.9"
    bad = write(tmp_path, predictions, "bad.json")
    with pytest.raises(
        EvaluationInputError, match="^" + message(bad, 1, predictions, "score", "a finite number", "'0.9'")
    ):
        run_task(cfg(bad, "bad"), NullTracker())


def test_a_gt_file_and_its_dict_give_the_same_numbers(tmp_path, gt, predictions):
    for k in range(0, len(predictions), 3):
        predictions[k]["position_on_pitch"] = list(np.add(predictions[k]["position_on_pitch"], 0.4))
    from_file = evaluate_locsim(GT_PATH, write(tmp_path, predictions), tau=1.0)
    from_dict = evaluate_locsim(copy.deepcopy(gt), predictions, tau=1.0)
    assert from_file == from_dict
