"""synloc_exp.data: loading (nested, named or flat keypoints), validation errors, atomic writes, the dataset."""

from __future__ import annotations

import copy
import json
import math

import cv2
import numpy as np
import pytest

from synloc_exp.data import (
    SynLocDataset,
    SynLocFormatError,
    dataset_fingerprint,
    load_annotations,
    validate_annotations,
    write_annotations,
)
from synloc_exp.data.sources import open_split, resolve_scale

# --- loading --------------------------------------------------------------------------------------------


def _write(path, data):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))
    return path


def test_load_nested_keypoints_flattens_and_adds_iscrowd(tmp_path, coco):
    raw = coco()
    data = load_annotations(_write(tmp_path / "val.json", raw))
    for ann, original in zip(data["annotations"], raw["annotations"], strict=True):
        assert ann["keypoints"] == [float(x) for point in original["keypoints"] for x in point]
        assert len(ann["keypoints"]) == 6
        assert ann["iscrowd"] == 0
        assert ann["player_type"] == "player", "extra fields must survive loading"
    assert "iscrowd" not in raw["annotations"][0], "loading must not modify its input"


def test_load_keypoints_keyed_by_name(tmp_path, coco):
    raw = coco()
    expected = []
    for ann in raw["annotations"]:
        pelvis, ground = ann["keypoints"]
        # Written ground first: the order must come from the names, not from the file.
        ann["keypoints"] = {"pelvis_ground": ground, "pelvis": pelvis}
        expected.append([*map(float, pelvis), *map(float, ground)])
    data = load_annotations(_write(tmp_path / "val.json", raw))
    assert [ann["keypoints"] for ann in data["annotations"]] == expected


def test_load_flat_keypoints_unchanged(tmp_path, coco):
    raw = coco()
    for ann in raw["annotations"]:
        ann["keypoints"] = [x for point in ann["keypoints"] for x in point]
        ann["iscrowd"] = 0
    data = load_annotations(_write(tmp_path / "val.json", raw))
    assert [a["keypoints"] for a in data["annotations"]] == [a["keypoints"] for a in raw["annotations"]]


def test_write_annotations_nests_again_as_the_release(tmp_path, coco):
    raw = coco()
    source = _write(tmp_path / "release.json", raw)
    loaded = load_annotations(source)
    out = write_annotations(tmp_path / "out" / "val.json", loaded)
    written = json.loads(out.read_text())
    assert all(isinstance(a["keypoints"][0], list) and len(a["keypoints"]) == 2 for a in written["annotations"])
    assert written == raw, "release file -> load -> write must give the release file back"
    assert load_annotations(out) == loaded


def test_write_annotations_flat_on_request(tmp_path, coco):
    out = write_annotations(tmp_path / "val.json", coco(), nested=False)
    assert all(len(a["keypoints"]) == 6 for a in json.loads(out.read_text())["annotations"])


# --- validation errors ----------------------------------------------------------------------------------

NAN, INF = math.nan, math.inf


def _set(path, value):
    def mutate(data):
        node = data
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return mutate


def _delete(path):
    def mutate(data):
        node = data
        for key in path[:-1]:
            node = node[key]
        del node[path[-1]]

    return mutate


def _duplicate_image_id(data):
    data["images"][1]["id"] = data["images"][0]["id"]


def _duplicate_annotation_id(data):
    data["annotations"][1]["id"] = data["annotations"][0]["id"]


