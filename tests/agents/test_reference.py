"""The reference players of SPEC 4b: scripted pursuers k, the oracle, flee and random steering."""

import numpy as np
import pytest

from peecctl.core.foundation.config import PEECConfig
from peecctl.core.foundation.errors import UsageError
from peecctl.core.foundation.seeding import EVALUATION, episode_seeds
from peecctl.core.simulation.game import PEECGame
from peecctl.core.simulation.mediator import FIELD, OBSERVATION_DIM, Mediator
from peecctl.core.simulation.reference import (
    ORACLE,
    REFERENCE_EVADERS,
    OraclePursuer,
    parse_ks,
    reference_label,
    reference_player,
    reference_pursuer_names,
    reference_role,
)
from peecctl.core.simulation.rollout import ScriptedPlayer, play_episodes, step_players
from peecctl.core.simulation.scripted import (
    RandomSteeringEvader,
    ScriptedEvader,
    ScriptedPursuer,
    steer_towards,
)

SEEDS = episode_seeds(7, 60, EVALUATION)


@pytest.mark.parametrize("k", [10, 40])
def test_scripted_k_queries_exactly_at_k_2k_3k_over_whole_episodes(k):
    config = PEECConfig()
    records = play_episodes(config, SEEDS, reference_player(f"scripted-k{k}", config.game),
                            reference_player("random-steering", config.game))
    assert (records["outcome"] == "shot").any() and (records["length"] > 3 * k).any()
    for _, r in records.iterrows():
        assert r["query_steps"] == list(range(k, r["length"], k))


def test_scripted_k0_never_queries():
    config = PEECConfig()
    records = play_episodes(config, SEEDS, reference_player("scripted-k0", config.game),
                            reference_player("flee", config.game))
    assert records["queries"].sum() == 0 and not (records["outcome"] == "shot").any()


def test_the_oracle_steers_at_the_true_position_every_step():
    config = PEECConfig()
    n = 20
    game = PEECGame(n, config.game, config.rewards)
    game.reset(SEEDS[:n])
    mediator = Mediator(game)
    mediator.reset()
    oracle, evader = reference_player(ORACLE, config.game), reference_player("random-steering", config.game)
    obs_p, obs_e = mediator.observations()
    scale = np.array([config.game.width, config.game.height])
    steps = 0
    while not game.done.all() and steps < 300:
        truth = game.evader_xy
        running = ~game.done
        # its internal state holds the evader's true position as the estimate, sigma 0 ...
        np.testing.assert_allclose(obs_p[running][:, [FIELD["estimate_x"], FIELD["estimate_y"]]] * scale,
                                   truth[running], atol=1e-3)
        assert np.all(obs_p[:, FIELD["sigma"]] == 0)
        # ... and it steers straight at it
        expected = steer_towards(obs_p, truth / scale - obs_p[:, [FIELD["own_x"], FIELD["own_y"]]])
        steer, query = oracle.act(obs_p, True)
        np.testing.assert_allclose(steer, expected, atol=1e-5)
        assert not query.any()
        step = step_players(game, mediator, oracle, evader, obs_p, obs_e, deterministic=True)
        obs_p, obs_e = step.next_obs_pursuer, step.next_obs_evader
        steps += 1
    assert steps > 50


class AskingOracle(OraclePursuer):
    """The oracle's steering over a policy that would ask on every step."""

    def __init__(self, game):
        super().__init__(game)
        self.policy = ScriptedPursuer(1, game)


def test_the_oracle_is_never_shot_even_when_its_policy_would_query():
    config = PEECConfig()
    asking = ScriptedPlayer(ScriptedPursuer(1, config.game))
    shot = play_episodes(config, SEEDS, asking, reference_player("flee", config.game))
    assert (shot["outcome"] == "shot").mean() > 0.5  # asking every step is deadly ...
    records = play_episodes(config, SEEDS, AskingOracle(config.game), reference_player("flee", config.game))
    assert records["queries"].sum() == 0 and not (records["outcome"] == "shot").any()  # ... for everyone else
    oracle = play_episodes(config, SEEDS, reference_player(ORACLE, config.game), reference_player("flee", config.game))
    scripted = play_episodes(config, SEEDS, reference_player("scripted-k0", config.game),
                             reference_player("flee", config.game))
    assert (oracle["outcome"] == "capture").mean() > (scripted["outcome"] == "capture").mean()


def _evader_obs(x, y, psi, threat_x, threat_y):
    obs = np.zeros((1, OBSERVATION_DIM), np.float32)
    obs[0, [FIELD["own_x"], FIELD["own_y"]]] = x, y
    obs[0, [FIELD["own_cos_psi"], FIELD["own_sin_psi"]]] = np.cos(psi), np.sin(psi)
    obs[0, [FIELD["estimate_x"], FIELD["estimate_y"]]] = threat_x, threat_y
    return obs


