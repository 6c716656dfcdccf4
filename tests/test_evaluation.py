"""mAP-LocSim invariants, the vectorized evaluator against the pycocotools port and (when a devkit venv
exists) the devkit on random cases, crowds, the two pycocotools traps, input errors, box AP, the val-to-test
protocol and the Codabench export."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from synloc_exp.evaluation import (
    LOCSIM_KEYS,
    LOCSIM_THRESHOLDS,
    EvaluationInputError,
    apply_val_threshold,
    evaluate_boxes,
    evaluate_locsim,
    export_submission,
    locsim,
    match_locsim,
    read_submission,
    val_score_threshold,
)
from synloc_exp.evaluation.locsim import DEVKIT_STATS_INDEX

HYPOTHESIS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
# The devkit's venv (numpy < 2: `make devkit-venv`) and the script that scores cases in it.
DEVKIT_PYTHON = Path(os.environ.get("SYNLOC_DEVKIT_PYTHON", "/tmp/venv-devkit/bin/python"))
DEVKIT_SCORER = Path(__file__).resolve().parents[1] / "tools" / "make_locsim_fixtures.py"


def scene(gt_xy: list[list[tuple[float, float]]], first_ann_id: int = 0) -> dict:
    """A ground truth with one image per entry of ``gt_xy`` (ids from 0) and people at those positions."""
    images, anns = [], []
    for image_id, people in enumerate(gt_xy):
        images.append({"id": image_id, "file_name": f"{image_id:06d}.jpg", "width": 64, "height": 48})
        for x, y in people:
            anns.append(
                {
                    "id": first_ann_id + len(anns),
                    "image_id": image_id,
                    "category_id": 1,
                    "bbox": [1.0, 1.0, 10.0, 20.0],
                    "area": 150.0,
                    "position_on_pitch": [x, y],
                }
            )
    return {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "person"}]}


def detection(image_id: int, xy, score: float) -> dict:
    return {
        "image_id": image_id,
        "category_id": 1,
        "score": float(score),
        "position_on_pitch": [float(xy[0]), float(xy[1])],
    }


def grid_people(n: int, spacing: float) -> list[tuple[float, float]]:
    return [(spacing * (k % 5), spacing * (k // 5)) for k in range(n)]


def assert_same(a: dict, b: dict) -> None:
    for key in LOCSIM_KEYS:
        np.testing.assert_allclose(a[key], b[key], rtol=0, atol=1e-12, equal_nan=True, err_msg=key)


# ---- invariants -----------------------------------------------------------------------------------------
@HYPOTHESIS
@given(
    counts=st.lists(st.integers(0, 7), min_size=1, max_size=5),
    tau=st.sampled_from([1.0, 5.0, 0.3]),
    seed=st.integers(0, 2**31 - 1),
)
def test_a_perfect_prediction_scores_one(counts, tau, seed):
    rng = np.random.default_rng(seed)
    gt = scene([[tuple(p) for p in rng.uniform(-50, 50, (n, 2))] for n in counts])
    results = [detection(a["image_id"], a["position_on_pitch"], rng.uniform(0.1, 1)) for a in gt["annotations"]]
    stats = evaluate_locsim(gt, results, tau=tau)
    if not gt["annotations"]:
        assert stats["map_locsim"] == -1.0  # COCO's "no ground truth"
        return
    for key in ("map_locsim", "ap50_locsim", "ap75_locsim", "ar_locsim", "precision", "recall", "f1"):
        assert stats[key] == pytest.approx(1.0, abs=1e-12), key
    assert stats["frame_accuracy"] == 1.0


@HYPOTHESIS
@given(
    n=st.integers(1, 12),
    tau=st.floats(0.2, 6.0),
    angle=st.floats(0, 2 * math.pi),
    level=st.sampled_from([0.05, 0.52, 0.63, 0.775, 0.97]),
)
def test_shifting_every_prediction_sets_its_locsim(n, tau, angle, level):
    """A shift of tau metres gives LocSim 0.05; a shift giving LocSim s matches at every threshold <= s."""
    people = grid_people(n, spacing=10 * tau)
    gt = scene([people])
    distance = tau * math.sqrt(math.log(level) / math.log(0.05))
    shift = distance * np.array([math.cos(angle), math.sin(angle)])
    results = [detection(0, np.add(p, shift), 0.9 - 0.01 * k) for k, p in enumerate(people)]
    dist2 = ((np.asarray([r["position_on_pitch"] for r in results]) - np.asarray(people)) ** 2).sum(1)
    np.testing.assert_allclose(locsim(dist2, tau), level, rtol=1e-9)
    if level == 0.05:
        np.testing.assert_allclose(locsim(np.array([tau**2]), tau), 0.05, rtol=1e-12)
    stats = evaluate_locsim(gt, results, tau=tau)
    matched = int((LOCSIM_THRESHOLDS <= level).sum())
    assert stats["map_locsim"] == pytest.approx(matched / len(LOCSIM_THRESHOLDS), abs=1e-9)
    assert stats["ap50_locsim"] == pytest.approx(1.0 if level >= 0.5 else 0.0, abs=1e-12)
    assert len(match_locsim(gt, results, tau=tau)[0]) == (n if level >= 0.5 else 0)


def random_case(rng: np.random.Generator, n_images: int, tie_scores: bool):
    """People in 20 x 20 m (some frames empty), some of them crowds (up to three detections each) or outside
    COCO's area range, some with the ``ignore`` field COCO does not read; detections near most, false
    positives, scores tied or not."""
    people = [[tuple(p) for p in rng.uniform(0, 20, (rng.integers(0, 9), 2))] for _ in range(n_images)]
    gt = scene(people)
    for ann in gt["annotations"]:
        draw = rng.random()
        if draw < 0.15:
            ann["area"] = -1.0  # outside COCO's "all" range: an ignored ground truth
        elif draw < 0.3:
            ann["iscrowd"] = 1
        elif draw < 0.4:
            ann |= {"iscrowd": 0, "ignore": 1}
    crowd = {a["id"] for a in gt["annotations"] if a.get("iscrowd")}
    results = []
    for ann in gt["annotations"]:
        for _ in range(rng.integers(0, 4) if ann["id"] in crowd else 1):
            if rng.random() < 0.8:
                xy = np.add(ann["position_on_pitch"], rng.normal(0, rng.uniform(0.05, 1.2), 2))
                results.append(detection(ann["image_id"], xy, 0))
    for image_id in range(n_images):
        for _ in range(rng.integers(0, 5)):
            results.append(detection(image_id, rng.uniform(0, 20, 2), 0))
    scores = (
        rng.integers(0, 6, len(results)) / 5 if tie_scores else rng.permutation(len(results)) / max(len(results), 1)
    )
    for r, s in zip(results, scores, strict=True):
        r["score"] = float(s)
    rng.shuffle(results)
    return gt, results


@HYPOTHESIS
@given(seed=st.integers(0, 2**31 - 1), n_images=st.integers(1, 6), tau=st.sampled_from([1.0, 5.0]))
def test_permuting_the_detections_changes_nothing(seed, n_images, tau):
    rng = np.random.default_rng(seed)
    gt, results = random_case(rng, n_images, tie_scores=False)
    base = evaluate_locsim(gt, results, tau=tau)
    shuffled = [results[k] for k in rng.permutation(len(results))]
    assert_same(base, evaluate_locsim(gt, shuffled, tau=tau))


# The random scenes both backend comparisons draw (against the pycocotools port, and against the devkit).
RANDOM_CASE_ARGS = {
    "seed": st.integers(0, 2**31 - 1),
    "n_images": st.integers(1, 6),
    "tau": st.sampled_from([1.0, 5.0]),
    "ties": st.booleans(),
    "threshold": st.sampled_from([None, 0.0, 0.4, 0.95, 2.0]),
}


@HYPOTHESIS
@given(**RANDOM_CASE_ARGS)
def test_vectorized_equals_the_pycocotools_port(seed, n_images, tau, ties, threshold):
    """Random scenes, tied scores (the stable order decides), images with no GT or no detections, ignored GT
    and crowds."""
    gt, results = random_case(np.random.default_rng(seed), n_images, tie_scores=ties)
    fast = evaluate_locsim(gt, results, tau=tau, score_threshold=threshold)
    reference = evaluate_locsim(gt, results, tau=tau, score_threshold=threshold, backend="pycocotools")
    assert_same(fast, reference)


@pytest.mark.devkit
@pytest.mark.skipif(not DEVKIT_PYTHON.exists(), reason=f"no devkit venv at {DEVKIT_PYTHON} (make devkit-venv)")
def test_both_backends_equal_the_devkit_on_random_cases(tmp_path):
    """The cases of the test above, scored by the devkit itself in its venv: all in one subprocess (its
    imports take seconds), so hypothesis only draws them, and a failure names the drawn arguments."""
    cases = []

    @settings(max_examples=25, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
    @given(**RANDOM_CASE_ARGS)
    def draw(seed, n_images, tau, ties, threshold):
        gt, results = random_case(np.random.default_rng(seed), n_images, tie_scores=ties)
        assume(gt["annotations"] or results)  # nothing evaluated: the devkit divides by zero
        drawn = {"seed": seed, "n_images": n_images, "tau": tau, "ties": ties, "threshold": threshold}
        cases.append({"gt": gt, "results": results, "tau": tau, "score_threshold": threshold, "drawn": drawn})

    draw()
    path = tmp_path / "cases.json"
    path.write_text(json.dumps(cases))
    run = subprocess.run(
        [str(DEVKIT_PYTHON), str(DEVKIT_SCORER), "--score-cases", str(path)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    devkit = json.loads(run.stdout.strip().splitlines()[-1])
    assert len(devkit) == len(cases) >= 20
    assert any(a.get("iscrowd") for c in cases for a in c["gt"]["annotations"])
    for case, stats in zip(cases, devkit, strict=True):
        for backend in ("vectorized", "pycocotools"):
            ours = evaluate_locsim(
                case["gt"], case["results"], tau=case["tau"], score_threshold=case["score_threshold"], backend=backend
            )
            for key, i in DEVKIT_STATS_INDEX.items():
                np.testing.assert_allclose(
                    ours[key], stats[i], rtol=0, atol=1e-12, equal_nan=True, err_msg=f"{key} {backend} {case['drawn']}"
                )


def test_ties_in_locsim_go_to_the_last_ground_truth_as_in_coco():
    """Two ground truths at the same distance: COCO's `>=` update keeps the later one."""
    gt = scene([[(0.0, 0.0), (2.0, 0.0)]])
    results = [detection(0, (1.0, 0.0), 0.9), detection(0, (0.0, 0.0), 0.8)]
    # tau large enough that LocSim(1 m) >= 0.95: the first detection takes the second GT, the second the first.
    tau = 30.0
    dt, ann = match_locsim(gt, results, tau=tau, locsim_threshold=0.95)
    assert dict(zip(dt.tolist(), ann.tolist(), strict=True)) == {0: 1, 1: 0}
    assert_same(evaluate_locsim(gt, results, tau=tau), evaluate_locsim(gt, results, tau=tau, backend="pycocotools"))


