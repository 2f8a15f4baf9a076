"""Gymnasium views: registration, env checker, pinned scenarios, vector form, hybrid action wrapper."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import peecctl  # noqa: F401  (registers the ids)
from peecctl.core.simulation import envs
from peecctl.core.simulation.envs import EVADER_ID, PURSUER_ID, HybridActionToBox
from peecctl.core.simulation.game import PEECGame
from peecctl.core.simulation.mediator import FIELD


@pytest.mark.parametrize("env_id", [PURSUER_ID, EVADER_ID])
def test_env_checker_passes(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(env.unwrapped, skip_render_check=True)


def test_env_checker_passes_on_the_box_wrapper():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*different from the unwrapped")  # wrapped on purpose
        check_env(HybridActionToBox(gym.make(PURSUER_ID).unwrapped), skip_render_check=True)


def test_reset_options_pin_a_scenario_and_info_holds_the_true_state():
    env = gym.make(PURSUER_ID)
    obs, info = env.reset(seed=3, options={"pursuer": (100.0, 200.0, 0.0), "evader": (400.0, 200.0, np.pi),
                                           "speed_ratio": 1.5, "shooting_radius": 60.0})
    assert info["state"] == {"pursuer": (100.0, 200.0, 0.0), "evader": (400.0, 200.0, -np.pi)}
    assert info["outcome"] is None and info["speed_ratio"] == 1.5 and info["shooting_radius"] == 60.0
    assert obs[FIELD["evader_speed"]] == pytest.approx(1.5)
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(options={"speed": 2})


def test_evader_policy_given_at_construction_drives_the_evader():
    seen = []

    def straight(observation):
        seen.append(observation.shape)
        return np.zeros(1)

    env = gym.make(PURSUER_ID, evader_policy=straight)
    _, info = env.reset(seed=0, options={"evader": (500.0, 500.0, 0.25), "pursuer": (100.0, 100.0, 0.0)})
    _, reward, terminated, truncated, info = env.step((np.array([0.0], np.float32), 0))
    assert seen == [(18,)]
    assert info["state"]["evader"][2] == pytest.approx(0.25)  # it flew straight
    assert reward == pytest.approx(-0.5) and not terminated and not truncated


def test_episode_runs_to_an_outcome_with_spec_rewards():
    env = gym.make(EVADER_ID)
    env.reset(seed=1)
    total, done, steps = 0.0, False, 0
    while not done:
        _, reward, terminated, truncated, info = env.step(np.array([0.3], np.float32))
        total += reward
        steps += 1
        done = terminated or truncated
    assert info["outcome"] in {"capture", "shot", "timeout"} and steps <= 1000
    if info["outcome"] == "capture":
        assert terminated and total < -1000 + 0.5 * steps
    if info["outcome"] == "timeout":
        assert truncated and not terminated


def test_same_seed_same_episode_different_seed_different():
    def rollout(seed):
        env = gym.make(PURSUER_ID)
        obs, _ = env.reset(seed=seed)
        trace = [obs]
        for _ in range(50):
            obs, *_ = env.step((np.array([0.5], np.float32), 1))
            trace.append(obs)
        return np.array(trace)

    np.testing.assert_array_equal(rollout(7), rollout(7))
    assert not np.array_equal(rollout(7), rollout(8))


def test_vector_env_steps_a_batch_and_autoresets_next_step():
    env = gym.make_vec(PURSUER_ID, num_envs=16, vectorization_mode="vector_entry_point")
    assert env.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    assert env.unwrapped.game.num_episodes == 16
    obs, _ = env.reset(seed=0)
    assert obs.shape == (16, 18)
    ended_before = np.zeros(16, dtype=bool)
    resets_seen = 0
    for _ in range(400):
        obs, reward, terminated, truncated, infos = env.step((np.zeros((16, 1), np.float32), np.ones(16, int)))
        # lanes that ended on the previous step start over now: reward 0, fresh observation
        if ended_before.any():
            assert np.all(reward[ended_before] == 0)
            assert np.all(obs[ended_before, FIELD["time"]] == 0)
            resets_seen += ended_before.sum()
        ended_before = terminated | truncated
    assert resets_seen > 0


def test_vector_env_equals_the_game_stepped_directly():
    env = gym.make_vec(PURSUER_ID, num_envs=8, vectorization_mode="vector_entry_point").unwrapped
    env.reset(seed=5)
    g = PEECGame(8)
    g.reset(env.game.seeds.copy())
    np.testing.assert_array_equal(g.pursuer_state, env.game.pursuer_state)
    rng = np.random.default_rng(0)
    for _ in range(20):
        steer = rng.uniform(-1, 1, 8)
        evader = env.evader_policy(env._obs[1])
        env.step((steer[:, None], np.zeros(8, int)))
        g.step(steer, evader, np.zeros(8, int))
        np.testing.assert_allclose(g.evader_state, env.game.evader_state)


def test_hybrid_box_wrapper_queries_when_the_second_component_is_positive():
    env = HybridActionToBox(gym.make(PURSUER_ID))
    assert env.action_space.shape == (2,)
    env.reset(seed=0)
    assert env.action(np.array([0.2, 0.01])) == (pytest.approx(np.array([0.2], np.float32)), 1)
    assert env.action(np.array([0.2, -0.5]))[1] == 0
    assert env.action(np.array([0.2, 0.0]))[1] == 0
    _, _, _, _, info = env.step(np.array([0.0, 0.9], np.float32))
    assert info["query"] is True


@pytest.mark.parametrize("block", [5, envs.SEED_BLOCK])
@pytest.mark.parametrize("env_id", [PURSUER_ID, EVADER_ID])
def test_vector_env_episode_seeds_come_from_np_random_in_order(env_id, block, monkeypatch):
    # seeds are drawn ahead in blocks, but every episode gets the seed it would get one reset at a time
    monkeypatch.setattr(envs, "SEED_BLOCK", block)
    env = gym.make_vec(env_id, num_envs=16, vectorization_mode="vector_entry_point").unwrapped
    env.reset(seed=3)
    expected = iter(gym.utils.seeding.np_random(3)[0].integers(0, 2**62, size=5000, dtype=np.int64))
    np.testing.assert_array_equal(env.game.seeds, [next(expected) for _ in range(16)])
    actions = (np.ones((16, 1), np.float32), np.ones(16, int)) if env_id == PURSUER_ID else np.ones((16, 1), np.float32)
    ended = np.zeros(16, dtype=bool)
    restarts = 0
    for step in range(300):
        if step == 150:  # a reset without a seed goes on with the same stream
            env.reset()
            np.testing.assert_array_equal(env.game.seeds, [next(expected) for _ in range(16)])
            ended[:] = False
        _, _, terminated, truncated, _ = env.step(actions)
        for lane in np.flatnonzero(ended):
            assert env.game.seeds[lane] == next(expected)
            restarts += 1
        ended = terminated | truncated
    assert restarts >= 10


def test_vector_env_hands_out_new_observations_and_the_scripted_opponent_a_column_major_one():
    seen = []
    env = gym.make_vec(PURSUER_ID, num_envs=8, vectorization_mode="vector_entry_point",
                       evader_policy=lambda obs: seen.append(obs) or np.zeros(8)).unwrapped
    obs, _ = env.reset(seed=1)
    kept, evader_at_reset = obs.copy(), env._obs[1].copy()
    next_obs = env.step((np.zeros((8, 1), np.float32), np.zeros(8, int)))[0]
    env.step((np.zeros((8, 1), np.float32), np.zeros(8, int)))
    np.testing.assert_array_equal(obs, kept)  # the next steps did not write over it
    assert obs.flags.c_contiguous and next_obs.flags.c_contiguous
    assert all(o.flags.c_contiguous for o in seen)  # a policy of its own gets C-ordered states
    scripted = gym.make_vec(PURSUER_ID, num_envs=8, vectorization_mode="vector_entry_point").unwrapped
    scripted.reset(seed=1)
    assert scripted._obs[1].flags.f_contiguous and scripted._obs[0].flags.c_contiguous
    np.testing.assert_array_equal(scripted._obs[1], evader_at_reset)  # the same values in another layout
