"""Sweeps: an experiment as a list of jobs, run on local processes or Ray tasks, written by the driver.

A :class:`Job` is one configuration to co-train and evaluate: a name unique in its experiment
(``pursuer-only-seed1``), the resolved config as a nested dict, the held-out evaluation's size
and seed. :func:`run_job` only computes: it co-trains with ``CoTraining(config).run(MemorySink())``,
evaluates the final policies on the held-out set (:func:`peecctl.core.experiments.evaluation.evaluate`)
and returns a :class:`JobResult` (curve rows, checkpoints, episode records, wall seconds, or
the error). It never touches a store (only its job's state folder, below), so it runs wherever Python and peecctl do: in a
process of this machine (:class:`LocalExecutor`) or as a task on a Ray cluster
(:class:`RayExecutor`), and the store may be a PostgreSQL URL no worker can see.

:func:`run_sweep` is the driver, the only writer: it creates each job's run (RUNNING) when the
job is handed to a worker, writes the result's metrics, checkpoints and episodes when it comes
back and ends the run FINISHED (FAILED, with the error, when the job raised; the sweep goes on).
Ctrl-C or SIGTERM stops the workers and leaves every unfinished run KILLED. ``resume=True``
skips the jobs whose run (same experiment, same name) is FINISHED and reruns the others; a
rerun is a new run (``retry_of`` the old one) and the old unfinished run is soft-deleted.

Checkpoints a job returns (what the store gets): every policy checkpoint (``step-N``, the
networks' weights at each validation: small, and what ``peecctl eval --checkpoint best|N``
needs), and ``resume.pt`` (the whole training state, replays included: up to hundreds of MB)
only when the job failed, so that ``peecctl train --resume RUN`` can continue a FAILED run
from its last validation. A FINISHED run cannot be resumed, so its resume state is dropped.

Resuming a job where it stopped: at each validation a sweep job writes its resume state to
its own folder beside the artifacts, ``<artifacts>/sweeps/<experiment>/<job>/``
(:func:`job_state_dir`): ``step-N.pt`` (the policy checkpoint, once) and ``resume.pt`` (the
training state, the curve rows and the names of the policy checkpoints so far, replaced
atomically). The worker writes it, not the driver, so it survives the worker being killed
(SIGKILL, out of memory) or the driver being stopped. A job rerun by ``resume=True`` loads it
and continues from that validation, to the same numbers as an uninterrupted job (at the same
torch thread count); a job whose run died without a result gets its curve and checkpoints up
to the last validation from it, so its FAILED run holds them. The folder is removed when the
job finishes. A state written for another config (or job) is ignored: that job starts over.
On a Ray cluster the nodes write the folder at the driver's path, so resuming a job on
another node needs that path on a shared filesystem; a node that cannot write it trains on
without (the driver prints why).

Threads: each worker sets ``torch.set_num_threads(threads)``; a local executor gives each of
its ``workers`` processes ``max(1, cores // workers)`` threads when no other peecctl job runs
on the host, their share of the cores beside those jobs otherwise (:mod:`peecctl.core.foundation.threads`),
a Ray task ``cpus_per_job``. A config's explicit ``training.torch_threads`` (> 0) wins over both.
"""

from __future__ import annotations

import concurrent.futures as cf
import importlib.util
import multiprocessing
import os
import queue as queue_module
import shutil
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any
from urllib.parse import quote

import pandas as pd
import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from peecctl.core.analysis.metrics import compute_metrics
from peecctl.core.experiments.evaluation import evaluate
from peecctl.core.experiments.stored_players import stored_params
from peecctl.core.foundation.config import PEECConfig, config_hash, from_dict, to_dict
from peecctl.core.foundation.errors import UsageError
from peecctl.core.foundation.serialization import pack, unpack
from peecctl.core.foundation.threads import torch_threads
from peecctl.core.learning.training import CoTraining, MemorySink
from peecctl.core.store.checkpoints import write_atomic
from peecctl.core.store.models import RunStatus

#: Seconds between heartbeats of the runs in flight (see ``store.lifecycle``).
HEARTBEAT_S = 30.0
#: How often the driver wakes up to refresh the display and the heartbeats.
POLL_S = 1.0
RESUME_CHECKPOINT = "resume.pt"
#: The folder, under the store's artifacts folder, of the sweep jobs' resume states.
SWEEP_STATE_DIR = "sweeps"
JOB_STATE_VERSION = 1
_ERROR_CHARS = 8000


