"""The PettingZoo view: PettingZoo's own API and seed tests (parallel and AEC), and the same
episode as the Gymnasium views on the same seed and actions."""

import warnings

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("pettingzoo", reason="pettingzoo is not installed (pip install 'peecctl[pettingzoo]')")

from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, seed_test  # noqa: E402

from peecctl.core.simulation.envs import (  # noqa: E402
    EVADER_ID,
    PURSUER_ID,
    evader_action_space,
    pursuer_action_space,
)
from peecctl.core.simulation.game import PEECGame  # noqa: E402
from peecctl.envs import env, parallel_env  # noqa: E402

#: PettingZoo's API test resets with ``options={"options": 1}``: warned about and ignored.
IGNORED_OPTION = r"unknown reset options \['options'\]"


def test_parallel_api_test_and_seed_test_pass():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any other warning of PettingZoo's checks fails the test
        warnings.filterwarnings("ignore", message=IGNORED_OPTION)
        parallel_api_test(parallel_env(), num_cycles=1000)
        parallel_seed_test(parallel_env, num_cycles=500)


def test_the_aec_env_through_parallel_to_aec_passes_the_api_and_seed_tests():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=IGNORED_OPTION)
        # PettingZoo's recommendations that this game departs from on purpose: the paper's two
        # players have different actions (hybrid vs steering) and names, not player_0/player_1.
        for advice in ("Action space for each agent probably", "We recommend agents to be named",
                       "The class of action spaces is different", "Agents have different action space sizes"):
            warnings.filterwarnings("ignore", message=advice)
        api_test(env(), num_cycles=1000)
        seed_test(env, num_cycles=500)


def test_agents_spaces_reset_options_and_info_are_the_gymnasium_views():
    par = parallel_env()
    assert par.possible_agents == ["pursuer", "evader"] and par.agents == []
    assert par.action_space("pursuer") == pursuer_action_space()
    assert par.action_space("evader") == evader_action_space()
    gym_p = gym.make(PURSUER_ID).unwrapped
    assert par.observation_space("pursuer") == gym_p.observation_space == par.observation_space("evader")
    options = {"pursuer": (100.0, 200.0, 0.0), "evader": (400.0, 200.0, np.pi), "speed_ratio": 1.5,
               "shooting_radius": 60.0}
    obs, infos = par.reset(seed=3, options=options)
    gym_obs, gym_info = gym_p.reset(seed=3, options=options)
    assert par.agents == ["pursuer", "evader"]
    assert infos["pursuer"] == infos["evader"] == gym_info
    assert infos["pursuer"]["state"] == {"pursuer": (100.0, 200.0, 0.0), "evader": (400.0, 200.0, -np.pi)}
    assert infos["pursuer"]["outcome"] is None
    np.testing.assert_array_equal(obs["pursuer"], gym_obs)
    assert obs["evader"].dtype == np.float32 and obs["evader"].shape == (18,)
    with pytest.warns(UserWarning, match=r"unknown reset options \['speed'\]"):
        par.reset(options={"speed": 2})


def test_stepping_needs_both_actions_and_a_running_episode():
    par = parallel_env()
    with pytest.raises(gym.error.ResetNeeded):
        par.step({})
    par.reset(seed=0)
    with pytest.raises(ValueError, match=r"missing: \['evader'\]"):
        par.step({"pursuer": (np.zeros(1, np.float32), 0)})


def _scripted_actions(seed: int, steps: int):
    rng = np.random.default_rng(seed)
    return [((rng.uniform(-1, 1, 1).astype(np.float32), int(rng.random() < 0.05)),
             rng.uniform(-1, 1, 1).astype(np.float32)) for _ in range(steps)]


def test_a_pettingzoo_rollout_equals_the_gymnasium_views_rollouts():
    """Same seed, same actions: the pursuer's and the evader's Gymnasium views see exactly the
    observations, rewards and ends of the PettingZoo episode; one game underneath each."""
    actions = _scripted_actions(11, 1000)
    replay_e = iter(a for _, a in actions)
    replay_p = iter(p for p, _ in actions)
    gym_p = gym.make(PURSUER_ID, evader_policy=lambda obs: next(replay_e)).unwrapped
    gym_e = gym.make(EVADER_ID, pursuer_policy=lambda obs: next(replay_p)).unwrapped
    par = parallel_env()
    assert isinstance(par.episode.game, PEECGame) and par.episode.game.num_episodes == 1

    obs, infos = par.reset(seed=21)
    obs_p, info_p = gym_p.reset(seed=21)
    obs_e, info_e = gym_e.reset(seed=21)
    np.testing.assert_array_equal(obs["pursuer"], obs_p)
    np.testing.assert_array_equal(obs["evader"], obs_e)
    assert infos["pursuer"] == info_p == info_e
    steps, queries = 0, 0
    for pursuer_action, evader_action in actions:
        obs, rewards, terminations, truncations, infos = par.step({"pursuer": pursuer_action, "evader": evader_action})
        obs_p, reward_p, term_p, trunc_p, info_p = gym_p.step(pursuer_action)
        obs_e, reward_e, term_e, trunc_e, info_e = gym_e.step(evader_action)
        steps += 1
        queries += pursuer_action[1]
        np.testing.assert_array_equal(obs["pursuer"], obs_p)
        np.testing.assert_array_equal(obs["evader"], obs_e)
        assert rewards == {"pursuer": reward_p, "evader": reward_e}
        assert terminations == {"pursuer": term_p, "evader": term_e}
        assert truncations == {"pursuer": trunc_p, "evader": trunc_e}
        assert infos["pursuer"] == infos["evader"] == info_p == info_e
        if term_p or trunc_p:
            break
    assert par.agents == [] and infos["pursuer"]["outcome"] in {"capture", "shot", "timeout"}
    assert steps > 10 and queries > 0  # a real episode, with queries, was compared
