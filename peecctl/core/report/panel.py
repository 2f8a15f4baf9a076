"""The report's "Against reference players" part: each run's stored panel cells (``peecctl panel``).

For every reported run whose held-out set has panel cells beside it (its learned pursuer
against reference evaders, reference pursuers against its learned evader; the sets
``panel-...`` that ``peecctl panel`` stores), the run's own panel is rebuilt from the store: its
co-trained pair is the report's row, the reference-against-reference cells are played again
(scripted players only, no network, under a second) on the same held-out seeds, and
:func:`peecctl.core.experiments.panel.analyze_panel` gives the verdicts, one FDR family per run. Runs
without panel cells are listed with the command that makes them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from peecctl.core.analysis.metrics import format_value
from peecctl.core.experiments.evalsets import EvalSetId
from peecctl.core.experiments.evaluation import evaluation_seeds
from peecctl.core.experiments.panel import (
    EVADER,
    PURSUER,
    Cell,
    Entrant,
    Panel,
    PanelResult,
    analyze_panel,
    play_with_reference,
)
from peecctl.core.experiments.runs import StoredRun, run_config
from peecctl.core.report.cells import table_row
from peecctl.core.report.data import Model, Report
from peecctl.core.report.panel_page import panel_json
from peecctl.core.simulation.reference import (
    REFERENCE_EVADERS,
    reference_label,
    reference_pursuer_names,
    scripted_k,
)


@dataclass
class ReferencePanels:
    """The panels of the reported runs that have them, and the runs that have none."""

    results: dict[str, PanelResult] = field(default_factory=dict)  # model label -> its panel
    missing: list[str] = field(default_factory=list)                # model labels without panel cells
    hint: str = ""                                                  # the command that makes them


def latest_held_out(model: Model) -> EvalSetId | None:
    """The report row's evaluation set when it is a held-out set of the run's latest checkpoint (the stored
    panel and cross-play cells are named after it), else None."""
    held_out = EvalSetId.read(model.eval_set)
    if held_out is None or held_out.kind != "heldout" or held_out.checkpoint is not None:
        return None
    return held_out


def _panel_of(store, model: Model) -> PanelResult | None:
    held_out = latest_held_out(model)
    if held_out is None:
        return None
    base = held_out.with_(kind="panel")
    stored = set(store.eval_sets(model.run_id)["eval_set"])

    def cell_set(role: str, name: str) -> str:
        return str(base.with_(**{role: name}))

    cells_of_base = [EvalSetId.read(s) for s in stored]
    ks = sorted(scripted_k(c.pursuer) for c in cells_of_base
                if c is not None and c.pursuer is not None and c.with_(pursuer=None) == base
                and scripted_k(c.pursuer) is not None)
    found = {PURSUER: [n for n in reference_pursuer_names(ks) if cell_set(PURSUER, n) in stored],
             EVADER: [n for n in REFERENCE_EVADERS if cell_set(EVADER, n) in stored]}
    if not found[PURSUER] or not found[EVADER]:
        return None
    record = store.run(model.run_id)
    config = run_config(record)
    run = StoredRun(model.run_id, model.label, model.name, model.method, config, -1)
    pursuers = [Entrant(PURSUER, model.label, run=run)] + [Entrant(PURSUER, reference_label(n), reference=n)
                                                           for n in found[PURSUER]]
    evaders = [Entrant(EVADER, model.label, run=run)] + [Entrant(EVADER, reference_label(n), reference=n)
                                                         for n in found[EVADER]]
    episodes, eval_seed = held_out.episodes, held_out.eval_seed
    seeds = evaluation_seeds(eval_seed, episodes)
    cells = []
    for i, pursuer in enumerate(pursuers):
        for j, evader in enumerate(evaders):
            if pursuer.learned and evader.learned:
                owner, eval_set = model.run_id, model.eval_set
            elif pursuer.learned or evader.learned:
                owner = model.run_id
                eval_set = cell_set(EVADER, evader.key) if pursuer.learned else cell_set(PURSUER, pursuer.key)
            else:
                records = play_with_reference(config, None, pursuer.key, evader.key, seeds=seeds)
                cells.append(Cell(i, j, None, None, records, True))
                continue
            cells.append(Cell(i, j, owner, eval_set, store.episodes(owner, eval_set=eval_set), False))
    return analyze_panel(Panel(pursuers, evaders, episodes, eval_seed, "latest", seeds, cells))


def reference_panels(store, models: Sequence[Model]) -> ReferencePanels:
    """Every reported run's panel (see the module docstring); runs without panel cells listed."""
    out = ReferencePanels()
    for model in models:
        result = _panel_of(store, model)
        if result is None:
            out.missing.append(model.label)
        else:
            out.results[model.label] = result
    if out.missing:
        runs = " ".join(m.run_id for m in models if m.label in out.missing)
        out.hint = f"peecctl panel {runs}{store.db_hint}"
    return out


