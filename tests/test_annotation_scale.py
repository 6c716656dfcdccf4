"""Annotation files at the release's scale (issue 25): a split is parsed once per process however many readers
open it, the shared parse cannot be changed through what they get, and the columns give back the dicts the
file holds (at any pixel scale), checked as the per-entry checks check them."""

from __future__ import annotations

import copy
import gc
import json
import os
import time
import types

import numpy as np
import pytest
from omegaconf import OmegaConf

import synloc_exp.data.format as fmt
import synloc_exp.evaluation.inputs as inputs
from conftest import FIRST_IMAGE_ID, synthetic_coco
from synloc_exp.data import SynLocDataset, load_annotations, normalize_annotations, scale_coco, validate_annotations
from synloc_exp.data.format import annotation_table, cached_annotation_table
from synloc_exp.data.sources import resolve_scale, split_has_ground_truth
from synloc_exp.evaluation import evaluate_locsim
from synloc_exp.evaluation.inputs import load_gt
from synloc_exp.io import write_json


@pytest.fixture
def parses(monkeypatch):
    """The paths ``synloc_exp.data.format`` parses (and the evaluation's own parses), from a clear cache."""
    fmt.clear_annotation_cache()
    seen = []
    for module in (fmt, inputs):
        real = module.read_json
        monkeypatch.setattr(module, "read_json", lambda p, real=real: seen.append(str(p)) or real(p))
    yield seen
    fmt.clear_annotation_cache()


def by_frame(coco: dict) -> list[list[dict]]:
    """The annotations of each image of ``coco``, images by id, annotations in file order."""
    images = sorted(coco["images"], key=lambda im: im["id"])
    return [[a for a in coco["annotations"] if a["image_id"] == im["id"]] for im in images]


# ---- parsed once -------------------------------------------------------------------------------------------


def test_a_split_opened_by_every_reader_is_parsed_once(tmp_path, make_split, parses):
    ann_file = make_split(tmp_path)
    assert cached_annotation_table(ann_file) is None
    cfg = OmegaConf.create({"data": {}})
    assert split_has_ground_truth(cfg, tmp_path, "val")  # the experiment's unscored_splits
    assert resolve_scale(tmp_path, "val", "auto") == 1.0  # open_split's data.scale=auto
    full, half = SynLocDataset(tmp_path, "val"), SynLocDataset(tmp_path, "val", scale=0.5)
    loaded = load_annotations(ann_file)
    gt = load_gt(ann_file, scoring=False)  # the evaluation, in the same process
    assert parses == [str(ann_file)]
    assert full.annotation_table is half.annotation_table is annotation_table(ann_file)
    assert gt.data == loaded == normalize_annotations(json.loads(ann_file.read_text()))


def test_a_file_changed_on_disk_is_parsed_again(tmp_path, make_split, parses, monkeypatch):
    ann_file = make_split(tmp_path)
    first = SynLocDataset(tmp_path, "val")
    data = json.loads(ann_file.read_text())
    data["annotations"][0]["bbox"][0] = 3.0  # was 2.0: the same size, within the timestamps' resolution
    size = ann_file.stat().st_size
    ann_file.write_text(json.dumps(data))
    assert ann_file.stat().st_size == size
    second = SynLocDataset(tmp_path, "val")
    assert len(parses) == 2
    assert first.annotations(0)[0]["bbox"][0] == 2.0 and second.annotations(0)[0]["bbox"][0] == 3.0

    data["annotations"][0]["bbox"][0] = 4.0
    write_json(ann_file, data)  # an atomic replacement: another inode
    assert SynLocDataset(tmp_path, "val").annotations(0)[0]["bbox"][0] == 4.0 and len(parses) == 3

    # A file last changed long before it was read is known by its stat alone, without reading its content.
    old = time.time() - 3600
    os.utime(ann_file, (old, old))
    hashes = []
    real_hash = fmt.sha256_file
    monkeypatch.setattr(fmt, "sha256_file", lambda p: hashes.append(p) or real_hash(p))
    SynLocDataset(tmp_path, "val")
    SynLocDataset(tmp_path, "val")
    assert len(parses) == 4 and hashes == []


# ---- read-only sharing -------------------------------------------------------------------------------------


