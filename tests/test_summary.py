"""The sweep summary: the paper's layouts filled with this run's numbers, next to the published ones."""

from __future__ import annotations

from synloc_exp.orchestration.sweep import collect_results, result_label
from synloc_exp.reporting.summary import render

RESULTS = {
    "C": {"test/map_locsim": 0.80, "test/box_AP": 0.61, "test/box_AP_S": 0.40},
    "A1": {
        "test/map_locsim": 0.91,
        "test/map_locsim_tau5": 0.97,
        "test/box_AP": 0.72,
        "test/box_AP_S": 0.55,
        "challenge/map_locsim": 0.90,
        "test/gc_curve_mae_px": 1.5,
        "test/detect_windows_per_frame": 8.0,
    },
    "GT": {"test/map_locsim": 0.95},
    "bbox_bottom": {"test/map_locsim": 0.30},
}
STAGES = [{"experiment": "A1", "stage": "train_pose", "key": "k1", "cached": False, "wall_s": 61.0, "peak_rss_mb": 900}]


def test_ablation_summary_has_the_paper_tables_with_both_numbers():
    text = render(RESULTS, STAGES, {"sweep": "ablations"})
    assert "Table 1" in text and "Table 2" in text and "upper bound" in text
    assert "| test | A1 (this run) | 0.7200 | 91.00 | 97.00 |" in text
    assert "| challenge | A1 (this run) | -- | 90.00 | -- |" in text
    assert "| A1 (paper) | 0.9895 | 0.9128 |" in text
    assert "| ground-truth boxes (GT) | 95.00 | +4.00 | 98.86 | +1.42 |" in text
    assert "bbox-bottom position (surrogate) | 30.00 | -61.00" in text
    assert "| A1 | train_pose | k1 | built | 61.0 | 900 |" in text
    assert "| A1 | 8.00 |" in text


def test_a_tuning_sweep_gets_the_generic_tables_only():
    text = render({"A1 (tiling.delta=2)": {"test/map_locsim": 0.9}}, [], {"sweep": "baat_tuning"})
    assert "Table 2" not in text and "A1 (tiling.delta=2)" in text


def test_results_are_labelled_by_their_swept_values(tmp_path):
    from synloc_exp.io import write_json

    for i, delta in enumerate((2, 5)):
        write_json(
            tmp_path / f"{i}_A1" / "result.json",
            {
                "experiment": "A1",
                "overrides": ["+experiment=A1", f"tiling.delta={delta}", "scale=smoke"],
                "metrics": {"test/map_locsim": 0.5 + i / 10},
                "stages": [],
                "outputs": {},
            },
        )
    metrics, _, _ = collect_results(tmp_path, ["tiling.delta"])
    assert metrics == {"A1 (tiling.delta=2)": {"test/map_locsim": 0.5}, "A1 (tiling.delta=5)": {"test/map_locsim": 0.6}}
    assert result_label({"experiment": "GT"}, ["tiling.delta"]) == "GT"
