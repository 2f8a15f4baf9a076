"""Across seeds: runs that differ only in ``training.seed`` grouped by configuration, their IQM and bootstrap interval."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from peecctl.core.analysis.metrics import UNDEFINED, MetricValue
from peecctl.core.analysis.stats import N_BOOT, iqm, stratified_bootstrap_ci
from peecctl.core.experiments.ablation import FREE_KEYS, DetectedAblation
from peecctl.core.experiments.runs import format_param, model_labels
from peecctl.core.report.cells import table_row
from peecctl.core.report.data import Model, Report

#: Across seeds: the per-seed metrics aggregated by their interquartile mean.
SEED_METRICS = ("P_win", "P_shot", "P_timeout", "C_ratio")
SEED_CONFIDENCE = 0.95


@dataclass
class SeedGroup:
    """One configuration trained with several seeds (runs that differ only in ``training.seed``).

    ``values[metric]`` is each run's own metric (its mean over its held-out episodes), in
    ``runs`` order; ``iqm`` their interquartile mean; ``ci`` the stratified-bootstrap
    percentile interval of the IQM (None with one seed).
    """

    label: str
    method: str
    runs: list[str]  # model labels
    run_ids: list[str]
    seeds: list[Any]
    values: dict[str, list[float]]
    iqm: dict[str, float]
    ci: dict[str, tuple[float, float] | None]


@dataclass
class SeedSummary:
    """The "Across seeds" section: a :class:`SeedGroup` per configuration, in row order."""

    groups: list[SeedGroup]
    metrics: tuple[str, ...]
    n_boot: int
    seed: int
    confidence: float
    notes: list[str]


def seed_groups(runs: Sequence[Mapping[str, Any]], params: Mapping[str, Mapping[str, Any]]) -> list[list[int]]:
    """Row indices of runs grouped by configuration: same method and same config but for
    ``ablation.FREE_KEYS`` (the seed, torch threads, parallel updates); groups in order of their first run. A run
    without a stored config is a group of its own."""
    groups: dict[Any, list[int]] = {}
    for i, r in enumerate(runs):
        config = params.get(r["id"], {})
        key = (str(r["method"]), tuple(sorted((k, repr(v)) for k, v in config.items() if k not in FREE_KEYS))
               if config else ("", r["id"]))
        groups.setdefault(key, []).append(i)
    return list(groups.values())


def seed_summary(runs: Sequence[Mapping[str, Any]], params: Mapping[str, Mapping[str, Any]],
                 models: Sequence[Model], metrics: Mapping[str, Mapping[str, MetricValue]],
                 detected: DetectedAblation | None = None, *, n_boot: int = N_BOOT, seed: int = 0,
                 confidence: float = SEED_CONFIDENCE, names: Sequence[str] = SEED_METRICS) -> SeedSummary | None:
    """Aggregate each configuration over its seeds (Agarwal et al. 2021); None when no
    configuration has runs with two different seeds.

    ``runs`` (dicts with ``id``, ``method``, ``seed``) and ``models`` are in the same row order.
    A configuration (:func:`configurations`) scores on a metric the interquartile mean
    (:func:`stats.iqm`) of its runs' own values (each the mean over that run's held-out
    episodes); its interval is the percentile interval of :func:`stats.stratified_bootstrap_ci`
    over the runs (one task: the runs are resampled with replacement), with ``n_boot``
    resamples and generator seed ``seed`` (the report's) for every cell. A metric undefined for
    a run leaves that run out of its cell.
    """
    groups = configurations(runs, params, detected)

    def seed_of(i: int) -> Any:
        return params.get(runs[i]["id"], {}).get("training.seed", runs[i].get("seed"))

    if not any(len({format_param(seed_of(i)) for i in g}) >= 2 for _, g in groups):
        return None
    notes: list[str] = []
    out = []
    for label, group in groups:
        ms = [models[i] for i in group]
        seeds = [seed_of(i) for i in group]
        repeated = list(dict.fromkeys(format_param(s) for s in seeds if seeds.count(s) > 1))
        if repeated:
            notes.append(f"Across seeds, {label}: several runs have seed {', '.join(repeated)}; each counts as a seed.")
        values, centre, cis = {}, {}, {}
        for name in names:
            vals = [metrics[m.label][name].value if metrics[m.label][name].defined else math.nan for m in ms]
            values[name] = vals
            finite = [v for v in vals if math.isfinite(v)]
            if len(finite) < len(vals):
                notes.append(f"Across seeds, {label}, {name}: undefined for {len(vals) - len(finite)} of its runs, "
                             "left out.")
            centre[name] = iqm(finite) if finite else math.nan
            cis[name] = (tuple(stratified_bootstrap_ci(finite, iqm, n_boot=n_boot, confidence=confidence, seed=seed))
                         if len(finite) >= 2 else None)
        out.append(SeedGroup(label=label, method=ms[0].method, runs=[m.label for m in ms],
                             run_ids=[m.run_id for m in ms], seeds=seeds, values=values, iqm=centre, ci=cis))
    return SeedSummary(groups=out, metrics=tuple(names), n_boot=int(n_boot), seed=int(seed),
                       confidence=float(confidence), notes=notes)


def configurations(runs: Sequence[Mapping[str, Any]], params: Mapping[str, Mapping[str, Any]],
                   detected: DetectedAblation | None = None) -> list[tuple[str, list[int]]]:
    """The runs grouped by configuration (:func:`seed_groups`), each with a label: its
    ablation configuration, else :func:`model_labels` of the groups' first runs with
    ``training.seed`` left out of their configs (``shadow``, ``periodic k=30``)."""
    groups = seed_groups(runs, params)
    reps = [runs[g[0]] for g in groups]
    if detected is not None:
        labels = [detected.configurations[r["id"]] for r in reps]
    else:
        free = {r["id"]: {k: v for k, v in params.get(r["id"], {}).items() if k not in FREE_KEYS} for r in reps}
        labels = model_labels(reps, free)
    return list(zip(labels, groups, strict=True))


def seed_lines(report: Report) -> list[str]:
    """The "Across seeds" section: IQM and stratified bootstrap interval per configuration, then each seed."""
    sm = report.seeds
    names = list(sm.metrics)
    out = ["", "## Across seeds", "", table_row(["Model", "Seeds", *names]), "|" + "---|" * (2 + len(names))]
    for g in sm.groups:
        cells = []
        for n in names:
            ci = g.ci[n]
            interval = f" [{ci[0]:.3f}, {ci[1]:.3f}]" if ci is not None and all(map(math.isfinite, ci)) else ""
            cells.append(UNDEFINED if not math.isfinite(g.iqm[n]) else f"{g.iqm[n]:.3f}{interval}")
        out.append(table_row([g.label, str(len(g.runs)), *cells]))
    out += ["", (
        "Per configuration (runs that differ only in `training.seed`): the interquartile mean (IQM, the mean of "
        "the middle 50% of the per-seed values, int(0.25 n) cut from each end, so with fewer than 4 seeds it is "
        "their mean) of each run's own value (its mean over its held-out episodes), in brackets its "
        f"{100 * sm.confidence:g}% stratified bootstrap percentile interval ({sm.n_boot} resamples of the seeds, "
        f"generator seed {sm.seed}; Agarwal et al. 2021, \"Deep RL at the edge of the statistical precipice\"). "
        "No interval with one seed; with few seeds the interval is coarse (it can only take values the seeds' "
        "resamples produce)."
    ), "", "### Per seed", "", table_row(["Model", "Seed", "Run", *names]), "|" + "---|" * (3 + len(names))]
    for g in sm.groups:
        for i, (seed, run_id) in enumerate(zip(g.seeds, g.run_ids, strict=True)):
            out.append(table_row([g.label, format_param(seed), f"`{run_id}`",
                             *(UNDEFINED if not math.isfinite(g.values[n][i]) else f"{g.values[n][i]:.3f}"
                               for n in names)]))
    return out


def seeds_section(report: Report, figures: Mapping[str, str], skipped: Mapping[str, str]) -> list[str]:
    """:func:`seed_lines` when some configuration has several seeds, else nothing."""
    return seed_lines(report) if report.seeds is not None else []


def seeds_json(report: Report) -> dict | None:
    """The across-seeds numbers: per configuration its runs, seeds, per-seed values, IQM and interval."""
    sm = report.seeds
    if sm is None:
        return None
    return {
        "metrics": list(sm.metrics), "statistic": "iqm", "interval": "stratified_bootstrap_ci",
        "n_boot": sm.n_boot, "seed": sm.seed, "confidence": sm.confidence,
        "groups": [{"label": g.label, "method": g.method, "runs": g.runs, "run_ids": g.run_ids,
                    "seeds": g.seeds, "n_seeds": len(g.runs), "values": g.values, "iqm": g.iqm,
                    "ci": {n: (list(ci) if ci is not None else None) for n, ci in g.ci.items()}}
                   for g in sm.groups],
    }

