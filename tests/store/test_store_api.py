"""The Store API: runs with their config and provenance, filters, run references, metrics,
episodes, artifacts, soft delete, database locations."""

from __future__ import annotations

import os
import socket
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from peecctl.core.foundation.config import PEECConfig, config_hash, flatten, load_config, to_dict
from peecctl.core.foundation.errors import (
    AmbiguousRun,
    DatabaseMissing,
    RunNotFound,
    SchemaVersionError,
    StoreUnavailable,
    UsageError,
)
from peecctl.core.store import RunStatus, Store
from peecctl.core.store.engine import resolve_url
from peecctl.core.store.export import frame_records
from peecctl.core.store.store import EPISODE_COLUMNS, RUN_COLUMNS, new_run_id


def test_a_run_records_its_resolved_config_hash_params_and_provenance(store):
    config = load_config(overrides=["game.capture_radius=30", "training.seed=4"])
    run_id = store.create_run("shadow", config=config, experiment="table2", device="cpu")

    run = store.run(run_id)
    assert run["status"] == "RUNNING" and run["experiment"] == "table2" and run["method"] == "shadow"
    assert run["seed"] == 4  # from config.training.seed
    assert run["config"] == to_dict(config)
    assert run["config_hash"] == config_hash(config)
    assert run["device"] == "cpu"
    assert run["host"] == socket.gethostname() and run["pid"] == os.getpid()
    assert run["python_version"] == ".".join(map(str, sys.version_info[:3]))
    assert run["torch_version"] and run["numpy_version"] == np.__version__
    assert run["started_at"] == run["created_at"] and run["heartbeat_at"] == run["created_at"]
    assert run["name"] == f"shadow-seed4-{run_id[:6]}"
    params = store.params(run_id)
    assert dict(zip(params["key"], params["value"], strict=True)) == {
        k: list(v) if isinstance(v, tuple) else v for k, v in flatten(config).items()
    }


def test_a_config_given_as_a_dict_hashes_like_the_dataclass(store):
    config = PEECConfig()
    a = store.create_run("shadow", config=config)
    b = store.create_run("shadow", config=to_dict(config))
    assert store.run(a)["config_hash"] == store.run(b)["config_hash"] == config_hash(config)
    assert store.params(a)["value"].tolist() == store.params(b)["value"].tolist()


def test_runs_filter_by_experiment_method_status_and_any_setting(store):
    r30 = store.create_run("shadow", config=load_config(overrides=["game.capture_radius=30"]), experiment="a")
    r25 = store.create_run("shadow", config=PEECConfig(), experiment="a")
    ff = store.create_run("pdqn", config=load_config(overrides=["agents.pursuer.memory='none'"]), experiment="b")
    store.end_run(r25, RunStatus.FINISHED)
    store.end_run(ff, "FAILED", "ValueError: x")

    def ids(**kw):
        return store.runs(**kw)["id"].tolist()

    assert ids() == [r30, r25, ff]
    assert ids(experiment="a") == [r30, r25]
    assert ids(method="pdqn") == [ff]
    assert ids(status="finished") == [r25]
    assert ids(status=["RUNNING", RunStatus.FAILED]) == [r30, ff]
    assert ids(params={"game.capture_radius": 30}) == [r30]  # 30 matches the stored 30.0
    assert ids(params={"game.capture_radius": 25.0, "agents.pursuer.memory": "lstm"}) == [r25]
    assert ids(params={"agents.pursuer.memory": "none"}) == [ff]
    assert ids(params={"game.shooting_radius": [25.0, 100.0]}) == [r30, r25, ff]
    with pytest.raises(UsageError, match="unknown status 'DONE'"):
        store.runs(status="DONE")
    wide = store.runs(with_params=True)
    assert wide.set_index("id").loc[r30, "game.capture_radius"] == 30.0
    assert list(wide.columns[: len(RUN_COLUMNS)]) == RUN_COLUMNS
    assert store.runs(experiment="nobody").columns.tolist() == RUN_COLUMNS


