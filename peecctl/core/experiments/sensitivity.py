"""Sensitivity analyses of trained runs (the paper's "Sensitivity Analysis" and its appendix).

Two analyses, both on held-out episodes (``peecctl.core.evaluation``), both without CLI:

* **Parameter sweeps** (:func:`collect_sweep`, :func:`analyze_sweep`, :func:`write_sweep_report`):
  each run is evaluated with a game parameter (``game.shooting_radius`` r_sh or
  ``game.speed_ratio`` rho) pinned at each of several values. The records of each value are
  stored under the evaluation set id that :func:`peecctl.core.evaluation.evaluate` returns
  (``heldout-n500-s20240601+game.shooting_radius=25``), so a second sweep reuses them and a
  forced one replaces them. Each per-episode metric (P_win, C_ratio, D_comm) is regressed
  on the parameter by OLS over the episodes of all values (:func:`peecctl.core.stats.regress_models`,
  Benjamini-Hochberg across the models, one family per metric); BIAC, a ratio of means with
  no per-episode value, is computed per value and its per-value values are regressed on the
  values (same OLS, same FDR across models).
* **Uncertainty** (:func:`uncertainty_analysis`, :func:`write_uncertainty_report`): the sigma
  the pursuer's opponent model reports, over the ``window`` steps before each query versus
  before control steps, its trend over those steps, and the regression of the opponent
  model's prediction error on sigma and on t - t0.

``docs/sensitivity.md`` records every choice made here.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import quote

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from peecctl.core.config import PEECConfig, from_dict
from peecctl.core.errors import ConfigError, UsageError
from peecctl.core.metrics import Z95, compute_metrics, episode_values, format_metric, format_value
from peecctl.core.stats import ALPHA, format_p, regress_models

# -- parameters ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Parameter:
    """A game parameter a sweep pins: its config key, its episode column and how it is shown."""

    name: str  # the command: shooting-radius | speed-ratio
    key: str  # the config key the override sets
    column: str  # the episode column that records it
    symbol: str
    unit: str
    default_values: tuple[float, ...]

    @property
    def axis_label(self) -> str:
        return f"{self.symbol} ({self.unit})" if self.unit else self.symbol


PARAMETERS: dict[str, Parameter] = {
    "shooting-radius": Parameter("shooting-radius", "game.shooting_radius", "shooting_radius", "r_sh", "m",
                                 (25.0, 50.0, 75.0, 100.0)),
    "speed-ratio": Parameter("speed-ratio", "game.speed_ratio", "speed_ratio", "rho = v_e/v_p", "",
                             (0.5, 1.0, 2.0, 3.0, 4.0)),
}
#: Per-episode metrics a sweep regresses on the parameter (one OLS over all episodes per model).
EPISODE_METRICS = ("P_win", "C_ratio", "D_comm")
#: Metrics without per-episode values: regressed per value (one point per value).
VALUE_METRICS = ("BIAC",)
SWEEP_METRICS = EPISODE_METRICS + VALUE_METRICS


def parameter(name: str) -> Parameter:
    try:
        return PARAMETERS[name]
    except KeyError:
        raise UsageError(f"unknown parameter {name!r}; known: {', '.join(PARAMETERS)}") from None


def parse_values(text: str | None, param: Parameter) -> list[float]:
    """``"25,50,75"`` -> [25.0, 50.0, 75.0]; the parameter's defaults when ``text`` is None."""
    if text is None:
        return list(param.default_values)
    parts = [p.strip() for p in str(text).split(",")]
    values = []
    for part in parts:
        try:
            value = float(part)
        except ValueError:
            raise UsageError(f"--values {text!r}: {part!r} is not a number; give numbers like "
                             f"{','.join(f'{v:g}' for v in param.default_values)}") from None
        if not math.isfinite(value):
            raise UsageError(f"--values {text!r}: {part!r} is not a finite number")
        values.append(value)
    if len(set(values)) != len(values):
        raise UsageError(f"--values {text!r} repeats a value; give each value once")
    if len(values) < 2:
        raise UsageError(f"--values {text!r}: give at least two values to regress on")
    return values


def override(param: Parameter, value: float) -> str:
    """The evaluation override that pins ``param`` at ``value``, e.g. ``game.shooting_radius=25.0``."""
    return f"{param.key}={float(value)!r}"


def check_values(param: Parameter, values: Sequence[float], config: PEECConfig) -> None:
    """Refuse a value the config does not allow (e.g. r_sh <= 0), before anything is evaluated."""
    from peecctl.core.evaluation import evaluation_config

    for value in values:
        try:
            evaluation_config(config, [override(param, value)])
        except ConfigError as exc:
            raise UsageError(f"--values: {param.key}={value:g} is not allowed ({exc})") from None


def training_range(param: Parameter, config: PEECConfig) -> tuple[float, float]:
    low, high = getattr(config.game, param.column)
    return float(low), float(high)


# -- evaluation sets -----------------------------------------------------------------------------


@dataclass(frozen=True)
class RunInfo:
    """A run a sweep or an uncertainty analysis reads: its id, label, config and checkpoint."""

    run_id: str
    label: str
    name: str
    method: str
    config: PEECConfig
    checkpoint: int | None  # None: not chosen (stored records named by their set id)


