"""``peecctl report``: a markdown report (Table 1, significance, seeds, training dynamics, trajectories) from the store."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from peecctl.commands._common import DbOption, JsonFlag, open_store, print_json, render
from peecctl.core.foundation.errors import UsageError


def report(
    ctx: typer.Context,
    experiment: Annotated[
        str | None, typer.Option("--experiment", "-e", metavar="NAME",
                                  help="Report every run of this experiment; reproductions may be several, "
                                       "comma-separated (reproduce-quick,reproduce-default): one page.")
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
    if experiment is not None and experiment.startswith("reproduce-"):
        if reference is not None or eval_set is not None:
            raise UsageError("a reproduction's report has its own tests and sets: drop --reference and --eval-set")
        reproductions = _reproductions(experiment)
        _reproduction_report(open_store(ctx, db), reproductions, out, as_json)
        return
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


def _reproductions(text: str) -> list[str]:
    """``reproduce-quick,reproduce-default`` -> the names, each a reproduction's, none twice."""
    names = [name.strip() for name in text.split(",")]
    wrong = [name for name in names if not name.startswith("reproduce-")]
    if wrong or len(set(names)) != len(names):
        raise UsageError(f"--experiment {text!r}: several experiments must be distinct reproductions "
                         "(reproduce-quick,reproduce-default)")
    return names


def _reproduction_report(store, experiments: list[str], out: Path, as_json: bool) -> None:
    """The results report of ``peecctl reproduce`` experiments (one page), from what the store holds
    (nothing is trained; a missing held-out evaluation or panel cell is played from the run's checkpoint)."""
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.commands.reproduce import budget_config, print_results
    from peecctl.core.experiments.reproduction import analyse, plan_of_experiment
    from peecctl.core.report.reproduce_page import results_json, write_results_report
    from peecctl.core.store.engine import display_url

    announce = None if as_json else (lambda text: typer.echo(text, err=True))
    results = [analyse(store, plan_of_experiment(store, name, budget_config), announce=announce)
               for name in experiments]
    files = write_results_report(results, out, source=display_url(store.url))
    if as_json:
        data = [results_json(r, files) for r in results]
        print_json(data[0] if len(data) == 1 else data)
    else:
        for r in results:
            print_results(r)
    typer.echo(f"wrote {files[0]}, {len(files) - 2} figure(s) and {files[-1]}", err=True)
