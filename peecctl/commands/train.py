"""``peecctl train METHOD``: co-train a pursuer and its SHADOW evader into the experiment store.

``METHOD`` is one of ``config.METHOD_NAMES`` (SHADOW and the six baselines of SPEC section 5;
``periodic`` takes ``--k``), or ``all``: SHADOW and every baseline, periodic once per k of the
paper's Table 1, one run each into one experiment, one after the other in this process.
"""

from __future__ import annotations

import time
from importlib import resources
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from peecctl.commands._common import (
    ConfigFile,
    JsonFlag,
    SetOverrides,
    open_store,
    print_json,
    render,
    resolve_device,
    set_threads,
)
from peecctl.core.foundation.config import (
    METHOD_NAMES,
    PEECConfig,
    from_dict,
    from_stored,
    load_config,
)
from peecctl.core.foundation.errors import UsageError

ALL = "all"
METHODS = (*METHOD_NAMES, ALL)
PROFILES = ("quick", "paper")
STOPPABLE = ("KILLED", "FAILED")


def profile_file(name: str) -> Path:
    """The TOML preset shipped with peecctl under ``peecctl/profiles/NAME.toml``."""
    if name not in PROFILES:
        raise UsageError(f"unknown --profile {name!r}; choose one of: {', '.join(PROFILES)}")
    return Path(str(resources.files("peecctl") / "profiles" / f"{name}.toml"))


def training_config(profile: str | None, config_file: Path | None, overrides: list[str] | None,
                    episodes: int | None, seed: int | None, method: dict | None = None) -> PEECConfig:
    """SPEC's defaults, then the profile, then --config, then each --set, then --episodes and
    --seed, then the method (``{"name": ..., "k": ...}``) the command line names."""
    base = load_config(profile_file(profile)) if profile else None
    cfg = load_config(config_file, overrides or [], base=base)
    training = {k: v for k, v in (("episodes", episodes), ("seed", seed)) if v is not None}
    cfg = from_dict({"training": training}, cfg) if training else cfg
    return from_dict({"method": method}, cfg) if method else cfg


def train(
    ctx: typer.Context,
    method: Annotated[str, typer.Argument(help="What to train: " + ", ".join(METHODS) + " (all: SHADOW and every baseline).")] = "shadow",
    episodes: Annotated[int | None, typer.Option("--episodes", help="Training episodes per run (default: training.episodes, 20000).")] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Seed of the run (default: training.seed).")] = None,
    k: Annotated[int | None, typer.Option("--k", help="periodic: query every K steps (default: method.k, 30).")] = None,
    config: ConfigFile = None,
    set_: SetOverrides = None,
    profile: Annotated[str | None, typer.Option("--profile", help="A shipped preset: quick (a few minutes) or paper (exactly the paper's table; docs/recipe.md).")] = None,
    name: Annotated[str | None, typer.Option("--name", help="Name of the run (default: METHOD-seedS-ID).")] = None,
    experiment: Annotated[str, typer.Option("--experiment", help="Experiment the run belongs to.")] = "default",
    device: Annotated[str, typer.Option("--device", help="cpu, cuda or auto.")] = "cpu",
    resume: Annotated[str | None, typer.Option("--resume", metavar="RUN", help="Continue a KILLED or FAILED run from its last checkpoint (or a RUNNING one whose process is gone).")] = None,
    db: Annotated[str | None, typer.Option("--db", metavar="PATH_OR_URL", help="The experiment store (default: the root --db).")] = None,
    as_json: JsonFlag = False,
) -> None:
    """Co-train METHOD's pursuer and a SHADOW evader; the run, its curve and checkpoints go to the store."""
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.learning.methods import table_methods

    if method not in METHODS:
        raise UsageError(f"unknown method {method!r}; choose one of: {', '.join(METHODS)}")
    if episodes is not None and episodes < 1:
        raise UsageError("--episodes must be at least 1")
    if seed is not None and seed < 0:
        raise UsageError("--seed must be >= 0")
    if k is not None and method != "periodic":
        raise UsageError("--k is the period of method periodic; drop it or train periodic")
    if k is not None and k < 1:
        raise UsageError("--k must be at least 1")
    device = resolve_device(device)
    store = open_store(ctx, db, create=resume is None)  # a resume needs the store its run is in

    if resume is not None:
        if any(v is not None for v in (episodes, seed, k, config, set_, profile, name)) or method == ALL:
            raise UsageError("--resume continues a run with its own config: drop --episodes/--seed/--k/--config/--set/"
                             "--profile/--name and the method 'all'")
        summary = _train_one(store, None, device=device, as_json=as_json, resume=resume)
        _print_summaries([summary], as_json)
        if summary["status"] == "KILLED":
            raise typer.Exit(130)
        return
    if method == ALL:
        if name is not None:
            raise UsageError("train all names its runs by method: drop --name")
        configs = [training_config(profile, config, set_, episodes, seed, row["method"]) for row in table_methods()]
        summaries = []
        for cfg in configs:
            summaries.append(_train_one(store, cfg, experiment=experiment, device=device, as_json=as_json))
            if summaries[-1]["status"] == "KILLED":
                break
        _print_summaries(summaries, as_json, title=f"experiment {experiment}: {len(summaries)} of {len(configs)} runs")
        if summaries[-1]["status"] == "KILLED":
            raise typer.Exit(130)
        return
    cfg = training_config(profile, config, set_, episodes, seed, {"name": method, **({"k": k} if k is not None else {})})
    summary = _train_one(store, cfg, name=name, experiment=experiment, device=device, as_json=as_json)
    _print_summaries([summary], as_json)
    if summary["status"] == "KILLED":
        raise typer.Exit(130)