def run_infos(store, run_ids: Sequence[str], checkpoint: str | None = "latest") -> list[RunInfo]:
    """The runs with their labels (``peecctl.core.report.run_labels``: ablation configurations, else methods)
    and the checkpoint step ``checkpoint`` names (``latest``, ``best`` or N, as ``peecctl eval``;
    None: no checkpoint is chosen)."""
    from peecctl.core.evaluation import choose_checkpoint
    from peecctl.core.methods import method_label
    from peecctl.core.report import _flat_params, run_labels

    if len(set(run_ids)) != len(run_ids):
        raise UsageError("a run is named twice; name each run once")
    records = [store.run(run_id) for run_id in run_ids]
    configs = [from_dict(r["config"]) for r in records]
    labelled = [{"id": r["id"], "name": r["name"], "method": method_label(c), "seed": r["seed"]}
                for r, c in zip(records, configs, strict=True)]
    labels = run_labels(labelled, _flat_params(store, run_ids))
    out = []
    for record, config, label, row in zip(records, configs, labels, labelled, strict=True):
        step = None
        if checkpoint is not None:
            steps = store.artifacts(record["id"], kind="checkpoint")
            try:
                step = choose_checkpoint(steps, store.metrics(record["id"], key="validation/P_win"), checkpoint)
            except UsageError as exc:
                raise UsageError(f"run {record['id']} ({record['name']}): {exc}") from None
        out.append(RunInfo(record["id"], label, str(record["name"]), row["method"], config, step))
    return out


def eval_set_for(info: RunInfo, overrides: Sequence[str], episodes: int | None, eval_seed: int | None,
                 checkpoint: str) -> str:
    """The id ``peecctl eval`` stores these records under (``+checkpoint=N`` unless ``latest``)."""
    from peecctl.core.evaluation import evaluation_config, evaluation_set_id

    n = info.config.evaluation.episodes if episodes is None else episodes
    seed = info.config.evaluation.seed if eval_seed is None else eval_seed
    ident = evaluation_set_id(n, seed, info.config, evaluation_config(info.config, overrides))
    return ident if checkpoint == "latest" else f"{ident}+checkpoint={info.checkpoint}"


def held_out_records(store, info: RunInfo, overrides: Sequence[str] = (), *, episodes: int | None = None,
                     eval_seed: int | None = None, checkpoint: str = "latest", force: bool = False,
                     device: str = "cpu", prepare: Callable[[PEECConfig], None] | None = None,
                     announce: Callable[[str], None] | None = None) -> tuple[str, pd.DataFrame, bool]:
    """The run's records on one evaluation set: the stored ones, else (or with ``force``) evaluated
    now and stored with ``store.add_episodes`` (replacing the set). Returns (set id, records, evaluated)."""
    from peecctl.core.evaluation import evaluate
    from peecctl.core.serialization import unpack
    from peecctl.core.store.checkpoints import load_checkpoint

    if episodes is not None and episodes < 1:
        raise UsageError("--episodes must be at least 1")
    eval_set = eval_set_for(info, overrides, episodes, eval_seed, checkpoint)
    if not force and eval_set in set(store.eval_sets(info.run_id)["eval_set"]):
        return eval_set, store.episodes(info.run_id, eval_set=eval_set), False
    if prepare is not None:
        prepare(info.config)
    if announce is not None:
        announce(f"evaluating {info.label} ({info.run_id}) on {eval_set}")
    state = unpack(load_checkpoint(store, info.run_id, step=info.checkpoint))
    evaluated_set, records = evaluate(info.config, state, episodes=episodes, eval_seed=eval_seed,
                                      overrides=overrides, device=device)
    if checkpoint != "latest":
        evaluated_set = f"{evaluated_set}+checkpoint={info.checkpoint}"
    assert evaluated_set == eval_set, (evaluated_set, eval_set)
    store.add_episodes(info.run_id, eval_set, records)
    return eval_set, store.episodes(info.run_id, eval_set=eval_set), True


# -- parameter sweeps ----------------------------------------------------------------------------


@dataclass
class Sweep:
    """A sweep's records: per model (label) the episodes of every value, with a ``value`` column."""

    param: Parameter
    values: list[float]
    runs: list[RunInfo]
    episodes: dict[str, pd.DataFrame]
    eval_sets: pd.DataFrame  # model, run_id, value, eval_set, episodes, evaluated
    notes: list[str] = field(default_factory=list)