# -- jobs --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Job:
    """One configuration of an experiment: trained, then evaluated on the held-out set.

    Attributes:
        name: unique and deterministic inside the experiment (it names the run), e.g. ``pursuer-only-seed1``.
        config: the resolved config, ``config.to_dict(cfg)`` (plain data: it travels to any worker).
        eval_episodes: held-out episodes of the evaluation (SPEC: 500).
        eval_seed: the evaluation seed; None: the config's ``evaluation.seed``.
        device: torch device of the worker (``cpu`` or ``cuda``).
        state_dir: the folder of the job's resume state (:func:`job_state_dir`; the driver sets
            it); None: kept in memory only.
        resume: continue from the resume state in ``state_dir`` if there is one for this job's
            config; otherwise (and when False) the folder is emptied and training starts at 0.
        stored: (role, name) -> :class:`~peecctl.core.learning.stored.StoredPlayer` of every ``run:...``
            the config names (frozen opponents, starting points), loaded by the driver.
    """

    name: str
    config: dict
    eval_episodes: int = 500
    eval_seed: int | None = None
    device: str = "cpu"
    state_dir: str | None = None
    resume: bool = False
    stored: dict = field(default_factory=dict)

    @property
    def method(self) -> str:
        return str(self.config["method"]["name"])

    @property
    def seed(self) -> int:
        return int(self.config["training"]["seed"])

    def peec_config(self) -> PEECConfig:
        return from_dict(self.config)


@dataclass
class JobResult:
    """What a job sends back to the driver (plain data, picklable).

    Attributes:
        name: the job's name.
        rows: the curve (metric rows ``{key, step, episode, value}`` of ``MemorySink``).
        checkpoints: ``"step-N"`` -> packed policy state; ``"resume.pt"`` -> packed training
            state, only when the job failed (see the module docstring).
        eval_set: the evaluation set id, None when the job failed before evaluating.
        episodes: one record per held-out episode (``rollout.play_episodes``), or None.
        seconds: wall seconds of the job (training and evaluation).
        train_seconds: of which training.
        episodes_trained: training episodes done.
        error: ``"Type: message"`` and the traceback when the job raised, else None.
        resumed_from: the training episodes of the resume state the job continued from, or None.
        note: a line for the driver to show (the resume state could not be written), or None.
    """

    name: str
    rows: list[dict] = field(default_factory=list)
    checkpoints: dict[str, Any] = field(default_factory=dict)
    eval_set: str | None = None
    episodes: pd.DataFrame | None = None
    seconds: float = 0.0
    train_seconds: float = 0.0
    episodes_trained: int = 0
    error: str | None = None
    resumed_from: int | None = None
    note: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


def _describe(exc: BaseException) -> str:
    head = f"{type(exc).__name__}: {exc}".strip()
    tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    return f"{head}\n\n{tb[-_ERROR_CHARS:]}"


#: In a local worker process: the queue :func:`run_job` reports (job name, episodes trained) to.
_PROGRESS: Any = None


def _init_worker(progress) -> None:
    """A local worker's initializer: ignore Ctrl-C (the driver decides) and keep the progress queue."""
    global _PROGRESS
    _ignore_sigint()
    _PROGRESS = progress


def job_state_dir(artifacts_dir: str | os.PathLike, experiment: str, job_name: str) -> Path:
    """``<artifacts>/sweeps/<experiment>/<job>``: where a sweep job keeps its resume state (each
    name percent-encoded into one folder name)."""
    def folder(name: str) -> str:
        text = quote(name, safe="")
        return text.replace(".", "%2E") if set(text) <= {"."} else text

    return Path(artifacts_dir) / SWEEP_STATE_DIR / folder(experiment) / folder(job_name)


@dataclass
class JobState:
    """A sweep job at its last validation, as its state folder holds it (packed, see serialization)."""

    episodes: int
    training: Any                # pack(CoTraining.state_dict())
    rows: list[dict]             # the curve rows logged so far
    checkpoints: dict[str, Any]  # "step-N" -> pack(policy state), every validation so far


