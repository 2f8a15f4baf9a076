"""A missing database: commands that only read (or add to existing runs) refuse it and create
nothing; commands that start runs or build the schema create it."""

from __future__ import annotations

import json

import pytest

from tests.conftest import TINY_TRAINING

READERS = [
    ["runs", "list"],
    ["runs", "show", "r1"],
    ["runs", "episodes", "r1"],
    ["runs", "curve", "r1"],
    ["runs", "rm", "r1", "--yes"],
    ["runs", "reap"],
    ["db", "status"],
    ["db", "backup", "COPY"],
    ["eval", "r1"],
    ["report", "--runs", "r1"],
    ["crossplay", "--experiment", "table1"],
    ["panel", "--experiment", "table1"],
    ["sensitivity", "shooting-radius", "r1"],
    ["sensitivity", "speed-ratio", "r1"],
    ["sensitivity", "uncertainty", "r1"],
    ["train", "--resume", "r1"],
]


@pytest.mark.parametrize("how", ["root --db", "$PEECCTL_DB"])
@pytest.mark.parametrize("command", READERS, ids=" ".join)
def test_a_reader_on_a_missing_database_is_one_line_and_creates_nothing(cli, tmp_path, monkeypatch, command, how):
    folder = tmp_path / "typo"
    db = folder / "runs.db"
    args = [str(tmp_path / "copy.db") if a == "COPY" else a for a in command]
    if how == "$PEECCTL_DB":
        monkeypatch.setenv("PEECCTL_DB", str(db))
        result = cli(*args)
    else:
        result = cli("--db", db, *args)
    assert result.exit_code == 2, result.output
    assert result.stderr == f"Error: no database at {db}: train a run first, or check --db / $PEECCTL_DB\n"
    assert result.stdout == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no folder, no file, no artifacts, no copy


def test_the_command_s_own_db_option_is_refused_the_same_way(cli, tmp_path):
    db = tmp_path / "typo" / "runs.db"
    result = cli("runs", "list", "--db", db)
    assert result.exit_code == 2 and result.stderr == (
        f"Error: no database at {db}: train a run first, or check --db / $PEECCTL_DB\n")
    assert not (tmp_path / "typo").exists()


def test_db_upgrade_and_train_create_the_store_folder_and_all(cli, tmp_path):
    upgraded = tmp_path / "new" / "deeper" / "runs.db"
    result = cli("db", "upgrade", "--db", upgraded, "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)[0]["to"] == "0003" and upgraded.exists()

    trained = tmp_path / "fresh" / "runs.db"
    tiny = [a for s in TINY_TRAINING for a in ("--set", s)]
    result = cli("--db", trained, "train", "shadow", *tiny, "--episodes", 1, "--name", "one", "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["status"] == "FINISHED"
    listed = cli("--db", trained, "runs", "list", "--json")  # and now the readers find it
    assert listed.exit_code == 0 and [r["name"] for r in json.loads(listed.stdout)] == ["one"]
