"""P-DQN pursuer: inverted gradients, the max-over-k target, updates, acting, and co-training with it."""


import numpy as np
import pytest
import torch
from agent_helpers import fill, small_config

from peecctl.core.foundation.serialization import pack, unpack
from peecctl.core.learning.agents.pdqn import (
    REPLAY_ACTION_DIM,
    PDQNPlayer,
    RecurrentPDQN,
    invert_gradients,
)
from peecctl.core.learning.agents.replay import SequenceBatch, SequenceReplay
from peecctl.core.learning.training import CoTraining, MemorySink
from tests.hardware import needs_bf16
from tests.training_checks import (
    assert_acts_alike,
    assert_same_parameters,
    comparable,
    resumed_run,
)

OBS_DIM = 6


def replay_with_data(lanes=4, steps=120, seed=0, mean_length=12):
    """``fill``'s numbered episodes with random features, random k and random (u_0, u_1)."""
    plain = SequenceReplay(lanes, OBS_DIM, capacity=10_000)
    fill(plain, steps, seed=seed, mean_length=mean_length)
    rng = np.random.default_rng(seed)
    stored = plain.stored_steps
    state = plain.state_dict()
    state["obs"][:, :, 2:] = rng.normal(size=(stored, lanes, OBS_DIM - 2))
    state["next_obs"][: stored - 1, :, 2:] = state["obs"][1:, :, 2:]
    actions = np.zeros((stored, lanes, REPLAY_ACTION_DIM), np.float32)
    actions[..., 0] = rng.integers(0, 2, size=(stored, lanes))
    actions[..., 1:] = rng.uniform(-1, 1, size=(stored, lanes, 2))
    state["actions"] = actions
    replay = SequenceReplay(lanes, OBS_DIM, capacity=10_000, action_dim=REPLAY_ACTION_DIM)
    replay.load_state_dict(state)
    return replay


def params(module):
    return [p.detach().clone() for p in module.parameters()]


def changed(before, module):
    return any(not torch.equal(a, b) for a, b in zip(before, module.parameters(), strict=True))


# -- inverted gradients -----------------------------------------------------------------------


def test_inverted_gradients_fade_at_the_bounds_and_turn_back_beyond_them():
    u = torch.tensor([-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5])
    up = invert_gradients(torch.full_like(u, -2.0), u)     # the descent step would increase u
    torch.testing.assert_close(up, -2.0 * (1 - u) / 2)
    torch.testing.assert_close(up, torch.tensor([-2.5, -2.0, -1.5, -1.0, -0.5, 0.0, 0.5]))
    down = invert_gradients(torch.full_like(u, 2.0), u)    # ... would decrease u
    torch.testing.assert_close(down, torch.tensor([-0.5, 0.0, 0.5, 1.0, 1.5, 2.0, 2.5]))
    # at a bound, a gradient pointing outward is zero; pointing inward it is whole
    assert up[5] == 0 and down[1] == 0 and up[1] == -2.0 and down[5] == 2.0
    # beyond a bound the step points back inside
    assert up[6] > 0 and down[0] < 0


def test_the_actor_learns_through_the_inverted_gradient():
    agent = RecurrentPDQN(OBS_DIM, small_config(), seed=0)
    batch = agent.sample(replay_with_data())
    agent.actor_loss(batch).backward()
    hooked = [p.grad.clone() for p in agent.actor.parameters()]
    # the same gradient by hand: dLoss/du from the Q head, inverted, pushed through the actor
    agent.actor.zero_grad()
    raw = agent.actor(batch.obs)[0]
    u = raw.detach().requires_grad_(True)
    features = agent.q_net.features(batch.obs)[0].detach()
    loss = -(agent.q_net.q(features, u).sum(-1) * batch.mask).sum() / batch.mask.sum()
    (grad_u,) = torch.autograd.grad(loss, u)
    raw.backward(invert_gradients(grad_u, raw.detach()))
    for a, p in zip(hooked, agent.actor.parameters(), strict=True):
        torch.testing.assert_close(a, p.grad)


