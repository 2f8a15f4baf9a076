"""Statistics on per-episode values: checked against SciPy, statsmodels and brute force."""

import math

import numpy as np
import pandas as pd
import pytest
import scipy.stats
import statsmodels.api as sm
from statsmodels.stats.multitest import multipletests

from peecctl.core.analysis.metrics import METRIC_NAMES, compute_metrics
from peecctl.core.analysis.stats import (
    COMPARISON_COLUMNS,
    bootstrap_diff_ci,
    bootstrap_mean_ci,
    bootstrap_ratio_ci,
    compare_models,
    describe_comparison,
    describe_difference,
    fdr_bh,
    format_p,
    iqm,
    mann_whitney,
    ols,
    regress_models,
    relative_difference,
    sensitivity,
    stratified_bootstrap_ci,
)
from peecctl.core.foundation.errors import UsageError


def synthetic_episodes(seed: int, n: int, p_capture: float, query_rate: float) -> pd.DataFrame:
    """n episodes of a made-up pursuer: captures with probability p_capture, queries at query_rate."""
    rng = np.random.default_rng(seed)
    length = rng.integers(20, 400, n)
    queries = rng.binomial(length, query_rate)
    outcome = np.where(rng.random(n) < p_capture, "capture", rng.choice(["shot", "timeout"], n))
    return pd.DataFrame({
        "outcome": outcome,
        "length": length,
        "queries": queries,
        "query_steps": [list(np.sort(rng.choice(length[i] + 1, queries[i], replace=False))) for i in range(n)],
        "query_distances": [list(rng.uniform(10, 900, q)) for q in queries],
        "pursuer_payoff": np.where(outcome == "capture", 1000.0, -100.0) - 0.5 * length,
        "steering_cost_pursuer": rng.uniform(0, 1, n),
        "steering_cost_evader": rng.uniform(0, 1, n),
        "shooting_radius": rng.uniform(25, 100, n),
    })


def silent(n: int) -> pd.DataFrame:
    return pd.DataFrame({"outcome": ["timeout"] * n, "length": [1000] * n, "queries": [0] * n,
                         "query_steps": [[] for _ in range(n)], "query_distances": [[] for _ in range(n)],
                         "pursuer_payoff": [-500.0] * n, "steering_cost_pursuer": [0.1] * n,
                         "steering_cost_evader": [0.2] * n})


def test_mann_whitney_is_scipys_and_its_probability_of_improvement_is_the_pairwise_count():
    rng = np.random.default_rng(0)
    x, y = rng.integers(0, 6, 40).astype(float), rng.integers(1, 7, 55).astype(float)  # many ties
    result = mann_whitney(x, y)
    expected = scipy.stats.mannwhitneyu(x, y, alternative="two-sided")
    assert result.u == expected.statistic and result.p == expected.pvalue
    assert (result.n_x, result.n_y) == (40, 55)
    brute = sum(1.0 if a > b else 0.5 if a == b else 0.0 for a in x for b in y) / (40 * 55)
    assert result.prob_improvement == pytest.approx(brute)


def test_identical_constant_samples_are_indistinguishable():
    result = mann_whitney(np.zeros(5), np.zeros(8))
    assert (result.u, result.p, result.prob_improvement) == (20.0, 1.0, 0.5)
    with pytest.raises(UsageError, match="empty"):
        mann_whitney([], [1.0])


def test_fdr_bh_is_statsmodels_and_leaves_untested_comparisons_out_of_the_family():
    p = np.array([0.01, np.nan, 0.04, 0.03, 0.5])
    adjusted = fdr_bh(p)
    expected = multipletests([0.01, 0.04, 0.03, 0.5], method="fdr_bh")[1]
    np.testing.assert_allclose(adjusted[[0, 2, 3, 4]], expected)
    assert math.isnan(adjusted[1])
    # By hand: sorted 0.01, 0.03, 0.04, 0.5 -> min over k >= i of p_(k) m / k:
    # 0.01*4/1 = 0.04; 0.03*4/2 = 0.06 -> min(0.06, 0.04*4/3 = 0.0533) = 0.0533; 0.5
    np.testing.assert_allclose(adjusted[[0, 3, 2, 4]], [0.04, 0.16 / 3, 0.16 / 3, 0.5])


