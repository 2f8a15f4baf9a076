"""SPEC 8's reproduction protocol as one plan: the training jobs and the analyses after them.

``peecctl reproduce`` builds a :class:`Plan` for a budget (quick, default, paper), the seeds and
the parts asked (``--only``):

- ``table1``: SHADOW and the 11 pursuers of SPEC 5 (periodic for k = 5 ... 50), each co-trained
  with its SHADOW evader, one run per seed;
- ``ablate-opponent-model`` / ``ablate-lstm``: SHADOW's four configurations (neither / pursuer
  only / evader only / both have the component), one run per seed;
- ``pool``: Table 1 against a common pool of evaders, per seed: each of the seed's pursuers
  against every learned evader of the seed's Table 1 (cross-play) and the reference evaders;
- ``sensitivity``: the r_sh and rho sweeps of SHADOW and the best baseline of Table 1 (by IQM
  P_win over seeds), every seed; ``uncertainty``: the sigma analysis of the same runs' held-out
  records; ``panel``: every trained run against the reference players (SPEC 4b);
  ``exploit``: best responses to each seed's SHADOW pursuer and evader (SPEC 4c).

The training jobs are one sweep (:mod:`peecctl.core.experiments.executors`) in the experiment
``reproduce-<budget>``: a job is named after its configuration and seed (``shadow-seed0``,
``periodic-k40-seed1``, ``opponent-model-neither-seed2``), and a configuration that two parts
share is trained once (the ablations' "both" is Table 1's SHADOW). An analysis part needs
trained runs: ``pool``, ``sensitivity``, ``uncertainty`` and ``exploit`` need Table 1's (the best
baseline is chosen from it; exploit freezes its SHADOW runs), ``panel`` the training parts
asked, or Table 1's when none is; :func:`plan_reproduction` adds what a part needs and says so
(for exploit alone: only Table 1's SHADOW runs). A configuration is named after its Table 1 row
whenever it is one, whichever parts are asked, so a later plan with more parts finds its runs.

What a part costs is estimated from measured seconds (:mod:`peecctl.core.experiments.rates`):
the store's finished jobs of the same configuration first, else the rates measured on this
CPU kind and shipped with peecctl, else it is said to be unknown.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from peecctl.core.experiments.ablation import CONFIGURATIONS, ablation_configs, slug
from peecctl.core.experiments.executors import Job, sweep_jobs
from peecctl.core.experiments.sensitivity import parameter
from peecctl.core.foundation.config import PEECConfig, config_hash, from_dict
from peecctl.core.foundation.errors import UsageError
from peecctl.core.learning.methods import method_label, table_methods
from peecctl.core.simulation.reference import REFERENCE_EVADERS, REFERENCE_KS

#: Budget -> the shipped profile it trains with (None: the defaults).
BUDGETS: dict[str, str | None] = {"quick": "quick", "default": None, "paper": "paper"}
TRAINING_PARTS = ("table1", "ablate-opponent-model", "ablate-lstm")
ANALYSIS_PARTS = ("pool", "sensitivity", "uncertainty", "panel", "exploit")
PARTS = (*TRAINING_PARTS, *ANALYSIS_PARTS)
#: SPEC 8: at least 5 seeds at the quick budget and 3 at the others.
MIN_SEEDS = {"quick": 5, "default": 3, "paper": 3}
#: The analyses that read Table 1's runs.
NEEDS_TABLE1 = ("pool", "sensitivity", "uncertainty", "exploit")
#: The sweeps of the sensitivity part (``peecctl sensitivity`` subcommands).
SWEEPS = ("shooting-radius", "speed-ratio")
#: Exploit's best responses: SPEC 4c's "several seeds", at the quick budget, freshly initialised.
EXPLOIT_SEEDS = (0, 1, 2)
EXPLOIT_PROFILE = "quick"
EXPLOIT_ROLES = ("pursuer", "evader")
#: The Table 1 row the protocol is about.
SHADOW = "shadow"


def experiment_name(budget: str) -> str:
    """``reproduce-quick``: the experiment of a budget's training jobs."""
    return f"reproduce-{budget}"


def parse_budget(text: str) -> str:
    if text not in BUDGETS:
        raise UsageError(f"--budget {text!r}: choose one of {', '.join(BUDGETS)}")
    return text


def _names(option: str, text: str, known: Sequence[str], what: str) -> list[str]:
    """``a,b`` -> its names, each one of ``known``; else a usage error naming ``option``."""
    names = [n.strip() for n in str(text).split(",")]
    unknown = [n for n in names if n not in known]
    if unknown or "" in names:
        bad = ", ".join(repr(n) for n in unknown) or repr(text)
        raise UsageError(f"{option} {bad}: give {what} separated by commas, from {', '.join(known)}")
    return names


