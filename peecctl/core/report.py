"""Markdown reports from the store: the paper's Table 1, tests against a reference, curves, trajectories.

The flow is three plain calls (``peecctl report`` is a thin skin over them)::

    from peecctl.core.report import build_report, select_runs, write_report, report_json
    store = Store("runs.db")
    report = build_report(store, select_runs(store, experiment="table1"), reference="shadow")
    files = write_report(report, "report.md")        # report.md + report_files/*.png
    data = report_json(report, files)                 # the same numbers, JSON-ready

* :func:`build_report` reads each run's held-out episodes (one evaluation set per run),
  computes the metrics with :func:`peecctl.core.metrics.compute_metrics`, compares every
  model with the reference by :func:`peecctl.core.stats.compare_models` (two-sided
  Mann-Whitney U, Benjamini-Hochberg over the whole table), writes one sentence per claim
  and collects the validation curves. No metric or test is computed here.
* :func:`write_report` renders the markdown and the figures beside it.
* An ablation experiment (runs that differ only in one ablation's switches, see
  :mod:`peecctl.core.ablation`) gets its own section: BIAC per configuration as a bar chart,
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

``docs/report.md`` shows a report and records the choices made here.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from peecctl.core.ablation import (
    ABLATION_REFERENCE,
    CONFIGURATIONS,
    FREE_KEYS,
    DetectedAblation,
    detect_ablation,
)
from peecctl.core.config import GameConfig
from peecctl.core.errors import RunNotFound, UsageError
from peecctl.core.metrics import (
    GROUPS,
    METRIC_GROUPS,
    METRIC_NAMES,
    OUTCOMES,
    UNDEFINED,
    MetricValue,
    compute_metrics,
    format_metric,
    metric_spec,
)
from peecctl.core.stats import (
    ALPHA,
    N_BOOT,
    compare_models,
    describe_comparison,
    fdr_bh,
    format_p,
    iqm,
    stratified_bootstrap_ci,
)
from peecctl.core.store.engine import display_url

#: Validation curve keys (``validation/<metric>`` metric rows) drawn in the curves figure, in order.
CURVE_METRICS = ("P_win", "P_shot", "P_timeout", "C_ratio", "C_gap")
VALIDATION_PREFIX = "validation/"
#: Example trajectories drawn for the reference model (one per outcome first, then the next ones).
MAX_TRAJECTORIES = 4
#: A label shows at most this many differing config params; more, and the run name is used.
MAX_LABEL_PARAMS = 2
CURVES_FIGURE = "validation_curves.png"
TRAJECTORIES_FIGURE = "trajectories.png"
ABLATION_FIGURE = "ablation_biac.png"
#: The ablation tables (the paper's appendix figures): outcomes, then communication.
ABLATION_OUTCOMES = ("P_win", "P_shot", "P_timeout")
ABLATION_COMMUNICATION = ("C_ratio", "C_gap")
FIGURE_DPI = 120
DEFAULT_REFERENCE_METHOD = "shadow"
#: Training dynamics: the change-point method's defaults (see :func:`find_change_points`).
PHASE_MIN_POINTS = 3  # validations in the shortest phase
PHASE_PENALTY = 1.5  # multiple of the Schwarz (BIC) penalty per change point
PHASE_MAX_CHANGES = 8
#: Per-run rows of the validation-curve figure (all runs stay in the tables and --json).
MAX_CURVE_ROWS = 12
#: Mean payoff of the training episodes finished since the previous validation (CoTraining.validate).
REWARD_KEYS = {"pursuer": "train/pursuer_payoff", "evader": "train/evader_payoff"}
#: The paper's cumulative-reward figure compares these (method, periodic k or None), in this order.
REWARD_PREFERRED = (("shadow", None), ("periodic", 30), ("no-comm", None))
MAX_REWARD_RUNS = 6
REWARDS_FIGURE = "cumulative_rewards.png"
#: Across seeds: the per-seed metrics aggregated by their interquartile mean.
SEED_METRICS = ("P_win", "P_shot", "P_timeout", "C_ratio")
SEED_CONFIDENCE = 0.95


# -- data --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Trajectory:
    """One played episode, step by step, for the trajectory figure.

    The store keeps no per-step positions; whoever can replay an episode (from its seed, with
    the run's policies) builds these.

    Attributes:
        pursuer_xy: (T, 2) pursuer positions (m) on the [0, W] x [0, H] map, row 0 the start.
        evader_xy: (T, 2) evader positions (m), same rows.
        query_steps: the rows of the position arrays at which each query is marked (ints in
            [0, T - 1]). For records of ``rollout.play_episodes`` a query at step t reveals the
            state after that step's move, which is row t + 1 when row 0 is the start.
        distance: (T,) pursuer-evader distance (m); default: computed from the positions.
        outcome: ``"capture"`` | ``"shot"`` | ``"timeout"``.
        seed: the episode seed, shown in the panel title (optional).
    """

    pursuer_xy: np.ndarray
    evader_xy: np.ndarray
    query_steps: Sequence[int]
    outcome: str
    distance: np.ndarray | None = None
    seed: int | None = None

    def __post_init__(self) -> None:
        pursuer = np.asarray(self.pursuer_xy, dtype=float)
        evader = np.asarray(self.evader_xy, dtype=float)
        if pursuer.ndim != 2 or pursuer.shape[1] != 2 or len(pursuer) < 1:
            raise UsageError(f"trajectory pursuer_xy must have shape (T, 2), got {pursuer.shape}")
        if evader.shape != pursuer.shape:
            raise UsageError(f"trajectory evader_xy has shape {evader.shape}, pursuer_xy {pursuer.shape}")
        steps = np.asarray(list(self.query_steps), dtype=float).reshape(-1)
        if len(steps) and ((steps != np.round(steps)).any() or steps.min() < 0 or steps.max() >= len(pursuer)):
            raise UsageError(f"trajectory query_steps must be row indices in [0, {len(pursuer) - 1}]")
        if self.distance is None:
            distance = np.linalg.norm(pursuer - evader, axis=1)
        else:
            distance = np.asarray(self.distance, dtype=float).reshape(-1)
            if len(distance) != len(pursuer):
                raise UsageError(f"trajectory distance has {len(distance)} steps, the positions {len(pursuer)}")
        if self.outcome not in OUTCOMES:
            raise UsageError(f"trajectory outcome {self.outcome!r} must be one of {', '.join(OUTCOMES)}")
        object.__setattr__(self, "pursuer_xy", pursuer)
        object.__setattr__(self, "evader_xy", evader)
        object.__setattr__(self, "query_steps", steps.astype(np.int64))
        object.__setattr__(self, "distance", distance)


#: Replays example episodes of a run: called with the run id and the example episode records
#: (rows of ``Store.episodes`` for the run's evaluation set, with their seeds).
TrajectorySource = Callable[[str, pd.DataFrame], Sequence[Trajectory]]


@dataclass(frozen=True)
class Model:
    """One row of the report: a run, its label and the evaluation set its numbers come from."""

    run_id: str
    label: str
    method: str
    name: str
    experiment: str
    status: str
    eval_set: str
    episodes: int
    width: float  # W (m), from the run's config (the unit of D_comm)
    height: float  # H (m)
    reference: bool = False


@dataclass(frozen=True)
class Sentence:
    """One generated claim: which model and metric it is about, its text, whether it is significant."""

    model: str | None  # None for a sentence about all models (the ranking)
    metric: str
    text: str
    significant: bool | None  # None when no test stands behind it


@dataclass
class Report:
    """Everything a report shows, computed from the store; :func:`write_report` renders it.

    Attributes:
        models: the rows, in selection order (one per run).
        reference: the model every other one is compared with.
        metrics: label -> :func:`compute_metrics` of its episodes (the Table 1 cells).
        comparison: :func:`compare_models` of the reference against the others, one FDR family.
        sentences: one per claim (see :func:`summary_sentences`).
        curves: validation curves, columns model, run_id, metric, episode, value.
        episodes: label -> the episode records each row was computed from.
        eval_set: the evaluation set every model used, or None when they differ.
        notes: caveats a reader must see (different evaluation sets, missing curves, ...).
        source: where the runs came from (the store, shown in the header).
        title: the report's heading.
        alpha: FDR level of the significance marks.
    """

    models: list[Model]
    reference: Model
    metrics: dict[str, dict[str, MetricValue]]
    comparison: pd.DataFrame
    sentences: list[Sentence]
    curves: pd.DataFrame
    episodes: dict[str, pd.DataFrame] = field(repr=False)
    eval_set: str | None
    notes: list[str]
    source: str = ""
    title: str = "PEEC report"
    alpha: float = ALPHA
    ablation: AblationSummary | None = None
    dynamics: Dynamics | None = None
    seeds: SeedSummary | None = None


@dataclass(frozen=True)
class ChangePoints:
    """Change points of a (multivariate) curve found by :func:`find_change_points`.

    Attributes:
        episodes: (n,) x of the curve's points (training episodes done at each validation).
        indices: the first point of every phase after the first (sorted); phase k is the
            points ``[bounds[k], bounds[k + 1])`` of :meth:`bounds`.
        metrics: the curve columns the segmentation used (constant or incomplete ones are left out).
        bic: the criterion after 0, 1, ... accepted change points (it decreases).
        min_size, penalty: the minimum phase length (points) and the penalty multiple used.
    """

    episodes: np.ndarray
    indices: list[int]
    metrics: list[str]
    bic: list[float]
    min_size: int = PHASE_MIN_POINTS
    penalty: float = PHASE_PENALTY

    @property
    def change_episodes(self) -> list[float]:
        """The episode of each change point: x of the first validation of the new phase."""
        return [float(self.episodes[i]) for i in self.indices]

    def bounds(self) -> list[int]:
        """``[0, *indices, n]``: phase k is the points ``bounds[k]:bounds[k + 1]``."""
        return [0, *self.indices, len(self.episodes)]


@dataclass
class Dynamics:
    """The training-dynamics section: learning phases per run and cumulative training rewards.

    Attributes:
        phases: model label -> :class:`ChangePoints` of its validation curves (runs with curves).
        phase_table: a row per (model, phase): model, run_id, phase (1, 2, ...), first_episode,
            last_episode, validations, and the phase's mean of each ``CURVE_METRICS`` column.
        rewards: a row per (model, validation) of the runs in ``reward_models``: model, run_id,
            configuration (its :func:`configurations` label, shared by its seeds), episode (training episodes done), window (training episodes finished since the
            previous row), pursuer_payoff / evader_payoff (their mean payoff over the window,
            as stored), cumulative_pursuer / cumulative_evader (the sum of the payoffs of all
            training episodes finished so far: the running sum of window x mean).
        reward_models: the runs whose cumulative rewards are drawn, in order.
        reward_configurations: run label -> its configuration label (the figure's colour and legend).
        reward_preferred: whether those are the paper's SHADOW / periodic k=30 / no-comm runs.
    """

    phases: dict[str, ChangePoints]
    phase_table: pd.DataFrame
    rewards: pd.DataFrame
    reward_models: list[str]
    reward_configurations: dict[str, str] = field(default_factory=dict)
    reward_preferred: bool = False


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


@dataclass
class AblationSummary:
    """An ablation experiment per configuration (see :mod:`peecctl.core.ablation`).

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


# -- choosing runs, evaluation sets, labels and the reference --------------------------------------


def parse_run_list(text: str) -> list[str]:
    """``"R1,R2, R3"`` -> ``["R1", "R2", "R3"]``; empty items are refused."""
    refs = [part.strip() for part in text.split(",")]
    if not refs or any(not r for r in refs):
        raise UsageError(f"--runs {text!r}: give run ids, prefixes or names separated by commas, e.g. --runs a1b2,c3d4")
    return refs


def check_selection(experiment: str | None, runs: Sequence[str] | str | None) -> None:
    """Exactly one of ``experiment`` and ``runs`` must be given."""
    if experiment is None and runs is None:
        raise UsageError("say which runs to report: --experiment NAME or --runs R1,R2,...")
    if experiment is not None and runs is not None:
        raise UsageError("give --experiment or --runs, not both")


def select_runs(store, *, experiment: str | None = None, runs: Sequence[str] | str | None = None) -> list[str]:
    """The run ids of an experiment (oldest first, deleted runs left out) or of run references.

    ``runs``: run ids, unique id prefixes or names (a list, or one comma-separated string),
    resolved by ``Store.resolve_run`` in the order given.
    """
    check_selection(experiment, runs)
    if experiment is not None:
        frame = store.runs(experiment=experiment)
        if not len(frame):
            known = store.experiments()["name"].tolist()
            if experiment not in known:
                shown = ", ".join(known) if known else "none yet"
                raise UsageError(f"no experiment is named {experiment!r}; known: {shown}")
            raise UsageError(f"experiment {experiment!r} has no runs")
        return frame["id"].tolist()
    refs = parse_run_list(runs) if isinstance(runs, str) else list(runs)
    ids: list[str] = []
    for ref in refs:
        run_id = store.resolve_run(ref)
        if run_id in ids:
            raise UsageError(f"--runs names run {run_id} twice ({ref!r})")
        ids.append(run_id)
    if not ids:
        raise UsageError("--runs is empty: give at least one run")
    return ids


def eval_set_summary(store, run_id: str) -> pd.DataFrame:
    """The run's evaluation sets: eval_set, episodes, and ``written`` (larger = written later).

    ``Store.eval_sets`` gives the counts; which set was written last is read from the episode
    rows' ids, which grow with every insert (``add_episodes`` replaces a set by new rows).
    """
    import sqlalchemy as sa

    from peecctl.core.store.models import Episode

    stmt = (
        sa.select(Episode.eval_set, sa.func.count().label("episodes"), sa.func.max(Episode.id).label("written"))
        .where(Episode.run_id == run_id)
        .group_by(Episode.eval_set)
        .order_by(Episode.eval_set)
    )
    with store.engine.connect() as connection:
        rows = [dict(r._mapping) for r in connection.execute(stmt)]
    frame = pd.DataFrame(rows, columns=["eval_set", "episodes", "written"])
    return frame.astype({"episodes": "int64", "written": "int64"})


#: Parts of an evaluation set id that mark a set of another kind than the plain held-out one:
#: a pinned parameter (sensitivity), an earlier checkpoint, another evader (cross-play),
#: sampled instead of greedy queries (``evaluation.query = sampled``).
_SPECIAL_SET_MARKS = ("+game.", "+rewards.", "+checkpoint=", "+evader=", "+evaluation.query=")


def is_plain_eval_set(eval_set: str) -> bool:
    """True for ``heldout-nN-sS`` sets (with at most a precision suffix): the run's own policies
    on the held-out episodes, as ``peecctl eval RUN`` writes them."""
    return eval_set.startswith("heldout-") and not any(mark in eval_set for mark in _SPECIAL_SET_MARKS)


def choose_eval_set(sets: pd.DataFrame) -> str | None:
    """A plain held-out set before any other (pinned parameters, checkpoints, cross-play); then
    the one with the most episodes; on a tie, the one written last. None when there is none."""
    if not len(sets):
        return None
    ranked = sets.assign(_special=[not is_plain_eval_set(str(s)) for s in sets["eval_set"]])
    best = ranked.sort_values(["_special", "episodes", "written"], ascending=[True, False, False]).iloc[0]
    return str(best["eval_set"])


def _format_param(value: Any) -> str:
    if value is None:
        return UNDEFINED
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_format_param(v) for v in value) + "]"
    return str(value)


def model_labels(runs: Sequence[Mapping[str, Any]], params: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """A label per run: its method, and when several runs share the method what tells them apart.

    Args:
        runs: dicts with ``id``, ``name`` and ``method``, in row order.
        params: run id -> its flattened config (dotted key -> value).

    Among runs of one method, the config keys whose values differ (at most ``MAX_LABEL_PARAMS``)
    are appended by their last dotted part, e.g. ``"periodic k=40"``; with more differing keys,
    or none, the run name is used (``"periodic periodic-seed3-ab12cd"`` shortens to the name
    when it starts with the method). Labels that still collide get the run id's first 6 digits.
    """
    labels = [str(r["method"]) for r in runs]
    by_method: dict[str, list[int]] = {}
    for i, r in enumerate(runs):
        by_method.setdefault(str(r["method"]), []).append(i)
    missing = object()
    for method, rows in by_method.items():
        if len(rows) < 2:
            continue
        configs = [params.get(runs[i]["id"], {}) for i in rows]
        keys = sorted(set().union(*configs))
        differing = [k for k in keys if len({repr(c.get(k, missing)) for c in configs}) > 1]
        if 1 <= len(differing) <= MAX_LABEL_PARAMS:
            short = [k.rsplit(".", 1)[-1] for k in differing]
            names = short if len(set(short)) == len(short) else differing
            for i, config in zip(rows, configs, strict=True):
                parts = [f"{n}={_format_param(config.get(k))}" for n, k in zip(names, differing, strict=True)]
                labels[i] = f"{method} " + " ".join(parts)
        else:
            for i in rows:
                name = str(runs[i]["name"])
                labels[i] = name if name.startswith(method) else f"{method} {name}"
    counts: dict[str, int] = {}
    for label in labels:
        counts[label] = counts.get(label, 0) + 1
    return [f"{label} [{r['id'][:6]}]" if counts[label] > 1 else label
            for label, r in zip(labels, runs, strict=True)]


def resolve_reference(store, models: Sequence[Model], reference: str | None) -> Model:
    """The reference model: a label, a method (its unique run among ``models``) or a run reference.

    Default: the run whose method is "shadow" if there is exactly one, else the first model.
    """
    if reference is None:
        shadows = [m for m in models if m.method == DEFAULT_REFERENCE_METHOD]
        return shadows[0] if len(shadows) == 1 else models[0]
    for m in models:
        if m.label == reference:
            return m
    of_method = [m for m in models if m.method == reference]
    if len(of_method) == 1:
        return of_method[0]
    if len(of_method) > 1:
        shown = ", ".join(f"{m.run_id} ({m.label})" for m in of_method)
        raise UsageError(f"--reference {reference!r}: {len(of_method)} selected runs have that method: {shown}; "
                         "give a run id or name")
    try:
        run_id = store.resolve_run(reference)
    except RunNotFound:
        shown = ", ".join(m.label for m in models)
        raise UsageError(f"--reference {reference!r} is neither a selected model ({shown}), a method, "
                         "nor a run id or name") from None
    for m in models:
        if m.run_id == run_id:
            return m
    raise UsageError(f"--reference {reference!r} is run {run_id}, which is not among the selected runs; "
                     "add it to --runs or the experiment")


def _game_size(config: Mapping[str, Any]) -> tuple[float, float]:
    game = config.get("game") if isinstance(config, Mapping) else None
    defaults = GameConfig()
    game = game if isinstance(game, Mapping) else {}
    return float(game.get("width", defaults.width)), float(game.get("height", defaults.height))


# -- the report ------------------------------------------------------------------------------------


def build_report(
    store,
    run_ids: Sequence[str],
    reference: str | None = None,
    eval_set: str | None = None,
    *,
    alpha: float = ALPHA,
    n_boot: int = N_BOOT,
    seed: int = 0,
    title: str | None = None,
) -> Report:
    """Read the runs' episodes and curves and compute everything a report shows.

    Besides Table 1 and the tests: the training dynamics of every run with validation curves
    (:func:`training_dynamics`: learning phases, cumulative rewards) and, when some runs differ
    only in ``training.seed``, the aggregate over seeds (:func:`seed_summary`).

    Args:
        store: a :class:`peecctl.core.store.Store`.
        run_ids: exact run ids (see :func:`select_runs`), in row order.
        reference: label, method or run reference of the model the others are tested against
            (see :func:`resolve_reference`).
        eval_set: the evaluation set of every run; default: per run the set with the most
            episodes (ties: the one written last), with a note when the runs' sets differ.
        alpha: FDR level of the significance marks.
        n_boot, seed: the bootstrap intervals of the differences (see ``compare_models``) and
            of the across-seeds IQMs (see :func:`seed_summary`).

    Raises:
        UsageError: no runs, an unknown evaluation set, a run without episodes (the message
            names ``peecctl eval RUN``), an unknown or ambiguous reference.
    """
    run_ids = list(run_ids)
    if not run_ids:
        raise UsageError("no runs to report")
    records = [store.run(run_id) for run_id in run_ids]
    sets = {run_id: eval_set_summary(store, run_id) for run_id in run_ids}
    notes: list[str] = []

    if eval_set is not None:
        if not any(eval_set in frame["eval_set"].tolist() for frame in sets.values()):
            known = sorted({s for frame in sets.values() for s in frame["eval_set"]})
            shown = ", ".join(known) if known else "none (no run has been evaluated)"
            raise UsageError(f"unknown --eval-set {eval_set!r}: the selected runs have {shown}")
        chosen = {}
        for record in records:
            if eval_set not in sets[record["id"]]["eval_set"].tolist():
                raise UsageError(
                    f"run {record['id']} ({record['name']}) has no episodes in evaluation set {eval_set!r}; "
                    f"evaluate it first: `peecctl eval {record['id']}{store.db_hint}`"
                )
            chosen[record["id"]] = eval_set
    else:
        chosen = {}
        for record in records:
            picked = choose_eval_set(sets[record["id"]])
            if picked is None:
                raise UsageError(
                    f"run {record['id']} ({record['name']}) has no evaluation episodes; "
                    f"evaluate it first: `peecctl eval {record['id']}{store.db_hint}`"
                )
            chosen[record["id"]] = picked
    used = list(dict.fromkeys(chosen.values()))
    common_set = used[0] if len(used) == 1 else None
    if common_set is None:
        shared = set.intersection(*(set(frame["eval_set"]) for frame in sets.values()))
        hint = (f"; all have {', '.join(sorted(shared))}: pass --eval-set to use one set"
                if shared else "; they share no evaluation set, so the comparisons are across different episodes")
        notes.append("The models were evaluated on different evaluation sets (see Models)" + hint + ".")

    params = _flat_params(store, run_ids)
    labels = model_labels(records, params)
    detected = detect_ablation(records, params)
    if detected is not None:
        labels = ablation_labels(records, detected)
        if reference is None:  # the configuration without the component, else the first present
            first = detected.present()[0]
            reference = next(label for label, r in zip(labels, records, strict=True)
                             if detected.configurations[r["id"]] == first)
    models = []
    for record, label in zip(records, labels, strict=True):
        frame = sets[record["id"]]
        n = int(frame.loc[frame["eval_set"] == chosen[record["id"]], "episodes"].iloc[0])
        width, height = _game_size(record.get("config") or {})
        models.append(Model(
            run_id=record["id"], label=label, method=str(record["method"]), name=str(record["name"]),
            experiment=str(record.get("experiment") or ""), status=str(record.get("status") or ""),
            eval_set=chosen[record["id"]], episodes=n, width=width, height=height,
        ))
    ref = resolve_reference(store, models, reference)
    models = [replace(m, reference=m.run_id == ref.run_id) for m in models]
    ref = next(m for m in models if m.reference)

    episodes = {m.label: store.episodes(m.run_id, eval_set=m.eval_set) for m in models}
    metrics = {m.label: compute_metrics(episodes[m.label], m.width) for m in models}
    if len({m.width for m in models}) > 1:
        notes.append(f"The runs' map widths W differ; each D_comm is divided by its own W, and the "
                     f"tests use {ref.label}'s W = {ref.width:g} m.")
    comparison = compare_models(episodes, ref.label, width=ref.width, alpha=alpha, n_boot=n_boot, seed=seed)
    for m in models:
        if m.status and m.status != "FINISHED":
            notes.append(f"Run {m.run_id} ({m.label}) is {m.status}; its episodes are reported as stored.")

    curves = _validation_curves(store, models)
    without = [m.label for m in models if m.label not in set(curves["model"])]
    if without:
        notes.append("No validation curve is stored for " + ", ".join(without) + ".")
    ablation = None
    if detected is not None:
        ablation = ablation_summary(detected, models, episodes, ref.width, alpha=alpha, n_boot=n_boot, seed=seed)
    dynamics = training_dynamics(store, models, curves, params, configurations(records, params, detected))
    seeds = seed_summary(records, params, models, metrics, detected, n_boot=n_boot, seed=seed)
    if seeds is not None:
        notes += seeds.notes
    experiments = list(dict.fromkeys(m.experiment for m in models))
    if title is None:
        title = (f"PEEC report: experiment {experiments[0]}" if len(experiments) == 1
                 else "PEEC report: " + ", ".join(m.label for m in models))
        if ablation is not None:
            title += f" ({ablation.component} ablation, {ablation.method})"
    return Report(
        models=models, reference=ref, metrics=metrics, comparison=comparison,
        sentences=summary_sentences(comparison, metrics, [m.label for m in models], ref.label, alpha),
        curves=curves, episodes=episodes, eval_set=common_set, notes=notes, source=display_url(store.url),
        title=title, alpha=alpha, ablation=ablation, dynamics=dynamics, seeds=seeds,
    )


def run_labels(runs: Sequence[Mapping[str, Any]], params: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """A label per run: its ablation configuration when the runs make up an ablation
    (:func:`ablation_labels`, runs need ``seed`` too), else :func:`model_labels`."""
    detected = detect_ablation(runs, params)
    return ablation_labels(runs, detected) if detected is not None else model_labels(runs, params)


def ablation_labels(runs: Sequence[Mapping[str, Any]], detected: DetectedAblation) -> list[str]:
    """A label per run of an ablation: its configuration ("pursuer only"), with ``seed S``
    appended when a configuration has several runs; still-colliding labels get the id's first 6 digits."""
    configs = [detected.configurations[r["id"]] for r in runs]
    several = any(configs.count(c) > 1 for c in configs)
    labels = [f"{c} seed{r['seed']}" if several else c for c, r in zip(configs, runs, strict=True)]
    return [f"{label} [{r['id'][:6]}]" if labels.count(label) > 1 else label
            for label, r in zip(labels, runs, strict=True)]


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


def _flat_params(store, run_ids: Sequence[str]) -> dict[str, dict[str, Any]]:
    long = store.params(list(run_ids))
    out: dict[str, dict[str, Any]] = {run_id: {} for run_id in run_ids}
    for run_id, key, value in long[["run_id", "key", "value"]].itertuples(index=False):
        out[run_id][key] = value
    return out


def _validation_curves(store, models: Sequence[Model]) -> pd.DataFrame:
    columns = ["model", "run_id", "metric", "episode", "value"]
    keys = [VALIDATION_PREFIX + name for name in CURVE_METRICS]
    frame = store.metrics([m.run_id for m in models], key=keys)
    if not len(frame):
        return pd.DataFrame(columns=columns)
    label_of = {m.run_id: m.label for m in models}
    x = frame["episode"].astype("Float64").fillna(frame["step"].astype("Float64")).astype(float)
    out = pd.DataFrame({
        "model": frame["run_id"].map(label_of), "run_id": frame["run_id"],
        "metric": frame["key"].str.removeprefix(VALIDATION_PREFIX), "episode": x, "value": frame["value"],
    })
    return out.dropna(subset=["value"]).reset_index(drop=True)[columns]


# -- training dynamics: learning phases and cumulative rewards ---------------------------------------


def find_change_points(values, episodes=None, *, metrics: Sequence[str] | None = None,
                       min_size: int = PHASE_MIN_POINTS, penalty: float = PHASE_PENALTY,
                       max_changes: int = PHASE_MAX_CHANGES) -> ChangePoints:
    """Change points in the mean of a curve: binary segmentation with a Schwarz (BIC) criterion.

    Args:
        values: (n,) one curve, or (n, d) several curves over the same points (columns, e.g.
            P_win, P_shot, P_timeout, C_ratio, C_gap), in episode order; a DataFrame's columns
            name the metrics.
        episodes: (n,) x of the points (default 0..n-1).
        metrics: names of the columns (default: the DataFrame's columns, else ``y0, y1, ...``).
        min_size: the fewest points a phase may have.
        penalty: multiple of the Schwarz penalty (see below); 1 is plain BIC.
        max_changes: at most this many change points.

    The model: every column is its phase's mean plus Gaussian noise whose variance is the
    column's own, unknown and the same in every phase (so the columns' units do not matter);
    the means of all columns change at the same points. With K change points and RSS_j the
    residual sum of squares of column j about its phase means, the criterion is
    ``n * sum_j log(RSS_j / n) + penalty * K * (d + 1) * log(n)`` (Yao 1988: a change point adds
    d means and one location). Starting from one phase, binary segmentation tries every split
    of every phase (each part at least ``min_size`` points) and accepts the one that lowers
    the criterion most, until no split lowers it. Columns that are constant or not finite at
    every point are left out (constant: max - min <= 1e-9 of its largest magnitude, or of 1);
    with no column left, or fewer than ``2 * min_size`` points,
    there is no change point. RSS_j / n is floored at 1e-6 of column j's variance, so a
    noiseless step curve is split at its steps and no further.
    """
    if isinstance(values, pd.DataFrame):
        metrics = [str(c) for c in values.columns] if metrics is None else list(metrics)
        values = values.to_numpy(dtype=float)
    y = np.asarray(values, dtype=float)
    if y.ndim == 1:
        y = y[:, None]
    if y.ndim != 2:
        raise UsageError(f"change points need a (n,) or (n, d) curve, got shape {np.shape(values)}")
    n, d = y.shape
    names = list(metrics) if metrics is not None else [f"y{j}" for j in range(d)]
    if len(names) != d:
        raise UsageError(f"{len(names)} metric names for {d} curve columns")
    x = np.arange(n, dtype=float) if episodes is None else np.asarray(episodes, dtype=float).reshape(-1)
    if len(x) != n:
        raise UsageError(f"{len(x)} episodes for {n} curve points")
    if not (isinstance(min_size, (int, np.integer)) and min_size >= 1):
        raise UsageError(f"min_size must be a positive integer, got {min_size!r}")
    if not (penalty > 0):
        raise UsageError(f"penalty must be positive, got {penalty!r}")
    finite = np.isfinite(y).all(axis=0)
    if n:  # constant up to rounding (P_timeout = 1 - P_win - P_shot of two ramps, say): no information
        z = np.where(np.isfinite(y), y, 0.0)  # columns with a NaN are dropped anyway
        keep = finite & (z.max(axis=0) - z.min(axis=0) > 1e-9 * np.maximum(1.0, np.abs(z).max(axis=0)))
    else:
        keep = finite
    used = [name for name, k in zip(names, keep, strict=True) if k]
    y = y[:, keep]
    d = y.shape[1]
    if d == 0 or n < 2 * min_size:
        return ChangePoints(x, [], used, [], int(min_size), float(penalty))
    floor = 1e-6 * y.var(axis=0)
    s1 = np.vstack([np.zeros(d), np.cumsum(y, axis=0)])
    s2 = np.vstack([np.zeros(d), np.cumsum(y * y, axis=0)])

    def rss(a: int, b: int) -> np.ndarray:  # per column, of points a..b-1 about their mean
        total = s1[b] - s1[a]
        return np.maximum((s2[b] - s2[a]) - total * total / (b - a), 0.0)

    def criterion(r: np.ndarray, k: int) -> float:
        return float(n * np.log(np.maximum(r / n, floor)).sum() + penalty * k * (d + 1) * math.log(n))

    segments = [(0, n)]
    r = rss(0, n)
    bic = [criterion(r, 0)]
    cuts: list[int] = []
    while len(cuts) < max_changes:
        best = None
        for a, b in segments:
            if b - a < 2 * min_size:
                continue
            rest = r - rss(a, b)
            for cut in range(a + min_size, b - min_size + 1):
                trial = rest + rss(a, cut) + rss(cut, b)
                value = criterion(trial, len(cuts) + 1)
                if best is None or value < best[0]:
                    best = (value, a, cut, b, trial)
        if best is None or best[0] >= bic[-1]:
            break
        value, a, cut, b, r = best
        bic.append(value)
        cuts.append(cut)
        segments.remove((a, b))
        segments += [(a, cut), (cut, b)]
    return ChangePoints(x, sorted(cuts), used, bic, int(min_size), float(penalty))


def _run_curve_table(curves: pd.DataFrame, label: str) -> pd.DataFrame:
    """One run's validation curves as a table: a row per episode, a column per metric (last value wins)."""
    part = curves[curves["model"] == label]
    table = part.pivot_table(index="episode", columns="metric", values="value", aggfunc="last", dropna=False)
    return table[[m for m in CURVE_METRICS if m in table.columns]].sort_index()


def learning_phases(curves: pd.DataFrame, models: Sequence[Model], **options: Any) -> tuple[dict, pd.DataFrame]:
    """Change points of each run's validation curves (all ``CURVE_METRICS`` columns at once) and
    a row per phase with its episode range and the mean of every curve over its validations."""
    phases: dict[str, ChangePoints] = {}
    rows = []
    for m in models:
        table = _run_curve_table(curves, m.label)
        if not len(table):
            continue
        found = find_change_points(table, table.index.to_numpy(dtype=float), **options)
        phases[m.label] = found
        bounds = found.bounds()
        for k in range(len(bounds) - 1):
            part = table.iloc[bounds[k]:bounds[k + 1]]
            rows.append({"model": m.label, "run_id": m.run_id, "phase": k + 1,
                         "first_episode": float(part.index[0]), "last_episode": float(part.index[-1]),
                         "validations": len(part), **{c: float(part[c].mean()) for c in part.columns}})
    columns = ["model", "run_id", "phase", "first_episode", "last_episode", "validations", *CURVE_METRICS]
    return phases, pd.DataFrame(rows, columns=columns)


def cumulative_rewards(frame: pd.DataFrame) -> pd.DataFrame:
    """Cumulative training payoffs from one run's ``train/pursuer_payoff`` and ``train/evader_payoff`` rows.

    ``frame`` has the ``Store.metrics`` columns (key, step, episode, value). Each row is the mean
    payoff of the training episodes finished since the previous validation, logged at
    ``episode`` = training episodes done; so the window is the episode count since the previous
    row (the first: since 0) and the cumulative payoff the running sum of window x mean, i.e.
    the sum of the payoffs of every training episode finished by then. Rows without an episode
    are dropped; a second row at the same episode (a resumed run) replaces the first.
    Returns columns episode, window, pursuer_payoff, evader_payoff, cumulative_pursuer,
    cumulative_evader (one row per episode at which either key was logged; a missing key is NaN).
    """
    columns = ["episode", "window", "pursuer_payoff", "evader_payoff", "cumulative_pursuer", "cumulative_evader"]
    out = None
    for role, key in REWARD_KEYS.items():
        part = frame[(frame["key"] == key) & frame["episode"].notna() & frame["value"].notna()]
        part = part.sort_values(["episode", "step"], kind="stable").drop_duplicates("episode", keep="last")
        episode = part["episode"].to_numpy(dtype=float)
        window = np.diff(episode, prepend=0.0)
        mean = part["value"].to_numpy(dtype=float)
        series = pd.DataFrame({"episode": episode, f"window_{role}": window, f"{role}_payoff": mean,
                               f"cumulative_{role}": np.cumsum(window * mean)})
        out = series if out is None else out.merge(series, on="episode", how="outer")
    out = out.sort_values("episode").reset_index(drop=True)
    out["window"] = out["window_pursuer"].fillna(out["window_evader"])
    return out[columns]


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


def reward_models(models: Sequence[Model], params: Mapping[str, Mapping[str, Any]], have: set[str],
                  groups: Sequence[tuple[str, Sequence[int]]]) -> tuple[list[tuple[str, list[Model]]], bool]:
    """The configurations of the cumulative-reward figure, each with its runs that have reward
    rows (``have``: run ids): those of SHADOW, periodic k=30 and no-comm (in that order) when any
    is among ``models``, else every configuration in row order with the reference's first; at
    most ``MAX_REWARD_RUNS`` configurations (all their seeds). Also returns whether the paper's
    configurations were found."""
    chosen = []
    for label, rows in groups:
        runs = [models[i] for i in rows if models[i].run_id in have]
        if runs:
            chosen.append((label, runs))

    def rank(runs: Sequence[Model]) -> int | None:
        m = runs[0]
        for i, (method, k) in enumerate(REWARD_PREFERRED):
            if m.method == method and (k is None or params.get(m.run_id, {}).get("method.k") == k):
                return i
        return None

    preferred = [c for c in chosen if rank(c[1]) is not None]
    if preferred:
        chosen = sorted(preferred, key=lambda c: rank(c[1]))  # stable: row order within a rank
    else:
        chosen = sorted(chosen, key=lambda c: not any(m.reference for m in c[1]))
    return chosen[:MAX_REWARD_RUNS], bool(preferred)


def training_dynamics(store, models: Sequence[Model], curves: pd.DataFrame,
                      params: Mapping[str, Mapping[str, Any]],
                      groups: Sequence[tuple[str, Sequence[int]]] | None = None) -> Dynamics | None:
    """Learning phases of every run with validation curves and the cumulative training rewards
    of :func:`reward_models` (``groups``: :func:`configurations` of ``models``; default: one per
    run); None when no run has curves or reward rows."""
    phases, phase_table = learning_phases(curves, models)
    if groups is None:
        groups = [(m.label, [i]) for i, m in enumerate(models)]
    frame = store.metrics([m.run_id for m in models], key=list(REWARD_KEYS.values()))
    have = set(frame["run_id"]) if len(frame) else set()
    chosen, preferred = reward_models(models, params, have, groups)
    parts = []
    for label, runs in chosen:
        for m in runs:
            series = cumulative_rewards(frame[frame["run_id"] == m.run_id])
            series.insert(0, "configuration", label)
            series.insert(0, "run_id", m.run_id)
            series.insert(0, "model", m.label)
            parts.append(series)
    columns = ["model", "run_id", "configuration", "episode", "window", "pursuer_payoff", "evader_payoff",
               "cumulative_pursuer", "cumulative_evader"]
    rewards = pd.concat(parts, ignore_index=True)[columns] if parts else pd.DataFrame(columns=columns)
    if not phases and not len(rewards):
        return None
    return Dynamics(phases=phases, phase_table=phase_table, rewards=rewards,
                    reward_models=[m.label for _, runs in chosen for m in runs],
                    reward_configurations={m.label: label for label, runs in chosen for m in runs},
                    reward_preferred=preferred)


# -- across seeds ----------------------------------------------------------------------------------


def seed_groups(runs: Sequence[Mapping[str, Any]], params: Mapping[str, Mapping[str, Any]]) -> list[list[int]]:
    """Row indices of runs grouped by configuration: same method and same config but for
    ``ablation.FREE_KEYS`` (``training.seed``); groups in order of their first run. A run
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

    if not any(len({_format_param(seed_of(i)) for i in g}) >= 2 for _, g in groups):
        return None
    notes: list[str] = []
    out = []
    for label, group in groups:
        ms = [models[i] for i in group]
        seeds = [seed_of(i) for i in group]
        repeated = list(dict.fromkeys(_format_param(s) for s in seeds if seeds.count(s) > 1))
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
    (FDR p < alpha). Sentences come from :func:`peecctl.core.stats.describe_comparison`; a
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


# -- markdown --------------------------------------------------------------------------------------


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(_cell(c) for c in cells) + " |"


def _grouped_header(names: Sequence[str]) -> list[str]:
    """Two header lines like the paper's Table 1: group names over their metric columns."""
    groups = [g for g in GROUPS if any(n in METRIC_GROUPS[g] for n in names)]
    top = [""]
    for g in groups:
        members = [n for n in METRIC_GROUPS[g] if n in names]
        top += [g] + [""] * (len(members) - 1)
    return [_row(top), "|" + "---|" * len(top), _row(["**Model**"] + [f"**{n}**" for n in names])]


def _grouped_names(per_episode_only: bool = False) -> list[str]:
    return [n for g in GROUPS for n in METRIC_GROUPS[g]
            if not per_episode_only or metric_spec(n).per_episode]


def table1_lines(report: Report) -> list[str]:
    """Table 1 as markdown lines: a row per model, "mean ± 95% CI half-width", "—" when undefined."""
    names = _grouped_names()
    lines = _grouped_header(names)
    for m in report.models:
        label = f"**{m.label}**" if m.reference else m.label
        lines.append(_row([label] + [format_metric(report.metrics[m.label][n]) for n in names]))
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
        lines.append(_row([m.label] + cells))
    return lines


def _undefined_lines(report: Report) -> list[str]:
    lines = []
    for m in report.models:
        for n in METRIC_NAMES:
            mv = report.metrics[m.label][n]
            if not mv.defined:
                lines.append(f"- {m.label}, {n}: {mv.reason}")
    return lines


def render_markdown(report: Report, figures: Mapping[str, str], skipped: Mapping[str, str] | None = None) -> str:
    """The report as markdown.

    ``figures`` maps a figure name ("validation_curves", "trajectories") to its link (a path
    relative to the markdown); ``skipped`` maps a figure left out to the reason, printed in
    its place.
    """
    skipped = dict(skipped or {})
    ref = report.reference.label
    n_tests = int(report.comparison["tested"].sum()) if len(report.comparison) else 0
    out = [f"# {report.title}", ""]
    if report.source:
        out += [f"Runs from `{report.source}`, reference model **{ref}**. Generated by `peecctl report`.", ""]
    out += ["## Models", "", _row(["Model", "Run", "Name", "Method", "Status", "Evaluation set", "Episodes"]),
            "|" + "---|" * 7]
    for m in report.models:
        label = f"**{m.label}** (reference)" if m.reference else m.label
        out.append(_row([label, f"`{m.run_id}`", m.name, m.method, m.status, f"`{m.eval_set}`", str(m.episodes)]))
    if report.ablation is not None:
        out += ablation_lines(report, figures.get("ablation_biac"))
    out += ["", "## Table 1: outcomes, communication and efficiency", ""]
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
    if len(report.models) > 1:
        out += ["", f"## Significance against {ref}", ""]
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
    if report.sentences:
        out += ["", "## Summary", ""] + [f"- {s.text}" for s in report.sentences]
    if report.seeds is not None:
        out += seed_lines(report)
    out += dynamics_lines(report, figures, skipped)
    out += ["", f"## Example trajectories of {ref}", ""]
    if figures.get("trajectories"):
        out += [f"![Example trajectories of {ref}]({figures['trajectories']})", "",
                "Pursuer (blue) and evader (red) on the map: circles the start, squares the end, "
                "triangles the pursuer at each query and crosses the evader position it revealed. "
                "Inset: their distance over the episode, queries as grey lines."]
    else:
        out += ["_Skipped: " + skipped.get("trajectories", "no trajectory source was given.") + "_"]
    if report.notes:
        out += ["", "## Notes", ""] + [f"- {n}" for n in report.notes]
    return "\n".join(out) + "\n"


def _num(value: float, digits: int = 4) -> str:
    """A number with ``digits`` significant digits ("—" when NaN); whole numbers without decimals."""
    if value is None or not math.isfinite(value):
        return UNDEFINED
    if float(value).is_integer() and abs(value) < 1e15:
        return str(int(value))
    return f"{value:.{digits}g}"


def _episode(value: float) -> str:
    return _num(value, 8)


def _amount(value: float) -> str:
    """A payoff sum: whole numbers with thousands separators from 1000 on, else 4 significant digits."""
    if value is None or not math.isfinite(value):
        return UNDEFINED
    return f"{value:,.0f}" if abs(value) >= 1000 else f"{value:.4g}"


def dynamics_lines(report: Report, figures: Mapping[str, str], skipped: Mapping[str, str] | None = None) -> list[str]:
    """The training-dynamics section: validation curves with learning phases, the change points,
    each phase's means, and the cumulative training rewards."""
    skipped = dict(skipped or {})
    ref = report.reference.label
    dyn = report.dynamics
    out = ["", "## Training dynamics", ""]
    if figures.get("validation_curves"):
        several = len({*report.curves["model"]}) > 1
        shown = [m for m in (dyn.phases if dyn is not None else {})][:MAX_CURVE_ROWS]
        out += [f"![Validation curves and learning phases over training episodes]({figures['validation_curves']})", "",
                ("Validation metrics over training episodes (x: training episodes done at each validation). "
                 + (f"Top row: every run, the thick line is {ref}. " if several else "")
                 + ("Below, a row per run with its learning phases shaded (alternate grey bands, a dashed "
                    "line at each change point)." if shown else ""))]
        left = [m for m in (dyn.phases if dyn is not None else {})][MAX_CURVE_ROWS:]
        if left:
            out[-1] += f" Runs beyond the first {MAX_CURVE_ROWS} are only in the tables: {', '.join(left)}."
    else:
        out += ["_Skipped: " + skipped.get("validation_curves", "no validation curves are stored for these runs.") + "_"]
    if dyn is not None and dyn.phases:
        first = next(iter(dyn.phases.values()))
        out += ["", "### Change points", "", _row(["Model", "Validations", "Segmented on", "Change points (episode)"]),
                "|---|---|---|---|"]
        for label, cp in dyn.phases.items():
            points = ", ".join(_episode(e) for e in cp.change_episodes) or "none"
            out.append(_row([label, str(len(cp.episodes)), ", ".join(cp.metrics) or UNDEFINED, points]))
        out += ["", (
            "Learning phases found from each run's validation curves by binary segmentation of their means "
            "(P_win, P_shot, P_timeout, C_ratio and C_gap at once, each with its own noise variance; a curve "
            "that is constant or undefined at some validation is left out): a split is kept while it lowers "
            f"the Schwarz criterion with {first.penalty:g} × the BIC penalty per change point, every phase at least "
            f"{first.min_size} validations long. A change point is the episode of the first validation of the new phase."
        )]
        out += ["", "### Learning phases", "",
                _row(["Model", "Phase", "Episodes", "Validations", *CURVE_METRICS]), "|" + "---|" * (4 + len(CURVE_METRICS))]
        for row in dyn.phase_table.to_dict("records"):
            span = f"{_episode(row['first_episode'])}–{_episode(row['last_episode'])}"
            out.append(_row([row["model"], str(row["phase"]), span, str(row["validations"]),
                             *(_num(row[c], 3) for c in CURVE_METRICS)]))
        out += ["", "Mean of each validation metric over the phase's validations; — : not stored or undefined."]
    out += ["", "### Cumulative rewards", ""]
    if figures.get("cumulative_rewards"):
        out += [f"![Cumulative rewards of pursuer and evader over training]({figures['cumulative_rewards']})", "",
                _row(["Model", "Training episodes", "Pursuer, cumulative", "Evader, cumulative",
                      "Pursuer, per episode", "Evader, per episode"]), "|---|---|---|---|---|---|"]
        for label in dyn.reward_models:
            part = dyn.rewards[dyn.rewards["model"] == label]
            total = float(part["window"].sum())
            last = part.iloc[-1]
            out.append(_row([label, _episode(total), _amount(last["cumulative_pursuer"]),
                             _amount(last["cumulative_evader"]),
                             _amount(last["cumulative_pursuer"] / total if total else math.nan),
                             _amount(last["cumulative_evader"] / total if total else math.nan)]))
        out += ["", (
            "Cumulative payoff of (a) the pursuer and (b) the evader: the sum of the payoffs of every training "
            "episode finished by each validation (the stored `train/pursuer_payoff` and `train/evader_payoff` "
            "rows are the mean payoff of the episodes finished since the previous validation; each is multiplied "
            "by that number of episodes and summed). Training episodes are played by the exploring policies. "
            "Per episode: the final cumulative payoff / training episodes. "
            + ("Runs: those of SHADOW, periodic k=30 and no-comm among the selected (the paper's comparison), "
               if dyn.reward_preferred
               else "Runs: no SHADOW, periodic k=30 or no-comm run is selected, so the first configurations with "
                    "training payoffs, ")
            + f"at most {MAX_REWARD_RUNS} configurations with all their seeds (one colour per configuration)."
        )]
    else:
        out += ["_Skipped: " + skipped.get(
            "cumulative_rewards", "no training payoffs (`train/pursuer_payoff`, `train/evader_payoff`) are stored "
            "for these runs.") + "_"]
    return out


def seed_lines(report: Report) -> list[str]:
    """The "Across seeds" section: IQM and stratified bootstrap interval per configuration, then each seed."""
    sm = report.seeds
    names = list(sm.metrics)
    out = ["", "## Across seeds", "", _row(["Model", "Seeds", *names]), "|" + "---|" * (2 + len(names))]
    for g in sm.groups:
        cells = []
        for n in names:
            ci = g.ci[n]
            interval = f" [{ci[0]:.3f}, {ci[1]:.3f}]" if ci is not None and all(map(math.isfinite, ci)) else ""
            cells.append(UNDEFINED if not math.isfinite(g.iqm[n]) else f"{g.iqm[n]:.3f}{interval}")
        out.append(_row([g.label, str(len(g.runs)), *cells]))
    out += ["", (
        "Per configuration (runs that differ only in `training.seed`): the interquartile mean (IQM, the mean of "
        "the middle 50% of the per-seed values, int(0.25 n) cut from each end, so with fewer than 4 seeds it is "
        "their mean) of each run's own value (its mean over its held-out episodes), in brackets its "
        f"{100 * sm.confidence:g}% stratified bootstrap percentile interval ({sm.n_boot} resamples of the seeds, "
        f"generator seed {sm.seed}; Agarwal et al. 2021, \"Deep RL at the edge of the statistical precipice\"). "
        "No interval with one seed; with few seeds the interval is coarse (it can only take values the seeds' "
        "resamples produce)."
    ), "", "### Per seed", "", _row(["Model", "Seed", "Run", *names]), "|" + "---|" * (3 + len(names))]
    for g in sm.groups:
        for i, (seed, run_id) in enumerate(zip(g.seeds, g.run_ids, strict=True)):
            out.append(_row([g.label, _format_param(seed), f"`{run_id}`",
                             *(UNDEFINED if not math.isfinite(g.values[n][i]) else f"{g.values[n][i]:.3f}"
                               for n in names)]))
    return out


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
    out += ["### Outcomes", "", _row([*header, *ABLATION_OUTCOMES]), "|" + "---|" * (len(header) + 3)]
    for c in ab.configurations:
        mv = ab.metrics[c]
        out.append(_row([c, str(seeds[c]), str(mv["P_win"].n), *(format_metric(mv[n]) for n in ABLATION_OUTCOMES)]))
    out += ["", "### Communication", "", _row([*header, *ABLATION_COMMUNICATION, "BIAC"]),
            "|" + "---|" * (len(header) + 3)]
    for c in ab.configurations:
        mv = ab.metrics[c]
        out.append(_row([c, str(seeds[c]), str(mv["P_win"].n),
                         *(format_metric(mv[n]) for n in (*ABLATION_COMMUNICATION, "BIAC"))]))
    out += ["", "Mean ± 95% CI half-width over the pooled episodes; — : undefined.", "",
            "### Tests between configurations", "",
            _row(["Comparison (a vs b)", *ABLATION_OUTCOMES, *ABLATION_COMMUNICATION]),
            "|" + "---|" * (1 + len(ABLATION_OUTCOMES) + len(ABLATION_COMMUNICATION))]
    table = ab.tests.set_index(["reference", "model", "metric"])
    for i, a in enumerate(ab.configurations):
        for b in ab.configurations[i + 1:]:
            cells = [_ablation_cell(table.loc[(a, b, n)]) for n in (*ABLATION_OUTCOMES, *ABLATION_COMMUNICATION)]
            out.append(_row([f"{a} vs {b}", *cells]))
    n_tests = int(ab.tests["tested"].sum())
    out += ["", (
        "FDR-corrected p-value (Benjamini-Hochberg over all "
        f"{n_tests} tests of this table) of a two-sided Mann-Whitney U test on the pooled per-episode values "
        "(0/1 outcome indicators for the P_ metrics) of configuration a against b; "
        f"**bold**: p < {report.alpha:g}. In parentheses the difference of the means, a − b. — : not tested "
        "(the metric is undefined for one side)."
    )]
    return out


# -- figures ---------------------------------------------------------------------------------------


def _colors(labels: Sequence[str]) -> dict[str, Any]:
    from matplotlib import colormaps

    size = 10 if len(labels) <= 10 else 20  # tab20 keeps up to 20 lines apart
    palette = colormaps[f"tab{size}"]
    return {label: palette(i % size) for i, label in enumerate(labels)}


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    path = Path(path)
    try:
        fig.savefig(path, dpi=FIGURE_DPI, format="png")
    except OSError as exc:
        raise UsageError(f"cannot write figure {path}: {exc.strerror or exc}") from None
    return path


def _draw_curves(ax, part: pd.DataFrame, models: Sequence[str], colors: Mapping[str, Any], reference: str | None,
                 metric: str) -> None:
    for model in models:
        line = part[part["model"] == model].sort_values("episode")
        if len(line):
            ax.plot(line["episode"], line["value"], color=colors[model], label=model,
                    linewidth=2.4 if model == reference else 1.3, marker="." if len(line) < 30 else None)
    if metric.startswith("P_") or metric == "C_ratio":
        ax.set_ylim(-0.03, 1.03)
    ax.grid(alpha=0.3)


def _shade_phases(ax, phases: ChangePoints) -> None:
    """Alternate grey bands over the phases (each from its first validation to the next phase's)
    and a dashed line at every change point."""
    x = phases.episodes
    bounds = phases.bounds()
    for k in range(len(bounds) - 1):
        lo = x[bounds[k]]
        hi = x[bounds[k + 1]] if bounds[k + 1] < len(x) else x[-1]
        if k % 2 == 0 and len(bounds) > 2:
            ax.axvspan(lo, hi, color="0.82", alpha=0.55, linewidth=0, zorder=0)
    for episode in phases.change_episodes:
        ax.axvline(episode, color="0.3", linestyle="--", linewidth=0.9, zorder=1)


def plot_validation_curves(curves: pd.DataFrame, path: str | os.PathLike, reference: str | None = None,
                           metrics: Sequence[str] = CURVE_METRICS, models: Sequence[str] | None = None,
                           phases: Mapping[str, ChangePoints] | None = None,
                           max_rows: int = MAX_CURVE_ROWS) -> Path:
    """Validation metrics over training episodes; returns ``path``.

    ``curves`` has columns model, metric, episode, value (``Report.curves``); panels are made
    only for metrics with points. ``models`` fixes the legend order and colours (default: as
    they come); the reference model's line is drawn thicker.

    Without ``phases``: a panel per metric, a line per model. With ``phases`` (model ->
    :class:`ChangePoints`, see :func:`learning_phases`): a column per metric, a top row with
    every model's line (when there are several) and then a row per model of ``phases`` (at
    most ``max_rows``) with its own curves and its learning phases shaded; the rows of one
    column share their axes.
    """
    shown = [m for m in metrics if (curves["metric"] == m).any()]
    if not shown:
        raise UsageError("no validation curve points to plot")
    present = set(curves["model"])
    models = [m for m in (models or list(dict.fromkeys(curves["model"]))) if m in present]
    colors = _colors(models)
    if phases is None:
        ncols = min(3, len(shown))
        nrows = math.ceil(len(shown) / ncols)
        fig = Figure(figsize=(4.2 * ncols, 3.2 * nrows), layout="constrained")
        axes = fig.subplots(nrows, ncols, squeeze=False)
        for ax, metric in zip(axes.flat, shown, strict=False):
            _draw_curves(ax, curves[curves["metric"] == metric], models, colors, reference, metric)
            ax.set_title(metric)
            ax.set_xlabel("training episodes")
        for ax in list(axes.flat)[len(shown):]:
            ax.set_visible(False)
        handles, names = axes.flat[0].get_legend_handles_labels()
        fig.legend(handles, names, loc="outside lower center", ncols=min(len(models), 4), frameon=False)
        return _save(fig, Path(path))
    rows = [m for m in models if m in phases][:max_rows]
    overlay = len(models) > 1 or not rows
    nrows = int(overlay) + len(rows)
    fig = Figure(figsize=(3.3 * len(shown) + 0.6, 2.1 * nrows + 0.9), layout="constrained")
    axes = fig.subplots(nrows, len(shown), squeeze=False, sharex=True, sharey="col")
    for j, metric in enumerate(shown):
        part = curves[curves["metric"] == metric]
        if overlay:
            _draw_curves(axes[0, j], part, models, colors, reference, metric)
        for i, model in enumerate(rows, start=int(overlay)):
            ax = axes[i, j]
            _shade_phases(ax, phases[model])
            _draw_curves(ax, part, [model], colors, None, metric)
        axes[0, j].set_title(metric)
        axes[-1, j].set_xlabel("training episodes")
    if overlay:
        axes[0, 0].set_ylabel("all runs", fontsize=9)
    for i, model in enumerate(rows, start=int(overlay)):
        axes[i, 0].set_ylabel(model, fontsize=9)
        cp = phases[model]
        bounds = cp.bounds()
        if len(bounds) > 2:  # phase numbers over the first panel of the row
            for k in range(len(bounds) - 1):
                lo, hi = cp.episodes[bounds[k]], cp.episodes[min(bounds[k + 1], len(cp.episodes) - 1)]
                axes[i, 0].text((lo + hi) / 2, 1.0, str(k + 1), transform=axes[i, 0].get_xaxis_transform(),
                                ha="center", va="top", fontsize=8, color="0.25")
    if overlay:
        handles, names = axes[0, 0].get_legend_handles_labels()
        fig.legend(handles, names, loc="outside lower center", ncols=min(len(models), 4), frameon=False)
    return _save(fig, Path(path))


def plot_cumulative_rewards(rewards: pd.DataFrame, path: str | os.PathLike, models: Sequence[str] | None = None,
                            configurations: Mapping[str, str] | None = None) -> Path:
    """Cumulative training payoff of (a) the pursuer and (b) the evader, a line per run; returns ``path``.

    ``rewards`` has :attr:`Dynamics.rewards`' columns (model, episode, cumulative_pursuer,
    cumulative_evader); every line starts at (0, 0), before any training episode. Runs of one
    configuration (``configurations``: run label -> configuration label, e.g. the seeds of
    SHADOW) share a colour and one legend entry, "<configuration> (n seeds)".
    """
    if not len(rewards):
        raise UsageError("no cumulative rewards to plot")
    present = set(rewards["model"])
    models = [m for m in (models or list(dict.fromkeys(rewards["model"]))) if m in present]
    config_of = {m: (configurations or {}).get(m, m) for m in models}
    configs = list(dict.fromkeys(config_of.values()))
    colors = _colors(configs)
    counts = {c: sum(1 for m in models if config_of[m] == c) for c in configs}
    fig = Figure(figsize=(10.0, 4.0), layout="constrained")
    axes = fig.subplots(1, 2, squeeze=False)[0]
    for ax, (letter, role) in zip(axes, (("a", "pursuer"), ("b", "evader")), strict=True):
        labelled: set[str] = set()
        for model in models:
            config = config_of[model]
            part = rewards[(rewards["model"] == model) & rewards[f"cumulative_{role}"].notna()].sort_values("episode")
            x = np.r_[0.0, part["episode"].to_numpy(dtype=float)]
            y = np.r_[0.0, part[f"cumulative_{role}"].to_numpy(dtype=float)]
            name = (f"{config} ({counts[config]} seeds)" if counts[config] > 1 else config) if config not in labelled \
                else None
            labelled.add(config)
            ax.plot(x, y, color=colors[config], label=name, linewidth=1.6 if counts[config] == 1 else 1.1,
                    marker="." if len(x) < 30 else None)
        ax.axhline(0, color="black", linewidth=0.6)
        ax.set_title(f"({letter}) {role}")
        ax.set_xlabel("training episodes")
        ax.set_ylabel("cumulative payoff")
        ax.grid(alpha=0.3)
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside lower center", ncols=min(len(configs), 4), frameon=False)
    return _save(fig, Path(path))


def plot_ablation_biac(ablation: AblationSummary, path: str | os.PathLike) -> Path:
    """BIAC per configuration as bars with their 95% intervals; dots for the runs when a
    configuration has several; an undefined BIAC (no query) is written in place of its bar."""
    configs = ablation.configurations
    fig = Figure(figsize=(1.3 * len(configs) + 2.4, 3.6), layout="constrained")
    ax = fig.subplots()
    colors = _colors(list(CONFIGURATIONS))
    x = np.arange(len(configs))
    for i, c in enumerate(configs):
        mv = ablation.metrics[c]["BIAC"]
        if not mv.defined:
            ax.text(i, 0, "undefined", ha="center", va="bottom", fontsize=8, rotation=90)
            continue
        err = mv.ci95 if math.isfinite(mv.ci95) else None
        ax.bar(i, mv.value, color=colors[c], yerr=err, capsize=4, edgecolor="black", linewidth=0.6)
        ax.annotate(f"{mv.value:.1f}", (i, mv.value), textcoords="offset points",
                    xytext=(8, 3 if mv.value >= 0 else -10), fontsize=8)
        runs = [v for v in ablation.run_biac.get(c, []) if math.isfinite(v)]
        if len(ablation.run_biac.get(c, [])) > 1 and runs:
            ax.plot(np.full(len(runs), i) + np.linspace(-0.15, 0.15, len(runs)), runs, linestyle="none",
                    marker="o", markersize=4, color="black")
    ax.axhline(0, color="black", linewidth=0.6)
    ax.set_xticks(x, configs)
    ax.set_ylabel("BIAC")
    ax.set_xlabel(f"who has the {ablation.component}")
    ax.set_title(f"BIAC per configuration ({ablation.method})")
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, Path(path))


# Inset boxes (axes fractions: x0, y0, w, h) in the four corners of a map panel, tried in this order.
_INSET_BOXES = ((0.6, 0.64, 0.37, 0.32), (0.1, 0.64, 0.37, 0.32), (0.6, 0.1, 0.37, 0.32), (0.1, 0.1, 0.37, 0.32))


def _emptiest_corner(points: np.ndarray, width: float, height: float) -> tuple[float, ...]:
    """The inset box (with room for its tick labels) that hides the fewest path points."""
    fx, fy = points[:, 0] / width, points[:, 1] / height

    def hidden(box: tuple[float, ...]) -> int:
        x0, y0, w, h = box
        return int(((fx > x0 - 0.08) & (fx < x0 + w) & (fy > y0 - 0.08) & (fy < y0 + h)).sum())

    return min(_INSET_BOXES, key=hidden)


def plot_trajectories(trajectories: Sequence[Trajectory], path: str | os.PathLike, width: float, height: float,
                      title: str | None = None) -> Path:
    """Each trajectory in a panel on the [0, W] x [0, H] map, with its distance over time as an inset.

    Pursuer blue, evader red; circles mark the start, squares the end, triangles the pursuer
    at each query and crosses the evader position the query revealed. Returns ``path``.
    """
    if not trajectories:
        raise UsageError("no trajectories to plot")
    n = len(trajectories)
    ncols = min(2, n)
    nrows = math.ceil(n / ncols)
    fig = Figure(figsize=(5.0 * ncols, 5.0 * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False)
    pursuer_color, evader_color = "tab:blue", "tab:red"
    for ax, traj in zip(axes.flat, trajectories, strict=False):
        p, e, q = traj.pursuer_xy, traj.evader_xy, traj.query_steps
        ax.plot(p[:, 0], p[:, 1], color=pursuer_color, linewidth=1.4, label="pursuer")
        ax.plot(e[:, 0], e[:, 1], color=evader_color, linewidth=1.4, label="evader")
        for xy, color in ((p, pursuer_color), (e, evader_color)):
            ax.plot(*xy[0], marker="o", markersize=8, color=color, markeredgecolor="black", linestyle="none")
            ax.plot(*xy[-1], marker="s", markersize=8, color=color, markeredgecolor="black", linestyle="none")
        if len(q):
            ax.plot(p[q, 0], p[q, 1], marker="v", markersize=7, color="black", linestyle="none", label="query")
            ax.plot(e[q, 0], e[q, 1], marker="x", markersize=7, color=evader_color, linestyle="none",
                    label="revealed")
        ax.set_xlim(0, width)
        ax.set_ylim(0, height)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        seed = "" if traj.seed is None else f"seed {traj.seed}: "
        ax.set_title(f"{seed}{traj.outcome}, {len(p) - 1} steps, {len(q)} queries", fontsize=10)
        inset = ax.inset_axes(_emptiest_corner(np.vstack([p, e]), width, height))
        inset.plot(np.arange(len(traj.distance)), traj.distance, color="black", linewidth=1.0)
        for step in q:
            inset.axvline(step, color="grey", linewidth=0.6, alpha=0.6)
        inset.set_xlabel("step", fontsize=6, labelpad=1)
        inset.set_ylabel("distance (m)", fontsize=6, labelpad=1)
        inset.tick_params(labelsize=6, pad=1)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    handles, names = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside lower center", ncols=4, frameon=False)
    if title:
        fig.suptitle(title)
    return _save(fig, Path(path))


def example_episodes(episodes: pd.DataFrame, limit: int = MAX_TRAJECTORIES) -> pd.DataFrame:
    """The episodes to show as trajectories: the first of each outcome, then the next by index."""
    frame = episodes.sort_values("episode_index") if "episode_index" in episodes else episodes
    picked: list[int] = []
    for outcome in OUTCOMES:
        hits = frame.index[frame["outcome"] == outcome]
        if len(hits):
            picked.append(hits[0])
    picked += [i for i in frame.index if i not in picked]
    return frame.loc[picked[:limit]]


# -- writing ---------------------------------------------------------------------------------------


def figures_dir(out_path: str | os.PathLike) -> Path:
    """Where the figures of ``out_path`` go: ``<stem>_files/`` beside it (report.md -> report_files/)."""
    out = Path(out_path)
    return out.with_name(f"{out.stem}_files")


def check_output(out_path: str | os.PathLike) -> Path:
    """Refuse an output path the report cannot be written to, before any work is done."""
    out = Path(out_path)
    if out.is_dir():
        raise UsageError(f"--out {out} is a folder; give a file name such as {out / 'report.md'}")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"--out {out}: folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise UsageError(f"--out {out}: not writable here; choose another path")
    folder = figures_dir(out)
    if folder.exists() and not folder.is_dir():
        raise UsageError(f"--out {out}: the figures go to {folder}, which is a file; remove it or pick another --out")
    return out


def write_report(report: Report, out_path: str | os.PathLike, trajectories: TrajectorySource | None = None,
                 *, max_trajectories: int = MAX_TRAJECTORIES) -> list[Path]:
    """Write the markdown and its PNG figures (in :func:`figures_dir`); returns [markdown, figures...].

    ``trajectories`` replays example episodes of a run (see :data:`TrajectorySource`); it is
    called once, with the reference run and its :func:`example_episodes`. Without it the
    trajectory figure is skipped and the report says so. Links in the markdown are relative,
    so the markdown and its folder move together.
    """
    out = check_output(out_path)
    folder = figures_dir(out)
    try:
        folder.mkdir(exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create the figure folder {folder}: {exc.strerror or exc}") from None
    written: dict[str, Path] = {}
    skipped: dict[str, str] = {}
    if report.ablation is not None:
        written["ablation_biac"] = plot_ablation_biac(report.ablation, folder / ABLATION_FIGURE)
    dyn = report.dynamics
    if len(report.curves):
        written["validation_curves"] = plot_validation_curves(
            report.curves, folder / CURVES_FIGURE, reference=report.reference.label,
            models=[m.label for m in report.models], phases=dyn.phases if dyn is not None else None)
    if dyn is not None and len(dyn.rewards):
        written["cumulative_rewards"] = plot_cumulative_rewards(
            dyn.rewards, folder / REWARDS_FIGURE, models=dyn.reward_models, configurations=dyn.reward_configurations)
    ref = report.reference
    if trajectories is None:
        skipped["trajectories"] = ("no trajectory source was given. The store holds no per-step positions; "
                                   "example episodes are drawn when a replay of them from their seeds is passed "
                                   "as write_report(..., trajectories=...).")
    else:
        examples = example_episodes(report.episodes[ref.label], max_trajectories)
        trajs = list(trajectories(ref.run_id, examples))[:max_trajectories]
        if trajs:
            written["trajectories"] = plot_trajectories(
                trajs, folder / TRAJECTORIES_FIGURE, ref.width, ref.height, title=f"{ref.label}: example episodes")
        else:
            skipped["trajectories"] = f"the trajectory source returned no trajectories for run {ref.run_id}."
    for name in (CURVES_FIGURE, TRAJECTORIES_FIGURE, ABLATION_FIGURE, REWARDS_FIGURE):  # a figure of an earlier report must not linger
        stale = folder / name
        if stale not in written.values():
            stale.unlink(missing_ok=True)
    links = {name: quote(f"{folder.name}/{path.name}") for name, path in written.items()}
    text = render_markdown(report, links, skipped)
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"cannot write --out {out}: {exc.strerror or exc}") from None
    return [out, *written.values()]


# -- JSON ------------------------------------------------------------------------------------------


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is pd.NA:
        return None
    return value


def report_json(report: Report, files: Sequence[str | os.PathLike] | None = None) -> dict:
    """The report's numbers as plain JSON-ready data (NaN as None).

    Keys: title, reference (label), reference_run, eval_set (common set or None), alpha,
    fdr_tests (size of the FDR family), models (each with run, eval set, episodes and
    ``metrics``: name -> value, n, std, ci95, defined, reason), comparisons (the
    ``compare_models`` rows), sentences, notes, and with ``files`` (what :func:`write_report`
    returned) markdown and figures (name -> path or None).
    """
    models = []
    for m in report.models:
        models.append({
            "label": m.label, "run_id": m.run_id, "name": m.name, "method": m.method, "experiment": m.experiment,
            "status": m.status, "eval_set": m.eval_set, "episodes": m.episodes, "reference": m.reference,
            "width": m.width, "height": m.height,
            "metrics": {name: mv.as_dict() for name, mv in report.metrics[m.label].items()},
        })
    data = {
        "title": report.title,
        "reference": report.reference.label,
        "reference_run": report.reference.run_id,
        "eval_set": report.eval_set,
        "alpha": report.alpha,
        "fdr_tests": int(report.comparison["tested"].sum()) if len(report.comparison) else 0,
        "models": models,
        "comparisons": report.comparison.to_dict("records"),
        "sentences": [s.__dict__ for s in report.sentences],
        "notes": list(report.notes),
    }
    if report.ablation is not None:
        ab = report.ablation
        data["ablation"] = {
            "name": ab.name, "component": ab.component, "method": ab.method, "configurations": ab.configurations,
            "reference": ab.reference, "models": ab.models, "run_biac": ab.run_biac,
            "metrics": {c: {n: mv.as_dict() for n, mv in ab.metrics[c].items()} for c in ab.configurations},
            "tests": ab.tests.to_dict("records"),
        }
    if report.dynamics is not None:
        data["dynamics"] = dynamics_json(report)
    if report.seeds is not None:
        sm = report.seeds
        data["seeds"] = {
            "metrics": list(sm.metrics), "statistic": "iqm", "interval": "stratified_bootstrap_ci",
            "n_boot": sm.n_boot, "seed": sm.seed, "confidence": sm.confidence,
            "groups": [{"label": g.label, "method": g.method, "runs": g.runs, "run_ids": g.run_ids,
                        "seeds": g.seeds, "n_seeds": len(g.runs), "values": g.values, "iqm": g.iqm,
                        "ci": {n: (list(ci) if ci is not None else None) for n, ci in g.ci.items()}}
                       for g in sm.groups],
        }
    if files is not None:
        paths = [Path(f) for f in files]
        data["markdown"] = str(paths[0]) if paths else None
        by_name = {p.name: str(p) for p in paths[1:]}
        data["figures"] = {"validation_curves": by_name.get(CURVES_FIGURE),
                           "trajectories": by_name.get(TRAJECTORIES_FIGURE)}
        if report.ablation is not None:
            data["figures"]["ablation_biac"] = by_name.get(ABLATION_FIGURE)
        if report.dynamics is not None and len(report.dynamics.rewards):
            data["figures"]["cumulative_rewards"] = by_name.get(REWARDS_FIGURE)
    return _plain(data)


def dynamics_json(report: Report) -> dict:
    """The training-dynamics numbers: per run its curves, change points and phases; the cumulative rewards."""
    dyn = report.dynamics
    runs = []
    for label, cp in dyn.phases.items():
        model = next(m for m in report.models if m.label == label)
        table = _run_curve_table(report.curves, label)
        runs.append({
            "model": label, "run_id": model.run_id, "validations": len(cp.episodes), "metrics_used": cp.metrics,
            "change_points": cp.change_episodes, "change_point_indices": list(cp.indices), "bic": cp.bic,
            "curves": {"episode": table.index.tolist(), **{c: table[c].tolist() for c in table.columns}},
            "phases": dyn.phase_table[dyn.phase_table["model"] == label].drop(columns=["model", "run_id"])
            .to_dict("records"),
        })
    rewards = {}
    for label in dyn.reward_models:
        part = dyn.rewards[dyn.rewards["model"] == label]
        rewards[label] = {"run_id": part["run_id"].iloc[0], "configuration": dyn.reward_configurations.get(label),
                          **{c: part[c].tolist() for c in (
            "episode", "window", "pursuer_payoff", "evader_payoff", "cumulative_pursuer", "cumulative_evader")}}
    return {
        "change_point_method": {"name": "binary segmentation, Schwarz criterion", "min_size": PHASE_MIN_POINTS,
                                "penalty": PHASE_PENALTY, "max_changes": PHASE_MAX_CHANGES,
                                "metrics": list(CURVE_METRICS)},
        "runs": runs, "reward_models": dyn.reward_models, "reward_preferred": dyn.reward_preferred,
        "rewards": rewards,
    }


__all__ = [
    "AblationSummary",
    "CURVE_METRICS",
    "ChangePoints",
    "Dynamics",
    "MAX_TRAJECTORIES",
    "Model",
    "PHASE_MIN_POINTS",
    "PHASE_PENALTY",
    "Report",
    "SEED_METRICS",
    "SeedGroup",
    "SeedSummary",
    "Sentence",
    "Trajectory",
    "TrajectorySource",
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
    "seed_groups",
    "seed_lines",
    "seed_summary",
    "select_runs",
    "significance_lines",
    "summary_sentences",
    "table1_lines",
    "training_dynamics",
    "write_report",
]
