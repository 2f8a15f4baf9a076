"""Typed configuration: SPEC defaults, TOML files, --set overrides and their errors."""

import math

import pytest

from peecctl.core.foundation.config import (
    PEECConfig,
    config_hash,
    flatten,
    load_config,
    parse_override,
    to_dict,
)
from peecctl.core.foundation.errors import ConfigError


def test_defaults_are_specs_values():
    c = PEECConfig()
    assert (c.game.width, c.game.height, c.game.dt, c.game.horizon) == (1000, 1000, 1, 1000)
    assert c.game.reference_speed == pytest.approx(7.7167, abs=1e-4)
    assert c.game.speed_ratio == (0.1, 4.0) and c.game.shooting_radius == (25.0, 100.0)
    assert c.game.lateral_acceleration == pytest.approx(0.9 * math.pi)
    assert c.game.capture_radius == 25 and c.game.min_initial_distance == 100 and c.game.max_steps == 1000
    r = c.rewards
    assert (r.time, r.query, r.boundary, r.acceleration, r.capture, r.shot) == (0.5, 0, 10, 0.5, 1000, 100)
    p = c.agents.pursuer
    assert (p.hidden_dim, p.lr, p.gamma, p.batch_size, p.replay_size) == (256, 3e-4, 0.99, 32, 1_000_000)
    assert (p.td3.tau, p.td3.policy_noise, p.td3.noise_clip, p.td3.policy_delay, p.td3.exploration_noise) == (
        0.005, 0.2, 0.5, 5, 0.1)
    assert (p.ppo.clip, p.ppo.gae_lambda) == (0.2, 0.95)
    assert (c.training.episodes, c.training.validation_episodes) == (20_000, 50)
    assert c.training.validate_every == 500  # SPEC's 250 in --profile paper (test below), half the validations' time
    assert c.evaluation.episodes == 500


