"""The panel page: heat maps, markdown and JSON of a :class:`PanelResult` (``peecctl panel --out``)."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from matplotlib.figure import Figure

from peecctl.core.analysis.metrics import format_metric, format_value
from peecctl.core.analysis.stats import format_p
from peecctl.core.experiments.panel import (
    ALPHA,
    EVADER,
    MATRIX_METRICS,
    PANEL_METRICS,
    PURSUER,
    Entrant,
    PanelResult,
    Verdict,
)
from peecctl.core.report.cells import plain, table_row
from peecctl.core.report.output import save_figure, write_page

HEATMAP_FIGURE = "panel.png"


#: The heat-map figure written beside the markdown.


def plot_panel(result: PanelResult, path: str | os.PathLike) -> Path:
    """Heat maps of P_win and P_shot (rows: pursuers, columns: evaders), each cell annotated."""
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
    return save_figure(fig, path)


def matrix_lines(result: PanelResult, metric: str) -> list[str]:
    panel = result.panel
    lines = [table_row(["pursuer \\ evader", *(e.label for e in panel.evaders)]), table_row(["---"] * (len(panel.evaders) + 1))]
    for i, pursuer in enumerate(panel.pursuers):
        cells = []
        for j, evader in enumerate(panel.evaders):
            text = format_metric(result.metrics[metric][i][j])
            cells.append(f"**{text}**" if pursuer.learned or evader.learned else text)
        lines.append(table_row([pursuer.label, *cells]))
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
    lines = [table_row([f"learned {role}", "against", f"strongest reference beaten ({what}, FDR p)", "first not beaten"]),
             table_row(["---"] * 4)]
    lines += [table_row([v.label, v.opponent, _short(v.beats), _short(v.not_beaten)]) for v in verdicts]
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
              "## Runs", "", table_row(["label", "run", "name", "method", "checkpoint (episodes)"]), table_row(["---"] * 5)]
    runs = [p.run for p in panel.pursuers if p.learned]
    lines += [table_row([r.label, f"`{r.run_id}`", r.name, r.method, str(r.checkpoint)]) for r in runs]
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
    lines += ["", "## Stored records", "", table_row(["pursuer", "evader", "run", "evaluation set", "this call"]),
              table_row(["---"] * 5)]
    for cell in panel.cells:
        if cell.owner is None:
            continue
        lines.append(table_row([panel.pursuers[cell.row].label, panel.evaders[cell.column].label, f"`{cell.owner}`",
                           f"`{cell.eval_set}`", "played" if cell.evaluated else "reused"]))
    lines += ["", "Reference against reference is played on every call (no network, well under a second) and not "
              "stored."]
    return "\n".join(lines) + "\n"


def write_panel_report(result: PanelResult, out_path: str | os.PathLike, source: str | None = None) -> list[Path]:
    """The markdown and its heat-map PNG (in ``<stem>_files/``); returns [markdown, figure]."""
    return write_page(out_path, lambda folder: {"heatmap": plot_panel(result, folder / HEATMAP_FIGURE)},
                      lambda links: panel_markdown(result, links, source))


def _entrant_json(entrant: Entrant) -> dict:
    out = {"label": entrant.label, "role": entrant.role, "learned": entrant.learned, "legal": entrant.legal}
    if entrant.learned:
        run = entrant.run
        out.update(run=run.run_id, name=run.name, method=run.method, checkpoint=run.checkpoint)
    else:
        out["reference"] = entrant.reference
    return out


def _verdict_json(verdict: Verdict) -> dict:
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
        "matrices": {m: {what: [[plain(getattr(result.metrics[m][i][j], what)) for j in range(cols)]
                                for i in range(rows)] for what in ("value", "ci95", "n")} for m in PANEL_METRICS},
        "comparisons": [{k: plain(v) for k, v in row.items()} for row in result.comparisons.to_dict("records")],
        "verdicts": [_verdict_json(v) for v in result.verdicts],
        "verdicts_by_opponent": [_verdict_json(v) for v in result.by_opponent],
        "notes": list(panel.notes),
        "files": [str(f) for f in files],
    }