# (case id, mutation, the entry named in the message, the entry's id, the field)
ERROR_CASES = [
    ("image-missing-camera", _delete(("images", 0, "camera_matrix")), "images[0]", 7001, "camera_matrix"),
    ("image-missing-width", _delete(("images", 1, "width")), "images[1]", 7002, "width"),
    ("image-missing-undist", _delete(("images", 0, "undist_poly")), "images[0]", 7001, "undist_poly"),
    ("ann-missing-bbox", _delete(("annotations", 2, "bbox")), "annotations[2]", 9003, "bbox"),
    ("ann-missing-keypoints", _delete(("annotations", 0, "keypoints")), "annotations[0]", 9001, "keypoints"),
    (
        "ann-missing-position",
        _delete(("annotations", 1, "position_on_pitch")),
        "annotations[1]",
        9002,
        "position_on_pitch",
    ),
    ("ann-missing-image-id", _delete(("annotations", 1, "image_id")), "annotations[1]", 9002, "image_id"),
    ("bbox-5-numbers", _set(("annotations", 1, "bbox"), [1, 2, 3, 4, 5]), "annotations[1]", 9002, "bbox"),
    ("keypoints-3-points", _set(("annotations", 0, "keypoints"), [[1, 2, 1]] * 3), "annotations[0]", 9001, "keypoints"),
    ("keypoints-4-values", _set(("annotations", 0, "keypoints", 0), [1, 2, 1, 1]), "annotations[0]", 9001, "keypoints"),
    ("keypoints-not-numbers", _set(("annotations", 0, "keypoints"), "pelvis"), "annotations[0]", 9001, "keypoints"),
    (
        "position-3-numbers",
        _set(("annotations", 3, "position_on_pitch"), [1, 2, 3]),
        "annotations[3]",
        9004,
        "position_on_pitch",
    ),
    (
        "keypoints3d-3-points",
        _set(("annotations", 0, "keypoints_3d"), [[0, 0, 0, 1]] * 3),
        "annotations[0]",
        9001,
        "keypoints_3d",
    ),
    (
        "keypoints3d-3-values",
        _set(("annotations", 0, "keypoints_3d", 1), [0, 0, 0]),
        "annotations[0]",
        9001,
        "keypoints_3d",
    ),
    ("bbox-nan", _set(("annotations", 1, "bbox", 2), NAN), "annotations[1]", 9002, "bbox"),
    ("keypoints-nan", _set(("annotations", 2, "keypoints", 1, 0), NAN), "annotations[2]", 9003, "keypoints"),
    (
        "position-inf",
        _set(("annotations", 0, "position_on_pitch", 1), INF),
        "annotations[0]",
        9001,
        "position_on_pitch",
    ),
    ("area-nan", _set(("annotations", 0, "area"), NAN), "annotations[0]", 9001, "area"),
    ("keypoints3d-nan", _set(("annotations", 0, "keypoints_3d", 0, 2), NAN), "annotations[0]", 9001, "keypoints_3d"),
    ("camera-inf", _set(("images", 1, "camera_matrix", 2, 3), INF), "images[1]", 7002, "camera_matrix"),
    ("dist-poly-nan", _set(("images", 0, "dist_poly", 4), NAN), "images[0]", 7001, "dist_poly"),
    ("camera-4x4", _set(("images", 0, "camera_matrix"), np.eye(4).tolist()), "images[0]", 7001, "camera_matrix"),
    ("camera-3x3", _set(("images", 1, "camera_matrix"), np.eye(3).tolist()), "images[1]", 7002, "camera_matrix"),
    ("camera-flat", _set(("images", 1, "camera_matrix"), list(range(12))), "images[1]", 7002, "camera_matrix"),
    ("dist-poly-8", _set(("images", 0, "dist_poly"), [0.0] * 8), "images[0]", 7001, "dist_poly"),
    ("undist-poly-10", _set(("images", 1, "undist_poly"), [0.0] * 10), "images[1]", 7002, "undist_poly"),
    ("duplicate-image-id", _duplicate_image_id, "images[1]", 7001, "id"),
    ("duplicate-annotation-id", _duplicate_annotation_id, "annotations[1]", 9001, "id"),
    ("unknown-image", _set(("annotations", 2, "image_id"), 4242), "annotations[2]", 9003, "image_id"),
    ("bbox-beyond-right", _set(("annotations", 1, "bbox"), [60.0, 3.0, 8.0, 20.0]), "annotations[1]", 9002, "bbox"),
    ("bbox-beyond-bottom", _set(("annotations", 3, "bbox"), [2.0, 50.0, 8.0, 20.0]), "annotations[3]", 9004, "bbox"),
    ("bbox-negative-x", _set(("annotations", 0, "bbox"), [-5.0, 3.0, 8.0, 20.0]), "annotations[0]", 9001, "bbox"),
    ("bbox-negative-width", _set(("annotations", 0, "bbox"), [20.0, 3.0, -8.0, 20.0]), "annotations[0]", 9001, "bbox"),
    ("width-zero", _set(("images", 0, "width"), 0), "images[0]", 7001, "width"),
    ("width-float", _set(("images", 0, "width"), 64.5), "images[0]", 7001, "width"),
    ("category-2", _set(("annotations", 0, "category_id"), 2), "annotations[0]", 9001, "category_id"),
]


