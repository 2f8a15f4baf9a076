"""Gymnasium views of the PEEC game, registered as ``peecctl/PEEC-Pursuer-v0`` and ``peecctl/PEEC-Evader-v0``.

Each view lets one player act while the other is driven by a policy given at construction.
All views run on :class:`~peecctl.core.simulation.game.PEECGame` (B = 1 for the single-episode envs,
B = num_envs for the vector envs), so there is one game core and no copied constants. The
single-episode envs step a :class:`SingleEpisode` (the game and its Mediator, reset and step
with both players' actions, the info dicts), which the PettingZoo view
(:mod:`peecctl.core.simulation.pettingzoo_env`, both players acting) steps too.

| id | action | the other player |
|---|---|---|
| ``peecctl/PEEC-Pursuer-v0`` | ``Tuple(Box([-1], [1]), Discrete(2))``: steering, query | ``evader_policy(obs) -> (1,)`` |
| ``peecctl/PEEC-Evader-v0`` | ``Box([-1], [1])``: steering | ``pursuer_policy(obs) -> ((1,), int)`` |

The observation is the acting player's internal state from the Mediator
(:data:`~peecctl.core.simulation.mediator.OBSERVATION_FIELDS`, 18 floats); the other player's policy sees
its own internal state. Rewards are the acting player's (SPEC section 2). ``terminated`` is a
capture or a shot, ``truncated`` the time limit T/dt.

``reset(seed=..., options=...)``: without options the start state, rho and r_sh are drawn as
for training; ``options`` may pin any of ``pursuer`` (x, y, psi), ``evader`` (x, y, psi),
``speed_ratio``, ``shooting_radius``. Every draw (start, parameters, shots) comes from an
episode seed taken from the env's ``np_random``, so Gymnasium's determinism checks hold.

The vector forms (``gymnasium.make_vec(id, num_envs=B)``) step B episodes in one game call and
autoreset in Gymnasium's default ``NEXT_STEP`` mode; there the other player's policy is called
once per step on the whole batch (B, 18) and returns (B,) steering (and (B,) queries). A policy
with ``column_major = True`` (the scripted defaults) gets its states column-major, the same
values. Episode seeds are drawn from ``np_random`` ahead, SEED_BLOCK at a time with their
starts, so that restarting the few episodes that end each step is cheap; each episode gets
the seed it would get drawn alone. Speed: docs/performance.md.
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from peecctl.core.foundation.config import PEECConfig
from peecctl.core.simulation.features import feature_bounds
from peecctl.core.simulation.game import OUTCOME_NAMES, PEECGame, Starts, StepInfo
from peecctl.core.simulation.mediator import OBSERVATION_DIM, Mediator, observation_bounds
from peecctl.core.simulation.scripted import ScriptedEvader, ScriptedPursuer

PURSUER_ID = "peecctl/PEEC-Pursuer-v0"
EVADER_ID = "peecctl/PEEC-Evader-v0"
#: The vector views draw episode seeds from ``np_random`` this many at a time (at least), and
#: their starts with them; the seeds are the same, in the same order, as drawn one reset at a time.
SEED_BLOCK = 256

_PIN_KEYS = {"pursuer": "pursuer_state", "evader": "evader_state",
             "speed_ratio": "speed_ratio", "shooting_radius": "shooting_radius"}


def _pins(options: dict | None, strict: bool = True) -> dict:
    """Reset options -> keyword arguments of ``PEECGame.reset``.

    An unknown key is a ValueError, or with ``strict=False`` a warning and ignored (PettingZoo's
    API test resets with options of its own)."""
    options = options or {}
    unknown = set(options) - set(_PIN_KEYS)
    if unknown:
        message = f"unknown reset options {sorted(unknown)}; valid: {sorted(_PIN_KEYS)}"
        if strict:
            raise ValueError(message)
        warnings.warn(message + " (ignored)", stacklevel=4)  # at the caller of reset()
    return {_PIN_KEYS[k]: v for k, v in options.items() if k in _PIN_KEYS}


def view_config(config: PEECConfig | None) -> PEECConfig:
    """The config a view runs: the given one (a run's config: its players' derived features), or
    SPEC's game with SPEC's 18-field internal states (no derived features: those are part of
    peecctl's learning recipe, docs/recipe.md, not of the game)."""
    if config is not None:
        return config
    config = PEECConfig()
    for role in ("pursuer", "evader"):
        getattr(config.agents, role).features = ()
    return config


def _features(config: PEECConfig) -> dict[str, tuple[str, ...]]:
    """Each player's derived features (``agents.<player>.features``), for the Mediator."""
    return {role: tuple(getattr(config.agents, role).features) for role in ("pursuer", "evader")}


def observation_space(config: PEECConfig, player: str) -> spaces.Box:
    """SPEC's 18 fields, then the player's derived features."""
    low, high = observation_bounds(config.game)
    feature_low, feature_high = feature_bounds(_features(config)[player])
    low, high = np.concatenate([low, feature_low]), np.concatenate([high, feature_high])
    return spaces.Box(low, high, shape=(OBSERVATION_DIM + len(feature_low),), dtype=np.float32)


def pursuer_action_space() -> spaces.Tuple:
    """The pursuer's hybrid action: steering in [-1, 1] shape (1,), query in {0, 1}."""
    return spaces.Tuple((spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32), spaces.Discrete(2)))


