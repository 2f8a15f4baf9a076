"""The fixed query rules of the heuristic baselines (SPEC section 5, methods 1-3).

Each rule maps the pursuer's internal states (B, 18) to queries q (B,) in {0, 1}; the rest of
the pursuer (TD3 navigation, opponent model) stays SHADOW's and keeps learning. Everything a
rule needs is in the observation: the step index t = time * T / dt, the pursuer's position,
the evader's last observed position and r_sh.
"""

from __future__ import annotations

import numpy as np

from peecctl.core.foundation.config import GameConfig
from peecctl.core.simulation.game import episode_uniforms, splitmix64
from peecctl.core.simulation.mediator import FIELD


def step_index(obs: np.ndarray, game: GameConfig) -> np.ndarray:
    """The step t each observation is taken at (0 at the episode start)."""
    return np.rint(obs[:, FIELD["time"]] * game.max_steps).astype(np.int64)


def shot_probability(obs: np.ndarray, game: GameConfig) -> np.ndarray:
    """p_shot = 2^(-d / r_sh), d the pursuer's distance to the evader's last observed position."""
    dx = (obs[:, FIELD["own_x"]] - obs[:, FIELD["opponent_x"]]) * game.width
    dy = (obs[:, FIELD["own_y"]] - obs[:, FIELD["opponent_y"]]) * game.height
    r_sh = obs[:, FIELD["shooting_radius"]] * game.width
    return np.exp2(-np.hypot(dx, dy) / r_sh)


def observation_uniforms(obs: np.ndarray, seed: int) -> np.ndarray:
    """One uniform in [0, 1) per observation row (B, obs_dim) -> (B,) float64: a splitmix64 hash
    of ``seed`` and the row's float32 bits. A counter-based draw keyed on the state: it depends on
    neither the batch nor the draws before it, so the same state always draws the same uniform."""
    bits = np.ascontiguousarray(obs, dtype=np.float32).view(np.uint32).astype(np.uint64)
    key = np.full(len(obs), seed, dtype=np.uint64)
    for column in bits.T:
        key = splitmix64(key ^ column)
    return episode_uniforms(key, 0)


class NoCommunication:
    """q = 0 always."""

    def __init__(self, game: GameConfig):
        self.game = game

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.zeros(len(obs), dtype=np.int64)

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


class PeriodicCommunication(NoCommunication):
    """q = 1 on the steps t = k, 2k, 3k, ... of every episode (never at t = 0, when both
    players already know the start state)."""

    def __init__(self, game: GameConfig, k: int):
        super().__init__(game)
        if k < 1:
            raise ValueError(f"k must be >= 1, not {k}")
        self.k = k

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        t = step_index(obs, self.game)
        return ((t > 0) & (t % self.k == 0)).astype(np.int64)


class RandomCommunication(NoCommunication):
    """q ~ Bernoulli(1 - p_shot), p_shot = 2^(-d / r_sh): the riskier a query, the rarer.

    The uniform of each draw is a hash of the rule's seed and the observation itself (a
    counter-based draw keyed on the state, like the game's own streams): it depends on
    neither the batch nor the draws before it, so training, a resumed run, an evaluation and
    the report's replay of single episodes make the same queries in the same states.
    """

    def __init__(self, game: GameConfig, seed: int):
        super().__init__(game)
        self.seed = seed

    def uniforms(self, obs: np.ndarray) -> np.ndarray:
        return observation_uniforms(obs, self.seed)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        p_query = 1.0 - shot_probability(obs, self.game)
        return (self.uniforms(obs) < p_query).astype(np.int64)
