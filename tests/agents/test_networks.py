"""The memory core: resets at episode starts, the feed-forward ablation, the critic's structure."""

import torch

from peecctl.core.learning.agents.networks import MemoryCore, QNet, SequenceNet, reset_lanes


def _core(memory="lstm", seed=0):
    torch.manual_seed(seed)
    return MemoryCore(5, 8, memory)


def test_an_episode_start_zeroes_that_lane_and_only_that_lane():
    core = _core()
    x = torch.randn(7, 3, 5)
    starts = torch.zeros(7, 3, dtype=torch.bool)
    starts[4, 0] = True  # lane 0 starts a new episode at step 4
    starts[2, 2] = True
    out, _ = core(x, None, starts)
    continuous, _ = core(x)
    fresh0, _ = core(x[4:, :1])
    fresh2, _ = core(x[2:, 2:3])
    torch.testing.assert_close(out[4:, 0], fresh0[:, 0])          # lane 0 after the start: a fresh memory
    torch.testing.assert_close(out[:4, 0], continuous[:4, 0])     # before the start: unchanged
    torch.testing.assert_close(out[:, 1], continuous[:, 1])       # lane 1 never starts: continuous
    torch.testing.assert_close(out[2:, 2], fresh2[:, 0])
    # Without the reset the memory of the old episode would leak into the new one.
    assert (continuous[4:, 0] - fresh0[:, 0]).abs().max() > 1e-3


def test_starting_from_a_state_and_splitting_a_sequence_agree_with_one_pass():
    core = _core()
    x = torch.randn(6, 2, 5)
    whole, h_whole = core(x)
    first, h = core(x[:3])
    second, h_end = core(x[3:], h)
    torch.testing.assert_close(torch.cat([first, second]), whole)
    torch.testing.assert_close(h_end[1], h_whole[1])


def test_reset_lanes_zeroes_the_masked_lanes():
    h = (torch.ones(1, 3, 4), torch.full((1, 3, 4), 2.0))
    h0, c0 = reset_lanes(h, torch.tensor([False, True, False]))
    assert h0[0, 1].abs().sum() == 0 and c0[0, 1].abs().sum() == 0
    assert h0[0, 0].sum() == 4 and c0[0, 2].sum() == 8


def test_memory_none_is_feed_forward_of_equal_width_with_an_empty_state():
    lstm, ff = SequenceNet(5, 8, 2, "lstm"), SequenceNet(5, 8, 2, "none")
    # Every layer after the memory is the same; the memory is a Linear(5, 8) + tanh.
    assert [p.shape for p in lstm.head.parameters()] == [p.shape for p in ff.head.parameters()]
    assert [p.shape for p in ff.memory.parameters()] == [torch.Size([8, 5]), torch.Size([8])]
    hidden = ff.initial_state(3)
    assert hidden[0].shape == (1, 3, 0)
    x = torch.randn(4, 3, 5)
    out, _ = ff(x, hidden)
    assert out.shape == (4, 3, 2)
    # No memory: the output at a step depends on that step's input only.
    single, _ = ff(x[2:3])
    torch.testing.assert_close(out[2], single[0])
    x_changed = x.clone()
    x_changed[0] += 1.0
    torch.testing.assert_close(ff(x_changed)[0][1:], out[1:])
    assert (lstm(x_changed)[0][1:] - lstm(x)[0][1:]).abs().max() > 1e-4


def test_critic_memory_reads_observations_and_its_head_the_action():
    torch.manual_seed(0)
    critic = QNet(5, 1, 8)
    obs = torch.randn(4, 2, 5)
    a1, a2 = torch.zeros(4, 2, 1), torch.ones(4, 2, 1)
    f1, _ = critic.features(obs)
    assert critic(obs, a1)[0].shape == (4, 2)
    torch.testing.assert_close(critic(obs, a1)[0], critic.q(f1, a1))
    assert (critic(obs, a1)[0] - critic(obs, a2)[0]).abs().max() > 0
