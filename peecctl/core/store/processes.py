"""Whether the process that holds a RUNNING run is still there: its host, its pid, its start time.

A run records the host name and pid of the process that writes it (``provenance``), and that
process stamps ``heartbeat_at`` while the run is open. On the run's own host the pid answers
at once: no such process (or a zombie) means the run's process is gone. A pid can be reused
by a later process, so a live pid counts only if that process started before the run's last
heartbeat: the run's process was alive then with this pid, and two processes never hold one
pid at the same time, so a process with the pid that started earlier and is alive now is the
run's own. Process start times come from ``/proc`` (Linux); without ``/proc`` a live pid is
taken as the run's process. A run of another host cannot be checked from here: only its
heartbeat tells (``peecctl runs reap --grace``).
"""

from __future__ import annotations

import enum
import os
import socket
from datetime import datetime, timedelta, timezone
from pathlib import Path

#: A process that started this long after the run's last heartbeat reuses the run's pid.
#: (``/proc/stat``'s boot time has whole seconds, so start times read up to ~1 s early.)
PID_REUSE_SLACK_S = 2.0


class ProcessState(str, enum.Enum):
    """What this host can tell about the process of a RUNNING run."""

    ALIVE = "alive"  # on this host, and alive: the run may still be training
    GONE = "gone"  # on this host, and dead (or its pid now belongs to a later process)
    ELSEWHERE = "elsewhere"  # another host (or no host/pid recorded): only the heartbeat tells


def this_host() -> str:
    """The host name runs record (``socket.gethostname()``)."""
    return socket.gethostname()


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` on this host exists and is not a zombie."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    except OSError:
        return False
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True  # no /proc (macOS): kill(0) is all we know
    return stat.rsplit(")", 1)[-1].split()[0] != "Z"


def _boot_time() -> float:
    for line in Path("/proc/stat").read_text().splitlines():
        if line.startswith("btime "):
            return float(line.split()[1])
    raise ValueError("no btime in /proc/stat")


def process_started_at(pid: int) -> datetime | None:
    """When process ``pid`` started (naive UTC, like runs.db's times), or None where unknown."""
    try:
        # Field 22 of /proc/PID/stat: start time in clock ticks after boot (fields after the
        # command name, which may hold spaces and parentheses, start at field 3).
        ticks = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
        seconds = _boot_time() + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None
    return datetime.fromtimestamp(seconds, timezone.utc).replace(tzinfo=None)


def run_process_state(host: str | None, pid: int | None, heartbeat_at: datetime | None) -> ProcessState:
    """Judge the process recorded for a RUNNING run (see the module docstring)."""
    if not host or not pid or host != this_host():
        return ProcessState.ELSEWHERE
    if not pid_alive(pid):
        return ProcessState.GONE
    started = process_started_at(pid)
    if started is not None and heartbeat_at is not None and (
            started > heartbeat_at + timedelta(seconds=PID_REUSE_SLACK_S)):
        return ProcessState.GONE  # the pid was reused by a process younger than the run's last heartbeat
    return ProcessState.ALIVE
