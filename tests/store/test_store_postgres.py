"""The Store and the CLI on PostgreSQL, through SQLAlchemy unchanged (needs a scratch server database).

Set PEECCTL_TEST_POSTGRES_URL=postgresql://user:pass@host/scratch_db (any SQLAlchemy URL and
installed driver; ``.ci/run`` starts a server and sets it); every table in that database's
public schema is dropped before and after. The store's other tests run on it too (their
``[postgresql]`` variants, tests/store/conftest.py); these are the PostgreSQL-only ones.
"""

from __future__ import annotations

import pandas as pd
import pytest

from peecctl.core.foundation.config import load_config
from peecctl.core.foundation.serialization import unpack
from peecctl.core.store import RunStatus, Store
from tests.conftest import TINY_TRAINING
from tests.store.conftest import NO_POSTGRES, POSTGRES_URL, reset_postgres

URL = POSTGRES_URL

pytestmark = pytest.mark.skipif(not URL, reason=NO_POSTGRES)


@pytest.fixture
def pg_store(tmp_path, monkeypatch):
    monkeypatch.setenv("PEECCTL_ARTIFACTS", str(tmp_path / "artifacts"))
    reset_postgres(URL)
    store = Store(URL)
    yield store
    store.close()
    reset_postgres(URL)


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


def test_peecctl_train_and_eval_write_a_run_into_postgresql(pg_store, cli):
    tiny = [a for setting in TINY_TRAINING for a in ("--set", setting)]
    trained = cli.json("--db", URL, "train", "shadow", *tiny, "--episodes", 8, "--name", "pg-train")
    run_id = trained["run"]
    assert (trained["name"], trained["status"], trained["episodes"]) == ("pg-train", "FINISHED", 8)
    run = pg_store.run(pg_store.resolve_run("pg-train"))
    assert run["id"] == run_id and run["status"] == "FINISHED" and run["method"] == "shadow"
    assert pg_store.metrics(run_id, key="validation/P_win")["episode"].tolist() == [0, 8]
    assert unpack(pg_store.load_checkpoint(run_id))["episodes"] == 8  # the file, sha256-checked
    assert pg_store.load_resume_state(run_id) is not None

    evaluated = cli.json("--db", URL, "eval", "pg-train", "--episodes", 5)
    assert evaluated["run"] == run_id and evaluated["episodes"] == 5
    episodes = pg_store.episodes(run_id, eval_set=evaluated["eval_set"])
    assert len(episodes) == 5 and set(episodes["outcome"]) <= {"capture", "shot", "timeout"}
