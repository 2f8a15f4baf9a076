"""The training-dynamics and across-seeds sections of ``peecctl report`` on a real SQLite store.

The store holds experiment "dyn": SHADOW with seeds 0-4, periodic k=30 with seeds 0-3, and one
run each of no-comm and periodic k=10. Every run has held-out episodes (seeded draws),
validation curves with planted phases (piecewise-constant means plus seeded noise, on an
irregular episode grid as batched training produces) and training payoff rows. Expected change
points, cumulative rewards and seed aggregates are computed here from the planted arrays.
"""

from __future__ import annotations

import json
import math
import re

import matplotlib.image
import numpy as np
import pandas as pd
import pytest

from peecctl.core.analysis.metrics import compute_metrics
from peecctl.core.analysis.stats import iqm, stratified_bootstrap_ci
from peecctl.core.report import (
    CURVE_METRICS,
    PHASE_MIN_POINTS,
    build_report,
    find_change_points,
    report_json,
    select_runs,
    write_report,
)
from peecctl.core.store import Store

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
EVAL_SET = "heldout-60-s1"
N_EPISODES = 60
N_BOOT = 300
SEED = 7
VALIDATIONS = 41  # including the untrained one at episode 0
# run name -> (method, k, training seed, planted phase boundaries as validation indices)
RUNS = {
    **{f"shadow-s{s}": ("shadow", None, s, (12, 28)) for s in range(5)},
    **{f"periodic30-s{s}": ("periodic", 30, s, (20,)) for s in range(4)},
    "nocomm-s0": ("no-comm", None, 0, ()),
    "periodic10-s0": ("periodic", 10, 0, (10,)),
}
# phase means of (P_win, P_shot, C_ratio, C_gap); P_timeout = 1 - P_win - P_shot
PHASE_MEANS = [(0.10, 0.60, 0.30, 5.0), (0.30, 0.20, 0.15, 20.0), (0.60, 0.20, 0.15, 30.0)]
NOISE = 0.02


def episode_grid(rng: np.random.Generator) -> np.ndarray:
    """Validation episodes: 0, then every ~250 training episodes, overshooting as batched lanes do."""
    return np.r_[0, np.cumsum(rng.integers(250, 270, size=VALIDATIONS - 1))].astype(float)


def planted_curves(name: str) -> pd.DataFrame:
    """Validation curves of a run: a row per validation, columns episode and CURVE_METRICS."""
    method, _, seed, cuts = RUNS[name]
    rng = np.random.default_rng([11, seed, *name.encode()])
    episode = episode_grid(rng)
    phase = np.searchsorted(np.asarray(cuts), np.arange(VALIDATIONS), side="right")
    means = np.array(PHASE_MEANS)[phase]
    frame = pd.DataFrame({"episode": episode})
    frame["P_win"] = means[:, 0] + rng.normal(0, NOISE, VALIDATIONS)
    if method == "no-comm":  # never shot, never queries: C_ratio constant, C_gap undefined
        frame["P_shot"] = 0.0
        frame["P_timeout"] = 1 - frame["P_win"]
        frame["C_ratio"] = 0.0
        frame["C_gap"] = math.nan
    else:
        frame["P_shot"] = means[:, 1] + rng.normal(0, NOISE, VALIDATIONS)
        frame["P_timeout"] = 1 - frame["P_win"] - frame["P_shot"]
        frame["C_ratio"] = means[:, 2] + rng.normal(0, NOISE / 4, VALIDATIONS)
        frame["C_gap"] = means[:, 3] + rng.normal(0, 1.0, VALIDATIONS)
    return frame


def planted_rewards(name: str, episodes: np.ndarray) -> list[dict]:
    """train/*_payoff rows at every validation after the first; a resumed run logs episode 5 twice."""
    _, _, seed, _ = RUNS[name]
    rng = np.random.default_rng([12, seed, *name.encode()])
    rows = []
    for i, e in enumerate(episodes[1:], start=1):
        step = int(e) * 100
        rows.append({"key": "train/pursuer_payoff", "step": step, "episode": int(e), "value": float(rng.normal(50, 80))})
        rows.append({"key": "train/evader_payoff", "step": step, "episode": int(e), "value": float(rng.normal(-30, 40))})
        if i == 5:  # the same validation logged again after a resume: this second row must win
            rows.append({"key": "train/pursuer_payoff", "step": step, "episode": int(e), "value": 999.0})
    return rows


