"""Bundles: runs moved between stores (``peecctl export`` / ``peecctl import``).

A bundle is a SQLite file with the store's own schema, holding only the exported runs: their
experiments, run records (config, provenance), params, curves, every stored episode set
(held-out, panel, cross-play, sensitivity) and artifact rows. With checkpoints, one extra
table, ``bundle_files (path, sha256, data)``, holds the checkpoint files themselves, so the
bundle is one self-contained file. Any store file is also a bundle: ``peecctl import`` reads a
whole ``runs.db`` (an older revision is migrated, on a copy, first).

Two things make a bundle small enough to keep in git (``peecctl reproduce --export``): the
per-step series of an episode (``sigma_pursuer``, ``sigma_evader`` and ``extra``: about 15 KB of
the 16 KB an episode takes) can be left out, all of them or all but the sets that an analysis reads
(``keep_series``); so can each query's step and distance (``query_steps``, ``query_distances``: the
inputs of C_gap and D_comm alone; ``keep_queries``); and a name ending ``.gz`` writes the file
gzip-compressed (``peecctl import`` reads both). The series and the query lists are a level of
detail, not a result: a run's fingerprint leaves them out, so a copy without them and one with them
are the same run to ``peecctl import``.

The same runs export to the same bytes: rows go in a fixed order (runs by id, each run's rows
in the order its store wrote them), the ids of rows are renumbered in that order, and nothing
of the export itself (time, host, path) is written; a bundle committed to git changes only
when its runs do.

Import merges a bundle into a store in one transaction: run ids are kept; a run that is
already there with the same content is left as it is (importing twice changes nothing); a run
whose id is there with other content is refused, by name, and nothing is written.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import math
import os
import shutil
import sqlite3
import tempfile
from collections.abc import Collection, Mapping, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from peecctl.core.foundation.errors import PeecError, UsageError
from peecctl.core.store.engine import display_url
from peecctl.core.store.models import Artifact, Episode, Experiment, Metric, Param, Run, RunStatus
from peecctl.core.store.schema import schema_state, upgrade

#: The extra table of a bundle with checkpoints: each file's path (as in ``artifacts.path``), hash and bytes.
FILES_TABLE = sa.Table(
    "bundle_files", sa.MetaData(),
    sa.Column("path", sa.String(1000), primary_key=True),
    sa.Column("sha256", sa.String(64), nullable=False),
    sa.Column("data", sa.LargeBinary(), nullable=False),
)
#: A run's rows besides its record, in the order a bundle holds them (the order the store wrote them).
RUN_ROWS = (Param, Metric, Episode, Artifact)
_ORDER = {Param: (Param.key,), Metric: (Metric.id,), Episode: (Episode.id,), Artifact: (Artifact.id,)}
_SQLITE_MAGIC = b"SQLite format 3\x00"
_GZIP_MAGIC = b"\x1f\x8b"
#: The episode columns that hold per-step series (see the module docstring).
SERIES_COLUMNS = ("sigma_pursuer", "sigma_evader", "extra")
#: The episode columns that list each query's step and distance: what C_gap and D_comm read, nothing else.
QUERY_COLUMNS = ("query_steps", "query_distances")


def _columns(model, *, drop_id: bool = True) -> list[sa.Column]:
    return [c for c in model.__table__.columns if not (drop_id and c.name == "id" and model is not Run)]


def _select_rows(conn: Connection, model, run_id: str) -> list[dict]:
    cols = _columns(model)
    stmt = sa.select(*cols).where(model.run_id == run_id).order_by(*_ORDER[model])
    return [dict(r) for r in conn.execute(stmt).mappings()]


def _run_record(conn: Connection, run_id: str) -> dict:
    stmt = (sa.select(*_columns(Run), Experiment.name.label("experiment"))
            .join(Experiment, Run.experiment_id == Experiment.id).where(Run.id == run_id))
    return dict(conn.execute(stmt).mappings().one())


def _plain(value: Any) -> Any:
    if isinstance(value, datetime):
        return value.isoformat()
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value).hex()
    if isinstance(value, float):
        return None if math.isnan(value) else repr(value)
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def run_fingerprint(conn: Connection, run_id: str) -> str:
    """A sha256 of everything a bundle carries of one run, the same in every store that holds it."""
    record = _run_record(conn, run_id)
    record.pop("experiment_id")
    left_out = {"run_id", *SERIES_COLUMNS, *QUERY_COLUMNS}
    content = {"run": record, **{m.__tablename__: [{k: v for k, v in row.items() if k not in left_out}
                                                 for row in _select_rows(conn, m, run_id)] for m in RUN_ROWS}}
    return hashlib.sha256(json.dumps(_plain(content), sort_keys=True).encode()).hexdigest()


# -- export ------------------------------------------------------------------------------------------


def export_bundle(store, run_ids: Sequence[str], out: str | os.PathLike, *, with_checkpoints: bool = False,
                  keep_series: Collection[tuple[str, str]] | None = None,
                  keep_queries: Collection[tuple[str, str]] | None = None) -> dict:
    """Write the runs (ids) into a new bundle at ``out`` (replaced atomically if it exists;
    gzip-compressed when its name ends ``.gz``); returns what was written: ``file``, ``runs``,
    ``bytes``, ``checkpoints``, ``series_sets`` (the episode sets written with their series).

    ``keep_series``: the ``(run id, eval set)`` pairs whose episodes keep their per-step series
    (:data:`SERIES_COLUMNS`); every other episode is written without them. None keeps them all.
    ``keep_queries``: the same for the query lists (:data:`QUERY_COLUMNS`); a set without them has
    no C_gap or D_comm, every other metric as before."""
    out = Path(out).expanduser().absolute()
    if out.is_dir():
        raise UsageError(f"--out {out} is a folder; give a file name such as {out / 'runs.bundle.db'}")
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: folder {out.parent} does not exist; create it first")
    ids = sorted(dict.fromkeys(run_ids))
    if not ids:
        raise UsageError("nothing to export: name runs or an experiment with runs")
    with store.engine.connect() as source:
        records = [_run_record(source, run_id) for run_id in ids]
        running = [r for r in records if r["status"] == RunStatus.RUNNING.value]
        if running:
            r = running[0]
            raise UsageError(f"run {r['id']} ({r['name']}) is RUNNING: export it once it has ended "
                             f"(or `peecctl runs reap` a run whose process is gone)")
        rows = {m: [row for run_id in ids for row in _select_rows(source, m, run_id)] for m in RUN_ROWS}
        for columns, keep in ((SERIES_COLUMNS, keep_series), (QUERY_COLUMNS, keep_queries)):
            if keep is not None:
                _drop(rows[Episode], columns, set(keep))
        experiments = sorted({r["experiment"] for r in records})
        created = dict(source.execute(sa.select(Experiment.name, Experiment.created_at)
                                      .where(Experiment.name.in_(experiments))).all())
    files = []
    if with_checkpoints:
        for row in rows[Artifact]:
            if row["kind"] != "checkpoint":
                continue
            data = _read_verified(store.artifacts_dir / row["path"], row["sha256"], row["run_id"])
            files.append({"path": row["path"], "sha256": row["sha256"], "data": data})

    fd, tmp_name = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    tmp.unlink()
    try:
        url = f"sqlite:///{tmp}"
        upgrade(url)  # the store's schema at this peecctl's head, exactly as a new runs.db
        engine = sa.create_engine(url)
        try:
            with engine.begin() as bundle:
                ids_of = {}
                for number, name in enumerate(experiments, start=1):
                    bundle.execute(sa.insert(Experiment).values(id=number, name=name, created_at=created[name],
                                                                deleted=False))
                    ids_of[name] = number
                for record in records:
                    run = {k: v for k, v in record.items() if k != "experiment"}
                    run["experiment_id"] = ids_of[record["experiment"]]
                    run["retry_of"] = run["retry_of"] if run["retry_of"] in ids else None
                    bundle.execute(sa.insert(Run).values(**run))
                for model in RUN_ROWS:
                    if rows[model]:
                        bundle.execute(sa.insert(model), rows[model])
                if files:
                    FILES_TABLE.create(bundle)
                    bundle.execute(sa.insert(FILES_TABLE), sorted(files, key=lambda f: f["path"]))
        finally:
            engine.dispose()
        with sqlite3.connect(tmp, isolation_level=None) as connection:  # one plain file, no -wal, no free pages
            connection.execute("PRAGMA journal_mode = DELETE")
            connection.execute("VACUUM")
        connection.close()
        if out.name.endswith(".gz"):
            packed = Path(f"{tmp}.gz")
            _gzip(tmp, packed)
            os.replace(packed, out)
        else:
            os.replace(tmp, out)
    finally:
        for leftover in (tmp, Path(f"{tmp}-wal"), Path(f"{tmp}-shm"), Path(f"{tmp}.gz")):
            leftover.unlink(missing_ok=True)
    series = sorted({(r["run_id"], r["eval_set"]) for r in rows[Episode] if r["sigma_pursuer"] is not None
                     or r["sigma_evader"] is not None or r["extra"] is not None})
    queries = sorted({(r["run_id"], r["eval_set"]) for r in rows[Episode] if r["query_steps"] is not None
                      or r["query_distances"] is not None})
    return {"file": str(out), "runs": ids, "bytes": out.stat().st_size, "checkpoints": len(files),
            "series_sets": [list(pair) for pair in series], "query_sets": [list(pair) for pair in queries]}


def _drop(episodes: list[dict], columns: Sequence[str], keep: set[tuple[str, str]]) -> None:
    for row in episodes:
        if (row["run_id"], row["eval_set"]) not in keep:
            row.update(dict.fromkeys(columns))


def _gzip(source: Path, target: Path) -> None:
    """``source`` gzip-compressed into ``target``, with no name or time in the header (the same bytes each time)."""
    with source.open("rb") as raw, target.open("wb") as handle, \
            gzip.GzipFile(filename="", mode="wb", fileobj=handle, compresslevel=9, mtime=0) as packed:
        shutil.copyfileobj(raw, packed, length=1 << 20)


def _read_verified(file: Path, sha256: str, run_id: str) -> bytes:
    try:
        data = file.read_bytes()
    except OSError:
        raise UsageError(f"run {run_id}: checkpoint {file} is missing; export without --with-checkpoints, "
                         "or from the store that has it") from None
    if hashlib.sha256(data).hexdigest() != sha256:
        raise UsageError(f"run {run_id}: checkpoint {file} does not match its recorded sha256; it was changed "
                         "after it was written")
    return data


# -- import ------------------------------------------------------------------------------------------


def _open_bundle(path: Path, workdir: Path) -> sa.Engine:
    """A copy of the bundle in ``workdir``, checked and migrated to this peecctl's schema."""
    if not path.is_file():
        raise UsageError(f"no bundle at {path}: give the file `peecctl export --out` wrote")
    copy = workdir / "bundle.db"
    with path.open("rb") as handle:
        head = handle.read(16)
    if head.startswith(_GZIP_MAGIC):
        try:
            with gzip.open(path, "rb") as packed, copy.open("wb") as plain:
                shutil.copyfileobj(packed, plain, length=1 << 20)
        except (OSError, EOFError, gzip.BadGzipFile) as exc:
            raise UsageError(f"{path} is damaged or truncated ({exc}); export it again") from None
        with copy.open("rb") as handle:
            head = handle.read(16)
    else:
        shutil.copyfile(path, copy)
    if head != _SQLITE_MAGIC:
        raise UsageError(f"{path} is not a peecctl bundle (not a SQLite file)")
    try:
        with sqlite3.connect(copy) as connection:
            verdict = connection.execute("PRAGMA integrity_check").fetchone()[0]
        connection.close()
    except sqlite3.DatabaseError as exc:
        raise UsageError(f"{path} is damaged or truncated ({exc}); export it again") from None
    if verdict != "ok":
        raise UsageError(f"{path} is damaged or truncated ({verdict}); export it again")
    url = f"sqlite:///{copy}"
    engine = sa.create_engine(url)
    try:
        state = schema_state(engine, url)
        if state.state == "behind":
            engine.dispose()
            upgrade(url)
            engine = sa.create_engine(url)
            state = schema_state(engine, url)
    except PeecError:
        engine.dispose()
        raise UsageError(f"{path} is damaged or truncated: export it again") from None
    if state.state == "ahead":
        engine.dispose()
        raise UsageError(f"{path} was written by a newer peecctl (schema version {state.revision}, this one "
                         f"knows up to {state.head}): upgrade peecctl to import it")
    if state.state != "current":
        engine.dispose()
        raise UsageError(f"{path} is not a peecctl bundle (no peecctl tables): give the file `peecctl export` wrote")
    return engine


