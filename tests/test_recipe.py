"""The learning recipe's fields (SPEC 4): derived features, initial query probability, reference warm-up."""

import numpy as np
import pytest
import torch

from peecctl.core.foundation.config import PEECConfig, load_config
from peecctl.core.foundation.errors import ConfigError
from peecctl.core.learning.methods import build_players
from peecctl.core.learning.training import CoTraining
from peecctl.core.simulation.features import derived_features, feature_columns, observation_dim
from peecctl.core.simulation.game import PEECGame
from peecctl.core.simulation.mediator import FIELD, OBSERVATION_DIM, Mediator
from peecctl.core.simulation.reference import reference_steering

GAME = PEECConfig().game


def _obs(x, y, psi, est_x, est_y, r_sh_m=50.0, opp_psi=0.0):
    obs = np.zeros((1, OBSERVATION_DIM), np.float32)
    obs[0, FIELD["own_x"]], obs[0, FIELD["own_y"]] = x, y
    obs[0, FIELD["own_cos_psi"]], obs[0, FIELD["own_sin_psi"]] = np.cos(psi), np.sin(psi)
    obs[0, FIELD["estimate_x"]], obs[0, FIELD["estimate_y"]] = est_x, est_y
    obs[0, FIELD["opponent_cos_psi"]], obs[0, FIELD["opponent_sin_psi"]] = np.cos(opp_psi), np.sin(opp_psi)
    obs[0, FIELD["shooting_radius"]] = r_sh_m / GAME.width
    return obs


ALL = ("bearing", "distance", "shot_probability", "opponent_heading", "wall_ahead")


def test_evader_reach_is_the_evaders_speed_times_the_observations_age_over_w_at_most_2():
    obs = _obs(0.5, 0.5, 0.0, 0.5, 0.5)
    obs[0, FIELD["elapsed"]], obs[0, FIELD["evader_speed"]] = 0.05, 2.0  # 50 s since the observation, rho 2
    reach = derived_features(obs, ["evader_reach"], GAME)[0, 0]
    assert reach == pytest.approx(2.0 * GAME.reference_speed * 50.0 / 1000.0, rel=1e-6)  # 0.7717: 772 m
    obs[0, FIELD["elapsed"]], obs[0, FIELD["evader_speed"]] = 1.0, 4.0  # 30.9 W: clipped
    assert derived_features(obs, ["evader_reach"], GAME)[0, 0] == 2.0
    obs[0, FIELD["elapsed"]] = 0.0  # just observed
    assert derived_features(obs, ["evader_reach"], GAME)[0, 0] == 0.0
    assert feature_columns(["evader_reach", "wall_ahead"]) == ("wall_ahead", "evader_reach")


def test_derived_features_match_hand_values():
    # heading east, the estimate 100 m to the north: bearing +90 deg (on the left), r_sh 50 m, opponent heading west
    f = derived_features(_obs(0.5, 0.5, 0.0, 0.5, 0.6, r_sh_m=50.0, opp_psi=np.pi), ALL, GAME)[0]
    np.testing.assert_allclose(f, [0.0, 1.0, 0.1, 0.25, -1.0, 0.0, 0.5], atol=1e-6)  # 500 m to the east edge
    # heading north, the estimate 300 m to the east: bearing -90 deg (on the right), 2^(-300/100)
    f = derived_features(_obs(0.2, 0.2, np.pi / 2, 0.5, 0.2, r_sh_m=100.0, opp_psi=np.pi / 2), ALL, GAME)[0]
    np.testing.assert_allclose(f, [0.0, -1.0, 0.3, 0.125, 1.0, 0.0, 0.8], atol=1e-6)  # 800 m to the north edge
    # heading north-east from (100 m, 100 m): the ray leaves through the corner, 900 sqrt 2 m away
    wall = derived_features(_obs(0.1, 0.1, np.pi / 4, 0.5, 0.5), ["wall_ahead"], GAME)[0, 0]
    assert wall == pytest.approx(0.9 * np.sqrt(2), rel=1e-6)
    # dead ahead; the estimate on the player itself gives bearing (1, 0)
    np.testing.assert_allclose(derived_features(_obs(0.1, 0.1, np.pi / 4, 0.4, 0.4), ["bearing"], GAME)[0], [1, 0],
                               atol=1e-6)
    np.testing.assert_allclose(derived_features(_obs(0.1, 0.1, 1.0, 0.1, 0.1), ["bearing", "distance"], GAME)[0],
                               [1, 0, 0], atol=1e-7)
    assert feature_columns(["distance", "bearing"]) == ("bearing_cos", "bearing_sin", "distance")  # fixed order
    assert observation_dim(ALL) == OBSERVATION_DIM + 7


