"""The cross-play page: heat maps, markdown and JSON of a :class:`CrossplayResult` (``peecctl crossplay --out``)."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from peecctl.core.analysis.metrics import format_metric, format_value
from peecctl.core.experiments.crossplay import CROSSPLAY_METRICS, CrossplayResult
from peecctl.core.report.cells import plain, table_row
from peecctl.core.report.output import save_figure, write_page

#: The heat-map figure written beside the markdown.
HEATMAP_FIGURE = "crossplay.png"


def plot_crossplay(result: CrossplayResult, path: str | os.PathLike) -> Path:
    """Heat maps of P_win, P_shot and P_timeout (rows: pursuers, columns: evaders), each cell
    annotated with its value, the diagonal (co-trained pairs) outlined."""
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
    return save_figure(fig, path)


def _ci_text(value: float, ci: float) -> str:
    return f"{format_value(value)} ± {format_value(ci)}" if math.isfinite(ci) else format_value(value)


def matrix_lines(result: CrossplayResult, metric: str) -> list[str]:
    labels = result.labels
    lines = [table_row(["pursuer \\ evader", *labels]), table_row(["---"] * (len(labels) + 1))]
    for i, label in enumerate(labels):
        cells = []
        for j in range(len(labels)):
            text = format_metric(result.metrics[metric][i][j])
            cells.append(f"**{text}**" if i == j else text)
        lines.append(table_row([label, *cells]))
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
              "## Runs", "", table_row(["label", "run", "name", "method", "checkpoint (episodes)"]), table_row(["---"] * 5)]
    lines += [table_row([r.label, f"`{r.run_id}`", r.name, r.method, str(r.checkpoint)]) for r in played.runs]
    for metric in CROSSPLAY_METRICS:
        lines += ["", f"## {metric}", "", *matrix_lines(result, metric)]
    if "heatmap" in figures:
        lines += ["", f"![cross-play heat maps]({figures['heatmap']})"]
    lines += ["", "## Pursuers: own evader vs foreign evaders", "",
              table_row(["pursuer", "P_win vs own evader", "mean vs foreign evaders", "own - foreign",
                    "mean vs all evaders", "rank (all)", "rank (own)"]), table_row(["---"] * 7)]
    for row in result.summary.to_dict("records"):
        lines.append(table_row([row["pursuer"], _ci_text(row["own"], row["own_ci95"]),
                           _ci_text(row["foreign_mean"], row["foreign_ci95"]), format_value(row["own_minus_foreign"]),
                           _ci_text(row["all_mean"], row["all_ci95"]), str(row["rank_all"]), str(row["rank_own"])]))
    lines += ["", "## Evaders: how often the foreign pursuers beat them", "",
              table_row(["evader", "P_win of its own pursuer", "mean P_win of foreign pursuers", "rank (hardest first)"]),
              table_row(["---"] * 4)]
    for row in result.evaders.to_dict("records"):
        lines.append(table_row([row["evader"], format_value(row["own_pursuer"]),
                           _ci_text(row["foreign_pursuers"], row["foreign_ci95"]), str(row["rank_hardest"])]))
    lines += ["", "## Summary", "", *(f"- {s}" for s in summary_sentences(result))]
    lines += ["", "Means over evaders average each episode's win indicator over the evaders first (every pair "
              "plays the same seeds), so their intervals are paired across episodes.", "",
              "## Stored records", "", table_row(["pursuer run", "evader run", "evaluation set", "this call"]),
              table_row(["---"] * 4)]
    for pair in played.pairs:
        lines.append(table_row([f"`{played.runs[pair.row].run_id}`", f"`{played.runs[pair.column].run_id}`",
                           f"`{pair.eval_set}`", "played" if pair.evaluated else "reused"]))
    return "\n".join(lines) + "\n"


def write_crossplay_report(result: CrossplayResult, out_path: str | os.PathLike,
                           source: str | None = None) -> list[Path]:
    """The markdown and its heat-map PNG (in ``<stem>_files/``); returns [markdown, figure]."""
    return write_page(out_path, lambda folder: {"heatmap": plot_crossplay(result, folder / HEATMAP_FIGURE)},
                      lambda links: crossplay_markdown(result, links, source))


def crossplay_json(result: CrossplayResult, files: Sequence[Path] = ()) -> dict:
    """Every number as JSON-ready data: runs, seeds, the three matrices (value, ci95, n; [row][column]),
    the pairs with their evaluation sets, the pursuer and evader summaries and the rank orders."""
    played = result.played
    k = len(played.runs)
    matrices = {m: {what: [[plain(getattr(result.metrics[m][i][j], what)) for j in range(k)] for i in range(k)]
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
        "summary": [{k_: plain(v) for k_, v in row.items()} for row in result.summary.to_dict("records")],
        "evader_summary": [{k_: plain(v) for k_, v in row.items()} for row in result.evaders.to_dict("records")],
        "order_all": result.order_all,
        "order_own": result.order_own,
        "same_order": result.order_all == result.order_own,
        "kendall_tau": plain(result.kendall_tau),
        "notes": list(played.notes),
        "files": [str(f) for f in files],
    }
