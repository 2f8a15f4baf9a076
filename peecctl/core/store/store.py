"""The experiment store's Python API: runs, params, metrics, episodes and artifacts as DataFrames.

The ``peecctl runs`` commands are a thin skin over :class:`Store`; a notebook reads the same
data the same way::

    from peecctl.core.store import Store
    store = Store("runs.db")
    runs = store.runs(experiment="table2", status="FINISHED", with_params=True)
    episodes = store.episodes(runs["id"].tolist(), eval_set="heldout")

Every write is one short transaction, retried while SQLite reports a lock (see ``engine``).
Data methods take exact run ids; :meth:`Store.resolve_run` turns what a user typed (an id, a
unique id prefix, or a name) into one.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import shutil
import sqlite3
import time
import uuid
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import closing
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import pandas as pd
import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from peecctl.core.foundation.config import (
    CONFIG_SCHEMA,
    PEECConfig,
    config_hash,
    flatten,
    to_dict,
    tree_hash,
)
from peecctl.core.foundation.errors import (
    AmbiguousRun,
    DatabaseMissing,
    RunNotFound,
    RunStillRunning,
    UsageError,
)
from peecctl.core.store.checkpoints import RESUME_NAME, load_checkpoint, save_checkpoint
from peecctl.core.store.engine import (
    ARTIFACTS_ENV,
    DB_ENV,
    display_url,
    make_engine,
    resolve_url,
    retry_on_locked,
    sqlite_path,
    write_engine,
)
from peecctl.core.store.lifecycle import HEARTBEAT_INTERVAL_S, RunRecorder
from peecctl.core.store.models import (
    RUN_STATUSES,
    Artifact,
    Episode,
    Experiment,
    Metric,
    Param,
    Run,
    RunStatus,
)
from peecctl.core.store.processes import ProcessState, run_process_state
from peecctl.core.store.provenance import environment_info
from peecctl.core.store.schema import SchemaState, check_schema, schema_state, upgrade

if TYPE_CHECKING:
    from peecctl.core.store.lifecycle import RunRecorder

T = TypeVar("T")

DEFAULT_EXPERIMENT = "default"
OUTCOMES = ("capture", "shot", "timeout")
TERMINAL_STATUSES = (RunStatus.FINISHED, RunStatus.FAILED, RunStatus.KILLED)

RUN_COLUMNS = [
    "id", "name", "experiment", "method", "status", "seed", "device", "config_hash",
    "created_at", "started_at", "ended_at", "heartbeat_at", "duration_s", "retry_of", "error",
    "deleted", "git_commit", "git_dirty", "host", "pid", "python_version", "torch_version",
    "numpy_version", "command",
]
METRIC_COLUMNS = ["run_id", "key", "step", "episode", "value", "wall_time"]
EPISODE_COLUMNS = [
    "run_id", "eval_set", "episode_index", "seed", "shooting_radius", "speed_ratio", "outcome",
    "length", "queries", "query_steps", "query_distances", "pursuer_payoff", "evader_payoff",
    "steering_cost_pursuer", "steering_cost_evader", "sigma_pursuer", "sigma_evader", "extra",
]
# Columns a caller may give to add_episodes (run_id and eval_set come from the arguments).
EPISODE_INPUT_COLUMNS = EPISODE_COLUMNS[2:]
ARTIFACT_COLUMNS = ["run_id", "kind", "path", "sha256", "size", "step", "created_at", "file"]
PROGRESS_COLUMNS = ["run_id", "episodes", "episodes_budget", "validation_P_win"]
BUDGET_KEY = "training.episodes"  # the param holding a run's training budget
VALIDATION_P_WIN = "validation/P_win"  # the metric key of the validation curve's P_win


def utcnow() -> datetime:
    """Now, as the naive UTC datetime every time column of runs.db holds."""
    return datetime.now(timezone.utc).replace(tzinfo=None)


def new_run_id() -> str:
    """12 hex digits of a random UUID: short to type, collisions need ~10^7 runs in one store."""
    return uuid.uuid4().hex[:12]


def _flatten_nested(config: Mapping, prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in config.items():
        if isinstance(value, Mapping):
            flat.update(_flatten_nested(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _plain(value: Any) -> Any:
    """NumPy scalars and arrays, tuples and NaN as plain JSON-ready Python values."""
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.tolist()]
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _missing(value: Any) -> bool:
    return (value is None or value is pd.NaT or value is pd.NA
            or (isinstance(value, (float, np.floating)) and math.isnan(value)))


def _opt_int(value: Any, name: str) -> int | None:
    if _missing(value):
        return None
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, (float, np.floating)) and float(value).is_integer():
        return int(value)
    raise UsageError(f"{name} must be an integer, got {value!r}")


def _opt_float(value: Any, name: str) -> float | None:
    if _missing(value):
        return None
    if not _is_number(value) and not isinstance(value, (bool, np.bool_)):
        raise UsageError(f"{name} must be a number, got {value!r}")
    value = float(value)
    return value if math.isfinite(value) else None


def _opt_list(value: Any, name: str, convert: Callable[[Any, str], Any]) -> list | None:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    if not isinstance(value, (list, tuple, np.ndarray, pd.Series)):
        raise UsageError(f"{name} must be a list, got {value!r}")
    return [convert(v, name) for v in value]


def encode_series(values: Any) -> bytes | None:
    """A per-step series (e.g. sigma) as little-endian float32 bytes, 4 bytes a step."""
    if values is None or (isinstance(values, float) and math.isnan(values)):
        return None
    return np.asarray(values, dtype="<f4").tobytes()


def decode_series(blob: bytes | None) -> np.ndarray | None:
    """The inverse of :func:`encode_series`."""
    return None if blob is None else np.frombuffer(blob, dtype="<f4").copy()


def _time_frame(frame: pd.DataFrame, columns: Sequence[str]) -> pd.DataFrame:
    for column in columns:
        frame[column] = pd.to_datetime(frame[column])
    return frame


def _typed(frame: pd.DataFrame, *, ints: Sequence[str] = (), floats: Sequence[str] = ()) -> pd.DataFrame:
    """Integer columns as nullable Int64 (missing: <NA>), float columns as float64 (missing: NaN)."""
    for column in ints:
        frame[column] = frame[column].astype("Int64")
    for column in floats:
        frame[column] = frame[column].astype("float64")
    return frame


class Store:
    """runs.db: experiments, runs, their flattened config, curves, evaluation episodes, artifacts.

    Parameters
    ----------
    db:
        A path (``runs.db``) or SQLAlchemy URL (``postgresql://...``); ``None``: ``$PEECCTL_DB``,
        then ``./runs.db``.
    artifacts:
        Folder of checkpoints and other run files. Default: ``$PEECCTL_ARTIFACTS``, then
        ``artifacts/`` beside a SQLite file (``./artifacts`` for a server database).
        Artifact paths in the database are relative to it, so the two move together.
    create:
        Create a database that does not exist yet (at the newest schema). With
        ``create=False`` a missing SQLite file is refused (:class:`DatabaseMissing`) and
        nothing is created, not even its folder: what commands that only read (or add to
        existing runs) open.
    check:
        Refuse a database at another schema version (:class:`SchemaVersionError` says which
        command fixes it). ``peecctl db`` opens with ``check=False``.
    """

    def __init__(
        self,
        db: str | os.PathLike | None = None,
        *,
        artifacts: str | os.PathLike | None = None,
        create: bool = True,
        check: bool = True,
    ) -> None:
        self.url = resolve_url(db)
        path = sqlite_path(self.url)
        if not create and path is not None and not path.exists():
            raise DatabaseMissing(f"no database at {path}: train a run first, or check --db / ${DB_ENV}")
        self.engine = make_engine(self.url)
        self._writer = write_engine(self.engine)
        self.artifacts_dir = self._artifacts_dir(artifacts)
        if check:
            state = self.schema()
            if state.state in ("missing", "empty") and create:
                upgrade(self.url)
                state = self.schema()
            check_schema(state, self.db_hint)

    # -- housekeeping ---------------------------------------------------------------------

    def _artifacts_dir(self, artifacts: str | os.PathLike | None) -> Path:
        chosen = artifacts if artifacts not in (None, "") else os.environ.get(ARTIFACTS_ENV)
        if chosen:
            return Path(chosen).expanduser().absolute()
        path = sqlite_path(self.url)
        return (path.parent if path is not None else Path.cwd()) / "artifacts"

    @property
    def db_hint(self) -> str:
        """`` --db PATH`` to append to a suggested command, or "" for the default database."""
        return "" if self.url == resolve_url(None) else f" --db {shlex.quote(display_url(self.url))}"

    def __repr__(self) -> str:
        return f"Store({display_url(self.url)!r})"

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def close(self) -> None:
        """Close every pooled connection (the store can be used again afterwards)."""
        self.engine.dispose()

    def schema(self) -> SchemaState:
        """Schema revision of the database and of this peecctl (see :mod:`schema`)."""
        return schema_state(self.engine, self.url)

    def upgrade(self) -> tuple[str | None, str]:
        """Migrate the database to this peecctl's schema; (from, to) revisions."""
        return upgrade(self.url)

    def backup(self, dest: str | os.PathLike) -> Path:
        """A consistent copy of a SQLite runs.db at ``dest``, taken with SQLite's online backup
        (safe while runs are writing; the copy has no -wal file to forget). Not the artifacts."""

        source = sqlite_path(self.url)
        if source is None:
            raise UsageError("backup copies SQLite files; back up a server database with its own tools (pg_dump)")
        dest = Path(dest).expanduser().absolute()
        if dest.exists():
            raise UsageError(f"{dest} exists; choose a new file for the backup")
        if dest == source:
            raise UsageError("the backup must go to another file than the database")
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            with closing(sqlite3.connect(source)) as src, closing(sqlite3.connect(dest)) as dst:
                src.backup(dst)
                dst.execute("PRAGMA journal_mode = DELETE")  # one self-contained file to move
        except sqlite3.Error as exc:
            dest.unlink(missing_ok=True)
            raise UsageError(f"cannot back up {source} to {dest}: {exc}") from None
        return dest

    def _write(self, fn: Callable[[Session], T]) -> T:
        """``fn(session)`` in one write transaction, retried as a whole while SQLite is locked."""

        def attempt() -> T:
            with Session(self._writer, expire_on_commit=False) as session, session.begin():
                return fn(session)

        return retry_on_locked(attempt)

    def _read(self, stmt) -> list:
        def attempt() -> list:
            with self.engine.connect() as conn:
                return list(conn.execute(stmt).mappings())

        return retry_on_locked(attempt)

    def _require_run(self, run_id: str) -> None:
        if not self._read(sa.select(Run.id).where(Run.id == run_id)):
            raise RunNotFound(f"no run has the id {run_id!r}; see `peecctl runs list{self.db_hint}`")

    # -- experiments ----------------------------------------------------------------------

    @staticmethod
    def _experiment_id(session: Session, name: str) -> int:
        """The id of experiment ``name``, created (or revived, if soft-deleted) as needed."""
        if not name or len(name) > 200:
            raise UsageError(f"experiment name {name!r} must have 1 to 200 characters")
        found = session.execute(sa.select(Experiment).where(Experiment.name == name)).scalar_one_or_none()
        if found is None:
            try:
                with session.begin_nested():
                    found = Experiment(name=name, created_at=utcnow(), deleted=False)
                    session.add(found)
            except IntegrityError:  # created by another writer since the select (PostgreSQL)
                found = session.execute(sa.select(Experiment).where(Experiment.name == name)).scalar_one()
        if found.deleted:
            found.deleted = False
        return found.id

    def experiments(self, *, include_deleted: bool = False) -> pd.DataFrame:
        """One row per experiment: name, created_at, deleted, runs (live runs in it)."""
        counts = (
            sa.select(Run.experiment_id, sa.func.count().label("runs"))
            .where(Run.deleted.is_(False))
            .group_by(Run.experiment_id)
            .subquery()
        )
        stmt = (
            sa.select(Experiment.name, Experiment.created_at, Experiment.deleted,
                      sa.func.coalesce(counts.c.runs, 0).label("runs"))
            .outerjoin(counts, counts.c.experiment_id == Experiment.id)
            .order_by(Experiment.name)
        )
        if not include_deleted:
            stmt = stmt.where(Experiment.deleted.is_(False))
        frame = pd.DataFrame(self._read(stmt), columns=["name", "created_at", "deleted", "runs"])
        frame["deleted"] = frame["deleted"].astype(bool)
        return _time_frame(_typed(frame, ints=["runs"]), ["created_at"])

    def delete_experiment(self, name: str) -> None:
        """Soft-delete an experiment: its runs drop out of :meth:`runs` unless include_deleted."""

        def write(session: Session) -> int:
            return session.execute(
                sa.update(Experiment).where(Experiment.name == name).values(deleted=True)
            ).rowcount

        if not self._write(write):
            raise UsageError(f"no experiment is named {name!r}")

    # -- runs -----------------------------------------------------------------------------

    def create_run(
        self,
        method: str,
        *,
        config: PEECConfig | Mapping | None = None,
        experiment: str = DEFAULT_EXPERIMENT,
        name: str | None = None,
        seed: int | None = None,
        device: str | None = None,
        retry_of: str | None = None,
        run_id: str | None = None,
        extra_params: Mapping[str, Any] | None = None,
    ) -> str:
        """Record a new run as RUNNING (started now, heartbeat now) and return its id.

        ``config`` is the resolved config (a :class:`PEECConfig`, or the nested dict of
        ``config.to_dict``); it is stored whole, hashed, and flattened into params. ``seed``
        defaults to ``config.training.seed``. ``retry_of`` is the id of the run this one
        repeats (lineage). ``extra_params``: params beside the config's (dotted key -> JSON
        value), e.g. the checkpoints of the stored players it trains against. The git commit,
        host, pid, library versions and the command line are recorded from this process.
        """
        if not method or len(method) > 100:
            raise UsageError(f"method {method!r} must have 1 to 100 characters")
        if isinstance(config, PEECConfig):
            nested, flat, digest = to_dict(config), flatten(config), config_hash(config)
            if seed is None:
                seed = config.training.seed
        elif config is not None:
            nested = _plain(dict(config))
            flat, digest = _flatten_nested(nested), tree_hash(nested)
        else:
            nested, flat, digest = {}, {}, None
        flat = {**flat, **(extra_params or {})}
        run_id = run_id or new_run_id()
        name = name or (f"{method}-seed{seed}-{run_id[:6]}" if seed is not None else f"{method}-{run_id[:6]}")
        if retry_of is not None:
            self._require_run(retry_of)
        now = utcnow()
        info = environment_info()

        def write(session: Session) -> str:
            session.add(Run(
                id=run_id, name=name, experiment_id=self._experiment_id(session, experiment),
                method=method, status=RunStatus.RUNNING.value, config=nested, config_hash=digest,
                config_schema=CONFIG_SCHEMA if config is not None else None,
                seed=None if seed is None else int(seed), device=device, created_at=now,
                started_at=now, heartbeat_at=now, retry_of=retry_of, deleted=False, **info,
            ))
            session.flush()
            session.add_all(
                Param(run_id=run_id, key=key, value=json.dumps(_plain(value)),
                      value_num=float(value) if _is_number(value) else None)
                for key, value in flat.items()
            )
            return run_id

        return self._write(write)

    def start_run(
        self,
        method: str,
        *,
        heartbeat_interval: float | None = None,
        handle_signals: bool = True,
        **create_kwargs: Any,
    ) -> RunRecorder:
        """Create a RUNNING run and return its :class:`RunRecorder` (use it as a ``with`` block).

        ``create_kwargs`` are those of :meth:`create_run`. See :mod:`lifecycle` for how the
        run ends FINISHED, FAILED or KILLED.
        """

        run_id = self.create_run(method, **create_kwargs)
        return RunRecorder(
            self, run_id,
            heartbeat_interval=HEARTBEAT_INTERVAL_S if heartbeat_interval is None else heartbeat_interval,
            handle_signals=handle_signals,
        )

    def resume_run(
        self,
        run_id: str,
        *,
        device: str | None = None,
        heartbeat_interval: float | None = None,
        handle_signals: bool = True,
    ) -> RunRecorder:
        """Reopen a KILLED or FAILED run as RUNNING (same id, its rows kept) and return its
        :class:`RunRecorder`; for ``peecctl train --resume`` after loading its checkpoint.

        The error and end time are cleared; host, pid, git state and command line become this
        process's; ``started_at`` stays the first start. A new run that repeats an old one
        from scratch is ``create_run(..., retry_of=old_id)`` instead.
        """

        status = self.run(run_id)["status"]
        if status not in (RunStatus.KILLED.value, RunStatus.FAILED.value):
            raise UsageError(f"run {run_id} is {status}: only a KILLED or FAILED run can be resumed")
        now = utcnow()
        values = {**environment_info(), "status": RunStatus.RUNNING.value, "ended_at": None,
                  "error": None, "heartbeat_at": now}
        if device is not None:
            values["device"] = device

        def write(session: Session) -> int:
            # Only from the status just read: two processes cannot both resume one run.
            return session.execute(
                sa.update(Run).where(Run.id == run_id, Run.status == status).values(**values)
            ).rowcount

        if not self._write(write):
            raise UsageError(f"run {run_id} changed status while resuming it; look at `peecctl runs show {run_id}`")
        return RunRecorder(
            self, run_id,
            heartbeat_interval=HEARTBEAT_INTERVAL_S if heartbeat_interval is None else heartbeat_interval,
            handle_signals=handle_signals,
        )

    def heartbeat(self, run_id: str) -> bool:
        """Stamp the run's heartbeat with now; False if the run is no longer RUNNING."""
        now = utcnow()
        return bool(self._write(lambda s: s.execute(
            sa.update(Run).where(Run.id == run_id, Run.status == RunStatus.RUNNING.value)
            .values(heartbeat_at=now)
        ).rowcount))

    def end_run(self, run_id: str, status: RunStatus | str, error: str | None = None) -> None:
        """Mark a run FINISHED, FAILED or KILLED (with ``error``, the reason), ended now."""
        status = RunStatus(status)
        if status not in TERMINAL_STATUSES:
            raise UsageError(f"a run ends FINISHED, FAILED or KILLED, not {status.value}")
        now = utcnow()

        def write(session: Session) -> int:
            return session.execute(
                sa.update(Run).where(Run.id == run_id)
                .values(status=status.value, ended_at=now, heartbeat_at=now, error=error)
            ).rowcount

        if not self._write(write):
            raise RunNotFound(f"no run has the id {run_id!r}")

    def resolve_run(self, ref: str) -> str:
        """The id of the one run that ``ref`` names: its id, a unique id prefix, or its name.

        Live runs are searched first (an exact name, then id and name prefixes); soft-deleted
        runs only when no live run matches, so a deleted run's name can be reused.
        Raises :class:`RunNotFound` or :class:`AmbiguousRun` (both exit code 2).
        """
        ref = (ref or "").strip()
        if not ref:
            raise RunNotFound("give a run id, id prefix or name; see `peecctl runs list`")
        stmt = sa.select(Run.id, Run.name, Run.deleted).where(
            sa.or_(Run.id.startswith(ref, autoescape=True), Run.name.startswith(ref, autoescape=True))
        )
        candidates = [r for r in self._read(stmt)
                      if r["id"].startswith(ref) or r["name"].startswith(ref)]
        for row in candidates:
            if row["id"] == ref:
                return ref
        for deleted in (False, True):
            pool = [r for r in candidates if bool(r["deleted"]) is deleted]
            for matches in ([r for r in pool if r["name"] == ref], pool):
                if len(matches) == 1:
                    return matches[0]["id"]
                if len(matches) > 1:
                    shown = ", ".join(f"{r['id']} ({r['name']})" for r in matches[:5])
                    more = f" and {len(matches) - 5} more" if len(matches) > 5 else ""
                    raise AmbiguousRun(
                        f"{ref!r} matches {len(matches)} runs: {shown}{more}; give more of the id"
                    )
        raise RunNotFound(f"no run matches {ref!r}; see `peecctl runs list{self.db_hint}`")

    def _run_rows(self, stmt) -> pd.DataFrame:
        rows = []
        now = utcnow()
        for r in self._read(stmt):
            row = dict(r)
            end = row["ended_at"] or (now if row["status"] == RunStatus.RUNNING.value else None)
            row["duration_s"] = (end - row["started_at"]).total_seconds() if end and row["started_at"] else None
            row["deleted"] = bool(row["deleted"])
            row["git_dirty"] = None if row["git_dirty"] is None else bool(row["git_dirty"])
            rows.append(row)
        frame = _typed(pd.DataFrame(rows, columns=RUN_COLUMNS), ints=["seed", "pid"], floats=["duration_s"])
        return _time_frame(frame, ["created_at", "started_at", "ended_at", "heartbeat_at"])

    def _run_select(self):
        cols = [getattr(Run, c) for c in RUN_COLUMNS if c not in ("experiment", "duration_s")]
        return sa.select(*cols, Experiment.name.label("experiment")).join(
            Experiment, Experiment.id == Run.experiment_id
        )

    def runs(
        self,
        *,
        experiment: str | None = None,
        method: str | None = None,
        status: RunStatus | str | Sequence[RunStatus | str] | None = None,
        params: Mapping[str, Any] | None = None,
        include_deleted: bool = False,
        with_params: bool = False,
        with_progress: bool = False,
    ) -> pd.DataFrame:
        """One row per run (columns ``RUN_COLUMNS``), oldest first, filtered as asked.

        ``params`` keeps runs whose flattened config has each ``key == value`` (numbers compare
        as numbers, so 30 matches 30.0). ``with_params`` adds one column per config key;
        ``with_progress`` the columns of :meth:`training_progress` (episodes, episodes_budget,
        validation_P_win).
        """
        stmt = self._run_select().order_by(Run.created_at, Run.id)
        if experiment is not None:
            stmt = stmt.where(Experiment.name == experiment)
        if method is not None:
            stmt = stmt.where(Run.method == method)
        if status is not None:
            wanted = [status] if isinstance(status, (str, RunStatus)) else list(status)
            values = []
            for s in wanted:
                try:
                    values.append(RunStatus(str(s).upper()).value)
                except ValueError:
                    raise UsageError(f"unknown status {s!r}: one of {', '.join(RUN_STATUSES)}") from None
            stmt = stmt.where(Run.status.in_(values))
        for key, want in (params or {}).items():
            cond = [Param.run_id == Run.id, Param.key == key]
            if _is_number(want):
                cond.append(Param.value_num == float(want))
            else:
                cond.append(Param.value == json.dumps(_plain(want)))
            stmt = stmt.where(sa.exists().where(*cond))
        if not include_deleted:
            stmt = stmt.where(Run.deleted.is_(False), Experiment.deleted.is_(False))
        frame = self._run_rows(stmt)
        if with_progress:
            progress = self.training_progress(frame["id"].tolist()).drop(columns="run_id")
            frame = pd.concat([frame, progress], axis=1)
        if with_params and len(frame):
            wide = self.params(frame["id"].tolist()).pivot(index="run_id", columns="key", values="value")
            frame = frame.merge(wide, how="left", left_on="id", right_index=True)
        return frame

    def finished_run_ids(self, experiment: str) -> list[str]:
        """The ids of the FINISHED live runs of ``experiment``, oldest first ([] when it has none
        or does not exist)."""
        return self.runs(experiment=experiment, status="FINISHED")["id"].tolist()

    def run(self, run_id: str) -> dict:
        """Everything about one run: the ``RUN_COLUMNS`` fields plus ``config`` (nested dict) and
        ``config_schema`` (the schema it was stored with; None: before configs had one)."""
        frame = self._run_rows(self._run_select().where(Run.id == run_id))
        if not len(frame):
            raise RunNotFound(f"no run has the id {run_id!r}; see `peecctl runs list{self.db_hint}`")
        record = {k: (None if _missing(v) else v) for k, v in frame.iloc[0].to_dict().items()}
        stored = self._read(sa.select(Run.config, Run.config_schema).where(Run.id == run_id))[0]
        record["config"] = stored["config"] or {}
        record["config_schema"] = stored["config_schema"]
        return record

    def training_progress(self, run_ids: Sequence[str]) -> pd.DataFrame:
        """How far each run's training got, as far as the store knows (columns ``PROGRESS_COLUMNS``).

        ``episodes``: training episodes done at the run's last curve point (its last
        validation; 0 for a run with a budget and no curve yet); ``episodes_budget``: its
        ``training.episodes``; ``validation_P_win``: P_win of its last validation. Missing
        where a run has no such data (e.g. no config). One row per id, in the order given.
        """
        ids = list(run_ids)
        done = {r["run_id"]: r["episodes"] for r in self._read(
            sa.select(Metric.run_id, sa.func.max(Metric.episode).label("episodes"))
            .where(Metric.run_id.in_(ids)).group_by(Metric.run_id))}
        budget = {r["run_id"]: r["value_num"] for r in self._read(
            sa.select(Param.run_id, Param.value_num).where(Param.run_id.in_(ids), Param.key == BUDGET_KEY))}
        p_win = {r["run_id"]: r["value"] for r in self._read(  # ordered, so the last row of a run wins
            sa.select(Metric.run_id, Metric.value)
            .where(Metric.run_id.in_(ids), Metric.key == VALIDATION_P_WIN)
            .order_by(Metric.run_id, Metric.step, Metric.id))}
        rows = [{"run_id": i,
                 "episodes": done[i] if done.get(i) is not None else (0 if budget.get(i) is not None else None),
                 "episodes_budget": budget.get(i), "validation_P_win": p_win.get(i)} for i in ids]
        return _typed(pd.DataFrame(rows, columns=PROGRESS_COLUMNS), ints=["episodes", "episodes_budget"],
                      floats=["validation_P_win"])

    def params(self, run_ids: str | Sequence[str] | None = None) -> pd.DataFrame:
        """The flattened configs, long: one row per (run_id, key) with the decoded ``value``."""
        stmt = sa.select(Param.run_id, Param.key, Param.value).order_by(Param.run_id, Param.key)
        if run_ids is not None:
            stmt = stmt.where(Param.run_id.in_([run_ids] if isinstance(run_ids, str) else list(run_ids)))
        rows = [{"run_id": r["run_id"], "key": r["key"], "value": json.loads(r["value"])}
                for r in self._read(stmt)]
        return pd.DataFrame(rows, columns=["run_id", "key", "value"])

    def delete_run(self, run_id: str, *, purge: bool = False) -> list[Path]:
        """Soft-delete a run (hidden from :meth:`runs`, data kept); ``purge`` also deletes its files.

        Purging removes the run's artifact files and folder and their artifact rows; returns
        the files removed. A RUNNING run is refused: stop it (or reap it) first.
        """
        record = self.run(run_id)
        if record["status"] == RunStatus.RUNNING.value:
            raise UsageError(
                f"run {run_id} is still RUNNING; stop it first, or `peecctl runs reap{self.db_hint}` "
                "if its process is gone"
            )
        self._write(lambda s: s.execute(sa.update(Run).where(Run.id == run_id).values(deleted=True)))
        if not purge:
            return []
        removed: list[Path] = []
        for rel in self.artifacts(run_id)["path"]:
            file = self.artifacts_dir / rel
            if file.is_file():
                file.unlink()
                removed.append(file)
        folder = self.artifacts_dir / run_id
        if folder.is_dir():
            removed.extend(p for p in folder.rglob("*") if p.is_file())
            shutil.rmtree(folder)
        self._write(lambda s: s.execute(sa.delete(Artifact).where(Artifact.run_id == run_id)))
        return removed

    def _running_rows(self, *where) -> list:
        return self._read(
            sa.select(Run.id, Run.name, Run.host, Run.pid, Run.heartbeat_at, Run.started_at, Run.created_at)
            .where(Run.status == RunStatus.RUNNING.value, *where)
            .order_by(Run.created_at)
        )

    def _fail_running(self, row: Mapping, error: str, now: datetime) -> bool:
        """Mark a RUNNING run FAILED, only if it is still RUNNING with the heartbeat we judged
        (it may have woken up meanwhile); whether it was marked."""

        def write(session: Session) -> int:
            same_beat = (Run.heartbeat_at == row["heartbeat_at"]) if row["heartbeat_at"] is not None \
                else Run.heartbeat_at.is_(None)
            return session.execute(
                sa.update(Run)
                .where(Run.id == row["id"], Run.status == RunStatus.RUNNING.value, same_beat)
                .values(status=RunStatus.FAILED.value, ended_at=now, error=error)
            ).rowcount

        return bool(self._write(write))

    @staticmethod
    def _last_beat(row: Mapping) -> datetime:
        return row["heartbeat_at"] or row["started_at"] or row["created_at"]

    @classmethod
    def _gone(cls, row: Mapping) -> str:
        last = cls._last_beat(row).isoformat(timespec="seconds")
        return f"its process {row['pid']} on {row['host']} is gone (last heartbeat {last} UTC)"

    def reap(self, grace_s: float, *, now: datetime | None = None) -> list[dict]:
        """Mark FAILED every RUNNING run whose process is gone; returns those runs (id, name,
        host, pid, heartbeat_at).

        On this host the pid decides at once (see :mod:`processes`): a dead process, or a pid
        now held by a later process, is reaped whatever the heartbeat's age; a live process is
        left alone however old its heartbeat (it may be stuck, not dead). A run of another
        host is judged by its heartbeat alone: reaped once older than ``grace_s`` seconds.
        """
        if grace_s < 0:
            raise UsageError("the grace period must be >= 0 seconds")
        now = now or utcnow()
        cutoff = now - timedelta(seconds=grace_s)
        reaped = []
        for row in self._running_rows():
            state = run_process_state(row["host"], row["pid"], row["heartbeat_at"])
            if state is ProcessState.ALIVE:
                continue
            if state is ProcessState.GONE:
                error = f"reaped: {self._gone(row)}"
            elif self._last_beat(row) < cutoff:
                last = self._last_beat(row).isoformat(timespec="seconds")
                error = (f"reaped: no heartbeat since {last} UTC (grace {grace_s:g} s) and its process "
                         f"({row['host']}, pid {row['pid']}) is gone")
            else:
                continue
            if self._fail_running(row, error, now):
                reaped.append({k: row[k] for k in ("id", "name", "host", "pid", "heartbeat_at")})
        return reaped

    def release_run(self, run_id: str) -> str | None:
        """Free a RUNNING run whose process is gone, so it can be resumed: mark it FAILED
        (``error``: "its process N on HOST is gone ...") and return one line saying so.

        Returns None for a run that is not RUNNING (nothing to free). Raises
        :class:`RunStillRunning`, naming the host and pid, when the process is alive on this
        host, or when the run belongs to another host (only its heartbeat can tell there:
        ``peecctl runs reap --grace``). ``peecctl train --resume`` and sweeps' ``--resume``
        call this first.
        """
        self._require_run(run_id)
        rows = self._running_rows(Run.id == run_id)
        if not rows:
            return None
        row = rows[0]
        label = f"run {run_id} ({row['name']})"
        state = run_process_state(row["host"], row["pid"], row["heartbeat_at"])
        if state is ProcessState.ALIVE:
            raise RunStillRunning(
                f"{label} is RUNNING in process {row['pid']} on {row['host']} (this host), which is alive: "
                f"stop it with `kill {row['pid']}` (the run then ends KILLED), then resume it; "
                f"`peecctl runs reap` leaves a run alone while its process lives")
        if state is ProcessState.ELSEWHERE:
            age = max(0, int((utcnow() - self._last_beat(row)).total_seconds()))
            raise RunStillRunning(
                f"{label} is RUNNING on host {row['host'] or '(not recorded)'} (pid {row['pid']}, last heartbeat "
                f"{age} s ago), which this host cannot check: stop it there, or once that process is gone "
                f"release it with `peecctl runs reap --grace {age}{self.db_hint}`, then resume it")
        gone = self._gone(row)
        if not self._fail_running(row, gone, utcnow()):
            raise UsageError(f"{label} changed while checking its process; look at `peecctl runs show {run_id}`")
        return f"{label} was RUNNING, but {gone}: marked it FAILED"

    # -- metrics --------------------------------------------------------------------------

    def log_metrics(self, run_id: str, rows: Iterable[Mapping[str, Any]]) -> int:
        """Append curve points, each ``{key, step, value[, episode][, wall_time]}``, in one
        transaction; returns how many. ``wall_time`` defaults to now (Unix seconds)."""
        now = time.time()
        records = []
        for i, row in enumerate(rows):
            key = row.get("key")
            if not isinstance(key, str) or not key:
                raise UsageError(f"metric row {i} needs a non-empty string 'key', got {key!r}")
            if "step" not in row or _missing(row["step"]):
                raise UsageError(f"metric row {i} ({key}) needs an integer 'step'")
            records.append({
                "run_id": run_id, "key": key, "step": _opt_int(row["step"], f"metric {key} step"),
                "episode": _opt_int(row.get("episode"), f"metric {key} episode"),
                "value": _opt_float(row.get("value"), f"metric {key} value"),
                "wall_time": now if _missing(row.get("wall_time")) else _opt_float(row["wall_time"], "wall_time"),
            })
        if not records:
            return 0
        try:
            self._write(lambda s: s.execute(sa.insert(Metric), records))
        except IntegrityError:
            self._require_run(run_id)
            raise
        return len(records)

    def log_metric(self, run_id: str, key: str, value: float, step: int, episode: int | None = None) -> None:
        """One curve point; prefer :meth:`log_metrics` for many."""
        self.log_metrics(run_id, [{"key": key, "value": value, "step": step, "episode": episode}])

    def delete_metrics_after(self, run_id: str, *, episode: int | None = None, step: int | None = None) -> int:
        """Delete the run's curve points past ``episode`` (or ``step``): those a resumed run
        will write again from its checkpoint. Points without an episode stay unless ``step``
        is used. Returns how many were deleted."""
        if (episode is None) == (step is None):
            raise UsageError("give exactly one of episode= or step=")
        self._require_run(run_id)
        past = Metric.episode > episode if episode is not None else Metric.step > step
        return self._write(lambda s: s.execute(
            sa.delete(Metric).where(Metric.run_id == run_id, past)).rowcount)

    def metrics(self, run_id: str | Sequence[str], key: str | Sequence[str] | None = None) -> pd.DataFrame:
        """Curve points (columns ``METRIC_COLUMNS``) ordered by run, key, step."""
        ids = [run_id] if isinstance(run_id, str) else list(run_id)
        for one in ids:
            self._require_run(one)
        stmt = sa.select(*(getattr(Metric, c) for c in METRIC_COLUMNS)).where(Metric.run_id.in_(ids))
        if key is not None:
            stmt = stmt.where(Metric.key.in_([key] if isinstance(key, str) else list(key)))
        stmt = stmt.order_by(Metric.run_id, Metric.key, Metric.step, Metric.id)
        return self._metric_frame(self._read(stmt))

    @staticmethod
    def _metric_frame(rows: list) -> pd.DataFrame:
        return _typed(pd.DataFrame(rows, columns=METRIC_COLUMNS), ints=["step", "episode"],
                      floats=["value", "wall_time"])

    def latest_metrics(self, run_id: str) -> pd.DataFrame:
        """Per key, the point at the largest step (the last logged on a tie)."""
        self._require_run(run_id)
        last = (
            sa.select(Metric.key, sa.func.max(Metric.step).label("step"))
            .where(Metric.run_id == run_id).group_by(Metric.key).subquery()
        )
        stmt = (
            sa.select(*(getattr(Metric, c) for c in METRIC_COLUMNS))
            .join(last, sa.and_(Metric.key == last.c.key, Metric.step == last.c.step))
            .where(Metric.run_id == run_id)
            .order_by(Metric.key, Metric.id)
        )
        frame = self._metric_frame(self._read(stmt))
        return frame.drop_duplicates("key", keep="last").reset_index(drop=True)

    # -- episodes -------------------------------------------------------------------------

    def add_episodes(self, run_id: str, eval_set: str, episodes: pd.DataFrame | Iterable[Mapping]) -> int:
        """Store a run's per-episode records of one evaluation set, replacing any stored before.

        Columns (any subset but ``outcome`` is required): ``EPISODE_INPUT_COLUMNS``, e.g. the
        frame of :func:`peecctl.core.experiments.simulate.play_episodes`. ``episode_index`` defaults to
        the row position; list columns take lists or arrays; ``sigma_*`` are per-step series;
        ``extra`` is a JSON-ready dict. Returns the number of episodes stored.
        """
        eval_set = str(eval_set)  # an EvalSetId or its text
        if not eval_set or len(eval_set) > 100:
            raise UsageError(f"eval_set {eval_set!r} must have 1 to 100 characters")
        records = episodes.to_dict("records") if isinstance(episodes, pd.DataFrame) else list(episodes)
        rows = [self._episode_row(run_id, eval_set, i, rec) for i, rec in enumerate(records)]
        indexes = [r["episode_index"] for r in rows]
        if len(set(indexes)) != len(indexes):
            raise UsageError(f"episodes of {eval_set!r} repeat an episode_index")
        self._require_run(run_id)

        def write(session: Session) -> None:
            session.execute(sa.delete(Episode).where(Episode.run_id == run_id, Episode.eval_set == eval_set))
            if rows:
                session.execute(sa.insert(Episode), rows)

        self._write(write)
        return len(rows)

    @staticmethod
    def _episode_row(run_id: str, eval_set: str, position: int, record: Mapping) -> dict:
        unknown = sorted(set(record) - set(EPISODE_INPUT_COLUMNS))
        if unknown:
            raise UsageError(
                f"unknown episode column(s) {', '.join(unknown)}; known: {', '.join(EPISODE_INPUT_COLUMNS)} "
                "(put anything else in the 'extra' dict)"
            )
        outcome = record.get("outcome")
        if outcome not in OUTCOMES:
            raise UsageError(f"episode {position}: outcome {outcome!r} must be one of {', '.join(OUTCOMES)}")
        extra = record.get("extra")
        if _missing(extra):
            extra = None
        elif not isinstance(extra, Mapping):
            raise UsageError(f"episode {position}: extra must be a dict, got {type(extra).__name__}")
        index = record.get("episode_index")
        row = {
            "run_id": run_id, "eval_set": eval_set, "outcome": outcome,
            "episode_index": position if _missing(index) else _opt_int(index, "episode_index"),
            "query_steps": _opt_list(record.get("query_steps"), "query_steps", _opt_int),
            "query_distances": _opt_list(record.get("query_distances"), "query_distances", _opt_float),
            "sigma_pursuer": encode_series(record.get("sigma_pursuer")),
            "sigma_evader": encode_series(record.get("sigma_evader")),
            "extra": None if extra is None else _plain(extra),
        }
        for name in ("seed", "length", "queries"):
            row[name] = _opt_int(record.get(name), name)
        for name in ("shooting_radius", "speed_ratio", "pursuer_payoff", "evader_payoff",
                     "steering_cost_pursuer", "steering_cost_evader"):
            row[name] = _opt_float(record.get(name), name)
        return row

    def episodes(self, run_id: str | Sequence[str], eval_set: str | None = None) -> pd.DataFrame:
        """Per-episode records (columns ``EPISODE_COLUMNS``) ordered by run, eval set, index.

        List columns come back as lists, ``sigma_*`` as float32 arrays, ``extra`` as dicts.
        """
        ids = [run_id] if isinstance(run_id, str) else list(run_id)
        for one in ids:
            self._require_run(one)
        stmt = sa.select(*(getattr(Episode, c) for c in EPISODE_COLUMNS)).where(Episode.run_id.in_(ids))
        if eval_set is not None:
            stmt = stmt.where(Episode.eval_set == str(eval_set))
        stmt = stmt.order_by(Episode.run_id, Episode.eval_set, Episode.episode_index)
        rows = []
        for r in self._read(stmt):
            row = dict(r)
            row["sigma_pursuer"] = decode_series(row["sigma_pursuer"])
            row["sigma_evader"] = decode_series(row["sigma_evader"])
            rows.append(row)
        return _typed(
            pd.DataFrame(rows, columns=EPISODE_COLUMNS),
            ints=["episode_index", "seed", "length", "queries"],
            floats=["shooting_radius", "speed_ratio", "pursuer_payoff", "evader_payoff",
                    "steering_cost_pursuer", "steering_cost_evader"],
        )

    def eval_sets(self, run_id: str) -> pd.DataFrame:
        """The run's evaluation sets with their episode counts."""
        stmt = (
            sa.select(Episode.eval_set, sa.func.count().label("episodes"))
            .where(Episode.run_id == run_id).group_by(Episode.eval_set).order_by(Episode.eval_set)
        )
        return _typed(pd.DataFrame(self._read(stmt), columns=["eval_set", "episodes"]), ints=["episodes"])

    def all_eval_sets(self) -> pd.DataFrame:
        """Every run's evaluation sets: columns run_id, eval_set, episodes, ordered by run and set."""
        stmt = (
            sa.select(Episode.run_id, Episode.eval_set, sa.func.count().label("episodes"))
            .group_by(Episode.run_id, Episode.eval_set).order_by(Episode.run_id, Episode.eval_set)
        )
        return _typed(pd.DataFrame(self._read(stmt), columns=["run_id", "eval_set", "episodes"]), ints=["episodes"])

    def delete_eval_sets(self, sets: Iterable[tuple[str, str]]) -> int:
        """Delete the episode records of each (run id, eval set) in ``sets``, in one transaction;
        returns how many records were deleted."""
        pairs = [(str(run_id), str(eval_set)) for run_id, eval_set in sets]

        def write(session: Session) -> int:
            return sum(session.execute(sa.delete(Episode).where(Episode.run_id == run_id, Episode.eval_set == eval_set)
                                       ).rowcount for run_id, eval_set in pairs)

        return self._write(write) if pairs else 0

    # -- artifacts ------------------------------------------------------------------------

    def add_artifact(
        self, run_id: str, *, kind: str, path: str, sha256: str, size: int, step: int | None = None
    ) -> None:
        """Record (or update, for the same path) a file of a run; ``path`` is relative to
        :attr:`artifacts_dir`, POSIX style. Checkpoints go through :mod:`checkpoints`."""
        if Path(path).is_absolute() or ".." in Path(path).parts:
            raise UsageError(f"artifact path {path!r} must be relative to the artifacts folder")
        now = utcnow()

        def write(session: Session) -> None:
            found = session.execute(
                sa.select(Artifact).where(Artifact.run_id == run_id, Artifact.path == path)
            ).scalar_one_or_none()
            if found is None:
                session.add(Artifact(run_id=run_id, kind=kind, path=path, sha256=sha256, size=size,
                                     step=step, created_at=now))
            else:
                found.kind, found.sha256, found.size, found.step, found.created_at = kind, sha256, size, step, now

        try:
            self._write(write)
        except IntegrityError:
            self._require_run(run_id)
            raise

    def save_checkpoint(self, run_id: str, obj: Any, *, step: int | None = None, name: str | None = None,
                        keep_last: int | None = None):
        """:func:`checkpoints.save_checkpoint` into this store."""

        return save_checkpoint(self, run_id, obj, step=step, name=name, keep_last=keep_last)

    def load_checkpoint(self, run_id: str, *, step: int | None = None, name: str | None = None,
                        map_location: Any = "cpu") -> Any:
        """:func:`checkpoints.load_checkpoint` from this store (sha256-verified, weights only)."""

        return load_checkpoint(self, run_id, step=step, name=name, map_location=map_location)

    def load_resume_state(self, run_id: str, *, map_location: Any = "cpu") -> Any:
        """The run's whole training state, the checkpoint training writes as ``resume.pt``."""

        return self.load_checkpoint(run_id, name=RESUME_NAME, map_location=map_location)

    def remove_artifact(self, run_id: str, path: str) -> None:
        """Forget an artifact row and delete its file (if still there)."""
        self._write(lambda s: s.execute(
            sa.delete(Artifact).where(Artifact.run_id == run_id, Artifact.path == path)))
        (self.artifacts_dir / path).unlink(missing_ok=True)

    def artifacts(self, run_id: str, kind: str | None = None) -> pd.DataFrame:
        """The run's files (columns ``ARTIFACT_COLUMNS``; ``file`` is the absolute path),
        ordered by step then time of writing."""
        stmt = sa.select(*(getattr(Artifact, c) for c in ARTIFACT_COLUMNS if c != "file")).where(
            Artifact.run_id == run_id
        )
        if kind is not None:
            stmt = stmt.where(Artifact.kind == kind)
        stmt = stmt.order_by(sa.func.coalesce(Artifact.step, -1), Artifact.created_at, Artifact.id)
        rows = [{**r, "file": str(self.artifacts_dir / r["path"])} for r in self._read(stmt)]
        frame = _typed(pd.DataFrame(rows, columns=ARTIFACT_COLUMNS), ints=["size", "step"])
        return _time_frame(frame, ["created_at"])

