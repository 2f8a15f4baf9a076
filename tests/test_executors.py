"""Sweeps (core/executors.py): tiny real jobs on spawned worker processes, the driver writing a
real SQLite store; failures, resume and Ctrl-C exercised through the driver."""

import importlib.util
import multiprocessing
import os
import signal
import sys
import threading
import time
from dataclasses import replace

import pandas as pd
import pytest

from peecctl.core.experiments.evaluation import load_players
from peecctl.core.experiments.executors import (
    Executor,
    Job,
    LocalExecutor,
    SweepInterrupted,
    job_state_dir,
    make_executor,
    parse_seeds,
    read_job_state,
    run_job,
    run_sweep,
    running_text,
    sweep_jobs,
)
from peecctl.core.foundation.config import from_dict, load_config, to_dict
from peecctl.core.foundation.errors import UsageError
from peecctl.core.foundation.serialization import unpack
from peecctl.core.store import Store
from tests.conftest import TINY_TRAINING

EVAL = 4
HAS_RAY = importlib.util.find_spec("ray") is not None


def tiny(*extra: str, episodes: int = 4):
    return load_config(None, [*TINY_TRAINING, f"training.episodes={episodes}", *extra])


def tiny_jobs() -> list[Job]:
    """Two good configurations (seeds 0 and 1 of one) and one that diverges inside the worker."""
    good = sweep_jobs({"plain": tiny()}, [0, 1], eval_episodes=EVAL)
    bad = sweep_jobs({"diverges": tiny("training.max_loss=1e-9", episodes=16)}, eval_episodes=EVAL)
    return [*good, *bad]


class InlineExecutor(Executor):
    """run_job in this process, one at a time: the driver's logic without process start-up."""

    name = "inline"

    def __init__(self, interrupt_after: int | None = None):
        self.slots = 1
        self.calls = []
        self.interrupt_after = interrupt_after

    def submit(self, job):
        self.calls.append(job.name)
        return Handle(job)

    def wait(self, handles, timeout):
        if self.interrupt_after is not None and len(self.calls) > self.interrupt_after:
            raise KeyboardInterrupt
        return [(h, run_job(h.job, 1)) for h in handles]


class Handle:
    def __init__(self, job):
        self.job = job


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """The tiny sweep on one spawned worker: (store, jobs, summaries)."""
    store = Store(str(tmp_path_factory.mktemp("sweep") / "runs.db"))
    jobs = tiny_jobs()
    with LocalExecutor(workers=1) as pool:
        summaries = run_sweep(store, "tiny", jobs, pool, progress=False)
    return store, jobs, summaries


def test_each_good_job_is_a_finished_run_with_curve_checkpoint_and_episodes(swept):
    store, jobs, summaries = swept
    runs = store.runs(experiment="tiny").set_index("name")
    assert sorted(runs.index) == sorted(j.name for j in jobs)
    for job in jobs[:2]:
        run = runs.loc[job.name]
        assert run["status"] == "FINISHED" and run["method"] == "shadow" and run["seed"] == job.seed
        curve = store.metrics(run["id"], key="validation/P_win")
        assert curve["episode"].tolist() == [0, 4]  # the untrained validation, then the end of the budget
        state = unpack(store.load_checkpoint(run["id"]))  # the latest policy checkpoint, sha256-verified
        assert state["episodes"] == 4
        players = load_players(from_dict(store.run(run["id"])["config"]), state)
        assert set(players) == {"pursuer", "evader"}
        paths = store.artifacts(run["id"])["path"].tolist()
        assert paths == [f"{run['id']}/step-00000004.pt"]  # no resume.pt for a finished run
        episodes = store.episodes(run["id"])
        assert len(episodes) == EVAL and set(episodes["eval_set"]) == {f"heldout-n{EVAL}-s20240601"}
        summary = next(s for s in summaries if s["job"] == job.name)
        assert summary["status"] == "FINISHED" and summary["run"] == run["id"] and summary["episodes"] == 4


