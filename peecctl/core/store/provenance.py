"""What a run records about where it ran: git commit, host, library versions, command line."""

from __future__ import annotations

import os
import platform
import shlex
import socket
import subprocess
import sys
from importlib import metadata
from pathlib import Path

_GIT_TIMEOUT_S = 5


def _git(*args: str, cwd: Path) -> str | None:
    try:
        out = subprocess.run(
            ["git", *args], cwd=cwd, capture_output=True, text=True, timeout=_GIT_TIMEOUT_S, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout


def git_state(path: Path | None = None) -> tuple[str | None, bool | None]:
    """(commit, dirty) of the git checkout holding ``path`` (default: peecctl's own source).

    ``(None, None)`` when it is not in a git checkout or git is missing (e.g. a wheel install).
    Dirty means tracked files differ from the commit; untracked files do not count.
    """
    cwd = path or Path(__file__).resolve().parents[2]  # the peecctl package folder
    commit = _git("rev-parse", "HEAD", cwd=cwd)
    if commit is None:
        return None, None
    status = _git("status", "--porcelain", "--untracked-files=no", cwd=cwd)
    return commit.strip(), (None if status is None else bool(status.strip()))


def _version(package: str) -> str | None:
    # importlib.metadata, not ``import torch``: recording a version should not cost a second.
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def environment_info() -> dict:
    """The provenance columns of a new run."""
    commit, dirty = git_state()
    return {
        "git_commit": commit,
        "git_dirty": dirty,
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "python_version": platform.python_version(),
        "torch_version": _version("torch"),
        "numpy_version": _version("numpy"),
        "command": shlex.join(sys.argv),
    }
