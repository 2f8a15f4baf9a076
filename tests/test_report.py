"""``peecctl report`` and peecctl.core.report against a real SQLite store of planted episodes.

The store holds four runs of experiment "table1" (shadow, periodic k=40, periodic k=20,
no-comm) whose outcomes are planted counts and whose other per-episode fields are drawn from
seeded generators; every expected table cell is recomputed here from those arrays, without
peecctl's metrics or stats code.
"""

from __future__ import annotations

import json
import math
import re

import matplotlib.image
import numpy as np
import pandas as pd
import pytest
import scipy.stats

from peecctl.core.analysis.metrics import compute_metrics
from peecctl.core.analysis.stats import compare_models
from peecctl.core.foundation.config import PEECConfig
from peecctl.core.report import (
    Trajectory,
    build_report,
    choose_eval_set,
    eval_set_summary,
    example_episodes,
    model_labels,
    plot_trajectories,
    select_runs,
    write_report,
)
from peecctl.core.simulation.game import OUTCOME_NAMES, PEECGame
from peecctl.core.simulation.mediator import Mediator
from peecctl.core.simulation.rollout import ScriptedPlayer, play_episodes, step_players
from peecctl.core.simulation.scripted import ScriptedEvader, ScriptedPursuer
from peecctl.core.store import Store

N = 200
WIDTH = 1000.0
EVAL_SET = "heldout-200-s20240601"
# label -> (method, periodic k or None, planted counts of capture, shot, timeout)
PLANTED = {
    "shadow": ("shadow", None, (124, 70, 6)),
    "periodic k=40": ("periodic", 40, (115, 83, 2)),
    "periodic k=20": ("periodic", 20, (96, 104, 0)),
    "no-comm": ("no-comm", None, (36, 0, 164)),
}
GROUP_ROW = ("|  | End-State Outcomes |  |  | Communication Strategy |  |  |  | Behavioral Efficiency |  |  |")
METRICS_ROW = ("| **Model** | **P_win** | **P_shot** | **P_timeout** | **C_ratio** | **C_gap** | **D_comm** "
               "| **BIAC** | **T_len** | **S_P** | **S_E** |")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def planted_episodes(index: int, method: str, k: int | None, counts: tuple[int, int, int], n: int = N) -> pd.DataFrame:
    """Episode records with exactly ``counts`` outcomes; other fields from a generator seeded by ``index``."""
    rng = np.random.default_rng(1000 + index)
    outcomes = np.array(["capture"] * counts[0] + ["shot"] * counts[1] + ["timeout"] * counts[2])
    assert len(outcomes) == n
    rng.shuffle(outcomes)
    rows = []
    for i, outcome in enumerate(outcomes):
        length = int(rng.integers(30, 400))
        if method == "no-comm":
            steps: list[int] = []
        elif method == "periodic":
            steps = list(range(k, length, k))
        else:
            steps = sorted(rng.choice(length, size=int(rng.integers(1, 12)), replace=False).tolist())
        rows.append({
            "episode_index": i, "seed": 5000 + i, "outcome": str(outcome), "length": length,
            "queries": len(steps), "query_steps": steps,
            "query_distances": rng.uniform(40.0, 420.0, size=len(steps)).round(3).tolist(),
            "pursuer_payoff": float(rng.normal(300.0 if method == "shadow" else 200.0, 150.0)),
            "evader_payoff": float(rng.normal(-100.0, 50.0)),
            "steering_cost_pursuer": float(rng.uniform(0.10, 0.30)),
            "steering_cost_evader": float(rng.uniform(0.15, 0.35 if method == "shadow" else 0.25)),
        })
    return pd.DataFrame(rows)


