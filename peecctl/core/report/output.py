"""Where a markdown page and its figures go, and writing them: every ``--out`` of peecctl goes through here."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any
from urllib.parse import quote

from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from peecctl.core.foundation.errors import UsageError

FIGURE_DPI = 120


def figures_dir(out_path: str | os.PathLike) -> Path:
    """Where the figures of ``out_path`` go: ``<stem>_files/`` beside it (report.md -> report_files/)."""
    out = Path(out_path)
    return out.with_name(f"{out.stem}_files")


def check_output(out_path: str | os.PathLike) -> Path:
    """Refuse an output path the page cannot be written to, before any work is done."""
    out = Path(out_path)
    if out.is_dir():
        raise UsageError(f"--out {out} is a folder; give a file name such as {out / 'report.md'}")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise UsageError(f"--out {out}: folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise UsageError(f"--out {out}: not writable here; choose another path")
    folder = figures_dir(out)
    if folder.exists() and not folder.is_dir():
        raise UsageError(f"--out {out}: the figures go to {folder}, which is a file; remove it or pick another --out")
    return out


def make_figures_dir(out: Path) -> Path:
    """:func:`figures_dir` of ``out``, created if missing."""
    folder = figures_dir(out)
    try:
        folder.mkdir(exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create the figure folder {folder}: {exc.strerror or exc}") from None
    return folder


def write_text(out: Path, text: str) -> None:
    """The markdown, or a one-line error saying why it cannot be written."""
    try:
        out.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"cannot write --out {out}: {exc.strerror or exc}") from None


def figure_links(folder: Path, figures: Mapping[str, Path]) -> dict[str, str]:
    """Figure name -> the markdown's relative link to its file (the page and its folder move together)."""
    return {name: quote(f"{folder.name}/{path.name}") for name, path in figures.items()}


def write_page(out_path: str | os.PathLike, draw: Callable[[Path], Mapping[str, Path]],
               markdown: Callable[[Mapping[str, str]], str]) -> list[Path]:
    """A markdown page and its figures: ``draw(folder)`` writes the PNGs (name -> path),
    ``markdown(links)`` the text that links them; returns [markdown, *figures]."""
    out = check_output(out_path)
    folder = make_figures_dir(out)
    figures = dict(draw(folder))
    write_text(out, markdown(figure_links(folder, figures)))
    return [out, *figures.values()]


def save_figure(fig: Figure, path: str | os.PathLike) -> Path:
    """A figure as a PNG through the Agg canvas (no pyplot, no display, no global backend)."""
    FigureCanvasAgg(fig)
    path = Path(path)
    try:
        fig.savefig(path, dpi=FIGURE_DPI, format="png")
    except OSError as exc:
        raise UsageError(f"cannot write figure {path}: {exc.strerror or exc}") from None
    return path


def line_colors(labels: Sequence[str]) -> dict[str, Any]:
    """One colour per label, as the report's curves draw them (tab10, tab20 past ten labels)."""

    size = 10 if len(labels) <= 10 else 20  # tab20 keeps up to 20 lines apart
    palette = colormaps[f"tab{size}"]
    return {label: palette(i % size) for i, label in enumerate(labels)}
