"""Markdown table rows and number formats shared by the report's sections."""

from __future__ import annotations

import math
from collections.abc import Sequence

from peecctl.core.metrics import UNDEFINED


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(_cell(c) for c in cells) + " |"


def _num(value: float, digits: int = 4) -> str:
    """A number with ``digits`` significant digits ("—" when NaN); whole numbers without decimals."""
    if value is None or not math.isfinite(value):
        return UNDEFINED
    if float(value).is_integer() and abs(value) < 1e15:
        return str(int(value))
    return f"{value:.{digits}g}"


def _episode(value: float) -> str:
    return _num(value, 8)


def _amount(value: float) -> str:
    """A payoff sum: whole numbers with thousands separators from 1000 on, else 4 significant digits."""
    if value is None or not math.isfinite(value):
        return UNDEFINED
    return f"{value:,.0f}" if abs(value) >= 1000 else f"{value:.4g}"
