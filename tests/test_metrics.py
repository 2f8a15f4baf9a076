"""The paper's metrics from per-episode records (SPEC section 6), checked against hand arithmetic."""

import math

import numpy as np
import pandas as pd
import pytest

from peecctl.core.analysis.metrics import (
    GROUPS,
    METRIC_GROUPS,
    METRIC_NAMES,
    PER_EPISODE_METRICS,
    compute_metrics,
    episode_values,
    format_metric,
    format_value,
    metric_spec,
    metrics_by_bin,
    metrics_frame,
    metrics_table,
)
from peecctl.core.foundation.errors import UsageError


def four_episodes() -> pd.DataFrame:
    """A capture with 2 queries, a shot after 1, a silent timeout, a capture with 3 queries."""
    return pd.DataFrame({
        "outcome": ["capture", "shot", "timeout", "capture"],
        "length": [10, 5, 20, 8],
        "queries": [2, 1, 0, 3],
        "query_steps": [[2, 6], [4], [], [1, 3, 7]],
        "query_distances": [[300.0, 120.0], [50.0], [], [400.0, 250.0, 20.0]],
        "pursuer_payoff": [990.0, -102.5, -10.0, 996.0],
        "steering_cost_pursuer": [0.2, 0.1, 0.3, 0.4],
        "steering_cost_evader": [0.4, 0.3, 0.2, 0.1],
    })


def silent_timeouts(n: int = 3) -> pd.DataFrame:
    """n episodes in which the pursuer never queries and the evader escapes."""
    return pd.DataFrame({
        "outcome": ["timeout"] * n,
        "length": [1000] * n,
        "queries": [0] * n,
        "query_steps": [[] for _ in range(n)],
        "query_distances": [[] for _ in range(n)],
        "pursuer_payoff": [-500.0] * n,
        "steering_cost_pursuer": [0.1] * n,
        "steering_cost_evader": [0.2] * n,
    })


def test_every_metric_of_four_episodes_matches_the_hand_arithmetic():
    m = compute_metrics(four_episodes(), width=1000.0)
    assert list(m) == list(METRIC_NAMES)

    # Outcomes: 2 captures, 1 shot, 1 timeout out of 4.
    assert (m["P_win"].value, m["P_shot"].value, m["P_timeout"].value) == (0.5, 0.25, 0.25)
    assert m["P_win"].n == 4
    # std sqrt(p(1-p)) = 0.5, ci 1.96 * 0.5 / sqrt(4) = 0.49
    assert m["P_win"].std == pytest.approx(0.5)
    assert m["P_win"].ci95 == pytest.approx(0.49)
    assert m["P_shot"].ci95 == pytest.approx(1.96 * math.sqrt(0.25 * 0.75) / 2)

    # C_ratio: 2/10, 1/5, 0/20, 3/8 = 0.2, 0.2, 0, 0.375; mean 0.775 / 4 = 0.19375
    assert m["C_ratio"].value == pytest.approx(0.19375)
    np.testing.assert_allclose(m["C_ratio"].values, [0.2, 0.2, 0.0, 0.375])

    # C_gap over episodes with N_Q >= 2: episode 0 gap 6-2 = 4; episode 3 gaps 2, 4 -> 3.
    # Mean (4 + 3) / 2 = 3.5 over n = 2; std (ddof 0) 0.5; ci 1.96 * 0.5 / sqrt(2)
    assert (m["C_gap"].value, m["C_gap"].n) == (3.5, 2)
    np.testing.assert_allclose(m["C_gap"].values, [4.0, 3.0])
    assert m["C_gap"].std == pytest.approx(0.5)
    assert m["C_gap"].ci95 == pytest.approx(1.96 * 0.5 / math.sqrt(2))

    # D_comm over episodes with N_Q >= 1: last distances 120, 50, 20 m / 1000 m; mean 0.19 / 3
    assert m["D_comm"].n == 3
    np.testing.assert_allclose(m["D_comm"].values, [0.12, 0.05, 0.02])
    assert m["D_comm"].value == pytest.approx(0.19 / 3)

    # BIAC: mean P_p = (990 - 102.5 - 10 + 996) / 4 = 468.375; mean N_Q = 6 / 4 = 1.5
    # -> 468.375 / 1.5 = 312.25. Delta method: d_i = P_i - 312.25 N_Q,i
    #    = 365.5, -414.75, -10, 59.25 (sum 0); mean d^2 = 309218.375 / 4 = 77304.59375;
    #    std = sqrt(77304.59375) / 1.5; ci = 1.96 std / sqrt(4)
    assert m["BIAC"].value == pytest.approx(312.25)
    assert m["BIAC"].n == 4
    assert m["BIAC"].std == pytest.approx(math.sqrt(77304.59375) / 1.5)
    assert m["BIAC"].ci95 == pytest.approx(1.96 * math.sqrt(77304.59375) / 1.5 / 2)
    assert len(m["BIAC"].values) == 0  # a ratio of means has no per-episode values

    # T_len: (10 + 5 + 20 + 8) / 4 = 10.75; squared deviations 0.5625 + 33.0625 + 85.5625
    # + 7.5625 = 126.75; std = sqrt(126.75 / 4)
    assert m["T_len"].value == 10.75
    assert m["T_len"].std == pytest.approx(math.sqrt(126.75 / 4))
    assert m["T_len"].ci95 == pytest.approx(1.96 * math.sqrt(126.75 / 4) / 2)

    # Steering costs: (0.2 + 0.1 + 0.3 + 0.4) / 4 and (0.4 + 0.3 + 0.2 + 0.1) / 4
    assert m["S_P"].value == pytest.approx(0.25)
    assert m["S_E"].value == pytest.approx(0.25)
    assert all(mv.defined and mv.reason is None for mv in m.values())