def test_a_job_that_raises_is_failed_with_its_error_and_the_others_finish(swept):
    store, jobs, summaries = swept
    assert [s["status"] for s in summaries] == ["FINISHED", "FINISHED", "FAILED"]
    bad = store.run(summaries[2]["run"])
    assert bad["status"] == "FAILED" and bad["name"] == "diverges-seed0"
    assert bad["error"].startswith("TrainingDiverged: the pursuer's") and "limit 1e-09" in bad["error"]
    assert summaries[2]["error"].startswith("TrainingDiverged")
    # the curve up to the failure is kept (the untrained validation at episode 0)
    assert store.metrics(bad["id"], key="validation/P_win")["episode"].tolist() == [0]
    assert not len(store.episodes(bad["id"]))


def test_worker_results_equal_an_in_process_run_and_two_workers_give_the_same(swept, tmp_path):
    store, jobs, _ = swept
    direct = run_job(jobs[1], 1)
    run_id = store.runs(experiment="tiny").set_index("name").loc[jobs[1].name, "id"]
    stored = store.episodes(run_id)
    assert stored["outcome"].tolist() == direct.episodes["outcome"].tolist()
    assert stored["length"].tolist() == direct.episodes["length"].tolist()

    other = Store(str(tmp_path / "two.db"))
    with LocalExecutor(workers=2) as pool:  # its default threads: tests/test_threads.py
        summaries = run_sweep(other, "tiny", jobs[:2], pool, progress=False)
    assert [s["status"] for s in summaries] == ["FINISHED", "FINISHED"]
    for job, summary in zip(jobs[:2], summaries[:2], strict=True):
        old = store.runs(experiment="tiny").set_index("name").loc[job.name, "id"]
        a, b = store.metrics(old, key="validation/P_win"), other.metrics(summary["run"], key="validation/P_win")
        assert a["value"].tolist() == b["value"].tolist()
        ea, eb = store.episodes(old), other.episodes(summary["run"])
        pd.testing.assert_series_equal(ea["pursuer_payoff"], eb["pursuer_payoff"])


def test_resume_reruns_only_the_unfinished_jobs(tmp_path):
    store = Store(str(tmp_path / "runs.db"))
    jobs = sweep_jobs({"plain": tiny()}, [0, 1], eval_episodes=EVAL)
    first = run_sweep(store, "exp", jobs[:1], InlineExecutor(), progress=False)
    # the second job's run as an interrupted sweep leaves it
    killed = store.create_run("shadow", config=jobs[1].peec_config(), experiment="exp", name=jobs[1].name)
    store.end_run(killed, "KILLED", error="stopped by Ctrl-C")
    with pytest.raises(UsageError, match="--resume"):
        run_sweep(store, "exp", jobs, InlineExecutor(), progress=False)
    pool = InlineExecutor()
    summaries = run_sweep(store, "exp", jobs, pool, resume=True, progress=False)
    assert pool.calls == [jobs[1].name]
    assert summaries[0]["skipped"] and summaries[0]["run"] == first[0]["run"]
    assert summaries[1]["status"] == "FINISHED" and summaries[1]["run"] != killed
    live = store.runs(experiment="exp")
    assert sorted(live["name"]) == sorted(j.name for j in jobs) and set(live["status"]) == {"FINISHED"}
    assert store.run(summaries[1]["run"])["retry_of"] == killed
    assert store.run(killed)["deleted"]
    # nothing left to do: resume runs nothing
    again = InlineExecutor()
    assert [s["skipped"] for s in run_sweep(store, "exp", jobs, again, resume=True, progress=False)] == [True, True]
    assert again.calls == []
    # a finished job resumed with another config is refused, not silently kept
    changed = sweep_jobs({"plain": tiny(episodes=8)}, [0], eval_episodes=EVAL)
    with pytest.raises(UsageError, match="another config"):
        run_sweep(store, "exp", changed, InlineExecutor(), resume=True, progress=False)


def _validation_rows(rows) -> list[tuple]:
    """Sorted (key, step, episode, value); an undefined value (NaN, e.g. C_gap of a run that never
    queries) reads "nan" so that two of them compare equal."""
    def value(v):
        return "nan" if v != v else v
    return sorted((r["key"], r["step"], r["episode"], value(r["value"])) for r in rows
                  if r["key"].startswith("validation/"))


def _kill_workers_once_saved(state: "os.PathLike", stopped: threading.Event) -> None:
    """SIGKILL this process's worker processes as soon as the job's first resume state is on disk."""
    deadline = time.monotonic() + 120
    while not os.path.exists(state) and time.monotonic() < deadline:
        time.sleep(0.01)
    for child in multiprocessing.active_children():
        os.kill(child.pid, signal.SIGKILL)
    stopped.set()


