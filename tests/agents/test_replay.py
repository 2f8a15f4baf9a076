"""The TD3 sequence replay and the split of rollouts into whole-episode sequences."""

import numpy as np
import pytest
from agent_helpers import fill

from peecctl.core.learning.agents.replay import SequenceReplay, split_into_sequences


def test_sequences_lie_inside_one_episode_with_full_history_or_exactly_burn_in_steps_of_it():
    replay = SequenceReplay(lanes=4, obs_dim=3, capacity=4000)
    fill(replay, 300)
    rng = np.random.default_rng(1)
    burn_in, length = 5, 8
    batch = replay.sample(256, length, burn_in, rng)
    assert batch.obs.shape == (burn_in + length, 256, 3) and batch.mask.shape == (burn_in + length, 256)
    obs, next_obs = batch.obs.numpy(), batch.next_obs.numpy()
    mask, inside = batch.mask.numpy(), batch.in_episode.numpy()
    for b in range(256):
        k = np.flatnonzero(inside[:, b])
        assert k[0] == 0 and np.all(np.diff(k) == 1)            # a prefix of the window
        assert len(set(obs[k, b, 0])) == 1                       # one episode
        np.testing.assert_array_equal(obs[k, b, 1], obs[0, b, 1] + np.arange(len(k)))  # consecutive steps
        np.testing.assert_array_equal(next_obs[k[:-1], b], obs[k[1:], b])  # next_obs_k == obs_{k+1}
        trained = np.flatnonzero(mask[:, b])
        assert 1 <= len(trained) <= length and np.all(np.diff(trained) == 1)
        assert set(trained) <= set(k)
        first = trained[0]
        # The history before the first trained step: the whole episode so far, or burn_in steps.
        assert obs[0, b, 1] == 0 or first == burn_in
        assert first <= burn_in
        # A sequence cut short ends with its episode's last step (or the newest stored step).
        if len(trained) < length and trained[-1] + 1 < burn_in + length:
            last = trained[-1]
            assert batch.terminated[last, b] or batch.truncated[last, b] or not inside[last + 1, b]
    # The window never runs past an episode end: no step after a terminated/truncated one.
    done = (batch.terminated | batch.truncated).numpy() & inside
    for b, k in zip(*np.nonzero(done.T), strict=True):
        assert not inside[k + 1:, b].any()


def test_terminal_steps_are_trained_and_both_kinds_of_end_are_kept_apart():
    replay = SequenceReplay(lanes=8, obs_dim=3, capacity=10_000)
    fill(replay, 200)
    batch = replay.sample(512, 8, 4, np.random.default_rng(0))
    mask = batch.mask.numpy()
    term, trunc = batch.terminated.numpy() & mask, batch.truncated.numpy() & mask
    assert term.sum() > 10 and trunc.sum() > 10 and not (term & trunc).any()


def test_ring_overwrite_and_idle_lanes_are_never_sampled_across():
    replay = SequenceReplay(lanes=3, obs_dim=3, capacity=3 * 50)  # 50 rows per lane
    fill(replay, 173, idle_lane=2)
    assert replay.stored_steps == 50 and len(replay) == 2 * 50
    batch = replay.sample(400, 10, 6, np.random.default_rng(2))
    inside = batch.in_episode.numpy()
    obs = batch.obs.numpy()
    # Only rows still stored: absolute steps 123..172. The step-in-episode counter never jumps,
    # so no window runs from the newest row into the oldest one.
    for b in range(400):
        k = np.flatnonzero(inside[:, b])
        np.testing.assert_array_equal(np.diff(obs[k, b, 1]), 1)
    # fill() numbers the episodes of lane l as l, l + 3, l + 6, ...: the idle lane 2 never appears.
    ids = obs[..., 0][inside].astype(int)
    assert set(ids % 3) == {0, 1}


def test_state_dict_round_trip_samples_identically():
    replay = SequenceReplay(lanes=2, obs_dim=3, capacity=200)
    fill(replay, 150)
    copy = SequenceReplay(lanes=2, obs_dim=3, capacity=200)
    copy.load_state_dict(replay.state_dict())
    a = replay.sample(16, 6, 3, np.random.default_rng(7))
    b = copy.sample(16, 6, 3, np.random.default_rng(7))
    for name in ("obs", "actions", "rewards", "next_obs", "terminated", "truncated", "mask", "in_episode"):
        np.testing.assert_array_equal(getattr(a, name).numpy(), getattr(b, name).numpy())
    assert copy.steps_added == 150
    with pytest.raises(ValueError, match="lanes"):
        SequenceReplay(lanes=3, obs_dim=3, capacity=200).load_state_dict(replay.state_dict())


def test_an_empty_replay_refuses_to_sample():
    with pytest.raises(ValueError, match="no valid transition"):
        SequenceReplay(lanes=2, obs_dim=3, capacity=10).sample(4, 3, 1, np.random.default_rng(0))


def test_split_into_sequences_cuts_at_episode_starts_and_padding():
    # 5 steps, 3 lanes. Lane 0: an episode starts at step 2. Lane 1: continuous.
    # Lane 2: padding from step 3 on (no running episode).
    starts = np.zeros((5, 3), bool)
    starts[2, 0] = True
    valid = np.ones((5, 3), bool)
    valid[3:, 2] = False
    seqs = split_into_sequences(starts, valid)
    assert seqs.count == 4
    got = sorted((int(lane), tuple(int(t) for t in seqs.steps[seqs.mask[:, n], n]), bool(seqs.continues[n]))
                 for n, lane in enumerate(seqs.lanes))
    assert got == [(0, (0, 1), True), (0, (2, 3, 4), False), (1, (0, 1, 2, 3, 4), True), (2, (0, 1, 2), True)]
    x = np.arange(15).reshape(5, 3)
    taken = seqs.take(x)
    assert taken.shape == (5, 4)
    np.testing.assert_array_equal(taken[seqs.mask], x[seqs.steps[seqs.mask], np.broadcast_to(seqs.lanes, (5, 4))[seqs.mask]])
    # An episode start at step 0 does not continue the rollout's initial state.
    starts[0, 1] = True
    again = split_into_sequences(starts, valid)
    assert not again.continues[list(again.lanes).index(1)]
    parts = seqs.minibatches(2, np.random.default_rng(0))
    assert [p.count for p in parts] == [2, 2]
    assert sorted(int(lane) for p in parts for lane in p.lanes) == sorted(int(lane) for lane in seqs.lanes)
