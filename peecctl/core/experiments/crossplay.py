"""Cross-play: every pursuer of a set of runs against every trained evader of those runs.

Comparing each pursuer only with the evader it was co-trained with confounds pursuer skill
with evader weakness: a pursuer can win often because its evader learned little. Cross-play
plays the pursuer of run A against the (SHADOW) evader of run B for every pair (A, B), on the
same held-out episode seeds (:func:`peecctl.core.experiments.evaluation.evaluation_seeds`), with
deterministic policies, one batch per pair, and reports P_win, P_shot and P_timeout as
matrices (rows: pursuers, columns: evaders). The diagonal is the usual co-trained evaluation,
exactly what ``peecctl eval`` computes and stores.

The flow (``peecctl crossplay`` is a thin skin over it)::

    runs = select_crossplay_runs(store, experiment="table1")
    infos = crossplay_runs(store, runs, checkpoint="latest")
    played = collect_crossplay(store, infos, episodes=500, eval_seed=20240601)
    result = analyze_crossplay(played)
    files = write_crossplay_report(result, "crossplay.md")   # peecctl.core.report.crossplay_page
    data = crossplay_json(result, files)                     # the same module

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

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch
from scipy.stats import kendalltau

from peecctl.core.analysis.metrics import MetricValue, compute_metrics, episode_values
from peecctl.core.experiments.evalsets import EvalSetId
from peecctl.core.experiments.evaluation import (
    evaluate,
    evaluation_seeds,
    evaluation_set_id,
    load_players,
    play_held_out,
)
from peecctl.core.experiments.runs import (
    RecordCache,
    StoredRun,
    check_seeds,
    parse_run_list,
    select_runs,
    stored_runs,
)
from peecctl.core.foundation.config import PEECConfig
from peecctl.core.foundation.errors import UsageError

#: The matrices cross-play reports, in order.
CROSSPLAY_METRICS = ("P_win", "P_shot", "P_timeout")


# -- choosing the runs -------------------------------------------------------------------------------


def select_crossplay_runs(store, *, experiment: str | None = None,
                          runs: Sequence[str] | str | None = None) -> tuple[list[str], list[str]]:
    """The FINISHED runs to cross-play, oldest first; returns (run ids, notes about runs left out).

    ``experiment`` alone: its FINISHED runs (others are left out, with a note). ``runs`` alone:
    those runs (ids, prefixes or names, each FINISHED). Both: those runs, each of the experiment.
    At least two runs are needed.
    """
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


def crossplay_runs(store, run_ids: Sequence[str], checkpoint: str = "latest",
                   command: str = "cross-play") -> list[StoredRun]:
    """The runs with their labels (as ``peecctl report`` labels them) and checkpoint steps, after
    checking that they play one game and that each has the checkpoint ``checkpoint`` names."""
    return stored_runs(store, run_ids, checkpoint, same_game_for=command)


def common_setting(runs: Sequence[StoredRun], key: str, option: str) -> int:
    """``evaluation.<key>`` shared by every run (the default of ``option``); refused when they differ."""
    values = {getattr(r.config.evaluation, key) for r in runs}
    if len(values) > 1:
        raise UsageError(f"the runs have different evaluation.{key} ({', '.join(map(str, sorted(values)))}): "
                         f"pass {option}")
    return int(values.pop())


# -- evaluation set ids ------------------------------------------------------------------------------


def diagonal_set_id(run: StoredRun, episodes: int, eval_seed: int, checkpoint: str) -> EvalSetId:
    """The id ``peecctl eval RUN --episodes N --eval-seed S --checkpoint C`` stores its records under."""
    ident = evaluation_set_id(episodes, eval_seed, run.config, run.config)
    return ident if checkpoint == "latest" else ident.with_(checkpoint=run.checkpoint)


def crossplay_set_id(pursuer: StoredRun, evader: StoredRun, episodes: int, eval_seed: int,
                     checkpoint: str) -> EvalSetId:
    """``crossplay-n500-s20240601+evader=<evader run id>`` (stored under the pursuer's run), with
    ``+checkpoint=N+evader_checkpoint=M`` unless ``latest``."""
    ident = evaluation_set_id(episodes, eval_seed, pursuer.config, pursuer.config, kind="crossplay")
    ident = ident.with_(evader=evader.run_id)
    if checkpoint != "latest":
        ident = ident.with_(checkpoint=pursuer.checkpoint, evader_checkpoint=evader.checkpoint)
    return ident


# -- playing a pair ----------------------------------------------------------------------------------


def pair_players(pursuer_config: PEECConfig, pursuer_state: dict, evader_config: PEECConfig, evader_state: dict,
                 device="cpu"):
    """(pursuer, evader): the pursuer built from its run's config and checkpoint, the SHADOW evader
    from its own run's config and checkpoint, each exactly as ``peecctl eval`` builds it (the
    pursuer's queries greedy or sampled as its run's ``evaluation.query`` says)."""
    pursuer = load_players(pursuer_config, pursuer_state, device)["pursuer"]
    evader = load_players(evader_config, evader_state, device, query="greedy")["evader"]
    return pursuer, evader


@torch.no_grad()
def play_pair(pursuer_config: PEECConfig, pursuer_state: dict, evader_config: PEECConfig, evader_state: dict, *,
              episodes: int, eval_seed: int, device="cpu") -> pd.DataFrame:
    """One batch of the held-out episodes (deterministic) with a mixed pair; one record per episode.
    The game, the rewards and the acting precision are the pursuer run's."""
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

    runs: list[StoredRun]
    episodes: int
    eval_seed: int
    checkpoint: str
    seeds: np.ndarray
    pairs: list[Pair]
    notes: list[str] = field(default_factory=list)

    def pair(self, row: int, column: int) -> Pair:
        return next(p for p in self.pairs if p.row == row and p.column == column)