def test_the_plus_minus_is_1_96_standard_errors_of_the_ddof0_std_for_every_metric():
    rng = np.random.default_rng(3)
    n = 200
    queries = rng.integers(0, 6, n)
    length = queries + rng.integers(1, 300, n)
    steps = [np.sort(rng.choice(length[i] + 1, queries[i], replace=False)) for i in range(n)]
    frame = pd.DataFrame({
        "outcome": rng.choice(["capture", "shot", "timeout"], n),
        "length": length,
        "queries": queries,
        "query_steps": [list(s) for s in steps],
        "query_distances": [list(rng.uniform(0, 900, q)) for q in queries],
        "pursuer_payoff": rng.normal(100, 400, n),
        "steering_cost_pursuer": rng.uniform(0, 1, n),
        "steering_cost_evader": rng.uniform(0, 1, n),
    })
    m = compute_metrics(frame)
    for name in PER_EPISODE_METRICS:
        mv = m[name]
        assert mv.n == len(mv.values)
        assert mv.value == pytest.approx(mv.values.mean())
        assert mv.std == pytest.approx(np.std(mv.values, ddof=0))
        assert mv.ci95 == pytest.approx(1.96 * mv.std / math.sqrt(mv.n))
        assert mv.se == pytest.approx(mv.std / math.sqrt(mv.n))
        assert (mv.ci_low, mv.ci_high) == pytest.approx((mv.value - mv.ci95, mv.value + mv.ci95))
    assert m["C_gap"].n == int((queries >= 2).sum())
    assert m["D_comm"].n == int((queries >= 1).sum())
    assert m["P_win"].value + m["P_shot"].value + m["P_timeout"].value == pytest.approx(1.0)


def test_spec_example_p_win_0_620_over_500_episodes_has_half_width_0_0425():
    frame = pd.DataFrame({"outcome": ["capture"] * 310 + ["shot"] * 175 + ["timeout"] * 15,
                          "length": 100, "queries": 0})
    p_win = compute_metrics(frame)["P_win"]
    assert p_win.value == 0.62 and p_win.n == 500
    assert round(p_win.ci95, 4) == 0.0425
    assert p_win.ci95 == pytest.approx(1.96 * math.sqrt(0.62 * 0.38 / 500))
    # Rounded, not truncated: 0.04255 prints as 0.043 (the paper printed 0.042).
    assert p_win.display() == "0.620 ± 0.043"
    assert p_win.display(digits=4) == "0.6200 ± 0.0425"