def collect_sweep(store, run_ids: Sequence[str], param: Parameter, values: Sequence[float], *,
                  episodes: int | None = None, eval_seed: int | None = None, checkpoint: str = "latest",
                  force: bool = False, device: str = "cpu", prepare=None, announce=None,
                  overrides: Sequence[str] = ()) -> Sweep:
    """Evaluate (or reuse) every run at every value; validates everything before evaluating.
    ``overrides`` (``peecctl eval --set`` values, e.g. ``evaluation.query=sampled``) apply at every value."""
    from peecctl.core.evaluation import evaluation_config, override_keys

    overrides = list(overrides)
    if any(param.key in override_keys(text) for text in overrides):
        raise UsageError(f"--set pins {param.key}, the parameter this sweep varies: give its values with --values")
    infos = run_infos(store, list(run_ids), checkpoint)
    for info in infos:
        check_values(param, values, info.config)
        evaluation_config(info.config, overrides)  # a bad --set fails here, before anything is evaluated
    notes = []
    for info in infos:
        low, high = training_range(param, info.config)
        outside = [v for v in values if not low <= v <= high]
        if outside:
            notes.append(f"{info.label} was trained with {param.symbol} in [{low:g}, {high:g}]; "
                         f"{', '.join(f'{v:g}' for v in outside)} lie outside it (extrapolation).")
    frames: dict[str, pd.DataFrame] = {}
    rows = []
    for info in infos:
        parts = []
        for value in values:
            eval_set, records, evaluated = held_out_records(
                store, info, [*overrides, override(param, value)], episodes=episodes, eval_seed=eval_seed,
                checkpoint=checkpoint, force=force, device=device, prepare=prepare, announce=announce)
            recorded = pd.to_numeric(records[param.column], errors="coerce").to_numpy(dtype=float)
            if len(records) and not np.allclose(recorded, value):
                raise UsageError(f"evaluation set {eval_set} of run {info.run_id} does not hold "
                                 f"{param.column} = {value:g}; re-evaluate it with --force")
            parts.append(records.assign(value=float(value)))
            rows.append({"model": info.label, "run_id": info.run_id, "value": float(value), "eval_set": eval_set,
                         "episodes": len(records), "evaluated": evaluated})
        frames[info.label] = pd.concat(parts, ignore_index=True)
    columns = ["model", "run_id", "value", "eval_set", "episodes", "evaluated"]
    return Sweep(param, [float(v) for v in values], infos, frames, pd.DataFrame(rows, columns=columns), notes)


@dataclass
class SweepResult:
    """What a sweep shows: metrics per (model, value) and the regressions on the parameter."""

    sweep: Sweep
    per_value: pd.DataFrame  # model, value, metric, mean, ci95, ci_low, ci_high, n, defined, display
    regressions: pd.DataFrame  # metric, model, kind, n, slope, slope_se, intercept, r2, p_raw, p_fdr, ...
    alpha: float = ALPHA


def _reason(row) -> str | None:
    """Why a fit is undefined, or None (a missing reason reads NaN once rows share a DataFrame)."""
    reason = row["reason"]
    return reason if isinstance(reason, str) and reason else None


REGRESSION_OUTPUT = ["metric", "model", "kind", "n", "slope", "slope_se", "intercept", "r2", "p_raw", "p_fdr",
                     "significant", "reason"]


def analyze_sweep(sweep: Sweep, *, alpha: float = ALPHA) -> SweepResult:
    """Per-value metrics and the OLS regressions of each metric on the parameter.

    P_win, C_ratio, D_comm: the per-episode values (``metrics.episode_values``, each model with
    its own map width W) of all values' episodes regressed on the episode's parameter;
    BIAC: the per-value BIAC regressed on the values. Benjamini-Hochberg across the models,
    one family per metric (the paper: "FDR-corrected across models").
    """
    widths = {info.label: info.config.game.width for info in sweep.runs}
    rows = []
    for model, frame in sweep.episodes.items():
        for value in sweep.values:
            metrics = compute_metrics(frame[frame["value"] == value], widths[model])
            for name in SWEEP_METRICS:
                mv = metrics[name]
                rows.append({"model": model, "value": value, "metric": name, "mean": mv.value, "ci95": mv.ci95,
                             "ci_low": mv.ci_low, "ci_high": mv.ci_high, "n": mv.n, "defined": mv.defined,
                             "reason": mv.reason, "display": format_metric(mv)})
    per_value = pd.DataFrame(rows, columns=["model", "value", "metric", "mean", "ci95", "ci_low", "ci_high", "n",
                                            "defined", "reason", "display"])
    tables = []
    values_of = {model: episode_values(frame, widths[model]) for model, frame in sweep.episodes.items()}
    for name in EPISODE_METRICS:
        data = {model: (pd.to_numeric(frame[sweep.param.column]).to_numpy(dtype=float),
                        values_of[model][name].to_numpy(dtype=float))
                for model, frame in sweep.episodes.items()}
        tables.append(regress_models(data, alpha=alpha).assign(metric=name, kind="per episode"))
    for name in VALUE_METRICS:
        part = per_value[per_value["metric"] == name]
        data = {model: (part.loc[part["model"] == model, "value"].to_numpy(dtype=float),
                        part.loc[part["model"] == model, "mean"].to_numpy(dtype=float))
                for model in sweep.episodes}
        tables.append(regress_models(data, alpha=alpha).assign(metric=name, kind="per value"))
    regressions = pd.concat(tables, ignore_index=True)[REGRESSION_OUTPUT]
    return SweepResult(sweep, per_value, regressions, alpha)


