"""The embedded benchmark holds what the paper is about (issue 18): low cameras, near and large athletes, bodies
of the real scene's proportions; and the statistics that show it, in 4K-equivalent pixels."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from synloc_exp.data import SynLocDataset, annotation_path, load_annotations
from synloc_exp.data.statistics import split_statistics, statistics_table, summarize
from synloc_exp.data.synthetic import ensure_dataset
from synloc_exp.data.synthetic.arenas import make_arena

CONF = Path(__file__).resolve().parents[1] / "conf" / "data" / "synthetic.yaml"


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory) -> Path:
    """The held-out splits of the default demo benchmark, exactly as ``task=generate_data scale=demo`` makes them."""
    cfg = OmegaConf.to_container(OmegaConf.load(CONF))
    cfg.update(root=str(tmp_path_factory.mktemp("demo")), splits=["val", "test", "challenge"])
    return ensure_dataset(cfg, progress=False)


@pytest.fixture(scope="module")
def demo_stats(demo_root):
    return {s: summarize(split_statistics(SynLocDataset(demo_root, s)), s) for s in ("val", "test", "challenge")}


def test_demo_test_split_holds_near_and_large_athletes(demo_stats):
    m = {k.split("/", 1)[1]: v for k, v in demo_stats["test"].items()}
    assert m["share_large"] >= 0.02
    assert m["share_within_18m"] >= 0.03
    assert 0.005 <= m["share_7_12m"] <= 0.01
    assert m["distance_min_m"] <= 9.0
    assert m["box_height_p99_px"] >= 300 and m["box_height_max_px"] >= 450
    assert 0.45 <= m["share_small"] <= 0.70
    # People per frame: a mean near 15, frames with fewer than 10.
    assert 13.0 <= m["people_per_image_mean"] <= 17.0 and m["share_images_under_10_people"] > 0.05


@pytest.mark.parametrize("split", ["val", "test", "challenge"])
def test_every_held_out_split_has_a_low_camera(demo_stats, split):
    assert demo_stats[split][f"{split}/cameras_below_12m"] >= 1
    assert demo_stats[split][f"{split}/camera_height_min_m"] < 12.0


def test_people_stand_where_real_people_stand(demo_root):
    """Players mostly in the middle and far thirds (5-10 % in the near one); people by the near touchline."""
    near_third = players = near_side = 0
    for split in ("val", "test", "challenge"):
        data = load_annotations(annotation_path(demo_root, split))
        arenas = {im["id"]: make_arena(0, im["arena"]) for im in data["images"]}
        for ann in data["annotations"]:
            arena = arenas[ann["image_id"]]
            x = ann["position_on_pitch"][0]
            half_width = arena.pitch_width / 2
            if ann["player_type"] == "Player":
                players += 1
                near_third += x < -half_width / 3
            near_side += x < -half_width - 0.3
    assert 0.04 <= near_third / players <= 0.11
    assert near_side >= 20, "substitutes, staff and the near assistant referee"


class _Frames:
    """One 960x540 frame of a camera at (0, 0, 10) looking along -x, holding the given annotations."""

    def __init__(self, anns):
        self.anns = anns

    def __len__(self):
        return 1

    def meta(self, index):
        camera = np.array([[0.0, 1, 0, 0], [0, 0, -1, 10.0], [-1, 0, 0, 0]])
        return {"width": 960, "height": 540, "camera_matrix": camera, "annotations": self.anns}


def _person(bbox, area, pelvis, ground, position):
    return {"bbox": bbox, "area": area, "keypoints": [[*pelvis, 1], [*ground, 1]], "position_on_pitch": position}


def test_statistics_scale_to_4k_and_count_cut_boxes():
    """A 960-wide frame reads as a 3840-wide one: boxes x4, areas x16; a box across a window edge is cut."""
    anns = [
        _person([10, 10, 10, 30], 200.0, (15, 20), (15, 40), [-6.0, 8.0]),
        _person([300, 10, 40, 30], 600.0, (310, 20), (310, 30), [0.0, 0.0]),
    ]
    stats = split_statistics(_Frames(anns))
    np.testing.assert_allclose(stats["height"], [120, 120])
    np.testing.assert_allclose(stats["area"], [3200, 9600])
    np.testing.assert_allclose(stats["distance"], [np.sqrt(36 + 64 + 100), 10.0])
    np.testing.assert_allclose(stats["displacement"], [80, 40])
    # The demo grid (slice 320, step 256): [300, 340] crosses the first window's right edge (320) but fits
    # the second ([256, 576]); [10, 20] lies inside the first.
    assert stats["cut"].tolist() == [False, True] and stats["uncovered"].tolist() == [False, False]
    assert stats["at_edge"].tolist() == [False, False]
    left = _person([0, 10, 5, 30], 90.0, (2, 20), (2, 40), [0, 0])
    corner = _person([940, 500, 20, 40], 90.0, (950, 510), (950, 539), [0, 0])
    assert split_statistics(_Frames([left, *anns, corner]))["at_edge"].tolist() == [True, False, False, True]
    m = summarize(stats, "x")
    assert m["x/share_large"] == 0.5 and m["x/share_small"] == 0.0  # 9600 >= 96^2, 3200 is medium
    assert m["x/share_within_18m"] == 1.0 and m["x/share_7_12m"] == 0.5
    assert m["x/camera_height_min_m"] == pytest.approx(10.0) and m["x/cameras_below_12m"] == 1.0
    table = statistics_table({"demo": m, "empty": summarize(split_statistics([]), "y")})
    assert "| share_large | 0.5 | -- |" in table and table.count("\n") == len(m) + 1


def test_statistics_of_an_empty_split_are_nan_not_errors():
    m = summarize(split_statistics([]), "e")
    assert m["e/images"] == 0.0 and np.isnan(m["e/share_large"]) and np.isnan(m["e/distance_min_m"])
