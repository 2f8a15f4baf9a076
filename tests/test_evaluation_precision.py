"""Evaluation in bf16 (evaluation.amp, the default) or fp32: sets of their own, same episodes, close numbers."""

import numpy as np
import pytest

from peecctl.core.errors import UsageError
from peecctl.core.evaluation import evaluate
from peecctl.core.methods import build_players


def policy_state(config):
    players = build_players(config, learning=False)
    return {"players": {role: p.policy_state_dict() for role, p in players.items()}}


def test_bf16_evaluation_is_its_own_set_on_the_same_seeds(tiny_config):
    config = tiny_config()
    state = policy_state(config)
    bf16_id, bf16 = evaluate(config, state, episodes=12)  # the default
    fp32_id, fp32 = evaluate(config, state, episodes=12, overrides=["evaluation.amp=off"])
    assert bf16_id == "heldout-n12-s20240601" and fp32_id == bf16_id + "+evaluation.amp=off"
    np.testing.assert_array_equal(fp32["seed"], bf16["seed"])
    # same start states; the policies' outputs differ only by bf16 rounding
    assert np.abs(fp32["steering_cost_pursuer"] - bf16["steering_cost_pursuer"]).max() < 0.1
    again_id, again = evaluate(config, state, episodes=12)
    assert again_id == bf16_id and again["length"].tolist() == bf16["length"].tolist()


def test_an_evaluation_may_not_change_the_learners(tiny_config):
    config = tiny_config()
    with pytest.raises(UsageError, match="evaluation.amp"):
        evaluate(config, policy_state(config), episodes=2, overrides=["agents.pursuer.lr=1"])