def test_the_mediator_appends_each_players_features_computed_from_its_other_fields_only():
    game = PEECGame(64)
    game.reset(np.arange(64))
    mediator = Mediator(game, features={"pursuer": ("bearing", "shot_probability"), "evader": ("distance",)})
    mediator.reset()
    rng = np.random.default_rng(0)
    for _ in range(30):
        info = game.step(rng.uniform(-1, 1, 64), rng.uniform(-1, 1, 64), rng.random(64) < 0.1)
        mediator.update(info)
    obs_p, obs_e = mediator.observations()
    assert obs_p.shape == (64, OBSERVATION_DIM + 3) and obs_e.shape == (64, OBSERVATION_DIM + 1)
    np.testing.assert_array_equal(obs_p[:, OBSERVATION_DIM:],
                                  derived_features(obs_p[:, :OBSERVATION_DIM], ("bearing", "shot_probability"), GAME))
    np.testing.assert_array_equal(obs_e[:, OBSERVATION_DIM:], derived_features(obs_e[:, :OBSERVATION_DIM], ("distance",),
                                                                               GAME))
    plain = Mediator(game)
    plain.load_state_dict(mediator.state_dict())
    np.testing.assert_array_equal(plain.observations()[0], obs_p[:, :OBSERVATION_DIM])  # the 18 fields are unchanged


def test_feature_config_default_lists_and_range_check():
    defaults = PEECConfig().agents
    assert defaults.pursuer.features == ("bearing", "distance", "shot_probability", "wall_ahead")
    assert defaults.evader.features == ("bearing", "distance", "wall_ahead")
    assert load_config(None, ["agents.pursuer.features=bearing,distance"]).agents.pursuer.features == (
        "bearing", "distance")
    assert load_config(None, ['agents.evader.features=["distance"]']).agents.evader.features == ("distance",)
    assert load_config(None, ["agents.evader.features=[]"]).agents.evader.features == ()
    with pytest.raises(ConfigError, match="'heading' is not allowed: one of bearing"):
        load_config(None, ["agents.pursuer.features=bearing,heading"])
    with pytest.raises(ConfigError, match="twice"):
        load_config(None, ["agents.pursuer.features=bearing,bearing"])
    with pytest.raises(ConfigError, match="initial_query_probability"):
        load_config(None, ["agents.pursuer.ppo.initial_query_probability=1"])
    with pytest.raises(ConfigError, match="warmup"):
        load_config(None, ["agents.pursuer.td3.warmup=scripted"])


def test_players_act_on_the_wider_internal_state(tiny_config):
    config = tiny_config("agents.pursuer.features=bearing,distance,shot_probability", "agents.evader.features=bearing")
    players = build_players(config, lanes=8)
    assert players["pursuer"].obs_dim == OBSERVATION_DIM + 4 and players["evader"].obs_dim == OBSERVATION_DIM + 2
    trainer = CoTraining(config)
    assert trainer.obs[0].shape[1] == OBSERVATION_DIM + 4 and trainer.obs[1].shape[1] == OBSERVATION_DIM + 2
    for _ in range(40):
        trainer.step()
    assert trainer.pursuer.replay.obs.shape[-1] == OBSERVATION_DIM + 4
    assert trainer.pursuer.td3_updates > 0