def plot_sweep_metric(result: SweepResult, metric: str, path: str | os.PathLike) -> Path:
    """``metric`` against the parameter, a line per model, error bars the 95% intervals."""
    from peecctl.core.report import _colors, _save

    param = result.sweep.param
    part = result.per_value[result.per_value["metric"] == metric]
    models = list(result.sweep.episodes)
    colors = _colors(models)
    fig = Figure(figsize=(5.2, 3.6), layout="constrained")
    ax = fig.subplots()
    fits = result.regressions[result.regressions["metric"] == metric].set_index("model")
    for model in models:
        line = part[(part["model"] == model) & part["defined"]].sort_values("value")
        if not len(line):
            continue
        ci = line["ci95"].fillna(0.0).to_numpy(dtype=float)
        ax.errorbar(line["value"], line["mean"], yerr=ci, color=colors[model], marker="o", capsize=3,
                    linewidth=1.5, label=model)
        fit = fits.loc[model] if model in fits.index else None
        if fit is not None and math.isfinite(float(fit["slope"])):
            xs = np.array([min(result.sweep.values), max(result.sweep.values)])
            ax.plot(xs, float(fit["intercept"]) + float(fit["slope"]) * xs, color=colors[model], linestyle=":",
                    linewidth=1.0)
    ax.set_xlabel(param.axis_label)
    ax.set_ylabel(metric)
    ax.set_xticks(result.sweep.values)
    if metric in ("P_win", "C_ratio"):
        ax.set_ylim(-0.03, 1.03)
    ax.grid(alpha=0.3)
    ax.set_title(f"{metric} against {param.symbol}")
    if models:
        ax.legend(fontsize="small", frameon=False)
    return _save(fig, Path(path))


def _p_cell(p: float, significant: bool) -> str:
    text = format_p(p)
    return f"**{text}**" if significant and text != "—" else text


def _num(x) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x:.4g}"


def sweep_markdown(result: SweepResult, figures: Mapping[str, str], source: str | None = None) -> str:
    from peecctl.core.report import _row

    sweep, param = result.sweep, result.sweep.param
    values = ", ".join(f"{v:g}" for v in sweep.values)
    out = [f"# Sensitivity to {param.symbol}", ""]
    out += [f"Held-out episodes of each run with `{param.key}` pinned at {values}"
            + (f" (runs from `{source}`)" if source else "") + ". Generated by `peecctl sensitivity "
            f"{param.name}`.", ""]
    out += ["## Models", "", _row(["Model", "Run", "Name", "Checkpoint (episodes)", "Evaluation sets"]),
            "|---|---|---|---|---|"]
    for info in sweep.runs:
        sets = sweep.eval_sets[sweep.eval_sets["run_id"] == info.run_id]
        listed = "<br>".join(f"`{s}` ({n})" for s, n in zip(sets["eval_set"], sets["episodes"], strict=True))
        out.append(_row([info.label, f"`{info.run_id}`", info.name, str(info.checkpoint), listed]))
    out += ["", "## Metrics per value", ""]
    header = ["Model", param.symbol, *SWEEP_METRICS]
    out += [_row(header), "|" + "---|" * len(header)]
    table = result.per_value.set_index(["model", "value", "metric"])
    for model in sweep.episodes:
        for value in sweep.values:
            out.append(_row([model, f"{value:g}", *(table.loc[(model, value, m), "display"] for m in SWEEP_METRICS)]))
    out += ["", "Mean ± 95% CI half-width (1.96 × standard error; BIAC by the delta method) over the episodes of "
            "each value. — : undefined (D_comm needs an episode with a query, BIAC a query at all)."]
    out += ["", f"## Regressions on {param.symbol}", ""]
    header = ["Metric", "Model", "n", "slope", "SE", "R²", "p", "FDR p"]
    out += [_row(header), "|" + "---|" * len(header)]
    for row in result.regressions.to_dict("records"):
        fdr = _p_cell(row["p_fdr"], bool(row["significant"]))
        if _reason(row):
            fdr = f"— ({_reason(row)})"
        out.append(_row([row["metric"], row["model"], str(row["n"]), _num(row["slope"]), _num(row["slope_se"]),
                         _num(row["r2"]), format_p(row["p_raw"]), fdr]))
    out += ["", (f"OLS with a constant, slope per unit of {param.axis_label}. P_win, C_ratio and D_comm: one point "
                 "per episode (P_win the 0/1 capture indicator, C_ratio N_Q/T_f, D_comm the last query distance / W, "
                 "episodes without a query left out); BIAC: one point per value (its per-value ratio of means). "
                 f"FDR p: Benjamini-Hochberg across the models, one family per metric; **bold**: < {result.alpha:g}.")]
    out += ["", "## Figures", ""]
    for metric in SWEEP_METRICS:
        if metric in figures:
            out += [f"![{metric} against {param.symbol}]({figures[metric]})", ""]
    out.append(f"Each metric against {param.symbol}, a line per model, error bars the 95% intervals, dotted the OLS fit.")
    if sweep.notes:
        out += ["", "## Notes", ""] + [f"- {n}" for n in sweep.notes]
    return "\n".join(out) + "\n"