def test_a_job_whose_worker_is_sigkilled_resumes_from_its_last_validation_to_the_same_numbers(tmp_path):
    (job,) = sweep_jobs({"plain": tiny("training.validate_every=4", episodes=12)}, eval_episodes=EVAL)
    uninterrupted = run_job(job, 1)  # validations at 0 and every 4 episodes or more
    assert uninterrupted.ok, uninterrupted.error
    store = Store(str(tmp_path / "runs.db"))
    folder = job_state_dir(store.artifacts_dir, "exp", job.name)
    assert folder == tmp_path / "artifacts" / "sweeps" / "exp" / "plain-seed0"

    killed = threading.Event()
    killer = threading.Thread(target=_kill_workers_once_saved, args=(folder / "resume.pt", killed))
    killer.start()
    with LocalExecutor(workers=1) as pool:
        (first,) = run_sweep(store, "exp", [job], pool, progress=False)
    killer.join()
    assert killed.is_set() and first["status"] == "FAILED" and "terminated abruptly" in first["error"]
    state = read_job_state(folder, job)
    assert state is not None and 4 <= state.episodes < 12
    # the FAILED run holds what the dead worker had reached: its curve, checkpoints and resume state
    dead = first["run"]
    assert store.metrics(dead, key="validation/P_win")["episode"].max() == state.episodes
    assert {"resume.pt", f"step-{state.episodes:08d}.pt"} <= {p.rsplit("/", 1)[1] for p in store.artifacts(dead)["path"]}

    with LocalExecutor(workers=1) as pool:
        (second,) = run_sweep(store, "exp", [job], pool, resume=True, progress=False)
    assert second["status"] == "FINISHED" and second["resumed_from"] == state.episodes
    run_id = second["run"]
    assert store.run(run_id)["retry_of"] == dead
    assert _validation_rows(store.metrics(run_id).to_dict("records")) == _validation_rows(uninterrupted.rows)
    stored = store.episodes(run_id)
    assert stored["outcome"].tolist() == uninterrupted.episodes["outcome"].tolist()
    assert stored["pursuer_payoff"].tolist() == uninterrupted.episodes["pursuer_payoff"].tolist()
    validated = sorted({r["episode"] for r in uninterrupted.rows if r["key"] == "validation/P_win" and r["episode"] > 0})
    assert len(validated) >= 2 and store.artifacts(run_id)["step"].tolist() == validated  # every validation's checkpoint
    assert not folder.exists()  # a FINISHED job's resume state is removed


def test_a_resume_state_of_another_config_is_ignored_and_the_job_starts_over(tmp_path):
    (job,) = sweep_jobs({"plain": tiny()}, eval_episodes=EVAL)
    folder = tmp_path / "state"
    saved = run_job(replace(job, state_dir=str(folder)), 1)
    assert saved.ok and read_job_state(folder, job) is not None  # written at each validation
    (longer,) = sweep_jobs({"plain": tiny(episodes=8)}, eval_episodes=EVAL)
    assert read_job_state(folder, longer) is None
    result = run_job(replace(longer, state_dir=str(folder), resume=True), 1)
    assert result.ok and result.resumed_from is None  # trained from episode 0, not from the other's 4
    assert [r["episode"] for r in result.rows if r["key"] == "validation/P_win"] == [0, 8]
    assert read_job_state(folder, longer).episodes == 8


def test_ctrl_c_leaves_the_unfinished_runs_killed(tmp_path):
    store = Store(str(tmp_path / "runs.db"))
    jobs = sweep_jobs({"plain": tiny()}, [0, 1], eval_episodes=EVAL)
    with pytest.raises(SweepInterrupted) as stopped:
        run_sweep(store, "exp", jobs, InlineExecutor(interrupt_after=0), progress=False)
    assert [s["status"] for s in stopped.value.summaries] == ["KILLED", "PENDING"]
    runs = store.runs(experiment="exp")
    assert runs["status"].tolist() == ["KILLED"] and "RUNNING" not in set(runs["status"])
    assert store.run(runs["id"].iloc[0])["error"] == "stopped by Ctrl-C"


