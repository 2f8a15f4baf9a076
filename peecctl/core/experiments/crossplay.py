"""Cross-play: every pursuer of a set of runs against every trained evader of those runs.

Comparing each pursuer only with the evader it was co-trained with confounds pursuer skill
with evader weakness: a pursuer can win often because its evader learned little. Cross-play
plays the pursuer of run A against the (SHADOW) evader of run B for every pair (A, B), on the
same held-out episode seeds (:func:`peecctl.core.evaluation.evaluation_seeds`), with
deterministic policies, one batch per pair, and reports P_win, P_shot and P_timeout as
matrices (rows: pursuers, columns: evaders). The diagonal is the usual co-trained evaluation,
exactly what ``peecctl eval`` computes and stores.

The flow (``peecctl crossplay`` is a thin skin over it)::

    runs = select_crossplay_runs(store, experiment="table1")
    infos = crossplay_runs(store, runs, checkpoint="latest")
    played = collect_crossplay(store, infos, episodes=500, eval_seed=20240601)
    result = analyze_crossplay(played)
    files = write_crossplay_report(result, "crossplay.md")
    data = crossplay_json(result, files)

A mixed pair is built as evaluation builds a run's players (:func:`load_players`): the
pursuer from the pursuer run's config (its method, network sizes) and policy checkpoint, the
evader from the evader run's config and checkpoint. The game and the rewards come from the
pursuer run's config; they must be the same for every run (checked before anything is played).

Storage: the diagonal is stored as ``peecctl eval`` stores it (``heldout-n500-s20240601``,
``+checkpoint=N`` unless ``latest``), so the two commands share those rows; an off-diagonal
pair is stored under the pursuer's run as ``crossplay-n500-s20240601+evader=<evader run id>``
(``+checkpoint=N+evader_checkpoint=M`` unless ``latest``). A stored set is reused by a later
call (``force`` plays and replaces it). See ``docs/crossplay.md``.
"""

from __future__ import annotations

import hashlib
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import pandas as pd
import torch

from peecctl.core.config import PEECConfig, from_dict
from peecctl.core.errors import UsageError
from peecctl.core.metrics import (
    MetricValue,
    compute_metrics,
    episode_values,
    format_metric,
    format_value,
)

#: The matrices cross-play reports, in order.
CROSSPLAY_METRICS = ("P_win", "P_shot", "P_timeout")
#: The config sections that must be equal in every run: one game for all pairs.
SHARED_SECTIONS = ("game", "rewards")
#: The prefix of an off-diagonal pair's evaluation set (the diagonal uses ``heldout-``).
CROSSPLAY_PREFIX = "crossplay-"
#: The heat-map figure written beside the markdown.
HEATMAP_FIGURE = "crossplay.png"
#: The longest evaluation set id the store accepts.
MAX_SET_ID = 100


# -- choosing the runs -------------------------------------------------------------------------------


def select_crossplay_runs(store, *, experiment: str | None = None,
                          runs: Sequence[str] | str | None = None) -> tuple[list[str], list[str]]:
    """The FINISHED runs to cross-play, oldest first; returns (run ids, notes about runs left out).

    ``experiment`` alone: its FINISHED runs (others are left out, with a note). ``runs`` alone:
    those runs (ids, prefixes or names, each FINISHED). Both: those runs, each of the experiment.
    At least two runs are needed.
    """
    from peecctl.core.report import parse_run_list, select_runs

    if experiment is None and runs is None:
        raise UsageError("say which runs to cross-play: --experiment NAME and/or --runs R1,R2,...")
    notes: list[str] = []
    if runs is not None:
        refs = parse_run_list(runs) if isinstance(runs, str) else list(runs)
        ids = select_runs(store, runs=refs)
        records = [store.run(i) for i in ids]
        if experiment is not None:
            select_runs(store, experiment=experiment)  # an unknown or empty experiment is refused
            for r in records:
                if r["experiment"] != experiment:
                    raise UsageError(f"run {r['id']} ({r['name']}) belongs to experiment {r['experiment']!r}, "
                                     f"not {experiment!r}; drop it from --runs or drop --experiment")
        for r in records:
            if r["status"] != "FINISHED":
                raise UsageError(f"run {r['id']} ({r['name']}) is {r['status']}: cross-play needs FINISHED runs")
    else:
        all_ids = select_runs(store, experiment=experiment)
        records = [store.run(i) for i in all_ids]
        left = [r for r in records if r["status"] != "FINISHED"]
        records = [r for r in records if r["status"] == "FINISHED"]
        ids = [r["id"] for r in records]
        notes += [f"run {r['id']} ({r['name']}) is {r['status']}: left out" for r in left]
    if len(ids) < 2:
        where = f"experiment {experiment!r} has" if runs is None else "--runs names"
        raise UsageError(f"cross-play needs at least two FINISHED runs; {where} {len(ids)}: "
                         "train another with `peecctl train ... --experiment NAME`")
    return ids, notes