def read_job_state(folder: str | os.PathLike | None, job: Job) -> JobState | None:
    """The resume state in ``folder`` if it is ``job``'s (same name and config), else None."""

    path = Path(folder) / RESUME_CHECKPOINT if folder else None
    if path is None or not path.is_file():
        return None
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
        if (saved.get("version"), saved.get("job"), saved.get("config_hash")) != (
                JOB_STATE_VERSION, job.name, config_hash(job.peec_config())):
            return None
        checkpoints = {name: torch.load(path.parent / f"{name}.pt", map_location="cpu", weights_only=True)
                       for name in saved["checkpoints"]}
    except Exception:  # unreadable or incomplete: the job starts over, as without a state
        return None
    return JobState(int(saved["episodes"]), saved["training"], unpack(saved["rows"]), checkpoints)


def _job_sink(job: Job, folder: Path | None):
    """A ``MemorySink`` for ``job`` that also puts (name, episodes trained) on the worker's
    progress queue whenever training logs rows, if there is a queue, and with a ``folder``
    writes every policy checkpoint there and the resume state as the job's state (see the
    module docstring) instead of keeping it in memory."""

    digest = config_hash(job.peec_config())

    class JobSink(MemorySink):
        def log_metrics(self, rows) -> int:
            rows = list(rows)
            episodes = [int(r["episode"]) for r in rows if r.get("episode") is not None]
            if episodes and _PROGRESS is not None:
                try:
                    _PROGRESS.put_nowait((job.name, max(episodes)))
                except Exception:  # progress is a courtesy: never fail a job for it
                    pass
            return super().log_metrics(rows)

        def save_checkpoint(self, obj, *, step=None, name=None, keep_last=None):
            if folder is None:
                return super().save_checkpoint(obj, step=step, name=name, keep_last=keep_last)
            if name == RESUME_CHECKPOINT:  # after this validation's rows and policy checkpoint
                steps = [k for k in self.checkpoints if k != RESUME_CHECKPOINT]
                write_atomic({"version": JOB_STATE_VERSION, "job": job.name, "config_hash": digest,
                              "episodes": int(obj["episodes"]), "training": obj, "rows": pack(self.rows),
                              "checkpoints": steps}, folder / RESUME_CHECKPOINT)
                return None
            super().save_checkpoint(obj, step=step, name=name, keep_last=keep_last)
            write_atomic(obj, folder / f"{name or f'step-{step}'}.pt")
            return None

    return JobSink()


def _prepare_state_dir(job: Job) -> tuple[Path | None, JobState | None, str | None]:
    """The job's state folder (None where it cannot be written), the state to resume from, and
    why the folder cannot be used (or None)."""
    if job.state_dir is None:
        return None, None, None
    folder = Path(job.state_dir)
    state = read_job_state(folder, job) if job.resume else None
    try:
        if state is None and folder.exists():
            shutil.rmtree(folder)  # another job's or an older config's: start over
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return None, None, (f"{job.name}: cannot write its resume state at {folder} ({exc.strerror or exc}); "
                            "if it is killed, --resume trains it from episode 0")
    return folder, state, None


def run_job(job: Job, torch_threads: int = 1) -> JobResult:
    """Co-train ``job``'s config (or continue it from its resume state, ``job.resume``), evaluate
    its final policies on the held-out set; never raises (an exception becomes
    ``JobResult.error``, with what was computed before it). In a local worker it also reports
    the episodes trained so far to the driver (see :class:`LocalExecutor`)."""

    tic = time.perf_counter()
    result = JobResult(name=job.name)
    sink = None
    trainer = None
    try:
        config = job.peec_config()
        torch.set_num_threads(max(1, config.training.torch_threads or int(torch_threads)))
        folder, state, result.note = _prepare_state_dir(job)
        sink = _job_sink(job, folder)
        trainer = CoTraining(config, job.device, stored=job.stored)
        if state is not None:
            trainer.load_state_dict(unpack(state.training))
            sink.rows, sink.checkpoints = list(state.rows), dict(state.checkpoints)
            result.resumed_from = state.episodes
        trainer.run(sink)
        result.train_seconds = time.perf_counter() - tic
        if config.training.opponents.learner == "both":  # a single learner's own pair is no pair: not evaluated
            result.eval_set, result.episodes = evaluate(
                config, trainer.policy_state_dict(), episodes=job.eval_episodes, eval_seed=job.eval_seed,
                device=job.device)
    except Exception as exc:  # the driver records it; KeyboardInterrupt is not caught
        result.error = _describe(exc)
    if sink is not None:
        result.rows = sink.rows
        result.checkpoints = {k: v for k, v in sink.checkpoints.items()
                              if k != RESUME_CHECKPOINT or result.error is not None}
    result.episodes_trained = trainer.episodes_done if trainer is not None else 0
    result.seconds = time.perf_counter() - tic
    return result


