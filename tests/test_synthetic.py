"""The synthetic SynLoc generator: format, geometry of every annotation, held-out arenas, determinism, reuse."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from pycocotools.coco import COCO

from synloc_exp.data import annotation_path, image_dir, load_annotations, validate_annotations
from synloc_exp.data.synthetic import DEFAULT_ARENA_SPLITS, MANIFEST, dataset_root, ensure_dataset, generate
from synloc_exp.data.synthetic.arenas import EXAMPLE_LENS, NUM_ARENAS, check_arena_splits, make_arena
from synloc_exp.geometry import camera_from_lens, camera_position, project_to_image, ray_cast_to_ground

SMOKE = {
    "name": "synthetic",
    "splits": ["train", "val", "test", "challenge"],
    "width": 480,
    "height": 270,
    "num_images": {"train": 6, "val": 4, "test": 4, "challenge": 2},
    "seed": 0,
    "num_arenas": 17,
    "arena_splits": DEFAULT_ARENA_SPLITS,
    "people": [10, 30],
    "workers": 1,
}


@pytest.fixture(scope="module")
def smoke_root(tmp_path_factory) -> Path:
    base = tmp_path_factory.mktemp("synthetic")
    return ensure_dataset({**SMOKE, "root": str(base)}, progress=False)


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.suffix in (".jpg", ".json") and p.name != MANIFEST
    }


@pytest.mark.parametrize("split", SMOKE["splits"])
def test_release_format_round_trip(smoke_root, split):
    ann_file = annotation_path(smoke_root, split)
    raw = json.loads(ann_file.read_text())
    assert len(raw["images"]) == SMOKE["num_images"][split]
    assert raw["categories"][0]["id"] == 1 and raw["categories"][0]["name"] == "person"
    for ann in raw["annotations"]:
        # The release's nested keypoints, no iscrowd; keypoints_3d as homogeneous points.
        assert [len(k) for k in ann["keypoints"]] == [3, 3]
        assert "iscrowd" not in ann
        assert np.shape(ann["keypoints_3d"]) == (2, 4)
        assert ann["category_id"] == 1
    for image in raw["images"]:
        assert np.shape(image["camera_matrix"]) == (3, 4)
        assert len(image["dist_poly"]) == len(image["undist_poly"]) == 9
        assert (image["width"], image["height"]) == (SMOKE["width"], SMOKE["height"])
    data = load_annotations(ann_file)
    validate_annotations(data, str(ann_file), image_dir=image_dir(smoke_root, split), check_images=True)
    assert all(len(a["keypoints"]) == 6 and a["iscrowd"] == 0 for a in data["annotations"])
    coco = COCO(str(ann_file))
    assert sorted(coco.getImgIds()) == sorted(im["id"] for im in raw["images"])
    assert len(coco.getAnnIds()) == len(raw["annotations"])
    # Annotation ids count from 0, as the release's make_coco.py writes them.
    assert sorted(a["id"] for a in raw["annotations"]) == list(range(len(raw["annotations"])))


@pytest.mark.devkit
@pytest.mark.parametrize("split", SMOKE["splits"])
def test_keypoints_are_the_devkit_projection_and_ray_cast_back(smoke_root, split, sskit):
    # The reference is the devkit's camera model, not the generator's own projection: a generator that
    # projected with a wrong convention (pixel centre, normalisation by height, a swapped polynomial) and wrote
    # what it computed would agree with project_to_image but not with sskit.
    import torch

    data = load_annotations(annotation_path(smoke_root, split))
    images = {im["id"]: im for im in data["images"]}
    assert data["annotations"], "a split without people"
    for ann in data["annotations"]:
        image = images[ann["image_id"]]
        shape = (3, image["height"], image["width"])
        camera, dist, undist = (torch.as_tensor(np.asarray(image[k], dtype=np.float64)) for k in _CALIBRATION)
        kp3d = np.asarray(ann["keypoints_3d"])[:, :3]
        kp = np.asarray(ann["keypoints"]).reshape(2, 3)
        expected = sskit.unnormalize(sskit.world_to_image(camera, dist, torch.as_tensor(kp3d)), shape).numpy()
        # The annotations are written to 0.01 px (JSON rounding) and the devkit computes in float64.
        np.testing.assert_allclose(kp[:, :2], expected, atol=0.01)
        assert kp3d[1, 2] == 0.0 and np.allclose(kp3d[1, :2], kp3d[0, :2])
        assert 0.3 < kp3d[0, 2] < 1.3, "the pelvis is a joint at a body's height"
        ground = sskit.normalize(torch.as_tensor(kp[1:, :2]), shape)
        xy = sskit.image_to_ground(camera, undist, ground).numpy()
        np.testing.assert_allclose(xy[0, :2], ann["position_on_pitch"], atol=0.01)
        mine, valid = ray_cast_to_ground(camera.numpy(), undist.numpy(), kp[1:, :2], image["width"], image["height"])
        assert valid[0]
        np.testing.assert_allclose(mine[0], ann["position_on_pitch"], atol=0.01)


_CALIBRATION = ("camera_matrix", "dist_poly", "undist_poly")


def test_boxes_come_from_visible_pixels(smoke_root):
    data = load_annotations(annotation_path(smoke_root, "train"))
    images = {im["id"]: im for im in data["images"]}
    for ann in data["annotations"]:
        x, y, w, h = ann["bbox"]
        image = images[ann["image_id"]]
        assert x >= 0 and y >= 0 and x + w <= image["width"] and y + h <= image["height"]
        assert 0 < ann["area"] <= w * h + 1e-9
        assert 0 < ann["visibility"] <= 1
        if ann["visibility"] > 0.99:  # wholly seen: the pelvis lies in the box, the person stands upright
            u, v = ann["keypoints"][:2]
            assert x - 0.5 <= u <= x + w + 0.5 and y - 0.5 <= v <= y + h + 0.5
    per_image = np.bincount([a["image_id"] for a in data["annotations"]], minlength=len(images))
    assert per_image.max() <= SMOKE["people"][1] and per_image.mean() >= 8


def test_arenas_are_held_out_per_split(smoke_root):
    arenas: dict[str, set[int]] = {}
    cameras: dict[str, set[bytes]] = {}
    for split in SMOKE["splits"]:
        images = load_annotations(annotation_path(smoke_root, split))["images"]
        arenas[split] = {im["arena"] for im in images}
        cameras[split] = {np.asarray(im["camera_matrix"]).round(6).tobytes() for im in images}
        assert arenas[split] <= set(DEFAULT_ARENA_SPLITS[split])
    splits = SMOKE["splits"]
    for i, a in enumerate(splits):
        for b in splits[i + 1 :]:
            assert not arenas[a] & arenas[b]
            assert not cameras[a] & cameras[b]
    with pytest.raises(ValueError, match="disjoint"):
        check_arena_splits({"train": [0, 1], "val": [1]}, 17)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_arena_cameras_stand_like_broadcast_cameras(seed):
    heights = []
    for arena in (make_arena(seed, index) for index in range(NUM_ARENAS)):
        position = camera_position(arena.camera_matrix)
        half_width = arena.pitch_width / 2
        heights.append(position[2])
        assert position[2] == pytest.approx(arena.camera_height)
        assert 5.0 <= position[2] <= 22.0
        if arena.index % 6 not in (1, 5):
            assert 6.0 <= position[2] <= 12.0
        assert 3.0 <= -position[0] - half_width <= 15.0, "behind the near touchline"
        assert abs(position[1]) <= 6.0, "near the halfway line"
        # Both touchlines in the frame's centre column: the far one in the upper part, the near one above
        # the bottom edge.
        yaw_point = position + 10.0 * (np.linalg.inv(-arena.camera_matrix[:, :3])[:, 2] * [1, 1, 0])
        direction = (yaw_point - position)[:2] / np.linalg.norm((yaw_point - position)[:2])
        lines = []
        for x in (-half_width, half_width):
            reach = (x - position[0]) / direction[0]
            lines.append([x, position[1] + reach * direction[1], 0.0])
        (u_near, v_near), (u_far, v_far) = project_to_image(
            arena.camera_matrix, arena.dist_poly, np.array(lines), 960, 540
        )
        assert 0 <= v_far < 540 * 0.4 and v_far < v_near < 540, "far touchline high, near touchline in frame"
        assert abs(u_near - 480) < 20 and abs(u_far - 480) < 20  # the centre column, up to the roll
    assert 8.0 <= np.median(heights) <= 10.0
    assert sum(h > 14.0 for h in heights) >= 2, "a few high cameras"
    for split in ("val", "test", "challenge"):
        assert min(heights[i] for i in DEFAULT_ARENA_SPLITS[split]) < 12.0, f"{split}: no low camera"


def test_arena_cameras_follow_the_benchmark():
    for arena in (make_arena(0, index) for index in range(NUM_ARENAS)):
        half_width = arena.pitch_width / 2
        assert np.linalg.det(arena.camera_matrix[:, :3]) == pytest.approx(-1.0)
        # dist/undist exactly as the devkit's make_camera fits them from the lens.json-style polynomial.
        _, dist_poly, undist_poly = camera_from_lens(arena.camera_matrix, arena.lens)
        np.testing.assert_array_equal(dist_poly, arena.dist_poly)
        np.testing.assert_array_equal(undist_poly, arena.undist_poly)
        assert len(arena.lens["dist_poly"]) == len(EXAMPLE_LENS["dist_poly"])
        # The centre of the seen half is in the frame, and a far-touchline athlete is small at demo width.
        seen = np.array([[0.0, -arena.half_sign * arena.pitch_length / 4, 0.0]])
        u, v = project_to_image(arena.camera_matrix, arena.dist_poly, seen, 960, 540)[0]
        assert 0 <= u < 960 and 0 <= v < 540
        far = np.array([[half_width, seen[0, 1], 0.0], [half_width, seen[0, 1], 1.8]])
        pixels = project_to_image(arena.camera_matrix, arena.dist_poly, far, 960, 540)
        assert 5.0 < np.linalg.norm(pixels[0] - pixels[1]) < 20.0


def test_arena_depends_on_its_seed():
    np.testing.assert_array_equal(make_arena(3, 5).camera_matrix, make_arena(3, 5).camera_matrix)
    assert not np.allclose(make_arena(3, 5).camera_matrix, make_arena(4, 5).camera_matrix)


def test_generation_is_deterministic_and_refuses_to_overwrite(tmp_path):
    kwargs = {"num_images": 16, "width": 160, "height": 90, "seed": 7, "progress": False}
    generate(tmp_path / "a", "val", workers=1, **kwargs)
    generate(tmp_path / "b", "val", workers=2, **kwargs)
    first = _digest(tmp_path / "a")
    assert first and first == _digest(tmp_path / "b")
    with pytest.raises(FileExistsError, match="overwrite"):
        generate(tmp_path / "a", "val", workers=1, **kwargs)
    generate(tmp_path / "a", "val", workers=1, overwrite=True, **kwargs)
    assert _digest(tmp_path / "a") == first
    generate(tmp_path / "c", "val", workers=1, **{**kwargs, "seed": 8})
    assert _digest(tmp_path / "c") != first


def test_unknown_split_and_bad_settings_are_refused(tmp_path):
    with pytest.raises(ValueError, match="no arenas"):
        generate(tmp_path, "holdout", 1, 320, 180, progress=False)
    with pytest.raises(ValueError, match="people"):
        generate(tmp_path, "val", 1, 320, 180, people=(5, 2), progress=False)


def test_ensure_dataset_reuses_and_redoes_a_killed_split(tmp_path, monkeypatch):
    cfg = {**SMOKE, "root": str(tmp_path), "splits": ["val", "challenge"], "width": 320, "height": 180}
    root = ensure_dataset(cfg, progress=False)
    assert root == dataset_root(cfg) and root.parent == tmp_path and root.name.startswith("320x180-")
    before = _digest(root)
    assert any(name.startswith("challenge/") for name in before)

    import synloc_exp.data.synthetic.build as synthetic

    def no_generation(*args, **kwargs):
        raise AssertionError("a complete dataset was generated again")

    monkeypatch.setattr(synthetic, "generate", no_generation)
    assert ensure_dataset({**cfg, "workers": 4}, progress=False) == root  # workers do not change the files
    monkeypatch.undo()
    # A generation killed before its manifest entry: the split is redone, the other one kept.
    manifest = json.loads((root / MANIFEST).read_text())
    del manifest["splits"]["challenge"]
    (root / MANIFEST).write_text(json.dumps(manifest))
    calls = []
    original = synthetic.generate
    monkeypatch.setattr(synthetic, "generate", lambda *a, **k: calls.append(a[1]) or original(*a, **k))
    ensure_dataset(cfg, progress=False)
    assert calls == ["challenge"]
    assert _digest(root) == before
    assert dataset_root({**cfg, "seed": 1}) != root


def test_draw_ground_truth_and_montage(smoke_root):
    from matplotlib.figure import Figure

    from synloc_exp.data import SynLocDataset
    from synloc_exp.reporting.visualize import draw_ground_truth, montage

    dataset = SynLocDataset(smoke_root, "val")
    frame = dataset[0]
    drawn = draw_ground_truth(frame["image"], frame["annotations"])
    assert drawn.shape == frame["image"].shape and drawn.dtype == np.uint8
    assert (drawn != frame["image"]).any() and drawn is not frame["image"]
    x, y, w, h = frame["annotations"][0]["bbox"]
    assert (drawn[round(y), round(x)] != frame["image"][round(y), round(x)]).any()
    figure = montage(dataset, n=2)
    assert isinstance(figure, Figure) and len(figure.axes) == 4


def test_generate_data_task(tmp_path):
    from synloc_exp.orchestration.config import compose
    from synloc_exp.orchestration.tracking import NullTracker
    from synloc_exp.tasks.generate_data import run

    overrides = [
        "task=generate_data",
        f"paths.data_dir={tmp_path}",
        "data.width=320",
        "data.height=180",
        "data.workers=1",
        "data.num_images={train: 2, val: 2, test: 1, challenge: 1}",
        "task.splits=[val,test]",
        "task.montage_frames=1",
    ]
    cfg = compose(overrides)
    metrics = run(cfg, NullTracker())
    assert metrics["val/images"] == 2 and metrics["test/images"] == 1
    shares = [metrics[f"val/share_{s}"] for s in ("small", "medium", "large")]
    assert sum(shares) == pytest.approx(1.0)
    root = dataset_root(cfg.data)
    assert annotation_path(root, "val").is_file() and not annotation_path(root, "train").exists()
