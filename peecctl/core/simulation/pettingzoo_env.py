"""The PettingZoo view of the PEEC game: both players act at once, as a ``ParallelEnv``.

For multi-agent libraries (RLlib's multi-agent API, TorchRL, BenchMARL, SuperSuit): agents
``pursuer`` and ``evader``, each with the space of its Gymnasium view
(:mod:`peecctl.core.simulation.envs`), stepped on the same :class:`~peecctl.core.simulation.envs.SingleEpisode`
(one :class:`~peecctl.core.simulation.game.PEECGame` with B = 1 and its Mediator).

| agent | action | observation |
|---|---|---|
| ``pursuer`` | ``Tuple(Box([-1], [1]), Discrete(2))``: steering, query | its internal state, ``Box`` (18,) float32 |
| ``evader`` | ``Box([-1], [1])``: steering | its internal state, ``Box`` (18,) float32 |

``step(actions)`` needs both agents' actions while the episode runs; rewards are each player's
(SPEC section 2); both terminate together (capture or shot) or are truncated together (the
time limit), and ``agents`` is then empty until the next ``reset``. ``infos[agent]`` is the
Gymnasium views' info (``state``, ``outcome``, ``distance``, ...), the same for both agents.

``reset(seed=..., options=...)`` takes the Gymnasium views' options (``pursuer``, ``evader``,
``speed_ratio``, ``shooting_radius``); an unknown option is warned about and ignored (not
refused as the Gymnasium views do: PettingZoo's API test resets with an option of its own).
The episode seed is drawn from the env's ``np_random`` exactly as the Gymnasium views draw
it, so the same seed and actions give the same episode in every view.

Build it with :func:`peecctl.envs.parallel_env`, or as an AEC env through PettingZoo's own
conversion with :func:`peecctl.envs.env` (``pettingzoo.utils.parallel_to_aec``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from peecctl.core.foundation.config import PEECConfig
from peecctl.core.simulation.envs import (
    SingleEpisode,
    evader_action_space,
    observation_space,
    pursuer_action_space,
)

AGENTS = ("pursuer", "evader")


def _copy(info: dict[str, Any]) -> dict[str, Any]:
    """One agent's own copy of the info (the nested state too)."""
    return {**info, "state": dict(info["state"])}


class PEECParallelEnv(ParallelEnv):
    """Pursuer and evader acting at once on one episode of the game (see the module docstring).

    Parameters: ``config`` the resolved config (game and rewards; default SPEC's).
    """

    metadata: dict[str, Any] = {"name": "peec_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(self, config: PEECConfig | None = None):
        self.episode = SingleEpisode(config)
        self.config = self.episode.config
        self.possible_agents = list(AGENTS)
        self.agents: list[str] = []
        self.render_mode = None
        self._observation_spaces = {agent: observation_space(self.config, agent) for agent in AGENTS}
        self._action_spaces = {"pursuer": pursuer_action_space(), "evader": evader_action_space()}
        self._np_random: Any = None

    def observation_space(self, agent: str) -> gym.spaces.Box:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> gym.spaces.Space:
        return self._action_spaces[agent]

    def _observations(self) -> dict[str, Any]:
        obs_p, obs_e = self.episode.obs
        return {"pursuer": obs_p[0].copy(), "evader": obs_e[0].copy()}

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None or self._np_random is None:
            self._np_random, _ = seeding.np_random(seed)
        info = self.episode.reset(int(self._np_random.integers(0, 2**62)), options, strict=False)
        self.agents = list(AGENTS)
        return self._observations(), {agent: _copy(info) for agent in self.agents}

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise gym.error.ResetNeeded("the episode is over (or never started): call reset() before step()")
        missing = [agent for agent in self.agents if agent not in actions]
        if missing:
            raise ValueError(f"step() needs an action of every live agent; missing: {missing}")
        steer_p, query = actions["pursuer"]
        info, out = self.episode.step(steer_p, actions["evader"], int(query))
        terminated, truncated = bool(info.terminated[0]), bool(info.truncated[0])
        rewards = {"pursuer": float(info.reward_pursuer[0]), "evader": float(info.reward_evader[0])}
        agents = self.agents
        if terminated or truncated:
            self.agents = []
        return (self._observations(), rewards, dict.fromkeys(agents, terminated),
                dict.fromkeys(agents, truncated), {agent: _copy(out) for agent in agents})

    def close(self) -> None:
        pass
