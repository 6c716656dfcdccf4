"""The paper's findings as data (conf/claims/): their validation, and verdicts from paired bootstrap intervals."""

from __future__ import annotations

import numpy as np
import pytest

from synloc_exp.evaluation.bootstrap import BootstrapSettings, PairedBootstrap
from synloc_exp.evaluation.claims import (
    CONTRADICTED,
    HOLDS,
    NOT_MEASURED,
    NOT_RESOLVED,
    NOT_RUN,
    Claim,
    ClaimError,
    claim_metrics,
    claimed_metrics,
    claims_report,
    judge,
    parse_claims,
    percentile_interval,
    producible,
    verdict,
)
from synloc_exp.orchestration.config import compose
from synloc_exp.orchestration.validation import ConfigError, config_claims, validate_config

# 401 evenly spaced values on [-1, 1]: their 2.5 % and 97.5 % quantiles are the 11th and 391st values,
# -0.95 and +0.95 exactly (positions 10 and 390 of 400 intervals), so a 95 % interval is c -/+ 0.95 w.
SPREAD = np.linspace(-1.0, 1.0, 401)
LEVEL = 0.95
SETTINGS = BootstrapSettings(resamples=SPREAD.size, seed=0, level=LEVEL)


def fake(samples: dict[str, dict[str, np.ndarray]]) -> PairedBootstrap:
    """A bootstrap with the given samples; its point figures their means (the constructions' offsets)."""
    point = {a: {m: float(np.mean(v)) for m, v in ms.items()} for a, ms in samples.items()}
    metrics = tuple(dict.fromkeys(m for ms in samples.values() for m in ms))
    return PairedBootstrap(tuple(samples), metrics, point, samples, SETTINGS)


def claim(**fields) -> Claim:
    node = {"finding": "a finding", "metric": "map_locsim", "arms": ["A1", "B1"], "direction": "greater", **fields}
    return parse_claims({"c": {k: v for k, v in node.items() if v is not None}}, "claims.yaml")[0]


def test_percentile_interval_is_the_central_level_of_the_samples():
    rng = np.random.default_rng(0)
    lo, hi = percentile_interval(rng.permutation(3.0 + 2.0 * SPREAD), LEVEL)
    assert (lo, hi) == pytest.approx((3.0 - 1.9, 3.0 + 1.9), abs=1e-12)


@pytest.mark.parametrize(
    "lo, hi, direction, than, expected",
    [
        (0.01, 0.20, "greater", 0.0, HOLDS),
        (-0.20, -0.01, "greater", 0.0, CONTRADICTED),
        (-0.01, 0.20, "greater", 0.0, NOT_RESOLVED),
        (0.0, 0.20, "greater", 0.0, NOT_RESOLVED),  # touching the bound is not strictly above it
        (-0.20, 0.0, "greater", 0.0, CONTRADICTED),  # nowhere above it
        (0.0, 0.0, "greater", 0.0, CONTRADICTED),  # two identical arms: not greater
        (0.01, 0.04, "less", 0.05, HOLDS),  # GT - A1 within 5 points
        (0.06, 0.09, "less", 0.05, CONTRADICTED),
        (0.03, 0.07, "less", 0.05, NOT_RESOLVED),
        (0.06, 0.09, "greater", 0.05, HOLDS),
        (float("nan"), 0.1, "greater", 0.0, NOT_MEASURED),
    ],
)
def test_verdict_from_the_interval_and_the_claimed_side(lo, hi, direction, than, expected):
    assert judge(lo, hi, direction, than) == expected


def test_a_paired_difference_is_judged_not_the_arms_own_intervals():
    # Both arms move together over the resamples (the frames both scored on): each arm's own interval is
    # +-0.19 wide and they overlap, yet A1 - B1 is 0.05 on every resample.
    shared = np.random.default_rng(1).permutation(0.2 * SPREAD)
    bootstrap = fake({"A1": {"box_AP": 0.50 + shared}, "B1": {"box_AP": 0.45 + shared}})
    a_lo, a_hi = bootstrap.interval("A1", "box_AP")
    b_lo, b_hi = bootstrap.interval("B1", "box_AP")
    assert a_lo < b_hi and (a_lo, a_hi) == pytest.approx((0.50 - 0.19, 0.50 + 0.19), abs=1e-12)
    judged = verdict(claim(metric="box_AP"), bootstrap)
    assert judged.status == HOLDS
    assert judged.difference == pytest.approx((0.05, 0.05, 0.05), abs=1e-12)
    assert judged.values == pytest.approx({"A1": 0.50, "B1": 0.45}, abs=1e-12)


