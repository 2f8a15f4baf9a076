"""Writes wait for and retry through another writer's lock instead of failing."""

from __future__ import annotations

import sqlite3
import threading
import time

import pytest
from sqlalchemy.exc import OperationalError

from peecctl.core.foundation.errors import StoreError
from peecctl.core.store.engine import is_locked_error, retry_on_locked


def _locked() -> OperationalError:
    return OperationalError("INSERT ...", {}, sqlite3.OperationalError("database is locked"))


def test_a_write_waits_while_another_process_holds_the_write_lock(store, db_path):
    run_id = store.create_run("shadow")
    holder = sqlite3.connect(db_path, isolation_level=None, check_same_thread=False)
    holder.execute("BEGIN IMMEDIATE")  # another writer's long transaction
    releaser = threading.Timer(0.4, holder.execute, args=("COMMIT",))
    releaser.start()
    started = time.monotonic()
    store.log_metric(run_id, "loss", 1.0, step=0)
    waited = time.monotonic() - started
    releaser.join()
    holder.close()
    assert waited >= 0.35
    assert store.metrics(run_id)["value"].tolist() == [1.0]


def test_retry_on_locked_reruns_the_transaction_until_the_lock_is_free():
    calls = []

    def transaction():
        calls.append(1)
        if len(calls) < 3:
            raise _locked()
        return "committed"

    assert retry_on_locked(transaction, base_delay=0.001) == "committed"
    assert len(calls) == 3


def test_retry_on_locked_gives_up_with_a_store_error_and_passes_other_errors_through():
    with pytest.raises(StoreError, match="stayed locked through 3 attempts"):
        retry_on_locked(lambda: (_ for _ in ()).throw(_locked()), retries=2, base_delay=0.001)
    other = OperationalError("SELECT", {}, sqlite3.OperationalError("no such table: runs"))
    calls = []

    def broken():
        calls.append(1)
        raise other

    with pytest.raises(OperationalError, match="no such table"):
        retry_on_locked(broken, base_delay=0.001)
    assert len(calls) == 1
    assert is_locked_error(_locked()) and not is_locked_error(other)
