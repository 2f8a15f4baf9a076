"""Stored configs keep their meaning across upgrades: added fields take their earlier behaviour's
value, not today's default, and adding a field changes no stored run's grouping hash."""

import json
import sqlite3

import pytest

from peecctl.core.foundation import config as config_module
from peecctl.core.foundation.config import (
    ADDED_FIELDS,
    CONFIG_SCHEMA,
    PEECConfig,
    SameAs,
    config_hash,
    flatten,
    from_stored,
    to_dict,
    tree_hash,
)
from peecctl.core.foundation.errors import ConfigError


@pytest.fixture
def legacy_runs(legacy_store) -> list[dict]:
    """The runs of the store an older peecctl wrote (tests/legacy.py): config and hash."""
    with sqlite3.connect(f"file:{legacy_store / 'runs.db'}?mode=ro", uri=True) as connection:
        rows = connection.execute("SELECT id, config, config_hash FROM runs ORDER BY id").fetchall()
    return [{"id": i, "config": json.loads(c), "config_hash": h} for i, c, h in rows]


def _drop(tree: dict, dotted: str) -> None:
    *parents, last = dotted.split(".")
    for part in parents:
        tree = tree[part]
    del tree[last]


def test_every_field_added_since_schema_1_says_how_peecctl_behaved_before_it(legacy_runs):
    """A new config field must be listed in ADDED_FIELDS under a schema > 1, with the value that
    reproduces what peecctl did before it (and CONFIG_SCHEMA bumped): the legacy store was
    written at schema 1, so its configs hold every field of schema 1."""
    schema1 = set(flatten_tree(legacy_runs[0]["config"]))
    later = {key for schema, added in ADDED_FIELDS.items() if schema > 1 for key in added}
    missing = sorted(set(flatten(PEECConfig())) - schema1 - later)
    assert not missing, f"fields without an ADDED_FIELDS entry (schema {CONFIG_SCHEMA + 1}): {missing}"
    assert max(ADDED_FIELDS) <= CONFIG_SCHEMA


def flatten_tree(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        out.update(flatten_tree(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return out


def test_a_config_stored_before_a_field_existed_gets_that_fields_earlier_behaviour():
    stored = to_dict(PEECConfig())
    stored["agents"]["pursuer"]["lr"] = 1e-3
    for key in ("training.opponents.reference_fraction", "agents.pursuer.ppo.target_kl", "agents.pursuer.ppo.lr",
                "agents.pursuer.shot_penalty", "training.parallel_updates", "agents.evader.features"):
        _drop(stored, key)
    loaded = from_stored(stored, None)
    today = PEECConfig()
    # today's defaults differ, the stored run never had them
    assert today.training.opponents.reference_fraction == 1.0 and loaded.training.opponents.reference_fraction == 0.0
    assert today.agents.pursuer.shot_penalty == 400.0 and loaded.agents.pursuer.shot_penalty == 0.0
    assert today.training.parallel_updates is True and loaded.training.parallel_updates is False
    assert loaded.agents.evader.features == ()
    assert loaded.agents.pursuer.ppo.target_kl == 0.0
    assert loaded.agents.pursuer.ppo.lr == 1e-3  # PPO used the player's lr before ppo.lr existed
    # a field the stored config has keeps its stored value
    assert loaded.agents.evader.ppo.target_kl == today.agents.evader.ppo.target_kl
    assert from_stored(to_dict(today), CONFIG_SCHEMA) == today


def test_a_config_of_a_newer_schema_is_refused():
    with pytest.raises(ConfigError, match=f"schema {CONFIG_SCHEMA + 1}, newer than this peecctl's {CONFIG_SCHEMA}"):
        from_stored(to_dict(PEECConfig()), CONFIG_SCHEMA + 1)


def test_the_stored_hashes_of_an_older_store_are_todays(legacy_runs):
    for run in legacy_runs:
        assert config_hash(from_stored(run["config"], None)) == run["config_hash"]


def test_adding_a_field_changes_the_hash_of_no_run_that_does_not_use_it(monkeypatch):
    """Pretend ``ppo.target_kl`` arrived in schema 2 (off, 0.0, before): a config that leaves it
    off hashes as if the field did not exist; one that turns it on hashes differently."""
    key = "agents.pursuer.ppo.target_kl"
    before = to_dict(PEECConfig())
    _drop(before, key)
    monkeypatch.setattr(config_module, "ADDED_FIELDS", {**ADDED_FIELDS, 2: {key: 0.0}})
    assert config_hash(PEECConfig()) == tree_hash(before)
    on = config_module.from_dict({"agents": {"pursuer": {"ppo": {"target_kl": 0.02}}}})
    assert config_hash(on) != tree_hash(before)


def test_added_fields_name_real_keys():
    keys = set(flatten(PEECConfig()))
    for added in ADDED_FIELDS.values():
        for key, value in added.items():
            assert key in keys, key
            if isinstance(value, SameAs):
                assert value.key in keys, value.key