def _bad(coco, mutate):
    data = coco()
    mutate(data)
    return data


def _assert_names(err: Exception, source, entry: str, entry_id: int, field: str):
    message = str(err)
    assert str(source) in message, f"the message does not name the file: {message}"
    assert entry in message and str(entry_id) in message, f"the message does not name the entry: {message}"
    assert f"'{field}'" in message, f"the message does not name the field {field!r}: {message}"


@pytest.mark.parametrize(
    ("mutate", "entry", "entry_id", "field"), [c[1:] for c in ERROR_CASES], ids=[c[0] for c in ERROR_CASES]
)
def test_load_rejects_with_file_entry_and_field(tmp_path, coco, mutate, entry, entry_id, field):
    # json.dumps writes NaN/Infinity, which Python's json reads back: the validator must catch them.
    path = _write(tmp_path / "annotations" / "val.json", _bad(coco, mutate))
    with pytest.raises(SynLocFormatError) as info:
        load_annotations(path)
    _assert_names(info.value, path, entry, entry_id, field)


@pytest.mark.parametrize(
    ("mutate", "entry", "entry_id", "field"), [c[1:] for c in ERROR_CASES], ids=[c[0] for c in ERROR_CASES]
)
def test_write_of_bad_data_writes_nothing(tmp_path, coco, mutate, entry, entry_id, field):
    target = write_annotations(tmp_path / "val.json", coco())
    before = target.read_bytes()
    with pytest.raises(SynLocFormatError) as info:
        write_annotations(target, _bad(coco, mutate))
    _assert_names(info.value, target, entry, entry_id, field)
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["val.json"], "temporary files were left behind"


@pytest.mark.parametrize(("field", "value"), [("id", "x"), ("id", [1]), ("image_id", [7001])], ids=str)
def test_annotation_ids_must_be_integers(tmp_path, coco, field, value):
    data = coco()
    data["annotations"][1][field] = value
    path = _write(tmp_path / "val.json", data)
    with pytest.raises(SynLocFormatError) as info:
        load_annotations(path)
    _assert_names(info.value, path, "annotations[1]", 9002 if field == "image_id" else value, field)


def test_write_of_bad_data_creates_no_file(tmp_path, coco):
    with pytest.raises(SynLocFormatError):
        write_annotations(tmp_path / "new" / "val.json", _bad(coco, _duplicate_image_id))
    assert not (tmp_path / "new" / "val.json").exists()
    assert not list(tmp_path.rglob("*.part"))


def test_top_level_lists_required(tmp_path, coco):
    for field, value in (("images", None), ("annotations", None), ("annotations", {"0": 1})):
        data = coco()
        if value is None and field == "images":
            del data[field]
        else:
            data[field] = value
        path = _write(tmp_path / "val.json", data)
        with pytest.raises(SynLocFormatError, match=rf"val\.json.*'{field}'"):
            load_annotations(path)


def test_file_without_annotations_has_no_ground_truth(tmp_path, coco):
    # The challenge's public file: the devkit's split_challenge.py deletes the `annotations` key.
    data = coco()
    del data["annotations"]
    loaded = load_annotations(_write(tmp_path / "challenge_public.json", data))
    assert loaded["annotations"] == [] and loaded["has_ground_truth"] is False
    written = write_annotations(tmp_path / "again.json", loaded)
    assert "annotations" not in json.loads(written.read_text())
    with_gt = load_annotations(_write(tmp_path / "val.json", coco()))
    assert with_gt["has_ground_truth"] is True and with_gt["annotations"]
    # An empty list is a split with ground truth and no people, not a split without ground truth.
    empty = coco()
    empty["annotations"] = []
    assert load_annotations(_write(tmp_path / "empty.json", empty))["has_ground_truth"] is True


def test_small_box_overhang_is_tolerated(tmp_path, coco):
    # Tight boxes of rendered people may reach half a pixel past the border.
    data = coco()
    data["annotations"][1]["bbox"] = [56.5, 3.0, 8.0, 20.0]
    load_annotations(_write(tmp_path / "val.json", data))


# --- image files ----------------------------------------------------------------------------------------


