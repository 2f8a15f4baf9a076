"""Where runs.db lives and how to talk to it: URL resolution, SQLite pragmas, retry on locks.

A database is named by a path (``runs.db``, ``~/exp/runs.db``) or a SQLAlchemy URL
(``sqlite:///abs/path.db``, ``postgresql://user@host/db``). With nothing given, the
``PEECCTL_DB`` environment variable, then ``./runs.db``.

SQLite is opened the way several writers need it:

- WAL journal, so readers never block the writer and the writer never blocks readers;
- ``foreign_keys=ON`` (SQLite's default is off), so a run's rows cannot outlive it;
- a busy timeout, so a writer waits for the lock instead of failing at once;
- write transactions start with ``BEGIN IMMEDIATE``. A deferred transaction that reads and
  then writes can fail at once with "database is locked" when another process wrote in
  between (the busy timeout does not help there); taking the write lock up front makes every
  writer queue on the busy handler instead.
- :func:`retry_on_locked` reruns a whole (short) write transaction should the lock still be
  busy after the timeout.
"""

from __future__ import annotations

import os
import random
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy.engine import URL, Engine, make_url
from sqlalchemy.exc import ArgumentError, DBAPIError, OperationalError
from sqlalchemy.pool import NullPool

from peecctl.core.foundation.errors import StoreError, StoreUnavailable

DEFAULT_DB = "runs.db"
DB_ENV = "PEECCTL_DB"
ARTIFACTS_ENV = "PEECCTL_ARTIFACTS"

BUSY_TIMEOUT_MS = 5_000  # how long one statement waits for another writer's lock
LOCK_RETRIES = 5  # whole-transaction retries after the busy timeout ran out (~30 s in all)
WRITE_OPTION = "peecctl_write"  # execution option: begin with BEGIN IMMEDIATE on SQLite

T = TypeVar("T")


def resolve_url(db: str | os.PathLike | None = None) -> str:
    """The SQLAlchemy URL for ``db``: a URL as given, a path as ``sqlite:///<absolute path>``.

    ``None`` or ``""`` falls back to ``$PEECCTL_DB``, then ``runs.db`` in the working directory.
    """
    if db is None or str(db) == "":
        db = os.environ.get(DB_ENV) or DEFAULT_DB
    text = os.fspath(db)
    if "://" in text:
        try:
            url = make_url(text)
        except ArgumentError as exc:
            raise StoreUnavailable(f"--db {text!r} is not a database URL or path: {exc}") from None
        if url.get_backend_name() == "sqlite" and url.database and url.database != ":memory:":
            url = url.set(database=str(Path(url.database).expanduser().absolute()))
        return url.render_as_string(hide_password=False)
    return "sqlite:///" + str(Path(text).expanduser().absolute())


def sqlite_path(url: str | URL) -> Path | None:
    """The file behind a SQLite URL, or None (another backend, or an in-memory database)."""
    url = make_url(url) if isinstance(url, str) else url
    if url.get_backend_name() != "sqlite" or not url.database or url.database == ":memory:":
        return None
    return Path(url.database)


def display_url(url: str) -> str:
    """The URL as shown to users: a SQLite file by its path, a server URL without its password."""
    path = sqlite_path(url)
    return str(path) if path is not None else make_url(url).render_as_string(hide_password=True)


def _check_sqlite_location(path: Path) -> None:
    """Refuse, with a one-line reason, a SQLite file that cannot be created or written."""
    fix = "; choose another --db"
    if path.is_dir():
        raise StoreUnavailable(f"cannot use {path} as the database: it is a directory{fix}")
    parent = path.parent
    blocker = next((p for p in [parent, *parent.parents] if p.exists()), None)
    if blocker is not None and not blocker.is_dir():
        raise StoreUnavailable(f"cannot create the database {path}: {blocker} is a file, not a folder{fix}")
    if not parent.exists():
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreUnavailable(
                f"cannot create the folder {parent} for the database: {exc.strerror or exc}{fix}"
            ) from None
    if path.exists():
        if not os.access(path, os.R_OK | os.W_OK):
            raise StoreUnavailable(f"cannot write the database {path}: permission denied{fix}")
    elif not os.access(parent, os.W_OK | os.X_OK):
        raise StoreUnavailable(f"cannot create the database {path}: the folder {parent} is not writable{fix}")


