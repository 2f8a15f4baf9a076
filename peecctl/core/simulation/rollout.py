"""Two players and the Mediator stepping the batched game: one step, or whole episodes to records.

Training, validation, held-out evaluation and ``peecctl simulate`` all move the game through
:func:`step_players`, so every one of them builds observations and opponent estimates the
same way:

1. both players act on their internal states of step t (at once, on a two-thread ``pool``);
2. the game steps to t+1;
3. each player's opponent model predicts the opponent at t+1 from what it knew before this
   step's observation (last observed state at t0, t+1 - t0, own state at t+1), so a query's
   answer is the model's target, never its input;
4. the Mediator records what a survived query revealed and builds the internal states of
   t+1 (the estimate is replaced by the observation itself where one just arrived).
"""

from __future__ import annotations

from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pandas as pd

from peecctl.core.foundation.config import PEECConfig
from peecctl.core.foundation.threads import side_by_side
from peecctl.core.simulation.game import OUTCOME_NAMES, PEECGame, StepInfo
from peecctl.core.simulation.mediator import FIELD, Mediator, OpponentEstimate

#: :func:`play_episodes` drops finished episodes from the batch once this share of it has finished
#: (an eighth: the networks' cost is about proportional to the lanes, the cut costs a few index copies) ...
COMPACT_FRACTION = 0.125
#: ... down to batches of this many lanes (smaller batches cost the networks about the same).
COMPACT_MIN_LANES = 32


class Player(Protocol):
    """What the rollout needs of a player (learned or scripted), for B lanes at once."""

    def begin(self, lanes: int) -> None:
        """Fresh memory for a new batch of ``lanes`` episodes."""

    def reset_lanes(self, mask: np.ndarray) -> None:
        """Zero the memory of the lanes in ``mask`` (B,) bool: they start new episodes."""

    def keep_lanes(self, lanes: np.ndarray) -> None:
        """Keep only the memory of the lanes ``lanes`` (indices): the batch shrinks to them."""

    def estimate(self, inputs: dict[str, np.ndarray]) -> OpponentEstimate | None:
        """The opponent model's estimate from ``Mediator.opponent_model_inputs``, or None."""

    def act(self, obs: np.ndarray, deterministic: bool):
        """Evader: steering (B,). Pursuer: (steering (B,), query (B,)).

        A player may also set ``features`` (the derived features its internal state carries, see
        :mod:`peecctl.core.simulation.features`; none by default) and ``sees_opponent = True`` (its estimate
        is then the opponent's true position: the oracle reference pursuer, see :func:`_estimate`)."""


def player_features(player: Player) -> tuple[str, ...]:
    """The derived features a player's internal state carries (``player.features``; none by default)."""
    return tuple(getattr(player, "features", ()))


class ScriptedPlayer:
    """A memoryless policy ``f(obs)`` as a :class:`Player` (no opponent model, no derived features)."""

    def __init__(self, policy):
        self.policy = policy

    def begin(self, lanes: int) -> None:
        pass

    def reset_lanes(self, mask) -> None:
        pass

    def keep_lanes(self, lanes) -> None:
        pass

    def estimate(self, inputs) -> None:
        return None

    def act(self, obs, deterministic: bool):
        return self.policy(obs)


@dataclass
class Step:
    """What :func:`step_players` did: the game's info, the actions, the estimates and the
    internal states of t+1."""

    info: StepInfo
    steer_pursuer: np.ndarray
    steer_evader: np.ndarray
    query: np.ndarray
    pursuer_estimate: OpponentEstimate | None
    evader_estimate: OpponentEstimate | None
    next_obs_pursuer: np.ndarray
    next_obs_evader: np.ndarray


