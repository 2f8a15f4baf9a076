"""``peecctl runs``: list, inspect, export and clean up the runs in the experiment store."""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Annotated

import typer

from peecctl.commands._common import (
    ArtifactsOption,
    DbOption,
    JsonFlag,
    open_store,
    print_json,
    render,
)
from peecctl.core.foundation.errors import UsageError
from peecctl.core.store.engine import display_url
from peecctl.core.store.export import (
    frame_records,
    frame_to_csv,
    frame_to_json,
    plain_value,
    write_frame,
)
from peecctl.core.store.lifecycle import REAP_GRACE_S

app = typer.Typer(help="List, inspect, export and remove runs of the experiment store.", no_args_is_help=True)

RunRef = Annotated[str, typer.Argument(metavar="RUN", help="A run id, a unique prefix of it, or the run's name.")]
OutFile = Annotated[Path | None, typer.Option("--out", "-o", help="Write to this file instead of stdout.")]
# What `runs list` shows (and --sort takes); --json has every field of the run besides.
LIST_COLUMNS = ["id", "name", "experiment", "method", "status", "started_at", "duration_s", "episodes",
                "validation_P_win"]


class TableFormat(str, enum.Enum):
    csv = "csv"
    json = "json"
    parquet = "parquet"


class CurveFormat(str, enum.Enum):
    csv = "csv"
    json = "json"


def _short_times(record: dict) -> dict:
    """ISO times cut to the second for a table (the --json output keeps them whole)."""
    return {k: (v[:19].replace("T", " ") if isinstance(v, str) and k.endswith("_at") else v)
            for k, v in record.items()}


def _emit(frame, fmt: str, out: Path | None) -> None:
    """A frame to ``out`` in ``fmt``, or to stdout (Parquet is binary: a file only)."""
    if out is not None:
        write_frame(frame, fmt, out)
        typer.echo(f"wrote {len(frame)} rows to {out}", err=True)
    elif fmt == "parquet":
        raise UsageError("--format parquet writes a binary file: give --out FILE")
    elif fmt == "json":
        typer.echo(frame_to_json(frame), nl=False)
    else:
        typer.echo(frame_to_csv(frame), nl=False)


@app.command("list")
def list_runs(
    ctx: typer.Context,
    experiment: Annotated[str | None, typer.Option("--experiment", "-e", help="Only runs of this experiment.")] = None,
    method: Annotated[str | None, typer.Option("--method", "-m", help="Only runs of this method.")] = None,
    status: Annotated[
        str | None, typer.Option("--status", "-s", help="Only runs with this status: RUNNING, FINISHED, FAILED, KILLED.")
    ] = None,
    deleted: Annotated[bool, typer.Option("--deleted", help="Include soft-deleted runs.")] = False,
    sort: Annotated[
        str | None, typer.Option("--sort", metavar="COLUMN", help="Order by this column: " + ", ".join(LIST_COLUMNS) + ".")
    ] = None,
    desc: Annotated[bool, typer.Option("--desc", help="With --sort: largest (latest) first.")] = False,
    db: DbOption = None,
    as_json: JsonFlag = False,
) -> None:
    """List runs, oldest first: when each started, its wall time, episodes trained of its budget
    and last validation P_win (--json: these and every recorded field of each run)."""
    columns = LIST_COLUMNS + (["deleted"] if deleted else [])
    if sort is not None and sort not in columns:
        raise UsageError(f"--sort {sort!r} is not a column of the list; choose one of {', '.join(columns)}")
    if desc and sort is None:
        raise UsageError("--desc reverses --sort: give --sort COLUMN too")
    store = open_store(ctx, db)
    frame = store.runs(experiment=experiment, method=method, status=status, include_deleted=deleted,
                       with_progress=True)
    if sort is not None:  # stable, missing values last either way
        frame = frame.sort_values(sort, ascending=not desc, kind="stable", na_position="last")
    records = frame_records(frame)
    if as_json:
        print_json(records)
        return
    render([_list_row(r) for r in records], as_json=False, title=f"runs in {display_url(store.url)}",
           columns=columns, whole=("id",))


def _list_row(record: dict) -> dict:
    """A run as `runs list` shows it: times to the second, episodes as done/budget."""
    row = _short_times(record)
    if row["duration_s"] is not None:
        row["duration_s"] = round(row["duration_s"])
    if row["episodes"] is not None and row["episodes_budget"] is not None:
        row["episodes"] = f"{row['episodes']:,}/{row['episodes_budget']:,}"
    return row


