"""The PEEC game: dynamics, boundary, capture, shots, rewards, seeding, batching (SPEC 1-2)."""

import dataclasses

import numpy as np
import pytest

from peecctl.core.foundation.config import GameConfig, PEECConfig, RewardConfig
from peecctl.core.simulation.game import CAPTURE, RUNNING, SHOT, TIMEOUT, PEECGame, wrap_angle
from peecctl.core.simulation.mediator import Mediator
from peecctl.core.simulation.scripted import ScriptedEvader, ScriptedPursuer

V_REF = GameConfig().reference_speed
U = GameConfig().lateral_acceleration


def pinned_game(pursuer, evader, rho=1.0, r_sh=50.0, n=1, game=None, rewards=None, seeds=None):
    g = PEECGame(n, game or GameConfig(), rewards or RewardConfig())
    g.reset(np.arange(n) if seeds is None else seeds, speed_ratio=rho, shooting_radius=r_sh,
            pursuer_state=pursuer, evader_state=evader)
    return g


def test_straight_line_motion_at_speed_v():
    g = pinned_game((100.0, 200.0, 0.3), (800.0, 800.0, -2.0), rho=2.5)
    for _ in range(5):
        g.step(0.0, 0.0, 0)
    np.testing.assert_allclose(g.pursuer_xy[0], [100 + 5 * V_REF * np.cos(0.3), 200 + 5 * V_REF * np.sin(0.3)])
    v_e = 2.5 * V_REF
    np.testing.assert_allclose(g.evader_xy[0], [800 + 5 * v_e * np.cos(-2.0), 800 + 5 * v_e * np.sin(-2.0)])
    assert g.pursuer_psi[0] == pytest.approx(0.3) and g.evader_psi[0] == pytest.approx(-2.0)


@pytest.mark.parametrize("steer", [1.0, -1.0])
def test_full_steering_turns_on_a_circle_of_radius_v2_over_u(steer):
    psi0 = 0.7
    g = pinned_game((500.0, 500.0, psi0), (100.0, 100.0, 0.0))
    radius = V_REF**2 / U
    side = np.sign(steer)
    center = np.array([500 - side * radius * np.sin(psi0), 500 + side * radius * np.cos(psi0)])
    omega = steer * U / V_REF
    for k in range(1, 12):
        g.step(steer, 0.0, 0)
        assert np.linalg.norm(g.pursuer_xy[0] - center) == pytest.approx(radius, rel=1e-9)
        assert g.pursuer_psi[0] == pytest.approx(float(wrap_angle(np.array(psi0 + k * omega))), abs=1e-9)


def test_heading_stays_wrapped_in_minus_pi_pi():
    g = pinned_game((500.0, 500.0, 3.1), (100.0, 100.0, -3.1))
    for _ in range(40):
        g.step(1.0, -1.0, 0)
        for psi in (g.pursuer_psi[0], g.evader_psi[0]):
            assert -np.pi <= psi < np.pi
    assert wrap_angle(np.array([np.pi]))[0] == pytest.approx(-np.pi)


def test_boundary_clipping_sets_the_flag_and_costs_alpha_b():
    g = pinned_game((998.0, 500.0, 0.0), (100.0, 100.0, np.pi / 2))
    info = g.step(0.5, 0.0, 0)
    assert g.pursuer_xy[0, 0] == 1000.0 and g.pursuer_xy[0, 1] == pytest.approx(500.0, abs=1.0)
    assert info.hit_boundary_pursuer[0] and not info.hit_boundary_evader[0]
    assert g.pursuer_psi[0] == pytest.approx(0.5 * U / V_REF)  # heading unchanged by the clip
    assert info.reward_pursuer[0] == pytest.approx(-0.5 - 10.0 - 0.5 * 0.5)
    assert info.reward_evader[0] == pytest.approx(0.5)


