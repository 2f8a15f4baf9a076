"""A reproduction's analyses in one call: what ``peecctl reproduce`` and ``peecctl report`` show.

:func:`analyse` runs every analysis part of a plan on its FINISHED runs
(:mod:`peecctl.core.experiments.reproduce_steps`), reads each training part's held-out values
(:mod:`peecctl.core.experiments.reproduce_results`) and judges SPEC 7's claims. Best responses
(the exploit part) are trained by ``train_responses`` when one is given (``peecctl reproduce``);
without it only the FINISHED ones are read (``peecctl report``), so a report never trains; so are
those of a SHADOW run imported without its checkpoint (nothing to freeze).
:func:`plan_of_experiment` rebuilds the plan of a reproduction experiment from its runs, so its
report can be made again from the store (or from imported bundles) alone.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

from peecctl.core.experiments.ablation import ABLATIONS
from peecctl.core.experiments.evalsets import EvalSetId
from peecctl.core.experiments.exploit import (
    ExploitResult,
    analyze_exploit,
    collect_exploit,
    exploit_experiment,
    response_runs,
)
from peecctl.core.experiments.panel import PanelResult
from peecctl.core.experiments.reproduce import (
    BUDGETS,
    PARTS,
    SHADOW,
    TRAINING_PARTS,
    Plan,
    plan_reproduction,
)
from peecctl.core.experiments.reproduce_results import (
    Claim,
    Configuration,
    ablation_claims,
    collect_configurations,
    judge,
    sensitivity_claim,
    table1_claims,
    uncertainty_claim,
)
from peecctl.core.experiments.reproduce_steps import (
    PoolSeed,
    Sensitivity,
    best_baseline,
    finished_runs,
    plan_best_responses,
    run_exploit,
    run_panel,
    run_pool,
    run_sensitivity,
    run_uncertainty,
    table1_runs,
)
from peecctl.core.experiments.runs import stored_runs
from peecctl.core.experiments.sensitivity import UncertaintyResult
from peecctl.core.foundation.errors import UsageError

EXPERIMENT = re.compile(r"^reproduce-(?P<budget>[a-z]+)$")


@dataclass
class Results:
    """Everything a reproduction measured."""

    plan: Plan
    parts: dict[str, dict[str, Configuration]] = field(default_factory=dict)  # training part -> rows
    claims: list[Claim] = field(default_factory=list)
    best_baseline: str | None = None
    pool: list[PoolSeed] = field(default_factory=list)  # one per seed
    panel: list[PanelResult] = field(default_factory=list)  # one per run
    sensitivity: Sensitivity | None = None
    uncertainty: dict[str, UncertaintyResult] = field(default_factory=dict)
    exploit: dict[str, ExploitResult] = field(default_factory=dict)
    unfinished: list[dict] = field(default_factory=list)  # best responses that did not finish
    notes: list[str] = field(default_factory=list)


TrainResponses = Callable[[str, Sequence], list[dict]]  # (experiment, jobs) -> run_sweep's summaries


def analyse(store, plan: Plan, *, exploit_base=None, train_responses: TrainResponses | None = None,
            device: str = "cpu", prepare=None, announce=None) -> Results:
    """Every part of ``plan`` on the store's FINISHED runs of it (see the module docstring)."""
    common = {"device": device, "prepare": prepare, "announce": announce}
    finished = finished_runs(store, plan)
    results = Results(plan)
    asked = {step.part for step in plan.analyses}
    for part in TRAINING_PARTS:
        if plan.jobs_of(part):
            results.parts[part] = collect_configurations(store, plan, part, finished, **common)
    table1 = results.parts.get("table1", {})
    claims = table1_claims(table1)
    for kind, ablation in ABLATIONS.items():
        if f"ablate-{kind}" in results.parts:
            claims += ablation_claims(kind, ablation.component, results.parts[f"ablate-{kind}"])
    if asked & {"sensitivity", "uncertainty"}:
        results.best_baseline = best_baseline(table1)
    if "pool" in asked:
        results.pool, notes = run_pool(store, plan, finished, **common)
        results.notes += notes
    if "panel" in asked:
        results.panel, notes = run_panel(store, plan, finished, **common)
        results.notes += notes
    if "sensitivity" in asked:
        results.sensitivity = run_sensitivity(store, plan, finished, results.best_baseline, **common)
        if results.sensitivity is not None and SHADOW in table1:
            claim = sensitivity_claim(results.sensitivity.sweeps["shooting-radius"], table1[SHADOW].runs)
            claims += [claim] if claim is not None else []
    if "uncertainty" in asked:
        results.uncertainty, notes = run_uncertainty(store, plan, finished, results.best_baseline, **common)
        results.notes += notes
        shadow_runs = set(table1[SHADOW].runs.values()) if SHADOW in table1 else set()
        claim = uncertainty_claim([r for run, r in results.uncertainty.items() if run in shadow_runs])
        claims += [claim] if claim is not None else []
    if "exploit" in asked:
        targets = plan_best_responses(store, plan, finished, exploit_base, device=device) if train_responses else {}
        summaries: dict[str, list[dict]] = {}
        if train_responses is not None:
            for run_id, (_, responses) in targets.items():
                summaries[run_id] = train_responses(exploit_experiment(run_id), [r.job for r in responses])
                results.unfinished += [s for s in summaries[run_id] if s["status"] != "FINISHED"]
            results.exploit = run_exploit(store, targets, summaries, episodes=plan.eval_episodes, **common)
        found = {**results.exploit, **_stored_exploit(store, plan, finished, skip=set(targets), **common)}
        results.exploit = {run: found[run] for run in table1_runs(plan, (SHADOW,), finished) if run in found}
    results.claims = judge(claims)
    return results


