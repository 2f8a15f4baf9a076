"""`peecctl runs ...` through the CLI runner against a real runs.db: output and error paths."""

from __future__ import annotations

import io
import json
import re
import socket
import sys
from datetime import timedelta

import numpy as np
import pandas as pd
import pytest
import sqlalchemy as sa

from peecctl.core.foundation.config import CONFIG_SCHEMA, PEECConfig, to_dict
from peecctl.core.store import Store, save_checkpoint
from peecctl.core.store.export import frame_records, plain_value
from peecctl.core.store.models import Run
from peecctl.core.store.store import EPISODE_COLUMNS, METRIC_COLUMNS, RUN_COLUMNS, utcnow

ISO_UTC = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?Z$")


@pytest.fixture
def filled(store):
    """Three runs: a finished SHADOW run with curve, episodes and a checkpoint; a failed
    P-DQN run; a running SHADOW run in another experiment."""
    shadow = store.create_run("shadow", config=PEECConfig(), experiment="table2", name="shadow-main",
                              run_id="5ad0aaaa0001", device="cpu")
    store.log_metrics(shadow, [
        {"key": "train/loss", "step": 1, "value": 2.0, "wall_time": 1000.0},
        {"key": "train/loss", "step": 2, "value": 1.5, "wall_time": 1001.0},
        {"key": "val/P_win", "step": 250, "episode": 250, "value": 0.25, "wall_time": 1002.0},
    ])
    store.add_episodes(shadow, "heldout", pd.DataFrame({
        "seed": [11, 12], "outcome": ["capture", "shot"], "length": [100, 40], "queries": [2, 1],
        "query_steps": [[5, 60], [30]], "query_distances": [[400.0, 90.0], [70.0]],
        "pursuer_payoff": [950.0, -120.0], "sigma_pursuer": [[0.0, 1.5, 3.0], None],
        "extra": [{"estimate_error": [1.0, 2.0]}, None],
    }))
    store.add_episodes(shadow, "validation", [{"outcome": "timeout", "seed": 99}])
    save_checkpoint(store, shadow, {"w": np.arange(3).tolist()}, step=2)
    store.end_run(shadow, "FINISHED")
    pdqn = store.create_run("pdqn", experiment="table2", name="pdqn-main", run_id="5ad0bbbb0002", seed=1)
    store.end_run(pdqn, "FAILED", "ValueError: bad action\n\ntraceback...")
    other = store.create_run("shadow", experiment="ablation", name="abl", run_id="c0ffee000003", seed=2)
    return {"shadow": shadow, "pdqn": pdqn, "running": other}


def test_runs_list_json_is_every_field_of_every_run(cli, store, filled, db_path):
    listed = cli.json("runs", "list", "--db", db_path)
    expected = frame_records(store.runs(with_progress=True))
    # A RUNNING run's duration grows between the two reads; everything else is equal.
    assert listed[2].pop("duration_s") <= expected[2].pop("duration_s")
    assert listed == expected
    assert [r["id"] for r in listed] == ["5ad0aaaa0001", "5ad0bbbb0002", "c0ffee000003"]
    assert list(listed[0]) == [*RUN_COLUMNS, "episodes", "episodes_budget", "validation_P_win"]
    assert listed[0]["duration_s"] > 0
    first = listed[0]
    assert (first["name"], first["experiment"], first["method"], first["status"], first["seed"]) == (
        "shadow-main", "table2", "shadow", "FINISHED", 0)
    assert ISO_UTC.match(first["created_at"]) and ISO_UTC.match(first["ended_at"])
    assert listed[1]["error"] == "ValueError: bad action\n\ntraceback..."


def test_runs_list_filters(cli, filled, db_path):
    def ids(*options):
        return [r["id"] for r in cli.json("runs", "list", "--db", db_path, *options)]

    assert ids("--experiment", "table2") == ["5ad0aaaa0001", "5ad0bbbb0002"]
    assert ids("--method", "shadow") == ["5ad0aaaa0001", "c0ffee000003"]
    assert ids("--status", "RUNNING") == ["c0ffee000003"]
    assert ids("--experiment", "table2", "--status", "failed") == ["5ad0bbbb0002"]
    assert ids("--experiment", "nothing") == []
    bad = cli("runs", "list", "--db", db_path, "--status", "DONE")
    assert bad.exit_code == 2 and bad.stderr == "Error: unknown status 'DONE': one of RUNNING, FINISHED, FAILED, KILLED\n"


