"""HyAR: the VAE reconstructs the steering, nearest-embedding decoding, relabelling, TD3 in the
latent space, acting modes, checkpoints, and the pursuer in a tiny co-training run."""

import dataclasses

import numpy as np
import pytest
import torch
from agent_helpers import small_config

from peecctl.core.foundation.config import load_config
from peecctl.core.foundation.serialization import pack, unpack
from peecctl.core.learning.agents.hyar import HyARLearner, HyARPlayer
from peecctl.core.learning.agents.replay import SequenceReplay
from peecctl.core.learning.training import CoTraining, MemorySink
from tests.conftest import TINY_TRAINING
from tests.hardware import needs_bf16
from tests.training_checks import (
    assert_acts_alike,
    assert_same_parameters,
    comparable,
    interrupted_run,
    resume,
    through_a_file,
)

OBS_DIM = 18

HYAR_TINY = ["method.name=hyar", "agents.pursuer.hyar.vae_pretrain_updates=50",
             "agents.pursuer.hyar.latent_range_batch=1000"]


def hyar_config(**hyar):
    config = small_config()
    return dataclasses.replace(config, hyar=dataclasses.replace(config.hyar, **hyar))


def hybrid_replay(learner, steps=300, lanes=8, seed=0, mean_length=20):
    """Episodes of uniform random hybrid actions whose effect on the state depends on (k, u):
    s' = s + (0.1 u, 0.1 k, 0.05 u k, 0, ...) + noise; the stored latents are garbage."""
    rng = np.random.default_rng(seed)
    replay = SequenceReplay(lanes, OBS_DIM, 10_000, action_dim=learner.replay_action_dim)
    s = rng.uniform(-1, 1, (lanes, OBS_DIM)).astype(np.float32)
    start = np.ones(lanes, bool)
    for _ in range(steps):
        k, u = rng.integers(0, 2, lanes), rng.uniform(-1, 1, lanes)
        delta = np.zeros_like(s)
        delta[:, 0], delta[:, 1], delta[:, 2] = 0.1 * u, 0.1 * k, 0.05 * u * k
        next_s = (s + delta + rng.normal(0, 0.01, s.shape)).astype(np.float32)
        action = rng.uniform(-1, 1, (lanes, learner.replay_action_dim)).astype(np.float32)
        action[:, 0], action[:, 1] = u, k
        done = rng.random(lanes) < 1.0 / mean_length
        terminated = done & (rng.random(lanes) < 0.5)
        replay.add(s, action, rng.normal(size=lanes), next_s, terminated, done & ~terminated, start)
        s = np.where(done[:, None], rng.uniform(-1, 1, s.shape), next_s).astype(np.float32)
        start = done
    return replay


def reconstruction_error(learner, replay, through_range=False):
    """Mean |u_hat - u| of decoding the encoder's mean (optionally via the actor's [-1, 1] range)."""
    batch = learner.sample_transitions(replay, 2000)
    s, u, k = batch.obs[0], batch.actions[0, :, :1], batch.actions[0, :, 1].long()
    vae = learner.vae
    with torch.no_grad():
        e = vae.embeddings()[k]
        z = vae.encode(u, e, s)[0]
        if through_range:
            z = vae.to_latent(vae.to_unit(z))
        return float((vae.decode(z, e, s)[0] - u).abs().mean())


def params(module):
    return [p.detach().clone() for p in module.parameters()]


def changed(before, module):
    return any(not torch.equal(a, b) for a, b in zip(before, module.parameters(), strict=True))


# -- the VAE and the latent actions ------------------------------------------------------------


def test_pretraining_teaches_the_decoder_to_reconstruct_the_steering():
    learner = HyARLearner(OBS_DIM, hyar_config(vae_pretrain_updates=500), seed=0)
    replay = hybrid_replay(learner)
    untrained = reconstruction_error(learner, replay)
    stats = learner.pretrain(replay)
    trained = reconstruction_error(learner, replay)
    # measured: 0.49 untrained, 0.08 after 500 updates (0.055 after 2000)
    assert untrained > 0.4
    assert trained < 0.15 and trained < 0.3 * untrained
    assert reconstruction_error(learner, replay, through_range=True) < 0.15
    assert learner.pretrained and learner.vae_updates == 500 and stats["vae_pretrain_updates"] == 500
    # the latent range holds the central 96% of sampled latents in every dimension
    batch = learner.sample_transitions(replay, 4000)
    with torch.no_grad():
        e = learner.vae.embeddings()[batch.actions[0, :, 1].long()]
        mean, log_std = learner.vae.encode(batch.actions[0, :, :1], e, batch.obs[0])
        z = mean + log_std.exp() * torch.randn(mean.shape, generator=torch.Generator().manual_seed(1))
    inside = ((z >= learner.vae.latent_low) & (z <= learner.vae.latent_high)).float().mean(0)
    assert torch.all((inside > 0.93) & (inside < 0.99)), inside