def curve_rows(index: int) -> list[dict]:
    rows = []
    for e in range(0, 2001, 250):
        win = 0.1 + 0.2 * index / 3 + 0.3 * e / 2000
        shot = 0.6 * (1 - e / 2000) * (1 - index / 4)
        values = {"P_win": win, "P_shot": shot, "P_timeout": 1 - win - shot, "C_ratio": 0.2 - 0.05 * e / 2000,
                  "C_gap": 5 + 20 * e / 2000}
        rows += [{"key": f"validation/{k}", "step": e * 10, "episode": e, "value": v} for k, v in values.items()]
    rows.append({"key": "train/critic_loss", "step": 5, "episode": 1, "value": 3.0})
    return rows


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    """The store file, the run ids by label, and each run's planted records of EVAL_SET."""
    db = tmp_path_factory.mktemp("store") / "runs.db"
    store = Store(db)
    ids, frames = {}, {}
    for index, (label, (method, k, counts)) in enumerate(PLANTED.items()):
        config = {"game": {"width": WIDTH, "height": 800.0}, "training": {"seed": 0}}
        if k is not None:
            config["pursuer"] = {"k": k}
        run_id = store.create_run(method, config=config, experiment="table1", name=f"{method}-{index}")
        frames[label] = planted_episodes(index, method, k, counts)
        store.add_episodes(run_id, EVAL_SET, frames[label])
        store.log_metrics(run_id, curve_rows(index))
        store.end_run(run_id, "FINISHED")
        ids[label] = run_id
    # A smaller validation-style set for shadow: the report must pick the larger held-out set.
    store.add_episodes(ids["shadow"], "validation-50", planted_episodes(9, "shadow", None, (25, 20, 5), n=50))
    ids["untested"] = store.create_run("random", experiment="pending", name="random-untested")
    store.close()
    return db, ids, frames


# -- what the table must say, recomputed from the planted arrays ------------------------------------


def fmt(x: float) -> str:
    """Four significant digits, at most three decimals (the paper's style)."""
    digits = 3 if x == 0 else min(3, max(0, 3 - math.floor(math.log10(abs(x)))))
    return f"{x:.{digits}f}"


def fmt_p(p: float) -> str:
    if p >= 0.001:
        return f"{p:.3f}"
    mantissa, exponent = f"{p:.2e}".split("e")
    return f"{mantissa} × 10^{int(exponent)}"


def series(frame: pd.DataFrame) -> dict[str, np.ndarray]:
    """Per-episode values of every per-episode metric (NaN-free, over the episodes that enter)."""
    steps = frame["query_steps"].tolist()
    dists = frame["query_distances"].tolist()
    return {
        "P_win": (frame["outcome"] == "capture").to_numpy(float),
        "P_shot": (frame["outcome"] == "shot").to_numpy(float),
        "P_timeout": (frame["outcome"] == "timeout").to_numpy(float),
        "C_ratio": (frame["queries"] / frame["length"]).to_numpy(float),
        "C_gap": np.array([np.mean(np.diff(s)) for s in steps if len(s) >= 2]),
        "D_comm": np.array([d[-1] / WIDTH for d in dists if len(d)]),
        "T_len": frame["length"].to_numpy(float),
        "S_P": frame["steering_cost_pursuer"].to_numpy(float),
        "S_E": frame["steering_cost_evader"].to_numpy(float),
    }


def expected_cells(label: str, frame: pd.DataFrame) -> list[str]:
    capture, shot, timeout = PLANTED[label][2]
    cells = []
    for count in (capture, shot, timeout):
        p = count / N
        cells.append(f"{fmt(p)} ± {fmt(1.96 * math.sqrt(p * (1 - p) / N))}")
    values = series(frame)
    for name in ("C_ratio", "C_gap", "D_comm"):
        v = values[name]
        cells.append(f"{fmt(v.mean())} ± {fmt(1.96 * v.std() / math.sqrt(len(v)))}" if len(v) else "—")
    payoff, queries = frame["pursuer_payoff"].to_numpy(), frame["queries"].to_numpy(float)
    if queries.mean() > 0:
        biac = payoff.mean() / queries.mean()
        z = (payoff - biac * queries) / queries.mean()
        cells.append(f"{fmt(biac)} ± {fmt(1.96 * np.sqrt(np.mean(z ** 2)) / math.sqrt(N))}")
    else:
        cells.append("—")
    for name in ("T_len", "S_P", "S_E"):
        v = values[name]
        cells.append(f"{fmt(v.mean())} ± {fmt(1.96 * v.std() / math.sqrt(len(v)))}")
    return cells