def _differences(a: Mapping, b: Mapping, prefix: str) -> list[str]:
    out = []
    for key in sorted(set(a) | set(b)):
        left, right = a.get(key), b.get(key)
        if isinstance(left, Mapping) and isinstance(right, Mapping):
            out += _differences(left, right, f"{prefix}{key}.")
        elif left != right:
            out.append(f"{prefix}{key} {left!r} vs {right!r}")
    return out


def check_same_game(records: Sequence[Mapping], command: str = "cross-play") -> None:
    """Refuse runs whose ``game`` or ``rewards`` sections differ (named in one line, for ``command``)."""
    first = records[0]
    for other in records[1:]:
        diffs = []
        for section in SHARED_SECTIONS:
            diffs += _differences(first["config"].get(section, {}), other["config"].get(section, {}), f"{section}.")
        if diffs:
            shown = "; ".join(diffs[:3]) + (f"; and {len(diffs) - 3} more" if len(diffs) > 3 else "")
            raise UsageError(f"runs {first['id']} and {other['id']} play different games ({shown}): {command} "
                             "needs the same game and rewards for every run; select other runs")


@dataclass
class CrossplayRun:
    """One run of the cross-play: its label, method, config and the chosen checkpoint step."""

    run_id: str
    label: str
    name: str
    method: str
    config: PEECConfig
    checkpoint: int


def crossplay_runs(store, run_ids: Sequence[str], checkpoint: str = "latest",
                   command: str = "cross-play") -> list[CrossplayRun]:
    """The runs with their labels (as ``peecctl report`` labels them) and checkpoint steps, after
    checking that they play one game and that each has the checkpoint ``checkpoint`` names."""
    from peecctl.core.evaluation import choose_checkpoint
    from peecctl.core.methods import method_label
    from peecctl.core.report import _flat_params, run_labels

    if len(set(run_ids)) != len(run_ids):
        raise UsageError("a run is named twice; name each run once")
    records = [store.run(run_id) for run_id in run_ids]
    check_same_game(records, command)
    configs = [from_dict(r["config"]) for r in records]
    rows = [{"id": r["id"], "name": r["name"], "method": method_label(c), "seed": r["seed"]}
            for r, c in zip(records, configs, strict=True)]
    labels = run_labels(rows, _flat_params(store, list(run_ids)))
    out = []
    for record, config, label, row in zip(records, configs, labels, rows, strict=True):
        try:
            step = choose_checkpoint(store.artifacts(record["id"], kind="checkpoint"),
                                     store.metrics(record["id"], key="validation/P_win"), checkpoint)
        except UsageError as exc:
            raise UsageError(f"run {record['id']} ({record['name']}): {exc}") from None
        out.append(CrossplayRun(record["id"], label, str(record["name"]), row["method"], config, step))
    return out


def common_setting(runs: Sequence[CrossplayRun], key: str, option: str) -> int:
    """``evaluation.<key>`` shared by every run (the default of ``option``); refused when they differ."""
    values = {getattr(r.config.evaluation, key) for r in runs}
    if len(values) > 1:
        raise UsageError(f"the runs have different evaluation.{key} ({', '.join(map(str, sorted(values)))}): "
                         f"pass {option}")
    return int(values.pop())


# -- evaluation set ids ------------------------------------------------------------------------------


