"""The experiment store: runs.db (SQLite or any SQLAlchemy database) through one Python API.

See docs/store.md for the schema and how to move runs.db between machines.
"""

from peecctl.core.foundation.errors import (
    AmbiguousRun,
    CheckpointError,
    DatabaseMissing,
    RunNotFound,
    RunStillRunning,
    SchemaVersionError,
    StoreError,
    StoreUnavailable,
)
from peecctl.core.store.checkpoints import (
    CheckpointInfo,
    file_sha256,
    find_checkpoint,
    load_checkpoint,
    load_verified,
    save_checkpoint,
    write_atomic,
)
from peecctl.core.store.engine import resolve_url
from peecctl.core.store.lifecycle import HEARTBEAT_INTERVAL_S, REAP_GRACE_S, RunRecorder
from peecctl.core.store.models import RunStatus
from peecctl.core.store.schema import head_revision, upgrade
from peecctl.core.store.store import Store

__all__ = [
    "HEARTBEAT_INTERVAL_S",
    "REAP_GRACE_S",
    "AmbiguousRun",
    "CheckpointError",
    "CheckpointInfo",
    "DatabaseMissing",
    "RunNotFound",
    "RunRecorder",
    "RunStillRunning",
    "RunStatus",
    "SchemaVersionError",
    "Store",
    "StoreError",
    "StoreUnavailable",
    "file_sha256",
    "find_checkpoint",
    "head_revision",
    "load_checkpoint",
    "load_verified",
    "resolve_url",
    "save_checkpoint",
    "upgrade",
    "write_atomic",
]