def planted_episodes(index: int, p_win: float, p_shot: float) -> pd.DataFrame:
    rng = np.random.default_rng(500 + index)
    outcomes = rng.choice(["capture", "shot", "timeout"], size=N_EPISODES, p=[p_win, p_shot, 1 - p_win - p_shot])
    rows = []
    for i, outcome in enumerate(outcomes):
        length = int(rng.integers(40, 300))
        steps = sorted(rng.choice(length, size=int(rng.integers(1, 8)), replace=False).tolist())
        rows.append({
            "episode_index": i, "seed": 9000 + i, "outcome": str(outcome), "length": length,
            "queries": len(steps), "query_steps": steps,
            "query_distances": rng.uniform(40.0, 400.0, size=len(steps)).round(3).tolist(),
            "pursuer_payoff": float(rng.normal(200.0, 100.0)), "evader_payoff": float(rng.normal(-80.0, 40.0)),
            "steering_cost_pursuer": float(rng.uniform(0.1, 0.3)), "steering_cost_evader": float(rng.uniform(0.1, 0.3)),
        })
    return pd.DataFrame(rows)


def curve_rows(frame: pd.DataFrame) -> list[dict]:
    rows = []
    for record in frame.to_dict("records"):
        rows += [{"key": f"validation/{k}", "step": int(record["episode"]) * 100, "episode": int(record["episode"]),
                  "value": record[k]} for k in CURVE_METRICS if not math.isnan(record[k])]
    return rows


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    """The store file; per run name its id, curves, reward rows and episodes."""
    db = tmp_path_factory.mktemp("dyn") / "runs.db"
    planted = {}
    with Store(db) as store:
        for index, (name, (method, k, seed, _)) in enumerate(RUNS.items()):
            config = {"method": {"name": method, **({"k": k} if k else {})}, "training": {"seed": seed},
                      "game": {"width": 1000.0, "height": 800.0}}
            run_id = store.create_run(method, config=config, experiment="dyn", name=name)
            curves = planted_curves(name)
            rewards = planted_rewards(name, curves["episode"].to_numpy())
            p_win = {"shadow": 0.45, "periodic": 0.35, "no-comm": 0.1}[method] + 0.04 * seed
            episodes = planted_episodes(index, p_win, 0.0 if method == "no-comm" else 0.3)
            store.log_metrics(run_id, curve_rows(curves) + rewards)
            store.add_episodes(run_id, EVAL_SET, episodes)
            store.end_run(run_id, "FINISHED")
            planted[name] = {"id": run_id, "curves": curves, "rewards": rewards, "episodes": episodes}
    return db, planted


@pytest.fixture(scope="module")
def written(store_path, tmp_path_factory):
    db, _ = store_path
    out = tmp_path_factory.mktemp("out") / "dyn.md"
    with Store(db) as store:
        report = build_report(store, select_runs(store, experiment="dyn"), n_boot=N_BOOT, seed=SEED)
        files = write_report(report, out)
    return report, files


def label_of(report, planted, name: str) -> str:
    return next(m.label for m in report.models if m.run_id == planted[name]["id"])


# -- the change-point method --------------------------------------------------------------------


def test_change_points_are_found_at_the_planted_episodes():
    rng = np.random.default_rng(3)
    episodes = episode_grid(rng)
    steps = np.diff(episodes)
    means = np.r_[np.full(12, 0.1), np.full(16, 0.35), np.full(13, 0.6)]
    noisy = find_change_points(means + rng.normal(0, 0.03, len(means)), episodes)
    assert len(noisy.indices) == 2
    for found, planted in zip(noisy.change_episodes, (episodes[12], episodes[28]), strict=True):
        assert abs(found - planted) <= steps.max()  # within one validation step
    assert noisy.bic == sorted(noisy.bic, reverse=True) and len(noisy.bic) == 3
    # several curves at once, noiseless: exactly at the steps; a constant curve is left out
    frame = pd.DataFrame({"P_win": means, "C_gap": np.r_[np.full(20, 5.0), np.full(21, 30.0)], "flat": 0.4})
    exact = find_change_points(frame, episodes)
    assert exact.change_episodes == [episodes[12], episodes[20], episodes[28]]
    assert exact.metrics == ["P_win", "C_gap"]
    assert exact.bounds() == [0, 12, 20, 28, 41]