def test_a_difference_whose_interval_spans_the_bound_is_not_resolved():
    rng = np.random.default_rng(2)
    bootstrap = fake(
        {"A1": {"map_locsim": 0.9 + 0.1 * rng.permutation(SPREAD)}, "B1": {"map_locsim": np.full(401, 0.9)}}
    )
    judged = verdict(claim(), bootstrap)
    assert judged.status == NOT_RESOLVED
    assert judged.difference == pytest.approx((0.0, -0.095, 0.095), abs=1e-12)


def test_the_within_five_points_claim_holds_and_its_opposite_is_contradicted():
    # GT - A1 = 0.02 + 0.01 * spread: the interval [0.0105, 0.0295] is below 0.05 and above 0.
    gt = 0.97 + 0.01 * SPREAD
    bootstrap = fake({"GT": {"map_locsim": gt}, "A1": {"map_locsim": np.full(401, 0.95)}})
    within = verdict(claim(arms=["GT", "A1"], direction="less", than=0.05), bootstrap)
    assert within.status == HOLDS and within.difference == pytest.approx((0.02, 0.0105, 0.0295), abs=1e-12)
    assert verdict(claim(arms=["A1", "GT"], direction="greater"), bootstrap).status == CONTRADICTED


def test_a_claim_within_one_arm_compares_its_two_metrics_on_the_same_resamples():
    y = np.random.default_rng(3).permutation(SPREAD)
    near_field = claim(metric=None, metrics=["gc_near_field_mae_px", "gc_curve_mae_px"], arms=["A1"])
    clear = fake({"A1": {"gc_near_field_mae_px": 2.2 + y, "gc_curve_mae_px": 0.6 + 0.5 * y}})
    judged = verdict(near_field, clear)
    # diff = 1.6 + 0.5 y: the interval 1.6 -/+ 0.475.
    assert judged.status == HOLDS and judged.difference == pytest.approx((1.6, 1.125, 2.075), abs=1e-12)
    level = fake({"A1": {"gc_near_field_mae_px": 0.6 + y, "gc_curve_mae_px": np.full(401, 0.6)}})
    assert verdict(near_field, level).status == NOT_RESOLVED


def test_an_arm_not_in_the_run_is_not_run_and_a_metric_it_cannot_give_is_not_measured():
    bootstrap = fake({"A1": {"box_AP": np.full(401, 0.5)}, "GT": {"map_locsim": np.full(401, 0.9)}})
    missing = verdict(claim(arms=["A1", "Mine"], metric="box_AP"), bootstrap, {"Mine": "test has no ground truth"})
    assert missing.status == NOT_RUN and "Mine: test has no ground truth" in missing.note
    assert verdict(claim(arms=["A1", "B1"]), bootstrap).note == "B1: not in this run"
    no_boxes = verdict(claim(arms=["A1", "GT"], metric="box_AP"), bootstrap)
    assert no_boxes.status == NOT_MEASURED and no_boxes.note == "GT has no box_AP"
    assert verdict(claim(), None).status == NOT_RUN


def test_the_report_holds_every_verdict_interval_and_the_mlflow_figures():
    shared = np.random.default_rng(4).permutation(0.1 * SPREAD)
    bootstrap = fake({"A1": {"box_AP": 0.5 + shared}, "B1": {"box_AP": 0.3 + shared}})
    claims = (claim(metric="box_AP"), claim(arms=["A1", "C"], metric="box_AP"))
    report = claims_report(claims, bootstrap, split="test", settings=SETTINGS, skipped={"C": "no predictions"})
    assert report["bootstrap"] == {"resamples": 401, "seed": 0, "level": 0.95}
    assert [c["verdict"] for c in report["claims"]] == [HOLDS, NOT_RUN]
    assert report["intervals"]["B1"]["box_AP"] == pytest.approx({"point": 0.3, "lo": 0.205, "hi": 0.395}, abs=1e-12)
    assert report["skipped"] == {"C": "no predictions"}
    # Only judged claims reach MLflow (both claims share the id "c" here, the second has no figures).
    assert claim_metrics(report) == pytest.approx({"claim/c/diff": 0.2, "claim/c/lo": 0.2, "claim/c/hi": 0.2})


