"""What every learned player shares: the opponent model, acting memory, and the training hooks.

A player is a :class:`peecctl.core.simulation.rollout.Player` (``begin``, ``reset_lanes``,
``estimate``, ``act``) that also learns: the co-training loop hands it every step's
experience (:meth:`LearningPlayer.observe`) and the opponent's true position for its opponent
model (:meth:`LearningPlayer.record_opponent`), then lets it run whatever updates are due
(:meth:`LearningPlayer.learn`). SHADOW and the learned baselines are subclasses that say how
they act, store experience and update.
"""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager

import numpy as np
import torch

from peecctl.core.foundation.config import AgentConfig, PEECConfig
from peecctl.core.learning.agents.networks import LaneSubset
from peecctl.core.learning.agents.opponent_model import OpponentModel
from peecctl.core.simulation.features import observation_dim
from peecctl.core.simulation.mediator import OpponentEstimate
from peecctl.core.simulation.reference import reference_query, reference_steering
from peecctl.core.simulation.rules import observation_uniforms

PLAYERS = ("pursuer", "evader")
#: The hash seed of ``evaluation.query = sampled``: the same state draws the same query in every evaluation.
SAMPLED_QUERY_SEED = 20_240_602

#: The networks each module acts with, by module name: all that a policy checkpoint keeps.
ACTING_NETWORKS = {"navigation": ("actor",), "query": ("policy",), "opponent_model": ("net",)}