def test_ppo_activation_is_the_query_policys_nonlinearity_and_tanh_still_learns_where_every_relu_is_dead():
    assert PEECConfig().agents.pursuer.ppo.activation == "relu"  # the default
    with pytest.raises(ConfigError, match="activation"):
        load_config(None, ["agents.pursuer.ppo.activation=gelu"])
    gradient = {}
    for activation in ("relu", "tanh"):
        config = load_config(None, ["agents.pursuer.hidden_dim=16", f"agents.pursuer.ppo.activation={activation}"])
        query = build_players(config)["pursuer"].query
        obs = torch.as_tensor(np.random.default_rng(2).random((50, 1, query.obs_dim)), dtype=torch.float32)
        kind = torch.nn.ReLU if activation == "relu" else torch.nn.Tanh
        assert isinstance(query.policy.head[1], kind) and isinstance(query.value_net.head[1], kind)
        # |LSTM output| < 1 and |weights| <= 1/4 (PyTorch's init, 16 inputs): every unit's input is below -1
        with torch.no_grad():
            query.policy.head[0].bias.fill_(-5.0)
        logits, _ = query.policy(obs)
        logits.sum().backward()
        gradient[activation] = float(query.policy.head[0].weight.grad.abs().sum())
    # dead ReLUs pass no gradient, so P(q = 1) stays one number for every state for good; tanh units recover
    assert gradient["relu"] == 0.0 and gradient["tanh"] > 0.0
    mhppo = load_config(None, ["agents.pursuer.hidden_dim=16", "agents.pursuer.ppo.activation=tanh", "method.name=mhppo"])
    learner = build_players(mhppo)["pursuer"].mhppo
    assert isinstance(learner.policy.trunk[1], torch.nn.Tanh) and isinstance(learner.value_net.head[1], torch.nn.Tanh)


def _query_rate(config, lanes=4000) -> float:
    player = build_players(config, lanes=lanes)["pursuer"]
    player.explore = True
    obs = np.random.default_rng(1).random((lanes, player.obs_dim)).astype(np.float32)
    _, query = player.act(obs, deterministic=False)
    return float(np.mean(query))


@pytest.mark.parametrize("p", [0.02, 0.2])
def test_the_initial_query_probability_shows_in_the_first_rollout(p):
    config = load_config(None, [f"agents.pursuer.ppo.initial_query_probability={p}", "agents.pursuer.hidden_dim=32"])
    assert _query_rate(config) == pytest.approx(p, abs=4 * np.sqrt(p * (1 - p) / 4000) + 0.01)
    mhppo = load_config(None, [f"agents.pursuer.ppo.initial_query_probability={p}", "agents.pursuer.hidden_dim=32",
                               "method.name=mhppo"])
    assert _query_rate(mhppo) == pytest.approx(p, abs=4 * np.sqrt(p * (1 - p) / 4000) + 0.01)


def test_without_an_initial_query_probability_the_policy_starts_near_one_half():
    assert PEECConfig().agents.pursuer.ppo.initial_query_probability == 0.05  # the default
    paper_init = ["agents.pursuer.hidden_dim=32", "agents.pursuer.ppo.initial_query_probability=0"]
    assert _query_rate(load_config(None, paper_init)) == pytest.approx(0.5, abs=0.1)


def test_pdqn_draws_its_random_queries_with_the_initial_query_probability():
    config = load_config(None, ["method.name=pdqn", "agents.pursuer.hidden_dim=16",
                                "agents.pursuer.ppo.initial_query_probability=0.05"])
    assert _query_rate(config) == pytest.approx(0.05, abs=0.02)  # the warm-up draws k
    uniform = load_config(None, ["method.name=pdqn", "agents.pursuer.hidden_dim=16",
                                 "agents.pursuer.ppo.initial_query_probability=0"])
    assert _query_rate(uniform) == pytest.approx(0.5, abs=0.03)


@pytest.mark.parametrize("noise", [0.0, 0.2])
def test_a_reference_warm_up_fills_the_replay_with_the_reference_players_steering(tiny_config, noise):
    config = tiny_config(*[f"agents.{p}.td3.{k}" for p in ("pursuer", "evader")
                           for k in ("warmup=reference", f"warmup_noise={noise}", "warmup_steps=100000")])
    trainer = CoTraining(config)
    for _ in range(60):
        trainer.step()
    for role in ("pursuer", "evader"):
        replay = trainer.players[role].replay
        rows = replay.valid[: replay.stored_steps]
        obs = replay.obs[: replay.stored_steps][rows]
        actions = replay.actions[: replay.stored_steps][rows][:, 0]
        guide = reference_steering(role, config.game)(obs)
        residual = actions - guide
        if noise == 0:
            np.testing.assert_allclose(actions, guide, atol=1e-6)
        else:
            inside = np.abs(guide) < 0.5  # away from the clip at +-1
            assert residual[inside].std() == pytest.approx(noise, rel=0.15)
            assert abs(residual[inside].mean()) < 0.05