def _push_up(agent, obs, optimizer, steps, inverted=True):
    """Minimise -sum(u) (a loss that wants u -> +inf); the largest output seen after each step."""
    highest = []
    for _ in range(steps):
        u = agent.parameters_with_inverted_gradients(obs) if inverted else agent.actor(obs)[0]
        optimizer.zero_grad()
        (-u.sum()).backward()
        optimizer.step()
        with torch.no_grad():
            highest.append(float(agent.actor(obs)[0].max()))
    return np.array(highest)


def test_inverted_gradients_keep_the_parameters_inside_the_bound_under_a_push_to_infinity():
    # one history: each output has its own last-layer row, so plain gradient steps stay inside
    obs = torch.as_tensor(np.random.default_rng(0).normal(size=(1, 1, OBS_DIM)), dtype=torch.float32)
    agent = RecurrentPDQN(OBS_DIM, small_config(), seed=0)
    highest = _push_up(agent, obs, torch.optim.SGD(agent.actor.parameters(), lr=0.1), 300)
    assert highest.max() <= 1.0            # never past the bound on the way
    u = agent.actor(obs)[0].detach()
    assert u.min() > 0.99                  # and pushed right up to it
    # the same push without the inversion runs far out of bounds
    free = RecurrentPDQN(OBS_DIM, small_config(), seed=0)
    assert _push_up(free, obs, torch.optim.SGD(free.actor.parameters(), lr=0.1), 10, inverted=False)[-1] > 2
    # With the learner's own Adam on a replayed batch, momentum and weights shared by many
    # histories overshoot a little, and the inverted gradient pulls the outputs back.
    agent = RecurrentPDQN(OBS_DIM, small_config(memory="none", lr=1e-3), seed=0)
    batch = agent.sample(replay_with_data())
    obs = batch.obs[:, batch.in_episode.all(dim=0)]
    highest = _push_up(agent, obs, agent.actor_optimizer, 300)
    assert highest[-50:].max() < 1.05 and highest.max() < 1.3
    assert float(agent.actor(obs)[0].detach().mean()) > 0.9


# -- the Q target and the Q loss --------------------------------------------------------------


def toy_batch(rewards, terminated, truncated, k):
    """One lane, W = len(rewards) steps, random observations, chosen actions ``k``."""
    width = len(rewards)
    gen = torch.Generator().manual_seed(0)
    actions = torch.zeros(width, 1, REPLAY_ACTION_DIM)
    actions[:, 0, 0] = torch.tensor(k, dtype=torch.float32)
    actions[:, 0, 1:] = torch.rand(width, 2, generator=gen) * 2 - 1
    column = lambda values, dtype: torch.tensor(values, dtype=dtype)[:, None]  # noqa: E731
    return SequenceBatch(
        obs=torch.randn(width, 1, OBS_DIM, generator=gen), actions=actions,
        rewards=column(rewards, torch.float32), next_obs=torch.randn(width, 1, OBS_DIM, generator=gen),
        terminated=column(terminated, torch.bool), truncated=column(truncated, torch.bool),
        mask=torch.ones(width, 1, dtype=torch.bool), in_episode=torch.ones(width, 1, dtype=torch.bool))


def test_the_q_target_takes_the_max_over_the_discrete_actions():
    config = small_config(memory="none", reward_scale=0.01, gamma=0.9)
    agent = RecurrentPDQN(OBS_DIM, config, seed=0)
    last = agent.q_target.head[-1]
    with torch.no_grad():  # Q'(anything) = (Q'_0, Q'_1) = (2, 5)
        last.weight.zero_()
        last.bias.copy_(torch.tensor([2.0, 5.0]))
    batch = toy_batch(rewards=[100.0, -10.0, 50.0], terminated=[False, False, True],
                      truncated=[False, True, False], k=[0, 0, 1])
    y = agent.compute_targets(batch)[:, 0]
    # 0.01 * r + 0.9 * max(2, 5), except the terminated last step: reward alone
    torch.testing.assert_close(y, torch.tensor([1.0 + 4.5, -0.1 + 4.5, 0.5]))
    with torch.no_grad():
        last.bias.copy_(torch.tensor([7.0, -1.0]))
    torch.testing.assert_close(agent.compute_targets(batch)[:, 0], torch.tensor([1.0 + 6.3, -0.1 + 6.3, 0.5]))


