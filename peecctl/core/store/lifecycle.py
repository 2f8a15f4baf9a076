"""A run's life in runs.db: RUNNING, then FINISHED, FAILED or KILLED, never left RUNNING by a crash.

A training loop holds a :class:`RunRecorder` for the length of the run::

    with store.start_run("shadow", config=cfg, experiment="table2", device="cpu") as run:
        for step in range(start, total):
            losses = train_one_step(...)
            run.log_metrics([{"key": "loss/critic", "step": step, "value": losses.critic}])
            if step % 1000 == 0 or run.should_stop:
                run.save_checkpoint({"model": model.state_dict(), "step": step}, step=step)
            if run.should_stop:      # SIGINT or SIGTERM arrived: the step is saved, stop here
                break

How it ends:

- the block finishes normally: FINISHED;
- SIGINT or SIGTERM arrived: the handlers only set :attr:`RunRecorder.should_stop`, the loop
  saves its step and leaves the block, and the run is KILLED ("stopped by SIGTERM"). A second
  signal does not wait for the loop: it raises KeyboardInterrupt;
- KeyboardInterrupt (also without the handlers): KILLED;
- any other exception: FAILED, with the exception and its traceback as the error;
- the process dies without running Python (SIGKILL, power loss): the run stays RUNNING until
  ``peecctl runs reap`` or ``peecctl train --resume`` finds its process gone (at once on its
  own host, see :mod:`processes`; after the heartbeat grace from another) and marks it FAILED.

A daemon thread stamps the heartbeat every ``heartbeat_interval`` seconds while the run is open.
"""

from __future__ import annotations

import signal
import sys
import threading
import traceback
from typing import TYPE_CHECKING, Any

from peecctl.core.store.models import RunStatus

if TYPE_CHECKING:
    from collections.abc import Iterable, Mapping

    from peecctl.core.store.checkpoints import CheckpointInfo
    from peecctl.core.store.store import Store

HEARTBEAT_INTERVAL_S = 30.0  # how often a running run stamps its heartbeat
REAP_GRACE_S = 300.0  # `runs reap` default for other hosts' runs: ten missed heartbeats mean it is gone
_ERROR_CHARS = 8000  # the tail of a traceback kept in runs.error
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def describe_exception(exc: BaseException) -> str:
    """``"Type: message"`` on the first line, then the traceback's last ``_ERROR_CHARS``."""
    head = f"{type(exc).__name__}: {exc}".strip()
    tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    return f"{head}\n\n{tb[-_ERROR_CHARS:]}"