def test_a_run_is_named_by_id_unique_prefix_or_name(store):
    a = store.create_run("shadow", name="baseline", run_id="aaaa11110000")
    b = store.create_run("shadow", name="baseline-2", run_id="aaaa22220000")
    assert store.resolve_run("aaaa11110000") == a
    assert store.resolve_run("aaaa1") == a
    assert store.resolve_run("baseline") == a  # an exact name wins over the name prefix of b
    assert store.resolve_run("baseline-") == b
    with pytest.raises(AmbiguousRun, match="'aaaa' matches 2 runs: aaaa11110000 \\(baseline\\), aaaa22220000"):
        store.resolve_run("aaaa")
    with pytest.raises(RunNotFound, match="no run matches 'zz'"):
        store.resolve_run("zz")
    with pytest.raises(RunNotFound):
        store.resolve_run("aa%")  # LIKE wildcards are taken literally
    store.create_run("shadow", name="baseline", run_id="bbbb00000000")
    with pytest.raises(AmbiguousRun, match="matches 2 runs"):
        store.resolve_run("baseline")


def test_a_deleted_run_yields_its_name_to_a_live_one_but_stays_reachable(store):
    old = store.create_run("shadow", name="best")
    store.end_run(old, "FINISHED")
    store.delete_run(old)
    assert store.resolve_run("best") == old  # no live run is called that
    new = store.create_run("shadow", name="best")
    assert store.resolve_run("best") == new
    assert store.resolve_run(old) == old
    assert store.runs()["id"].tolist() == [new]
    assert store.runs(include_deleted=True)["deleted"].tolist() == [True, False]


def test_metrics_round_trip_in_order_and_the_latest_point_per_key(store):
    run_id = store.create_run("shadow")
    n = store.log_metrics(run_id, [
        {"key": "loss", "step": 2, "value": 0.5, "wall_time": 100.0},
        {"key": "loss", "step": 1, "value": np.float32(0.75), "wall_time": 99.0},
        {"key": "val/P_win", "step": 250, "episode": np.int64(250), "value": 0.4, "wall_time": 101.0},
        {"key": "val/P_win", "step": 500, "episode": 500, "value": float("nan"), "wall_time": 102.0},
    ])
    assert n == 4
    curve = store.metrics(run_id)
    assert {c: str(curve[c].dtype) for c in ("step", "episode", "value", "wall_time")} == {
        "step": "Int64", "episode": "Int64", "value": "float64", "wall_time": "float64"
    }
    assert frame_records(curve.drop(columns="run_id")) == [
        {"key": "loss", "step": 1, "episode": None, "value": 0.75, "wall_time": 99.0},
        {"key": "loss", "step": 2, "episode": None, "value": 0.5, "wall_time": 100.0},
        {"key": "val/P_win", "step": 250, "episode": 250, "value": 0.4, "wall_time": 101.0},
        {"key": "val/P_win", "step": 500, "episode": 500, "value": None, "wall_time": 102.0},
    ]
    assert store.metrics(run_id, key="loss")["step"].tolist() == [1, 2]
    latest = store.latest_metrics(run_id)
    assert latest[["key", "step"]].to_dict("records") == [{"key": "loss", "step": 2}, {"key": "val/P_win", "step": 500}]
    with pytest.raises(UsageError, match="needs an integer 'step'"):
        store.log_metrics(run_id, [{"key": "loss", "value": 1.0}])
    with pytest.raises(RunNotFound):
        store.log_metrics("nosuchrun", [{"key": "loss", "step": 0, "value": 1.0}])
    assert len(store.metrics(run_id)) == 4  # the refused batches left nothing behind


def _episodes() -> pd.DataFrame:
    return pd.DataFrame({
        "seed": np.array([2**62 - 1, 5], dtype=np.int64),
        "speed_ratio": [0.5, 3.5],
        "shooting_radius": [30.0, 90.0],
        "outcome": ["capture", "timeout"],
        "length": [120, 1000],
        "queries": [2, 0],
        "query_steps": [np.array([10, 50]), []],
        "query_distances": [[300.5, 80.25], []],
        "pursuer_payoff": [940.0, -500.0],
        "evader_payoff": [-940.0, 500.0],
        "steering_cost_pursuer": [0.25, 0.5],
        "steering_cost_evader": [0.125, 0.0],
        "sigma_pursuer": [np.linspace(0, 1, 120), None],
        "extra": [{"note": "first"}, None],
    })