def evader_action_space() -> spaces.Box:
    """The evader's action: steering in [-1, 1] shape (1,)."""
    return spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)


def _step_info(game: PEECGame, info: StepInfo, i: int) -> dict[str, Any]:
    return {
        "state": {"pursuer": tuple(map(float, game.pursuer_state[i])),
                  "evader": tuple(map(float, game.evader_state[i]))},
        "outcome": OUTCOME_NAMES[int(info.outcome[i])],
        "distance": float(info.distance[i]),
        "query": bool(info.query[i]),
        "shot": bool(info.shot[i]),
        "observed": bool(info.observed[i]),
        "hit_boundary_pursuer": bool(info.hit_boundary_pursuer[i]),
        "hit_boundary_evader": bool(info.hit_boundary_evader[i]),
        "steering_cost_pursuer": float(info.steering_cost_pursuer[i]),
        "steering_cost_evader": float(info.steering_cost_evader[i]),
        "reward_pursuer": float(info.reward_pursuer[i]),
        "reward_evader": float(info.reward_evader[i]),
    }


class SingleEpisode:
    """One episode of the game (B = 1) and its Mediator, stepped with both players' actions.

    What every single-episode view steps (the Gymnasium envs, the PettingZoo env), so the
    reset, the step and the info dicts exist once.
    """

    def __init__(self, config: PEECConfig | None = None):
        self.config = view_config(config)
        self.game = PEECGame(1, self.config.game, self.config.rewards)
        self.mediator = Mediator(self.game, _features(self.config))
        self.obs = None  # (pursuer obs, evader obs), each (1, 18 + derived features); None before the first reset

    def reset(self, episode_seed: int, options: dict | None = None, strict: bool = True) -> dict[str, Any]:
        """Start the episode of ``episode_seed`` with ``options`` pinned; returns the reset info."""
        self.game.reset([episode_seed], **_pins(options, strict))
        self.mediator.reset()
        self.obs = self.mediator.observations()
        g = self.game
        return {"state": {"pursuer": tuple(map(float, g.pursuer_state[0])),
                          "evader": tuple(map(float, g.evader_state[0]))},
                "outcome": OUTCOME_NAMES[int(g.outcome[0])],
                "distance": float(g.distance()[0]),
                "speed_ratio": float(g.speed_ratio[0]),
                "shooting_radius": float(g.shooting_radius[0])}

    def step(self, steer_pursuer, steer_evader, query) -> tuple[StepInfo, dict[str, Any]]:
        """One step with both players' actions; returns the game's StepInfo and the step info dict."""
        if self.obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        info = self.game.step(np.asarray(steer_pursuer, float).reshape(1), np.asarray(steer_evader, float).reshape(1),
                              np.asarray(query).reshape(1).astype(int))
        self.mediator.update(info)
        self.obs = self.mediator.observations()
        out = _step_info(self.game, info, 0)
        out["speed_ratio"] = float(self.game.speed_ratio[0])
        out["shooting_radius"] = float(self.game.shooting_radius[0])
        return info, out