def test_flee_turns_away_from_the_last_known_pursuer_position():
    flee = reference_player("flee").policy
    # heading east (psi 0) in the middle of the map
    assert flee(_evader_obs(0.5, 0.5, 0.0, 0.3, 0.5))[0] == pytest.approx(0.0, abs=1e-6)  # threat behind: straight on
    assert flee(_evader_obs(0.5, 0.5, 0.0, 0.5, 0.3))[0] == pytest.approx(1.0)  # threat to the south: turn left (north)
    assert flee(_evader_obs(0.5, 0.5, 0.0, 0.5, 0.7))[0] == pytest.approx(-1.0)  # threat to the north: turn right
    ahead = flee(_evader_obs(0.5, 0.5, 0.0, 0.6, 0.501))[0]
    assert abs(ahead) == pytest.approx(1.0)  # threat ahead: turn hard


def test_flee_turns_away_from_a_close_wall():
    flee = reference_player("flee").policy
    # heading north towards the north wall, 0.05 W from it; the threat far behind (south)
    steer = flee(_evader_obs(0.5, 0.95, np.pi / 2, 0.5, 0.2))[0]
    assert abs(steer) == pytest.approx(1.0)
    # heading east along the middle, threat far to the west: no wall close, straight on
    assert flee(_evader_obs(0.5, 0.5, 0.0, 0.1, 0.5))[0] == pytest.approx(0.0, abs=1e-6)
    # near the east wall, heading east: it turns, away from the wall
    assert abs(flee(_evader_obs(0.97, 0.5, 0.0, 0.1, 0.5))[0]) == pytest.approx(1.0)


def test_random_steering_is_uniform_seeded_and_the_same_in_any_batch():
    config = PEECConfig()
    seeds = episode_seeds(11, 64, EVALUATION)
    batch = play_episodes(config, seeds, reference_player("scripted-k20", config.game),
                          reference_player("random-steering", config.game), positions=True)
    for i in (0, 17, 63):
        alone = play_episodes(config, seeds[i:i + 1], reference_player("scripted-k20", config.game),
                              reference_player("random-steering", config.game), positions=True)
        np.testing.assert_array_equal(alone.loc[0, "evader_xy"], batch.loc[i, "evader_xy"])
        assert alone.loc[0, "steering_cost_evader"] == batch.loc[i, "steering_cost_evader"]
    # a ~ U(-1, 1): mean |a| near 1/2, over many states
    obs = np.random.default_rng(0).random((4000, OBSERVATION_DIM)).astype(np.float32)
    steer = RandomSteeringEvader(5)(obs)
    assert steer.min() >= -1 and steer.max() <= 1
    assert np.mean(np.abs(steer)) == pytest.approx(0.5, abs=0.02) and np.mean(steer) == pytest.approx(0, abs=0.03)
    np.testing.assert_array_equal(steer, RandomSteeringEvader(5)(obs))
    assert not np.allclose(steer, RandomSteeringEvader(6)(obs))


def test_names_roles_labels_and_ks():
    assert reference_pursuer_names((0, 40)) == ["scripted-k0", "scripted-k40", "oracle"]
    assert [reference_role(n) for n in ("scripted-k0", ORACLE, *REFERENCE_EVADERS)] == [
        "pursuer", "pursuer", "evader", "evader"]
    assert reference_label("scripted-k40") == "scripted k=40" and reference_label("random-steering") == "random steering"
    assert parse_ks("0, 10,40") == (0, 10, 40)
    for bad in ("", "a", "-1", "0,0", "1.5"):
        with pytest.raises(UsageError, match="--ks"):
            parse_ks(bad)
    with pytest.raises(UsageError, match="unknown reference player"):
        reference_player("chaser")



def test_scripted_players_act_the_same_on_column_major_states():
    # the vector views hand the scripted opponents column-major states (column_major = True)
    g = PEECGame(300)
    g.reset(np.arange(300))
    m = Mediator(g)
    m.reset()
    rng = np.random.default_rng(0)
    for _ in range(40):
        m.update(g.step(rng.uniform(-1, 1, 300), rng.uniform(-1, 1, 300), rng.random(300) < 0.1))
    (obs_p, obs_e), (col_p, col_e) = m.observations(), m.observations(column_major=("pursuer", "evader"))
    assert ScriptedPursuer.column_major and ScriptedEvader.column_major
    steer_rows, query_rows = ScriptedPursuer(7)(obs_p)
    steer_columns, query_columns = ScriptedPursuer(7)(col_p)
    assert steer_rows.tobytes() == steer_columns.tobytes() and query_rows.tobytes() == query_columns.tobytes()
    assert ScriptedEvader()(obs_e).tobytes() == ScriptedEvader()(col_e).tobytes()
    assert 0 < query_rows.sum() < 300
