"""`peecctl export --format tensorboard | mlflow`: the runs read back, with TensorBoard's own reader
and MLflow's client, equal to the store's rows."""

import json

import numpy as np
import pytest

from peecctl.core.analysis.metrics import compute_metrics
from peecctl.core.experiments.runs import run_config
from peecctl.core.foundation.config import flatten
from peecctl.core.store import Store
from tests.conftest import TINY_TRAINING

pytest.importorskip("tensorboard")
pytest.importorskip("mlflow")

TINY_ARGS = [a for s in [*TINY_TRAINING, "training.validate_every=4"] for a in ("--set", s)]


def _ok(result):
    assert result.exit_code == 0, result.output
    return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A store with one tiny trained and evaluated run."""
    from typer.testing import CliRunner

    from peecctl.cli import app

    db = tmp_path_factory.mktemp("trackers") / "runs.db"
    runner = CliRunner()
    _ok(runner.invoke(app, ["--db", str(db), "train", "shadow", *TINY_ARGS, "--episodes", "8", "--name", "tiny",
                            "--experiment", "tracked"]))
    _ok(runner.invoke(app, ["--db", str(db), "eval", "tiny", "--episodes", "6"]))
    with Store(db) as store:
        run_id = store.resolve_run("tiny")
        curve = store.metrics(run_id)
        curve = curve[curve["value"].notna()]
        held_out = compute_metrics(store.episodes(run_id, eval_set="heldout-n6-s20240601"),
                                   width=store.run(run_id)["config"]["game"]["width"])
        config = flatten(run_config(store.run(run_id)))
    return db, run_id, curve, held_out, config


def test_tensorboard_event_files_hold_the_curve_the_config_and_the_held_out_metrics(cli, trained, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    db, run_id, curve, held_out, config = trained
    rows = json.loads(_ok(cli("--db", db, "export", "tiny", "--format", "tensorboard", "--out", tmp_path / "tb",
                              "--json")).stdout)
    assert [r["run"] for r in rows] == [run_id] and rows[0]["scalars"] == len(curve)
    events = EventAccumulator(rows[0]["folder"], size_guidance={"scalars": 0, "tensors": 0})
    events.Reload()
    for key, part in curve.groupby("key"):
        got = events.Scalars(key)
        assert [e.step for e in got] == [int(e) for e in part["episode"]]
        assert np.array_equal(np.array([e.value for e in got], np.float32), part["value"].to_numpy(np.float32))
        assert [e.wall_time for e in got] == pytest.approx(part["wall_time"].tolist())
    (p_win,) = events.Scalars("heldout/P_win")
    assert np.float32(p_win.value) == np.float32(held_out["P_win"].value)
    assert p_win.step == int(curve["episode"].max())
    text = events.Tensors("config/text_summary")[0].tensor_proto.string_val[0].decode()
    assert "game.capture_radius = " + repr(config["game.capture_radius"]) in text
    from tensorboard.plugins.hparams import plugin_data_pb2

    start = events.PluginTagToContent("hparams")["_hparams_/session_start_info"]
    hparams = plugin_data_pb2.HParamsPluginData.FromString(start).session_start_info.hparams
    assert hparams["training.episodes"].number_value == config["training.episodes"]
    assert hparams["peecctl.run_id"].string_value == run_id


def test_mlflow_runs_hold_params_metrics_tags_and_the_curve_figure(cli, trained, tmp_path):
    from mlflow.tracking import MlflowClient

    db, run_id, curve, held_out, config = trained
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    (row,) = json.loads(_ok(cli("--db", db, "export", "--experiment", "tracked", "--format", "mlflow",
                                "--tracking-uri", uri, "--json")).stdout)
    assert row["run"] == run_id and row["exported"]
    client = MlflowClient(tracking_uri=uri)
    run = client.get_run(row["mlflow_run"])
    assert run.data.tags["peecctl.run_id"] == run_id and run.data.tags["method"] == "shadow"
    assert run.data.tags["experiment"] == "tracked" and run.info.run_name == "tiny"
    assert run.info.status == "FINISHED"
    assert run.data.params == {k: str(v) for k, v in config.items()}
    for key, part in curve.groupby("key"):
        history = sorted(client.get_metric_history(row["mlflow_run"], key), key=lambda m: (m.step, m.timestamp))
        assert [(m.step, m.value) for m in history] == list(zip(part["episode"].astype(int), part["value"],
                                                                strict=True))
    assert run.data.metrics["heldout/P_win"] == held_out["P_win"].value
    assert [a.path for a in client.list_artifacts(row["mlflow_run"])] == ["validation_curves.png"]
    # a second export finds the run and leaves it as it is
    (again,) = json.loads(_ok(cli("--db", db, "export", "tiny", "--format", "mlflow", "--tracking-uri", uri,
                                  "--json")).stdout)
    assert not again["exported"] and again["mlflow_run"] == row["mlflow_run"]
    assert len(client.search_runs([run.info.experiment_id])) == 1


def test_the_trackers_refuse_what_they_cannot_write(cli, trained, tmp_path):
    db = trained[0]
    for args, message in (
            (["--format", "mlflow", "--tracking-uri", str(tmp_path / "mlruns")], "give a database URI"),
            (["--format", "mlflow"], "needs --tracking-uri"),
            (["--format", "tensorboard"], "--out DIR"),
            (["--format", "tensorboard", "--out", tmp_path / "tb", "--with-checkpoints"], "for bundles")):
        result = cli("--db", db, "export", "tiny", *args)
        assert result.exit_code == 2 and message in result.output, result.output
