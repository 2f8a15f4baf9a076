"""Checkpoint payloads that ``torch.load(weights_only=True)`` can read: NumPy inside, tensors outside.

``weights_only`` loading refuses NumPy arrays and scalars (they unpickle through arbitrary
globals), so :func:`pack` turns every array into a tagged tensor and every NumPy scalar into a
Python number before saving, and :func:`unpack` turns them back after loading.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

_TAG = "__ndarray__"


def pack(obj: Any) -> Any:
    """``obj`` with NumPy arrays as ``{"__ndarray__": tensor}`` and NumPy scalars as Python numbers."""
    if isinstance(obj, np.ndarray):
        return {_TAG: torch.from_numpy(np.ascontiguousarray(obj).copy())}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: pack(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [pack(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(pack(v) for v in obj)
    return obj


def unpack(obj: Any) -> Any:
    """The inverse of :func:`pack`."""
    if isinstance(obj, dict):
        if set(obj) == {_TAG}:
            return obj[_TAG].numpy().copy()
        return {k: unpack(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [unpack(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(unpack(v) for v in obj)
    return obj