def test_only_the_100_best_detections_of_an_image_count():
    gt = scene([[(0.0, 0.0)]])
    decoys = [detection(0, (40.0 + k, 40.0), 0.9) for k in range(100)]
    hit = detection(0, (0.0, 0.0), 0.5)
    assert evaluate_locsim(gt, decoys + [hit])["recall"] == 0.0
    assert evaluate_locsim(gt, decoys + [hit])["num_detections"] == 100
    assert evaluate_locsim(gt, decoys[:99] + [hit])["ar_locsim"] == 1.0


# ---- crowds and ignored ground truth (as xtcocotools' COCOeval treats them) --------------------------------
@pytest.mark.parametrize("backend", ["vectorized", "pycocotools"])
def test_a_crowd_absorbs_detections_that_are_neither_true_nor_false_positives(backend):
    gt = scene([[(0.0, 0.0), (10.0, 0.0)]])
    gt["annotations"][1]["iscrowd"] = 1
    person = detection(0, (0.0, 0.0), 0.9)
    on_crowd = [detection(0, (10.0 + dx, 0.0), s) for dx, s in ((0.0, 0.8), (0.1, 0.7), (-0.1, 0.6))]
    stats = evaluate_locsim(gt, [person, *on_crowd], score_threshold=0.5, backend=backend)
    assert stats["map_locsim"] == pytest.approx(1.0) and stats["precision"] == pytest.approx(1.0)
    # Frame accuracy counts the crowd as one person and every detection matched to it: 4 != 2.
    assert stats["frame_accuracy"] == 0.0
    assert evaluate_locsim(gt, [person, on_crowd[0]], score_threshold=0.5, backend=backend)["frame_accuracy"] == 1.0
    assert evaluate_locsim(gt, [person], score_threshold=0.5, backend=backend)["frame_accuracy"] == 0.0
    assert match_locsim(gt, [person, *on_crowd], keep_ignored=True)[1].tolist() == [0, 1, 1, 1]


