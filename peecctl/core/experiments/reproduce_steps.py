"""The analyses of a reproduction plan after its training (:mod:`peecctl.core.experiments.reproduce`).

Each step reads the plan's FINISHED runs and reuses what the store holds: a held-out evaluation
set, a panel cell or a best response already there is not played or trained again, so a plan
stopped in an analysis continues where it stopped. The steps:

- :func:`best_baseline`: the baseline with the highest IQM P_win over seeds (of
  :func:`peecctl.core.experiments.reproduce_results.collect_configurations`);
- :func:`run_pool`: Table 1 against a common pool of evaders, per seed (cross-play and the
  reference evaders; Kendall's tau between the own-evader and the pool order);
- :func:`run_panel`: each run's panel (its players against the reference players and each other);
- :func:`run_sensitivity`: the r_sh and rho sweeps of SHADOW and the best baseline;
- :func:`run_uncertainty`: the sigma analysis of the same runs' held-out records;
- :func:`plan_best_responses` / :func:`run_exploit`: best responses to each SHADOW run's players.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from peecctl.core.analysis.metrics import episode_values
from peecctl.core.experiments.crossplay import collect_crossplay, paired_mean, rank_agreement
from peecctl.core.experiments.exploit import (
    BestResponse,
    ExploitResult,
    analyze_exploit,
    collect_exploit,
    exploit_experiment,
    plan_exploit,
)
from peecctl.core.experiments.panel import PanelResult, ReferenceCells, analyze_panel, collect_panel
from peecctl.core.experiments.reproduce import (
    EXPLOIT_PROFILE,
    EXPLOIT_ROLES,
    EXPLOIT_SEEDS,
    SHADOW,
    SWEEPS,
    Plan,
)
from peecctl.core.experiments.reproduce_results import Configuration, best_of
from peecctl.core.experiments.runs import StoredRun, stored_runs
from peecctl.core.experiments.sensitivity import (
    SweepResult,
    UncertaintyResult,
    analyze_sweep,
    collect_sweep,
    held_out_records,
    parameter,
    uncertainty_analysis,
)
from peecctl.core.foundation.config import PEECConfig
from peecctl.core.foundation.errors import CheckpointError, UsageError
from peecctl.core.simulation.reference import REFERENCE_EVADERS
from peecctl.core.store.checkpoints import find_checkpoint

Announce = Callable[[str], None] | None


def finished_runs(store, plan: Plan) -> dict[str, str]:
    """job name -> the id of its FINISHED run in the plan's experiment."""
    runs = store.runs(experiment=plan.experiment, status="FINISHED")
    wanted = {p.job.name for p in plan.jobs}
    return {name: run_id for name, run_id in zip(runs["name"], runs["id"], strict=True) if name in wanted}


def _runs(store, run_ids: Sequence[str]) -> list[StoredRun]:
    return stored_runs(store, list(run_ids), "latest") if run_ids else []


def best_baseline(table1: Mapping[str, Configuration]) -> str | None:
    """The Table 1 configuration other than SHADOW with the highest IQM P_win over its seeds (ties:
    the earlier row), or None when no baseline has a finished run."""
    return best_of({n: c for n, c in table1.items() if n != SHADOW}, "")


def table1_runs(plan: Plan, configurations: Sequence[str], finished: Mapping[str, str]) -> list[str]:
    return [finished[p.job.name] for p in plan.jobs_of("table1")
            if p.configuration in configurations and p.job.name in finished]


def run_panel(store, plan: Plan, finished: Mapping[str, str], *, device: str = "cpu", prepare=None,
              announce: Announce = None) -> tuple[list[PanelResult], list[str]]:
    """(``peecctl panel RUN`` of every FINISHED run of the plan, notes): one run at a time, its players
    against the reference players and each other (no cross-play between runs), cells stored and reused;
    each result without its records (the report reads the analysis). A run with cells to play but no
    checkpoint here (imported from a bundle without its panel) is left out with a note."""
    results, notes, references = [], [], ReferenceCells()
    for info in _runs(store, [finished[p.job.name] for p in plan.jobs if p.job.name in finished]):
        try:
            played = collect_panel(store, [info], episodes=plan.eval_episodes, eval_seed=info.config.evaluation.seed,
                                   device=device, prepare=prepare, announce=announce, references=references)
        except CheckpointError:
            if not without_checkpoint(store, [info]):
                raise
            notes.append(f"{info.label} ({info.run_id}): left out of the panel, some of its cells are not stored and "
                         "its checkpoint is not on this machine (imported?): import the bundle that holds its panel")
            continue
        results.append(analyze_panel(played))
        played.release_records()
    return results, notes


