"""``--json`` carries what the table shows: for every command that prints both, each row and
column of the table it renders is found in its JSON.

Each command runs twice through the CLI on one real SQLite store of two tiny trained SHADOW
runs: once as a table, with the commands' shared ``render`` watched so that the table's columns
and rows are read from what the command printed, and once with ``--json``. The expected keys
come from the rendered table, not from lists written here, so a column added to a table (say
to ``runs list``) fails these tests until the JSON carries it too. Where a table's header is
not the JSON's key ("FDR p" for ``p_fdr``), the test names the key the header stands for.
"""

from __future__ import annotations

import csv
import importlib
import io
import json
import pkgutil
from contextlib import contextmanager
from dataclasses import dataclass

import pytest
import torch
from typer.testing import CliRunner

from peecctl.commands._common import render
from peecctl.core.analysis.metrics import METRIC_NAMES, UNDEFINED, format_value
from tests.conftest import TINY_TRAINING

TINY = [a for s in TINY_TRAINING for a in ("--set", s)]
EPISODES = 6
#: The JSON key each regression-table header stands for (sensitivity sweeps and uncertainty).
REGRESSION_KEYS = {"R2": "r2", "p": "p_raw", "FDR p": "p_fdr", "note": "reason"}


@dataclass
class Table:
    """One table a command rendered: its title, its columns in order, its rows as given to ``render``."""

    title: str
    columns: list[str]
    rows: list[dict]

    def column(self, name: str) -> list:
        return [row.get(name) for row in self.rows]


@contextmanager
def watched_tables():
    """Collect every table the commands render while inside (their ``render``, watched, still prints)."""
    import peecctl.commands as package

    tables: list[Table] = []

    def watch(rows, *, as_json, title=None, columns=None, **options):
        if not as_json:
            tables.append(Table(title or "", list(columns or (rows[0] if rows else [])), [dict(r) for r in rows]))
        render(rows, as_json=as_json, title=title, columns=columns, **options)

    with pytest.MonkeyPatch.context() as patch:
        for info in pkgutil.iter_modules(package.__path__):
            module = importlib.import_module(f"{package.__name__}.{info.name}")
            if getattr(module, "render", None) is render:
                patch.setattr(module, "render", watch)
        yield tables


def invoke(*args):
    from peecctl.cli import app

    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    return result


def tables_and_json(db, *args) -> tuple[list[Table], object, str]:
    """The tables ``peecctl ARGS`` renders, its ``--json`` output parsed, and the table run's stdout."""
    with watched_tables() as tables:
        shown = invoke("--db", db, *args).stdout
    assert tables, f"peecctl {' '.join(map(str, args))} rendered no table"
    return tables, json.loads(invoke("--db", db, *args, "--json").stdout), shown


def assert_rows_in(table: Table, records: list[dict], keys: dict[str, str] | None = None) -> None:
    """A record per row of ``table``, and each column (as ``keys`` renames it) a key of every record."""
    keys = keys or {}
    assert len(table.rows) == len(records), table.title
    shown = {keys.get(c, c) for c in table.columns}
    for record in records:
        missing = sorted(shown - set(record))
        assert not missing, f"{table.title!r} shows {missing}, which its --json lacks"


def shown_metric(metric: dict, digits: int | None = None) -> str:
    """A metric as the tables print it ("0.500 ± 0.438", "—" when undefined), from its JSON fields."""
    if not metric["defined"]:
        return UNDEFINED
    return f"{format_value(metric['value'], digits)} ± {format_value(metric['ci95'], digits)}"


