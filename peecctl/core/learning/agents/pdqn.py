"""The P-DQN baseline pursuer (SPEC section 5 item 5): a parametrised deep Q-network over the
discrete actions k in {0: no query, 1: query}, each with a steering parameter u_k in [-1, 1].

P-DQN (Xiong et al. 2018, "Parametrized Deep Q-Networks Learning"), as in the reference code of
Bester et al. 2019 (MP-DQN's ``PDQNAgent``), made recurrent like SHADOW's TD3:

- the **parameter network** (actor) x(history) -> (u_0, u_1) is a :class:`SequenceNet` with raw,
  un-squashed outputs; they are kept inside [-1, 1] by **inverted gradients** (Hausknecht &
  Stone 2016, :func:`invert_gradients`) and clipped to [-1, 1] wherever they are executed or
  fed to a target;
- the **Q network** Q(history, u_0, u_1) -> (Q_0, Q_1) (:class:`ParamQNet`) reads *all*
  parameters, as P-DQN does (not only u_k, which is the multi-pass variant); its memory
  reads the observations only, its head (memory output, u_0, u_1), so the next-step target
  of every step of a sequence comes from one memory pass, as in :class:`QNet`;
- Q target y = reward_scale * r + gamma * (1 - terminated) * max_k Q'(next history,
  x'(next history))_k with target networks x', Q' soft-updated at ``td3.tau``; bootstrap on
  the time limit (truncated), not on capture or shot (terminated);
- Q loss: masked mean squared error of Q(history, u)_k on the chosen k (MP-DQN's default
  ``mse_loss``, and the loss of SHADOW's TD3 critics on the same reward scale);
- actor loss: -sum_k Q(history, x(history))_k (P-DQN's), masked mean over trained steps; its
  gradient at the raw parameters passes through :func:`invert_gradients` before it reaches
  the actor; the Q network is not changed by it.

Every update runs a Q step, then an actor step, then the soft target update. Replay is
:class:`SequenceReplay` with ``action_dim = 3``: (k, u_0, u_1), the chosen discrete action
and both parameters the step acted with (u_k being the executed steering), replayed as
TD3 does (sequences inside one episode, burn-in from a zero memory, ``td3.sequence_length``,
``td3.burn_in``; no burn-in without memory).

Acting (B lanes): argmax_k Q(history, x(history)) with u = clip(x(history), -1, 1); while
exploring, Gaussian ``pdqn.parameter_noise`` on both u and, with probability epsilon, a
uniformly random k; during ``td3.warmup_steps`` k and u are uniform. Steering = u_k, q = k.

Public API (B lanes = parallel episodes, W = burn_in + sequence_length):

| call | shapes |
|---|---|
| ``invert_gradients(grad, u) -> grad`` | the loss gradient at raw parameters u, any shape, bounds [-1, 1] |
| ``RecurrentPDQN(obs_dim, config: AgentConfig, device="cpu", seed=0, lanes=1)`` | |
| ``act(obs, explore=True, uniform=False, epsilon=0.0) -> (steer, k, u)`` | obs (B, obs_dim) -> steer (B,) float32, k (B,) int64, u (B, 2) float32 |
| ``reset_hidden(mask)`` | mask (B,) bool: lanes that start a new episode before the next ``act`` |
| ``sample(replay) -> SequenceBatch`` | batch_size sequences of W steps, actions (W, batch, 3) |
| ``compute_targets(batch) -> y``, ``q_loss(batch, y)``, ``actor_loss(batch)`` | y (W, batch); scalar tensors |
| ``parameters_with_inverted_gradients(obs) -> u`` | obs (T, B, obs_dim) -> raw u (T, B, 2) whose gradient is inverted |
| ``update(batch) -> dict`` | q_loss, actor_loss, target_mean |
| ``state_dict()`` / ``load_state_dict(state)``, ``acting_state()`` / ``restore_acting_state(state)`` | as RecurrentTD3 |
| ``PDQNPlayer("pursuer", config, device, seed, lanes, learning)`` | the :class:`LearningPlayer`; module name "pdqn" |

Schedule (counted in the player's valid transitions, all lanes): uniform actions for the
first ``td3.warmup_steps``, then one update per ``td3.update_every`` transitions (as
SHADOW's TD3); epsilon falls linearly from ``pdqn.epsilon_start`` at transition 0 to
``pdqn.epsilon_end`` at ``pdqn.epsilon_decay_steps``.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from peecctl.core.foundation.config import AgentConfig, PEECConfig
from peecctl.core.learning.agents.networks import (
    MemoryCore,
    SequenceNet,
    adam,
    autocast,
    build_seeded,
    learner_seeds,
    random_discrete,
    reset_memory,
)
from peecctl.core.learning.agents.player import LearningPlayer
from peecctl.core.learning.agents.ppo import masked_mean
from peecctl.core.learning.agents.replay import SequenceBatch, SequenceReplay

NUM_ACTIONS = 2  # k = 0: no query, k = 1: query
PARAM_DIM = 2    # one steering parameter per discrete action: (u_0, u_1)
REPLAY_ACTION_DIM = 1 + PARAM_DIM  # stored (k, u_0, u_1)
LOW, HIGH = -1.0, 1.0  # bounds of every parameter


def invert_gradients(grad: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Hausknecht & Stone's inverted gradients for parameters bounded to [-1, 1].

    ``grad`` is the gradient of a loss (to be minimised) at the raw parameters ``u``. Where
    the descent step would increase u (grad < 0) it is scaled by (1 - u) / 2, where it would
    decrease u by (u + 1) / 2: it fades to zero at the bound it points to and changes sign
    beyond it, so the parameters are pushed back inside.
    """
    u = u.to(grad.dtype)
    return torch.where(grad < 0, grad * (HIGH - u) / (HIGH - LOW), grad * (u - LOW) / (HIGH - LOW))