def parse_parts(text: str | None) -> tuple[str, ...]:
    """``--only table1,panel`` -> the parts in protocol order; None: every part."""
    if text is None:
        return PARTS
    names = _names("--only", text, PARTS, "parts")
    if len(set(names)) != len(names):
        raise UsageError(f"--only {text!r} names a part twice")
    return tuple(p for p in PARTS if p in names)


def config_name(config: PEECConfig) -> str:
    """A Table 1 row's job name part: ``shadow``, ``periodic-k40``, ``no-comm``."""
    return method_label(config).replace(" k=", "-k")


def part_configs(part: str, base: Callable[[dict], PEECConfig]) -> dict[str, PEECConfig]:
    """The configurations a training part trains, by name; ``base(method)`` resolves a method's
    config at the budget (the profile, then the method)."""
    if part == "table1":
        configs = [base(row["method"]) for row in table_methods()]
        return {config_name(c): c for c in configs}
    kind = part.removeprefix("ablate-")
    return {f"{kind}-{slug(name)}": cfg for name, cfg in ablation_configs(kind, base({"name": SHADOW})).items()}


def recipe_key(config: PEECConfig) -> str:
    """A config's hash with its seed set to 0: two parts' configurations that train the same thing,
    and the runs of one configuration, share it."""
    return config_hash(from_dict({"training": {"seed": 0}}, config))


@dataclass(frozen=True)
class PlannedJob:
    """One training job of the plan and what it stands for in each part that uses it."""

    job: Job
    configuration: str  # the job's name without its seed
    uses: tuple[tuple[str, str], ...]  # (part, row): ("table1", "shadow"), ("ablate-lstm", "both")

    @property
    def seed(self) -> int:
        return self.job.seed


@dataclass(frozen=True)
class Analysis:
    """One analysis step after the training: what it does, and the training jobs it reads."""

    part: str
    text: str
    jobs: tuple[str, ...]
    held_out_episodes: int  # episodes it plays (an estimate of its cost; 0: it only reads records)
    best_responses: int = 0  # training runs of exploit's best responses


@dataclass
class Plan:
    """What ``peecctl reproduce`` does for a budget, seeds and parts."""

    budget: str
    seeds: tuple[int, ...]
    parts: tuple[str, ...]  # the parts asked
    added: dict[str, tuple[str, ...]]  # part added -> the asked parts that need it
    experiment: str
    jobs: list[PlannedJob]
    analyses: list[Analysis]
    eval_episodes: int
    notes: list[str] = field(default_factory=list)

    def jobs_of(self, part: str) -> list[PlannedJob]:
        return [p for p in self.jobs if any(u[0] == part for u in p.uses)]

    def sweep(self) -> list[Job]:
        return [p.job for p in self.jobs]


def parse_rows(text: str | None, base: Callable[[dict], PEECConfig]) -> tuple[str, ...] | None:
    """``--rows periodic-k40,no-comm`` -> Table 1's rows in table order, SHADOW's always among them
    (the protocol is about it); None: every row."""
    if text is None:
        return None
    known = list(part_configs("table1", base))
    names = _names("--rows", text, known, "Table 1's rows")
    return tuple(n for n in known if n in names or n == SHADOW)