def test_players_crossing_inside_one_step_are_captured():
    # dt = 2 s: the players close 2 * (7.72 + 30.87) = 77 m per step, so they pass through
    # each other inside one step; both ends of the step are farther apart than r_c.
    game = dataclasses.replace(GameConfig(), dt=2.0)
    g = pinned_game((400.0, 500.0, 0.0), (426.0, 500.0, np.pi), rho=4.0, game=game)
    info = g.step(0.0, 0.0, 0)
    assert info.distance[0] > 25 and np.hypot(26, 0) > 25
    assert info.min_distance[0] == pytest.approx(0.0, abs=1e-6)
    assert info.outcome[0] == CAPTURE and info.terminated[0] and not info.truncated[0]


@pytest.mark.parametrize("offset, captured", [(30.0, False), (20.0, True)])
def test_capture_only_when_passing_closer_than_capture_radius(offset, captured):
    game = dataclasses.replace(GameConfig(), dt=2.0)
    g = pinned_game((400.0, 500.0, 0.0), (460.0, 500.0 + offset, np.pi), rho=4.0, game=game)
    info = g.step(0.0, 0.0, 0)
    assert info.min_distance[0] == pytest.approx(offset)
    assert (info.outcome[0] == CAPTURE) == captured


@pytest.mark.parametrize("distance_over_radius, expected", [(1.0, 0.5), (2.0, 0.25)])
def test_a_query_at_distance_r_is_shot_with_probability_two_to_minus_r_over_rsh(distance_over_radius, expected):
    n, r_sh = 20_000, 50.0
    gap = distance_over_radius * r_sh
    # Both fly +x at the same speed, so the distance after the move is exactly `gap`.
    g = pinned_game((500.0, 500.0, 0.0), (500.0 + gap, 500.0, 0.0), rho=1.0, r_sh=r_sh, n=n)
    info = g.step(np.zeros(n), np.zeros(n), np.ones(n))
    np.testing.assert_allclose(info.distance, gap)
    tolerance = 4 * np.sqrt(expected * (1 - expected) / n)
    assert abs(info.shot.mean() - expected) < tolerance
    assert np.array_equal(info.outcome == SHOT, info.shot)
    assert np.array_equal(info.observed, ~info.shot)
    assert np.all(info.reward_pursuer[info.shot] == pytest.approx(-0.5 - 100.0))


def test_query_in_a_capture_step_counts_but_cannot_be_shot():
    g = pinned_game((500.0, 500.0, 0.0), (530.0, 500.0, np.pi), rho=1.0, r_sh=1e9)
    info = g.step(0.0, 0.0, 1)
    assert info.outcome[0] == CAPTURE and info.query[0] and not info.shot[0]
    assert info.reward_pursuer[0] == pytest.approx(1000 - 0.5)
    assert info.reward_evader[0] == pytest.approx(0.5 - 1000)


def test_steering_episode_payoffs_sum_to_the_hand_computed_values():
    game = dataclasses.replace(GameConfig(), horizon=20.0)
    g = pinned_game((300.0, 300.0, 0.0), (800.0, 800.0, 0.0), rho=0.5, game=game)
    total_p = total_e = 0.0
    while not g.done.all():
        info = g.step(0.5, -1.0, 0)
        total_p += info.reward_pursuer[0]
        total_e += info.reward_evader[0]
    assert g.outcome[0] == TIMEOUT and g.step_count[0] == 20
    assert total_p == pytest.approx(20 * (-0.5 - 0.5 * 0.5))
    assert total_e == pytest.approx(20 * (0.5 - 0.5 * 1.0))


def test_capture_episode_payoff():
    # Evader ahead by 100 m, flying away at rho = 0.1: the gap closes 0.9 v_ref per step,
    # below r_c = 25 m after step 11 (100 - 11 * 6.945 = 23.6; after 10 it is 30.6).
    g = pinned_game((300.0, 500.0, 0.0), (400.0, 500.0, 0.0), rho=0.1)
    total_p = total_e = 0.0
    while not g.done.all():
        info = g.step(0.0, 0.0, 0)
        total_p += info.reward_pursuer[0]
        total_e += info.reward_evader[0]
    assert g.outcome[0] == CAPTURE and g.step_count[0] == 11
    assert total_p == pytest.approx(1000 - 0.5 * 11)
    assert total_e == pytest.approx(0.5 * 11 - 1000)