def test_a_uniform_warm_up_is_uniform(tiny_config):
    assert PEECConfig().agents.evader.td3.warmup == "reference"  # the default; uniform is the paper's
    trainer = CoTraining(tiny_config("agents.evader.td3.warmup_steps=100000", "agents.evader.td3.warmup=uniform"))
    for _ in range(60):
        trainer.step()
    replay = trainer.evader.replay
    actions = replay.actions[: replay.stored_steps][replay.valid[: replay.stored_steps]][:, 0]
    assert np.mean(np.abs(actions)) == pytest.approx(0.5, abs=0.05)
    guide = reference_steering("evader", PEECConfig().game)(replay.obs[: replay.stored_steps][
        replay.valid[: replay.stored_steps]])
    assert np.corrcoef(actions, guide)[0, 1] < 0.2


def test_imitation_pulls_the_actor_towards_the_reference_steering():
    """td3.imitation: the actor loss's behaviour-cloning term is the mean squared distance to the
    reference steering on the replayed observations, and training on it brings the actor there."""
    from peecctl.core.learning.agents.replay import SequenceReplay
    from peecctl.core.learning.agents.td3 import RecurrentTD3

    config = load_config(None, ["agents.pursuer.td3.imitation=10", "agents.pursuer.td3.policy_delay=1",
                                "agents.pursuer.batch_size=16", "agents.pursuer.hidden_dim=32",
                                "agents.pursuer.lr=0.003"])
    agent = config.agents.pursuer
    reference = reference_steering("pursuer", config.game)
    rng = np.random.default_rng(0)
    lanes, steps = 4, 120
    replay = SequenceReplay(lanes, OBSERVATION_DIM, 10_000)
    for t in range(steps):
        obs = np.concatenate([_obs(*rng.uniform(0.1, 0.9, 2) * GAME.width, rng.uniform(-np.pi, np.pi),
                                   *rng.uniform(0.1, 0.9, 2) * GAME.width) for _ in range(lanes)])
        replay.add(obs, rng.uniform(-1, 1, (lanes, 1)), np.zeros(lanes), obs, np.zeros(lanes, bool),
                   np.zeros(lanes, bool), np.full(lanes, t == 0))
    td3 = RecurrentTD3(OBSERVATION_DIM, agent, seed=0, reference=reference)
    batch = td3.sample(replay)
    target = td3.reference_actions(batch.obs)
    flat = batch.obs.reshape(-1, OBSERVATION_DIM).numpy()
    np.testing.assert_allclose(target.reshape(-1).numpy(), reference(flat), atol=1e-6)
    first = [td3.update(td3.sample(replay))["actor_imitation"] for _ in range(3)]
    for _ in range(400):
        last = td3.update(td3.sample(replay))["actor_imitation"]
    assert last < 0.55 * np.mean(first)  # 0.90 -> 0.40 measured
    without = RecurrentTD3(OBSERVATION_DIM, agent, seed=0)  # no reference (HyAR's latent TD3): the paper's loss
    assert "actor_imitation" not in without.update(batch)


def test_imitation_defaults_to_the_pursuer_only_and_refuses_negative_weights():
    assert PEECConfig().agents.pursuer.td3.imitation == 0.4 and PEECConfig().agents.evader.td3.imitation == 0.0
    with pytest.raises(ConfigError, match="imitation"):
        load_config(None, ["agents.pursuer.td3.imitation=-1"])


def test_the_reference_query_rule_asks_once_the_last_observation_is_period_steps_old():
    from peecctl.core.simulation.reference import reference_query

    obs = np.zeros((2, 3, OBSERVATION_DIM), np.float32)  # any leading shape: (L, N, obs_dim) as the PPO update's
    obs[..., FIELD["elapsed"]] = np.array([[0, 99, 100], [101, 250, 1000]]) / GAME.max_steps
    np.testing.assert_array_equal(reference_query(100, GAME)(obs), [[0, 0, 1], [1, 1, 1]])
    np.testing.assert_array_equal(reference_query(250, GAME)(obs), [[0, 0, 0], [0, 1, 1]])


