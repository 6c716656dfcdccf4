"""mAP-LocSim and box AP against golden values from the SynLoc devkit (tools/make_locsim_fixtures.py).

The fixtures were produced by ``sskit.coco.LocSimCOCOeval`` / ``BBoxLocSimCOCOeval`` (sskit 0.6.0 on
xtcocotools 1.14.3, numpy 1.26) and xtcocotools' box COCOeval, on a ground truth in the release's format
(nested keypoints, no iscrowd, ids from 0) on the real example camera; and, from a generator of their own,
on a ground truth with what the devkit ignores (gt_crowd.json): crowds, an area outside COCO's "all" range,
frames of crowds only and frames without people, and people with an ``ignore: 1`` field, which the devkit
does not read (they count as people).
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from synloc_exp.evaluation import evaluate_bbox_surrogate, evaluate_boxes, evaluate_locsim, match_locsim
from synloc_exp.evaluation.locsim import DEVKIT_STATS_INDEX

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "locsim"
GT_PATH = FIXTURES / "gt.json"
CASES = json.loads((FIXTURES / "cases.json").read_text())["cases"]
LOCSIM_CASES = [c for c in CASES if "stats" in c]
CROWD_GT_PATH = FIXTURES / "gt_crowd.json"
CROWD_CASES = json.loads((FIXTURES / "cases_crowd.json").read_text())["cases"]
CROWD_LOCSIM_CASES = [c for c in CROWD_CASES if "stats" in c]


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


def _assert_devkit_stats(ours, case) -> None:
    expected = {key: case["stats"][i] for key, i in DEVKIT_STATS_INDEX.items()}
    for key, value in expected.items():
        np.testing.assert_allclose(ours[key], value, rtol=0, atol=_tolerance(case), equal_nan=True, err_msg=key)


@pytest.mark.parametrize("backend", ["vectorized", "pycocotools"])
@pytest.mark.parametrize("case", LOCSIM_CASES, ids=[c["name"] for c in LOCSIM_CASES])
def test_locsim_equals_the_devkit(case, backend):
    _assert_devkit_stats(_evaluate(case, str(GT_PATH), backend), case)


def test_the_crowd_fixtures_cover_the_required_cases():
    gt = json.loads(CROWD_GT_PATH.read_text())
    anns = gt["annotations"]
    n_images = len(gt["images"])
    crowd = np.array([a.get("iscrowd", 0) == 1 for a in anns])
    image = np.array([a["image_id"] for a in anns])
    people = np.bincount(image[~crowd], minlength=n_images)
    crowds = np.bincount(image[crowd], minlength=n_images)
    assert any("iscrowd" not in a for a in anns) and any(a.get("iscrowd") == 0 for a in anns)
    assert any(a.get("ignore") == 1 and not a.get("iscrowd") for a in anns), "the devkit does not read 'ignore'"
    assert any(a["area"] < 0 for a in anns), "an area outside COCO's 'all' range"
    assert ((people > 0) & (crowds > 0)).any(), "people and crowds in one frame"
    noisy = next(c for c in CROWD_LOCSIM_CASES if c["name"] == "crowd_position_tau1")
    detected = np.bincount([r["image_id"] for r in noisy["results"]], minlength=n_images) > 0
    only_crowds = (people == 0) & (crowds > 0)
    assert (only_crowds & detected).any() and (only_crowds & ~detected).any(), "frames of crowds only"
    no_people = (people == 0) & (crowds == 0)
    assert (no_people & detected).any() and (no_people & ~detected).any(), "frames without people"
    _, matched = match_locsim(gt, noisy["results"], tau=1.0, keep_ignored=True)
    absorbed = np.bincount(matched, minlength=len(anns))
    assert (absorbed[crowd] > 1).any(), "a crowd absorbs several detections"
    assert (absorbed[~crowd] <= 1).all()
    assert {c["tau"] for c in CROWD_LOCSIM_CASES} == {1, 5}
    assert any(c["score_threshold"] is not None for c in CROWD_LOCSIM_CASES)
    assert any(c["position_from_keypoint_index"] is not None for c in CROWD_LOCSIM_CASES)
    assert any(c["bbox_surrogate"] for c in CROWD_LOCSIM_CASES)


@pytest.mark.parametrize("backend", ["vectorized", "pycocotools"])
@pytest.mark.parametrize("case", CROWD_LOCSIM_CASES, ids=[c["name"] for c in CROWD_LOCSIM_CASES])
def test_locsim_with_crowds_and_ignored_ground_truth_equals_the_devkit(case, backend):
    _assert_devkit_stats(_evaluate(case, str(CROWD_GT_PATH), backend), case)


def test_the_devkit_ignores_detections_on_crowds_but_counts_crowds_in_frame_accuracy():
    """What the crowd fixtures pin: a detection on a crowd (however many) is neither a true nor a false
    positive, so AP stays 1; frame accuracy counts a crowd as one person and every detection matched to it."""
    stats = {c["name"]: c["stats"] for c in CROWD_LOCSIM_CASES}
    assert stats["crowd_perfect_tau1"][0] == 1.0 and stats["crowd_perfect_tau1"][16] == 1.0
    assert stats["crowd_absorbed_tau1"][0] == 1.0 and stats["crowd_absorbed_tau1"][16] < 0.5
    assert stats["crowd_on_ignored_tau1"][0] == 0.0
    assert stats["crowd_empty_tau1"][16] == 0.0, "a frame of crowds only without detections is wrong"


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


@pytest.mark.parametrize(
    ("gt_path", "cases", "name"), [(GT_PATH, CASES, "boxes"), (CROWD_GT_PATH, CROWD_CASES, "crowd_boxes")]
)
def test_box_ap_equals_xtcocotools(gt_path, cases, name):
    case = next(c for c in cases if c["name"] == name)
    ours = evaluate_boxes(str(gt_path), case["results"])
    np.testing.assert_allclose(list(ours.values()), case["box_stats"], rtol=0, atol=1e-12)


def test_match_locsim_leaves_out_matches_to_crowds():
    gt = json.loads((FIXTURES / "gt_crowd.json").read_text())
    crowd = {k for k, a in enumerate(gt["annotations"]) if a.get("iscrowd")}
    perfect = [
        {"image_id": a["image_id"], "category_id": 1, "score": 1.0, "position_on_pitch": a["position_on_pitch"]}
        for a in gt["annotations"]
    ]
    results, annotations = match_locsim(gt, perfect)
    assert len(results) == len(set(annotations.tolist())) and not crowd & set(annotations.tolist())
    assert len(annotations) > 0
