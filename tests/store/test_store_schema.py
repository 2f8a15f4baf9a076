"""runs.db schema: created at the head, migrations equal to the ORM, upgrades keep rows, versions checked."""

from __future__ import annotations

import json
import sqlite3

import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

from peecctl.core.foundation.errors import SchemaVersionError, StoreUnavailable
from peecctl.core.store import Store, head_revision, upgrade
from peecctl.core.store.engine import BUSY_TIMEOUT_MS, make_engine, resolve_url
from peecctl.core.store.models import Base
from peecctl.core.store.schema import known_revisions


def _revision(path) -> str:
    with sqlite3.connect(path) as conn:
        return conn.execute("SELECT version_num FROM alembic_version").fetchone()[0]


def _columns(path, table: str) -> list[str]:
    with sqlite3.connect(path) as conn:
        return [row[1] for row in conn.execute(f"PRAGMA table_info({table})")]


def test_the_revisions_are_a_line_from_0001_to_the_head():
    assert known_revisions() == ["0001", "0002", "0003"]
    assert head_revision() == "0003"


def test_a_new_database_is_created_at_the_head(db_path):
    assert not db_path.exists()
    Store(db_path).close()
    assert _revision(db_path) == head_revision()
    with sqlite3.connect(db_path) as conn:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert tables == {"alembic_version", "experiments", "runs", "params", "metrics", "episodes", "artifacts"}


def test_the_migrations_build_exactly_the_schema_of_the_models(db_path):
    upgrade(resolve_url(db_path))
    engine = make_engine(resolve_url(db_path))
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}), Base.metadata)
    engine.dispose()
    assert diff == []


@pytest.mark.sqlite
def test_sqlite_is_opened_with_wal_foreign_keys_and_a_busy_timeout(store):
    with store.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == BUSY_TIMEOUT_MS


def test_foreign_keys_are_enforced_so_no_metric_outlives_its_run(store):
    with pytest.raises(sa.exc.IntegrityError):
        with store.engine.begin() as conn:
            conn.exec_driver_sql(
                "INSERT INTO metrics (run_id, key, step, value, wall_time) VALUES ('nope', 'k', 0, 1.0, 0)"
            )


def _write_revision_0001_rows(path) -> None:
    """Rows as peecctl at schema 0001 wrote them (raw SQL: today's ORM has newer columns)."""
    with sqlite3.connect(path) as conn:
        conn.execute("INSERT INTO experiments (id, name, created_at, deleted) VALUES (1, 'old', '2024-06-01 10:00:00', 0)")
        conn.execute(
            "INSERT INTO runs (id, name, experiment_id, method, status, config, config_hash, seed, created_at, "
            "started_at, ended_at, deleted) VALUES ('abc123abc123', 'old-run', 1, 'shadow', 'FINISHED', ?, 'h', 7, "
            "'2024-06-01 10:00:00', '2024-06-01 10:00:00', '2024-06-01 11:00:00', 0)",
            (json.dumps({"game": {"dt": 1.0}}),),
        )
        conn.execute("INSERT INTO params (run_id, key, value, value_num) VALUES ('abc123abc123', 'game.dt', '1.0', 1.0)")
        conn.execute(
            "INSERT INTO metrics (run_id, key, step, episode, value, wall_time) "
            "VALUES ('abc123abc123', 'val/P_win', 250, 250, 0.5, 1717236000.0)"
        )
        conn.execute(
            "INSERT INTO episodes (run_id, eval_set, episode_index, seed, outcome, length, queries, query_steps) "
            "VALUES ('abc123abc123', 'heldout', 0, 99, 'capture', 120, 2, '[10, 50]')"
        )


def test_upgrade_from_the_first_version_keeps_every_row_and_adds_the_new_columns(db_path):
    url = resolve_url(db_path)
    assert upgrade(url, "0001") == (None, "0001")
    assert "sigma_pursuer" not in _columns(db_path, "episodes")
    _write_revision_0001_rows(db_path)

    assert upgrade(url) == ("0001", "0003")

    assert _revision(db_path) == "0003"
    assert {"sigma_pursuer", "sigma_evader", "extra"} <= set(_columns(db_path, "episodes"))
    assert "config_schema" in _columns(db_path, "runs")
    with Store(db_path) as store:
        runs = store.runs()
        assert runs[["id", "name", "experiment", "method", "status", "seed"]].to_dict("records") == [
            {"id": "abc123abc123", "name": "old-run", "experiment": "old", "method": "shadow",
             "status": "FINISHED", "seed": 7}
        ]
        assert store.run("abc123abc123")["config"] == {"game": {"dt": 1.0}}
        assert store.run("abc123abc123")["config_schema"] is None  # stored before configs had a schema
        assert store.metrics("abc123abc123")[["key", "step", "value"]].to_dict("records") == [
            {"key": "val/P_win", "step": 250, "value": 0.5}
        ]
        episode = store.episodes("abc123abc123").iloc[0]
        assert (episode["seed"], episode["outcome"], episode["query_steps"]) == (99, "capture", [10, 50])
        assert episode["sigma_pursuer"] is None and episode["extra"] is None
        # The upgraded database takes rows of the new schema.
        store.add_episodes("abc123abc123", "new", [{"outcome": "shot", "sigma_pursuer": [1.5, 2.5]}])
        assert store.episodes("abc123abc123", "new").iloc[0]["sigma_pursuer"].tolist() == [1.5, 2.5]


