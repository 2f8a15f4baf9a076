"""Resume after a hard kill: `peecctl train --resume` and sweeps' `--resume` of a RUNNING run
whose process is gone (SIGKILL, out of memory), and the refusals while it may be alive."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from datetime import timedelta

import pytest
import sqlalchemy as sa

from peecctl.core.experiments.executors import plan_sweep, run_sweep, sweep_jobs
from peecctl.core.foundation.errors import RunStillRunning
from peecctl.core.store import Store
from peecctl.core.store.models import Run
from peecctl.core.store.store import utcnow
from tests.conftest import TINY_TRAINING
from tests.test_executors import EVAL, InlineExecutor, tiny

HOST = socket.gethostname()


@pytest.fixture
def db_path(tmp_path):
    return tmp_path / "runs.db"


@pytest.fixture
def store(db_path):
    with Store(db_path) as s:
        yield s


def _json(cli, *args):
    result = cli(*args, "--json")
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)
# Tiny, and validated every 4 episodes, so a run of 8 has one validation before the kill
# and one after; learning updates of every module happen on both sides of it.
ARGS = [a for s in [*TINY_TRAINING, "training.parallel_episodes=4", "training.validate_every=4",
                    "training.validation_episodes=2", "game.horizon=50",
                    "agents.pursuer.td3.warmup_steps=64", "agents.evader.td3.warmup_steps=64"]
        for a in ("--set", s)] + ["--episodes", "8", "--name", "k1"]

# `peecctl train` as a user runs it, made to hold still right after its first checkpoint
# (validation rows and resume.pt written), so that the SIGKILL lands there and not after the
# end on a fast machine or before the checkpoint on a slow one.
CHILD = """
import os, signal
from peecctl.core.learning.training import CoTraining
save = CoTraining.save
def save_then_hold(self, sink):
    save(self, sink)
    os.kill(os.getpid(), signal.SIGSTOP)