class _PEECEnv(gym.Env):
    """One episode of the game with one player acting (see the module docstring)."""

    metadata: dict[str, Any] = {"render_modes": []}
    player = "pursuer"

    def __init__(self, config: PEECConfig | None = None):
        self.episode = SingleEpisode(config)
        self.config = self.episode.config
        self.observation_space = observation_space(self.config, self.player)

    @property
    def game(self) -> PEECGame:
        return self.episode.game

    @property
    def mediator(self) -> Mediator:
        return self.episode.mediator

    @property
    def _obs(self):
        return self.episode.obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        info = self.episode.reset(int(self.np_random.integers(0, 2**62)), options)
        return self._own(self._obs)[0].copy(), info

    def _own(self, obs):
        return obs[0] if self.player == "pursuer" else obs[1]

    def _play(self, steer_p, steer_e, query):
        info, out = self.episode.step(steer_p, steer_e, query)
        reward = info.reward_pursuer[0] if self.player == "pursuer" else info.reward_evader[0]
        return (self._own(self._obs)[0].copy(), float(reward), bool(info.terminated[0]),
                bool(info.truncated[0]), out)


class PEECPursuerEnv(_PEECEnv):
    """The pursuer acts: ``(steering in [-1, 1] shape (1,), query in {0, 1})``."""

    player = "pursuer"

    def __init__(self, evader_policy=None, config: PEECConfig | None = None):
        super().__init__(config)
        self.evader_policy = evader_policy or ScriptedEvader()
        self.action_space = pursuer_action_space()

    def step(self, action):
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        steer, query = action
        return self._play(steer, self.evader_policy(self._obs[1][0]), int(query))


class PEECEvaderEnv(_PEECEnv):
    """The evader acts: steering in [-1, 1], shape (1,)."""

    player = "evader"

    def __init__(self, pursuer_policy=None, config: PEECConfig | None = None):
        super().__init__(config)
        self.pursuer_policy = pursuer_policy or ScriptedPursuer(30, self.config.game)
        self.action_space = evader_action_space()

    def step(self, action):
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        steer_p, query = self.pursuer_policy(self._obs[0][0])
        return self._play(steer_p, action, int(query))


