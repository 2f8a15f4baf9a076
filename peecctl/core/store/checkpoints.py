"""Checkpoints: written atomically, recorded with their sha256, loaded only if the hash matches.

A checkpoint is ``torch.save`` of a plain object (state dicts, tensors, numbers, strings,
lists, dicts) at ``<artifacts>/<run id>/<name>``. Writing goes to a temporary file in the same
folder, is flushed to disk (fsync), hashed, and renamed over the target (``os.replace`` is
atomic), so a process killed mid-write leaves the previous file whole; the temp file it leaves
behind is removed by the next save of that name. Only then is the artifact row written.

Names default to ``step-<step>.pt``, one file a step, so a row always points at a complete
file: a crash between the rename and the row leaves a new file no row names, never a row whose
file changed. Reusing one name (``name="latest.pt"``) has that small window; such a file is
refused on load with the hash mismatch error rather than loaded unverified.

Loading verifies the sha256 first, then ``torch.load(weights_only=True)``, which cannot run
code from the file.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd

from peecctl.core.foundation.errors import CheckpointError, UsageError

if TYPE_CHECKING:
    from peecctl.core.store.store import Store

CHECKPOINT_KIND = "checkpoint"
RESUME_NAME = "resume.pt"  # the whole training state, from which `train --resume` continues
_CHUNK = 1 << 20


@dataclass(frozen=True)
class CheckpointInfo:
    """A recorded checkpoint: ``path`` relative to the artifacts folder, ``file`` absolute."""

    run_id: str
    path: str
    file: Path
    sha256: str
    size: int
    step: int | None


def file_sha256(path: str | os.PathLike) -> str:
    """The sha256 of a file's bytes, hex."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_CHUNK), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _fsync_dir(folder: Path) -> None:
    # The rename is durable only once the folder's entry is on disk; not possible everywhere.
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _temp_prefix(name: str) -> str:
    return f".{name}."


def write_atomic(obj: Any, path: str | os.PathLike) -> tuple[str, int]:
    """``torch.save(obj)`` to ``path`` so that ``path`` is always the old or the new file, whole.

    Returns (sha256, size in bytes) of what was written.
    """
    # lazy: store commands that read no checkpoint start without torch
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in path.parent.glob(f"{_temp_prefix(path.name)}*.tmp"):  # left by a killed write
        stale.unlink(missing_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=_temp_prefix(path.name), suffix=".tmp", dir=path.parent)
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        sha256, size = file_sha256(tmp), tmp.stat().st_size
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return sha256, size


def _checkpoint_name(step: int | None, name: str | None) -> str:
    if name is None:
        return "latest.pt" if step is None else f"step-{int(step):08d}.pt"
    if not name or name in (".", "..") or "/" in name or "\\" in name or name.startswith("."):
        raise UsageError(f"checkpoint name {name!r} must be a plain file name such as best.pt")
    return name


def save_checkpoint(
    store: Store,
    run_id: str,
    obj: Any,
    *,
    step: int | None = None,
    name: str | None = None,
    keep_last: int | None = None,
) -> CheckpointInfo:
    """Write ``obj`` as a checkpoint of ``run_id`` and record it (kind "checkpoint").

    ``name`` defaults to ``step-<step>.pt`` (``latest.pt`` without a step). ``keep_last=k``
    then deletes all but the newest ``k`` checkpoints of the run (rows first, then files).
    """
    if keep_last is not None and keep_last < 1:
        raise UsageError("keep_last must be at least 1")
    store._require_run(run_id)
    filename = _checkpoint_name(step, name)
    rel = f"{run_id}/{filename}"
    file = store.artifacts_dir / rel
    try:
        sha256, size = write_atomic(obj, file)
    except OSError as exc:
        raise CheckpointError(f"cannot write checkpoint {file}: {exc.strerror or exc}") from None
    store.add_artifact(run_id, kind=CHECKPOINT_KIND, path=rel, sha256=sha256, size=size, step=step)
    if keep_last is not None:
        recorded = store.artifacts(run_id, kind=CHECKPOINT_KIND)
        for old in recorded["path"].iloc[:-keep_last] if len(recorded) > keep_last else []:
            if old != rel:
                store.remove_artifact(run_id, old)
    return CheckpointInfo(run_id, rel, file, sha256, size, step)


def find_checkpoint(store: Store, run_id: str, *, step: int | None = None, name: str | None = None) -> CheckpointInfo:
    """The recorded checkpoint of ``run_id`` with that ``name`` or ``step``; by default the one
    with the largest step (the last written among equals)."""
    store._require_run(run_id)
    recorded = store.artifacts(run_id, kind=CHECKPOINT_KIND)
    if name is not None:
        recorded = recorded[recorded["path"] == f"{run_id}/{name}"]
    if step is not None:
        recorded = recorded[recorded["step"] == step]
    if not len(recorded):
        what = " ".join(p for p in (f"named {name}" if name else "", f"at step {step}" if step is not None else "") if p)
        raise CheckpointError(f"run {run_id} has no checkpoint{' ' + what if what else ''}")
    row = recorded.iloc[-1]
    step_value = None if pd.isna(row["step"]) else int(row["step"])
    return CheckpointInfo(run_id, row["path"], Path(row["file"]), row["sha256"], int(row["size"]), step_value)


def load_verified(file: str | os.PathLike, sha256: str, *, map_location: Any = "cpu") -> Any:
    """``torch.load(file, weights_only=True)`` after checking the file's sha256 is ``sha256``."""
    # lazy: store commands that read no checkpoint start without torch
    import torch

    file = Path(file)
    if not file.is_file():
        raise CheckpointError(
            f"checkpoint file {file} is missing; if runs.db was moved, move its artifacts folder "
            "with it or point --artifacts at it"
        )
    actual = file_sha256(file)
    if actual != sha256:
        raise CheckpointError(
            f"checkpoint {file} does not match runs.db (sha256 {actual[:12]}... on disk, "
            f"{sha256[:12]}... recorded): it was changed or damaged after it was written; refusing to load it"
        )
    try:
        return torch.load(file, map_location=map_location, weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"cannot load checkpoint {file} with weights_only=True: {exc}") from None


def load_checkpoint(
    store: Store,
    run_id: str,
    *,
    step: int | None = None,
    name: str | None = None,
    map_location: Any = "cpu",
) -> Any:
    """The object of a recorded checkpoint (see :func:`find_checkpoint`), verified by sha256."""
    info = find_checkpoint(store, run_id, step=step, name=name)
    return load_verified(info.file, info.sha256, map_location=map_location)