@dataclass
class PoolSeed:
    """One seed's Table 1 against its common pool: per configuration its P_win against its own evader
    and its mean P_win over the pool (the seed's learned evaders, then the reference evaders)."""

    seed: int
    evaders: list[str]
    own: dict[str, float]
    pool: dict[str, float]

    @property
    def kendall_tau(self) -> float:
        names = list(self.own)
        return rank_agreement([self.own[n] for n in names], [self.pool[n] for n in names])


def run_pool(store, plan: Plan, finished: Mapping[str, str], *, device: str = "cpu", prepare=None,
             announce: Announce = None) -> tuple[list[PoolSeed], list[str]]:
    """(per seed with at least two FINISHED Table 1 runs: cross-play of its runs (stored sets reused) and
    each pursuer against the reference evaders (the panel's cells), then own and pool P_win per pursuer;
    notes). A seed with cells to play but a run without its checkpoint here (imported from a bundle
    without its pool) is left out with a note, as in :func:`run_panel`."""
    out, notes = [], []
    for seed in plan.seeds:
        jobs = [p for p in plan.jobs_of("table1") if p.seed == seed and p.job.name in finished]
        if len(jobs) < 2:
            continue
        infos = _runs(store, [finished[p.job.name] for p in jobs])
        try:
            out.append(_pool_seed(store, seed, [p.configuration for p in jobs], infos, plan.eval_episodes,
                                  device=device, prepare=prepare, announce=announce))
        except CheckpointError:
            missing = without_checkpoint(store, infos)
            if not missing:
                raise
            notes.append(f"seed {seed}: left out of the pool, some of its cells are not stored and the checkpoints "
                         f"of {', '.join(missing)} are not on this machine (imported?): import the bundle that "
                         "holds its pool")
    return out, notes


def _pool_seed(store, seed: int, names: list[str], infos: list[StoredRun], episodes: int, *, device: str,
               prepare, announce: Announce) -> PoolSeed:
    eval_seed = infos[0].config.evaluation.seed
    played = collect_crossplay(store, infos, episodes=episodes, eval_seed=eval_seed, device=device,
                               prepare=prepare, announce=announce)
    width = infos[0].config.game.width
    wins = {(p.row, p.column): episode_values(p.records, width)["P_win"].to_numpy(dtype=float)
            for p in played.pairs}
    references = {}
    for i, info in enumerate(infos):
        panel = collect_panel(store, [info], episodes=episodes, eval_seed=eval_seed, device=device,
                              prepare=prepare, announce=announce,
                              only=lambda p, e: p.learned and not e.learned)
        for cell in panel.cells:
            references[(i, panel.evaders[cell.column].key)] = episode_values(cell.records, width)["P_win"] \
                .to_numpy(dtype=float)
    own, pool = {}, {}
    for i, name in enumerate(names):
        own[name] = float(wins[(i, i)].mean())
        columns = [wins[(i, j)] for j in range(len(infos))] + [references[(i, e)] for e in REFERENCE_EVADERS]
        pool[name] = paired_mean(columns)[0]
    return PoolSeed(seed, [*names, *REFERENCE_EVADERS], own, pool)


@dataclass
class Sensitivity:
    """The sweeps of SHADOW and the best baseline."""

    models: tuple[str, ...]
    sweeps: dict[str, SweepResult]


def run_sensitivity(store, plan: Plan, finished: Mapping[str, str], best: str | None, *, device: str = "cpu",
                    prepare=None, announce: Announce = None) -> Sensitivity | None:
    """Every sweep of :data:`SWEEPS` on the FINISHED runs of SHADOW and ``best``, every seed."""
    models = tuple(m for m in (SHADOW, best) if m is not None)
    ids = table1_runs(plan, models, finished)
    if not ids:
        return None
    sweeps = {}
    for name in SWEEPS:
        param = parameter(name)
        sweep = collect_sweep(store, ids, param, param.default_values, episodes=plan.eval_episodes, device=device,
                              prepare=prepare, announce=announce)
        sweeps[name] = analyze_sweep(sweep)
    return Sensitivity(models, sweeps)


