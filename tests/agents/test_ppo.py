"""Recurrent PPO for the query: the clipped loss and GAE by hand, memory resets, padding, updates."""

import numpy as np
import pytest
import torch
from agent_helpers import small_config

from peecctl.core.learning.agents.ppo import (
    RecurrentPPO,
    RolloutBuffer,
    bernoulli_log_prob,
    clipped_policy_loss,
    compute_gae,
)
from peecctl.core.learning.agents.replay import split_into_sequences

OBS_DIM = 5


def test_clipped_policy_loss_matches_the_hand_computed_value():
    # ratios 1.5, 0.5, 1.0 with advantages 1, -1, 2 and clip 0.2:
    # min(1.5, 1.2) = 1.2; min(-0.5, -0.8) = -0.8; min(2, 2) = 2 -> loss = -(1.2 - 0.8 + 2) / 3 = -0.8
    old = torch.log(torch.tensor([0.2, 0.4, 0.5]))
    new = torch.log(torch.tensor([0.3, 0.2, 0.5]))
    adv = torch.tensor([1.0, -1.0, 2.0])
    loss = clipped_policy_loss(new, old, adv, torch.ones(3, dtype=torch.bool), clip=0.2)
    assert float(loss) == pytest.approx(-0.8, abs=1e-6)
    # A padded fourth step with a huge ratio and advantage changes nothing.
    loss4 = clipped_policy_loss(torch.cat([new, torch.tensor([5.0])]), torch.cat([old, torch.tensor([-5.0])]),
                                torch.cat([adv, torch.tensor([100.0])]), torch.tensor([True, True, True, False]), 0.2)
    assert float(loss4) == pytest.approx(-0.8, abs=1e-6)


def _gae(rewards, values, last, terminated=(), truncated=(), boot=None, valid=None, gamma=0.5, lam=0.5):
    T = len(rewards)

    def col(a):
        return np.asarray(a, float).reshape(T, 1)

    term, trunc = np.zeros((T, 1), bool), np.zeros((T, 1), bool)
    term[list(terminated), 0] = True
    trunc[list(truncated), 0] = True
    boot = np.zeros((T, 1)) if boot is None else col(boot)
    valid = np.ones((T, 1), bool) if valid is None else np.asarray(valid, bool).reshape(T, 1)
    adv, ret = compute_gae(col(rewards), col(values), term, trunc, boot, valid, np.array([last], float), gamma, lam)
    return adv[:, 0], ret[:, 0]


def test_gae_matches_hand_computed_values():
    r, v = [1.0, 2.0, 3.0], [0.5, 1.0, 1.5]
    # gamma = lambda = 0.5, bootstrap V = 2 after the rollout:
    # d2 = 3 + .5*2 - 1.5 = 2.5; d1 = 2 + .5*1.5 - 1 = 1.75; d0 = 1 + .5*1 - .5 = 1
    # A2 = 2.5; A1 = 1.75 + .25*2.5 = 2.375; A0 = 1 + .25*2.375 = 1.59375
    adv, ret = _gae(r, v, last=2.0)
    np.testing.assert_allclose(adv, [1.59375, 2.375, 2.5])
    np.testing.assert_allclose(ret, np.array([1.59375, 2.375, 2.5]) + v)
    # Terminated at step 1 (capture or shot): no bootstrap, and step 2 is another episode.
    adv, _ = _gae(r, v, last=2.0, terminated=[1])
    np.testing.assert_allclose(adv, [1.0 + 0.25 * 1.0, 2.0 - 1.0, 2.5])
    # Truncated at step 1 (time limit) with V(final observation) = 4: d1 = 2 + .5*4 - 1 = 3.
    adv, _ = _gae(r, v, last=2.0, truncated=[1], boot=[0.0, 4.0, 0.0])
    np.testing.assert_allclose(adv, [1.0 + 0.25 * 3.0, 3.0, 2.5])
    # Padding after step 1: its values are ignored, step 1 bootstraps from last_value.
    adv, ret = _gae([1.0, 2.0, 99.0], [0.5, 1.0, 99.0], last=1.5, valid=[True, True, False])
    np.testing.assert_allclose(adv, [1.0 + 0.25 * (2.0 + 0.75 - 1.0), 2.0 + 0.75 - 1.0, 0.0])