def _with_best(result: PanelResult, row: int, column: int, role: str) -> str:
    """A learned player's P_win in a cell, with the best reference of its role against the same opponent."""
    value = result.metrics["P_win"][row][column].value
    panel = result.panel
    if role == PURSUER:
        rivals = [(result.metrics["P_win"][i][column].value, p.label) for i, p in enumerate(panel.pursuers)
                  if not p.learned and p.legal]
        best = max(rivals)
    else:
        rivals = [(result.metrics["P_win"][row][j].value, e.label) for j, e in enumerate(panel.evaders) if not e.learned]
        best = min(rivals)
    return f"{format_value(value)} ({best[1]}: {format_value(best[0])})"


def panel_section(report: Report, figures: Mapping[str, str], skipped: Mapping[str, str]) -> list[str]:
    """Per run: its learned pursuer's P_win against each evader beside the best scripted pursuer's, its
    learned evader's concessions beside the best reference evader's, and the verdicts."""
    panels = report.panels
    if panels is None:
        return []
    out = ["", "## Against reference players", ""]
    if not panels.results:
        return out + ["_No reference panel is stored for these runs. A learned player is only as good as the "
                      f"best reference player it beats: measure them with `{panels.hint}`, then report again._"]
    out += ["Each learned player against the reference players of SPEC 4b (scripted pursuers k, the oracle, the flee "
            "and random-steering evaders) on the same held-out episodes, as `peecctl panel` stores them. In "
            "brackets: the best reference player of the same role against the same opponent.", ""]
    first = next(iter(panels.results.values()))
    evaders = [e.label if not e.learned else "own evader" for e in first.panel.evaders]
    out += ["Learned pursuers, P_win:", "", table_row(["model", *evaders]), "|" + "---|" * (len(evaders) + 1)]
    for label, result in panels.results.items():
        cells = [_with_best(result, 0, j, PURSUER) for j in range(len(result.panel.evaders))]
        out.append(table_row([label, *cells[: len(evaders)]]))
    pursuers = [p.label for p in first.panel.pursuers if not p.learned and p.legal]
    out += ["", "Learned evaders, P_win conceded:", "", table_row(["model", *pursuers]),
            "|" + "---|" * (len(pursuers) + 1)]
    for label, result in panels.results.items():
        rows = [i for i, p in enumerate(result.panel.pursuers) if not p.learned and p.legal]
        out.append(table_row([label, *(_with_best(result, i, 0, EVADER) for i in rows[: len(pursuers)])]))
    out += ["", "Verdicts (Mann-Whitney U on the per-episode outcomes, BH-FDR within each run's panel, "
            f"p < {report.alpha}):", ""]
    for result in panels.results.values():
        out += [f"- {v.sentence()}" for v in result.verdicts]
    if panels.missing:
        out += ["", f"No panel is stored for {', '.join(panels.missing)}: `{panels.hint}`."]
    return out


def panels_json(report: Report) -> dict | None:
    panels = report.panels
    if panels is None:
        return None
    return {"runs": {label: panel_json(result) for label, result in panels.results.items()},
            "missing": list(panels.missing), "hint": panels.hint or None}