def expected_significance(frames: dict[str, pd.DataFrame]) -> dict[tuple[str, str], tuple[float, float]]:
    """(model, metric) -> (Benjamini-Hochberg p, U / (n_ref n_model)) of shadow against each model."""
    ref = series(frames["shadow"])
    raw = {}
    for label, frame in frames.items():
        if label == "shadow":
            continue
        other = series(frame)
        for name, x in ref.items():
            y = other[name]
            if len(y) == 0:
                continue  # undefined for the model: not tested
            result = scipy.stats.mannwhitneyu(x, y, alternative="two-sided")
            raw[(label, name)] = (float(result.pvalue), float(result.statistic) / (len(x) * len(y)))
    keys = sorted(raw, key=lambda key: raw[key][0])
    m = len(keys)
    adjusted, running = {}, 1.0
    for rank in range(m, 0, -1):  # step-up: p_(i) * m / i, made monotone from the largest down
        key = keys[rank - 1]
        running = min(running, raw[key][0] * m / rank)
        adjusted[key] = (running, raw[key][1])
    return adjusted


def table_lines(markdown: str, heading: str) -> list[str]:
    block = markdown.split(f"## {heading}")[1].split("\n## ")[0]
    return [line for line in block.splitlines() if line.startswith("|")]


@pytest.fixture(scope="module")
def written(planted, tmp_path_factory):
    """The report of experiment table1 written with synthetic trajectories; what the source got asked."""
    db, ids, frames = planted
    out = tmp_path_factory.mktemp("out") / "table1.md"
    calls = []

    def replay(run_id: str, episodes: pd.DataFrame) -> list[Trajectory]:
        calls.append((run_id, episodes))
        pairs = zip(episodes["seed"], episodes["outcome"], strict=True)
        return [synthetic_trajectory(int(seed), outcome) for seed, outcome in pairs]

    with Store(db) as store:
        report = build_report(store, select_runs(store, experiment="table1"))
        files = write_report(report, out, trajectories=replay)
    return report, files, calls


def synthetic_trajectory(seed: int, outcome: str, steps: int = 120) -> Trajectory:
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, steps)[:, None]
    evader = np.hstack([600 + 250 * np.cos(3 * t), 400 + 250 * np.sin(3 * t)]) + rng.normal(0, 2, (steps, 2))
    pursuer = np.array([100.0, 100.0]) * (1 - t) + evader * t
    return Trajectory(pursuer, evader, query_steps=list(range(10, steps, 30)), outcome=outcome, seed=seed)


# -- the tables ----------------------------------------------------------------------------------------


def test_table1_cells_match_the_planted_episodes(written, planted):
    report, files, _ = written
    _, ids, frames = planted
    markdown = files[0].read_text()
    lines = table_lines(markdown, "Table 1")
    assert lines[0] == GROUP_ROW and lines[2] == METRICS_ROW
    expected = [f"| {'**shadow**' if label == 'shadow' else label} | " + " | ".join(expected_cells(label, frames[label])) + " |"
                for label in PLANTED]
    assert lines[3:] == expected
    assert "| **shadow** | 0.620 ± 0.067 | 0.350 ± 0.066 | 0.030 ± 0.024 |" in lines[3]
    # no-comm never queries: C_gap, D_comm, BIAC undefined ("—"), C_ratio and P_shot a defined 0.
    assert lines[6].startswith("| no-comm | 0.180 ± 0.053 | 0.000 ± 0.000 | 0.820 ± 0.053 | 0.000 ± 0.000 | — | — | — |")
    assert "Mean ± 95% CI half-width (1.96 × standard error)" in markdown
    assert "- no-comm, C_gap: no episode with N_Q >= 2" in markdown