def test_runs_list_table(cli, filled, db_path):
    result = cli("runs", "list", "--db", db_path)
    assert result.exit_code == 0, result.output
    for text in ("5ad0aaaa0001", "FAILED", "RUNNING", "table2", "ablation"):
        assert text in result.stdout


def test_the_database_comes_from_the_command_the_root_or_the_environment(cli, tmp_path, monkeypatch):
    for name in ("a", "b", "c"):
        with Store(tmp_path / f"{name}.db") as s:
            s.create_run(f"method-{name}")

    def methods(*args):
        result = cli(*args)
        assert result.exit_code == 0, result.output
        return [r["method"] for r in json.loads(result.stdout)]

    assert methods("--db", tmp_path / "a.db", "runs", "list", "--json") == ["method-a"]
    assert methods("runs", "list", "--db", tmp_path / "b.db", "--json") == ["method-b"]
    assert methods("--db", tmp_path / "a.db", "runs", "list", "--db", tmp_path / "b.db", "--json") == ["method-b"]
    monkeypatch.setenv("PEECCTL_DB", str(tmp_path / "c.db"))
    assert methods("runs", "list", "--json") == ["method-c"]
    assert methods("--db", tmp_path / "a.db", "runs", "list", "--json") == ["method-a"]
    monkeypatch.delenv("PEECCTL_DB")
    monkeypatch.chdir(tmp_path)
    missing = cli("runs", "list", "--json")  # ./runs.db: not there, and not created
    assert missing.exit_code == 2 and missing.stderr == (
        f"Error: no database at {tmp_path / 'runs.db'}: train a run first, or check --db / $PEECCTL_DB\n")
    assert not (tmp_path / "runs.db").exists()


def test_runs_show_json(cli, store, filled, db_path):
    shown = cli.json("runs", "show", "shadow-main", "--db", db_path)
    run = {k: plain_value(v) for k, v in store.run(filled["shadow"]).items()}
    checkpoint = store.artifacts(filled["shadow"]).iloc[0]
    assert shown == {
        **{k: run[k] for k in RUN_COLUMNS},
        "config": to_dict(PEECConfig()),
        "config_schema": CONFIG_SCHEMA,
        "latest_metrics": [
            {"run_id": "5ad0aaaa0001", "key": "train/loss", "step": 2, "episode": None, "value": 1.5, "wall_time": 1001.0},
            {"run_id": "5ad0aaaa0001", "key": "val/P_win", "step": 250, "episode": 250, "value": 0.25, "wall_time": 1002.0},
        ],
        "eval_sets": [{"eval_set": "heldout", "episodes": 2}, {"eval_set": "validation", "episodes": 1}],
        "artifacts": [{
            "run_id": "5ad0aaaa0001", "kind": "checkpoint", "path": "5ad0aaaa0001/step-00000002.pt",
            "sha256": checkpoint["sha256"], "size": int(checkpoint["size"]), "step": 2,
            "created_at": plain_value(checkpoint["created_at"]),
            "file": str(db_path.parent / "artifacts" / "5ad0aaaa0001" / "step-00000002.pt"),
        }],
    }
    assert shown["status"] == "FINISHED" and shown["device"] == "cpu"


def test_runs_show_table_has_status_config_metrics_and_artifacts(cli, filled, db_path):
    result = cli("runs", "show", "5ad0a", "--db", db_path)
    assert result.exit_code == 0, result.output
    for text in ("run 5ad0aaaa0001", "FINISHED", "game.capture_radius", "val/P_win", "step-00000002.pt", "heldout"):
        assert text in result.stdout