class ParamQNet(nn.Module):
    """P-DQN's Q(history, u_0, u_1) -> (Q_0, Q_1): memory over the observations, head over
    (memory output, all parameters).

    ``features(obs (T, B, obs_dim), hidden, episode_starts) -> (f (T, B, hidden), hidden)``;
    ``q(f, u (T, B, 2)) -> (T, B, 2)``; ``forward(obs, u, hidden, episode_starts) -> (q, hidden)``.
    """

    def __init__(self, obs_dim: int, hidden_dim: int, memory: str = "lstm"):
        super().__init__()
        self.memory = MemoryCore(obs_dim, hidden_dim, memory)
        self.head = nn.Sequential(
            nn.Linear(hidden_dim + PARAM_DIM, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, NUM_ACTIONS)
        )

    def initial_state(self, batch: int, device=None):
        return self.memory.initial_state(batch, device)

    def features(self, obs, hidden=None, episode_starts=None):
        return self.memory(obs, hidden, episode_starts)

    def q(self, features: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([features, u.to(features.dtype)], dim=-1))

    def forward(self, obs, u, hidden=None, episode_starts=None):
        features, hidden = self.features(obs, hidden, episode_starts)
        return self.q(features, u), hidden


class RecurrentPDQN:
    """Recurrent P-DQN for the pursuer's (query, steering) action.

    Parameters: ``obs_dim`` width of the Mediator's internal state (18); ``config`` the
    pursuer's :class:`AgentConfig` (hidden_dim, lr, gamma, batch_size, reward_scale, amp,
    memory, ``pdqn`` and the tau / sequence values of ``td3``); ``device``; ``seed`` fixes the
    initial weights, the exploration and the replay sampling; ``lanes`` parallel episodes.
    """

    def __init__(self, obs_dim: int, config: AgentConfig, device="cpu", seed: int = 0, lanes: int = 1,
                 learning: bool = True):
        self.obs_dim, self.config, self.cfg, self.td3 = obs_dim, config, config.pdqn, config.td3
        self.device = torch.device(device)
        init_seed, rng_seed = learner_seeds(seed, 2)
        hidden, memory = config.hidden_dim, config.memory

        actor, q_net = build_seeded(init_seed, lambda: (SequenceNet(obs_dim, hidden, PARAM_DIM, memory),
                                                        ParamQNet(obs_dim, hidden, memory)))
        self.actor = actor.to(self.device)
        self.q_net = q_net.to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.q_target = copy.deepcopy(self.q_net).requires_grad_(False)
        self.actor_optimizer = adam(self.actor.parameters(), lr=config.lr) if learning else None
        self.q_optimizer = adam(self.q_net.parameters(), lr=config.lr) if learning else None
        self.rng = np.random.default_rng(rng_seed)  # exploration and replay sampling
        self.updates = 0
        self.actor_hidden = self.actor.initial_state(lanes, self.device)  # acting memories
        self.q_hidden = self.q_net.initial_state(lanes, self.device)

    # -- acting ------------------------------------------------------------------------------

    def reset_hidden(self, mask) -> None:
        """Zero both acting memories of the lanes in ``mask`` (B,) bool: they start a new episode."""
        self.actor_hidden = reset_memory(self.actor_hidden, mask,
                                         lambda b: self.actor.initial_state(b, self.device), self.device)
        self.q_hidden = reset_memory(self.q_hidden, mask, lambda b: self.q_net.initial_state(b, self.device),
                                     self.device)

    def acting_state(self) -> dict:
        """A copy of what acting changes (both memories, rng), for :meth:`restore_acting_state`."""
        return {"actor_hidden": tuple(h.clone() for h in self.actor_hidden),
                "q_hidden": tuple(h.clone() for h in self.q_hidden),
                "rng": copy.deepcopy(self.rng.bit_generator.state)}

    def restore_acting_state(self, state: dict) -> None:
        self.actor_hidden = tuple(h.clone() for h in state["actor_hidden"])
        self.q_hidden = tuple(h.clone() for h in state["q_hidden"])
        self.rng.bit_generator.state = state["rng"]

    @torch.no_grad()
    def act(self, obs, explore: bool = True, uniform: bool = False, epsilon: float = 0.0, guide=None):
        """(steer (B,), k (B,), u (B, 2)) for the observations (B, obs_dim) of B running episodes.

        Greedy: k = argmax_k Q(history, u), u = clip(x(history)); ``explore`` adds Gaussian
        ``parameter_noise`` to u and draws k uniformly with probability ``epsilon``;
        ``uniform`` (the warm-up) draws k and u uniformly, or u = ``guide`` (B,) plus Gaussian
        ``td3.warmup_noise`` (a reference warm-up). Random k are drawn by :func:`random_discrete`
        with ``ppo.initial_query_probability``. Both memories advance every call.
        """
        obs = torch.as_tensor(np.asarray(obs, np.float32), device=self.device)
        raw, self.actor_hidden = self.actor(obs[None], self.actor_hidden)
        u = raw.clamp(LOW, HIGH)
        q, self.q_hidden = self.q_net(obs[None], u, self.q_hidden)
        k = q[0].float().argmax(dim=-1).cpu().numpy()
        u = u[0].float().cpu().numpy()  # fp32 also under an evaluation's autocast
        lanes = len(k)
        p_query = self.config.ppo.initial_query_probability
        if uniform:
            k = random_discrete(self.rng, lanes, p_query, NUM_ACTIONS)
            if guide is None:
                u = self.rng.uniform(LOW, HIGH, size=u.shape)
            else:
                noise = self.rng.normal(0.0, self.td3.warmup_noise, size=u.shape)
                u = np.clip(np.asarray(guide, np.float64)[:, None] + noise, LOW, HIGH)
        elif explore:
            if self.cfg.parameter_noise > 0:
                u = np.clip(u + self.rng.normal(0.0, self.cfg.parameter_noise, size=u.shape), LOW, HIGH)
            if epsilon > 0:
                k = np.where(self.rng.random(lanes) < epsilon, random_discrete(self.rng, lanes, p_query, NUM_ACTIONS), k)
        k = k.astype(np.int64)
        u = u.astype(np.float32)
        return u[np.arange(lanes), k], k, u

    # -- learning ----------------------------------------------------------------------------

    def sample(self, replay: SequenceReplay) -> SequenceBatch:
        """A batch of ``batch_size`` sequences from ``replay`` (no burn-in without memory)."""
        burn_in = self.td3.burn_in if self.config.memory == "lstm" else 0
        return replay.sample(self.config.batch_size, self.td3.sequence_length, burn_in, self.rng)

    @torch.no_grad()
    def compute_targets(self, batch: SequenceBatch) -> torch.Tensor:
        """y (W, batch) = scale * r + gamma * (1 - terminated) * max_k Q'(next history, x'(next history))_k."""
        # Next-step history of step k: obs_0..obs_k, next_obs_k, at position k + 1 of one pass
        # over [obs_0, next_obs_0, ..., next_obs_{W-1}] (see RecurrentTD3.compute_targets).
        next_history = torch.cat([batch.obs[:1], batch.next_obs])  # (W + 1, batch, obs_dim)
        with autocast(self.device, self.config.amp):
            next_u = self.actor_target(next_history)[0][1:].float().clamp(LOW, HIGH)  # (W, batch, 2)
            features = self.q_target.features(next_history)[0][1:]
            next_q = self.q_target.q(features, next_u).float()  # (W, batch, 2)
        bootstrap = (~batch.terminated).float()  # the time limit bootstraps, capture and shot do not
        return self.config.reward_scale * batch.rewards + self.config.gamma * bootstrap * next_q.max(dim=-1).values

    def q_loss(self, batch: SequenceBatch, targets: torch.Tensor) -> torch.Tensor:
        """Masked mean of (Q(history, u)_k - y)^2 on the chosen k, u the stored parameters."""
        k = batch.actions[..., 0].round().long()  # (W, batch)
        with autocast(self.device, self.config.amp):
            q = self.q_net(batch.obs, batch.actions[..., 1:])[0].float()  # (W, batch, 2)
        chosen = q.gather(-1, k.unsqueeze(-1)).squeeze(-1)
        return masked_mean((chosen - targets) ** 2, batch.mask)

    def parameters_with_inverted_gradients(self, obs: torch.Tensor) -> torch.Tensor:
        """The actor's raw parameters (T, B, 2) for ``obs`` (T, B, obs_dim); any gradient that
        flows back through them is passed through :func:`invert_gradients` first."""
        with autocast(self.device, self.config.amp):
            u = self.actor(obs)[0].float()
        if u.requires_grad:
            bound = u.detach()
            u.register_hook(lambda grad: invert_gradients(grad, bound))
        return u

    def actor_loss(self, batch: SequenceBatch) -> torch.Tensor:
        """P-DQN's -sum_k Q(history, x(history))_k, masked mean over the trained steps."""
        u = self.parameters_with_inverted_gradients(batch.obs)
        with autocast(self.device, self.config.amp):
            with torch.no_grad():
                features = self.q_net.features(batch.obs)[0]  # the memory ignores the parameters
            q = self.q_net.q(features, u).float()  # (W, batch, 2)
        return -masked_mean(q.sum(dim=-1), batch.mask)

    def update(self, batch: SequenceBatch) -> dict:
        """One Q step, one actor step (inverted gradients), one soft target update."""
        self.updates += 1
        targets = self.compute_targets(batch)
        loss = self.q_loss(batch, targets)
        self.q_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.q_optimizer.step()

        actor_loss = self.actor_loss(batch)
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        self.q_optimizer.zero_grad(set_to_none=True)  # the actor loss reached the Q head
        self._soft_update()
        return {"q_loss": float(loss.detach()), "actor_loss": float(actor_loss.detach()),
                "target_mean": float(masked_mean(targets, batch.mask))}

    @torch.no_grad()
    def _soft_update(self) -> None:
        for online, target in ((self.actor, self.actor_target), (self.q_net, self.q_target)):
            for p, p_target in zip(online.parameters(), target.parameters(), strict=True):
                p_target.lerp_(p, self.td3.tau)

    # -- checkpoints -------------------------------------------------------------------------

    _NETS = ("actor", "q_net", "actor_target", "q_target", "actor_optimizer", "q_optimizer")

    def state_dict(self) -> dict:
        """A snapshot (copied tensors: later updates do not change it, and loading it into another
        learner shares no optimiser state with this one)."""
        return {**copy.deepcopy({name: getattr(self, name).state_dict() for name in self._NETS}),
                "updates": self.updates, "rng": copy.deepcopy(self.rng.bit_generator.state),
                "actor_hidden": tuple(h.clone() for h in self.actor_hidden),
                "q_hidden": tuple(h.clone() for h in self.q_hidden)}

    def load_state_dict(self, state: dict) -> None:
        for name in self._NETS:
            getattr(self, name).load_state_dict(state[name])
        self.updates = int(state["updates"])
        self.rng.bit_generator.state = state["rng"]
        self.actor_hidden = tuple(h.to(self.device).clone() for h in state["actor_hidden"])
        self.q_hidden = tuple(h.to(self.device).clone() for h in state["q_hidden"])


