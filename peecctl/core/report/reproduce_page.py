"""The results report of a reproduction (``peecctl reproduce --out``, ``peecctl report --experiment
reproduce-BUDGET``): every claim's verdict, Table 1 beside the paper's numbers, the ablations, the
sensitivity and uncertainty analyses, the panel, exploitability, the figures, and marl-eval's JSON.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from peecctl.core.analysis.metrics import format_value
from peecctl.core.analysis.stats import format_p, iqm
from peecctl.core.experiments.crossplay import rank_agreement
from peecctl.core.experiments.reproduce_results import (
    PAPER_TABLE1,
    TABLE1_METRICS,
    Claim,
    Configuration,
    marl_eval_json,
    performance_profile,
)
from peecctl.core.experiments.reproduction import Results
from peecctl.core.report.cells import table_row
from peecctl.core.report.exploit_page import exploit_json
from peecctl.core.report.output import line_colors, save_figure, write_page
from peecctl.core.report.panel_page import panel_json
from peecctl.core.report.sensitivity_page import sweep_json, uncertainty_json

INTERVALS_FIGURE = "table1_intervals.png"
PROFILE_FIGURE = "table1_profile.png"
MARL_EVAL_SUFFIX = "_marl_eval.json"
PART_TITLES = {"table1": "Table 1", "ablate-opponent-model": "Opponent-model ablation",
               "ablate-lstm": "LSTM ablation", "sensitivity": "Sensitivity", "uncertainty": "Uncertainty"}


def _header(cells: Sequence[str]) -> list[str]:
    return [table_row(cells), table_row(["---"] * len(cells))]


def _p(value) -> str:
    return format_p(value) if value is not None and math.isfinite(value) else "—"


def _number(value, digits: int | None = None) -> str:
    """SPEC's display (:func:`format_value`: four significant digits, at most three decimals), or
    ``digits`` decimals; "—" when undefined."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return format_value(float(value), digits)


def aggregate_cell(configuration: Configuration, metric: str) -> str:
    """``"0.412 [0.350, 0.470]"``: the IQM over seeds and its 95 % stratified-bootstrap interval."""
    value, interval = configuration.aggregate(metric)
    if interval is None:
        return "—"
    return f"{_number(value)} [{_number(interval.low)}, {_number(interval.high)}]"


def table1_rows(rows: Mapping[str, Configuration], paper: Mapping[str, Mapping] | None = None) -> list[list[str]]:
    out = []
    for name, configuration in rows.items():
        if not configuration.seeds:
            continue
        cells = [name, str(len(configuration.seeds))]
        for metric in TABLE1_METRICS:
            cell = aggregate_cell(configuration, metric)
            if paper is not None:
                cell += f" ({_number(paper.get(name, {}).get(metric))})" if name in paper else ""
            cells.append(cell)
        out.append(cells)
    return out


def claim_rows(claims: Sequence[Claim]) -> list[list[str]]:
    return [[PART_TITLES.get(c.part, c.part), c.text, c.paper, c.project,
             f"{c.evidence.probability_of_improvement:.2f}", _p(c.evidence.seed_p_fdr), _p(c.evidence.pooled_p_fdr),
             f"**{c.verdict}**", c.reason] for c in claims]


