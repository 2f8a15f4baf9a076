"""The reference panel: every learned player of some runs against every reference player (SPEC 4b).

A learned player is only as good as the best reference player it beats. The panel plays, on
the same held-out episode seeds (:func:`peecctl.core.experiments.evaluation.evaluation_seeds`) with
deterministic policies:

- every pursuer (the learned pursuer of each run, the scripted pursuers k in ``ks``, the
  oracle) against every evader (the learned evader of each run, the flee and the
  random-steering evaders), one batch per cell;
- then, per learned player, Mann-Whitney tests (BH-FDR over the whole panel) of its outcomes
  against each reference player's in the same role: a learned pursuer against each scripted
  pursuer (P_win, per evader and pooled over every evader of the panel), a learned evader
  against each reference evader (the P_win it concedes, per pursuer and pooled over every
  legal pursuer: all but the oracle);
- a verdict per learned player: the strongest reference player it beats (significantly
  better, FDR p < 0.05) and the first (weakest) it does not.

The flow (``peecctl panel`` is a thin skin over it)::

    run_ids, notes = select_panel_runs(store, runs=["quickstart"])
    runs = crossplay_runs(store, run_ids, checkpoint="latest")
    panel = collect_panel(store, runs, ks=(0, 10, 20, 40, 100), episodes=500, eval_seed=20240601)
    result = analyze_panel(panel)
    files = write_panel_report(result, "panel.md")       # peecctl.core.report.panel_page
    data = panel_json(result, files)                      # the same module

Storage: a cell with a learned player is an evaluation set of that player's run, reused by a
later call (``force`` plays it again and replaces it). The run's own pursuer against its own
evader is the set ``peecctl eval`` writes (``heldout-n500-s20240601``); a learned pursuer
against another run's evader is cross-play's set (``crossplay-...+evader=RUN``); a learned
pursuer against a reference evader is ``panel-n500-s20240601+evader=flee`` under the
pursuer's run, a reference pursuer against a learned evader ``panel-...+pursuer=scripted-k40``
under the evader's run (each ``+checkpoint=N`` unless ``latest``). Reference against reference
needs no network and is not stored: it is played once per :class:`ReferenceCells` (a caller that
makes many panels, as a reproduction's one per run, passes one to every call).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch

from peecctl.core.analysis.metrics import MetricValue, compute_metrics, episode_values, format_value
from peecctl.core.analysis.stats import fdr_bh, format_p, mann_whitney
from peecctl.core.experiments.crossplay import crossplay_set_id, diagonal_set_id, play_pair
from peecctl.core.experiments.evalsets import EvalSetId
from peecctl.core.experiments.evaluation import (
    evaluate,
    evaluation_seeds,
    evaluation_set_id,
    load_players,
    play_held_out,
)
from peecctl.core.experiments.runs import RecordCache, StoredRun, check_seeds, select_runs
from peecctl.core.foundation.config import PEECConfig
from peecctl.core.foundation.errors import UsageError
from peecctl.core.simulation.reference import (
    ORACLE,
    REFERENCE_EVADERS,
    REFERENCE_KS,
    reference_label,
    reference_player,
    reference_pursuer_names,
)

#: The metrics of every cell, in order (the two matrices of the report first).
PANEL_METRICS = ("P_win", "P_shot", "P_timeout", "C_ratio", "S_P")
#: The matrices the markdown and the heat map show.
MATRIX_METRICS = ("P_win", "P_shot")
#: FDR level of "beats".
ALPHA = 0.05
PURSUER, EVADER = "pursuer", "evader"


# -- the players ---------------------------------------------------------------------------------


@dataclass
class Entrant:
    """One player of the panel: the learned player of a run, or a reference player."""

    role: str                          # "pursuer" or "evader"
    label: str
    run: StoredRun | None = None    # set for a learned player
    reference: str | None = None       # set for a reference player (its name)

    @property
    def learned(self) -> bool:
        return self.run is not None

    @property
    def key(self) -> str:
        """The run id of a learned player, the name of a reference player."""
        return self.run.run_id if self.run is not None else str(self.reference)

    @property
    def legal(self) -> bool:
        """False for the oracle, which sees the evader and is never shot."""
        return self.reference != ORACLE


def learned_roles(run: StoredRun) -> tuple[str, ...]:
    """The roles a run trained (a best response, ``training.opponents.learner``, trains one; its
    other player is an untrained placeholder and enters no panel)."""
    learner = run.config.training.opponents.learner
    return (PURSUER, EVADER) if learner == "both" else (learner,)


def panel_entrants(runs: Sequence[StoredRun], ks: Sequence[int] = REFERENCE_KS) -> tuple[list[Entrant], list[Entrant]]:
    """(pursuers, evaders): the runs' learned players first, then the reference players."""
    pursuers = [Entrant(PURSUER, r.label, run=r) for r in runs if PURSUER in learned_roles(r)]
    pursuers += [Entrant(PURSUER, reference_label(n), reference=n) for n in reference_pursuer_names(ks)]
    evaders = [Entrant(EVADER, r.label, run=r) for r in runs if EVADER in learned_roles(r)]
    evaders += [Entrant(EVADER, reference_label(n), reference=n) for n in REFERENCE_EVADERS]
    return pursuers, evaders


