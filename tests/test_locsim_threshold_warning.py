"""A score threshold above every detection score of a split: the devkit's number (recall 1.0, the last recall
point, as ``summarize_locsim`` reads it) stays, and a warning names the split and the threshold."""

from __future__ import annotations

import logging

import pytest

from synloc_exp.evaluation import evaluate, evaluate_locsim


def scene(people: list[tuple[float, float]]) -> dict:
    anns = [
        {
            "id": k,
            "image_id": 0,
            "category_id": 1,
            "bbox": [1.0, 1.0, 10.0, 20.0],
            "area": 150.0,
            "position_on_pitch": [x, y],
        }
        for k, (x, y) in enumerate(people)
    ]
    images = [{"id": 0, "file_name": "000000.jpg", "width": 64, "height": 48}]
    return {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "person"}]}


def results(people: list[tuple[float, float]], scores: list[float]) -> list[dict]:
    return [
        {"image_id": 0, "category_id": 1, "score": s, "position_on_pitch": [x, y]}
        for (x, y), s in zip(people, scores, strict=True)
    ]


PEOPLE = [(0.0, 0.0), (10.0, 0.0), (20.0, 0.0)]
LOGGER = "synloc_exp.evaluation.locsim"


def test_a_threshold_above_every_test_score_keeps_the_devkit_number_and_warns(caplog):
    gt = {"val": scene(PEOPLE), "test": scene(PEOPLE)}
    predictions = {"val": results(PEOPLE, [0.9, 0.8, 0.7]), "test": results(PEOPLE, [0.3, 0.2, 0.1])}
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        out = evaluate(gt, predictions, threshold=0.65, taus=(1.0,), boxes=False, consistency=False)
    warned = [r.getMessage() for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]
    assert len(warned) == 1
    assert warned[0].startswith("test, tau 1: score threshold 0.65 is above every detection score (best 0.3)")
    assert out.metrics["test/recall"] == 1.0  # the devkit's reading at the last recall point
    alone = evaluate_locsim(gt["test"], predictions["test"], score_threshold=0.65)
    assert out.metrics["test/recall"] == alone["recall"] and out.metrics["test/precision"] == alone["precision"]
    assert out.metrics["val/recall"] == 1.0  # val reaches the threshold: all three found above it, no warning


@pytest.mark.parametrize("threshold", [None, 0.3, 0.05])
def test_no_warning_where_a_score_reaches_the_threshold(caplog, threshold):
    gt, predictions = scene(PEOPLE), results(PEOPLE, [0.3, 0.2, 0.1])
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        evaluate({"test": gt}, {"test": predictions}, threshold=threshold, taus=(1.0, 5.0), boxes=False)
    assert not [r for r in caplog.records if r.name == LOGGER]