def recover_from_state(job: Job, result: JobResult) -> JobResult:
    """A failed job's result completed from its state folder: the curve and policy checkpoints
    up to the last validation when the worker died without sending them, and ``resume.pt``
    (so that ``peecctl train --resume RUN`` can continue the FAILED run)."""
    state = read_job_state(job.state_dir, job)
    if state is None:
        return result
    if not result.rows:
        result.rows = list(state.rows)
        result.checkpoints = {**state.checkpoints, **result.checkpoints}
        result.episodes_trained = max(result.episodes_trained, state.episodes)
    result.checkpoints.setdefault(RESUME_CHECKPOINT, state.training)
    return result


def parse_seeds(text: str | None) -> list[int] | None:
    """``"0,1,2"`` -> ``[0, 1, 2]``; None stays None. Refuses negatives, repeats and non-integers."""
    if text is None:
        return None
    parts = [p.strip() for p in str(text).split(",")]
    try:
        seeds = [int(p) for p in parts]
    except ValueError:
        raise UsageError(f"--seeds {text!r}: give integers separated by commas, e.g. --seeds 0,1,2") from None
    if any(s < 0 for s in seeds):
        raise UsageError(f"--seeds {text!r}: seeds must be >= 0")
    if len(set(seeds)) != len(seeds):
        raise UsageError(f"--seeds {text!r} repeats a seed")
    return seeds


def sweep_jobs(configs: Mapping[str, PEECConfig], seeds: Sequence[int] | None = None, *,
               eval_episodes: int = 500, eval_seed: int | None = None, device: str = "cpu") -> list[Job]:
    """A job per (configuration, seed), configurations outer: name ``<configuration>-seed<S>``,
    ``training.seed = S``. Without ``seeds``, each config's own ``training.seed``."""
    if eval_episodes < 1:
        raise UsageError("--eval-episodes must be at least 1")
    jobs = []
    for name, config in configs.items():
        for seed in (seeds if seeds else [config.training.seed]):
            cfg = from_dict({"training": {"seed": int(seed)}}, config)
            jobs.append(Job(f"{name}-seed{int(seed)}", to_dict(cfg), eval_episodes, eval_seed, device))
    names = [j.name for j in jobs]
    if len(set(names)) != len(names):
        raise UsageError("two jobs of the sweep have the same name: " + ", ".join(sorted({n for n in names if names.count(n) > 1})))
    return jobs


# -- executors ---------------------------------------------------------------------------------


class Executor:
    """Runs :func:`run_job` somewhere. ``slots``: how many jobs it runs at once."""

    slots: int = 1
    name: str = "executor"
    notice: str | None = None  # a line to show at the start (the torch threads each job gets)

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def submit(self, job: Job) -> Any:
        raise NotImplementedError

    def wait(self, handles: Sequence[Any], timeout: float) -> list[tuple[Any, JobResult]]:
        """The handles done within ``timeout`` seconds, each with its result."""
        raise NotImplementedError

    def stop(self) -> None:
        """Stop every job now (Ctrl-C): nothing more comes back."""

    def progress(self) -> dict[str, int]:
        """Episodes trained so far by the running jobs that reported since the last call, by job name."""
        return {}

    def close(self) -> None:
        pass


