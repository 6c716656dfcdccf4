"""mAP-LocSim and box AP against golden values from the SynLoc devkit (tools/make_locsim_fixtures.py).

The fixtures were produced by ``sskit.coco.LocSimCOCOeval`` / ``BBoxLocSimCOCOeval`` (sskit 0.6.0 on
xtcocotools 1.14.3, numpy 1.26) and xtcocotools' box COCOeval, on a ground truth in the release's format
(nested keypoints, no iscrowd, ids from 0) on the real example camera.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from synloc_exp.evaluation import evaluate_bbox_surrogate, evaluate_boxes, evaluate_locsim
from synloc_exp.evaluation.locsim import DEVKIT_STATS_INDEX

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "locsim"
GT_PATH = FIXTURES / "gt.json"
CASES = json.loads((FIXTURES / "cases.json").read_text())["cases"]
LOCSIM_CASES = [c for c in CASES if "stats" in c]


def _evaluate(case, gt, backend):
    kwargs = {"tau": case["tau"], "score_threshold": case["score_threshold"], "backend": backend}
    if case["bbox_surrogate"]:
        return evaluate_bbox_surrogate(gt, case["results"], **kwargs)
    return evaluate_locsim(
        gt, case["results"], position_from_keypoint_index=case["position_from_keypoint_index"], **kwargs
    )


def _tolerance(case) -> float:
    # Ray-cast positions: the devkit casts normalized pixels to float32 and ray-casts in float32 (torch).
    ray_cast = case["bbox_surrogate"] or case["position_from_keypoint_index"] is not None
    return 1e-6 if ray_cast else 1e-9


def test_the_fixtures_cover_the_required_cases():
    names = {c["name"] for c in LOCSIM_CASES}
    assert {c["tau"] for c in LOCSIM_CASES} == {1, 5}
    assert any(c["score_threshold"] is None for c in LOCSIM_CASES)
    assert any(c["score_threshold"] is not None for c in LOCSIM_CASES)
    assert any(c["position_from_keypoint_index"] is not None for c in LOCSIM_CASES)
    assert any(c["bbox_surrogate"] for c in LOCSIM_CASES)
    assert {"perfect_tau1", "hopeless_tau1", "empty_tau1"} <= names
    gt = json.loads(GT_PATH.read_text())
    assert min(a["id"] for a in gt["annotations"]) == 0
    assert "iscrowd" not in gt["annotations"][0] and isinstance(gt["annotations"][0]["keypoints"][0], list)
    per_image = np.bincount([a["image_id"] for a in gt["annotations"]], minlength=len(gt["images"]))
    assert (per_image == 0).any(), "an image without people"
    heavy = np.bincount([r["image_id"] for r in LOCSIM_CASES[0]["results"]])
    assert heavy.max() > 100, "an image over the 100-detection cap"


@pytest.mark.parametrize("backend", ["vectorized", "pycocotools"])
@pytest.mark.parametrize("case", LOCSIM_CASES, ids=[c["name"] for c in LOCSIM_CASES])
def test_locsim_equals_the_devkit(case, backend):
    ours = _evaluate(case, str(GT_PATH), backend)
    expected = {key: case["stats"][i] for key, i in DEVKIT_STATS_INDEX.items()}
    for key, value in expected.items():
        np.testing.assert_allclose(ours[key], value, rtol=0, atol=_tolerance(case), equal_nan=True, err_msg=key)


def test_a_loaded_dict_in_release_form_gives_the_same_numbers_and_is_not_modified():
    gt = json.loads(GT_PATH.read_text())  # nested keypoints, no iscrowd
    case = next(c for c in LOCSIM_CASES if c["name"] == "keypoint_tau1")
    gt_before, results_before = copy.deepcopy(gt), copy.deepcopy(case["results"])
    ours = _evaluate(case, gt, "vectorized")
    assert ours["map_locsim"] == pytest.approx(case["stats"][0], abs=1e-6)
    assert gt == gt_before and case["results"] == results_before


def test_perfect_and_hopeless_fixtures_are_what_they_claim():
    perfect = next(c for c in LOCSIM_CASES if c["name"] == "perfect_tau1")
    hopeless = next(c for c in LOCSIM_CASES if c["name"] == "hopeless_tau1")
    assert perfect["stats"][0] == 1.0 and perfect["stats"][16] == 1.0
    assert hopeless["stats"][0] == 0.0


def test_box_ap_equals_xtcocotools():
    case = next(c for c in CASES if c["name"] == "boxes")
    ours = evaluate_boxes(str(GT_PATH), case["results"])
    np.testing.assert_allclose(list(ours.values()), case["box_stats"], rtol=0, atol=1e-12)
