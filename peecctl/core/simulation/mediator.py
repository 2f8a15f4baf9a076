"""The Mediator: what each player may know, turned into its internal state (SPEC section 3).

Both players' observations are built for the whole batch at once. The opponent model plugs
in through :class:`OpponentEstimate`: a learner reads :meth:`Mediator.opponent_model_inputs`
(last observed opponent state, t - t0, own state), predicts the opponent's current position
and sigma, and hands them to :meth:`Mediator.observations`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peecctl.core.simulation.features import derived_features, observation_dim
from peecctl.core.simulation.fields import (
    FIELD,
    OBSERVATION_DIM,
    OBSERVATION_FIELDS,
    SIGMA_MAX,
    observation_bounds,
)
from peecctl.core.simulation.game import EVADER, PURSUER, PEECGame, StepInfo

__all__ = ["FIELD", "OBSERVATION_DIM", "OBSERVATION_FIELDS", "SIGMA_MAX", "Mediator", "OpponentEstimate",
           "observation_bounds"]

_OWN_X, _OWN_Y, _OWN_COS, _OWN_SIN = (FIELD[name] for name in ("own_x", "own_y", "own_cos_psi", "own_sin_psi"))
_OPPONENT_X, _OPPONENT_Y, _OPPONENT_COS, _OPPONENT_SIN = (
    FIELD[name] for name in ("opponent_x", "opponent_y", "opponent_cos_psi", "opponent_sin_psi"))
_ELAPSED, _TIME, _OBSERVED_NOW = FIELD["elapsed"], FIELD["time"], FIELD["observed_now"]
_ESTIMATE_X, _ESTIMATE_Y, _SIGMA = FIELD["estimate_x"], FIELD["estimate_y"], FIELD["sigma"]
_PURSUER_SPEED, _EVADER_SPEED = FIELD["pursuer_speed"], FIELD["evader_speed"]
_CAPTURE_RADIUS, _SHOOTING_RADIUS = FIELD["capture_radius"], FIELD["shooting_radius"]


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
    (:mod:`peecctl.core.simulation.features`) appended to that player's internal state (default: none).

    Both players' internal states are built in one pass per field into a buffer with one row
    per field (contiguous), then transposed into the (B, fields) arrays handed out. The fields
    of the last observation (opponent position and heading, as cos / sin) are computed once,
    when it happens (:meth:`reset`, :meth:`update`); the fields both players share (elapsed,
    time, observed_now) once for both. The state arrays (``last_evader_state``, ...) are the
    Mediator's own: change them through its methods, which keep those fields in step.
    """

    def __init__(self, game: PEECGame, features: dict[str, tuple[str, ...]] | None = None):
        self.game = game
        features = features or {}
        self.features = {role: tuple(features.get(role, ())) for role in ("pursuer", "evader")}
        n = game.num_episodes
        # what each player last observed of the other, (2, B, 3): x, y, psi; row PURSUER is
        # the pursuer's observation of the evader, row EVADER the evader's of the pursuer
        self._last = np.zeros((2, n, 3))
        self.t0 = np.zeros(n, dtype=np.int64)
        self.observed_now = np.zeros(n, dtype=bool)
        self._new_rows()

    @property
    def last_evader_state(self) -> np.ndarray:
        """(B, 3): the pursuer's last observation of the evader (x, y, psi at t0)."""
        return self._last[PURSUER]

    @property
    def last_pursuer_state(self) -> np.ndarray:
        """(B, 3): the evader's last observation of the pursuer."""
        return self._last[EVADER]

    def reset(self, indices=None) -> None:
        """Call after ``game.reset(...)`` for the same slots: both players know the start state."""
        lanes = np.arange(len(self.t0)) if indices is None else np.atleast_1d(np.asarray(indices, dtype=np.int64))
        self._observe(lanes)
        self.observed_now[lanes] = True

    STATE_ARRAYS = ("last_evader_state", "last_pursuer_state", "t0", "observed_now")

    def state_dict(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name).copy() for name in self.STATE_ARRAYS}

    def load_state_dict(self, state: dict) -> None:
        self._last = np.stack([np.array(state["last_evader_state"], float), np.array(state["last_pursuer_state"], float)])
        self.t0, self.observed_now = np.array(state["t0"]), np.array(state["observed_now"])
        self._new_rows()

    def keep_lanes(self, lanes) -> None:
        """Keep only the episode slots ``lanes``, as :meth:`PEECGame.keep_lanes` (call both)."""
        lanes = np.asarray(lanes, dtype=np.int64)
        self._last, self.t0, self.observed_now = self._last[:, lanes], self.t0[lanes], self.observed_now[lanes]
        self._new_rows()

    def update(self, info: StepInfo, restarted=None) -> None:
        """Record what the step revealed: a survived query shows both players the full state.

        ``restarted``: slots whose episodes the game started anew after the step, handled as
        :meth:`reset` of them after this update would (in one pass with the observations).
        """
        lanes = np.flatnonzero(info.observed)
        self.observed_now = np.where(info.active, info.observed, self.observed_now)
        if restarted is not None and len(restarted):
            restarted = np.atleast_1d(np.asarray(restarted, dtype=np.int64))
            lanes = np.concatenate([lanes, restarted])
            self.observed_now[restarted] = True
        if len(lanes):
            self._observe(lanes)

    def _observe(self, lanes: np.ndarray) -> None:
        """Both players observe each other's current state in the slots ``lanes`` (indices)."""
        g = self.game
        # (2, k): row PURSUER the evader's state (what the pursuer sees), row EVADER the pursuer's
        seen = [values[::-1].take(lanes, axis=1) for values in (g.x, g.y, g.psi)]
        for column, values in enumerate(seen):
            self._last[:, lanes, column] = values
        self.t0[lanes] = g.step_count[lanes]
        for field, values in enumerate(self._opponent_fields(*seen)):
            self._rows[:, _OPPONENT_X + field, lanes] = values

    def _new_rows(self) -> None:
        """The row buffer (player, field, episode) for the current batch size, its constant
        fields filled, the last observations' fields computed from the state arrays."""
        cfg = self.game.config
        self._rows = np.empty((2, OBSERVATION_DIM, len(self.t0)), dtype=np.float32)
        self._rows[:, _PURSUER_SPEED] = 1.0
        self._rows[:, _CAPTURE_RADIUS] = cfg.capture_radius * (1.0 / cfg.width)
        for field, values in enumerate(self._opponent_fields(*np.moveaxis(self._last, -1, 0))):
            self._rows[:, _OPPONENT_X + field] = values

    def _opponent_fields(self, x, y, psi) -> tuple[np.ndarray, ...]:
        """opponent_x, opponent_y, opponent_cos_psi, opponent_sin_psi of the observed states (x, y, psi)."""
        cfg = self.game.config
        return x * (1.0 / cfg.width), y * (1.0 / cfg.height), np.cos(psi), np.sin(psi)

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
        column_major: tuple[str, ...] = (),
    ) -> tuple[np.ndarray, np.ndarray]:
        """The internal states (B, 18 + derived features) of the pursuer and the evader, float32
        (new arrays on every call).

        Without an estimate (opponent model off), the estimate is the last observed position
        with sigma 0. When the opponent was just observed (t = t0), the estimate is the
        observation itself with sigma 0, whatever a model says. The roles in ``column_major``
        get their states column-major (Fortran order: each field contiguous, the same values),
        for a consumer that reads them field by field; the others row-major (C order).
        """
        g, cfg = self.game, self.game.config
        inv_w, inv_h = 1.0 / cfg.width, 1.0 / cfg.height
        elapsed = self.elapsed_steps()
        rows = self._rows  # (player, field, episode); the opponent_* and constant fields are in place
        rows[:, _OWN_X] = g.x * inv_w
        rows[:, _OWN_Y] = g.y * inv_h
        rows[:, _OWN_COS] = g.cos_psi
        rows[:, _OWN_SIN] = g.sin_psi
        rows[:, _ELAPSED] = elapsed / g.max_steps
        rows[:, _TIME] = g.step_count / g.max_steps
        rows[:, _OBSERVED_NOW] = self.observed_now
        rows[:, _EVADER_SPEED] = g.speed_ratio
        rows[:, _SHOOTING_RADIUS] = g.shooting_radius * inv_w
        just_seen = None
        for player, estimate in ((PURSUER, pursuer_estimate), (EVADER, evader_estimate)):
            own = rows[player]
            if estimate is None:  # the last observation, sigma 0
                own[_ESTIMATE_X:_ESTIMATE_Y + 1] = own[_OPPONENT_X:_OPPONENT_Y + 1]
                own[_SIGMA] = 0.0
            else:  # the model's estimate, but the observation itself where just observed
                if just_seen is None:
                    just_seen = elapsed == 0
                scale = (inv_w, inv_h)
                own[_ESTIMATE_X:_ESTIMATE_Y + 1] = np.clip(np.asarray(estimate.position, float) * scale, 0.0, 1.0).T
                own[_SIGMA] = np.clip(np.asarray(estimate.sigma, float) * inv_w, 0.0, SIGMA_MAX)
                np.copyto(own[_ESTIMATE_X:_ESTIMATE_Y + 1], own[_OPPONENT_X:_OPPONENT_Y + 1], where=just_seen)
                np.copyto(own[_SIGMA], 0.0, where=just_seen)
        return tuple(self._handed_out(role, rows[player], role in column_major)
                     for role, player in (("pursuer", PURSUER), ("evader", EVADER)))

    def observation_dim(self, role: str) -> int:
        """Width of ``role``'s internal state: SPEC's 18 fields and its derived features."""
        return observation_dim(self.features[role])

    def _handed_out(self, role: str, rows: np.ndarray, column_major: bool) -> np.ndarray:
        """A player's rows (fields, B) as its internal states (B, fields + derived features), a new array."""
        if self.features[role]:
            derived = derived_features(rows.T, self.features[role], self.game.config)
            if column_major:
                return np.concatenate([rows, derived.T]).T
            return np.concatenate([rows.T, derived], axis=1)
        return rows.copy().T if column_major else rows.T.copy()