def _ignore_sigint() -> None:
    # Ctrl-C reaches the whole process group; the driver alone decides, and stops the workers.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class LocalExecutor(Executor):
    """``workers`` processes of this machine (``ProcessPoolExecutor``, "spawn" start method).

    Each worker runs torch on ``threads`` threads, default its share of the cores beside the
    other peecctl jobs of the host (:func:`peecctl.core.foundation.threads.torch_threads`: ``max(1, cores //
    workers)`` when alone), so the workers together use the machine's cores without fighting
    over them; :attr:`notice` says when the share is smaller because other jobs run. The
    workers report the episodes each job has trained through a queue (:meth:`progress`), for
    the display.
    """

    name = "local"

    def __init__(self, workers: int | None = None, threads: int | None = None):

        workers = local_workers(workers)
        if workers < 1:
            raise UsageError("--workers must be at least 1")
        self.slots = self.workers = workers
        if threads is None:
            self.threads, self.notice = torch_threads(jobs=workers)
        else:
            self.threads = int(threads)
        self._pool: cf.ProcessPoolExecutor | None = None
        self._progress = None  # the workers' progress queue, made with the pool

    def _ensure_pool(self) -> cf.ProcessPoolExecutor:
        broken = self._pool is not None and getattr(self._pool, "_broken", False)
        if self._pool is None or broken:
            if broken:
                self._pool.shutdown(wait=False, cancel_futures=True)
            context = multiprocessing.get_context("spawn")
            if self._progress is None:
                self._progress = context.Queue()
            self._pool = cf.ProcessPoolExecutor(max_workers=self.workers, mp_context=context,
                                                initializer=_init_worker, initargs=(self._progress,))
        return self._pool

    def progress(self) -> dict[str, int]:
        latest: dict[str, int] = {}
        while self._progress is not None:
            try:
                name, episodes = self._progress.get_nowait()
            except (queue_module.Empty, OSError, ValueError):
                break
            latest[name] = max(episodes, latest.get(name, 0))
        return latest

    def submit(self, job: Job) -> cf.Future:
        return self._ensure_pool().submit(run_job, job, self.threads)

    def wait(self, handles, timeout):
        done, _ = cf.wait(handles, timeout=timeout, return_when=cf.FIRST_COMPLETED)
        out = []
        for future in done:
            try:
                out.append((future, future.result()))
            except BaseException as exc:  # the worker died (BrokenProcessPool) or the pickling failed
                out.append((future, JobResult(name="?", error=_describe(exc))))
        return out

    def stop(self) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        processes = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            if process.is_alive():
                process.terminate()
        for process in processes:
            process.join(timeout=5)
        self._progress = None  # a worker killed while putting may have left it half-written

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        if self._progress is not None:
            self._progress.close()
            self._progress = None


def _import_ray():
    try:
        # lazy: ray is an optional extra (peecctl[ray])
        import ray
    except ImportError:
        raise UsageError("--executor ray needs Ray: pip install 'peecctl[ray]'") from None
    return ray


