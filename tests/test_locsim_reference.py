"""The tests' own mAP-LocSim (tests/locsim_reference.py) gives the devkit's golden values: it may serve as the
independent answer in the end-to-end tests."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from locsim_reference import devkit_map_locsim

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "locsim"
CASES = [
    c
    for c in json.loads((FIXTURES / "cases.json").read_text())["cases"]
    if "stats" in c and c["position_from_keypoint_index"] is None
]


@pytest.mark.parametrize("case", CASES, ids=[c["name"] for c in CASES])
def test_the_reference_gives_the_devkits_map_locsim(case):
    gt = json.loads((FIXTURES / "gt.json").read_text())
    found = devkit_map_locsim(gt, case["results"], case["tau"], case["bbox_surrogate"])
    # The devkit ray-casts the surrogate's pixels in float32.
    assert found == pytest.approx(case["stats"][0], abs=1e-6 if case["bbox_surrogate"] else 1e-12)