def plot_intervals(rows: Mapping[str, Configuration], path: str | os.PathLike, metric: str = "P_win") -> Path:
    """rliable's interval plot: each configuration's IQM of ``metric`` over seeds with its 95 % interval."""
    names = [n for n, c in rows.items() if c.seeds]
    fig = Figure(figsize=(5.2, 0.35 * len(names) + 1.2), layout="constrained")
    ax = fig.subplots()
    colors = line_colors(names)
    for i, name in enumerate(names):
        value, interval = rows[name].aggregate(metric)
        ax.plot([interval.low, interval.high], [i, i], color=colors[name], linewidth=6, alpha=0.6,
                solid_capstyle="butt")
        ax.plot([value], [i], marker="|", color="black", markersize=12)
    ax.set_yticks(range(len(names)), names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel(f"IQM of {metric} over seeds (95 % stratified bootstrap)")
    return save_figure(fig, path)


def plot_profile(rows: Mapping[str, Configuration], path: str | os.PathLike, metric: str = "P_win") -> Path:
    """rliable's performance profile of run scores: the fraction of each configuration's seeds with
    ``metric`` above each threshold."""
    names = [n for n, c in rows.items() if c.seeds]
    taus = np.linspace(0.0, 1.0, 101)
    profiles = performance_profile({n: rows[n].per_seed(metric) for n in names}, taus)
    fig = Figure(figsize=(5.2, 3.4), layout="constrained")
    ax = fig.subplots()
    colors = line_colors(names)
    for name in names:
        ax.plot(taus, profiles[name], color=colors[name], label=name, linewidth=1.4,
                linestyle="-" if name == "shadow" else "--")
    ax.set_xlabel(f"{metric} threshold tau")
    ax.set_ylabel(f"fraction of seeds with {metric} > tau")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=6, frameon=False, ncol=2)
    return save_figure(fig, path)


def pool_lines(results: Results) -> list[str]:
    """Table 1 against the common pool: per configuration the IQM over seeds of its own-evader and its
    pool P_win, each seed's Kendall tau between the two orders, and the tau of the IQMs."""
    names = list(dict.fromkeys(n for seed in results.pool for n in seed.own))
    own = {n: iqm([s.own[n] for s in results.pool if n in s.own]) for n in names}
    pool = {n: iqm([s.pool[n] for s in results.pool if n in s.pool]) for n in names}
    lines = ["## Table 1 against a common pool of evaders", "",
             "Per seed, each pursuer against every learned evader of that seed's Table 1 (cross-play, its own "
             "included) and the reference evaders (flee, random steering), on the same held-out episodes; the "
             "mean P_win over the pool beside the paper's own-evader P_win (IQM over seeds).", ""]
    lines += _header(["model", "seeds", "own evader", "common pool"])
    lines += [table_row([n, str(sum(n in s.own for s in results.pool)), _number(own[n]), _number(pool[n])])
              for n in names]
    taus = ", ".join(f"seed {s.seed}: {_number(s.kendall_tau)}" for s in results.pool)
    lines += ["", f"Kendall's tau between the two orders: {taus}; of the IQMs: "
              f"{_number(rank_agreement([own[n] for n in names], [pool[n] for n in names]))}.", ""]
    return lines


