"""Potential-based distance shaping: hand values, the telescoping sum, and that only the learners see it."""

import numpy as np
import pytest

from peecctl.core.learning.shaping import distance_shaping
from peecctl.core.learning.training import CoTraining


def test_shaping_matches_hand_values():
    d0, d1 = np.array([500.0, 500.0, 20.0]), np.array([490.0, 510.0, 10.0])
    terminated = np.array([False, False, True])
    f = distance_shaping(1000.0, 0.99, "pursuer", d0, d1, terminated, 1000.0)
    # Phi = -k d / W: -500 -> -490 (x 0.99 = -485.1): +14.9; -500 -> -504.9: -4.9; capture: Phi' = 0: +20
    assert f == pytest.approx([14.9, -4.9, 20.0])
    assert distance_shaping(1000.0, 0.99, "evader", d0, d1, terminated, 1000.0) == pytest.approx([-14.9, 4.9, -20.0])


def test_the_discounted_shaping_of_an_episode_is_the_same_whatever_the_policy_does():
    rng = np.random.default_rng(0)
    gamma, k = 0.99, 1000.0
    totals = []
    for _ in range(5):
        d = np.concatenate([[400.0], rng.uniform(10, 1400, size=49)])  # one start, 49 random moves
        terminated = np.zeros(49, dtype=bool)
        terminated[-1] = True
        f = distance_shaping(k, gamma, "pursuer", d[:-1], d[1:], terminated, 1000.0)
        totals.append(np.sum(gamma ** np.arange(49) * f))
    # sum_t gamma^t F_t = gamma^T Phi(terminal) - Phi(s_0) = k d_0 / W for every trajectory
    assert totals == pytest.approx([400.0] * 5)


def _rewards_seen(trainer):
    seen = {}
    for role in ("pursuer", "evader"):
        player = trainer.players[role]
        original = player.observe

        def observe(obs, steer, query, reward, *rest, _original=original, _role=role):
            seen[_role] = np.array(reward, copy=True)
            return _original(obs, steer, query, reward, *rest)

        player.observe = observe
    return seen


def test_shaping_changes_only_the_rewards_the_shaped_players_learners_see(tiny_config):
    plain = CoTraining(tiny_config(episodes=8))
    shaped = CoTraining(tiny_config("agents.pursuer.distance_shaping=1000", episodes=8))
    seen_plain, seen_shaped = _rewards_seen(plain), _rewards_seen(shaped)
    d0 = shaped.game.distance()
    plain.step()
    shaped.step()
    d1 = shaped.game.distance()
    running = shaped.game.step_count == 1  # lanes whose episode went on (ended ones were reset)
    assert running.sum() >= 4
    gamma = shaped.config.agents.pursuer.gamma
    np.testing.assert_allclose((seen_shaped["pursuer"] - seen_plain["pursuer"])[running],
                               (d0 - gamma * d1)[running], rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(seen_shaped["evader"], seen_plain["evader"])
    np.testing.assert_array_equal(shaped.payoff, plain.payoff)  # payoffs keep SPEC's rewards


def test_information_shaping_pays_a_survived_query_at_once():
    from peecctl.core.learning.shaping import information_shaping

    e0, e1 = np.array([300.0, 300.0, 50.0]), np.array([0.0, 310.0, 50.0])
    terminated = np.array([False, False, True])
    f = information_shaping(100.0, 0.99, e0, e1, terminated, 1000.0)
    # Phi = -c e / W: a query sets e to 0 (+30); a stale estimate drifts (-0.99 * 31 + 30 = -0.69); a shot: Phi' = 0
    assert f == pytest.approx([30.0, -0.69, 5.0])


def test_information_shaping_changes_only_the_pursuers_learning_rewards(tiny_config):
    from peecctl.core.learning.shaping import estimate_error

    plain = CoTraining(tiny_config(episodes=8))
    shaped = CoTraining(tiny_config("agents.pursuer.information_shaping=100", episodes=8))
    seen_plain, seen_shaped = _rewards_seen(plain), _rewards_seen(shaped)
    game = shaped.config.game
    e0 = estimate_error(shaped.obs[0], shaped.game.evader_xy, game.width, game.height)
    for trainer in (plain, shaped):
        trainer.step()
    running = shaped.game.step_count == 1
    # the pursuer's next internal state (no reset in these lanes) against the evader's new position
    e1 = estimate_error(shaped.obs[0], shaped.game.evader_xy, game.width, game.height)
    gamma = shaped.config.agents.pursuer.gamma
    assert running.sum() >= 4 and np.any(e1[running] > 0)
    np.testing.assert_allclose((seen_shaped["pursuer"] - seen_plain["pursuer"])[running],
                               (-gamma * 100 * e1 + 100 * e0)[running] / game.width, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(seen_shaped["evader"], seen_plain["evader"])
    np.testing.assert_array_equal(shaped.payoff, plain.payoff)


def test_the_shot_penalty_costs_only_the_pursuers_learners_and_only_when_shot(tiny_config):
    from peecctl.commands.train import profile_file
    from peecctl.core.foundation.config import PEECConfig, flatten, load_config

    # the default recipe's pursuer learners see -500 when shot (docs/recipe.md); the quick profile and
    # the paper's keep SPEC's -100, and the evader is never shot
    assert PEECConfig().agents.pursuer.shot_penalty == 400.0 and PEECConfig().agents.evader.shot_penalty == 0.0
    for profile in ("quick", "paper"):
        assert flatten(load_config(profile_file(profile)))["agents.pursuer.shot_penalty"] == 0.0
    asks = ["agents.pursuer.ppo.initial_query_probability=0.9", "game.shooting_radius=[300, 300]",
            "agents.pursuer.shot_penalty=0"]
    plain = CoTraining(tiny_config(*asks, episodes=64))
    penalised = CoTraining(tiny_config(*asks, "agents.pursuer.shot_penalty=900", episodes=64))
    seen_plain, seen_penalised = _rewards_seen(plain), _rewards_seen(penalised)
    infos = []
    game_step = penalised.game.step
    penalised.game.step = lambda *a, **k: infos.append(game_step(*a, **k)) or infos[-1]
    shots = 0
    for _ in range(30):  # inside the warm-up: both runs play the same episodes
        plain.step()
        penalised.step()
        shot = infos[-1].shot
        shots += int(shot.sum())
        np.testing.assert_allclose(seen_penalised["pursuer"] - seen_plain["pursuer"], -900.0 * shot)
        np.testing.assert_array_equal(seen_penalised["evader"], seen_plain["evader"])
        np.testing.assert_array_equal(penalised.payoff, plain.payoff)
    assert shots >= 3
