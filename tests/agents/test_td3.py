"""Recurrent TD3: the critic step, the policy delay, the bootstrap, the acting memory, checkpoints."""

import dataclasses

import numpy as np
import pytest
import torch
from agent_helpers import fill, small_config

from peecctl.core.learning.agents.replay import SequenceReplay
from peecctl.core.learning.agents.td3 import RecurrentTD3
from tests.hardware import needs_bf16

OBS_DIM = 6


def replay_with_data(lanes=4, steps=120, seed=0, mean_length=12):
    replay = SequenceReplay(lanes, OBS_DIM, capacity=10_000)
    fill(replay, steps, seed=seed, mean_length=mean_length)
    rng = np.random.default_rng(seed)
    # Informative observations: random features besides the episode counters.
    stored = replay.stored_steps
    replay.obs[:stored, :, 2:] = rng.normal(size=(stored, lanes, OBS_DIM - 2))
    replay.next_obs[:stored - 1, :, 2:] = replay.obs[1:stored, :, 2:]
    return replay


def params(module):
    return [p.detach().clone() for p in module.parameters()]


def changed(before, module):
    return any(not torch.equal(a, b) for a, b in zip(before, module.parameters(), strict=True))


def test_one_update_lowers_the_critic_td_error_on_a_fixed_batch():
    agent = RecurrentTD3(OBS_DIM, small_config(lr=1e-3), seed=0)
    batch = agent.sample(replay_with_data())
    targets = agent.compute_targets(batch)
    before = agent.critic_loss(batch, targets).item()
    agent.update(batch)
    after = agent.critic_loss(batch, targets).item()
    assert after < 0.95 * before


def test_the_actor_and_the_targets_move_only_on_every_fifth_update():
    agent = RecurrentTD3(OBS_DIM, small_config(), seed=0)
    assert agent.cfg.policy_delay == 5
    batch = agent.sample(replay_with_data())
    for call in range(1, 11):
        actor, target, critic = params(agent.actor), params(agent.critic1_target), params(agent.critic1)
        stats = agent.update(batch)
        assert changed(critic, agent.critic1)                      # the critics learn every time
        delayed = call % 5 == 0
        assert ("actor_loss" in stats) is delayed
        assert changed(actor, agent.actor) is delayed
        assert changed(target, agent.critic1_target) is delayed
    assert agent.updates == 10


def test_bootstrap_on_the_time_limit_not_on_capture_or_shot():
    agent = RecurrentTD3(OBS_DIM, small_config(td3={"policy_noise": 0.0}), seed=0)
    batch = agent.sample(replay_with_data())
    batch.terminated[:] = False
    batch.truncated[:] = False
    batch.terminated[:, :8] = True   # capture or shot: the target is the reward alone
    batch.truncated[:, 8:16] = True  # time limit: the target bootstraps like any other step
    y = agent.compute_targets(batch)
    scaled = agent.config.reward_scale * batch.rewards
    torch.testing.assert_close(y[:, :8], scaled[:, :8])
    running = agent.compute_targets(_with(batch, truncated=torch.zeros_like(batch.truncated)))
    torch.testing.assert_close(y[:, 8:16], running[:, 8:16])
    assert (y[:, 8:16] - scaled[:, 8:16]).abs().min() > 0


def _with(batch, **changes):
    return dataclasses.replace(batch, **changes)


def _manual_target(agent, batch, k, b):
    """r_k + gamma * (1 - terminated_k) * min_i Q_i'(obs_0..obs_k, next_obs_k; pi'(that history))."""
    history = torch.cat([batch.obs[: k + 1, b : b + 1], batch.next_obs[k : k + 1, b : b + 1]])
    with torch.no_grad():
        a = torch.tanh(agent.actor_target(history)[0][-1:])
        actions = torch.cat([batch.actions[: k + 1, b : b + 1], a])
        q1 = agent.critic1_target(history, actions)[0][-1]
        q2 = agent.critic2_target(history, actions)[0][-1]
    bootstrap = 1.0 - batch.terminated[k, b].float()
    return agent.config.reward_scale * batch.rewards[k, b] + agent.config.gamma * bootstrap * torch.min(q1, q2)[0]


