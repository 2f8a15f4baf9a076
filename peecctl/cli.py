"""The root ``peecctl`` command: registers one sub-app per noun and the verbs."""

from __future__ import annotations

from typing import Annotated

import click
import typer
from typer.core import TyperGroup

from peecctl import __version__
from peecctl.commands import ablate, config_cmd, eval_cmd, runs, sensitivity, simulate, transfer
from peecctl.commands import crossplay as crossplay_cmd
from peecctl.commands import db as db_cmd
from peecctl.commands import exploit as exploit_cmd
from peecctl.commands import panel as panel_cmd
from peecctl.commands import report as report_cmd
from peecctl.commands import reproduce as reproduce_cmd
from peecctl.commands import train as train_cmd
from peecctl.commands._common import AppState
from peecctl.core.foundation.errors import PeecError


class PeecGroup(TyperGroup):
    """Turns every PeecError raised below into ``Error: ...`` on stderr and its exit code."""

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except PeecError as exc:
            typer.echo(f"Error: {exc}", err=True)
            raise typer.Exit(exc.exit_code) from None


app = typer.Typer(
    cls=PeecGroup,
    name="peecctl",
    help="Pursuit-evasion games with communication under threat: simulate, train, evaluate, report.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"peecctl {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    ctx: typer.Context,
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
    db: Annotated[
        str,
        typer.Option("--db", envvar="PEECCTL_DB", metavar="PATH_OR_URL",
                     help="The experiment store: a SQLite path or a SQLAlchemy URL (postgresql://...)."),
    ] = "runs.db",
    artifacts: Annotated[
        str | None,
        typer.Option("--artifacts", envvar="PEECCTL_ARTIFACTS", metavar="DIR",
                     help="Folder of checkpoints (default: artifacts/ beside the database)."),
    ] = None,
) -> None:
    """peecctl: the SHADOW paper's PEEC game and experiments, one command each."""
    ctx.obj = AppState(db=db, artifacts=artifacts)


app.add_typer(config_cmd.app, name="config")
app.add_typer(runs.app, name="runs")
app.add_typer(db_cmd.app, name="db")
app.command("simulate")(simulate.simulate)
app.command("report")(report_cmd.report)
app.command("train")(train_cmd.train)
app.command("eval")(eval_cmd.evaluate_run)
app.command("crossplay")(crossplay_cmd.crossplay)
app.command("panel")(panel_cmd.panel)
app.command("exploit")(exploit_cmd.exploit)
app.command("reproduce")(reproduce_cmd.reproduce)
app.add_typer(sensitivity.app, name="sensitivity")
app.add_typer(ablate.app, name="ablate")
app.command("export")(transfer.export)
app.command("import")(transfer.import_)


def main() -> None:
    app()