def test_a_detection_goes_to_a_person_before_a_closer_crowd():
    """COCO sorts ignored ground truth last and stops at it once a regular one matched."""
    gt = scene([[(0.0, 0.0), (1.0, 0.0)]])
    gt["annotations"][1]["iscrowd"] = 1
    between = [detection(0, (0.7, 0.0), 0.9)]  # LocSim at tau 5: 0.943 to the person, 0.989 to the crowd
    assert match_locsim(gt, between, tau=5.0, locsim_threshold=0.9, keep_ignored=True)[1].tolist() == [0]
    assert match_locsim(gt, between, tau=5.0, locsim_threshold=0.95, keep_ignored=True)[1].tolist() == [1]
    for backend in ("vectorized", "pycocotools"):
        # Matched to the person at the thresholds up to 0.9 (9 of 10), to the crowd (ignored) at 0.95.
        assert evaluate_locsim(gt, between, tau=5.0, backend=backend)["map_locsim"] == pytest.approx(0.9)


@pytest.mark.parametrize("backend", ["vectorized", "pycocotools"])
def test_the_ignore_field_is_not_read(backend):
    """xtcocotools' ``_prepare`` overwrites ``ignore`` with ``iscrowd``: a person marked ``ignore: 1`` counts."""
    gt = scene([[(0.0, 0.0), (5.0, 0.0)]])
    results = [detection(0, (0.0, 0.0), 0.9)]
    marked = scene([[(0.0, 0.0), (5.0, 0.0)]])
    marked["annotations"][1] |= {"ignore": 1, "iscrowd": 0}
    assert_same(evaluate_locsim(marked, results, backend=backend), evaluate_locsim(gt, results, backend=backend))
    assert evaluate_locsim(marked, results, backend=backend)["ar_locsim"] == pytest.approx(0.5)