def test_episodes_round_trip_with_named_columns_lists_and_sigma_series(store):
    run_id = store.create_run("shadow")
    assert store.add_episodes(run_id, "heldout", _episodes()) == 2
    got = store.episodes(run_id)
    assert got.columns.tolist() == EPISODE_COLUMNS
    first, second = got.to_dict("records")
    assert first["episode_index"] == 0 and second["episode_index"] == 1
    assert first["seed"] == 2**62 - 1  # 64-bit seeds survive exactly
    assert (first["outcome"], first["length"], first["queries"]) == ("capture", 120, 2)
    assert first["query_steps"] == [10, 50] and first["query_distances"] == [300.5, 80.25]
    assert second["query_steps"] == [] and second["sigma_pursuer"] is None
    assert first["sigma_pursuer"].dtype == np.float32
    np.testing.assert_array_equal(first["sigma_pursuer"], np.linspace(0, 1, 120).astype(np.float32))
    assert first["extra"] == {"note": "first"} and second["extra"] is None
    assert (first["pursuer_payoff"], second["steering_cost_evader"]) == (940.0, 0.0)


def test_adding_episodes_replaces_that_eval_set_only(store):
    run_id = store.create_run("shadow")
    store.add_episodes(run_id, "heldout", _episodes())
    store.add_episodes(run_id, "validation", _episodes().iloc[:1])
    store.add_episodes(run_id, "heldout", [{"outcome": "shot", "episode_index": 7}])
    assert store.eval_sets(run_id).to_dict("records") == [
        {"eval_set": "heldout", "episodes": 1}, {"eval_set": "validation", "episodes": 1}
    ]
    assert store.episodes(run_id, "heldout")[["episode_index", "outcome"]].to_dict("records") == [
        {"episode_index": 7, "outcome": "shot"}
    ]


def test_bad_episode_records_are_refused_and_change_nothing(store):
    run_id = store.create_run("shadow")
    store.add_episodes(run_id, "heldout", _episodes())
    with pytest.raises(UsageError, match="unknown episode column\\(s\\) colour"):
        store.add_episodes(run_id, "heldout", [{"outcome": "shot", "colour": "red"}])
    with pytest.raises(UsageError, match="outcome 'win' must be one of capture, shot, timeout"):
        store.add_episodes(run_id, "heldout", [{"outcome": "win"}])
    with pytest.raises(UsageError, match="repeat an episode_index"):
        store.add_episodes(run_id, "heldout", [{"outcome": "shot", "episode_index": 1}] * 2)
    with pytest.raises(UsageError, match="length must be an integer"):
        store.add_episodes(run_id, "heldout", [{"outcome": "shot", "length": 2.5}])
    assert len(store.episodes(run_id, "heldout")) == 2


def test_artifacts_are_recorded_relative_to_the_artifacts_folder(store, db_path):
    assert store.artifacts_dir == db_path.parent / "artifacts"
    run_id = store.create_run("shadow")
    store.add_artifact(run_id, kind="figure", path=f"{run_id}/curve.png", sha256="a" * 64, size=10, step=None)
    store.add_artifact(run_id, kind="figure", path=f"{run_id}/curve.png", sha256="b" * 64, size=12, step=3)
    rows = store.artifacts(run_id).to_dict("records")
    assert len(rows) == 1
    assert (rows[0]["sha256"], rows[0]["size"], rows[0]["step"]) == ("b" * 64, 12, 3)
    assert rows[0]["file"] == str(db_path.parent / "artifacts" / run_id / "curve.png")
    with pytest.raises(UsageError, match="must be relative"):
        store.add_artifact(run_id, kind="x", path="/etc/passwd", sha256="c" * 64, size=1)


def test_purge_removes_the_files_soft_delete_keeps_them(store):
    keep = store.create_run("shadow")
    gone = store.create_run("shadow")
    for run_id in (keep, gone):
        folder = store.artifacts_dir / run_id
        folder.mkdir(parents=True)
        (folder / "a.pt").write_bytes(b"x")
        store.add_artifact(run_id, kind="checkpoint", path=f"{run_id}/a.pt", sha256="0" * 64, size=1)
        store.end_run(run_id, "FINISHED")
    assert store.delete_run(keep) == []
    assert (store.artifacts_dir / keep / "a.pt").exists() and len(store.artifacts(keep)) == 1
    removed = store.delete_run(gone, purge=True)
    assert removed == [store.artifacts_dir / gone / "a.pt"]
    assert not (store.artifacts_dir / gone).exists() and len(store.artifacts(gone)) == 0
    assert store.runs(include_deleted=True)["deleted"].tolist() == [True, True]