def test_timeout_after_horizon_over_dt_steps():
    g = PEECGame(3, dataclasses.replace(GameConfig(), horizon=10.0, dt=0.5))
    g.reset([1, 2, 3], pursuer_state=(100, 100, 0), evader_state=(900, 900, 0), speed_ratio=0.1)
    steps = 0
    while not g.done.all():
        info = g.step(0.0, 0.0, 0)
        steps += 1
    assert steps == 20 and np.all(g.outcome == TIMEOUT) and info.truncated.all() and not info.terminated.any()


def test_start_states_follow_spec_ranges():
    g = PEECGame(2000)
    g.reset(np.arange(2000))
    assert np.all(g.distance() >= 100.0)
    assert g.speed_ratio.min() >= 0.1 and g.speed_ratio.max() <= 4.0
    assert g.shooting_radius.min() >= 25 and g.shooting_radius.max() <= 100
    assert np.all((g.pursuer_xy >= 0) & (g.pursuer_xy <= 1000))
    assert np.all((g.pursuer_psi >= -np.pi) & (g.pursuer_psi < np.pi))
    assert g.speed_ratio.std() > 0.5  # really drawn per episode


def test_pinning_one_parameter_keeps_the_other_draws():
    free, pinned = PEECGame(50), PEECGame(50)
    free.reset(np.arange(50))
    pinned.reset(np.arange(50), shooting_radius=75.0)
    np.testing.assert_array_equal(free.pursuer_xy, pinned.pursuer_xy)
    np.testing.assert_array_equal(free.speed_ratio, pinned.speed_ratio)
    assert np.all(pinned.shooting_radius == 75.0)


def run_scripted(n_slots, seeds, config=None):
    """Trajectories (steps, B, 6) of scripted players on the given seeds, played in one game."""
    config = config or PEECConfig()
    g = PEECGame(n_slots, config.game, config.rewards)
    g.reset(seeds)
    m = Mediator(g)
    m.reset()
    pursuer, evader = ScriptedPursuer(7, config.game), ScriptedEvader()
    states, rewards = [], []
    while not g.done.all():
        obs_p, obs_e = m.observations()
        steer, query = pursuer(obs_p)
        info = g.step(steer, evader(obs_e), query)
        m.update(info)
        states.append(np.hstack([g.pursuer_state, g.evader_state]))
        rewards.append(np.stack([info.reward_pursuer, info.reward_evader], axis=1))
    return np.array(states), np.array(rewards), g.outcome.copy()


def test_the_same_episode_seed_replays_the_same_episode():
    a = run_scripted(4, [11, 12, 13, 14])
    b = run_scripted(4, [11, 12, 13, 14])
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    c = run_scripted(4, [21, 22, 23, 24])
    assert a[0].shape != c[0].shape or not np.array_equal(a[0], c[0])


