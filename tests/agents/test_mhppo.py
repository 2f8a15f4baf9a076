"""MultiHead PPO: the squashed Gaussian, both ratio modes by hand, acting, updates, and the pursuer in co-training."""

import dataclasses

import numpy as np
import pytest
import torch
from agent_helpers import small_config

from peecctl.core.foundation.serialization import pack, unpack
from peecctl.core.learning.agents.mhppo import (
    MultiHeadPPO,
    MultiHeadPPOPlayer,
    gaussian_entropy,
    squashed_gaussian_log_prob,
)
from peecctl.core.learning.agents.networks import bf16_runs
from peecctl.core.learning.agents.ppo import bernoulli_log_prob
from peecctl.core.learning.agents.replay import split_into_sequences
from peecctl.core.learning.methods import build_pursuer
from peecctl.core.learning.training import CoTraining, MemorySink
from tests.training_checks import (
    assert_same_parameters,
    comparable,
    resumed_run,
)

OBS_DIM = 5


def mh_config(ratio="joint", log_std_init=-0.5, **changes):
    config = small_config(**changes)
    return dataclasses.replace(config, mhppo=dataclasses.replace(config.mhppo, ratio=ratio, log_std_init=log_std_init))


# -- the squashed Gaussian and the clipped losses, by hand --------------------------------------

def test_squashed_gaussian_log_prob_matches_torch_distributions():
    from torch.distributions import Normal, TanhTransform, TransformedDistribution

    x = torch.tensor([-2.5, -1.0, -0.3, 0.0, 0.4, 1.2, 2.0], dtype=torch.float64)
    mean = torch.tensor([0.1, -0.5, 0.0, 0.3, 0.4, 1.0, -1.0], dtype=torch.float64)
    for log_std in (-1.5, -0.5, 0.7):
        log_std_t = torch.tensor(log_std, dtype=torch.float64)
        dist = TransformedDistribution(Normal(mean, log_std_t.exp()), [TanhTransform()])
        torch.testing.assert_close(squashed_gaussian_log_prob(x, mean, log_std_t), dist.log_prob(torch.tanh(x)),
                                   rtol=1e-9, atol=1e-9)
    # Far in the tails, where tanh(x) rounds to +-1 and atanh(u) is infinite, it stays finite.
    far = squashed_gaussian_log_prob(torch.tensor([-30.0, 30.0]), torch.zeros(2), torch.tensor(0.0))
    assert torch.isfinite(far).all()
    # Pre-squash entropy: 0.5 log(2 pi e) + log sigma.
    torch.testing.assert_close(gaussian_entropy(torch.tensor(0.3)), Normal(0.0, np.exp(0.3)).entropy())


def test_clipped_loss_matches_the_hand_computation_in_both_ratio_modes():
    # Two steps, clip 0.2 (plus one padded step with a huge ratio and advantage):
    #   step 0: r_q = 1.5, r_u = 0.9, A = +1;  step 1: r_q = 0.5, r_u = 1.4, A = -2.
    # joint:    r = 1.35 -> min(1.35, 1.2) = 1.2;  r = 0.7 -> min(-1.4, 0.8 * -2) = -1.6
    #           loss = -(1.2 - 1.6) / 2 = 0.2
    # separate: q: min(1.5, 1.2) = 1.2, min(-1.0, -1.6) = -1.6 -> 0.2
    #           u: min(0.9, 0.9) = 0.9, min(-2.8, 1.2 * -2) = -2.8 -> -(0.9 - 2.8) / 2 = 0.95;  sum 1.15
    old_q = torch.log(torch.tensor([0.2, 0.6, 0.5]))
    old_u = torch.tensor([-1.0, 0.3, -4.0])
    logp_q = old_q + torch.log(torch.tensor([1.5, 0.5, 50.0]))
    logp_u = old_u + torch.log(torch.tensor([0.9, 1.4, 50.0]))
    adv = torch.tensor([1.0, -2.0, 100.0])
    mask = torch.tensor([True, True, False])
    expected = {"joint": 0.2, "separate": 1.15}
    for ratio, value in expected.items():
        agent = MultiHeadPPO(OBS_DIM, mh_config(ratio), seed=0)
        loss = agent.policy_loss(logp_q, logp_u, old_q, old_u, adv, mask)
        assert float(loss) == pytest.approx(value, abs=1e-6), ratio


# -- acting ----------------------------------------------------------------------------------------