def _ppo_rollout(ppo, steps: int, lanes: int, rng, oldest: int = 200):
    """A rollout of zero rewards on internal states whose t - t0 is 0..``oldest`` steps (SHADOW's
    query PPO, or MultiHead PPO, whose act returns the steering too)."""
    rollout = ppo.new_rollout(steps)
    for t in range(steps):
        obs = rng.uniform(0, 1, (lanes, OBSERVATION_DIM)).astype(np.float32)
        obs[:, FIELD["elapsed"]] = rng.integers(0, oldest + 1, lanes) / GAME.max_steps
        zeros, starts = np.zeros(lanes), np.full(lanes, t == 0)
        acted, steering = ppo.act(obs), {}
        if len(acted) == 3:
            q, logp, value = acted
        else:
            _, q, pre, logp, steer_logp, value = acted
            steering = {"pre_steer": pre, "steer_logp": steer_logp}
        rollout.add(obs, q, logp, value, zeros, zeros.astype(bool), zeros.astype(bool), starts, **steering)
    return rollout


def test_ppo_imitation_teaches_the_query_policy_the_reference_rule():
    """ppo.imitation: the loss's distillation term is the BCE to the reference rule on the rollout's
    observations, and updates on it turn a policy that asks with P 0.05 everywhere into one whose
    greedy decision asks exactly where the rule does (here where t - t0 >= 100 steps)."""
    from peecctl.core.learning.agents.ppo import RecurrentPPO
    from peecctl.core.simulation.reference import reference_query

    config = load_config(None, ["agents.pursuer.ppo.imitation=5", "agents.pursuer.hidden_dim=32",
                                "agents.pursuer.ppo.lr=0.003", "agents.pursuer.ppo.entropy_coef=0"])
    rule = reference_query(config.agents.pursuer.ppo.imitation_period, GAME)
    rng = np.random.default_rng(0)
    ppo = RecurrentPPO(OBSERVATION_DIM, config.agents.pursuer, seed=0, lanes=16, reference=rule)
    first = ppo.update(_ppo_rollout(ppo, 32, 16, rng), np.zeros(16))
    assert first["imitation"] == pytest.approx(-np.log(0.95) * 0.5 - np.log(0.05) * 0.5, abs=0.15)  # ~half old
    for _ in range(70):
        last = ppo.update(_ppo_rollout(ppo, 32, 16, rng), np.zeros(16))
    assert last["imitation"] < 0.15 * first["imitation"]  # 1.58 -> 0.11 measured
    ppo.reset_hidden(np.ones(256, bool))  # a fresh memory of 256 lanes
    test = _ppo_rollout(ppo, 1, 256, np.random.default_rng(1)).obs[0]
    ppo.reset_hidden(np.ones(256, bool))
    assert (ppo.decide(test) == rule(test)).mean() >= 0.85
    plain = RecurrentPPO(OBSERVATION_DIM, config.agents.pursuer, seed=0, lanes=16)  # no reference: the paper's loss
    assert "imitation" not in plain.update(_ppo_rollout(plain, 8, 16, rng), np.zeros(16))


def test_balanced_imitation_weighs_the_rules_rare_ask_targets_as_much_as_its_wait_targets():
    """ppo.imitation_balance: the term is the mean of the BCE over the "ask" steps and the mean over
    the "wait" steps (t - t0 0..110 steps here: "ask" targets are 10 % of the steps)."""
    from peecctl.core.learning.agents.ppo import RecurrentPPO
    from peecctl.core.simulation.reference import reference_query

    assert PEECConfig().agents.pursuer.ppo.imitation_balance is False  # the default
    for balance in (False, True):
        config = load_config(None, ["agents.pursuer.ppo.imitation=5", "agents.pursuer.hidden_dim=32",
                                    f"agents.pursuer.ppo.imitation_balance={str(balance).lower()}"])
        rule = reference_query(100, GAME)
        ppo = RecurrentPPO(OBSERVATION_DIM, config.agents.pursuer, seed=0, lanes=16, reference=rule)
        rollout = _ppo_rollout(ppo, 32, 16, np.random.default_rng(0), oldest=110)
        ask = rule(rollout.obs).mean()  # ~11 / 111
        # P(q = 1) = 0.05 at the start: BCE -log 0.05 on an "ask" target, -log 0.95 on a "wait" target
        expected = (0.5 * -np.log(0.05) + 0.5 * -np.log(0.95) if balance  # 1.52
                    else ask * -np.log(0.05) + (1 - ask) * -np.log(0.95))  # 0.34
        first = ppo.update(rollout, np.zeros(16))
        assert first["imitation"] == pytest.approx(expected, rel=0.05)