def results_markdown(results: Results, links: Mapping[str, str], *, source: str) -> str:
    plan = results.plan
    lines = [f"# The SHADOW paper reproduced: {plan.budget} budget, seeds {', '.join(str(s) for s in plan.seeds)}",
             "", f"Store: `{source}`, experiment `{plan.experiment}`; {plan.eval_episodes} held-out episodes per "
             "evaluation. The seed is the unit of replication (SPEC 8): a value per seed is the mean over its "
             "held-out episodes; aggregates are the IQM over seeds with a 95 % stratified-bootstrap interval.", ""]
    lines += ["## Claims", "", "Each part's claims are one BH-FDR family, tested on the seeds' values and on the "
              "pooled episodes (SPEC 8). PoI: the probability of improvement over seeds in the claim's direction.", ""]
    if results.claims:
        lines += _header(["part", "claim", "paper", "project", "PoI", "FDR p (seeds)", "FDR p (pooled)",
                            "verdict", "reason"])
        lines += [table_row(row) for row in claim_rows(results.claims)]
    else:
        lines.append("No claim could be tested: no part of the plan has finished runs.")
    lines.append("")
    table1 = results.parts.get("table1")
    if table1:
        lines += ["## Table 1", "", "Each pursuer with its co-trained SHADOW evader; the paper's number in "
                  "parentheses (SPEC 7; — where it prints none).", ""]
        lines += _header(["model", "seeds", *TABLE1_METRICS])
        lines += [table_row(row) for row in table1_rows(table1, PAPER_TABLE1)]
        lines.append("")
        for name in (INTERVALS_FIGURE, PROFILE_FIGURE):
            if name in links:
                lines += [f"![{name}]({links[name]})", ""]
    if results.pool:
        lines += pool_lines(results)
    for part in ("ablate-opponent-model", "ablate-lstm"):
        rows = results.parts.get(part)
        if rows:
            lines += [f"## {PART_TITLES[part]}", "", "P_win is the pursuer's (what the evader concedes).", ""]
            lines += _header(["configuration", "seeds", *TABLE1_METRICS])
            lines += [table_row(row) for row in table1_rows(rows)]
            lines.append("")
    if results.sensitivity is not None:
        lines += ["## Sensitivity", "", f"SHADOW and the best baseline of Table 1 ({results.best_baseline or 'none'}); "
                  "OLS of each per-episode metric on the pinned parameter, every seed's episodes pooled per run.", ""]
        lines += _header(["sweep", "model", "metric", "slope", "R²", "FDR p"])
        for name, sweep in results.sensitivity.sweeps.items():
            for r in sweep.regressions.to_dict("records"):
                lines.append(table_row([name, r["model"], r["metric"], _number(r["slope"], 4), _number(r["r2"]),
                                        _p(r["p_fdr"])]))
        lines.append("")
    if results.uncertainty:
        lines += ["## Uncertainty", "", "OLS of the pursuer's sigma on the step position in the windows before "
                  "queries and before quiet control steps.", ""]
        lines += _header(["run", "model", "windows", "slope", "FDR p"])
        for run_id, result in results.uncertainty.items():
            for r in result.trend.to_dict("records"):
                lines.append(table_row([run_id, result.info.label if result.info else "", r["model"],
                                        _number(r["slope"], 4), _p(r["p_fdr"])]))
        lines.append("")
    if results.panel:
        lines += ["## The panel", "", "Each run's learned players against the reference players of SPEC 4b "
                  "(`peecctl panel RUN`, pooled over the other role's players).", ""]
        lines += [f"- {v.sentence()}" for panel in results.panel for v in panel.verdicts]
        lines.append("")
    if results.exploit:
        lines += ["## Exploitability", "", "Best responses (quick budget, fresh, 3 seeds) to each seed's SHADOW "
                  "players (SPEC 4c): the strongest legal response's P_win and its gain over the run's own opponent "
                  "(a lower bound on the exploitability).", ""]
        lines += _header(["run", "frozen", "bound", "P_win", "gain"])
        for run_id, result in results.exploit.items():
            for role in result.roles:
                bound = role.bound
                lines.append(table_row([run_id, role.frozen, str(bound["response"]), _number(bound["P_win"]),
                                        f"{bound['gain']:+.3f}"]))
        lines.append("")
    notes = [*plan.notes, *results.notes]
    if results.unfinished:
        notes.append(f"{len(results.unfinished)} best response(s) did not finish; `--resume` reruns them")
    if notes:
        lines += ["## Notes", "", *[f"- {n}" for n in notes], ""]
    return "\n".join(lines)


