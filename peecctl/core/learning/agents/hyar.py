"""The HyAR baseline pursuer (SPEC section 5, item 6): TD3 in a learned latent space of hybrid actions.

HyAR (Li et al. 2021, "HyAR: Addressing discrete-continuous action reinforcement learning
via hybrid action representation", ICLR 2022) turns the pursuer's hybrid action, a discrete
k in {0: no query, 1: query} with a continuous steering parameter u in [-1, 1], into one
continuous latent action that TD3 learns, and decodes it back:

- an embedding table E (2 x ``hyar.embedding_dim``, entries ``tanh`` of free parameters, so
  in the actor's range [-1, 1]); the discrete action of an embedding e is its nearest row
  of E (L2);
- a conditional VAE (:class:`HybridActionVAE`, feed-forward on the current observation s, no
  memory): encoder q(z | u, E[k], s), decoder p(u | z, E[k], s) and HyAR's dynamics-predictive
  head, which predicts the observation change s' - s from the same decoder features. Loss
  = reconstruction MSE + ``dynamics_weight`` * dynamics MSE + ``kl_weight`` * KL(q || N(0, I)),
  the KL averaged over latent dimensions (HyAR's BCQ-style VAE);
- the latent space constraint: after every VAE update the per-dimension range of the latent
  is measured as the central ``hyar.latent_range`` percent (2nd to 98th percentile at 96) of
  the sampled latents of ``hyar.latent_range_batch`` replayed transitions; the actor's
  z_hat in [-1, 1] is mapped linearly onto that range before decoding;
- recurrent TD3 (:class:`peecctl.core.learning.agents.td3.RecurrentTD3`'s update, targets, policy
  smoothing and delay, reused as they are) over the latent action (e_hat, z_hat) in
  [-1, 1]^(embedding_dim + latent_dim): the actor outputs it, the twin critics
  Q(history, e_hat, z_hat) score it;
- representation relabelling: the replay keeps the raw hybrid action (u, k) with the latent
  action taken; at every TD3 update the sampled latents are made current: z_hat is replaced
  by the current encoder's mean of (u, E[k], s), mapped back through the current latent
  range, and e_hat by E[k] wherever it no longer decodes to k.

Schedule (valid transitions of all lanes, like :class:`peecctl.core.learning.agents.shadow.ShadowPlayer`):
uniform random k and u for the first ``td3.warmup_steps``; then the VAE is pre-trained for
``hyar.vae_pretrain_updates`` updates on that experience, and one TD3 update follows per
``td3.update_every`` transitions, one VAE update per ``hyar.vae_update_every`` TD3 updates.
Exploration: Gaussian ``td3.exploration_noise`` on the latent action; deterministic acting
uses none.

Public API (B lanes, A = embedding_dim + latent_dim):

| call | shapes |
|---|---|
| ``HyARPlayer("pursuer", config, device="cpu", seed=0, lanes=1, learning=True)`` | a :class:`LearningPlayer`, module ``"hyar"`` |
| ``HyARLearner(obs_dim, config: AgentConfig, device="cpu", seed=0, lanes=1)`` | a :class:`RecurrentTD3` over latent actions |
| ``HyARLearner.act(obs, explore=True, uniform=False) -> (u, k, latent)`` | obs (B, obs_dim) -> (B,) float32, (B,) int64, (B, A) float32 |
| ``HyARLearner.relabel(batch) -> SequenceBatch`` | replay actions (W, batch, 2 + A) -> latent actions (W, batch, A) |
| ``HyARLearner.update(batch) -> dict`` | relabel, then :meth:`RecurrentTD3.update`; adds stale_embeddings |
| ``HyARLearner.pretrain(replay)``, ``update_vae(replay)``, ``vae_step(batch)`` | VAE updates -> vae_loss, reconstruction, dynamics, kl |
| ``HybridActionVAE.nearest(e) -> k``, ``to_latent(z_hat)``, ``to_unit(z)`` | (..., E) -> (...) long; (..., L) <-> (..., L) |

A replayed action row is ``[u, k, e_hat (embedding_dim), z_hat (latent_dim)]``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from peecctl.core.foundation.config import AgentConfig, PEECConfig
from peecctl.core.learning.agents.networks import (
    adam,
    autocast,
    build_seeded,
    learner_seeds,
    random_discrete,
)
from peecctl.core.learning.agents.player import LearningPlayer
from peecctl.core.learning.agents.ppo import masked_mean
from peecctl.core.learning.agents.replay import SequenceBatch, SequenceReplay
from peecctl.core.learning.agents.td3 import RecurrentTD3

DISCRETE_ACTIONS = 2  # k = 0: no query, k = 1: query
STEER, QUERY, LATENT = 0, 1, 2  # columns of a replayed action: u, k, then the latent action


class HybridActionVAE(nn.Module):
    """The embedding table and the conditional VAE of the steering parameter, with the latent range.

    Parameters: ``obs_dim`` (18); ``embedding_dim``, ``latent_dim``; ``hidden_dim`` width of
    the encoder's and the decoder's two hidden layers. The buffers ``latent_low`` and
    ``latent_high`` (latent_dim,) hold the latent range (``[-1, 1]`` until first measured).
    """

    def __init__(self, obs_dim: int, embedding_dim: int, latent_dim: int, hidden_dim: int):
        super().__init__()
        self.embedding_table = nn.Parameter(torch.empty(DISCRETE_ACTIONS, embedding_dim).uniform_(-1.0, 1.0))
        self.encoder = nn.Sequential(nn.Linear(1 + embedding_dim + obs_dim, hidden_dim), nn.ReLU(),
                                     nn.Linear(hidden_dim, hidden_dim), nn.ReLU())
        self.mean = nn.Linear(hidden_dim, latent_dim)
        self.log_std = nn.Linear(hidden_dim, latent_dim)
        self.decoder = nn.Sequential(nn.Linear(latent_dim + embedding_dim + obs_dim, hidden_dim), nn.ReLU(),
                                     nn.Linear(hidden_dim, hidden_dim), nn.ReLU())
        self.steer_head = nn.Linear(hidden_dim, 1)
        self.dynamics_head = nn.Linear(hidden_dim, obs_dim)
        self.register_buffer("latent_low", -torch.ones(latent_dim))
        self.register_buffer("latent_high", torch.ones(latent_dim))

    def embeddings(self) -> torch.Tensor:
        """E (2, embedding_dim), in (-1, 1)."""
        return torch.tanh(self.embedding_table)

    def nearest(self, e: torch.Tensor) -> torch.Tensor:
        """The discrete action k (...) long whose embedding is nearest (L2) to ``e`` (..., embedding_dim)."""
        table = self.embeddings().to(e.dtype)
        return ((e[..., None, :] - table) ** 2).sum(-1).argmin(-1)

    def encode(self, u: torch.Tensor, e: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log std (..., latent_dim) of q(z | u (..., 1), e, s)."""
        h = self.encoder(torch.cat([u, e, s], dim=-1))
        return self.mean(h), self.log_std(h).clamp(-4.0, 15.0)  # BCQ's clamp

    def decode(self, z: torch.Tensor, e: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The steering u_hat (..., 1) in (-1, 1) and the predicted s' - s (..., obs_dim)."""
        h = self.decoder(torch.cat([z, e, s], dim=-1))
        return torch.tanh(self.steer_head(h)), self.dynamics_head(h)

    def to_latent(self, z_hat: torch.Tensor) -> torch.Tensor:
        """The actor's z_hat in [-1, 1] mapped linearly onto the latent range [latent_low, latent_high]."""
        half = (self.latent_high - self.latent_low) / 2
        return self.latent_low + half * (z_hat + 1.0)

    def to_unit(self, z: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`to_latent`, clipped to [-1, 1]."""
        half = ((self.latent_high - self.latent_low) / 2).clamp(min=1e-6)
        return ((z - self.latent_low) / half - 1.0).clamp(-1.0, 1.0)


class HyARLearner(RecurrentTD3):
    """Recurrent TD3 over HyAR's latent actions, with the VAE that decodes them.

    Parameters as :class:`RecurrentTD3`; ``config`` also brings the ``hyar`` section. ``seed``
    fixes every network's initial weights, the noise of TD3 and of the VAE, and both replay
    samplings (TD3's sequences, the VAE's transitions).
    """

    def __init__(self, obs_dim: int, config: AgentConfig, device="cpu", seed: int = 0, lanes: int = 1,
                 learning: bool = True):
        td3_seed, _, vae_seed, vae_rng_seed, vae_noise_seed = learner_seeds(seed, 5)
        hy = config.hyar
        # TD3 acts in the latent action space: (e_hat, z_hat), embedding_dim + latent_dim wide
        super().__init__(obs_dim, config, device, seed=td3_seed, lanes=lanes, action_dim=hy.embedding_dim + hy.latent_dim,
                         learning=learning)
        self.hyar_cfg = hy
        self.embedding_dim, self.latent_dim = hy.embedding_dim, hy.latent_dim
        self.latent_action_dim = hy.embedding_dim + hy.latent_dim
        self.replay_action_dim = LATENT + self.latent_action_dim
        self.vae = build_seeded(
            vae_seed, lambda: HybridActionVAE(obs_dim, hy.embedding_dim, hy.latent_dim, hy.vae_hidden_dim)
        ).to(self.device)
        self.vae_optimizer = adam(self.vae.parameters(), lr=config.lr) if learning else None  # the VAE and its table
        self.vae_rng = np.random.default_rng(vae_rng_seed)  # the VAE's replay sampling
        self.vae_noise = torch.Generator(device=self.device).manual_seed(vae_noise_seed)  # reparametrisation
        self.vae_updates = 0
        self.pretrained = False

    # -- acting ------------------------------------------------------------------------------

    @torch.no_grad()
    def act(self, obs, explore: bool = True, uniform: bool = False, guide=None):
        """(u (B,) float32 in [-1, 1], k (B,) int64, latent action (B, A) float32) for obs (B, obs_dim).

        ``uniform``: random k (:func:`random_discrete`, ``ppo.initial_query_probability``) and
        u, uniform or ``guide`` (B,) plus Gaussian ``td3.warmup_noise`` (the warm-up); the
        latent returned is then (E[k], the encoding of u). The acting memory advances in every case.
        """
        s = torch.as_tensor(np.asarray(obs, np.float32), device=self.device)
        out, self.hidden = self.actor(s[None], self.hidden)
        lanes = s.shape[0]
        if uniform:
            k = random_discrete(self.rng, lanes, self.config.ppo.initial_query_probability, DISCRETE_ACTIONS)
            k = torch.as_tensor(k, device=self.device)
            if guide is None:
                u = self.rng.uniform(-1.0, 1.0, size=(lanes, 1))
            else:
                u = np.clip(np.asarray(guide, np.float64)[:, None] + self.rng.normal(0.0, self.cfg.warmup_noise,
                                                                                     size=(lanes, 1)), -1.0, 1.0)
            u = torch.as_tensor(u, dtype=torch.float32, device=self.device)
            e = self.vae.embeddings()[k]
            latent = torch.cat([e, self.vae.to_unit(self.vae.encode(u, e, s)[0].float())], dim=-1)
        else:
            latent = torch.tanh(out[0].float())  # (B, A); fp32 also under an evaluation's autocast
            if explore and self.cfg.exploration_noise > 0:
                noise = self.rng.normal(0.0, self.cfg.exploration_noise, size=tuple(latent.shape))
                latent = (latent + torch.as_tensor(noise, dtype=torch.float32, device=self.device)).clamp(-1.0, 1.0)
            k = self.vae.nearest(latent[:, : self.embedding_dim])
            z = self.vae.to_latent(latent[:, self.embedding_dim:])
            u = self.vae.decode(z, self.vae.embeddings()[k], s)[0].float().clamp(-1.0, 1.0)
        return (u[:, 0].cpu().numpy().astype(np.float32), k.cpu().numpy().astype(np.int64),
                latent.float().cpu().numpy().astype(np.float32))

    # -- TD3 on relabelled latent actions ------------------------------------------------------

    @torch.no_grad()
    def relabel(self, batch: SequenceBatch) -> SequenceBatch:
        """``batch`` with its replayed actions (u, k, e_hat, z_hat) replaced by current latent
        actions (e_hat, z_hat): z_hat re-encoded from (u, E[k], s), e_hat -> E[k] where stale."""
        u = batch.actions[..., STEER:STEER + 1]
        k = batch.actions[..., QUERY].round().long().clamp(0, DISCRETE_ACTIONS - 1)  # padding holds anything
        e_stored = batch.actions[..., LATENT:LATENT + self.embedding_dim]
        e_k = self.vae.embeddings()[k]
        stale = self.vae.nearest(e_stored) != k
        e = torch.where(stale[..., None], e_k, e_stored)
        z_hat = self.vae.to_unit(self.vae.encode(u, e_k, batch.obs)[0])
        return dataclasses.replace(batch, actions=torch.cat([e, z_hat], dim=-1))

    def update(self, batch: SequenceBatch) -> dict:
        """One TD3 update (:meth:`RecurrentTD3.update`) on the relabelled ``batch`` (replay actions)."""
        latent = self.relabel(batch)
        e_stored = batch.actions[..., LATENT:LATENT + self.embedding_dim]
        stale = (latent.actions[..., : self.embedding_dim] != e_stored).any(-1)
        stats = super().update(latent)
        stats["stale_embeddings"] = float(masked_mean(stale.float(), batch.mask))
        return stats

    # -- the VAE -----------------------------------------------------------------------------

    def sample_transitions(self, replay: SequenceReplay, count: int) -> SequenceBatch:
        """``count`` transitions, uniform over the replay (sequences of one step, no burn-in)."""
        return replay.sample(count, 1, 0, self.vae_rng)

    def vae_loss(self, batch: SequenceBatch) -> tuple[torch.Tensor, dict]:
        """HyAR's VAE loss on the transitions of ``batch`` (its first step), and its parts."""
        s, s_next, actions = batch.obs[0], batch.next_obs[0], batch.actions[0]
        u, k = actions[:, STEER:STEER + 1], actions[:, QUERY].round().long()
        with autocast(self.device, self.config.amp):
            e = self.vae.embeddings()[k]
            mean, log_std = self.vae.encode(u, e, s)
            std = log_std.exp()
            z = mean + std * torch.randn(mean.shape, generator=self.vae_noise, device=self.device)
            u_hat, delta_hat = self.vae.decode(z, e, s)
        mean, log_std, std = mean.float(), log_std.float(), std.float()
        reconstruction = F.mse_loss(u_hat.float(), u)
        dynamics = F.mse_loss(delta_hat.float(), s_next - s)
        kl = -0.5 * (1.0 + 2.0 * log_std - mean ** 2 - std ** 2).mean()
        loss = reconstruction + self.hyar_cfg.dynamics_weight * dynamics + self.hyar_cfg.kl_weight * kl
        return loss, {"vae_loss": float(loss.detach()), "reconstruction": float(reconstruction.detach()),
                      "dynamics": float(dynamics.detach()), "kl": float(kl.detach())}

    def vae_step(self, batch: SequenceBatch) -> dict:
        """One gradient step of the VAE and the embedding table on ``batch``."""
        loss, parts = self.vae_loss(batch)
        self.vae_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.vae_optimizer.step()
        self.vae_updates += 1
        return parts

    @torch.no_grad()
    def measure_latent_range(self, replay: SequenceReplay) -> None:
        """Set the latent range to the central ``latent_range`` percent of sampled latents, per dimension."""
        batch = self.sample_transitions(replay, self.hyar_cfg.latent_range_batch)
        s, actions = batch.obs[0], batch.actions[0]
        e = self.vae.embeddings()[actions[:, QUERY].round().long()]
        mean, log_std = self.vae.encode(actions[:, STEER:STEER + 1], e, s)
        z = mean + log_std.exp() * torch.randn(mean.shape, generator=self.vae_noise, device=self.device)
        tail = (100.0 - self.hyar_cfg.latent_range) / 200.0
        low, high = torch.quantile(z, tail, dim=0), torch.quantile(z, 1.0 - tail, dim=0)
        self.vae.latent_low.copy_(low)
        self.vae.latent_high.copy_(torch.maximum(high, low + 1e-3))

    def update_vae(self, replay: SequenceReplay) -> dict:
        """One VAE update on ``vae_batch_size`` replayed transitions, then a new latent range."""
        stats = self.vae_step(self.sample_transitions(replay, self.hyar_cfg.vae_batch_size))
        self.measure_latent_range(replay)
        return stats

    def pretrain(self, replay: SequenceReplay) -> dict:
        """``vae_pretrain_updates`` VAE updates (the warm-up experience), then the latent range;
        returns the mean losses."""
        totals: dict[str, float] = {}
        for _ in range(self.hyar_cfg.vae_pretrain_updates):
            parts = self.vae_step(self.sample_transitions(replay, self.hyar_cfg.vae_batch_size))
            for key, value in parts.items():
                totals[key] = totals.get(key, 0.0) + value
        self.measure_latent_range(replay)
        self.pretrained = True
        n = max(self.hyar_cfg.vae_pretrain_updates, 1)
        return {**{key: value / n for key, value in totals.items()}, "vae_pretrain_updates": self.hyar_cfg.vae_pretrain_updates}

    # -- checkpoints -------------------------------------------------------------------------

    def state_dict(self) -> dict:
        return {**super().state_dict(), "vae": self.vae.state_dict(), "vae_optimizer": self.vae_optimizer.state_dict(),
                "vae_rng": self.vae_rng.bit_generator.state, "vae_noise": self.vae_noise.get_state(),
                "vae_updates": self.vae_updates, "pretrained": self.pretrained}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.vae.load_state_dict(state["vae"])
        self.vae_optimizer.load_state_dict(state["vae_optimizer"])
        self.vae_rng.bit_generator.state = state["vae_rng"]
        self.vae_noise.set_state(state["vae_noise"])
        self.vae_updates = int(state["vae_updates"])
        self.pretrained = bool(state["pretrained"])


class HyARPlayer(LearningPlayer):
    """The HyAR pursuer: one :class:`HyARLearner` (module ``"hyar"``) and the opponent model.

    ``seed`` seeds every module; ``learning=False`` builds no replay (a player only evaluated).
    A policy checkpoint keeps the actor and the VAE (the embedding table, the decoder and
    the latent range are needed to act).
    """

    acting_networks = {**LearningPlayer.acting_networks, "hyar": ("actor", "vae")}

    def __init__(self, role: str, config: PEECConfig, device="cpu", seed: int = 0, lanes: int = 1,
                 learning: bool = True):
        if role != "pursuer":
            raise ValueError(f"HyAR is a pursuer method; role must be 'pursuer', not {role!r}")
        hyar_seed, model_seed = learner_seeds(seed, 2)
        super().__init__(role, config, device, model_seed, lanes, learning)
        self.hyar = HyARLearner(self.obs_dim, self.agent, device, seed=hyar_seed, lanes=lanes, learning=learning)
        self.replay = None
        if learning:
            self.replay = SequenceReplay(lanes, self.obs_dim, self.agent.replay_size,
                                         action_dim=self.hyar.replay_action_dim, device=device)
        self.td3_updates = 0
        self._last_latent = None  # the latent actions of the last act, for the replay

    @property
    def modules(self) -> dict:
        return {"hyar": self.hyar, **super().modules}

    @property
    def warming_up(self) -> bool:
        return self.transitions < self.agent.td3.warmup_steps

    def act(self, obs: np.ndarray, deterministic: bool):
        explore = self.explore and not deterministic
        warm = explore and self.warming_up
        steer, query, self._last_latent = self.hyar.act(obs, explore=explore, uniform=warm,
                                                        guide=self.warmup_steering(obs) if warm else None)
        return steer, query

    def observe(self, obs, steer, query, reward, next_obs, terminated, truncated, episode_starts, valid) -> None:
        action = np.concatenate([np.asarray(steer, np.float32)[:, None], np.asarray(query, np.float32)[:, None],
                                 self._last_latent], axis=1)  # (B, 2 + A): u, k, e_hat, z_hat
        self.replay.add(obs, action, reward, next_obs, terminated, truncated, episode_starts, valid=valid)
        super().observe(obs, steer, query, reward, next_obs, terminated, truncated, episode_starts, valid)

    def learn(self, obs: np.ndarray, pool=None) -> list[tuple[str, dict]]:
        done = []
        td3, learner = self.agent.td3, self.hyar
        if self.transitions >= max(td3.warmup_steps, 1):
            if not learner.pretrained:
                done.append(self.timed("hyar", lambda: learner.pretrain(self.replay)))
            due = (self.transitions - td3.warmup_steps) // td3.update_every - self.td3_updates
            for _ in range(max(0, due)):
                done.append(self.timed("hyar", lambda: learner.update(learner.sample(self.replay))))
                self.td3_updates += 1
                if self.td3_updates % self.agent.hyar.vae_update_every == 0:
                    done.append(self.timed("hyar", lambda: learner.update_vae(self.replay)))
        return done + super().learn(obs)

    # -- checkpoints ------------------------------------------------------------------------------

    def state_dict(self, with_experience: bool = True) -> dict:
        """The modules' state; with ``with_experience`` also the replay."""
        state = {**super().state_dict(), "td3_updates": self.td3_updates}
        if with_experience and self.replay is not None:
            state["replay"] = self.replay.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.td3_updates = int(state["td3_updates"])
        if "replay" in state and self.replay is not None:
            self.replay.load_state_dict(state["replay"])
