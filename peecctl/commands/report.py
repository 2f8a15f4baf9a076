"""``peecctl report``: a markdown report (Table 1, significance, seeds, training dynamics, trajectories) from the store."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from peecctl.commands._common import DbOption, JsonFlag, open_store, print_json, render


def report(
    ctx: typer.Context,
    experiment: Annotated[
        str | None, typer.Option("--experiment", "-e", metavar="NAME", help="Report every run of this experiment.")
    ] = None,
    runs: Annotated[
        str | None,
        typer.Option("--runs", metavar="R1,R2,...", help="Report these runs (ids, id prefixes or names), in this order."),
    ] = None,
    reference: Annotated[
        str | None,
        typer.Option("--reference", metavar="RUN_OR_METHOD",
                     help="The model the others are tested against: a run, or a method with one selected run "
                          "(default: the shadow run, else the first)."),
    ] = None,
    eval_set: Annotated[
        str | None,
        typer.Option("--eval-set", metavar="ID",
                     help="Evaluation set of every run (default: per run the set with the most episodes)."),
    ] = None,
    out: Annotated[
        Path, typer.Option("--out", "-o", metavar="FILE", help="Markdown file to write; figures go to <stem>_files/ beside it.")
    ] = Path("report.md"),
    db: DbOption = None,
    as_json: JsonFlag = False,
) -> None:
    """Write a markdown report of the runs: Table 1, tests against the reference, a summary, the aggregate
    over seeds, training dynamics (validation curves with learning phases, cumulative rewards), figures."""
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.experiments.evaluation import replay_trajectories
    from peecctl.core.report import (
        build_report,
        check_output,
        check_selection,
        parse_run_list,
        report_json,
        select_runs,
        write_report,
    )

    check_selection(experiment, runs)
    refs = parse_run_list(runs) if runs is not None else None
    check_output(out)
    store = open_store(ctx, db)
    run_ids = select_runs(store, experiment=experiment, runs=refs)
    result = build_report(store, run_ids, reference=reference, eval_set=eval_set)
    # Trajectories replay the reference's stored episodes with its policies: only a trained run has them.
    replay = None
    if len(store.artifacts(result.reference.run_id, kind="checkpoint")["step"].dropna()):
        replay = lambda run_id, episodes: replay_trajectories(store, run_id, episodes)  # noqa: E731
    files = write_report(result, out, trajectories=replay)
    if as_json:
        print_json(report_json(result, files))
    else:
        # A glance at the headline columns; the markdown (and --json) has everything.
        rows = [{"model": m.label + (" (ref)" if m.reference else ""), "episodes": m.episodes,
                 **{k: result.metrics[m.label][k].display() for k in ("P_win", "P_shot", "P_timeout")}}
                for m in result.models]
        render(rows, as_json=False, title=f"{result.title} (reference {result.reference.label})")
    figures = len(files) - 1
    typer.echo(f"wrote {files[0]}" + (f" and {figures} figure(s) in {files[1].parent}" if figures else ""), err=True)