def run_uncertainty(store, plan: Plan, finished: Mapping[str, str], best: str | None, *, device: str = "cpu",
                    prepare=None, announce: Announce = None) -> tuple[dict[str, UncertaintyResult], list[str]]:
    """(run id -> the sigma analysis of its held-out records, notes) for SHADOW's and ``best``'s runs
    with a pursuer opponent model (one without predicts no sigma: a note says so)."""
    results, notes = {}, []
    for info in _runs(store, table1_runs(plan, tuple(m for m in (SHADOW, best) if m is not None), finished)):
        if not info.config.agents.pursuer.opponent_model.enabled:
            notes.append(f"{info.label} ({info.run_id}) has no pursuer opponent model: no sigma to analyse")
            continue
        eval_set, records, _ = held_out_records(store, info, episodes=plan.eval_episodes, device=device,
                                                prepare=prepare, announce=announce)
        try:
            result = uncertainty_analysis(records)
        except UsageError as exc:
            notes.append(f"{info.label} ({info.run_id}): {exc}")
            continue
        result.info, result.eval_set = info, eval_set
        results[info.run_id] = result
    return results, notes


def without_checkpoint(store, infos: Sequence[StoredRun]) -> list[str]:
    """"label (run id)" of each of ``infos`` whose checkpoint is not on this machine: a CheckpointError
    of theirs means "imported without it" (a note), of the others a real fault (raised)."""
    return [f"{i.label} ({i.run_id})" for i in infos if not has_checkpoint_file(store, i)]


def has_checkpoint_file(store, info: StoredRun) -> bool:
    """Whether the checkpoint ``info`` plays is on this machine (a run imported from a bundle has none)."""
    try:
        return find_checkpoint(store, info.run_id, step=info.checkpoint).file.is_file()
    except CheckpointError:
        return False


def plan_best_responses(store, plan: Plan, finished: Mapping[str, str], base: PEECConfig, *,
                        device: str = "cpu") -> dict[str, tuple[StoredRun, list[BestResponse]]]:
    """SHADOW run id -> (its stored run, the best responses to its players): both roles, fresh,
    seeds :data:`EXPLOIT_SEEDS`, ``base`` (the exploit budget's recipe) as their recipe. A run whose
    checkpoint is not on this machine (imported) is left out: its best responses are frozen to a file
    it has not, so only their stored results can be read."""
    out = {}
    for info in _runs(store, table1_runs(plan, (SHADOW,), finished)):
        if not has_checkpoint_file(store, info):
            continue
        responses = plan_exploit(store, info, roles=EXPLOIT_ROLES, method=SHADOW, inits=("fresh",),
                                 seeds=EXPLOIT_SEEDS, base=base, profile=EXPLOIT_PROFILE, episodes=None, device=device)
        out[info.run_id] = (info, responses)
    return out


def run_exploit(store, targets: Mapping[str, tuple[StoredRun, list[BestResponse]]],
                summaries: Mapping[str, Sequence[Mapping]], *, episodes: int, device: str = "cpu", prepare=None,
                announce: Announce = None) -> dict[str, ExploitResult]:
    """run id -> what the FINISHED best responses gain against its frozen players (their sweep done:
    ``summaries`` holds each target's ``run_sweep`` summaries)."""
    results = {}
    for run_id, (target, responses) in targets.items():
        by_job = {s["job"]: s for s in summaries.get(run_id, [])}
        found: dict[str, list] = {}
        for response in responses:
            summary = by_job.get(response.job.name)
            if summary is not None and summary["status"] == "FINISHED":
                (run,) = _runs(store, [summary["run"]])
                found.setdefault(response.frozen, []).append((response.init, run))
        if not found:
            continue
        played = collect_exploit(store, target, found, episodes=episodes, eval_seed=target.config.evaluation.seed,
                                 device=device, prepare=prepare, announce=announce)
        results[run_id] = analyze_exploit(played)
    return results


__all__ = ["PoolSeed", "Sensitivity", "run_pool", "best_baseline", "exploit_experiment", "finished_runs", "has_checkpoint_file", "table1_runs", "plan_best_responses", "run_exploit",
           "run_panel", "run_sensitivity", "run_uncertainty"]
