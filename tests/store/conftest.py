"""Fixtures of the experiment-store tests: a real runs.db in a temporary folder (and the same
tests on a PostgreSQL server when one is given), the CLI runner.

A test that takes ``store`` or ``db`` runs as ``[sqlite]``, and also as ``[postgresql]`` when
``PEECCTL_TEST_POSTGRES_URL`` names a scratch database (everything in its public schema is
dropped before and after each test; ``.ci/run`` starts a server and sets it). Without it only
test_store_postgres.py's tests are reported, skipped with that reason. A test about the
SQLite file itself (it takes ``db_path``, or is marked ``sqlite``) runs on SQLite only.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import sqlalchemy as sa
from typer.testing import CliRunner

from peecctl.cli import app
from peecctl.core.store import Store

POSTGRES_URL = os.environ.get("PEECCTL_TEST_POSTGRES_URL")
NO_POSTGRES = ("no PostgreSQL server: set PEECCTL_TEST_POSTGRES_URL to a scratch database to run this "
               "(.ci/run starts one)")


def pytest_generate_tests(metafunc):
    if "backend" not in metafunc.fixturenames:
        return
    backends = ["sqlite"]
    sqlite_only = "db_path" in metafunc.fixturenames or metafunc.definition.get_closest_marker("sqlite")
    if POSTGRES_URL and not sqlite_only:  # without a server, test_store_postgres.py says so, skipped
        backends.append("postgresql")
    metafunc.parametrize("backend", backends, indirect=True)


def reset_postgres(url: str) -> None:
    """Drop everything in the scratch database's public schema."""
    engine = sa.create_engine(url)
    with engine.begin() as conn:
        conn.exec_driver_sql("DROP SCHEMA public CASCADE")
        conn.exec_driver_sql("CREATE SCHEMA public")
    engine.dispose()


@pytest.fixture
def backend(request) -> str:
    return request.param


@pytest.fixture
def db(backend, tmp_path, monkeypatch):
    """The database of the test: ``tmp_path/runs.db``, or the scratch PostgreSQL database, emptied
    (its artifacts in ``tmp_path/artifacts``, as beside the SQLite file, child processes too)."""
    if backend == "sqlite":
        yield tmp_path / "runs.db"
        return
    monkeypatch.setenv("PEECCTL_ARTIFACTS", str(tmp_path / "artifacts"))
    reset_postgres(POSTGRES_URL)
    yield POSTGRES_URL
    reset_postgres(POSTGRES_URL)


@pytest.fixture(autouse=True)
def _no_store_env(monkeypatch):
    """Tests never pick up a developer's $PEECCTL_DB or $PEECCTL_ARTIFACTS."""
    monkeypatch.delenv("PEECCTL_DB", raising=False)
    monkeypatch.delenv("PEECCTL_ARTIFACTS", raising=False)


@pytest.fixture
def db_path(tmp_path: Path) -> Path:
    return tmp_path / "runs.db"


@pytest.fixture
def store(db, tmp_path: Path):
    with Store(db, artifacts=tmp_path / "artifacts") as s:
        yield s


class Cli:
    """``peecctl`` through Typer's CliRunner, stdout and stderr kept apart."""

    def __init__(self) -> None:
        self.runner = CliRunner()

    def __call__(self, *args: str, input: str | None = None):
        return self.runner.invoke(app, [str(a) for a in args], input=input)

    def json(self, *args: str):
        result = self(*args, "--json")
        assert result.exit_code == 0, result.output
        return json.loads(result.stdout)


@pytest.fixture
def cli() -> Cli:
    return Cli()


@pytest.fixture
def run_python():
    """Start Python code in fresh processes (no fork: clean interpreters, like real runs);
    any still running at the end of the test are killed."""
    started: list[subprocess.Popen] = []

    def start(code: str, *args) -> subprocess.Popen:
        child = subprocess.Popen(
            [sys.executable, "-c", textwrap.dedent(code), *map(str, args)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        started.append(child)
        return child

    yield start
    for child in started:
        if child.poll() is None:
            child.kill()
            child.wait()
        for pipe in (child.stdout, child.stderr):
            pipe.close()
