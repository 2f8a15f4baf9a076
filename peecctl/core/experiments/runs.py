"""The runs an experiment reads: choosing them, their labels, their configs and checkpoints, and
their stored episode sets (reused when stored, else played and stored: :class:`RecordCache`)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from peecctl.core.analysis.metrics import UNDEFINED
from peecctl.core.experiments.ablation import DetectedAblation, detect_ablation
from peecctl.core.experiments.evalsets import EvalSetId
from peecctl.core.experiments.evaluation import BEST_KEYS, choose_checkpoint
from peecctl.core.foundation.config import GameConfig, PEECConfig, from_stored
from peecctl.core.foundation.errors import UsageError
from peecctl.core.foundation.serialization import unpack
from peecctl.core.learning.methods import method_label
from peecctl.core.store.checkpoints import load_checkpoint
from peecctl.core.store.models import RunStatus

#: A label shows at most this many differing config params; more, and the run name is used.
MAX_LABEL_PARAMS = 2
#: The config sections every run of a cross-play or panel must share: they play one game.
SHARED_SECTIONS = ("game", "rewards")


# -- choosing runs ---------------------------------------------------------------------------------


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


def format_param(value: Any) -> str:
    if value is None:
        return UNDEFINED
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(format_param(v) for v in value) + "]"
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
                parts = [f"{n}={format_param(config.get(k))}" for n, k in zip(names, differing, strict=True)]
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


def game_size(config: Mapping[str, Any]) -> tuple[float, float]:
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


def flat_params(store, run_ids: Sequence[str]) -> dict[str, dict[str, Any]]:
    long = store.params(list(run_ids))
    out: dict[str, dict[str, Any]] = {run_id: {} for run_id in run_ids}
    for run_id, key, value in long[["run_id", "key", "value"]].itertuples(index=False):
        out[run_id][key] = value
    return out

# -- runs with their configs and checkpoints -------------------------------------------------------


@dataclass(frozen=True)
class StoredRun:
    """A stored run an experiment plays: its id, label, config (as it ran) and checkpoint step."""

    run_id: str
    label: str
    name: str
    method: str
    config: PEECConfig
    checkpoint: int | None  # None: not chosen (stored records named by their set id)


def run_config(record: Mapping[str, Any]) -> PEECConfig:
    """The config a stored run (``Store.run``'s record) ran with, whatever peecctl stored it."""
    return from_stored(record["config"], record.get("config_schema"))


def stored_checkpoint(store, record: Mapping[str, Any], which: str) -> int:
    """The step of the checkpoint ``which`` (latest, best, N: :func:`choose_checkpoint`) of a stored run,
    ``best`` over the run's own ``training.best_window``."""
    return choose_checkpoint(store.artifacts(record["id"], kind="checkpoint"),
                             store.metrics(record["id"], key=list(BEST_KEYS)), which,
                             window=run_config(record).training.best_window)


def _differences(a: Mapping, b: Mapping, prefix: str) -> list[str]:
    out = []
    for key in sorted(set(a) | set(b)):
        left, right = a.get(key), b.get(key)
        if isinstance(left, Mapping) and isinstance(right, Mapping):
            out += _differences(left, right, f"{prefix}{key}.")
        elif left != right:
            out.append(f"{prefix}{key} {left!r} vs {right!r}")
    return out


def check_same_game(records: Sequence[Mapping], command: str) -> None:
    """Refuse runs whose ``game`` or ``rewards`` sections differ (named in one line, for ``command``)."""
    first = records[0]
    for other in records[1:]:
        diffs = []
        for section in SHARED_SECTIONS:
            diffs += _differences(first["config"].get(section, {}), other["config"].get(section, {}), f"{section}.")
        if diffs:
            shown = "; ".join(diffs[:3]) + (f"; and {len(diffs) - 3} more" if len(diffs) > 3 else "")
            raise UsageError(f"runs {first['id']} and {other['id']} play different games ({shown}): {command} "
                             "needs the same game and rewards for every run; select other runs")


def check_settled(record: Mapping[str, Any], checkpoint: str | None) -> None:
    """Refuse to play the latest checkpoint of a RUNNING run: it moves on while the records are
    stored, and the stored set (named "latest") would describe a checkpoint that is gone."""
    if checkpoint == "latest" and record["status"] == RunStatus.RUNNING.value:
        raise UsageError(f"run {record['id']} ({record['name']}) is still RUNNING and its latest checkpoint moves on: "
                         "wait until it has ended (`peecctl runs list`), or name one with --checkpoint N")


def stored_runs(store, run_ids: Sequence[str], checkpoint: str | None = "latest", *,
                same_game_for: str | None = None) -> list[StoredRun]:
    """The runs with their labels (:func:`run_labels`: ablation configurations, else methods), their
    configs and the checkpoint step ``checkpoint`` names (``latest``, ``best`` or N, as ``peecctl
    eval``; None: none chosen). ``same_game_for``: the command that needs one game for all
    runs (refused otherwise)."""
    if len(set(run_ids)) != len(run_ids):
        raise UsageError("a run is named twice; name each run once")
    records = [store.run(run_id) for run_id in run_ids]
    if same_game_for is not None:
        check_same_game(records, same_game_for)
    configs = [run_config(r) for r in records]
    rows = [{"id": r["id"], "name": r["name"], "method": method_label(c), "seed": r["seed"]}
            for r, c in zip(records, configs, strict=True)]
    labels = run_labels(rows, flat_params(store, list(run_ids)))
    out = []
    for record, config, label, row in zip(records, configs, labels, rows, strict=True):
        step = None
        check_settled(record, checkpoint)
        if checkpoint is not None:
            try:
                step = stored_checkpoint(store, record, checkpoint)
            except UsageError as exc:
                raise UsageError(f"run {record['id']} ({record['name']}): {exc}") from None
        out.append(StoredRun(record["id"], label, str(record["name"]), row["method"], config, step))
    return out


# -- stored episode sets ---------------------------------------------------------------------------


def latest_sets(store, run_id: str) -> list[tuple[str, str]]:
    """The stored (owner run, eval set) pairs that played ``run_id``'s latest checkpoint
    (:meth:`EvalSetId.plays_latest_of`): its own sets without a checkpoint part, and other runs'
    cross-play sets against its latest evader. Ids of another format are left out."""
    out = []
    for owner, eval_set in store.all_eval_sets()[["run_id", "eval_set"]].itertuples(index=False):
        ident = EvalSetId.read(eval_set)
        if ident is not None and ident.plays_latest_of(run_id, owner):
            out.append((owner, eval_set))
    return out


def drop_latest_sets(store, run_id: str) -> int:
    """Delete the sets of :func:`latest_sets` (the run is about to train on: they would describe a
    checkpoint that is no longer its latest); returns how many sets were deleted."""
    sets = latest_sets(store, run_id)
    store.delete_eval_sets(sets)
    return len(sets)


class RecordCache:
    """Episode sets of stored runs, each reused when stored and else played and stored, and the
    runs' policy checkpoints, each read once: the load-evaluate-store step every experiment shares.

    ``prepare(config)`` runs before a set is played (e.g. thread settings), ``announce(text)``
    says what is being played.
    """

    def __init__(self, store, *, force: bool = False, prepare: Callable[[PEECConfig], None] | None = None,
                 announce: Callable[[str], None] | None = None):
        self.store, self.force, self.prepare, self.announce = store, force, prepare, announce
        self._policies: dict[tuple[str, int | None], dict] = {}
        self._stored: dict[str, set[str]] = {}

    def policy(self, run: StoredRun) -> dict:
        """The run's policy state at its checkpoint (sha256-verified)."""
        key = (run.run_id, run.checkpoint)
        if key not in self._policies:
            self._policies[key] = unpack(load_checkpoint(self.store, run.run_id, step=run.checkpoint))
        return self._policies[key]

    def is_stored(self, run_id: str, eval_set: str) -> bool:
        if run_id not in self._stored:
            self._stored[run_id] = set(self.store.eval_sets(run_id)["eval_set"])
        return str(eval_set) in self._stored[run_id]

    def records(self, owner: str, eval_set: str, play: Callable[[], pd.DataFrame], *, config: PEECConfig,
                what: str) -> tuple[pd.DataFrame, bool]:
        """(records of ``eval_set`` under run ``owner``, played now): the stored ones unless
        ``force``, else ``play()``'s, stored (replacing the set). ``what`` names the pairing."""
        eval_set = str(eval_set)
        if not self.force and self.is_stored(owner, eval_set):
            return self.store.episodes(owner, eval_set=eval_set), False
        if self.prepare is not None:
            self.prepare(config)
        if self.announce is not None:
            self.announce(f"{what} on {eval_set}")
        records = play()
        self.store.add_episodes(owner, eval_set, records)
        self._stored.setdefault(owner, set()).add(eval_set)
        return records, True


def check_seeds(records: pd.DataFrame, seeds: np.ndarray, eval_set: str, owner: str | None) -> None:
    """Refuse a stored set whose episodes are not the held-out seeds its id names."""
    got = records["seed"].to_numpy(dtype=np.int64)
    if len(got) != len(seeds) or not np.array_equal(got, seeds):
        raise UsageError(f"stored set {eval_set!r} of run {owner} does not hold the held-out seeds it names: "
                         "rerun with --force")