def test_flat_noisy_curves_have_no_change_point():
    for seed in range(10):
        rng = np.random.default_rng(100 + seed)
        assert find_change_points(0.4 + rng.normal(0, 0.05, VALIDATIONS)).indices == []
        assert find_change_points(rng.normal(0, 1.0, (VALIDATIONS, 5))).indices == []
    # too short to hold two phases, nothing usable, NaN columns: no change point and no error
    assert find_change_points(np.r_[0.0, 0.0, 1.0, 1.0, 1.0]).indices == []
    assert find_change_points(np.full(30, 0.5)).metrics == []
    assert find_change_points(pd.DataFrame({"C_gap": [np.nan] * 30, "P_win": [0.2] * 15 + [0.8] * 15})).indices == [15]
    assert PHASE_MIN_POINTS == 3


def test_minimum_phase_length_is_kept():
    y = np.r_[np.zeros(38), np.full(3, 5.0)]  # a last phase of three validations
    assert find_change_points(y).indices == [38]
    short = find_change_points(y, min_size=4)
    assert short.indices == [37] and min(np.diff(short.bounds())) >= 4


# -- the report's training dynamics ---------------------------------------------------------------


def test_report_has_the_dynamics_section_and_valid_pngs(written):
    report, files = written
    markdown_path, *figures = files
    assert [f.name for f in figures] == ["validation_curves.png", "cumulative_rewards.png"]
    text = markdown_path.read_text()
    for heading in ("## Training dynamics", "### Change points", "### Learning phases", "### Cumulative rewards"):
        assert heading in text
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert links == ["dyn_files/validation_curves.png", "dyn_files/cumulative_rewards.png"]
    for link, figure in zip(links, figures, strict=True):
        assert (markdown_path.parent / link).resolve() == figure.resolve()
        assert figure.read_bytes()[:8] == PNG_SIGNATURE
        height, width, channels = matplotlib.image.imread(figure).shape
        assert height >= 300 and width >= 800 and channels in (3, 4)
        assert matplotlib.image.imread(figure)[..., :3].std() > 0.05


def test_report_change_points_are_the_planted_phases(written, store_path):
    report, files = written
    _, planted = store_path
    text = files[0].read_text()
    for name, (_, _, _, cuts) in RUNS.items():
        label = label_of(report, planted, name)
        curves = planted[name]["curves"]
        episodes = curves["episode"].to_numpy()
        cp = report.dynamics.phases[label]
        # the report's segmentation is find_change_points on the run's stored curves
        direct = find_change_points(curves.set_index("episode")[list(CURVE_METRICS)], episodes)
        assert cp.indices == direct.indices and cp.metrics == direct.metrics
        assert len(cp.indices) == len(cuts)
        for found, cut in zip(cp.change_episodes, cuts, strict=True):
            assert abs(found - episodes[cut]) <= np.diff(episodes).max()
        shown = ", ".join(str(int(e)) for e in cp.change_episodes) or "none"
        assert f"| {label} | {VALIDATIONS} | {', '.join(cp.metrics)} | {shown} |" in text
        # each phase's row: its episode range and the mean of each curve over its validations
        rows = report.dynamics.phase_table[report.dynamics.phase_table["model"] == label]
        bounds = cp.bounds()
        assert rows["phase"].tolist() == list(range(1, len(bounds)))
        for row, a, b in zip(rows.to_dict("records"), bounds[:-1], bounds[1:], strict=True):
            assert (row["first_episode"], row["last_episode"], row["validations"]) == (episodes[a], episodes[b - 1], b - a)
            assert row["P_win"] == pytest.approx(curves["P_win"].iloc[a:b].mean())
    nocomm = report.dynamics.phases[label_of(report, planted, "nocomm-s0")]
    assert nocomm.metrics == ["P_win", "P_timeout"]  # P_shot and C_ratio constant, C_gap undefined


