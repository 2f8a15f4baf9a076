"""``peecctl panel``: every learned player of some runs against the reference players of SPEC 4b.

The analysis lives in :mod:`peecctl.core.experiments.panel`; this module parses options, reports progress
on stderr and renders the result (a Rich table and the verdicts, ``--json``, ``--out`` markdown).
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

DEFAULT_KS = "0,10,20,40,100"


def panel(
    ctx: typer.Context,
    runs: Annotated[list[str] | None, typer.Argument(metavar="[RUNS]...", help="Runs whose learned players enter (ids, prefixes or names).")] = None,
    experiment: Annotated[str | None, typer.Option("--experiment", help="The FINISHED runs of this experiment (with RUNS: each must belong to it).")] = None,
    episodes: Annotated[int | None, typer.Option("--episodes", help="Held-out episodes per cell (default: evaluation.episodes, 500).")] = None,
    eval_seed: Annotated[int | None, typer.Option("--eval-seed", help="The evaluation seed (default: evaluation.seed).")] = None,
    ks: Annotated[str, typer.Option("--ks", metavar="K1,K2,...", help="Query periods of the scripted reference pursuers (0: never queries).")] = DEFAULT_KS,
    checkpoint: Annotated[str, typer.Option("--checkpoint", help=CHECKPOINT_HELP + " (for every run)")] = "latest",
    force: Annotated[bool, typer.Option("--force", help="Play every cell again even when its records are stored (replaces them).")] = False,
    device: Annotated[str, typer.Option("--device", help="cpu, cuda or auto.")] = "cpu",
    out: Annotated[Path | None, typer.Option("--out", "-o", metavar="FILE.md", help="Write a markdown report; the heat map goes to <stem>_files/ beside it.")] = None,
    db: DbOption = None,
    as_json: JsonFlag = False,
) -> None:
    """Play every learned and reference pursuer against every learned and reference evader.

    Reference players (SPEC 4b): scripted pursuers k (steer at the last observed evader
    position, query every k steps), the oracle (steers at the true position, never shot), the
    flee and random-steering evaders. All cells play the same held-out seeds. Per learned
    player: Mann-Whitney tests against each reference player of its role (BH-FDR over the
    panel) and a verdict, the strongest reference it beats and the first it does not. Cells
    with a learned player are stored under its run and reused unless --force.
    """
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.analysis.metrics import format_metric
    from peecctl.core.experiments.crossplay import common_setting, crossplay_runs
    from peecctl.core.experiments.panel import analyze_panel, collect_panel, select_panel_runs
    from peecctl.core.report.panel_page import panel_json, write_panel_report
    from peecctl.core.simulation.reference import parse_ks
    from peecctl.core.store.engine import display_url

    periods = parse_ks(ks)
    check_held_out(episodes, eval_seed, out)
    device = resolve_device(device)
    store = open_store(ctx, db)
    run_ids, notes = select_panel_runs(store, experiment=experiment, runs=runs)
    infos = crossplay_runs(store, run_ids, checkpoint, command="the panel")
    episodes = common_setting(infos, "episodes", "--episodes") if episodes is None else episodes
    eval_seed = common_setting(infos, "seed", "--eval-seed") if eval_seed is None else eval_seed
    announce = None if as_json else (lambda text: typer.echo(text, err=True))
    played = collect_panel(store, infos, ks=periods, episodes=episodes, eval_seed=eval_seed, checkpoint=checkpoint,
                           force=force, device=device, prepare=set_threads, announce=announce)
    played.notes += notes
    result = analyze_panel(played)
    files = write_panel_report(result, out, source=display_url(store.url)) if out is not None else []
    if as_json:
        print_json(panel_json(result, files))
    else:
        rows = []
        for i, pursuer in enumerate(played.pursuers):
            row = {"pursuer \\ evader": pursuer.label}
            for j, evader in enumerate(played.evaders):
                row[evader.label] = (format_metric(result.metrics["P_win"][i][j], 3) + " / "
                                     + format_metric(result.metrics["P_shot"][i][j], 3))
            rows.append(row)
        render(rows, as_json=False, title=f"P_win / P_shot, pursuers (rows) vs evaders (columns), {episodes} "
               f"held-out episodes, seed {eval_seed}")
        for verdict in result.verdicts:
            typer.echo(verdict.sentence())
        for note in played.notes:
            typer.echo(f"note: {note}", err=True)
    stored = [c for c in played.cells if c.owner is not None]
    evaluated = sum(c.evaluated for c in stored)
    typer.echo(f"{evaluated} cell(s) with a learned player played, {len(stored) - evaluated} reused from the store"
               + (f"; wrote {files[0]} and {files[1]}" if files else ""), err=True)
