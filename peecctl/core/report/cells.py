"""Markdown table rows, number formats and JSON-ready values that the report's parts share."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from peecctl.core.analysis.metrics import UNDEFINED


def cell_text(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def table_row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cell_text(c) for c in cells) + " |"


def number(value: float, digits: int = 4) -> str:
    """A number with ``digits`` significant digits ("—" when NaN); whole numbers without decimals."""
    if value is None or not math.isfinite(value):
        return UNDEFINED
    if float(value).is_integer() and abs(value) < 1e15:
        return str(int(value))
    return f"{value:.{digits}g}"


def episode_number(value: float) -> str:
    return number(value, 8)


def amount(value: float) -> str:
    """A payoff sum: whole numbers with thousands separators from 1000 on, else 4 significant digits."""
    if value is None or not math.isfinite(value):
        return UNDEFINED
    return f"{value:,.0f}" if abs(value) >= 1000 else f"{value:.4g}"


def plain(value: Any) -> Any:
    """``value`` as plain JSON-ready data: NumPy scalars as Python numbers, NaN and NA as None."""
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if value is pd.NA:
        return None
    return value
