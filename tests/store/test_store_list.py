"""`peecctl runs list`: when each run started, its wall time, episodes trained of its budget and
last validation P_win, in the table and in --json; filters and --sort, on a real runs.db."""

from __future__ import annotations

from datetime import datetime, timedelta

import pytest
import sqlalchemy as sa

from peecctl.core.foundation.config import load_config
from peecctl.core.store.models import Run

T0 = datetime(2024, 6, 1, 12, 0, 0)
SHOWN = ["id", "name", "experiment", "method", "status", "started_at", "duration_s", "episodes",
         "episodes_budget", "validation_P_win"]


def _times(store, run_id, started: datetime, seconds: float | None) -> None:
    ended = None if seconds is None else started + timedelta(seconds=seconds)
    with store.engine.begin() as conn:
        conn.execute(sa.update(Run).where(Run.id == run_id).values(
            created_at=started, started_at=started, ended_at=ended))


def _validations(store, run_id, p_wins: dict[int, float]) -> None:
    store.log_metrics(run_id, [
        row for episode, p_win in p_wins.items() for row in (
            {"key": "validation/P_win", "step": 10 * episode, "episode": episode, "value": p_win},
            {"key": "train/pursuer/navigation/critic_loss", "step": 10 * episode, "episode": episode, "value": 1.0},
        )])


@pytest.fixture
def runs(store):
    """Four runs: a long finished SHADOW run, a short killed one, a failed P-DQN run that never
    validated, and a run without a config (evaluation-only: no budget)."""
    long_run = store.create_run("shadow", config=load_config(None, ["training.episodes=20000"]),
                                experiment="table1", name="shadow-long", run_id="aaaa00000001")
    _validations(store, long_run, {0: 0.0, 10000: 0.5, 20000: 0.75})
    store.end_run(long_run, "FINISHED")
    _times(store, long_run, T0, 3661.4)
    short = store.create_run("shadow", config=load_config(None, ["training.episodes=4000", "training.seed=1"]),
                             experiment="table1", name="shadow-short", run_id="bbbb00000002")
    _validations(store, short, {0: 0.0, 1000: 0.25})
    store.end_run(short, "KILLED", "stopped by SIGTERM")
    _times(store, short, T0 + timedelta(days=1), 95.0)
    pdqn = store.create_run("pdqn", config=load_config(None, ["method.name=pdqn", "training.episodes=300"]),
                            experiment="baselines", name="pdqn-0", run_id="cccc00000003")
    store.end_run(pdqn, "FAILED", "ValueError: bad")
    _times(store, pdqn, T0 - timedelta(days=1), 2.0)
    bare = store.create_run("shadow", experiment="baselines", name="bare", run_id="dddd00000004")
    store.end_run(bare, "FINISHED")
    _times(store, bare, T0 + timedelta(hours=1), 10.0)
    return store


EXPECTED = {  # the new fields of each run, exactly
    "aaaa00000001": {"started_at": "2024-06-01T12:00:00Z", "duration_s": 3661.4, "episodes": 20000,
                     "episodes_budget": 20000, "validation_P_win": 0.75},
    "bbbb00000002": {"started_at": "2024-06-02T12:00:00Z", "duration_s": 95.0, "episodes": 1000,
                     "episodes_budget": 4000, "validation_P_win": 0.25},
    "cccc00000003": {"started_at": "2024-05-31T12:00:00Z", "duration_s": 2.0, "episodes": 0,
                     "episodes_budget": 300, "validation_P_win": None},
    "dddd00000004": {"started_at": "2024-06-01T13:00:00Z", "duration_s": 10.0, "episodes": None,
                     "episodes_budget": None, "validation_P_win": None},
}


def _ids(cli, db_path, *options) -> list[str]:
    return [r["id"] for r in cli.json("runs", "list", "--db", db_path, *options)]


def test_runs_list_json_has_the_new_fields_exactly(cli, runs, db_path):
    listed = cli.json("runs", "list", "--db", db_path)
    assert [r["id"] for r in listed] == ["cccc00000003", "aaaa00000001", "dddd00000004", "bbbb00000002"]  # oldest first
    assert {r["id"]: {k: r[k] for k in EXPECTED[r["id"]]} for r in listed} == EXPECTED
    assert [(r["name"], r["experiment"], r["method"], r["status"]) for r in listed] == [
        ("pdqn-0", "baselines", "pdqn", "FAILED"), ("shadow-long", "table1", "shadow", "FINISHED"),
        ("bare", "baselines", "shadow", "FINISHED"), ("shadow-short", "table1", "shadow", "KILLED")]
    assert all(set(SHOWN) <= set(r) for r in listed)