def test_check_images_missing_file(tmp_path, make_split):
    ann_file = make_split(tmp_path)
    (tmp_path / "val" / "000001.jpg").unlink()
    data = load_annotations(ann_file)  # image files are not opened on load
    with pytest.raises(SynLocFormatError) as info:
        validate_annotations(data, str(ann_file), image_dir=tmp_path / "val", check_images=True)
    _assert_names(info.value, ann_file, "images[1]", 7002, "file_name")
    assert "000001.jpg" in str(info.value)


def test_check_images_other_size(tmp_path, make_split, coco):
    data = coco()
    ann_file = make_split(tmp_path, coco=data)
    data["images"][0]["width"], data["images"][0]["height"] = 128, 96
    ann_file.write_text(json.dumps(data))
    with pytest.raises(SynLocFormatError) as info:
        validate_annotations(load_annotations(ann_file), str(ann_file), image_dir=tmp_path / "val", check_images=True)
    _assert_names(info.value, ann_file, "images[0]", 7001, "width/height")
    assert "64x48" in str(info.value) and "128x96" in str(info.value)


def test_check_images_unreadable_file(tmp_path, make_split):
    ann_file = make_split(tmp_path)
    (tmp_path / "val" / "000001.jpg").write_bytes(b"an interrupted download")
    with pytest.raises(SynLocFormatError) as info:
        SynLocDataset(tmp_path, "val").check_images()
    _assert_names(info.value, ann_file, "images[1]", 7002, "file_name")


def test_dataset_checks_images_lazily_or_on_request(tmp_path, make_split):
    ann_file = make_split(tmp_path)
    (tmp_path / "val" / "000001.jpg").unlink()
    ds = SynLocDataset(tmp_path, "val")  # not decoded nor opened on construction
    ds.check_images([0])
    assert ds[0]["image"].shape == (48, 64, 3)
    with pytest.raises(SynLocFormatError) as info:
        ds.check_images()
    _assert_names(info.value, ann_file, "images[1]", 7002, "file_name")
    with pytest.raises(SynLocFormatError, match="000001.jpg"):
        ds[1]
    with pytest.raises(SynLocFormatError, match="file_name"):
        SynLocDataset(tmp_path, "val", check_images=True)


def test_dataset_rejects_image_of_other_size(tmp_path, make_split):
    ann_file = make_split(tmp_path)
    assert cv2.imwrite(str(tmp_path / "val" / "000001.jpg"), np.zeros((30, 40, 3), np.uint8))
    ds = SynLocDataset(tmp_path, "val")
    ds.check_images([0])
    with pytest.raises(SynLocFormatError) as info:
        ds.check_images()
    _assert_names(info.value, ann_file, "images[1]", 7002, "width/height")
    assert "40x30" in str(info.value)
    with pytest.raises(SynLocFormatError, match="width/height"):
        ds[1]


# --- the dataset ----------------------------------------------------------------------------------------


def test_dataset_items(tmp_path, make_split):
    ann_file = make_split(tmp_path)
    raw = json.loads(ann_file.read_text())
    ds = SynLocDataset(tmp_path, "val")
    assert len(ds) == 2
    item = ds[1]
    assert item["image_id"] == 7002 and item["file_name"] == "000001.jpg"
    assert (item["width"], item["height"]) == (80, 60)
    assert item["image"].shape == (60, 80, 3) and item["image"].dtype == np.uint8
    assert item["camera_matrix"].shape == (3, 4) and item["camera_matrix"].dtype == np.float64
    assert item["dist_poly"].shape == (9,) and item["dist_poly"].dtype == np.float64
    assert item["undist_poly"].shape == (9,) and item["undist_poly"].dtype == np.float64
    np.testing.assert_array_equal(item["camera_matrix"], raw["images"][1]["camera_matrix"])
    assert [a["id"] for a in item["annotations"]] == [9003, 9004]
    assert all(len(a["keypoints"]) == 6 and a["iscrowd"] == 0 for a in item["annotations"])
    assert ds.image_path(1) == tmp_path / "val" / "000001.jpg"
    assert ds[-1]["image_id"] == 7002
    with pytest.raises(IndexError):
        ds[2]
    assert ds.coco["images"][0]["id"] == 7001


