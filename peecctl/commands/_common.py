"""What every command shares: config options, the output renderer, the application state."""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from peecctl.core.foundation.config import PEECConfig, load_config
from peecctl.core.foundation.errors import UsageError
from peecctl.core.foundation.threads import torch_threads

#: Width of tables written to a pipe or file (a terminal uses its own width).
WIDE_OUTPUT = 200

#: The --checkpoint option's help, one text for every command that takes it.
CHECKPOINT_HELP = ("latest, best (the end of the best run of training.best_window validations by reference/score, "
                   "else by validation P_win; docs/training.md) or a number of training episodes")


@dataclass
class AppState:
    """Options of the root command, handed to every sub-command through ``ctx.obj``."""

    db: str | None = None  # --db / $PEECCTL_DB of the root command (None: the default)
    artifacts: str | None = None  # --artifacts / $PEECCTL_ARTIFACTS of the root command


ConfigFile = Annotated[
    Path | None, typer.Option("--config", help="TOML file with config values (see `peecctl config show`).")
]
SetOverrides = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override one config value, e.g. --set game.capture_radius=30 (repeatable)."),
]
JsonFlag = Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")]
DbOption = Annotated[
    str | None,
    typer.Option("--db", metavar="PATH_OR_URL",
                 help="The experiment store: a SQLite path or a SQLAlchemy URL (default: $PEECCTL_DB, then runs.db)."),
]
ArtifactsOption = Annotated[
    Path | None,
    typer.Option("--artifacts", metavar="DIR",
                 help="Folder of checkpoints (default: $PEECCTL_ARTIFACTS, then artifacts/ beside the database)."),
]


def open_store(ctx: typer.Context, db: str | None = None, artifacts: Path | None = None, *,
               create: bool = False, check: bool = True):
    """The Store a command works on: its own --db/--artifacts, else the root's, else the defaults.

    Only commands that start runs (``train``, ``ablate``) or build the schema (``db upgrade``)
    pass ``create=True``. Every other command opens an existing store: a missing SQLite file
    is ``Error: no database at PATH: ...`` (exit 2) and nothing is created, so a mistyped
    --db or $PEECCTL_DB cannot leave an empty second store behind.
    """
    # lazy: SQLAlchemy loads only in commands that open a store
    from peecctl.core.store import Store

    state = ctx.obj if isinstance(ctx.obj, AppState) else AppState()
    return Store(db or state.db, artifacts=artifacts or state.artifacts, create=create, check=check)


def resolve_config(config_file: Path | None, overrides: list[str] | None) -> PEECConfig:
    return load_config(config_file, overrides or [])


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "item"):  # NumPy scalars
        return _jsonable(value.item())
    return value


def print_json(data: Any) -> None:
    typer.echo(json.dumps(_jsonable(data), indent=2))


def _cell(value: Any) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}" if abs(value) < 1e5 else f"{value:.0f}"
    return str(value)


def render(rows: list[dict], *, as_json: bool, title: str | None = None, columns: list[str] | None = None,
           whole: tuple[str, ...] = ()) -> None:
    """Rows of dicts as a Rich table on stdout, or as a JSON list with ``as_json``.

    Columns named in ``whole`` are never wrapped or cut (e.g. run ids, which users copy);
    the others give way in a narrow terminal.
    """
    if as_json:
        print_json(rows)
        return
    columns = columns or (list(rows[0]) if rows else [])
    cells = [[_cell(row.get(c)) for c in columns] for row in rows]
    table = Table(title=title)
    for i, column in enumerate(columns):
        if column in whole:
            table.add_column(column, no_wrap=True, min_width=max([len(column), *(len(r[i]) for r in cells)]))
        else:
            table.add_column(column)
    for row in cells:
        table.add_row(*row)
    Console(width=None if sys.stdout.isatty() else WIDE_OUTPUT).print(table)


def check_held_out(episodes: int | None, eval_seed: int | None, out: Path | None = None, *,
                   episodes_option: str = "--episodes") -> None:
    """The options of the held-out episodes every evaluating command takes: at least one episode
    (``episodes_option`` names the option), an evaluation seed >= 0, and a writable ``--out``."""
    # lazy: the report layer loads when a command runs, not when the CLI starts
    from peecctl.core.report.output import check_output

    if episodes is not None and episodes < 1:
        raise UsageError(f"{episodes_option} must be at least 1")
    if eval_seed is not None and eval_seed < 0:
        raise UsageError("--eval-seed must be >= 0")
    if out is not None:
        check_output(out)


def resolve_device(device: str) -> str:
    """``--device``: cpu, cuda (refused where torch sees no GPU) or auto (cuda where there is one)."""
    # lazy: torch loads only in commands that play or train
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA GPU is visible to torch here; use --device cpu or auto")
    if device not in ("cpu", "cuda"):
        raise UsageError(f"--device {device!r}: choose cpu, cuda or auto")
    return device


_NOTICES_SHOWN: set[str] = set()


def set_threads(cfg: PEECConfig) -> int:
    """Torch's threads for this process: ``training.torch_threads``, or (0) this job's share of
    the cores beside the other peecctl jobs of the host (``core.threads``), saying so on stderr
    (once) when that is fewer than all cores."""
    # lazy: torch loads only in commands that play or train
    import torch

    threads, notice = torch_threads(cfg.training.torch_threads)
    if notice is not None and notice not in _NOTICES_SHOWN:
        _NOTICES_SHOWN.add(notice)
        typer.echo(notice, err=True)
    torch.set_num_threads(threads)
    return threads