def test_an_interrupt_just_after_a_run_is_written_finished_leaves_it_finished(tmp_path):
    # the window SIGTERM hit in a test of `reproduce`: the result written, the driver not yet on
    store = Store(str(tmp_path / "runs.db"))
    jobs = sweep_jobs({"plain": tiny()}, [0, 1], eval_episodes=EVAL)

    def interrupt(summary):
        raise KeyboardInterrupt

    with pytest.raises(SweepInterrupted) as stopped:
        run_sweep(store, "exp", jobs, InlineExecutor(), progress=False, on_result=interrupt)
    assert [s["status"] for s in stopped.value.summaries] == ["FINISHED", "PENDING"]
    assert store.runs(experiment="exp")["status"].tolist() == ["FINISHED"]


def test_a_local_worker_reports_the_episodes_its_job_has_trained():
    import time

    (job,) = sweep_jobs({"plain": tiny(episodes=12)}, eval_episodes=EVAL)
    with LocalExecutor(workers=1) as pool:
        handle = pool.submit(job)
        (_, result), = pool.wait([handle], timeout=300)
        assert result.ok, result.error
        reported: dict[str, int] = {}
        deadline = time.monotonic() + 10
        while reported.get(job.name) != result.episodes_trained and time.monotonic() < deadline:
            reported.update(pool.progress())  # the queue's last items may trail the result
            time.sleep(0.05)
    assert result.episodes_trained >= 12 and reported == {job.name: result.episodes_trained}
    assert pool.progress() == {}  # closed with the pool
    text = running_text([job], {job.name: 8})
    assert text == "plain-seed0 8/12 episodes" and running_text([job], {}) == ""


def test_seeds_and_job_names():
    assert parse_seeds("0, 1,2") == [0, 1, 2] and parse_seeds(None) is None
    for bad in ("0,x", "-1", "1,1", ""):
        with pytest.raises(UsageError, match="--seeds"):
            parse_seeds(bad)
    jobs = sweep_jobs({"a": tiny(), "b": tiny("training.seed=7")}, None, eval_episodes=3)
    assert [(j.name, j.seed, j.eval_episodes) for j in jobs] == [("a-seed0", 0, 3), ("b-seed7", 7, 3)]
    jobs = sweep_jobs({"a": tiny()}, [2, 5])
    assert [j.name for j in jobs] == ["a-seed2", "a-seed5"] and [j.config["training"]["seed"] for j in jobs] == [2, 5]
    assert jobs[0].config == to_dict(tiny("training.seed=2"))


def test_executor_options_are_checked(monkeypatch):
    with pytest.raises(UsageError, match="--workers"):
        make_executor("local", workers=0)
    with pytest.raises(UsageError, match="--address"):
        make_executor("local", address="ray://head:10001")
    with pytest.raises(UsageError, match="--workers"):
        make_executor("ray", workers=2)
    with pytest.raises(UsageError, match="local or ray"):
        make_executor("slurm")
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(UsageError, match=r"pip install 'peecctl\[ray\]'"):
        make_executor("ray")


@pytest.mark.skipif(not HAS_RAY, reason="ray is not installed (pip install 'peecctl[ray]')")
def test_ray_executor_runs_the_same_sweep_with_the_same_rows(swept, tmp_path):
    from peecctl.core.experiments.executors import RayExecutor

    store, jobs, _ = swept
    other = Store(str(tmp_path / "ray.db"))
    with RayExecutor() as pool:  # one good job and the failing one: as many as 2 cores run at once
        summaries = run_sweep(other, "tiny", jobs[1:], pool, progress=False)
    assert [s["status"] for s in summaries] == ["FINISHED", "FAILED"]
    assert summaries[1]["error"].startswith("TrainingDiverged")
    old = store.runs(experiment="tiny").set_index("name").loc[jobs[1].name, "id"]
    new = summaries[0]["run"]
    assert (store.metrics(old, key="validation/P_win")["value"].tolist()
            == other.metrics(new, key="validation/P_win")["value"].tolist())
    assert store.episodes(old)["outcome"].tolist() == other.episodes(new)["outcome"].tolist()
    assert store.episodes(old)["pursuer_payoff"].tolist() == other.episodes(new)["pursuer_payoff"].tolist()
