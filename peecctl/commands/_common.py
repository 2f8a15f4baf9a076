"""What every command shares: config options, the output renderer, the application state."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from peecctl.core.config import PEECConfig, load_config


@dataclass
class AppState:
    """Options of the root command, handed to every sub-command through ``ctx.obj``."""


ConfigFile = Annotated[
    Path | None, typer.Option("--config", help="TOML file with config values (see `peecctl config show`).")
]
SetOverrides = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override one config value, e.g. --set game.capture_radius=30 (repeatable)."),
]
JsonFlag = Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")]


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


def render(rows: list[dict], *, as_json: bool, title: str | None = None, columns: list[str] | None = None) -> None:
    """Rows of dicts as a Rich table on stdout, or as a JSON list with ``as_json``."""
    if as_json:
        print_json(rows)
        return
    columns = columns or (list(rows[0]) if rows else [])
    table = Table(title=title)
    for column in columns:
        table.add_column(column)
    for row in rows:
        table.add_row(*(_cell(row.get(c)) for c in columns))
    Console().print(table)
