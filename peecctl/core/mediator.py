"""The Mediator: what each player may know, turned into its internal state (SPEC section 3).

Both players' observations are built for the whole batch at once. The opponent model plugs
in through :class:`OpponentEstimate`: a learner reads :meth:`Mediator.opponent_model_inputs`
(last observed opponent state, t - t0, own state), predicts the opponent's current position
and sigma, and hands them to :meth:`Mediator.observations`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peecctl.core.features import derived_features, observation_dim
from peecctl.core.fields import (
    FIELD,
    OBSERVATION_DIM,
    OBSERVATION_FIELDS,
    SIGMA_MAX,
    observation_bounds,
)
from peecctl.core.game import EVADER, PURSUER, PEECGame, StepInfo

__all__ = ["FIELD", "OBSERVATION_DIM", "OBSERVATION_FIELDS", "SIGMA_MAX", "Mediator", "OpponentEstimate",
           "observation_bounds"]


@dataclass
class OpponentEstimate:
    """An opponent model's output for the batch: position (B, 2) in metres, sigma (B,) in metres."""

    position: np.ndarray
    sigma: np.ndarray


class Mediator:
    """Keeps, per episode, what each player last observed of the other, and builds observations.

    Observations happen at t = 0 (both know the start state) and after every query that the
    pursuer survives; then both players see the full state, so t0 is shared.

    ``features`` maps "pursuer" / "evader" to the derived features
    (:mod:`peecctl.core.features`) appended to that player's internal state (default: none).
    """

    def __init__(self, game: PEECGame, features: dict[str, tuple[str, ...]] | None = None):
        self.game = game
        features = features or {}
        self.features = {role: tuple(features.get(role, ())) for role in ("pursuer", "evader")}
        n = game.num_episodes
        self.last_evader_state = np.zeros((n, 3))   # the pursuer's last observation of the evader
        self.last_pursuer_state = np.zeros((n, 3))  # the evader's last observation of the pursuer
        self.t0 = np.zeros(n, dtype=np.int64)
        self.observed_now = np.zeros(n, dtype=bool)

    def reset(self, indices=None) -> None:
        """Call after ``game.reset(...)`` for the same slots: both players know the start state."""
        idx = slice(None) if indices is None else np.atleast_1d(indices)
        self.last_evader_state[idx] = self.game.evader_state[idx]
        self.last_pursuer_state[idx] = self.game.pursuer_state[idx]
        self.t0[idx] = self.game.step_count[idx]
        self.observed_now[idx] = True

    STATE_ARRAYS = ("last_evader_state", "last_pursuer_state", "t0", "observed_now")

    def state_dict(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name).copy() for name in self.STATE_ARRAYS}

    def load_state_dict(self, state: dict) -> None:
        for name in self.STATE_ARRAYS:
            setattr(self, name, np.array(state[name]))

    def keep_lanes(self, lanes) -> None:
        """Keep only the episode slots ``lanes``, as :meth:`PEECGame.keep_lanes` (call both)."""
        for name in self.STATE_ARRAYS:
            setattr(self, name, getattr(self, name)[np.asarray(lanes, dtype=np.int64)])

    def update(self, info: StepInfo) -> None:
        """Record what the step revealed: a survived query shows both players the full state."""
        seen = info.observed
        self.last_evader_state[seen] = self.game.evader_state[seen]
        self.last_pursuer_state[seen] = self.game.pursuer_state[seen]
        self.t0[seen] = self.game.step_count[seen]
        self.observed_now = np.where(info.active, seen, self.observed_now)

    def elapsed_steps(self) -> np.ndarray:
        """t - t0 in steps."""
        return self.game.step_count - self.t0

    def opponent_model_inputs(self, player: str) -> dict[str, np.ndarray]:
        """What an opponent model of ``player`` ("pursuer" or "evader") may use, in SI units.

        ``last_observed`` (B, 3): the opponent's state at t0; ``elapsed`` (B,): t - t0 in
        seconds; ``own`` (B, 3): the player's own current state.
        """
        g = self.game
        if player == "pursuer":
            last, own = self.last_evader_state, g.pursuer_state
        elif player == "evader":
            last, own = self.last_pursuer_state, g.evader_state
        else:
            raise ValueError(f"player must be 'pursuer' or 'evader', not {player!r}")
        return {"last_observed": last.copy(), "elapsed": self.elapsed_steps() * g.config.dt, "own": own}

    def observations(
        self,
        pursuer_estimate: OpponentEstimate | None = None,
        evader_estimate: OpponentEstimate | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The internal states (B, 18 + derived features) of the pursuer and the evader, float32.

        Without an estimate (opponent model off), the estimate is the last observed position
        with sigma 0. When the opponent was just observed (t = t0), the estimate is the
        observation itself with sigma 0, whatever a model says.
        """
        return (
            self._with_features("pursuer", self._build(PURSUER, self.last_evader_state, pursuer_estimate)),
            self._with_features("evader", self._build(EVADER, self.last_pursuer_state, evader_estimate)),
        )

    def observation_dim(self, role: str) -> int:
        """Width of ``role``'s internal state: SPEC's 18 fields and its derived features."""
        return observation_dim(self.features[role])

    def _with_features(self, role: str, obs: np.ndarray) -> np.ndarray:
        if not self.features[role]:
            return obs
        return np.concatenate([obs, derived_features(obs, self.features[role], self.game.config)], axis=1)

    def _build(self, player: int, last_opponent: np.ndarray, estimate: OpponentEstimate | None) -> np.ndarray:
        g, cfg = self.game, self.game.config
        n = g.num_episodes
        inv_w, inv_h = 1.0 / cfg.width, 1.0 / cfg.height
        elapsed = self.elapsed_steps()
        obs = np.empty((n, OBSERVATION_DIM), dtype=np.float32)
        obs[:, 0] = g.x[player] * inv_w
        obs[:, 1] = g.y[player] * inv_h
        obs[:, 2] = g.cos_psi[player]
        obs[:, 3] = g.sin_psi[player]
        obs[:, 4] = last_opponent[:, 0] * inv_w
        obs[:, 5] = last_opponent[:, 1] * inv_h
        obs[:, 6] = np.cos(last_opponent[:, 2])
        obs[:, 7] = np.sin(last_opponent[:, 2])
        obs[:, 8] = elapsed / g.max_steps
        if estimate is None:
            obs[:, 9:11] = obs[:, 4:6]
            obs[:, 11] = 0.0
        else:
            just_seen = elapsed == 0
            position = np.asarray(estimate.position, float)
            obs[:, 9] = np.where(just_seen, obs[:, 4], np.clip(position[:, 0] * inv_w, 0.0, 1.0))
            obs[:, 10] = np.where(just_seen, obs[:, 5], np.clip(position[:, 1] * inv_h, 0.0, 1.0))
            obs[:, 11] = np.where(just_seen, 0.0, np.clip(np.asarray(estimate.sigma, float) * inv_w, 0.0, SIGMA_MAX))
        obs[:, 12] = g.step_count / g.max_steps
        obs[:, 13] = self.observed_now
        obs[:, 14] = 1.0
        obs[:, 15] = g.speed_ratio
        obs[:, 16] = cfg.capture_radius * inv_w
        obs[:, 17] = g.shooting_radius * inv_w
        return obs