def test_the_shipped_claims_are_the_papers_findings_in_metrics_json_units():
    claims = {c.id: c for c in config_claims(compose([], return_hydra_config=True))}
    assert len(claims) == 12
    within = claims["gt_within_5_points_of_a1"]
    assert (within.arms, within.metrics, within.direction, within.than) == (("GT", "A1"), ("map_locsim",), "less", 0.05)
    # LocSim as a fraction, as metrics.json logs it: the paper's 98.86 and 97.44.
    assert within.paper == {"GT": 0.9886, "A1": 0.9744}
    near = claims["a1_near_field_above_curve"]
    assert near.within_arm and near.sides == ("gc_near_field_mae_px", "gc_curve_mae_px")
    assert {c.arms for c in claims.values() if c.metrics == ("box_AP_S",)} == {("B2", "C"), ("A2", "C"), ("A2", "B2")}
    assert all(producible(m) for c in claims.values() for m in c.metrics)
    assert set(claimed_metrics(claims.values())) >= {"map_locsim", "box_AP_L", "box_AR_L", "gc_curve_mae_px"}


def test_metric_names_are_those_the_evaluation_logs():
    for name in ("map_locsim", "map_locsim_tau5", "bbox_surrogate_map_locsim_tau5", "box_AR_L", "gc_bias_px"):
        assert producible(name), name
    # score_threshold is each arm's fixed val choice, the consistency's counts are no figure to compare.
    for name in ("box_APx", "map_locsim_tau", "gc_map_locsim", "curve_mae_px", "score_threshold", "gc_num_bins"):
        assert not producible(name), name


GOOD = {"finding": "A1 above B1", "metric": "box_AP", "arms": ["A1", "B1"], "direction": "greater"}


@pytest.mark.parametrize(
    "change, field, expected",
    [
        ({"direction": "more"}, "direction", "expected 'greater' or 'less', got 'more'"),
        ({"metric": None}, "metric", "expected the metric both arms are compared on"),
        ({"metric": "box_APx"}, "metric", "expected a metric the evaluation logs"),
        ({"arms": ["A1"]}, "metrics", "expected two different metric names [m_a, m_b] of the one arm"),
        ({"arms": ["A1", "A1"]}, "arms", "expected two different arm names"),
        ({"arms": "A1"}, "arms", "expected two different arm names"),
        ({"metrics": ["box_AP", "box_AP_L"]}, "metrics", "no 'metrics' for a claim on two arms"),
        ({"than": "five"}, "than", "expected a finite number"),
        ({"finding": ""}, "finding", "expected the finding in one line of text"),
        ({"paper": {"A2": 0.9}}, "paper", "expected a map of A1 and/or B1 to the paper's figures"),
        ({"arm": ["A1"]}, "arm", "expected one of the fields finding, metric, metrics"),
    ],
)
def test_a_bad_claim_names_the_file_the_claim_the_field_and_what_was_expected(change, field, expected):
    node = {k: v for k, v in {**GOOD, **change}.items() if v is not None}
    with pytest.raises(ClaimError) as err:
        parse_claims({"ok": GOOD, "bad": node}, "conf/claims/mine.yaml")
    assert all(p.startswith("conf/claims/mine.yaml: claim 'bad': field '") for p in err.value.problems)
    (line,) = [p for p in err.value.problems if f"field '{field}'" in p]
    assert line.startswith(f"conf/claims/mine.yaml: claim 'bad': field '{field}' (config key 'claims.bad.{field}')")
    assert expected in line


def test_every_bad_claim_of_the_config_is_reported_before_any_work():
    cfg = compose(
        ["claims.gt_above_a1.direction=more", "+claims.mine={finding: x, arms: [A1, Mine], direction: less}"],
        return_hydra_config=True,
    )
    with pytest.raises(ConfigError) as err:
        validate_config(cfg, [])
    problems = "\n".join(err.value.problems)
    assert "conf/claims/paper.yaml: claim 'gt_above_a1': field 'direction'" in problems
    assert "claim 'mine': field 'metric'" in problems


def test_a_users_claim_on_their_own_arm_needs_no_code():
    cfg = compose(
        ["+claims.mine={finding: mine above A1, metric: map_locsim_tau5, arms: [Mine, A1], direction: greater}"],
        return_hydra_config=True,
    )
    validate_config(cfg, [])
    mine = config_claims(cfg)[-1]
    assert (mine.id, mine.arms, mine.metrics) == ("mine", ("Mine", "A1"), ("map_locsim_tau5",))


@pytest.mark.parametrize(
    "override, key",
    [("bootstrap.level=1.5", "bootstrap.level"), ("bootstrap.resamples=0", "bootstrap.resamples")],
)
def test_bad_bootstrap_settings_are_named_by_their_key(override, key):
    with pytest.raises(ConfigError, match=f"config key '{key}'"):
        validate_config(compose([override]), [])
