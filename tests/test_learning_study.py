"""The learning study's recipes stay what their rows say when the profiles change (docs/learning.md)."""

import importlib.util
import sys
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def study():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "learning_study.py"
    spec = importlib.util.spec_from_file_location("learning_study", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _recipe_fields(study, name):
    from peecctl.core.foundation.config import flatten

    config = flatten(study.recipe_config(study.RECIPES[name], seed=3))
    assert config["training.seed"] == 3 and config["training.torch_threads"] == 1
    return config


def test_the_study_row_of_todays_quick_profile_is_that_profile_by_cpu_time(study):
    from peecctl.commands.train import profile_file
    from peecctl.core.foundation.config import flatten, load_config

    profile = flatten(load_config(profile_file("quick")))
    row = _recipe_fields(study, "quick-ppo4x-eimitate-tanh")
    differ = {key for key in profile if profile[key] != row[key]}
    assert differ == {"training.seed", "training.episodes", "training.torch_threads"}


def test_older_quick_rows_keep_the_query_and_evader_fields_they_ran_with(study):
    row = _recipe_fields(study, "quick-reach")
    assert row["agents.pursuer.ppo.epochs"] == 2 and row["agents.pursuer.ppo.minibatches"] == 4
    assert row["agents.pursuer.ppo.imitation"] == 5.0 and row["agents.pursuer.ppo.lr"] == 3e-3
    assert row["agents.evader.td3.imitation"] == 0
    assert _recipe_fields(study, "quick-ppo4x")["agents.evader.td3.imitation"] == 0
    assert _recipe_fields(study, "quick-ppo4x-eimitate")["agents.pursuer.ppo.activation"] == "relu"


def test_the_mixed_reference_row_splits_the_evaders_lanes_between_k0_and_k40(study):
    row = _recipe_fields(study, "quick-ppo4x-eimitate-mixref")
    assert tuple(row["training.opponents.reference_pursuer"]) == ("scripted-k0", "scripted-k40")
    assert row["agents.evader.td3.imitation"] == 0.4