def _train_one(store, cfg: PEECConfig | None, *, name: str | None = None, experiment: str = "default",
               device: str = "cpu", as_json: bool = False, resume: str | None = None) -> dict:
    """Train one run (or continue ``resume``) with a progress bar; returns its summary."""
    # lazy: the command's library loads when it runs, not when the CLI starts
    from peecctl.core.experiments.runs import drop_latest_sets
    from peecctl.core.experiments.stored_players import (
        check_recorded,
        resolve_stored_players,
        stored_params,
    )
    from peecctl.core.foundation.serialization import unpack
    from peecctl.core.learning.methods import method_label
    from peecctl.core.learning.training import CoTraining

    err = Console(stderr=True)
    if resume is not None:
        run_id = store.resolve_run(resume)
        released = store.release_run(run_id)  # refuses a RUNNING run whose process may be alive
        if released:
            typer.echo(f"peecctl: {released}; resuming it", err=True)
        info = store.run(run_id)
        if info["status"] not in STOPPABLE:
            raise UsageError(f"run {run_id} is {info['status']}: only a KILLED or FAILED run can be resumed")
        cfg = from_stored(info["config"], info.get("config_schema"))  # as the run had it, not today's defaults
        set_threads(cfg)
        stored = resolve_stored_players(store, cfg)  # the frozen opponents it trained against
        check_recorded(store, run_id, stored)
        trainer = CoTraining(cfg, device, stored=stored)
        state = store.load_resume_state(run_id)
        trainer.load_state_dict(unpack(state))
        store.delete_metrics_after(run_id, episode=trainer.episodes_done)
        dropped = drop_latest_sets(store, run_id)
        if dropped:
            typer.echo(f"peecctl: {dropped} stored evaluation set(s) of its latest checkpoint dropped (it trains on; "
                       "evaluate it again when it has ended)", err=True)
        recorder = store.resume_run(run_id, device=device)
    else:
        set_threads(cfg)
        stored = resolve_stored_players(store, cfg)  # run:... opponents and starting points, before anything is written
        trainer = CoTraining(cfg, device, stored=stored)
        recorder = store.start_run(cfg.method.name, config=cfg, experiment=experiment, name=name, device=device,
                                   extra_params=stored_params(stored))

    label = method_label(cfg)
    run_info = store.run(recorder.id)
    header = (f"run {recorder.id} ({run_info['name']}): {label}, {cfg.training.episodes} episodes, "
              f"seed {cfg.training.seed}, {device}")
    if as_json:
        err.print(header)
    else:
        typer.echo(header)

    start = time.perf_counter()
    start_episodes = trainer.episodes_done
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
               TextColumn("{task.fields[rate]} ep/s  {task.fields[last]}"))
    with recorder as run, Progress(*columns, console=err, transient=False) as bar:
        task = bar.add_task(label, total=cfg.training.episodes, completed=trainer.episodes_done, rate="-", last="")

        def progress(tr: CoTraining, last: dict | None) -> None:
            elapsed = time.perf_counter() - start
            rate = (tr.episodes_done - start_episodes) / elapsed if elapsed > 0 else 0.0
            text = "" if last is None else (
                f"val P_win {last['validation/P_win']:.2f} P_shot {last['validation/P_shot']:.2f} "
                f"P_timeout {last['validation/P_timeout']:.2f}")
            bar.update(task, completed=tr.episodes_done, rate=f"{rate:.1f}", **({"last": text} if text else {}))

        last = trainer.run(run, progress)
        if run.should_stop:
            trainer.save(run)  # the current step, so --resume continues from exactly here
    final = store.run(recorder.id)
    wall = time.perf_counter() - start
    return {
        "run": recorder.id, "name": final["name"], "method": label, "status": final["status"],
        "episodes": trainer.episodes_done, "wall_s": round(wall, 2),
        "episodes_per_s": round((trainer.episodes_done - start_episodes) / wall, 3) if wall > 0 else None,
        **({k.removeprefix("validation/"): v for k, v in (last or {}).items() if k.startswith("validation/")}),
    }


def _print_summaries(summaries: list[dict], as_json: bool, title: str = "training summary") -> None:
    if as_json:
        print_json(summaries[0] if len(summaries) == 1 and title == "training summary" else summaries)
        return
    columns = ["run", "method", "status", "episodes", "wall_s", "episodes_per_s", "P_win", "P_shot", "P_timeout", "C_ratio"]
    render(summaries, as_json=False, title=title, columns=[c for c in columns if any(c in s for s in summaries)])