def test_significance_table_marks_fdr_p_below_005(written, planted):
    _, files, _ = written
    _, _, frames = planted
    lines = table_lines(files[0].read_text(), "Significance against shadow")
    assert lines[2] == METRICS_ROW.replace(" **BIAC** |", "")
    expected = expected_significance(frames)
    names = ["P_win", "P_shot", "P_timeout", "C_ratio", "C_gap", "D_comm", "T_len", "S_P", "S_E"]
    rows = []
    for label in ("periodic k=40", "periodic k=20", "no-comm"):
        cells = []
        for name in names:
            if (label, name) not in expected:
                cells.append("—")
                continue
            p, prob = expected[(label, name)]
            cells.append((f"**{fmt_p(p)}**" if p < 0.05 else fmt_p(p)) + f" ({prob:.2f})")
        rows.append(f"| {label} | " + " | ".join(cells) + " |")
    assert lines[3:] == rows
    marks = [p < 0.05 for p, _ in expected.values()]
    assert any(marks) and not all(marks), "the planted data must give both kinds of cell"
    assert len(expected) == 25  # 3 models x 9 metrics, less no-comm's untested C_gap and D_comm


def test_summary_sentences_state_the_claims(written, planted):
    report, files, _ = written
    _, _, frames = planted
    markdown = files[0].read_text()
    p = expected_significance(frames)[("no-comm", "P_win")][0]
    relative = (0.62 - 0.18) / 0.62 * 100
    assert f"- shadow's P_win is {relative:.1f}% above no-comm (FDR p = {fmt_p(p)})." in markdown
    assert "- shadow has the highest P_win of the 4 models (0.620 ± 0.067); next is periodic k=40" in markdown
    # 0.620 vs 0.575 over 200 episodes is not significant: the sentence says so.
    p40 = expected_significance(frames)[("periodic k=40", "P_win")][0]
    assert p40 >= 0.05
    assert f"shadow's P_win is 7.3% above periodic k=40 (FDR p = {fmt_p(p40)}); not significant at FDR 0.05." in markdown
    significant = [s for s in report.sentences if s.significant]
    assert significant and all("FDR p = " in s.text for s in significant)


def test_models_section_names_run_and_eval_set(written, planted):
    report, files, _ = written
    _, ids, _ = planted
    markdown = files[0].read_text()
    assert f"| **shadow** (reference) | `{ids['shadow']}` | shadow-0 | shadow | FINISHED | `{EVAL_SET}` | 200 |" in markdown
    assert [m.eval_set for m in report.models] == [EVAL_SET] * 4  # not shadow's 50-episode set
    assert report.eval_set == EVAL_SET and report.notes == []


# -- figures --------------------------------------------------------------------------------------------


def test_figures_are_pngs_linked_relatively(written):
    _, files, _ = written
    markdown_path, *figures = files
    assert [f.name for f in figures] == ["validation_curves.png", "trajectories.png"]
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", markdown_path.read_text())
    assert links == ["table1_files/validation_curves.png", "table1_files/trajectories.png"]
    for link, figure in zip(links, figures, strict=True):
        assert (markdown_path.parent / link).resolve() == figure.resolve()
        assert figure.read_bytes()[:8] == PNG_SIGNATURE
        image = matplotlib.image.imread(figure)
        height, width, channels = image.shape
        assert height >= 300 and width >= 500 and channels in (3, 4)
        assert image[..., :3].std() > 0.05  # something is drawn on it


def test_trajectory_source_gets_the_reference_and_one_episode_per_outcome(written, planted):
    _, _, calls = written
    _, ids, frames = planted
    assert len(calls) == 1
    run_id, episodes = calls[0]
    assert run_id == ids["shadow"]
    assert episodes["outcome"].tolist()[:3] == ["capture", "shot", "timeout"] and len(episodes) == 4
    shadow = frames["shadow"]
    firsts = [int(shadow.loc[shadow["outcome"] == o, "episode_index"].iloc[0]) for o in ("capture", "shot", "timeout")]
    assert episodes["episode_index"].tolist()[:3] == firsts
    assert example_episodes(shadow.iloc[::-1], limit=2)["episode_index"].tolist() == firsts[:2]


