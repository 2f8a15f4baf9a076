"""Weight averaging of the policies a run checkpoints (``training.policy_average``, docs/training.md).

Stochastic weight averaging over checkpoints (Izmailov et al. 2018, "Averaging weights leads to
wider optima"): the policy a validation plays and a checkpoint stores is the elementwise mean of
the learners' acting weights at the last ``policy_average`` validations. The learners go on
learning from their own weights; only what is validated, stored, evaluated and met as a past
opponent is the average.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def average_states(states: Sequence[dict]) -> dict:
    """The elementwise mean of nested policy states (dicts down to tensors) of the same layout;
    a tensor that is not floating point (a counter) is the last state's."""
    first = states[-1]
    if isinstance(first, dict):
        return {key: average_states([s[key] for s in states]) for key in first}
    if isinstance(first, torch.Tensor) and first.is_floating_point():
        return torch.stack([s.to(torch.float64) for s in states]).mean(dim=0).to(first.dtype)
    return first


def clone_state(state):
    """A nested policy state with every tensor copied (a snapshot the learner's updates do not move)."""
    if isinstance(state, dict):
        return {key: clone_state(value) for key, value in state.items()}
    return state.detach().clone() if isinstance(state, torch.Tensor) else state