def write_sweep_report(result: SweepResult, out_path: str | os.PathLike, source: str | None = None) -> list[Path]:
    """The markdown and one PNG per metric in ``<stem>_files/``; returns [markdown, *figures]."""
    from peecctl.core.report import check_output, figures_dir

    out = check_output(out_path)
    folder = _make_folder(figures_dir(out))
    written = {}
    for metric in SWEEP_METRICS:
        if result.per_value.loc[result.per_value["metric"] == metric, "defined"].any():
            written[metric] = plot_sweep_metric(result, metric, folder / f"{result.sweep.param.column}_{metric}.png")
    links = {m: quote(f"{folder.name}/{p.name}") for m, p in written.items()}
    _write_text(out, sweep_markdown(result, links, source))
    return [out, *written.values()]


def sweep_json(result: SweepResult, files: Sequence[Path] = ()) -> dict:
    sweep = result.sweep
    return {
        "parameter": sweep.param.key, "values": sweep.values,
        "runs": [{"run": i.run_id, "label": i.label, "method": i.method, "checkpoint": i.checkpoint}
                 for i in sweep.runs],
        "eval_sets": sweep.eval_sets.to_dict("records"),
        "per_value": result.per_value.drop(columns=["display"]).to_dict("records"),
        "regressions": result.regressions.to_dict("records"),
        "notes": sweep.notes, "files": [str(f) for f in files],
    }


# -- uncertainty -----------------------------------------------------------------------------------

CONTROLS = ("quiet", "generic")
#: Which queries anchor a window: every query, or only the first of a burst (no query in the window before it).
QUERY_ANCHORS = ("all", "first")
QUERY, CONTROL = "before query", "before control"


def _series(value, what: str, row: int) -> np.ndarray:
    if value is None or (np.isscalar(value) and pd.isna(value)):
        return np.empty(0)
    try:
        return np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise UsageError(f"episode row {row}: {what} is not a numeric series") from None


def _pursuer_sigma(episodes: pd.DataFrame) -> list[np.ndarray]:
    if "sigma_pursuer" not in episodes.columns:
        raise UsageError("the episode records have no sigma_pursuer series")
    sigmas = [_series(s, "sigma_pursuer", i) for i, s in enumerate(episodes["sigma_pursuer"])]
    if not any(len(s) and np.isfinite(s).any() for s in sigmas):
        raise UsageError("the pursuer's sigma is not recorded in these episodes: its method has no opponent "
                         "model (sigma is NaN), or the records were stored without series")
    return sigmas


def control_steps(length: int, queries: Sequence[int], window: int, control: str,
                  rng: np.random.Generator, count: int) -> np.ndarray:
    """``count`` control steps of one episode (fewer when there are fewer candidates), sorted.

    Candidates are the decision steps 1..T_f-1 at which the pursuer did not query; ``quiet``
    keeps only those more than ``window`` steps from every query (no query in
    [c - window, c + window]: the window before c holds no query, and c does not lead up to one).
    """
    if control not in CONTROLS:
        raise UsageError(f"--control {control!r}: choose {' or '.join(CONTROLS)}")
    steps = np.arange(1, max(int(length), 1))
    asked = np.asarray(list(queries), dtype=np.int64)
    keep = ~np.isin(steps, asked)
    if control == "quiet" and len(asked):
        distance = np.abs(steps[:, None] - asked[None, :]).min(axis=1)
        keep &= distance > window
    candidates = steps[keep]
    if count <= 0 or not len(candidates):
        return np.empty(0, dtype=np.int64)
    return np.sort(rng.choice(candidates, size=min(count, len(candidates)), replace=False))


def first_queries(queries: Sequence[int], window: int) -> list[int]:
    """The queries with no other query in the ``window`` steps before them (the first of each burst)."""
    out, previous = [], None
    for q in sorted(queries):
        if previous is None or q - previous > window:
            out.append(q)
        previous = q
    return out


def sigma_windows(episodes: pd.DataFrame, window: int = 20, control: str = "quiet", seed: int = 0,
                  queries: str = "all") -> pd.DataFrame:
    """The pursuer's sigma over the ``window`` steps before each query and each control step.

    ``sigma_pursuer[i]`` is the sigma the pursuer saw in its state at step i + 1 (SPEC: the
    series covers steps 1..T_f), so the state it decided step s in holds ``sigma_pursuer[s - 1]``.
    Position k = -window..-1 of the window before an anchor step s (a query or a control step)
    is the state of step s + k + 1: k = -1 is the state in which it decided to query (or not),
    k = -window the one window - 1 steps earlier. Positions before step 1 are left out (partial
    windows at the start). Control steps are drawn per episode, as many as the episode has
    queries with a window (see :func:`control_steps`), from ``numpy.random.default_rng([seed,
    episode seed])``: the same records and seed give the same controls. ``queries = "first"``
    anchors only the first query of each burst (:func:`first_queries`), so that a window does not
    hold the sigma = 0 states right after the burst's earlier queries.

    Returns columns kind (``"before query"`` | ``"before control"``), episode (row of
    ``episodes``), anchor (step s), position (k), sigma (m).
    """
    if not isinstance(window, (int, np.integer)) or window < 1:
        raise UsageError(f"--window must be a positive number of steps, got {window!r}")
    if queries not in QUERY_ANCHORS:
        raise UsageError(f"--queries {queries!r}: choose {' or '.join(QUERY_ANCHORS)}")
    sigmas = _pursuer_sigma(episodes)
    rows: dict[str, list] = {"kind": [], "episode": [], "anchor": [], "position": [], "sigma": []}
    offsets = np.arange(-window, 0)

    def add(kind: str, row: int, anchor: int, sigma: np.ndarray) -> None:
        index = anchor + offsets
        keep = (index >= 0) & (index < len(sigma))
        n = int(keep.sum())
        rows["kind"] += [kind] * n
        rows["episode"] += [row] * n
        rows["anchor"] += [anchor] * n
        rows["position"] += offsets[keep].tolist()
        rows["sigma"] += sigma[index[keep]].tolist()

    frame = episodes.reset_index(drop=True)
    for row, record in enumerate(frame.itertuples(index=False)):
        sigma = sigmas[row]
        asked = [int(q) for q in _series(record.query_steps, "query_steps", row)]
        anchored = [q for q in (first_queries(asked, window) if queries == "first" else asked) if q >= 1]
        for q in anchored:
            add(QUERY, row, q, sigma)
        episode_seed = int(record.seed) if hasattr(record, "seed") and pd.notna(record.seed) else row
        rng = np.random.default_rng([seed, episode_seed & 0xFFFFFFFFFFFFFFFF, row])
        for c in control_steps(int(record.length), asked, window, control, rng, len(anchored)):
            add(CONTROL, row, int(c), sigma)
    out = pd.DataFrame(rows)
    return out[np.isfinite(out["sigma"].to_numpy(dtype=float))].reset_index(drop=True)


