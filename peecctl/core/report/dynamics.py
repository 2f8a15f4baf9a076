"""Training dynamics: learning phases in the validation curves (change points) and cumulative training rewards."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from peecctl.core.analysis.metrics import UNDEFINED
from peecctl.core.foundation.errors import UsageError
from peecctl.core.report.cells import amount, episode_number, number, table_row
from peecctl.core.report.data import Model, Report

#: Validation curve keys (``validation/<metric>`` metric rows) drawn in the curves figure, in order.
CURVE_METRICS = ("P_win", "P_shot", "P_timeout", "C_ratio", "C_gap")
VALIDATION_PREFIX = "validation/"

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


def validation_curves(store, models: Sequence[Model]) -> pd.DataFrame:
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
        out += ["", "### Change points", "", table_row(["Model", "Validations", "Segmented on", "Change points (episode)"]),
                "|---|---|---|---|"]
        for label, cp in dyn.phases.items():
            points = ", ".join(episode_number(e) for e in cp.change_episodes) or "none"
            out.append(table_row([label, str(len(cp.episodes)), ", ".join(cp.metrics) or UNDEFINED, points]))
        out += ["", (
            "Learning phases found from each run's validation curves by binary segmentation of their means "
            "(P_win, P_shot, P_timeout, C_ratio and C_gap at once, each with its own noise variance; a curve "
            "that is constant or undefined at some validation is left out): a split is kept while it lowers "
            f"the Schwarz criterion with {first.penalty:g} × the BIC penalty per change point, every phase at least "
            f"{first.min_size} validations long. A change point is the episode of the first validation of the new phase."
        )]
        out += ["", "### Learning phases", "",
                table_row(["Model", "Phase", "Episodes", "Validations", *CURVE_METRICS]), "|" + "---|" * (4 + len(CURVE_METRICS))]
        for row in dyn.phase_table.to_dict("records"):
            span = f"{episode_number(row['first_episode'])}–{episode_number(row['last_episode'])}"
            out.append(table_row([row["model"], str(row["phase"]), span, str(row["validations"]),
                             *(number(row[c], 3) for c in CURVE_METRICS)]))
        out += ["", "Mean of each validation metric over the phase's validations; — : not stored or undefined."]
    out += ["", "### Cumulative rewards", ""]
    if figures.get("cumulative_rewards"):
        out += [f"![Cumulative rewards of pursuer and evader over training]({figures['cumulative_rewards']})", "",
                table_row(["Model", "Training episodes", "Pursuer, cumulative", "Evader, cumulative",
                      "Pursuer, per episode", "Evader, per episode"]), "|---|---|---|---|---|---|"]
        for label in dyn.reward_models:
            part = dyn.rewards[dyn.rewards["model"] == label]
            total = float(part["window"].sum())
            last = part.iloc[-1]
            out.append(table_row([label, episode_number(total), amount(last["cumulative_pursuer"]),
                             amount(last["cumulative_evader"]),
                             amount(last["cumulative_pursuer"] / total if total else math.nan),
                             amount(last["cumulative_evader"] / total if total else math.nan)]))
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


def dynamics_json(report: Report) -> dict | None:
    """The training-dynamics numbers: per run its curves, change points and phases; the cumulative
    rewards. None when the report has no training dynamics."""
    dyn = report.dynamics
    if dyn is None:
        return None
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