def test_what_a_reader_gets_is_its_own(tmp_path, make_split, coco):
    raw = coco()
    ann_file = make_split(tmp_path, coco=raw)
    expected = by_frame(normalize_annotations(raw))
    dataset = SynLocDataset(tmp_path, "val")
    got = dataset.annotations(0)
    got[0]["bbox"][0] = -1.0
    got[0]["keypoints_3d"][0][0] = -1.0
    got[0]["player_type"] = "changed"
    got.clear()
    dataset.coco["annotations"][0]["keypoints"][0] = -1.0
    load_annotations(ann_file)["images"][0]["camera_matrix"][0][0] = 9.0
    dataset.calibration(0)["camera_matrix"][0, 0] = 9.0
    with pytest.raises(ValueError, match="read-only"):
        dataset.annotation_table.annotations.array("bbox")[0, 0] = -1.0
    again = SynLocDataset(tmp_path, "val")
    assert [again.annotations(i) for i in range(len(again))] == expected
    assert dataset.annotations(0) == expected[0]
    np.testing.assert_array_equal(again.calibration(0)["camera_matrix"], raw["images"][0]["camera_matrix"])


def test_the_dataset_holds_no_dict_per_annotation(tmp_path, make_split, coco):
    """What a data-loader worker inherits: the Python objects reachable from the dataset are as many for 4
    annotations as for 400 (the annotations are arrays), so the worker has nothing to copy per annotation."""

    def reachable(dataset) -> int:
        """Objects reachable from ``dataset``'s data (not through its class, modules or functions)."""
        seen, todo = set(), [dataset]
        while todo:
            obj = todo.pop()
            if id(obj) not in seen and not isinstance(obj, type | types.ModuleType | types.FunctionType):
                seen.add(id(obj))
                todo.extend(gc.get_referents(obj))
        return len(seen)

    small, many = coco(), coco()
    many["annotations"] = [{**a, "id": 4 * k + j} for k in range(100) for j, a in enumerate(small["annotations"])]
    paths = [make_split(tmp_path / name, coco=data) for name, data in (("small", small), ("many", many))]
    counts = [reachable(SynLocDataset(p.parents[1], "val")) for p in paths]
    assert len(SynLocDataset(tmp_path / "many", "val").annotations(0)) == 200
    assert counts[0] == counts[1], counts


# ---- the same dicts --------------------------------------------------------------------------------------


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_the_dataset_gives_the_dicts_of_the_file_at_its_scale(tmp_path, make_split, scale):
    raw = synthetic_coco(people=3)
    raw["images"].reverse()  # frames are served by id, annotations in the file's order
    raw["annotations"].reverse()
    make_split(tmp_path, coco=raw)
    reference = scale_coco(normalize_annotations(raw), scale)  # the dict implementation
    dataset = SynLocDataset(tmp_path, "val", scale=scale)
    assert dataset.coco == reference
    images = sorted(reference["images"], key=lambda im: im["id"])
    for index, (image, people) in enumerate(zip(images, by_frame(reference), strict=True)):
        meta = dataset.meta(index)
        assert meta["annotations"] == people
        assert (meta["image_id"], meta["width"], meta["height"]) == (image["id"], image["width"], image["height"])
    # By hand: frame 7001's first person, bbox [2, 3, 8, 20], area 120, pelvis at (6, 13), in the file.
    first = dataset.meta(0)
    assert first["image_id"] == FIRST_IMAGE_ID and first["annotation_size"] == (64, 48)
    person = first["annotations"][-1]  # reversed in the file
    if scale == 1.0:
        assert person["bbox"] == [2.0, 3.0, 8.0, 20.0] and person["keypoints"][:2] == [6.0, 13.0]
        assert type(person["area"]) is int and type(person["keypoints_3d"][0][3]) is int  # as the file has them
    else:
        assert (first["width"], first["height"]) == (32, 24)
        assert person["bbox"] == [1.0, 1.5, 4.0, 10.0] and person["area"] == 30.0
        assert person["keypoints"][:2] == [0.5 * 6.5 - 0.5, 0.5 * 13.5 - 0.5]  # pixel centres: 2.75, 6.25


def test_irregular_records_load_as_they_are(tmp_path, make_split, coco):
    raw = coco()
    del raw["annotations"][1]["area"]  # optional: a column that some records lack
    raw["annotations"][0]["attributes"] = {"team": [1, 2]}  # a nested extra field
    raw["annotations"][2]["keypoints"] = [16.0, 18.0, 1, 16.5, 27.0, 1]  # flat among nested
    raw["images"][1]["camera_matrix"][2][3] = 12  # an integer among floats
    ann_file = make_split(tmp_path, coco=raw)
    loaded = load_annotations(ann_file)
    assert loaded == normalize_annotations(raw)
    assert "area" not in loaded["annotations"][1] and type(loaded["images"][1]["camera_matrix"][2][3]) is int
    dataset = SynLocDataset(tmp_path, "val")
    dataset.annotations(0)[0]["attributes"]["team"].append(3)
    assert dataset.annotations(0)[0]["attributes"] == {"team": [1, 2]}
    assert [dataset.annotations(i) for i in range(len(dataset))] == by_frame(loaded)


