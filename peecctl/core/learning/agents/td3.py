"""SHADOW's navigation learner: TD3 with an LSTM memory in the actor and both critics (SPEC section 4).

TD3 (Fujimoto et al. 2018): twin critics and the smaller of their targets, target policy
smoothing (noise ``policy_noise`` clipped at ``noise_clip``), the actor and the target
networks updated every ``policy_delay``-th critic update with Polyak rate ``tau``, Gaussian
exploration noise ``exploration_noise``; the action a in [-1, 1] is the steering u / U.
Each of actor, critic 1 and critic 2 (and their targets) has its own memory core
(``agent.memory``: LSTM, or the feed-forward ablation). Recurrent replay: see
:mod:`peecctl.core.learning.agents.replay`.

Public API (B lanes = parallel episodes, W = burn_in + sequence_length):

| call | shapes |
|---|---|
| ``RecurrentTD3(obs_dim, config: AgentConfig, device="cpu", seed=0, lanes=1, reference=None, learning=True)`` | reference: obs (N, obs_dim) -> steering (N,), the target of ``td3.imitation``; learning=False: no optimisers (acting only) |
| ``act(obs, explore=True, uniform=False, guide=None, lanes=None) -> np.ndarray`` | obs (B, obs_dim) -> action (B,) in [-1, 1]; ``lanes``: computed on those only |
| ``reset_hidden(mask)`` | mask (B,) bool: lanes that start a new episode before the next ``act`` (all True with another B: a fresh memory of B lanes) |
| ``sample(replay) -> SequenceBatch`` | batch_size sequences of W steps, with this learner's rng |
| ``update(batch) -> dict`` | critic_loss, target_mean; actor_loss on every policy_delay-th call |
| ``compute_targets(batch) -> y``, ``critic_loss(batch, y)`` | y (W, batch); a scalar tensor |
| ``state_dict()`` / ``load_state_dict(state)`` | networks, optimisers, counters, rngs, acting memory |
| ``acting_state()`` / ``restore_acting_state(state)`` | the acting memory and rng, set aside and put back |

``act`` keeps the acting memory (B lanes) between calls; it runs with fp32 and no grad.
``uniform=True`` (the warm-up) returns U(-1, 1) actions, or ``guide`` plus noise, while the memory
still advances.
"""

from __future__ import annotations

import copy

import numpy as np
import torch

from peecctl.core.foundation.config import AgentConfig
from peecctl.core.learning.agents.networks import (
    QNet,
    SequenceNet,
    adam,
    autocast,
    build_seeded,
    learner_seeds,
    reset_memory,
    step_on_lanes,
)
from peecctl.core.learning.agents.replay import SequenceBatch, SequenceReplay

ACTION_DIM = 1


#: |pre-tanh action| beyond which the actor loss pushes back (tanh(2.5) = 0.987).
SATURATION_MARGIN = 2.5


def saturation_penalty(pre_action: torch.Tensor) -> torch.Tensor:
    """max(0, |pre| - SATURATION_MARGIN)^2 elementwise: zero inside the useful range of tanh."""
    return torch.relu(pre_action.abs() - SATURATION_MARGIN) ** 2


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    mask = mask.to(x.dtype)
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


