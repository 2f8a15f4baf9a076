"""Whether a RUNNING run's process is gone: this host's pids (and pid reuse), other hosts, and
Store.release_run, which frees a run whose process is gone so that it can be resumed."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from datetime import timedelta
from pathlib import Path

import pytest
import sqlalchemy as sa

from peecctl.core.foundation.errors import RunStillRunning
from peecctl.core.store.models import Run
from peecctl.core.store.processes import (
    PID_REUSE_SLACK_S,
    ProcessState,
    pid_alive,
    process_started_at,
    run_process_state,
)
from peecctl.core.store.store import utcnow

HOST = socket.gethostname()
HAS_PROC = Path("/proc/self/stat").exists()


def dead_pid() -> int:
    """The pid of a process that has exited and been waited for."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


@pytest.fixture
def sleeper():
    """A live process that is not the run's: started now, long after any old heartbeat."""
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield child
    child.kill()
    child.wait()


def _set(store, run_id, **values) -> None:
    with store.engine.begin() as conn:
        conn.execute(sa.update(Run).where(Run.id == run_id).values(**values))


def test_this_process_is_alive_a_waited_for_child_is_gone_another_host_is_elsewhere():
    now = utcnow()
    assert run_process_state(HOST, os.getpid(), now) is ProcessState.ALIVE
    gone = dead_pid()
    assert not pid_alive(gone)
    assert run_process_state(HOST, gone, now) is ProcessState.GONE
    assert run_process_state(HOST + "-other", gone, now) is ProcessState.ELSEWHERE
    assert run_process_state(HOST + "-other", os.getpid(), now) is ProcessState.ELSEWHERE
    assert run_process_state(None, os.getpid(), now) is ProcessState.ELSEWHERE
    assert run_process_state(HOST, None, now) is ProcessState.ELSEWHERE


@pytest.mark.skipif(not HAS_PROC, reason="process start times come from /proc")
def test_a_live_pid_that_started_after_the_last_heartbeat_is_a_reused_pid(sleeper):
    started = process_started_at(sleeper.pid)
    now = utcnow()
    assert now - timedelta(seconds=30) < started <= now
    # the run's process stamped its last heartbeat, then died; the system gave its pid to `sleeper`
    before = started - timedelta(seconds=PID_REUSE_SLACK_S + 1)
    assert run_process_state(HOST, sleeper.pid, before) is ProcessState.GONE
    # a heartbeat after the process started: it is the run's own process, alive
    assert run_process_state(HOST, sleeper.pid, started + timedelta(seconds=1)) is ProcessState.ALIVE


def test_release_run_fails_a_running_run_whose_process_is_gone(store):
    run_id = store.create_run("shadow", name="k1")
    pid = dead_pid()
    _set(store, run_id, pid=pid)
    beat = store.run(run_id)["heartbeat_at"].isoformat(timespec="seconds")
    note = store.release_run(run_id)
    gone = f"its process {pid} on {HOST} is gone (last heartbeat {beat} UTC)"
    assert note == f"run {run_id} (k1) was RUNNING, but {gone}: marked it FAILED"
    record = store.run(run_id)
    assert (record["status"], record["error"]) == ("FAILED", gone) and record["ended_at"] is not None
    assert store.release_run(run_id) is None  # not RUNNING any more: nothing to free


@pytest.mark.skipif(not HAS_PROC, reason="process start times come from /proc")
def test_release_run_sees_through_a_reused_pid(store, sleeper):
    run_id = store.create_run("shadow", name="k1")
    _set(store, run_id, pid=sleeper.pid, heartbeat_at=utcnow() - timedelta(minutes=5))
    assert store.release_run(run_id).endswith(": marked it FAILED")
    assert store.run(run_id)["status"] == "FAILED"


def test_release_run_refuses_a_live_local_process_and_leaves_the_run(store):
    run_id = store.create_run("shadow", name="k1")  # this process: alive
    with pytest.raises(RunStillRunning) as err:
        store.release_run(run_id)
    pid = os.getpid()
    assert str(err.value) == (
        f"run {run_id} (k1) is RUNNING in process {pid} on {HOST} (this host), which is alive: stop it with "
        f"`kill {pid}` (the run then ends KILLED), then resume it; `peecctl runs reap` leaves a "
        "run alone while its process lives")
    assert store.run(run_id)["status"] == "RUNNING"


def test_release_run_refuses_a_run_of_another_host_and_names_the_grace_that_frees_it(store, db_path):
    run_id = store.create_run("shadow", name="k1")
    _set(store, run_id, host="gpu-box", pid=4242, heartbeat_at=utcnow() - timedelta(seconds=600))
    with pytest.raises(RunStillRunning) as err:
        store.release_run(run_id)
    text = str(err.value)
    age = 600 if "heartbeat 600 s ago" in text else 601  # a second may pass between the two clocks
    assert text == (
        f"run {run_id} (k1) is RUNNING on host gpu-box (pid 4242, last heartbeat {age} s ago), which this host "
        f"cannot check: stop it there, or once that process is gone release it with "
        f"`peecctl runs reap --grace {age} --db {db_path}`, then resume it")
    assert store.run(run_id)["status"] == "RUNNING"
    assert store.reap(900) == []  # another host keeps its grace ...
    assert [r["id"] for r in store.reap(age)] == [run_id]  # ... and the grace named frees it