def test_dataset_yields_rgb(tmp_path, make_split):
    make_split(tmp_path)  # pure red frames, written by OpenCV in BGR order
    image = SynLocDataset(tmp_path, "val")[0]["image"]
    red, green, blue = (image[..., c].astype(int).mean() for c in range(3))
    assert red > 240 and green < 15 and blue < 15


def test_dataset_missing_split_names_the_layout(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"annotations/<split>\.json"):
        SynLocDataset(tmp_path, "val")


def _fullhd(tmp_path, make_split, coco):
    """4K-style annotations (declared 128x96, 160x120) beside frames at half the size in another folder."""
    data = coco(sizes=((128, 96), (160, 120)))
    make_split(tmp_path / "4k", coco=data, disk_scale=0.5, images_root=tmp_path / "hd")
    return data


def test_fullhd_scale_halves_pixels_and_keeps_cameras(tmp_path, make_split, coco):
    data = _fullhd(tmp_path, make_split, coco)
    full = SynLocDataset(tmp_path / "4k", "val", images_root=tmp_path / "hd")
    half = SynLocDataset(tmp_path / "4k", "val", scale=0.5, images_root=tmp_path / "hd")
    half.check_images()
    with pytest.raises(SynLocFormatError, match="width/height"):
        full.check_images()
    item = half[0]
    assert (item["width"], item["height"]) == (64, 48) and item["image"].shape == (48, 64, 3)
    np.testing.assert_array_equal(item["camera_matrix"], data["images"][0]["camera_matrix"])
    np.testing.assert_array_equal(item["dist_poly"], data["images"][0]["dist_poly"])
    np.testing.assert_array_equal(item["undist_poly"], data["images"][0]["undist_poly"])
    for ann, ref in zip(item["annotations"], full.meta(0)["annotations"], strict=True):
        np.testing.assert_allclose(ann["bbox"], np.asarray(ref["bbox"]) / 2)
        assert ann["area"] == pytest.approx(ref["area"] / 4)
        kp, kp_ref = np.reshape(ann["keypoints"], (2, 3)), np.reshape(ref["keypoints"], (2, 3))
        # Keypoints are pixel centres: the 2x2 block of pixels centred at (2u + 0.5) is pixel u of the half.
        np.testing.assert_allclose(kp[:, :2], (kp_ref[:, :2] + 0.5) / 2 - 0.5)
        np.testing.assert_array_equal(kp[:, 2], kp_ref[:, 2])
        assert ann["keypoints_3d"] == ref["keypoints_3d"]
        assert ann["position_on_pitch"] == ref["position_on_pitch"]
    assert full.meta(0)["width"] == 128, "scaling must not touch the unscaled dataset's annotations"


def test_resolve_scale_auto_reads_the_frame_headers(tmp_path, make_split, coco):
    _fullhd(tmp_path, make_split, coco)
    assert resolve_scale(tmp_path / "4k", "val", "auto", images_root=tmp_path / "hd") == pytest.approx(0.5)
    assert resolve_scale(tmp_path / "4k", "val", 0.25, images_root=tmp_path / "hd") == 0.25
    make_split(tmp_path / "same")
    assert resolve_scale(tmp_path / "same", "val", "auto") == pytest.approx(1.0)


def test_open_split_fullhd_from_config(tmp_path, make_split, coco):
    from synloc_exp.orchestration.config import compose

    _fullhd(tmp_path, make_split, coco)
    cfg = compose(["data=synloc_fullhd", f"data.root={tmp_path / '4k'}", f"data.images_root={tmp_path / 'hd'}"])
    ds = open_split(cfg, "val")
    assert ds.scale == pytest.approx(0.5)
    assert ds[1]["image"].shape == (60, 80, 3) and ds[1]["width"] == 80


def test_dataset_fingerprint_follows_annotations_and_image_files(tmp_path, make_split, coco):
    ann_file = make_split(tmp_path)
    first = dataset_fingerprint(tmp_path, "val")
    assert first == dataset_fingerprint(tmp_path, "val")
    data = copy.deepcopy(json.loads(ann_file.read_text()))
    data["annotations"][0]["position_on_pitch"] = [1.5, 2.0]
    ann_file.write_text(json.dumps(data))
    second = dataset_fingerprint(tmp_path, "val")
    assert second != first
    (tmp_path / "val" / "000002.jpg").write_bytes(b"extra frame")
    assert dataset_fingerprint(tmp_path, "val") != second
