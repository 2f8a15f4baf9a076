"""The reference panel: every learned player of some runs against every reference player (SPEC 4b).

A learned player is only as good as the best reference player it beats. The panel plays, on
the same held-out episode seeds (:func:`peecctl.core.evaluation.evaluation_seeds`) with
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
    files = write_panel_report(result, "panel.md")
    data = panel_json(result, files)

Storage: a cell with a learned player is an evaluation set of that player's run, reused by a
later call (``force`` plays it again and replaces it). The run's own pursuer against its own
evader is the set ``peecctl eval`` writes (``heldout-n500-s20240601``); a learned pursuer
against another run's evader is cross-play's set (``crossplay-...+evader=RUN``); a learned
pursuer against a reference evader is ``panel-n500-s20240601+evader=flee`` under the
pursuer's run, a reference pursuer against a learned evader ``panel-...+pursuer=scripted-k40``
under the evader's run (each ``+checkpoint=N`` unless ``latest``). Reference against reference
needs no network and takes well under a second: it is played on every call, not stored.
"""

from __future__ import annotations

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

from peecctl.core.agents.reference import (
    ORACLE,
    REFERENCE_EVADERS,
    REFERENCE_KS,
    reference_label,
    reference_player,
    reference_pursuer_names,
)
from peecctl.core.config import PEECConfig
from peecctl.core.crossplay import CrossplayRun, crossplay_set_id, diagonal_set_id, play_pair
from peecctl.core.errors import UsageError
from peecctl.core.metrics import (
    MetricValue,
    compute_metrics,
    episode_values,
    format_metric,
    format_value,
)
from peecctl.core.stats import fdr_bh, format_p, mann_whitney

#: The metrics of every cell, in order (the two matrices of the report first).
PANEL_METRICS = ("P_win", "P_shot", "P_timeout", "C_ratio", "S_P")
#: The matrices the markdown and the heat map show.
MATRIX_METRICS = ("P_win", "P_shot")
#: The prefix of a cell with a reference player (a learned run's plain set is ``heldout-``).
PANEL_PREFIX = "panel-"
#: The heat-map figure written beside the markdown.
HEATMAP_FIGURE = "panel.png"
#: FDR level of "beats".
ALPHA = 0.05
PURSUER, EVADER = "pursuer", "evader"


# -- the players ---------------------------------------------------------------------------------


@dataclass
class Entrant:
    """One player of the panel: the learned player of a run, or a reference player."""

    role: str                          # "pursuer" or "evader"
    label: str
    run: CrossplayRun | None = None    # set for a learned player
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


def panel_entrants(runs: Sequence[CrossplayRun], ks: Sequence[int] = REFERENCE_KS) -> tuple[list[Entrant], list[Entrant]]:
    """(pursuers, evaders): the runs' learned players first, then the reference players."""
    pursuers = [Entrant(PURSUER, r.label, run=r) for r in runs]
    pursuers += [Entrant(PURSUER, reference_label(n), reference=n) for n in reference_pursuer_names(ks)]
    evaders = [Entrant(EVADER, r.label, run=r) for r in runs]
    evaders += [Entrant(EVADER, reference_label(n), reference=n) for n in REFERENCE_EVADERS]
    return pursuers, evaders


def select_panel_runs(store, *, experiment: str | None = None,
                      runs: Sequence[str] | None = None) -> tuple[list[str], list[str]]:
    """The runs whose learned players enter the panel, oldest first, and notes on runs left out.

    ``runs`` (ids, prefixes or names): those runs, whatever their status (a run needs a policy
    checkpoint, checked later); with ``experiment`` too, each must belong to it.
    ``experiment`` alone: its FINISHED runs.
    """
    from peecctl.core.report import select_runs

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


def panel_set_id(owner: CrossplayRun, episodes: int, eval_seed: int, checkpoint: str, *, opponent: str,
                 opponent_role: str) -> str:
    """``panel-n500-s20240601+evader=flee`` (a learned pursuer's cell, under its run) or
    ``panel-...+pursuer=scripted-k40`` (a learned evader's cell), ``+checkpoint=N`` unless latest."""
    from peecctl.core.evaluation import evaluation_set_id

    base = evaluation_set_id(episodes, eval_seed, owner.config, owner.config).replace("heldout-", PANEL_PREFIX, 1)
    ident = f"{base}+{opponent_role}={opponent}"
    return ident if checkpoint == "latest" else f"{ident}+checkpoint={owner.checkpoint}"


