"""The paper's findings as data, and their verdicts from a paired bootstrap of the arms' predictions.

A claim (one node of ``conf/claims/<name>.yaml``, keyed by its id) reads "value(a) - value(b) is ``greater``
(``less``) than ``than``" (0 unless given): two arms on one ``metric`` (A1 above B1 on box AP_L), or one arm on
two ``metrics`` (A1's near-field MAE above its curve MAE). Metric names are metrics.json's without the split
(``map_locsim``, ``box_AP_S``, ``gc_near_field_mae_px``), in its units (LocSim as a fraction).

The verdict comes from the paired bootstrap interval of the difference (the same resampled frames for both
sides, :func:`~synloc_exp.evaluation.bootstrap.paired_bootstrap`): :data:`HOLDS` when the whole interval lies on
the claimed side of ``than``, :data:`CONTRADICTED` when it lies wholly on the other side, :data:`NOT_RESOLVED`
when it contains ``than``. A claim whose arm is not in the run is :data:`NOT_RUN`; one whose metric the arm's
predictions cannot give (no boxes, no keypoints) is :data:`NOT_MEASURED`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from synloc_exp.evaluation.bootstrap import PairedBootstrap, metric_names

DIRECTIONS = ("greater", "less")
HOLDS = "holds"
CONTRADICTED = "contradicted"
NOT_RESOLVED = "not resolved"
NOT_RUN = "not run"
NOT_MEASURED = "not measured"
# Bootstrapped beside the claims' metrics: Table 1's figures, so every arm's headline numbers get an interval.
TABLE_METRICS = ("map_locsim", "map_locsim_tau5", "box_AP")
CLAIM_FIELDS = ("finding", "metric", "metrics", "arms", "direction", "than", "paper")


def producible(metric: str) -> bool:
    """Whether the evaluation logs ``metric`` (without the split prefix) and the bootstrap resamples it: a
    LocSim statistic at tau 1 or 5, the bbox surrogate's, box AP, a geometric consistency figure."""
    return metric in metric_names()


def _producible_text() -> str:
    return "a metric the evaluation logs and the bootstrap resamples: one of " + ", ".join(metric_names())