def _manual_target(agent, batch, k, b):
    """scale * r_k + gamma * (1 - terminated_k) * max_j Q'(obs_0..obs_k, next_obs_k; x'(that history))_j."""
    history = torch.cat([batch.obs[: k + 1, b : b + 1], batch.next_obs[k : k + 1, b : b + 1]])
    with torch.no_grad():
        u = agent.actor_target(history)[0].clamp(-1, 1)
        q = agent.q_target(history, u)[0][-1, 0]  # (2,)
    bootstrap = 1.0 - batch.terminated[k, b].float()
    return agent.config.reward_scale * batch.rewards[k, b] + agent.config.gamma * bootstrap * q.max(), q


def test_the_target_reads_the_next_step_history_whatever_k_was_chosen():
    agent = RecurrentPDQN(OBS_DIM, small_config(), seed=0)
    batch = agent.sample(replay_with_data(mean_length=1000))
    y = agent.compute_targets(batch)
    b = int(torch.nonzero(batch.in_episode.all(dim=0))[0])  # a sequence with no padding
    for k in (0, 3, batch.obs.shape[0] - 1):
        expected, _ = _manual_target(agent, batch, k, b)
        torch.testing.assert_close(y[k, b], expected, rtol=1e-5, atol=1e-6)
    flipped = SequenceBatch(**{**vars(batch), "actions": batch.actions.clone()})
    flipped.actions[..., 0] = 1 - flipped.actions[..., 0]
    torch.testing.assert_close(agent.compute_targets(flipped), y)


def test_the_q_loss_regresses_the_chosen_discrete_action_on_trained_steps():
    agent = RecurrentPDQN(OBS_DIM, small_config(), seed=0)
    batch = agent.sample(replay_with_data())
    y = agent.compute_targets(batch)
    with torch.no_grad():
        q = agent.q_net(batch.obs, batch.actions[..., 1:])[0]
    k = batch.actions[..., 0].long()
    chosen = torch.where(k == 1, q[..., 1], q[..., 0])
    expected = ((chosen - y) ** 2)[batch.mask].mean()
    torch.testing.assert_close(agent.q_loss(batch, y), expected)
    padded = torch.where(batch.mask, y, torch.full_like(y, 1e6))  # padding and burn-in never count
    torch.testing.assert_close(agent.q_loss(batch, padded), expected)


# -- updates, acting, checkpoints of the learner ----------------------------------------------


def test_updates_change_both_networks_and_lower_the_q_loss_on_a_fixed_batch():
    agent = RecurrentPDQN(OBS_DIM, small_config(lr=1e-3), seed=0)
    batch = agent.sample(replay_with_data())
    before = agent.q_loss(batch, agent.compute_targets(batch)).item()
    actor, q_net, target = params(agent.actor), params(agent.q_net), params(agent.q_target)
    for _ in range(8):
        stats = agent.update(batch)
    assert set(stats) == {"q_loss", "actor_loss", "target_mean"} and agent.updates == 8
    assert changed(actor, agent.actor) and changed(q_net, agent.q_net) and changed(target, agent.q_target)
    assert agent.q_loss(batch, agent.compute_targets(batch)).item() < 0.5 * before


@needs_bf16
def test_memory_none_and_bf16_learn_through_the_same_interface():
    replay = replay_with_data()
    agent = RecurrentPDQN(OBS_DIM, small_config(memory="none", amp="bf16"), seed=0, lanes=2)
    batch = agent.sample(replay)
    assert batch.obs.shape[0] == agent.td3.sequence_length  # no burn-in without memory
    stats = [agent.update(batch) for _ in range(3)]
    assert all(np.isfinite(s["q_loss"]) and np.isfinite(s["actor_loss"]) for s in stats)
    assert agent.act(np.zeros((2, OBS_DIM)))[0].shape == (2,)