def test_toml_file_then_overrides(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[game]\ncapture_radius = 30\nshooting_radius = [40, 60]\n[agents.pursuer]\nmemory = "none"\n')
    c = load_config(f, ["game.capture_radius=35", "agents.evader.opponent_model.enabled=false",
                        "game.speed_ratio=2"])
    assert c.game.capture_radius == 35.0 and c.game.shooting_radius == (40.0, 60.0)
    assert c.agents.pursuer.memory == "none" and c.agents.evader.memory == "lstm"
    assert c.agents.evader.opponent_model.enabled is False
    assert c.game.speed_ratio == (2.0, 2.0)  # a single number pins the parameter


def test_unknown_key_names_the_valid_keys_of_its_section():
    with pytest.raises(ConfigError) as e:
        load_config(None, ["game.capture_raduis=30"])
    assert "game.capture_raduis" in str(e.value) and "capture_radius" in str(e.value) and "dt" in str(e.value)
    with pytest.raises(ConfigError, match="valid keys of the top level: game, rewards"):
        load_config(None, ["gmae.dt=1"])


@pytest.mark.parametrize(
    "override, fragment",
    [
        ("game.capture_radius=-5", "game.capture_radius = -5.0 is out of range: allowed > 0"),
        ("game.dt=0", "game.dt = 0.0 is out of range: allowed > 0"),
        ("game.speed_ratio=[4, 0.5]", "upside down"),
        ("game.shooting_radius=[-1, 10]", "game.shooting_radius[0] = -1.0 is out of range"),
        ("training.episodes=2.5", "must be an integer"),
        ("game.width=wide", "must be a number"),
        ("agents.pursuer.memory=gru", "one of lstm, none"),
        ("agents.pursuer.opponent_model.enabled=3", "must be true or false"),
        ("agents.pursuer.td3.tau=2", "allowed > 0 and <= 1"),
        ("game=3", "'game' is a section"),
        ("nokey", "must look like section.key=value"),
    ],
)
def test_bad_values_name_the_key_and_the_allowed_range(override, fragment):
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    assert fragment in str(e.value)
    assert e.value.exit_code == 2


def test_bad_toml_file_is_a_config_error(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[game\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(f)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")


def test_override_values_are_read_as_toml():
    assert parse_override("a.b=1") == {"a": {"b": 1}}
    assert parse_override("a.b = true") == {"a": {"b": True}}
    assert parse_override("a.b=none") == {"a": {"b": "none"}}
    assert parse_override("a.b.c=[1, 2]") == {"a": {"b": {"c": [1, 2]}}}


def test_flatten_and_hash():
    flat = flatten(PEECConfig())
    assert flat["game.capture_radius"] == 25.0 and flat["agents.pursuer.td3.policy_delay"] == 5
    assert flat["game.speed_ratio"] == [0.1, 4.0]
    assert config_hash(PEECConfig()) == config_hash(load_config())
    assert config_hash(PEECConfig()) != config_hash(load_config(None, ["game.dt=2"]))
    assert to_dict(load_config(None, ["game.dt=2"]))["game"]["dt"] == 2.0


def test_the_quick_profile_is_the_default_recipe_at_small_sizes_with_its_measured_query_policy():
    """--profile quick changes sizes and schedule, and the query and evader fields measured at its
    budget (docs/recipe.md, quick-ppo4x, quick-ppo4x-eimitate, -tanh); every other field is the default recipe."""
    from peecctl.commands.train import profile_file
    from peecctl.core.foundation.config import flatten, load_config

    quick, defaults = flatten(load_config(profile_file("quick"))), flatten(load_config(None))
    changed = {key: quick[key] for key in quick if quick[key] != defaults[key]}
    sizes = {"training.episodes": 1000, "training.parallel_episodes": 64, "training.validate_every": 250,
             "agents.pursuer.hidden_dim": 64, "agents.evader.hidden_dim": 64,
             "agents.pursuer.td3.warmup_steps": 20000, "agents.evader.td3.warmup_steps": 20000,
             "agents.pursuer.td3.update_every": 64, "agents.evader.td3.update_every": 64,
             "agents.pursuer.ppo.rollout_steps": 64}
    assert changed == {**sizes, "agents.pursuer.ppo.imitation": 5.0, "agents.pursuer.ppo.lr": 3e-3,
                       "agents.pursuer.ppo.epochs": 4, "agents.pursuer.ppo.minibatches": 8,
                       "agents.pursuer.ppo.activation": "tanh", "agents.evader.td3.imitation": 0.4,
                       "agents.pursuer.shot_penalty": 0.0,
                       # four validations: no averaging, no window, no reference validation (quick.toml)
                       "training.policy_average": 1, "training.best_window": 1,
                       "training.validation_reference_episodes": 0}


def test_the_paper_profile_holds_the_papers_table_field_by_field():
    from peecctl.commands.train import profile_file
    from peecctl.core.foundation.config import flatten, load_config

    config = flatten(load_config(profile_file("paper")))
    table = {  # SPEC section 4: the paper's hyperparameter table, and its protocol
        "hidden_dim": 256, "lr": 3e-4, "gamma": 0.99, "batch_size": 32, "replay_size": 1_000_000,
        "td3.tau": 0.005, "td3.policy_noise": 0.2, "td3.noise_clip": 0.5, "td3.policy_delay": 5,
        "td3.exploration_noise": 0.1,
    }
    for player in ("pursuer", "evader"):
        for key, value in table.items():
            assert config[f"agents.{player}.{key}"] == value, (player, key)
    assert config["agents.pursuer.ppo.clip"] == 0.2 and config["agents.pursuer.ppo.gae_lambda"] == 0.95
    assert config["agents.pursuer.ppo.lr"] == 3e-4  # the paper's one learning rate, PPO's too
    assert config["training.episodes"] == 20_000
    assert config["training.validate_every"] == 250 and config["training.validation_episodes"] == 50
    # what the paper leaves open, as it leaves it: no derived features, the default-initialised query
    # policy, uniform warm-up, co-training from the start, SPEC's rewards only
    for player in ("pursuer", "evader"):
        assert config[f"agents.{player}.features"] == []
        assert config[f"agents.{player}.td3.warmup"] == "uniform"
        assert config[f"agents.{player}.distance_shaping"] == 0
        assert config[f"agents.{player}.information_shaping"] == 0 and config[f"agents.{player}.td3.imitation"] == 0
        assert config[f"agents.{player}.shot_penalty"] == 0
    assert config["agents.pursuer.ppo.initial_query_probability"] == 0 and config["agents.pursuer.ppo.imitation"] == 0
    assert config["training.opponents.reference_episodes"] == 0 and config["training.opponents.reference_fraction"] == 0
    assert config["training.opponents.past_fraction"] == 0 and config["training.curriculum_episodes"] == 0
    # and SPEC's game, rewards and evaluation whatever the profile
    defaults = flatten(load_config(None))
    for key, value in config.items():
        if key.split(".")[0] in ("game", "rewards", "evaluation", "method"):
            assert value == defaults[key], key
