"""Torch threads (core/threads.py): each job its share of the cores beside the other peecctl
jobs of the host, an explicit setting winning, and a one-line notice when the share is smaller."""

import subprocess
import sys
import time

import pytest
import torch

from peecctl.core.foundation import threads
from peecctl.core.foundation.threads import (
    PeecctlJob,
    choose_torch_threads,
    other_peecctl_jobs,
    peecctl_command,
    thread_notice,
)


@pytest.mark.parametrize("cores, others, explicit, jobs, expected", [
    (2, 0, 0, 1, 2),    # alone: every core (torch's default)
    (2, 1, 0, 1, 1),    # beside one other job: half each
    (2, 3, 0, 1, 1),    # never fewer than one
    (16, 1, 0, 1, 8),
    (16, 2, 0, 1, 5),
    (16, 0, 0, 4, 4),   # a sweep of 4 workers alone: cores // workers
    (16, 4, 0, 4, 2),   # ... beside 4 other processes: 16 // 8
    (2, 1, 3, 1, 3),    # an explicit training.torch_threads wins
    (2, 0, 1, 2, 1),
])
def test_the_choice_is_the_fair_share_unless_set(cores, others, explicit, jobs, expected):
    assert choose_torch_threads(cores, others, explicit, jobs) == expected


def test_the_notice_names_the_other_jobs_and_how_to_pin_the_threads():
    others = [PeecctlJob(4242, "train shadow")]
    assert thread_notice(2, others, 1) == (
        "another peecctl job runs on this host (pid 4242 train shadow): each job gets 1 torch thread of "
        "the 2 cores, not 2; numbers repeat only at one thread count: --set training.torch_threads=N pins it")
    sweep = [PeecctlJob(7, "ablate lstm", processes=2), PeecctlJob(8, "eval")]
    assert thread_notice(16, sweep, 2, jobs=4).startswith(
        "3 other peecctl jobs run on this host (pid 7 ablate lstm, pid 8 eval): each of the 4 workers gets "
        "2 torch threads of the 16 cores, not 4;")
    assert thread_notice(2, [], 2) is None  # alone
    assert thread_notice(1, others, 1) is None  # one core: the share is the default anyway


def test_peecctl_commands_are_recognised_from_the_command_line():
    bin_ = "/venv/bin/peecctl"
    assert peecctl_command(["/venv/bin/python", bin_, "train", "shadow", "--episodes", "9"]) == "train shadow"
    assert peecctl_command(["peecctl", "--db", "x.db", "--artifacts", "a", "eval", "r1"]) == "eval r1"
    assert peecctl_command(["/venv/bin/python", bin_, "ablate", "--help"]) == "ablate"
    assert peecctl_command(["/venv/bin/python", bin_, "runs", "list"]) is None  # not a busy command
    assert peecctl_command(["/venv/bin/python", bin_, "--db", "train", "runs"]) is None  # "train" is the --db value
    assert peecctl_command(["/usr/bin/python", "-m", "pytest", "peecctl"]) is None
    assert peecctl_command(["bash", "-c", "peecctl train"]) is None


def _fake_proc(root, processes):
    for pid, (parent, argv) in processes.items():
        folder = root / str(pid)
        folder.mkdir()
        (folder / "cmdline").write_bytes(b"\0".join(a.encode() for a in argv) + b"\0")
        (folder / "stat").write_text(f"{pid} (py (x)) S {parent} 1 1 0")
    return root


def test_the_other_jobs_are_read_from_proc_a_sweep_counting_its_workers(tmp_path):
    py, peec = "/venv/bin/python", "/venv/bin/peecctl"
    spawn = [py, "-c", "from multiprocessing.spawn import spawn_main; spawn_main(tracker_fd=5)", "--multiprocessing-fork"]
    proc = _fake_proc(tmp_path, {
        1: (0, ["/sbin/init"]),
        10: (1, ["bash"]),
        11: (10, [py, peec, "train", "shadow"]),               # this process
        12: (11, spawn),                                       # ... its own worker
        20: (1, [py, peec, "--db", "x.db", "ablate", "lstm"]),  # a sweep: two workers and a tracker
        21: (20, spawn),
        22: (20, spawn),
        23: (20, [py, "-c", "from multiprocessing.resource_tracker import main;main(4)"]),
        30: (1, [py, peec, "eval", "r1"]),
        31: (1, [py, peec, "runs", "list"]),                  # reads the store: not counted
        40: (1, [py, "train.py"]),                             # not peecctl: not counted
    })
    assert other_peecctl_jobs(proc, me=11) == [PeecctlJob(20, "ablate lstm", 2), PeecctlJob(30, "eval r1", 1)]
    assert other_peecctl_jobs(tmp_path / "none", me=11) == []  # no /proc: nothing counted


def test_a_live_peecctl_process_of_this_host_is_found(tmp_path):
    script = tmp_path / "peecctl"  # a process whose command line is a peecctl training's
    script.write_text("import time\ntime.sleep(60)\n")
    child = subprocess.Popen([sys.executable, str(script), "--db", str(tmp_path / "x.db"), "train", "mhppo"])
    try:
        deadline = time.monotonic() + 10
        found = []
        while not found and time.monotonic() < deadline:
            found = [job for job in other_peecctl_jobs() if job.pid == child.pid]
            time.sleep(0.02)
        assert found == [PeecctlJob(child.pid, "train mhppo", 1)]
    finally:
        child.kill()
        child.wait()


