"""Alembic's environment for runs.db: the connection comes from :func:`peecctl.core.store.upgrade`.

Run programmatically (no alembic.ini): the caller puts an open connection, already inside a
write transaction, in ``config.attributes["connection"]``. Developers generating a new revision
can instead set ``sqlalchemy.url`` (see docs/store.md).
"""

from __future__ import annotations

from alembic import context

from peecctl.core.store.engine import make_engine
from peecctl.core.store.models import Base

config = context.config
target_metadata = Base.metadata


def _configure(**kwargs) -> None:
    context.configure(
        target_metadata=target_metadata,
        # SQLite cannot ALTER most things in place; batch mode copies the table instead.
        render_as_batch=True,
        compare_type=True,
        **kwargs,
    )


def run_offline() -> None:
    _configure(url=config.get_main_option("sqlalchemy.url"), literal_binds=True)
    with context.begin_transaction():
        context.run_migrations()


def run_online() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection=connection)
        with context.begin_transaction():
            context.run_migrations()
        return
    engine = make_engine(config.get_main_option("sqlalchemy.url"), foreign_keys=False, pool=False)
    with engine.begin() as connection:
        _configure(connection=connection)
        with context.begin_transaction():
            context.run_migrations()
    engine.dispose()


if context.is_offline_mode():
    run_offline()
else:
    run_online()