def test_the_vae_step_lowers_the_vae_loss_on_a_fixed_batch():
    learner = HyARLearner(OBS_DIM, small_config(lr=1e-3), seed=0)
    batch = learner.sample_transitions(hybrid_replay(learner), 256)
    noise = learner.vae_noise.get_state()
    before = learner.vae_loss(batch)[0].item()
    embeddings = learner.vae.embeddings().detach().clone()
    for _ in range(100):
        learner.vae_step(batch)
    learner.vae_noise.set_state(noise)  # the same reparametrisation noise as before
    after = learner.vae_loss(batch)[0].item()
    assert after < 0.7 * before
    assert not torch.equal(embeddings, learner.vae.embeddings())  # the embedding table learns with the VAE


def test_the_discrete_action_is_the_nearest_embedding():
    learner = HyARLearner(OBS_DIM, small_config(), seed=0, lanes=64)
    with torch.no_grad():
        learner.vae.embedding_table.copy_(torch.atanh(torch.tensor([[0.6, 0.2, -0.4, 0.0], [-0.3, 0.5, 0.1, -0.7]])))
    table = learner.vae.embeddings().detach().numpy()
    e = np.random.default_rng(0).uniform(-1, 1, (500, 4)).astype(np.float32)
    expected = np.argmin(((e[:, None, :] - table[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_array_equal(learner.vae.nearest(torch.from_numpy(e)).numpy(), expected)
    assert 0 < expected.mean() < 1
    # acting decodes exactly that: k of the nearest embedding, u from (z on the latent range, E[k], s)
    obs = np.random.default_rng(1).uniform(-1, 1, (64, OBS_DIM)).astype(np.float32)
    u, k, latent = learner.act(obs, explore=True)
    latent_t, s = torch.from_numpy(latent), torch.from_numpy(obs)
    np.testing.assert_array_equal(k, learner.vae.nearest(latent_t[:, :4]).numpy())
    with torch.no_grad():
        u_expected = learner.vae.decode(learner.vae.to_latent(latent_t[:, 4:]), learner.vae.embeddings()[k], s)[0]
    np.testing.assert_allclose(u, u_expected[:, 0].numpy(), atol=1e-6)


def test_relabelling_replaces_stale_latents():
    learner = HyARLearner(OBS_DIM, hyar_config(vae_pretrain_updates=50), seed=0)
    replay = hybrid_replay(learner)
    learner.pretrain(replay)
    batch = learner.sample(replay)
    k = batch.actions[..., 1].long()
    table = learner.vae.embeddings().detach()
    stale = torch.rand(k.shape, generator=torch.Generator().manual_seed(0)) < 0.5
    # stale rows hold the other action's embedding; fresh rows a nudged embedding of their own k
    stored_e = torch.where(stale[..., None], table[1 - k], table[k] + 0.01)
    batch.actions[..., 2:6] = stored_e
    batch.actions[..., 6:] = 0.9  # a stale latent z_hat
    relabelled = learner.relabel(batch)
    assert relabelled.actions.shape == (*k.shape, 8)
    e, z = relabelled.actions[..., :4], relabelled.actions[..., 4:]
    torch.testing.assert_close(e[stale], table[k][stale])       # stale: E[k]
    torch.testing.assert_close(e[~stale], stored_e[~stale])     # still decodes to k: kept
    with torch.no_grad():
        mean = learner.vae.encode(batch.actions[..., :1], table[k], batch.obs)[0]
    torch.testing.assert_close(z, learner.vae.to_unit(mean))    # z: the current encoding
    assert not torch.allclose(z, torch.full_like(z, 0.9))
    stats = learner.update(batch)
    expected = float((stale & batch.mask).sum() / batch.mask.sum())
    assert stats["stale_embeddings"] == pytest.approx(expected)


# -- TD3 in the latent space -----------------------------------------------------------------------


def test_the_update_changes_the_networks_and_lowers_the_critic_loss_on_a_fixed_batch():
    learner = HyARLearner(OBS_DIM, small_config(lr=1e-3), seed=0)
    batch = learner.sample(hybrid_replay(learner))
    latent = learner.relabel(batch)
    targets = learner.compute_targets(latent)
    before = learner.critic_loss(latent, targets).item()
    actor, critic, vae = params(learner.actor), params(learner.critic1), params(learner.vae)
    for call in range(1, 11):
        stats = learner.update(batch)
        assert ("actor_loss" in stats) is (call % 5 == 0)
    after = learner.critic_loss(learner.relabel(batch), targets).item()
    assert after < 0.8 * before
    assert changed(actor, learner.actor) and changed(critic, learner.critic1)
    assert not changed(vae, learner.vae)  # TD3 updates leave the representation alone
    assert learner.actor.head[-1].out_features == 8 and learner.critic1.head[0].in_features == 32 + 8


def test_warm_up_is_uniform_exploration_is_noisy_and_greedy_acting_is_deterministic():
    config = small_config()
    a, b = HyARLearner(OBS_DIM, config, seed=1, lanes=256), HyARLearner(OBS_DIM, config, seed=1, lanes=256)
    obs = np.random.default_rng(0).uniform(-1, 1, (256, OBS_DIM)).astype(np.float32)
    u, k, latent = a.act(obs, uniform=True)
    assert u.dtype == np.float32 and k.dtype == np.int64 and latent.shape == (256, 8)
    assert u.min() < -0.9 and u.max() > 0.9 and abs(u.mean()) < 0.15 and 0.35 < k.mean() < 0.65
    np.testing.assert_array_equal(latent[:, :4], a.vae.embeddings().detach().numpy()[k])  # E[k]
    b.act(obs, uniform=True)
    explored = a.act(obs, explore=True)[2]
    greedy = b.act(obs, explore=False)[2]
    assert 0.07 < np.std(explored - greedy) < 0.13  # exploration noise 0.1 on the latent action
    assert np.abs(explored).max() <= 1.0
    c = HyARLearner(OBS_DIM, config, seed=1, lanes=256)
    c.load_state_dict(b.state_dict())
    state = c.rng.bit_generator.state
    for x, y in zip(b.act(obs, explore=False), c.act(obs, explore=False), strict=True):
        np.testing.assert_array_equal(x, y)
    assert c.rng.bit_generator.state == state  # greedy acting draws nothing


@needs_bf16
def test_acting_under_an_evaluations_bf16_autocast_stays_close_to_fp32():
    learner = HyARLearner(OBS_DIM, small_config(), seed=0, lanes=64)
    obs = np.random.default_rng(0).uniform(-1, 1, (64, OBS_DIM)).astype(np.float32)
    fp32 = learner.act(obs, explore=False)
    learner.reset_hidden(np.ones(64, bool))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        bf16 = learner.act(obs, explore=False)
    assert bf16[0].dtype == np.float32 and bf16[2].dtype == np.float32
    assert np.abs(bf16[2] - fp32[2]).max() < 0.05
    assert np.mean(bf16[1] == fp32[1]) > 0.9


def test_learner_state_round_trip_gives_identical_actions_and_updates():
    config = hyar_config(vae_pretrain_updates=20, latent_range_batch=500)
    learner = HyARLearner(OBS_DIM, config, seed=0, lanes=3)
    replay = hybrid_replay(learner)
    learner.pretrain(replay)
    for _ in range(3):
        learner.update(learner.sample(replay))
    obs = np.random.default_rng(0).uniform(-1, 1, (3, OBS_DIM)).astype(np.float32)
    learner.act(obs)
    copy = HyARLearner(OBS_DIM, config, seed=99, lanes=3)
    copy.load_state_dict(through_a_file(learner.state_dict()))
    for x, y in zip(learner.act(obs), copy.act(obs), strict=True):
        np.testing.assert_array_equal(x, y)
    assert learner.update(learner.sample(replay)) == copy.update(copy.sample(replay))
    assert learner.update_vae(replay) == copy.update_vae(replay)
    torch.testing.assert_close(learner.vae.latent_low, copy.vae.latent_low, rtol=0, atol=0)


def test_hyar_is_a_pursuer_method():
    with pytest.raises(ValueError, match="pursuer"):
        HyARPlayer("evader", load_config(None, ["method.name=hyar"]))


# -- the pursuer in co-training ------------------------------------------------------------------


def tiny(episodes=16, *extra):
    return load_config(None, [*TINY_TRAINING, f"training.episodes={episodes}", *HYAR_TINY, *extra])


@pytest.fixture(scope="module")
def trained():
    """A tiny HyAR co-training run of 16 episodes: (trainer, sink, pursuer weights before)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        trainer = CoTraining(tiny())
        before = {"actor": params(trainer.pursuer.hyar.actor), "vae": params(trainer.pursuer.hyar.vae)}
        sink = MemorySink()
        trainer.run(sink)
        return trainer, sink, before
    finally:
        torch.set_num_threads(threads)


def test_a_tiny_hyar_run_trains_the_pursuer(trained):
    trainer, sink, before = trained
    pursuer = trainer.pursuer
    assert isinstance(pursuer, HyARPlayer)
    assert trainer.episodes_done == 16 and trainer.validations == 2
    assert len(sink.curve("validation/P_win")) == 3
    keys = {r["key"] for r in sink.rows}
    for name in ("critic_loss", "actor_loss", "vae_loss", "reconstruction", "dynamics", "kl", "stale_embeddings"):
        assert f"train/pursuer/hyar/{name}" in keys, name
    assert "train/pursuer/opponent_model/loss" in keys and "train/evader/navigation/critic_loss" in keys
    expected_updates = (pursuer.transitions - 300) // 16
    assert pursuer.td3_updates == expected_updates > 0
    assert pursuer.hyar.updates == expected_updates
    assert pursuer.hyar.vae_updates == 50 + expected_updates // 10
    assert changed(before["actor"], pursuer.hyar.actor) and changed(before["vae"], pursuer.hyar.vae)
    assert torch.all(pursuer.hyar.vae.latent_low < pursuer.hyar.vae.latent_high)
    assert len(pursuer.replay) == pursuer.transitions


def test_a_policy_checkpoint_holds_only_the_acting_networks_and_acts_as_the_trained_pursuer(trained):
    from peecctl.core.experiments.evaluation import load_players

    trainer, _, _ = trained
    policy = unpack(pack(trainer.policy_state_dict()))
    assert set(policy["players"]["pursuer"]) == {"hyar", "opponent_model"}
    assert set(policy["players"]["pursuer"]["hyar"]) == {"actor", "vae"}
    assert "latent_low" in policy["players"]["pursuer"]["hyar"]["vae"]
    players = load_players(trainer.config, policy)
    assert players["pursuer"].replay is None
    assert_acts_alike(trainer.pursuer, players["pursuer"], obs_dim=trainer.pursuer.obs_dim)


def test_resume_from_a_mid_run_state_matches_the_uninterrupted_run(trained):
    uninterrupted, whole, _ = trained
    config = tiny()
    first, parts = interrupted_run(config, steps=140)
    assert 8 <= first.episodes_done < 16 and first.pursuer.td3_updates > 0
    resumed = resume(first, parts, config)
    assert comparable(parts.rows) == comparable(whole.rows)
    for name in ("actor", "critic1", "vae"):
        assert_same_parameters(getattr(uninterrupted.pursuer.hyar, name), getattr(resumed.pursuer.hyar, name))

def test_the_same_seed_gives_the_same_rows(trained):
    _, whole, _ = trained
    again = CoTraining(tiny())
    rows = MemorySink()
    again.validate_untrained(rows)
    while not again.validation_due:
        again.step()
    rows.log_metrics(again.validate())
    mine = comparable(rows.rows)
    assert mine == comparable(whole.rows)[: len(mine)]  # up to the first validation, as the fixture's run
    other = MemorySink()
    CoTraining(tiny(16, "training.seed=1")).validate_untrained(other)
    theirs = comparable(other.rows)
    assert theirs != mine[: len(theirs)]