def diagonal_set_id(run: CrossplayRun, episodes: int, eval_seed: int, checkpoint: str) -> str:
    """The id ``peecctl eval RUN --episodes N --eval-seed S --checkpoint C`` stores its records under."""
    from peecctl.core.evaluation import evaluation_set_id

    ident = evaluation_set_id(episodes, eval_seed, run.config, run.config)
    return ident if checkpoint == "latest" else f"{ident}+checkpoint={run.checkpoint}"


def crossplay_set_id(pursuer: CrossplayRun, evader: CrossplayRun, episodes: int, eval_seed: int,
                     checkpoint: str) -> str:
    """``crossplay-n500-s20240601+evader=<evader run id>`` (stored under the pursuer's run), with
    ``+checkpoint=N+evader_checkpoint=M`` unless ``latest``; hashed past the store's 100 characters."""
    from peecctl.core.evaluation import evaluation_set_id

    base = evaluation_set_id(episodes, eval_seed, pursuer.config, pursuer.config).replace("heldout-", CROSSPLAY_PREFIX, 1)
    ident = f"{base}+evader={evader.run_id}"
    if checkpoint != "latest":
        ident += f"+checkpoint={pursuer.checkpoint}+evader_checkpoint={evader.checkpoint}"
    if len(ident) > MAX_SET_ID:
        digest = hashlib.sha256(ident.encode()).hexdigest()[:12]
        ident = f"{CROSSPLAY_PREFIX}n{episodes}-s{eval_seed}+evader={evader.run_id}+{digest}"
    return ident


# -- playing a pair ----------------------------------------------------------------------------------


def pair_players(pursuer_config: PEECConfig, pursuer_state: dict, evader_config: PEECConfig, evader_state: dict,
                 device="cpu"):
    """(pursuer, evader): the pursuer built from its run's config and checkpoint, the SHADOW evader
    from its own run's config and checkpoint, each exactly as ``peecctl eval`` builds it (the
    pursuer's queries greedy or sampled as its run's ``evaluation.query`` says)."""
    from peecctl.core.evaluation import load_players

    pursuer = load_players(pursuer_config, pursuer_state, device)["pursuer"]
    evader = load_players(evader_config, evader_state, device, query="greedy")["evader"]
    return pursuer, evader


@torch.no_grad()
def play_pair(pursuer_config: PEECConfig, pursuer_state: dict, evader_config: PEECConfig, evader_state: dict, *,
              episodes: int, eval_seed: int, device="cpu") -> pd.DataFrame:
    """One batch of the held-out episodes (deterministic) with a mixed pair; one record per episode.
    The game, the rewards and the acting precision are the pursuer run's."""
    from peecctl.core.evaluation import evaluation_seeds, play_held_out

    if episodes < 1:
        raise UsageError("--episodes must be at least 1")
    pursuer, evader = pair_players(pursuer_config, pursuer_state, evader_config, evader_state, device)
    seeds = evaluation_seeds(eval_seed, episodes)
    return play_held_out(pursuer_config, seeds, pursuer, evader, device)


@dataclass
class Pair:
    """One cell of the matrix: the pursuer's row, the evader's column, its stored records."""

    row: int
    column: int
    eval_set: str
    records: pd.DataFrame
    evaluated: bool  # played now (else read from the store)


@dataclass
class Crossplay:
    """Every pair's records on one set of held-out seeds."""

    runs: list[CrossplayRun]
    episodes: int
    eval_seed: int
    checkpoint: str
    seeds: np.ndarray
    pairs: list[Pair]
    notes: list[str] = field(default_factory=list)

    def pair(self, row: int, column: int) -> Pair:
        return next(p for p in self.pairs if p.row == row and p.column == column)


