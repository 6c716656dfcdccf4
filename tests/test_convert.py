"""The raw-scene converter on the real example scene: the fields of the devkit's make_coco.py."""

from __future__ import annotations

import gzip
import io
import json
import os

import numpy as np
import pytest
from PIL import Image

from synloc_exp.data import SynLocFormatError, load_annotations
from synloc_exp.data.convert import convert_scenes, find_scenes
from synloc_exp.geometry import camera_from_lens


def _humans(scene):
    objects = json.loads((scene / "objects.json").read_text())
    return [obj for _, obj in sorted(objects.items()) if obj.get("class") == "human"]


@pytest.fixture(scope="module")
def raw(converted_example):
    return json.loads((converted_example / "annotations" / "val.json").read_text())


def test_image_entry(raw, converted_example, example_dir):
    assert len(raw["images"]) == 1
    image = raw["images"][0]
    assert image["id"] == 0 and image["file_name"] == "000000.jpg"
    with Image.open(example_dir / "rgb.jpg") as frame:
        assert (image["width"], image["height"]) == frame.size == (3840, 2160)
    np.testing.assert_array_equal(image["camera_matrix"], np.load(example_dir / "camera_matrix.npy")[:3])
    assert len(image["dist_poly"]) == 9 and len(image["undist_poly"]) == 9
    frame = converted_example / "val" / "000000.jpg"
    assert frame.read_bytes() == (example_dir / "rgb.jpg").read_bytes()
    assert raw["categories"][0]["id"] == 1 and raw["categories"][0]["name"] == "person"


def test_annotation_fields_like_make_coco(raw, example_dir):
    humans = _humans(example_dir)
    anns = raw["annotations"]
    assert len(anns) == len(humans) == 25
    assert [a["id"] for a in anns] == list(range(25)), "make_coco.py numbers annotations from 0"
    for ann, human in zip(anns, humans, strict=True):
        assert ann["image_id"] == 0 and ann["category_id"] == 1
        u0, u1, v0, v1 = human.get("bounding_box_tighter", human["bounding_box_tight"])
        assert ann["bbox"] == [u0, v0, u1 - u0, v1 - v0]
        x, y, z = human["keypoints"]["pelvis"]
        assert ann["keypoints_3d"] == [[x, y, z, 1], [x, y, 0, 1]]
        assert ann["position_on_pitch"] == [x, y]
        # Nested as the release: [[u, v, 1] (pelvis), [u, v, 1] (pelvis_ground)].
        (pu, pv, pvis), (gu, gv, gvis) = ann["keypoints"]
        assert pvis == gvis == 1
        assert np.hypot(pu - human["keypoints"]["pelvis_img"][0], pv - human["keypoints"]["pelvis_img"][1]) < 1.0
        # The ground point is below the pelvis in the image (the camera is above the players).
        assert gv > pv
        assert "iscrowd" not in ann
    assert raw["info"]["area_source"] == "bbox", "the example has no segmentations: area is the box area"
    assert all(a["area"] == a["bbox"][2] * a["bbox"][3] for a in anns)