def test_no_query_at_all_leaves_C_gap_D_comm_and_BIAC_undefined_never_zero():
    m = compute_metrics(silent_timeouts(3))
    for name in ("C_gap", "D_comm", "BIAC"):
        mv = m[name]
        assert not mv.defined
        assert math.isnan(mv.value) and mv.n == 0 and math.isnan(mv.ci95)
        assert len(mv.values) == 0
        assert mv.reason
        assert format_metric(mv) == "—"
    assert "N_Q >= 2" in m["C_gap"].reason
    assert "mean N_Q = 0" in m["BIAC"].reason
    # A fraction that is zero is still a defined fraction.
    assert m["C_ratio"].defined and m["C_ratio"].value == 0.0 and m["C_ratio"].display() == "0.000 ± 0.000"
    assert m["P_shot"].defined and m["P_shot"].value == 0.0
    assert m["P_timeout"].value == 1.0


def test_a_single_query_defines_D_comm_but_not_C_gap():
    frame = silent_timeouts(2)
    frame.loc[0, "queries"] = 1
    frame.at[0, "query_steps"] = [17]
    frame.at[0, "query_distances"] = [640.0]
    m = compute_metrics(frame)
    assert not m["C_gap"].defined and m["C_gap"].n == 0
    assert m["D_comm"].defined and m["D_comm"].n == 1 and m["D_comm"].value == pytest.approx(0.64)
    # One episode gives no estimate of spread.
    assert math.isnan(m["D_comm"].ci95)
    assert m["D_comm"].display() == "0.640 ± —"
    # BIAC: mean P_p = -500, mean N_Q = 1/2 -> -1000
    assert m["BIAC"].value == pytest.approx(-1000.0)


def test_D_comm_is_in_units_of_the_map_width():
    frame = four_episodes()
    assert compute_metrics(frame, width=500.0)["D_comm"].value == pytest.approx(2 * 0.19 / 3)
    with pytest.raises(UsageError, match="width"):
        compute_metrics(frame, width=0.0)


def test_a_column_not_recorded_makes_only_its_metrics_undefined():
    frame = four_episodes().drop(columns=["query_steps", "pursuer_payoff"])
    frame["steering_cost_evader"] = None  # how the store returns a column nobody wrote
    m = compute_metrics(frame)
    for name, column in (("C_gap", "query_steps"), ("BIAC", "pursuer_payoff"), ("S_E", "steering_cost_evader")):
        assert not m[name].defined
        assert column in m[name].reason
    assert m["D_comm"].defined and m["S_P"].defined and m["C_ratio"].defined


def test_a_column_recorded_for_only_some_episodes_is_refused():
    frame = four_episodes()
    frame.loc[2, "steering_cost_pursuer"] = np.nan
    with pytest.raises(UsageError, match="steering_cost_pursuer.*1 of 4"):
        compute_metrics(frame)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda f: f.drop(columns=["length"]), "lack column"),
        (lambda f: f.assign(outcome=["capture", "win", "timeout", "capture"]), "outcome 'win'"),
        (lambda f: f.assign(length=[10, 0, 20, 8]), "integers >= 1"),
        (lambda f: f.assign(queries=[2, 1, 0, 9]), "exceed the length"),
        (lambda f: f.assign(query_steps=[[2, 6], [4], [], [1, 3]]), "2 entries but queries"),
        (lambda f: f.assign(query_steps=[[6, 2], [4], [], [1, 3, 7]]), "strictly increasing"),
        (lambda f: f.assign(query_distances=[[300.0, -1.0], [50.0], [], [1.0, 2.0, 3.0]]), ">= 0 m"),
    ],
)
def test_impossible_records_are_refused_with_the_row_named(change, message):
    with pytest.raises(UsageError, match=message):
        compute_metrics(change(four_episodes()))


def test_no_episodes_make_every_metric_undefined():
    m = compute_metrics(four_episodes().iloc[:0])
    assert all(not mv.defined and mv.n == 0 and mv.reason for mv in m.values())


def test_records_as_the_store_returns_them_are_accepted():
    """Extra columns, a non-default index, arrays as list entries, nulls for no queries."""
    frame = four_episodes()
    frame["query_steps"] = [np.array([2, 6]), np.array([4]), None, np.array([1, 3, 7])]
    frame["query_distances"] = [np.array([300.0, 120.0]), [50.0], None, (400.0, 250.0, 20.0)]
    frame["seed"] = [11, 12, 13, 14]
    frame["shooting_radius"] = [30.0, 40.0, 50.0, 60.0]
    frame.index = [7, 3, 9, 1]
    m = compute_metrics(frame)
    assert (m["C_gap"].value, m["D_comm"].value) == pytest.approx((3.5, 0.19 / 3))

    values = episode_values(frame)
    assert list(values.index) == [7, 3, 9, 1]
    assert list(values.columns) == list(PER_EPISODE_METRICS)
    assert values.loc[9, "P_timeout"] == 1.0
    assert math.isnan(values.loc[3, "C_gap"]) and values.loc[3, "D_comm"] == pytest.approx(0.05)
    assert math.isnan(values.loc[9, "D_comm"])


