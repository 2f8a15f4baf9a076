"""Fixtures of the experiment-store tests: a real runs.db in a temporary folder, the CLI runner."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from typer.testing import CliRunner

from peecctl.cli import app
from peecctl.core.store import Store


@pytest.fixture(autouse=True)
def _no_store_env(monkeypatch):
    """Tests never pick up a developer's $PEECCTL_DB or $PEECCTL_ARTIFACTS."""
    monkeypatch.delenv("PEECCTL_DB", raising=False)
    monkeypatch.delenv("PEECCTL_ARTIFACTS", raising=False)


@pytest.fixture
def db_path(tmp_path: Path) -> Path:
    return tmp_path / "runs.db"


@pytest.fixture
def store(db_path: Path):
    with Store(db_path) as s:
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