def _stored_exploit(store, plan: Plan, finished: Mapping[str, str], *, skip=frozenset(),
                   **common) -> dict[str, ExploitResult]:
    """What the FINISHED best responses to each SHADOW run but those in ``skip`` gain (none trained here)."""
    out = {}
    ids = [run for run in table1_runs(plan, (SHADOW,), finished) if run not in skip]
    for target in (stored_runs(store, ids, "latest") if ids else []):
        found = response_runs(store, target)
        if found:
            played = collect_exploit(store, target, found, episodes=plan.eval_episodes,
                                     eval_seed=target.config.evaluation.seed, **common)
            out[target.run_id] = analyze_exploit(played)
    return out


def plan_of_experiment(store, experiment: str, base: Callable[[str], Callable[[dict], object]]) -> Plan:
    """The plan a reproduction experiment ran, rebuilt from its FINISHED runs: the budget from its name
    (``reproduce-BUDGET``), the seeds from the runs, a training part when a run of its own (not only
    SHADOW's) finished, each analysis whose records the store holds (the panel's cells, the sweeps'
    sets, best responses to SHADOW's runs; uncertainty reads the held-out records of Table 1), and
    the held-out episodes of the runs' evaluations; ``base(budget)`` as in :func:`plan_reproduction`.
    So the report reads what was measured and measures nothing new."""
    match = EXPERIMENT.match(experiment)
    if match is None or match["budget"] not in BUDGETS:
        raise UsageError(f"experiment {experiment!r} is not a reproduction (reproduce-{'|'.join(BUDGETS)})")
    budget = match["budget"]
    runs = store.runs(experiment=experiment, status="FINISHED")
    if not len(runs):
        raise UsageError(f"experiment {experiment!r} has no FINISHED run; run `peecctl reproduce --budget {budget}` "
                         "first (or import its bundles)")
    seeds = sorted({int(s) for s in runs["seed"]})
    names = set(runs["name"])
    full = plan_reproduction(budget, seeds, PARTS, base(budget))
    parts = [p for p in TRAINING_PARTS
             if any(j.job.name in names and j.configuration != SHADOW for j in full.jobs_of(p))]
    kinds = stored_kinds(store, list(runs["id"]))
    experiments = set(store.experiments()["name"])
    shadow = [run_id for name, run_id in zip(runs["name"], runs["id"], strict=True)
              if name in {j.job.name for j in full.jobs_of("table1") if j.configuration == SHADOW}]
    analyses = [*(["pool"] if "table1" in parts and "crossplay" in kinds else []),
                *(["sensitivity"] if "table1" in parts and "sensitivity" in kinds else []),
                *(["uncertainty"] if "table1" in parts else []),
                *(["panel"] if "panel" in kinds else []),
                *(["exploit"] if any(exploit_experiment(r) in experiments for r in shadow) else [])]
    if not parts and "panel" in analyses:
        analyses.remove("panel")  # the panel of SHADOW's runs alone would bring in Table 1's empty rows
    episodes = held_out_episodes(store, runs["id"].iloc[0])
    return plan_reproduction(budget, seeds, [*parts, *analyses], base(budget), eval_episodes=episodes,
                             experiment=experiment)


def stored_kinds(store, run_ids: Sequence[str]) -> set[str]:
    """What the runs' stored evaluation sets hold: ``panel`` (its evader against a reference pursuer),
    ``crossplay`` (its pursuer against another run's evader) and ``sensitivity`` (r_sh or rho pinned)."""
    kinds = set()
    for run_id in run_ids:
        for text in store.eval_sets(run_id)["eval_set"]:
            ident = EvalSetId.read(str(text))
            if ident is None:
                continue
            if ident.kind == "crossplay" or (ident.kind == "panel" and ident.pursuer is not None):
                kinds.add(ident.kind)  # a panel's evader against a scripted pursuer: the pool stores none
            if any(o.split("=")[0] in ("game.shooting_radius", "game.speed_ratio") for o in ident.overrides):
                kinds.add("sensitivity")
    return kinds


def held_out_episodes(store, run_id: str) -> int:
    """The episodes of a run's plain held-out evaluation (the most, if several; SPEC's 500 if none)."""
    sets = store.eval_sets(run_id)
    sizes = [ident.episodes for ident in (EvalSetId.read(str(s)) for s in sets["eval_set"])
             if ident is not None and ident.is_plain]
    return max(sizes) if sizes else 500
