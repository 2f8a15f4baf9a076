"""Torch threads: each job its share of the cores, counting the other peecctl jobs on this host.

Torch uses one thread per core by default. Two such jobs on the same cores (``peecctl train``
beside another ``train`` or a sweep) spin against each other and both run many times slower,
so a job started while others run takes its share: ``cores // (other jobs + jobs starting)``
threads, at least 1 (:func:`choose_torch_threads`). An explicit ``training.torch_threads``
(> 0) wins. The other jobs are the live ``peecctl`` processes of this host that train or
evaluate (:func:`other_peecctl_jobs`, read from ``/proc``; none where there is no ``/proc``),
a sweep counted once per worker process. Other programs' load is not counted: pin the threads
for those cases.

:func:`side_by_side` runs two independent calls at once on a two-thread pool (the co-training
loop's: the players' updates, their acting, their validation), carrying the caller's grad mode
and CPU autocast into the pool's thread, where torch keeps them per thread.

The thread count changes float rounding at SPEC's network sizes (docs/experiments.md), so a
run repeats its numbers only at the same count: whenever the share differs from the all-cores
default, :func:`thread_notice` says so in one line, with the setting that pins it.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

A = TypeVar("A")
B = TypeVar("B")

#: The commands that keep cores busy (training or evaluating), whose processes are counted.
BUSY_COMMANDS = frozenset({"train", "eval", "ablate", "crossplay", "sensitivity", "simulate", "panel", "exploit",
                           "reproduce"})
#: Root options of ``peecctl`` that take a value (skipped when finding the command).
_ROOT_VALUE_OPTIONS = frozenset({"--db", "--artifacts"})
PIN = "--set training.torch_threads=N"


@dataclass(frozen=True)
class PeecctlJob:
    """Another peecctl process of this host: its pid, its command, and how many processes of
    it compute (1, or a sweep's worker processes)."""

    pid: int
    command: str
    processes: int = 1


def choose_torch_threads(cores: int, other_jobs: int = 0, explicit: int = 0, jobs: int = 1) -> int:
    """Torch threads for each of ``jobs`` jobs starting now on ``cores`` cores beside
    ``other_jobs`` running ones: ``explicit`` when > 0, else ``max(1, cores // (other_jobs + jobs))``."""
    if explicit > 0:
        return int(explicit)
    return max(1, max(1, int(cores)) // (max(0, int(other_jobs)) + max(1, int(jobs))))


def thread_notice(cores: int, others: list[PeecctlJob], threads: int, jobs: int = 1) -> str | None:
    """The one line to print when the automatic choice differs from the all-cores default
    (``cores // jobs``) because other peecctl jobs run; None otherwise."""
    alone = choose_torch_threads(cores, 0, 0, jobs)
    if not others or threads == alone:
        return None
    count = sum(job.processes for job in others)
    listed = ", ".join(f"pid {job.pid} {job.command}" for job in others[:3]) + (", ..." if len(others) > 3 else "")
    what = "another peecctl job runs" if count == 1 else f"{count} other peecctl jobs run"
    each = "each job" if jobs == 1 else f"each of the {jobs} workers"
    return (f"{what} on this host ({listed}): {each} gets {threads} torch thread{'s' * (threads != 1)} "
            f"of the {cores} cores, not {alone}; numbers repeat only at one thread count: {PIN} pins it")


def torch_threads(explicit: int = 0, jobs: int = 1) -> tuple[int, str | None]:
    """The threads for each of ``jobs`` jobs this process starts (see the module docstring), and
    the notice to print (None when there is nothing to say)."""
    cores = os.cpu_count() or 1
    if explicit > 0:
        return int(explicit), None
    others = other_peecctl_jobs()
    threads = choose_torch_threads(cores, sum(job.processes for job in others), 0, jobs)
    return threads, thread_notice(cores, others, threads, jobs)


def player_pool(device) -> Executor | None:
    """On a CPU job with 2 or more torch threads: halve them and return a thread pool for the two
    players (their updates in training, :func:`side_by_side` for acting); else None. It has a
    third thread for the half an update splits off while both players' updates run (PPO's value
    net beside its policy), so a pool thread waiting on such a half never waits on a queue.

    Each pool thread sets its torch threads when it starts: OpenMP and MKL keep the count per
    thread, and a new thread runs its first ops on all cores until torch's first parallel loop
    in it sets the count. The pool starts a thread when a task finds none idle, at a moment that
    depends on timing, so without this a run's numbers changed with when its threads began."""
    # lazy: `import peecctl` (the game and its Gymnasium views) starts without torch
    import torch

    if torch.device(device).type != "cpu" or torch.get_num_threads() < 2:
        return None
    threads = torch.get_num_threads() // 2
    torch.set_num_threads(threads)
    return ThreadPoolExecutor(max_workers=3, thread_name_prefix="peecctl-player",
                              initializer=torch.set_num_threads, initargs=(threads,))


@contextmanager
def player_threads(device) -> Iterator[Executor | None]:
    """:func:`player_pool` for the block (a benchmark's or a test's); torch's thread count is put
    back and the pool shut down afterwards."""
    # lazy: `import peecctl` (the game and its Gymnasium views) starts without torch
    import torch

    threads = torch.get_num_threads()
    pool = player_pool(device)
    try:
        yield pool
    finally:
        if pool is not None:
            pool.shutdown()
        torch.set_num_threads(threads)


def side_by_side(pool: Executor | None, first: Callable[[], A], second: Callable[[], B]) -> tuple[A, B]:
    """``(first(), second())``: ``second`` on ``pool`` while ``first`` runs in this thread, or one
    after the other where ``pool`` is None. ``second`` runs under this thread's grad mode and CPU
    autocast. With one torch thread per call every op runs in one thread either way, so the
    numbers are those of one after the other; if ``first`` raises, ``second`` finishes first."""
    if pool is None:
        return first(), second()
    # lazy: `import peecctl` (the game and its Gymnasium views) starts without torch
    import torch

    grad, amp, dtype = torch.is_grad_enabled(), torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu")

    def carried() -> B:
        with torch.set_grad_enabled(grad), torch.autocast("cpu", dtype=dtype, enabled=amp):
            return second()

    future = pool.submit(carried)
    try:
        a = first()
    except BaseException:
        future.exception()  # the other thread ends before this one unwinds
        raise
    return a, future.result()


# -- the other peecctl processes of this host (Linux /proc) ---------------------------------------


def _cmdline(pid: int, proc: Path) -> list[str]:
    try:
        raw = (proc / str(pid) / "cmdline").read_bytes()
    except OSError:  # gone, or not ours to read
        return []
    return [part.decode(errors="replace") for part in raw.split(b"\0") if part]


def _parent(pid: int, proc: Path) -> int | None:
    try:
        stat = (proc / str(pid) / "stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[1])  # after "pid (comm) state": the parent's pid


def peecctl_command(argv: list[str]) -> str | None:
    """``train shadow`` for ``[python, .../bin/peecctl, --db, x, train, shadow, ...]``: a busy
    peecctl command and its first argument, or None (not peecctl, or not a busy command)."""
    start = next((i for i, arg in enumerate(argv[:2]) if os.path.basename(arg) == "peecctl"), None)
    if start is None:
        return None
    rest = argv[start + 1:]
    i = 0
    while i < len(rest) and rest[i].startswith("-"):
        i += 2 if rest[i] in _ROOT_VALUE_OPTIONS else 1
    if i >= len(rest) or rest[i] not in BUSY_COMMANDS:
        return None
    following = rest[i + 1] if i + 1 < len(rest) and not rest[i + 1].startswith("-") else ""
    return f"{rest[i]} {following}".strip()


def other_peecctl_jobs(proc: str | os.PathLike = "/proc", me: int | None = None) -> list[PeecctlJob]:
    """The busy peecctl processes of this host other than this process and its ancestors, each
    with its number of computing processes (a sweep driver's spawned workers, at least 1)."""
    proc = Path(proc)
    me = os.getpid() if me is None else me
    try:
        pids = [int(entry.name) for entry in proc.iterdir() if entry.name.isdigit()]
    except OSError:  # no /proc: nothing is counted
        return []
    mine, pid = set(), me
    while pid and pid not in mine:  # this process and its ancestors (a wrapper is not another job)
        mine.add(pid)
        pid = _parent(pid, proc) or 0
    parents = {pid: _parent(pid, proc) for pid in pids}
    jobs = []
    for pid in sorted(pids):
        if pid in mine:
            continue
        command = peecctl_command(_cmdline(pid, proc))
        if command is None:
            continue
        workers = sum(1 for child, parent in parents.items()
                      if parent == pid and "spawn_main" in " ".join(_cmdline(child, proc)))
        jobs.append(PeecctlJob(pid, command, max(1, workers)))
    return jobs