def test_compare_models_tests_the_right_per_episode_series_and_corrects_over_the_whole_table():
    models = {
        "SHADOW": synthetic_episodes(1, 300, p_capture=0.62, query_rate=0.17),
        "Periodic k=40": synthetic_episodes(2, 300, p_capture=0.50, query_rate=0.03),
        "P-DQN": synthetic_episodes(3, 250, p_capture=0.40, query_rate=0.05),
    }
    table = compare_models(models, "SHADOW", n_boot=300)
    assert list(table.columns) == list(COMPARISON_COLUMNS)
    assert len(table) == 2 * len(METRIC_NAMES)
    assert list(table["model"].unique()) == ["Periodic k=40", "P-DQN"]

    def series(frame, metric):
        if metric == "P_win":
            return (frame["outcome"] == "capture").astype(float)
        if metric == "C_ratio":
            return frame["queries"] / frame["length"]
        if metric == "C_gap":
            return [np.mean(np.diff(s)) for s in frame["query_steps"] if len(s) >= 2]
        if metric == "D_comm":
            return [d[-1] / 1000.0 for d in frame["query_distances"] if len(d)]
        if metric == "T_len":
            return frame["length"]
        if metric == "S_E":
            return frame["steering_cost_evader"]
        raise AssertionError(metric)

    for model in ("Periodic k=40", "P-DQN"):
        for metric in ("P_win", "C_ratio", "C_gap", "D_comm", "T_len", "S_E"):
            row = table[(table["model"] == model) & (table["metric"] == metric)].iloc[0]
            x, y = series(models["SHADOW"], metric), series(models[model], metric)
            expected = scipy.stats.mannwhitneyu(x, y, alternative="two-sided")
            assert row["tested"]
            assert row["U"] == pytest.approx(expected.statistic)
            assert row["p_raw"] == pytest.approx(expected.pvalue)
            assert row["prob_improvement"] == pytest.approx(expected.statistic / (len(x) * len(y)))
            assert row["difference"] == pytest.approx(np.mean(x) - np.mean(y))
            assert row["diff_ci_low"] < row["difference"] < row["diff_ci_high"]

    tested = table[table["tested"]]
    assert len(tested) == 2 * (len(METRIC_NAMES) - 1)  # every metric but BIAC
    np.testing.assert_allclose(tested["p_fdr"], multipletests(tested["p_raw"], method="fdr_bh")[1])
    assert (tested["significant"] == (tested["p_fdr"] < 0.05)).all()
    win = table[(table["model"] == "P-DQN") & (table["metric"] == "P_win")].iloc[0]
    assert win["significant"] and win["prob_improvement"] > 0.5

    biac = table[(table["model"] == "P-DQN") & (table["metric"] == "BIAC")].iloc[0]
    ref_biac = compute_metrics(models["SHADOW"])["BIAC"].value
    pdqn_biac = compute_metrics(models["P-DQN"])["BIAC"].value
    assert not biac["tested"] and math.isnan(biac["p_raw"]) and math.isnan(biac["p_fdr"]) and not biac["significant"]
    assert "ratio of means" in biac["reason"]
    assert biac["difference"] == pytest.approx(ref_biac - pdqn_biac)
    assert biac["diff_ci_low"] < biac["difference"] < biac["diff_ci_high"]

    # Same inputs and seed: the same table, bootstrap intervals included.
    pd.testing.assert_frame_equal(table, compare_models(models, "SHADOW", n_boot=300))


