"""The ablation summary: the paper's Table 1, Table 2 and upper-bound layouts, this run next to the paper."""

from __future__ import annotations

import math
from collections.abc import Mapping

# The paper's published numbers (public test; challenge where given). Sources: Tables 1-4.
PAPER_TABLE1 = {
    ("test", "baseline (YOLOX-pose)"): {"box_AP": 0.6958, "map_locsim": 0.7617, "map_locsim_tau5": 0.9640},
    ("test", "paper A1"): {"box_AP": 0.9128, "map_locsim": 0.9744, "map_locsim_tau5": 0.9894},
    ("challenge", "baseline (YOLOX-pose)"): {"map_locsim": 0.7730, "map_locsim_tau5": 0.9663},
    ("challenge", "paper A1"): {"map_locsim": 0.9667, "map_locsim_tau5": 0.9898},
}
BOX_COLUMNS = (
    ("AP@.50", "box_AP50"),
    ("AP@.50:.95", "box_AP"),
    ("AP@.75", "box_AP75"),
    ("AP_L", "box_AP_L"),
    ("AP_M", "box_AP_M"),
    ("AP_S", "box_AP_S"),
    ("AR@1", "box_AR1"),
    ("AR@10", "box_AR10"),
    ("AR@100", "box_AR100"),
    ("AR_L", "box_AR_L"),
    ("AR_M", "box_AR_M"),
    ("AR_S", "box_AR_S"),
)
PAPER_TABLE2 = {
    "B1": (0.9654, 0.7895, 0.8771, 0.1808, 0.8755, 0.7521, 0.0590, 0.4451, 0.8216, 0.4232, 0.9102, 0.7664),
    "C": (0.9764, 0.8133, 0.9002, 0.3809, 0.9033, 0.7668, 0.0595, 0.4514, 0.8382, 0.5856, 0.9285, 0.7790),
    "B2": (0.9792, 0.8756, 0.9363, 0.9743, 0.9581, 0.8220, 0.0620, 0.4791, 0.8897, 0.9927, 0.9707, 0.8306),
    "A2": (0.9787, 0.8811, 0.9365, 0.8862, 0.9444, 0.8496, 0.0616, 0.4825, 0.9035, 0.9872, 0.9643, 0.8590),
    "A1": (0.9895, 0.9128, 0.9669, 0.9728, 0.9652, 0.8822, 0.0623, 0.4884, 0.9286, 0.9955, 0.9791, 0.8916),
    "YOLOX-pose baseline": (
        0.9543,
        0.6958,
        0.7869,
        0.8020,
        0.8065,
        0.6277,
        0.0556,
        0.4121,
        0.7420,
        0.9158,
        0.8699,
        0.6485,
    ),
}
TABLE2_ORDER = ("B1", "C", "B2", "A2", "A1")
PAPER_GEOMETRY = {"gc_curve_mae_px": 0.333, "gc_pearson": 0.8963, "gc_bias_px": -1.214, "gc_near_field_mae_px": 24.830}
PAPER_UPPER_BOUND = {"A1": 0.9744, "GT": 0.9886}
LOCSIM_COLUMNS = (
    ("LocSim t=1", "map_locsim"),
    ("LocSim t=5", "map_locsim_tau5"),
    ("precision", "precision"),
    ("recall", "recall"),
    ("F1", "f1"),
    ("frame acc.", "frame_accuracy"),
    ("threshold", "score_threshold"),
)


