"""MultiHead PPO baseline pursuer (SPEC section 5 item 4; the paper's [flet2019merl], Flet-Berliac
and Preux 2019): one recurrent PPO actor with a Bernoulli query head and a tanh-squashed
Gaussian steering head, and one critic, learning communication and movement jointly. The
choices the paper leaves open are in docs/baseline-mhppo.md.

The actor is one memory core (``agent.memory``), a shared ``Linear + ReLU`` layer and two
heads: ``query_head`` gives the logit of P(q = 1), ``steer_head`` the mean m of a Gaussian
over a pre-squash steering x with a state-independent learned log-std (initialised at
``mhppo.log_std_init``); the steering is u = tanh(x) in [-1, 1]. The critic V(history) has
its own memory core, as RecurrentPPO's value does. The policy factorises given the history,
pi(q, u) = pi(q) pi(u), so log pi(q, u) = log p(q) + log p(u) with

    log p(u) = log N(x; m, sigma) - log(1 - tanh(x)^2)   (the tanh Jacobian),

computed from the stored pre-squash sample x (never from atanh(u), which is unbounded at
|u| = 1): ``squashed_gaussian_log_prob``. The Jacobian term depends on x only, so it cancels
in PPO's ratio; it is kept so the stored numbers are true log-densities of u.

Everything else is :class:`peecctl.core.learning.agents.ppo.RecurrentPPO`'s (this learner is a
subclass): the rollout of whole-episode sequences with the memory state it began from, GAE
with terminated / truncated kept apart (a truncated step bootstraps V of its final
observation), advantages normalised over valid steps, ``ppo.epochs`` x ``ppo.minibatches``
minibatches of padded sequences, gradient-norm clipping per network, the checkpoint. This
module adds the second head to acting, to the rollout (:class:`MultiHeadRollout`: the
pre-squash x and its log-prob beside q's) and to the loss:

- ``mhppo.ratio = "joint"`` (default): r = exp(log p(q) + log p(u) - old), one clipped
  surrogate; the true PPO ratio of the joint policy pi(q, u).
- ``"separate"``: r_q and r_u, one clipped surrogate each on the same advantage, summed; each
  head's change is clipped on its own.
- entropy bonus ``ppo.entropy_coef`` x (Bernoulli entropy + entropy of the pre-squash
  Gaussian, 0.5 log(2 pi e) + log sigma; the squashed entropy has no closed form).

Public API (B lanes, T = ``ppo.rollout_steps``):

| call | shapes |
|---|---|
| ``squashed_gaussian_log_prob(x, mean, log_std)`` | log-density of u = tanh(x), x ~ N(mean, exp(log_std)); broadcasting tensors |
| ``gaussian_entropy(log_std)`` | entropy of N(., exp(log_std)) |
| ``MultiHeadActor(obs_dim, hidden_dim, memory, log_std_init)`` | ``forward(x (T, B, obs_dim), hidden, episode_starts) -> (logit (T, B), mean (T, B), hidden)``; ``log_std`` parameter () |
| ``MultiHeadRollout`` | :class:`RolloutBuffer` + ``pre_steer`` (T, B) x and ``steer_logp`` (T, B) log p(u); ``logp`` is log p(q) |
| ``MultiHeadPPO(obs_dim, config: AgentConfig, device="cpu", seed=0, lanes=1, reference=None)`` | a :class:`RecurrentPPO`; reference: the query head's ``ppo.imitation`` target |
| ``.act(obs, deterministic=False) -> (steer, q, pre_steer, logp_q, logp_u, value)`` | obs (B, obs_dim) -> steer (B,) in [-1, 1], q (B,) int64, the rest (B,) float32 |
| ``.decide(obs) -> (steer, q)`` | deterministic u = tanh(m), q = [logit > 0]; actor only, the critic's memory stays |
| ``.value(obs)``, ``.reset_hidden(mask)``, ``.new_rollout()``, ``.update(rollout, last_value)`` | as RecurrentPPO; update adds entropy_query, entropy_steer, log_std |
| ``MultiHeadPPOPlayer("pursuer", config, device, seed=0, lanes=1, learning=True)`` | a :class:`LearningPlayer`, module ``"mhppo"`` |

Player schedule (mirrors SHADOW's PPO query module): while training (``explore``) both heads
are sampled and every step goes to the rollout, V(next obs) stored where a step is
truncated; an update whenever the rollout holds ``ppo.rollout_steps`` steps per lane, with
V(the next step's obs) as last value. Validation and evaluation act deterministically on
the actor alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from peecctl.core.foundation.config import AgentConfig, PEECConfig
from peecctl.core.learning.agents.networks import (
    ACTIVATIONS,
    MemoryCore,
    SequenceNet,
    adam,
    autocast,
    build_seeded,
    learner_seeds,
    start_near_probability,
)
from peecctl.core.learning.agents.player import LearningPlayer
from peecctl.core.learning.agents.ppo import (
    RecurrentPPO,
    RolloutBuffer,
    bernoulli_entropy,
    bernoulli_log_prob,
    clipped_policy_loss,
    masked_mean,
    query_decision,
)
from peecctl.core.learning.agents.replay import EpisodeSequences

RATIOS = ("joint", "separate")
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


# -- the squashed Gaussian ------------------------------------------------------------------------

def squashed_gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log-density of u = tanh(x) for x ~ N(mean, exp(log_std)), from the pre-squash ``x``.

    log N(x; mean, sigma) - log(1 - tanh(x)^2), the Jacobian written stably as
    2 (log 2 - x - softplus(-2x)) (no tanh(x)^2 = 1 rounding for large |x|).
    """
    normal = -0.5 * ((x - mean) * torch.exp(-log_std)) ** 2 - log_std - _LOG_SQRT_2PI
    log_jacobian = 2.0 * (math.log(2.0) - x - F.softplus(-2.0 * x))
    return normal - log_jacobian


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """Entropy of N(., exp(log_std)): 0.5 log(2 pi e) + log_std (the pre-squash distribution)."""
    return 0.5 + _LOG_SQRT_2PI + log_std