def cell_set_id(pursuer: Entrant, evader: Entrant, episodes: int, eval_seed: int, checkpoint: str) -> tuple[str, str] | None:
    """(owner run id, evaluation set id) of a cell, or None for reference against reference."""
    if pursuer.learned and evader.learned:
        if pursuer.key == evader.key:
            return pursuer.key, diagonal_set_id(pursuer.run, episodes, eval_seed, checkpoint)
        return pursuer.key, crossplay_set_id(pursuer.run, evader.run, episodes, eval_seed, checkpoint)
    if pursuer.learned:
        return pursuer.key, panel_set_id(pursuer.run, episodes, eval_seed, checkpoint, opponent=evader.key,
                                         opponent_role=EVADER)
    if evader.learned:
        return evader.key, panel_set_id(evader.run, episodes, eval_seed, checkpoint, opponent=pursuer.key,
                                        opponent_role=PURSUER)
    return None


# -- playing -----------------------------------------------------------------------------------


@torch.no_grad()
def play_with_reference(config: PEECConfig, policy_state: dict | None, pursuer: str | None, evader: str | None, *,
                        seeds: np.ndarray, device="cpu") -> pd.DataFrame:
    """One cell with at least one reference player: ``pursuer`` / ``evader`` name a reference
    player, or are None for the learned player of the run whose ``config`` and ``policy_state``
    are given. The game, the rewards and the acting precision are ``config``'s."""
    from peecctl.core.evaluation import load_players, play_held_out

    learned = load_players(config, policy_state, device) if policy_state is not None else {}
    pursuer_player = reference_player(pursuer, config.game) if pursuer is not None else learned[PURSUER]
    if evader is not None:
        evader_player = reference_player(evader, config.game)
    else:
        evader_player = learned[EVADER]
    return play_held_out(config, seeds, pursuer_player, evader_player, device)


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
        return self.cells[row * len(self.evaders) + column]


def collect_panel(store, runs: Sequence[CrossplayRun], *, ks: Sequence[int] = REFERENCE_KS, episodes: int,
                  eval_seed: int, checkpoint: str = "latest", force: bool = False, device: str = "cpu",
                  prepare: Callable[[PEECConfig], None] | None = None,
                  announce: Callable[[str], None] | None = None) -> Panel:
    """Every cell's records: read from the store when stored (unless ``force``), else played and
    stored under the learned player's run. The run's own pair is played by
    :func:`peecctl.core.evaluation.evaluate`, exactly as ``peecctl eval``; two runs' players by
    cross-play's :func:`play_pair`; a reference player's cell by :func:`play_with_reference`."""
    from peecctl.core.evaluation import evaluate, evaluation_seeds
    from peecctl.core.serialization import unpack
    from peecctl.core.store.checkpoints import load_checkpoint

    if episodes < 1:
        raise UsageError("--episodes must be at least 1")
    if eval_seed < 0:
        raise UsageError("--eval-seed must be >= 0")
    if not runs:
        raise UsageError("the panel needs at least one run with a learned player")
    pursuers, evaders = panel_entrants(runs, ks)
    seeds = evaluation_seeds(eval_seed, episodes)
    states: dict[str, dict] = {}
    stored: dict[str, set[str]] = {}

    def state(run: CrossplayRun) -> dict:
        if run.run_id not in states:
            states[run.run_id] = unpack(load_checkpoint(store, run.run_id, step=run.checkpoint))
        return states[run.run_id]

    def is_stored(owner: str, eval_set: str) -> bool:
        if owner not in stored:
            stored[owner] = set(store.eval_sets(owner)["eval_set"])
        return eval_set in stored[owner]

    cells: list[Cell] = []
    for i, pursuer in enumerate(pursuers):
        for j, evader in enumerate(evaders):
            where = cell_set_id(pursuer, evader, episodes, eval_seed, checkpoint)
            if where is None:  # reference against reference: no network, played every time
                config = runs[0].config
                records = play_with_reference(config, None, pursuer.key, evader.key, seeds=seeds, device=device)
                cells.append(Cell(i, j, None, None, records, True))
                continue
            owner, eval_set = where
            if not force and is_stored(owner, eval_set):
                cells.append(Cell(i, j, owner, eval_set, store.episodes(owner, eval_set=eval_set), False))
                continue
            owner_run = pursuer.run if pursuer.learned else evader.run
            if prepare is not None:
                prepare(owner_run.config)
            if announce is not None:
                announce(f"playing pursuer {pursuer.label} vs evader {evader.label} on {eval_set}")
            if pursuer.learned and evader.learned and pursuer.key == evader.key:
                _, records = evaluate(owner_run.config, state(owner_run), episodes=episodes, eval_seed=eval_seed,
                                      device=device)
            elif pursuer.learned and evader.learned:
                records = play_pair(pursuer.run.config, state(pursuer.run), evader.run.config, state(evader.run),
                                    episodes=episodes, eval_seed=eval_seed, device=device)
            else:
                records = play_with_reference(owner_run.config, state(owner_run),
                                              None if pursuer.learned else pursuer.key,
                                              None if evader.learned else evader.key, seeds=seeds, device=device)
            store.add_episodes(owner, eval_set, records)
            cells.append(Cell(i, j, owner, eval_set, records, True))
    for cell in cells:
        got = cell.records["seed"].to_numpy(dtype=np.int64)
        if len(got) != len(seeds) or not np.array_equal(got, seeds):
            raise UsageError(f"stored set {cell.eval_set!r} of run {cell.owner} does not hold the held-out seeds "
                             "it names: rerun with --force")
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