def import_bundle(store, path: str | os.PathLike) -> list[dict]:
    """Merge the bundle's runs into ``store`` (see the module docstring); one row per run:
    ``id``, ``name``, ``experiment``, ``imported`` (False: it was there already, the same)."""
    path = Path(path).expanduser().absolute()
    with tempfile.TemporaryDirectory(prefix="peecctl-import-") as workdir:
        engine = _open_bundle(path, Path(workdir))
        try:
            with engine.connect() as bundle:
                ids = [r for (r,) in bundle.execute(sa.select(Run.id).order_by(Run.id))]
                if not ids:
                    raise UsageError(f"{path} holds no runs")
                records = {run_id: _run_record(bundle, run_id) for run_id in ids}
                fingerprints = {run_id: run_fingerprint(bundle, run_id) for run_id in ids}
                rows = {run_id: {m: _select_rows(bundle, m, run_id) for m in RUN_ROWS} for run_id in ids}
                has_files = sa.inspect(bundle).has_table(FILES_TABLE.name)
                files = {r.path: (r.sha256, r.data) for r in bundle.execute(sa.select(FILES_TABLE))} if has_files else {}
                experiments = dict(bundle.execute(sa.select(Experiment.name, Experiment.created_at)).all())
        finally:
            engine.dispose()
    return _merge(store, path, ids, records, fingerprints, rows, files, experiments)


