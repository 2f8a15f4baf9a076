"""The report's numbers as plain JSON-ready data, one part per section."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from peecctl.core.report.ablation import ablation_json
from peecctl.core.report.cells import plain
from peecctl.core.report.data import Report
from peecctl.core.report.dynamics import dynamics_json
from peecctl.core.report.exploitability import exploitability_json
from peecctl.core.report.figures import (
    ABLATION_FIGURE,
    CURVES_FIGURE,
    REWARDS_FIGURE,
    TRAJECTORIES_FIGURE,
)
from peecctl.core.report.panel import panels_json
from peecctl.core.report.pool import pool_json
from peecctl.core.report.seeds import seeds_json

#: The parts after Table 1's keys, in order: (key, builder); a builder returns None when the
#: report has no such part, and the key is left out. A new part of the report is one more entry
#: here (and its section in ``markdown.SECTIONS``).
JSON_PARTS: tuple[tuple[str, Callable[[Report], Any]], ...] = (
    ("ablation", ablation_json),
    ("dynamics", dynamics_json),
    ("seeds", seeds_json),
    ("panel", panels_json),
    ("pool", pool_json),
    ("exploitability", exploitability_json),
)


def report_json(report: Report, files: Sequence[str | os.PathLike] | None = None) -> dict:
    """The report's numbers as plain JSON-ready data (NaN as None).

    Keys: title, reference (label), reference_run, eval_set (common set or None), alpha,
    fdr_tests (size of the FDR family), models (each with run, eval set, episodes and
    ``metrics``: name -> value, n, std, ci95, defined, reason), comparisons (the
    ``compare_models`` rows), sentences, notes; then one key per part of :data:`JSON_PARTS` the
    report has (ablation, dynamics, seeds); and with ``files`` (what :func:`write_report`
    returned) markdown and figures (name -> path or None).
    """
    models = []
    for m in report.models:
        models.append({
            "label": m.label, "run_id": m.run_id, "name": m.name, "method": m.method, "experiment": m.experiment,
            "status": m.status, "eval_set": m.eval_set, "episodes": m.episodes, "reference": m.reference,
            "width": m.width, "height": m.height,
            "metrics": {name: mv.as_dict() for name, mv in report.metrics[m.label].items()},
        })
    data = {
        "title": report.title,
        "reference": report.reference.label,
        "reference_run": report.reference.run_id,
        "eval_set": report.eval_set,
        "alpha": report.alpha,
        "fdr_tests": int(report.comparison["tested"].sum()) if len(report.comparison) else 0,
        "models": models,
        "comparisons": report.comparison.to_dict("records"),
        "sentences": [s.__dict__ for s in report.sentences],
        "notes": list(report.notes),
    }
    for key, part in JSON_PARTS:
        value = part(report)
        if value is not None:
            data[key] = value
    if files is not None:
        paths = [Path(f) for f in files]
        data["markdown"] = str(paths[0]) if paths else None
        by_name = {p.name: str(p) for p in paths[1:]}
        data["figures"] = {"validation_curves": by_name.get(CURVES_FIGURE),
                           "trajectories": by_name.get(TRAJECTORIES_FIGURE)}
        if report.ablation is not None:
            data["figures"]["ablation_biac"] = by_name.get(ABLATION_FIGURE)
        if report.dynamics is not None and len(report.dynamics.rewards):
            data["figures"]["cumulative_rewards"] = by_name.get(REWARDS_FIGURE)
    return plain(data)