def error_points(episodes: pd.DataFrame) -> pd.DataFrame:
    """Every step's (sigma, t - t0, prediction error): columns episode, step, sigma, elapsed, error.

    The error is the distance (m) between the evader and the opponent model's predicted
    position, ``extra.estimate_error_pursuer``; t - t0 is ``extra.elapsed``, both aligned with
    ``sigma_pursuer`` (the state of step i + 1). Steps with a non-finite value are left out.
    """
    sigmas = _pursuer_sigma(episodes)
    parts = []
    for row, extra in enumerate(episodes["extra"] if "extra" in episodes.columns else [None] * len(episodes)):
        if not isinstance(extra, Mapping) or "estimate_error_pursuer" not in extra or "elapsed" not in extra:
            raise UsageError(f"episode row {row}: extra.estimate_error_pursuer / extra.elapsed are not recorded; "
                             "re-evaluate the run (`--force`)")
        error = _series(extra["estimate_error_pursuer"], "extra.estimate_error_pursuer", row)
        elapsed = _series(extra["elapsed"], "extra.elapsed", row)
        sigma = sigmas[row]
        n = min(len(error), len(elapsed), len(sigma))
        parts.append(pd.DataFrame({"episode": row, "step": np.arange(1, n + 1), "sigma": sigma[:n],
                                   "elapsed": elapsed[:n], "error": error[:n]}))
    out = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame(
        columns=["episode", "step", "sigma", "elapsed", "error"])
    finite = np.isfinite(out[["sigma", "elapsed", "error"]].to_numpy(dtype=float)).all(axis=1)
    return out[finite].reset_index(drop=True)


def _profile(windows: pd.DataFrame, window: int) -> pd.DataFrame:
    rows = []
    for kind in (QUERY, CONTROL):
        part = windows[windows["kind"] == kind]
        for k in range(-window, 0):
            values = part.loc[part["position"] == k, "sigma"].to_numpy(dtype=float)
            n = len(values)
            mean = float(values.mean()) if n else math.nan
            ci = Z95 * float(values.std(ddof=0)) / math.sqrt(n) if n >= 2 else math.nan
            rows.append({"kind": kind, "position": k, "n": n, "mean": mean, "ci95": ci})
    return pd.DataFrame(rows, columns=["kind", "position", "n", "mean", "ci95"])


@dataclass
class UncertaintyResult:
    """The sigma analysis of one run's held-out records."""

    window: int
    control: str
    seed: int
    windows: pd.DataFrame  # kind, episode, anchor, position, sigma
    profile: pd.DataFrame  # kind, position, n, mean, ci95
    trend: pd.DataFrame  # model = kind: regress_models of sigma on position, FDR across the two
    points: pd.DataFrame  # episode, step, sigma, elapsed, error
    error: pd.DataFrame  # model = predictor (sigma | t - t0): regress_models of error on it, FDR across the two
    correlation: float  # Pearson r of sigma and t - t0 over the steps
    counts: dict
    alpha: float = ALPHA
    info: RunInfo | None = None
    eval_set: str | None = None
    queries: str = "all"