def collect(agent: RecurrentPPO, steps: int, lanes: int, seed=0, starts_at=()):
    """A rollout acted by ``agent``; episodes start in the lanes and steps of ``starts_at``."""
    rng = np.random.default_rng(seed)
    rollout = agent.new_rollout(steps)
    for t in range(steps):
        starts = np.zeros(lanes, bool)
        for step, lane in starts_at:
            starts[lane] |= step == t
        agent.reset_hidden(starts)
        obs = rng.normal(size=(lanes, OBS_DIM)).astype(np.float32)
        q, logp, value = agent.act(obs)
        terminated = np.zeros(lanes, bool)
        for step, lane in starts_at:
            terminated[lane] |= step == t + 1  # the episode before a start ended here
        rollout.add(obs, q, logp, value, rng.normal(size=lanes), terminated, np.zeros(lanes, bool), starts)
    return rollout


def test_memory_is_reset_at_episode_starts_identically_in_rollout_and_update():
    agent = RecurrentPPO(OBS_DIM, small_config(), seed=0, lanes=3)
    for _ in range(4):  # the rollout begins mid-episode, from a non-zero memory
        agent.act(np.random.default_rng(1).normal(size=(3, OBS_DIM)))
    rollout = collect(agent, steps=12, lanes=3, starts_at=[(4, 0), (9, 0), (7, 2)])
    seqs = split_into_sequences(rollout.episode_starts, rollout.valid)
    assert seqs.count == 6
    logits, values = agent.evaluate(rollout, seqs)
    recomputed_logp = bernoulli_log_prob(logits, torch.as_tensor(seqs.take(rollout.actions)))
    mask = torch.as_tensor(seqs.mask)
    torch.testing.assert_close(recomputed_logp[mask], torch.as_tensor(seqs.take(rollout.logp))[mask], atol=1e-5, rtol=0)
    torch.testing.assert_close(values[mask], torch.as_tensor(seqs.take(rollout.values))[mask], atol=1e-5, rtol=0)
    # The same rollout replayed as one sequence per lane (memory leaking across the starts) disagrees.
    leaky = split_into_sequences(np.zeros_like(rollout.episode_starts), rollout.valid)
    leaky_logits, _ = agent.evaluate(rollout, leaky)
    leaky_logp = bernoulli_log_prob(leaky_logits, torch.as_tensor(leaky.take(rollout.actions)))
    assert (leaky_logp - torch.as_tensor(leaky.take(rollout.logp))).abs().max() > 1e-4


def test_stored_log_probability_is_that_of_the_sampled_query():
    agent = RecurrentPPO(OBS_DIM, small_config(), seed=0, lanes=2000)
    obs = np.zeros((2000, OBS_DIM), np.float32)
    q, logp, _ = agent.act(obs)
    p1 = torch.sigmoid(agent.policy(torch.zeros(1, 1, OBS_DIM))[0][0, 0, 0]).item()
    np.testing.assert_allclose(logp, np.where(q == 1, np.log(p1), np.log(1 - p1)), rtol=1e-5)
    assert q.mean() == pytest.approx(p1, abs=0.04) and set(np.unique(q)) <= {0, 1}
    det, _, _ = RecurrentPPO(OBS_DIM, small_config(), seed=0, lanes=2000).act(obs, deterministic=True)
    assert (det == int(p1 > 0.5)).all()


def _padded(rollout: RolloutBuffer, extra_steps: int, extra_lanes: int, seed=0) -> RolloutBuffer:
    """The rollout with garbage padding steps after it and garbage padding lanes beside it."""
    rng = np.random.default_rng(seed)
    T, B = rollout.obs.shape[:2]
    T2, B2 = T + extra_steps, B + extra_lanes

    def pad(a):
        out = rng.normal(size=(T2, B2) + a.shape[2:]).astype(a.dtype) * 50 if a.dtype != bool else rng.random((T2, B2)) < 0.5
        out[:T, :B] = a
        return out

    h = rollout.initial_hidden

    def grow(x):
        return torch.cat([x, torch.randn(1, extra_lanes, x.shape[2])], dim=1)

    padded = RolloutBuffer(
        *(pad(getattr(rollout, n)) for n in ("obs", "actions", "logp", "values", "rewards", "terminated",
                                             "truncated", "bootstrap_values", "episode_starts")),
        valid=np.zeros((T2, B2), bool), initial_hidden=tuple(tuple(grow(x) for x in net) for net in h), step=T2,
    )
    padded.valid[:T, :B] = rollout.valid
    padded.actions = np.round(np.abs(padded.actions)).clip(0, 1)
    return padded