class RecurrentTD3:
    """Recurrent TD3 for one player's steering.

    Parameters: ``obs_dim`` width of the Mediator's internal state (18); ``config`` the
    player's :class:`AgentConfig` (hidden_dim, lr, gamma, batch_size, reward_scale, amp,
    memory and the ``td3`` section); ``device`` torch device; ``seed`` fixes the initial
    weights, the exploration and smoothing noise and the replay sampling; ``lanes`` the
    number of parallel episodes ``act`` is called with (the acting memory is resized if a
    call brings another batch size after a reset of every lane).
    """

    def __init__(self, obs_dim: int, config: AgentConfig, device="cpu", seed: int = 0, lanes: int = 1,
                 action_dim: int = ACTION_DIM, reference=None, learning: bool = True):
        # obs (N, obs_dim) -> steering (N,): the imitation target of td3.imitation; without one (HyAR's latent
        # TD3) the actor loss is the paper's
        self.reference = reference
        self.obs_dim, self.action_dim, self.config, self.cfg = obs_dim, action_dim, config, config.td3
        self.device = torch.device(device)
        init_seed, noise_seed, rng_seed = learner_seeds(seed, 3)
        hidden, memory = config.hidden_dim, config.memory

        def build():
            actor = SequenceNet(obs_dim, hidden, action_dim, memory)
            critics = (QNet(obs_dim, action_dim, hidden, memory), QNet(obs_dim, action_dim, hidden, memory))
            return actor, critics

        actor, (critic1, critic2) = build_seeded(init_seed, build)
        self.actor = actor.to(self.device)
        self.critic1 = critic1.to(self.device)
        self.critic2 = critic2.to(self.device)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic1_target = copy.deepcopy(self.critic1).requires_grad_(False)
        self.critic2_target = copy.deepcopy(self.critic2).requires_grad_(False)
        # a player that only acts builds no optimiser: the first one a process builds costs seconds (torch imports _dynamo)
        self.actor_optimizer = adam(self.actor.parameters(), lr=config.lr) if learning else None
        self.critic_optimizer = adam(
            [*self.critic1.parameters(), *self.critic2.parameters()], lr=config.lr
        ) if learning else None
        self.noise_generator = torch.Generator(device=self.device).manual_seed(noise_seed)
        self.rng = np.random.default_rng(rng_seed)  # exploration noise and replay sampling
        self.updates = 0  # critic updates so far; the actor learns on every policy_delay-th
        self.hidden = self.actor.initial_state(lanes, self.device)  # acting memory (1, B, hidden) x 2

    # -- acting ------------------------------------------------------------------------------

    def reset_hidden(self, mask) -> None:
        """Zero the acting memory of the lanes in ``mask`` (B,) bool: they start a new episode."""
        self.hidden = reset_memory(self.hidden, mask, lambda b: self.actor.initial_state(b, self.device), self.device)

    def acting_state(self) -> dict:
        """A copy of what acting changes (memory, rng), for :meth:`restore_acting_state`."""
        return {"hidden": tuple(h.clone() for h in self.hidden), "rng": copy.deepcopy(self.rng.bit_generator.state)}

    def restore_acting_state(self, state: dict) -> None:
        """Put back an :meth:`acting_state` (e.g. after validation episodes on a memory of their own)."""
        self.hidden = tuple(h.clone() for h in state["hidden"])
        self.rng.bit_generator.state = state["rng"]

    @torch.no_grad()
    def act(self, obs, explore: bool = True, uniform: bool = False, guide=None, lanes=None) -> np.ndarray:
        """Steering a (B,) in [-1, 1] for the observations (B, obs_dim) of B running episodes.

        ``uniform`` (the warm-up): U(-1, 1), or with ``guide`` (B,) the guide plus Gaussian
        ``td3.warmup_noise`` (a reference warm-up, ``td3.warmup = reference``). ``lanes``
        (a :class:`LaneSubset`): the actor runs on those lanes only (:func:`step_on_lanes`); the others get
        placeholder actions and the noise is drawn for every lane as without ``lanes``."""
        obs = torch.as_tensor(np.asarray(obs, np.float32), device=self.device)
        out, self.hidden = step_on_lanes(self.actor, obs[None], self.hidden, lanes)
        action = torch.tanh(out[0, :, 0].float()).cpu().numpy()
        if uniform and guide is not None:
            noise = self.rng.normal(0.0, self.cfg.warmup_noise, size=action.shape)
            return np.clip(np.asarray(guide, np.float64) + noise, -1.0, 1.0).astype(np.float32)
        if uniform:
            return self.rng.uniform(-1.0, 1.0, size=action.shape).astype(np.float32)
        if explore and self.cfg.exploration_noise > 0:
            action = action + self.rng.normal(0.0, self.cfg.exploration_noise, size=action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    # -- learning ----------------------------------------------------------------------------

    def sample(self, replay: SequenceReplay) -> SequenceBatch:
        """A batch of ``batch_size`` sequences from ``replay`` (no burn-in without memory)."""
        burn_in = self.cfg.burn_in if self.config.memory == "lstm" else 0
        return replay.sample(self.config.batch_size, self.cfg.sequence_length, burn_in, self.rng)

    @torch.no_grad()
    def compute_targets(self, batch: SequenceBatch) -> torch.Tensor:
        """TD3 targets y (W, batch) = scale * r + gamma * (1 - terminated) * min_i Q_i'(next history, a')."""
        # The next-step history of step k is obs_0..obs_k, next_obs_k; inside an episode
        # next_obs_{k-1} == obs_k, so one pass over [obs_0, next_obs_0, ..., next_obs_{W-1}]
        # gives it for every k at position k + 1.
        next_history = torch.cat([batch.obs[:1], batch.next_obs])  # (W + 1, batch, obs_dim)
        with autocast(self.device, self.config.amp):
            next_action = torch.tanh(self.actor_target(next_history)[0][1:].float())  # (W, batch, 1)
            noise = torch.randn(next_action.shape, generator=self.noise_generator, device=self.device)
            noise = (noise * self.cfg.policy_noise).clamp(-self.cfg.noise_clip, self.cfg.noise_clip)
            next_action = (next_action + noise).clamp(-1.0, 1.0)  # target policy smoothing
            f1 = self.critic1_target.features(next_history)[0][1:]
            f2 = self.critic2_target.features(next_history)[0][1:]
            next_q = torch.min(self.critic1_target.q(f1, next_action), self.critic2_target.q(f2, next_action)).float()
        # Bootstrap on the time limit (truncated), not on capture or shot (terminated).
        bootstrap = (~batch.terminated).float()
        return self.config.reward_scale * batch.rewards + self.config.gamma * bootstrap * next_q

    def critic_loss(self, batch: SequenceBatch, targets: torch.Tensor) -> torch.Tensor:
        """Mean over trained steps of (Q1 - y)^2 + (Q2 - y)^2."""
        with autocast(self.device, self.config.amp):
            q1 = self.critic1(batch.obs, batch.actions)[0].float()  # (W, batch)
            q2 = self.critic2(batch.obs, batch.actions)[0].float()
        return _masked_mean((q1 - targets) ** 2 + (q2 - targets) ** 2, batch.mask)

    def update(self, batch: SequenceBatch) -> dict:
        """One critic update; every ``policy_delay``-th call also the actor and the soft target update."""
        self.updates += 1
        targets = self.compute_targets(batch)
        loss = self.critic_loss(batch, targets)
        self.critic_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_optimizer.step()
        stats = {"critic_loss": float(loss.detach()), "target_mean": float(_masked_mean(targets, batch.mask))}

        if self.updates % self.cfg.policy_delay == 0:
            with autocast(self.device, self.config.amp):
                pre_action = self.actor(batch.obs)[0].float()  # (W, batch, 1), before tanh
                action = torch.tanh(pre_action)
                with torch.no_grad():
                    features = self.critic1.features(batch.obs)[0]  # the memory ignores the action
                q = self.critic1.q(features, action).float()
            # -Q, plus a wall against tanh saturation: a saturated tanh passes no gradient, and an
            # actor whose pre-tanh output reaches |pre| >> 1 would never move again
            saturation = _masked_mean(saturation_penalty(pre_action).mean(-1), batch.mask)
            value = -_masked_mean(q, batch.mask)
            if self.cfg.imitation > 0 and self.reference is not None:  # TD3+BC: -Q / mean|Q| + imitation * BC
                imitation = _masked_mean(((action - self.reference_actions(batch.obs)) ** 2).mean(-1), batch.mask)
                value = value / (_masked_mean(q.abs(), batch.mask).detach() + 1e-6) + self.cfg.imitation * imitation
                stats["actor_imitation"] = float(imitation.detach())
            actor_loss = value + self.cfg.preactivation_penalty * saturation
            self.actor_optimizer.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_optimizer.step()
            self.critic_optimizer.zero_grad(set_to_none=True)  # the actor loss reached the critic head
            self._soft_update()
            stats["actor_loss"] = float(actor_loss.detach())
            stats["actor_saturation"] = float(saturation.detach())
            stats["actor_abs_preactivation"] = float(_masked_mean(pre_action.detach().abs().mean(-1), batch.mask))
        return stats

    @torch.no_grad()
    def reference_actions(self, obs: torch.Tensor) -> torch.Tensor:
        """The reference steering (W, batch, 1) on replayed observations (W, batch, obs_dim)."""
        flat = obs.reshape(-1, obs.shape[-1]).float().cpu().numpy()
        steering = np.asarray(self.reference(flat), np.float32).reshape(*obs.shape[:-1], 1)
        return torch.as_tensor(steering, device=obs.device)

    def _soft_update(self) -> None:
        for online, target in ((self.actor, self.actor_target), (self.critic1, self.critic1_target),
                               (self.critic2, self.critic2_target)):
            for p, p_target in zip(online.parameters(), target.parameters(), strict=True):
                p_target.lerp_(p, self.cfg.tau)

    # -- checkpoints -------------------------------------------------------------------------

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic1": self.critic1.state_dict(),
            "critic2": self.critic2.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic1_target": self.critic1_target.state_dict(),
            "critic2_target": self.critic2_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "updates": self.updates,
            "noise_generator": self.noise_generator.get_state(),
            "rng": self.rng.bit_generator.state,
            "hidden": tuple(h.clone() for h in self.hidden),
        }

    def load_state_dict(self, state: dict) -> None:
        for name in ("actor", "critic1", "critic2", "actor_target", "critic1_target", "critic2_target",
                     "actor_optimizer", "critic_optimizer"):
            getattr(self, name).load_state_dict(state[name])
        self.updates = int(state["updates"])
        self.noise_generator.set_state(state["noise_generator"])
        self.rng.bit_generator.state = state["rng"]
        self.hidden = tuple(h.to(self.device).clone() for h in state["hidden"])
