"""Run lifecycle: RUNNING -> FINISHED | FAILED | KILLED, heartbeats, and reaping dead runs."""

from __future__ import annotations

import os
import signal
import socket
import threading
import time
from datetime import timedelta

import pytest
import sqlalchemy as sa

from peecctl.core.foundation.errors import UsageError
from peecctl.core.store import RunStatus, Store
from peecctl.core.store.models import Run
from peecctl.core.store.store import utcnow


def _status(store: Store, run_id: str) -> tuple[str, str | None]:
    run = store.run(run_id)
    return run["status"], run["error"]


def _heartbeat_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("heartbeat-")]


def test_a_run_that_completes_is_finished(store):
    with store.start_run("shadow", heartbeat_interval=0) as run:
        assert _status(store, run.id) == ("RUNNING", None)
        run.log("loss", 1.0, step=0)
    assert _status(store, run.id) == ("FINISHED", None)
    assert run.status is RunStatus.FINISHED
    assert store.run(run.id)["ended_at"] >= store.run(run.id)["started_at"]


def test_an_exception_marks_the_run_failed_with_the_error_and_still_propagates(store):
    def train_step():
        raise RuntimeError("critic loss diverged: nan")

    with pytest.raises(RuntimeError, match="diverged"):
        with store.start_run("shadow", heartbeat_interval=0.05) as run:
            train_step()
    status, error = _status(store, run.id)
    assert status == "FAILED"
    assert error.splitlines()[0] == "RuntimeError: critic loss diverged: nan"
    assert "in train_step" in error  # the traceback is kept for the post-mortem
    assert _heartbeat_threads() == []


def test_keyboard_interrupt_marks_the_run_killed(store):
    with pytest.raises(KeyboardInterrupt):
        with store.start_run("shadow", heartbeat_interval=0, handle_signals=False) as run:
            raise KeyboardInterrupt
    assert _status(store, run.id) == ("KILLED", "stopped by SIGINT (KeyboardInterrupt)")


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_stop_signal_lets_the_loop_save_its_step_then_the_run_is_killed(store, signum):
    before = signal.getsignal(signum)
    saved_steps = []
    with store.start_run("shadow", heartbeat_interval=0) as run:
        for step in range(100):
            if step == 3:
                os.kill(os.getpid(), signum)  # arrives mid-step
            run.log("loss", float(step), step=step)
            saved_steps.append(step)
            if run.should_stop:
                break
    assert saved_steps == [0, 1, 2, 3]
    assert store.metrics(run.id)["step"].tolist() == [0, 1, 2, 3]
    assert _status(store, run.id) == ("KILLED", f"stopped by {signal.Signals(signum).name}")
    assert signal.getsignal(signum) is before  # the handlers are put back


def test_a_second_stop_signal_does_not_wait_for_the_loop(store):
    with pytest.raises(KeyboardInterrupt):
        with store.start_run("shadow", heartbeat_interval=0) as run:
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # a loop that never checks should_stop
    assert _status(store, run.id)[0] == "KILLED"


def test_an_explicit_end_inside_the_block_is_kept(store):
    with store.start_run("shadow", heartbeat_interval=0) as run:
        run.end(RunStatus.FAILED, "evaluation found NaN payoffs")
    assert _status(store, run.id) == ("FAILED", "evaluation found NaN payoffs")


def test_the_heartbeat_thread_stamps_while_the_run_is_open(store):
    with store.start_run("shadow", heartbeat_interval=0.05) as run:
        started = store.run(run.id)["heartbeat_at"]
        time.sleep(0.4)
        beating = store.run(run.id)["heartbeat_at"]
        assert beating > started
        assert len(_heartbeat_threads()) == 1
    assert _heartbeat_threads() == []
    ended = store.run(run.id)
    time.sleep(0.15)
    assert store.run(run.id)["heartbeat_at"] == ended["heartbeat_at"]  # no beats after the end
    assert store.heartbeat(run.id) is False  # an ended run takes no heartbeat


CHILD_TRAINING = """
    import sys, time
    from peecctl.core.store import Store
    store = Store(sys.argv[1])
    with store.start_run("shadow", name="child", heartbeat_interval=0.1) as run:
        print(run.id, flush=True)
        for step in range(100_000):
            time.sleep(0.02)                       # the step's work
            run.log("loss", 1.0 / (step + 1), step=step)  # the step is saved
            if run.should_stop:
                run.log("stopped_at", float(step), step=step)
                break
"""


