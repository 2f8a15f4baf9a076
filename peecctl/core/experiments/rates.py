"""What the protocol's work costs here: seconds of a training job and of held-out play, measured.

An estimate comes from, in this order:

1. the store: the median wall seconds (start to end) of the FINISHED runs of the plan's
   experiment trained with the same configuration up to the seed, whichever machine ran them;
2. ``rates.toml`` beside this module: seconds measured on a 2-core machine of this CPU kind
   (:func:`peecctl.core.foundation.machine.cpu_kind`), each cited in docs/performance.md; a
   configuration the file does not list is estimated at SHADOW's seconds of its budget;
3. nothing: the estimate is unknown, and says so.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from importlib import resources

import tomllib

from peecctl.core.experiments.evalsets import EvalSetId
from peecctl.core.experiments.exploit import exploit_experiment
from peecctl.core.experiments.reproduce import EXPLOIT_PROFILE, SHADOW, recipe_key
from peecctl.core.experiments.reproduce_steps import finished_runs
from peecctl.core.foundation.config import from_stored
from peecctl.core.simulation.reference import REFERENCE_EVADERS

RATES_FILE = "rates.toml"


@dataclass(frozen=True)
class Estimate:
    """Seconds (NaN: unknown) and where they come from."""

    seconds: float
    source: str

    @property
    def known(self) -> bool:
        return math.isfinite(self.seconds)


def shipped_rates() -> dict:
    """``rates.toml``: CPU kind -> {"machine": text, budget -> {"job": {configuration: s}, "held_out_per_1000": s}}."""
    text = (resources.files("peecctl.core.experiments") / RATES_FILE).read_text()
    return tomllib.loads(text)


def store_seconds(store, experiment: str | None = None) -> dict[str, float]:
    """recipe key -> median wall seconds (``duration_s``) of the store's FINISHED runs (of
    ``experiment`` when given)."""
    runs = store.runs(experiment=experiment, status="FINISHED")
    found: dict[str, list[float]] = {}
    for row in runs.to_dict("records"):
        seconds = row.get("duration_s")
        if seconds is None or not math.isfinite(float(seconds)):
            continue
        record = store.run(row["id"])
        try:
            key = recipe_key(from_stored(record["config"], record.get("config_schema")))
        except Exception:  # a run whose config this version cannot read says nothing about these jobs
            continue
        found.setdefault(key, []).append(float(seconds))
    return {k: statistics.median(v) for k, v in found.items()}


class Rates:
    """Estimates for one budget on one CPU kind, from the store's runs and the shipped table."""

    def __init__(self, kind: str, budget: str, measured: dict[str, float] | None = None, table: dict | None = None):
        self.kind, self.budget = kind, budget
        self.measured = measured or {}
        table = shipped_rates() if table is None else table
        self.machine = table.get(kind, {}).get("machine")
        self.table = table.get(kind, {}).get(budget, {})

    def job(self, configuration: str, config) -> Estimate:
        """One training job of ``configuration`` (its name in the plan) with ``config``."""
        key = recipe_key(config)
        if key in self.measured:
            return Estimate(self.measured[key], "this store's finished runs of it")
        jobs = self.table.get("job", {})
        if configuration in jobs:
            return Estimate(float(jobs[configuration]), f"measured on {self.kind}")
        if "shadow" in jobs:
            return Estimate(float(jobs["shadow"]), f"SHADOW's, measured on {self.kind} (this configuration not)")
        return Estimate(math.nan, f"not measured on {self.kind} at the {self.budget} budget")

    def held_out(self, episodes: int) -> Estimate:
        """Playing ``episodes`` held-out episodes."""
        rate = self.table.get("held_out_per_1000")
        if rate is None:
            return Estimate(math.nan, f"not measured on {self.kind} at the {self.budget} budget")
        return Estimate(float(rate) * episodes / 1000.0, f"measured on {self.kind}")


#: the game settings a sensitivity sweep pins (its sets carry them as overrides)
SWEPT_KEYS = ("game.shooting_radius", "game.speed_ratio")


def _sets(store, run_id: str, episodes: int) -> list[tuple[EvalSetId, int]]:
    """(set id, stored episodes) of a run's evaluation sets of ``episodes`` held-out episodes."""
    out, sets = [], store.eval_sets(run_id)
    for text, count in zip(sets["eval_set"], sets["episodes"], strict=True):
        ident = EvalSetId.read(str(text))
        if ident is not None and ident.episodes == episodes and ident.checkpoint is None:
            out.append((ident, int(count)))
    return out


def _plain_panel(ident: EvalSetId) -> bool:
    return ident.kind == "panel" and not ident.overrides and not ident.digests