def test_greedy_acting_is_argmax_q_with_clipped_parameters_and_exploration_is_seeded():
    config = small_config()
    agent = RecurrentPDQN(OBS_DIM, config, seed=1, lanes=256)
    probe = RecurrentPDQN(OBS_DIM, config, seed=1, lanes=256)
    obs = np.random.default_rng(0).normal(size=(256, OBS_DIM)) * 3
    steer, k, u = agent.act(obs, explore=False)
    assert steer.shape == k.shape == (256,) and u.shape == (256, 2)
    assert steer.dtype == np.float32 and k.dtype == np.int64 and set(np.unique(k)) <= {0, 1}
    with torch.no_grad():
        x = torch.as_tensor(obs, dtype=torch.float32)[None]
        raw = probe.actor(x)[0].clamp(-1, 1)
        q = probe.q_net(x, raw)[0][0]
    np.testing.assert_array_equal(u, raw[0].numpy())
    np.testing.assert_array_equal(k, q.argmax(-1).numpy())
    np.testing.assert_array_equal(steer, u[np.arange(256), k])
    # exploration: noise on u (std parameter_noise), epsilon random k; same seed, same draws
    a, b = RecurrentPDQN(OBS_DIM, config, seed=1, lanes=256), RecurrentPDQN(OBS_DIM, config, seed=1, lanes=256)
    noisy = a.act(obs, explore=True, epsilon=0.0)
    np.testing.assert_array_equal(noisy[1], k)
    inside = np.abs(u) < 0.7
    assert 0.08 < np.std((noisy[2] - u)[inside]) < 0.12 and np.abs(noisy[2]).max() <= 1
    for x, y in zip(b.act(obs, explore=True, epsilon=0.0), noisy, strict=True):
        np.testing.assert_array_equal(x, y)
    random_k = RecurrentPDQN(OBS_DIM, config, seed=1, lanes=256).act(obs, explore=True, epsilon=1.0)[1]
    assert 0.35 < random_k.mean() < 0.65
    steer, k, u = RecurrentPDQN(OBS_DIM, config, seed=1, lanes=256).act(obs, uniform=True)
    assert u.min() < -0.9 and u.max() > 0.9 and abs(u.mean()) < 0.15 and 0.35 < k.mean() < 0.65


def test_state_dict_round_trip_gives_identical_actions_and_updates():
    config = small_config()
    replay = replay_with_data()
    agent = RecurrentPDQN(OBS_DIM, config, seed=0, lanes=3)
    agent.update(agent.sample(replay))
    rng = np.random.default_rng(0)
    agent.act(rng.normal(size=(3, OBS_DIM)), epsilon=0.5)
    copy = RecurrentPDQN(OBS_DIM, config, seed=99, lanes=3)
    copy.load_state_dict(unpack(pack(agent.state_dict())))
    obs = rng.normal(size=(3, OBS_DIM))
    for x, y in zip(agent.act(obs, epsilon=0.5), copy.act(obs, epsilon=0.5), strict=True):
        np.testing.assert_array_equal(x, y)
    assert agent.update(agent.sample(replay)) == copy.update(copy.sample(replay))
    saved = agent.acting_state()
    expected = agent.act(obs, explore=False)
    agent.reset_hidden(np.ones(7, bool))  # validation on 7 lanes of their own
    agent.act(np.zeros((7, OBS_DIM)))
    agent.restore_acting_state(saved)
    for x, y in zip(agent.act(obs, explore=False), expected, strict=True):
        np.testing.assert_array_equal(x, y)


def test_reset_hidden_gives_a_lane_both_memories_of_a_fresh_episode():
    config = small_config()
    agent, fresh = RecurrentPDQN(OBS_DIM, config, seed=3, lanes=2), RecurrentPDQN(OBS_DIM, config, seed=3, lanes=2)
    rng = np.random.default_rng(0)
    for _ in range(5):
        agent.act(rng.normal(size=(2, OBS_DIM)), explore=False)
    agent.reset_hidden(np.array([True, False]))
    obs = rng.normal(size=(2, OBS_DIM))
    _, _, a = agent.act(obs, explore=False)
    _, _, b = fresh.act(obs, explore=False)
    np.testing.assert_allclose(a[0], b[0], atol=1e-6)
    assert np.abs(a[1] - b[1]).max() > 1e-5
    for mine, new in zip(agent.q_hidden, fresh.q_hidden, strict=True):  # the Q network's memory too
        torch.testing.assert_close(mine[:, 0], new[:, 0], rtol=0, atol=1e-6)
        assert (mine[:, 1] - new[:, 1]).abs().max() > 1e-5


# -- the player -------------------------------------------------------------------------------


