"""`peecctl panel`: learned players against the reference players of SPEC 4b, on the same held-out seeds.

Two tiny trained runs in one experiment (SHADOW seed 0, no-comm seed 1), as in the cross-play
tests; each test works on its own copy of that store.
"""

import json
import shutil

import numpy as np
import pandas as pd
import pytest
import torch

from peecctl.core.analysis.stats import fdr_bh
from peecctl.core.experiments.evaluation import evaluate, evaluation_seeds
from peecctl.core.experiments.panel import Cell, Panel, analyze_panel, panel_entrants
from peecctl.core.experiments.runs import StoredRun
from peecctl.core.foundation.config import PEECConfig, from_dict
from peecctl.core.foundation.serialization import unpack
from peecctl.core.report.panel_page import panel_json
from peecctl.core.store import Store
from peecctl.core.store.checkpoints import load_checkpoint
from tests.conftest import TINY_SET, invoke_cli

TINY = TINY_SET
EPISODES = 6
SEED = 20240601
KS = "0,40"
SAME = ["seed", "outcome", "length", "queries", "pursuer_payoff", "evader_payoff", "steering_cost_pursuer"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(folder, [shadow run id, no-comm run id]) of a store with two FINISHED tiny runs."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("trained")
    db = folder / "runs.db"
    ids = []
    for method, extra in (("shadow", []), ("no-comm", ["--seed", 1])):
        result = invoke_cli("--db", db, "train", method, *TINY, *extra, "--episodes", 4, "--experiment", "x", "--json")
        assert result.exit_code == 0, result.output
        ids.append(json.loads(result.stdout)["run"])
    torch.set_num_threads(before)
    return folder, ids


@pytest.fixture
def store_copy(trained, tmp_path):
    folder, ids = trained
    target = tmp_path / "store"
    shutil.copytree(folder, target)
    return target / "runs.db", ids


def panel(cli, db, *args):
    result = cli("--db", db, "panel", *args, "--episodes", EPISODES, "--ks", KS, "--json")
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_one_run_every_pursuer_against_every_evader_on_the_same_seeds(cli, store_copy):
    db, (run, _) = store_copy
    data = panel(cli, db, run)
    pursuers = [p["label"] for p in data["pursuers"]]
    evaders = [e["label"] for e in data["evaders"]]
    assert pursuers[1:] == ["scripted k=0", "scripted k=40", "oracle"] and data["pursuers"][0]["run"] == run
    assert evaders[1:] == ["flee", "random steering"] and data["evaders"][0]["learned"]
    assert len(data["cells"]) == 4 * 3
    store = Store(str(db))
    seeds = evaluation_seeds(SEED, EPISODES).tolist()
    for cell in data["cells"]:
        total = sum(cell[m]["value"] for m in ("P_win", "P_shot", "P_timeout"))
        assert total == pytest.approx(1.0) and cell["P_win"]["n"] == EPISODES
        if cell["run"] is not None:
            records = store.episodes(cell["run"], eval_set=cell["eval_set"])
            assert records["seed"].tolist() == seeds
            assert cell["P_win"]["value"] == pytest.approx((records["outcome"] == "capture").mean())
    sets = {(c["pursuer"], c["evader"]): c["eval_set"] for c in data["cells"]}
    label = pursuers[0]
    assert sets[(label, label)] == f"heldout-n{EPISODES}-s{SEED}"
    assert sets[(label, "flee")] == f"panel-n{EPISODES}-s{SEED}+evader=flee"
    assert sets[("scripted k=40", label)] == f"panel-n{EPISODES}-s{SEED}+pursuer=scripted-k40"
    assert sets[("oracle", "flee")] is None  # reference against reference: not stored
    # the scripted pursuer queries every 40 steps, whichever evader; the oracle never, and is never shot
    for cell in data["cells"]:
        if cell["pursuer"] == "oracle":
            assert cell["P_shot"]["value"] == 0 and cell["C_ratio"]["value"] == 0
    assert {v["player"] for v in data["verdicts"]} == {label}
    assert [v["role"] for v in data["verdicts"]] == ["pursuer", "evader"]


def test_the_learned_pair_is_peecctl_eval_exactly(cli, store_copy):
    db, (run, _) = store_copy
    panel(cli, db, run)
    store = Store(str(db))
    stored = store.episodes(run, eval_set=f"heldout-n{EPISODES}-s{SEED}")
    config = from_dict(store.run(run)["config"])
    _, records = evaluate(config, unpack(load_checkpoint(store, run)), episodes=EPISODES, eval_seed=SEED)
    pd.testing.assert_frame_equal(stored[SAME].reset_index(drop=True), records[SAME].reset_index(drop=True),
                                  check_dtype=False)
    result = cli("--db", db, "eval", run, "--episodes", EPISODES, "--json")
    assert result.exit_code == 0, result.output
    evaluated = json.loads(result.stdout)
    data = panel(cli, db, run)
    diagonal = next(c for c in data["cells"] if c["row"] == 0 and c["column"] == 0)
    for metric in ("P_win", "P_shot", "P_timeout", "C_ratio"):
        assert diagonal[metric]["value"] == evaluated[metric]["value"]


def test_stored_cells_are_reused_and_force_replays_them(cli, store_copy):
    db, (run, _) = store_copy
    first = panel(cli, db, run)
    assert all(c["evaluated"] for c in first["cells"])
    store = Store(str(db))
    sets = sorted(store.eval_sets(run)["eval_set"])
    assert len(sets) == 1 + 2 + 3  # own pair, two reference evaders, three reference pursuers
    again = panel(cli, db, run)
    assert [c["evaluated"] for c in again["cells"]] == [c["run"] is None for c in again["cells"]]
    assert again["matrices"] == first["matrices"]
    before = store.episodes(run, eval_set=f"panel-n{EPISODES}-s{SEED}+evader=flee")
    forced = panel(cli, db, run, "--force")
    assert all(c["evaluated"] for c in forced["cells"]) and forced["matrices"] == first["matrices"]
    after = store.episodes(run, eval_set=f"panel-n{EPISODES}-s{SEED}+evader=flee")
    assert sorted(store.eval_sets(run)["eval_set"]) == sets and len(after) == len(before) == EPISODES
    pd.testing.assert_frame_equal(before[SAME], after[SAME])


def test_an_experiment_panel_holds_both_runs_and_cross_play(cli, store_copy, tmp_path):
    db, (a, b) = store_copy
    data = panel(cli, db, "--experiment", "x", "--out", tmp_path / "panel.md")
    assert [p.get("run") for p in data["pursuers"][:2]] == [a, b]
    assert len(data["cells"]) == (2 + 3) * (2 + 2)
    cross = next(c for c in data["cells"] if c["row"] == 0 and c["column"] == 1)
    assert cross["eval_set"] == f"crossplay-n{EPISODES}-s{SEED}+evader={b}" and cross["run"] == a
    # no-comm never queries, against any evader
    for cell in data["cells"]:
        if cell["row"] == 1:
            assert cell["C_ratio"]["value"] == 0
    text = (tmp_path / "panel.md").read_text()
    assert "## P_win" in text and "## P_shot" in text and "## Verdicts" in text
    assert (tmp_path / "panel_files" / "panel.png").stat().st_size > 1000
    assert len(data["verdicts"]) == 4  # two learned pursuers, two learned evaders
    comparisons = pd.DataFrame(data["comparisons"])
    np.testing.assert_allclose(comparisons["p_fdr"], fdr_bh(comparisons["p_raw"]))
    assert (comparisons["beats"] == ((comparisons["p_fdr"] < 0.05) & comparisons["better"])).all()


@pytest.mark.parametrize("args, message", [
    (["--ks", "0,x"], "--ks"),
    (["--ks", "-5"], "--ks"),
    (["--ks", "10,10"], "named twice"),
    (["nosuchrun"], "nosuchrun"),
    (["--experiment", "nope"], "no experiment is named 'nope'"),
    ([], "say which runs"),
    (["RUN", "--checkpoint", "123"], "--checkpoint 123"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(cli, store_copy, args, message):
    db, (run, _) = store_copy
    args = [run if a == "RUN" else a for a in args]
    before = Store(str(db)).eval_sets(run)
    result = cli("--db", db, "panel", *args, "--episodes", EPISODES)
    assert result.exit_code == 2, result.output
    assert message in result.output and result.output.strip().startswith("Error:")
    assert len(result.output.strip().splitlines()) == 1
    pd.testing.assert_frame_equal(Store(str(db)).eval_sets(run), before)


def test_a_run_without_checkpoints_is_refused_before_anything_is_played(cli, store_copy):
    db, (run, _) = store_copy
    store = Store(str(db))
    config = from_dict(store.run(run)["config"])
    empty = store.create_run("shadow", config=config, experiment="x", name="untrained")
    store.end_run(empty, "FAILED", error="test")
    result = cli("--db", db, "panel", run, "untrained", "--episodes", EPISODES)
    assert result.exit_code == 2 and "no policy checkpoint" in result.output
    assert store.eval_sets(run).empty and store.eval_sets(empty).empty


# -- the verdicts, on planted outcomes ---------------------------------------------------------


def _records(wins: int, n: int = 400) -> pd.DataFrame:
    outcome = ["capture"] * wins + ["timeout"] * (n - wins)
    return pd.DataFrame({"seed": np.arange(n), "outcome": outcome, "length": 100, "queries": 0})


def test_the_verdict_names_the_strongest_reference_beaten_and_the_first_not_beaten():
    config = PEECConfig()
    run = StoredRun("r1", "learned", "learned", "shadow", config, 100)
    pursuers, evaders = panel_entrants([run], ks=(0, 10, 40))
    # P_win per pursuer (rows: learned, k=0, k=10, k=40, oracle) against every evader (learned, flee, random)
    wins = {0: 200, 1: 40, 2: 120, 3: 330, 4: 390}
    # against the learned evader the reference pursuers concede more than the flee/random evaders do
    conceded = {1: 60, 2: 150, 3: 360, 4: 400}
    cells = []
    for i in range(len(pursuers)):
        for j in range(len(evaders)):
            w = conceded.get(i, wins[i]) if j == 0 and i > 0 else wins[i]
            cells.append(Cell(i, j, None, None, _records(w), True))
    result = analyze_panel(Panel(pursuers, evaders, 400, 0, "latest", np.arange(400), cells))
    pursuer, evader = result.verdicts
    assert pursuer.role == "pursuer" and pursuer.beats["reference"] == "scripted k=10"
    assert pursuer.not_beaten["reference"] == "scripted k=40"
    assert pursuer.references == ["scripted k=0", "scripted k=10", "scripted k=40"]  # the oracle is not a rival
    assert "beats scripted k=10" in pursuer.sentence() and "not scripted k=40" in pursuer.sentence()
    # the learned evader concedes more than flee and random steering to every scripted pursuer
    assert evader.role == "evader" and evader.beats is None and evader.not_beaten is not None
    assert "beats no reference evader" in evader.sentence()
    by_opponent = {(v.role, v.opponent): v for v in result.by_opponent}
    assert by_opponent[("pursuer", "flee")].beats["reference"] == "scripted k=10"
    assert set(result.comparisons["opponent"]) >= {"all", "flee", "random steering", "learned"}
    # what a report reads stays once the records are let go (a reproduction holds 90 panels)
    shown = panel_json(result)
    result.panel.release_records()
    assert all(len(c.records) == 0 for c in result.panel.cells) and len(result.panel.cells) == len(cells)
    assert panel_json(result) == shown


def test_the_report_shows_the_stored_panel_and_says_how_to_make_one(cli, store_copy, tmp_path):
    db, (run, other) = store_copy
    for r in (run, other):
        assert cli("--db", db, "eval", r, "--episodes", EPISODES).exit_code == 0
    result = cli("--db", db, "report", "--runs", f"{run},{other}", "--out", tmp_path / "before.md", "--json")
    assert result.exit_code == 0, result.output
    before = json.loads(result.stdout)["panel"]
    assert before["runs"] == {} and len(before["missing"]) == 2 and before["hint"].startswith(f"peecctl panel {run}")
    data = panel(cli, db, run)
    out = tmp_path / "report.md"
    result = cli("--db", db, "report", "--runs", f"{run},{other}", "--out", out, "--json")
    assert result.exit_code == 0, result.output
    after = json.loads(result.stdout)["panel"]
    (label,) = after["runs"]
    assert [v["sentence"] for v in after["runs"][label]["verdicts"]] == [v["sentence"] for v in data["verdicts"]]
    assert after["runs"][label]["matrices"]["P_win"] == data["matrices"]["P_win"]
    assert len(after["missing"]) == 1 and after["hint"] == f"peecctl panel {other} --db {db}"
    text = out.read_text()
    assert "## Against reference players" in text and "Learned pursuers, P_win" in text
    assert data["verdicts"][0]["sentence"] in text and f"`peecctl panel {other}" in text


def test_the_report_scores_every_pursuer_against_the_common_pool_of_evaders(cli, store_copy, tmp_path):
    db, (a, b) = store_copy
    for r in (a, b):
        assert cli("--db", db, "eval", r, "--episodes", EPISODES).exit_code == 0
    result = cli("--db", db, "report", "--runs", f"{a},{b}", "--out", tmp_path / "before.md", "--json")
    before = json.loads(result.stdout)["pool"]
    assert before["rows"] == [] and len(before["missing"]) == 2 and before["hint"] == f"peecctl panel {a} {b} --db {db}"
    assert "`peecctl panel " in (tmp_path / "before.md").read_text()
    data = panel(cli, db, "--experiment", "x")
    out = tmp_path / "report.md"
    result = cli("--db", db, "report", "--runs", f"{a},{b}", "--out", out, "--json")
    pool = json.loads(result.stdout)["pool"]
    assert pool["missing"] == [] and len(pool["evaders"]) == 4  # both learned evaders, flee, random steering
    wins = np.array(data["matrices"]["P_win"]["value"])
    for i, row in enumerate(pool["rows"]):  # the panel's learned pursuers come first, in run order
        assert row["own"] == pytest.approx(wins[i][i])
        assert row["pool"] == pytest.approx(wins[i][:4].mean())  # every evader plays the same episodes
    text = out.read_text()
    assert "## Table 1 against a common pool of evaders" in text and "Kendall's tau —" in text


def test_reference_cells_play_each_pair_once_per_game_rewards_and_seeds(monkeypatch):
    from peecctl.core.experiments import panel as panel_module

    real, calls = panel_module.play_with_reference, []

    def counted(config, state, pursuer, evader, **kwargs):
        calls.append((pursuer, evader))
        return real(config, state, pursuer, evader, **kwargs)

    monkeypatch.setattr(panel_module, "play_with_reference", counted)
    config, seeds = PEECConfig(), evaluation_seeds(SEED, 3)
    cells = panel_module.ReferenceCells()
    first = cells.records(config, "scripted-k40", "flee", seeds)
    assert cells.records(from_dict({}), "scripted-k40", "flee", seeds) is first  # an equal config: reused
    assert len(calls) == 1
    pd.testing.assert_frame_equal(first, real(config, None, "scripted-k40", "flee", seeds=seeds))
    cells.records(config, "scripted-k0", "flee", seeds)
    cells.records(config, "scripted-k40", "flee", evaluation_seeds(SEED + 1, 3))
    cells.records(from_dict({"rewards": {"shot": 7.0}}), "scripted-k40", "flee", seeds)
    assert len(calls) == 4
