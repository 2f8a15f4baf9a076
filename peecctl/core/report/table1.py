"""Table 1, the significance table against the reference and the summary sentences."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import pandas as pd

from peecctl.core.analysis.metrics import (
    GROUPS,
    METRIC_GROUPS,
    METRIC_NAMES,
    UNDEFINED,
    MetricValue,
    format_metric,
    metric_spec,
)
from peecctl.core.analysis.stats import ALPHA, describe_comparison, format_p
from peecctl.core.report.cells import table_row
from peecctl.core.report.data import Report, Sentence


def summary_sentences(
    comparison: pd.DataFrame,
    metrics: Mapping[str, Mapping[str, MetricValue]],
    order: Sequence[str],
    reference: str,
    alpha: float = ALPHA,
) -> list[Sentence]:
    """The claims of a report, one sentence each, in the paper's words.

    First which model has the highest P_win; then, per other model, the P_win comparison
    (always, as the headline) and every other tested metric whose difference is significant
    (FDR p < alpha). Sentences come from :func:`peecctl.core.analysis.stats.describe_comparison`; a
    P_win difference that is not significant says so.
    """
    out: list[Sentence] = []
    ranked = sorted((m for m in order if metrics[m]["P_win"].defined),
                    key=lambda m: (-metrics[m]["P_win"].value, order.index(m)))
    if len(ranked) >= 2:
        first, second = ranked[0], ranked[1]
        tie = metrics[first]["P_win"].value == metrics[second]["P_win"].value
        lead = "shares the highest" if tie else "has the highest"
        out.append(Sentence(None, "P_win", (
            f"{first} {lead} P_win of the {len(ranked)} models "
            f"({format_metric(metrics[first]['P_win'])}); next is {second} ({format_metric(metrics[second]['P_win'])})."
        ), None))
    for model in order:
        if model == reference:
            continue
        rows = comparison[comparison["model"] == model]
        for row in rows.to_dict("records"):
            tested = bool(row["tested"])
            significant = tested and bool(row["significant"])
            if row["metric"] != "P_win" and not significant:
                continue
            text = describe_comparison(row)
            if row["metric"] == "P_win" and tested and not significant:
                text += f"; not significant at FDR {alpha:g}"
            out.append(Sentence(model, row["metric"], text + ".", significant if tested else None))
    return out


def _grouped_header(names: Sequence[str]) -> list[str]:
    """Two header lines like the paper's Table 1: group names over their metric columns."""
    groups = [g for g in GROUPS if any(n in METRIC_GROUPS[g] for n in names)]
    top = [""]
    for g in groups:
        members = [n for n in METRIC_GROUPS[g] if n in names]
        top += [g] + [""] * (len(members) - 1)
    return [table_row(top), "|" + "---|" * len(top), table_row(["**Model**"] + [f"**{n}**" for n in names])]


def _grouped_names(per_episode_only: bool = False) -> list[str]:
    return [n for g in GROUPS for n in METRIC_GROUPS[g]
            if not per_episode_only or metric_spec(n).per_episode]


def table1_lines(report: Report) -> list[str]:
    """Table 1 as markdown lines: a row per model, "mean ± 95% CI half-width", "—" when undefined."""
    names = _grouped_names()
    lines = _grouped_header(names)
    for m in report.models:
        label = f"**{m.label}**" if m.reference else m.label
        lines.append(table_row([label] + [format_metric(report.metrics[m.label][n]) for n in names]))
    return lines


def significance_cell(row: Mapping[str, Any]) -> str:
    """``"**0.013** (0.55)"``: FDR p (bold when significant) and P(reference > model); "—" if untested."""
    if not bool(row["tested"]):
        return UNDEFINED
    p = format_p(float(row["p_fdr"]))
    p = f"**{p}**" if bool(row["significant"]) else p
    return f"{p} ({float(row['prob_improvement']):.2f})"


def significance_lines(report: Report) -> list[str]:
    """The significance table: a row per non-reference model, a column per per-episode metric."""
    names = _grouped_names(per_episode_only=True)
    lines = _grouped_header(names)
    table = report.comparison.set_index(["model", "metric"])
    for m in report.models:
        if m.reference:
            continue
        cells = [significance_cell(table.loc[(m.label, n)]) for n in names]
        lines.append(table_row([m.label] + cells))
    return lines


def _undefined_lines(report: Report) -> list[str]:
    lines = []
    for m in report.models:
        for n in METRIC_NAMES:
            mv = report.metrics[m.label][n]
            if not mv.defined:
                lines.append(f"- {m.label}, {n}: {mv.reason}")
    return lines


def table1_section(report: Report, figures: Mapping[str, str], skipped: Mapping[str, str]) -> list[str]:
    """The Table 1 section: the table, its caption and the metrics left undefined."""
    ref = report.reference.label
    out = ["", "## Table 1: outcomes, communication and efficiency", ""]
    out += table1_lines(report)
    out += ["", (
        "Mean ± 95% CI half-width (1.96 × standard error) over each model's held-out episodes "
        "(see Models; C_gap is taken over episodes with at least two queries, D_comm over episodes "
        "with a query). — : undefined. P_win, P_shot, P_timeout: fractions of episodes; C_ratio: "
        "fraction of steps with a query; C_gap: steps between queries; D_comm: distance at the last "
        "query / W; BIAC: mean pursuer payoff / mean number of queries (interval by the delta method); "
        f"T_len: steps; S_P, S_E: per-step mean steering cost. Bold: the reference, {ref}."
    )]
    undefined = _undefined_lines(report)
    if undefined:
        out += ["", "Undefined metrics:", ""] + undefined
    return out


def significance_section(report: Report, figures: Mapping[str, str], skipped: Mapping[str, str]) -> list[str]:
    """The significance section against the reference, with its caption; none with a single model."""
    if len(report.models) <= 1:
        return []
    ref = report.reference.label
    n_tests = int(report.comparison["tested"].sum()) if len(report.comparison) else 0
    out = ["", f"## Significance against {ref}", ""]
    out += significance_lines(report)
    out += ["", (
        f"FDR-corrected p-value (Benjamini-Hochberg over all {n_tests} tests of this table) of a "
        f"two-sided Mann-Whitney U test on per-episode values (0/1 outcome indicators for the P_ "
        f"metrics), {ref} against the row's model; **bold**: p < {report.alpha:g}. In parentheses "
        f"the probability of improvement P({ref} > model) + ½ P(tie), not direction-adjusted: for "
        "P_shot, P_timeout, T_len and the steering costs a value below 0.5 favours "
        f"{ref}'s pursuer. — : not tested (the metric is undefined for one side). BIAC, a ratio of "
        "means without per-episode values, is not tested; its bootstrap interval is in `--json`."
    )]
    return out


def summary_section(report: Report, figures: Mapping[str, str], skipped: Mapping[str, str]) -> list[str]:
    """The summary: one bullet per generated claim (see :func:`summary_sentences`)."""
    if not report.sentences:
        return []
    return ["", "## Summary", ""] + [f"- {s.text}" for s in report.sentences]