class _PEECVectorEnv(VectorEnv):
    """B episodes in one game, one player acting, autoreset in NEXT_STEP mode."""

    metadata: dict[str, Any] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}
    player = "pursuer"

    def __init__(self, num_envs: int = 1, config: PEECConfig | None = None):
        self.config = view_config(config)
        self.num_envs = num_envs
        self.game = PEECGame(num_envs, self.config.game, self.config.rewards)
        self.mediator = Mediator(self.game, _features(self.config))
        self.single_observation_space = observation_space(self.config, self.player)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._needs_reset = np.zeros(num_envs, dtype=bool)
        self._obs = None
        self._upcoming: Starts | None = None  # the next episodes' starts, their seeds drawn from _upcoming_rng
        self._upcoming_rng = None

    def _own(self, obs):
        return obs[0] if self.player == "pursuer" else obs[1]

    def _observations(self):
        """Both internal states; the other player's column-major when its policy reads them so."""
        other = "evader" if self.player == "pursuer" else "pursuer"
        column_major = (other,) if getattr(self._other_policy, "column_major", False) else ()
        return self.mediator.observations(column_major=column_major)

    def _next_starts(self, count: int) -> Starts:
        """The starts of the next ``count`` episodes: episode seeds from ``np_random``, drawn
        ahead in blocks of SEED_BLOCK with their starts (a new ``np_random`` starts over)."""
        rng = self.np_random
        upcoming = self._upcoming if self._upcoming_rng is rng else None
        if upcoming is None or len(upcoming) < count:
            left = np.empty(0, dtype=np.int64) if upcoming is None else upcoming.seeds
            seeds = rng.integers(0, 2**62, size=max(count, SEED_BLOCK), dtype=np.int64)
            upcoming = self.game.draw_starts(np.concatenate([left, seeds]))
        self._upcoming, self._upcoming_rng = upcoming.take(slice(count, None)), rng
        return upcoming.take(slice(0, count))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(seed)
        pins = _pins(options)
        starts = self._next_starts(self.num_envs)
        self.game.start(self.game.draw_starts(starts.seeds, **pins) if pins else starts)
        self.mediator.reset()
        self._needs_reset[:] = False
        self._obs = self._observations()
        return self._own(self._obs), {}

    def _play(self, steer_p, steer_e, query):
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        restart = np.flatnonzero(self._needs_reset)
        info = self.game.step(steer_p, steer_e, query)  # episodes that ended last step are frozen
        if len(restart):
            self.game.start(self._next_starts(len(restart)), restart)
        self.mediator.update(info, restarted=restart)
        self._needs_reset = info.terminated | info.truncated
        self._obs = self._observations()
        reward = info.reward_pursuer if self.player == "pursuer" else info.reward_evader
        infos = {
            "outcome": info.outcome.copy(),
            "distance": info.distance,
            "query": info.query,
            "shot": info.shot,
            "observed": info.observed,
            "hit_boundary_pursuer": info.hit_boundary_pursuer,
            "hit_boundary_evader": info.hit_boundary_evader,
        }
        # the Mediator's observations are new arrays on every step: the acting player's is handed out as it is
        return (self._own(self._obs), reward.astype(np.float64),
                info.terminated.copy(), info.truncated.copy(), infos)


class PEECPursuerVectorEnv(_PEECVectorEnv):
    """Vector form of ``peecctl/PEEC-Pursuer-v0``: actions ``(steering (B, 1), query (B,))``."""

    player = "pursuer"
    single_action_space = pursuer_action_space()

    def __init__(self, num_envs: int = 1, evader_policy=None, config: PEECConfig | None = None):
        super().__init__(num_envs, config)
        self.evader_policy = evader_policy or ScriptedEvader()

    @property
    def _other_policy(self):
        return self.evader_policy

    def step(self, actions):
        steer, query = actions
        steer_e = np.asarray(self.evader_policy(self._obs[1]), dtype=float).reshape(self.num_envs)
        return self._play(np.asarray(steer, float).reshape(self.num_envs), steer_e,
                          np.asarray(query).reshape(self.num_envs))


class PEECEvaderVectorEnv(_PEECVectorEnv):
    """Vector form of ``peecctl/PEEC-Evader-v0``: actions steering (B, 1)."""

    player = "evader"
    single_action_space = evader_action_space()

    def __init__(self, num_envs: int = 1, pursuer_policy=None, config: PEECConfig | None = None):
        super().__init__(num_envs, config)
        self.pursuer_policy = pursuer_policy or ScriptedPursuer(30, self.config.game)

    @property
    def _other_policy(self):
        return self.pursuer_policy

    def step(self, actions):
        steer_p, query = self.pursuer_policy(self._obs[0])
        return self._play(np.asarray(steer_p, float).reshape(self.num_envs),
                          np.asarray(actions, float).reshape(self.num_envs),
                          np.asarray(query).reshape(self.num_envs))


class HybridActionToBox(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """The pursuer's hybrid action as one ``Box([-1, -1], [1, 1])``: steering, then query if > 0.

    For libraries that only handle Box actions (Stable-Baselines3, CleanRL).
    """

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ActionWrapper.__init__(self, env)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def action(self, action):
        action = np.asarray(action, dtype=np.float32)
        return np.clip(action[:1], -1.0, 1.0), int(action[1] > 0)


def _register() -> None:
    for env_id, single, vector in (
        (PURSUER_ID, "PEECPursuerEnv", "PEECPursuerVectorEnv"),
        (EVADER_ID, "PEECEvaderEnv", "PEECEvaderVectorEnv"),
    ):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=f"{__name__}:{single}", vector_entry_point=f"{__name__}:{vector}")


_register()