def _fmt(value, percent: bool = False) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "--"
    return f"{100 * value:.2f}" if percent else f"{value:.4f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def table1(
    results: Mapping[str, Mapping[str, float]],
    experiment: str = "A1",
    submissions: Mapping[str, Mapping[str, Mapping]] | None = None,
) -> str:
    """Set | method | AP@.50:.95 | LocSim t=1 | LocSim t=5 (LocSim x 100 as in the paper). A split this run
    could not score (no ground truth) names its submission instead of numbers."""
    rows = []
    for split in ("test", "challenge"):
        for (paper_split, method), values in PAPER_TABLE1.items():
            if paper_split == split:
                rows.append(
                    [
                        split,
                        f"{method} (paper)",
                        _fmt(values.get("box_AP")),
                        _fmt(values.get("map_locsim"), True),
                        _fmt(values.get("map_locsim_tau5"), True),
                    ]
                )
        metrics = results.get(experiment, {})
        if f"{split}/map_locsim" not in metrics and split in (submissions or {}).get(experiment, {}):
            # A split without ground truth: scored by the server only, so its cells say where to submit.
            server = submissions[experiment][split].get("server") or "the evaluation server"
            rows.append(
                [split, f"{experiment} (this run)", "not scored here", "no ground truth", f"submit to {server}"]
            )
            continue
        rows.append(
            [
                split,
                f"{experiment} (this run)",
                _fmt(metrics.get(f"{split}/box_AP")),
                _fmt(metrics.get(f"{split}/map_locsim"), True),
                _fmt(metrics.get(f"{split}/map_locsim_tau5"), True),
            ]
        )
    return _table(["set", "method", "AP@.50:.95", "LocSim t=1", "LocSim t=5"], rows)


def submissions_table(submissions: Mapping[str, Mapping[str, Mapping]]) -> str:
    """Per experiment and split: the submission zip, whether this run scored the split, where to submit it."""
    rows = [
        [
            name,
            split,
            entry["zip"],
            "yes" if entry.get("scored") else "no (no ground truth)",
            entry.get("server") or "--",
        ]
        for name, splits in submissions.items()
        for split, entry in splits.items()
    ]
    return _table(["experiment", "split", "submission zip", "scored here", "submit to"], rows)


def table2(results: Mapping[str, Mapping[str, float]], split: str = "test") -> str:
    """The detection ablation: this run's box statistics above the paper's, per approach."""
    rows = []
    for name in TABLE2_ORDER:
        metrics = results.get(name)
        if metrics is not None:
            rows.append([f"{name} (this run)"] + [_fmt(metrics.get(f"{split}/{key}")) for _, key in BOX_COLUMNS])
        rows.append([f"{name} (paper)"] + [_fmt(v) for v in PAPER_TABLE2[name]])
    rows.append(["YOLOX-pose baseline (paper)"] + [_fmt(v) for v in PAPER_TABLE2["YOLOX-pose baseline"]])
    return _table(["approach"] + [label for label, _ in BOX_COLUMNS], rows)


def locsim_table(results: Mapping[str, Mapping[str, float]], split: str = "test") -> str:
    rows = [
        [name] + [_fmt(metrics.get(f"{split}/{key}"), key.startswith("map")) for _, key in LOCSIM_COLUMNS]
        for name, metrics in results.items()
    ]
    return _table(["experiment"] + [label for label, _ in LOCSIM_COLUMNS], rows)


def upper_bound_table(results: Mapping[str, Mapping[str, float]], split: str = "test") -> str:
    ours_a1 = results.get("A1", {}).get(f"{split}/map_locsim")
    ours_gt = results.get("GT", {}).get(f"{split}/map_locsim")
    delta = None if ours_a1 is None or ours_gt is None else ours_gt - ours_a1
    paper_delta = PAPER_UPPER_BOUND["GT"] - PAPER_UPPER_BOUND["A1"]
    rows = [
        ["predicted boxes (A1)", _fmt(ours_a1, True), "--", _fmt(PAPER_UPPER_BOUND["A1"], True), "--"],
        [
            "ground-truth boxes (GT)",
            _fmt(ours_gt, True),
            "--" if delta is None else f"{100 * delta:+.2f}",
            _fmt(PAPER_UPPER_BOUND["GT"], True),
            f"{100 * paper_delta:+.2f}",
        ],
    ]
    surrogate = results.get("bbox_bottom", {}).get(f"{split}/map_locsim")
    if surrogate is not None:
        rows.append(
            [
                "A1 boxes, bbox-bottom position (surrogate)",
                _fmt(surrogate, True),
                "--" if ours_a1 is None else f"{100 * (surrogate - ours_a1):+.2f}",
                "--",
                "--",
            ]
        )
    return _table(["detection input", "LocSim (this run)", "delta vs A1", "LocSim (paper)", "delta (paper)"], rows)


