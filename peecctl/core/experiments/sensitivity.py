"""Sensitivity analyses of trained runs (the paper's "Sensitivity Analysis" and its appendix).

Two analyses, both on held-out episodes (``peecctl.core.experiments.evaluation``), both without CLI:

* **Parameter sweeps** (:func:`collect_sweep`, :func:`analyze_sweep`; the page: ``peecctl.core.report.sensitivity_page.write_sweep_report``):
  each run is evaluated with a game parameter (``game.shooting_radius`` r_sh or
  ``game.speed_ratio`` rho) pinned at each of several values. The records of each value are
  stored under the evaluation set id that :func:`peecctl.core.experiments.evaluation.evaluate` returns
  (``heldout-n500-s20240601+game.shooting_radius=25``), so a second sweep reuses them and a
  forced one replaces them. Each per-episode metric (P_win, C_ratio, D_comm) is regressed
  on the parameter by OLS over the episodes of all values (:func:`peecctl.core.analysis.stats.regress_models`,
  Benjamini-Hochberg across the models, one family per metric); BIAC, a ratio of means with
  no per-episode value, is computed per value and its per-value values are regressed on the
  values (same OLS, same FDR across models).
* **Uncertainty** (:func:`uncertainty_analysis`; the page: ``write_uncertainty_report``): the sigma
  the pursuer's opponent model reports, over the ``window`` steps before each query versus
  before control steps, its trend over those steps, and the regression of the opponent
  model's prediction error on sigma and on t - t0.

``docs/sensitivity.md`` records every choice made here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from peecctl.core.analysis.metrics import Z95, compute_metrics, episode_values, format_metric
from peecctl.core.analysis.stats import ALPHA, regress_models
from peecctl.core.experiments.evaluation import (
    evaluate,
    evaluation_config,
    evaluation_set_id,
    override_keys,
)
from peecctl.core.experiments.runs import RecordCache, StoredRun, stored_runs
from peecctl.core.foundation.config import PEECConfig
from peecctl.core.foundation.errors import ConfigError, UsageError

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

    for value in values:
        try:
            evaluation_config(config, [override(param, value)])
        except ConfigError as exc:
            raise UsageError(f"--values: {param.key}={value:g} is not allowed ({exc})") from None


def training_range(param: Parameter, config: PEECConfig) -> tuple[float, float]:
    low, high = getattr(config.game, param.column)
    return float(low), float(high)


# -- evaluation sets -----------------------------------------------------------------------------


def eval_set_for(info: StoredRun, overrides: Sequence[str], episodes: int | None, eval_seed: int | None,
                 checkpoint: str) -> str:
    """The id ``peecctl eval`` stores these records under (``+checkpoint=N`` unless ``latest``)."""
    n = info.config.evaluation.episodes if episodes is None else episodes
    seed = info.config.evaluation.seed if eval_seed is None else eval_seed
    ident = evaluation_set_id(n, seed, info.config, evaluation_config(info.config, overrides))
    return str(ident if checkpoint == "latest" else ident.with_(checkpoint=info.checkpoint))


def held_out_records(store, info: StoredRun, overrides: Sequence[str] = (), *, episodes: int | None = None,
                     eval_seed: int | None = None, checkpoint: str = "latest", force: bool = False,
                     device: str = "cpu", prepare: Callable[[PEECConfig], None] | None = None,
                     announce: Callable[[str], None] | None = None) -> tuple[str, pd.DataFrame, bool]:
    """The run's records on one evaluation set: the stored ones, else (or with ``force``) evaluated
    now and stored with ``store.add_episodes`` (replacing the set). Returns (set id, records, evaluated)."""
    if episodes is not None and episodes < 1:
        raise UsageError("--episodes must be at least 1")
    eval_set = eval_set_for(info, overrides, episodes, eval_seed, checkpoint)
    cache = RecordCache(store, force=force, prepare=prepare, announce=announce)

    def play() -> pd.DataFrame:
        return evaluate(info.config, cache.policy(info), episodes=episodes, eval_seed=eval_seed,
                        overrides=overrides, device=device)[1]

    _, evaluated = cache.records(info.run_id, eval_set, play, config=info.config,
                                 what=f"evaluating {info.label} ({info.run_id})")
    return eval_set, store.episodes(info.run_id, eval_set=eval_set), evaluated


# -- parameter sweeps ----------------------------------------------------------------------------


@dataclass
class Sweep:
    """A sweep's records: per model (label) the episodes of every value, with a ``value`` column."""

    param: Parameter
    values: list[float]
    runs: list[StoredRun]
    episodes: dict[str, pd.DataFrame]
    eval_sets: pd.DataFrame  # model, run_id, value, eval_set, episodes, evaluated
    notes: list[str] = field(default_factory=list)


def collect_sweep(store, run_ids: Sequence[str], param: Parameter, values: Sequence[float], *,
                  episodes: int | None = None, eval_seed: int | None = None, checkpoint: str = "latest",
                  force: bool = False, device: str = "cpu", prepare=None, announce=None,
                  overrides: Sequence[str] = ()) -> Sweep:
    """Evaluate (or reuse) every run at every value; validates everything before evaluating.
    ``overrides`` (``peecctl eval --set`` values, e.g. ``evaluation.query=sampled``) apply at every value."""

    overrides = list(overrides)
    if any(param.key in override_keys(text) for text in overrides):
        raise UsageError(f"--set pins {param.key}, the parameter this sweep varies: give its values with --values")
    infos = stored_runs(store, list(run_ids), checkpoint)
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
    info: StoredRun | None = None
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


# -- files -----------------------------------------------------------------------------------------