class ClaimError(ValueError):
    """Claims that cannot be judged; ``problems`` holds one line per bad field (the message joins them)."""

    def __init__(self, problems: Sequence[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


@dataclass(frozen=True)
class Claim:
    """One finding: ``value(sides[0]) - value(sides[1])`` is ``direction`` than ``than``; the sides are the two
    ``arms`` (one metric) or, within one arm, the two ``metrics``. ``paper``: side -> the published figure."""

    id: str
    finding: str
    arms: tuple[str, ...]
    metrics: tuple[str, ...]
    direction: str
    than: float = 0.0
    paper: Mapping[str, float] = field(default_factory=dict)

    @property
    def within_arm(self) -> bool:
        return len(self.arms) == 1

    @property
    def sides(self) -> tuple[str, str]:
        return self.metrics if self.within_arm else self.arms


def _is_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _names(value) -> bool:
    return isinstance(value, list | tuple) and all(isinstance(v, str) and v for v in value)


def _claim_problems(claim_id, node, source: str) -> list[str]:
    where = f"{source}: claim {claim_id!r}"

    def bad(key: str, expected: str, got) -> str:
        return f"{where}: field '{key}' (config key 'claims.{claim_id}.{key}'): expected {expected}, got {got!r}"

    if not isinstance(node, Mapping):
        return [f"{where}: expected a map of {', '.join(CLAIM_FIELDS)}, got {node!r}"]
    problems = [
        bad(key, f"one of the fields {', '.join(CLAIM_FIELDS)}", node[key]) for key in node if key not in CLAIM_FIELDS
    ]
    if not isinstance(node.get("finding"), str) or not node.get("finding"):
        problems.append(bad("finding", "the finding in one line of text", node.get("finding")))
    if node.get("direction") not in DIRECTIONS:
        problems.append(bad("direction", " or ".join(map(repr, DIRECTIONS)), node.get("direction")))
    if not _is_number(node.get("than", 0.0)):
        problems.append(bad("than", "a finite number (the bound on the difference)", node.get("than")))
    arms = node.get("arms")
    if not _names(arms) or len(arms) not in (1, 2) or len(set(arms)) != len(arms):
        problems.append(bad("arms", "two different arm names [a, b], or one arm [a] with metrics: [m_a, m_b]", arms))
        return problems
    if len(arms) == 2:
        key, metrics = "metric", [node.get("metric")]
        if "metrics" in node:
            problems.append(bad("metrics", "no 'metrics' for a claim on two arms (give one 'metric')", node["metrics"]))
        if not isinstance(metrics[0], str):
            problems.append(bad("metric", "the metric both arms are compared on (e.g. box_AP_L)", metrics[0]))
            return problems
    else:
        key, metrics = "metrics", node.get("metrics")
        if "metric" in node:
            problems.append(bad("metric", "no 'metric' for a claim within one arm (give 'metrics')", node["metric"]))
        if not _names(metrics) or len(metrics) != 2 or metrics[0] == metrics[1]:
            problems.append(bad("metrics", "two different metric names [m_a, m_b] of the one arm", metrics))
            return problems
    problems += [bad(key, _producible_text(), m) for m in metrics if not producible(m)]
    sides = arms if len(arms) == 2 else metrics
    paper = node.get("paper", {})
    if not isinstance(paper, Mapping) or any(k not in sides or not _is_number(v) for k, v in paper.items()):
        problems.append(bad("paper", f"a map of {' and/or '.join(sides)} to the paper's figures (numbers)", paper))
    return problems


def parse_claims(data: Mapping[str, Any] | None, source: str) -> tuple[Claim, ...]:
    """The claims of ``data`` (claim id -> fields, plain values), every bad field reported at once in a
    :class:`ClaimError` naming ``source`` (the claims file), the claim id, the field and what it expects."""
    if data is None:
        return ()
    if not isinstance(data, Mapping):
        raise ClaimError([f"{source}: expected a map of claim ids to claims, got {data!r}"])
    problems = [line for claim_id, node in data.items() for line in _claim_problems(claim_id, node, source)]
    if problems:
        raise ClaimError(problems)
    return tuple(
        Claim(
            id=str(claim_id),
            finding=node["finding"],
            arms=tuple(node["arms"]),
            metrics=tuple(node["metrics"]) if len(node["arms"]) == 1 else (node["metric"],),
            direction=node["direction"],
            than=float(node.get("than", 0.0)),
            paper={k: float(v) for k, v in (node.get("paper") or {}).items()},
        )
        for claim_id, node in data.items()
    )


def claimed_metrics(claims: Sequence[Claim]) -> tuple[str, ...]:
    """The metrics to bootstrap: :data:`TABLE_METRICS`, then every claim's, each once in order."""
    return tuple(dict.fromkeys([*TABLE_METRICS, *(m for c in claims for m in c.metrics)]))


def judge(lo: float, hi: float, direction: str, than: float = 0.0) -> str:
    """The verdict of a claimed difference whose interval is ``[lo, hi]``: :data:`HOLDS` when the whole
    interval is strictly on the claimed side of ``than``, :data:`CONTRADICTED` when wholly on the other side
    (touching ``than`` included), :data:`NOT_RESOLVED` when it spans ``than``."""
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return NOT_MEASURED
    if direction == "greater":
        return HOLDS if lo > than else CONTRADICTED if hi <= than else NOT_RESOLVED
    return HOLDS if hi < than else CONTRADICTED if lo >= than else NOT_RESOLVED


def percentile_interval(samples: np.ndarray, level: float) -> tuple[float, float]:
    """The central ``level`` interval of ``samples`` (percentiles ``(1 - level) / 2`` and ``1 - (1 - level) / 2``)
    over the finite ones, as :meth:`PairedBootstrap.interval` takes them; NaN when none is."""
    samples = np.asarray(samples, dtype=np.float64)
    defined = samples[np.isfinite(samples)]
    if not defined.size:
        return float("nan"), float("nan")
    tail = (1.0 - level) / 2.0
    lo, hi = np.quantile(defined, [tail, 1.0 - tail])
    return float(lo), float(hi)


@dataclass(frozen=True)
class Verdict:
    """A claim judged: ``values`` side -> this run's figure; ``difference`` (point, lo, hi) of side a minus
    side b; ``note`` says why a claim is not run or not measured."""

    claim: Claim
    status: str
    values: Mapping[str, float] = field(default_factory=dict)
    difference: tuple[float, float, float] | None = None
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        c = self.claim
        point, lo, hi = self.difference or (None, None, None)
        return {
            "id": c.id,
            "finding": c.finding,
            "arms": list(c.arms),
            "metrics": list(c.metrics),
            "sides": list(c.sides),
            "direction": c.direction,
            "than": c.than,
            "values": dict(self.values),
            "paper": dict(c.paper),
            "diff": point,
            "lo": lo,
            "hi": hi,
            "verdict": self.status,
            "note": self.note,
        }


def verdict(claim: Claim, bootstrap: PairedBootstrap | None, skipped: Mapping[str, str] | None = None) -> Verdict:
    """Judge ``claim`` on ``bootstrap``; an arm it lacks makes the claim :data:`NOT_RUN` (``skipped``: arm ->
    why it was left out of the bootstrap, for the note)."""
    run = bootstrap.arms if bootstrap is not None else ()
    pairs = [(a, m) for a in claim.arms for m in claim.metrics]
    # This run's figure of each side it has, shown even when the other side is missing.
    values = {
        side: float(bootstrap.point[a][m])
        for side, (a, m) in zip(claim.sides, pairs, strict=True)
        if a in run and bootstrap.has(a, m)
    }
    missing = [a for a in claim.arms if a not in run]
    if missing:
        why = "; ".join(f"{a}: {(skipped or {}).get(a, 'not in this run')}" for a in missing)
        return Verdict(claim, NOT_RUN, values, note=why)
    absent = [f"{a} has no {m}" for a, m in pairs if not bootstrap.has(a, m)]
    if absent:
        return Verdict(claim, NOT_MEASURED, values, note="; ".join(absent))
    if claim.within_arm:
        (arm,) = claim.arms
        m_a, m_b = claim.metrics
        diff = np.asarray(bootstrap.samples[arm][m_a], float) - np.asarray(bootstrap.samples[arm][m_b], float)
        lo, hi = percentile_interval(diff, float(bootstrap.settings.level))
        point = values[m_a] - values[m_b]
        undefined = int((~np.isfinite(diff)).sum())
        note = f"{undefined} of {diff.size} resamples without both figures left out" if undefined else ""
    else:
        point, lo, hi = (float(v) for v in bootstrap.difference(*claim.arms, claim.metrics[0]))
        note = ""
    status = judge(lo, hi, claim.direction, claim.than)
    if status == NOT_MEASURED:
        note = note or "the interval is not finite"
    return Verdict(claim, status, values, (point, lo, hi), note)


def settings_dict(settings) -> dict[str, float]:
    return {"resamples": int(settings.resamples), "seed": int(settings.seed), "level": float(settings.level)}


def claims_report(
    claims: Sequence[Claim],
    bootstrap: PairedBootstrap | None,
    *,
    split: str,
    settings,
    skipped: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """What ``claims.json`` holds: the split and bootstrap settings, every claim's verdict, every bootstrapped
    arm's figures with their intervals (arm -> metric -> {point, lo, hi}), and the arms left out and why."""
    intervals = {}
    if bootstrap is not None:
        for arm in bootstrap.arms:
            intervals[arm] = {}
            for metric, value in bootstrap.point[arm].items():
                if metric in bootstrap.samples.get(arm, {}):
                    lo, hi = bootstrap.interval(arm, metric)
                    intervals[arm][metric] = {"point": float(value), "lo": float(lo), "hi": float(hi)}
    return {
        "split": split,
        "bootstrap": settings_dict(settings),
        "claims": [verdict(c, bootstrap, skipped).to_dict() for c in claims],
        "intervals": intervals,
        "skipped": dict(skipped or {}),
    }


def claim_metrics(report: Mapping[str, Any]) -> dict[str, float]:
    """``claim/<id>/diff``, ``/lo`` and ``/hi`` of every judged claim of a :func:`claims_report`, for MLflow."""
    return {
        f"claim/{c['id']}/{key}": float(c[key])
        for c in report["claims"]
        if c["diff"] is not None
        for key in ("diff", "lo", "hi")
    }
