"""Checks every learner's co-training tests share: exact resume, comparable rows, checkpoints that act."""

import io

import numpy as np
import torch

from peecctl.core.foundation.serialization import pack, unpack
from peecctl.core.learning.training import CoTraining, MemorySink


def comparable(rows):
    """Metric rows without the timing ones (wall time differs between runs)."""
    return [(r["key"], r["episode"], r["step"], r["value"]) for r in rows
            if not r["key"].startswith(("speed/", "time/"))]


def through_a_file(state):
    """``state`` saved and loaded as a checkpoint file would be (weights_only)."""
    buffer = io.BytesIO()
    torch.save(pack(state), buffer)
    buffer.seek(0)
    return unpack(torch.load(buffer, weights_only=True))


def interrupted_run(config, steps: int, save: bool = True) -> tuple[CoTraining, MemorySink]:
    """A run stopped after ``steps`` steps, as a kill between two validations would stop it
    (``save``: with the checkpoints each validation writes)."""
    first = CoTraining(config)
    sink = MemorySink()
    first.validate_untrained(sink)
    for _ in range(steps):
        first.step()
        if first.validation_due:
            sink.log_metrics(first.validate())
            if save:
                first.save(sink)
    return first, sink


def resumed_run(config, steps: int) -> tuple[CoTraining, CoTraining, CoTraining]:
    """``config`` trained whole, and again stopped after ``steps`` steps and resumed from its saved
    state; asserts that both give the same rows. Returns (uninterrupted, stopped, resumed)."""
    whole = MemorySink()
    uninterrupted = CoTraining(config)
    uninterrupted.run(whole)
    first, parts = interrupted_run(config, steps)
    resumed = resume(first, parts, config)
    assert comparable(parts.rows) == comparable(whole.rows)
    return uninterrupted, first, resumed


def resume(first: CoTraining, sink: MemorySink, config) -> CoTraining:
    """A new trainer from ``first``'s saved state, run to the end into ``sink``."""
    resumed = CoTraining(config)
    resumed.load_state_dict(through_a_file(first.state_dict()))
    resumed.run(sink)
    return resumed


def assert_same_parameters(a: torch.nn.Module, b: torch.nn.Module) -> None:
    for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
        assert torch.equal(x, y)


def assert_acts_alike(player, other, obs_dim: int | None = None, lanes: int = 5, steps: int = 3) -> None:
    """Two pursuers (the trained one, one loaded from its policy checkpoint) give the same
    deterministic actions from fresh memories (``obs_dim``: the player's internal state width)."""
    obs = np.random.default_rng(0).random((lanes, obs_dim or player.obs_dim)).astype(np.float32)
    with player.separate_memory():
        player.begin(lanes)
        other.begin(lanes)
        for _ in range(steps):
            expected, got = player.act(obs, deterministic=True), other.act(obs, deterministic=True)
            np.testing.assert_array_equal(expected[0], got[0])
            np.testing.assert_array_equal(expected[1], got[1])