class RayExecutor(Executor):
    """:func:`run_job` as Ray tasks of ``cpus_per_job`` CPUs (torch threads) each.

    ``address``: an existing cluster (``ray://host:10001`` or ``host:6379``, as ``ray.init``
    takes it); None starts a local Ray instance (or joins the one ``RAY_ADDRESS`` names).
    The workers need peecctl installed; they get jobs and send back results, never a store.
    """

    name = "ray"

    def __init__(self, address: str | None = None, cpus_per_job: int = 1):
        if cpus_per_job < 1:
            raise UsageError("cpus_per_job must be at least 1")
        self.ray = ray = _import_ray()
        self.cpus_per_job = int(cpus_per_job)
        self._started = not ray.is_initialized()
        if self._started:
            try:
                ray.init(address=address, include_dashboard=False, log_to_driver=False)
            except Exception as exc:
                where = f"the Ray cluster at {address}" if address else "a local Ray instance"
                raise UsageError(f"cannot connect to {where}: {exc}") from None
        cpus = float(ray.cluster_resources().get("CPU", 1))
        self.slots = max(1, int(cpus // self.cpus_per_job))
        self._task = ray.remote(num_cpus=self.cpus_per_job, max_retries=0)(run_job)

    def submit(self, job: Job):
        return self._task.remote(job, self.cpus_per_job)

    def wait(self, handles, timeout):
        ready, _ = self.ray.wait(list(handles), num_returns=1, timeout=timeout)
        out = []
        for ref in ready:
            try:
                out.append((ref, self.ray.get(ref)))
            except Exception as exc:  # the task's worker died
                out.append((ref, JobResult(name="?", error=_describe(exc))))
        return out

    def stop(self) -> None:
        pass  # close() cancels what is still pending

    def cancel(self, handles) -> None:
        for ref in handles:
            try:
                self.ray.cancel(ref, force=True)
            except Exception:  # already done or gone
                pass

    def close(self) -> None:
        if self._started and self.ray.is_initialized():
            self.ray.shutdown()
            self._started = False


def check_executor(kind: str, *, workers: int | None = None, address: str | None = None) -> None:
    """Refuse executor options that cannot work (before a store is opened or a worker started)."""
    if kind not in ("local", "ray"):
        raise UsageError(f"unknown --executor {kind!r}: choose local or ray")
    if workers is not None and workers < 1:
        raise UsageError("--workers must be at least 1")
    if kind == "local" and address is not None:
        raise UsageError("--address is the Ray cluster of --executor ray; drop it or use --executor ray")
    if kind == "ray":
        if workers is not None:
            raise UsageError("--workers sets local processes; with --executor ray the cluster's CPUs decide")

        if importlib.util.find_spec("ray") is None:
            _import_ray()


def local_workers(workers: int | None) -> int:
    """The processes a local executor runs: ``workers``, or one per core of the machine."""
    return (os.cpu_count() or 1) if workers is None else int(workers)


def make_executor(kind: str, *, workers: int | None = None, address: str | None = None) -> Executor:
    """``local`` (``workers`` processes) or ``ray`` (at ``address``, or a local instance)."""
    check_executor(kind, workers=workers, address=address)
    return LocalExecutor(workers) if kind == "local" else RayExecutor(address)


# -- the driver ----------------------------------------------------------------------------------


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM stopped a sweep; ``summaries`` says what each job had come to."""

    def __init__(self, reason: str, summaries: list[dict]):
        super().__init__(reason)
        self.summaries = summaries


@contextmanager
def _sigterm_as_interrupt():
    """SIGTERM raises KeyboardInterrupt in the driver (main thread only), like Ctrl-C."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt(f"stopped by {signal.Signals(signum).name}")

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _checkpoint_step(name: str) -> int | None:
    if name.startswith("step-"):
        return int(name.removeprefix("step-"))
    return None


def write_result(store, run_id: str, result: JobResult) -> str:
    """Write a job's result into its run and end it; returns the run's status."""

    store.log_metrics(run_id, result.rows)
    for name, obj in result.checkpoints.items():
        step = _checkpoint_step(name)
        if step is None:
            store.save_checkpoint(run_id, obj, name=name)
        else:
            store.save_checkpoint(run_id, obj, step=step)
    if result.episodes is not None and result.eval_set is not None:
        store.add_episodes(run_id, result.eval_set, result.episodes)
    status = RunStatus.FINISHED if result.ok else RunStatus.FAILED
    store.end_run(run_id, status, error=result.error)
    return status.value


def _summary(job: Job, run_id: str | None, status: str, result: JobResult | None = None,
             skipped: bool = False, error: str | None = None) -> dict:
    out = {"job": job.name, "run": run_id, "method": job.method, "seed": job.seed, "status": status,
           "skipped": skipped, "seconds": None, "episodes": None, "resumed_from": None, "eval_set": None,
           "error": None}
    if result is not None:
        out.update(seconds=round(result.seconds, 2), episodes=result.episodes_trained, eval_set=result.eval_set,
                   resumed_from=result.resumed_from)
        error = error or result.error
        if result.episodes is not None and len(result.episodes):

            width = float(job.config["game"]["width"])
            metrics = compute_metrics(result.episodes, width)
            out.update({k: metrics[k].value for k in ("P_win", "P_shot", "P_timeout", "C_ratio", "C_gap", "BIAC")})
    out["error"] = error.splitlines()[0] if error else None
    return out


def plan_sweep(store, experiment: str, jobs: Sequence[Job], resume: bool) -> tuple[list[Job], dict[str, str], list[dict]]:
    """Which jobs to run, which old runs they replace (job name -> run id) and the skipped jobs' summaries.

    Refuses (before anything is written) a sweep whose job names are already runs of the
    experiment without ``resume``; with ``resume``, a FINISHED run trained with another config
    than its job's, and a RUNNING one whose driver may still be running it. A RUNNING run whose
    driver is gone (``Store.release_run``) is marked FAILED, said on stderr, and rerun.
    """
    names = [j.name for j in jobs]
    if len(set(names)) != len(names):
        raise UsageError("the jobs of a sweep need unique names")
    existing = store.runs(experiment=experiment)
    by_name: dict[str, list[dict]] = {}
    for row in existing.to_dict("records"):
        by_name.setdefault(row["name"], []).append(row)
    todo, replaces, skipped = [], {}, []
    clashes = [n for n in names if n in by_name]
    if clashes and not resume:
        raise UsageError(
            f"experiment {experiment!r} already has runs named {', '.join(clashes)}: add --resume to rerun "
            "only its unfinished jobs, or choose another --experiment")
    for job in jobs:
        rows = by_name.get(job.name, [])
        finished = [r for r in rows if r["status"] == "FINISHED"]
        running = [r for r in rows if r["status"] == "RUNNING"]
        if finished:
            run = finished[-1]
            if run["config_hash"] != config_hash(job.peec_config()):
                raise UsageError(
                    f"run {run['id']} ({job.name}) of experiment {experiment!r} was trained with another config "
                    "than this sweep's job: resume with the options it was started with, or use another --experiment")
            skipped.append(_summary(job, run["id"], "FINISHED", skipped=True))
            continue
        for run in running:  # its driver may be gone: then it is FAILED now and rerun like one
            released = store.release_run(run["id"])  # refuses one whose driver may still run it
            if released:
                print(f"peecctl: {released}; rerunning its job", file=sys.stderr)
        if rows:
            replaces[job.name] = rows[-1]["id"]
        todo.append(job)
    return todo, replaces, skipped


class _Display:
    """The Rich progress of a sweep on stderr: jobs done / running / failed."""

    def __init__(self, total: int, title: str, enabled: bool):
        self.enabled = enabled
        if not enabled:
            return

        self.console = Console(stderr=True)
        self.progress = Progress(
            TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TextColumn("running {task.fields[running]}  failed {task.fields[failed]}  {task.fields[jobs]}"),
            console=self.console, transient=False)
        self.task = self.progress.add_task(title, total=total, running=0, failed=0, jobs="")

    def __enter__(self):
        if self.enabled:
            self.progress.__enter__()
        return self

    def __exit__(self, *exc):
        if self.enabled:
            self.progress.__exit__(*exc)

    def update(self, done: int, running: int, failed: int, line: str | None = None, jobs: str = "") -> None:
        if not self.enabled:
            return
        self.progress.update(self.task, completed=done, running=running, failed=failed, jobs=jobs)
        if line:
            self.progress.console.print(line)


def running_text(running: Sequence[Job], trained: Mapping[str, int]) -> str:
    """``neither-seed0 4,250/9,000 episodes, both-seed0 4,120/9,000``: the jobs in flight that reported."""
    parts = [f"{job.name} {trained[job.name]:,}/{int(job.config['training']['episodes']):,}"
             for job in running if job.name in trained]
    return (", ".join(parts) + " episodes") if parts else ""


def run_sweep(store, experiment: str, jobs: Sequence[Job], executor: Executor, *, resume: bool = False,
              progress: bool = True, on_result: Callable[[dict], None] | None = None) -> list[dict]:
    """Run ``jobs`` on ``executor``; the driver (this process) alone writes the store.

    A job's run is created RUNNING (name = job name, method = the config's method) when the job
    is handed to a worker; at most ``executor.slots`` are in flight. Returns one summary per job
    (in job order): job, run, method, seed, status (FINISHED / FAILED / KILLED / PENDING for a
    job never started because the sweep was stopped), skipped (resume), seconds, episodes,
    eval_set, the headline metrics, error (first line). Ctrl-C / SIGTERM: unfinished runs are
    ended KILLED, then KeyboardInterrupt is raised again.
    """

    jobs = list(jobs)
    todo, replaces, skipped = plan_sweep(store, experiment, jobs, resume)
    summaries: dict[str, dict] = {s["job"]: s for s in skipped}
    queue = list(todo)
    in_flight: dict[Any, tuple[Job, str]] = {}
    failed = 0
    done = len(skipped)
    trained: dict[str, int] = {}  # episodes trained so far, by job name, as the workers report them
    last_beat = time.monotonic()
    title = f"{experiment} ({executor.name})"

    def finish(job: Job, run_id: str, result: JobResult) -> str:
        try:
            if not result.ok:
                result = recover_from_state(job, result)
            status = write_result(store, run_id, result)
            error = None
            if status == "FINISHED" and job.state_dir is not None:
                shutil.rmtree(job.state_dir, ignore_errors=True)  # a FINISHED run is not resumed
        except Exception as exc:  # the store refused the result: the run fails, the sweep goes on
            error = f"writing the result failed: {_describe(exc)}"
            store.end_run(run_id, RunStatus.FAILED, error=error)
            status = "FAILED"
        summaries[job.name] = _summary(job, run_id, status, result, error=error)
        if on_result is not None:
            on_result(summaries[job.name])
        return status

    with _sigterm_as_interrupt(), _Display(len(jobs), title, progress) as display:
        display.update(done, 0, 0)
        try:
            while queue or in_flight:
                while queue and len(in_flight) < executor.slots:
                    job = queue.pop(0)
                    old = replaces.get(job.name)
                    job = replace(job, state_dir=str(job_state_dir(store.artifacts_dir, experiment, job.name)),
                                  resume=old is not None)
                    if old is not None:
                        store.delete_run(old)  # soft: its rows stay, hidden; the rerun names it retry_of
                    run_id = store.create_run(job.method, config=job.peec_config(), experiment=experiment,
                                              name=job.name, device=job.device, retry_of=old,
                                              extra_params=stored_params(job.stored))
                    token = ("submitting", run_id)  # so an interrupt here still ends the run
                    in_flight[token] = (job, run_id)
                    in_flight[executor.submit(job)] = in_flight.pop(token)
                trained.update(executor.progress())
                display.update(done, len(in_flight), failed,
                               jobs=running_text([job for job, _ in in_flight.values()], trained))
                for handle, result in executor.wait(list(in_flight), POLL_S):
                    job, run_id = in_flight[handle]
                    result.name = job.name
                    status = finish(job, run_id, result)
                    del in_flight[handle]  # only now: an interrupt while writing still ends the run KILLED
                    done += 1
                    failed += status != "FINISHED"
                    mark = "[green]finished[/]" if status == "FINISHED" else "[red]FAILED[/]"
                    first = summaries[job.name]["error"]
                    since = f" (resumed from episode {result.resumed_from})" if result.resumed_from else ""
                    display.update(done, len(in_flight), failed,
                                   f"{job.name}: {mark} in {result.seconds:.1f} s{since}" + (f" ({first})" if first else ""))
                    if result.note:
                        display.update(done, len(in_flight), failed, f"[yellow]{result.note}[/]")
                if in_flight and time.monotonic() - last_beat > HEARTBEAT_S:
                    for _, run_id in in_flight.values():
                        store.heartbeat(run_id)
                    last_beat = time.monotonic()
        except BaseException as exc:
            executor.stop()
            if isinstance(executor, RayExecutor):
                executor.cancel(list(in_flight))
            reason = str(exc) if isinstance(exc, KeyboardInterrupt) and str(exc) else (
                "stopped by Ctrl-C" if isinstance(exc, KeyboardInterrupt) else f"the sweep's driver failed: {_describe(exc)}")
            status = RunStatus.KILLED if isinstance(exc, KeyboardInterrupt) else RunStatus.FAILED
            for job, run_id in in_flight.values():
                if store.run(run_id)["status"] == RunStatus.FINISHED.value:  # ended just before the interrupt
                    summaries.setdefault(job.name, _summary(job, run_id, RunStatus.FINISHED.value))
                    continue
                store.end_run(run_id, status, error=reason)
                summaries[job.name] = _summary(job, run_id, status.value, error=reason)
            for job in jobs:
                summaries.setdefault(job.name, _summary(job, None, "PENDING"))
            if isinstance(exc, KeyboardInterrupt):
                raise SweepInterrupted(reason, [summaries[j.name] for j in jobs]) from None
            raise
    return [summaries[j.name] for j in jobs]


def summaries_failed(summaries: Iterable[Mapping]) -> int:
    return sum(1 for s in summaries if s["status"] == "FAILED")


__all__ = [
    "Executor", "Job", "JobResult", "JobState", "LocalExecutor", "RayExecutor", "SweepInterrupted", "check_executor",
    "job_state_dir", "make_executor", "parse_seeds", "plan_sweep", "read_job_state", "recover_from_state", "run_job",
    "run_sweep", "sweep_jobs", "write_result",
]