class RunRecorder:
    """The open side of one RUNNING run: heartbeat, signal handling, metrics, checkpoints, end.

    Parameters
    ----------
    store:
        The :class:`Store` holding the run.
    run_id:
        The run, created RUNNING (``Store.start_run`` creates it and builds this).
    heartbeat_interval:
        Seconds between heartbeat stamps (> 0); ``0`` turns the thread off (call
        :meth:`heartbeat` yourself).
    handle_signals:
        Catch SIGINT and SIGTERM while the run is open, so the loop can save and stop
        (:attr:`should_stop`). Only possible in the main thread; ignored elsewhere.
    """

    def __init__(self, store: Store, run_id: str, *, heartbeat_interval: float = HEARTBEAT_INTERVAL_S,
                 handle_signals: bool = True) -> None:
        if heartbeat_interval < 0:
            raise ValueError("heartbeat_interval must be >= 0")
        self.store = store
        self.id = run_id
        self.heartbeat_interval = heartbeat_interval
        self.handle_signals = handle_signals
        self.stop_signal: str | None = None
        self.status: RunStatus | None = None  # set once the run has ended
        self._stop_heartbeat = threading.Event()
        self._thread: threading.Thread | None = None
        self._previous_handlers: dict[int, Any] = {}

    # -- opening --------------------------------------------------------------------------

    def start(self) -> RunRecorder:
        """Start the heartbeat thread and install the signal handlers (``with`` does this)."""
        if self.heartbeat_interval > 0 and self._thread is None:
            self._thread = threading.Thread(target=self._beat, name=f"heartbeat-{self.id}", daemon=True)
            self._thread.start()
        if (self.handle_signals and not self._previous_handlers
                and threading.current_thread() is threading.main_thread()):
            for signum in _STOP_SIGNALS:
                self._previous_handlers[signum] = signal.signal(signum, self._on_signal)
        return self

    def __enter__(self) -> RunRecorder:
        return self.start()

    def _beat(self) -> None:
        warned = False
        while not self._stop_heartbeat.wait(self.heartbeat_interval):
            try:
                self.store.heartbeat(self.id)
            except Exception as exc:  # a missed beat must not kill training; the next one retries
                if not warned:
                    print(f"peecctl: heartbeat of run {self.id} failed: {exc}", file=sys.stderr)
                    warned = True

    def _on_signal(self, signum: int, _frame) -> None:
        if self.stop_signal is not None:
            raise KeyboardInterrupt(f"second stop signal ({signal.Signals(signum).name})")
        self.stop_signal = signal.Signals(signum).name
        print(f"peecctl: {self.stop_signal} received: run {self.id} stops after this step "
              "(send it again to stop at once)", file=sys.stderr)

    @property
    def should_stop(self) -> bool:
        """True once SIGINT or SIGTERM arrived: save the current step and leave the loop."""
        return self.stop_signal is not None

    # -- while running --------------------------------------------------------------------

    def heartbeat(self) -> None:
        """Stamp the heartbeat now (the thread does this on its own every interval)."""
        self.store.heartbeat(self.id)

    def log_metrics(self, rows: Iterable[Mapping[str, Any]]) -> int:
        """:meth:`Store.log_metrics` for this run."""
        return self.store.log_metrics(self.id, rows)

    def log(self, key: str, value: float, step: int, episode: int | None = None) -> None:
        """One curve point of this run."""
        self.store.log_metric(self.id, key, value, step, episode)

    def add_episodes(self, eval_set: str, episodes) -> int:
        """:meth:`Store.add_episodes` for this run."""
        return self.store.add_episodes(self.id, eval_set, episodes)

    def save_checkpoint(self, obj: Any, *, step: int | None = None, name: str | None = None,
                        keep_last: int | None = None) -> CheckpointInfo:
        """:func:`checkpoints.save_checkpoint` for this run."""
        return self.store.save_checkpoint(self.id, obj, step=step, name=name, keep_last=keep_last)

    def load_checkpoint(self, *, step: int | None = None, name: str | None = None,
                        map_location: Any = "cpu") -> Any:
        """:func:`checkpoints.load_checkpoint` of this run (the latest one by default)."""
        return self.store.load_checkpoint(self.id, step=step, name=name, map_location=map_location)

    # -- ending ---------------------------------------------------------------------------

    def _stop_beating(self) -> None:
        self._stop_heartbeat.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def _restore_signals(self) -> None:
        for signum, handler in self._previous_handlers.items():
            signal.signal(signum, handler)
        self._previous_handlers.clear()

    def _close(self) -> None:
        self._stop_beating()
        self._restore_signals()

    def end(self, status: RunStatus | str | None = None, error: str | None = None) -> RunStatus:
        """End the run now: ``status`` or, by default, KILLED after a stop signal, else FINISHED."""
        self._stop_beating()
        try:
            if status is None:
                status = RunStatus.KILLED if self.should_stop else RunStatus.FINISHED
            status = RunStatus(status)
            if status is RunStatus.KILLED and error is None and self.stop_signal:
                error = f"stopped by {self.stop_signal}"
            self.store.end_run(self.id, status, error)
            self.status = status
        finally:
            # Our handlers stay until the status is written: a SIGTERM now must not kill the
            # process with the run still RUNNING.
            self._restore_signals()
        return status

    def __exit__(self, exc_type, exc, tb) -> bool:
        if self.status is not None:  # ended explicitly inside the block
            self._close()
            return False
        if exc is None:
            status, error = None, None
        elif isinstance(exc, KeyboardInterrupt):
            status = RunStatus.KILLED
            error = f"stopped by {self.stop_signal or 'SIGINT'} (KeyboardInterrupt)"
        elif isinstance(exc, SystemExit) and exc.code in (0, None):
            status, error = None, None
        else:
            status, error = RunStatus.FAILED, describe_exception(exc)
        try:
            self.end(status, error)
        except Exception as store_exc:
            if exc is None:
                raise
            # Never hide the training error behind a bookkeeping one; reap will mark the run.
            print(f"peecctl: could not record the end of run {self.id}: {store_exc}", file=sys.stderr)
        return False
