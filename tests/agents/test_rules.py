"""The heuristic baselines' query rules: exactly the specified query pattern, inside whole episodes."""

import numpy as np
import pytest

from peecctl.core.foundation.config import load_config
from peecctl.core.learning.methods import build_players, method_label, table_methods
from peecctl.core.simulation.mediator import FIELD, OBSERVATION_DIM
from peecctl.core.simulation.rollout import play_episodes
from peecctl.core.simulation.rules import (
    PeriodicCommunication,
    RandomCommunication,
    shot_probability,
)


def observations(n: int, rng) -> np.ndarray:
    obs = rng.random((n, OBSERVATION_DIM)).astype(np.float32)
    obs[:, FIELD["shooting_radius"]] = rng.uniform(0.025, 0.1, n)
    return obs


@pytest.mark.parametrize("k", [5, 30])
def test_periodic_queries_on_every_multiple_of_k_and_never_at_the_start(tiny_config, k):
    config = tiny_config("method.name=periodic", f"method.k={k}")
    players = build_players(config, learning=False)
    records = play_episodes(config, np.arange(12), players["pursuer"], players["evader"])
    assert records["queries"].sum() > 0
    for _, row in records.iterrows():
        # every step t = k, 2k, ... the episode lasted through, and no other
        expected = list(range(k, row["length"], k))
        assert row["query_steps"] == expected[: len(row["query_steps"])]
        if row["outcome"] != "shot":
            assert row["query_steps"] == expected


def test_periodic_reads_the_step_from_the_observation():
    game = load_config().game
    obs = np.zeros((6, OBSERVATION_DIM), np.float32)
    obs[:, FIELD["time"]] = np.array([0, 9, 10, 11, 20, 990]) / game.max_steps
    assert PeriodicCommunication(game, 10)(obs).tolist() == [0, 0, 1, 0, 1, 1]


def test_random_communication_queries_at_rate_one_minus_p_shot():
    game = load_config().game
    rng = np.random.default_rng(0)
    rule = RandomCommunication(game, seed=7)
    obs = observations(64, rng)
    # the same state always gets the same draw, whatever else is in the batch
    assert np.array_equal(rule(obs), rule(obs))
    assert np.array_equal(rule(obs[10:20]), rule(obs)[10:20])
    # across many states the rate is 1 - p_shot
    batch = observations(40_000, rng)
    batch[:, FIELD["own_x"]] = batch[:, FIELD["opponent_x"]] + 0.05  # d = 50 m
    batch[:, FIELD["own_y"]] = batch[:, FIELD["opponent_y"]]
    batch[:, FIELD["shooting_radius"]] = 0.05  # r_sh = 50 m: p_shot = 1/2
    assert shot_probability(batch[:1], game)[0] == pytest.approx(0.5)
    assert rule(batch).mean() == pytest.approx(0.5, abs=0.01)
    far = batch.copy()
    far[:, FIELD["own_x"]] = far[:, FIELD["opponent_x"]] + 0.2  # d = 200 m: p_shot = 1/16
    assert rule(far).mean() == pytest.approx(15 / 16, abs=0.01)
    # another seed draws differently
    assert not np.array_equal(RandomCommunication(game, seed=8)(batch), rule(batch))


def test_no_communication_never_queries(tiny_config):
    config = tiny_config("method.name=no-comm")
    players = build_players(config, learning=False)
    records = play_episodes(config, np.arange(6), players["pursuer"], players["evader"])
    assert records["queries"].sum() == 0 and (records["outcome"] != "shot").all()


def test_table_one_has_twelve_rows_with_periodic_once_per_k():
    rows = table_methods()
    assert len(rows) == 12
    labels = [method_label(load_config(None, [f"method.{k}={v}" for k, v in r["method"].items()])) for r in rows]
    assert labels[:3] == ["shadow", "no-comm", "random-comm"]
    assert [lab for lab in labels if lab.startswith("periodic")] == [f"periodic k={k}" for k in (5, 10, 20, 30, 40, 50)]