def test_ppo_imitation_teaches_multihead_ppos_query_head_too():
    from peecctl.core.learning.agents.mhppo import MultiHeadPPO
    from peecctl.core.simulation.reference import reference_query

    config = load_config(None, ["agents.pursuer.ppo.imitation=5", "agents.pursuer.hidden_dim=32",
                                "agents.pursuer.ppo.lr=0.003", "agents.pursuer.ppo.entropy_coef=0", "method.name=mhppo"])
    rng = np.random.default_rng(0)
    ppo = MultiHeadPPO(OBSERVATION_DIM, config.agents.pursuer, seed=0, lanes=16, reference=reference_query(100, GAME))
    first = ppo.update(_ppo_rollout(ppo, 32, 16, rng), np.zeros(16))["imitation"]
    for _ in range(30):
        last = ppo.update(_ppo_rollout(ppo, 32, 16, rng), np.zeros(16))["imitation"]
    assert last < 0.6 * first


def test_ppo_imitation_default_and_range_checks():
    ppo = PEECConfig().agents.pursuer.ppo
    assert (ppo.imitation, ppo.imitation_period) == (0.0, 100)
    with pytest.raises(ConfigError, match="imitation"):
        load_config(None, ["agents.pursuer.ppo.imitation=-0.5"])
    with pytest.raises(ConfigError, match="imitation_period"):
        load_config(None, ["agents.pursuer.ppo.imitation_period=0"])


def test_ppo_lr_is_the_ppo_optimisers_learning_rate_and_moves_the_query_policy_faster():
    """ppo.lr: SHADOW's query PPO and MultiHead PPO step with it, the other learners with lr; the same
    update on the same rollout moves a policy with a 10x ppo.lr further (larger approx_kl next time)."""
    from peecctl.core.learning.agents.mhppo import MultiHeadPPO
    from peecctl.core.learning.agents.ppo import RecurrentPPO

    assert PEECConfig().agents.pursuer.ppo.lr == PEECConfig().agents.pursuer.lr == 3e-4
    with pytest.raises(ConfigError, match="ppo.lr"):
        load_config(None, ["agents.pursuer.ppo.lr=0"])
    config = load_config(None, ["agents.pursuer.ppo.lr=0.002", "agents.pursuer.lr=0.0001",
                                "agents.pursuer.hidden_dim=16", "agents.pursuer.ppo.initial_query_probability=0"])
    agent = config.agents.pursuer
    for learner in (RecurrentPPO(OBSERVATION_DIM, agent, lanes=4), MultiHeadPPO(OBSERVATION_DIM, agent, lanes=4)):
        assert [g["lr"] for g in learner.optimizer.param_groups] == [0.002]
    moved = {}
    for lr in (2e-4, 2e-3):
        tuned = load_config(None, [f"agents.pursuer.ppo.lr={lr}", "agents.pursuer.hidden_dim=16",
                                   "agents.pursuer.ppo.initial_query_probability=0", "agents.pursuer.ppo.entropy_coef=0"])
        ppo = RecurrentPPO(OBSERVATION_DIM, tuned.agents.pursuer, seed=0, lanes=8)
        rollout = _ppo_rollout(ppo, 16, 8, np.random.default_rng(0))
        rollout.rewards[:] = np.where(rollout.actions == 1, 1.0, -1.0)  # asking pays
        ppo.update(rollout, np.zeros(8))
        moved[lr] = ppo.update(rollout, np.zeros(8))["approx_kl"]  # how far the first update moved it
    assert moved[2e-3] > 10 * moved[2e-4]


# -- whom the learners meet (training.opponents) and the speed-ratio curriculum -----------------

OPPONENTS = ["training.opponents.reference_episodes=8", "training.opponents.reference_fraction=0.25",
             "training.opponents.past_fraction=0.5", "training.opponents.past_pool=2",
             "training.opponents.reference_pursuer=scripted-k20,scripted-k0", "training.opponents.reference_evader=flee"]


