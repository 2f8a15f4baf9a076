"""The library's exception types; the CLI turns them into one-line errors with exit codes."""

from __future__ import annotations


class PeecError(Exception):
    """Base of every error peecctl raises on purpose.

    ``exit_code`` is what the command line exits with: 2 for bad input (a usage error),
    1 for anything that went wrong while doing valid work.
    """

    exit_code = 1


class UsageError(PeecError):
    """The user asked for something that cannot be done as asked (exit code 2)."""

    exit_code = 2


class ConfigError(UsageError):
    """A configuration file or ``--set`` override is invalid (unknown key, bad value)."""