def select_panel_runs(store, *, experiment: str | None = None,
                      runs: Sequence[str] | None = None) -> tuple[list[str], list[str]]:
    """The runs whose learned players enter the panel, oldest first, and notes on runs left out.

    ``runs`` (ids, prefixes or names): those runs, whatever their status (a run needs a policy
    checkpoint, checked later); with ``experiment`` too, each must belong to it.
    ``experiment`` alone: its FINISHED runs.
    """
    if experiment is None and not runs:
        raise UsageError("say which runs to measure: peecctl panel RUN [RUN ...] or --experiment NAME")
    notes: list[str] = []
    if runs:
        ids = select_runs(store, runs=list(runs))
        if experiment is not None:
            select_runs(store, experiment=experiment)  # an unknown or empty experiment is refused
            for run_id in ids:
                record = store.run(run_id)
                if record["experiment"] != experiment:
                    raise UsageError(f"run {run_id} ({record['name']}) belongs to experiment "
                                     f"{record['experiment']!r}, not {experiment!r}; drop it or drop --experiment")
        return ids, notes
    records = [store.run(i) for i in select_runs(store, experiment=experiment)]
    notes += [f"run {r['id']} ({r['name']}) is {r['status']}: left out" for r in records if r["status"] != "FINISHED"]
    ids = [r["id"] for r in records if r["status"] == "FINISHED"]
    if not ids:
        raise UsageError(f"experiment {experiment!r} has no FINISHED run; train one first (`peecctl train ... "
                         f"--experiment {experiment}`) or name runs")
    return ids, notes


# -- evaluation set ids ------------------------------------------------------------------------


def panel_set_id(owner: StoredRun, episodes: int, eval_seed: int, checkpoint: str, *, opponent: str,
                 opponent_role: str) -> EvalSetId:
    """``panel-n500-s20240601+evader=flee`` (a learned pursuer's cell, under its run) or
    ``panel-...+pursuer=scripted-k40`` (a learned evader's cell), ``+checkpoint=N`` unless latest."""
    ident = evaluation_set_id(episodes, eval_seed, owner.config, owner.config, kind="panel")
    ident = ident.with_(**{opponent_role: opponent})
    return ident if checkpoint == "latest" else ident.with_(checkpoint=owner.checkpoint)


def cell_set_id(pursuer: Entrant, evader: Entrant, episodes: int, eval_seed: int, checkpoint: str) -> tuple[str, str] | None:
    """(owner run id, evaluation set id) of a cell, or None for reference against reference."""
    if pursuer.learned and evader.learned:
        if pursuer.key == evader.key:
            return pursuer.key, str(diagonal_set_id(pursuer.run, episodes, eval_seed, checkpoint))
        return pursuer.key, str(crossplay_set_id(pursuer.run, evader.run, episodes, eval_seed, checkpoint))
    if pursuer.learned:
        return pursuer.key, str(panel_set_id(pursuer.run, episodes, eval_seed, checkpoint, opponent=evader.key,
                                             opponent_role=EVADER))
    if evader.learned:
        return evader.key, str(panel_set_id(evader.run, episodes, eval_seed, checkpoint, opponent=pursuer.key,
                                            opponent_role=PURSUER))
    return None


# -- playing -----------------------------------------------------------------------------------


