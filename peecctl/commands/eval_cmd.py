"""``peecctl eval RUN``: a run's policies on the held-out episodes, one stored record per episode."""

from __future__ import annotations

import time
from typing import Annotated

import typer

from peecctl.commands._common import (
    CHECKPOINT_HELP,
    JsonFlag,
    SetOverrides,
    check_held_out,
    open_store,
    print_json,
    render,
    resolve_device,
    set_threads,
)
from peecctl.core.analysis.metrics import METRIC_NAMES
from peecctl.core.foundation.errors import UsageError

#: The columns of the --experiment table (one row per run); --json has every metric of METRIC_NAMES.
SUMMARY_METRICS = ("P_win", "P_shot", "P_timeout", "C_ratio", "C_gap", "T_len")


def evaluate_run(
    ctx: typer.Context,
    run: Annotated[str | None, typer.Argument(help="The run: its id, a unique prefix, or its name.")] = None,
    experiment: Annotated[str | None, typer.Option("--experiment", help="Evaluate every FINISHED run of this experiment instead of one RUN.")] = None,
    episodes: Annotated[int | None, typer.Option("--episodes", help="Held-out episodes (default: evaluation.episodes, 500).")] = None,
    eval_seed: Annotated[int | None, typer.Option("--eval-seed", help="The evaluation seed (default: evaluation.seed).")] = None,
    set_: SetOverrides = None,
    checkpoint: Annotated[str, typer.Option("--checkpoint", help=CHECKPOINT_HELP)] = "latest",
    device: Annotated[str, typer.Option("--device", help="cpu, cuda or auto.")] = "cpu",
    db: Annotated[str | None, typer.Option("--db", metavar="PATH_OR_URL", help="The experiment store (default: the root --db).")] = None,
    as_json: JsonFlag = False,
) -> None:
    """Play RUN's policies deterministically on the held-out set and store one record per episode.

    Overrides (--set game.shooting_radius=50) pin a game or reward parameter for every episode;
    the evaluation set id names the seeds and overrides, and evaluating again replaces its rows.
    With --experiment, every FINISHED run of the experiment is evaluated on the same set.
    """

    if (run is None) == (experiment is None):
        raise UsageError("name one RUN or --experiment NAME")
    check_held_out(episodes, eval_seed)
    device = resolve_device(device)
    store = open_store(ctx, db)
    if experiment is not None:
        runs = store.runs(experiment=experiment, status="FINISHED")
        if not len(runs):
            raise UsageError(f"experiment {experiment!r} has no FINISHED run; see `peecctl runs list`")
        run_ids = [r for r in runs["id"] if _learner(store, r) == "both"]  # best responses: peecctl exploit
        if len(run_ids) < len(runs):
            typer.echo(f"note: {len(runs) - len(run_ids)} best-response run(s) left out (one learned player; "
                       "`peecctl exploit` plays them against their frozen opponent)", err=True)
        if not run_ids:
            raise UsageError(f"experiment {experiment!r} holds only best responses: `peecctl exploit TARGET` evaluates "
                             "them against their frozen opponent")
    else:
        run_ids = [store.resolve_run(run)]
        learner = _learner(store, run_ids[0])
        if learner != "both":
            raise UsageError(f"run {run_ids[0]} is a best response (only its {learner} learned; the other player is an "
                             "untrained placeholder): `peecctl exploit TARGET` plays it against its frozen opponent, "
                             f"`peecctl panel {run_ids[0]}` against the reference players")
    summaries = []
    for run_id in run_ids:
        summary, metrics = _evaluate_one(store, run_id, episodes, eval_seed, set_ or (), checkpoint, device)
        summaries.append(summary)
        if not as_json and experiment is None:
            rows = [{"metric": name, "value": metrics[name].display(), "n": metrics[name].n} for name in METRIC_NAMES]
            render(rows, as_json=False, title=f"run {run_id} on {summary['eval_set']} "
                   f"(checkpoint at {summary['checkpoint']} episodes, {summary['seconds']:.1f} s)")
    if as_json:
        print_json(summaries[0] if experiment is None else summaries)
    elif experiment is not None:
        table = [{"run": s["run"], "method": s["method"], "seconds": s["seconds"],
                  **{name: s[name]["value"] for name in SUMMARY_METRICS}} for s in summaries]
        render(table, as_json=False, title=f"experiment {experiment} on {summaries[0]['eval_set']}")


def _learner(store, run_id: str) -> str:
    """``training.opponents.learner`` of a stored run (``both`` unless it is a best response)."""
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.experiments.runs import run_config

    return run_config(store.run(run_id)).training.opponents.learner


def _evaluate_one(store, run_id: str, episodes, eval_seed, overrides, checkpoint: str, device: str):
    """Evaluate one run and store its records; returns (summary, metrics)."""
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.analysis.metrics import compute_metrics
    from peecctl.core.experiments.evalsets import EvalSetId
    from peecctl.core.experiments.evaluation import evaluate, stored_policy
    from peecctl.core.experiments.runs import check_settled, stored_checkpoint
    from peecctl.core.learning.methods import method_label

    record = store.run(run_id)
    check_settled(record, checkpoint)
    step = stored_checkpoint(store, record, checkpoint)
    config, state = stored_policy(store, run_id, step)
    set_threads(config)
    tic = time.perf_counter()
    eval_set, records = evaluate(config, state, episodes=episodes, eval_seed=eval_seed, overrides=overrides,
                                 device=device)
    seconds = time.perf_counter() - tic
    if checkpoint != "latest":
        eval_set = str(EvalSetId.parse(eval_set).with_(checkpoint=step))
    store.add_episodes(run_id, eval_set, records)
    metrics = compute_metrics(records, width=config.game.width)
    summary = {"run": run_id, "method": method_label(config), "eval_set": eval_set, "checkpoint": step,
               "episodes": len(records), "seconds": round(seconds, 3),
               **{name: metrics[name].as_dict() for name in METRIC_NAMES}}
    return summary, metrics
