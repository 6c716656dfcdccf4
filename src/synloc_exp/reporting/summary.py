"""The ablation summary: the paper's Table 1, Table 2 and upper-bound layouts, this run next to the paper;
under several seeds, each arm's mean and spread over them and each claim's verdict per seed."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from synloc_exp.evaluation.claims import HOLDS, TABLE_METRICS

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
# The headline figures an arm gets over seeds: Table 1's, then the box statistics the claims compare.
SEED_METRICS = (*TABLE_METRICS, "box_AP_S", "box_AP_L", "box_AR_L")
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


def _claim_value(metric: str, value) -> str:
    """A figure of ``metric`` in the summary's units: LocSim x 100, everything else as logged."""
    return _fmt(value, "locsim" in metric)


def _claim_diff(metric: str, value) -> str:
    if value is None or math.isnan(value):
        return "--"
    return f"{100 * value:+.2f}" if "locsim" in metric else f"{value:+.4f}"


def _compared(claim: Mapping) -> tuple[str, str]:
    """A claim's "metric" and "arms" cells: the metric and "a - b" across two arms, "m_a - m_b" and the arm
    within one."""
    compared = " - ".join(claim["sides"])
    return (compared, claim["arms"][0]) if len(claim["arms"]) == 1 else (claim["metrics"][0], compared)


def _claimed_bound(claim: Mapping) -> str:
    sign = ">" if claim["direction"] == "greater" else "<"
    return f"{sign} {_claim_diff(claim['metrics'][0], claim['than']).lstrip('+')}"


def claims_table(report: Mapping) -> str:
    """One row per claim of a claims report (``claims.json``): the finding, what is compared, this run's and the
    paper's figures, the paired difference with its interval, the claimed bound and the verdict."""
    rows = []
    for c in report["claims"]:
        metric, within = c["metrics"][0], len(c["arms"]) == 1
        what, arms = _compared(c)
        # Within one arm the sides are metrics, each in its own units; across arms both are the one metric.
        units = c["sides"] if within else [metric, metric]
        here = ", ".join(_claim_value(m, c["values"].get(side)) for m, side in zip(units, c["sides"], strict=True))
        paper = ", ".join(_claim_value(m, c["paper"].get(side)) for m, side in zip(units, c["sides"], strict=True))
        diff, lo, hi = (_claim_diff(metric, c[key]) for key in ("diff", "lo", "hi"))
        difference = "--" if c["diff"] is None else f"{diff} [{lo}, {hi}]"
        verdict = c["verdict"] + (f" ({c['note']})" if c["note"] else "")
        rows.append([c["finding"], what, arms, here, paper, difference, _claimed_bound(c), verdict])
    header = ["finding", "metric", "arms", "this run (a, b)", "paper (a, b)", "a - b [interval]", "claimed", "verdict"]
    return _table(header, rows)


def intervals_table(report: Mapping) -> str:
    """Every bootstrapped arm's figures, each with its interval, one column per metric."""
    intervals = report["intervals"]
    metrics = list(dict.fromkeys(m for values in intervals.values() for m in values))
    rows = []
    for arm, values in intervals.items():
        cells = []
        for m in metrics:
            v = values.get(m)
            cells.append(
                "--"
                if v is None
                else f"{_claim_value(m, v['point'])} [{_claim_value(m, v['lo'])}, {_claim_value(m, v['hi'])}]"
            )
        rows.append([arm] + cells)
    return _table(["arm"] + metrics, rows)


def claims_sections(report: Mapping) -> list[str]:
    """The "Claims" and "Intervals" sections of a claims report, with the bootstrap's settings stated."""
    split = report["split"]
    if "error" in report:
        return [f"## Claims ({split})", f"The claims were not judged: {report['error']}"]
    b = report["bootstrap"]
    method = (
        f"Paired bootstrap of the {split} frames: {b['resamples']} resamples (seed {b['seed']}), the same "
        f"resample for every arm; {100 * b['level']:g} % percentile intervals. LocSim x 100, its differences "
        "in points. A claim holds when the whole interval of a - b lies on the claimed side of the bound, is "
        "contradicted when it lies wholly on the other side, and is not resolved when it contains the bound."
    )
    skipped = [f"- {arm}: left out ({why})" for arm, why in report.get("skipped", {}).items()]
    parts = [f"## Claims: the paper's findings on {split}", method, *(["\n".join(skipped)] if skipped else [])]
    parts.append(claims_table(report))
    if report["intervals"]:
        parts += [f"## Intervals ({split}, {100 * b['level']:g} %)", intervals_table(report)]
    return parts


def seed_statistics(
    results: Mapping[str, Mapping[str, float]],
    seeds: Mapping[str, Mapping[str, str]],
    metrics: Sequence[str] = SEED_METRICS,
    split: str = "test",
) -> dict[str, dict[str, dict[str, float]]]:
    """Arm -> metric -> ``{mean, std, min, max, n}`` of ``split``'s figure over the seeds. ``seeds``: seed -> arm
    (the job's label without its seed) -> job label in ``results``. Only finite figures count (``n`` of them);
    ``std`` is the sample standard deviation (n - 1), NaN from one figure; a metric no seed of the arm logged is
    left out."""
    stats: dict[str, dict[str, dict[str, float]]] = {}
    for arm in dict.fromkeys(arm for labels in seeds.values() for arm in labels):
        stats[arm] = {}
        for metric in metrics:
            logged = [results.get(labels[arm], {}).get(f"{split}/{metric}") for labels in seeds.values()]
            values = np.array([v for v in logged if v is not None and math.isfinite(v)], dtype=np.float64)
            if values.size:
                stats[arm][metric] = {
                    "mean": float(values.mean()),
                    "std": float(values.std(ddof=1)) if values.size > 1 else math.nan,
                    "min": float(values.min()),
                    "max": float(values.max()),
                    "n": int(values.size),
                }
    return stats