def expected_cumulative(rows: list[dict], key: str) -> tuple[list[float], list[float]]:
    """(episodes, cumulative payoff) by hand: the last row per episode, window = episodes since the last one."""
    last = {}
    for row in rows:
        if row["key"] == key:
            last[row["episode"]] = row["value"]
    total, previous, episodes, sums = 0.0, 0, [], []
    for episode in sorted(last):
        total += last[episode] * (episode - previous)
        previous = episode
        episodes.append(float(episode))
        sums.append(total)
    return episodes, sums


def test_cumulative_rewards_equal_a_hand_computation(written, store_path):
    report, _ = written
    _, planted = store_path
    dyn = report.dynamics
    expected_runs = [n for n in RUNS if n.startswith("shadow")] + [n for n in RUNS if n.startswith("periodic30")] \
        + ["nocomm-s0"]
    assert dyn.reward_models == [label_of(report, planted, n) for n in expected_runs]  # not periodic k=10
    assert dyn.reward_preferred
    assert {dyn.reward_configurations[label_of(report, planted, n)] for n in expected_runs} == {
        "shadow", "periodic k=30", "no-comm"}
    data = report_json(report)["dynamics"]
    for name in expected_runs:
        label = label_of(report, planted, name)
        part = dyn.rewards[dyn.rewards["model"] == label]
        for role in ("pursuer", "evader"):
            episodes, sums = expected_cumulative(planted[name]["rewards"], f"train/{role}_payoff")
            assert part["episode"].tolist() == episodes
            assert part[f"cumulative_{role}"].to_numpy() == pytest.approx(sums, rel=1e-12)
            assert data["rewards"][label][f"cumulative_{role}"] == pytest.approx(sums, rel=1e-12)
        assert part["window"].tolist() == np.diff(np.r_[0.0, episodes]).tolist()
        assert part["pursuer_payoff"].iloc[4] == 999.0  # the resumed run's second row at that episode
    shadow0 = label_of(report, planted, "shadow-s0")
    assert data["runs"][0]["model"] == shadow0
    assert data["runs"][0]["curves"]["P_win"] == pytest.approx(planted["shadow-s0"]["curves"]["P_win"].tolist())
    assert data["runs"][0]["change_points"] == report.dynamics.phases[shadow0].change_episodes


# -- across seeds ----------------------------------------------------------------------------------


def test_seeds_section_is_the_iqm_with_stratified_bootstrap_intervals(written, store_path):
    report, files = written
    _, planted = store_path
    seeds = report.seeds
    assert (seeds.n_boot, seeds.seed) == (N_BOOT, SEED)
    groups = {g.label: g for g in seeds.groups}
    assert list(groups) == ["shadow", "periodic k=30", "no-comm", "periodic k=10"]
    text = files[0].read_text()
    data = report_json(report)["seeds"]
    for label, prefix in (("shadow", "shadow"), ("periodic k=30", "periodic30"), ("no-comm", "nocomm"),
                          ("periodic k=10", "periodic10")):
        names = [n for n in RUNS if n.startswith(prefix + "-")]
        g = groups[label]
        assert g.run_ids == [planted[n]["id"] for n in names]
        assert g.seeds == [RUNS[n][2] for n in names]
        cells = []
        for metric in ("P_win", "P_shot", "P_timeout", "C_ratio"):
            values = [compute_metrics(planted[n]["episodes"], 1000.0)[metric].value for n in names]
            assert g.values[metric] == pytest.approx(values)
            assert g.iqm[metric] == pytest.approx(iqm(values))
            if len(names) >= 2:
                ci = stratified_bootstrap_ci(values, iqm, n_boot=N_BOOT, seed=SEED)
                assert g.ci[metric] == pytest.approx(tuple(ci))
                cells.append(f"{iqm(values):.3f} [{ci.low:.3f}, {ci.high:.3f}]")
            else:
                assert g.ci[metric] is None
                cells.append(f"{values[0]:.3f}")
        assert f"| {label} | {len(names)} | " + " | ".join(cells) + " |" in text
        entry = next(e for e in data["groups"] if e["label"] == label)
        assert entry["n_seeds"] == len(names) and entry["iqm"]["P_win"] == pytest.approx(g.iqm["P_win"])
    # five seeds: the IQM drops the lowest and the highest value, so it is not the mean
    p_win = groups["shadow"].values["P_win"]
    assert groups["shadow"].iqm["P_win"] == pytest.approx(np.mean(sorted(p_win)[1:-1]))
    assert "## Across seeds" in text and "### Per seed" in text
    assert f"| shadow | 3 | `{planted['shadow-s3']['id']}` |" in text


