"""A reproduction's results on hand-made per-seed values: SPEC 7's claims and their verdicts, the
Table 1 aggregates (IQM and stratified bootstrap), marl-eval's layout and the results page."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from peecctl.commands.reproduce import budget_config
from peecctl.core.analysis.stats import iqm, stratified_bootstrap_ci
from peecctl.core.analysis.verdicts import INCONCLUSIVE, REFUTED, REPRODUCED
from peecctl.core.experiments.reproduce import plan_reproduction
from peecctl.core.experiments.reproduce_results import (
    Configuration,
    ablation_claims,
    best_of,
    judge,
    marl_eval_json,
    performance_profile,
    table1_claims,
)
from peecctl.core.experiments.reproduction import Results
from peecctl.core.report.reproduce_page import results_markdown, write_results_report


def configuration(name: str, wins: list[float], shots: list[float] | None = None, n: int = 200) -> Configuration:
    """Seeds 0.. with exactly round(rate * n) wins (and shots) among n episodes each."""
    c = Configuration(name)
    shots = shots or [0.0] * len(wins)
    for seed, (w, sh) in enumerate(zip(wins, shots, strict=True)):
        rng = np.random.default_rng(seed)
        win = np.zeros(n)
        win[: round(w * n)] = 1
        shot = np.zeros(n)
        shot[round(w * n): round(w * n) + round(sh * n)] = 1
        order = rng.permutation(n)
        frame = pd.DataFrame({"P_win": win[order], "P_shot": shot[order], "P_timeout": 1 - win[order] - shot[order],
                              "C_ratio": 0.01, "C_gap": np.nan, "D_comm": np.nan, "T_len": 100.0, "S_P": 0.0,
                              "S_E": 0.0})
        c.runs[seed] = f"{name}-{seed}"
        c.episodes[seed] = frame
        c.means[seed] = {m: float(np.nanmean(frame[m])) if frame[m].notna().any() else float("nan")
                         for m in frame.columns}
        c.trained[seed] = 1000
    return c


def table(shadow, shadow_shots, periodic):
    rows = {"shadow": configuration("shadow", shadow, shadow_shots)}
    for k, wins in periodic.items():
        rows[f"periodic-k{k}"] = configuration(f"periodic-k{k}", wins, [0.4] * len(wins))
    return rows


def test_shadow_above_the_best_periodic_on_5_seeds_is_reproduced_and_shot_less_too():
    rows = table([0.60, 0.62, 0.58, 0.65, 0.61], [0.20] * 5,
                 {40: [0.40, 0.42, 0.45, 0.39, 0.41], 10: [0.10, 0.12, 0.11, 0.09, 0.1]})
    assert best_of(rows, "periodic-k") == "periodic-k40"
    claims = judge(table1_claims(rows))
    assert [c.text for c in claims] == ["SHADOW's P_win is above the best periodic pursuer's (periodic-k40)",
                                        "SHADOW is shot less than the best periodic pursuer (periodic-k40)"]
    assert [c.verdict for c in claims] == [REPRODUCED, REPRODUCED]
    assert claims[0].evidence.probability_of_improvement == 1.0
    assert "0.610 vs 0.410" in claims[0].project and "0.576" in claims[0].paper


def test_shadow_below_periodic_is_refuted_and_a_mixed_result_inconclusive():
    refuted = judge(table1_claims(table([0.30, 0.32, 0.28, 0.31, 0.29], [0.5] * 5,
                                        {40: [0.50, 0.52, 0.55, 0.49, 0.51]})))
    assert refuted[0].verdict == REFUTED
    mixed = judge(table1_claims(table([0.50, 0.40, 0.45], [0.4] * 3, {40: [0.45, 0.47, 0.44]})))
    assert mixed[0].verdict == INCONCLUSIVE and mixed[0].reason


def test_ablation_claims_compare_each_players_component_with_neither():
    rows = {"neither": configuration("neither", [0.40, 0.42, 0.41]),
            "pursuer only": configuration("pursuer only", [0.60, 0.62, 0.61]),
            "evader only": configuration("evader only", [0.20, 0.22, 0.21]),
            "both": configuration("both", [0.40, 0.40, 0.40])}
    claims = judge(ablation_claims("lstm", "LSTM memory", rows))
    assert [c.part for c in claims] == ["ablate-lstm", "ablate-lstm"]
    assert "pursuer's LSTM memory raises" in claims[0].text and "evader's LSTM memory lowers" in claims[1].text
    assert [c.verdict for c in claims] == [REPRODUCED, REPRODUCED]  # 3 seeds: through the pooled episodes


def test_table1_aggregates_are_the_iqm_and_stratified_bootstrap_of_the_seeds_values():
    c = configuration("x", [0.2, 0.4, 0.5, 0.6, 0.9])
    value, interval = c.aggregate("P_win")
    assert value == pytest.approx(iqm([0.2, 0.4, 0.5, 0.6, 0.9])) == pytest.approx(0.5)
    assert tuple(interval) == tuple(stratified_bootstrap_ci(np.array([0.2, 0.4, 0.5, 0.6, 0.9]), seed=0))
    assert interval.low < value < interval.high


def test_marl_eval_layout_and_the_performance_profile():
    rows = {"shadow": configuration("shadow", [0.5, 0.6], n=10)}
    data = marl_eval_json({"table1": rows})
    run = data["PEEC"]["table1"]["shadow"]["run_1"]
    assert run["step_1"]["step_count"] == 1000 and run["step_1"]["P_win"] == run["absolute_metrics"]["P_win"]
    assert sum(run["absolute_metrics"]["P_win"]) == 6 and len(run["absolute_metrics"]["P_win"]) == 10
    assert run["absolute_metrics"]["C_gap"] == []  # NaN per-episode values are left out
    profile = performance_profile({"a": np.array([0.2, 0.6]), "b": np.array([])}, np.array([0.0, 0.5, 0.7]))
    assert profile["a"].tolist() == [1.0, 0.5, 0.0] and np.isnan(profile["b"]).all()


def test_the_results_page_shows_claims_table1_and_writes_marl_eval(tmp_path):
    plan = plan_reproduction("quick", [0, 1, 2, 3, 4], ("table1",), budget_config("quick"))
    rows = table([0.60, 0.62, 0.58, 0.65, 0.61], [0.20] * 5, {40: [0.40, 0.42, 0.45, 0.39, 0.41]})
    results = Results(plan, parts={"table1": rows}, claims=judge(table1_claims(rows)))
    text = results_markdown(results, {}, source="test.db")
    assert "| Table 1 | SHADOW's P_win is above the best periodic pursuer's (periodic-k40)" in text
    assert "**reproduced**" in text and "(0.576)" in text and "(0.620)" in text
    files = write_results_report(results, tmp_path / "results.md", source="test.db")
    assert [f.name for f in files] == ["results.md", "table1_intervals.png", "table1_profile.png",
                                       "results_marl_eval.json"]



def test_two_reproductions_make_one_page_with_a_section_and_figures_per_budget(tmp_path):
    import json

    pages = []
    for budget, shadow in (("quick", [0.60, 0.62, 0.58, 0.65, 0.61]), ("default", [0.30, 0.32, 0.28])):
        seeds = list(range(len(shadow)))
        plan = plan_reproduction(budget, seeds, ("table1",), budget_config(budget))
        rows = table(shadow, [0.20] * len(seeds), {40: [0.40] * len(seeds)})
        pages.append(Results(plan, parts={"table1": rows}, claims=judge(table1_claims(rows))))
    files = write_results_report(pages, tmp_path / "results.md", source="test.db")
    assert [f.name for f in files] == ["results.md", "quick-table1_intervals.png", "quick-table1_profile.png",
                                       "default-table1_intervals.png", "default-table1_profile.png",
                                       "results_marl_eval.json"]
    text = files[0].read_text()
    assert text.startswith("# The SHADOW paper reproduced\n")
    quick, default = text.index("## The SHADOW paper reproduced: quick budget, seeds 0, 1, 2, 3, 4"), text.index(
        "## The SHADOW paper reproduced: default budget, seeds 0, 1, 2")
    assert quick < text.index("results_files/quick-table1_intervals.png") < default
    assert default < text.index("results_files/default-table1_intervals.png")
    assert text.count("### Claims") == 2 and "**reproduced**" in text[quick:default] and "\n## Claims" not in text
    data = json.loads(files[-1].read_text())
    assert sorted(data) == ["PEEC-default", "PEEC-quick"]
    assert len(data["PEEC-default"]["table1"]["shadow"]) == 3 and len(data["PEEC-quick"]["table1"]["shadow"]) == 5


# rliable 1.2.0's `get_interval_estimates(..., metrics.aggregate_iqm, reps=50000)` on these values,
# computed in a separate environment where it imports (pandas 2.3.3, arch 7.2.0, numpy 2.4.6,
# scipy 1.17.1; 2026-12-21): it does not import beside this project's pandas 3 (docs/reproduce.md).
RLIABLE = [
    ([0.412, 0.446, 0.376, 0.502, 0.318], 0.41133333333333333, (0.33733333, 0.48333333)),
    ([0.33, 0.41, 0.29, 0.36, 0.44], 0.36666666666666664, (0.30333333, 0.43)),
    ([[0.41, 0.2], [0.45, 0.3], [0.38, 0.25], [0.5, 0.1], [0.32, 0.22]], 0.31333333333333335, (0.27333333, 0.355)),
]


@pytest.mark.parametrize("values, point, interval", RLIABLE)
def test_the_iqm_and_its_interval_equal_rliables(values, point, interval):
    array = np.array(values)
    assert iqm(array) == pytest.approx(point, abs=1e-12)
    low, high = stratified_bootstrap_ci(array, n_boot=20000, seed=0)
    assert low == pytest.approx(interval[0], abs=0.005) and high == pytest.approx(interval[1], abs=0.005)


def test_the_iqm_bootstrap_at_once_equals_one_resample_at_a_time():
    for values in (np.array([0.4, 0.45, 0.38, 0.5, 0.32]), np.random.default_rng(1).random((7, 3))):
        fast = stratified_bootstrap_ci(values, n_boot=500, seed=4)
        slow = stratified_bootstrap_ci(values, statistic=lambda x: iqm(x), n_boot=500, seed=4)
        assert fast == pytest.approx(slow, abs=1e-12)


def test_trend_claims_from_hand_made_sweeps_and_sigma_windows():
    from types import SimpleNamespace

    from peecctl.core.experiments.reproduce_results import sensitivity_claim, uncertainty_claim
    from peecctl.core.experiments.sensitivity import CONTROL, QUERY

    rng = np.random.default_rng(0)
    episodes, rows, runs = {}, [], []
    for seed in range(3):
        values = np.repeat([25.0, 50.0, 75.0, 100.0], 100)
        won = rng.random(len(values)) < 0.9 - 0.006 * values  # falls with r_sh on every seed
        frame = pd.DataFrame({"value": values, "outcome": np.where(won, "capture", "timeout"), "length": 100,
                              "queries": 0})
        episodes[f"shadow seed{seed}"] = frame
        rows.append({"model": f"shadow seed{seed}", "run_id": f"r{seed}"})
        runs.append(SimpleNamespace(run_id=f"r{seed}", config=SimpleNamespace(game=SimpleNamespace(width=500.0))))
    sweep = SimpleNamespace(sweep=SimpleNamespace(episodes=episodes, eval_sets=pd.DataFrame(rows), runs=runs))
    claim = sensitivity_claim(sweep, {0: "r0", 1: "r1", 2: "r2"})
    assert claim.evidence.seed_signs == (-1, -1, -1) and claim.evidence.pooled_effect < 0
    assert judge([claim])[0].verdict == REPRODUCED
    assert sensitivity_claim(sweep, {0: "other"}) is None  # no SHADOW run in the sweep

    def windows(slope: float) -> SimpleNamespace:
        position = np.tile(np.arange(-20, 0), 30).astype(float)
        sigma = 50 + slope * position + rng.normal(0, 1, len(position))
        frame = pd.DataFrame({"kind": QUERY, "position": position, "sigma": sigma})
        control = frame.assign(kind=CONTROL, sigma=50.0)
        return SimpleNamespace(windows=pd.concat([frame, control], ignore_index=True))

    rising = uncertainty_claim([windows(0.5), windows(0.4), windows(0.6)])
    assert rising.evidence.seed_signs == (1, 1, 1) and judge([rising])[0].verdict == REPRODUCED
    falling = uncertainty_claim([windows(-0.5), windows(-0.4), windows(-0.6)])
    assert judge([falling])[0].verdict == REFUTED
