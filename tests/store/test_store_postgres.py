"""The same Store on PostgreSQL, through SQLAlchemy unchanged (needs a scratch server database).

Set PEECCTL_TEST_POSTGRES_URL=postgresql://user:pass@host/scratch_db (any SQLAlchemy URL and
installed driver); every table in that database's public schema is dropped before and after.
"""

from __future__ import annotations

import os

import pandas as pd
import pytest
import sqlalchemy as sa

from peecctl.core.config import load_config
from peecctl.core.store import RunStatus, Store

URL = os.environ.get("PEECCTL_TEST_POSTGRES_URL")

pytestmark = pytest.mark.skipif(
    not URL, reason="no PostgreSQL server: set PEECCTL_TEST_POSTGRES_URL to a scratch database to run this"
)


def _drop_everything() -> None:
    engine = sa.create_engine(URL)
    meta = sa.MetaData()
    meta.reflect(engine)
    meta.drop_all(engine)
    engine.dispose()


@pytest.fixture
def pg_store(tmp_path):
    _drop_everything()
    store = Store(URL, artifacts=tmp_path / "artifacts")
    yield store
    store.close()
    _drop_everything()


def test_the_store_works_on_postgresql(pg_store):
    assert pg_store.schema().state == "current"
    config = load_config(overrides=["game.capture_radius=30"])
    run_id = pg_store.create_run("shadow", config=config, experiment="pg", seed=2**40)
    pg_store.log_metrics(run_id, [{"key": "loss", "step": s, "value": 1.0 / (s + 1)} for s in range(100)])
    pg_store.add_episodes(run_id, "heldout", pd.DataFrame({
        "seed": [2**62 - 1], "outcome": ["capture"], "query_steps": [[1, 5]], "sigma_pursuer": [[0.5, 1.5]],
        "extra": [{"k": [1, 2]}],
    }))
    pg_store.save_checkpoint(run_id, {"w": [1, 2, 3]}, step=1)
    pg_store.end_run(run_id, RunStatus.FINISHED)

    assert pg_store.resolve_run(run_id[:5]) == run_id
    assert pg_store.runs(params={"game.capture_radius": 30})["id"].tolist() == [run_id]
    assert pg_store.run(run_id)["seed"] == 2**40
    assert len(pg_store.metrics(run_id)) == 100
    episode = pg_store.episodes(run_id).iloc[0]
    assert episode["seed"] == 2**62 - 1 and episode["query_steps"] == [1, 5]
    assert episode["sigma_pursuer"].tolist() == [0.5, 1.5] and episode["extra"] == {"k": [1, 2]}
    assert pg_store.load_checkpoint(run_id) == {"w": [1, 2, 3]}
    pg_store.delete_run(run_id, purge=True)
    assert pg_store.runs().empty