def test_lane_modes_follow_the_phase_and_the_fractions():
    from peecctl.core.learning.opponents import (
        CO_TRAINED,
        VS_PAST_EVADER,
        VS_PAST_PURSUER,
        VS_REFERENCE_EVADER,
        VS_REFERENCE_PURSUER,
        lane_modes,
    )

    config = load_config(None, OPPONENTS)
    early = lane_modes(8, config, episodes_started=3, have_past=True)
    assert early.tolist() == [VS_REFERENCE_EVADER, VS_REFERENCE_PURSUER] * 4
    later = lane_modes(8, config, episodes_started=8, have_past=True)
    assert later.tolist() == [VS_REFERENCE_EVADER, VS_REFERENCE_PURSUER, VS_PAST_EVADER, VS_PAST_PURSUER,
                              VS_PAST_EVADER, VS_PAST_PURSUER, CO_TRAINED, CO_TRAINED]
    assert lane_modes(8, config, 8, have_past=False).tolist()[2:] == [CO_TRAINED] * 6
    # the default: every lane against a reference player, half for each learner; the paper: co-trained
    assert lane_modes(8, PEECConfig(), 0, True).tolist() == [VS_REFERENCE_EVADER, VS_REFERENCE_PURSUER] * 4
    paper = load_config(None, ["training.opponents.reference_fraction=0"])
    assert (lane_modes(8, paper, 0, True) == CO_TRAINED).all()


def test_several_reference_players_are_a_list_checked_name_by_name():
    o = PEECConfig().training.opponents
    assert o.reference_pursuer == ("scripted-k40",) and o.reference_evader == ("random-steering",)
    o = load_config(None, ["training.opponents.reference_pursuer=scripted-k0, scripted-k40",
                           "training.opponents.reference_evader=flee,random-steering"]).training.opponents
    assert o.reference_pursuer == ("scripted-k0", "scripted-k40") and o.reference_evader == ("flee", "random-steering")
    for value, says in (("scripted-k0,oracle", "'oracle' is not allowed"), ("scripted-k4,scripted-k4", "twice"),
                        ("", "at least 1"), ("scripted-k-1", "not allowed")):
        with pytest.raises(ConfigError, match=says):
            load_config(None, [f"training.opponents.reference_pursuer={value}"])
    with pytest.raises(ConfigError, match="'oracle' is not allowed"):
        load_config(None, ["training.opponents.reference_evader=flee,oracle"])


def test_several_reference_players_take_their_modes_lanes_in_turn():
    from peecctl.core.learning.opponents import (
        CO_TRAINED,
        VS_REFERENCE_EVADER,
        VS_REFERENCE_PURSUER,
        LaneMix,
        Opponents,
        shares,
    )

    lanes = np.array([False, True, False, True, True, False, True])
    assert [m.tolist() for m in shares(lanes, 2)] == [[False, True, False, False, True, False, False],
                                                      [False, False, False, True, False, False, True]]
    assert shares(lanes, 1)[0].tolist() == lanes.tolist()

    class Constant:  # a pursuer that always steers s and queries q
        features = ()

        def __init__(self, s, q):
            self.s, self.q = s, q

        def act(self, obs, deterministic):
            return np.full(len(obs), self.s, dtype=np.float32), np.full(len(obs), self.q, dtype=np.int64)

    mix = LaneMix("pursuer", Constant(0.0, 0), {VS_REFERENCE_PURSUER: [Constant(1.0, 1), Constant(2.0, 0)]}, 6)
    mix.modes = np.array([VS_REFERENCE_EVADER, VS_REFERENCE_PURSUER] * 3)
    steer, query = mix.act(np.zeros((6, 3)), deterministic=True)
    assert steer.tolist() == [0, 1, 0, 2, 0, 1] and query.tolist() == [0, 1, 0, 0, 0, 1]
    mix.modes = np.full(6, CO_TRAINED)  # LaneMix reads its modes when they are set, at episode starts
    assert mix.act(np.zeros((6, 3)), True)[0].tolist() == [0] * 6

    config = load_config(None, ["training.opponents.reference_pursuer=scripted-k0,scripted-k10"])
    learners = {"pursuer": Constant(0.0, 0), "evader": Constant(0.0, 0)}
    references = Opponents(config, learners, lanes=8, seed=0).players["pursuer"].others[VS_REFERENCE_PURSUER]
    assert [r.policy.query_every for r in references] == [0, 10]