# ---- the two pycocotools traps ---------------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["vectorized", "pycocotools"])
def test_ground_truth_id_zero_is_an_ordinary_match(backend):
    """Trap 1: pycocotools' accumulate reads a match to annotation id 0 as "no match"."""
    gt = scene([[(0.0, 0.0)], [(5.0, 5.0)]], first_ann_id=0)
    results = [detection(0, (0.0, 0.0), 0.9), detection(1, (5.0, 5.0), 0.8)]
    stats = evaluate_locsim(gt, results, backend=backend)
    assert stats["map_locsim"] == pytest.approx(1.0)
    assert stats["frame_accuracy"] == 1.0


@pytest.mark.parametrize("backend", ["vectorized", "pycocotools"])
def test_frame_accuracy_counts_only_matched_detections(backend):
    """Trap 2: an unmatched detection above the threshold must not make a frame with one person right."""
    gt = scene([[(0.0, 0.0)], [(0.0, 0.0)], []])
    results = [detection(0, (30.0, 0.0), 0.9), detection(1, (0.0, 0.0), 0.9), detection(2, (3.0, 3.0), 0.1)]
    stats = evaluate_locsim(gt, results, score_threshold=0.5, backend=backend)
    # image 0: 0 matched of 1 (wrong); image 1: right; image 2: no GT, its detection is not a match (right).
    assert stats["frame_accuracy"] == pytest.approx(2 / 3)


def test_images_without_ground_truth_or_detections_do_not_count_in_frame_accuracy():
    gt = scene([[(0.0, 0.0)], [], []])
    stats = evaluate_locsim(gt, [detection(0, (0.0, 0.0), 0.9), detection(1, (9.0, 9.0), 0.1)], score_threshold=0.5)
    assert stats["frame_accuracy"] == 1.0  # images 0 and 1 are right; image 2 (empty) is not counted