def results_json(results: Results, files: Sequence[Path] = ()) -> dict:
    """Every number of the report as JSON-ready data."""
    def configurations(rows: Mapping[str, Configuration]) -> list[dict]:
        out = []
        for name, c in rows.items():
            if not c.seeds:
                continue
            entry = {"configuration": name, "seeds": c.seeds, "runs": {str(s): r for s, r in c.runs.items()},
                     "per_seed": {m: c.per_seed(m).tolist() for m in TABLE1_METRICS}, "iqm": {}, "ci95": {}}
            for metric in TABLE1_METRICS:
                value, interval = c.aggregate(metric) if c.seeds else (float("nan"), None)
                entry["iqm"][metric] = value
                entry["ci95"][metric] = None if interval is None else [interval.low, interval.high]
            out.append(entry)
        return out

    return {
        "budget": results.plan.budget, "seeds": list(results.plan.seeds), "experiment": results.plan.experiment,
        "claims": [{"part": c.part, "claim": c.text, "paper": c.paper, "project": c.project, "verdict": c.verdict,
                    "reason": c.reason, "probability_of_improvement": c.evidence.probability_of_improvement,
                    "seed_p": c.evidence.seed_p, "seed_p_fdr": c.evidence.seed_p_fdr,
                    "pooled_p": c.evidence.pooled_p, "pooled_p_fdr": c.evidence.pooled_p_fdr}
                   for c in results.claims],
        "parts": {part: configurations(rows) for part, rows in results.parts.items()},
        "paper_table1": PAPER_TABLE1, "best_baseline": results.best_baseline,
        "pool": [{"seed": p.seed, "evaders": p.evaders, "own": p.own, "pool": p.pool, "kendall_tau": p.kendall_tau}
                 for p in results.pool],
        "panel": [panel_json(panel) for panel in results.panel],
        "sensitivity": None if results.sensitivity is None else {
            "models": list(results.sensitivity.models),
            **{name: sweep_json(sweep) for name, sweep in results.sensitivity.sweeps.items()}},
        "uncertainty": [uncertainty_json(r) for r in results.uncertainty.values()],
        "exploit": {run_id: exploit_json(r) for run_id, r in results.exploit.items()},
        "unfinished": results.unfinished, "notes": [*results.plan.notes, *results.notes],
        "files": [str(f) for f in files],
    }


def marl_eval_path(out: str | os.PathLike) -> Path:
    out = Path(out)
    return out.with_name(f"{out.stem}{MARL_EVAL_SUFFIX}")


def write_results_report(results: Results | Sequence[Results], out: str | os.PathLike, *,
                         source: str) -> list[Path]:
    """The markdown, its figures and ``<stem>_marl_eval.json`` beside it; returns [markdown, *others].
    Several reproductions (e.g. the quick and the default budget) make one page with a section per
    reproduction, its figures named after its budget and its marl-eval environment ``PEEC-<budget>``."""
    many = list(results) if not isinstance(results, Results) else [results]
    if not many:
        raise ValueError("no reproduction to report")
    prefixes = [f"{r.plan.budget}-" if len(many) > 1 else "" for r in many]
    tables = [{n: c for n, c in r.parts.get("table1", {}).items() if c.seeds} for r in many]

    def draw(folder: Path) -> dict[str, Path]:
        figures = {}
        for prefix, table1 in zip(prefixes, tables, strict=True):
            if table1:
                for name, plot in ((INTERVALS_FIGURE, plot_intervals), (PROFILE_FIGURE, plot_profile)):
                    figures[prefix + name] = plot(table1, folder / (prefix + name))
        return figures

    def markdown(links: Mapping[str, str]) -> str:
        pages = [results_markdown(r, {n: links[prefix + n] for n in (INTERVALS_FIGURE, PROFILE_FIGURE)
                                      if prefix + n in links}, source=source) for r, prefix in zip(many, prefixes, strict=True)]
        if len(pages) == 1:
            return pages[0]
        head = ["# The SHADOW paper reproduced", "", f"One section per budget ({', '.join(r.plan.budget for r in many)}), "
                "each with its own claims and verdicts.", ""]
        return "\n".join([*head, *("\n".join(_demoted(page)) for page in pages)])

    files = write_page(out, draw, markdown)
    path = marl_eval_path(out)
    data = marl_eval_json(many[0].parts) if len(many) == 1 else {
        environment: tasks for r in many
        for environment, tasks in marl_eval_json(r.parts, environment=f"PEEC-{r.plan.budget}").items()}
    path.write_text(json.dumps(data, indent=1), encoding="utf-8")
    return [*files, path]


def _demoted(page: str) -> list[str]:
    """A page's lines with each markdown heading one level lower (its title becomes a section)."""
    return [f"#{line}" if line.startswith("#") else line for line in page.split("\n")]