def collect_crossplay(store, runs: Sequence[StoredRun], *, episodes: int, eval_seed: int,
                      checkpoint: str = "latest", force: bool = False, device: str = "cpu",
                      prepare: Callable[[PEECConfig], None] | None = None,
                      announce: Callable[[str], None] | None = None) -> Crossplay:
    """Every (pursuer, evader) pair's records: read from the store when stored (unless ``force``),
    else played with :func:`play_pair` (the diagonal with :func:`peecctl.core.experiments.evaluation.evaluate`,
    as ``peecctl eval``) and stored under the pursuer's run.

    Per pursuer the off-diagonal pairs come first and its held-out (diagonal) set is written
    last, so ``peecctl report``'s default choice (the largest set, ties: the one written last)
    stays the co-trained evaluation: a stored diagonal is written again (the same rows) when a
    cross-play set of that pursuer was written after it.
    """
    if episodes < 1:
        raise UsageError("--episodes must be at least 1")
    if eval_seed < 0:
        raise UsageError("--eval-seed must be >= 0")
    runs = list(runs)
    seeds = evaluation_seeds(eval_seed, episodes)
    cache = RecordCache(store, force=force, prepare=prepare, announce=announce)
    pairs: list[Pair] = []
    for i, pursuer in enumerate(runs):
        wrote = False
        order = [j for j in range(len(runs)) if j != i] + [i]
        for j in order:
            evader = runs[j]
            diagonal = i == j
            eval_set = str(diagonal_set_id(pursuer, episodes, eval_seed, checkpoint) if diagonal
                           else crossplay_set_id(pursuer, evader, episodes, eval_seed, checkpoint))
            if diagonal:
                def play(pursuer=pursuer):
                    return evaluate(pursuer.config, cache.policy(pursuer), episodes=episodes, eval_seed=eval_seed,
                                    device=device)[1]
            else:
                def play(pursuer=pursuer, evader=evader):
                    return play_pair(pursuer.config, cache.policy(pursuer), evader.config, cache.policy(evader),
                                     episodes=episodes, eval_seed=eval_seed, device=device)
            records, evaluated = cache.records(
                pursuer.run_id, eval_set, play, config=pursuer.config,
                what=f"playing pursuer {pursuer.label} ({pursuer.run_id}) vs evader {evader.label} ({evader.run_id})")
            if diagonal and wrote and not evaluated:  # keep the co-trained set the run's latest-written full-size set
                store.add_episodes(pursuer.run_id, eval_set, records.drop(columns=["run_id", "eval_set"]))
            wrote = wrote or evaluated
            pairs.append(Pair(i, j, eval_set, records, evaluated))
    for pair in pairs:
        check_seeds(pair.records, seeds, pair.eval_set, runs[pair.row].run_id)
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


def paired_mean(columns: Sequence[np.ndarray]) -> tuple[float, float]:
    """Mean over evaders of the per-episode win indicator, averaged over the (shared) episodes,
    with its 95% normal half-width across episodes (the evaders play the same seeds: paired)."""
    per_episode = np.mean(np.vstack(columns), axis=0)
    n = len(per_episode)
    mean = math.fsum(per_episode) / n
    ci = 1.959963984540054 * float(per_episode.std(ddof=1)) / math.sqrt(n) if n >= 2 else math.nan
    return mean, ci


def rank_agreement(a: Sequence[float], b: Sequence[float]) -> float:
    """Kendall's tau (tau-b) between two orders of the same pursuers; NaN with fewer than 3 or no variation."""
    if len(a) < 3:
        return math.nan
    with np.errstate(all="ignore"):
        return float(kendalltau(a, b).statistic)


def _ranks(values: Sequence[float]) -> list[int]:
    """1 = best; ties share the better rank."""
    return [1 + sum(v > x for v in values) for x in values]


def analyze_crossplay(played: Crossplay) -> CrossplayResult:
    """P_win, P_shot and P_timeout per pair (with 95% half-widths), and per pursuer its P_win
    against its own evader vs the mean over foreign evaders and over all evaders."""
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
        foreign, foreign_ci = paired_mean([wins[i][j] for j in range(k) if j != i])
        overall, overall_ci = paired_mean(wins[i])
        rows.append({"pursuer": run.label, "run": run.run_id, "own": own.value, "own_ci95": own.ci95,
                     "foreign_mean": foreign, "foreign_ci95": foreign_ci, "own_minus_foreign": own.value - foreign,
                     "all_mean": overall, "all_ci95": overall_ci})
    summary = pd.DataFrame(rows)
    summary["rank_all"] = _ranks(summary["all_mean"].tolist())
    summary["rank_own"] = _ranks(summary["own"].tolist())
    evaders = []
    for j, run in enumerate(runs):
        against, against_ci = paired_mean([wins[i][j] for i in range(k) if i != j])
        evaders.append({"evader": run.label, "run": run.run_id, "own_pursuer": metrics["P_win"][j][j].value,
                        "foreign_pursuers": against, "foreign_ci95": against_ci})
    evaders = pd.DataFrame(evaders)
    evaders["rank_hardest"] = _ranks([-v for v in evaders["foreign_pursuers"]])

    def order(column: str) -> list[str]:
        ranked = sorted(range(k), key=lambda i: (-summary[column].iloc[i], i))
        return [runs[i].label for i in ranked]

    tau = rank_agreement(summary["all_mean"].tolist(), summary["own"].tolist())
    return CrossplayResult(played, metrics, summary, evaders, order("all_mean"), order("own"), tau)


# -- figure, markdown, JSON --------------------------------------------------------------------------