#: part -> whether a stored set (id, the step's runs, the run's best responses) is part of its work.
_PART_SETS = {
    "panel": lambda ident, mine, extra: _plain_panel(ident) or ident.is_plain,  # its pair: the held-out set
    "pool": lambda ident, mine, extra: ((ident.kind == "crossplay" and ident.evader in mine) or ident.is_plain
                                        or (_plain_panel(ident) and ident.evader in REFERENCE_EVADERS)),
    "sensitivity": lambda ident, mine, extra: any(o.split("=")[0] in SWEPT_KEYS for o in ident.overrides),
    "exploit": lambda ident, mine, extra: _plain_panel(ident) or (ident.kind == "crossplay" and ident.evader in extra),
}


def stored_work(store, plan, step, finished) -> tuple[int, int]:
    """(held-out episodes, best responses) of analysis ``step`` that the store already holds for the
    plan's FINISHED runs: they are read, not played or trained again. Counted from the stored sets of
    the step's runs: the panel's cells (``panel`` sets and the held-out set); the pool's cross-play
    among the seed's runs, its own pairs (the held-out sets) and its cells against the reference
    evaders; the sweeps' sets with r_sh or rho pinned; exploit's FINISHED best responses, their
    cross-play with the frozen run and its panel cells."""
    runs = [finished[job] for job in step.jobs if job in finished]
    mine, episodes, responses = set(runs), 0, 0
    for run in runs:
        extra = set(store.finished_run_ids(exploit_experiment(run))) if step.part == "exploit" else set()
        responses += len(extra)
        wanted = _PART_SETS.get(step.part)
        if wanted is not None:
            episodes += sum(count for ident, count in _sets(store, run, plan.eval_episodes)
                            if wanted(ident, mine, extra))
        for response in extra:
            episodes += sum(count for ident, count in _sets(store, response, plan.eval_episodes)
                            if ident.kind == "crossplay" and ident.evader == run)
    return episodes, responses


def estimate_plan(plan, store, kind: str, response_config, workers: int = 1) -> tuple[list[dict], list[dict], dict]:
    """(job rows, analysis rows, totals) of a reproduction plan with their estimated seconds on a
    machine of ``kind``; ``store`` (or None) gives its FINISHED jobs and their measured seconds;
    ``response_config``: the config of exploit's best responses (priced as SHADOW's job of the
    exploit budget). The total leaves unknown estimates out (``totals["unknown"]`` counts them).
    ``totals["wall_seconds"]``: the training jobs shared among ``workers`` and the analyses one
    after another (as `reproduce` runs them); a job's rate is its wall seconds with as many jobs
    beside it as its measurement says. An analysis is priced on what the store does not hold yet
    (:func:`stored_work`)."""
    finished = finished_runs(store, plan) if store is not None else {}
    measured = store_seconds(store, plan.experiment) if store is not None else {}
    rates = Rates(kind, plan.budget, measured)
    responses = Rates(kind, EXPLOIT_PROFILE).job(SHADOW, response_config)
    jobs = []
    for planned in plan.jobs:
        estimate = rates.job(planned.configuration, planned.job.peec_config())
        done = planned.job.name in finished
        jobs.append({"job": planned.job.name, "parts": ", ".join(f"{p}: {row}" for p, row in planned.uses),
                     "status": "FINISHED" if done else "to do", "seconds": 0.0 if done else estimate.seconds,
                     "estimate_s": estimate.seconds, "source": estimate.source})
    analyses = []
    for step in plan.analyses:
        stored_episodes, stored_responses = stored_work(store, plan, step, finished) if store is not None else (0, 0)
        episodes = max(0, step.held_out_episodes - stored_episodes)
        trained = max(0, step.best_responses - stored_responses)
        play = rates.held_out(episodes)
        seconds, source = play.seconds, play.source
        if trained:
            seconds += trained * responses.seconds
        if step.best_responses:
            source = f"{play.source}; best responses: {responses.source}"
        if stored_episodes or stored_responses:
            source += f"; {step.held_out_episodes - episodes} of {step.held_out_episodes} episodes stored"
            if step.best_responses:
                source += f", {step.best_responses - trained} of {step.best_responses} best responses"
        analyses.append({"part": step.part, "what": step.text, "held_out_episodes": episodes,
                         "best_responses": trained, "seconds": seconds, "source": source})
    parts = [row["seconds"] for row in (*jobs, *analyses)]
    training = math.fsum(j["seconds"] for j in jobs if math.isfinite(j["seconds"]))
    analysing = math.fsum(a["seconds"] for a in analyses if math.isfinite(a["seconds"]))
    totals = {"cpu_kind": kind, "machine": rates.machine, "jobs": len(jobs),
              "jobs_finished": sum(j["status"] == "FINISHED" for j in jobs),
              "seconds": training + analysing, "workers": workers,
              "wall_seconds": training / max(1, workers) + analysing,
              "unknown": sum(not math.isfinite(s) for s in parts)}
    return jobs, analyses, totals