def collect_crossplay(store, runs: Sequence[CrossplayRun], *, episodes: int, eval_seed: int,
                      checkpoint: str = "latest", force: bool = False, device: str = "cpu",
                      prepare: Callable[[PEECConfig], None] | None = None,
                      announce: Callable[[str], None] | None = None) -> Crossplay:
    """Every (pursuer, evader) pair's records: read from the store when stored (unless ``force``),
    else played with :func:`play_pair` (the diagonal with :func:`peecctl.core.evaluation.evaluate`,
    as ``peecctl eval``) and stored under the pursuer's run.

    Per pursuer the off-diagonal pairs come first and its held-out (diagonal) set is written
    last, so ``peecctl report``'s default choice (the largest set, ties: the one written last)
    stays the co-trained evaluation: a stored diagonal is written again (the same rows) when a
    cross-play set of that pursuer was written after it.
    """
    from peecctl.core.evaluation import evaluate, evaluation_seeds
    from peecctl.core.serialization import unpack
    from peecctl.core.store.checkpoints import load_checkpoint

    if episodes < 1:
        raise UsageError("--episodes must be at least 1")
    if eval_seed < 0:
        raise UsageError("--eval-seed must be >= 0")
    runs = list(runs)
    seeds = evaluation_seeds(eval_seed, episodes)
    states: dict[str, dict] = {}

    def state(run: CrossplayRun) -> dict:
        if run.run_id not in states:
            states[run.run_id] = unpack(load_checkpoint(store, run.run_id, step=run.checkpoint))
        return states[run.run_id]

    pairs: list[Pair] = []
    for i, pursuer in enumerate(runs):
        stored = set(store.eval_sets(pursuer.run_id)["eval_set"])
        wrote = False
        order = [j for j in range(len(runs)) if j != i] + [i]
        for j in order:
            evader = runs[j]
            diagonal = i == j
            eval_set = (diagonal_set_id(pursuer, episodes, eval_seed, checkpoint) if diagonal
                        else crossplay_set_id(pursuer, evader, episodes, eval_seed, checkpoint))
            if not force and eval_set in stored:
                records = store.episodes(pursuer.run_id, eval_set=eval_set)
                if diagonal and wrote:  # keep the co-trained set the run's latest-written full-size set
                    store.add_episodes(pursuer.run_id, eval_set, records.drop(columns=["run_id", "eval_set"]))
                pairs.append(Pair(i, j, eval_set, records, False))
                continue
            if prepare is not None:
                prepare(pursuer.config)
            if announce is not None:
                announce(f"playing pursuer {pursuer.label} ({pursuer.run_id}) vs evader {evader.label} "
                         f"({evader.run_id}) on {eval_set}")
            if diagonal:
                _, records = evaluate(pursuer.config, state(pursuer), episodes=episodes, eval_seed=eval_seed,
                                      device=device)
            else:
                records = play_pair(pursuer.config, state(pursuer), evader.config, state(evader),
                                    episodes=episodes, eval_seed=eval_seed, device=device)
            store.add_episodes(pursuer.run_id, eval_set, records)
            wrote = True
            pairs.append(Pair(i, j, eval_set, records, True))
    for pair in pairs:
        got = pair.records["seed"].to_numpy(dtype=np.int64)
        if len(got) != len(seeds) or not np.array_equal(got, seeds):
            raise UsageError(f"stored set {pair.eval_set!r} of run {runs[pair.row].run_id} does not hold the "
                             "held-out seeds it names: rerun with --force")
    pairs.sort(key=lambda p: (p.row, p.column))
    return Crossplay(runs, episodes, eval_seed, checkpoint, seeds, pairs)


# -- analysis ----------------------------------------------------------------------------------------


@dataclass
class CrossplayResult:
    """The matrices (rows: pursuers, columns: evaders) and the summary."""

    played: Crossplay
    metrics: dict[str, list[list[MetricValue]]]  # metric -> [row][column]
    summary: pd.DataFrame  # one row per pursuer
    evaders: pd.DataFrame  # one row per evader
    order_all: list[str]  # pursuer labels by mean P_win over all evaders, best first
    order_own: list[str]  # pursuer labels by P_win against their own evader, best first
    kendall_tau: float  # rank agreement of the two orders (NaN with fewer than 3 pursuers or ties only)

    @property
    def labels(self) -> list[str]:
        return [r.label for r in self.played.runs]

    def matrix(self, metric: str, what: str = "value") -> np.ndarray:
        return np.array([[getattr(mv, what) for mv in row] for row in self.metrics[metric]], dtype=float)