def _tweak(path, value):
    def apply(data):
        entry = data
        for key in path[:-1]:
            entry = entry[key]
        entry[path[-1]] = value(entry[path[-1]]) if callable(value) else value

    return apply


CHECKS = {
    "box-at-the-tolerance": _tweak(["annotations", 0, "bbox"], [57.0, 3.0, 8.0, 20.0]),  # x + w = 64 + 1
    "box-past-the-tolerance": _tweak(["annotations", 0, "bbox"], [57.25, 3.0, 8.0, 20.0]),
    "box-left-of-the-tolerance": _tweak(["annotations", 0, "bbox"], [-1.25, 3.0, 8.0, 20.0]),
    "visibility-3": _tweak(["annotations", 1, "keypoints"], [[6.0, 13.0, 3], [6.5, 22.0, 1]]),
    "duplicate-annotation-id": _tweak(["annotations", 3, "id"], 9001),
    "duplicate-image-id": _tweak(["images", 1, "id"], FIRST_IMAGE_ID),
    "unknown-image": _tweak(["annotations", 2, "image_id"], 1),
    "category-2": _tweak(["annotations", 2, "category_id"], 2),
    "id-float": _tweak(["annotations", 2, "id"], 9003.0),
    "position-nan": _tweak(["annotations", 3, "position_on_pitch"], [float("nan"), 1.0]),
    "position-bool": _tweak(["annotations", 3, "position_on_pitch"], [True, 1.0]),
    "keypoints-3d-short": _tweak(["annotations", 0, "keypoints_3d"], [[1.0, 2.0, 0.9], [1.0, 2.0, 0.0]]),
    "area-string": _tweak(["annotations", 0, "area"], "120"),
    "camera-det-1.01": _tweak(["images", 1, "camera_matrix"], lambda m: (np.asarray(m) * 1.01 ** (1 / 3)).tolist()),
    "poly-short": _tweak(["images", 0, "undist_poly"], [0.0] * 8),
    "width-zero": _tweak(["images", 0, "width"], 0),
    "file-name-up": _tweak(["images", 0, "file_name"], "a/../../x.jpg"),
    "file-name-dots-inside": _tweak(["images", 0, "file_name"], "a..b.jpg"),
}


@pytest.mark.parametrize("name", list(CHECKS))
def test_the_column_checks_agree_with_the_entry_checks(tmp_path, name):
    """Each file is loaded (checks on the columns) and checked entry by entry (the reference): the same
    verdict, the same message."""
    raw = synthetic_coco()
    CHECKS[name](raw)
    path = tmp_path / "val.json"
    path.write_text(json.dumps(raw))
    try:
        validate_annotations(normalize_annotations(raw, str(path)), str(path))
        expected = None
    except fmt.SynLocFormatError as err:
        expected = str(err)
    if expected is None:
        assert load_annotations(path) == normalize_annotations(raw)
    else:
        with pytest.raises(fmt.SynLocFormatError) as info:
            load_annotations(path)
        assert str(info.value) == expected
    assert (expected is None) == (name in ("box-at-the-tolerance", "file-name-dots-inside"))


def test_a_valid_file_is_checked_on_its_columns(tmp_path, make_split, coco, monkeypatch):
    """The per-entry checks (minutes on the release's train file) do not run on a file the columns pass."""
    ann_file = make_split(tmp_path, coco=coco(people=5))

    def per_entry(*args, **kwargs):
        raise AssertionError("the per-entry checks ran on a valid file")

    monkeypatch.setattr(fmt, "validate_annotations", per_entry)
    assert len(load_annotations(ann_file)["annotations"]) == 10


def test_the_evaluation_scores_the_cached_split_as_the_file(tmp_path, make_split, parses):
    ann_file = make_split(tmp_path)
    gt = load_annotations(ann_file)
    results = [
        {"image_id": a["image_id"], "category_id": 1, "score": 0.5 + 0.1 * k, "position_on_pitch": [x + 0.3 * k, y]}
        for k, a in enumerate(gt["annotations"])
        for x, y in [a["position_on_pitch"]]
    ]
    fmt.clear_annotation_cache()
    from_file = evaluate_locsim(ann_file, copy.deepcopy(results))
    SynLocDataset(tmp_path, "val")
    from_cache = evaluate_locsim(ann_file, copy.deepcopy(results))
    assert parses.count(str(ann_file)) == 3  # load_annotations, the evaluation's own parse, the dataset
    assert from_cache == from_file and 0 < from_file["map_locsim"] < 1
