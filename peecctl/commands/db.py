"""``peecctl db``: the experiment store's schema version, and upgrading it."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from peecctl.commands._common import DbOption, JsonFlag, open_store, render
from peecctl.core.store.engine import display_url
from peecctl.core.store.schema import check_schema

app = typer.Typer(help="The experiment store's schema: status and upgrades.", no_args_is_help=True)


@app.command("status")
def status(ctx: typer.Context, db: DbOption = None, as_json: JsonFlag = False) -> None:
    """Print the database's schema version and the one this peecctl needs."""
    store = open_store(ctx, db, check=False)
    render([store.schema().as_dict()], as_json=as_json, title="runs.db schema")


@app.command("upgrade")
def upgrade(ctx: typer.Context, db: DbOption = None, as_json: JsonFlag = False) -> None:
    """Migrate the database to this peecctl's schema (a missing database is created).

    Runs in one transaction: a failed upgrade leaves the database as it was.
    """
    store = open_store(ctx, db, create=True, check=False)
    state = store.schema()
    if state.state in ("ahead", "foreign"):
        check_schema(state, store.db_hint)
    before, after = store.upgrade()
    render(
        [{"database": display_url(store.url), "from": before, "to": after, "changed": before != after}],
        as_json=as_json,
        title="runs.db upgraded" if before != after else "runs.db already current",
    )


@app.command("backup")
def backup(
    ctx: typer.Context,
    dest: Annotated[Path, typer.Argument(help="The new file to write the copy to.")],
    db: DbOption = None,
    as_json: JsonFlag = False,
) -> None:
    """Copy a SQLite runs.db to DEST, consistently even while runs write (not the artifacts)."""
    store = open_store(ctx, db)
    written = store.backup(dest)
    render([{"database": display_url(store.url), "backup": str(written), "bytes": written.stat().st_size}],
           as_json=as_json, title="runs.db backed up")