@torch.no_grad()
def play_with_reference(config: PEECConfig, policy_state: dict | None, pursuer: str | None, evader: str | None, *,
                        seeds: np.ndarray, device="cpu") -> pd.DataFrame:
    """One cell with at least one reference player: ``pursuer`` / ``evader`` name a reference
    player, or are None for the learned player of the run whose ``config`` and ``policy_state``
    are given. The game, the rewards and the acting precision are ``config``'s."""
    learned = load_players(config, policy_state, device) if policy_state is not None else {}
    pursuer_player = reference_player(pursuer, config.game) if pursuer is not None else learned[PURSUER]
    if evader is not None:
        evader_player = reference_player(evader, config.game)
    else:
        evader_player = learned[EVADER]
    return play_held_out(config, seeds, pursuer_player, evader_player, device)


class ReferenceCells:
    """Reference-against-reference records, played once per game, rewards, pair and seeds: they
    depend on nothing else (no network), so panels of many runs share them."""

    def __init__(self) -> None:
        self._records: dict[tuple, pd.DataFrame] = {}

    def records(self, config: PEECConfig, pursuer: str, evader: str, seeds: np.ndarray,
                device: str = "cpu") -> pd.DataFrame:
        key = (repr(config.game), repr(config.rewards), pursuer, evader, np.asarray(seeds).tobytes())
        if key not in self._records:
            self._records[key] = play_with_reference(config, None, pursuer, evader, seeds=seeds, device=device)
        return self._records[key]


@dataclass
class Cell:
    """One (pursuer, evader) pair: its records, and where they are stored."""

    row: int
    column: int
    owner: str | None     # the run the records are stored under; None: reference against reference
    eval_set: str | None
    records: pd.DataFrame
    evaluated: bool       # played by this call (else read from the store)


@dataclass
class Panel:
    """Every cell's records on one set of held-out seeds."""

    pursuers: list[Entrant]
    evaders: list[Entrant]
    episodes: int
    eval_seed: int
    checkpoint: str
    seeds: np.ndarray
    cells: list[Cell]
    notes: list[str] = field(default_factory=list)

    def cell(self, row: int, column: int) -> Cell:
        return next(c for c in self.cells if c.row == row and c.column == column)

    def release_records(self) -> None:
        """Let go of every cell's records, keeping which cells there are and where they are stored: for
        a caller that holds many analysed panels (a reproduction's 90 runs, about 10,000 episodes each
        with their per-step series, took 22 GB)."""
        for cell in self.cells:
            cell.records = cell.records.iloc[:0].copy()  # a copy: a slice would keep the rows alive


def collect_panel(store, runs: Sequence[StoredRun], *, ks: Sequence[int] = REFERENCE_KS, episodes: int,
                  eval_seed: int, checkpoint: str = "latest", force: bool = False, device: str = "cpu",
                  prepare: Callable[[PEECConfig], None] | None = None,
                  announce: Callable[[str], None] | None = None,
                  only: Callable[[Entrant, Entrant], bool] | None = None,
                  references: ReferenceCells | None = None) -> Panel:
    """Every cell's records (``only(pursuer, evader)``: the cells it accepts): read from the store when
    stored (unless ``force``), else played and stored under the learned player's run; reference
    against reference from ``references`` (played there once). The run's own pair is played by
    :func:`peecctl.core.experiments.evaluation.evaluate`, exactly as ``peecctl eval``; two runs' players by
    cross-play's :func:`play_pair`; a reference player's cell by :func:`play_with_reference`."""
    if episodes < 1:
        raise UsageError("--episodes must be at least 1")
    if eval_seed < 0:
        raise UsageError("--eval-seed must be >= 0")
    if not runs:
        raise UsageError("the panel needs at least one run with a learned player")
    pursuers, evaders = panel_entrants(runs, ks)
    seeds = evaluation_seeds(eval_seed, episodes)
    cache = RecordCache(store, force=force, prepare=prepare, announce=announce)
    references = references if references is not None else ReferenceCells()

    def play(pursuer: Entrant, evader: Entrant, owner_run: StoredRun) -> pd.DataFrame:
        if pursuer.learned and evader.learned and pursuer.key == evader.key:
            return evaluate(owner_run.config, cache.policy(owner_run), episodes=episodes, eval_seed=eval_seed,
                            device=device)[1]
        if pursuer.learned and evader.learned:
            return play_pair(pursuer.run.config, cache.policy(pursuer.run), evader.run.config,
                             cache.policy(evader.run), episodes=episodes, eval_seed=eval_seed, device=device)
        return play_with_reference(owner_run.config, cache.policy(owner_run),
                                   None if pursuer.learned else pursuer.key,
                                   None if evader.learned else evader.key, seeds=seeds, device=device)

    cells: list[Cell] = []
    for i, pursuer in enumerate(pursuers):
        for j, evader in enumerate(evaders):
            if only is not None and not only(pursuer, evader):
                continue
            where = cell_set_id(pursuer, evader, episodes, eval_seed, checkpoint)
            if where is None:  # reference against reference: no network, not stored
                records = references.records(runs[0].config, pursuer.key, evader.key, seeds, device)
                cells.append(Cell(i, j, None, None, records, True))
                continue
            owner, eval_set = where
            owner_run = pursuer.run if pursuer.learned else evader.run
            records, evaluated = cache.records(
                owner, eval_set, lambda p=pursuer, e=evader, o=owner_run: play(p, e, o), config=owner_run.config,
                what=f"playing pursuer {pursuer.label} vs evader {evader.label}")
            cells.append(Cell(i, j, owner, eval_set, records, evaluated))
    for cell in cells:
        if cell.owner is not None:
            check_seeds(cell.records, seeds, cell.eval_set, cell.owner)
    return Panel(pursuers, evaders, episodes, eval_seed, checkpoint, seeds, cells)