def test_format_value_prints_four_significant_digits_and_at_most_three_decimals():
    assert format_value(0.62) == "0.620"
    assert format_value(272.83) == "272.8"
    assert format_value(29.421) == "29.42"
    assert format_value(648.09) == "648.1"
    assert format_value(0.0) == "0.000"
    assert format_value(1234.6) == "1235"
    assert format_value(-0.0425) == "-0.043"
    assert format_value(float("nan")) == "—"
    assert format_value(2.0, digits=1) == "2.0"


def test_metric_layout_follows_the_papers_table_1():
    assert GROUPS == ("End-State Outcomes", "Communication Strategy", "Behavioral Efficiency")
    assert METRIC_GROUPS == {
        "End-State Outcomes": ("P_win", "P_shot", "P_timeout"),
        "Communication Strategy": ("C_ratio", "C_gap", "D_comm", "BIAC"),
        "Behavioral Efficiency": ("T_len", "S_P", "S_E"),
    }
    assert "BIAC" not in PER_EPISODE_METRICS and len(PER_EPISODE_METRICS) == 9
    assert metric_spec("P_win").proportion
    with pytest.raises(UsageError, match="unknown metric 'P_lose'"):
        metric_spec("P_lose")


def test_metrics_frame_is_tidy_and_metrics_table_is_table_1():
    results = {"SHADOW": compute_metrics(four_episodes()), "No communication": compute_metrics(silent_timeouts())}
    tidy = metrics_frame(results)
    assert len(tidy) == 2 * len(METRIC_NAMES)
    assert list(tidy["model"].unique()) == ["SHADOW", "No communication"]
    assert list(tidy["metric"][:10]) == list(METRIC_NAMES)
    row = tidy[(tidy["model"] == "SHADOW") & (tidy["metric"] == "P_win")].iloc[0]
    assert (row["group"], row["value"], row["n"], row["display"]) == ("End-State Outcomes", 0.5, 4, "0.500 ± 0.490")
    silent = tidy[(tidy["model"] == "No communication") & (tidy["metric"] == "D_comm")].iloc[0]
    assert not silent["defined"] and silent["display"] == "—" and silent["n"] == 0

    table = metrics_table(results)
    assert list(table.index) == ["SHADOW", "No communication"]
    assert list(table.columns) == [(metric_spec(n).group, n) for n in METRIC_NAMES]
    assert table.loc["SHADOW", ("Behavioral Efficiency", "T_len")] == "10.75 ± 5.517"
    assert table.loc["No communication", ("Communication Strategy", "BIAC")] == "—"


def test_as_dict_is_json_ready():
    d = compute_metrics(silent_timeouts())["C_gap"].as_dict(include_values=True)
    assert d == {"name": "C_gap", "value": None, "n": 0, "std": None, "ci95": None, "defined": False,
                 "reason": d["reason"], "values": []}


def test_metrics_by_bin_computes_each_bins_metrics_over_its_episodes():
    frame = four_episodes()
    frame["shooting_radius"] = [30.0, 90.0, 80.0, 40.0]
    binned = metrics_by_bin(frame, "shooting_radius", bins=[25.0, 50.0, 100.0], metrics=["P_win", "BIAC"])
    assert list(binned["metric"]) == ["P_win", "BIAC", "P_win", "BIAC"]
    assert list(binned["mid"]) == [37.5, 37.5, 75.0, 75.0]
    assert list(binned["episodes"]) == [2, 2, 2, 2]
    # Low bin: episodes 0 and 3, both captures; BIAC (990 + 996) / 2 / ((2 + 3) / 2) = 397.2
    # High bin: a shot and a timeout; BIAC (-102.5 - 10) / 2 / (1 / 2) = -112.5
    assert list(binned["value"]) == pytest.approx([1.0, 397.2, 0.0, -112.5])
    with pytest.raises(UsageError, match="no column"):
        metrics_by_bin(frame, "speed_ratio")