def test_runs_list_table_shows_start_wall_time_episodes_and_validation_p_win(cli, runs, db_path):
    result = cli("runs", "list", "--db", db_path)
    assert result.exit_code == 0, result.output
    rows = [[cell.strip() for cell in line.split("│")[1:-1]] for line in result.stdout.splitlines()
            if line.startswith("│")]
    header = next(line for line in result.stdout.splitlines() if line.startswith("┃"))
    assert [c.strip() for c in header.split("┃")[1:-1]] == [
        "id", "name", "experiment", "method", "status", "started_at", "duration_s", "episodes", "validation_P_win"]
    assert rows == [
        ["cccc00000003", "pdqn-0", "baselines", "pdqn", "FAILED", "2024-05-31 12:00:00", "2", "0/300", "-"],
        ["aaaa00000001", "shadow-long", "table1", "shadow", "FINISHED", "2024-06-01 12:00:00", "3661",
         "20,000/20,000", "0.75"],
        ["dddd00000004", "bare", "baselines", "shadow", "FINISHED", "2024-06-01 13:00:00", "10", "-", "-"],
        ["bbbb00000002", "shadow-short", "table1", "shadow", "KILLED", "2024-06-02 12:00:00", "95", "1,000/4,000",
         "0.25"],
    ]


def test_runs_list_filters_by_status_method_and_experiment(cli, runs, db_path):
    assert _ids(cli, db_path, "--status", "FINISHED") == ["aaaa00000001", "dddd00000004"]
    assert _ids(cli, db_path, "--method", "pdqn") == ["cccc00000003"]
    assert _ids(cli, db_path, "--experiment", "table1") == ["aaaa00000001", "bbbb00000002"]
    assert _ids(cli, db_path, "--experiment", "table1", "--status", "killed", "--method", "shadow") == ["bbbb00000002"]
    assert _ids(cli, db_path, "--experiment", "baselines", "--method", "shadow") == ["dddd00000004"]


def test_finished_run_ids_are_an_experiments_finished_live_runs_and_empty_when_unknown(runs):
    assert runs.finished_run_ids("table1") == ["aaaa00000001"]  # shadow-short was KILLED
    assert runs.finished_run_ids("baselines") == ["dddd00000004"]  # pdqn-0 FAILED
    assert runs.finished_run_ids("no-such-experiment") == []
    runs.delete_run("aaaa00000001")
    assert runs.finished_run_ids("table1") == []


@pytest.mark.parametrize("options, order", [
    (["--sort", "started_at"], ["cccc", "aaaa", "dddd", "bbbb"]),
    (["--sort", "started_at", "--desc"], ["bbbb", "dddd", "aaaa", "cccc"]),
    (["--sort", "duration_s", "--desc"], ["aaaa", "bbbb", "dddd", "cccc"]),
    (["--sort", "episodes"], ["cccc", "bbbb", "aaaa", "dddd"]),  # a run without a budget last
    (["--sort", "validation_P_win", "--desc"], ["aaaa", "bbbb", "cccc", "dddd"]),  # missing last, ties stay in order
    (["--sort", "validation_P_win"], ["bbbb", "aaaa", "cccc", "dddd"]),
    (["--sort", "name"], ["dddd", "cccc", "aaaa", "bbbb"]),
    (["--sort", "status"], ["cccc", "aaaa", "dddd", "bbbb"]),
    (["--sort", "method", "--status", "FINISHED"], ["aaaa", "dddd"]),
])
def test_runs_list_sort_orders_by_any_shown_column(cli, runs, db_path, options, order):
    assert [i[:4] for i in _ids(cli, db_path, *options)] == order


def test_runs_list_sorted_table_follows_the_same_order(cli, runs, db_path):
    result = cli("runs", "list", "--db", db_path, "--sort", "duration_s", "--desc")
    assert result.exit_code == 0, result.output
    ids = [line.split("│")[1].strip() for line in result.stdout.splitlines() if line.startswith("│")]
    assert ids == ["aaaa00000001", "bbbb00000002", "dddd00000004", "cccc00000003"]


@pytest.mark.parametrize("options, message", [
    (["--sort", "seed"], "Error: --sort 'seed' is not a column of the list; choose one of id, name, experiment, "
                         "method, status, started_at, duration_s, episodes, validation_P_win\n"),
    (["--desc"], "Error: --desc reverses --sort: give --sort COLUMN too\n"),
])
def test_runs_list_bad_sort_is_one_line_exit_2(cli, runs, db_path, options, message):
    result = cli("runs", "list", "--db", db_path, *options)
    assert result.exit_code == 2 and result.stderr == message and result.stdout == ""


def test_deleted_is_a_column_to_sort_by_with_deleted(cli, runs, db_path):
    assert cli("runs", "rm", "aaaa00000001", "--db", db_path).exit_code == 0
    assert [i[:4] for i in _ids(cli, db_path, "--deleted", "--sort", "deleted", "--desc")] == [
        "aaaa", "cccc", "dddd", "bbbb"]
    assert cli("runs", "list", "--db", db_path, "--sort", "deleted").exit_code == 2  # not shown without --deleted
