"""``peecctl crossplay``: every pursuer of an experiment's runs against every trained evader.

The analysis lives in :mod:`peecctl.core.experiments.crossplay`; this module parses options, reports
progress on stderr and renders the result (a Rich table, ``--json``, ``--out`` markdown).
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


def crossplay(
    ctx: typer.Context,
    experiment: Annotated[str | None, typer.Option("--experiment", help="Cross-play the FINISHED runs of this experiment.")] = None,
    runs: Annotated[str | None, typer.Option("--runs", metavar="R1,R2,...", help="Only these runs (ids, prefixes or names; of --experiment when both are given).")] = None,
    episodes: Annotated[int | None, typer.Option("--episodes", help="Held-out episodes per pair (default: evaluation.episodes, 500).")] = None,
    eval_seed: Annotated[int | None, typer.Option("--eval-seed", help="The evaluation seed (default: evaluation.seed).")] = None,
    checkpoint: Annotated[str, typer.Option("--checkpoint", help=CHECKPOINT_HELP + " (for every run)")] = "latest",
    force: Annotated[bool, typer.Option("--force", help="Play every pair again even when its records are stored (replaces them).")] = False,
    device: Annotated[str, typer.Option("--device", help="cpu, cuda or auto.")] = "cpu",
    out: Annotated[Path | None, typer.Option("--out", "-o", metavar="FILE.md", help="Write a markdown report; the heat map goes to <stem>_files/ beside it.")] = None,
    db: DbOption = None,
    as_json: JsonFlag = False,
) -> None:
    """Play every pursuer of the selected runs against every run's trained SHADOW evader.

    All pairs play the same held-out episode seeds, deterministically, one batch per pair. The
    result is a P_win matrix (rows: pursuers, columns: evaders; the diagonal is the co-trained
    evaluation of `peecctl eval`) with P_shot and P_timeout beside it. Records are stored under
    the pursuer's run (crossplay-n500-s20240601+evader=RUN; the diagonal as heldout-...) and
    reused by later calls unless --force.
    """
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.analysis.metrics import format_metric, format_value
    from peecctl.core.experiments.crossplay import (
        analyze_crossplay,
        collect_crossplay,
        common_setting,
        crossplay_runs,
        select_crossplay_runs,
    )
    from peecctl.core.report.crossplay_page import crossplay_json, write_crossplay_report
    from peecctl.core.store.engine import display_url

    check_held_out(episodes, eval_seed, out)
    device = resolve_device(device)
    store = open_store(ctx, db)
    run_ids, notes = select_crossplay_runs(store, experiment=experiment, runs=runs)
    infos = crossplay_runs(store, run_ids, checkpoint)
    episodes = common_setting(infos, "episodes", "--episodes") if episodes is None else episodes
    eval_seed = common_setting(infos, "seed", "--eval-seed") if eval_seed is None else eval_seed
    announce = None if as_json else (lambda text: typer.echo(text, err=True))
    played = collect_crossplay(store, infos, episodes=episodes, eval_seed=eval_seed, checkpoint=checkpoint,
                               force=force, device=device, prepare=set_threads, announce=announce)
    played.notes += notes
    result = analyze_crossplay(played)
    files = write_crossplay_report(result, out, source=display_url(store.url)) if out is not None else []
    if as_json:
        print_json(crossplay_json(result, files))
    else:
        labels = result.labels
        summary = result.summary.set_index("run")
        rows = []
        for i, info in enumerate(infos):
            row = {"pursuer \\ evader": info.label}
            for j, label in enumerate(labels):
                row[label] = format_metric(result.metrics["P_win"][i][j]) + (" *" if i == j else "")
            row["mean foreign"] = format_value(summary.loc[info.run_id, "foreign_mean"])
            row["mean all"] = format_value(summary.loc[info.run_id, "all_mean"])
            rows.append(row)
        render(rows, as_json=False, title=f"P_win, pursuers (rows) vs evaders (columns), {episodes} episodes, "
               f"seed {eval_seed} (* own evader)")
        typer.echo("by mean over all evaders: " + " > ".join(result.order_all))
        typer.echo("by own evader:            " + " > ".join(result.order_own))
        for note in played.notes:
            typer.echo(f"note: {note}", err=True)
    evaluated = sum(p.evaluated for p in played.pairs)
    typer.echo(f"{evaluated} pair(s) played, {len(played.pairs) - evaluated} reused from the store"
               + (f"; wrote {files[0]} and {files[1]}" if files else ""), err=True)
