"""evaluation.query: greedy (SPEC's deterministic policies) or sampled Bernoulli queries."""

import math

import numpy as np
import pytest
import torch

from peecctl.core.experiments.evaluation import evaluate
from peecctl.core.learning.agents.player import SAMPLED_QUERY_SEED
from peecctl.core.learning.methods import build_players
from peecctl.core.simulation.mediator import OBSERVATION_DIM
from peecctl.core.simulation.rules import observation_uniforms


def constant_query_probability(player, p: float) -> None:
    """Make SHADOW's PPO policy output P(q = 1) = p in every state (zero last layer, bias logit p)."""
    last = player.query.policy.head[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(math.log(p / (1 - p)))


def shadow_state(config, p: float) -> dict:
    players = build_players(config, learning=False)
    constant_query_probability(players["pursuer"], p)
    return {"players": {role: pl.policy_state_dict() for role, pl in players.items()}}


def observations(n: int, seed: int = 0, dim: int = OBSERVATION_DIM) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, dim)).astype(np.float32)


def test_observation_uniforms_are_uniform_and_depend_only_on_the_row():
    obs = observations(4000)
    u = observation_uniforms(obs, 7)
    assert u.shape == (4000,) and u.min() >= 0 and u.max() < 1
    assert abs(u.mean() - 0.5) < 0.02 and abs(np.mean(u < 0.3) - 0.3) < 0.03
    np.testing.assert_array_equal(observation_uniforms(obs[[5, 17, 3]], 7), u[[5, 17, 3]])  # batch-free
    assert not np.array_equal(observation_uniforms(obs, 8), u)  # the seed matters


def test_greedy_never_queries_below_one_half_and_sampled_queries_at_its_probability(tiny_config):
    config = tiny_config()
    pursuer = build_players(config, learning=False)["pursuer"]
    constant_query_probability(pursuer, 0.3)
    obs = observations(4000, seed=1, dim=pursuer.obs_dim)
    pursuer.begin(len(obs))
    _, greedy = pursuer.act(obs, deterministic=True)
    assert greedy.sum() == 0
    pursuer.query_sampling_seed = SAMPLED_QUERY_SEED
    pursuer.begin(len(obs))
    _, sampled = pursuer.act(obs, deterministic=True)
    # exactly the hashed draws below p = 0.3; binomial sd 0.007 at n = 4000
    np.testing.assert_array_equal(sampled, observation_uniforms(obs, SAMPLED_QUERY_SEED) < 0.3)
    assert abs(sampled.mean() - 0.3) < 0.03


def test_mhppo_samples_its_query_head_and_keeps_the_mean_steering(tiny_config):
    config = tiny_config("method.name=mhppo")
    pursuer = build_players(config, learning=False)["pursuer"]
    obs = observations(500, seed=2, dim=pursuer.obs_dim)
    pursuer.begin(len(obs))
    greedy_steer, greedy_q = pursuer.act(obs, deterministic=True)
    logit = pursuer.mhppo.policy(torch.as_tensor(obs)[None], pursuer.mhppo._zero_hidden(len(obs))[0])[0][0]
    p = torch.sigmoid(logit.detach().float()).numpy().reshape(-1)
    np.testing.assert_array_equal(greedy_q, p > 0.5)
    pursuer.query_sampling_seed = SAMPLED_QUERY_SEED
    pursuer.begin(len(obs))
    steer, q = pursuer.act(obs, deterministic=True)
    np.testing.assert_allclose(steer, greedy_steer)
    np.testing.assert_array_equal(q, observation_uniforms(obs, SAMPLED_QUERY_SEED) < p)


def test_sampled_evaluation_is_its_own_reproducible_set(tiny_config):
    config = tiny_config()
    state = shadow_state(config, 0.3)
    greedy_id, greedy = evaluate(config, state, episodes=12)
    sampled_id, sampled = evaluate(config, state, episodes=12, overrides=["evaluation.query=sampled"])
    assert sampled_id == greedy_id + "+evaluation.query=sampled"
    np.testing.assert_array_equal(sampled["seed"], greedy["seed"])
    assert greedy["queries"].sum() == 0
    assert sampled["queries"].sum() > 0
    # about 30 % of the steps query (episodes that end in a shot stop at a query, so a little more)
    rate = sampled["queries"].sum() / sampled["length"].sum()
    assert 0.2 < rate < 0.45
    again_id, again = evaluate(config, state, episodes=12, overrides=["evaluation.query=sampled"])
    assert again_id == sampled_id
    assert again["queries"].tolist() == sampled["queries"].tolist()
    assert again["outcome"].tolist() == sampled["outcome"].tolist()


def test_an_unknown_query_mode_is_refused(tiny_config):
    from peecctl.core.foundation.errors import UsageError

    config = tiny_config()
    with pytest.raises(UsageError, match="evaluation.query"):
        evaluate(config, shadow_state(config, 0.3), episodes=2, overrides=["evaluation.query=often"])


def test_crossplay_builds_the_pursuer_as_its_runs_evaluation_query_says(tiny_config):
    from peecctl.core.experiments.crossplay import pair_players

    greedy, sampled = tiny_config(), tiny_config("evaluation.query=sampled")
    state = shadow_state(greedy, 0.3)
    assert pair_players(greedy, state, greedy, state)[0].query_sampling_seed is None
    pursuer, evader = pair_players(sampled, state, greedy, state)
    assert pursuer.query_sampling_seed == SAMPLED_QUERY_SEED and evader.query_sampling_seed is None
