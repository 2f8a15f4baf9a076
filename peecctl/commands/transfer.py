"""``peecctl export`` and ``peecctl import``: runs moved between stores as one bundle file."""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated

import typer

from peecctl.commands._common import DbOption, JsonFlag, open_store, print_json, render
from peecctl.core.experiments.runs import select_runs
from peecctl.core.foundation.errors import UsageError
from peecctl.core.store.bundle import export_bundle, import_bundle
from peecctl.core.store.engine import display_url


class ExportFormat(str, enum.Enum):
    bundle = "bundle"
    tensorboard = "tensorboard"
    mlflow = "mlflow"


def export(
    ctx: typer.Context,
    runs: Annotated[list[str] | None, typer.Argument(metavar="RUNS...", help="Runs: ids, unique id prefixes or names.")] = None,
    experiment: Annotated[str | None, typer.Option("--experiment", help="Every run of this experiment.")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", metavar="FILE|DIR", help="The bundle to write (replaced if it exists); with --format tensorboard, the folder of event files.")] = None,
    with_checkpoints: Annotated[bool, typer.Option("--with-checkpoints", help="Put the runs' checkpoint files in the bundle too (verified by sha256).")] = False,
    no_series: Annotated[bool, typer.Option("--no-series", help="Leave out every episode's per-step series (sigma, estimate errors, t - t0; about nine tenths of a bundle): only the uncertainty analysis reads them.")] = False,
    fmt: Annotated[ExportFormat, typer.Option("--format", help="bundle (for peecctl import), tensorboard (event files) or mlflow (a tracking store).")] = ExportFormat.bundle,
    tracking_uri: Annotated[str | None, typer.Option("--tracking-uri", metavar="URI", help="--format mlflow: the MLflow tracking store, a database URI such as sqlite:///mlflow.db.")] = None,
    db: DbOption = None,
    as_json: JsonFlag = False,
) -> None:
    """Write runs into one bundle file that `peecctl import` merges into another store, or into
    TensorBoard event files or an MLflow tracking store.

    The bundle holds the runs' records, configs, curves, every stored episode set (held-out,
    panel, cross-play, sensitivity) and artifact rows; with --with-checkpoints the checkpoint
    files too. A name ending .gz writes it gzip-compressed. The same runs export to the same bytes.
    """
    if fmt is ExportFormat.mlflow:
        if tracking_uri is None:
            raise UsageError("--format mlflow needs --tracking-uri URI (e.g. sqlite:///mlflow.db)")
        if out is not None:
            raise UsageError("--format mlflow writes to --tracking-uri: drop --out")
    elif tracking_uri is not None:
        raise UsageError("--tracking-uri is for --format mlflow")
    elif out is None:
        raise UsageError("say where the bundle goes: --out FILE (e.g. --out runs.bundle.db)"
                         if fmt is ExportFormat.bundle else "say where the event files go: --out DIR")
    if (with_checkpoints or no_series) and fmt is not ExportFormat.bundle:
        flag = "--with-checkpoints" if with_checkpoints else "--no-series"
        raise UsageError(f"{flag} is for bundles: drop it or --format")
    if not runs and experiment is None:
        raise UsageError("say which runs to export: RUN [RUN ...] or --experiment NAME")
    if runs and experiment is not None:
        raise UsageError("give runs or --experiment, not both")
    store = open_store(ctx, db)
    run_ids = select_runs(store, experiment=experiment, runs=runs) if experiment is not None else \
        select_runs(store, runs=list(runs))
    if fmt is not ExportFormat.bundle:
        # lazy: the trackers' packages and matplotlib load only for these formats
        from peecctl.core.report.trackers import export_mlflow, export_tensorboard

        rows = (export_tensorboard(store, run_ids, out) if fmt is ExportFormat.tensorboard
                else export_mlflow(store, run_ids, tracking_uri))
        if as_json:
            print_json(rows)
        else:
            render(rows, as_json=False, title=f"{fmt.value}: {out or tracking_uri}", whole=("run",))
        return
    written = export_bundle(store, run_ids, out, with_checkpoints=with_checkpoints,
                            keep_series=() if no_series else None)
    if as_json:
        print_json(written)
    else:
        typer.echo(f"wrote {len(written['runs'])} run(s) to {written['file']} ({written['bytes']:,} bytes, "
                   f"{written['checkpoints']} checkpoint file(s))")


def import_(
    ctx: typer.Context,
    bundles: Annotated[list[Path], typer.Argument(metavar="FILE...", help="Bundles written by `peecctl export` (or any runs.db), .gz ones too.")],
    db: DbOption = None,
    as_json: JsonFlag = False,
) -> None:
    """Merge bundles' runs into the store, each bundle in one transaction, in the order given.

    Run ids are kept. A run already there with the same content is left as it is, so importing
    a bundle twice changes nothing; a run whose id is there with other content is refused, and
    nothing of that bundle is written (the bundles before it stay imported). A bundle of an
    older schema is migrated (on a copy) first.
    """
    missing = [str(b) for b in bundles if not b.is_file()]
    if missing:
        raise UsageError(f"no bundle at {', '.join(missing)}: nothing imported; give the files `peecctl export --out` wrote")
    store = open_store(ctx, db, create=True)
    rows = []
    for bundle in bundles:
        these = import_bundle(store, bundle)
        rows.extend(these)
        if not as_json:
            render(these, as_json=False, title=f"{bundle} into {display_url(store.url)}", whole=("id",))
    if as_json:
        print_json(rows)
        return
    new = sum(r["imported"] for r in rows)
    typer.echo(f"imported {new} run(s); {len(rows) - new} already there, the same", err=True)
