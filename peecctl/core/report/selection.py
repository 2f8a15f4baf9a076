"""Choosing each reported run's evaluation set, and the reference model."""

from __future__ import annotations

from collections.abc import Sequence

import pandas as pd
import sqlalchemy as sa

from peecctl.core.experiments.evalsets import EvalSetId
from peecctl.core.foundation.errors import RunNotFound, UsageError
from peecctl.core.report.data import Model
from peecctl.core.store.models import Episode

#: The reference model when none is named: the selection's one SHADOW run, if there is exactly one.
DEFAULT_REFERENCE_METHOD = "shadow"


def eval_set_summary(store, run_id: str) -> pd.DataFrame:
    """The run's evaluation sets: eval_set, episodes, and ``written`` (larger = written later).

    ``Store.eval_sets`` gives the counts; which set was written last is read from the episode
    rows' ids, which grow with every insert (``add_episodes`` replaces a set by new rows).
    """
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


def is_plain_eval_set(eval_set: str) -> bool:
    """True for the set ``peecctl eval RUN`` writes: the run's own latest players on the held-out
    episodes and its own game (:attr:`EvalSetId.is_plain`; at most a precision override)."""
    ident = EvalSetId.read(eval_set)
    return ident is not None and ident.is_plain


def choose_eval_set(sets: pd.DataFrame) -> str | None:
    """A plain held-out set before any other (pinned parameters, checkpoints, cross-play); then
    the one with the most episodes; on a tie, the one written last. None when there is none."""
    if not len(sets):
        return None
    ranked = sets.assign(_special=[not is_plain_eval_set(str(s)) for s in sets["eval_set"]])
    best = ranked.sort_values(["_special", "episodes", "written"], ascending=[True, False, False]).iloc[0]
    return str(best["eval_set"])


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