def test_deterministic_act_is_tanh_mean_and_logit_sign_on_the_actor_alone():
    rng = np.random.default_rng(0)
    acting = MultiHeadPPO(OBS_DIM, mh_config(log_std_init=-0.5), seed=0, lanes=64)
    deciding = MultiHeadPPO(OBS_DIM, mh_config(log_std_init=-0.5), seed=0, lanes=64)
    with torch.no_grad():  # make both heads large, so u saturates and q takes both values
        for agent in (acting, deciding):
            agent.policy.steer_head.weight.mul_(200.0)
            agent.policy.query_head.weight.mul_(200.0)
    value_memory = [h.clone() for h in deciding.hidden[1]]
    for _ in range(5):
        obs = rng.normal(size=(64, OBS_DIM)) * 10
        steer, q, pre, _, _, _ = acting.act(obs, deterministic=True)
        steer_d, q_d = deciding.decide(obs)
        assert steer_d.dtype == np.float32 and q_d.dtype == np.int64
        assert (np.abs(steer_d) <= 1.0).all() and set(np.unique(q_d)) == {0, 1}
        np.testing.assert_array_equal(steer_d, steer)
        np.testing.assert_array_equal(q_d, q)
        np.testing.assert_allclose(steer, np.tanh(pre), rtol=1e-6)
    assert np.abs(steer_d).max() > 0.99  # saturated, still inside [-1, 1]
    assert all(torch.equal(a, b) for a, b in zip(value_memory, deciding.hidden[1], strict=True))
    if bf16_runs("cpu"):  # an evaluation in bf16 (evaluation.amp = auto on a CPU that runs bf16 LSTMs)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            steer_bf, q_bf = deciding.decide(obs)
        assert steer_bf.dtype == np.float32 and (np.abs(steer_bf) <= 1.0).all() and set(np.unique(q_bf)) <= {0, 1}