def seed_sections(
    stats: Mapping[str, Mapping[str, Mapping[str, float]]], seeds: Sequence[str], split: str = "test"
) -> list[str]:
    """The "Over seeds" section of :func:`seed_statistics`: one table per arm, one row per headline metric."""
    names = {key: label for label, key in (*LOCSIM_COLUMNS, *BOX_COLUMNS)}
    parts = [
        f"## Over seeds: each arm's mean and spread ({split}; seeds {', '.join(seeds)})",
        "Per arm, the mean over the seeds that logged the figure, its sample standard deviation (n - 1) and its "
        "range. LocSim x 100, its standard deviation in points.",
    ]
    for arm, values in stats.items():
        rows = [
            [
                names.get(metric, metric),
                _claim_value(metric, v["mean"]),
                _claim_value(metric, v["std"]),
                f"{_claim_value(metric, v['min'])} - {_claim_value(metric, v['max'])}",
                str(v["n"]),
            ]
            for metric, v in values.items()
        ]
        table = _table(["metric", "mean", "std", "min - max", "seeds"], rows) if rows else "no headline figure logged"
        parts += [f"### {arm}", table]
    return parts


def claims_over_seeds(per_seed: Mapping[str, Mapping]) -> list[dict[str, Any]]:
    """Each claim across per-seed claims reports (seed -> :func:`~synloc_exp.evaluation.claims.claims_report` of
    the same claims): its verdict and difference a - b per seed, their mean over the seeds that gave a finite
    one (None where none did), and on how many of the seeds it holds."""
    seeds = list(per_seed)
    over = []
    for judged in zip(*(per_seed[s]["claims"] for s in seeds), strict=True):
        first = judged[0]
        diffs = [c["diff"] for c in judged if c["diff"] is not None and math.isfinite(c["diff"])]
        over.append(
            {
                **{key: first[key] for key in ("id", "finding", "arms", "metrics", "sides", "direction", "than")},
                "verdicts": {s: c["verdict"] for s, c in zip(seeds, judged, strict=True)},
                "diffs": {s: c["diff"] for s, c in zip(seeds, judged, strict=True)},
                "diff_mean": float(np.mean(diffs)) if diffs else None,
                "holds": sum(c["verdict"] == HOLDS for c in judged),
                "seeds": len(judged),
            }
        )
    return over


def claims_per_seed_sections(report: Mapping) -> list[str]:
    """The "Claims per seed" section of a sweep under several seeds (``claims.json`` with ``per_seed``): each
    claim's verdict per seed, the mean of its difference over the seeds and on how many it holds."""
    split, b, seeds = report["split"], report["bootstrap"], list(report["per_seed"])
    method = (
        f"Paired bootstrap of the {split} frames, once per seed over that seed's arms: {b['resamples']} resamples "
        f"(seed {b['seed']}), {100 * b['level']:g} % percentile intervals, each verdict as in a single run "
        "(claims.json's per_seed holds every seed's intervals). The mean of a - b is over the seeds that "
        "measured it; LocSim differences in points."
    )
    skipped = [
        f"- seed {seed}: {arm} left out ({why})"
        for seed, seed_report in report["per_seed"].items()
        for arm, why in seed_report.get("skipped", {}).items()
    ]
    rows = []
    for c in report["over_seeds"]:
        what, arms = _compared(c)
        verdicts = [c["verdicts"][s] for s in seeds]
        mean = _claim_diff(c["metrics"][0], c["diff_mean"])
        rows.append(
            [
                c["finding"],
                what,
                arms,
                *verdicts,
                mean,
                _claimed_bound(c),
                f"holds on {c['holds']} of {c['seeds']} seeds",
            ]
        )
    header = ["finding", "metric", "arms", *(f"seed {s}" for s in seeds), "mean a - b", "claimed", "seeds holding"]
    parts = [f"## Claims per seed: the paper's findings on {split}", method, *(["\n".join(skipped)] if skipped else [])]
    return parts + [_table(header, rows)]


def render(
    results: Mapping[str, Mapping[str, float]],
    stages: list[Mapping],
    header: Mapping[str, str],
    submissions: Mapping[str, Mapping[str, Mapping]] | None = None,
    claims: Mapping | None = None,
    seeds: Mapping[str, Mapping[str, str]] | None = None,
) -> str:
    """The whole summary as markdown; the paper's layouts when the sweep holds the ablation's arms.
    ``submissions``: per experiment, ``{split: {zip, server, scored}}`` (the experiments' result files);
    ``claims``: the claims report (``claims.json``, :func:`~synloc_exp.evaluation.claims.claims_report`, or its
    ``per_seed`` form); ``seeds``: seed -> arm -> job label, for a sweep under several seeds (its arms' mean and
    spread over them)."""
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
    if seeds and len(seeds) > 1:
        parts += seed_sections(seed_statistics(results, seeds), list(seeds))
    if any(f"test/{key}" in m for m in results.values() for key in PAPER_GEOMETRY):
        parts += ["## Geometric consistency (Table 3)", geometry_table(results)]
    if claims:
        parts += claims_per_seed_sections(claims) if "per_seed" in claims else claims_sections(claims)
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
