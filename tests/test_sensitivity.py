"""`peecctl sensitivity`: the sweep regressions against statsmodels, the sigma analysis on a planted
series, and the commands on tiny trained runs in a real store."""

import json

import numpy as np
import pandas as pd
import pytest
import statsmodels.api as sm
from statsmodels.stats.multitest import multipletests

from peecctl.core.experiments.runs import StoredRun
from peecctl.core.experiments.sensitivity import (
    CONTROL,
    PARAMETERS,
    QUERY,
    Sweep,
    analyze_sweep,
    control_steps,
    first_queries,
    parse_values,
    sigma_windows,
    uncertainty_analysis,
)
from peecctl.core.foundation.config import PEECConfig
from peecctl.core.foundation.errors import UsageError
from peecctl.core.store import Store
from tests.conftest import TINY_TRAINING

TINY = [a for s in TINY_TRAINING for a in ("--set", s)]
R_SH = PARAMETERS["shooting-radius"]


# -- the sweep's statistics ----------------------------------------------------------------------


def planted_episodes(rng, value: float, n: int, win_slope: float) -> pd.DataFrame:
    """n episode records at r_sh = value whose capture probability falls with r_sh."""
    rows = []
    for _ in range(n):
        length = int(rng.integers(50, 300))
        queries = int(rng.integers(0, 12))
        steps = sorted(rng.choice(length, size=queries, replace=False).tolist())
        win = rng.random() < 0.8 + win_slope * value
        rows.append({
            "seed": int(rng.integers(0, 2**31)), "shooting_radius": value, "speed_ratio": 1.0,
            "outcome": "capture" if win else str(rng.choice(["shot", "timeout"])),
            "length": length, "queries": queries, "query_steps": steps,
            "query_distances": (rng.random(queries) * 600).tolist(),
            "pursuer_payoff": float(rng.normal(200 if win else -300, 50)),
        })
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def planted_sweep():
    rng = np.random.default_rng(7)
    values = [25.0, 50.0, 75.0, 100.0]
    slopes = {"shadow": -0.004, "pdqn": 0.0, "mhppo": -0.001}
    config = PEECConfig()
    frames = {model: pd.concat([planted_episodes(rng, v, 120, s).assign(value=v) for v in values],
                               ignore_index=True) for model, s in slopes.items()}
    runs = [StoredRun(f"run{i}", model, model, model, config, 0) for i, model in enumerate(slopes)]
    return Sweep(R_SH, values, runs, frames, pd.DataFrame())


def test_sweep_regressions_equal_statsmodels_ols_and_fdr_bh(planted_sweep):
    result = analyze_sweep(planted_sweep)
    table = result.regressions
    width = PEECConfig().game.width
    for metric in ("P_win", "C_ratio", "D_comm"):
        raw = []
        for model, frame in planted_sweep.episodes.items():
            x = frame["shooting_radius"].to_numpy(dtype=float)
            if metric == "P_win":
                y = (frame["outcome"] == "capture").to_numpy(dtype=float)
            elif metric == "C_ratio":
                y = frame["queries"].to_numpy(dtype=float) / frame["length"].to_numpy(dtype=float)
            else:
                y = np.array([d[-1] / width if len(d) else np.nan for d in frame["query_distances"]])
            keep = np.isfinite(y)
            fit = sm.OLS(y[keep], sm.add_constant(x[keep])).fit()
            row = table[(table["metric"] == metric) & (table["model"] == model)].iloc[0]
            assert row["n"] == keep.sum()
            assert row["slope"] == pytest.approx(fit.params[1], abs=1e-9, rel=1e-9)
            assert row["intercept"] == pytest.approx(fit.params[0], abs=1e-9, rel=1e-9)
            assert row["p_raw"] == pytest.approx(fit.pvalues[1], abs=1e-9, rel=1e-9)
            assert row["r2"] == pytest.approx(fit.rsquared, abs=1e-9, rel=1e-9)
            raw.append(fit.pvalues[1])
        # one Benjamini-Hochberg family per metric, across the models
        expected = multipletests(raw, method="fdr_bh")[1]
        got = table.loc[table["metric"] == metric, "p_fdr"].to_numpy()
        np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)
    # the planted fall of P_win with r_sh is found for shadow only
    p_win = table[table["metric"] == "P_win"].set_index("model")
    assert p_win.loc["shadow", "slope"] < 0 and p_win.loc["shadow", "significant"]
    assert not p_win.loc["pdqn", "significant"]