def test_the_target_reads_the_next_step_history():
    agent = RecurrentTD3(OBS_DIM, small_config(td3={"policy_noise": 0.0}), seed=0)
    batch = agent.sample(replay_with_data(mean_length=1000))
    y = agent.compute_targets(batch)
    b = int(torch.nonzero(batch.in_episode.all(dim=0))[0])  # a sequence with no padding
    for k in (0, 3, batch.obs.shape[0] - 1):
        torch.testing.assert_close(y[k, b], _manual_target(agent, batch, k, b), rtol=1e-5, atol=1e-6)
    # At an episode's last step (here a time limit, which bootstraps) the next history ends
    # with that episode's final observation, not with the next episode's first one.
    batch = agent.sample(replay_with_data(mean_length=10))
    cut = torch.nonzero(~batch.in_episode[-1] & batch.in_episode[0]).flatten()
    b = int(cut[0])
    k = int(batch.in_episode[:, b].sum()) - 1
    batch.terminated[k, b], batch.truncated[k, b] = False, True
    batch.next_obs[k, b] += 0.5  # make sure it differs from the row after it
    y = agent.compute_targets(batch)
    torch.testing.assert_close(y[k, b], _manual_target(agent, batch, k, b), rtol=1e-5, atol=1e-6)


def test_padding_steps_do_not_change_the_critic_loss():
    agent = RecurrentTD3(OBS_DIM, small_config(), seed=0)
    batch = agent.sample(replay_with_data())
    y = agent.compute_targets(batch)
    loss = agent.critic_loss(batch, y)
    garbage = _with(batch, rewards=torch.where(batch.mask, batch.rewards, torch.full_like(batch.rewards, 1e6)))
    torch.testing.assert_close(agent.critic_loss(garbage, torch.where(batch.mask, y, 1e6)), loss)


def test_reset_hidden_gives_a_lane_the_memory_of_a_fresh_episode():
    config = small_config()
    agent, fresh = RecurrentTD3(OBS_DIM, config, seed=3, lanes=2), RecurrentTD3(OBS_DIM, config, seed=3, lanes=2)
    rng = np.random.default_rng(0)
    for _ in range(5):
        agent.act(rng.normal(size=(2, OBS_DIM)), explore=False)
    obs = rng.normal(size=(2, OBS_DIM))
    with torch.no_grad():
        leaked = agent.actor(torch.as_tensor(obs, dtype=torch.float32)[None], agent.hidden)[0]
    agent.reset_hidden(np.array([True, False]))
    a = agent.act(obs, explore=False)
    b = fresh.act(obs, explore=False)
    assert a[0] == pytest.approx(b[0], abs=1e-6)           # lane 0: as a new episode
    assert abs(a[1] - b[1]) > 1e-5                          # lane 1 kept its history
    assert abs(np.tanh(float(leaked[0, 0, 0])) - b[0]) > 1e-5  # without the reset it would differ


def test_actions_are_in_bounds_seeded_and_the_warm_up_is_uniform():
    config = small_config()
    a, b = RecurrentTD3(OBS_DIM, config, seed=1, lanes=256), RecurrentTD3(OBS_DIM, config, seed=1, lanes=256)
    obs = np.random.default_rng(0).normal(size=(256, OBS_DIM))
    x, y = a.act(obs), b.act(obs)
    np.testing.assert_array_equal(x, y)
    assert x.shape == (256,) and x.dtype == np.float32 and np.abs(x).max() <= 1.0
    greedy = RecurrentTD3(OBS_DIM, config, seed=1, lanes=256).act(obs, explore=False)
    assert 0.07 < np.std(x - greedy) < 0.13  # exploration noise 0.1 (before clipping)
    u = a.act(obs, uniform=True)
    assert u.min() < -0.9 and u.max() > 0.9 and abs(u.mean()) < 0.15


