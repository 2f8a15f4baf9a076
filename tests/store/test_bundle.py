"""`peecctl export` / `peecctl import`: runs move between stores (SQLite and PostgreSQL) in one bundle file
and read back the same, byte for byte."""

import json
import shutil
import sqlite3
import tempfile
from pathlib import Path

import pytest

from peecctl.core.store import Store
from tests.store.conftest import Cli

TINY = [
    "training.parallel_episodes=4", "training.validate_every=4", "training.validation_episodes=2",
    "training.torch_threads=1", "game.horizon=60", "training.opponents.reference_fraction=0",
    *[f"agents.{p}.{k}" for p in ("pursuer", "evader") for k in (
        "hidden_dim=8", "replay_size=256", "td3.warmup_steps=64", "td3.update_every=16", "td3.sequence_length=8",
        "td3.burn_in=4", "opponent_model.sequence_length=16")],
    "agents.pursuer.ppo.rollout_steps=16",
]


def _ok(result):
    assert result.exit_code == 0, result.output
    return result


SECOND_EVAL: dict = {}  # `peecctl eval second --episodes 6 --json` on the source store


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A SQLite store with two tiny trained runs in one experiment, one evaluated and with a panel."""
    folder = tmp_path_factory.mktemp("source")
    db = folder / "runs.db"
    cli = Cli()
    settings = [a for s in TINY for a in ("--set", s)]
    for name, seed in (("first", 0), ("second", 1)):
        _ok(cli(*_at(db), "train", "shadow", *settings, "--episodes", "8", "--seed", seed, "--name", name,
                "--experiment", "moved"))
    _ok(cli(*_at(db), "eval", "first", "--episodes", "6"))
    SECOND_EVAL.update(cli.json(*_at(db), "eval", "second", "--episodes", "6"))
    _ok(cli(*_at(db), "panel", "first", "--episodes", "6", "--ks", "40"))
    return db


def _at(db) -> list:
    """``--db DB`` and, for a SQLite file, ``--artifacts`` beside it (the PostgreSQL fixture sets
    $PEECCTL_ARTIFACTS for the test, which would otherwise win for every store)."""
    return ["--db", db, *(["--artifacts", Path(db).parent / "artifacts"] if isinstance(db, Path) else [])]


def _bundle(cli, db, out, *extra):
    return cli.json(*_at(db), "export", *extra, "--out", out)


def _views(cli, db, pages: bool = True) -> dict:
    """What a user reads of the store: runs list/show/episodes/curve, and with ``pages`` the panel and
    the report (JSON)."""
    artifacts = str(Store(db, create=False, artifacts=_at(db)[3] if len(_at(db)) > 2 else None).artifacts_dir)
    views = {"list": cli.json(*_at(db), "runs", "list")}
    for run in ("first", "second"):
        views[f"show {run}"] = cli.json(*_at(db), "runs", "show", run)
        views[f"episodes {run}"] = json.loads(_ok(cli(*_at(db), "runs", "episodes", run, "--format", "json")).stdout)
        views[f"curve {run}"] = json.loads(_ok(cli(*_at(db), "runs", "curve", run, "--format", "json")).stdout)
    if not pages:
        return json.loads(json.dumps(views).replace(artifacts, "ARTIFACTS").replace(str(db), "DB"))
    views["panel"] = cli.json(*_at(db), "panel", "first", "--episodes", "6", "--ks", "40")
    with tempfile.TemporaryDirectory() as out:
        views["report"] = cli.json(*_at(db), "report", "--experiment", "moved", "--out", Path(out) / "report.md")
    for part in ("panel", "exploitability", "pool"):
        views["report"][part].pop("hint")  # a command with this store's --db in it
    # where the store, its files and the report are: the rest is the same in every store
    return json.loads(json.dumps(views).replace(artifacts, "ARTIFACTS").replace(str(db), "DB").replace(out, "OUT"))


def test_the_same_runs_export_to_the_same_bytes(cli, source, tmp_path):
    a, b = _bundle(cli, source, tmp_path / "a.db", "--experiment", "moved"), _bundle(cli, source, tmp_path / "b.db",
                                                                                    "first", "second")
    assert a["runs"] == b["runs"] and len(a["runs"]) == 2 and a["checkpoints"] == 0
    assert (tmp_path / "a.db").read_bytes() == (tmp_path / "b.db").read_bytes()
    with sqlite3.connect(tmp_path / "a.db") as connection:  # a store file of one piece, no export time inside
        assert connection.execute("PRAGMA journal_mode").fetchone()[0] == "delete"
        assert connection.execute("SELECT count(*) FROM runs").fetchone()[0] == 2
    connection.close()


def test_a_bundle_imports_into_another_store_and_reads_back_the_same(cli, source, tmp_path, db):
    """SQLite -> (SQLite | PostgreSQL) -> SQLite: every view is the same, and exporting the
    imported runs again gives the bundle's bytes."""
    bundle = tmp_path / "moved.db"
    written = _bundle(cli, source, bundle, "--experiment", "moved", "--with-checkpoints")
    assert written["checkpoints"] == 2 * 3  # per run: the policies at episodes 4 and 8, and resume.pt
    imported = cli.json(*_at(db), "import", bundle)
    assert sorted((r["name"], r["imported"]) for r in imported) == [("first", True), ("second", True)]
    assert _views(cli, db) == _views(cli, source)
    back = tmp_path / "back.db"
    _bundle(cli, db, back, "--experiment", "moved", "--with-checkpoints")
    assert back.read_bytes() == bundle.read_bytes()
    # the imported checkpoints play: eval gives the source's numbers
    again = cli.json(*_at(db), "eval", "second", "--episodes", "6")
    assert {k: v for k, v in again.items() if k != "seconds"} == {k: v for k, v in SECOND_EVAL.items() if k != "seconds"}


