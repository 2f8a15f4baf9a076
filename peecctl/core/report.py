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
from peecctl.core.stats import ALPHA, N_BOOT, compare_models, describe_comparison, fdr_bh, format_p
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


def choose_eval_set(sets: pd.DataFrame) -> str | None:
    """The set with the most episodes; on a tie, the one written last. None when there is none."""
    if not len(sets):
        return None
    best = sets.sort_values(["episodes", "written"], ascending=[False, False]).iloc[0]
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

    Args:
        store: a :class:`peecctl.core.store.Store`.
        run_ids: exact run ids (see :func:`select_runs`), in row order.
        reference: label, method or run reference of the model the others are tested against
            (see :func:`resolve_reference`).
        eval_set: the evaluation set of every run; default: per run the set with the most
            episodes (ties: the one written last), with a note when the runs' sets differ.
        alpha: FDR level of the significance marks.
        n_boot, seed: the bootstrap intervals of the differences (see ``compare_models``).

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
        title=title, alpha=alpha, ablation=ablation,
    )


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
    out += ["", "## Validation curves", ""]
    if figures.get("validation_curves"):
        out += [f"![Validation curves over training episodes]({figures['validation_curves']})", "",
                "Validation metrics of each run over training episodes (x: training episodes done; "
                f"the thick line is {ref})."]
    else:
        out += ["_Skipped: " + skipped.get("validation_curves", "no validation curves are stored for these runs.") + "_"]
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

    palette = colormaps["tab10"]
    return {label: palette(i % 10) for i, label in enumerate(labels)}


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    path = Path(path)
    try:
        fig.savefig(path, dpi=FIGURE_DPI, format="png")
    except OSError as exc:
        raise UsageError(f"cannot write figure {path}: {exc.strerror or exc}") from None
    return path


def plot_validation_curves(curves: pd.DataFrame, path: str | os.PathLike, reference: str | None = None,
                           metrics: Sequence[str] = CURVE_METRICS, models: Sequence[str] | None = None) -> Path:
    """A panel per validation metric, a line per model, x = training episodes done; returns ``path``.

    ``curves`` has columns model, metric, episode, value (``Report.curves``); panels are made
    only for metrics with points. ``models`` fixes the legend order and colours (default: as
    they come); the reference model's line is drawn thicker.
    """
    shown = [m for m in metrics if (curves["metric"] == m).any()]
    if not shown:
        raise UsageError("no validation curve points to plot")
    present = set(curves["model"])
    models = [m for m in (models or list(dict.fromkeys(curves["model"]))) if m in present]
    colors = _colors(models)
    ncols = min(3, len(shown))
    nrows = math.ceil(len(shown) / ncols)
    fig = Figure(figsize=(4.2 * ncols, 3.2 * nrows), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False)
    for ax, metric in zip(axes.flat, shown, strict=False):
        part = curves[curves["metric"] == metric]
        for model in models:
            line = part[part["model"] == model].sort_values("episode")
            if len(line):
                ax.plot(line["episode"], line["value"], color=colors[model], label=model,
                        linewidth=2.4 if model == reference else 1.3, marker="." if len(line) < 30 else None)
        ax.set_title(metric)
        ax.set_xlabel("training episodes")
        if metric.startswith("P_") or metric == "C_ratio":
            ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(shown):]:
        ax.set_visible(False)
    handles, names = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="outside lower center", ncols=min(len(models), 4), frameon=False)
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
    if len(report.curves):
        written["validation_curves"] = plot_validation_curves(
            report.curves, folder / CURVES_FIGURE, reference=report.reference.label,
            models=[m.label for m in report.models])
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
    for name in (CURVES_FIGURE, TRAJECTORIES_FIGURE, ABLATION_FIGURE):  # a figure of an earlier report must not linger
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
    if files is not None:
        paths = [Path(f) for f in files]
        data["markdown"] = str(paths[0]) if paths else None
        by_name = {p.name: str(p) for p in paths[1:]}
        data["figures"] = {"validation_curves": by_name.get(CURVES_FIGURE),
                           "trajectories": by_name.get(TRAJECTORIES_FIGURE)}
        if report.ablation is not None:
            data["figures"]["ablation_biac"] = by_name.get(ABLATION_FIGURE)
    return _plain(data)


__all__ = [
    "AblationSummary",
    "CURVE_METRICS",
    "MAX_TRAJECTORIES",
    "Model",
    "Report",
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
    "eval_set_summary",
    "example_episodes",
    "figures_dir",
    "model_labels",
    "parse_run_list",
    "plot_ablation_biac",
    "plot_trajectories",
    "plot_validation_curves",
    "render_markdown",
    "report_json",
    "resolve_reference",
    "select_runs",
    "significance_lines",
    "summary_sentences",
    "table1_lines",
    "write_report",
]