def test_train_takes_its_share_and_says_so_and_an_explicit_setting_wins(cli, tmp_path, monkeypatch):
    from tests.conftest import TINY_TRAINING

    monkeypatch.setattr(threads.os, "cpu_count", lambda: 2)
    monkeypatch.setattr(threads, "other_peecctl_jobs", lambda: [PeecctlJob(4242, "train shadow")])
    seen = []
    monkeypatch.setattr(torch, "set_num_threads", seen.append)
    automatic = [s for s in TINY_TRAINING if not s.startswith("training.torch_threads")]
    args = ["--db", tmp_path / "runs.db", "train", "shadow", "--episodes", 2,
            *[a for s in automatic for a in ("--set", s)], "--json"]
    result = cli(*args)
    assert result.exit_code == 0, result.output
    assert seen == [1]
    assert ("another peecctl job runs on this host (pid 4242 train shadow): each job gets 1 torch thread "
            "of the 2 cores, not 2") in result.stderr
    result = cli(*args, "--set", "training.torch_threads=2")
    assert result.exit_code == 0, result.output
    assert seen == [1, 2] and "another peecctl job" not in result.stderr


def test_a_local_sweep_gives_each_worker_its_share(monkeypatch):
    from peecctl.core.experiments.executors import LocalExecutor

    monkeypatch.setattr(threads.os, "cpu_count", lambda: 8)
    monkeypatch.setattr(threads, "other_peecctl_jobs", lambda: [])
    alone = LocalExecutor(workers=2)
    assert (alone.threads, alone.notice) == (4, None)
    monkeypatch.setattr(threads, "other_peecctl_jobs", lambda: [PeecctlJob(9, "train shadow", 2)])
    beside = LocalExecutor(workers=2)
    assert beside.threads == 2 and "each of the 2 workers gets 2 torch threads of the 8 cores, not 4" in beside.notice
    assert LocalExecutor(workers=2, threads=3).threads == 3  # given: as given


# -- side_by_side: two independent calls at once ---------------------------------------------------


def test_side_by_side_returns_both_results_in_order_with_or_without_a_pool():
    from concurrent.futures import ThreadPoolExecutor

    from peecctl.core.foundation.threads import side_by_side

    assert side_by_side(None, lambda: 1, lambda: "two") == (1, "two")
    with ThreadPoolExecutor(1) as pool:
        assert side_by_side(pool, lambda: 1, lambda: "two") == (1, "two")


def test_the_second_call_runs_under_the_callers_grad_mode_and_autocast():
    """Torch keeps both per thread: without carrying them the pool's call would record gradients
    and compute in fp32 under a caller's no_grad and bf16 autocast."""
    from concurrent.futures import ThreadPoolExecutor

    from peecctl.core.foundation.threads import side_by_side

    layer = torch.nn.Linear(4, 4)
    x = torch.ones(2, 4)

    def state():
        y = layer(x)
        return torch.is_grad_enabled(), y.requires_grad, y.dtype

    with ThreadPoolExecutor(1) as pool:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            here, there = side_by_side(pool, state, state)
        assert here == there == (False, False, torch.bfloat16)
        here, there = side_by_side(pool, state, state)
        assert here == there == (True, True, torch.float32)


def test_when_the_first_call_raises_the_second_has_finished():
    from concurrent.futures import ThreadPoolExecutor

    from peecctl.core.foundation.threads import side_by_side

    finished = []

    def slow():
        time.sleep(0.2)
        finished.append(True)

    def fails():
        raise ValueError("first")

    with ThreadPoolExecutor(1) as pool, pytest.raises(ValueError, match="first"):
        side_by_side(pool, fails, slow)
    assert finished == [True]



def test_the_player_pool_halves_the_torch_threads_and_is_none_on_one_thread_or_off_the_cpu():
    from peecctl.core.foundation.threads import player_pool

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        pool = player_pool("cpu")
        assert pool is not None and torch.get_num_threads() == 1
        assert pool.submit(lambda: 7).result() == 7
        pool.shutdown()
        assert player_pool("cpu") is None and torch.get_num_threads() == 1  # one thread: nothing to share
        torch.set_num_threads(2)
        assert player_pool("meta") is None and torch.get_num_threads() == 2  # not a CPU: threads untouched
    finally:
        torch.set_num_threads(before)


def test_every_player_pool_thread_runs_on_the_jobs_share_of_threads_from_its_first_task():
    # OpenMP keeps the thread count per thread: a thread that has not yet run a torch parallel
    # loop reports (and runs its first ops on) the machine's default, unless the pool set it.
    import ctypes
    from pathlib import Path

    from peecctl.core.foundation.threads import player_pool

    lib = next(Path(torch.__file__).parent.joinpath("lib").glob("libgomp*.so*"), None)
    if lib is None:
        pytest.skip("this torch has no GNU OpenMP runtime to ask")
    omp = ctypes.CDLL(str(lib))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        pool = player_pool("cpu")
        counts = {pool.submit(omp.omp_get_max_threads).result() for _ in range(6)}
        pool.shutdown()
    finally:
        torch.set_num_threads(before)
    assert counts == {1}


def test_player_threads_give_the_pool_for_the_block_and_put_the_threads_back():
    from peecctl.core.foundation.threads import player_threads

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        with player_threads("cpu") as pool:
            assert pool is not None and torch.get_num_threads() == 1
            assert pool.submit(lambda: 7).result() == 7
        assert torch.get_num_threads() == 2
        with player_threads("meta") as pool:  # not a CPU
            assert pool is None and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
