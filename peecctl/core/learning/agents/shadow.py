"""A SHADOW player: navigation (recurrent TD3), the pursuer's query decision (recurrent PPO) and an
opponent model, wired as the paper's Figure "SHADOW Pursuer" (SPEC section 4).

The evader is the same without the query module. ``agents.<player>.opponent_model.enabled``
switches the opponent model (off: the Mediator's last observed position, sigma 0); a fixed
``query_rule`` replaces PPO for the baselines that keep SHADOW's navigation (no, random and
periodic communication).

Learning schedule (per player, counted in valid transitions of all lanes):

- TD3: the warm-up steering (``td3.warmup``: uniform, or the reference player's plus noise) for
  the first ``td3.warmup_steps`` transitions, then one
  update (a critic step; the actor every ``policy_delay``-th) per ``td3.update_every``;
- PPO: an update whenever its rollout of ``ppo.rollout_steps`` steps per lane is full;
- opponent model: an update whenever ``opponent_model.sequence_length`` steps are recorded.
"""

from __future__ import annotations

import numpy as np

from peecctl.core.foundation.config import PEECConfig
from peecctl.core.learning.agents.networks import learner_seeds
from peecctl.core.learning.agents.player import LearningPlayer
from peecctl.core.learning.agents.ppo import RecurrentPPO
from peecctl.core.learning.agents.replay import SequenceReplay
from peecctl.core.learning.agents.td3 import RecurrentTD3


class ShadowPlayer(LearningPlayer):
    """One player's SHADOW modules for ``lanes`` parallel episodes.

    ``query_rule``: a callable ``obs (B, 18) -> q (B,)`` in place of the PPO query module
    (pursuer only). ``seed`` seeds every module (each gets its own sub-seed). ``learning=False``
    builds no replay and no optimiser (a player only evaluated).
    """

    def __init__(self, role: str, config: PEECConfig, device="cpu", seed: int = 0, lanes: int = 1,
                 query_rule=None, learning: bool = True):
        nav_seed, query_seed, model_seed = learner_seeds(seed, 3)
        super().__init__(role, config, device, model_seed, lanes, learning)
        self.navigation = RecurrentTD3(self.obs_dim, self.agent, device, seed=nav_seed, lanes=lanes,
                                       reference=self.reference_steering, learning=learning)
        self.replay = SequenceReplay(lanes, self.obs_dim, self.agent.replay_size, device=device) if learning else None
        self.query_rule = query_rule if role == "pursuer" else None
        self.query = None
        self.rollout = None
        if role == "pursuer" and query_rule is None:
            self.query = RecurrentPPO(self.obs_dim, self.agent, device, seed=query_seed, lanes=lanes,
                                      reference=self.reference_query, learning=learning)
            self.rollout = self.query.new_rollout()
        self.td3_updates = 0
        self._last_query = None  # (q, logp, value) of the last act, for PPO's rollout

    @property
    def modules(self) -> dict:
        own = {"navigation": self.navigation, "query": self.query}
        return {**{k: m for k, m in own.items() if m is not None}, **super().modules}

    @property
    def warming_up(self) -> bool:
        return self.transitions < self.agent.td3.warmup_steps

    def act(self, obs: np.ndarray, deterministic: bool):
        explore = self.explore and not deterministic
        warm = explore and self.warming_up
        steer = self.navigation.act(obs, explore=explore, uniform=warm, guide=self.warmup_steering(obs) if warm else None,
                                    lanes=self.acting_lanes)
        if self.role == "evader":
            return steer
        if self.query is None:
            return steer, np.asarray(self.query_rule(obs), dtype=np.int64)
        if not explore:  # validation and evaluation: the policy alone, no value net
            return steer, self.query.decide(obs, self.query_uniforms(obs), lanes=self.acting_lanes)
        query, logp, value = self.query.act(obs, deterministic=False, lanes=self.acting_lanes)
        self._last_query = (query, logp, value)
        return steer, query

    def observe(self, obs, steer, query, reward, next_obs, terminated, truncated, episode_starts, valid) -> None:
        self.replay.add(obs, steer, reward, next_obs, terminated, truncated, episode_starts, valid=valid)
        if self.rollout is not None:
            q, logp, value = self._last_query
            # a truncated (timed-out) step bootstraps V of its final observation
            boot = self.query.value(next_obs) if np.any(truncated) else None
            self.rollout.add(obs, q, logp, value, reward, terminated, truncated, episode_starts,
                             valid=valid, bootstrap_value=boot)
        super().observe(obs, steer, query, reward, next_obs, terminated, truncated, episode_starts, valid)

    def learn(self, obs: np.ndarray, pool=None) -> list[tuple[str, dict]]:
        done = []
        td3 = self.agent.td3
        if self.transitions >= max(td3.warmup_steps, 1):
            due = (self.transitions - td3.warmup_steps) // td3.update_every - self.td3_updates
            for _ in range(max(0, due)):
                done.append(self.timed("navigation", lambda: self.navigation.update(self.navigation.sample(self.replay))))
                self.td3_updates += 1
        if self.rollout is not None and self.rollout.full:
            done.append(self.timed("query", lambda: self.query.update(self.rollout, self.query.value(obs), pool)))
            self.rollout = self.query.new_rollout()
        return done + super().learn(obs)

    # -- checkpoints ------------------------------------------------------------------------------

    def state_dict(self, with_experience: bool = True) -> dict:
        """The modules' state; with ``with_experience`` also the replay and PPO's open rollout."""
        state = {**super().state_dict(), "td3_updates": self.td3_updates}
        if self.query_rule is not None:
            state["query_rule"] = self.query_rule.state_dict()
        if with_experience and self.replay is not None:
            state["replay"] = self.replay.state_dict()
            state["rollout"] = None if self.rollout is None else dict(vars(self.rollout))
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.td3_updates = int(state["td3_updates"])
        if self.query_rule is not None and "query_rule" in state:
            self.query_rule.load_state_dict(state["query_rule"])
        if "replay" in state and self.replay is not None:
            self.replay.load_state_dict(state["replay"])
        if state.get("rollout") is not None and self.rollout is not None:
            for key, value in state["rollout"].items():
                setattr(self.rollout, key, value)
