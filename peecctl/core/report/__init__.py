"""Markdown reports from the store: the paper's Table 1, tests against a reference, curves, trajectories.

The flow is three plain calls (``peecctl report`` is a thin skin over them)::

    from peecctl.core.report import build_report, select_runs, write_report, report_json
    store = Store("runs.db")
    report = build_report(store, select_runs(store, experiment="table1"), reference="shadow")
    files = write_report(report, "report.md")        # report.md + report_files/*.png
    data = report_json(report, files)                 # the same numbers, JSON-ready

* :func:`build_report` reads each run's held-out episodes (one evaluation set per run),
  computes the metrics with :func:`peecctl.core.analysis.metrics.compute_metrics`, compares every
  model with the reference by :func:`peecctl.core.analysis.stats.compare_models` (two-sided
  Mann-Whitney U, Benjamini-Hochberg over the whole table), writes one sentence per claim
  and collects the validation curves. No metric or test is computed here.
* :func:`write_report` renders the markdown and the figures beside it.
* An ablation experiment (runs that differ only in one ablation's switches, see
  :mod:`peecctl.core.experiments.ablation`) gets its own section: BIAC per configuration as a bar chart,
  the outcome and communication tables and tests between every pair of configurations
  (:func:`ablation_summary`).
* Training dynamics (:func:`training_dynamics`): every run's validation curves with the
  learning phases found by :func:`find_change_points` (binary segmentation with a BIC-like
  penalty) shaded, a table of the change points and phases, and the cumulative training
  rewards of pursuer and evader (:func:`cumulative_rewards`) for SHADOW, periodic k=30 and
  no-comm, as in the paper's training-dynamics figures.
* Runs that differ only in ``training.seed`` are aggregated per configuration
  (:func:`seed_summary`): the interquartile mean of the per-seed metrics with stratified
  bootstrap intervals (Agarwal et al. 2021).
* Figures are drawn on :class:`matplotlib.figure.Figure` objects with the Agg canvas, never
  through pyplot: no global backend is switched, so importing this module in a notebook
  leaves its inline plots alone, and no display is ever needed.

One module per part:

==============  ==========================================================================
``data``        :class:`Model` (a row), :class:`Sentence` (a claim), :class:`Report`
``selection``   choosing each run's evaluation set; the reference model (runs and labels:
                :mod:`peecctl.core.experiments.runs`)
``table1``      Table 1, the significance table, the summary sentences
``dynamics``    learning phases (change points) and cumulative training rewards
``seeds``       across seeds: IQM and stratified bootstrap interval per configuration
``panel``       against reference players: each run's stored ``peecctl panel`` cells and verdicts
``exploitability`` each run's stored best responses (``peecctl exploit``), analysed as it does
``ablation``    the ablation view: configurations pooled, their tables and pairwise tests
``figures``     every figure of the report (Agg canvas)
``cells``       markdown rows, number formats and JSON values the parts share
``output``      where a page and its figures go, writing them (every ``--out``)
``*_page``      the pages of ``peecctl panel``, ``crossplay``, ``exploit`` and ``sensitivity`` (``--out``, ``--json``)
``build``       :func:`build_report`: the store -> a :class:`Report`
``markdown``    the sections in order (``SECTIONS``), :func:`render_markdown`, :func:`write_report`
``json``        :func:`report_json`: Table 1's numbers, then one key per part (``JSON_PARTS``)
==============  ==========================================================================

A new part of the report is a module with its computation (called from :func:`build_report`,
kept on a :class:`Report` field), a section function ``(report, figures, skipped) -> lines``
added to ``markdown.SECTIONS`` and a ``(key, report -> data or None)`` entry in
``json.JSON_PARTS``.

``docs/report.md`` shows a report and records the choices made here.
"""

