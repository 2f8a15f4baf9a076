"""A store written by an older peecctl (made on demand by tests/legacy.py from tests/data/make_legacy_store.py
at the commit its expected.json names) upgrades, lists, shows, evaluates and resumes to the
numbers recorded when it was made."""

import json
import shutil

import pytest

# what an older store cannot know: where and when this test runs, how long a call took
VARYING = {"seconds", "wall_s", "episodes_per_s", "files"}


@pytest.fixture
def legacy_db(tmp_path, legacy_store):
    shutil.copytree(legacy_store, tmp_path / "store", ignore=shutil.ignore_patterns("expected.json"))
    return tmp_path / "store" / "runs.db"


@pytest.fixture
def expected(legacy_store) -> dict:
    """What the older peecctl printed of its store when it made it."""
    return json.loads((legacy_store / "expected.json").read_text())


def _json(cli, *args):
    result = cli(*args, "--json")
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def _upgraded(cli, db) -> None:
    result = cli("--db", str(db), "runs", "list")
    assert result.exit_code == 2 and "peecctl db upgrade" in result.output  # refused until upgraded
    result = cli("--db", str(db), "db", "upgrade")
    assert result.exit_code == 0, result.output


def _steady(data):
    if isinstance(data, dict):
        return {k: _steady(v) for k, v in data.items() if k not in VARYING}
    if isinstance(data, list):
        return [_steady(v) for v in data]
    return data


def test_an_older_store_lists_and_shows_its_runs_as_it_did(cli, legacy_db, expected):
    _upgraded(cli, legacy_db)
    assert _json(cli, "--db", str(legacy_db), "runs", "list") == expected["runs_list"]
    for name in ("whole", "killed"):
        shown = _json(cli, "--db", str(legacy_db), "runs", "show", name)
        assert shown.pop("config_schema") is None  # stored before configs carried a schema
        assert shown == {**expected[f"show_{name}"], "artifacts": [
            {**a, "file": str(legacy_db.parent / "artifacts" / a["path"])}  # the copy's files
            for a in expected[f"show_{name}"]["artifacts"]]}


def test_an_older_run_evaluates_and_plays_its_panel_to_the_recorded_numbers(cli, legacy_db, expected):
    _upgraded(cli, legacy_db)
    db = ("--db", str(legacy_db))
    evaluation = _json(cli, *db, "eval", "whole", "--episodes", "8")
    assert _steady(evaluation) == _steady(expected["eval_whole"])
    panel = _json(cli, *db, "panel", "whole", "--episodes", "8", "--ks", "40", "--force")
    recorded = _steady(expected["panel_whole"])
    assert _steady(panel)["matrices"] == recorded["matrices"]
    assert _steady(panel)["verdicts"] == recorded["verdicts"]
    assert [c["eval_set"] for c in panel["cells"]] == [c["eval_set"] for c in recorded["cells"]]


def test_an_older_killed_run_resumes_to_the_uninterrupted_runs_numbers(cli, legacy_db, expected):
    _upgraded(cli, legacy_db)
    db = ("--db", str(legacy_db))
    resumed = _json(cli, *db, "train", "--resume", "killed")
    whole = expected["whole"]
    assert resumed["status"] == "FINISHED" and resumed["episodes"] == whole["episodes"]
    assert _steady({**resumed, "run": None, "name": None}) == _steady({**whole, "run": None, "name": None})
    curve = json.loads(cli(*db, "runs", "curve", "killed", "--format", "json").stdout)

    def learned(rows):
        return [(r["key"], r["step"], r["episode"], r["value"]) for r in rows
                if r["key"].startswith(("validation/", "train/"))]

    assert learned(curve) == learned(expected["curve_whole"])
    assert learned(curve)  # the curve has learning rows to compare