def test_importing_a_bundle_twice_changes_nothing(cli, source, tmp_path, db):
    bundle = tmp_path / "moved.db"
    _bundle(cli, source, bundle, "--experiment", "moved", "--with-checkpoints")
    cli.json(*_at(db), "import", bundle)
    before = _views(cli, db, pages=False)  # the pages read the same rows (the test above)
    again = cli.json(*_at(db), "import", bundle)
    assert [r["imported"] for r in again] == [False, False]
    assert _views(cli, db, pages=False) == before


def test_a_run_there_with_other_content_is_refused_and_nothing_is_written(cli, source, tmp_path, db):
    _bundle(cli, source, tmp_path / "first.db", "first")
    cli.json(*_at(db), "import", tmp_path / "first.db")
    with Store(db, artifacts=tmp_path / "artifacts") as store:  # the copy in the target changes
        run_id = store.resolve_run("first")
        store.add_episodes(run_id, "heldout-n1-s1", [{"outcome": "capture", "seed": 1}])
    _bundle(cli, source, tmp_path / "both.db", "--experiment", "moved")
    result = cli(*_at(db), "import", tmp_path / "both.db")
    assert result.exit_code == 2
    assert f"run {run_id} (first) is in" in result.output and "with other content" in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert [r["name"] for r in cli.json(*_at(db), "runs", "list")] == ["first"]  # "second" not imported either