def test_sigterm_on_a_training_process_ends_its_run_killed_after_the_last_step_is_saved(store, db, run_python):
    child = run_python(CHILD_TRAINING, db)
    run_id = child.stdout.readline().strip()
    deadline = time.time() + 30
    while len(store.metrics(run_id)) < 5:
        assert time.time() < deadline and child.poll() is None, child.stderr.read()
        time.sleep(0.05)
    child.send_signal(signal.SIGTERM)
    _, stderr = child.communicate(timeout=30)
    assert child.returncode == 0, stderr
    assert "SIGTERM received" in stderr

    run = store.run(run_id)
    assert (run["status"], run["error"]) == ("KILLED", "stopped by SIGTERM")
    loss_steps = store.metrics(run_id, key="loss")["step"].tolist()
    assert loss_steps == list(range(len(loss_steps)))  # every step up to the signal, none lost
    stopped_at = store.metrics(run_id, key="stopped_at")
    assert stopped_at["step"].tolist() == [loss_steps[-1]]


CHILD_CRASH = """
    import os, sys
    from peecctl.core.store import Store
    store = Store(sys.argv[1])
    run = store.start_run("shadow", name="crashed", heartbeat_interval=0).start()
    print(run.id, flush=True)
    os._exit(9)  # dies without running any Python cleanup, like SIGKILL or an OOM kill
"""


def test_reap_fails_a_local_run_whose_process_is_gone_at_once(store, db, run_python):
    child = run_python(CHILD_CRASH, db)
    run_id = child.stdout.readline().strip()
    child.wait(timeout=30)
    assert child.returncode == 9
    assert _status(store, run_id) == ("RUNNING", None)  # a crash leaves it RUNNING ...

    reaped = store.reap(3600)  # ... until reap, which needs no grace for a pid of this host
    assert [r["id"] for r in reaped] == [run_id]
    status, error = _status(store, run_id)
    beat = store.run(run_id)["heartbeat_at"].isoformat(timespec="seconds")
    assert status == "FAILED"
    assert error == f"reaped: its process {child.pid} on {socket.gethostname()} is gone (last heartbeat {beat} UTC)"
    assert store.reap(0) == []  # reaping twice changes nothing


def test_reap_leaves_a_live_process_alone_and_judges_other_hosts_by_heartbeat(store):
    mine = store.create_run("shadow")  # this process: alive, however old its heartbeat
    remote = store.create_run("shadow")
    with store.engine.begin() as conn:
        conn.execute(sa.update(Run).where(Run.id == remote).values(host=socket.gethostname() + "-other"))
    reaped = store.reap(60, now=utcnow() + timedelta(hours=1))
    assert [r["id"] for r in reaped] == [remote]
    assert _status(store, mine) == ("RUNNING", None)
    assert _status(store, remote)[0] == "FAILED"


def test_a_killed_run_resumes_as_the_same_run_and_can_finish(store):
    with store.start_run("shadow", heartbeat_interval=0, device="cpu") as run:
        store.log_metrics(run.id, [{"key": "val/P_win", "step": s, "episode": s, "value": 0.1 * s} for s in (250, 500, 750)])
        run.save_checkpoint({"episodes_done": 500}, name="resume.pt")
        os.kill(os.getpid(), signal.SIGTERM)
        assert run.should_stop
    assert _status(store, run.id)[0] == "KILLED"

    assert store.load_resume_state(run.id) == {"episodes_done": 500}
    assert store.delete_metrics_after(run.id, episode=500) == 1  # episode 750 is trained again
    with store.resume_run(run.id, device="cuda", heartbeat_interval=0) as resumed:
        assert resumed.id == run.id
        record = store.run(run.id)
        assert (record["status"], record["error"], record["ended_at"], record["device"]) == ("RUNNING", None, None, "cuda")
        resumed.log("val/P_win", 0.9, step=750, episode=750)
    assert _status(store, run.id) == ("FINISHED", None)
    assert store.metrics(run.id)["episode"].tolist() == [250, 500, 750]
    assert store.runs()["id"].tolist() == [run.id]  # still one run


@pytest.mark.parametrize("status", ["RUNNING", "FINISHED"])
def test_only_a_killed_or_failed_run_resumes(store, status):
    run_id = store.create_run("shadow")
    if status != "RUNNING":
        store.end_run(run_id, status)
    with pytest.raises(UsageError, match=f"is {status}: only a KILLED or FAILED run can be resumed"):
        store.resume_run(run_id)


def test_starting_a_recorder_twice_still_restores_the_original_handler(store):
    before = signal.getsignal(signal.SIGTERM)
    run = store.start_run("shadow", heartbeat_interval=0)
    run.start()
    run.start()
    run.end()
    assert signal.getsignal(signal.SIGTERM) is before
    assert _status(store, run.id) == ("FINISHED", None)