def plan_reproduction(budget: str, seeds: Sequence[int], parts: Sequence[str],
                      base: Callable[[dict], PEECConfig], *, eval_episodes: int = 500,
                      eval_seed: int | None = None, device: str = "cpu", experiment: str | None = None,
                      table1_rows: Sequence[str] | None = None) -> Plan:
    """The plan of ``parts`` at ``budget`` for ``seeds``; ``base(method)`` is the budget's config of a
    method (``{"name": "periodic", "k": 40}``); ``experiment``: the training jobs' (default
    :func:`experiment_name`); ``table1_rows``: Table 1's rows to train (:func:`parse_rows`; None:
    all). Refuses an empty seed list and unknown names."""
    parse_budget(budget)
    if not seeds:
        raise UsageError("--seeds is empty: give at least one seed, e.g. --seeds 0,1,2")
    unknown = [p for p in parts if p not in PARTS]
    if unknown:
        raise UsageError(f"unknown part(s) {', '.join(unknown)}; choose from {', '.join(PARTS)}")
    asked = tuple(p for p in PARTS if p in parts)
    added: dict[str, list[str]] = {}
    training = [p for p in TRAINING_PARTS if p in asked]
    rows: dict[str, set[str] | None] = dict.fromkeys(training)  # part -> its rows to train (None: all)
    for part in asked:
        if part in training:
            continue
        if part in NEEDS_TABLE1 or (part == "panel" and not any(p in asked for p in TRAINING_PARTS)):
            if "table1" not in asked:
                added.setdefault("table1", []).append(part)
                wanted = {SHADOW} if part == "exploit" else None  # exploit freezes SHADOW's runs only
                known = rows.get("table1", set())
                rows["table1"] = None if wanted is None or known is None else known | wanted
    training = [p for p in TRAINING_PARTS if p in rows]
    if table1_rows is not None and "table1" in rows:
        wanted = rows["table1"]
        rows["table1"] = set(table1_rows) if wanted is None else wanted & set(table1_rows) | {SHADOW}

    canonical = {recipe_key(c): name for name, c in part_configs("table1", base).items()}
    by_recipe: dict[str, tuple[str, PEECConfig, list[tuple[str, str]]]] = {}
    for part in training:
        for name, config in part_configs(part, base).items():
            if rows[part] is not None and name not in rows[part]:
                continue
            row = name if part == "table1" else next(c for c in CONFIGURATIONS if name.endswith(slug(c)))
            key = recipe_key(config)
            if key in by_recipe:
                by_recipe[key][2].append((part, row))
            else:
                by_recipe[key] = (canonical.get(key, name), config, [(part, row)])
    configs = {name: config for name, config, _ in by_recipe.values()}
    uses = {name: tuple(u) for name, _, u in by_recipe.values()}
    jobs = sweep_jobs(configs, [int(s) for s in seeds], eval_episodes=eval_episodes, eval_seed=eval_seed,
                      device=device)
    planned = [PlannedJob(job, job.name.rsplit("-seed", 1)[0], uses[job.name.rsplit("-seed", 1)[0]]) for job in jobs]

    table1 = [p.job.name for p in planned if any(u[0] == "table1" for u in p.uses)]
    shadow = [p.job.name for p in planned if ("table1", SHADOW) in p.uses]
    analyses: list[Analysis] = []
    n_seeds = len(seeds)
    if "pool" in asked:
        k = len(table1) // max(1, n_seeds)
        analyses.append(Analysis("pool", f"Table 1 against a common pool, per seed: each of its {k} pursuers against "
                                 f"its {k} learned evaders (cross-play) and {', '.join(REFERENCE_EVADERS)}",
                                 tuple(table1), n_seeds * k * (k + len(REFERENCE_EVADERS)) * eval_episodes))
    if "sensitivity" in asked:
        values = {name: parameter(name).default_values for name in SWEEPS}
        text = "; ".join(f"{parameter(n).symbol.split(' ')[0]} at {', '.join(f'{v:g}' for v in vs)}" for n, vs in values.items())
        episodes = sum(len(vs) for vs in values.values()) * eval_episodes * 2 * n_seeds
        analyses.append(Analysis("sensitivity", f"{text}: SHADOW and the best baseline of Table 1 (by IQM P_win "
                                 "over seeds), every seed, each value on the held-out episodes", tuple(table1),
                                 episodes))
    if "uncertainty" in asked:
        analyses.append(Analysis("uncertainty", "sigma before queries against quiet steps, on the held-out records of "
                                 "SHADOW and the best baseline of Table 1, every seed", tuple(table1), 0))
    if "panel" in asked:
        panel_jobs = [p.job.name for p in planned]
        cells = len(REFERENCE_EVADERS) + len(REFERENCE_KS) + 2  # its pursuer's, its evader's (oracle too), its pair
        analyses.append(Analysis("panel", f"`peecctl panel RUN` of every trained run ({len(panel_jobs)}): its "
                                 f"pursuer against {', '.join(REFERENCE_EVADERS)}; its evader against scripted k = "
                                 f"{', '.join(str(k) for k in REFERENCE_KS)} and the oracle", tuple(panel_jobs),
                                 len(panel_jobs) * cells * eval_episodes))
    if "exploit" in asked:
        responses = len(shadow) * len(EXPLOIT_ROLES) * len(EXPLOIT_SEEDS)
        references = len(REFERENCE_KS) + 1 + len(REFERENCE_EVADERS)
        analyses.append(Analysis("exploit", f"best responses ({EXPLOIT_PROFILE} budget, fresh, seeds "
                                 f"{', '.join(str(s) for s in EXPLOIT_SEEDS)}) to each seed's SHADOW pursuer and "
                                 "evader, then each plays its frozen player", tuple(shadow),
                                 len(shadow) * (references + len(EXPLOIT_SEEDS) * len(EXPLOIT_ROLES)) * eval_episodes,
                                 responses))
    notes = []
    if table1_rows is not None and "table1" in rows:
        notes.append(f"Table 1 trains {len(rows['table1'])} of its {len(canonical)} rows (--rows): "
                     f"{', '.join(n for n in canonical.values() if n in rows['table1'])}")
    if n_seeds < MIN_SEEDS[budget]:
        notes.append(f"SPEC 8 asks for at least {MIN_SEEDS[budget]} seeds at the {budget} budget; "
                     f"{n_seeds} given: the verdicts rest on fewer")
    return Plan(budget, tuple(int(s) for s in seeds), asked, {k: tuple(v) for k, v in added.items()},
                experiment or experiment_name(budget), planned, analyses, eval_episodes, notes)