class LearningPlayer:
    """Base of the learned players. Subclasses set :attr:`modules` and implement ``act``,
    ``observe`` and ``learn``.

    Parameters: ``role`` "pursuer" or "evader"; ``config`` the whole config (the player's
    section is ``agents.<role>``); ``device``; ``opponent_model_seed``; ``lanes`` parallel
    training episodes; ``learning=False``: a player that only acts (no optimisers, no experience).
    """

    #: module name -> the attribute names of the networks it acts with (a subclass adds its modules')
    acting_networks: dict[str, tuple[str, ...]] = ACTING_NETWORKS

    def __init__(self, role: str, config: PEECConfig, device, opponent_model_seed: int, lanes: int,
                 learning: bool = True):
        if role not in PLAYERS:
            raise ValueError(f"role must be one of {PLAYERS}, not {role!r}")
        self.role = role
        self.config = config
        self.agent: AgentConfig = getattr(config.agents, role)
        self.features = tuple(self.agent.features)  # derived features of its internal state (the Mediator appends them)
        self.obs_dim = observation_dim(self.features)
        self.opponent_model = None
        if self.agent.opponent_model.enabled:
            self.opponent_model = OpponentModel(self.agent, config.game, device, seed=opponent_model_seed, lanes=lanes,
                                                learning=learning)
        self.explore = False  # training sets True: exploration noise, sampled actions, warm-up
        self.query_sampling_seed: int | None = None  # set: a Bernoulli query policy samples q when not exploring
        # the reference player's steering (SPEC 4b): it guides the warm-up (td3.warmup = reference) and is
        # what td3.imitation pulls SHADOW's navigation towards
        self.reference_steering = reference_steering(role, config.game)
        # the reference query rule, what ppo.imitation pulls a query policy (SHADOW's, MultiHead PPO's) towards
        self.reference_query = reference_query(self.agent.ppo.imitation_period, config.game)
        self.starts = np.ones(lanes, dtype=bool)  # lanes whose episode began since the last estimate
        self.acting_lanes: LaneSubset | None = None  # set by on_lanes: the only lanes act and estimate compute
        self.transitions = 0  # valid transitions observed so far (all lanes)
        self.update_seconds: dict[str, float] = defaultdict(float)  # wall time spent in each module's updates

    @property
    def hidden_dim(self) -> int:
        """The width of its networks (``agents.<role>.hidden_dim``)."""
        return self.agent.hidden_dim

    @property
    def modules(self) -> dict:
        """The learners with acting memory and state, by name (subclasses add theirs)."""
        return {} if self.opponent_model is None else {"opponent_model": self.opponent_model}

    # -- the rollout's Player protocol ----------------------------------------------------------

    def begin(self, lanes: int) -> None:
        self.reset_lanes(np.ones(lanes, dtype=bool))

    def reset_lanes(self, mask) -> None:
        mask = np.asarray(mask, dtype=bool)
        for module in self.modules.values():
            module.reset_hidden(mask)
        self.starts = mask.copy() if len(self.starts) != len(mask) else self.starts | mask

    def keep_lanes(self, lanes) -> None:
        """Keep only the acting memory of the lanes ``lanes`` (indices): the batch shrinks to them
        (evaluation drops finished episodes this way). Every module's acting state is cut along
        its lane axis: tensors (layers, B, H), arrays (B, ...)."""
        lanes = np.asarray(lanes, dtype=np.int64)
        count = len(self.starts)
        for module in self.modules.values():
            module.restore_acting_state(_cut_lanes(module.acting_state(), lanes, count))
        self.starts = self.starts[lanes]

    def estimate(self, inputs: dict) -> OpponentEstimate | None:
        if self.opponent_model is None:
            return None
        estimate = self.opponent_model.estimate(inputs, episode_starts=self.starts, lanes=self.acting_lanes)
        self.starts = np.zeros_like(self.starts)
        return estimate

    def act(self, obs: np.ndarray, deterministic: bool):
        raise NotImplementedError

    @contextmanager
    def on_lanes(self, lanes: LaneSubset | None):
        """Inside the block ``act`` and ``estimate`` run the networks on the lanes ``lanes`` only, where a player computes per lane (SHADOW's modules, every opponent model):
        the other lanes get placeholders and their memory does not advance. :class:`LaneMix` uses
        it for the lanes another player takes; the numbers of the computed lanes are unchanged."""
        saved, self.acting_lanes = self.acting_lanes, lanes
        try:
            yield self
        finally:
            self.acting_lanes = saved

    def warmup_steering(self, obs: np.ndarray) -> np.ndarray | None:
        """The steering (B,) a reference warm-up follows (before its noise), or None: uniform warm-up."""
        return self.reference_steering(obs) if self.agent.td3.warmup == "reference" else None

    def query_uniforms(self, obs: np.ndarray) -> np.ndarray | None:
        """The uniforms a sampled evaluation query draws q ~ Bernoulli(P(q = 1)) from (hashed from
        the observation and :attr:`query_sampling_seed`), or None: greedy queries (SPEC)."""
        return None if self.query_sampling_seed is None else observation_uniforms(obs, self.query_sampling_seed)

    # -- training hooks ---------------------------------------------------------------------------

    def record_opponent(self, true_position: np.ndarray, observed: np.ndarray, valid: np.ndarray) -> None:
        """The opponent's true position (B, 2) after the step: supervision where ``observed``."""
        if self.opponent_model is not None:
            self.opponent_model.record(true_position, observed, valid=valid)

    def observe(self, obs, steer, query, reward, next_obs, terminated, truncated, episode_starts, valid) -> None:
        """Store one step of experience of every lane (arrays (B, ...))."""
        self.transitions += int(np.asarray(valid).sum())

    def learn(self, obs: np.ndarray, pool=None) -> list[tuple[str, dict]]:
        """Run the updates that are due; ``obs`` the internal states the next step acts on;
        ``pool`` threads an update may run its independent halves on (PPO's policy and value).
        Returns ``(module name, losses)`` for each update made."""
        model = self.opponent_model
        return [self.timed("opponent_model", model.update)] if model is not None and model.ready else []

    def timed(self, module: str, update) -> tuple[str, dict]:
        """Run ``update()``, adding its wall time to ``update_seconds[module]``."""
        tic = time.perf_counter()
        losses = update()
        self.update_seconds[module] += time.perf_counter() - tic
        return module, losses

    # -- evaluation on a memory of its own ----------------------------------------------------

    @contextmanager
    def separate_memory(self):
        """Inside the block the player acts deterministically on fresh memory (call ``begin``);
        afterwards the training memory, and anything pending, is as before."""
        saved = {name: m.acting_state() for name, m in self.modules.items()}
        saved_starts, saved_explore = self.starts.copy(), self.explore
        self.explore = False
        try:
            yield self
        finally:
            for name, module in self.modules.items():
                module.restore_acting_state(saved[name])
            self.starts, self.explore = saved_starts, saved_explore

    # -- checkpoints ------------------------------------------------------------------------------

    def state_dict(self) -> dict:
        return {**{name: m.state_dict() for name, m in self.modules.items()},
                "starts": self.starts.copy(), "transitions": self.transitions,
                "update_seconds": dict(self.update_seconds)}

    def policy_state_dict(self) -> dict:
        """The acting networks' weights only (a policy checkpoint: what evaluation needs)."""
        return {name: {net: getattr(module, net).state_dict() for net in self.acting_networks[name]}
                for name, module in self.modules.items()}

    def load_policy_state_dict(self, state: dict) -> None:
        """Load the acting networks from :meth:`policy_state_dict` (or from a full state, which
        holds them under the same keys)."""
        for name, module in self.modules.items():
            for net in self.acting_networks[name]:
                getattr(module, net).load_state_dict(state[name][net])

    def start_from(self, policy_state: dict, learner_state: dict | None = None) -> None:
        """Start learning from another player: its acting networks (:meth:`policy_state_dict`), and,
        given ``learner_state`` (that player's :meth:`state_dict` at the same point), every network
        and optimiser its modules keep (critics and their targets, the PPO value network, Adam's
        moments): a fine-tune. Without it each acting network's target copy (``<net>_target``) is
        set to it and everything else stays freshly initialised. Counters, random streams, acting
        memory and experience always start fresh (this run's warm-up and replay)."""
        if learner_state is not None:
            for name, module in self.modules.items():
                for key, value in learner_state[name].items():
                    part = getattr(module, key, None)
                    if isinstance(part, (torch.nn.Module, torch.optim.Optimizer)):
                        part.load_state_dict(value)
        self.load_policy_state_dict(policy_state)
        if learner_state is None:
            for name, module in self.modules.items():
                for net in self.acting_networks[name]:
                    target = getattr(module, f"{net}_target", None)
                    if target is not None:
                        target.load_state_dict(getattr(module, net).state_dict())

    def load_state_dict(self, state: dict) -> None:
        for name, module in self.modules.items():
            module.load_state_dict(state[name])
        self.starts = np.asarray(state["starts"], dtype=bool).copy()
        self.transitions = int(state["transitions"])
        self.update_seconds = defaultdict(float, state.get("update_seconds", {}))


def _cut_lanes(state, lanes: np.ndarray, count: int):
    """``state`` (nested dicts, tuples, lists) with every lane axis of length ``count`` cut to ``lanes``."""
    if isinstance(state, torch.Tensor):
        return state[:, torch.as_tensor(lanes, device=state.device)] if state.dim() == 3 and state.shape[1] == count else state
    if isinstance(state, np.ndarray):
        return state[lanes] if state.ndim >= 1 and state.shape[0] == count else state
    if isinstance(state, dict):
        return {k: _cut_lanes(v, lanes, count) for k, v in state.items()}
    if isinstance(state, (tuple, list)):
        return type(state)(_cut_lanes(v, lanes, count) for v in state)
    return state