def test_plot_trajectories_alone_and_bad_trajectories(tmp_path):
    path = plot_trajectories([synthetic_trajectory(1, "shot", steps=40)], tmp_path / "one.png", 1000, 800)
    assert path.read_bytes()[:8] == PNG_SIGNATURE and matplotlib.image.imread(path).shape[0] > 300
    with pytest.raises(Exception, match="query_steps must be row indices"):
        Trajectory(np.zeros((5, 2)), np.ones((5, 2)), query_steps=[5], outcome="capture")
    with pytest.raises(Exception, match="outcome"):
        Trajectory(np.zeros((5, 2)), np.ones((5, 2)), query_steps=[], outcome="won")
    assert np.allclose(Trajectory(np.zeros((3, 2)), np.full((3, 2), 3.0), [], "timeout").distance, math.sqrt(18))


def scripted_trajectory(seed: int, query_every: int = 25) -> Trajectory:
    """One real game episode of the scripted players, recorded step by step."""
    config = PEECConfig()
    game = PEECGame(1, config.game, config.rewards)
    game.reset(np.array([seed]))
    mediator = Mediator(game)
    mediator.reset()
    pursuer = ScriptedPlayer(ScriptedPursuer(query_every, config.game))
    evader = ScriptedPlayer(ScriptedEvader())
    obs_p, obs_e = mediator.observations()
    pursuer_xy, evader_xy, queries = [game.pursuer_xy[0].copy()], [game.evader_xy[0].copy()], []
    while not game.done.all():
        step = step_players(game, mediator, pursuer, evader, obs_p, obs_e, True)
        pursuer_xy.append(game.pursuer_xy[0].copy())
        evader_xy.append(game.evader_xy[0].copy())
        if step.info.query[0]:
            queries.append(len(pursuer_xy) - 1)  # the query reveals the state after the move
        obs_p, obs_e = step.next_obs_pursuer, step.next_obs_evader
    return Trajectory(np.array(pursuer_xy), np.array(evader_xy), queries, OUTCOME_NAMES[int(game.outcome[0])],
                      seed=seed)


def test_trajectories_of_real_game_episodes(tmp_path):
    seeds = [11, 12, 13]
    trajectories = [scripted_trajectory(seed) for seed in seeds]
    records = play_episodes(PEECConfig(), seeds, ScriptedPlayer(ScriptedPursuer(25)), ScriptedPlayer(ScriptedEvader()))
    for traj, record in zip(trajectories, records.to_dict("records"), strict=True):
        assert traj.outcome == record["outcome"] and len(traj.pursuer_xy) == record["length"] + 1
        assert [s - 1 for s in traj.query_steps] == record["query_steps"]
        assert np.allclose(traj.distance[np.asarray(traj.query_steps)], record["query_distances"])
    path = plot_trajectories(trajectories, tmp_path / "game.png", 1000, 1000, title="scripted")
    assert path.read_bytes()[:8] == PNG_SIGNATURE and matplotlib.image.imread(path).shape[:2] == (1200, 1200)


def test_without_trajectories_the_report_says_so(planted, tmp_path):
    db, ids, _ = planted
    with Store(db) as store:
        report = build_report(store, [ids["shadow"], ids["no-comm"]])
        stale = tmp_path / "r_files"
        stale.mkdir()
        (stale / "trajectories.png").write_bytes(b"old")
        files = write_report(report, tmp_path / "r.md")
    assert [f.name for f in files] == ["r.md", "validation_curves.png"]
    assert not (stale / "trajectories.png").exists()
    assert "_Skipped: no trajectory source was given" in files[0].read_text()


# -- labels, eval sets, reference -------------------------------------------------------------------------


