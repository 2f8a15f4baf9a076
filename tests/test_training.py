"""Co-training: a tiny but real run records its curve and checkpoints, resumes exactly, stops on divergence."""


import numpy as np
import pytest
import torch

from peecctl.core.foundation.serialization import pack, unpack
from peecctl.core.learning.training import CoTraining, MemorySink, TrainingDiverged
from tests.training_checks import (
    assert_acts_alike,
    assert_same_parameters,
    comparable,
    resumed_run,
)


def test_a_tiny_run_validates_checkpoints_and_updates_every_learner(tiny_config):
    trainer = CoTraining(tiny_config(episodes=16))
    actor_before = {k: v.clone() for k, v in trainer.pursuer.navigation.actor.state_dict().items()}
    sink = MemorySink()
    last = trainer.run(sink)
    assert trainer.episodes_done == 16 and trainer.validations == 2
    assert set(sink.checkpoints) == {"step-8", "step-16", "resume.pt"}
    assert len(sink.curve("validation/P_win")) == 3  # the untrained policies, then two validations
    assert last["validation/P_win"] + last["validation/P_shot"] + last["validation/P_timeout"] == pytest.approx(1.0)
    keys = {r["key"] for r in sink.rows}
    for module in ("pursuer/navigation/critic_loss", "evader/navigation/critic_loss", "pursuer/query/policy_loss",
                   "pursuer/opponent_model/loss", "evader/opponent_model/loss"):
        assert f"train/{module}" in keys, module
    assert trainer.pursuer.td3_updates > 0 and trainer.evader.td3_updates > 0
    actor_after = trainer.pursuer.navigation.actor.state_dict()
    assert any(not torch.equal(actor_before[k], actor_after[k]) for k in actor_before)
    # every finished training episode was counted once, across all lanes
    assert sum(r["value"] > 0 for r in sink.rows if r["key"] == "train/T_len") == 2


def test_the_same_seed_gives_the_same_numbers(tiny_config):
    a, b = MemorySink(), MemorySink()
    CoTraining(tiny_config(episodes=8)).run(a)
    CoTraining(tiny_config(episodes=8)).run(b)
    assert comparable(a.rows) == comparable(b.rows)
    c = MemorySink()
    CoTraining(tiny_config("training.seed=1", episodes=8)).run(c)
    assert comparable(c.rows) != comparable(a.rows)


def test_resume_from_a_mid_run_state_matches_the_uninterrupted_run(tiny_config):
    uninterrupted, first, resumed = resumed_run(tiny_config(episodes=24), steps=150)
    assert 8 <= first.episodes_done < 24
    assert_same_parameters(uninterrupted.pursuer.navigation.actor, resumed.pursuer.navigation.actor)


def test_validation_leaves_the_training_memory_untouched(tiny_config):
    trainer = CoTraining(tiny_config(episodes=16))
    for _ in range(40):
        trainer.step()
    hidden = [h.clone() for h in trainer.pursuer.navigation.hidden]
    model_hidden = [h.clone() for h in trainer.pursuer.opponent_model.hidden]
    trainer.validate()
    assert all(torch.equal(a, b) for a, b in zip(hidden, trainer.pursuer.navigation.hidden, strict=True))
    assert all(torch.equal(a, b) for a, b in zip(model_hidden, trainer.pursuer.opponent_model.hidden, strict=True))
    assert trainer.pursuer.explore and trainer.evader.explore


def test_an_exploding_loss_stops_the_run_naming_the_network(tiny_config):
    trainer = CoTraining(tiny_config("training.max_loss=1e-12", episodes=16))
    with pytest.raises(TrainingDiverged, match=r"the (pursuer|evader)'s (navigation|query|opponent_model) \w*loss"):
        trainer.run(MemorySink())
    assert np.isfinite(trainer.transitions)


def test_a_policy_checkpoint_holds_only_the_acting_networks_and_acts_as_the_trained_players(tiny_config):
    from peecctl.core.experiments.evaluation import load_players

    config = tiny_config(episodes=8)
    trainer = CoTraining(config)
    trainer.run(MemorySink())
    policy = unpack(pack(trainer.policy_state_dict()))
    assert set(policy["players"]["pursuer"]) == {"navigation", "query", "opponent_model"}
    assert set(policy["players"]["pursuer"]["navigation"]) == {"actor"}
    assert set(policy["players"]["evader"]) == {"navigation", "opponent_model"}
    size = lambda state: sum(t.numel() for t in _tensors(state))  # noqa: E731
    assert size(policy) * 3 < size(trainer.state_dict()["players"])
    players = load_players(config, policy)
    assert_acts_alike(trainer.pursuer, players["pursuer"])


def _tensors(obj):
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _tensors(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from _tensors(v)


def test_parallel_updates_give_the_numbers_of_a_one_thread_run(tiny_config):
    from tests.training_checks import comparable

    config = tiny_config(episodes=16)
    torch.set_num_threads(2)
    parallel = CoTraining(config)
    assert parallel.player_pool is not None and torch.get_num_threads() == 1  # two player threads of one each
    a = MemorySink()
    parallel.run(a)
    torch.set_num_threads(1)
    sequential = CoTraining(config)
    assert sequential.player_pool is None
    b = MemorySink()
    sequential.run(b)
    assert comparable(a.rows) == comparable(b.rows)
    assert any(r["key"] == "train/evader/navigation/critic_loss" for r in a.rows)


def test_a_resume_before_the_first_episode_ends_does_not_validate_the_untrained_policies_again(tiny_config):
    """Killed after the episode-0 validation and before any episode ended, then resumed: the
    episode-0 rows are logged once, as in an uninterrupted run."""
    from tests.training_checks import through_a_file

    config = tiny_config(episodes=8)
    first, sink = CoTraining(config), MemorySink()
    first.validate_untrained(sink)
    for _ in range(5):
        first.step()
    assert first.episodes_done == 0
    resumed = CoTraining(config)
    resumed.load_state_dict(through_a_file(first.state_dict()))
    rest = MemorySink()
    resumed.run(rest)
    assert not [r for r in rest.rows if r["key"] == "validation/P_win" and r["episode"] == 0]
    assert [r["episode"] for r in rest.rows if r["key"] == "validation/P_win"][-1] == 8