def uncertainty_analysis(episodes: pd.DataFrame, *, window: int = 20, control: str = "quiet", seed: int = 0,
                         alpha: float = ALPHA, queries: str = "all") -> UncertaintyResult:
    """Sigma before queries vs before control steps, its trend, and prediction error on sigma and t - t0."""
    if control not in CONTROLS:
        raise UsageError(f"--control {control!r}: choose {' or '.join(CONTROLS)}")
    if not len(episodes):
        raise UsageError("no episodes to analyse")
    windows = sigma_windows(episodes, window, control, seed, queries)
    trend = regress_models({kind: (windows.loc[windows["kind"] == kind, "position"].to_numpy(dtype=float),
                                   windows.loc[windows["kind"] == kind, "sigma"].to_numpy(dtype=float))
                            for kind in (QUERY, CONTROL)}, alpha=alpha)
    points = error_points(episodes)
    error = regress_models({"sigma": (points["sigma"].to_numpy(dtype=float), points["error"].to_numpy(dtype=float)),
                            "t - t0": (points["elapsed"].to_numpy(dtype=float),
                                       points["error"].to_numpy(dtype=float))}, alpha=alpha)
    x, y = points["sigma"].to_numpy(dtype=float), points["elapsed"].to_numpy(dtype=float)
    correlation = float(np.corrcoef(x, y)[0, 1]) if len(x) >= 3 and x.std() > 0 and y.std() > 0 else math.nan
    counts = {
        "episodes": len(episodes),
        "queries": int(sum(len(_series(q, "query_steps", i)) for i, q in enumerate(episodes["query_steps"]))),
        "query_windows": int(windows.loc[windows["kind"] == QUERY, ["episode", "anchor"]].drop_duplicates().shape[0]),
        "control_windows": int(windows.loc[windows["kind"] == CONTROL, ["episode", "anchor"]]
                               .drop_duplicates().shape[0]),
        "steps": len(points),
    }
    return UncertaintyResult(window, control, seed, windows, _profile(windows, window), trend, points, error,
                             correlation, counts, alpha, queries=queries)


def plot_sigma_profile(result: UncertaintyResult, path: str | os.PathLike) -> Path:
    """Mean sigma ± 95% CI at each position of the window before queries and before control steps."""
    from peecctl.core.report import _save

    fig = Figure(figsize=(5.2, 3.6), layout="constrained")
    ax = fig.subplots()
    fits = result.trend.set_index("model")
    for kind, color in ((QUERY, "tab:red"), (CONTROL, "tab:blue")):
        part = result.profile[(result.profile["kind"] == kind) & (result.profile["n"] > 0)]
        if not len(part):
            continue
        x, mean = part["position"].to_numpy(dtype=float), part["mean"].to_numpy(dtype=float)
        ci = part["ci95"].fillna(0.0).to_numpy(dtype=float)
        count = result.counts["query_windows" if kind == QUERY else "control_windows"]
        label = f"{kind} (q_p = {1 if kind == QUERY else 0}, {count} windows)"
        ax.plot(x, mean, color=color, marker=".", label=label)
        ax.fill_between(x, mean - ci, mean + ci, color=color, alpha=0.2, linewidth=0)
        fit = fits.loc[kind]
        if math.isfinite(float(fit["slope"])):
            ax.plot(x, float(fit["intercept"]) + float(fit["slope"]) * x, color=color, linestyle=":", linewidth=1.0)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("position k in the window (k = -1: the step of the event)")
    ax.set_ylabel("predicted uncertainty sigma (m)")
    ax.set_title(f"sigma over the {result.window} steps before an event")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small", frameon=False)
    return _save(fig, Path(path))


def _binned(x: np.ndarray, y: np.ndarray, bins: int = 20) -> pd.DataFrame:
    """Means of y ± 95% CI in equal-count (quantile) bins of x, ties kept together."""
    if not len(x):
        return pd.DataFrame(columns=["x", "mean", "ci95", "n"])
    codes = pd.qcut(x, min(bins, len(np.unique(x))), labels=False, duplicates="drop")
    frame = pd.DataFrame({"code": codes, "x": x, "y": y}).groupby("code")
    out = pd.DataFrame({"x": frame["x"].mean(), "mean": frame["y"].mean(), "n": frame["y"].size(),
                        "std": frame["y"].std(ddof=0)})
    out["ci95"] = np.where(out["n"] >= 2, Z95 * out["std"] / np.sqrt(out["n"]), np.nan)
    return out.reset_index(drop=True)[["x", "mean", "ci95", "n"]]


def plot_error(result: UncertaintyResult, path: str | os.PathLike, max_points: int = 3000) -> Path:
    """Prediction error against sigma and against t - t0: a deterministic sample of the steps,
    the binned means ± 95% CI and the OLS fit."""
    from peecctl.core.report import _save

    fig = Figure(figsize=(9.0, 3.6), layout="constrained")
    axes = fig.subplots(1, 2, sharey=True)
    points = result.points
    sample = points
    if len(points) > max_points:
        sample = points.iloc[np.sort(np.random.default_rng(result.seed).choice(len(points), max_points, replace=False))]
    fits = result.error.set_index("model")
    for ax, (name, column, xlabel) in zip(axes, (("sigma", "sigma", "predicted uncertainty sigma (m)"),
                                                 ("t - t0", "elapsed", "t - t0 (steps since the last query)")),
                                          strict=True):
        ax.scatter(sample[column], sample["error"], s=4, alpha=0.15, color="grey", linewidths=0)
        binned = _binned(points[column].to_numpy(dtype=float), points["error"].to_numpy(dtype=float))
        if len(binned):
            ax.errorbar(binned["x"], binned["mean"], yerr=binned["ci95"].fillna(0.0), color="tab:red", marker="o",
                        markersize=3, linestyle="none", capsize=2, label="binned mean ± 95% CI")
        fit = fits.loc[name]
        if math.isfinite(float(fit["slope"])) and len(points):
            xs = np.array([points[column].min(), points[column].max()], dtype=float)
            ax.plot(xs, float(fit["intercept"]) + float(fit["slope"]) * xs, color="black", linewidth=1.2,
                    label=f"OLS: slope {float(fit['slope']):.3g}, FDR p {format_p(float(fit['p_fdr']))}")
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small", frameon=False)
    axes[0].set_ylabel("prediction error Δd_e (m)")
    fig.suptitle("opponent model's prediction error")
    return _save(fig, Path(path))


