"""The paired bootstrap over test frames: each resample scored without new matching must equal pycocotools and
``evaluate()`` run on the materialized resampled split (frames duplicated as new images, their ground truth
and detections copied), the real split must give ``evaluate()``'s own figures, and the pairing, the intervals
and the seed must behave as a bootstrap should."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from synloc_exp.evaluation import evaluate, evaluate_boxes
from synloc_exp.evaluation.bootstrap import (
    BootstrapSettings,
    PairedBootstrap,
    metric_names,
    paired_bootstrap,
    rank_detections,
    resample_counts,
    resampled_metrics,
)
from synloc_exp.evaluation.evaluate import BOX_METRIC_NAMES
from synloc_exp.geometry import project_to_image

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "locsim" / "gt.json"
THRESHOLD = 0.5  # a score the rounded scores hit exactly: "above the threshold" is strict
# The fixture's athletes stand 24-75 m from the camera: a near field that holds some of them.
OPTIONS = {"boxes": True, "bbox_surrogate": True, "consistency": True, "near_field": (30.0, 45.0)}


def constructed_split(seed: int = 0) -> tuple[dict, list[dict]]:
    """12 frames on the golden fixture's real 4K cameras (its 9 frames' athletes, then a frame with a crowd
    and a person outside COCO's area range, an empty frame with false positives, a frame with 130
    detections), image ids neither from 0 nor in file order; boxes of COCO-small, medium and large areas;
    scores rounded to 0.1 (ties within and across frames, and at the threshold); a detection per athlete
    with probability 0.85 (position, box and keypoints perturbed), false positives in every frame."""
    rng = np.random.default_rng(seed)
    fixture = json.loads(FIXTURE.read_text())
    cameras = fixture["images"]
    by_image = {}
    for ann in fixture["annotations"]:
        by_image.setdefault(ann["image_id"], []).append(ann)
    sources = [cameras[k % len(cameras)]["id"] for k in range(12)]
    sources[9], sources[10], sources[11] = sources[0], sources[2], sources[1]
    image_ids = [500 + 7 * ((5 * k) % 12) for k in range(12)]  # distinct, not increasing in file order
    images, annotations, results = [], [], []
    for k, (image_id, source) in enumerate(zip(image_ids, sources, strict=True)):
        camera = next(c for c in cameras if c["id"] == source)
        images.append(dict(camera, id=image_id, file_name=f"{k:06d}.jpg"))
        people = [] if k == 10 else copy.deepcopy(by_image.get(source, []))
        for j, ann in enumerate(people):
            size = (0.35, 1.0, 2.2)[(j + k) % 3]  # small, medium, large boxes
            x, y, w, h = ann["bbox"]
            ann.update(
                id=len(annotations) + 1,
                image_id=image_id,
                bbox=[x, y, w * size, h * size],
                area=float(w * h * size**2 * 0.8),
                iscrowd=0,
            )
            annotations.append(ann)
        if k == 9:
            annotations[-1]["area"] = -1.0  # outside COCO's "all" range: ignored everywhere
            x, y = people[0]["bbox"][:2]
            crowd = dict(people[0], id=len(annotations) + 1, iscrowd=1, bbox=[x - 50, y - 50, 400, 300], area=9e4)
            crowd["position_on_pitch"] = [people[0]["position_on_pitch"][0] + 3.0, people[0]["position_on_pitch"][1]]
            annotations.append(crowd)
            people.append(crowd)
        for ann in people:
            for _ in range(3 if ann.get("iscrowd") else 1):
                if ann.get("iscrowd") or rng.random() < 0.85:
                    results.append(detection(rng, camera, ann, image_id, round(rng.uniform(0.2, 1.0), 1)))
        for _ in range(130 - len(people) if k == 11 else 3):
            fake = {
                "bbox": [rng.uniform(0, 3500), rng.uniform(600, 1900), rng.uniform(10, 200), rng.uniform(20, 300)],
                "position_on_pitch": [rng.uniform(-40, 40), rng.uniform(-30, 30)],
                "keypoints_3d": [[0, 0, 0.9, 1], [0, 0, 0, 1]],
            }
            fake["keypoints_3d"] = [[*fake["position_on_pitch"], 0.9, 1], [*fake["position_on_pitch"], 0, 1]]
            results.append(detection(rng, camera, fake, image_id, round(rng.uniform(0.0, 0.6), 1)))
    rng.shuffle(results)
    gt = {"images": images, "annotations": annotations, "categories": [{"id": 1, "name": "person"}]}
    return gt, results


def detection(rng, camera: dict, ann: dict, image_id: int, score: float) -> dict:
    """A detection near ``ann``: position within ~0.4 m, box moved and scaled by ~10 %, the two keypoints
    (pelvis, pelvis_ground) projected from ``keypoints_3d`` and moved by a few pixels."""
    x, y, w, h = ann["bbox"]
    box = [x + rng.normal(0, 0.1) * w, y + rng.normal(0, 0.1) * h, w * rng.uniform(0.9, 1.1), h * rng.uniform(0.9, 1.1)]
    pitch = np.add(ann["position_on_pitch"], rng.normal(0, 0.4, 2))
    points = np.asarray(ann["keypoints_3d"], dtype=np.float64)[:, :3]
    uv = project_to_image(camera["camera_matrix"], camera["dist_poly"], points, camera["width"], camera["height"])
    uv = uv + rng.normal(0, 2.0, uv.shape)
    return {
        "image_id": image_id,
        "category_id": 1,
        "score": float(score),
        "bbox": [float(v) for v in box],
        "position_on_pitch": pitch.tolist(),
        "keypoints": [*uv[0].tolist(), 1.0, *uv[1].tolist(), 1.0],
    }


def materialize(gt: dict, results: list[dict], counts: np.ndarray) -> tuple[dict, list[dict]]:
    """The resampled split itself: frame f (by sorted image id) copied ``counts[f]`` times as new images, the
    copies of a frame consecutive and their ids increasing in that order, each copy with the frame's ground
    truth (fresh annotation ids) and its detections in their original order."""
    ids = sorted(image["id"] for image in gt["images"])
    image_of = {image["id"]: image for image in gt["images"]}
    images, annotations, detections = [], [], []
    for f, image_id in enumerate(ids):
        for _ in range(int(counts[f])):
            new_id = 1000 + len(images)
            images.append(dict(image_of[image_id], id=new_id))
            for ann in (a for a in gt["annotations"] if a["image_id"] == image_id):
                annotations.append(dict(ann, id=len(annotations) + 1, image_id=new_id))
            detections += [dict(r, image_id=new_id) for r in results if r["image_id"] == image_id]
    return dict(gt, images=images, annotations=annotations), detections


@pytest.fixture(scope="module")
def split():
    return constructed_split()


def some_counts(n_frames: int) -> np.ndarray:
    """Resamples with duplicated frames (up to four copies, the crowd and the 130-detection frames among them),
    dropped frames, and the real split."""
    rows = [
        np.ones(n_frames, dtype=np.int64),
        resample_counts(n_frames, BootstrapSettings(resamples=1, seed=3))[0],
        np.array([4, 0, 0, 2, 1, 0, 1, 0, 0, 3, 0, 1][:n_frames]),
        np.array([0, 2, 1, 0, 0, 3, 0, 2, 1, 0, 2, 1][:n_frames]),
    ]
    return np.stack(rows)


def test_the_constructed_split_exercises_what_it_must(split):
    gt, results = split
    per_image = np.bincount([r["image_id"] for r in results])
    assert per_image.max() > 100
    scores = [(r["image_id"], r["score"]) for r in results]
    assert len(set(scores)) < len(scores)  # ties within a frame
    areas = np.array([a["area"] for a in gt["annotations"]])
    assert (areas < 32**2).any() and ((areas > 32**2) & (areas < 96**2)).any() and (areas > 96**2).any()
    assert any(a["iscrowd"] for a in gt["annotations"]) and (areas < 0).any()
    assert sum(r["score"] == THRESHOLD for r in results) > 0
    counts = some_counts(len(gt["images"]))
    assert counts.max() >= 4 and (counts == 0).any()
    frame_of = {image_id: f for f, image_id in enumerate(sorted(image["id"] for image in gt["images"]))}
    crowded = frame_of[next(a["image_id"] for a in gt["annotations"] if a["iscrowd"])]
    busiest = frame_of[int(per_image.argmax())]
    assert counts[:, crowded].max() >= 2 and counts[:, busiest].max() >= 2


def test_box_ap_of_resamples_equals_pycocotools_on_the_materialized_split(split):
    gt, results = split
    counts = some_counts(len(gt["images"]))
    ours = resampled_metrics(gt, {"A": results}, {"A": THRESHOLD}, counts, metrics=list(BOX_METRIC_NAMES.values()))
    for b, row in enumerate(counts):
        reference = evaluate_boxes(*materialize(gt, results, row))
        for key, name in BOX_METRIC_NAMES.items():
            assert ours["A"][name][b] == pytest.approx(reference[key], rel=0, abs=1e-12), (b, name)


def test_locsim_and_consistency_of_resamples_equal_evaluate_on_the_materialized_split(split):
    gt, results = split
    counts = some_counts(len(gt["images"]))
    ours = resampled_metrics(gt, {"A": results}, {"A": THRESHOLD}, counts, **OPTIONS)["A"]
    for b, row in enumerate(counts):
        mat_gt, mat_results = materialize(gt, results, row)
        reference = evaluate({"test": mat_gt}, {"test": mat_results}, threshold=THRESHOLD, **OPTIONS).metrics
        for name, values in ours.items():
            # The consistency's sums over the athletes run in another order than on the materialized split (a
            # few ulps, measured <= 6e-16); everything else is equal bit for bit, the bound is the brief's.
            tolerance = 1e-12
            expected = reference[f"test/{name}"]
            assert values[b] == pytest.approx(expected, rel=0, abs=tolerance, nan_ok=True), (b, name)
    assert {"map_locsim", "map_locsim_tau5", "bbox_surrogate_map_locsim", "box_AR_L"} <= set(ours)
    assert {"gc_curve_mae_px", "gc_near_field_mae_px"} <= set(ours)


def test_locsim_of_a_resample_equals_the_pycocotools_backend(split):
    from synloc_exp.evaluation import evaluate_locsim

    gt, results = split
    row = some_counts(len(gt["images"]))[2]
    ours = resampled_metrics(gt, {"A": results}, {"A": THRESHOLD}, row[None], metrics=["map_locsim", "f1_tau5"])
    mat_gt, mat_results = materialize(gt, results, row)
    for tau, name, key in ((1.0, "map_locsim", "map_locsim"), (5.0, "f1_tau5", "f1")):
        reference = evaluate_locsim(mat_gt, mat_results, tau=tau, score_threshold=THRESHOLD, backend="pycocotools")
        assert ours["A"][name][0] == pytest.approx(reference[key], rel=0, abs=1e-12)


def test_the_point_and_the_identity_resample_are_evaluates_figures_exactly(split):
    gt, results = split
    reference = evaluate({"test": gt}, {"test": results}, threshold=THRESHOLD, **OPTIONS).metrics
    ones = np.ones((1, len(gt["images"])), dtype=np.int64)
    identity = resampled_metrics(gt, {"A": results}, {"A": THRESHOLD}, ones, **OPTIONS)["A"]
    boot = paired_bootstrap(gt, {"A": results}, {"A": THRESHOLD}, BootstrapSettings(resamples=20), **OPTIONS)
    assert set(identity) == set(boot.point["A"]) == {n for n in metric_names() if f"test/{n}" in reference}
    for name, values in identity.items():
        expected = reference[f"test/{name}"]
        assert values[0] == expected or (math.isnan(expected) and math.isnan(values[0])), name
        assert boot.point["A"][name] == values[0] or math.isnan(expected), name


@pytest.mark.parametrize("case", ["no predictions", "positions from keypoint 1"])
def test_other_inputs_give_evaluates_figures(split, case):
    """An arm without a single detection (scored as the devkit scores it), and positions ray-cast from the
    ground keypoint instead of read: the real split and a resample with duplicates, against evaluate()."""
    gt, results = split
    options = dict(OPTIONS, position_from_keypoint_index=1) if case != "no predictions" else OPTIONS
    results = [] if case == "no predictions" else results
    counts = some_counts(len(gt["images"]))[[0, 2]]
    ours = resampled_metrics(gt, {"A": results}, {"A": THRESHOLD}, counts, **options)["A"]
    for b, row in enumerate(counts):
        mat_gt, mat_results = materialize(gt, results, row)
        reference = evaluate({"test": mat_gt}, {"test": mat_results}, threshold=THRESHOLD, **options).metrics
        assert {f"test/{name}" for name in ours} <= set(reference)
        for name, values in ours.items():
            tolerance = 1e-12 if name.startswith("gc_") and b else 0
            assert values[b] == pytest.approx(reference[f"test/{name}"], rel=0, abs=tolerance, nan_ok=True), (b, name)
    if case == "no predictions":
        assert ours["map_locsim"][0] == 0 and ours["box_AP"][0] == 0 and np.isnan(ours["gc_bias_px"][0])


def test_ties_within_a_frame_are_expanded_only_where_a_frame_is_drawn_twice():
    # frame 0: scores 0.9, 0.5, 0.5 (a tie); frame 1: 0.5, 0.5 (a tie), drawn once at most.
    ranking = rank_detections(np.array([0, 0, 0, 1, 1]), np.array([0.9, 0.5, 0.5, 0.5, 0.5]), np.array([3, 1]))
    assert ranking.source.tolist() == [0, 1, 2, 1, 2, 1, 2, 3, 4]
    assert ranking.copy.tolist() == [-1, 0, 0, 1, 1, 2, 2, -1, -1]
    assert ranking.weights(np.array([[2, 1]])).tolist() == [[2, 1, 1, 1, 1, 0, 0, 1, 1]]


def test_identical_arms_differ_by_exactly_zero(split):
    gt, results = split
    arms = {"A": results, "B": copy.deepcopy(results)}
    boot = paired_bootstrap(gt, arms, {"A": 0.5, "B": 0.5}, BootstrapSettings(resamples=50), **OPTIONS)
    assert set(boot.metrics) == set(boot.point["B"]) and len(boot.metrics) == len(metric_names())
    for name in boot.metrics:
        diff = boot.samples["A"][name] - boot.samples["B"][name]
        assert np.all((diff == 0) | np.isnan(diff)), name
        point, lo, hi = boot.difference("A", "B", name)
        assert point == 0 and lo == 0 and hi == 0, name


def test_a_known_shift_puts_the_interval_on_its_side(split):
    """Arm B is arm A (exact) with every position moved 0.6 m: LocSim exp(ln 0.05 * 0.36) = 0.34 at tau 1, no
    match at 0.5 or above, so A is ahead on every resample; 0.958 at tau 5, a match at every threshold up to
    0.95, so the two arms are level there."""
    gt, _ = split
    exact = [
        {"image_id": a["image_id"], "category_id": 1, "score": 0.9, "position_on_pitch": a["position_on_pitch"]}
        for a in gt["annotations"]
    ]
    shifted = [dict(r, position_on_pitch=[r["position_on_pitch"][0] + 0.6, r["position_on_pitch"][1]]) for r in exact]
    boot = paired_bootstrap(gt, {"A": exact, "B": shifted}, {"A": 0.5, "B": 0.5}, BootstrapSettings(resamples=200))
    point, lo, hi = boot.difference("A", "B", "map_locsim")
    assert 0 < lo <= point <= hi
    assert point == boot.point["A"]["map_locsim"] - boot.point["B"]["map_locsim"]
    assert boot.point["A"]["map_locsim"] == pytest.approx(1.0, rel=0, abs=1e-12) and boot.point["B"]["map_locsim"] < 0.5
    _, lo_b, hi_b = boot.difference("B", "A", "map_locsim")
    assert hi_b < 0
    assert boot.difference("A", "B", "map_locsim_tau5") == (0.0, 0.0, 0.0)
    assert boot.interval("B", "map_locsim_tau5") == (1.0, 1.0)
    assert "box_AP" not in boot.point["A"] and not boot.has("A", "gc_pearson")  # no boxes, no keypoints
    with pytest.raises(KeyError, match="no metric 'box_AP'"):
        boot.interval("A", "box_AP")


def test_the_seed_decides_the_samples(split):
    gt, results = split
    kwargs = {"metrics": ["map_locsim", "box_AP_L"]}
    first = paired_bootstrap(gt, {"A": results}, {"A": 0.5}, BootstrapSettings(resamples=30, seed=1), **kwargs)
    again = paired_bootstrap(gt, {"A": results}, {"A": 0.5}, BootstrapSettings(resamples=30, seed=1), **kwargs)
    other = paired_bootstrap(gt, {"A": results}, {"A": 0.5}, BootstrapSettings(resamples=30, seed=2), **kwargs)
    for name in ("map_locsim", "box_AP_L"):
        np.testing.assert_array_equal(first.samples["A"][name], again.samples["A"][name])
        assert not np.array_equal(first.samples["A"][name], other.samples["A"][name])
    assert first.metrics == ("map_locsim", "box_AP_L")


def test_resample_counts_draw_every_frame_as_often_as_the_split_has_frames():
    counts = resample_counts(7, BootstrapSettings(resamples=500, seed=4))
    assert counts.shape == (500, 7) and (counts.sum(1) == 7).all()
    # each frame is drawn on average once per resample; 3500 draws: the mean is 1 +- 5 standard errors
    assert np.abs(counts.mean(0) - 1).max() < 5 * math.sqrt(6 / 7 / 500)


def test_interval_and_to_dict():
    samples = np.arange(1001, dtype=np.float64) / 1000
    boot = PairedBootstrap(
        arms=("A",),
        metrics=("map_locsim",),
        point={"A": {"map_locsim": 0.5}},
        samples={"A": {"map_locsim": np.append(samples, np.nan)}},
        settings=BootstrapSettings(resamples=1002, level=0.9),
    )
    assert boot.interval("A", "map_locsim") == pytest.approx((0.05, 0.95), rel=0, abs=1e-12)
    out = json.loads(json.dumps(boot.to_dict()))
    assert out["settings"] == {"resamples": 1002, "seed": 0, "level": 0.9}
    assert out["point"] == {"A": {"map_locsim": 0.5}} and out["undefined"] == {"A": {"map_locsim": 1}}
    assert out["interval"]["A"]["map_locsim"] == pytest.approx([0.05, 0.95], rel=0, abs=1e-12)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("resamples", 0, "field 'resamples': expected an integer >= 1"),
        ("level", 1.0, "field 'level': expected a number strictly between 0 and 1"),
        ("seed", True, "field 'seed': expected an integer >= 0"),
    ],
)
def test_bad_settings_are_named(field, value, message):
    with pytest.raises(ValueError, match=message):
        BootstrapSettings(**{field: value})


def test_bad_arguments_are_named(split):
    gt, results = split
    with pytest.raises(ValueError, match="thresholds: arm 'B': expected the arm's val-chosen score threshold"):
        paired_bootstrap(gt, {"A": results, "B": results}, {"A": 0.5})
    with pytest.raises(ValueError, match="metrics: unknown metric.*'test/map_locsim'"):
        paired_bootstrap(gt, {"A": results}, {"A": 0.5}, metrics=["test/map_locsim"])
    with pytest.raises(TypeError, match="unknown option.*'threshold'"):
        paired_bootstrap(gt, {"A": results}, {"A": 0.5}, threshold=0.5)
    with pytest.raises(ValueError, match="counts: expected \\(resamples, 12\\) integers"):
        resampled_metrics(gt, {"A": results}, {"A": 0.5}, np.ones((2, 5), dtype=np.int64))
    with pytest.raises(ValueError, match="no images to resample"):
        paired_bootstrap(dict(gt, images=[], annotations=[]), {"A": []}, {"A": 0.5})
