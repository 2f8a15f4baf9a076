"""`peecctl crossplay`: every pursuer against every trained evader, on the same held-out seeds.

Two tiny trained runs in one experiment: a SHADOW run (seed 0) and a no-comm run (seed 1) whose
evader has other network sizes (hidden_dim 12, the SHADOW run's is 16), so loading an evader
into the wrong run's config would fail. Each test works on its own copy of that store.
"""

import copy
import json
import shutil

import numpy as np
import pandas as pd
import pytest
import torch

from peecctl.core.experiments.evaluation import evaluation_seeds
from peecctl.core.foundation.config import from_dict
from peecctl.core.store import Store
from tests.conftest import TINY_SET, invoke_cli

TINY = TINY_SET
EPISODES = 6
SEED = 20240601
SAME = ["seed", "outcome", "length", "queries", "pursuer_payoff", "evader_payoff", "speed_ratio", "shooting_radius"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(folder, [shadow run id, no-comm run id]) of a store with two FINISHED tiny runs."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("trained")
    db = folder / "runs.db"
    ids = []
    for method, extra in (("shadow", []), ("no-comm", ["--seed", 1, "--set", "agents.evader.hidden_dim=12"])):
        result = invoke_cli("--db", db, "train", method, *TINY, *extra, "--episodes", 4, "--experiment", "x", "--json")
        assert result.exit_code == 0, result.output
        ids.append(json.loads(result.stdout)["run"])
    torch.set_num_threads(before)
    return folder, ids


@pytest.fixture
def store_copy(trained, tmp_path):
    """A fresh copy of the trained store (database and checkpoints): (db path, run ids)."""
    folder, ids = trained
    target = tmp_path / "store"
    shutil.copytree(folder, target)
    return target / "runs.db", ids


def crossplay(cli, db, *args):
    result = cli("--db", db, "crossplay", "--experiment", "x", "--episodes", EPISODES, *args, "--json")
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_diagonal_is_peecctl_eval_on_the_same_episodes(cli, trained, tmp_path, store_copy):
    db, ids = store_copy
    data = crossplay(cli, db)
    assert data["pursuers"] == ids and data["evaders"] == ids
    assert data["seeds"] == evaluation_seeds(SEED, EPISODES).tolist()
    crossed = {run: Store(str(db)).episodes(run, eval_set=f"heldout-n{EPISODES}-s{SEED}") for run in ids}

    # peecctl eval on an untouched copy of the store: the same seeds, the same outcomes
    other = tmp_path / "eval"
    shutil.copytree(trained[0], other)
    result = cli("--db", other / "runs.db", "eval", "--experiment", "x", "--episodes", EPISODES, "--json")
    assert result.exit_code == 0, result.output
    evaluated = {s["run"]: s for s in json.loads(result.stdout)}
    for i, run in enumerate(ids):
        assert evaluated[run]["eval_set"] == f"heldout-n{EPISODES}-s{SEED}"
        records = Store(str(other / "runs.db")).episodes(run, eval_set=evaluated[run]["eval_set"])
        pd.testing.assert_frame_equal(crossed[run][SAME], records[SAME])
        for metric in ("P_win", "P_shot", "P_timeout"):
            assert data["matrices"][metric]["value"][i][i] == pytest.approx(evaluated[run][metric]["value"], abs=0)
            assert data["matrices"][metric]["n"][i][i] == EPISODES


def test_every_pair_plays_the_same_seeds_and_the_matrices_add_up(cli, store_copy):
    db, ids = store_copy
    data = crossplay(cli, db)
    store = Store(str(db))
    seeds = evaluation_seeds(SEED, EPISODES).tolist()
    assert len(data["pairs"]) == 4
    for pair in data["pairs"]:
        records = store.episodes(pair["pursuer"], eval_set=pair["eval_set"])
        assert records["seed"].tolist() == seeds
        if pair["pursuer"] != pair["evader"]:
            assert pair["eval_set"] == f"crossplay-n{EPISODES}-s{SEED}+evader={pair['evader']}"
        wins = (records["outcome"] == "capture").mean()
        assert pair["P_win"]["value"] == pytest.approx(wins)
        total = pair["P_win"]["value"] + pair["P_shot"]["value"] + pair["P_timeout"]["value"]
        assert total == pytest.approx(1.0)
    # the no-comm pursuer never queries, whichever evader it meets
    for pair in data["pairs"]:
        if pair["pursuer"] == ids[1]:
            assert store.episodes(ids[1], eval_set=pair["eval_set"])["queries"].sum() == 0
    # summary: own = diagonal, foreign = the other column (two runs), all = their mean
    p = np.array(data["matrices"]["P_win"]["value"])
    for i, row in enumerate(data["summary"]):
        assert row["own"] == p[i, i]
        assert row["foreign_mean"] == pytest.approx(p[i, 1 - i])
        assert row["all_mean"] == pytest.approx(p[i].mean())


def test_an_off_diagonal_pair_plays_the_other_runs_evader(cli, store_copy):
    from peecctl.core.experiments.crossplay import pair_players
    from peecctl.core.foundation.serialization import unpack
    from peecctl.core.store.checkpoints import load_checkpoint

    db, (a, b) = store_copy
    store = Store(str(db))
    config = {r: from_dict(store.run(r)["config"]) for r in (a, b)}
    state = {r: unpack(load_checkpoint(store, r)) for r in (a, b)}
    pursuer, evader = pair_players(config[a], state[a], config[b], state[b])
    loaded, own, foreign = evader.policy_state_dict(), state[b]["players"]["evader"], state[a]["players"]["evader"]
    tensors = [(m, n, k) for m in loaded for n in loaded[m] for k in loaded[m][n]]
    assert tensors and all(torch.equal(loaded[m][n][k], own[m][n][k]) for m, n, k in tensors)
    assert any(loaded[m][n][k].shape != foreign[m][n][k].shape for m, n, k in tensors)  # hidden 12 vs 16
    mine = pursuer.policy_state_dict()
    assert all(torch.equal(mine[m][n][k], state[a]["players"]["pursuer"][m][n][k])
               for m in mine for n in mine[m] for k in mine[m][n])

    data = crossplay(cli, db)
    diagonal = store.episodes(a, eval_set=f"heldout-n{EPISODES}-s{SEED}")
    crossed = store.episodes(a, eval_set=f"crossplay-n{EPISODES}-s{SEED}+evader={b}")
    assert diagonal["seed"].tolist() == crossed["seed"].tolist()
    assert not np.allclose(diagonal["evader_payoff"], crossed["evader_payoff"])
    assert data["pairs"][1]["pursuer"] == a and data["pairs"][1]["evader"] == b


def test_rerun_reuses_stored_records_and_force_plays_again(cli, store_copy):
    from peecctl.core.report import choose_eval_set, eval_set_summary

    db, ids = store_copy
    first = crossplay(cli, db)
    assert all(p["evaluated"] for p in first["pairs"])
    store = Store(str(db))
    written = {run: eval_set_summary(store, run) for run in ids}
    again = crossplay(cli, db)
    assert not any(p["evaluated"] for p in again["pairs"])
    assert again["matrices"] == first["matrices"] and again["summary"] == first["summary"]
    for run in ids:  # nothing was written again
        pd.testing.assert_frame_equal(eval_set_summary(store, run), written[run])
        # peecctl report still picks the co-trained held-out set by default
        assert choose_eval_set(eval_set_summary(store, run)) == f"heldout-n{EPISODES}-s{SEED}"
    forced = crossplay(cli, db, "--force")
    assert all(p["evaluated"] for p in forced["pairs"])
    assert forced["matrices"] == first["matrices"]


def test_a_stored_eval_set_is_reused_and_stays_the_reports_choice(cli, store_copy):
    db, ids = store_copy
    from peecctl.core.report import choose_eval_set, eval_set_summary

    result = cli("--db", db, "eval", "--experiment", "x", "--episodes", EPISODES, "--json")
    assert result.exit_code == 0, result.output
    data = crossplay(cli, db)
    assert [p["evaluated"] for p in data["pairs"]] == [False, True, True, False]
    store = Store(str(db))
    for run in ids:
        assert choose_eval_set(eval_set_summary(store, run)) == f"heldout-n{EPISODES}-s{SEED}"


def test_markdown_heatmap_and_table(cli, store_copy, tmp_path):
    db, ids = store_copy
    out = tmp_path / "cross.md"
    result = cli("--db", db, "crossplay", "--runs", ",".join(ids), "--episodes", EPISODES, "--out", out)
    assert result.exit_code == 0, result.output
    assert "P_win, pursuers (rows) vs evaders (columns)" in result.stdout
    assert "by mean over all evaders:" in result.stdout
    text = out.read_text()
    for heading in ("## P_win", "## P_shot", "## P_timeout", "## Pursuers: own evader vs foreign evaders"):
        assert heading in text
    assert "![cross-play heat maps](cross_files/crossplay.png)" in text
    assert f"crossplay-n{EPISODES}-s{SEED}+evader={ids[1]}" in text
    figure = tmp_path / "cross_files" / "crossplay.png"
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _fake_run(store, source: str, mutate=None) -> str:
    """A FINISHED run of experiment x with ``source``'s config (changed by ``mutate``) and no checkpoint."""
    config = copy.deepcopy(store.run(source)["config"])
    if mutate is not None:
        mutate(config)
    run = store.create_run("shadow", config=config, experiment="x")
    store.end_run(run, "FINISHED")
    return run


def _one_line_error(result, *words):
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), result.stderr
    for word in words:
        assert word in lines[0], lines[0]