# -- analysis ----------------------------------------------------------------------------------


@dataclass
class Verdict:
    """Where a learned player stands among the reference players of its role."""

    role: str
    label: str
    run: str
    opponent: str                 # the opponent label the comparisons are against ("all" when pooled)
    beats: dict | None            # the strongest reference it beats: a comparison row
    not_beaten: dict | None       # the first (weakest) reference it does not beat: a comparison row
    references: list[str]         # the reference players compared, weakest first

    def sentence(self) -> str:
        who = f"the learned {self.role} of {self.label} (run {self.run})"
        against = "pooled over the panel's " + ("evaders" if self.role == PURSUER else "legal pursuers")
        what = "P_win" if self.role == PURSUER else "P_win conceded"
        if self.beats is None and self.not_beaten is None:
            return f"{who}: no reference player to compare with."

        def part(row: dict) -> str:
            return (f"{row['reference']} ({what} {format_value(row['mean_player'])} vs "
                    f"{format_value(row['mean_reference'])}, FDR p {format_p(row['p_fdr'])})")

        if self.not_beaten is None:
            return f"{who} beats every reference {self.role}, the strongest {part(self.beats)}; {against}."
        if self.beats is None:
            return f"{who} beats no reference {self.role}: not even {part(self.not_beaten)}; {against}."
        return f"{who} beats {part(self.beats)}, not {part(self.not_beaten)}; {against}."


@dataclass
class PanelResult:
    """The matrices (rows: pursuers, columns: evaders), the tests and the verdicts."""

    panel: Panel
    metrics: dict[str, list[list[MetricValue]]]   # metric -> [row][column]
    comparisons: pd.DataFrame                     # every test, BH-FDR over the panel
    verdicts: list[Verdict]                       # pooled, one per learned player
    by_opponent: list[Verdict]                    # one per learned player and opponent

    def matrix(self, metric: str, what: str = "value") -> np.ndarray:
        return np.array([[getattr(mv, what) for mv in row] for row in self.metrics[metric]], dtype=float)


COMPARISON_COLUMNS = ("role", "player", "run", "reference", "opponent", "n_player", "n_reference",
                      "mean_player", "mean_reference", "better", "U", "p_raw", "p_fdr", "beats")


def _compare(role: str, player: Entrant, reference: Entrant, opponent: str, x: np.ndarray, y: np.ndarray) -> dict:
    """One test of a learned player's win indicators ``x`` against a reference player's ``y``.
    A pursuer is better with more wins, an evader with fewer conceded."""
    test = mann_whitney(x, y)
    mean_x, mean_y = float(np.mean(x)), float(np.mean(y))
    better = mean_x > mean_y if role == PURSUER else mean_x < mean_y
    return {"role": role, "player": player.label, "run": player.key, "reference": reference.label,
            "opponent": opponent, "n_player": len(x), "n_reference": len(y), "mean_player": mean_x,
            "mean_reference": mean_y, "better": bool(better), "U": test.u, "p_raw": test.p}


