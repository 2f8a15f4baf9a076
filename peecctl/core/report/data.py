"""The report's shared data: its rows (:class:`Model`), its claims (:class:`Sentence`) and the :class:`Report`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import pandas as pd

from peecctl.core.analysis.metrics import MetricValue
from peecctl.core.analysis.stats import ALPHA

if TYPE_CHECKING:
    from peecctl.core.report.ablation import AblationSummary
    from peecctl.core.report.dynamics import Dynamics
    from peecctl.core.report.exploitability import Exploitability
    from peecctl.core.report.panel import ReferencePanels
    from peecctl.core.report.pool import CommonPool
    from peecctl.core.report.seeds import SeedSummary


@dataclass(frozen=True)
class Model:
    """One row of the report: a run, its label and the evaluation set its numbers come from."""

    run_id: str
    label: str
    method: str
    name: str
    experiment: str
    status: str
    eval_set: str
    episodes: int
    width: float  # W (m), from the run's config (the unit of D_comm)
    height: float  # H (m)
    reference: bool = False


@dataclass(frozen=True)
class Sentence:
    """One generated claim: which model and metric it is about, its text, whether it is significant."""

    model: str | None  # None for a sentence about all models (the ranking)
    metric: str
    text: str
    significant: bool | None  # None when no test stands behind it


@dataclass
class Report:
    """Everything a report shows, computed from the store; :func:`write_report` renders it.

    Attributes:
        models: the rows, in selection order (one per run).
        reference: the model every other one is compared with.
        metrics: label -> :func:`compute_metrics` of its episodes (the Table 1 cells).
        comparison: :func:`compare_models` of the reference against the others, one FDR family.
        sentences: one per claim (see :func:`summary_sentences`).
        curves: validation curves, columns model, run_id, metric, episode, value.
        episodes: label -> the episode records each row was computed from.
        eval_set: the evaluation set every model used, or None when they differ.
        notes: caveats a reader must see (different evaluation sets, missing curves, ...).
        source: where the runs came from (the store, shown in the header).
        title: the report's heading.
        alpha: FDR level of the significance marks.
        panels: each run's stored reference panel (``peecctl panel``), or the runs without one.
        exploitability: each run's stored best responses (``peecctl exploit``), or the runs without.
        pool: each pursuer against the common pool of evaders (stored ``peecctl panel`` cells).
    """

    models: list[Model]
    reference: Model
    metrics: dict[str, dict[str, MetricValue]]
    comparison: pd.DataFrame
    sentences: list[Sentence]
    curves: pd.DataFrame
    episodes: dict[str, pd.DataFrame] = field(repr=False)
    eval_set: str | None
    notes: list[str]
    source: str = ""
    title: str = "PEEC report"
    alpha: float = ALPHA
    ablation: AblationSummary | None = None
    dynamics: Dynamics | None = None
    seeds: SeedSummary | None = None
    panels: ReferencePanels | None = None
    exploitability: Exploitability | None = None
    pool: CommonPool | None = None