class PDQNPlayer(LearningPlayer):
    """The P-DQN pursuer: :class:`RecurrentPDQN` (module "pdqn") and, when enabled, the opponent
    model. ``seed`` seeds both (sub-seeds); ``learning=False`` builds no replay and no optimiser."""

    acting_networks = {**LearningPlayer.acting_networks, "pdqn": ("actor", "q_net")}

    def __init__(self, role: str, config: PEECConfig, device="cpu", seed: int = 0, lanes: int = 1,
                 learning: bool = True):
        if role != "pursuer":
            raise ValueError(f"P-DQN plays the pursuer only, not {role!r}")
        pdqn_seed, model_seed = learner_seeds(seed, 2)
        super().__init__(role, config, device, model_seed, lanes, learning)
        self.pdqn = RecurrentPDQN(self.obs_dim, self.agent, device, seed=pdqn_seed, lanes=lanes, learning=learning)
        self.replay = (SequenceReplay(lanes, self.obs_dim, self.agent.replay_size,
                                      action_dim=REPLAY_ACTION_DIM, device=device) if learning else None)
        self.pdqn_updates = 0
        self._last_u = None  # (B, 2) parameters of the last exploring act, for the replay

    @property
    def modules(self) -> dict:
        return {"pdqn": self.pdqn, **super().modules}

    @property
    def warming_up(self) -> bool:
        return self.transitions < self.agent.td3.warmup_steps

    @property
    def epsilon(self) -> float:
        """Linear from epsilon_start (transition 0) to epsilon_end (epsilon_decay_steps), then flat."""
        cfg = self.agent.pdqn
        progress = min(1.0, self.transitions / cfg.epsilon_decay_steps)
        return cfg.epsilon_start + progress * (cfg.epsilon_end - cfg.epsilon_start)

    def act(self, obs: np.ndarray, deterministic: bool):
        explore = self.explore and not deterministic
        warm = explore and self.warming_up
        steer, k, u = self.pdqn.act(obs, explore=explore, uniform=warm, epsilon=self.epsilon if explore else 0.0,
                                    guide=self.warmup_steering(obs) if warm else None)
        if explore:
            self._last_u = u
        return steer, k

    def observe(self, obs, steer, query, reward, next_obs, terminated, truncated, episode_starts, valid) -> None:
        k = np.asarray(query, np.int64)
        u = self._last_u.copy()
        u[np.arange(len(k)), k] = np.asarray(steer, np.float32)  # u_k is the executed steering
        self.replay.add(obs, np.column_stack([k.astype(np.float32), u]), reward, next_obs, terminated, truncated,
                        episode_starts, valid=valid)
        super().observe(obs, steer, query, reward, next_obs, terminated, truncated, episode_starts, valid)

    def learn(self, obs: np.ndarray, pool=None) -> list[tuple[str, dict]]:
        done = []
        td3 = self.agent.td3
        if self.transitions >= max(td3.warmup_steps, 1):
            due = (self.transitions - td3.warmup_steps) // td3.update_every - self.pdqn_updates
            for _ in range(max(0, due)):
                done.append(self.timed("pdqn", lambda: self.pdqn.update(self.pdqn.sample(self.replay))))
                self.pdqn_updates += 1
        return done + super().learn(obs)

    # -- checkpoints ------------------------------------------------------------------------------

    def state_dict(self, with_experience: bool = True) -> dict:
        """The modules' state and counters; with ``with_experience`` also the replay."""
        state = {**super().state_dict(), "pdqn_updates": self.pdqn_updates}
        if with_experience and self.replay is not None:
            state["replay"] = self.replay.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.pdqn_updates = int(state["pdqn_updates"])
        if "replay" in state and self.replay is not None:
            self.replay.load_state_dict(state["replay"])