class MultiHeadActor(nn.Module):
    """Memory core -> ``Linear(hidden, hidden)`` + ReLU (or tanh: ``activation``) -> a query head and a steering head.

    ``forward(x (T, B, obs_dim), hidden, episode_starts) -> (logit (T, B), mean (T, B), hidden)``:
    the logit of P(q = 1) and the mean of the pre-squash steering; ``log_std`` () the
    state-independent log standard deviation of the steering.
    """

    def __init__(self, obs_dim: int, hidden_dim: int, memory: str = "lstm", log_std_init: float = -0.5,
                 activation: str = "relu"):
        super().__init__()
        self.memory = MemoryCore(obs_dim, hidden_dim, memory)
        self.trunk = nn.Sequential(nn.Linear(hidden_dim, hidden_dim), ACTIVATIONS[activation]())
        self.query_head = nn.Linear(hidden_dim, 1)
        self.steer_head = nn.Linear(hidden_dim, 1)
        self.log_std = nn.Parameter(torch.tensor(float(log_std_init)))

    def initial_state(self, batch: int, device=None):
        return self.memory.initial_state(batch, device)

    def forward(self, x, hidden=None, episode_starts=None):
        features, hidden = self.memory(x, hidden, episode_starts)
        features = self.trunk(features)
        return self.query_head(features)[..., 0], self.steer_head(features)[..., 0], hidden


# -- the rollout -----------------------------------------------------------------------------------