from peecctl.core.experiments.runs import (
    MAX_LABEL_PARAMS,
    ablation_labels,
    check_selection,
    model_labels,
    parse_run_list,
    run_labels,
    select_runs,
)
from peecctl.core.report.ablation import (
    ABLATION_COMMUNICATION,
    ABLATION_OUTCOMES,
    AblationSummary,
    ablation_json,
    ablation_lines,
    ablation_summary,
)
from peecctl.core.report.build import build_report
from peecctl.core.report.data import Model, Report, Sentence
from peecctl.core.report.dynamics import (
    CURVE_METRICS,
    MAX_CURVE_ROWS,
    MAX_REWARD_RUNS,
    PHASE_MAX_CHANGES,
    PHASE_MIN_POINTS,
    PHASE_PENALTY,
    REWARD_KEYS,
    REWARD_PREFERRED,
    VALIDATION_PREFIX,
    ChangePoints,
    Dynamics,
    cumulative_rewards,
    dynamics_json,
    dynamics_lines,
    find_change_points,
    learning_phases,
    reward_models,
    training_dynamics,
)
from peecctl.core.report.figures import (
    ABLATION_FIGURE,
    CURVES_FIGURE,
    FIGURE_FILES,
    MAX_TRAJECTORIES,
    REWARDS_FIGURE,
    TRAJECTORIES_FIGURE,
    Trajectory,
    TrajectorySource,
    example_episodes,
    plot_ablation_biac,
    plot_cumulative_rewards,
    plot_trajectories,
    plot_validation_curves,
)
from peecctl.core.report.json import JSON_PARTS, report_json
from peecctl.core.report.markdown import SECTIONS, render_markdown, write_report
from peecctl.core.report.output import FIGURE_DPI, check_output, figures_dir
from peecctl.core.report.seeds import (
    SEED_CONFIDENCE,
    SEED_METRICS,
    SeedGroup,
    SeedSummary,
    configurations,
    seed_groups,
    seed_lines,
    seed_summary,
    seeds_json,
)
from peecctl.core.report.selection import (
    DEFAULT_REFERENCE_METHOD,
    choose_eval_set,
    eval_set_summary,
    is_plain_eval_set,
    resolve_reference,
)
from peecctl.core.report.table1 import (
    significance_cell,
    significance_lines,
    summary_sentences,
    table1_lines,
)

__all__ = [
    "ABLATION_COMMUNICATION",
    "ABLATION_FIGURE",
    "ABLATION_OUTCOMES",
    "AblationSummary",
    "CURVES_FIGURE",
    "CURVE_METRICS",
    "ChangePoints",
    "DEFAULT_REFERENCE_METHOD",
    "Dynamics",
    "FIGURE_DPI",
    "FIGURE_FILES",
    "JSON_PARTS",
    "MAX_CURVE_ROWS",
    "MAX_LABEL_PARAMS",
    "MAX_REWARD_RUNS",
    "MAX_TRAJECTORIES",
    "Model",
    "PHASE_MAX_CHANGES",
    "PHASE_MIN_POINTS",
    "PHASE_PENALTY",
    "REWARDS_FIGURE",
    "REWARD_KEYS",
    "REWARD_PREFERRED",
    "Report",
    "SECTIONS",
    "SEED_CONFIDENCE",
    "SEED_METRICS",
    "SeedGroup",
    "SeedSummary",
    "Sentence",
    "TRAJECTORIES_FIGURE",
    "Trajectory",
    "TrajectorySource",
    "VALIDATION_PREFIX",
    "ablation_json",
    "ablation_labels",
    "ablation_lines",
    "ablation_summary",
    "build_report",
    "check_output",
    "check_selection",
    "choose_eval_set",
    "configurations",
    "cumulative_rewards",
    "dynamics_json",
    "dynamics_lines",
    "eval_set_summary",
    "example_episodes",
    "figures_dir",
    "find_change_points",
    "is_plain_eval_set",
    "learning_phases",
    "model_labels",
    "parse_run_list",
    "plot_ablation_biac",
    "plot_cumulative_rewards",
    "plot_trajectories",
    "plot_validation_curves",
    "render_markdown",
    "report_json",
    "resolve_reference",
    "reward_models",
    "run_labels",
    "seed_groups",
    "seed_lines",
    "seed_summary",
    "seeds_json",
    "select_runs",
    "significance_cell",
    "significance_lines",
    "summary_sentences",
    "table1_lines",
    "training_dynamics",
    "write_report",
]