@app.command("show")
def show(ctx: typer.Context, run: RunRef, db: DbOption = None, artifacts: ArtifactsOption = None,
         as_json: JsonFlag = False) -> None:
    """One run: status, timings, provenance, config, latest metrics, evaluation sets, artifacts."""
    store = open_store(ctx, db, artifacts)
    run_id = store.resolve_run(run)
    record = {k: plain_value(v) for k, v in store.run(run_id).items()}
    config = record.pop("config")
    latest = frame_records(store.latest_metrics(run_id))
    eval_sets = frame_records(store.eval_sets(run_id))
    files = frame_records(store.artifacts(run_id))
    if as_json:
        print_json({**record, "config": config, "latest_metrics": latest, "eval_sets": eval_sets,
                    "artifacts": files})
        return
    render([{"field": k, "value": v} for k, v in _short_times(record).items()], as_json=False,
           title=f"run {run_id}")
    params = store.params(run_id)
    render(frame_records(params[["key", "value"]]), as_json=False, title="config", columns=["key", "value"])
    render(latest, as_json=False, title="latest metrics", columns=["key", "step", "episode", "value"])
    render(eval_sets, as_json=False, title="evaluation sets", columns=["eval_set", "episodes"])
    shown = [{**f, "path": f["path"].removeprefix(f"{run_id}/"), "sha256": f["sha256"][:12]} for f in files]
    render(shown, as_json=False, title=f"artifacts in {store.artifacts_dir / run_id}",
           columns=["kind", "path", "step", "size", "sha256"])


@app.command("episodes")
def episodes(
    ctx: typer.Context,
    run: RunRef,
    eval_set: Annotated[str | None, typer.Option("--eval-set", help="Only this evaluation set.")] = None,
    fmt: Annotated[TableFormat, typer.Option("--format", "-f", help="csv, json, or parquet (needs --out).")] = TableFormat.csv,
    out: OutFile = None,
    db: DbOption = None,
) -> None:
    """The run's per-episode records, one row per episode with named columns."""
    store = open_store(ctx, db)
    run_id = store.resolve_run(run)
    frame = store.episodes(run_id, eval_set=eval_set)
    if not len(frame):
        where = f" in evaluation set {eval_set!r}" if eval_set else ""
        typer.echo(f"run {run_id} has no episodes{where}", err=True)
    _emit(frame, fmt.value, out)


@app.command("curve")
def curve(
    ctx: typer.Context,
    run: RunRef,
    key: Annotated[list[str] | None, typer.Option("--key", "-k", help="Only this metric key (repeatable).")] = None,
    fmt: Annotated[CurveFormat, typer.Option("--format", "-f", help="csv or json.")] = CurveFormat.csv,
    out: OutFile = None,
    db: DbOption = None,
) -> None:
    """The run's metric rows (training and validation curves): key, step, episode, value, wall_time."""
    store = open_store(ctx, db)
    run_id = store.resolve_run(run)
    frame = store.metrics(run_id, key=key or None)
    if not len(frame):
        typer.echo(f"run {run_id} has no metrics" + (f" with key {', '.join(key)}" if key else ""), err=True)
    _emit(frame, fmt.value, out)


@app.command("rm")
def rm(
    ctx: typer.Context,
    run: RunRef,
    purge: Annotated[bool, typer.Option("--purge", help="Also delete the run's artifact files (checkpoints).")] = False,
    yes: Annotated[bool, typer.Option("--yes", "-y", help="Do not ask before --purge deletes files.")] = False,
    db: DbOption = None,
    artifacts: ArtifactsOption = None,
    as_json: JsonFlag = False,
) -> None:
    """Soft-delete a run: hidden from `runs list`, its rows kept. --purge deletes its files too."""
    store = open_store(ctx, db, artifacts)
    run_id = store.resolve_run(run)
    if purge and not yes:
        count = len(store.artifacts(run_id))
        question = f"Delete run {run_id} and its {count} artifact file(s) under {store.artifacts_dir / run_id}?"
        if not typer.confirm(question, default=False, err=True):
            typer.echo("Aborted: nothing removed.", err=True)
            raise typer.Exit(1)
    removed = store.delete_run(run_id, purge=purge)
    render([{"id": run_id, "deleted": True, "purged": purge, "files_removed": len(removed)}],
           as_json=as_json, title="removed")


@app.command("reap")
def reap(
    ctx: typer.Context,
    grace: Annotated[
        float, typer.Option("--grace", min=0, help="Seconds without a heartbeat after which a run of another host counts as dead.")
    ] = REAP_GRACE_S,
    db: DbOption = None,
    as_json: JsonFlag = False,
) -> None:
    """Mark FAILED the RUNNING runs whose process is gone: on this host at once (by pid), of other
    hosts once their heartbeat is older than --grace."""
    store = open_store(ctx, db)
    reaped = [{k: plain_value(v) for k, v in row.items()} for row in store.reap(grace)]
    if not reaped and not as_json:
        typer.echo("no stale runs", err=True)
    render(reaped if as_json else [_short_times(r) for r in reaped], as_json=as_json, title="reaped runs",
           columns=["id", "name", "host", "pid", "heartbeat_at"])