def test_sampled_actions_follow_both_heads_and_store_their_log_probabilities():
    agent = MultiHeadPPO(OBS_DIM, mh_config(log_std_init=-0.7), seed=0, lanes=4000)
    obs = np.zeros((4000, OBS_DIM), np.float32)
    steer, q, pre, logp_q, logp_u, value = agent.act(obs)
    logit, mean, _ = agent.policy(torch.zeros(1, 1, OBS_DIM))
    p1, m, std = torch.sigmoid(logit).item(), mean.item(), np.exp(-0.7)
    assert q.mean() == pytest.approx(p1, abs=0.03) and set(np.unique(q)) <= {0, 1}
    assert pre.mean() == pytest.approx(m, abs=0.03) and pre.std() == pytest.approx(std, rel=0.05)
    assert (np.abs(steer) <= 1.0).all()
    np.testing.assert_allclose(steer, np.tanh(pre), rtol=1e-6)
    np.testing.assert_allclose(logp_q, np.where(q == 1, np.log(p1), np.log(1 - p1)), rtol=1e-5)
    normal = -0.5 * ((pre - m) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    np.testing.assert_allclose(logp_u, normal - np.log(1 - np.tanh(pre.astype(np.float64)) ** 2), rtol=1e-4, atol=1e-4)
    assert value.shape == (4000,)


# -- updates ---------------------------------------------------------------------------------------

def collect(agent: MultiHeadPPO, steps: int, lanes: int, seed=0, starts_at=(), reward=None):
    """A rollout acted by ``agent``; episodes start in the lanes and steps of ``starts_at``."""
    rng = np.random.default_rng(seed)
    rollout = agent.new_rollout(steps)
    for t in range(steps):
        starts = np.zeros(lanes, bool)
        for step, lane in starts_at:
            starts[lane] |= step == t
        agent.reset_hidden(starts)
        obs = rng.normal(size=(lanes, OBS_DIM)).astype(np.float32)
        steer, q, pre, logp_q, logp_u, value = agent.act(obs)
        terminated = np.zeros(lanes, bool)
        for step, lane in starts_at:
            terminated[lane] |= step == t + 1
        r = rng.normal(size=lanes) if reward is None else reward(steer, q)
        rollout.add(obs, q, logp_q, value, r, terminated, np.zeros(lanes, bool), starts,
                    pre_steer=pre, steer_logp=logp_u)
    return rollout


def test_the_update_recomputes_both_heads_log_probabilities_across_episode_starts():
    agent = MultiHeadPPO(OBS_DIM, mh_config(), seed=0, lanes=3)
    for _ in range(4):  # the rollout begins mid-episode, from a non-zero memory
        agent.act(np.random.default_rng(1).normal(size=(3, OBS_DIM)))
    rollout = collect(agent, steps=12, lanes=3, starts_at=[(4, 0), (9, 0), (7, 2)])
    seqs = split_into_sequences(rollout.episode_starts, rollout.valid)
    logits, means, values = agent.evaluate(rollout.filled(), seqs)
    mask = torch.as_tensor(seqs.mask)
    logp_q = bernoulli_log_prob(logits, torch.as_tensor(seqs.take(rollout.actions)))
    logp_u = squashed_gaussian_log_prob(torch.as_tensor(seqs.take(rollout.pre_steer)), means, agent.policy.log_std)
    for got, stored in ((logp_q, rollout.logp), (logp_u, rollout.steer_logp), (values, rollout.values)):
        torch.testing.assert_close(got.detach()[mask], torch.as_tensor(seqs.take(stored))[mask], atol=1e-5, rtol=0)
    # At the first epoch every ratio is 1, in both modes.
    stats = agent.losses(rollout.filled(), seqs, *agent.normalised_advantages(rollout, np.zeros(3, np.float32)))
    assert float(stats["approx_kl"]) == pytest.approx(0.0, abs=1e-6) and float(stats["clip_fraction"]) == 0.0


@pytest.mark.parametrize("ratio", ["joint", "separate"])
def test_updates_change_the_parameters_and_lower_the_loss_on_a_fixed_rollout(ratio):
    agent = MultiHeadPPO(OBS_DIM, mh_config(ratio, ppo={"lr": 1e-3, "minibatches": 2}), seed=0, lanes=6)
    rewards = np.random.default_rng(7)
    rollout = collect(agent, steps=20, lanes=6, starts_at=[(8, 0), (13, 3)],
                      reward=lambda steer, q: 100.0 * rewards.normal(size=6))  # x reward_scale: order 1
    last_value = agent.value(np.zeros((6, OBS_DIM), np.float32))
    fixed = rollout.filled()
    seqs = split_into_sequences(fixed.episode_starts, fixed.valid)
    adv, ret = agent.normalised_advantages(fixed, last_value)
    def losses():
        return {k: float(v.detach()) for k, v in agent.losses(fixed, seqs, adv, ret).items()}

    first = losses()
    assert first["policy_loss"] == pytest.approx(0.0, abs=1e-6)  # ratio 1, normalised advantages: -mean(A) = 0
    before = [p.detach().clone() for p in [*agent.policy.parameters(), *agent.value_net.parameters()]]
    for _ in range(16):
        stats = agent.update(rollout, last_value)
    last = losses()
    after = [*agent.policy.parameters(), *agent.value_net.parameters()]
    assert all(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
    assert last["loss"] < first["loss"] - 0.1  # measured 1.276 -> 1.10 in both modes
    assert last["policy_loss"] < -0.02 and last["value_loss"] < first["value_loss"] - 0.1
    assert {"policy_loss", "value_loss", "entropy_query", "entropy_steer", "approx_kl", "log_std"} <= set(stats)


def test_updates_move_both_heads_towards_the_rewarded_action():
    # One-step episodes paying for querying and for steering right: P(q = 1) and the mean rise.
    agent = MultiHeadPPO(OBS_DIM, mh_config(ppo={"lr": 3e-3, "rollout_steps": 16}), seed=0, lanes=8)
    zero = torch.zeros(1, 1, OBS_DIM)
    logit0, mean0, _ = agent.policy(zero)
    obs = np.zeros((8, OBS_DIM), np.float32)
    for _ in range(5):
        rollout = agent.new_rollout()
        while not rollout.full:
            steer, q, pre, logp_q, logp_u, v = agent.act(obs)
            reward = 100.0 * (q - 0.5) + 100.0 * steer
            rollout.add(obs, q, logp_q, v, reward, np.ones(8, bool), np.zeros(8, bool), np.ones(8, bool),
                        pre_steer=pre, steer_logp=logp_u)
            agent.reset_hidden(np.ones(8, bool))
        agent.update(rollout, agent.value(obs))
    logit1, mean1, _ = agent.policy(zero)
    assert torch.sigmoid(logit1).item() > torch.sigmoid(logit0).item() + 0.15
    assert mean1.item() > mean0.item() + 0.2


# -- the pursuer in co-training --------------------------------------------------------------------

def test_the_player_is_a_pursuer_built_by_the_method_registry(tiny_config):
    config = tiny_config("method.name=mhppo")
    player = build_pursuer(config, lanes=2, learning=False)
    assert isinstance(player, MultiHeadPPOPlayer) and player.rollout is None
    assert set(player.modules) == {"mhppo", "opponent_model"}
    with pytest.raises(ValueError):
        MultiHeadPPOPlayer("evader", config)


def test_a_tiny_co_training_run_updates_the_multihead_actor(tiny_config):
    trainer = CoTraining(tiny_config("method.name=mhppo", episodes=16))
    before = {k: v.clone() for k, v in trainer.pursuer.mhppo.policy.state_dict().items()}
    sink = MemorySink()
    last = trainer.run(sink)
    assert trainer.episodes_done == 16 and trainer.validations == 2
    assert len(sink.curve("validation/P_win")) == 3
    assert last["validation/P_win"] + last["validation/P_shot"] + last["validation/P_timeout"] == pytest.approx(1.0)
    keys = {r["key"] for r in sink.rows}
    for module in ("mhppo/loss", "mhppo/policy_loss", "mhppo/value_loss", "opponent_model/loss"):
        assert f"train/pursuer/{module}" in keys, module
    assert trainer.pursuer.mhppo.updates > 0
    after = trainer.pursuer.mhppo.policy.state_dict()
    assert all(not torch.equal(before[k], after[k]) for k in before)


def test_resume_from_a_mid_run_state_matches_the_uninterrupted_run(tiny_config):
    uninterrupted, first, resumed = resumed_run(tiny_config("method.name=mhppo", episodes=24), steps=150)
    # it stopped mid-rollout
    assert 8 <= first.episodes_done < 24 and 0 < first.pursuer.rollout.step < first.pursuer.rollout.obs.shape[0]
    assert_same_parameters(uninterrupted.pursuer.mhppo.policy, resumed.pursuer.mhppo.policy)


def test_a_policy_checkpoint_holds_only_the_actor_and_acts_as_the_trained_pursuer(tiny_config):
    from peecctl.core.experiments.evaluation import load_players

    config = tiny_config("method.name=mhppo", episodes=8)
    trainer = CoTraining(config)
    trainer.run(MemorySink())
    policy = unpack(pack(trainer.policy_state_dict()))
    assert set(policy["players"]["pursuer"]) == {"mhppo", "opponent_model"}
    assert set(policy["players"]["pursuer"]["mhppo"]) == {"policy"}
    full = trainer.state_dict()["players"]["pursuer"]["mhppo"]
    assert set(policy["players"]["pursuer"]["mhppo"]["policy"]) == set(full["policy"])  # log_std included
    players = load_players(config, policy)
    assert isinstance(players["pursuer"], MultiHeadPPOPlayer)
    obs = np.random.default_rng(0).random((5, trainer.pursuer.obs_dim)).astype(np.float32)
    with trainer.pursuer.separate_memory():
        trainer.pursuer.begin(5)
        players["pursuer"].begin(5)
        for _ in range(3):
            expected = trainer.pursuer.act(obs, deterministic=True)
            got = players["pursuer"].act(obs, deterministic=True)
            np.testing.assert_array_equal(expected[0], got[0])
            np.testing.assert_array_equal(expected[1], got[1])


def test_the_same_seed_gives_the_same_numbers_in_separate_ratio_mode(tiny_config):
    a, b = MemorySink(), MemorySink()
    CoTraining(tiny_config("method.name=mhppo", "agents.pursuer.mhppo.ratio=separate", episodes=8)).run(a)
    CoTraining(tiny_config("method.name=mhppo", "agents.pursuer.mhppo.ratio=separate", episodes=8)).run(b)
    assert comparable(a.rows) == comparable(b.rows)
    assert any(r["key"] == "train/pursuer/mhppo/policy_loss" for r in a.rows)
    c = MemorySink()
    CoTraining(tiny_config("method.name=mhppo", "agents.pursuer.mhppo.ratio=separate", "training.seed=1",
                           episodes=8)).run(c)
    assert comparable(c.rows) != comparable(a.rows)


@pytest.mark.parametrize("ratio", ["joint", "separate"])
def test_the_actor_and_critic_halves_at_once_give_the_numbers_of_one_after_the_other(ratio):
    from peecctl.core.foundation.threads import player_threads

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with player_threads("cpu") as pool:  # one torch thread per op, in this thread and the pool's
            agents = [MultiHeadPPO(OBS_DIM, mh_config(ratio), seed=1, lanes=4) for _ in range(2)]
            rollout = collect(agents[0], 12, 4, starts_at=[(0, 0), (5, 1)])
            agents[1].load_state_dict(agents[0].state_dict())  # the rollout's rng and memory too
            last = np.zeros(4, np.float32)
            at_once = [agents[0].update(rollout, last, pool) for _ in range(2)][-1]
            in_turn = [agents[1].update(rollout, last) for _ in range(2)][-1]
    finally:
        torch.set_num_threads(threads)
    assert at_once == in_turn and {"entropy_query", "entropy_steer", "log_std", "value_loss"} <= set(at_once)
    for net in ("policy", "value_net"):
        for a, b in zip(*(getattr(agent, net).parameters() for agent in agents), strict=True):
            assert torch.equal(a, b)
