"""``peecctl ablate opponent-model|lstm``: the paper's ablations as one sweep each.

Each command trains and evaluates the four configurations (neither / pursuer only / evader
only / both have the component) of one method, once per seed, as jobs of one experiment on the
local or the Ray executor (:mod:`peecctl.core.experiments.executors`); ``peecctl report --experiment NAME``
then renders them as the paper's ablation figures and tables.
"""

from __future__ import annotations

from typing import Annotated

import typer

from peecctl.commands._common import (
    ConfigFile,
    JsonFlag,
    SetOverrides,
    check_held_out,
    open_store,
    print_json,
    render,
    resolve_device,
)
from peecctl.core.foundation.errors import UsageError

app = typer.Typer(
    help="The paper's ablations: four configurations of a component, trained, evaluated, one experiment.",
    no_args_is_help=True,
)

#: The pursuers the paper ablates (its main text: SHADOW; its appendix: MultiHead PPO and P-DQN).
ABLATION_METHODS = ("shadow", "mhppo", "pdqn")

Method = Annotated[str, typer.Option("--method", help="The pursuer's method: " + ", ".join(ABLATION_METHODS) + ".")]
Episodes = Annotated[int | None, typer.Option("--episodes", help="Training episodes per configuration (default: training.episodes).")]
EvalEpisodes = Annotated[int, typer.Option("--eval-episodes", help="Held-out evaluation episodes per configuration.")]
EvalSeed = Annotated[int | None, typer.Option("--eval-seed", help="The evaluation seed (default: evaluation.seed).")]
Experiment = Annotated[str | None, typer.Option("--experiment", help="Experiment of the runs (default: ablate-KIND-METHOD).")]
Seeds = Annotated[str | None, typer.Option("--seeds", metavar="S1,S2,...", help="Train every configuration once per seed (default: training.seed).")]
ExecutorKind = Annotated[str, typer.Option("--executor", help="local (processes of this machine) or ray.")]
Address = Annotated[str | None, typer.Option("--address", help="--executor ray: the cluster's address (default: start a local Ray).")]
Workers = Annotated[int | None, typer.Option("--workers", help="--executor local: processes (default: the machine's cores).")]
Profile = Annotated[str | None, typer.Option("--profile", help="A shipped preset: quick.")]
Resume = Annotated[bool, typer.Option("--resume", help="Rerun only the jobs of the experiment whose run is not FINISHED, each from its last validation.")]
Device = Annotated[str, typer.Option("--device", help="cpu, cuda or auto (every worker).")]
Db = Annotated[str | None, typer.Option("--db", metavar="PATH_OR_URL", help="The experiment store (default: the root --db).")]


@app.command("opponent-model")
def opponent_model(
    ctx: typer.Context, method: Method = "shadow", episodes: Episodes = None, eval_episodes: EvalEpisodes = 500,
    eval_seed: EvalSeed = None, experiment: Experiment = None, seeds: Seeds = None, executor: ExecutorKind = "local",
    address: Address = None, workers: Workers = None, config: ConfigFile = None, set_: SetOverrides = None,
    profile: Profile = None, resume: Resume = False, device: Device = "cpu", db: Db = None, as_json: JsonFlag = False,
) -> None:
    """Neither / pursuer only / evader only / both with the opponent model (agents.*.opponent_model.enabled)."""
    _ablate(ctx, "opponent-model", **locals_of(locals()))


@app.command("lstm")
def lstm(
    ctx: typer.Context, method: Method = "shadow", episodes: Episodes = None, eval_episodes: EvalEpisodes = 500,
    eval_seed: EvalSeed = None, experiment: Experiment = None, seeds: Seeds = None, executor: ExecutorKind = "local",
    address: Address = None, workers: Workers = None, config: ConfigFile = None, set_: SetOverrides = None,
    profile: Profile = None, resume: Resume = False, device: Device = "cpu", db: Db = None, as_json: JsonFlag = False,
) -> None:
    """Neither / pursuer only / evader only / both with LSTM memory (agents.*.memory = lstm, else none)."""
    _ablate(ctx, "lstm", **locals_of(locals()))