@dataclass
class MultiHeadRollout(RolloutBuffer):
    """A :class:`RolloutBuffer` (``actions`` q, ``logp`` log p(q)) with the steering head's sample."""

    pre_steer: np.ndarray | None = None   # (T, B) pre-squash steering x (the action is u = tanh(x))
    steer_logp: np.ndarray | None = None  # (T, B) log p(u) under the acting policy, Jacobian included

    @classmethod
    def empty(cls, steps: int, lanes: int, obs_dim: int, initial_hidden) -> MultiHeadRollout:
        rollout = super().empty(steps, lanes, obs_dim, initial_hidden)
        rollout.pre_steer = np.zeros((steps, lanes), np.float32)
        rollout.steer_logp = np.zeros((steps, lanes), np.float32)
        return rollout

    def add(self, obs, action, logp, value, reward, terminated, truncated, episode_start,
            valid=None, bootstrap_value=None, pre_steer=None, steer_logp=None) -> None:
        """RolloutBuffer.add, plus the step's pre-squash steering and its log-prob (B,)."""
        if self.step < self.obs.shape[0]:
            self.pre_steer[self.step] = pre_steer
            self.steer_logp[self.step] = steer_logp
        super().add(obs, action, logp, value, reward, terminated, truncated, episode_start, valid, bootstrap_value)

    def filled(self) -> MultiHeadRollout:
        base = vars(super().filled())
        return MultiHeadRollout(**{**base, "pre_steer": self.pre_steer[:self.step],
                                   "steer_logp": self.steer_logp[:self.step]})


# -- the learner -----------------------------------------------------------------------------------