def test_the_player_decays_epsilon_and_stores_k_with_both_parameters(tiny_config):
    config = tiny_config("method.name=pdqn", "agents.pursuer.pdqn.epsilon_decay_steps=100",
                         "agents.pursuer.pdqn.epsilon_end=0.1")
    with pytest.raises(ValueError):
        PDQNPlayer("evader", config)
    player = PDQNPlayer("pursuer", config, lanes=3)
    player.explore = True
    assert player.epsilon == 1.0
    obs = np.random.default_rng(0).normal(size=(3, player.obs_dim)).astype(np.float32)
    steer, q = player.act(obs, deterministic=False)
    valid = np.array([True, True, False])
    player.observe(obs, steer, q, np.zeros(3), obs, np.zeros(3, bool), np.zeros(3, bool), np.ones(3, bool), valid)
    stored = player.replay.actions[0]
    np.testing.assert_array_equal(stored[:, 0], q)
    np.testing.assert_array_equal(stored[[0, 1, 2], 1 + q], steer)
    assert player.transitions == 2
    player.transitions = 50
    assert player.epsilon == pytest.approx(0.55)
    player.transitions = 1000
    assert player.epsilon == pytest.approx(0.1)


def test_a_tiny_pdqn_run_trains_validates_and_logs_its_losses(tiny_config):
    trainer = CoTraining(tiny_config("method.name=pdqn", episodes=16))
    assert isinstance(trainer.pursuer, PDQNPlayer)
    before = params(trainer.pursuer.pdqn.actor) + params(trainer.pursuer.pdqn.q_net)
    sink = MemorySink()
    trainer.run(sink)
    assert trainer.episodes_done == 16 and trainer.validations == 2
    assert len(sink.curve("validation/P_win")) == 3
    keys = {r["key"] for r in sink.rows}
    assert {"train/pursuer/pdqn/q_loss", "train/pursuer/pdqn/actor_loss"} <= keys
    pdqn = trainer.pursuer.pdqn
    assert trainer.pursuer.pdqn_updates == pdqn.updates == (trainer.pursuer.transitions - 300) // 16
    after = [*pdqn.actor.parameters(), *pdqn.q_net.parameters()]
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
    assert sum(sink.curve("validation/queries")) > 0 or sum(sink.curve("train/queries")) > 0


def test_the_same_seed_gives_the_same_rows(tiny_config):
    a, b, c = MemorySink(), MemorySink(), MemorySink()
    CoTraining(tiny_config("method.name=pdqn", episodes=8)).run(a)
    CoTraining(tiny_config("method.name=pdqn", episodes=8)).run(b)
    CoTraining(tiny_config("method.name=pdqn", "training.seed=1", episodes=8)).run(c)
    assert comparable(a.rows) == comparable(b.rows)
    assert comparable(c.rows) != comparable(a.rows)


def test_resume_from_a_mid_run_state_matches_the_uninterrupted_run(tiny_config):
    uninterrupted, first, resumed = resumed_run(tiny_config("method.name=pdqn", episodes=16), steps=150)
    assert 8 <= first.episodes_done < 16 and first.pursuer.pdqn_updates > 0
    assert_same_parameters(uninterrupted.pursuer.pdqn.actor, resumed.pursuer.pdqn.actor)
    assert_same_parameters(uninterrupted.pursuer.pdqn.q_net, resumed.pursuer.pdqn.q_net)

def test_a_policy_checkpoint_holds_the_acting_networks_and_acts_as_the_trained_pursuer(tiny_config):
    from peecctl.core.experiments.evaluation import load_players

    config = tiny_config("method.name=pdqn", episodes=8)
    trainer = CoTraining(config)
    trainer.run(MemorySink())
    assert trainer.pursuer.pdqn_updates > 0
    policy = unpack(pack(trainer.policy_state_dict()))
    assert set(policy["players"]["pursuer"]) == {"pdqn", "opponent_model"}
    assert set(policy["players"]["pursuer"]["pdqn"]) == {"actor", "q_net"}  # no targets, optimisers, replay
    players = load_players(config, policy)
    assert isinstance(players["pursuer"], PDQNPlayer) and players["pursuer"].replay is None
    assert_acts_alike(trainer.pursuer, players["pursuer"])