def test_labels_name_what_tells_runs_of_one_method_apart():
    runs = [{"id": "aaaaaa1", "name": "periodic-a", "method": "periodic"},
            {"id": "bbbbbb2", "name": "b", "method": "periodic"},
            {"id": "cccccc3", "name": "s", "method": "shadow"}]
    params = {"aaaaaa1": {"x.k": 40, "training.seed": 0}, "bbbbbb2": {"x.k": 5.0, "training.seed": 0},
              "cccccc3": {"x.k": 1}}
    assert model_labels(runs, params) == ["periodic k=40", "periodic k=5", "shadow"]
    params["bbbbbb2"].update({"training.seed": 1, "game.r": [25.0, 100.0]})
    assert model_labels(runs, params) == ["periodic-a", "periodic b", "shadow"]  # 3 keys differ: the names
    same = [{"id": "dddddd1", "name": "s", "method": "shadow"}, {"id": "eeeeee2", "name": "s", "method": "shadow"}]
    assert model_labels(same, {}) == ["shadow s [dddddd]", "shadow s [eeeeee]"]


def test_eval_set_with_most_episodes_ties_go_to_the_latest_written(tmp_path):
    store = Store(tmp_path / "ties.db")
    run_id = store.create_run("random", experiment="ties")
    frame = planted_episodes(3, "random", None, (50, 50, 0), n=100)
    store.add_episodes(run_id, "b-100", frame)
    store.add_episodes(run_id, "a-100", frame)
    store.add_episodes(run_id, "c-20", frame.iloc[:20])
    assert choose_eval_set(eval_set_summary(store, run_id)) == "a-100"
    store.add_episodes(run_id, "b-100", frame)  # rewritten: now the latest
    assert choose_eval_set(eval_set_summary(store, run_id)) == "b-100"
    assert [m.eval_set for m in build_report(store, [run_id]).models] == ["b-100"]


def test_different_eval_sets_are_noted(planted, tmp_path):
    db, ids, _ = planted
    with Store(db) as store:
        store.add_episodes(ids["untested"], "heldout-300", planted_episodes(7, "random", None, (100, 100, 100), n=300))
        try:
            report = build_report(store, [ids["shadow"], ids["untested"]])
        finally:
            store.add_episodes(ids["untested"], "heldout-300", [])  # leave it without episodes again
    assert [m.eval_set for m in report.models] == [EVAL_SET, "heldout-300"] and report.eval_set is None
    assert any("different evaluation sets" in n and "share no evaluation set" in n for n in report.notes)
    assert any("No validation curve is stored for random" in n for n in report.notes)


# -- the command -----------------------------------------------------------------------------------------


def test_cli_json_matches_compute_metrics(cli, planted, tmp_path):
    db, ids, frames = planted
    out = tmp_path / "report.md"
    result = cli("report", "--experiment", "table1", "--out", out, "--db", db, "--json")
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["reference"] == "shadow" and data["reference_run"] == ids["shadow"] and data["eval_set"] == EVAL_SET
    assert [m["label"] for m in data["models"]] == list(PLANTED)
    with Store(db) as store:
        stored = {label: store.episodes(ids[label], eval_set=EVAL_SET) for label in PLANTED}
    for model in data["models"]:
        expected = {name: mv.as_dict() for name, mv in compute_metrics(stored[model["label"]], WIDTH).items()}
        assert model["metrics"] == expected
        assert model["episodes"] == N and model["eval_set"] == EVAL_SET
    table = compare_models(stored, "shadow", width=WIDTH)
    assert [r["p_fdr"] for r in data["comparisons"]] == [None if math.isnan(p) else p for p in table["p_fdr"]]
    assert [r["significant"] for r in data["comparisons"]] == table["significant"].tolist()
    assert data["fdr_tests"] == 25
    assert data["markdown"] == str(out) and out.exists()
    assert data["figures"] == {"validation_curves": str(tmp_path / "report_files" / "validation_curves.png"),
                               "trajectories": None}
    assert any(s["model"] == "no-comm" and s["metric"] == "P_win" and s["significant"] for s in data["sentences"])
    assert "wrote" in result.stderr