SIGMA_FIGURE, ERROR_FIGURE = "sigma_before_queries.png", "error_vs_uncertainty.png"


def uncertainty_markdown(result: UncertaintyResult, figures: Mapping[str, str], source: str | None = None) -> str:
    from peecctl.core.report import _row

    who = f"{result.info.label} (`{result.info.run_id}`)" if result.info else "the episodes"
    out = [f"# Uncertainty sigma of {who}", ""]
    where = f" on `{result.eval_set}`" if result.eval_set else ""
    c = result.counts
    out += [f"{c['episodes']} held-out episodes{where}" + (f" from `{source}`" if source else "")
            + f": {c['queries']} queries, {c['query_windows']} query windows, {c['control_windows']} "
            f"control windows ({result.control} controls, seed {result.seed}; "
            + ("every query anchors a window" if result.queries == "all" else "only the first query of each burst "
               "anchors a window") + f"), {c['steps']} steps. "
            "Generated by `peecctl sensitivity uncertainty`.", ""]
    out += [f"## sigma over the {result.window} steps before an event", ""]
    header = ["Window", "points", "slope (m/step)", "SE", "R²", "p", "FDR p"]
    out += [_row(header), "|" + "---|" * len(header)]
    for row in result.trend.to_dict("records"):
        fdr = f"— ({_reason(row)})" if _reason(row) else _p_cell(row["p_fdr"], bool(row["significant"]))
        out.append(_row([row["model"], str(row["n"]), _num(row["slope"]), _num(row["slope_se"]), _num(row["r2"]),
                         format_p(row["p_raw"]), fdr]))
    out += ["", (f"OLS of sigma on the position k = -{result.window}..-1 in the window (k = -1: the state the pursuer "
                 "decided in), all windows pooled; FDR: Benjamini-Hochberg across the two windows. "
                 + ("Control steps: steps without a query more than the window from every query. " if
                    result.control == "quiet" else "Control steps: any step without a query. ")
                 + "As many controls per episode as it has queries, drawn deterministically.")]
    if SIGMA_FIGURE in figures:
        out += ["", f"![sigma before queries and control steps]({figures[SIGMA_FIGURE]})"]
    out += ["", "## Prediction error on sigma and t - t0", ""]
    header = ["Predictor", "steps", "slope", "SE", "R²", "p", "FDR p"]
    out += [_row(header), "|" + "---|" * len(header)]
    for row in result.error.to_dict("records"):
        fdr = f"— ({_reason(row)})" if _reason(row) else _p_cell(row["p_fdr"], bool(row["significant"]))
        out.append(_row([row["model"], str(row["n"]), _num(row["slope"]), _num(row["slope_se"]), _num(row["r2"]),
                         format_p(row["p_raw"]), fdr]))
    out += ["", ("Error Δd_e (m): distance between the evader and the opponent model's predicted position, every "
                 "step; each predictor in its own OLS with a constant, FDR across the two. Pearson correlation of "
                 f"sigma and t - t0 over the steps: {format_value(result.correlation)}.")]
    if ERROR_FIGURE in figures:
        out += ["", f"![prediction error against sigma and t - t0]({figures[ERROR_FIGURE]})"]
    return "\n".join(out) + "\n"


def write_uncertainty_report(result: UncertaintyResult, out_path: str | os.PathLike,
                             source: str | None = None) -> list[Path]:
    from peecctl.core.report import check_output, figures_dir

    out = check_output(out_path)
    folder = _make_folder(figures_dir(out))
    written = [plot_sigma_profile(result, folder / SIGMA_FIGURE), plot_error(result, folder / ERROR_FIGURE)]
    links = {p.name: quote(f"{folder.name}/{p.name}") for p in written}
    _write_text(out, uncertainty_markdown(result, links, source))
    return [out, *written]


def uncertainty_json(result: UncertaintyResult, files: Sequence[Path] = ()) -> dict:
    return {
        "run": result.info.run_id if result.info else None, "label": result.info.label if result.info else None,
        "eval_set": result.eval_set, "window": result.window, "control": result.control, "queries": result.queries,
        "seed": result.seed,
        "counts": result.counts, "trend": result.trend.to_dict("records"),
        "error": result.error.to_dict("records"), "sigma_elapsed_correlation": result.correlation,
        "profile": result.profile.to_dict("records"), "files": [str(f) for f in files],
    }


# -- files -----------------------------------------------------------------------------------------


def _make_folder(folder: Path) -> Path:
    try:
        folder.mkdir(exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create the figure folder {folder}: {exc.strerror or exc}") from None
    return folder


def _write_text(out: Path, text: str) -> None:
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"cannot write --out {out}: {exc.strerror or exc}") from None