def test_a_batch_gives_the_same_trajectories_as_single_episodes():
    seeds = [5, 6, 7, 8, 9, 10]
    batch_states, batch_rewards, batch_outcome = run_scripted(len(seeds), seeds)
    for i, seed in enumerate(seeds):
        states, rewards, outcome = run_scripted(1, [seed])
        length = len(states)
        np.testing.assert_allclose(batch_states[:length, i], states[:, 0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(batch_rewards[:length, i], rewards[:, 0], rtol=0, atol=1e-9)
        assert np.all(batch_rewards[length:, i] == 0)  # frozen after its end
        assert batch_outcome[i] == outcome[0]


def test_ended_episodes_can_be_reset_individually_while_the_batch_runs():
    g = pinned_game([(500, 500, 0), (100, 100, 0)], [(530, 500, np.pi), (900, 900, 0)], n=2, rho=1.0)
    info = g.step([0, 0], [0, 0], [0, 0])
    assert info.outcome.tolist() == [CAPTURE, RUNNING]
    before = g.evader_xy[1].copy()
    info = g.step([0, 0], [0, 0], [0, 0])
    assert not info.active[0] and info.reward_pursuer[0] == 0 and g.step_count[0] == 1
    assert not np.array_equal(g.evader_xy[1], before)
    g.reset([99], [0])
    assert g.outcome.tolist() == [RUNNING, RUNNING] and g.step_count.tolist() == [0, 2]
    info = g.step([0, 0], [0, 0], [0, 0])
    assert info.active.all()


def test_starts_drawn_together_and_placed_in_slots_equal_a_reset():
    # what the vector env does (draw many starts at once, place a few) leaves the game as reset() does
    seeds = np.array([11, 3, 500, 7, 42])
    starts = PEECGame(1).draw_starts(seeds)
    placed, reset = PEECGame(8), PEECGame(8)
    placed.reset(np.arange(8))
    reset.reset(np.arange(8))
    placed.start(starts.take(slice(1, 4)), [6, 0, 2])
    reset.reset(seeds[1:4], [6, 0, 2])
    for name in PEECGame.STATE_ARRAYS:
        assert getattr(placed, name).tobytes() == getattr(reset, name).tobytes(), name
    alone = [PEECGame(1).draw_starts([seed]) for seed in seeds]
    for name in ("speed_ratio", "shooting_radius", "keys"):
        np.testing.assert_array_equal(getattr(starts, name), np.concatenate([getattr(s, name) for s in alone]))
    for name in starts.PLAYER_ARRAYS:
        np.testing.assert_array_equal(getattr(starts, name), np.concatenate([getattr(s, name) for s in alone], axis=1))
    pinned = PEECGame(1).draw_starts(seeds, speed_ratio=1.5, evader_state=(10.0, 20.0, 0.5))
    assert np.all(pinned.speed_ratio == 1.5) and np.all(pinned.x[1] == 10.0)
    np.testing.assert_array_equal(pinned.x[0], starts.x[0])  # pinning keeps the other draws
    with pytest.raises(ValueError, match=">= 0"):
        PEECGame(1).draw_starts([-1])


def test_shot_draws_with_the_mixed_counter_table_equal_the_direct_hash():
    # a game keeps the mixed shot counters of every step; without the table it hashes each draw
    games = []
    for table in (True, False):
        g = pinned_game((300.0, 300.0, 0.0), (340.0, 300.0, 0.0), r_sh=40.0, n=64, seeds=np.arange(64))
        if not table:
            g._shot_counters = None
        games.append(g)
    rng = np.random.default_rng(0)
    shots = 0
    for _ in range(60):
        steer, query = rng.uniform(-1, 1, (2, 64)), rng.random(64) < 0.5
        with_table, direct = (g.step(steer[0], steer[1], query) for g in games)
        np.testing.assert_array_equal(with_table.shot, direct.shot)
        np.testing.assert_array_equal(with_table.observed, direct.observed)
        shots += int(direct.shot.sum())
    assert 0 < shots < 64


def test_zero_steering_lanes_beside_turning_lanes_move_straight():
    # sinc(0) = 1 in a batch where the other lanes turn (no division by zero, no NaN)
    g = pinned_game((100.0, 200.0, 0.3), (800.0, 800.0, -2.0), n=3)
    g.step(np.array([0.0, 1.0, -0.0]), np.array([0.5, 0.0, 1.0]), 0)
    np.testing.assert_allclose(g.x[0, [0, 2]], 100 + V_REF * GameConfig().dt * np.cos(0.3))
    assert np.all(np.isfinite(g.x)) and g.x[0, 1] != g.x[0, 0]
