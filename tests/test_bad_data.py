"""Bad data given as ``data=synloc data.root=<copy>``: each case is a SynLocFormatError naming the file, the
entry, the field and what was expected, raised before anything uses the entry (issue #15, item 8)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from synloc_exp.data import SynLocDataset, SynLocFormatError, load_annotations, validate_annotations
from synloc_exp.data.format import image_size
from synloc_exp.data.sources import open_split, resolve_scale


def write_image(path, width: int, height: int) -> None:
    assert cv2.imwrite(str(path), np.zeros((height, width, 3), np.uint8))


def _assert_names(err: Exception, source, entry: str, field: str | None, *expected: str) -> None:
    message = str(err)
    assert message.startswith(f"{source}: {entry}"), f"the message does not start with file and entry: {message}"
    if field is not None:
        assert f"field '{field}': expected " in message, f"the message does not name the field {field!r}: {message}"
    for text in expected:
        assert text in message, f"{text!r} is not in the message: {message}"


# --- data.scale=auto: the annotation file is validated before any entry is read --------------------------


def _top_level_list(root, data):
    return data["images"]


def _no_images(root, data):
    del data["images"]
    return data


def _set_image(field, value):
    def mutate(root, data):
        data["images"][0][field] = value
        return data

    return mutate


def _no_image_id(root, data):
    del data["images"][0]["id"]
    return data


def _string_ids(root, data):
    for image in data["images"]:
        image["id"] = str(image["id"])
    for ann in data["annotations"]:
        ann["image_id"] = str(ann["image_id"])
    return data


def _first_frame_missing(root, data):
    (root / "val" / "000000.jpg").unlink()
    return data


def _first_frame_not_an_image(root, data):
    (root / "val" / "000000.jpg").write_bytes(b"<html>403 Forbidden</html>")
    return data


def _first_frame_resized(root, data):
    write_image(root / "val" / "000000.jpg", 32, 24)
    return data


# (case id, mutation of (root, annotation dict) -> what the annotation file holds, entry, field, expected texts)
SCALE_CASES = [
    ("top-level-list", _top_level_list, "top level", None, ("expected a COCO dict", "got a list")),
    ("no-images", _no_images, "top level", "images", ("a list",)),
    ("width-string", _set_image("width", "480"), "images[0] (id 7001)", "width", ("a positive integer, got '480'",)),
    ("width-zero", _set_image("width", 0), "images[0] (id 7001)", "width", ("a positive integer, got 0",)),
    ("no-id", _no_image_id, "images[0] (id ?)", "id", ("present",)),
    ("string-ids", _string_ids, "images[0] (id '7001')", "id", ("an integer, got '7001'",)),
    ("first-frame-missing", _first_frame_missing, "images[0] (id 7001)", "file_name", ("000000.jpg",)),
    ("first-frame-not-image", _first_frame_not_an_image, "images[0] (id 7001)", "file_name", ("000000.jpg",)),
    ("first-frame-resized", _first_frame_resized, "images[0] (id 7001)", "width/height", ("000000.jpg", "32x24")),
]


def _bad_split(tmp_path, make_split, mutate):
    root = tmp_path / "SpiideoSynLoc"
    ann_file = make_split(root)
    ann_file.write_text(json.dumps(mutate(root, json.loads(ann_file.read_text()))))
    return root, ann_file


@pytest.mark.parametrize(
    ("mutate", "entry", "field", "expected"), [c[1:] for c in SCALE_CASES], ids=[c[0] for c in SCALE_CASES]
)
def test_scale_auto_rejects_before_reading_an_entry(tmp_path, make_split, mutate, entry, field, expected):
    root, ann_file = _bad_split(tmp_path, make_split, mutate)
    with pytest.raises(SynLocFormatError) as info:
        resolve_scale(root, "val", "auto")
    _assert_names(info.value, ann_file, entry, field, *expected)


@pytest.mark.parametrize(
    ("mutate", "entry", "field", "expected"), [c[1:] for c in SCALE_CASES], ids=[c[0] for c in SCALE_CASES]
)
def test_data_synloc_on_a_bad_copy_fails_at_open(tmp_path, make_split, mutate, entry, field, expected):
    from synloc_exp.orchestration.config import compose

    root, ann_file = _bad_split(tmp_path, make_split, mutate)
    cfg = compose(["data=synloc", f"data.root={root}"])
    assert cfg.data.scale == "auto"
    with pytest.raises(SynLocFormatError) as info:
        open_split(cfg, "val")
    _assert_names(info.value, ann_file, entry, field, *expected)


def test_scale_auto_names_the_one_frame_at_another_scale(tmp_path, make_split, coco):
    # Three frames at half size, one at full size: the split is at 0.5 and the full-size frame is the odd one.
    data = coco(sizes=((64, 48), (80, 60), (64, 48), (96, 72)))
    ann_file = make_split(tmp_path, coco=data, disk_scale=0.5)
    assert resolve_scale(tmp_path, "val", "auto") == pytest.approx(0.5)
    write_image(tmp_path / "val" / "000002.jpg", 64, 48)
    with pytest.raises(SynLocFormatError) as info:
        resolve_scale(tmp_path, "val", "auto")
    _assert_names(info.value, ann_file, "images[2] (id 7003)", "width/height", "000002.jpg", "32x24", "64x48")


# --- task.check_images=all: every frame is decoded ---------------------------------------------------------


def _truncate(path, keep: int = -20):
    path.write_bytes(path.read_bytes()[:keep])
    image_size(path)  # the header is intact: only decoding the pixels can tell


def test_check_images_decodes_whole_frame(tmp_path, make_split):
    ann_file = make_split(tmp_path)
    _truncate(tmp_path / "val" / "000001.jpg")
    dataset = SynLocDataset(tmp_path, "val")
    dataset.check_images([0])
    with pytest.raises(SynLocFormatError) as info:
        dataset.check_images()
    _assert_names(info.value, ann_file, "images[1] (id 7002)", "file_name", "000001.jpg", "truncated")
    with pytest.raises(SynLocFormatError) as info:
        validate_annotations(load_annotations(ann_file), str(ann_file), image_dir=tmp_path / "val", check_images=True)
    _assert_names(info.value, ann_file, "images[1] (id 7002)", "file_name", "truncated")


# --- annotation entries ------------------------------------------------------------------------------------


def _set(*path_and_value):
    *path, value = path_and_value

    def mutate(data):
        node = data
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value

    return mutate


_ZERO_CAMERA = np.zeros((3, 4)).tolist()
# The first two rotation columns are parallel: det R = 0 although every number is finite and t is sound.
_SINGULAR_CAMERA = [[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 50.0]]

# (case id, mutation, entry, field, expected texts)
ENTRY_CASES = [
    ("keypoints-pairs", _set("annotations", 0, "keypoints", [[6.0, 13.0], [6.5, 22.0], [1.0, 1.0]]), "keypoints"),
    ("keypoints-pair-and-quad", _set("annotations", 0, "keypoints", [[6.0, 13.0], [6.5, 22.0, 1, 1]]), "keypoints"),
    (
        "keypoints-named-pairs",
        _set("annotations", 0, "keypoints", {"pelvis": [6, 13], "pelvis_ground": [6, 22, 1, 1]}),
        "keypoints",
    ),
    ("keypoints-strings", _set("annotations", 0, "keypoints", ["6", "13", "1", "6.5", "22", "1"]), "keypoints"),
    ("visibility-7", _set("annotations", 0, "keypoints", [[6.0, 13.0, 7], [6.5, 22.0, 1]]), "keypoints"),
    ("visibility-7-flat", _set("annotations", 0, "keypoints", [6.0, 13.0, 1, 6.5, 22.0, 7]), "keypoints"),
    ("visibility-half", _set("annotations", 0, "keypoints", [[6.0, 13.0, 0.5], [6.5, 22.0, 1]]), "keypoints"),
    ("bbox-zero-width", _set("annotations", 0, "bbox", [2.0, 3.0, 0.0, 20.0]), "bbox"),
    ("bbox-zero-height", _set("annotations", 0, "bbox", [2.0, 3.0, 8.0, 0.0]), "bbox"),
    ("file-name-escapes", _set("images", 0, "file_name", "../../x.jpg"), "file_name"),
    ("file-name-escapes-deeper", _set("images", 0, "file_name", "a/../../x.jpg"), "file_name"),
    ("file-name-absolute", _set("images", 0, "file_name", "/etc/x.jpg"), "file_name"),
    ("file-name-windows-absolute", _set("images", 0, "file_name", "C:\\x.jpg"), "file_name"),
    ("file-name-not-string", _set("images", 0, "file_name", 7), "file_name"),
    ("file-name-empty", _set("images", 0, "file_name", ""), "file_name"),
    ("width-true", _set("images", 0, "width", True), "width"),
    ("camera-all-zero", _set("images", 0, "camera_matrix", _ZERO_CAMERA), "camera_matrix"),
    ("camera-singular-rotation", _set("images", 0, "camera_matrix", _SINGULAR_CAMERA), "camera_matrix"),
]
_ENTRY = {"annotations": "annotations[0] (id 9001)", "images": "images[0] (id 7001)"}
_EXPECTED = {
    "keypoints": "[[u, v, visibility], [u, v, visibility]]",
    "bbox": "positive width and height",
    "file_name": "a relative path inside the split folder",
    "width": "a positive integer",
    "camera_matrix": "det R",
}


@pytest.mark.parametrize(("mutate", "field"), [(c[1], c[2]) for c in ENTRY_CASES], ids=[c[0] for c in ENTRY_CASES])
def test_load_rejects_bad_entry(tmp_path, coco, mutate, field):
    data = coco()
    mutate(data)
    kind = "images" if field in ("file_name", "width", "camera_matrix") else "annotations"
    path = tmp_path / "annotations" / "val.json"
    path.parent.mkdir()
    path.write_text(json.dumps(data))
    with pytest.raises(SynLocFormatError) as info:
        load_annotations(path)
    _assert_names(info.value, path, _ENTRY[kind], field, _EXPECTED[field])


def test_released_forms_still_load(tmp_path, coco):
    # Nested triples (the release), flat (results files) and named points all load to the same flat list;
    # visibility 0 and 2 are COCO's "not labelled" and "visible"; a file name may sit in a subfolder.
    data = coco()
    data["annotations"][0]["keypoints"] = [[6.0, 13.0, 0], [6.5, 22.0, 2]]
    data["annotations"][1]["keypoints"] = [16.0, 18.0, 1, 16.5, 27.0, 1]
    data["annotations"][2]["keypoints"] = {"pelvis": [6.0, 13.0, 1], "pelvis_ground": [6.5, 22.0, 1]}
    data["images"][1]["file_name"] = "frames/000001.jpg"
    data["images"][1]["camera_matrix"] = (-np.asarray(data["images"][1]["camera_matrix"])).tolist()
    path = tmp_path / "val.json"
    path.write_text(json.dumps(data))
    loaded = load_annotations(path)
    assert [a["keypoints"] for a in loaded["annotations"][:3]] == [
        [6.0, 13.0, 0.0, 6.5, 22.0, 2.0],
        [16.0, 18.0, 1.0, 16.5, 27.0, 1.0],
        [6.0, 13.0, 1.0, 6.5, 22.0, 1.0],
    ]