def geometry_table(results: Mapping[str, Mapping[str, float]], experiment: str = "A1", split: str = "test") -> str:
    metrics = results.get(experiment, {})
    labels = {
        "gc_curve_mae_px": "curve MAE (px)",
        "gc_pearson": "Pearson correlation",
        "gc_bias_px": "mean signed bias (px)",
        "gc_near_field_mae_px": "near-field MAE (px)",
    }
    rows = [[label, _fmt(metrics.get(f"{split}/{key}")), _fmt(PAPER_GEOMETRY[key])] for key, label in labels.items()]
    return _table(["metric", f"{experiment} (this run)", "paper"], rows)


TILING_COLUMNS = (
    ("windows / frame", "detect_windows_per_frame", "{:.2f}"),
    ("mean window area (px)", "detect_window_mean_area_px", "{:.0f}"),
    ("BAAT iterations / frame", "detect_baat_iterations_per_frame", "{:.2f}"),
    ("BAAT ms / frame", "detect_baat_ms_per_frame", "{:.2f}"),
    ("detect frames/s", "detect_frames_per_second", "{:.2f}"),
    ("localize frames/s", "localize_frames_per_second", "{:.2f}"),
    ("dropped rays", "localize_dropped_rays", "{:.0f}"),
)


def tiling_table(results: Mapping[str, Mapping[str, float]], split: str = "test") -> str:
    """Windows, their area and BAAT's iterations per frame, and throughput, per experiment."""
    rows = []
    for name, metrics in results.items():
        cells = []
        for _, key, form in TILING_COLUMNS:
            value = metrics.get(f"{split}/{key}")
            cells.append("--" if value is None else form.format(value))
        rows.append([name] + cells)
    return _table(["experiment"] + [label for label, _, _ in TILING_COLUMNS], rows)


def stage_table(stages: list[Mapping]) -> str:
    rows = [
        [
            s["experiment"],
            s["stage"],
            s["key"],
            "cached" if s["cached"] else "built",
            f"{s['wall_s']:.1f}",
            f"{s['peak_rss_mb']:.0f}",
        ]
        for s in stages
    ]
    return _table(["experiment", "stage", "key", "status", "wall (s)", "peak RSS (MB)"], rows)


def render(
    results: Mapping[str, Mapping[str, float]],
    stages: list[Mapping],
    header: Mapping[str, str],
    submissions: Mapping[str, Mapping[str, Mapping]] | None = None,
) -> str:
    """The whole summary as markdown; the paper's layouts when the sweep holds the ablation's arms.
    ``submissions``: per experiment, ``{split: {zip, server, scored}}`` (the experiments' result files)."""
    meta = "\n".join(f"- {k}: {v}" for k, v in header.items())
    parts = ["# Sweep summary", meta]
    if set(TABLE2_ORDER) & set(results):
        parts += [
            "## Table 1: main result (LocSim x 100)",
            table1(results, submissions=submissions),
            "## Table 2: detection ablation (test split; S/M/L by 4K-equivalent area)",
            table2(results),
            "## Detection upper bound (Table 4) and the bbox surrogate",
            upper_bound_table(results),
        ]
    parts += ["## mAP-LocSim per experiment (test, threshold from val)", locsim_table(results)]
    if any(f"test/{key}" in m for m in results.values() for key in PAPER_GEOMETRY):
        parts += ["## Geometric consistency (Table 3)", geometry_table(results)]
    parts += ["## Tiling and throughput (test)", tiling_table(results)]
    if submissions and any(submissions.values()):
        unscored = sorted({s for splits in submissions.values() for s, e in splits.items() if not e.get("scored")})
        note = (
            f"Splits without ground truth ({', '.join(unscored)}) are localized and exported, never scored here: "
            "upload a zip to the server named beside it."
            if unscored
            else "Every split was scored here; the zips are what the server would score."
        )
        parts += ["## Submissions (Codabench)", note, submissions_table(submissions)]
    parts += ["## Stages: wall time and peak memory", stage_table(stages)]
    return "\n\n".join(parts) + "\n"
