"""Choosing the runs of a report, their evaluation sets, their labels and the reference model."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import pandas as pd

from peecctl.core.ablation import DetectedAblation, detect_ablation
from peecctl.core.config import GameConfig
from peecctl.core.errors import RunNotFound, UsageError
from peecctl.core.metrics import UNDEFINED
from peecctl.core.report.data import Model

#: A label shows at most this many differing config params; more, and the run name is used.
MAX_LABEL_PARAMS = 2
#: The reference model when none is named: the selection's one SHADOW run, if there is exactly one.
DEFAULT_REFERENCE_METHOD = "shadow"


def parse_run_list(text: str) -> list[str]:
    """``"R1,R2, R3"`` -> ``["R1", "R2", "R3"]``; empty items are refused."""
    refs = [part.strip() for part in text.split(",")]
    if not refs or any(not r for r in refs):
        raise UsageError(f"--runs {text!r}: give run ids, prefixes or names separated by commas, e.g. --runs a1b2,c3d4")
    return refs


def check_selection(experiment: str | None, runs: Sequence[str] | str | None) -> None:
    """Exactly one of ``experiment`` and ``runs`` must be given."""
    if experiment is None and runs is None:
        raise UsageError("say which runs to report: --experiment NAME or --runs R1,R2,...")
    if experiment is not None and runs is not None:
        raise UsageError("give --experiment or --runs, not both")


def select_runs(store, *, experiment: str | None = None, runs: Sequence[str] | str | None = None) -> list[str]:
    """The run ids of an experiment (oldest first, deleted runs left out) or of run references.

    ``runs``: run ids, unique id prefixes or names (a list, or one comma-separated string),
    resolved by ``Store.resolve_run`` in the order given.
    """
    check_selection(experiment, runs)
    if experiment is not None:
        frame = store.runs(experiment=experiment)
        if not len(frame):
            known = store.experiments()["name"].tolist()
            if experiment not in known:
                shown = ", ".join(known) if known else "none yet"
                raise UsageError(f"no experiment is named {experiment!r}; known: {shown}")
            raise UsageError(f"experiment {experiment!r} has no runs")
        return frame["id"].tolist()
    refs = parse_run_list(runs) if isinstance(runs, str) else list(runs)
    ids: list[str] = []
    for ref in refs:
        run_id = store.resolve_run(ref)
        if run_id in ids:
            raise UsageError(f"--runs names run {run_id} twice ({ref!r})")
        ids.append(run_id)
    if not ids:
        raise UsageError("--runs is empty: give at least one run")
    return ids


def eval_set_summary(store, run_id: str) -> pd.DataFrame:
    """The run's evaluation sets: eval_set, episodes, and ``written`` (larger = written later).

    ``Store.eval_sets`` gives the counts; which set was written last is read from the episode
    rows' ids, which grow with every insert (``add_episodes`` replaces a set by new rows).
    """
    import sqlalchemy as sa

    from peecctl.core.store.models import Episode

    stmt = (
        sa.select(Episode.eval_set, sa.func.count().label("episodes"), sa.func.max(Episode.id).label("written"))
        .where(Episode.run_id == run_id)
        .group_by(Episode.eval_set)
        .order_by(Episode.eval_set)
    )
    with store.engine.connect() as connection:
        rows = [dict(r._mapping) for r in connection.execute(stmt)]
    frame = pd.DataFrame(rows, columns=["eval_set", "episodes", "written"])
    return frame.astype({"episodes": "int64", "written": "int64"})


#: Parts of an evaluation set id that mark a set of another kind than the plain held-out one:
#: a pinned parameter (sensitivity), an earlier checkpoint, another evader (cross-play),
#: sampled instead of greedy queries (``evaluation.query = sampled``).
_SPECIAL_SET_MARKS = ("+game.", "+rewards.", "+checkpoint=", "+evader=", "+evaluation.query=")


def is_plain_eval_set(eval_set: str) -> bool:
    """True for ``heldout-nN-sS`` sets (with at most a precision suffix): the run's own policies
    on the held-out episodes, as ``peecctl eval RUN`` writes them."""
    return eval_set.startswith("heldout-") and not any(mark in eval_set for mark in _SPECIAL_SET_MARKS)


def choose_eval_set(sets: pd.DataFrame) -> str | None:
    """A plain held-out set before any other (pinned parameters, checkpoints, cross-play); then
    the one with the most episodes; on a tie, the one written last. None when there is none."""
    if not len(sets):
        return None
    ranked = sets.assign(_special=[not is_plain_eval_set(str(s)) for s in sets["eval_set"]])
    best = ranked.sort_values(["_special", "episodes", "written"], ascending=[True, False, False]).iloc[0]
    return str(best["eval_set"])


def _format_param(value: Any) -> str:
    if value is None:
        return UNDEFINED
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_format_param(v) for v in value) + "]"
    return str(value)


def model_labels(runs: Sequence[Mapping[str, Any]], params: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """A label per run: its method, and when several runs share the method what tells them apart.

    Args:
        runs: dicts with ``id``, ``name`` and ``method``, in row order.
        params: run id -> its flattened config (dotted key -> value).

    Among runs of one method, the config keys whose values differ (at most ``MAX_LABEL_PARAMS``)
    are appended by their last dotted part, e.g. ``"periodic k=40"``; with more differing keys,
    or none, the run name is used (``"periodic periodic-seed3-ab12cd"`` shortens to the name
    when it starts with the method). Labels that still collide get the run id's first 6 digits.
    """
    labels = [str(r["method"]) for r in runs]
    by_method: dict[str, list[int]] = {}
    for i, r in enumerate(runs):
        by_method.setdefault(str(r["method"]), []).append(i)
    missing = object()
    for method, rows in by_method.items():
        if len(rows) < 2:
            continue
        configs = [params.get(runs[i]["id"], {}) for i in rows]
        keys = sorted(set().union(*configs))
        differing = [k for k in keys if len({repr(c.get(k, missing)) for c in configs}) > 1]
        if 1 <= len(differing) <= MAX_LABEL_PARAMS:
            short = [k.rsplit(".", 1)[-1] for k in differing]
            names = short if len(set(short)) == len(short) else differing
            for i, config in zip(rows, configs, strict=True):
                parts = [f"{n}={_format_param(config.get(k))}" for n, k in zip(names, differing, strict=True)]
                labels[i] = f"{method} " + " ".join(parts)
        else:
            for i in rows:
                name = str(runs[i]["name"])
                labels[i] = name if name.startswith(method) else f"{method} {name}"
    counts: dict[str, int] = {}
    for label in labels:
        counts[label] = counts.get(label, 0) + 1
    return [f"{label} [{r['id'][:6]}]" if counts[label] > 1 else label
            for label, r in zip(labels, runs, strict=True)]


def resolve_reference(store, models: Sequence[Model], reference: str | None) -> Model:
    """The reference model: a label, a method (its unique run among ``models``) or a run reference.

    Default: the run whose method is "shadow" if there is exactly one, else the first model.
    """
    if reference is None:
        shadows = [m for m in models if m.method == DEFAULT_REFERENCE_METHOD]
        return shadows[0] if len(shadows) == 1 else models[0]
    for m in models:
        if m.label == reference:
            return m
    of_method = [m for m in models if m.method == reference]
    if len(of_method) == 1:
        return of_method[0]
    if len(of_method) > 1:
        shown = ", ".join(f"{m.run_id} ({m.label})" for m in of_method)
        raise UsageError(f"--reference {reference!r}: {len(of_method)} selected runs have that method: {shown}; "
                         "give a run id or name")
    try:
        run_id = store.resolve_run(reference)
    except RunNotFound:
        shown = ", ".join(m.label for m in models)
        raise UsageError(f"--reference {reference!r} is neither a selected model ({shown}), a method, "
                         "nor a run id or name") from None
    for m in models:
        if m.run_id == run_id:
            return m
    raise UsageError(f"--reference {reference!r} is run {run_id}, which is not among the selected runs; "
                     "add it to --runs or the experiment")


def _game_size(config: Mapping[str, Any]) -> tuple[float, float]:
    game = config.get("game") if isinstance(config, Mapping) else None
    defaults = GameConfig()
    game = game if isinstance(game, Mapping) else {}
    return float(game.get("width", defaults.width)), float(game.get("height", defaults.height))


def run_labels(runs: Sequence[Mapping[str, Any]], params: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """A label per run: its ablation configuration when the runs make up an ablation
    (:func:`ablation_labels`, runs need ``seed`` too), else :func:`model_labels`."""
    detected = detect_ablation(runs, params)
    return ablation_labels(runs, detected) if detected is not None else model_labels(runs, params)


def ablation_labels(runs: Sequence[Mapping[str, Any]], detected: DetectedAblation) -> list[str]:
    """A label per run of an ablation: its configuration ("pursuer only"), with ``seed S``
    appended when a configuration has several runs; still-colliding labels get the id's first 6 digits."""
    configs = [detected.configurations[r["id"]] for r in runs]
    several = any(configs.count(c) > 1 for c in configs)
    labels = [f"{c} seed{r['seed']}" if several else c for c, r in zip(configs, runs, strict=True)]
    return [f"{label} [{r['id'][:6]}]" if labels.count(label) > 1 else label
            for label, r in zip(labels, runs, strict=True)]


def _flat_params(store, run_ids: Sequence[str]) -> dict[str, dict[str, Any]]:
    long = store.params(list(run_ids))
    out: dict[str, dict[str, Any]] = {run_id: {} for run_id in run_ids}
    for run_id, key, value in long[["run_id", "key", "value"]].itertuples(index=False):
        out[run_id][key] = value
    return out