def flatten(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        out.update(flatten(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return out


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """(db, train table, train JSON): runs a (seed 0, trained with --json) and b (seed 1, trained as a
    table) in experiment x, both evaluated on EPISODES held-out episodes."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    db = tmp_path_factory.mktemp("keys") / "runs.db"
    train = ["--db", db, "train", "shadow", *TINY, "--episodes", 4, "--experiment", "x"]
    trained = json.loads(invoke(*train, "--name", "a", "--json").stdout)
    with watched_tables() as tables:
        invoke(*train, "--name", "b", "--seed", 1)
    invoke("--db", db, "eval", "--experiment", "x", "--episodes", EPISODES)
    torch.set_num_threads(before)
    return db, tables, trained


def test_train_summary(store):
    _, tables, trained = store
    (table,) = tables
    assert_rows_in(table, [trained])
    assert {"P_win", "P_shot", "P_timeout", "C_ratio"} <= set(table.columns)  # the validation is in both


def test_eval_run_has_all_ten_metrics_with_their_spread(store):
    db, _, _ = store
    (table,), data, _ = tables_and_json(db, "eval", "a", "--episodes", EPISODES)
    label, *columns = table.columns  # a row per metric, a column per field of it
    shown = table.column(label)
    assert set(shown) == {key for key, value in data.items() if isinstance(value, dict)}
    assert sorted(shown) == sorted(METRIC_NAMES)  # D_comm, BIAC, S_P and S_E included
    assert_rows_in(Table(table.title, columns, table.rows), [data[name] for name in shown])
    for row in table.rows:
        metric = data[row[label]]
        assert set(metric) >= {"value", "n", "std", "ci95", "defined", "reason"}
        assert metric["n"] == row["n"] and shown_metric(metric) == row["value"], row
    assert data["eval_set"] in table.title and f"checkpoint at {data['checkpoint']} episodes" in table.title


def test_eval_experiment(store):
    db, _, _ = store
    (table,), data, _ = tables_and_json(db, "eval", "--experiment", "x", "--episodes", EPISODES)
    assert_rows_in(table, data)
    for row, record in zip(table.rows, data, strict=True):
        for column in (c for c in table.columns if c != "seconds"):  # a timing differs between the two calls
            want = record[column]["value"] if isinstance(record[column], dict) else record[column]
            assert row[column] == want, column
        assert set(METRIC_NAMES) <= set(record)


@pytest.mark.parametrize("extra", [[], ["--deleted"]])
def test_runs_list(store, extra):
    db, _, _ = store
    (table,), data, _ = tables_and_json(db, "runs", "list", *extra)
    assert_rows_in(table, data)
    assert table.column("id") == [r["id"] for r in data]


def test_runs_show(store):
    db, _, _ = store
    (fields, config, latest, eval_sets, artifacts), data, _ = tables_and_json(db, "runs", "show", "a")
    assert fields.columns == ["field", "value"] and set(fields.column("field")) <= set(data)
    assert config.columns == ["key", "value"]
    flat = flatten(data["config"])
    assert set(config.column("key")) == set(flat)
    assert all(row["value"] == flat[row["key"]] for row in config.rows)
    assert_rows_in(latest, data["latest_metrics"])
    assert_rows_in(eval_sets, data["eval_sets"])
    assert_rows_in(artifacts, data["artifacts"])


@pytest.mark.parametrize("what", ["episodes", "curve"])
def test_runs_episodes_and_curve_csv_columns_are_the_json_keys(store, what):
    db, _, _ = store
    table = list(csv.DictReader(io.StringIO(invoke("--db", db, "runs", what, "a", "--format", "csv").stdout)))
    data = json.loads(invoke("--db", db, "runs", what, "a", "--format", "json").stdout)
    assert len(table) == len(data) > 0 and all(list(row) == list(record) for row, record in zip(table, data, strict=True))


def test_crossplay(store):
    db, _, _ = store
    (table,), data, shown = tables_and_json(db, "crossplay", "--experiment", "x", "--episodes", EPISODES)
    labels = [r["label"] for r in data["runs"]]
    corner, *rest = table.columns
    assert table.column(corner) == labels  # pursuers
    assert [c for c in rest if c in labels] == labels  # evaders
    means = {"mean foreign": "foreign_mean", "mean all": "all_mean"}
    assert_rows_in(Table(table.title, [c for c in rest if c not in labels], table.rows), data["summary"], means)
    p_win = data["matrices"]["P_win"]
    for i, row in enumerate(table.rows):
        for j, label in enumerate(labels):
            cell = {"defined": p_win["n"][i][j] > 0, "value": p_win["value"][i][j], "ci95": p_win["ci95"][i][j]}
            assert row[label].removesuffix(" *") == shown_metric(cell)
    assert " > ".join(data["order_all"]) in shown and " > ".join(data["order_own"]) in shown


def test_panel(store):
    db, _, _ = store
    (table,), data, shown = tables_and_json(db, "panel", "a", "--episodes", EPISODES, "--ks", "0,40")
    pursuers, evaders = [p["label"] for p in data["pursuers"]], [e["label"] for e in data["evaders"]]
    corner, *rest = table.columns
    assert table.column(corner) == pursuers and rest == evaders
    for i, row in enumerate(table.rows):
        for j, label in enumerate(evaders):
            cell = data["cells"][i * len(evaders) + j]
            assert (cell["pursuer"], cell["evader"]) == (pursuers[i], label)
            assert row[label] == f"{shown_metric(cell['P_win'], 3)} / {shown_metric(cell['P_shot'], 3)}"
    for verdict in data["verdicts"]:
        assert verdict["sentence"] in shown


@pytest.mark.parametrize("parameter, values", [("shooting-radius", "25,100"), ("speed-ratio", "1,2")])
def test_sensitivity_sweeps(store, parameter, values):
    db, _, _ = store
    (per_value, regressions), data, _ = tables_and_json(
        db, "sensitivity", parameter, "a", "b", "--values", values, "--episodes", EPISODES)
    model, symbol, *metrics = per_value.columns  # symbol: the pinned parameter's (r_sh, rho = v_e/v_p)
    assert model == "model" and metrics
    cells = {(r["model"], r["value"], r["metric"]): r for r in data["per_value"]}
    for row in per_value.rows:
        for metric in metrics:
            record = cells[(row["model"], float(row[symbol]), metric)]
            assert row[metric] == shown_metric({**record, "value": record["mean"]}), (row, metric)
    assert_rows_in(regressions, data["regressions"], REGRESSION_KEYS)


def test_sensitivity_uncertainty(store):
    db, _, _ = store
    (table,), data, _ = tables_and_json(db, "sensitivity", "uncertainty", "a", "--episodes", EPISODES)
    records = data["trend"] + data["error"]
    assert all(label.endswith(r["model"]) for label, r in zip(table.column("regression"), records, strict=True))
    assert_rows_in(table, records, {**REGRESSION_KEYS, "regression": "model"})
    counts = data["counts"]
    assert f"{counts['query_windows']} query / {counts['control_windows']} control windows" in table.title


def test_report(store, tmp_path):
    db, _, _ = store
    # one run: two would add the seeds' bootstrap, seconds per call, and no column
    (table,), data, _ = tables_and_json(db, "report", "--runs", "a", "--out", tmp_path / "report.md")
    assert len(table.rows) == len(data["models"])
    for row, model in zip(table.rows, data["models"], strict=True):
        assert row["model"] == model["label"] + (" (ref)" if model["reference"] else "")
        for column in table.columns[1:]:
            if column in model["metrics"]:
                assert row[column] == shown_metric(model["metrics"][column]), column
            else:
                assert row[column] == model[column], column


def test_simulate():
    with watched_tables() as tables:
        invoke("simulate", "--episodes", 20)
    data = json.loads(invoke("simulate", "--episodes", 20, "--json").stdout)
    (table,) = tables
    assert_rows_in(table, [data])
    assert all(table.rows[0][c] == data[c] for c in table.columns)


def test_config_show():
    with watched_tables() as tables:
        invoke("config", "show", "--set", "game.shooting_radius=50")
    data = flatten(json.loads(invoke("config", "show", "--set", "game.shooting_radius=50", "--json").stdout))
    (table,) = tables
    # "meaning" documents a key (the same for every config), it is no value of this one
    assert table.columns == ["key", "value", "meaning"]
    assert table.column("key") == list(data) and all(row["value"] == data[row["key"]] for row in table.rows)


def test_db_status(store):
    db, _, _ = store
    (table,), data, _ = tables_and_json(db, "db", "status")
    assert_rows_in(table, data)
    assert table.rows == data


def test_ablate(store):
    """One real sweep with --json; its jobs drawn as the table the command prints for them
    (a second sweep for the table alone would double the cost, and --resume keeps no metrics)."""
    from peecctl.commands.ablate import _print

    db, _, _ = store
    asks = ["--set", "agents.pursuer.ppo.initial_query_probability=0"]  # P(q) near 1/2: queries, so BIAC is defined
    data = json.loads(invoke("--db", db, "ablate", "opponent-model", *TINY, *asks, "--episodes", 4,
                             "--eval-episodes", 2, "--workers", 1, "--experiment", "ab", "--json").stdout)
    with watched_tables() as tables:
        _print(data["jobs"], data["experiment"], as_json=False)
    (table,) = tables
    assert {"P_win", "BIAC"} <= set(table.columns)
    assert_rows_in(table, data["jobs"])
    assert table.column("run") == [j["run"] for j in data["jobs"]]


def test_import_table_is_its_json(store, tmp_path):
    db, _, _ = store
    bundle = tmp_path / "x.bundle.db"
    invoke("--db", db, "export", "--experiment", "x", "--out", bundle)
    (table,), data, _ = tables_and_json(tmp_path / "target.db", "import", bundle)
    assert_rows_in(table, data)
    assert [r["imported"] for r in data] == [False, False]  # the table's import came first: the second is a no-op


def test_reproduce_dry_run(store):
    """The plan's two tables (training jobs, then the analyses) are its JSON's jobs and analyses."""
    db, _, _ = store
    tables, data, _ = tables_and_json(db, "reproduce", "--dry-run", "--seeds", "0,1", "--only", "table1,exploit")
    jobs, analyses = tables
    assert_rows_in(jobs, data["jobs"])
    assert_rows_in(analyses, data["analyses"])
    assert jobs.column("job") == [j["job"] for j in data["jobs"]]
    assert analyses.column("part") == [a["part"] for a in data["analyses"]]