def test_an_out_of_date_database_is_refused_with_the_command_that_fixes_it(db_path):
    upgrade(resolve_url(db_path), "0001")
    with pytest.raises(SchemaVersionError) as err:
        Store(db_path)
    message = str(err.value)
    assert "schema version 0001" in message and "needs 0003" in message
    assert f"peecctl db upgrade --db {db_path}" in message
    assert err.value.exit_code == 2
    assert _revision(db_path) == "0001"  # opening never upgrades behind the user's back


def test_a_database_from_a_newer_peecctl_is_refused(db_path):
    Store(db_path).close()
    with sqlite3.connect(db_path) as conn:
        conn.execute("UPDATE alembic_version SET version_num = '0099'")
    with pytest.raises(SchemaVersionError, match="written by a newer peecctl.*upgrade peecctl"):
        Store(db_path)
    with pytest.raises(SchemaVersionError, match="newer peecctl"):
        upgrade(resolve_url(db_path))


def test_a_sqlite_file_that_is_not_a_runs_db_is_refused_untouched(db_path):
    with sqlite3.connect(db_path) as conn:
        conn.execute("CREATE TABLE notes (text TEXT)")
    with pytest.raises(SchemaVersionError, match="not a peecctl runs.db"):
        Store(db_path)
    with sqlite3.connect(db_path) as conn:
        names = [r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")]
    assert names == ["notes"]


def test_a_file_that_is_not_sqlite_is_refused_in_one_line(db_path):
    db_path.write_text("this is not a database\n" * 100)
    with pytest.raises(StoreUnavailable, match="cannot open the database") as err:
        Store(db_path)
    assert "\n" not in str(err.value)


def test_cli_db_status_and_upgrade(cli, db_path):
    upgrade(resolve_url(db_path), "0001")
    assert cli.json("db", "status", "--db", db_path) == [
        {"database": str(db_path), "revision": "0001", "head": "0003", "state": "behind"}
    ]
    refused = cli("runs", "list", "--db", db_path)
    assert refused.exit_code == 2
    assert refused.stderr.startswith("Error: ") and "peecctl db upgrade" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1

    assert cli.json("db", "upgrade", "--db", db_path) == [
        {"database": str(db_path), "from": "0001", "to": "0003", "changed": True}
    ]
    assert cli.json("db", "upgrade", "--db", db_path) == [
        {"database": str(db_path), "from": "0003", "to": "0003", "changed": False}
    ]
    listed = cli("runs", "list", "--db", db_path)
    assert listed.exit_code == 0, listed.output


def test_cli_db_upgrade_refuses_a_newer_database(cli, db_path):
    Store(db_path).close()
    with sqlite3.connect(db_path) as conn:
        conn.execute("UPDATE alembic_version SET version_num = '0099'")
    result = cli("db", "upgrade", "--db", db_path)
    assert result.exit_code == 2
    assert "newer peecctl" in result.stderr
    assert _revision(db_path) == "0099"


def test_db_status_of_a_missing_database_creates_nothing(cli, tmp_path):
    path = tmp_path / "absent.db"
    result = cli("db", "status", "--db", path, "--json")
    assert result.exit_code == 2 and result.stdout == ""
    assert result.stderr == f"Error: no database at {path}: train a run first, or check --db / $PEECCTL_DB\n"
    assert not path.exists()
    assert cli.json("db", "upgrade", "--db", path)[0]["to"] == "0003"  # what creates one
    assert cli.json("db", "status", "--db", path) == [
        {"database": str(path), "revision": "0003", "head": "0003", "state": "current"}
    ]


def test_db_backup_is_one_consistent_file_even_while_a_run_writes(cli, store, db_path, tmp_path):
    with store.start_run("shadow", heartbeat_interval=0) as run:
        run.log_metrics([{"key": "loss", "step": s, "value": float(s)} for s in range(50)])
        copy = tmp_path / "moved" / "runs.db"
        result = cli("db", "backup", copy, "--db", db_path, "--json")
        assert result.exit_code == 0, result.output
        assert json.loads(result.stdout)[0]["backup"] == str(copy)
    assert not copy.with_name("runs.db-wal").exists()
    with sqlite3.connect(copy) as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "delete"
    with Store(copy) as moved:
        assert moved.runs()["id"].tolist() == [run.id]
        assert moved.runs()["status"].tolist() == ["RUNNING"]  # copied mid-run
        assert len(moved.metrics(run.id)) == 50
    again = cli("db", "backup", copy, "--db", db_path)
    assert again.exit_code == 2 and "exists; choose a new file" in again.stderr
