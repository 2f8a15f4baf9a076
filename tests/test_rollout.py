"""Episodes played to records, and the named seed streams."""

import numpy as np

from peecctl.core.foundation.config import PEECConfig
from peecctl.core.foundation.seeding import EVALUATION, TRAINING, VALIDATION, episode_seeds
from peecctl.core.simulation.mediator import OpponentEstimate
from peecctl.core.simulation.rollout import ScriptedPlayer, play_episodes
from peecctl.core.simulation.scripted import ScriptedEvader, ScriptedPursuer


def test_seed_streams_are_deterministic_extendable_and_disjoint():
    a = episode_seeds(0, 1000, TRAINING)
    np.testing.assert_array_equal(a, episode_seeds(0, 1000, TRAINING))
    np.testing.assert_array_equal(a[600:], episode_seeds(0, 400, TRAINING, start=600))
    assert len(set(a)) == 1000 and a.min() >= 0
    others = set(episode_seeds(0, 1000, VALIDATION)) | set(episode_seeds(0, 1000, EVALUATION))
    assert not set(a) & others
    assert not set(a) & set(episode_seeds(1, 1000, TRAINING))


def test_records_of_scripted_episodes():
    config = PEECConfig()
    seeds = episode_seeds(3, 40, EVALUATION)
    records = play_episodes(config, seeds, ScriptedPlayer(ScriptedPursuer(25)), ScriptedPlayer(ScriptedEvader()),
                            series=True)
    assert list(records["seed"]) == list(seeds)
    for _, r in records.iterrows():
        assert r["queries"] == len(r["query_steps"]) == len(r["query_distances"])
        assert all(t % 25 == 0 and 0 < t < r["length"] for t in r["query_steps"])
        if r["outcome"] == "shot":
            assert r["query_steps"][-1] == r["length"] - 1  # the last query ended the episode
        assert len(r["sigma_pursuer"]) == r["length"] and np.isnan(r["sigma_pursuer"]).all()
        assert 0 <= r["steering_cost_pursuer"] <= 1
    timeouts = records[records["outcome"] == "timeout"]
    np.testing.assert_allclose(timeouts["length"], 1000)


class FixedEstimator(ScriptedPlayer):
    """A pursuer whose 'opponent model' says the evader is at the map centre with sigma 40 m."""

    def __init__(self):
        super().__init__(ScriptedPursuer(10))
        self.inputs = []

    def estimate(self, inputs):
        self.inputs.append(inputs)
        n = len(inputs["elapsed"])
        return OpponentEstimate(position=np.full((n, 2), 500.0), sigma=np.full(n, 40.0))


def test_the_opponent_model_predicts_before_seeing_the_answer_and_its_sigma_is_recorded():
    pursuer = FixedEstimator()
    records = play_episodes(PEECConfig(), [1, 2], pursuer, ScriptedPlayer(ScriptedEvader()), series=True)
    # At a query step the model's input still holds the old observation: t - t0 = 10 steps.
    first_query = [inp["elapsed"] for inp in pursuer.inputs][9]
    assert np.all(first_query == 10.0)
    sigma = records.loc[0, "sigma_pursuer"]
    # the pursuer saw sigma 40 except just after a survived query (t = t0), where it saw 0
    steps_after_query = np.array(records.loc[0, "query_steps"]) + 1
    seen_zero = np.flatnonzero(sigma == 0) + 1  # sigma[i] is the state of step i + 1
    assert set(seen_zero) <= set(steps_after_query)
    assert np.all(sigma[sigma != 0] == np.float32(40.0))


def _play(monkeypatch, compact: bool, config, make_players, seeds):
    import peecctl.core.simulation.rollout as rollout

    monkeypatch.setattr(rollout, "COMPACT_MIN_LANES", 8 if compact else 10**9)
    pursuer, evader = make_players()
    return play_episodes(config, seeds, pursuer, evader, series=True, positions=True)


def test_dropping_finished_episodes_from_the_batch_changes_no_record(monkeypatch):
    config = PEECConfig()
    seeds = np.arange(120)
    make = lambda: (ScriptedPlayer(ScriptedPursuer(7)), ScriptedPlayer(ScriptedEvader()))  # noqa: E731
    whole = _play(monkeypatch, False, config, make, seeds)
    compacted = _play(monkeypatch, True, config, make, seeds)
    assert whole["length"].min() < whole["length"].max() / 2  # episodes end at different times: compaction ran
    for column in ("outcome", "length", "queries", "query_steps", "query_distances", "pursuer_payoff", "evader_payoff",
                   "steering_cost_pursuer", "speed_ratio", "shooting_radius"):
        assert whole[column].astype(str).tolist() == compacted[column].astype(str).tolist(), column
    for column in ("pursuer_xy", "evader_xy", "sigma_pursuer"):
        for a, b in zip(whole[column], compacted[column], strict=True):
            np.testing.assert_array_equal(a, b)


def test_learned_players_keep_their_memory_when_the_batch_shrinks(monkeypatch, tiny_config):
    from peecctl.core.learning.methods import build_players

    config = tiny_config("game.horizon=300")

    def make():
        players = build_players(config, learning=False)
        return players["pursuer"], players["evader"]

    whole = _play(monkeypatch, False, config, make, np.arange(100))
    compacted = _play(monkeypatch, True, config, make, np.arange(100))
    assert whole["length"].min() < 150 and whole["length"].max() == 300
    assert whole["outcome"].tolist() == compacted["outcome"].tolist()
    assert whole["length"].tolist() == compacted["length"].tolist()
    assert whole["query_steps"].tolist() == compacted["query_steps"].tolist()
    # a memory cut to the wrong lanes would send the policies elsewhere; float rounding of
    # another batch size moves them by micrometres
    worst = max(np.abs(a - b).max() for a, b in zip(whole["pursuer_xy"], compacted["pursuer_xy"], strict=True))
    assert worst < 1e-3


def test_players_acting_at_once_on_two_threads_play_the_same_episodes(tiny_config):
    """The co-training loop's pool: the pursuer and the evader act (and estimate) at the same
    time, every op in one thread, so each record is the one of acting one after the other."""
    from concurrent.futures import ThreadPoolExecutor

    import torch

    from peecctl.core.learning.methods import build_players

    config = tiny_config("game.horizon=200")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        records = []
        for pool in (None, ThreadPoolExecutor(1)):
            players = build_players(config, learning=False)
            records.append(play_episodes(config, np.arange(30), players["pursuer"], players["evader"],
                                         series=True, positions=True, pool=pool))
    finally:
        torch.set_num_threads(threads)
    serial, parallel = records
    assert serial["outcome"].nunique() > 1 or serial["length"].nunique() > 1  # the episodes differ
    for column in ("outcome", "length", "query_steps", "pursuer_payoff", "evader_payoff"):
        assert serial[column].tolist() == parallel[column].tolist()
    for column in ("pursuer_xy", "evader_xy", "sigma_pursuer"):
        for a, b in zip(serial[column], parallel[column], strict=True):
            np.testing.assert_array_equal(a, b)