def test_compare_models_skips_undefined_metrics_and_keeps_them_out_of_the_fdr_family():
    models = {"SHADOW": synthetic_episodes(1, 120, 0.6, 0.1), "No communication": silent(120)}
    table = compare_models(models, "SHADOW", n_boot=200).set_index("metric")
    for metric in ("C_gap", "D_comm", "BIAC"):
        assert not table.loc[metric, "tested"]
        assert "undefined for No communication" in table.loc[metric, "reason"]
        assert math.isnan(table.loc[metric, "p_fdr"]) and table.loc[metric, "n_model"] == 0
    tested = table[table["tested"]]
    assert len(tested) == 7
    np.testing.assert_allclose(tested["p_fdr"], multipletests(tested["p_raw"], method="fdr_bh")[1])
    # The silent model's P_shot indicators are all 0: a defined series, so a test, not a skip.
    assert table.loc["P_shot", "tested"]

    both_silent = compare_models({"a": silent(10), "b": silent(12)}, "a", ["P_win"], n_boot=50).iloc[0]
    assert (both_silent["U"], both_silent["p_raw"], both_silent["p_fdr"]) == (60.0, 1.0, 1.0)

    with pytest.raises(UsageError, match="reference model 'HyAR'"):
        compare_models(models, "HyAR")
    with pytest.raises(UsageError, match="unknown metric"):
        compare_models(models, "SHADOW", ["P_lose"])


def test_relative_difference_follows_the_papers_percentages():
    # Every percentage the paper prints is (a - b) / max(|a|, |b|):
    assert relative_difference(0.620, 0.576) == pytest.approx(0.0710, abs=5e-5)  # "7.1%"
    assert relative_difference(0.350, 0.416) == pytest.approx(-0.1587, abs=5e-5)  # "15.8%"
    assert relative_difference(272.8, 320.1) == pytest.approx(-0.1478, abs=5e-5)  # "14.7%"
    assert relative_difference(0.240, 0.206) == pytest.approx(0.1417, abs=5e-5)  # "14.2%"
    assert relative_difference(0.24, 0.15) == pytest.approx(0.375)  # "37.5% increase w.r.t. 0.15"
    assert relative_difference(0.888, 0.112) == pytest.approx(0.8739, abs=5e-5)  # "+87.3%"
    assert relative_difference(0.620, 0.576, base="b") == pytest.approx(0.044 / 0.576)
    assert relative_difference(0.0, 0.0) == 0.0
    assert math.isnan(relative_difference(1.0, 0.0, base="b"))
    assert math.isnan(relative_difference(float("nan"), 1.0))


def test_sentences_read_like_the_paper():
    assert describe_difference("P_win", "SHADOW", 0.620, "Periodic k=40", 0.576, 0.013) == (
        "SHADOW's P_win is 7.1% above Periodic k=40 (FDR p = 0.013)"
    )
    assert describe_difference("P_shot", "SHADOW", 0.350, "Periodic k=40", 0.416, 0.031) == (
        "SHADOW's P_shot is 15.9% below Periodic k=40 (FDR p = 0.031)"
    )
    assert describe_difference("D_comm", "SHADOW", 0.240, "Periodic k=40", 0.206, 1.85e-4) == (
        "SHADOW's D_comm is 14.2% above Periodic k=40 (FDR p = 1.85 × 10^-4)"
    )
    assert describe_difference("T_len", "A", 3.0, "B", 3.0) == "A's T_len equals B's"
    assert "undefined" in describe_difference("C_gap", "A", 3.0, "B", float("nan"))
    assert format_p(3.73e-79) == "3.73 × 10^-79"
    assert format_p(0.0534) == "0.053"
    row = {"metric": "P_win", "reference": "SHADOW", "model": "HyAR", "mean_reference": 0.62,
           "mean_model": 0.246, "p_fdr": 2.6e-6, "tested": True}
    assert describe_comparison(row) == "SHADOW's P_win is 60.3% above HyAR (FDR p = 2.60 × 10^-6)"


