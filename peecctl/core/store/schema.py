"""Schema versions of runs.db: which revision a database is at, and upgrading it (Alembic).

Alembic runs programmatically from the migrations shipped inside the package; no alembic.ini.
A database's revision is in its ``alembic_version`` table. Opening a store compares it with
the newest revision this peecctl knows (the head):

- no tables at all: a new database, created at the head;
- at the head: opened;
- an older revision: refused, ``peecctl db upgrade`` fixes it;
- a revision this peecctl does not know: written by a newer peecctl, refused.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.exc import DatabaseError

from peecctl.core.foundation.errors import SchemaVersionError
from peecctl.core.store.engine import (
    connection_error,
    display_url,
    make_engine,
    retry_on_locked,
    sqlite_path,
    write_engine,
)

MIGRATIONS = Path(__file__).parent / "migrations"
_PG_MIGRATION_LOCK = 0x7065_6563  # "peec": serialises concurrent upgrades on PostgreSQL


def alembic_config(url: str, connection: Connection | None = None) -> Config:
    """An Alembic config over the packaged migrations; ``connection`` is used when given."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    cfg.attributes["connection"] = connection
    return cfg


def _script() -> ScriptDirectory:
    return ScriptDirectory.from_config(alembic_config("sqlite://"))


def head_revision() -> str:
    """The newest schema revision this peecctl knows."""
    return _script().get_current_head()


def known_revisions() -> list[str]:
    """Every revision this peecctl knows, oldest first."""
    return [s.revision for s in reversed(list(_script().walk_revisions()))]


@dataclass(frozen=True)
class SchemaState:
    """Where a database stands: ``state`` is one of missing, empty, current, behind, ahead, foreign."""

    url: str
    revision: str | None
    head: str
    state: str

    def as_dict(self) -> dict:
        return {"database": display_url(self.url), "revision": self.revision, "head": self.head,
                "state": self.state}


def _current_revision(conn: Connection) -> tuple[str | None, bool]:
    """(revision, whether the database has any tables at all)."""
    revision = MigrationContext.configure(conn).get_current_revision()
    has_tables = bool(sa.inspect(conn).get_table_names())
    return revision, has_tables


def schema_state(engine: Engine, url: str) -> SchemaState:
    """Read (never change) the schema revision of the database behind ``engine``.

    ``state``: missing (no such SQLite file yet), empty, current, behind, ahead, or foreign
    (tables, but no peecctl revision).
    """
    path = sqlite_path(url)
    if path is not None and not path.exists():
        return SchemaState(url, None, head_revision(), "missing")
    def read():
        with engine.connect() as conn:
            return _current_revision(conn)

    try:
        # another process may be creating the schema right now: wait for its lock like a writer
        revision, has_tables = retry_on_locked(read)
    except DatabaseError as exc:  # OperationalError, or 'file is not a database'
        raise connection_error(url, exc) from None
    head = head_revision()
    if revision is None:
        state = "foreign" if has_tables else "empty"
    elif revision == head:
        state = "current"
    elif revision in known_revisions():
        state = "behind"
    else:
        state = "ahead"
    return SchemaState(url, revision, head, state)


def check_schema(state: SchemaState, db_hint: str) -> None:
    """Raise the error that tells the user how to fix a database not at the head."""
    where = display_url(state.url)
    if state.state == "behind":
        raise SchemaVersionError(
            f"{where} is at schema version {state.revision}, this peecctl needs {state.head}: "
            f"run `peecctl db upgrade{db_hint}` (back up the file first if it matters)"
        )
    if state.state == "ahead":
        raise SchemaVersionError(
            f"{where} is at schema version {state.revision}, written by a newer peecctl "
            f"(this one knows up to {state.head}): upgrade peecctl to read it"
        )
    if state.state in ("missing", "empty"):
        raise SchemaVersionError(f"{where} has no peecctl tables yet: run `peecctl db upgrade{db_hint}` to create them")
    if state.state == "foreign":
        raise SchemaVersionError(
            f"{where} has tables but no peecctl schema version: it is not a peecctl runs.db; "
            "choose another --db"
        )


def upgrade(url: str, revision: str = "head") -> tuple[str | None, str]:
    """Migrate the database at ``url`` to ``revision`` in one transaction; (from, to) revisions.

    On SQLite the transaction holds the write lock from its first statement, so processes that
    open a new runs.db at the same moment create it once; the others find it at the head.
    """
    engine = make_engine(url, foreign_keys=False, pool=False)
    try:
        def attempt() -> tuple[str | None, str]:
            with write_engine(engine).begin() as conn:
                if conn.dialect.name == "postgresql":
                    conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_MIGRATION_LOCK})
                before, has_tables = _current_revision(conn)
                if before is None and has_tables:
                    raise SchemaVersionError(
                        f"{display_url(url)} has tables but no peecctl schema version: it is not a "
                        "peecctl runs.db; choose another --db"
                    )
                if before is not None and before not in known_revisions():
                    raise SchemaVersionError(
                        f"{display_url(url)} is at schema version {before}, written by a newer "
                        "peecctl: upgrade peecctl instead"
                    )
                command.upgrade(alembic_config(url, conn), revision)
                after = MigrationContext.configure(conn).get_current_revision()
                return before, after

        try:
            return retry_on_locked(attempt)
        except DatabaseError as exc:  # OperationalError, or 'file is not a database'
            raise connection_error(url, exc) from None
    finally:
        engine.dispose()


__all__ = [
    "SchemaState",
    "alembic_config",
    "check_schema",
    "head_revision",
    "known_revisions",
    "schema_state",
    "upgrade",
]