def _paired_mean(columns: Sequence[np.ndarray]) -> tuple[float, float]:
    """Mean over evaders of the per-episode win indicator, averaged over the (shared) episodes,
    with its 95% normal half-width across episodes (the evaders play the same seeds: paired)."""
    per_episode = np.mean(np.vstack(columns), axis=0)
    n = len(per_episode)
    mean = math.fsum(per_episode) / n
    ci = 1.959963984540054 * float(per_episode.std(ddof=1)) / math.sqrt(n) if n >= 2 else math.nan
    return mean, ci


def _ranks(values: Sequence[float]) -> list[int]:
    """1 = best; ties share the better rank."""
    return [1 + sum(v > x for v in values) for x in values]


def analyze_crossplay(played: Crossplay) -> CrossplayResult:
    """P_win, P_shot and P_timeout per pair (with 95% half-widths), and per pursuer its P_win
    against its own evader vs the mean over foreign evaders and over all evaders."""
    from scipy.stats import kendalltau

    runs = played.runs
    k = len(runs)
    width = runs[0].config.game.width
    metrics = {m: [[None] * k for _ in range(k)] for m in CROSSPLAY_METRICS}
    wins = [[None] * k for _ in range(k)]
    for pair in played.pairs:
        computed = compute_metrics(pair.records, width=width)
        for m in CROSSPLAY_METRICS:
            metrics[m][pair.row][pair.column] = computed[m]
        wins[pair.row][pair.column] = episode_values(pair.records, width)["P_win"].to_numpy(dtype=float)
    rows = []
    for i, run in enumerate(runs):
        own = metrics["P_win"][i][i]
        foreign, foreign_ci = _paired_mean([wins[i][j] for j in range(k) if j != i])
        overall, overall_ci = _paired_mean(wins[i])
        rows.append({"pursuer": run.label, "run": run.run_id, "own": own.value, "own_ci95": own.ci95,
                     "foreign_mean": foreign, "foreign_ci95": foreign_ci, "own_minus_foreign": own.value - foreign,
                     "all_mean": overall, "all_ci95": overall_ci})
    summary = pd.DataFrame(rows)
    summary["rank_all"] = _ranks(summary["all_mean"].tolist())
    summary["rank_own"] = _ranks(summary["own"].tolist())
    evaders = []
    for j, run in enumerate(runs):
        against, against_ci = _paired_mean([wins[i][j] for i in range(k) if i != j])
        evaders.append({"evader": run.label, "run": run.run_id, "own_pursuer": metrics["P_win"][j][j].value,
                        "foreign_pursuers": against, "foreign_ci95": against_ci})
    evaders = pd.DataFrame(evaders)
    evaders["rank_hardest"] = _ranks([-v for v in evaders["foreign_pursuers"]])

    def order(column: str) -> list[str]:
        ranked = sorted(range(k), key=lambda i: (-summary[column].iloc[i], i))
        return [runs[i].label for i in ranked]

    tau = math.nan
    if k >= 3:
        with np.errstate(all="ignore"):
            tau = float(kendalltau(summary["all_mean"], summary["own"]).statistic)
    return CrossplayResult(played, metrics, summary, evaders, order("all_mean"), order("own"), tau)


# -- figure, markdown, JSON --------------------------------------------------------------------------