def plot_panel(result: PanelResult, path: str | os.PathLike) -> Path:
    """Heat maps of P_win and P_shot (rows: pursuers, columns: evaders), each cell annotated."""
    from matplotlib.figure import Figure

    from peecctl.core.report import _save

    panel = result.panel
    rows, cols = [p.label for p in panel.pursuers], [e.label for e in panel.evaders]
    height = max(2.8, 0.42 * len(rows) + 1.8)
    width = max(3.0, 0.75 * len(cols) + 2.4)
    fig = Figure(figsize=(2 * width + 1.0, height), layout="constrained")
    axes = fig.subplots(1, len(MATRIX_METRICS), squeeze=False)[0]
    image = None
    for ax, metric in zip(axes, MATRIX_METRICS, strict=True):
        values = result.matrix(metric)
        image = ax.imshow(values, vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
        for i in range(len(rows)):
            for j in range(len(cols)):
                v = values[i, j]
                learned = panel.pursuers[i].learned or panel.evaders[j].learned
                ax.text(j, i, format_value(v, 2), ha="center", va="center", fontsize=7,
                        color="black" if not math.isfinite(v) or v > 0.55 else "white",
                        fontweight="bold" if learned else "normal")
        ax.set_xticks(range(len(cols)), cols, rotation=35, ha="right", fontsize=8)
        ax.set_yticks(range(len(rows)), rows if ax is axes[0] else [""] * len(rows), fontsize=8)
        ax.set_xlabel("evader")
        if ax is axes[0]:
            ax.set_ylabel("pursuer")
        ax.set_title(metric)
    fig.colorbar(image, ax=list(axes), shrink=0.8, label="probability")
    fig.suptitle(f"learned and reference players on {panel.episodes} held-out episodes (bold: a learned player)")
    return _save(fig, Path(path))


def _escape(text: str) -> str:
    return text.replace("|", "\\|")


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(_escape(c) for c in cells) + " |"


def matrix_lines(result: PanelResult, metric: str) -> list[str]:
    panel = result.panel
    lines = [_row(["pursuer \\ evader", *(e.label for e in panel.evaders)]), _row(["---"] * (len(panel.evaders) + 1))]
    for i, pursuer in enumerate(panel.pursuers):
        cells = []
        for j, evader in enumerate(panel.evaders):
            text = format_metric(result.metrics[metric][i][j])
            cells.append(f"**{text}**" if pursuer.learned or evader.learned else text)
        lines.append(_row([pursuer.label, *cells]))
    return lines


def _short(row: dict | None) -> str:
    if row is None:
        return "—"
    return f"{row['reference']} ({format_value(row['mean_player'])} vs {format_value(row['mean_reference'])}, p {format_p(row['p_fdr'])})"


def by_opponent_lines(result: PanelResult, role: str) -> list[str]:
    """A table per role: one row per learned player and opponent, the strongest reference beaten
    and the first not beaten against that opponent alone."""
    verdicts = [v for v in result.by_opponent if v.role == role]
    if not verdicts:
        return []
    what = "P_win" if role == PURSUER else "P_win conceded"
    lines = [_row([f"learned {role}", "against", f"strongest reference beaten ({what}, FDR p)", "first not beaten"]),
             _row(["---"] * 4)]
    lines += [_row([v.label, v.opponent, _short(v.beats), _short(v.not_beaten)]) for v in verdicts]
    return lines


def panel_markdown(result: PanelResult, figures: Mapping[str, str], source: str | None = None) -> str:
    panel = result.panel
    lines = ["# Learned players against reference players", ""]
    if source:
        lines += [f"Store: `{source}`.", ""]
    ks = ", ".join(str(p.reference).removeprefix("scripted-k") for p in panel.pursuers if
                   p.reference and p.reference.startswith("scripted-k"))
    lines += [f"Every pursuer against every evader on the same {panel.episodes} held-out episodes (evaluation seed "
              f"{panel.eval_seed}), deterministic policies, checkpoint `{panel.checkpoint}`. Reference players (SPEC "
              f"4b): scripted pursuers that steer at the last observed evader position and query every k steps "
              f"(k = {ks}; 0: never), the oracle (steers at the true position, never shot; not a legal player, an "
              "upper reference), the flee and random-steering evaders. Bold cells hold a learned player; each "
              "cell is value ± 95% half-width.", "",
              "## Runs", "", _row(["label", "run", "name", "method", "checkpoint (episodes)"]), _row(["---"] * 5)]
    runs = [p.run for p in panel.pursuers if p.learned]
    lines += [_row([r.label, f"`{r.run_id}`", r.name, r.method, str(r.checkpoint)]) for r in runs]
    for metric in MATRIX_METRICS:
        lines += ["", f"## {metric}", "", *matrix_lines(result, metric)]
    if "heatmap" in figures:
        lines += ["", f"![panel heat maps]({figures['heatmap']})"]
    lines += ["", "## Verdicts", "", *(f"- {v.sentence()}" for v in result.verdicts), "",
              f"\"Beats\": better (more captures for a pursuer, fewer conceded for an evader) with a two-sided "
              f"Mann-Whitney U test on the per-episode outcomes, Benjamini-Hochberg FDR over all "
              f"{len(result.comparisons)} tests of this panel, p < {ALPHA}. References are ordered weakest first "
              "by the same numbers."]
    for role in (PURSUER, EVADER):
        table = by_opponent_lines(result, role)
        if table:
            lines += ["", f"### Learned {role}s, opponent by opponent", "", *table]
    lines += ["", "## Stored records", "", _row(["pursuer", "evader", "run", "evaluation set", "this call"]),
              _row(["---"] * 5)]
    for cell in panel.cells:
        if cell.owner is None:
            continue
        lines.append(_row([panel.pursuers[cell.row].label, panel.evaders[cell.column].label, f"`{cell.owner}`",
                           f"`{cell.eval_set}`", "played" if cell.evaluated else "reused"]))
    lines += ["", "Reference against reference is played on every call (no network, well under a second) and not "
              "stored."]
    return "\n".join(lines) + "\n"


def write_panel_report(result: PanelResult, out_path: str | os.PathLike, source: str | None = None) -> list[Path]:
    """The markdown and its heat-map PNG (in ``<stem>_files/``); returns [markdown, figure]."""
    from peecctl.core.report import check_output, figures_dir

    out = check_output(out_path)
    folder = figures_dir(out)
    try:
        folder.mkdir(exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create the figure folder {folder}: {exc.strerror or exc}") from None
    figure = plot_panel(result, folder / HEATMAP_FIGURE)
    text = panel_markdown(result, {"heatmap": quote(f"{folder.name}/{figure.name}")}, source)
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


def _entrant_json(entrant: Entrant) -> dict:
    out = {"label": entrant.label, "role": entrant.role, "learned": entrant.learned, "legal": entrant.legal}
    if entrant.learned:
        run = entrant.run
        out.update(run=run.run_id, name=run.name, method=run.method, checkpoint=run.checkpoint)
    else:
        out["reference"] = entrant.reference
    return out


def _verdict_json(verdict: Verdict) -> dict:
    plain = (lambda row: None if row is None else {k: _num(v) for k, v in row.items()})  # noqa: E731
    return {"role": verdict.role, "player": verdict.label, "run": verdict.run, "opponent": verdict.opponent,
            "beats": plain(verdict.beats), "not_beaten": plain(verdict.not_beaten),
            "references": verdict.references, "sentence": verdict.sentence()}


def panel_json(result: PanelResult, files: Sequence[Path] = ()) -> dict:
    """Every number as JSON-ready data: the players, seeds, every cell with all its metrics (value,
    n, std, ci95, defined, reason) and where it is stored, the matrices, the tests and the verdicts."""
    panel = result.panel
    rows, cols = len(panel.pursuers), len(panel.evaders)
    return {
        "episodes": panel.episodes,
        "eval_seed": panel.eval_seed,
        "checkpoint": panel.checkpoint,
        "seeds": [int(s) for s in panel.seeds],
        "pursuers": [_entrant_json(p) for p in panel.pursuers],
        "evaders": [_entrant_json(e) for e in panel.evaders],
        "cells": [{"pursuer": panel.pursuers[c.row].label, "evader": panel.evaders[c.column].label,
                   "row": c.row, "column": c.column, "run": c.owner, "eval_set": c.eval_set, "evaluated": c.evaluated,
                   **{m: result.metrics[m][c.row][c.column].as_dict() for m in PANEL_METRICS}} for c in panel.cells],
        "matrices": {m: {what: [[_num(getattr(result.metrics[m][i][j], what)) for j in range(cols)]
                                for i in range(rows)] for what in ("value", "ci95", "n")} for m in PANEL_METRICS},
        "comparisons": [{k: _num(v) for k, v in row.items()} for row in result.comparisons.to_dict("records")],
        "verdicts": [_verdict_json(v) for v in result.verdicts],
        "verdicts_by_opponent": [_verdict_json(v) for v in result.by_opponent],
        "notes": list(panel.notes),
        "files": [str(f) for f in files],
    }
