"""One played episode, step by step: positions, queries and outcome, as a figure draws it."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from peecctl.core.analysis.metrics import OUTCOMES
from peecctl.core.foundation.errors import UsageError


@dataclass(frozen=True)
class Trajectory:
    """One played episode, step by step, for the trajectory figure.

    The store keeps no per-step positions; whoever can replay an episode (from its seed, with
    the run's policies) builds these.

    Attributes:
        pursuer_xy: (T, 2) pursuer positions (m) on the [0, W] x [0, H] map, row 0 the start.
        evader_xy: (T, 2) evader positions (m), same rows.
        query_steps: the rows of the position arrays at which each query is marked (ints in
            [0, T - 1]). For records of ``rollout.play_episodes`` a query at step t reveals the
            state after that step's move, which is row t + 1 when row 0 is the start.
        distance: (T,) pursuer-evader distance (m); default: computed from the positions.
        outcome: ``"capture"`` | ``"shot"`` | ``"timeout"``.
        seed: the episode seed, shown in the panel title (optional).
    """

    pursuer_xy: np.ndarray
    evader_xy: np.ndarray
    query_steps: Sequence[int]
    outcome: str
    distance: np.ndarray | None = None
    seed: int | None = None

    def __post_init__(self) -> None:
        pursuer = np.asarray(self.pursuer_xy, dtype=float)
        evader = np.asarray(self.evader_xy, dtype=float)
        if pursuer.ndim != 2 or pursuer.shape[1] != 2 or len(pursuer) < 1:
            raise UsageError(f"trajectory pursuer_xy must have shape (T, 2), got {pursuer.shape}")
        if evader.shape != pursuer.shape:
            raise UsageError(f"trajectory evader_xy has shape {evader.shape}, pursuer_xy {pursuer.shape}")
        steps = np.asarray(list(self.query_steps), dtype=float).reshape(-1)
        if len(steps) and ((steps != np.round(steps)).any() or steps.min() < 0 or steps.max() >= len(pursuer)):
            raise UsageError(f"trajectory query_steps must be row indices in [0, {len(pursuer) - 1}]")
        if self.distance is None:
            distance = np.linalg.norm(pursuer - evader, axis=1)
        else:
            distance = np.asarray(self.distance, dtype=float).reshape(-1)
            if len(distance) != len(pursuer):
                raise UsageError(f"trajectory distance has {len(distance)} steps, the positions {len(pursuer)}")
        if self.outcome not in OUTCOMES:
            raise UsageError(f"trajectory outcome {self.outcome!r} must be one of {', '.join(OUTCOMES)}")
        object.__setattr__(self, "pursuer_xy", pursuer)
        object.__setattr__(self, "evader_xy", evader)
        object.__setattr__(self, "query_steps", steps.astype(np.int64))
        object.__setattr__(self, "distance", distance)