def plot_crossplay(result: CrossplayResult, path: str | os.PathLike) -> Path:
    """Heat maps of P_win, P_shot and P_timeout (rows: pursuers, columns: evaders), each cell
    annotated with its value, the diagonal (co-trained pairs) outlined."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    from peecctl.core.report import _save

    labels = result.labels
    k = len(labels)
    size = max(2.6, 0.75 * k + 1.6)
    fig = Figure(figsize=(3 * size + 0.8, size + 0.9), layout="constrained")
    axes = fig.subplots(1, len(CROSSPLAY_METRICS), squeeze=False)[0]
    image = None
    for ax, metric in zip(axes, CROSSPLAY_METRICS, strict=True):
        values = result.matrix(metric)
        image = ax.imshow(values, vmin=0.0, vmax=1.0, cmap="viridis")
        for i in range(k):
            for j in range(k):
                v = values[i, j]
                ax.text(j, i, format_value(v, 2), ha="center", va="center", fontsize=8,
                        color="black" if not math.isfinite(v) or v > 0.55 else "white",
                        fontweight="bold" if i == j else "normal")
            ax.add_patch(Rectangle((i - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="red", linewidth=1.5))
        ax.set_xticks(range(k), labels, rotation=35, ha="right", fontsize=8)
        ax.set_yticks(range(k), labels if ax is axes[0] else [""] * k, fontsize=8)
        ax.set_xlabel("evader of run")
        if ax is axes[0]:
            ax.set_ylabel("pursuer of run")
        ax.set_title(metric)
    fig.colorbar(image, ax=list(axes), shrink=0.8, label="probability")
    fig.suptitle(f"cross-play on {result.played.episodes} held-out episodes (red: co-trained pairs)")
    return _save(fig, Path(path))


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(_cell(c) for c in cells) + " |"


def _ci_text(value: float, ci: float) -> str:
    return f"{format_value(value)} ± {format_value(ci)}" if math.isfinite(ci) else format_value(value)


def matrix_lines(result: CrossplayResult, metric: str) -> list[str]:
    labels = result.labels
    lines = [_row(["pursuer \\ evader", *labels]), _row(["---"] * (len(labels) + 1))]
    for i, label in enumerate(labels):
        cells = []
        for j in range(len(labels)):
            text = format_metric(result.metrics[metric][i][j])
            cells.append(f"**{text}**" if i == j else text)
        lines.append(_row([label, *cells]))
    return lines


def summary_sentences(result: CrossplayResult) -> list[str]:
    out = []
    for row in result.summary.to_dict("records"):
        direction = "higher" if row["own_minus_foreign"] > 0 else "lower" if row["own_minus_foreign"] < 0 else "equal"
        out.append(f"{row['pursuer']} wins {format_value(row['own'])} against its own evader and "
                   f"{format_value(row['foreign_mean'])} on average against the foreign evaders "
                   f"({direction} against its own, by {format_value(abs(row['own_minus_foreign']))}).")
    same = result.order_all == result.order_own
    out.append("Ranked by mean P_win over all evaders: " + " > ".join(result.order_all) + "; by P_win against "
               "their own evader: " + " > ".join(result.order_own) + (
                   ": the same order." if same else ": the orders differ, so the co-trained evaluation alone "
                   "would rank these pursuers differently."))
    if math.isfinite(result.kendall_tau):
        out.append(f"Kendall's tau between the two orders: {result.kendall_tau:.2f}.")
    return out


def crossplay_markdown(result: CrossplayResult, figures: Mapping[str, str], source: str | None = None) -> str:
    played = result.played
    lines = ["# Cross-play", ""]
    if source:
        lines += [f"Store: `{source}`.", ""]
    lines += [f"Every pursuer against every trained (SHADOW) evader, on the same {played.episodes} held-out "
              f"episodes (evaluation seed {played.eval_seed}), deterministic policies, checkpoint "
              f"`{played.checkpoint}`. Rows: pursuers; columns: evaders; the diagonal (bold) is each run's "
              "co-trained evaluation, as `peecctl eval` gives it. Cells: value ± 95% half-width.", "",
              "## Runs", "", _row(["label", "run", "name", "method", "checkpoint (episodes)"]), _row(["---"] * 5)]
    lines += [_row([r.label, f"`{r.run_id}`", r.name, r.method, str(r.checkpoint)]) for r in played.runs]
    for metric in CROSSPLAY_METRICS:
        lines += ["", f"## {metric}", "", *matrix_lines(result, metric)]
    if "heatmap" in figures:
        lines += ["", f"![cross-play heat maps]({figures['heatmap']})"]
    lines += ["", "## Pursuers: own evader vs foreign evaders", "",
              _row(["pursuer", "P_win vs own evader", "mean vs foreign evaders", "own - foreign",
                    "mean vs all evaders", "rank (all)", "rank (own)"]), _row(["---"] * 7)]
    for row in result.summary.to_dict("records"):
        lines.append(_row([row["pursuer"], _ci_text(row["own"], row["own_ci95"]),
                           _ci_text(row["foreign_mean"], row["foreign_ci95"]), format_value(row["own_minus_foreign"]),
                           _ci_text(row["all_mean"], row["all_ci95"]), str(row["rank_all"]), str(row["rank_own"])]))
    lines += ["", "## Evaders: how often the foreign pursuers beat them", "",
              _row(["evader", "P_win of its own pursuer", "mean P_win of foreign pursuers", "rank (hardest first)"]),
              _row(["---"] * 4)]
    for row in result.evaders.to_dict("records"):
        lines.append(_row([row["evader"], format_value(row["own_pursuer"]),
                           _ci_text(row["foreign_pursuers"], row["foreign_ci95"]), str(row["rank_hardest"])]))
    lines += ["", "## Summary", "", *(f"- {s}" for s in summary_sentences(result))]
    lines += ["", "Means over evaders average each episode's win indicator over the evaders first (every pair "
              "plays the same seeds), so their intervals are paired across episodes.", "",
              "## Stored records", "", _row(["pursuer run", "evader run", "evaluation set", "this call"]),
              _row(["---"] * 4)]
    for pair in played.pairs:
        lines.append(_row([f"`{played.runs[pair.row].run_id}`", f"`{played.runs[pair.column].run_id}`",
                           f"`{pair.eval_set}`", "played" if pair.evaluated else "reused"]))
    return "\n".join(lines) + "\n"


def write_crossplay_report(result: CrossplayResult, out_path: str | os.PathLike,
                           source: str | None = None) -> list[Path]:
    """The markdown and its heat-map PNG (in ``<stem>_files/``); returns [markdown, figure]."""
    from peecctl.core.report import check_output, figures_dir

    out = check_output(out_path)
    folder = figures_dir(out)
    try:
        folder.mkdir(exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create the figure folder {folder}: {exc.strerror or exc}") from None
    figure = plot_crossplay(result, folder / HEATMAP_FIGURE)
    text = crossplay_markdown(result, {"heatmap": quote(f"{folder.name}/{figure.name}")}, source)
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"cannot write --out {out}: {exc.strerror or exc}") from None
    return [out, figure]


def _num(x: Any) -> Any:
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def crossplay_json(result: CrossplayResult, files: Sequence[Path] = ()) -> dict:
    """Every number as JSON-ready data: runs, seeds, the three matrices (value, ci95, n; [row][column]),
    the pairs with their evaluation sets, the pursuer and evader summaries and the rank orders."""
    played = result.played
    k = len(played.runs)
    matrices = {m: {what: [[_num(getattr(result.metrics[m][i][j], what)) for j in range(k)] for i in range(k)]
                    for what in ("value", "ci95", "n")} for m in CROSSPLAY_METRICS}
    return {
        "episodes": played.episodes,
        "eval_seed": played.eval_seed,
        "checkpoint": played.checkpoint,
        "seeds": [int(s) for s in played.seeds],
        "runs": [{"label": r.label, "run": r.run_id, "name": r.name, "method": r.method, "checkpoint": r.checkpoint}
                 for r in played.runs],
        "pursuers": [r.run_id for r in played.runs],
        "evaders": [r.run_id for r in played.runs],
        "matrices": matrices,
        "pairs": [{"pursuer": played.runs[p.row].run_id, "evader": played.runs[p.column].run_id,
                   "eval_set": p.eval_set, "evaluated": p.evaluated,
                   **{m: result.metrics[m][p.row][p.column].as_dict() for m in CROSSPLAY_METRICS}}
                  for p in played.pairs],
        "summary": [{k_: _num(v) for k_, v in row.items()} for row in result.summary.to_dict("records")],
        "evader_summary": [{k_: _num(v) for k_, v in row.items()} for row in result.evaders.to_dict("records")],
        "order_all": result.order_all,
        "order_own": result.order_own,
        "same_order": result.order_all == result.order_own,
        "kendall_tau": _num(result.kendall_tau),
        "notes": list(played.notes),
        "files": [str(f) for f in files],
    }