def make_engine(url: str, *, foreign_keys: bool = True, pool: bool = True) -> Engine:
    """A SQLAlchemy engine for ``url`` (see :func:`resolve_url`), SQLite set up for many writers.

    ``foreign_keys=False`` is for migrations only: SQLite's batch mode copies and drops tables,
    which with foreign keys on would cascade-delete the rows that point at them.
    """
    parsed = make_url(url)
    is_sqlite = parsed.get_backend_name() == "sqlite"
    if is_sqlite and sqlite_path(parsed) is None:
        # Each connection would see its own empty database: nothing could be shared or kept.
        raise StoreUnavailable("an in-memory SQLite database cannot hold a store; give a file path")
    path = sqlite_path(parsed)
    if path is not None:
        _check_sqlite_location(path)
    kwargs: dict = {}
    if not pool:
        kwargs["poolclass"] = NullPool
    if is_sqlite:
        kwargs["connect_args"] = {"timeout": BUSY_TIMEOUT_MS / 1000}
    try:
        engine = sa.create_engine(parsed, **kwargs)
    except (ArgumentError, ImportError) as exc:
        raise StoreUnavailable(f"cannot open the database {display_url(url)}: {exc}") from None
    if is_sqlite:
        _install_sqlite_setup(engine, foreign_keys=foreign_keys)
    return engine


def _install_sqlite_setup(engine: Engine, *, foreign_keys: bool) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection, _record) -> None:
        # Autocommit at the driver, so that SQLAlchemy's "begin" below decides how each
        # transaction starts (the sqlite3 module would otherwise issue its own deferred BEGIN).
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
        cursor.execute("PRAGMA journal_mode = WAL")
        cursor.execute("PRAGMA synchronous = NORMAL")  # durable in WAL mode except on power loss
        cursor.execute(f"PRAGMA foreign_keys = {'ON' if foreign_keys else 'OFF'}")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn) -> None:
        write = conn.get_execution_options().get(WRITE_OPTION, False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if write else "BEGIN")


def write_engine(engine: Engine) -> Engine:
    """The same engine (and pool) whose transactions take SQLite's write lock when they begin."""
    return engine.execution_options(**{WRITE_OPTION: True})


def is_locked_error(exc: BaseException) -> bool:
    """True for SQLite's "database is locked" (SQLITE_BUSY) and "database table is locked"."""
    if not isinstance(exc, OperationalError):
        return False
    text = str(getattr(exc, "orig", exc)).lower()
    return "database is locked" in text or "database table is locked" in text


def retry_on_locked(fn: Callable[[], T], *, retries: int = LOCK_RETRIES, base_delay: float = 0.05) -> T:
    """``fn()``, rerun with jittered exponential backoff while SQLite reports a lock.

    ``fn`` must be one whole transaction (begin to commit), so that rerunning it is safe.
    """
    for attempt in range(retries + 1):
        try:
            return fn()
        except OperationalError as exc:
            if not is_locked_error(exc):
                raise
            if attempt == retries:
                raise StoreError(
                    f"the database stayed locked through {retries + 1} attempts: another process "
                    "holds a long write transaction; try again when it has finished"
                ) from exc
            time.sleep(base_delay * (2**attempt) * (0.5 + random.random()))
    raise AssertionError("unreachable")  # pragma: no cover


def connection_error(url: str, exc: DBAPIError) -> StoreUnavailable:
    """A one-line error for a database that could not be opened at all."""
    reason = str(getattr(exc, "orig", exc)).strip().splitlines()[0]
    return StoreUnavailable(f"cannot open the database {display_url(url)}: {reason}")