def test_refusals_exit_2_with_one_line(cli, store_copy):
    db, (a, b) = store_copy
    _one_line_error(cli("--db", db, "crossplay"), "--experiment")
    _one_line_error(cli("--db", db, "crossplay", "--runs", a), "at least two")
    _one_line_error(cli("--db", db, "crossplay", "--experiment", "nope"), "nope")
    _one_line_error(cli("--db", db, "crossplay", "--experiment", "x", "--episodes", 0), "--episodes")
    _one_line_error(cli("--db", db, "crossplay", "--experiment", "x", "--checkpoint", "7"), "--checkpoint 7")
    store = Store(str(db))
    bare = _fake_run(store, a)
    _one_line_error(cli("--db", db, "crossplay", "--experiment", "x"), bare, "no policy checkpoint")
    store.delete_run(bare)

    def other_radius(config):
        config["game"]["capture_radius"] = 30.0

    other = _fake_run(store, a, other_radius)
    _one_line_error(cli("--db", db, "crossplay", "--experiment", "x"), "different games", "game.capture_radius")
    _one_line_error(cli("--db", db, "crossplay", "--runs", f"{b},{other}"), "different games")
    # nothing was played or stored by the refused calls
    assert all(len(store.eval_sets(r)) == 0 for r in (a, b))
    # the two real runs still cross-play when named
    result = cli("--db", db, "crossplay", "--experiment", "x", "--runs", f"{a},{b}", "--episodes", 2, "--json")
    assert result.exit_code == 0, result.output


def test_runs_not_finished_are_left_out_with_a_note(cli, store_copy):
    db, ids = store_copy
    store = Store(str(db))
    running = store.create_run("shadow", config=store.run(ids[0])["config"], experiment="x")
    data = crossplay(cli, db)
    assert data["pursuers"] == ids
    assert any(running in note and "RUNNING" in note for note in data["notes"])
    result = cli("--db", db, "crossplay", "--runs", f"{ids[0]},{running}", "--episodes", EPISODES)
    _one_line_error(result, running, "FINISHED")