CoTraining.save = save_then_hold
from peecctl.cli import main
main()
"""


def _curve(store, run_id):
    rows = store.metrics(run_id)
    learned = rows[rows["key"].str.startswith(("validation/", "train/"))]  # not the wall-clock timings
    return learned[["key", "step", "episode", "value"]].reset_index(drop=True)


def _set(store, run_id, **values):
    with store.engine.begin() as conn:
        conn.execute(sa.update(Run).where(Run.id == run_id).values(**values))


def test_train_resume_right_after_sigkill_finishes_as_the_uninterrupted_run(cli, tmp_path):
    whole_db, killed_db = tmp_path / "whole.db", tmp_path / "killed.db"
    err = tmp_path / "child.err"
    with err.open("w") as stderr:
        child = subprocess.Popen([sys.executable, "-c", CHILD, "--db", str(killed_db), "train", "shadow", *ARGS],
                                 stdout=subprocess.DEVNULL, stderr=stderr)
    result = cli("--db", whole_db, "train", "shadow", *ARGS)  # the uninterrupted run, while the child starts
    assert result.exit_code == 0, result.output

    deadline = time.monotonic() + 120
    while not (waited := os.waitpid(child.pid, os.WUNTRACED | os.WNOHANG))[0]:
        if time.monotonic() > deadline:
            child.kill()
            pytest.fail("the child never reached its first checkpoint: " + err.read_text()[-2000:])
        time.sleep(0.02)
    assert os.WIFSTOPPED(waited[1]), err.read_text()[-2000:]
    child.send_signal(signal.SIGKILL)
    child.wait()

    store = Store(killed_db)
    (run_id,) = store.runs()["id"]
    record = store.run(run_id)
    assert (record["status"], record["pid"]) == ("RUNNING", child.pid)  # nothing ran to end it
    assert store.metrics(run_id, key="validation/P_win")["episode"].tolist() == [0, 4]
    beat = record["heartbeat_at"].isoformat(timespec="seconds")

    # its latest checkpoint moves on when it resumes: evaluating "latest" is refused while RUNNING ...
    refused = cli("--db", killed_db, "eval", "k1")
    assert refused.exit_code == 2 and refused.stdout == ""
    assert refused.stderr == (f"Error: run {run_id} (k1) is still RUNNING and its latest checkpoint moves on: wait "
                              "until it has ended (`peecctl runs list`), or name one with --checkpoint N\n")
    assert cli("--db", killed_db, "panel", "k1").exit_code == 2
    # ... and the sets that played it (as `peecctl eval` and cross-play store them while it is stopped)
    # are dropped when it trains on; sets of a named checkpoint stay
    other = store.create_run("shadow", name="other")
    store.end_run(other, "FINISHED")
    kept = [(run_id, "heldout-n1-s1+checkpoint=4"), (other, f"crossplay-n1-s1+evader={run_id}+evader_checkpoint=4"),
            (other, "heldout-n1-s1")]
    stale = [(run_id, "heldout-n1-s1"), (other, f"crossplay-n1-s1+evader={run_id}")]
    for owner, eval_set in kept + stale:
        store.add_episodes(owner, eval_set, [{"outcome": "capture", "seed": 1}])

    resumed = cli("--db", killed_db, "train", "--resume", "k1")
    assert resumed.exit_code == 0, resumed.output
    assert ("peecctl: 2 stored evaluation set(s) of its latest checkpoint dropped (it trains on; evaluate it again "
            "when it has ended)") in resumed.stderr.splitlines()
    left = store.all_eval_sets()
    assert sorted(zip(left["run_id"], left["eval_set"], strict=True)) == sorted(kept)
    note = (f"peecctl: run {run_id} (k1) was RUNNING, but its process {child.pid} on {HOST} is gone "
            f"(last heartbeat {beat} UTC): marked it FAILED; resuming it")
    assert resumed.stderr.splitlines().count(note) == 1, resumed.stderr
    record = store.run(run_id)
    assert (record["status"], record["error"], record["pid"]) == ("FINISHED", None, os.getpid())
    assert sorted(store.runs()["id"]) == sorted([run_id, other])  # the same run, continued
    whole = Store(whole_db)
    got, want = _curve(store, run_id), _curve(whole, whole.runs()["id"].iloc[0])
    assert got["episode"].max() == 8 and set(got["key"]) >= {"validation/P_win", "train/pursuer/navigation/critic_loss"}
    assert got.equals(want)


def test_train_resume_of_a_run_whose_process_is_alive_is_refused(cli, store, db_path):
    run_id = store.create_run("shadow", name="live")  # RUNNING in this (live) process
    result = cli("--db", db_path, "train", "--resume", "live")
    pid = os.getpid()
    assert result.exit_code == 2 and result.stdout == ""
    assert result.stderr == (
        f"Error: run {run_id} (live) is RUNNING in process {pid} on {HOST} (this host), which is alive: stop it "
        f"with `kill {pid}` (the run then ends KILLED), then resume it; `peecctl runs reap` leaves "
        "a run alone while its process lives\n")
    assert store.run(run_id)["status"] == "RUNNING"


def test_a_run_of_another_host_is_refused_and_left_to_the_reap_grace(cli, store, db_path):
    run_id = store.create_run("shadow", name="remote")
    _set(store, run_id, host="gpu-box", pid=4242, heartbeat_at=utcnow() - timedelta(seconds=120))
    result = cli("--db", db_path, "train", "--resume", "remote")
    assert result.exit_code == 2 and result.stdout == ""
    assert result.stderr.startswith(f"Error: run {run_id} (remote) is RUNNING on host gpu-box (pid 4242, last "
                                    "heartbeat 12")
    assert "release it with `peecctl runs reap --grace 12" in result.stderr and result.stderr.count("\n") == 1
    assert _json(cli, "--db", db_path, "runs", "reap") == []  # inside the default grace of 300 s
    assert store.run(run_id)["status"] == "RUNNING"
    reaped = _json(cli, "--db", db_path, "runs", "reap", "--grace", "60")
    assert [(r["id"], r["host"], r["pid"]) for r in reaped] == [(run_id, "gpu-box", 4242)]
    assert store.run(run_id)["status"] == "FAILED"


def test_runs_reap_fails_a_dead_local_run_at_once(cli, store, db_path):
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    dead = store.create_run("shadow", name="dead")
    _set(store, dead, pid=child.pid)  # heartbeat fresh: only the pid tells
    alive = store.create_run("shadow", name="alive")
    reaped = _json(cli, "--db", db_path, "runs", "reap")
    assert [(r["id"], r["name"], r["pid"]) for r in reaped] == [(dead, "dead", child.pid)]
    beat = store.run(dead)["heartbeat_at"].isoformat(timespec="seconds")
    assert store.run(dead)["error"] == f"reaped: its process {child.pid} on {HOST} is gone (last heartbeat {beat} UTC)"
    assert store.run(alive)["status"] == "RUNNING"


def test_sweep_resume_reruns_a_job_whose_driver_was_killed_and_refuses_a_live_one(store, capsys):
    jobs = sweep_jobs({"plain": tiny()}, [0], eval_episodes=EVAL)
    live = store.create_run("shadow", config=jobs[0].peec_config(), experiment="exp", name=jobs[0].name)
    with pytest.raises(RunStillRunning, match=rf"run {live} \({jobs[0].name}\) is RUNNING in process {os.getpid()}"):
        plan_sweep(store, "exp", jobs, resume=True)
    assert store.run(live)["status"] == "RUNNING"

    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    _set(store, live, pid=child.pid)  # the driver was SIGKILLed: its run stays RUNNING
    capsys.readouterr()
    summaries = run_sweep(store, "exp", jobs, InlineExecutor(), resume=True, progress=False)
    note = capsys.readouterr().err.splitlines()
    assert len(note) == 1 and note[0].startswith(f"peecctl: run {live} ({jobs[0].name}) was RUNNING, but its "
                                                 f"process {child.pid} on {HOST} is gone (last heartbeat ")
    assert note[0].endswith(" UTC): marked it FAILED; rerunning its job")
    assert [s["status"] for s in summaries] == ["FINISHED"]
    assert store.run(live)["status"] == "FAILED" and store.run(live)["deleted"]
    assert store.run(summaries[0]["run"])["retry_of"] == live
