"""The ablation view: an ablation experiment's configurations pooled over seeds, their tables and pairwise tests."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import pandas as pd

from peecctl.core.analysis.metrics import UNDEFINED, MetricValue, compute_metrics, format_metric
from peecctl.core.analysis.stats import ALPHA, N_BOOT, compare_models, fdr_bh, format_p
from peecctl.core.experiments.ablation import ABLATION_REFERENCE, DetectedAblation
from peecctl.core.report.cells import table_row
from peecctl.core.report.data import Model, Report

#: The ablation tables (the paper's appendix figures): outcomes, then communication.
ABLATION_OUTCOMES = ("P_win", "P_shot", "P_timeout")
ABLATION_COMMUNICATION = ("C_ratio", "C_gap")


@dataclass
class AblationSummary:
    """An ablation experiment per configuration (see :mod:`peecctl.core.experiments.ablation`).

    Attributes:
        name: the ablation (``opponent-model``, ``lstm``); component: what it switches.
        method: the pursuer's method of every run.
        configurations: those present, in the paper's order (neither, pursuer only, evader only, both).
        models: configuration -> the labels of its runs (one per seed).
        metrics: configuration -> :func:`compute_metrics` of its runs' episodes pooled.
        run_biac: configuration -> each run's own BIAC (NaN where undefined), in ``models`` order.
        tests: every pair of configurations (a before b in the paper's order) on each of
            ``ABLATION_OUTCOMES + ABLATION_COMMUNICATION``: the ``compare_models`` columns with
            ``reference`` = a and ``model`` = b, p_fdr Benjamini-Hochberg over all rows (one family).
        reference: the configuration the per-run significance table is tested against.
    """

    name: str
    component: str
    method: str
    configurations: list[str]
    models: dict[str, list[str]]
    metrics: dict[str, dict[str, MetricValue]]
    run_biac: dict[str, list[float]]
    tests: pd.DataFrame
    reference: str


def ablation_summary(detected: DetectedAblation, models: Sequence[Model], episodes: Mapping[str, pd.DataFrame],
                     width: float, *, alpha: float = ALPHA, n_boot: int = N_BOOT, seed: int = 0) -> AblationSummary:
    """Pool each configuration's runs (seeds) and test every pair of configurations.

    A configuration's metrics are those of its runs' held-out episodes together (every run
    plays the same held-out seeds, so k seeds give k x N episodes); the tests are
    :func:`compare_models` of each pair on the pooled per-episode values, BH-FDR corrected
    over all pairs and metrics at once.
    """
    present = detected.present()
    by_config = {c: [m for m in models if detected.configurations[m.run_id] == c] for c in present}
    pooled = {c: pd.concat([episodes[m.label] for m in ms], ignore_index=True) for c, ms in by_config.items()}
    metrics = {c: compute_metrics(frame, width) for c, frame in pooled.items()}
    run_biac = {c: [compute_metrics(episodes[m.label], m.width)["BIAC"].value for m in ms]
                for c, ms in by_config.items()}
    names = [*ABLATION_OUTCOMES, *ABLATION_COMMUNICATION]
    parts = []
    for i, a in enumerate(present):
        for b in present[i + 1:]:
            parts.append(compare_models({a: pooled[a], b: pooled[b]}, a, names, width=width, alpha=alpha,
                                        n_boot=n_boot, seed=seed))
    tests = pd.concat(parts, ignore_index=True)  # detect_ablation guarantees two configurations
    tests["p_fdr"] = fdr_bh(tests["p_raw"])
    tests["significant"] = (tests["p_fdr"] < alpha).to_numpy(dtype=bool)
    reference = ABLATION_REFERENCE if ABLATION_REFERENCE in present else present[0]
    method = models[0].method
    return AblationSummary(
        name=detected.ablation.name, component=detected.ablation.component, method=method, configurations=present,
        models={c: [m.label for m in ms] for c, ms in by_config.items()}, metrics=metrics, run_biac=run_biac,
        tests=tests, reference=reference)


def _ablation_cell(row: Mapping[str, Any]) -> str:
    """``"**2.6e-06** (−0.148)"``: FDR p (bold when significant) and the difference a − b; "—" if untested."""
    if not bool(row["tested"]):
        return UNDEFINED
    p = format_p(float(row["p_fdr"]))
    p = f"**{p}**" if bool(row["significant"]) else p
    return f"{p} ({float(row['difference']):+.3g})"


def ablation_lines(report: Report, figure: str | None) -> list[str]:
    """The ablation section: the BIAC bar chart, the outcome and communication tables per
    configuration, and the tests between every pair of configurations."""
    ab = report.ablation
    seeds = {c: len(ms) for c, ms in ab.models.items()}
    out = ["", f"## Ablation: {ab.component} ({ab.method})", "",
           "Configurations: which player has the " + ab.component + " (neither, pursuer only, evader only, both); "
           "each configuration's numbers pool the held-out episodes of its runs "
           f"({', '.join(f'{c}: {n} run(s)' for c, n in seeds.items())}).", ""]
    if figure:
        out += [f"![BIAC per configuration]({figure})", "",
                "BIAC (mean pursuer payoff / mean number of queries) per configuration, with its 95% interval "
                "(delta method)" + ("; dots: the runs (seeds) one by one." if max(seeds.values()) > 1 else "."), ""]
    header = ["Configuration", "Runs", "Episodes"]
    out += ["### Outcomes", "", table_row([*header, *ABLATION_OUTCOMES]), "|" + "---|" * (len(header) + 3)]
    for c in ab.configurations:
        mv = ab.metrics[c]
        out.append(table_row([c, str(seeds[c]), str(mv["P_win"].n), *(format_metric(mv[n]) for n in ABLATION_OUTCOMES)]))
    out += ["", "### Communication", "", table_row([*header, *ABLATION_COMMUNICATION, "BIAC"]),
            "|" + "---|" * (len(header) + 3)]
    for c in ab.configurations:
        mv = ab.metrics[c]
        out.append(table_row([c, str(seeds[c]), str(mv["P_win"].n),
                         *(format_metric(mv[n]) for n in (*ABLATION_COMMUNICATION, "BIAC"))]))
    out += ["", "Mean ± 95% CI half-width over the pooled episodes; — : undefined.", "",
            "### Tests between configurations", "",
            table_row(["Comparison (a vs b)", *ABLATION_OUTCOMES, *ABLATION_COMMUNICATION]),
            "|" + "---|" * (1 + len(ABLATION_OUTCOMES) + len(ABLATION_COMMUNICATION))]
    table = ab.tests.set_index(["reference", "model", "metric"])
    for i, a in enumerate(ab.configurations):
        for b in ab.configurations[i + 1:]:
            cells = [_ablation_cell(table.loc[(a, b, n)]) for n in (*ABLATION_OUTCOMES, *ABLATION_COMMUNICATION)]
            out.append(table_row([f"{a} vs {b}", *cells]))
    n_tests = int(ab.tests["tested"].sum())
    out += ["", (
        "FDR-corrected p-value (Benjamini-Hochberg over all "
        f"{n_tests} tests of this table) of a two-sided Mann-Whitney U test on the pooled per-episode values "
        "(0/1 outcome indicators for the P_ metrics) of configuration a against b; "
        f"**bold**: p < {report.alpha:g}. In parentheses the difference of the means, a − b. — : not tested "
        "(the metric is undefined for one side)."
    )]
    return out


def ablation_section(report: Report, figures: Mapping[str, str], skipped: Mapping[str, str]) -> list[str]:
    """:func:`ablation_lines` for an ablation experiment (with its BIAC figure), else nothing."""
    return ablation_lines(report, figures.get("ablation_biac")) if report.ablation is not None else []


def ablation_json(report: Report) -> dict | None:
    """The ablation's numbers: configurations, their runs, pooled metrics, per-run BIAC and the pairwise tests."""
    ab = report.ablation
    if ab is None:
        return None
    return {
        "name": ab.name, "component": ab.component, "method": ab.method, "configurations": ab.configurations,
        "reference": ab.reference, "models": ab.models, "run_biac": ab.run_biac,
        "metrics": {c: {n: mv.as_dict() for n, mv in ab.metrics[c].items()} for c in ab.configurations},
        "tests": ab.tests.to_dict("records"),
    }

