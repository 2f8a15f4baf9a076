"""Store DataFrames as files or text: CSV, JSON records, Parquet (list columns kept as lists)."""

from __future__ import annotations

import json
import math
import os
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from peecctl.core.foundation.errors import UsageError

FORMATS = ("csv", "json", "parquet")


def plain_value(value: Any) -> Any:
    """One DataFrame cell as a JSON-ready Python value (times as ISO 8601 UTC, NaN as None)."""
    if isinstance(value, np.ndarray):
        return [plain_value(v) for v in value.tolist()]
    if isinstance(value, (list, tuple)):
        return [plain_value(v) for v in value]
    if isinstance(value, dict):
        return {str(k): plain_value(v) for k, v in value.items()}
    if value is None or value is pd.NaT or value is pd.NA:
        return None
    if isinstance(value, datetime):  # pd.Timestamp too; runs.db times are naive UTC
        return value.isoformat() + "Z"
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def frame_records(frame: pd.DataFrame) -> list[dict]:
    """The rows of ``frame`` as plain dicts, in column order."""
    columns = list(frame.columns)
    return [{c: plain_value(v) for c, v in zip(columns, row, strict=True)}
            for row in frame.itertuples(index=False, name=None)]


def _json_cells(frame: pd.DataFrame, columns: list[str]) -> pd.DataFrame:
    out = frame.copy()
    for column in columns:
        out[column] = [None if v is None else json.dumps(plain_value(v)) for v in out[column]]
    return out


def _nested_columns(frame: pd.DataFrame) -> list[str]:
    return [c for c in frame.columns if frame[c].dtype == object
            and any(isinstance(v, (list, tuple, dict, np.ndarray)) for v in frame[c])]


def frame_to_csv(frame: pd.DataFrame) -> str:
    """CSV text; list and dict cells as JSON text, times as ISO 8601."""
    out = _json_cells(frame, _nested_columns(frame))
    for column in out.columns:
        if pd.api.types.is_datetime64_any_dtype(out[column]):
            out[column] = [plain_value(v) for v in out[column]]
    return out.to_csv(index=False)


def frame_to_json(frame: pd.DataFrame) -> str:
    """A JSON list of row objects."""
    return json.dumps(frame_records(frame), indent=2) + "\n"


def write_parquet(frame: pd.DataFrame, out: str | os.PathLike) -> None:
    """A Parquet file; list cells stay lists, dict cells become JSON text. Needs pyarrow."""
    try:
        # lazy: pyarrow is an optional extra (peecctl[parquet])
        import pyarrow  # noqa: F401
    except ImportError:
        raise UsageError("writing Parquet needs pyarrow: pip install 'peecctl[parquet]', or use --format csv") from None
    out_frame = frame.copy()
    for column in _nested_columns(frame):
        values = list(frame[column])
        if any(isinstance(v, dict) for v in values):
            out_frame[column] = [None if v is None else json.dumps(plain_value(v)) for v in values]
        else:
            out_frame[column] = [None if v is None else plain_value(v) for v in values]
    out_frame.to_parquet(out, index=False)


def write_frame(frame: pd.DataFrame, fmt: str, out: str | os.PathLike) -> Path:
    """``frame`` written to the file ``out`` as ``fmt`` (csv, json or parquet)."""
    out = Path(out)
    if fmt not in FORMATS:
        raise UsageError(f"unknown format {fmt!r}: one of {', '.join(FORMATS)}")
    try:
        if fmt == "parquet":
            write_parquet(frame, out)
        else:
            out.write_text(frame_to_csv(frame) if fmt == "csv" else frame_to_json(frame))
    except OSError as exc:
        raise UsageError(f"cannot write {out}: {exc.strerror or exc}") from None
    return out