def test_ols_is_statsmodels_and_recovers_a_planted_slope():
    rng = np.random.default_rng(5)
    x = rng.uniform(25, 100, 2000)
    y = 2.0 - 0.01 * x + rng.normal(0, 0.2, 2000)
    fit = ols(x, y)
    reference = sm.OLS(y, sm.add_constant(x)).fit()
    assert fit.slope == pytest.approx(reference.params[1])
    assert fit.intercept == pytest.approx(reference.params[0])
    assert fit.p_value == pytest.approx(reference.pvalues[1])
    assert fit.r2 == pytest.approx(reference.rsquared)
    assert fit.slope_se == pytest.approx(reference.bse[1])
    assert fit.n == 2000 and fit.reason is None
    assert abs(fit.slope - (-0.01)) < 3 * fit.slope_se and fit.p_value < 1e-10

    # NaN pairs are dropped, and degenerate designs say why instead of fitting.
    y_missing = y.copy()
    y_missing[:10] = np.nan
    assert ols(x, y_missing).slope == pytest.approx(ols(x[10:], y[10:]).slope)
    assert ols(x, y_missing).n == 1990
    assert ols(np.ones(5), np.arange(5.0)).reason == "x is constant"
    assert ols([1.0, 2.0], [1.0, 3.0]).reason == "fewer than 3 points"


def test_regressions_of_several_models_are_fdr_corrected_across_models():
    rng = np.random.default_rng(6)
    data = {}
    for model, slope in (("SHADOW", -0.004), ("P-DQN", 0.0), ("MultiHead PPO", 0.0)):
        x = rng.uniform(25, 100, 500)
        data[model] = (x, (rng.random(500) < 0.8 + slope * (x - 25)).astype(float))
    table = regress_models(data)
    raw = [ols(*data[m]).p_value for m in data]
    np.testing.assert_allclose(table["p_raw"], raw)
    np.testing.assert_allclose(table["p_fdr"], multipletests(raw, method="fdr_bh")[1])
    assert list(table["significant"]) == [True, False, False]
    assert table.loc[0, "slope"] < 0


def test_sensitivity_regresses_per_episode_values_on_an_episode_parameter():
    shadow = synthetic_episodes(7, 600, p_capture=0.6, query_rate=0.1)
    # Plant a falling win rate: episodes with a larger shooting radius are captures less often.
    rng = np.random.default_rng(8)
    r_sh = shadow["shooting_radius"].to_numpy()
    capture = rng.random(600) < 1.0 - (r_sh - 25) / 75
    shadow["outcome"] = np.where(capture, "capture", "shot")
    other = synthetic_episodes(9, 600, p_capture=0.4, query_rate=0.05)
    table = sensitivity({"SHADOW": shadow, "P-DQN": other}, "shooting_radius", ["P_win", "D_comm"])
    assert list(zip(table["model"], table["metric"], strict=True)) == [
        ("SHADOW", "P_win"), ("SHADOW", "D_comm"), ("P-DQN", "P_win"), ("P-DQN", "D_comm")]
    win = table.iloc[0]
    assert win["slope"] == pytest.approx(ols(r_sh, capture.astype(float)).slope)
    assert win["slope"] == pytest.approx(-1 / 75, rel=0.15) and win["significant"]
    # D_comm exists only for episodes with a query: the fit is over those episodes.
    assert table.iloc[1]["n"] == int((shadow["queries"] >= 1).sum())
    np.testing.assert_allclose(table["p_fdr"], multipletests(table["p_raw"], method="fdr_bh")[1])
    with pytest.raises(UsageError, match="BIAC has no per-episode values"):
        sensitivity({"SHADOW": shadow}, "shooting_radius", ["BIAC"])


def test_bootstrap_interval_of_a_mean_covers_the_truth_and_is_seeded():
    rng = np.random.default_rng(0)
    values = rng.normal(3.0, 1.0, 5000)
    ci = bootstrap_mean_ci(values)
    assert ci.low < values.mean() < ci.high
    assert ci.low < 3.0 < ci.high
    # The percentile interval of a mean is close to the normal one, 2 * 1.96 * SE wide.
    assert ci.high - ci.low == pytest.approx(2 * 1.96 * values.std() / math.sqrt(5000), rel=0.1)
    assert bootstrap_mean_ci(values) == ci
    assert bootstrap_mean_ci(values, seed=1) != ci
    assert bootstrap_mean_ci(values, seed=np.random.default_rng(0)) == ci
    with pytest.raises(UsageError, match="NaN"):
        bootstrap_mean_ci([1.0, np.nan])


