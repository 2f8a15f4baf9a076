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


class RunNotFound(UsageError):
    """No run in the store matches the id, id prefix or name the user gave."""


class AmbiguousRun(UsageError):
    """A run reference (id prefix or name) matches more than one run."""


class StoreError(PeecError):
    """The experiment store (runs.db) cannot do what was asked, e.g. stays locked too long."""


class StoreUnavailable(StoreError, UsageError):
    """The database path or URL cannot be opened or created (exit code 2)."""


class DatabaseMissing(StoreUnavailable):
    """A command that only reads (or adds to existing runs) was pointed at no database (exit code 2)."""


class RunStillRunning(UsageError):
    """A RUNNING run whose process may still be alive cannot be resumed (exit code 2)."""


class SchemaVersionError(StoreError, UsageError):
    """runs.db was written by an older or newer peecctl; the message names the fix (exit code 2)."""


class CheckpointError(PeecError):
    """A checkpoint is missing, unreadable, or its sha256 differs from the one runs.db recorded."""
