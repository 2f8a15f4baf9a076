"""The report's "Table 1 against a common pool of evaders" (SPEC 8, issue 34).

The paper scores each pursuer against the evader co-trained with it, which mixes the pursuer's
skill with its evader's weakness. Here every reported pursuer is also scored against one pool of
evaders, the same for all of them: the learned evaders of every reported run and the reference
evaders of SPEC 4b (flee, random steering), on the same held-out seeds. Its cells are the ones
``peecctl panel RUN RUN ...`` stores (cross-play sets for learned against learned, panel sets for
the reference evaders); nothing is played here. The section shows each pursuer's P_win against its
own evader beside its mean over the pool, the two rank orders and Kendall's tau between them, per
run and, where runs differ only in their seed, per configuration (the mean over its seeds).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from peecctl.core.analysis.metrics import episode_values, format_value
from peecctl.core.experiments.crossplay import paired_mean, rank_agreement
from peecctl.core.report.cells import table_row
from peecctl.core.report.data import Model, Report
from peecctl.core.report.panel import latest_held_out
from peecctl.core.simulation.reference import REFERENCE_EVADERS, reference_label


@dataclass
class PoolRow:
    """One pursuer: P_win against its own evader and the mean over the pool (95 % half-width across the
    shared episodes, the pool's evaders playing the same seeds)."""

    label: str
    own: float
    pool: float
    pool_ci95: float


@dataclass
class CommonPool:
    """Every reported pursuer that has all its pool cells, and those that lack some."""

    evaders: list[str] = field(default_factory=list)  # the pool: learned evaders (model labels), then references
    rows: list[PoolRow] = field(default_factory=list)
    groups: list[PoolRow] = field(default_factory=list)  # per configuration, the means over its seeds
    missing: list[str] = field(default_factory=list)
    hint: str = ""

    @property
    def kendall_tau(self) -> float:
        return rank_agreement([r.own for r in self.rows], [r.pool for r in self.rows])

    @property
    def groups_tau(self) -> float:
        return rank_agreement([g.own for g in self.groups], [g.pool for g in self.groups])


def _pool_sets(model: Model, others: Sequence[Model]) -> dict[str, tuple[str, str]] | None:
    """The pool's evader -> (owner run, evaluation set) of ``model``'s pursuer against it; None when the
    model's numbers are not a latest held-out set (the cells are named after it)."""
    held_out = latest_held_out(model)
    if held_out is None:
        return None
    sets = {other.label: (model.run_id, model.eval_set if other.run_id == model.run_id
                          else str(held_out.with_(kind="crossplay", evader=other.run_id))) for other in others}
    sets |= {reference_label(name): (model.run_id, str(held_out.with_(kind="panel", evader=name)))
             for name in REFERENCE_EVADERS}
    return sets


def common_pool(store, models: Sequence[Model], groups: Sequence[tuple[str, Sequence[str]]] = ()) -> CommonPool:
    """The pool's rows of the reported runs (see the module docstring); ``groups``: (label, model labels) of
    the runs that differ only in their seed, one per configuration."""
    out = CommonPool(evaders=[m.label for m in models] + [reference_label(n) for n in REFERENCE_EVADERS])
    for model in models:
        sets = _pool_sets(model, models)
        stored = set(store.eval_sets(model.run_id)["eval_set"])
        if sets is None or any(eval_set not in stored for _, eval_set in sets.values()):
            out.missing.append(model.label)
            continue
        wins = {evader: episode_values(store.episodes(owner, eval_set=eval_set), model.width)["P_win"]
                .to_numpy(dtype=float) for evader, (owner, eval_set) in sets.items()}
        if len({len(w) for w in wins.values()}) != 1:
            out.missing.append(model.label)
            continue
        mean, ci = paired_mean(list(wins.values()))
        out.rows.append(PoolRow(model.label, float(wins[model.label].mean()), mean, ci))
    if out.missing:
        out.hint = "peecctl panel " + " ".join(m.run_id for m in models) + store.db_hint
    complete = {r.label: r for r in out.rows}
    for name, labels in groups:
        if len(labels) > 1 and all(label in complete for label in labels):
            rows = [complete[label] for label in labels]
            out.groups.append(PoolRow(name, float(np.mean([r.own for r in rows])),
                                      float(np.mean([r.pool for r in rows])), math.nan))
    return out


def _tau_text(tau: float) -> str:
    return "—" if math.isnan(tau) else f"{tau:.2f}"


def _order(rows: Sequence[PoolRow], key: str) -> list[str]:
    return [r.label for r in sorted(rows, key=lambda r: -getattr(r, key))]


def pool_section(report: Report, figures: Mapping[str, str], skipped: Mapping[str, str]) -> list[str]:
    """The common pool's table, the two orders and their agreement; the command that stores the cells
    where some are missing; nothing with a single model."""
    pool = report.pool
    if pool is None or len(report.models) < 2:
        return []
    out = ["", "## Table 1 against a common pool of evaders", ""]
    if not pool.rows:
        return out + ["_No pursuer has every cell of the common pool (each learned evader of these runs and the "
                      f"reference evaders) stored: `{pool.hint}` plays them, then report again._"]
    out += [f"Each pursuer's P_win against its own evader (the paper's column, Table 1) and its mean over one "
            f"pool of evaders shared by all: {', '.join(pool.evaders)} ({len(pool.evaders)}), on the same held-out "
            "episodes (± 95 % half-width across the episodes).", "",
            table_row(["model", "own evader", "common pool", "rank own", "rank pool"]), "|---|---|---|---|---|"]
    own, common = _order(pool.rows, "own"), _order(pool.rows, "pool")
    for r in pool.rows:
        out.append(table_row([r.label, format_value(r.own), f"{format_value(r.pool)} ± {format_value(r.pool_ci95)}",
                              str(own.index(r.label) + 1), str(common.index(r.label) + 1)]))
    out += ["", f"Order against the own evader: {', '.join(own)}; against the pool: {', '.join(common)}. "
            f"Kendall's tau {_tau_text(pool.kendall_tau)} over {len(pool.rows)} pursuers "
            "(1: the same order; the paper's column ranks the methods as the pool does only where it is near 1)."]
    if pool.groups:
        out += ["", "Per configuration (the mean over its seeds): "
                + "; ".join(f"{g.label} own {format_value(g.own)}, pool {format_value(g.pool)}" for g in pool.groups)
                + f". Kendall's tau {_tau_text(pool.groups_tau)}."]
    if pool.missing:
        out += ["", f"Not every pool cell is stored for {', '.join(pool.missing)}: `{pool.hint}`."]
    return out


def pool_json(report: Report) -> dict | None:
    pool = report.pool
    if pool is None:
        return None
    tau = pool.kendall_tau
    return {"evaders": pool.evaders, "missing": pool.missing, "hint": pool.hint or None,
            "kendall_tau": None if math.isnan(tau) else tau,
            "rows": [{"model": r.label, "own": r.own, "pool": r.pool, "pool_ci95": r.pool_ci95} for r in pool.rows],
            "groups": [{"model": g.label, "own": g.own, "pool": g.pool} for g in pool.groups]}