def test_bootstrap_intervals_of_a_mean_cover_the_truth_about_95_percent_of_the_time():
    rng = np.random.default_rng(1)
    samples = rng.exponential(2.0, size=(400, 150))  # skewed, true mean 2
    intervals = [bootstrap_mean_ci(s, n_boot=400, seed=i) for i, s in enumerate(samples)]
    covered = [ci.low < 2.0 < ci.high for ci in intervals]
    # 400 intervals: a binomial(400, 0.95) count lies within 0.92-0.98 with near certainty;
    # a percentile interval of a skewed mean undercovers slightly at n = 150.
    assert 0.90 <= np.mean(covered) <= 0.98


def test_bootstrap_interval_of_a_difference_of_means_covers_the_truth():
    rng = np.random.default_rng(11)
    a, b = rng.normal(1.0, 1.0, 3000), rng.normal(0.7, 2.0, 2000)
    ci = bootstrap_diff_ci(a, b, n_boot=1000, seed=4)
    assert ci.low < 0.3 < ci.high
    assert ci == bootstrap_diff_ci(a, b, n_boot=1000, seed=4)
    se = math.sqrt(a.var() / 3000 + b.var() / 2000)
    assert ci.high - ci.low == pytest.approx(2 * 1.96 * se, rel=0.12)


def test_bootstrap_of_biac_agrees_with_its_delta_method_interval():
    episodes = synthetic_episodes(12, 2000, p_capture=0.5, query_rate=0.05)
    biac = compute_metrics(episodes)["BIAC"]
    ci = bootstrap_ratio_ci(episodes["pursuer_payoff"], episodes["queries"], n_boot=1000)
    assert ci.low < biac.value < ci.high
    assert (ci.high - ci.low) / 2 == pytest.approx(biac.ci95, rel=0.15)


def test_interquartile_mean_of_known_arrays():
    # 8 values: cut int(0.25 * 8) = 2 from each end -> mean(3, 4, 5, 6) = 4.5
    assert iqm(np.arange(1, 9)) == 4.5
    # 5 values: cut int(1.25) = 1 from each end -> mean(2, 3, 4) = 3, the outlier gone
    assert iqm([1.0, 100.0, 2.0, 3.0, 4.0]) == 3.0
    # A (runs, tasks) array is pooled: 12 values, cut 3 each end -> mean(4..9) = 6.5
    assert iqm(np.arange(1, 13).reshape(4, 3)) == 6.5


def test_stratified_bootstrap_resamples_runs_within_each_task():
    scores = np.array([[0.0, 100.0], [1.0, 101.0], [2.0, 102.0], [3.0, 103.0]])  # (runs, tasks)
    seen = []

    def record(sample):
        seen.append(sample.copy())
        return iqm(sample)

    ci = stratified_bootstrap_ci(scores, record, n_boot=200, seed=3)
    assert len(seen) == 200 and all(s.shape == (4, 2) for s in seen)
    # Each task only ever draws its own runs ...
    assert all(np.isin(s[:, 0], scores[:, 0]).all() and np.isin(s[:, 1], scores[:, 1]).all() for s in seen)
    # ... independently of the other task (a joint row resample would keep column 1 - column 0 = 100).
    assert any((s[:, 1] - s[:, 0] != 100).any() for s in seen)
    assert ci.low <= iqm(scores) <= ci.high
    assert stratified_bootstrap_ci(scores, n_boot=200, seed=3) == ci
    one_task = stratified_bootstrap_ci(np.arange(10.0), n_boot=500, seed=0)
    assert one_task.low < iqm(np.arange(10.0)) < one_task.high
    with pytest.raises(UsageError, match="shape"):
        stratified_bootstrap_ci(np.zeros((2, 2, 2)))