def test_cli_table_and_reference_choices(cli, planted, tmp_path):
    db, ids, _ = planted
    out = tmp_path / "r.md"
    result = cli("report", "--runs", f"{ids['no-comm']},periodic-1", "--reference", "no-comm", "--out", out, "--db", db)
    assert result.exit_code == 0, result.output
    assert "no-comm (ref)" in result.stdout and "0.180 ± 0.053" in result.stdout
    assert "## Significance against no-comm" in out.read_text()
    result = cli("report", "--experiment", "table1", "--reference", "periodic k=20", "--out", out, "--db", db, "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["reference_run"] == ids["periodic k=20"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((), "say which runs to report: --experiment NAME or --runs R1,R2,..."),
        (("--experiment", "table1", "--runs", "x"), "give --experiment or --runs, not both"),
        (("--experiment", "nope"), "no experiment is named 'nope'; known: pending, table1"),
        (("--experiment", "table1", "--eval-set", "heldout-9"), "unknown --eval-set 'heldout-9': the selected runs have"),
        (("--experiment", "table1", "--eval-set", "validation-50"), "has no episodes in evaluation set 'validation-50'"),
        (("--experiment", "pending"), "has no evaluation episodes; evaluate it first: `peecctl eval"),
        (("--runs", "shadow-0,zzzz"), "no run matches 'zzzz'"),
        (("--runs", "shadow-0,,x"), "give run ids, prefixes or names separated by commas"),
        (("--experiment", "table1", "--reference", "periodic"), "2 selected runs have that method"),
        (("--experiment", "table1", "--reference", "random-untested"), "not among the selected runs"),
        (("--experiment", "table1", "--out", "missing-dir/r.md"), "folder missing-dir does not exist"),
        (("--experiment", "reproduce-quick,table1"), "several experiments must be distinct reproductions"),
        (("--experiment", "reproduce-quick,reproduce-quick"), "several experiments must be distinct reproductions"),
        (("--experiment", "reproduce-nope"), "reproduce-nope"),
    ],
)
def test_cli_errors_are_one_line_exit_2(cli, planted, tmp_path, monkeypatch, args, message):
    db, ids, _ = planted
    monkeypatch.chdir(tmp_path)
    if "--out" not in args:
        args = (*args, "--out", tmp_path / "r.md")
    result = cli("report", *args, "--db", db)
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and message in lines[0], lines
    assert not (tmp_path / "r.md").exists()
    if "pending" in args:
        assert ids["untested"] in lines[0]


def test_cli_out_that_is_a_folder(cli, planted, tmp_path):
    db, _, _ = planted
    result = cli("report", "--experiment", "table1", "--out", tmp_path, "--db", db)
    assert result.exit_code == 2 and "is a folder" in result.stderr


def test_the_default_evaluation_set_is_the_plain_held_out_one():
    import pandas as pd

    from peecctl.core.report import choose_eval_set

    sets = pd.DataFrame({
        "eval_set": ["heldout-n500-s20240601", "heldout-n500-s20240601+game.shooting_radius=25",
                     "crossplay-n500-s20240601+evader=abc", "heldout-n500-s20240601+evaluation.query=sampled",
                     "heldout-n500-s20240601+checkpoint=250"],
        "episodes": [500, 500, 500, 500, 500],
        "written": pd.to_datetime(["2026-01-01", "2026-01-02", "2026-01-03", "2026-01-04", "2026-01-05"]),
    })
    assert choose_eval_set(sets) == "heldout-n500-s20240601"
    assert choose_eval_set(sets.iloc[1:]) == "heldout-n500-s20240601+checkpoint=250"  # none plain: most recent
    small = pd.DataFrame({"eval_set": ["heldout-n24-s1", "heldout-n500-s1+evaluation.amp=off"], "episodes": [24, 500],
                          "written": pd.to_datetime(["2026-01-02", "2026-01-01"])})
    assert choose_eval_set(small) == "heldout-n500-s1+evaluation.amp=off"
