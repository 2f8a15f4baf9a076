"""Scripted policies: the reference players of SPEC section 4b, ``peecctl simulate`` and the
default opponents of the Gymnasium views.

Each works on batches of internal states (B, obs_dim) from the Mediator and accepts a single
observation (obs_dim,) too; they read only SPEC section 3's fields (the first
OBSERVATION_DIM columns), so an internal state with derived features appended works as well.
:mod:`peecctl.core.simulation.reference` turns them into the named reference players.

The two scripted players compute each row from that row alone, field by field, whatever the
memory layout: ``column_major = True`` tells the Gymnasium vector views to hand them their
internal states column-major (each field contiguous: faster to read field by field, the same
values).
"""

from __future__ import annotations

import numpy as np

from peecctl.core.foundation.config import GameConfig
from peecctl.core.simulation.game import wrap_angle
from peecctl.core.simulation.mediator import FIELD
from peecctl.core.simulation.rules import observation_uniforms

#: Proportional steering gain: a = clip(gain * heading error in rad, -1, 1).
STEERING_GAIN = 2.0
#: The evader starts pushing away from a wall this close (as a fraction of the map width).
WALL_MARGIN = 0.12


_X, _Y = FIELD["own_x"], FIELD["own_y"]
_ESTIMATE_X, _ESTIMATE_Y = FIELD["estimate_x"], FIELD["estimate_y"]
_COS, _SIN, _TIME = FIELD["own_cos_psi"], FIELD["own_sin_psi"], FIELD["time"]


def _heading(obs: np.ndarray) -> np.ndarray:
    return np.arctan2(obs[:, _SIN], obs[:, _COS])


def steer_towards(obs: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Steering in [-1, 1] that turns the player's heading towards ``direction`` (B, 2)."""
    return _steer(obs, direction[:, 0], direction[:, 1])


def _steer(obs: np.ndarray, dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    error = wrap_angle(np.arctan2(dy, dx) - _heading(obs))
    return np.clip(STEERING_GAIN * error, -1.0, 1.0)


class ScriptedPursuer:
    """Steers to the evader's estimated (else last known) position; queries every ``query_every`` steps.

    Queries happen at steps t = k, 2k, 3k, ... (t counted from 0); ``query_every = 0`` never queries.
    Returns ``(steering (B,), query (B,) int)`` for a batch, ``(steering (1,), query int)`` for one
    observation.
    """

    column_major = True  # reads its internal state field by field (see the module docstring)

    def __init__(self, query_every: int = 30, game: GameConfig | None = None):
        if query_every < 0:
            raise ValueError("query_every must be >= 0")
        self.query_every = query_every
        self.max_steps = (game or GameConfig()).max_steps

    def __call__(self, obs: np.ndarray):
        single = obs.ndim == 1
        obs = np.atleast_2d(obs)
        steer = _steer(obs, obs[:, _ESTIMATE_X] - obs[:, _X], obs[:, _ESTIMATE_Y] - obs[:, _Y])
        t = np.rint(obs[:, _TIME] * self.max_steps).astype(np.int64)
        if self.query_every:
            k = self.query_every
            query = ((t > 0) & (t - t // k * k == 0)).astype(np.int64)  # t % k == 0, with the faster floor division
        else:
            query = np.zeros(len(obs), dtype=np.int64)
        if single:
            return steer.astype(np.float32), int(query[0])
        return steer, query


class ScriptedEvader:
    """The flee evader: turns away from the pursuer's last known position (the estimate, which
    is the last observed position without an opponent model), and away from every wall closer
    than ``WALL_MARGIN`` W, harder the closer it is."""

    column_major = True  # reads its internal state field by field (see the module docstring)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        single = obs.ndim == 1
        obs = np.atleast_2d(obs)
        own = obs[:, [_X, _Y]]
        away = own - obs[:, [_ESTIMATE_X, _ESTIMATE_Y]]
        ax, ay = away[:, 0], away[:, 1]
        away /= np.maximum(np.sqrt(ax * ax + ay * ay), 1e-6)[:, None]  # the norm, as np.linalg.norm, less its overhead
        # Each wall closer than WALL_MARGIN pushes inwards, harder the closer it is.
        push_low = np.maximum(1.0 - own / WALL_MARGIN, 0.0)
        push_high = np.maximum(1.0 - (1.0 - own) / WALL_MARGIN, 0.0)
        direction = away + 3.0 * (push_low - push_high)
        steer = steer_towards(obs, direction)
        return steer.astype(np.float32)[:1] if single else steer


class RandomSteeringEvader:
    """Steers a ~ U(-1, 1) on every step. The uniform is a hash of ``seed`` and the evader's
    internal state (:func:`observation_uniforms`), so an episode draws the same steering in any
    batch, in any order, and on a replay."""

    def __init__(self, seed: int):
        self.seed = seed

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        single = obs.ndim == 1
        obs = np.atleast_2d(obs)
        steer = (2.0 * observation_uniforms(obs, self.seed) - 1.0).astype(np.float32)
        return steer[:1] if single else steer