def step_players(game: PEECGame, mediator: Mediator, pursuer: Player, evader: Player,
                 obs_pursuer: np.ndarray, obs_evader: np.ndarray, deterministic: bool,
                 pool: Executor | None = None) -> Step:
    """One step of both players and the game (see the module docstring for the order). With
    ``pool`` the two players act, and then estimate, at once (:func:`threads.side_by_side`): they
    share nothing, so the numbers are the same."""
    (steer_p, query), steer_e = side_by_side(pool, lambda: pursuer.act(obs_pursuer, deterministic),
                                             lambda: evader.act(obs_evader, deterministic))
    info = game.step(steer_p, steer_e, query)
    inputs_p, inputs_e = mediator.opponent_model_inputs("pursuer"), mediator.opponent_model_inputs("evader")
    estimate_p, estimate_e = side_by_side(pool, lambda: _estimate(pursuer, inputs_p, game.evader_xy),
                                          lambda: _estimate(evader, inputs_e, game.pursuer_xy))
    mediator.update(info)
    next_p, next_e = mediator.observations(estimate_p, estimate_e)
    return Step(info, np.asarray(steer_p), np.asarray(steer_e), np.asarray(query), estimate_p, estimate_e,
                next_p, next_e)


def _estimate(player: Player, inputs: dict[str, np.ndarray], opponent_xy: np.ndarray) -> OpponentEstimate | None:
    """The player's estimate of the opponent at t+1: its opponent model's from ``inputs``
    (``Mediator.opponent_model_inputs``), or, for a player that ``sees_opponent`` (the oracle
    reference pursuer, not a legal player), the true position."""
    if getattr(player, "sees_opponent", False):
        return OpponentEstimate(opponent_xy, np.zeros(len(opponent_xy)))
    return player.estimate(inputs)