def test_one_seed_per_model_has_no_seeds_section(store_path, tmp_path):
    db, planted = store_path
    with Store(db) as store:
        runs = [planted[n]["id"] for n in ("shadow-s0", "periodic10-s0", "nocomm-s0")]
        report = build_report(store, runs, n_boot=N_BOOT, seed=SEED)
        files = write_report(report, tmp_path / "one.md")
        assert report.seeds is None
        assert "Across seeds" not in files[0].read_text() and "seeds" not in report_json(report, files)
        # the paper's runs are drawn when present, periodic k=10 is not one of them
        assert report.dynamics.reward_models == ["shadow", "no-comm"]
        alone = build_report(store, [planted["periodic10-s0"]["id"]], n_boot=N_BOOT, seed=SEED)
    assert alone.dynamics.reward_models == ["periodic"] and not alone.dynamics.reward_preferred
    assert alone.seeds is None


def test_cli_json_has_dynamics_seeds_and_figures(cli, store_path, tmp_path):
    db, planted = store_path
    out = tmp_path / "report.md"
    runs = ",".join(planted[n]["id"] for n in ("shadow-s0", "shadow-s1", "shadow-s2", "nocomm-s0"))
    result = cli("report", "--runs", runs, "--out", out, "--db", db, "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["figures"] == {"validation_curves": str(tmp_path / "report_files" / "validation_curves.png"),
                               "trajectories": None,
                               "cumulative_rewards": str(tmp_path / "report_files" / "cumulative_rewards.png")}
    assert [g["label"] for g in data["seeds"]["groups"]] == ["shadow", "no-comm"]
    assert data["seeds"]["groups"][0]["n_seeds"] == 3 and data["seeds"]["groups"][1]["ci"]["P_win"] is None
    assert [r["model"] for r in data["dynamics"]["runs"]] == ["shadow seed=0", "shadow seed=1", "shadow seed=2",
                                                             "no-comm"]
    assert data["dynamics"]["change_point_method"]["min_size"] == PHASE_MIN_POINTS
    assert "## Training dynamics" in out.read_text()


def test_runs_that_differ_in_seed_or_threads_only_are_one_configuration():
    """torch threads and parallel updates say how a run used the machine, not its recipe: the
    seed groups (and ablations) treat them as the seed; a recipe key still splits a group."""
    from peecctl.core.report.seeds import seed_groups

    base = {"training.seed": 0, "training.torch_threads": 0, "training.parallel_updates": True,
            "agents.pursuer.lr": 3e-4}
    configs = [base, {**base, "training.seed": 1, "training.torch_threads": 1},
               {**base, "training.seed": 2, "training.parallel_updates": False},
               {**base, "training.seed": 3, "agents.pursuer.lr": 1e-3}]
    runs = [{"id": f"r{i}", "method": "shadow", "seed": c["training.seed"]} for i, c in enumerate(configs)]
    params = {r["id"]: c for r, c in zip(runs, configs, strict=True)}
    assert seed_groups(runs, params) == [[0, 1, 2], [3]]
    runs[1]["method"] = "periodic"
    assert seed_groups(runs, params) == [[0, 2], [1], [3]]