class MultiHeadPPO(RecurrentPPO):
    """Recurrent PPO over (q, u) with a two-headed actor (``policy``) and a critic (``value_net``).

    Parameters as :class:`RecurrentPPO`; ``config.mhppo`` adds ``ratio`` and ``log_std_init``.
    ``seed`` fixes the weights, the sampled actions and the minibatch order. ``__init__``
    builds these networks in place of RecurrentPPO's (same attributes, so its memory,
    update loop and checkpoint apply unchanged); ``act``, ``decide``, ``new_rollout``,
    ``evaluate`` and ``policy_losses`` are overridden.
    """

    def __init__(self, obs_dim: int, config: AgentConfig, device="cpu", seed: int = 0, lanes: int = 1,
                 reference=None, learning: bool = True):
        self.obs_dim, self.config, self.cfg, self.mh = obs_dim, config, config.ppo, config.mhppo
        self.reference = reference  # obs -> q_ref of the query head: the target of ppo.imitation
        if self.mh.ratio not in RATIOS:
            raise ValueError(f"mhppo.ratio must be one of {RATIOS}, not {self.mh.ratio!r}")
        self.device = torch.device(device)
        init_seed, rng_seed = learner_seeds(seed, 2)
        hidden, memory = config.hidden_dim, config.memory
        activation = self.cfg.activation
        policy, value_net = build_seeded(init_seed, lambda: (
            MultiHeadActor(obs_dim, hidden, memory, self.mh.log_std_init, activation),
            SequenceNet(obs_dim, hidden, 1, memory, activation)))
        start_near_probability(policy.query_head, self.cfg.initial_query_probability)
        self.policy = policy.to(self.device)
        self.value_net = value_net.to(self.device)
        # One Adam over both networks, as RecurrentPPO (per-parameter, so the same as one each).
        params = [*self.policy.parameters(), *self.value_net.parameters()]
        self.optimizer = adam(params, lr=config.ppo.lr) if learning else None
        self.rng = np.random.default_rng(rng_seed)  # sampled actions and minibatch order
        self.updates = 0
        self.hidden = self._zero_hidden(lanes)  # (policy, value) acting memory

    # -- acting ------------------------------------------------------------------------------

    @torch.no_grad()
    def act(self, obs, deterministic: bool = False):
        """steer (B,) in [-1, 1], q (B,) int64, the pre-squash steering, log p(q), log p(u) and V(obs)."""
        x = torch.as_tensor(np.asarray(obs, np.float32), device=self.device)[None]
        logit, mean, policy_hidden = self.policy(x, self.hidden[0])
        value, value_hidden = self.value_net(x, self.hidden[1])
        self.hidden = (policy_hidden, value_hidden)
        logit, mean = logit[0].float(), mean[0].float()  # fp32 also under an evaluation's autocast
        if deterministic:
            q = (logit > 0).to(torch.float32)
            pre = mean
        else:
            p = torch.sigmoid(logit).cpu().numpy()
            q = torch.as_tensor(self.rng.random(p.shape) < p, dtype=torch.float32, device=self.device)
            noise = torch.as_tensor(self.rng.standard_normal(p.shape), dtype=torch.float32, device=self.device)
            pre = mean + torch.exp(self.policy.log_std) * noise
        logp_q = bernoulli_log_prob(logit, q)
        logp_u = squashed_gaussian_log_prob(pre, mean, self.policy.log_std)
        return (torch.tanh(pre).cpu().numpy(), q.cpu().numpy().astype(np.int64), pre.cpu().numpy(),
                logp_q.cpu().numpy(), logp_u.cpu().numpy(), value[0, :, 0].float().cpu().numpy())

    @torch.no_grad()
    def decide(self, obs, uniforms: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(u = tanh(mean) (B,) float32, q (B,) int64) from the actor alone: the critic is not run
        and its memory does not advance. q is greedy, [logit > 0], or with ``uniforms`` sampled
        (:func:`~peecctl.core.learning.agents.ppo.query_decision`); the steering is the mean either way."""
        x = torch.as_tensor(np.asarray(obs, np.float32), device=self.device)[None]
        logit, mean, policy_hidden = self.policy(x, self.hidden[0])
        self.hidden = (policy_hidden, self.hidden[1])
        return torch.tanh(mean[0].float()).cpu().numpy(), query_decision(logit[0], uniforms)

    def new_rollout(self, steps: int | None = None) -> MultiHeadRollout:
        """An empty rollout of ``steps`` (default ``ppo.rollout_steps``) that starts from the current memory."""
        lanes = self.hidden[0][0].shape[1]
        initial = tuple(tuple(h.clone() for h in net_hidden) for net_hidden in self.hidden)
        return MultiHeadRollout.empty(steps or self.cfg.rollout_steps, lanes, self.obs_dim, initial)

    # -- learning ----------------------------------------------------------------------------

    def evaluate(self, rollout: MultiHeadRollout, seqs: EpisodeSequences):
        """Logits, steering means and values (L, N) of the sequences ``seqs``, recomputed by the current networks."""
        obs = torch.as_tensor(seqs.take(rollout.obs), device=self.device)  # (L, N, obs_dim)
        policy_h0 = self._initial_state(rollout.initial_hidden[0], seqs)
        value_h0 = self._initial_state(rollout.initial_hidden[1], seqs)
        with autocast(self.device, self.config.amp):
            logits, means, _ = self.policy(obs, policy_h0)
            values = self.value_net(obs, value_h0)[0][..., 0]
        return logits.float(), means.float(), values.float()

    def policy_loss(self, logp_q, logp_u, old_q, old_u, advantages, mask) -> torch.Tensor:
        """The clipped surrogate of ``mhppo.ratio``: joint (one ratio of pi(q, u)) or separate (one per head, summed)."""
        clip = self.cfg.clip
        if self.mh.ratio == "joint":
            return clipped_policy_loss(logp_q + logp_u, old_q + old_u, advantages, mask, clip)
        return (clipped_policy_loss(logp_q, old_q, advantages, mask, clip)
                + clipped_policy_loss(logp_u, old_u, advantages, mask, clip))

    def policy_losses(self, rollout: MultiHeadRollout, seqs: EpisodeSequences, advantages: np.ndarray,
                      inputs=None) -> dict[str, torch.Tensor]:
        """The actor's half of the losses of ``seqs`` (RecurrentPPO's value half and update do the
        rest): the surrogate of ``mhppo.ratio``, both heads' entropies, the query head's imitation
        term (when on), approx_kl and clip_fraction of the joint policy, log_std, ``entropy_bonus``
        and ``objective``."""
        obs, mask, t = inputs or self._inputs(rollout, seqs)
        with autocast(self.device, self.config.amp):
            logits, means, _ = self.policy(obs, self._initial_state(rollout.initial_hidden[0], seqs))
        logits, means = logits.float(), means.float()
        old_q, old_u = t(rollout.logp), t(rollout.steer_logp)
        logp_q = bernoulli_log_prob(logits, t(rollout.actions))
        logp_u = squashed_gaussian_log_prob(t(rollout.pre_steer), means, self.policy.log_std)
        policy_loss = self.policy_loss(logp_q, logp_u, old_q, old_u, t(advantages), mask)
        entropy_query = masked_mean(bernoulli_entropy(logits), mask)
        entropy_steer = gaussian_entropy(self.policy.log_std)
        bonus = self.cfg.entropy_coef * (entropy_query + entropy_steer)
        objective, imitation = self.with_imitation(policy_loss - bonus, logits, rollout, seqs, mask)  # as SHADOW's
        with torch.no_grad():
            log_ratio = logp_q + logp_u - old_q - old_u  # of the joint policy, in both ratio modes
            approx_kl = masked_mean(torch.exp(log_ratio) - 1.0 - log_ratio, mask)
            clip_fraction = masked_mean(((torch.exp(log_ratio) - 1.0).abs() > self.cfg.clip).float(), mask)
        return {"objective": objective, "entropy_bonus": bonus, "policy_loss": policy_loss,
                "entropy_query": entropy_query, "entropy_steer": entropy_steer, "approx_kl": approx_kl,
                "clip_fraction": clip_fraction, "log_std": self.policy.log_std.detach(), **imitation}


# -- the player ------------------------------------------------------------------------------------

class MultiHeadPPOPlayer(LearningPlayer):
    """The MultiHead PPO pursuer for ``lanes`` parallel episodes: steering and queries from
    :class:`MultiHeadPPO` (module ``"mhppo"``), plus the opponent model when enabled.

    ``seed`` seeds both (each its own sub-seed); ``learning=False`` builds no rollout (a
    player only evaluated).
    """

    acting_networks = {**LearningPlayer.acting_networks, "mhppo": ("policy",)}

    def __init__(self, role: str, config: PEECConfig, device="cpu", seed: int = 0, lanes: int = 1,
                 learning: bool = True):
        if role != "pursuer":
            raise ValueError(f"MultiHead PPO is a pursuer, not {role!r}")
        learner_seed, model_seed = learner_seeds(seed, 2)
        super().__init__(role, config, device, model_seed, lanes, learning)
        self.mhppo = MultiHeadPPO(self.obs_dim, self.agent, device, seed=learner_seed, lanes=lanes,
                                  reference=self.reference_query, learning=learning)
        self.rollout = self.mhppo.new_rollout() if learning else None
        self._last_act = None  # (q, pre_steer, logp_q, logp_u, value) of the last sampled act

    @property
    def modules(self) -> dict:
        return {"mhppo": self.mhppo, **super().modules}

    def act(self, obs: np.ndarray, deterministic: bool):
        if not (self.explore and not deterministic):  # validation and evaluation: the actor alone
            return self.mhppo.decide(obs, self.query_uniforms(obs))
        steer, q, pre, logp_q, logp_u, value = self.mhppo.act(obs, deterministic=False)
        self._last_act = (q, pre, logp_q, logp_u, value)
        return steer, q

    def observe(self, obs, steer, query, reward, next_obs, terminated, truncated, episode_starts, valid) -> None:
        if self.rollout is not None:
            q, pre, logp_q, logp_u, value = self._last_act
            # a truncated (timed-out) step bootstraps V of its final observation
            boot = self.mhppo.value(next_obs) if np.any(truncated) else None
            self.rollout.add(obs, q, logp_q, value, reward, terminated, truncated, episode_starts,
                             valid=valid, bootstrap_value=boot, pre_steer=pre, steer_logp=logp_u)
        super().observe(obs, steer, query, reward, next_obs, terminated, truncated, episode_starts, valid)

    def learn(self, obs: np.ndarray, pool=None) -> list[tuple[str, dict]]:
        done = []
        if self.rollout is not None and self.rollout.full:
            done.append(self.timed("mhppo", lambda: self.mhppo.update(self.rollout, self.mhppo.value(obs), pool)))
            self.rollout = self.mhppo.new_rollout()
        return done + super().learn(obs)

    # -- checkpoints ------------------------------------------------------------------------------

    def state_dict(self, with_experience: bool = True) -> dict:
        """The modules' state; with ``with_experience`` also the open rollout."""
        state = super().state_dict()
        if with_experience and self.rollout is not None:
            state["rollout"] = dict(vars(self.rollout))
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        if state.get("rollout") is not None and self.rollout is not None:
            for key, value in state["rollout"].items():
                setattr(self.rollout, key, value)
