"""Reading a report's runs from the store and computing every part of it (:func:`build_report`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

from peecctl.core.analysis.metrics import compute_metrics
from peecctl.core.analysis.stats import ALPHA, N_BOOT, compare_models
from peecctl.core.experiments.ablation import detect_ablation
from peecctl.core.experiments.runs import (
    ablation_labels,
    flat_params,
    game_size,
    model_labels,
)
from peecctl.core.foundation.errors import UsageError
from peecctl.core.report.ablation import ablation_summary
from peecctl.core.report.data import Model, Report
from peecctl.core.report.dynamics import training_dynamics, validation_curves
from peecctl.core.report.exploitability import exploitability
from peecctl.core.report.panel import reference_panels
from peecctl.core.report.pool import common_pool
from peecctl.core.report.seeds import configurations, seed_summary
from peecctl.core.report.selection import choose_eval_set, eval_set_summary, resolve_reference
from peecctl.core.report.table1 import summary_sentences
from peecctl.core.store.engine import display_url


def _how_to_evaluate(store, record) -> str:
    """The command that gives a run episodes: ``peecctl eval``, or for a best response (one learned
    player, whose games against its frozen opponent may be stored under that opponent's run) the
    target's report and ``peecctl panel``."""
    config = record.get("config") if isinstance(record.get("config"), dict) else {}
    learner = config.get("training", {}).get("opponents", {}).get("learner", "both")
    if learner == "both":
        return f"evaluate it first: `peecctl eval {record['id']}{store.db_hint}`"
    return (f"it is a best response (only its {learner} learned): its target's report shows it (Exploitability), "
            f"`peecctl panel {record['id']}{store.db_hint}` plays it against the reference players")


def build_report(
    store,
    run_ids: Sequence[str],
    reference: str | None = None,
    eval_set: str | None = None,
    *,
    alpha: float = ALPHA,
    n_boot: int = N_BOOT,
    seed: int = 0,
    title: str | None = None,
) -> Report:
    """Read the runs' episodes and curves and compute everything a report shows.

    Besides Table 1 and the tests: the training dynamics of every run with validation curves
    (:func:`training_dynamics`: learning phases, cumulative rewards) and, when some runs differ
    only in ``training.seed``, the aggregate over seeds (:func:`seed_summary`).

    Args:
        store: a :class:`peecctl.core.store.Store`.
        run_ids: exact run ids (see :func:`select_runs`), in row order.
        reference: label, method or run reference of the model the others are tested against
            (see :func:`resolve_reference`).
        eval_set: the evaluation set of every run; default: per run the set with the most
            episodes (ties: the one written last), with a note when the runs' sets differ.
        alpha: FDR level of the significance marks.
        n_boot, seed: the bootstrap intervals of the differences (see ``compare_models``) and
            of the across-seeds IQMs (see :func:`seed_summary`).

    Raises:
        UsageError: no runs, an unknown evaluation set, a run without episodes (the message
            names ``peecctl eval RUN``), an unknown or ambiguous reference.
    """
    run_ids = list(run_ids)
    if not run_ids:
        raise UsageError("no runs to report")
    records = [store.run(run_id) for run_id in run_ids]
    sets = {run_id: eval_set_summary(store, run_id) for run_id in run_ids}
    notes: list[str] = []

    if eval_set is not None:
        if not any(eval_set in frame["eval_set"].tolist() for frame in sets.values()):
            known = sorted({s for frame in sets.values() for s in frame["eval_set"]})
            shown = ", ".join(known) if known else "none (no run has been evaluated)"
            raise UsageError(f"unknown --eval-set {eval_set!r}: the selected runs have {shown}")
        chosen = {}
        for record in records:
            if eval_set not in sets[record["id"]]["eval_set"].tolist():
                raise UsageError(
                    f"run {record['id']} ({record['name']}) has no episodes in evaluation set {eval_set!r}; "
                    + _how_to_evaluate(store, record)
                )
            chosen[record["id"]] = eval_set
    else:
        chosen = {}
        for record in records:
            picked = choose_eval_set(sets[record["id"]])
            if picked is None:
                raise UsageError(
                    f"run {record['id']} ({record['name']}) has no evaluation episodes; " + _how_to_evaluate(store, record)
                )
            chosen[record["id"]] = picked
    used = list(dict.fromkeys(chosen.values()))
    common_set = used[0] if len(used) == 1 else None
    if common_set is None:
        shared = set.intersection(*(set(frame["eval_set"]) for frame in sets.values()))
        hint = (f"; all have {', '.join(sorted(shared))}: pass --eval-set to use one set"
                if shared else "; they share no evaluation set, so the comparisons are across different episodes")
        notes.append("The models were evaluated on different evaluation sets (see Models)" + hint + ".")

    params = flat_params(store, run_ids)
    labels = model_labels(records, params)
    detected = detect_ablation(records, params)
    if detected is not None:
        labels = ablation_labels(records, detected)
        if reference is None:  # the configuration without the component, else the first present
            first = detected.present()[0]
            reference = next(label for label, r in zip(labels, records, strict=True)
                             if detected.configurations[r["id"]] == first)
    models = []
    for record, label in zip(records, labels, strict=True):
        frame = sets[record["id"]]
        n = int(frame.loc[frame["eval_set"] == chosen[record["id"]], "episodes"].iloc[0])
        width, height = game_size(record.get("config") or {})
        models.append(Model(
            run_id=record["id"], label=label, method=str(record["method"]), name=str(record["name"]),
            experiment=str(record.get("experiment") or ""), status=str(record.get("status") or ""),
            eval_set=chosen[record["id"]], episodes=n, width=width, height=height,
        ))
    ref = resolve_reference(store, models, reference)
    models = [replace(m, reference=m.run_id == ref.run_id) for m in models]
    ref = next(m for m in models if m.reference)

    episodes = {m.label: store.episodes(m.run_id, eval_set=m.eval_set) for m in models}
    metrics = {m.label: compute_metrics(episodes[m.label], m.width) for m in models}
    if len({m.width for m in models}) > 1:
        notes.append(f"The runs' map widths W differ; each D_comm is divided by its own W, and the "
                     f"tests use {ref.label}'s W = {ref.width:g} m.")
    comparison = compare_models(episodes, ref.label, width=ref.width, alpha=alpha, n_boot=n_boot, seed=seed)
    for m in models:
        if m.status and m.status != "FINISHED":
            notes.append(f"Run {m.run_id} ({m.label}) is {m.status}; its episodes are reported as stored.")

    curves = validation_curves(store, models)
    without = [m.label for m in models if m.label not in set(curves["model"])]
    if without:
        notes.append("No validation curve is stored for " + ", ".join(without) + ".")
    ablation = None
    if detected is not None:
        ablation = ablation_summary(detected, models, episodes, ref.width, alpha=alpha, n_boot=n_boot, seed=seed)
    dynamics = training_dynamics(store, models, curves, params, configurations(records, params, detected))
    seeds = seed_summary(records, params, models, metrics, detected, n_boot=n_boot, seed=seed)
    if seeds is not None:
        notes += seeds.notes
    experiments = list(dict.fromkeys(m.experiment for m in models))
    if title is None:
        title = (f"PEEC report: experiment {experiments[0]}" if len(experiments) == 1
                 else "PEEC report: " + ", ".join(m.label for m in models))
        if ablation is not None:
            title += f" ({ablation.component} ablation, {ablation.method})"
    return Report(
        models=models, reference=ref, metrics=metrics, comparison=comparison,
        sentences=summary_sentences(comparison, metrics, [m.label for m in models], ref.label, alpha),
        curves=curves, episodes=episodes, eval_set=common_set, notes=notes, source=display_url(store.url),
        title=title, alpha=alpha, ablation=ablation, dynamics=dynamics, seeds=seeds,
        panels=reference_panels(store, models), exploitability=exploitability(store, models),
        pool=common_pool(store, models, [] if seeds is None else [(g.label, g.runs) for g in seeds.groups]),
    )