def test_biac_is_regressed_per_value_with_fdr_across_models(planted_sweep):
    result = analyze_sweep(planted_sweep)
    rows = result.regressions[result.regressions["metric"] == "BIAC"]
    assert (rows["kind"] == "per value").all() and (rows["n"] == 4).all()
    raw = []
    for model, frame in planted_sweep.episodes.items():
        values = np.array(planted_sweep.values)
        biac = np.array([frame.loc[frame["value"] == v, "pursuer_payoff"].mean()
                         / frame.loc[frame["value"] == v, "queries"].mean() for v in values])
        fit = sm.OLS(biac, sm.add_constant(values)).fit()
        row = rows[rows["model"] == model].iloc[0]
        assert row["slope"] == pytest.approx(fit.params[1], rel=1e-9, abs=1e-9)
        assert row["p_raw"] == pytest.approx(fit.pvalues[1], rel=1e-9, abs=1e-9)
        assert row["r2"] == pytest.approx(fit.rsquared, rel=1e-9, abs=1e-9)
        per_value = result.per_value[(result.per_value["model"] == model) & (result.per_value["metric"] == "BIAC")]
        np.testing.assert_allclose(per_value["mean"].to_numpy(), biac, rtol=1e-12)
        raw.append(fit.pvalues[1])
    np.testing.assert_allclose(rows["p_fdr"].to_numpy(), multipletests(raw, method="fdr_bh")[1], rtol=1e-9)


def test_a_constant_metric_has_slope_zero_and_stays_out_of_the_family(planted_sweep):
    sweep = Sweep(R_SH, planted_sweep.values, planted_sweep.runs,
                  {m: f.assign(length=100, queries=5, query_steps=[[1, 2, 3, 4, 5]] * len(f),
                               query_distances=[[1.0] * 5] * len(f)) for m, f in planted_sweep.episodes.items()},
                  pd.DataFrame())
    table = analyze_sweep(sweep).regressions
    c_ratio = table[table["metric"] == "C_ratio"]
    assert (c_ratio["slope"] == 0).all() and c_ratio["p_fdr"].isna().all() and not c_ratio["significant"].any()
    assert c_ratio["reason"].str.contains("constant").all()


def test_parse_values():
    assert parse_values(None, R_SH) == [25.0, 50.0, 75.0, 100.0]
    assert parse_values("0.5, 1,4", PARAMETERS["speed-ratio"]) == [0.5, 1.0, 4.0]
    for bad in ("a,b", "25", "25,25", "25,nan", "25,,50"):
        with pytest.raises(UsageError):
            parse_values(bad, R_SH)


# -- uncertainty -----------------------------------------------------------------------------------

WINDOW = 20


def planted_sigma_episodes(n: int = 40, seed: int = 3) -> tuple[pd.DataFrame, list[list[int]]]:
    """Episodes of 300 steps with queries at planted steps; sigma rises linearly over the 20
    steps before each query (0.5 m a step) and is flat noise everywhere else; the error is 2 sigma."""
    rng = np.random.default_rng(seed)
    rows, planted = [], []
    for i in range(n):
        length = 300
        queries = sorted({int(q) for q in rng.choice(np.arange(40, 280, 60), size=2, replace=False)
                          + rng.integers(-5, 5, size=2)})
        sigma = 10.0 + rng.normal(0, 1.0, length)
        for q in queries:
            k = np.arange(-WINDOW, 0)
            sigma[q + k] = 10.0 + 0.5 * (k + WINDOW) + rng.normal(0, 1.0, WINDOW)
        elapsed = np.zeros(length)
        last = 0
        for t in range(length):  # sigma_pursuer[t] is the state of step t + 1
            if t in queries:
                last = t + 1
            elapsed[t] = t + 1 - last
        error = 2.0 * sigma + rng.normal(0, 2.0, length)
        rows.append({"seed": 1000 + i, "outcome": "timeout", "length": length, "queries": len(queries),
                     "query_steps": queries, "sigma_pursuer": sigma.astype(np.float32),
                     "extra": {"estimate_error_pursuer": error.tolist(), "elapsed": elapsed.tolist()}})
        planted.append(queries)
    return pd.DataFrame(rows), planted


