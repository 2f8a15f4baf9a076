"""Checkpoint payloads round-trip through torch.save / torch.load(weights_only=True)."""

import io

import numpy as np
import torch

from peecctl.core.foundation.serialization import pack, unpack


def test_numpy_state_round_trips_through_weights_only_load():
    rng = np.random.default_rng(5)
    rng.random(3)
    state = {
        "x": np.arange(6, dtype=np.float64).reshape(2, 3),
        "keys": np.array([2**63 + 5, 7], dtype=np.uint64),
        "mask": np.array([True, False]),
        "count": np.int64(12),
        "rng": rng.bit_generator.state,
        "nested": [(np.float32(1.5), torch.ones(2)), {"y": np.zeros(0, np.int8)}],
    }
    buffer = io.BytesIO()
    torch.save(pack(state), buffer)
    buffer.seek(0)
    back = unpack(torch.load(buffer, weights_only=True))
    np.testing.assert_array_equal(back["x"], state["x"])
    assert back["keys"].dtype == np.uint64 and back["keys"][0] == 2**63 + 5
    assert back["mask"].dtype == bool and back["count"] == 12 and isinstance(back["count"], int)
    restored = np.random.default_rng()
    restored.bit_generator.state = back["rng"]
    assert restored.random() == rng.random()
    assert back["nested"][0][0] == 1.5 and torch.equal(back["nested"][0][1], torch.ones(2))
    assert back["nested"][1]["y"].dtype == np.int8