@pytest.mark.devkit
def test_keypoints_and_calibration_match_the_devkit(raw, example_dir, sskit):
    import torch

    matrix, dist, undist = sskit.load_camera(example_dir)
    image = raw["images"][0]
    np.testing.assert_allclose(image["dist_poly"], dist.numpy(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(image["undist_poly"], undist.numpy(), rtol=0, atol=1e-9)
    w, h = image["width"], image["height"]
    for ann, human in zip(raw["annotations"], _humans(example_dir), strict=True):
        x, y, z = human["keypoints"]["pelvis"]
        # make_coco.py: world_to_image(...) * w + ((w - 1) / 2, (h - 1) / 2)
        ref = sskit.world_to_image(matrix, dist, torch.tensor([[x, y, z], [x, y, 0.0]])).numpy() * w
        ref += ((w - 1) / 2, (h - 1) / 2)
        np.testing.assert_allclose(np.asarray(ann["keypoints"])[:, :2], ref, rtol=0, atol=1e-4)


def test_converted_split_loads_and_validates(converted_example):
    data = load_annotations(converted_example / "annotations" / "val.json")
    assert len(data["annotations"]) == 25
    assert all(len(a["keypoints"]) == 6 and a["iscrowd"] == 0 for a in data["annotations"])


def test_refuses_to_overwrite(example_dir, tmp_path):
    root = tmp_path / "root"
    ann_file = convert_scenes([example_dir], root, "val")
    before = ann_file.read_bytes()
    with pytest.raises(FileExistsError, match=r"val\.json.*overwrite"):
        convert_scenes([example_dir], root, "val")
    assert ann_file.read_bytes() == before
    stale = root / "val" / "000001.jpg"
    stale.write_bytes(b"left over from an earlier conversion")
    convert_scenes([example_dir], root, "val", overwrite=True)
    assert ann_file.read_bytes() == before
    assert not stale.exists(), "overwrite must not keep frames of the previous split"
    assert sorted(p.name for p in (root / "val").iterdir()) == ["000000.jpg"]


def _linked_scene(example_dir, folder):
    """A copy of the example scene made of hard links (the files are read-only: never written to)."""
    folder.mkdir(parents=True)
    for name in ("objects.json", "camera_matrix.npy", "lens.json", "rgb.jpg"):
        try:
            os.link(example_dir / name, folder / name)
        except OSError:
            (folder / name).write_bytes((example_dir / name).read_bytes())
    return folder


def test_scenes_of_a_folder_share_one_id_sequence(example_dir, tmp_path):
    scenes_root = tmp_path / "scenes"
    b = _linked_scene(example_dir, scenes_root / "b")
    a = _linked_scene(example_dir, scenes_root / "a" / "deeper")
    assert find_scenes(scenes_root) == [a, b]
    assert find_scenes(b) == [b]
    ann_file = convert_scenes(find_scenes(scenes_root), tmp_path / "out", "train")
    data = json.loads(ann_file.read_text())
    assert [im["id"] for im in data["images"]] == [0, 1]
    assert [im["file_name"] for im in data["images"]] == ["000000.jpg", "000001.jpg"]
    assert [a["id"] for a in data["annotations"]] == list(range(50))
    assert [a["image_id"] for a in data["annotations"]] == [0] * 25 + [1] * 25
    with pytest.raises(FileNotFoundError, match="no scene folders"):
        find_scenes(tmp_path / "out" / "annotations")


def test_area_from_segmentations(example_dir, tmp_path):
    scene = _linked_scene(example_dir, tmp_path / "scene")
    humans = _humans(example_dir)
    segmentation = np.zeros((40, 50), dtype=np.int64)
    segmentation[:7, :3] = humans[0]["segmentation_id"]
    segmentation[20:, 10:12] = humans[2]["segmentation_id"]
    buffer = io.BytesIO()
    np.save(buffer, segmentation)
    (scene / "segmentations.npy.gz").write_bytes(gzip.compress(buffer.getvalue()))
    data = json.loads(convert_scenes([scene], tmp_path / "out", "val").read_text())
    areas = [a["area"] for a in data["annotations"]]
    assert areas[0] == 21 and areas[2] == 40 and areas[1] == 0
    assert data["info"]["area_source"] == "segmentation"


def test_scene_missing_a_file(example_dir, tmp_path):
    scene = _linked_scene(example_dir, tmp_path / "scene")
    (scene / "lens.json").unlink()
    with pytest.raises(SynLocFormatError, match="lens.json"):
        convert_scenes([scene], tmp_path / "out", "val")
    assert not (tmp_path / "out" / "annotations" / "val.json").exists()


def test_failed_overwrite_leaves_no_annotation_file_without_its_frames(example_dir, tmp_path):
    ann_file = convert_scenes([example_dir, example_dir], tmp_path / "out", "val")
    broken = _linked_scene(example_dir, tmp_path / "broken")
    (broken / "lens.json").unlink()
    with pytest.raises(SynLocFormatError):
        convert_scenes([broken], tmp_path / "out", "val", overwrite=True)
    if ann_file.exists():
        # Whatever is left must be a split a reader can trust.
        for image in json.loads(ann_file.read_text())["images"]:
            assert (tmp_path / "out" / "val" / image["file_name"]).is_file(), f"{image['file_name']} is gone"


def test_camera_matches_camera_from_lens(raw, example_dir):
    matrix, dist, undist = camera_from_lens(
        np.load(example_dir / "camera_matrix.npy"), json.loads((example_dir / "lens.json").read_text())
    )
    np.testing.assert_array_equal(raw["images"][0]["dist_poly"], dist)
    np.testing.assert_array_equal(raw["images"][0]["undist_poly"], undist)