def test_padding_does_not_change_the_loss_or_the_update():
    config = small_config(ppo={"minibatches": 1, "epochs": 1})
    agent = RecurrentPPO(OBS_DIM, config, seed=0, lanes=3)
    rollout = collect(agent, steps=10, lanes=3, starts_at=[(4, 0), (6, 2)])
    last_value = np.array([0.1, -0.2, 0.3], np.float32)
    padded = _padded(rollout, extra_steps=3, extra_lanes=2)
    padded_last = np.concatenate([last_value, [7.0, -7.0]]).astype(np.float32)

    adv, ret = agent.normalised_advantages(rollout, last_value)
    adv_p, ret_p = agent.normalised_advantages(padded, padded_last)
    np.testing.assert_allclose(adv_p[:10, :3], adv, rtol=1e-5, atol=1e-6)  # normalised over valid steps only
    seqs = split_into_sequences(rollout.episode_starts, rollout.valid)
    seqs_p = split_into_sequences(padded.episode_starts, padded.valid)
    assert seqs_p.count == seqs.count  # padding lanes form no sequence
    losses = agent.losses(rollout, seqs, adv, ret)
    losses_p = agent.losses(padded, seqs_p, adv_p, ret_p)
    for key in losses:
        torch.testing.assert_close(losses_p[key], losses[key], rtol=1e-5, atol=1e-6)

    twin = RecurrentPPO(OBS_DIM, config, seed=0, lanes=3)
    twin.load_state_dict(agent.state_dict())
    agent.update(rollout, last_value)
    twin.update(padded, padded_last)
    for a, b in zip(agent.policy.parameters(), twin.policy.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_updates_raise_the_probability_of_queries_with_positive_advantage():
    # The query pays (+1) and not querying costs (-1): a few updates make q = 1 more likely.
    agent = RecurrentPPO(OBS_DIM, small_config(ppo={"lr": 3e-3, "rollout_steps": 16}), seed=0, lanes=8)
    obs = np.zeros((8, OBS_DIM), np.float32)
    p_before = torch.sigmoid(agent.policy(torch.zeros(1, 1, OBS_DIM))[0]).item()
    for _ in range(5):
        rollout = agent.new_rollout()
        while not rollout.full:
            q, logp, v = agent.act(obs)
            reward = np.where(q == 1, 100.0, -100.0)
            rollout.add(obs, q, logp, v, reward, np.ones(8, bool), np.zeros(8, bool), np.ones(8, bool))
            agent.reset_hidden(np.ones(8, bool))
        stats = agent.update(rollout, agent.value(obs))
    p_after = torch.sigmoid(agent.policy(torch.zeros(1, 1, OBS_DIM))[0]).item()
    assert p_after > p_before + 0.2
    assert {"policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction"} <= set(stats)


def test_value_peeks_without_moving_the_memory_and_the_checkpoint_round_trips():
    agent = RecurrentPPO(OBS_DIM, small_config(), seed=0, lanes=4)
    rng = np.random.default_rng(0)
    agent.act(rng.normal(size=(4, OBS_DIM)))
    obs = rng.normal(size=(4, OBS_DIM))
    v = agent.value(obs)
    np.testing.assert_array_equal(agent.value(obs), v)
    copy = RecurrentPPO(OBS_DIM, small_config(), seed=5, lanes=4)
    copy.load_state_dict(agent.state_dict())
    q1, logp1, v1 = agent.act(obs)
    q2, logp2, v2 = copy.act(obs)
    np.testing.assert_array_equal(q1, q2)
    np.testing.assert_array_equal(logp1, logp2)
    np.testing.assert_allclose(v1, v, rtol=1e-6)  # act's value equals the peek from the same memory


def test_decide_is_the_deterministic_act_without_the_value_net():
    rng = np.random.default_rng(3)
    acting = RecurrentPPO(OBS_DIM, small_config(), seed=0, lanes=16)
    deciding = RecurrentPPO(OBS_DIM, small_config(), seed=0, lanes=16)
    value_memory = [h.clone() for h in deciding.hidden[1]]
    for _ in range(12):
        obs = rng.normal(size=(16, OBS_DIM))
        q, _, _ = acting.act(obs, deterministic=True)
        np.testing.assert_array_equal(deciding.decide(obs), q)
    assert all(torch.equal(a, b) for a, b in zip(value_memory, deciding.hidden[1], strict=True))



def _updated(target_kl: float):
    """A fresh agent after one update (2 epochs x 4 minibatches, a large learning rate) at
    ``ppo.target_kl``, and the approx_kl of its policy against the rollout's afterwards."""
    agent = RecurrentPPO(OBS_DIM, small_config(ppo={"lr": 3e-2, "target_kl": target_kl, "rollout_steps": 12}),
                         seed=0, lanes=8)
    rollout = collect(agent, 12, 8, starts_at=[(4, lane) for lane in range(8)])
    last = agent.value(np.zeros((8, OBS_DIM), np.float32))
    stats = agent.update(rollout, last)
    filled = rollout.filled()
    advantages, returns = agent.normalised_advantages(filled, last)
    seqs = split_into_sequences(filled.episode_starts, filled.valid)
    with torch.no_grad():
        after = float(agent.losses(filled, seqs, advantages, returns)["approx_kl"])
    return agent, stats, after


def test_without_a_kl_target_every_epoch_and_minibatch_steps_and_a_loose_target_changes_nothing():
    agent, stats, _ = _updated(0.0)
    assert stats["steps"] == 2 * 4
    loose, loose_stats, _ = _updated(1e9)
    assert loose_stats["steps"] == 8
    for a, b in zip(agent.policy.parameters(), loose.policy.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_a_kl_target_ends_the_update_early_and_keeps_the_policy_nearer_the_rollouts():
    _, free, free_after = _updated(0.0)
    limited, stats, limited_after = _updated(1e-3)
    assert 1 <= stats["steps"] < free["steps"] == 8
    assert limited_after < free_after
    again, again_stats, _ = _updated(1e-3)  # deterministic
    assert again_stats["steps"] == stats["steps"]
    for a, b in zip(limited.policy.parameters(), again.policy.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_target_kl_defaults_to_off_and_refuses_negative_values():
    from peecctl.core.foundation.config import ConfigError, load_config

    assert load_config(None, []).agents.pursuer.ppo.target_kl == 0.0
    with pytest.raises(ConfigError, match="target_kl"):
        load_config(None, ["agents.pursuer.ppo.target_kl=-0.01"])


def _reference_update(agent: RecurrentPPO, rollout: RolloutBuffer, last) -> None:
    """PPO's update written the plain way: one backward through the summed loss per minibatch."""
    filled = rollout.filled()
    advantages, returns = agent.normalised_advantages(filled, last)
    seqs = split_into_sequences(filled.episode_starts, filled.valid)
    for _ in range(agent.cfg.epochs):
        for mb in seqs.minibatches(agent.cfg.minibatches, agent.rng):
            agent.optimizer.zero_grad(set_to_none=True)
            agent.losses(filled, mb, advantages, returns)["loss"].backward()
            torch.nn.utils.clip_grad_norm_(agent.policy.parameters(), agent.cfg.max_grad_norm)
            torch.nn.utils.clip_grad_norm_(agent.value_net.parameters(), agent.cfg.max_grad_norm)
            agent.optimizer.step()


@pytest.mark.parametrize("imitation", [0.0, 0.5])
def test_the_policy_and_value_halves_at_once_give_the_numbers_of_one_backward_through_the_sum(imitation):
    from peecctl.core.foundation.threads import player_threads

    config = small_config(ppo={"imitation": imitation})
    reference = lambda obs: (np.asarray(obs)[..., 0] > 0).astype(np.float32)  # noqa: E731
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with player_threads("cpu") as pool:  # one torch thread per op, in this thread and the pool's
            agents = [RecurrentPPO(OBS_DIM, config, seed=3, lanes=4, reference=reference) for _ in range(3)]
            rollout = collect(agents[0], 12, 4, starts_at=[(0, 0), (5, 1), (8, 2)])
            for other in agents[1:]:
                other.load_state_dict(agents[0].state_dict())  # the rollout's rng and memory too
            last = np.zeros(4, np.float32)
            before = [p.detach().clone() for p in agents[0].policy.parameters()]
            at_once = [agents[0].update(rollout, last, pool) for _ in range(2)][-1]
            in_turn = [agents[1].update(rollout, last) for _ in range(2)][-1]
            _reference_update(agents[2], rollout, last)
            _reference_update(agents[2], rollout, last)
    finally:
        torch.set_num_threads(threads)
    assert at_once == in_turn and at_once["steps"] == 8 and ("imitation" in at_once) == (imitation > 0)
    assert not all(torch.equal(a, b) for a, b in zip(before, agents[0].policy.parameters(), strict=True))
    for net in ("policy", "value_net"):
        for a, b, c in zip(*(getattr(agent, net).parameters() for agent in agents), strict=True):
            assert torch.equal(a, b) and torch.equal(a, c)
