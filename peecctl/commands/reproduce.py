"""``peecctl reproduce``: SPEC 8's protocol in one command (the plan, the sweep, the analyses).

The plan lives in :mod:`peecctl.core.experiments.reproduce`, its estimates in
:mod:`peecctl.core.experiments.rates`, the analyses after the training in
:mod:`peecctl.core.experiments.reproduce_steps`; this module parses the options, prints the plan
(``--dry-run``) or runs it: the training jobs as one sweep on the chosen executor (``--resume``
skips the finished ones), then every analysis part, each reusing what the store holds.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from peecctl.commands._common import (
    JsonFlag,
    SetOverrides,
    check_held_out,
    open_store,
    print_json,
    render,
    resolve_device,
    set_threads,
)
from peecctl.core.foundation.errors import UsageError

PARTS_HELP = ("table1, ablate-opponent-model, ablate-lstm, pool, sensitivity, uncertainty, panel, exploit "
              "(default: all; a part that needs Table 1's runs adds them)")


def reproduce(
    ctx: typer.Context,
    budget: Annotated[str, typer.Option("--budget", help="quick (the quick profile), default (20,000 episodes of the default recipe) or paper (--profile paper).")] = "quick",
    seeds: Annotated[str | None, typer.Option("--seeds", metavar="S1,S2,...", help="Training seeds (default: SPEC 8's least, 0-4 at the quick budget, 0-2 at the others).")] = None,
    only: Annotated[str | None, typer.Option("--only", metavar="PART,...", help=PARTS_HELP)] = None,
    rows: Annotated[str | None, typer.Option("--rows", metavar="ROW,...", help="Table 1's rows to train, e.g. periodic-k40,no-comm,pdqn,mhppo (default: all 12; SHADOW's always).")] = None,
    executor: Annotated[str, typer.Option("--executor", help="local (processes of this machine) or ray.")] = "local",
    workers: Annotated[int | None, typer.Option("--workers", help="--executor local: processes (default: the machine's cores).")] = None,
    address: Annotated[str | None, typer.Option("--address", help="--executor ray: the cluster's address (default: start a local Ray).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue a plan that stopped: finished jobs are kept, unfinished ones continue from their last validation.")] = False,
    eval_episodes: Annotated[int, typer.Option("--eval-episodes", help="Held-out episodes of every evaluation (SPEC: 500).")] = 500,
    set_: SetOverrides = None,
    experiment: Annotated[str | None, typer.Option("--experiment", help="The experiment of the training jobs (default: reproduce-BUDGET).")] = None,
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Print the plan (its jobs, analyses and estimated time) and change nothing.")] = False,
    device: Annotated[str, typer.Option("--device", help="cpu, cuda or auto (every worker).")] = "cpu",
    export: Annotated[Path | None, typer.Option("--export", metavar="DIR", help="Write the finished runs as gzip-compressed bundles without checkpoints into DIR, made when missing (one reproduce-BUDGET-seedS.bundle.db.gz per seed, each exploit-RUN.bundle.db.gz), for `peecctl import` anywhere.")] = None,
    out: Annotated[Path | None, typer.Option("--out", "-o", metavar="FILE.md", help="Write the results report (figures in <stem>_files/, marl-eval's JSON in <stem>_marl_eval.json).")] = None,
    db: Annotated[str | None, typer.Option("--db", metavar="PATH_OR_URL", help="The experiment store (default: the root --db).")] = None,
    as_json: JsonFlag = False,
) -> None:
    """Train and measure everything SPEC 8's protocol asks, at one budget, on several seeds.

    Table 1 (SHADOW and the 11 baselines, each with its co-trained evader), both ablations, the
    r_sh and rho sweeps and the uncertainty analysis of SHADOW and the best baseline, the panel
    of every trained run, and best responses to SHADOW's players. The training jobs are one
    sweep in the experiment reproduce-BUDGET; a configuration two parts share trains once.
    """
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.experiments.executors import check_executor, local_workers, parse_seeds
    from peecctl.core.experiments.reproduce import (
        EXPLOIT_PROFILE,
        MIN_SEEDS,
        SHADOW,
        parse_budget,
        parse_parts,
        parse_rows,
        plan_reproduction,
    )

    budget = parse_budget(budget)
    parts = parse_parts(only)
    seed_list = parse_seeds(seeds)
    seed_list = list(range(MIN_SEEDS[budget])) if seed_list is None else seed_list
    check_executor(executor, workers=workers, address=address)
    check_held_out(eval_episodes, None, out, episodes_option="--eval-episodes")
    if export is not None and export.exists() and not export.is_dir():
        raise UsageError(f"--export {export}: a file, not a folder; name a folder (a missing one is made)")
    device = resolve_device(device)
    base = budget_config(budget, set_)
    plan = plan_reproduction(budget, seed_list, parts, base, eval_episodes=eval_episodes, device=device,
                             experiment=experiment, table1_rows=parse_rows(rows, base))
    if dry_run:
        store = _existing_store(ctx, db)
        _print_plan(plan, store, as_json, local_workers(workers))
        return
    if export is not None:
        export.mkdir(parents=True, exist_ok=True)
    _run(ctx, plan, executor=executor, workers=workers, address=address, resume=resume, device=device, db=db,
         as_json=as_json, exploit_base=budget_config(EXPLOIT_PROFILE, set_)({"name": SHADOW}), out=out,
         export=export)


def budget_config(budget: str, overrides: list[str] | None = None):
    """budget -> ``method -> config``: SPEC's defaults, the budget's profile, ``--set``, then the method."""
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.commands.train import training_config
    from peecctl.core.experiments.reproduce import BUDGETS

    profile = BUDGETS[budget]
    return lambda method: training_config(profile, None, overrides, None, None, method)


def _existing_store(ctx: typer.Context, db: str | None):
    """The store when there is one (a dry run creates none), else None."""
    try:
        return open_store(ctx, db)
    except UsageError:
        return None


def _hours(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "unknown"
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"


def _print_plan(plan, store, as_json: bool, workers: int) -> None:
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.experiments.rates import estimate_plan
    from peecctl.core.experiments.reproduce import EXPLOIT_PROFILE, SHADOW
    from peecctl.core.foundation.machine import cpu_kind

    response = budget_config(EXPLOIT_PROFILE)({"name": SHADOW})
    jobs, analyses, totals = estimate_plan(plan, store, cpu_kind(), response, workers)
    if as_json:
        print_json({"budget": plan.budget, "seeds": list(plan.seeds), "parts": list(plan.parts),
                    "added": {k: list(v) for k, v in plan.added.items()}, "experiment": plan.experiment,
                    "jobs": jobs, "analyses": analyses, "totals": totals, "notes": plan.notes})
        return
    render([{**j, "seconds": _hours(j["seconds"]) if j["status"] != "FINISHED" else "-"} for j in jobs],
           as_json=False, title=f"training jobs of experiment {plan.experiment} ({plan.budget} budget, seeds "
           f"{', '.join(str(s) for s in plan.seeds)})", columns=["job", "parts", "status", "seconds", "source"],
           whole=("job",))
    render([{**a, "seconds": _hours(a["seconds"])} for a in analyses], as_json=False, title="then",
           columns=["part", "what", "seconds", "source"])
    for part, needers in plan.added.items():
        typer.echo(f"note: {part} added: {', '.join(needers)} need(s) its runs")
    for note in plan.notes:
        typer.echo(f"note: {note}")
    machine = totals["machine"] or "no measured rates for this kind"
    typer.echo(f"{totals['jobs']} training jobs ({totals['jobs_finished']} finished), {len(analyses)} analyses: about "
               f"{_hours(totals['seconds'])} of this machine ({totals['cpu_kind']}: {machine}), about "
               f"{_hours(totals['wall_seconds'])} of wall time with --workers {workers}"
               + (f"; {totals['unknown']} part(s) of unknown cost not counted" if totals["unknown"] else ""))


def _run(ctx, plan, *, executor, workers, address, resume, device, db, as_json, exploit_base, out, export) -> None:
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.experiments.executors import (
        make_executor,
        plan_sweep,
        run_sweep,
    )
    from peecctl.core.experiments.reproduction import analyse
    from peecctl.core.report.reproduce_page import results_json, write_results_report
    from peecctl.core.store.engine import display_url

    store = open_store(ctx, db, create=True)
    jobs = plan.sweep()
    plan_sweep(store, plan.experiment, jobs, resume)  # refuse a clash before any worker starts
    announce = None if as_json else (lambda text: typer.echo(text, err=True))
    with make_executor(executor, workers=workers, address=address) as pool:
        if pool.notice and not any(job.peec_config().training.torch_threads for job in jobs):
            typer.echo(pool.notice, err=True)

        def train_responses(experiment: str, responses) -> list[dict]:
            return run_sweep(store, experiment, responses, pool, resume=True, progress=not as_json)

        try:
            summaries = run_sweep(store, plan.experiment, jobs, pool, resume=resume, progress=True)
            if not as_json:
                rows = [{**s, "status": s["status"] + (" (kept)" if s.get("skipped") else "")} for s in summaries]
                render(rows, as_json=False, title=f"experiment {plan.experiment}",
                       columns=["job", "run", "status", "resumed_from", "seconds", "P_win", "P_shot", "C_ratio",
                                "error"])
            results = analyse(store, plan, exploit_base=exploit_base, train_responses=train_responses, device=device,
                              prepare=set_threads, announce=announce)
        except KeyboardInterrupt as stop:  # in a sweep (SweepInterrupted: its runs are KILLED) or an analysis
            if export is not None:  # what has finished travels: a replaced machine loses no finished job
                for bundle in export_bundles(store, plan, export):
                    typer.echo(f"wrote {len(bundle['runs'])} run(s) to {bundle['file']}", err=True)
            typer.echo(f"{stop or 'stopped by Ctrl-C'}: the unfinished runs are KILLED, the analyses' stored records "
                       "kept; `peecctl reproduce` with the same options and --resume continues", err=True)
            raise typer.Exit(130) from None
    files = write_results_report(results, out, source=display_url(store.url)) if out is not None else []
    bundles = export_bundles(store, plan, export, results.uncertainty) if export is not None else []
    if as_json:
        print_json({"experiment": plan.experiment, "jobs": summaries, **results_json(results, files),
                    "bundles": bundles})
    else:
        print_results(results)
        if files:
            typer.echo(f"wrote {files[0]}, {len(files) - 2} figure(s) and {files[-1]}", err=True)
        for bundle in bundles:
            typer.echo(f"wrote {len(bundle['runs'])} run(s) to {bundle['file']}", err=True)
    unfinished = [s for s in summaries if s["status"] != "FINISHED"] + results.unfinished
    if unfinished:
        typer.echo(f"{len(unfinished)} job(s) did not finish (see `peecctl runs show RUN`); the analyses used the "
                   "finished ones; `--resume` reruns the others", err=True)
        raise typer.Exit(1)


def export_bundles(store, plan, folder: Path, uncertainty=None) -> list[dict]:
    """The plan's FINISHED runs as gzip-compressed bundles without checkpoints, one per seed
    (``reproduce-BUDGET-seedS.bundle.db.gz``) and, per SHADOW run with finished best responses,
    ``exploit-RUN.bundle.db.gz``. Only the episode sets the uncertainty part reads keep their per-step
    series (:func:`series_sets`; ``uncertainty``: its results, run id -> result); the same runs give
    the same bytes."""
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.experiments.exploit import exploit_experiment
    from peecctl.core.store.bundle import export_bundle

    runs = store.runs(experiment=plan.experiment, status="FINISHED")
    keep, shadow = series_sets(store, plan, runs, uncertainty or {})
    written = [export_bundle(store, list(group["id"]), folder / f"{plan.experiment}-seed{seed}.bundle.db.gz",
                             keep_series=keep, keep_queries=query_sets(store, group["id"]))
               for seed, group in runs.groupby("seed", sort=True)]
    for name in map(exploit_experiment, shadow):
        responses = store.finished_run_ids(name)
        if responses:
            written.append(export_bundle(store, responses, folder / f"{name}.bundle.db.gz",
                                         keep_series=(), keep_queries=query_sets(store, responses)))
    return written


def query_sets(store, run_ids) -> set[tuple[str, str]]:
    """The (run, episode set) pairs whose query lists a bundle keeps: every set but the cross-play and
    panel ones, whose analyses read no C_gap or D_comm (most of a quick seed's bundle)."""
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.experiments.evalsets import EvalSetId

    def kept(name: str) -> bool:
        parsed = EvalSetId.read(name)
        return parsed is None or parsed.kind not in ("crossplay", "panel")

    return {(run_id, name) for run_id in run_ids for name in store.eval_sets(run_id)["eval_set"] if kept(name)}


def series_sets(store, plan, runs, uncertainty) -> tuple[set[tuple[str, str]], list[str]]:
    """The (run, episode set) pairs the uncertainty part reads: the plain held-out sets of SHADOW's
    runs (``heldout-n500-s20240601``, no pinned setting) and the sets of every run it analysed; and
    SHADOW's run ids."""
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.experiments.reproduce import SHADOW

    names = {p.job.name for p in plan.jobs if p.configuration == SHADOW}
    shadow = sorted(runs.loc[runs["name"].isin(names), "id"])
    keep = {(result.info.run_id, result.eval_set) for result in uncertainty.values()}
    for run_id in shadow:
        keep.update((run_id, name) for name in store.eval_sets(run_id)["eval_set"]
                    if name.startswith("heldout-") and "+" not in name)
    return keep, shadow


def print_results(results) -> None:
    """The claims' verdicts and Table 1's IQMs as tables on stdout (the report has everything)."""
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.report.reproduce_page import aggregate_cell

    if "table1" in results.parts:
        rows = [{"model": name, "seeds": len(c.seeds), **{m: aggregate_cell(c, m) for m in ("P_win", "P_shot")}}
                for name, c in results.parts["table1"].items() if c.seeds]
        render(rows, as_json=False, title="Table 1: IQM over seeds [95% stratified bootstrap]")
    rows = [{"claim": c.text, "verdict": c.verdict, "reason": c.reason} for c in results.claims]
    if rows:
        render(rows, as_json=False, title="claims (SPEC 7) and their verdicts (SPEC 8)")
    for note in [*results.plan.notes, *results.notes]:
        typer.echo(f"note: {note}", err=True)