def test_uncertainty_finds_the_planted_rise_before_queries_and_none_before_controls():
    episodes, _ = planted_sigma_episodes()
    result = uncertainty_analysis(episodes, window=WINDOW, control="quiet", seed=0)
    trend = result.trend.set_index("model")
    assert trend.loc[QUERY, "slope"] == pytest.approx(0.5, abs=0.03)
    assert trend.loc[QUERY, "p_fdr"] < 1e-30 and trend.loc[QUERY, "significant"]
    assert abs(trend.loc[CONTROL, "slope"]) < 0.03 and trend.loc[CONTROL, "p_fdr"] > 0.05
    assert not trend.loc[CONTROL, "significant"]
    assert result.counts["query_windows"] == result.counts["queries"] == 80
    assert result.counts["control_windows"] == 80  # one control per query, same episodes
    # the profile: mean sigma at k = -1 is the top of the planted rise, flat for controls
    profile = result.profile.set_index(["kind", "position"])
    assert profile.loc[(QUERY, -1), "mean"] == pytest.approx(10 + 0.5 * 19, abs=0.5)
    assert profile.loc[(CONTROL, -1), "mean"] == pytest.approx(10, abs=0.5)
    # the error on sigma: the planted 2 m per m of sigma
    error = result.error.set_index("model")
    assert error.loc["sigma", "slope"] == pytest.approx(2.0, abs=0.05) and error.loc["sigma", "significant"]
    np.testing.assert_allclose(result.error["p_fdr"], multipletests(result.error["p_raw"], method="fdr_bh")[1])
    # deterministic: the same records and seed give the same windows
    again = uncertainty_analysis(episodes, window=WINDOW, control="quiet", seed=0)
    pd.testing.assert_frame_equal(result.windows, again.windows)


def test_sigma_windows_align_position_minus_one_with_the_state_the_pursuer_decided_in():
    sigma = np.arange(30, dtype=np.float32)  # sigma_pursuer[i] = i: the state of step i + 1
    episodes = pd.DataFrame([{"seed": 1, "outcome": "timeout", "length": 30, "queries": 2, "query_steps": [0, 25],
                              "sigma_pursuer": sigma, "extra": None}])
    windows = sigma_windows(episodes, window=5, control="generic", seed=0)
    query = windows[windows["kind"] == QUERY]
    assert query["anchor"].unique().tolist() == [25]  # a query at step 0 has no state before it
    assert query["position"].tolist() == [-5, -4, -3, -2, -1]
    assert query["sigma"].tolist() == [20, 21, 22, 23, 24]
    control = windows[windows["kind"] == CONTROL]
    anchor = int(control["anchor"].iloc[0])
    assert anchor not in (0, 25) and control["sigma"].tolist() == list(range(max(anchor - 5, 0), anchor))


def burst_episodes(n: int = 30) -> pd.DataFrame:
    """Episodes of 300 steps whose sigma grows 10 m a step from 0 after every query (a sawtooth);
    queries come in bursts of three, 3 steps apart, plus one lone query."""
    rows = []
    for i in range(n):
        start = 60 + i
        queries = [start, start + 3, start + 6, 200]
        sigma = np.zeros(300, dtype=np.float32)
        last = 0
        for t in range(300):  # sigma_pursuer[t]: the state of step t + 1
            if t in queries:
                last = t + 1
            sigma[t] = 10.0 * (t + 1 - last)
        rows.append({"seed": i, "outcome": "timeout", "length": 300, "queries": 4, "query_steps": queries,
                     "sigma_pursuer": sigma, "extra": None})
    return pd.DataFrame(rows)


def test_first_queries_anchor_only_the_first_query_of_each_burst():
    assert first_queries([60, 63, 66, 200], 20) == [60, 200]
    assert first_queries([10, 31, 52], 20) == [10, 31, 52] and first_queries([], 20) == []
    episodes = burst_episodes()
    every = sigma_windows(episodes, window=WINDOW, control="quiet", seed=0)
    first = sigma_windows(episodes, window=WINDOW, control="quiet", seed=0, queries="first")
    assert every.loc[every["kind"] == QUERY, ["episode", "anchor"]].drop_duplicates().shape[0] == 4 * 30
    anchors = first.loc[first["kind"] == QUERY].groupby("episode")["anchor"].unique()
    assert all(sorted(a) == [60 + i, 200] for i, a in anchors.items())
    # before a first query sigma only grows (10 m a step); the burst's later queries pull the pooled slope down
    slope = uncertainty_analysis(episodes.assign(extra=[{"estimate_error_pursuer": [1.0] * 300,
                                                         "elapsed": [1.0] * 300}] * 30),
                                 window=WINDOW, queries="first").trend.set_index("model")
    assert slope.loc[QUERY, "slope"] == pytest.approx(10.0)
    with pytest.raises(UsageError, match="--queries"):
        sigma_windows(episodes, queries="some")


def test_control_steps_quiet_and_generic():
    rng = np.random.default_rng(0)
    quiet = control_steps(200, [50, 120], 20, "quiet", rng, 100)
    assert len(quiet) and all(min(abs(c - 50), abs(c - 120)) > 20 for c in quiet)
    generic = control_steps(200, [50, 120], 20, "generic", np.random.default_rng(0), 500)
    assert len(generic) == 197 and not set(generic) & {0, 50, 120}
    assert len(control_steps(200, [50, 120], 20, "quiet", np.random.default_rng(0), 2)) == 2