def test_a_running_run_cannot_be_removed(store):
    run_id = store.create_run("shadow")
    with pytest.raises(UsageError, match="still RUNNING"):
        store.delete_run(run_id)
    assert store.runs()["id"].tolist() == [run_id]


def test_deleted_experiments_hide_their_runs_and_come_back_when_reused(store):
    a = store.create_run("shadow", experiment="old")
    store.delete_experiment("old")
    assert store.runs().empty and store.runs(include_deleted=True)["id"].tolist() == [a]
    assert store.experiments().empty
    b = store.create_run("shadow", experiment="old")
    assert store.runs()["id"].tolist() == [a, b]
    assert store.experiments()[["name", "runs"]].to_dict("records") == [{"name": "old", "runs": 2}]
    with pytest.raises(UsageError, match="no experiment is named 'nope'"):
        store.delete_experiment("nope")


def test_run_ids_are_12_hex_digits_and_unique():
    ids = {new_run_id() for _ in range(1000)}
    assert len(ids) == 1000 and all(len(i) == 12 and int(i, 16) >= 0 for i in ids)


def test_database_locations(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_url(None) == f"sqlite:///{tmp_path / 'runs.db'}"
    assert resolve_url("sub/x.db") == f"sqlite:///{tmp_path / 'sub' / 'x.db'}"
    assert resolve_url("sqlite:///rel.db") == f"sqlite:///{tmp_path / 'rel.db'}"
    url = "postgresql://peec:secret@db.example:5432/runs"
    assert resolve_url(url) == url  # handed to SQLAlchemy unchanged
    monkeypatch.setenv("PEECCTL_DB", str(tmp_path / "env.db"))
    assert resolve_url(None) == f"sqlite:///{tmp_path / 'env.db'}"
    with Store() as store:
        assert Path(store.url.removeprefix("sqlite:///")) == tmp_path / "env.db"
    assert (tmp_path / "env.db").exists()


def test_the_artifacts_folder_can_be_chosen(tmp_path, monkeypatch):
    with Store(tmp_path / "a.db", artifacts=tmp_path / "ck") as store:
        assert store.artifacts_dir == tmp_path / "ck"
    monkeypatch.setenv("PEECCTL_ARTIFACTS", str(tmp_path / "env-ck"))
    with Store(tmp_path / "a.db") as store:
        assert store.artifacts_dir == tmp_path / "env-ck"


@pytest.mark.parametrize("where", ["/proc/peecctl-test/runs.db", "{tmp}/file.txt/runs.db", "{tmp}"])
def test_an_unwritable_database_path_is_a_one_line_error(tmp_path, where):
    (tmp_path / "file.txt").write_text("x")
    path = where.format(tmp=tmp_path)
    with pytest.raises(StoreUnavailable) as err:
        Store(path)
    assert err.value.exit_code == 2 and "\n" not in str(err.value)
    assert str(err.value).endswith("; choose another --db")


def test_a_missing_parent_folder_is_created(tmp_path):
    with Store(tmp_path / "new" / "deeper" / "runs.db") as store:
        store.create_run("shadow")
    assert (tmp_path / "new" / "deeper" / "runs.db").exists()


def test_an_in_memory_database_is_refused_and_create_false_does_not_create(tmp_path):
    with pytest.raises(StoreUnavailable, match="in-memory"):
        Store("sqlite://")
    absent = tmp_path / "new" / "absent.db"
    for check in (True, False):
        with pytest.raises(DatabaseMissing) as err:
            Store(absent, create=False, check=check)
        assert str(err.value) == f"no database at {absent}: train a run first, or check --db / $PEECCTL_DB"
    assert not (tmp_path / "new").exists()  # neither the file nor its folder
    (tmp_path / "empty.db").touch()  # a file without tables is not created into either
    with pytest.raises(SchemaVersionError, match="no peecctl tables yet: run `peecctl db upgrade --db "):
        Store(tmp_path / "empty.db", create=False)
