"""SHADOW's query decision (pursuer only): recurrent PPO with a Bernoulli action q (SPEC section 4).

PPO (Schulman et al. 2017) with the clipped surrogate (``ppo.clip``), GAE (``gamma``,
``ppo.gae_lambda``), a value loss, an entropy bonus and gradient-norm clipping. The policy
(logit of P(q = 1)) and the value each have their own memory core (``agent.memory``), so the
value loss, whose targets are of order ``reward_scale * 1000``, never pulls on the policy's
memory.

Recurrence, done the same way while acting and while learning: the acting memory of a lane
is zeroed by ``reset_hidden`` before the first step of each of its episodes, and the rollout
stores those ``episode_starts`` together with the memory state the rollout began from. The
update cuts the rollout into whole-episode sequences (:func:`split_into_sequences`), each
starting from that initial state or from zeros, and recomputes every step exactly as acting
did; minibatches are sets of whole sequences, padded, and padding is masked in every loss
and in the advantage normalisation.

``ppo.imitation = w > 0`` adds w * BCE(P(q = 1), q_ref) over the valid steps to the loss,
q_ref the reference query rule on the rollout's observations (kickstarting: a teacher's
distillation term beside PPO's own, Schmitt et al. 2018): a query policy that starts near
"never ask" rarely meets the states where asking pays, and the term points it at them.
``ppo.imitation_balance`` averages the BCE over the rule's "ask" steps and over its "wait"
steps separately, then the two means, so the rare "ask" targets weigh as much as the rest.

Terminated (capture, shot) and truncated (time limit) stay apart up to GAE: a terminated
step bootstraps nothing, a truncated step bootstraps the value of its final observation
(``bootstrap_values`` in the rollout, from :meth:`RecurrentPPO.value`), and neither lets the
advantage run on into the next episode.

Public API (B lanes, T = ``ppo.rollout_steps``):

| call | shapes |
|---|---|
| ``RecurrentPPO(obs_dim, config: AgentConfig, device="cpu", seed=0, lanes=1, reference=None, learning=True)`` | reference: obs (..., obs_dim) -> q_ref (...), the target of ``ppo.imitation``; learning=False: no optimiser |
| ``act(obs, deterministic=False) -> (q, logp, value)`` | obs (B, obs_dim) -> q (B,) int64, logp (B,), value (B,) float32 |
| ``value(obs) -> (B,)`` | V of obs from the current memory, which it leaves unchanged |
| ``reset_hidden(mask)`` | mask (B,) bool: lanes that start a new episode before the next ``act`` (all True with another B: a fresh memory of B lanes) |
| ``new_rollout(steps=None) -> RolloutBuffer`` | (T, B) buffers + the current memory as initial state |
| ``update(rollout, last_value, pool=None) -> dict`` | last_value (B,) = ``value(next obs)`` after the rollout; pool: threads for the policy's and the value net's halves at once (the same numbers); loss, policy_loss, value_loss, entropy, approx_kl, clip_fraction, sequences, steps |
| ``state_dict()`` / ``load_state_dict(state)`` | weights, optimiser, counters, rng, acting memory |
| ``acting_state()`` / ``restore_acting_state(state)`` | the acting memory and rng, set aside and put back |

Loop, per step: ``reset_hidden(starts)``; ``q, logp, v = act(obs)``; step the game;
``boot = value(next_obs)`` where truncated; ``rollout.add(obs, q, logp, v, reward,
terminated, truncated, starts, bootstrap_value=boot)``; when ``rollout.full``:
``update(rollout, value(next_obs))`` and ``new_rollout()``. Values are in units of
``reward_scale`` x reward.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from peecctl.core.foundation.config import AgentConfig
from peecctl.core.foundation.threads import side_by_side
from peecctl.core.learning.agents.networks import (
    Hidden,
    SequenceNet,
    adam,
    autocast,
    build_seeded,
    learner_seeds,
    reset_lanes,
    reset_memory,
    select_lanes,
    start_near_probability,
    step_on_lanes,
)
from peecctl.core.learning.agents.replay import EpisodeSequences, split_into_sequences


def bernoulli_log_prob(logits: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """log P(q) of a Bernoulli with P(q = 1) = sigmoid(logits)."""
    return q * F.logsigmoid(logits) + (1.0 - q) * F.logsigmoid(-logits)


def query_decision(logits: torch.Tensor, uniforms: np.ndarray | None = None) -> np.ndarray:
    """The evaluation's query (B,) int64 from Bernoulli logits (B,): greedy q = [P(q = 1) > 1/2]
    without ``uniforms`` (SPEC's deterministic policies), sampled q = [u < P(q = 1)] with them
    (``evaluation.query = sampled``: the policy as it acted in training)."""
    if uniforms is None:
        return (logits > 0).cpu().numpy().astype(np.int64)
    p = torch.sigmoid(logits.float()).cpu().numpy()
    return (np.asarray(uniforms) < p).astype(np.int64)


def bernoulli_entropy(logits: torch.Tensor) -> torch.Tensor:
    p = torch.sigmoid(logits)
    return -(p * F.logsigmoid(logits) + (1.0 - p) * F.logsigmoid(-logits))


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``x`` over the steps where ``mask`` is True."""
    mask = mask.to(x.dtype)
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


def clipped_policy_loss(logp: torch.Tensor, old_logp: torch.Tensor, advantages: torch.Tensor,
                        mask: torch.Tensor, clip: float) -> torch.Tensor:
    """PPO's clipped surrogate, to minimise: mean over mask of -min(r A, clip(r, 1-eps, 1+eps) A)."""
    ratio = torch.exp(logp - old_logp)
    surrogate = torch.min(ratio * advantages, ratio.clamp(1.0 - clip, 1.0 + clip) * advantages)
    return -masked_mean(surrogate, mask)


def compute_gae(rewards, values, terminated, truncated, bootstrap_values, valid, last_value,
                gamma: float, gae_lambda: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over a (T, B) rollout -> (advantages, returns), (T, B).

    ``rewards`` already scaled; ``values`` V(s_t); ``bootstrap_values`` V(final observation)
    at truncated steps; ``valid`` False on padding (advantage 0 there); ``last_value`` (B,) V
    of the observation after the rollout's last step, the bootstrap of a lane's last valid
    step when that step did not end its episode.
    """
    steps = rewards.shape[0]
    advantages = np.zeros(rewards.shape, np.float64)
    next_advantage = np.zeros(rewards.shape[1], np.float64)
    for t in reversed(range(steps)):
        if t + 1 < steps:
            next_value = np.where(valid[t + 1], values[t + 1], last_value)
        else:
            next_value = last_value
        # Truncation bootstraps from the final observation of the episode; termination from nothing.
        next_value = np.where(truncated[t], bootstrap_values[t], next_value)
        next_value = np.where(terminated[t], 0.0, next_value)
        delta = rewards[t] + gamma * next_value - values[t]
        episode_goes_on = ~(terminated[t] | truncated[t])
        advantages[t] = np.where(valid[t], delta + gamma * gae_lambda * episode_goes_on * next_advantage, 0.0)
        next_advantage = advantages[t]
    returns = np.where(valid, advantages + values, 0.0)
    return advantages.astype(np.float32), returns.astype(np.float32)


@dataclass
class RolloutBuffer:
    """One rollout of T steps of B lanes, and the memory state (policy, value) it began from."""

    obs: np.ndarray               # (T, B, obs_dim)
    actions: np.ndarray           # (T, B) q in {0, 1}
    logp: np.ndarray              # (T, B) log-probability of the sampled q under the acting policy
    values: np.ndarray            # (T, B) V(s_t) while acting
    rewards: np.ndarray           # (T, B) unscaled
    terminated: np.ndarray        # (T, B) bool: capture or shot after the step
    truncated: np.ndarray         # (T, B) bool: time limit after the step
    bootstrap_values: np.ndarray  # (T, B) V(final observation) where truncated
    episode_starts: np.ndarray    # (T, B) bool: the lane's memory was reset before this step
    valid: np.ndarray             # (T, B) bool: False for padding (lanes with no running episode)
    initial_hidden: tuple[Hidden, Hidden]  # (policy, value) memory before step 0, each (1, B, hidden) x 2
    step: int = 0

    @classmethod
    def empty(cls, steps: int, lanes: int, obs_dim: int, initial_hidden) -> RolloutBuffer:
        z = np.zeros
        return cls(
            obs=z((steps, lanes, obs_dim), np.float32), actions=z((steps, lanes), np.float32),
            logp=z((steps, lanes), np.float32), values=z((steps, lanes), np.float32),
            rewards=z((steps, lanes), np.float32), terminated=z((steps, lanes), bool),
            truncated=z((steps, lanes), bool), bootstrap_values=z((steps, lanes), np.float32),
            episode_starts=z((steps, lanes), bool), valid=z((steps, lanes), bool),
            initial_hidden=initial_hidden,
        )

    @property
    def full(self) -> bool:
        return self.step >= self.obs.shape[0]

    def add(self, obs, action, logp, value, reward, terminated, truncated, episode_start,
            valid=None, bootstrap_value=None) -> None:
        """Store one step of every lane; ``bootstrap_value`` (B,) is read where ``truncated``."""
        t = self.step
        if t >= self.obs.shape[0]:
            raise ValueError("the rollout is full; update and start a new one")
        self.obs[t] = obs
        self.actions[t] = action
        self.logp[t] = logp
        self.values[t] = value
        self.rewards[t] = reward
        self.terminated[t] = terminated
        self.truncated[t] = truncated
        self.episode_starts[t] = episode_start
        self.valid[t] = True if valid is None else valid
        self.bootstrap_values[t] = 0.0 if bootstrap_value is None else bootstrap_value
        self.step += 1

    def filled(self) -> RolloutBuffer:
        """The first ``step`` steps (the whole buffer when full)."""
        t = self.step
        return RolloutBuffer(
            self.obs[:t], self.actions[:t], self.logp[:t], self.values[:t], self.rewards[:t],
            self.terminated[:t], self.truncated[:t], self.bootstrap_values[:t],
            self.episode_starts[:t], self.valid[:t], self.initial_hidden, t,
        )


class RecurrentPPO:
    """Recurrent PPO for the pursuer's Bernoulli query q.

    Parameters: ``obs_dim`` (18); ``config`` the pursuer's :class:`AgentConfig` (hidden_dim,
    lr, gamma, reward_scale, amp, memory and the ``ppo`` section); ``device``; ``seed`` fixes
    the weights, the sampled queries and the minibatch order; ``lanes`` parallel episodes.
    """

    def __init__(self, obs_dim: int, config: AgentConfig, device="cpu", seed: int = 0, lanes: int = 1,
                 reference=None, learning: bool = True):
        self.obs_dim, self.config, self.cfg = obs_dim, config, config.ppo
        self.reference = reference  # obs -> q_ref: the target of ppo.imitation (None: no imitation)
        self.device = torch.device(device)
        init_seed, rng_seed = learner_seeds(seed, 2)
        hidden, memory = config.hidden_dim, config.memory
        activation = self.cfg.activation
        policy, value_net = build_seeded(init_seed, lambda: (SequenceNet(obs_dim, hidden, 1, memory, activation),
                                                             SequenceNet(obs_dim, hidden, 1, memory, activation)))
        start_near_probability(policy.head[-1], self.cfg.initial_query_probability)
        self.policy = policy.to(self.device)
        self.value_net = value_net.to(self.device)
        params = [*self.policy.parameters(), *self.value_net.parameters()]
        self.optimizer = adam(params, lr=config.ppo.lr) if learning else None
        self.rng = np.random.default_rng(rng_seed)  # sampled queries and minibatch order
        self.updates = 0
        self.hidden = self._zero_hidden(lanes)  # (policy, value) acting memory

    def _zero_hidden(self, lanes: int) -> tuple[Hidden, Hidden]:
        return self.policy.initial_state(lanes, self.device), self.value_net.initial_state(lanes, self.device)

    # -- acting ------------------------------------------------------------------------------

    def reset_hidden(self, mask) -> None:
        """Zero the acting memory of the lanes in ``mask`` (B,) bool: they start a new episode."""
        policy, value = self.hidden
        self.hidden = (
            reset_memory(policy, mask, lambda b: self.policy.initial_state(b, self.device), self.device),
            reset_memory(value, mask, lambda b: self.value_net.initial_state(b, self.device), self.device),
        )

    def acting_state(self) -> dict:
        """A copy of what acting changes (memory, rng), for :meth:`restore_acting_state`."""
        return {"hidden": tuple(tuple(h.clone() for h in net_hidden) for net_hidden in self.hidden),
                "rng": copy.deepcopy(self.rng.bit_generator.state)}

    def restore_acting_state(self, state: dict) -> None:
        """Put back an :meth:`acting_state` (e.g. after validation episodes on a memory of their own)."""
        self.hidden = tuple(tuple(h.clone() for h in net_hidden) for net_hidden in state["hidden"])
        self.rng.bit_generator.state = state["rng"]

    @torch.no_grad()
    def act(self, obs, deterministic: bool = False, lanes=None):
        """q (B,) int64, its log-probability (B,) and V(obs) (B,) for observations (B, obs_dim).

        ``lanes`` (a ``LaneSubset``): the networks run on those lanes only (:func:`step_on_lanes`); the
        others get placeholders (logit 0, value 0) and the sampling uniforms are drawn for every lane."""
        x = torch.as_tensor(np.asarray(obs, np.float32), device=self.device)[None]
        logits, policy_hidden = step_on_lanes(self.policy, x, self.hidden[0], lanes)
        value, value_hidden = step_on_lanes(self.value_net, x, self.hidden[1], lanes)
        self.hidden = (policy_hidden, value_hidden)
        logits = logits[0, :, 0]
        if deterministic:
            q = (logits > 0).to(torch.float32)
        else:
            p = torch.sigmoid(logits.float()).cpu().numpy()
            q = torch.as_tensor(self.rng.random(p.shape) < p, dtype=torch.float32, device=self.device)
        logp = bernoulli_log_prob(logits, q)
        return q.cpu().numpy().astype(np.int64), logp.float().cpu().numpy(), value[0, :, 0].float().cpu().numpy()

    @torch.no_grad()
    def decide(self, obs, uniforms: np.ndarray | None = None, lanes=None) -> np.ndarray:
        """The query (B,) int64 from the policy alone, for evaluation (:func:`query_decision`):
        the value net is not run and its memory does not advance. ``lanes``: as in :meth:`act`."""
        x = torch.as_tensor(np.asarray(obs, np.float32), device=self.device)[None]
        logits, policy_hidden = step_on_lanes(self.policy, x, self.hidden[0], lanes)
        self.hidden = (policy_hidden, self.hidden[1])
        return query_decision(logits[0, :, 0], uniforms)

    @torch.no_grad()
    def value(self, obs) -> np.ndarray:
        """V(obs) (B,) one step on from the current memory, which stays as it was."""
        x = torch.as_tensor(np.asarray(obs, np.float32), device=self.device)[None]
        return self.value_net(x, self.hidden[1])[0][0, :, 0].float().cpu().numpy()

    def new_rollout(self, steps: int | None = None) -> RolloutBuffer:
        """An empty rollout of ``steps`` (default ``ppo.rollout_steps``) that starts from the current memory."""
        lanes = self.hidden[0][0].shape[1]
        initial = tuple(tuple(h.clone() for h in net_hidden) for net_hidden in self.hidden)
        return RolloutBuffer.empty(steps or self.cfg.rollout_steps, lanes, self.obs_dim, initial)

    # -- learning ----------------------------------------------------------------------------

    def _initial_state(self, hidden: Hidden, seqs: EpisodeSequences) -> Hidden:
        """Each sequence's start state: the rollout's initial memory of its lane, or zeros at an episode start."""
        lanes = torch.as_tensor(seqs.lanes, device=self.device)
        h = select_lanes(hidden, lanes)
        return reset_lanes(h, torch.as_tensor(~seqs.continues, device=self.device))

    def evaluate(self, rollout: RolloutBuffer, seqs: EpisodeSequences):
        """Logits and values (L, N) of the sequences ``seqs`` of ``rollout``, recomputed by the current networks."""
        obs = torch.as_tensor(seqs.take(rollout.obs), device=self.device)  # (L, N, obs_dim)
        policy_h0 = self._initial_state(rollout.initial_hidden[0], seqs)
        value_h0 = self._initial_state(rollout.initial_hidden[1], seqs)
        with autocast(self.device, self.config.amp):
            logits = self.policy(obs, policy_h0)[0][..., 0].float()
            values = self.value_net(obs, value_h0)[0][..., 0].float()
        return logits, values

    def advantages(self, rollout: RolloutBuffer, last_value) -> tuple[np.ndarray, np.ndarray]:
        """GAE advantages and returns (T, B) of a rollout, rewards scaled by ``reward_scale``."""
        return compute_gae(
            rollout.rewards * self.config.reward_scale, rollout.values, rollout.terminated, rollout.truncated,
            rollout.bootstrap_values, rollout.valid, np.asarray(last_value, np.float32),
            self.config.gamma, self.cfg.gae_lambda,
        )

    def _inputs(self, rollout: RolloutBuffer, seqs: EpisodeSequences):
        """The sequences' observations (L, N, obs_dim), their mask (L, N) (valid, not padding) and
        a function taking a (T, B) array of the rollout to (L, N)."""
        def t(array: np.ndarray) -> torch.Tensor:  # (T, B) -> (L, N)
            return torch.as_tensor(seqs.take(array), device=self.device)

        mask = t(rollout.valid) & torch.as_tensor(seqs.mask, device=self.device)
        return t(rollout.obs), mask, t

    def policy_losses(self, rollout: RolloutBuffer, seqs: EpisodeSequences, advantages: np.ndarray,
                      inputs=None) -> dict[str, torch.Tensor]:
        """The policy's half of the losses of ``seqs``: the clipped surrogate, the entropy, the
        imitation term (when on), approx_kl and clip_fraction, ``entropy_bonus`` (entropy_coef x
        entropy) and ``objective``, what the policy's gradients come from (surrogate - entropy
        bonus + imitation)."""
        obs, mask, t = inputs or self._inputs(rollout, seqs)
        with autocast(self.device, self.config.amp):
            logits = self.policy(obs, self._initial_state(rollout.initial_hidden[0], seqs))[0][..., 0].float()
        actions, old_logp = t(rollout.actions), t(rollout.logp)
        logp = bernoulli_log_prob(logits, actions)
        policy_loss = clipped_policy_loss(logp, old_logp, t(advantages), mask, self.cfg.clip)
        entropy = masked_mean(bernoulli_entropy(logits), mask)
        bonus = self.cfg.entropy_coef * entropy
        objective, imitation = self.with_imitation(policy_loss - bonus, logits, rollout, seqs, mask)
        with torch.no_grad():
            log_ratio = logp - old_logp
            approx_kl = masked_mean(torch.exp(log_ratio) - 1.0 - log_ratio, mask)
            clip_fraction = masked_mean(((torch.exp(log_ratio) - 1.0).abs() > self.cfg.clip).float(), mask)
        return {"objective": objective, "entropy_bonus": bonus, "policy_loss": policy_loss, "entropy": entropy,
                "approx_kl": approx_kl, "clip_fraction": clip_fraction, **imitation}

    def value_losses(self, rollout: RolloutBuffer, seqs: EpisodeSequences, returns: np.ndarray,
                     inputs=None) -> dict[str, torch.Tensor]:
        """The value net's half: ``value_loss`` and ``objective`` = value_coef x value_loss."""
        obs, mask, t = inputs or self._inputs(rollout, seqs)
        with autocast(self.device, self.config.amp):
            values = self.value_net(obs, self._initial_state(rollout.initial_hidden[1], seqs))[0][..., 0].float()
        value_loss = 0.5 * masked_mean((values - t(returns)) ** 2, mask)
        return {"objective": self.cfg.value_coef * value_loss, "value_loss": value_loss}

    def merged(self, policy: dict, value: dict) -> dict[str, torch.Tensor]:
        """The two halves' statistics, and ``loss`` = policy_loss + value_coef x value_loss -
        entropy bonus (+ imitation x BCE), the sum the update descends."""
        loss = policy["policy_loss"] + value["objective"] - policy["entropy_bonus"]
        if "imitation" in policy:
            loss = loss + self.cfg.imitation * policy["imitation"]
        stats = {k: v for k, v in {**policy, **value}.items() if k not in ("objective", "entropy_bonus")}
        return {"loss": loss, **stats}

    def losses(self, rollout: RolloutBuffer, seqs: EpisodeSequences, advantages: np.ndarray,
               returns: np.ndarray) -> dict[str, torch.Tensor]:
        """The PPO losses of the sequences ``seqs`` (normalised ``advantages`` and ``returns`` are (T, B))."""
        inputs = self._inputs(rollout, seqs)
        return self.merged(self.policy_losses(rollout, seqs, advantages, inputs),
                           self.value_losses(rollout, seqs, returns, inputs))

    def minibatch(self, rollout: RolloutBuffer, seqs: EpisodeSequences, advantages: np.ndarray,
                  returns: np.ndarray, kl_limit: float, pool=None) -> dict[str, torch.Tensor]:
        """The losses of one minibatch, and every network's clipped gradients unless approx_kl
        exceeds ``kl_limit``. The policy and the value net share no parameter, so with a ``pool``
        their halves (forward, backward, clip) run at once (:func:`threads.side_by_side`), each op
        in one thread: the numbers of one after the other, and of one backward through the sum."""
        inputs = self._inputs(rollout, seqs)

        def half(losses, network, stop=lambda result: False):
            def run():
                result = losses()
                if not stop(result):
                    result["objective"].backward()
                    torch.nn.utils.clip_grad_norm_(network.parameters(), self.cfg.max_grad_norm)
                return result
            return run

        policy, value = side_by_side(
            pool,
            half(lambda: self.policy_losses(rollout, seqs, advantages, inputs), self.policy,
                 stop=lambda result: float(result["approx_kl"]) > kl_limit),
            half(lambda: self.value_losses(rollout, seqs, returns, inputs), self.value_net))
        return self.merged(policy, value)

    def with_imitation(self, loss: torch.Tensor, logits: torch.Tensor, rollout, seqs: EpisodeSequences,
                       mask: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``loss`` + ``ppo.imitation`` x the mean BCE over ``mask`` between P(q = 1) = sigmoid(logits)
        (L, N) and the reference rule's q_ref on the sequences' observations, and ``{"imitation": BCE}``;
        ``loss`` unchanged and ``{}`` without imitation (weight 0 or no reference)."""
        if self.cfg.imitation <= 0 or self.reference is None:
            return loss, {}
        target = torch.as_tensor(self.reference(seqs.take(rollout.obs)), device=self.device)
        each = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
        bce = masked_mean(each, mask)
        if self.cfg.imitation_balance:  # the 'ask' and 'wait' targets weigh the same, where both occur
            ask, wait = mask & (target > 0.5), mask & (target <= 0.5)
            if ask.any() and wait.any():
                bce = 0.5 * (masked_mean(each, ask) + masked_mean(each, wait))
        return loss + self.cfg.imitation * bce, {"imitation": bce}

    def normalised_advantages(self, rollout: RolloutBuffer, last_value) -> tuple[np.ndarray, np.ndarray]:
        """GAE, then advantages normalised to mean 0, std 1 over the valid steps only."""
        advantages, returns = self.advantages(rollout, last_value)
        valid_adv = advantages[rollout.valid]
        if valid_adv.size > 1:
            advantages = np.where(rollout.valid, (advantages - valid_adv.mean()) / (valid_adv.std() + 1e-8), 0.0)
        return advantages.astype(np.float32), returns

    def update(self, rollout: RolloutBuffer, last_value, pool=None) -> dict:
        """``ppo.epochs`` passes of ``ppo.minibatches`` minibatches of whole sequences over the rollout,
        ended early at the first minibatch whose approx_kl exceeds 1.5 x ``ppo.target_kl`` (when > 0),
        which is not applied; ``steps`` says how many optimiser steps were taken. With a ``pool``
        the policy's and the value net's halves of each minibatch run at once (:meth:`minibatch`)."""
        rollout = rollout.filled()
        advantages, returns = self.normalised_advantages(rollout, last_value)
        seqs = split_into_sequences(rollout.episode_starts, rollout.valid)
        if seqs.count == 0:
            return {}
        totals: dict[str, float] = {}
        count = steps = 0
        kl_limit = 1.5 * self.cfg.target_kl if self.cfg.target_kl > 0 else math.inf
        # every epoch's minibatches in turn (each epoch's order drawn when it begins)
        minibatches = (mb for _ in range(self.cfg.epochs) for mb in seqs.minibatches(self.cfg.minibatches, self.rng))
        for mb_seqs in minibatches:
            self.optimizer.zero_grad(set_to_none=True)
            mb_losses = self.minibatch(rollout, mb_seqs, advantages, returns, kl_limit, pool)
            for key, value in mb_losses.items():
                totals[key] = totals.get(key, 0.0) + float(value.detach())
            count += 1
            if float(mb_losses["approx_kl"]) > kl_limit:
                break  # the KL limit was passed: the update ends here, this minibatch not applied
            self.optimizer.step()
            steps += 1
        self.updates += 1
        stats = {key: value / count for key, value in totals.items()}
        stats["sequences"] = seqs.count
        stats["steps"] = steps
        return stats

    # -- checkpoints -------------------------------------------------------------------------

    def state_dict(self) -> dict:
        return {
            "policy": self.policy.state_dict(),
            "value_net": self.value_net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
            "rng": self.rng.bit_generator.state,
            "hidden": tuple(tuple(h.clone() for h in net_hidden) for net_hidden in self.hidden),
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["policy"])
        self.value_net.load_state_dict(state["value_net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])
        self.rng.bit_generator.state = state["rng"]
        self.hidden = tuple(tuple(h.to(self.device).clone() for h in net_hidden) for net_hidden in state["hidden"])