def _verdict(role: str, player: Entrant, opponent: str, rows: list[dict]) -> Verdict:
    """The strongest reference beaten and the first not beaten, references ordered weakest first
    (a pursuer's by the P_win it scores, an evader's by the P_win it concedes, descending)."""
    order = sorted(rows, key=lambda r: r["mean_reference"] if role == PURSUER else -r["mean_reference"])
    beaten = [r for r in order if r["beats"]]
    missed = [r for r in order if not r["beats"]]
    return Verdict(role, player.label, player.key, opponent, beaten[-1] if beaten else None,
                   missed[0] if missed else None, [r["reference"] for r in order])


def analyze_panel(panel: Panel, alpha: float = ALPHA) -> PanelResult:
    """Per cell the panel's metrics (95% half-widths); per learned player its tests against the
    reference players of its role (per opponent and pooled), BH-FDR over all of them, and its verdicts."""
    width = (panel.pursuers[0].run or panel.evaders[0].run).config.game.width
    rows_n, cols_n = len(panel.pursuers), len(panel.evaders)
    metrics = {m: [[None] * cols_n for _ in range(rows_n)] for m in PANEL_METRICS}
    wins = [[None] * cols_n for _ in range(rows_n)]
    for cell in panel.cells:
        computed = compute_metrics(cell.records, width=width)
        for m in PANEL_METRICS:
            metrics[m][cell.row][cell.column] = computed[m]
        wins[cell.row][cell.column] = episode_values(cell.records, width)["P_win"].to_numpy(dtype=float)

    tests: list[dict] = []
    groups: list[tuple[str, Entrant, str, list[int]]] = []  # (role, player, opponent, indices into tests)
    ref_pursuers = [i for i, p in enumerate(panel.pursuers) if not p.learned and p.legal]
    ref_evaders = [j for j, e in enumerate(panel.evaders) if not e.learned]
    legal_pursuers = [i for i, p in enumerate(panel.pursuers) if p.legal]
    for i, player in enumerate(panel.pursuers):
        if not player.learned:
            continue
        for j, opponent in [*enumerate(panel.evaders), (None, None)]:
            columns = range(cols_n) if j is None else [j]
            name = "all" if j is None else opponent.label
            start = len(tests)
            for r in ref_pursuers:
                x = np.concatenate([wins[i][c] for c in columns])
                y = np.concatenate([wins[r][c] for c in columns])
                tests.append(_compare(PURSUER, player, panel.pursuers[r], name, x, y))
            groups.append((PURSUER, player, name, list(range(start, len(tests)))))
    for j, player in enumerate(panel.evaders):
        if not player.learned:
            continue
        for i, opponent in [*((i, panel.pursuers[i]) for i in legal_pursuers), (None, None)]:
            pursuers = legal_pursuers if i is None else [i]
            name = "all" if i is None else opponent.label
            start = len(tests)
            for r in ref_evaders:
                x = np.concatenate([wins[p][j] for p in pursuers])
                y = np.concatenate([wins[p][r] for p in pursuers])
                tests.append(_compare(EVADER, player, panel.evaders[r], name, x, y))
            groups.append((EVADER, player, name, list(range(start, len(tests)))))
    comparisons = pd.DataFrame(tests, columns=[c for c in COMPARISON_COLUMNS if c not in ("p_fdr", "beats")])
    comparisons["p_fdr"] = fdr_bh(comparisons["p_raw"]) if len(comparisons) else []
    comparisons["beats"] = (comparisons["p_fdr"] < alpha) & comparisons["better"]
    comparisons = comparisons[list(COMPARISON_COLUMNS)]
    records = comparisons.to_dict("records")
    verdicts, by_opponent = [], []
    for role, player, name, index in groups:
        verdict = _verdict(role, player, name, [records[k] for k in index])
        (verdicts if name == "all" else by_opponent).append(verdict)
    return PanelResult(panel, metrics, comparisons, verdicts, by_opponent)


# -- figure, markdown, JSON --------------------------------------------------------------------


