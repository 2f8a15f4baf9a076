"""``peecctl sensitivity``: runs evaluated with r_sh or rho pinned at several values, and the sigma analysis.

The analyses live in :mod:`peecctl.core.experiments.sensitivity`; this module parses options, reports
progress on stderr and renders the results (Rich tables, ``--json``, ``--out`` markdown).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from peecctl.commands._common import (
    CHECKPOINT_HELP,
    DbOption,
    JsonFlag,
    check_held_out,
    open_store,
    print_json,
    render,
    resolve_device,
    set_threads,
)
from peecctl.core.foundation.errors import UsageError

app = typer.Typer(
    help="Sensitivity analyses: metrics against the shooting radius or speed ratio, and the uncertainty sigma.",
    no_args_is_help=True,
)

Runs = Annotated[list[str], typer.Argument(metavar="RUNS...", help="Runs: ids, unique id prefixes or names.")]
Episodes = Annotated[int | None, typer.Option("--episodes", help="Held-out episodes per value (default: evaluation.episodes, 500).")]
EvalSeed = Annotated[int | None, typer.Option("--eval-seed", help="The evaluation seed (default: evaluation.seed).")]
Checkpoint = Annotated[str, typer.Option("--checkpoint", help=CHECKPOINT_HELP)]
Force = Annotated[bool, typer.Option("--force", help="Evaluate again even when the evaluation set is stored (replaces it).")]
Device = Annotated[str, typer.Option("--device", help="cpu, cuda or auto.")]
Out = Annotated[Path | None, typer.Option("--out", "-o", metavar="FILE.md", help="Write a markdown report; figures go to <stem>_files/ beside it.")]
EvalOverrides = Annotated[list[str] | None, typer.Option("--set", help="An evaluation override as in `peecctl eval --set`, e.g. evaluation.query=sampled (repeatable).")]


def _announce(text: str) -> None:
    typer.echo(text, err=True)


def _sweep(ctx: typer.Context, name: str, runs: list[str], values: str | None, episodes, eval_seed, checkpoint,
           force, device, out, db, as_json, overrides) -> None:
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.experiments.sensitivity import (
        analyze_sweep,
        collect_sweep,
        parameter,
        parse_values,
    )
    from peecctl.core.report.sensitivity_page import sweep_json, write_sweep_report
    from peecctl.core.store.engine import display_url

    param = parameter(name)
    parsed = parse_values(values, param)
    check_held_out(episodes, eval_seed, out)
    device = resolve_device(device)
    store = open_store(ctx, db)
    run_ids = [store.resolve_run(r) for r in runs]
    sweep = collect_sweep(store, run_ids, param, parsed, episodes=episodes, eval_seed=eval_seed,
                          checkpoint=checkpoint, force=force, device=device, prepare=set_threads,
                          announce=None if as_json else _announce, overrides=overrides or ())
    result = analyze_sweep(sweep)
    files = write_sweep_report(result, out, source=display_url(store.url)) if out is not None else []
    if as_json:
        print_json(sweep_json(result, files))
    else:
        table = result.per_value.pivot_table(index=["model", "value"], columns="metric", values="display",
                                             aggfunc="first", sort=False)
        rows = [{"model": model, param.symbol: f"{value:g}", **{m: table.loc[(model, value), m]
                                                                for m in ("P_win", "C_ratio", "D_comm", "BIAC")}}
                for model, value in table.index]
        render(rows, as_json=False, title=f"metrics per {param.symbol}")
        rows = [{"metric": r["metric"], "model": r["model"], "n": r["n"], "slope": r["slope"], "R2": r["r2"],
                 "p": r["p_raw"], "FDR p": r["p_fdr"], "significant": "yes" if r["significant"] else "",
                 "note": r["reason"] or ""} for r in result.regressions.to_dict("records")]
        render(rows, as_json=False, title=f"OLS on {param.symbol} (FDR across models, per metric)")
        for note in sweep.notes:
            typer.echo(f"note: {note}", err=True)
    evaluated = int(sweep.eval_sets["evaluated"].sum())
    typer.echo(f"{evaluated} evaluation set(s) evaluated, {len(sweep.eval_sets) - evaluated} reused from the store"
               + (f"; wrote {files[0]} and {len(files) - 1} figure(s) in {files[1].parent}" if len(files) > 1 else
                  f"; wrote {files[0]}" if files else ""), err=True)


@app.command("shooting-radius")
def shooting_radius(
    ctx: typer.Context,
    runs: Runs,
    values: Annotated[str | None, typer.Option("--values", metavar="V1,V2,...", help="Shooting radii r_sh (m) to pin (default: 25,50,75,100).")] = None,
    episodes: Episodes = None,
    eval_seed: EvalSeed = None,
    checkpoint: Checkpoint = "latest",
    force: Force = False,
    set_: EvalOverrides = None,
    device: Device = "cpu",
    out: Out = None,
    db: DbOption = None,
    as_json: JsonFlag = False,
) -> None:
    """Evaluate RUNS with r_sh pinned at each value; regress P_win, C_ratio, D_comm and BIAC on r_sh.

    Each value's records are stored as their own evaluation set
    (heldout-n500-s20240601+game.shooting_radius=25, ...) and reused by later calls unless --force.
    """
    _sweep(ctx, "shooting-radius", runs, values, episodes, eval_seed, checkpoint, force, device, out, db, as_json, set_)


@app.command("speed-ratio")
def speed_ratio(
    ctx: typer.Context,
    runs: Runs,
    values: Annotated[str | None, typer.Option("--values", metavar="V1,V2,...", help="Speed ratios rho = v_e/v_p to pin (default: 0.5,1,2,3,4).")] = None,
    episodes: Episodes = None,
    eval_seed: EvalSeed = None,
    checkpoint: Checkpoint = "latest",
    force: Force = False,
    set_: EvalOverrides = None,
    device: Device = "cpu",
    out: Out = None,
    db: DbOption = None,
    as_json: JsonFlag = False,
) -> None:
    """Evaluate RUNS with rho pinned at each value; regress P_win, C_ratio, D_comm and BIAC on rho."""
    _sweep(ctx, "speed-ratio", runs, values, episodes, eval_seed, checkpoint, force, device, out, db, as_json, set_)


@app.command("uncertainty")
def uncertainty(
    ctx: typer.Context,
    run: Annotated[str, typer.Argument(metavar="RUN", help="The run: its id, a unique prefix, or its name.")],
    window: Annotated[int, typer.Option("--window", help="Steps before each query / control step.")] = 20,
    control: Annotated[str, typer.Option("--control", help="Control steps: quiet (no query within --window steps either side) or generic (any step without a query).")] = "quiet",
    queries: Annotated[str, typer.Option("--queries", help="Query windows: all (every query) or first (the first query of each burst: no query in the --window steps before it).")] = "all",
    seed: Annotated[int, typer.Option("--seed", help="Seed of the control-step draw.")] = 0,
    eval_set: Annotated[str | None, typer.Option("--eval-set", metavar="ID", help="Analyse this stored evaluation set instead of the held-out one.")] = None,
    episodes: Episodes = None,
    eval_seed: EvalSeed = None,
    checkpoint: Checkpoint = "latest",
    force: Force = False,
    set_: EvalOverrides = None,
    device: Device = "cpu",
    out: Out = None,
    db: DbOption = None,
    as_json: JsonFlag = False,
) -> None:
    """The paper's sigma analysis on RUN's held-out records (evaluated first when not stored).

    sigma over the --window steps before each query vs before control steps, the OLS of sigma
    on the step position for both (FDR across the two), and the OLS of the opponent model's
    prediction error on sigma and on t - t0 (FDR across the two).
    """
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.experiments.runs import stored_runs
    from peecctl.core.experiments.sensitivity import (
        CONTROLS,
        QUERY_ANCHORS,
        held_out_records,
        uncertainty_analysis,
    )
    from peecctl.core.report.sensitivity_page import uncertainty_json, write_uncertainty_report
    from peecctl.core.store.engine import display_url

    if window < 1:
        raise UsageError("--window must be at least 1 step")
    if control not in CONTROLS:
        raise UsageError(f"--control {control!r}: choose {' or '.join(CONTROLS)}")
    if queries not in QUERY_ANCHORS:
        raise UsageError(f"--queries {queries!r}: choose {' or '.join(QUERY_ANCHORS)}")
    if seed < 0:
        raise UsageError("--seed must be >= 0")
    if eval_set is not None and (episodes is not None or eval_seed is not None or force or set_):
        raise UsageError("--eval-set names stored records: drop --episodes, --eval-seed, --set and --force")
    check_held_out(episodes, eval_seed, out)
    device = resolve_device(device)
    store = open_store(ctx, db)
    run_id = store.resolve_run(run)
    if eval_set is not None:
        stored = set(store.eval_sets(run_id)["eval_set"])
        if eval_set not in stored:
            known = ", ".join(sorted(stored)) or "none"
            raise UsageError(f"run {run_id} has no evaluation set {eval_set!r}; it has {known}")
        (info,) = stored_runs(store, [run_id], checkpoint=None)
        records, evaluated = store.episodes(run_id, eval_set=eval_set), False
    else:
        (info,) = stored_runs(store, [run_id], checkpoint)
        if not info.config.agents.pursuer.opponent_model.enabled:
            raise UsageError(f"run {run_id} ({info.label}) has no pursuer opponent model "
                             "(agents.pursuer.opponent_model.enabled = false): it predicts no sigma")
        eval_set, records, evaluated = held_out_records(
            store, info, set_ or (), episodes=episodes, eval_seed=eval_seed, checkpoint=checkpoint, force=force,
            device=device, prepare=set_threads, announce=None if as_json else _announce)
    try:
        result = uncertainty_analysis(records, window=window, control=control, seed=seed, queries=queries)
    except UsageError as exc:
        raise UsageError(f"run {run_id} ({info.label}): {exc}") from None
    result.info, result.eval_set = info, eval_set
    files = write_uncertainty_report(result, out, source=display_url(store.url)) if out is not None else []
    if as_json:
        print_json({**uncertainty_json(result, files), "evaluated": evaluated})
    else:
        rows = [{"regression": f"sigma ~ position, {r['model']}", "n": r["n"], "slope": r["slope"], "R2": r["r2"],
                 "p": r["p_raw"], "FDR p": r["p_fdr"], "note": r["reason"] or ""}
                for r in result.trend.to_dict("records")]
        rows += [{"regression": f"error ~ {r['model']}", "n": r["n"], "slope": r["slope"], "R2": r["r2"],
                  "p": r["p_raw"], "FDR p": r["p_fdr"], "note": r["reason"] or ""}
                 for r in result.error.to_dict("records")]
        render(rows, as_json=False, title=f"uncertainty of {info.label} ({run_id}) on {eval_set}: "
               f"{result.counts['query_windows']} query / {result.counts['control_windows']} control windows")
    typer.echo(("evaluated " if evaluated else "reused ") + f"{eval_set}"
               + (f"; wrote {files[0]} and {len(files) - 1} figure(s) in {files[1].parent}" if files else ""),
               err=True)