def test_a_learner_learns_only_in_the_lanes_it_plays(tiny_config):
    config = tiny_config("training.opponents.reference_episodes=1000", episodes=40)
    trainer = CoTraining(config)
    for _ in range(50):
        trainer.step()
    # every lane meets a reference player: even lanes the learned pursuer, odd lanes the learned evader
    for role, parity in (("pursuer", 0), ("evader", 1)):
        replay = trainer.players[role].replay
        valid = replay.valid[: replay.stored_steps]
        lanes = np.flatnonzero(valid.any(axis=0))
        assert len(lanes) and (lanes % 2 == parity).all()
    assert trainer.opponents.episodes[2] > 0 and trainer.opponents.episodes[0] == 0


def test_past_opponents_are_the_recorded_checkpoints(tiny_config):
    from peecctl.core.foundation.serialization import unpack
    from peecctl.core.learning.training import MemorySink

    config = tiny_config(*OPPONENTS, episodes=40)
    trainer = CoTraining(config)
    sink = MemorySink()
    trainer.run(sink)
    rows = {r["key"]: r["value"] for r in sink.rows if r["episode"] == trainer.episodes_done}
    assert rows["opponents/vs-past-evader_episodes"] > 0 and rows["opponents/co-trained_episodes"] > 0
    assert rows["opponents/vs-reference-pursuer_episodes"] >= 4
    for role in ("pursuer", "evader"):
        step = int(rows[f"opponents/past_{role}_checkpoint"])
        recorded = {int(name.split('-')[1]) for name in sink.checkpoints if name.startswith('step-')}
        assert step in recorded
        stored = unpack(sink.checkpoints[f"step-{step}"])["players"][role]
        live = trainer.opponents.past[role].policy_state_dict()
        for module, nets in live.items():
            for net, weights in nets.items():
                for key, value in weights.items():
                    assert torch.equal(value, stored[module][net][key]), (role, module, net, key)


def test_exact_resume_with_every_recipe_field_set(tiny_config):
    from tests.training_checks import assert_same_parameters, resumed_run

    fields = [*OPPONENTS, "training.curriculum_episodes=20", "training.curriculum_speed_ratio=1.5",
              "agents.pursuer.features=bearing,distance,shot_probability,evader_reach",
              "agents.evader.features=bearing,distance", "agents.pursuer.ppo.initial_query_probability=0.05",
              "agents.pursuer.td3.warmup=reference", "agents.evader.td3.warmup=reference", "agents.pursuer.td3.imitation=1",
              "agents.pursuer.ppo.imitation=1", "agents.pursuer.ppo.imitation_period=20",
              "agents.pursuer.ppo.activation=tanh", "agents.pursuer.ppo.imitation_balance=true",
              "agents.pursuer.td3.update_every=64", "agents.evader.td3.update_every=64",  # fewer updates, for time
              "training.opponents.past_weighting=pfsp", "training.validation_reference_episodes=2",
              "training.best_window=3", "training.policy_average=2"]
    uninterrupted, first, resumed = resumed_run(tiny_config(*fields, episodes=40), steps=450)
    assert 16 <= first.episodes_done < 40
    assert_same_parameters(uninterrupted.pursuer.navigation.actor, resumed.pursuer.navigation.actor)
    assert_same_parameters(uninterrupted.opponents.past["evader"].navigation.actor,
                           resumed.opponents.past["evader"].navigation.actor)


def test_the_speed_ratio_curriculum_widens_rho_over_the_episodes(tiny_config):
    config = tiny_config("training.curriculum_episodes=64", "training.curriculum_speed_ratio=1.0",
                         "training.parallel_episodes=64", episodes=128)
    trainer = CoTraining(config)
    first = trainer.game.speed_ratio.copy()  # episodes 0..63: upper bound 1.0 -> 2.5
    assert first.max() <= 1.0 + 3.0 * 63 / 64 and first.min() >= 0.1
    high = 1.0 + 3.0 * np.arange(64) / 64
    assert (first <= high + 1e-12).all()
    plain = CoTraining(tiny_config("training.parallel_episodes=64", episodes=128)).game.speed_ratio
    # the same uniform draw per episode, scaled to the narrower range
    np.testing.assert_allclose((first - 0.1) / (high - 0.1), (plain - 0.1) / 3.9, rtol=1e-9)
