"""Learner tests run on two threads, like the machine they are sized for."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _two_threads():
    torch.set_num_threads(2)
    yield