# ---- input errors ---------------------------------------------------------------------------------------
def test_results_for_unknown_images_are_rejected():
    gt = scene([[(0.0, 0.0)]])
    with pytest.raises(EvaluationInputError, match=r"image_id.*not in the ground truth.*\b77\b"):
        evaluate_locsim(gt, [detection(77, (0, 0), 0.5)])


@pytest.mark.parametrize(
    ("entry", "field"),
    [
        ({"score": "high"}, "score"),
        ({"score": float("nan")}, "score"),
        ({"position_on_pitch": [1.0]}, "position_on_pitch"),
        ({"position_on_pitch": None}, "position_on_pitch"),
    ],
)
def test_a_bad_result_field_is_named_with_its_index(entry, field):
    gt = scene([[(0.0, 0.0)]])
    results = [detection(0, (0, 0), 0.5), detection(0, (1, 1), 0.4) | entry]
    with pytest.raises(EvaluationInputError, match=rf"results\[1\].*'{field}'"):
        evaluate_locsim(gt, results)


@pytest.mark.parametrize("value", [2, -1, "1", True, 1.0, None])
def test_iscrowd_must_be_0_or_1(value):
    gt = scene([[(0.0, 0.0), (1.0, 1.0)]], first_ann_id=40)
    gt["annotations"][1]["iscrowd"] = value
    message = (
        rf"annotations\[1\] \(id 41\): field 'iscrowd': expected 0 or 1 \(missing: 0\), got {re.escape(repr(value))}"
    )
    for backend in ("vectorized", "pycocotools"):
        with pytest.raises(EvaluationInputError, match=message):
            evaluate_locsim(gt, [detection(0, (0, 0), 0.5)], backend=backend)
    with pytest.raises(EvaluationInputError, match=message):
        evaluate_boxes(gt, [{"image_id": 0, "category_id": 1, "score": 0.5, "bbox": [1.0, 1.0, 10.0, 20.0]}])


def test_keypoint_mode_needs_the_keypoint(tmp_path):
    gt = scene([[(0.0, 0.0)]])
    gt["images"][0] |= {"camera_matrix": np.eye(3, 4).tolist(), "undist_poly": [0.0] * 7 + [1.0, 0.0]}
    bad = {"image_id": 0, "category_id": 1, "score": 0.5, "keypoints": [1.0, 2.0, 1.0]}
    with pytest.raises(EvaluationInputError, match=r"results\[0\].*'keypoints'.*keypoint 1"):
        evaluate_locsim(gt, [bad], position_from_keypoint_index=1)
    good = bad | {"keypoints": [1.0, 2.0, 1.0, 3.0, 4.0, 1.0]}
    del gt["images"][0]["undist_poly"]
    with pytest.raises(EvaluationInputError, match=r"images \(id 0\): field 'undist_poly'"):
        evaluate_locsim(gt, [good], position_from_keypoint_index=1)
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"not": "a list"}))
    with pytest.raises(EvaluationInputError, match="results.json: expected a json list"):
        evaluate_locsim(gt, path)


def test_a_results_file_and_a_list_give_the_same_numbers(tmp_path):
    gt, results = random_case(np.random.default_rng(3), 4, tie_scores=True)
    (tmp_path / "r.json").write_text(json.dumps(results))
    assert_same(evaluate_locsim(gt, results), evaluate_locsim(gt, tmp_path / "r.json"))


# ---- box AP ------------------------------------------------------------------------------------------------
def test_box_ap_of_the_ground_truth_boxes_is_one_with_ids_from_zero():
    gt = scene([[(0.0, 0.0), (1.0, 1.0)], [(2.0, 2.0)]], first_ann_id=0)
    for k, ann in enumerate(gt["annotations"]):
        ann["bbox"] = [5.0 * k, 2.0, 4.0, 9.0]
    results = [
        {"image_id": a["image_id"], "category_id": 1, "score": 0.8, "bbox": a["bbox"]} for a in gt["annotations"]
    ]
    stats = evaluate_boxes(gt, results)
    assert list(stats) == ["AP", "AP50", "AP75", "APs", "APm", "APl", "AR1", "AR10", "AR100", "ARs", "ARm", "ARl"]
    assert stats["AP"] == pytest.approx(1.0) and stats["AR100"] == pytest.approx(1.0)
    worse = evaluate_boxes(gt, [dict(r, bbox=[r["bbox"][0] + 2, 2.0, 4.0, 9.0]) for r in results])
    assert worse["AP"] < 0.5