def test_state_dict_round_trip_gives_identical_actions_and_updates():
    config = small_config()
    replay = replay_with_data()
    agent = RecurrentTD3(OBS_DIM, config, seed=0, lanes=3)
    for _ in range(3):
        agent.update(agent.sample(replay))
    rng = np.random.default_rng(0)
    agent.act(rng.normal(size=(3, OBS_DIM)))
    state = agent.state_dict()
    copy = RecurrentTD3(OBS_DIM, config, seed=99, lanes=3)
    copy.load_state_dict(state)
    obs = rng.normal(size=(3, OBS_DIM))
    np.testing.assert_array_equal(agent.act(obs), copy.act(obs))
    s1, s2 = agent.update(agent.sample(replay)), copy.update(copy.sample(replay))
    assert s1 == s2
    np.testing.assert_array_equal(agent.act(obs, explore=False), copy.act(obs, explore=False))


def test_acting_state_sets_the_training_memory_aside_and_back():
    agent = RecurrentTD3(OBS_DIM, small_config(), seed=0, lanes=4)
    obs = np.random.default_rng(0).normal(size=(4, OBS_DIM))
    agent.act(obs)
    saved = agent.acting_state()
    expected = RecurrentTD3(OBS_DIM, small_config(), seed=0, lanes=4)
    expected.load_state_dict(agent.state_dict())
    agent.reset_hidden(np.ones(7, bool))  # validation on 7 lanes
    agent.act(np.zeros((7, OBS_DIM)))
    agent.restore_acting_state(saved)
    np.testing.assert_array_equal(agent.act(obs), expected.act(obs))


def test_memory_none_learns_through_the_same_interface():
    agent = RecurrentTD3(OBS_DIM, small_config(memory="none"), seed=0, lanes=2)
    batch = agent.sample(replay_with_data())
    assert batch.obs.shape[0] == agent.cfg.sequence_length  # no burn-in without memory
    for _ in range(5):
        stats = agent.update(batch)
    assert np.isfinite(stats["critic_loss"]) and "actor_loss" in stats
    assert agent.act(np.zeros((2, OBS_DIM))).shape == (2,)


@needs_bf16
def test_bf16_autocast_update_runs_and_stays_close_to_fp32():
    replay = replay_with_data()
    fp32 = RecurrentTD3(OBS_DIM, small_config(amp="off"), seed=0)
    bf16 = RecurrentTD3(OBS_DIM, small_config(amp="bf16"), seed=0)
    batch = fp32.sample(replay)
    a, b = fp32.update(batch), bf16.update(batch)
    assert b["critic_loss"] == pytest.approx(a["critic_loss"], rel=0.05)


@pytest.mark.parametrize("penalty", [1.0, 0.0])
def test_the_saturation_penalty_pulls_a_saturated_actor_back_into_the_range_of_tanh(penalty):
    config = small_config(lr=1e-2)
    config = dataclasses.replace(config, td3=dataclasses.replace(config.td3, preactivation_penalty=penalty, policy_delay=1))
    agent = RecurrentTD3(OBS_DIM, config, seed=0)
    with torch.no_grad():
        agent.actor.head[-1].bias.fill_(8.0)  # pre-tanh outputs about 8: tanh' = 5e-7, no gradient from Q
    batch = agent.sample(replay_with_data())
    pre = lambda: agent.actor(batch.obs)[0].detach().abs().mean().item()  # noqa: E731
    assert pre() > 7
    for _ in range(40):
        stats = agent.update(batch)
    if penalty:
        assert pre() < 3.0 and stats["actor_saturation"] < 1.0
    else:
        assert pre() > 7  # without the penalty the saturated actor stays where it is


def test_the_saturation_penalty_is_zero_inside_the_margin():
    from peecctl.core.learning.agents.td3 import SATURATION_MARGIN, saturation_penalty

    pre = torch.tensor([-4.0, -2.5, 0.0, 1.0, 2.5, 3.0])
    expected = torch.tensor([(4.0 - SATURATION_MARGIN) ** 2, 0, 0, 0, 0, (3.0 - SATURATION_MARGIN) ** 2])
    assert torch.allclose(saturation_penalty(pre), expected)