def _merge(store, path: Path, ids, records, fingerprints, rows, files, experiments) -> list[dict]:
    with store.engine.connect() as target:
        present = {r for (r,) in target.execute(sa.select(Run.id).where(Run.id.in_(ids)))}
        for run_id in sorted(present):
            if run_fingerprint(target, run_id) != fingerprints[run_id]:
                record = records[run_id]
                raise UsageError(f"run {run_id} ({record['name']}) is in {display_url(store.url)} with other "
                                 f"content than in {path.name}: nothing imported; remove it there "
                                 f"(`peecctl runs rm {run_id} --purge`) or import into another store")
    new = [run_id for run_id in ids if run_id not in present]
    written = _write_files(store, [row for run_id in new for row in rows[run_id][Artifact]], files)
    try:
        def write(session) -> None:
            for run_id in new:
                record = dict(records[run_id])
                run = {k: v for k, v in record.items() if k != "experiment"}
                run["experiment_id"] = _experiment_id(session, record["experiment"], experiments)
                if run["retry_of"] is not None and run["retry_of"] not in ids and not session.get(Run, run["retry_of"]):
                    run["retry_of"] = None
                session.execute(sa.insert(Run).values(**run))
                session.flush()
                for model in RUN_ROWS:
                    if rows[run_id][model]:
                        session.execute(sa.insert(model), rows[run_id][model])

        store._write(write)
    except BaseException:
        for file in written:
            file.unlink(missing_ok=True)
        raise
    return [{"id": run_id, "name": records[run_id]["name"], "experiment": records[run_id]["experiment"],
             "imported": run_id in new} for run_id in ids]


