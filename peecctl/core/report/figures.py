"""The report's figures: validation curves, cumulative rewards, the ablation's BIAC bars, example trajectories."""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from peecctl.core.analysis.metrics import OUTCOMES
from peecctl.core.analysis.trajectory import Trajectory
from peecctl.core.experiments.ablation import CONFIGURATIONS
from peecctl.core.foundation.errors import UsageError
from peecctl.core.report.ablation import AblationSummary
from peecctl.core.report.dynamics import CURVE_METRICS, MAX_CURVE_ROWS, ChangePoints
from peecctl.core.report.output import line_colors, save_figure

#: Example trajectories drawn for the reference model (one per outcome first, then the next ones).
MAX_TRAJECTORIES = 4
CURVES_FIGURE = "validation_curves.png"
TRAJECTORIES_FIGURE = "trajectories.png"
ABLATION_FIGURE = "ablation_biac.png"
REWARDS_FIGURE = "cumulative_rewards.png"
#: Every figure a report can draw: its name (the key of its link and in --json) -> its file name.
FIGURE_FILES = {"validation_curves": CURVES_FIGURE, "trajectories": TRAJECTORIES_FIGURE,
                "ablation_biac": ABLATION_FIGURE, "cumulative_rewards": REWARDS_FIGURE}


#: Replays example episodes of a run: called with the run id and the example episode records
#: (rows of ``Store.episodes`` for the run's evaluation set, with their seeds).
TrajectorySource = Callable[[str, pd.DataFrame], Sequence[Trajectory]]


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
    colors = line_colors(models)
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
        return save_figure(fig, Path(path))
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
    return save_figure(fig, Path(path))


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
    colors = line_colors(configs)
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
    return save_figure(fig, Path(path))


def plot_ablation_biac(ablation: AblationSummary, path: str | os.PathLike) -> Path:
    """BIAC per configuration as bars with their 95% intervals; dots for the runs when a
    configuration has several; an undefined BIAC (no query) is written in place of its bar."""
    configs = ablation.configurations
    fig = Figure(figsize=(1.3 * len(configs) + 2.4, 3.6), layout="constrained")
    ax = fig.subplots()
    colors = line_colors(list(CONFIGURATIONS))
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
    return save_figure(fig, Path(path))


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
    return save_figure(fig, Path(path))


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