@pytest.mark.parametrize("command", [["show"], ["episodes"], ["curve"], ["rm"]])
def test_an_unknown_or_ambiguous_run_is_a_one_line_error_with_exit_code_2(cli, filled, db_path, command):
    unknown = cli("runs", *command, "nosuchrun", "--db", db_path)
    assert unknown.exit_code == 2
    assert unknown.stderr == "Error: no run matches 'nosuchrun'; see `peecctl runs list --db " + str(db_path) + "`\n"
    assert unknown.stdout == ""
    ambiguous = cli("runs", *command, "5ad0", "--db", db_path)
    assert ambiguous.exit_code == 2
    assert ambiguous.stderr == (
        "Error: '5ad0' matches 2 runs: 5ad0aaaa0001 (shadow-main), 5ad0bbbb0002 (pdqn-main); give more of the id\n"
    )


def test_an_unwritable_database_path_is_a_one_line_error(cli):
    result = cli("db", "upgrade", "--db", "/proc/peecctl-test/runs.db")
    assert result.exit_code == 2
    assert result.stderr.startswith("Error: cannot create the folder /proc/peecctl-test for the database")
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.output


def test_runs_episodes_csv_has_named_columns(cli, filled, db_path):
    result = cli("runs", "episodes", "shadow-main", "--db", db_path, "--eval-set", "heldout")
    assert result.exit_code == 0, result.output
    frame = pd.read_csv(io.StringIO(result.stdout))
    assert frame.columns.tolist() == EPISODE_COLUMNS
    assert frame["seed"].tolist() == [11, 12] and frame["outcome"].tolist() == ["capture", "shot"]
    assert [json.loads(v) for v in frame["query_steps"]] == [[5, 60], [30]]
    assert json.loads(frame["sigma_pursuer"][0]) == [0.0, 1.5, 3.0] and pd.isna(frame["sigma_pursuer"][1])
    assert json.loads(frame["extra"][0]) == {"estimate_error": [1.0, 2.0]}


def test_runs_episodes_json(cli, store, filled, db_path):
    result = cli("runs", "episodes", "shadow-main", "--db", db_path, "--format", "json")
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    assert rows == frame_records(store.episodes(filled["shadow"]))
    assert [(r["eval_set"], r["seed"], r["outcome"]) for r in rows] == [
        ("heldout", 11, "capture"), ("heldout", 12, "shot"), ("validation", 99, "timeout")]
    assert rows[0]["sigma_pursuer"] == [0.0, 1.5, 3.0] and rows[0]["pursuer_payoff"] == 950.0
    assert rows[2]["length"] is None


def test_runs_episodes_parquet_needs_out_and_keeps_lists(cli, filled, db_path, tmp_path):
    refused = cli("runs", "episodes", "shadow-main", "--db", db_path, "--format", "parquet")
    assert refused.exit_code == 2 and "give --out FILE" in refused.stderr
    out = tmp_path / "episodes.parquet"
    result = cli("runs", "episodes", "shadow-main", "--db", db_path, "--format", "parquet", "--out", out)
    assert result.exit_code == 0, result.output
    assert result.stdout == "" and "wrote 3 rows" in result.stderr
    frame = pd.read_parquet(out)
    assert frame.columns.tolist() == EPISODE_COLUMNS
    assert list(frame["query_steps"][0]) == [5, 60] and list(frame["sigma_pursuer"][0]) == [0.0, 1.5, 3.0]
    assert json.loads(frame["extra"][0]) == {"estimate_error": [1.0, 2.0]}