def test_uncertainty_refuses_records_without_sigma():
    episodes, _ = planted_sigma_episodes(n=2)
    episodes["sigma_pursuer"] = [np.full(300, np.nan, dtype=np.float32)] * 2
    with pytest.raises(UsageError, match="opponent model"):
        uncertainty_analysis(episodes)


# -- the commands, on tiny trained runs -------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Two tiny SHADOW runs (seeds 0 and 1) in a fresh store."""
    from typer.testing import CliRunner

    from peecctl.cli import app

    db = tmp_path_factory.mktemp("sens") / "runs.db"
    runner = CliRunner()
    ids = []
    for seed in (0, 1):
        result = runner.invoke(app, [str(a) for a in ("--db", db, "train", "shadow", *TINY, "--episodes", 4,
                                                      "--seed", seed, "--json")])
        assert result.exit_code == 0, result.output
        ids.append(json.loads(result.stdout)["run"])
    return db, ids


def _png(path) -> bool:
    from matplotlib.image import imread

    with open(path, "rb") as handle:
        if handle.read(8) != b"\x89PNG\r\n\x1a\n":
            return False
    return imread(path).shape[0] > 100


def _rows(db) -> int:
    import sqlite3

    with sqlite3.connect(db) as con:
        return con.execute("select count(*) from episodes").fetchone()[0]


