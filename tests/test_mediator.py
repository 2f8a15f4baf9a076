"""The Mediator: each player's internal state (SPEC section 3)."""

import numpy as np
import pytest

from peecctl.core.foundation.config import PEECConfig
from peecctl.core.simulation.game import PEECGame
from peecctl.core.simulation.mediator import (
    FIELD,
    OBSERVATION_DIM,
    Mediator,
    OpponentEstimate,
    observation_bounds,
)


def make(n=2):
    g = PEECGame(n)
    g.reset(np.arange(n), pursuer_state=(200.0, 300.0, 0.5), evader_state=(700.0, 600.0, -1.0),
            speed_ratio=2.0, shooting_radius=50.0)
    m = Mediator(g)
    m.reset()
    return g, m


def test_at_t0_both_players_know_the_start_state():
    g, m = make()
    obs_p, obs_e = m.observations()
    assert obs_p.shape == (2, OBSERVATION_DIM) and obs_p.dtype == np.float32
    np.testing.assert_allclose(obs_p[0, :4], [0.2, 0.3, np.cos(0.5), np.sin(0.5)], rtol=1e-6)
    np.testing.assert_allclose(obs_p[0, 4:8], [0.7, 0.6, np.cos(-1.0), np.sin(-1.0)], rtol=1e-6)
    np.testing.assert_allclose(obs_e[0, 4:6], [0.2, 0.3], rtol=1e-6)
    assert obs_p[0, FIELD["elapsed"]] == 0 and obs_p[0, FIELD["observed_now"]] == 1
    np.testing.assert_allclose(obs_p[0, 14:18], [1.0, 2.0, 0.025, 0.05], rtol=1e-6)


def test_without_query_the_opponent_position_is_stale_and_elapsed_grows():
    g, m = make()
    for _ in range(3):
        m.update(g.step([0, 0], [0, 0], [0, 0]))
    obs_p, _ = m.observations()
    np.testing.assert_allclose(obs_p[0, 4:6], [0.7, 0.6], rtol=1e-6)  # still the start position
    assert obs_p[0, FIELD["elapsed"]] == pytest.approx(3 / 1000)
    assert obs_p[0, FIELD["time"]] == pytest.approx(3 / 1000)
    assert obs_p[0, FIELD["observed_now"]] == 0
    # opponent model off: estimate = last observed, sigma 0
    np.testing.assert_allclose(obs_p[0, 9:11], obs_p[0, 4:6])
    assert obs_p[0, FIELD["sigma"]] == 0


def test_a_survived_query_shows_both_players_the_true_state():
    g, m = make()
    m.update(g.step([0, 0], [0, 0], [0, 0]))
    info = g.step([0, 0], [0, 0], [1, 0])
    m.update(info)
    assert info.observed[0] and not info.query[1]  # r_sh = 50 at ~500 m: the shot chance is 0.1%
    obs_p, obs_e = m.observations()
    np.testing.assert_allclose(obs_p[0, 4:6], g.evader_xy[0] / 1000, rtol=1e-6)
    np.testing.assert_allclose(obs_e[0, 4:6], g.pursuer_xy[0] / 1000, rtol=1e-6)
    assert obs_p[0, FIELD["elapsed"]] == 0 and obs_p[0, FIELD["observed_now"]] == 1
    assert obs_p[1, FIELD["elapsed"]] == pytest.approx(2 / 1000) and obs_p[1, FIELD["observed_now"]] == 0


def test_an_opponent_estimate_plugs_in_except_when_just_observed():
    g, m = make()
    m.update(g.step([0, 0], [0, 0], [0, 0]))
    estimate = OpponentEstimate(position=np.array([[400.0, 450.0], [1200.0, -5.0]]), sigma=np.array([30.0, 60.0]))
    obs_p, obs_e = m.observations(pursuer_estimate=estimate)
    np.testing.assert_allclose(obs_p[0, 9:12], [0.4, 0.45, 0.03], rtol=1e-6)
    np.testing.assert_allclose(obs_p[1, 9:11], [1.0, 0.0])  # clipped onto the map
    assert obs_e[0, FIELD["sigma"]] == 0  # the evader had no estimate
    inputs = m.opponent_model_inputs("pursuer")
    np.testing.assert_allclose(inputs["last_observed"][0], [700.0, 600.0, -1.0])
    np.testing.assert_allclose(inputs["elapsed"], [1.0, 1.0])
    m.reset([0])
    obs_p, _ = m.observations(pursuer_estimate=estimate)
    np.testing.assert_allclose(obs_p[0, 9:12], [*(g.evader_xy[0] / 1000), 0.0], rtol=1e-6)


def test_observations_lie_in_the_declared_bounds():
    g = PEECGame(256)
    g.reset(np.arange(256))
    m = Mediator(g)
    m.reset()
    low, high = observation_bounds(PEECConfig().game)
    rng = np.random.default_rng(0)
    for _ in range(50):
        m.update(g.step(rng.uniform(-1, 1, 256), rng.uniform(-1, 1, 256), rng.random(256) < 0.05))
        for obs in m.observations():
            assert np.all(obs >= low - 1e-6) and np.all(obs <= high + 1e-6)


def _stepped(n=64, features=None, steps=30, seed=0):
    """A game and its Mediator after ``steps`` random steps with queries (some observations)."""
    g = PEECGame(n)
    g.reset(np.arange(n))
    m = Mediator(g, features)
    m.reset()
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        m.update(g.step(rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.random(n) < 0.2))
    return g, m, rng


def test_update_with_restarted_slots_equals_update_then_reset():
    # the vector env restarts ended episodes and records the step's observations in one call
    results = []
    for together in (True, False):
        g, m, rng = _stepped()
        info = g.step(rng.uniform(-1, 1, 64), rng.uniform(-1, 1, 64), rng.random(64) < 0.3)
        restarted = np.array([5, 17, 40])
        g.reset([1000, 1001, 1002], restarted)
        if together:
            m.update(info, restarted=restarted)
        else:
            m.update(info)
            m.reset(restarted)
        results.append((*m.observations(), *m.state_dict().values()))
    assert info.observed.any()
    for a, b in zip(*results, strict=True):
        assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize("features", [None, {"pursuer": ("bearing", "distance"), "evader": ("opponent_heading",)}])
def test_observations_are_new_arrays_and_column_major_ones_hold_the_same_values(features):
    g, m, rng = _stepped(features=features)
    obs_p, obs_e = m.observations()
    kept_p, kept_e = obs_p.copy(), obs_e.copy()
    col_p, col_e = m.observations(column_major=("pursuer", "evader"))
    assert obs_p.flags.c_contiguous and obs_e.flags.c_contiguous
    assert col_p.flags.f_contiguous and col_e.flags.f_contiguous
    np.testing.assert_array_equal(col_p, obs_p)  # another layout of the same values
    np.testing.assert_array_equal(col_e, obs_e)
    m.update(g.step(rng.uniform(-1, 1, 64), rng.uniform(-1, 1, 64), np.ones(64, bool)))
    after_p, _ = m.observations(column_major=("pursuer",))
    # what was handed out before is not written over by later calls
    np.testing.assert_array_equal(obs_p, kept_p)
    np.testing.assert_array_equal(obs_e, kept_e)
    np.testing.assert_array_equal(col_p, kept_p)
    assert not np.array_equal(after_p, kept_p)