def play_episodes(config: PEECConfig, seeds, pursuer: Player, evader: Player, *, deterministic: bool = True,
                  pins: dict | None = None, series: bool = False, positions: bool = False,
                  pool: Executor | None = None) -> pd.DataFrame:
    """Play one episode per seed, all in one batch, until every episode has ended.

    ``pins`` (keyword arguments of :meth:`PEECGame.reset`) fix parameters for every episode.
    Returns one row per episode with the store's episode columns: seed, speed_ratio,
    shooting_radius, outcome, length (steps), queries, query_steps (the steps t at which the
    pursuer queried), query_distances (m, after the move), pursuer_payoff and evader_payoff
    (undiscounted sums), steering_cost_pursuer/evader (per-step means); with ``series`` also
    sigma_pursuer / sigma_evader (the sigma in metres each player saw in its internal state at
    steps 1..T_f, 0 just after an observation, NaN for a player without opponent model) and,
    in ``extra``, the pursuer's per-step estimate error (m) and t - t0 (steps). With
    ``positions`` also pursuer_xy / evader_xy: (T_f + 1, 2) positions in metres, row 0 the
    start (for figures; the store does not keep them). ``pool``: see :func:`step_players`.
    """
    seeds = np.asarray(seeds, dtype=np.int64)
    n = len(seeds)
    game = PEECGame(n, config.game, config.rewards)
    game.reset(seeds, **(pins or {}))
    mediator = Mediator(game, features={"pursuer": player_features(pursuer), "evader": player_features(evader)})
    mediator.reset()
    pursuer.begin(n)
    evader.begin(n)
    obs_p, obs_e = mediator.observations()
    speed_ratio, shooting_radius = game.speed_ratio.copy(), game.shooting_radius.copy()
    outcome, length = game.outcome.copy(), game.step_count.copy()
    lanes = np.arange(n)  # the episode each slot of the (shrinking) batch plays
    payoff_p, payoff_e = np.zeros(n), np.zeros(n)
    cost_p, cost_e = np.zeros(n), np.zeros(n)
    query_steps: list[np.ndarray] = []      # per step: (n,) the step t of a query, -1 where none
    query_distance: list[np.ndarray] = []   # per step: (n,) m
    sigmas_p, sigmas_e, errors, elapsed = [], [], [], []
    path_p, path_e = [game.pursuer_xy], [game.evader_xy]  # per step: (n, 2)

    def full(values, fill=np.nan):  # a per-slot array (B, ...) as one per episode (n, ...)
        out = np.full((n, *np.shape(values)[1:]), fill, dtype=np.result_type(values, fill))
        out[lanes] = values
        return out

    while not game.done.all():
        running = ~game.done
        if len(lanes) >= 2 * COMPACT_MIN_LANES and running.sum() <= len(lanes) * (1 - COMPACT_FRACTION):
            # an eighth of the batch has finished: play on with the running episodes only
            keep = np.flatnonzero(running)
            outcome[lanes], length[lanes] = game.outcome, game.step_count
            for part in (game, mediator, pursuer, evader):
                part.keep_lanes(keep)
            lanes, obs_p, obs_e = lanes[keep], obs_p[keep], obs_e[keep]
        t_before = game.step_count.copy()
        step = step_players(game, mediator, pursuer, evader, obs_p, obs_e, deterministic, pool)
        info = step.info
        payoff_p[lanes] += info.reward_pursuer
        payoff_e[lanes] += info.reward_evader
        cost_p[lanes] += info.steering_cost_pursuer
        cost_e[lanes] += info.steering_cost_evader
        query_steps.append(full(np.where(info.query, t_before, -1), -1))
        query_distance.append(full(info.distance))
        if series:
            sigmas_p.append(full(_seen_sigma(step.pursuer_estimate, step.next_obs_pursuer, config.game.width)))
            sigmas_e.append(full(_seen_sigma(step.evader_estimate, step.next_obs_evader, config.game.width)))
            truth = game.evader_xy
            guess = truth if step.pursuer_estimate is None else step.pursuer_estimate.position
            errors.append(full(np.linalg.norm(np.asarray(guess) - truth, axis=1)))
            elapsed.append(full(t_before + 1 - mediator.t0, -1))
        if positions:
            path_p.append(full(game.pursuer_xy))
            path_e.append(full(game.evader_xy))
        obs_p, obs_e = step.next_obs_pursuer, step.next_obs_evader
    outcome[lanes], length[lanes] = game.outcome, game.step_count
    asked = np.array(query_steps)           # (steps, B), -1 where no query
    distances = np.array(query_distance)    # (steps, B)
    rows = {
        "seed": seeds,
        "speed_ratio": speed_ratio,
        "shooting_radius": shooting_radius,
        "outcome": [OUTCOME_NAMES[o] for o in outcome],
        "length": length,
        "queries": (asked >= 0).sum(axis=0),
        "query_steps": [asked[asked[:, i] >= 0, i].tolist() for i in range(n)],
        "query_distances": [distances[asked[:, i] >= 0, i].tolist() for i in range(n)],
        "pursuer_payoff": payoff_p,
        "evader_payoff": payoff_e,
        "steering_cost_pursuer": cost_p / length,
        "steering_cost_evader": cost_e / length,
    }
    if series:
        sp, se, err, el = (np.array(x) for x in (sigmas_p, sigmas_e, errors, elapsed))
        rows["sigma_pursuer"] = [sp[: length[i], i].astype(np.float32) for i in range(n)]
        rows["sigma_evader"] = [se[: length[i], i].astype(np.float32) for i in range(n)]
        rows["extra"] = [{"estimate_error_pursuer": np.round(err[: length[i], i], 3).tolist(),
                          "elapsed": el[: length[i], i].tolist()} for i in range(n)]
    if positions:
        pp, pe = np.array(path_p), np.array(path_e)  # (steps + 1, B, 2)
        rows["pursuer_xy"] = [pp[: length[i] + 1, i] for i in range(n)]
        rows["evader_xy"] = [pe[: length[i] + 1, i] for i in range(n)]
    return pd.DataFrame(rows)


def _seen_sigma(estimate: OpponentEstimate | None, obs: np.ndarray, width: float) -> np.ndarray:
    """The sigma (m) a player saw in its internal state; NaN for a player without opponent model."""
    if estimate is None:
        return np.full(len(obs), np.nan)
    return obs[:, FIELD["sigma"]].astype(float) * width
