"""Play whole episodes of the batched game with given policies and summarise them per episode."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd

from peecctl.core.config import PEECConfig
from peecctl.core.game import OUTCOME_NAMES, PEECGame
from peecctl.core.mediator import Mediator

PursuerPolicy = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
EvaderPolicy = Callable[[np.ndarray], np.ndarray]


def episode_seeds(seed: int, count: int, stream: str) -> np.ndarray:
    """``count`` episode seeds drawn from the named ``stream`` of ``seed``.

    Streams with different names never share seeds in practice (independent SeedSequence
    children), which keeps training, validation and held-out evaluation episodes apart.
    """
    tag = int.from_bytes(stream.encode()[:8].ljust(8, b"\0"), "little")
    rng = np.random.default_rng(np.random.SeedSequence([seed, tag]))
    return rng.integers(0, 2**62, size=count, dtype=np.int64)


def play_episodes(
    config: PEECConfig,
    seeds: np.ndarray,
    pursuer_policy: PursuerPolicy,
    evader_policy: EvaderPolicy,
) -> pd.DataFrame:
    """Play one episode per seed, all in one batch, until every episode has ended.

    Returns one row per episode: seed, speed_ratio, shooting_radius, outcome, length (steps),
    queries, pursuer_payoff and evader_payoff (undiscounted sums), and the per-step mean
    steering costs of both players.
    """
    seeds = np.asarray(seeds, dtype=np.int64)
    n = len(seeds)
    game = PEECGame(n, config.game, config.rewards)
    game.reset(seeds)
    mediator = Mediator(game)
    mediator.reset()
    queries = np.zeros(n, dtype=np.int64)
    payoff_p, payoff_e = np.zeros(n), np.zeros(n)
    cost_p, cost_e = np.zeros(n), np.zeros(n)
    while not game.done.all():
        obs_p, obs_e = mediator.observations()
        steer_p, query = pursuer_policy(obs_p)
        steer_e = evader_policy(obs_e)
        info = game.step(steer_p, steer_e, query)
        mediator.update(info)
        queries += info.query
        payoff_p += info.reward_pursuer
        payoff_e += info.reward_evader
        cost_p += info.steering_cost_pursuer
        cost_e += info.steering_cost_evader
    length = game.step_count
    return pd.DataFrame(
        {
            "seed": seeds,
            "speed_ratio": game.speed_ratio,
            "shooting_radius": game.shooting_radius,
            "outcome": [OUTCOME_NAMES[o] for o in game.outcome],
            "length": length,
            "queries": queries,
            "pursuer_payoff": payoff_p,
            "evader_payoff": payoff_e,
            "steering_cost_pursuer": cost_p / length,
            "steering_cost_evader": cost_e / length,
        }
    )


def outcome_summary(episodes: pd.DataFrame) -> dict:
    """P_win, P_shot, P_timeout, mean length and mean query count of a set of episodes."""
    outcome = episodes["outcome"]
    return {
        "episodes": int(len(episodes)),
        "P_win": float((outcome == "capture").mean()),
        "P_shot": float((outcome == "shot").mean()),
        "P_timeout": float((outcome == "timeout").mean()),
        "mean_length": float(episodes["length"].mean()),
        "mean_queries": float(episodes["queries"].mean()),
    }