def locals_of(values: dict) -> dict:
    return {k: v for k, v in values.items() if k != "ctx"}


def ablation_jobs(kind: str, *, method: str = "shadow", episodes: int | None = None, eval_episodes: int = 500,
                  eval_seed: int | None = None, seeds: list[int] | None = None, config=None, set_=None,
                  profile: str | None = None, device: str = "cpu"):
    """The sweep's jobs: the four configurations of ablation ``kind`` on the resolved config
    (SPEC defaults, --profile, --config, --set, --episodes, the method), per seed."""
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.commands.train import training_config
    from peecctl.core.experiments.ablation import ablation_configs, slug
    from peecctl.core.experiments.executors import sweep_jobs

    if method not in ABLATION_METHODS:
        raise UsageError(f"--method {method!r}: the ablations are of {', '.join(ABLATION_METHODS)}")
    if episodes is not None and episodes < 1:
        raise UsageError("--episodes must be at least 1")
    check_held_out(eval_episodes, eval_seed, episodes_option="--eval-episodes")
    base = training_config(profile, config, set_, episodes, None, {"name": method})
    configs = {slug(name): cfg for name, cfg in ablation_configs(kind, base).items()}
    return sweep_jobs(configs, seeds, eval_episodes=eval_episodes, eval_seed=eval_seed, device=device)


def _ablate(ctx: typer.Context, kind: str, *, method, episodes, eval_episodes, eval_seed, experiment, seeds, executor,
            address, workers, config, set_, profile, resume, device, db, as_json) -> None:
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.experiments.executors import (
        SweepInterrupted,
        check_executor,
        make_executor,
        parse_seeds,
        plan_sweep,
        run_sweep,
    )

    check_executor(executor, workers=workers, address=address)
    device = resolve_device(device)
    jobs = ablation_jobs(kind, method=method, episodes=episodes, eval_episodes=eval_episodes, eval_seed=eval_seed,
                         seeds=parse_seeds(seeds), config=config, set_=set_, profile=profile, device=device)
    experiment = experiment or f"ablate-{kind}-{method}"
    store = open_store(ctx, db, create=True)
    plan_sweep(store, experiment, jobs, resume)  # refuse a clash before any worker starts
    with make_executor(executor, workers=workers, address=address) as pool:
        if pool.notice and not any(job.peec_config().training.torch_threads for job in jobs):
            typer.echo(pool.notice, err=True)
        try:
            summaries = run_sweep(store, experiment, jobs, pool, resume=resume, progress=True)
        except SweepInterrupted as stop:
            _print(stop.summaries, experiment, as_json)
            typer.echo(f"{stop}: the unfinished runs are KILLED; `--resume` reruns them", err=True)
            raise typer.Exit(130) from None
    _print(summaries, experiment, as_json)
    failed = [s for s in summaries if s["status"] == "FAILED"]
    if failed:
        typer.echo(f"{len(failed)} of {len(summaries)} jobs FAILED (see `peecctl runs show RUN`); "
                   "`--resume` reruns them", err=True)
        raise typer.Exit(1)
    typer.echo(f"report: peecctl report --experiment {experiment}", err=True)


def _print(summaries: list[dict], experiment: str, as_json: bool) -> None:
    if as_json:
        print_json({"experiment": experiment, "jobs": summaries})
        return
    columns = ["job", "run", "status", "resumed_from", "seconds", "P_win", "P_shot", "P_timeout", "C_ratio", "C_gap",
               "BIAC", "error"]
    rows = [{**s, "status": s["status"] + (" (kept)" if s.get("skipped") else "")} for s in summaries]
    render(rows, as_json=False, title=f"experiment {experiment}",
           columns=[c for c in columns if any(r.get(c) is not None for r in rows)])
