"""Named streams of episode seeds, so training, validation and evaluation never share episodes."""

from __future__ import annotations

import numpy as np

#: The streams peecctl draws episode seeds from.
TRAINING, VALIDATION, EVALUATION, SIMULATION = "training", "validation", "evaluation", "simulate"


def episode_seeds(seed: int, count: int, stream: str, start: int = 0) -> np.ndarray:
    """Episode seeds ``start .. start + count - 1`` of the named ``stream`` of ``seed``.

    Seed i of a stream depends only on (seed, stream, i), so a stream can be extended or
    resumed at any index. Different stream names give independent SeedSequence children.
    """
    tag = int.from_bytes(stream.encode()[:8].ljust(8, b"\0"), "little")
    index = np.arange(start, start + count, dtype=np.uint64)
    keys = np.random.SeedSequence([seed, tag]).generate_state(2, dtype=np.uint64)
    # splitmix64 of (key0 + i * key1 | 1): a bijection of i for a fixed stream, so no repeats.
    with np.errstate(over="ignore"):
        x = keys[0] + index * (keys[1] | np.uint64(1))
        x = x + np.uint64(0x9E3779B97F4A7C15)
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        x = x ^ (x >> np.uint64(31))
    return (x >> np.uint64(2)).astype(np.int64)  # non-negative int64