def _experiment_id(session, name: str, created: Mapping[str, datetime]) -> int:
    found = session.execute(sa.select(Experiment).where(Experiment.name == name)).scalar_one_or_none()
    if found is None:
        found = Experiment(name=name, created_at=created[name], deleted=False)
        session.add(found)
        session.flush()
    elif found.deleted:
        found.deleted = False
    return found.id


def _write_files(store, artifacts: Sequence[Mapping], files: Mapping[str, tuple[str, bytes]]) -> list[Path]:
    """The bundle's checkpoint files of the new runs, into the store's artifacts folder; the files
    this call created (removed again if the import fails)."""
    written: list[Path] = []
    try:
        for row in artifacts:
            if row["path"] not in files:
                continue
            sha256, data = files[row["path"]]
            if hashlib.sha256(data).hexdigest() != sha256 or sha256 != row["sha256"]:
                raise UsageError(f"the bundle's copy of {row['path']} does not match its sha256: export it again")
            target = store.artifacts_dir / row["path"]
            if target.exists():
                if hashlib.sha256(target.read_bytes()).hexdigest() != sha256:
                    raise UsageError(f"{target} exists with other content; move it away or import into another store")
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_name(f".{target.name}.import")
            tmp.write_bytes(data)
            os.replace(tmp, target)
            written.append(target)
    except BaseException:
        for file in written:
            file.unlink(missing_ok=True)
        raise
    return written