def test_shooting_radius_command_stores_one_set_per_value_and_reuses_it(cli, trained, tmp_path):
    db, (a, b) = trained
    out = tmp_path / "report.md"
    result = cli("--db", db, "sensitivity", "shooting-radius", a, b, "--values", "25,100", "--episodes", 6,
                 "--out", out, "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    store = Store(str(db))
    for run in (a, b):
        sets = store.eval_sets(run).set_index("eval_set")["episodes"]
        for value in (25, 100):
            assert sets[f"heldout-n6-s20240601+game.shooting_radius={value}"] == 6
        episodes = store.episodes(run, eval_set="heldout-n6-s20240601+game.shooting_radius=25")
        assert (episodes["shooting_radius"] == 25).all()
    assert len(data["eval_sets"]) == 4 and all(row["evaluated"] for row in data["eval_sets"])
    assert {r["metric"] for r in data["regressions"]} == {"P_win", "C_ratio", "D_comm", "BIAC"}
    assert len(data["regressions"]) == 8 and {r["label"] for r in data["runs"]} and len(data["runs"]) == 2
    text = out.read_text()
    assert "# Sensitivity to r_sh" in text and "heldout-n6-s20240601+game.shooting_radius=100" in text
    assert "(nan)" not in text  # a defined fit shows its FDR p, not a missing reason
    pngs = sorted((tmp_path / "report_files").glob("*.png"))
    assert [p.name for p in pngs if "P_win" in p.name] == ["shooting_radius_P_win.png"]
    assert pngs and all(_png(p) for p in pngs) and all(f"report_files/{p.name}" in text for p in pngs)

    before, stored = _rows(db), store.episodes(a)
    again = cli("--db", db, "sensitivity", "shooting-radius", a, b, "--values", "25,100", "--episodes", 6, "--json")
    assert again.exit_code == 0, again.output
    second = json.loads(again.stdout)
    assert _rows(db) == before and not any(row["evaluated"] for row in second["eval_sets"])
    pd.testing.assert_frame_equal(store.episodes(a), stored)
    assert second["regressions"] == data["regressions"]  # reused records, same numbers


def sweep_sets(cli, db, *args) -> set[str]:
    """The evaluation set ids a `peecctl sensitivity` sweep reports (it must succeed)."""
    result = cli("--db", db, "sensitivity", *args, "--json")
    assert result.exit_code == 0, result.output
    return {row["eval_set"] for row in json.loads(result.stdout)["eval_sets"]}


def test_speed_ratio_command_and_checkpoint_suffix(cli, trained):
    db, (a, _) = trained
    sets = sweep_sets(cli, db, "speed-ratio", a, "--values", "1,3", "--episodes", 3, "--checkpoint", "4")
    assert sets == {"heldout-n3-s20240601+game.speed_ratio=1+checkpoint=4",
                    "heldout-n3-s20240601+game.speed_ratio=3+checkpoint=4"}


def test_sweep_and_uncertainty_pass_evaluation_overrides_into_the_set_ids(cli, trained):
    db, (a, _) = trained
    sets = sweep_sets(cli, db, "shooting-radius", a, "--values", "25,50", "--episodes", 3,
                      "--set", "evaluation.query=sampled")
    assert sets == {"heldout-n3-s20240601+evaluation.query=sampled+game.shooting_radius=25",
                    "heldout-n3-s20240601+evaluation.query=sampled+game.shooting_radius=50"}
    stored = Store(str(db)).episodes(a, eval_set="heldout-n3-s20240601+evaluation.query=sampled+game.shooting_radius=25")
    assert len(stored) == 3 and (stored["shooting_radius"] == 25).all()
    unc = cli("--db", db, "sensitivity", "uncertainty", a, "--episodes", 3, "--set", "evaluation.query=sampled",
              "--json")
    assert unc.exit_code == 0, unc.output
    assert json.loads(unc.stdout)["eval_set"] == "heldout-n3-s20240601+evaluation.query=sampled"


def test_uncertainty_command_evaluates_then_reuses(cli, trained, tmp_path):
    db, (a, _) = trained
    out = tmp_path / "sigma.md"
    first = cli("--db", db, "sensitivity", "uncertainty", a, "--episodes", 4, "--window", 10, "--out", out, "--json")
    assert first.exit_code == 0, first.output
    data = json.loads(first.stdout)
    assert data["evaluated"] and data["eval_set"] == "heldout-n4-s20240601" and data["counts"]["episodes"] == 4
    assert [r["model"] for r in data["trend"]] == [QUERY, CONTROL]
    assert [r["model"] for r in data["error"]] == ["sigma", "t - t0"]
    assert all(_png(tmp_path / "sigma_files" / name)
               for name in ("sigma_before_queries.png", "error_vs_uncertainty.png"))
    before = _rows(db)
    second = cli("--db", db, "sensitivity", "uncertainty", a, "--episodes", 4, "--window", 10, "--json")
    assert second.exit_code == 0 and not json.loads(second.stdout)["evaluated"] and _rows(db) == before
    assert json.loads(second.stdout)["trend"] == data["trend"]
    named = cli("--db", db, "sensitivity", "uncertainty", a, "--eval-set", "heldout-n4-s20240601", "--window", 10,
                "--json")
    assert named.exit_code == 0, named.output
    assert json.loads(named.stdout)["trend"] == data["trend"] and _rows(db) == before


def test_uncertainty_refuses_a_run_without_opponent_model_before_evaluating(cli, tmp_path):
    db = tmp_path / "runs.db"
    trained = cli("--db", db, "train", "shadow", *TINY, "--set", "agents.pursuer.opponent_model.enabled=false",
                  "--episodes", 4, "--json")
    assert trained.exit_code == 0, trained.output
    run = json.loads(trained.stdout)["run"]
    result = cli("--db", db, "sensitivity", "uncertainty", run, "--episodes", 3)
    assert result.exit_code == 2 and "opponent model" in result.stderr and _rows(db) == 0


@pytest.mark.parametrize("args, needle", [
    (("shooting-radius", "nosuchrun", "--values", "25,50"), "nosuchrun"),
    (("shooting-radius", "{a}", "--values", "a,b"), "not a number"),
    (("shooting-radius", "{a}", "--values", "0,25"), "not allowed"),
    (("speed-ratio", "{a}", "--values", "-1,2"), "not allowed"),
    (("shooting-radius", "{a}", "{a}"), "twice"),
    (("shooting-radius", "{a}", "--episodes", "0"), "--episodes"),
    (("uncertainty", "{a}", "--window", "0"), "--window"),
    (("uncertainty", "{a}", "--control", "other"), "--control"),
    (("uncertainty", "{a}", "--eval-set", "nosuchset"), "nosuchset"),
    (("uncertainty", "{a}", "--queries", "some"), "--queries"),
    (("shooting-radius", "{a}", "--set", "game.shooting_radius=30"), "--values"),
    (("speed-ratio", "{a}", "--set", "agents.pursuer.lr=1"), "evaluation.query"),
    (("uncertainty", "{a}", "--set", "evaluation.query=often"), "evaluation.query"),
])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(cli, trained, tmp_path, args, needle):
    db, (a, _) = trained
    before = _rows(db)
    out = tmp_path / "bad.md"
    result = cli("--db", db, "sensitivity", *(x.replace("{a}", a) for x in args), "--out", out)
    assert result.exit_code == 2, result.output
    message = result.stderr.strip()
    assert message.startswith("Error:") and "\n" not in message and needle in message
    assert _rows(db) == before and not out.exists() and not (tmp_path / "bad_files").exists()