# ---- protocol and submission -------------------------------------------------------------------------
def test_the_val_threshold_is_applied_unchanged(tmp_path):
    gt, results = random_case(np.random.default_rng(5), 5, tie_scores=False)
    val = evaluate_locsim(gt, results)
    (tmp_path / "metrics.json").write_text(json.dumps({"val/score_threshold": 0.37}))
    assert val_score_threshold(val) == val["score_threshold"]
    assert val_score_threshold(tmp_path / "metrics.json") == 0.37
    test = apply_val_threshold(tmp_path / "metrics.json", gt, results, tau=5.0)
    assert test["score_threshold"] == 0.37
    assert_same(test, evaluate_locsim(gt, results, tau=5.0, score_threshold=0.37))
    with pytest.raises(EvaluationInputError, match="no score threshold"):
        val_score_threshold({"map_locsim": 0.5})


def test_export_submission_writes_the_codabench_zip(tmp_path):
    gt = scene([[(0.0, 0.0)], [(1.0, 1.0)]])
    predictions = [
        detection(0, (0.1, 0.0), 0.9) | {"keypoints": [[1, 2, 1], [3, 4, 1]], "extra": "dropped"},
        detection(1, (1.0, 1.2), 0.4) | {"keypoints": [5, 6, 1, 7, 8, 1]},
    ]
    path = export_submission(
        predictions, tmp_path / "sub.zip", score_threshold=0.25, position_from_keypoint_index=1, gt=gt
    )
    with zipfile.ZipFile(path) as archive:
        assert sorted(archive.namelist()) == ["metadata.json", "results.json"]
    results, metadata = read_submission(path)
    assert metadata == {"score_threshold": 0.25, "position_from_keypoint_index": 1}
    assert results[0]["keypoints"] == [1.0, 2.0, 1.0, 3.0, 4.0, 1.0] and "extra" not in results[0]
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind
    plain = export_submission(predictions[1:], tmp_path / "plain.zip", score_threshold=0.5)
    assert read_submission(plain)[1] == {"score_threshold": 0.5}
    assert_same(
        evaluate_locsim(gt, read_submission(plain)[0], score_threshold=0.5),
        evaluate_locsim(gt, predictions[1:], score_threshold=0.5),
    )
    with pytest.raises(EvaluationInputError, match="not in the ground truth"):
        export_submission([detection(9, (0, 0), 0.5)], tmp_path / "bad.zip", score_threshold=0.5, gt=gt)
    with pytest.raises(EvaluationInputError, match="keypoint 1"):
        export_submission(
            [detection(1, (1.0, 1.2), 0.4)], tmp_path / "bad.zip", score_threshold=0.5, position_from_keypoint_index=1
        )
    assert not (tmp_path / "bad.zip").exists()


def test_box_area_ranges_scale_with_the_frame_size():
    """At 960 px an athlete of 200 px^2 is COCO-small; with the 4K-equivalent ranges it is medium."""
    from synloc_exp.evaluation import evaluate_boxes

    image = {
        "id": 1,
        "file_name": "a.jpg",
        "width": 960,
        "height": 540,
        "camera_matrix": [[1, 0, 0, 0]] * 3,
        "dist_poly": [0.0] * 9,
        "undist_poly": [0.0] * 9,
    }
    ann = {
        "id": 1,
        "image_id": 1,
        "category_id": 1,
        "bbox": [100, 100, 10, 20],
        "area": 200,
        "iscrowd": 0,
        "keypoints": [0] * 6,
        "position_on_pitch": [0, 0],
    }
    gt = {"images": [image], "annotations": [ann], "categories": [{"id": 1, "name": "person"}]}
    results = [{"image_id": 1, "category_id": 1, "bbox": [100, 100, 10, 20], "score": 0.9}]
    absolute = evaluate_boxes(gt, results)
    scaled = evaluate_boxes(gt, results, area_scale=(960 / 3840) ** 2)
    assert absolute["APs"] == pytest.approx(1.0) and absolute["APm"] == -1.0
    assert scaled["APs"] == -1.0 and scaled["APm"] == pytest.approx(1.0)
    assert scaled["AP"] == pytest.approx(absolute["AP"]) == pytest.approx(1.0)