def test_parquet_without_pyarrow_says_what_to_install(cli, filled, db_path, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow now raises ImportError
    result = cli("runs", "episodes", "shadow-main", "--db", db_path, "-f", "parquet", "-o", tmp_path / "e.parquet")
    assert result.exit_code == 2
    assert "pip install 'peecctl[parquet]'" in result.stderr


def test_runs_episodes_of_a_run_without_episodes_is_an_empty_table(cli, filled, db_path):
    result = cli("runs", "episodes", "pdqn-main", "--db", db_path)
    assert result.exit_code == 0, result.output
    assert result.stdout == ",".join(EPISODE_COLUMNS) + "\n"
    assert "has no episodes" in result.stderr


def test_runs_curve_csv_and_json(cli, store, filled, db_path, tmp_path):
    result = cli("runs", "curve", "shadow-main", "--db", db_path)
    assert result.exit_code == 0, result.output
    assert result.stdout.splitlines() == [
        ",".join(METRIC_COLUMNS),
        "5ad0aaaa0001,train/loss,1,,2.0,1000.0",
        "5ad0aaaa0001,train/loss,2,,1.5,1001.0",
        "5ad0aaaa0001,val/P_win,250,250,0.25,1002.0",
    ]
    rows = cli("runs", "curve", "shadow-main", "--db", db_path, "--key", "val/P_win", "--format", "json")
    assert json.loads(rows.stdout) == [
        {"run_id": "5ad0aaaa0001", "key": "val/P_win", "step": 250, "episode": 250, "value": 0.25, "wall_time": 1002.0}
    ]
    out = tmp_path / "curve.json"
    written = cli("runs", "curve", "shadow-main", "--db", db_path, "-f", "json", "-o", out)
    assert written.exit_code == 0, written.output
    assert json.loads(out.read_text()) == frame_records(store.metrics(filled["shadow"]))
    bad = cli("runs", "curve", "shadow-main", "--db", db_path, "--format", "parquet")
    assert bad.exit_code == 2  # not a curve format


def test_runs_rm_soft_deletes(cli, store, filled, db_path):
    result = cli("runs", "rm", "pdqn-main", "--db", db_path, "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == [{"id": "5ad0bbbb0002", "deleted": True, "purged": False, "files_removed": 0}]
    assert store.runs()["id"].tolist() == ["5ad0aaaa0001", "c0ffee000003"]
    assert [r["id"] for r in cli.json("runs", "list", "--db", db_path, "--deleted")] == [
        "5ad0aaaa0001", "5ad0bbbb0002", "c0ffee000003"]
    assert len(store.metrics(filled["pdqn"])) == 0 and store.run(filled["pdqn"])["deleted"] is True


def test_runs_rm_purge_asks_first(cli, store, filled, db_path):
    checkpoint = store.artifacts_dir / "5ad0aaaa0001" / "step-00000002.pt"
    declined = cli("runs", "rm", "shadow-main", "--purge", "--db", db_path, input="n\n")
    assert declined.exit_code == 1
    assert "Aborted: nothing removed." in declined.stderr
    assert checkpoint.exists() and store.run(filled["shadow"])["deleted"] is False

    accepted = cli("runs", "rm", "shadow-main", "--purge", "--db", db_path, "--json", input="y\n")
    assert accepted.exit_code == 0, accepted.output
    typed_echo, data = accepted.stdout.split("\n", 1)  # CliRunner echoes the typed answer to stdout
    assert typed_echo.strip() == "y"
    assert json.loads(data) == [{"id": "5ad0aaaa0001", "deleted": True, "purged": True, "files_removed": 1}]
    assert not checkpoint.exists() and store.artifacts(filled["shadow"]).empty
    assert len(store.episodes(filled["shadow"])) == 3  # the records stay, only files go


def test_runs_rm_purge_yes_does_not_ask_and_a_running_run_is_refused(cli, store, filled, db_path):
    result = cli("runs", "rm", "5ad0a", "--purge", "--yes", "--db", db_path)
    assert result.exit_code == 0, result.output
    assert not (store.artifacts_dir / "5ad0aaaa0001").exists()
    running = cli("runs", "rm", "abl", "--db", db_path)
    assert running.exit_code == 2 and "still RUNNING" in running.stderr
    assert store.run(filled["running"])["deleted"] is False


def test_runs_reap(cli, store, filled, db_path):
    assert cli.json("runs", "reap", "--db", db_path) == []  # the running run is this (live) process
    with store.engine.begin() as conn:
        conn.execute(sa.update(Run).where(Run.id == filled["running"]).values(
            host=socket.gethostname() + "-elsewhere", heartbeat_at=utcnow() - timedelta(minutes=10)))
    assert cli.json("runs", "reap", "--db", db_path, "--grace", "900") == []
    reaped = cli.json("runs", "reap", "--db", db_path, "--grace", "60")
    assert [(r["id"], r["name"]) for r in reaped] == [("c0ffee000003", "abl")]
    assert store.run(filled["running"])["status"] == "FAILED"
    bad = cli("runs", "reap", "--db", db_path, "--grace", "-1")
    assert bad.exit_code == 2