@pytest.mark.parametrize(("damage", "message"), [
    (lambda data: data[: len(data) // 3], "is damaged or truncated"),
    (lambda data: b"not a database at all\n" * 100, "is not a peecctl bundle"),
])
def test_a_damaged_bundle_is_refused_in_one_line(cli, source, tmp_path, damage, message):
    bundle = tmp_path / "moved.db"
    _bundle(cli, source, bundle, "first")
    bundle.write_bytes(damage(bundle.read_bytes()))
    result = cli("--db", tmp_path / "target.db", "import", bundle)
    assert result.exit_code == 2, result.output
    assert message in result.output and len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "target.db").exists() or not Store(tmp_path / "target.db").runs().shape[0]


def test_a_store_of_an_older_schema_imports(cli, tmp_path, db, legacy_store):
    """The older-store fixture (schema revision 0002, written by 5c4efe4) is a bundle too."""
    old = tmp_path / "old.db"
    shutil.copy(legacy_store / "runs.db", old)
    expected = json.loads((legacy_store / "expected.json").read_text())
    imported = cli.json(*_at(db), "import", old)
    assert sorted(r["name"] for r in imported) == ["killed", "whole"]
    assert cli.json(*_at(db), "runs", "list") == expected["runs_list"]
    assert shutil.os.path.getsize(old) == (legacy_store / "runs.db").stat().st_size  # the bundle itself is left as it was


def test_export_needs_runs_and_a_file(cli, source, tmp_path):
    for args, message in ((["first"], "--out FILE"), (["--out", tmp_path / "x.db"], "RUN [RUN ...] or --experiment"),
                          (["nosuch", "--out", tmp_path / "x.db"], "nosuch")):
        result = cli(*_at(source), "export", *args)
        assert result.exit_code == 2 and message in result.output, result.output
    assert not (tmp_path / "x.db").exists()


def _series(db, run: str) -> dict[str, bool]:
    """Per episode set of ``run``: whether its episodes carry per-step series."""
    store = Store(db, create=False)
    run_id = store.resolve_run(run)
    return {name: bool(store.episodes(run_id, name)["sigma_pursuer"].notna().all())
            for name in store.eval_sets(run_id)["eval_set"]}


def test_a_gzip_bundle_imports_the_same_and_exports_the_same_bytes_twice(cli, source, tmp_path):
    packed, plain = tmp_path / "moved.bundle.db.gz", tmp_path / "moved.bundle.db"
    written = _bundle(cli, source, packed, "--experiment", "moved")
    _bundle(cli, source, plain, "--experiment", "moved")
    assert packed.read_bytes()[:2] == b"\x1f\x8b" and written["bytes"] < plain.stat().st_size / 2
    again = tmp_path / "again.bundle.db.gz"
    _bundle(cli, source, again, "--experiment", "moved")
    assert again.read_bytes() == packed.read_bytes()  # no name or time in the gzip header
    target = tmp_path / "target.db"
    imported = cli.json(*_at(target), "import", packed)
    assert sorted(r["name"] for r in imported) == ["first", "second"]
    assert _views(cli, target, pages=False) == _views(cli, source, pages=False)


def test_a_bundle_without_series_keeps_every_result_and_is_the_same_run(cli, source, tmp_path):
    """--no-series: every episode's outcome and payoffs, no per-step series; importing it where the
    full run is changes nothing (the fingerprint leaves the series out)."""
    full, bare = tmp_path / "full.db", tmp_path / "bare.db"
    _bundle(cli, source, full, "--experiment", "moved")
    written = _bundle(cli, source, bare, "--experiment", "moved", "--no-series")
    assert written["series_sets"] == [] and bare.stat().st_size < full.stat().st_size
    assert any(_series(source, "first").values())
    target = tmp_path / "target.db"
    cli.json(*_at(target), "import", bare)
    assert set(_series(target, "first")) == set(_series(source, "first")) and not any(_series(target, "first").values())
    kept = ["seed", "outcome", "length", "queries", "query_steps", "pursuer_payoff", "evader_payoff"]
    for run in ("first", "second"):
        ours, theirs = (Store(db, create=False) for db in (target, source))
        a, b = (s.episodes(s.resolve_run(run)) for s in (ours, theirs))
        assert a[kept].astype(str).equals(b[kept].astype(str))
    assert [r["imported"] for r in cli.json(*_at(target), "import", full)] == [False, False]


def test_export_keeps_the_series_of_the_sets_asked(source, tmp_path):
    from peecctl.core.store.bundle import export_bundle

    store = Store(source, create=False)
    first = store.resolve_run("first")
    sets = list(store.eval_sets(first)["eval_set"])
    assert len(sets) >= 2  # the held-out set and the panel's
    written = export_bundle(store, [first], tmp_path / "one.db", keep_series=[(first, sets[0])])
    assert written["series_sets"] == [[first, sets[0]]]
    assert _series(tmp_path / "one.db", first) == {name: name == sets[0] for name in sets}


def test_export_keeps_the_query_lists_of_held_out_sets_only_and_the_panel_metrics_stay(cli, source, tmp_path):
    """reproduce's bundles: the panel's and cross-play's episodes lose their query lists (C_gap and
    D_comm become undefined there, nothing else changes) and the run is still the same run."""
    from peecctl.commands.reproduce import query_sets
    from peecctl.core.analysis.metrics import compute_metrics
    from peecctl.core.store.bundle import export_bundle

    store = Store(source, create=False)
    first = store.resolve_run("first")
    sets = list(store.eval_sets(first)["eval_set"])
    kept = query_sets(store, [first])
    assert {name.split("-")[0] for _, name in kept} == {"heldout"} and len(kept) < len(sets)
    thin = tmp_path / "thin.db"
    written = export_bundle(store, [first], thin, keep_queries=kept)
    assert sorted(map(tuple, written["query_sets"])) == sorted(kept)
    target = tmp_path / "target.db"
    cli.json(*_at(target), "import", thin)
    ours = Store(target, create=False)
    for name in sets:
        a, b = ours.episodes(first, name), store.episodes(first, name)
        listed = a[["query_steps", "query_distances"]].notna().all(axis=None)
        assert listed == name.startswith("heldout-"), name
        assert listed or not a[["query_steps", "query_distances"]].notna().any(axis=None)
        mine, theirs = compute_metrics(a), compute_metrics(b)
        for metric in ("P_win", "P_shot", "P_timeout", "C_ratio", "S_P"):
            assert mine[metric].value == theirs[metric].value, (name, metric)
        if not listed:
            assert not mine["D_comm"].defined and "not recorded" in mine["D_comm"].reason
    full = tmp_path / "full.db"
    _bundle(cli, source, full, "first")
    assert [r["imported"] for r in cli.json(*_at(target), "import", full)] == [False]


def test_a_truncated_gzip_bundle_is_refused_in_one_line(cli, source, tmp_path):
    bundle = tmp_path / "moved.bundle.db.gz"
    _bundle(cli, source, bundle, "first")
    bundle.write_bytes(bundle.read_bytes()[:200])
    result = cli("--db", tmp_path / "target.db", "import", bundle)
    assert result.exit_code == 2, result.output
    assert "is damaged or truncated" in result.output and len(result.output.strip().splitlines()) == 1


def test_several_bundles_import_in_one_command_and_a_missing_one_stops_before_any(cli, source, tmp_path, db):
    _bundle(cli, source, tmp_path / "first.db.gz", "first")
    _bundle(cli, source, tmp_path / "second.db", "second")
    result = cli(*_at(db), "import", tmp_path / "first.db.gz", tmp_path / "absent.db")
    assert result.exit_code == 2, result.output
    assert "no bundle at" in result.output and "absent.db" in result.output
    assert len(result.output.strip().splitlines()) == 1
    # the first was not imported either: not even the store's tables were made
    if isinstance(db, Path):
        assert not db.exists()
    else:
        listed = cli(*_at(db), "runs", "list")
        assert listed.exit_code != 0 and "has no peecctl tables yet" in listed.output
    imported = cli.json(*_at(db), "import", tmp_path / "first.db.gz", tmp_path / "second.db")
    assert [(r["name"], r["imported"]) for r in imported] == [("first", True), ("second", True)]
    assert sorted(r["name"] for r in cli.json(*_at(db), "runs", "list")) == ["first", "second"]
