"""Shared fixtures."""

import os

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture
def cli():
    """Invoke the peecctl CLI in-process; returns click's Result."""
    from typer.testing import CliRunner

    from peecctl.cli import app

    runner = CliRunner()

    def invoke(*args, **kwargs):
        return runner.invoke(app, [str(a) for a in args], **kwargs)

    return invoke
