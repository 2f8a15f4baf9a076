"""A learner computes only the lanes it plays (``step_on_lanes``, ``LearningPlayer.on_lanes``), and
nothing it learns changes: where reference or past players take some lanes (``training.opponents``)
the run is the same, bit for bit, as one in which every learner computes every lane."""

import contextlib

import numpy as np
import pytest
import torch

from peecctl.core.learning import opponents as lane_mixing
from peecctl.core.learning.agents.networks import LaneSubset, SequenceNet, step_on_lanes
from peecctl.core.learning.agents.player import LearningPlayer
from tests.training_checks import comparable, interrupted_run

OPPONENTS = ["training.opponents.reference_episodes=8", "training.opponents.reference_fraction=0.25",
             "training.opponents.past_fraction=0.5", "training.opponents.past_pool=2",
             "training.opponents.reference_pursuer=scripted-k20,scripted-k0", "training.opponents.reference_evader=flee"]


@pytest.mark.parametrize("out_dim", [1, 3])
@pytest.mark.parametrize("memory", ["lstm", "none"])
def test_a_step_on_some_lanes_gives_those_lanes_the_whole_batchs_numbers_and_leaves_the_others(memory, out_dim):
    torch.manual_seed(0)
    net = SequenceNet(12, 16, out_dim, memory)
    width = net.memory.state_width
    x = torch.randn(1, 64, 12)
    hidden = tuple(torch.randn(1, 64, width) for _ in range(2))
    whole, whole_hidden = net(x, hidden)
    placeholder = net.output_layer.bias  # the last layer's bias
    for count in (1, 3, 7, 31, 33, 35, 63):  # fewer lanes than COMPACT_MIN_LANES, and more; odd counts
        lanes = np.sort(np.random.default_rng(count).choice(64, count, replace=False))
        others = np.setdiff1d(np.arange(64), lanes)
        out, new_hidden = step_on_lanes(net, x, hidden, LaneSubset.of(lanes, 64))
        assert torch.equal(out[:, lanes], whole[:, lanes]), count
        assert torch.equal(out[:, others], placeholder.expand(1, len(others), out_dim)), count
        for h, h_whole, h_before in zip(new_hidden, whole_hidden, hidden, strict=True):
            assert torch.equal(h[:, lanes], h_whole[:, lanes]) and torch.equal(h[:, others], h_before[:, others])
    # no lane: nothing advances; every lane: the net itself
    out, same = step_on_lanes(net, x, hidden, LaneSubset.of([], 64))
    assert all(torch.equal(a, b) for a, b in zip(same, hidden, strict=True))
    assert LaneSubset.of(np.arange(64), 64) is None and torch.equal(step_on_lanes(net, x, hidden, None)[0], whole)


def _run(config, steps: int, every_lane: bool, monkeypatch):
    cut = []  # per on_lanes call: did the player compute some lanes only?
    if every_lane:  # the learners compute every lane, as before step_on_lanes
        monkeypatch.setattr(LearningPlayer, "on_lanes", lambda self, lanes: contextlib.nullcontext(self))
    else:  # the tiny networks on their own lanes too (by default only networks of SPEC's width are cut)
        monkeypatch.setattr(lane_mixing, "LANE_SUBSET_MIN_HIDDEN", 0)
        on_lanes = LearningPlayer.on_lanes
        monkeypatch.setattr(LearningPlayer, "on_lanes", lambda self, lanes: cut.append(lanes is not None) or on_lanes(self, lanes))
    trainer, sink = interrupted_run(config, steps, save=False)
    monkeypatch.undo()
    assert every_lane or any(cut)  # the cut ran
    return trainer, sink


class _Player:
    def __init__(self, hidden_dim):
        self.hidden_dim, self.asked = hidden_dim, []

    def on_lanes(self, lanes):
        self.asked.append(lanes)
        return contextlib.nullcontext(self)


def test_only_players_of_specs_width_compute_their_lanes_alone():
    lanes = LaneSubset.of(np.arange(40), 256)
    wide, narrow = _Player(256), _Player(64)  # SPEC's width; the quick profile's (the cut costs more than it saves)
    for player in (wide, narrow):
        with lane_mixing._on_lanes(player, lanes):
            pass
    assert wide.asked == [lanes] and narrow.asked == [None]
    with lane_mixing._on_lanes(object(), lanes) as scripted:  # a scripted player: every lane, nothing asked
        assert scripted is None


def test_learners_that_compute_only_their_lanes_learn_exactly_what_they_learned_computing_every_lane(
        tiny_config, monkeypatch):
    # reference lanes (the default's), past-checkpoint lanes and co-trained lanes, each learner on 32 or more
    opponents = OPPONENTS
    # 64 lanes: each learner's share (32 or more) is computed apart from the rest
    # (fewer TD3 updates than the tiny config's, for time)
    config = tiny_config(*opponents, "training.parallel_episodes=64", "training.validate_every=32",
                         "agents.pursuer.td3.update_every=128", "agents.evader.td3.update_every=128", episodes=160)
    subset, subset_rows = _run(config, 200, every_lane=False, monkeypatch=monkeypatch)
    whole, whole_rows = _run(config, 200, every_lane=True, monkeypatch=monkeypatch)
    assert subset.pursuer.navigation.updates > 0 and subset.evader.navigation.updates > 0  # real updates ran
    assert subset.pursuer.query.updates > 0 and subset.episodes_done > 64
    if subset.opponents.past is not None:
        assert subset.opponents.episodes[3] > 0 and subset.opponents.episodes[4] > 0  # past players took lanes
    assert comparable(subset_rows.rows) == comparable(whole_rows.rows)
    for role in ("pursuer", "evader"):
        mine, theirs = subset.players[role].state_dict(), whole.players[role].state_dict()
        for module in ("navigation", "opponent_model"):
            for net in ("actor", "net"):
                if net in mine[module]:
                    for key, value in mine[module][net].items():
                        assert torch.equal(value, theirs[module][net][key]), (role, module, net, key)
        replay_a, replay_b = subset.players[role].replay, whole.players[role].replay
        assert np.array_equal(replay_a.valid, replay_b.valid) and np.array_equal(replay_a.obs, replay_b.obs)
