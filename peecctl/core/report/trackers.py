"""Runs exported where RL users look at them: TensorBoard event files and an MLflow tracking store.

``peecctl export RUNS --format tensorboard --out DIR``: one folder per run (``DIR/<name>-<id>``)
with one event file: the config as text (TOML-like ``key = value`` lines) and as
hyperparameters (the HParams plugin, with the held-out metrics as its metrics), every curve row
of the run (``validation/*``, ``train/*``, ``time/*``...) at its training episode and wall time,
and the held-out metrics (``heldout/P_win``, ...) at the run's last episode.

``peecctl export RUNS --format mlflow --tracking-uri sqlite:///mlflow.db``: one MLflow run per
run, in an MLflow experiment of the peecctl experiment's name: the flattened config as params,
every curve row as a metric with its episode as the step and its wall time, the held-out metrics
(``heldout/*``), tags (``peecctl.run_id``, ``method``, ``seed``, ``experiment``), the run's
start and end time and status, and its validation curves as a figure artifact. A run exported
before (the same ``peecctl.run_id`` tag in that experiment) is left as it is. The URI must be a
database (``sqlite:///...``, ``postgresql://...``): MLflow's file store is deprecated.

Both need their packages: ``pip install 'peecctl[tensorboard]'`` / ``'peecctl[mlflow]'``.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from peecctl.core.analysis.metrics import compute_metrics
from peecctl.core.experiments.runs import run_config
from peecctl.core.foundation.config import flatten
from peecctl.core.foundation.errors import UsageError
from peecctl.core.report.figures import plot_validation_curves
from peecctl.core.report.selection import choose_eval_set, eval_set_summary

#: The MLflow run statuses of peecctl's.
MLFLOW_STATUS = {"FINISHED": "FINISHED", "FAILED": "FAILED", "KILLED": "KILLED", "RUNNING": "RUNNING"}
_DATABASE_SCHEMES = ("sqlite:", "postgresql", "mysql", "mssql")


def _finite(value) -> bool:
    return value is not None and isinstance(value, (int, float)) and math.isfinite(value)


def held_out_metrics(store, run_id: str) -> tuple[str | None, dict[str, float]]:
    """(the evaluation set the report would use, its metrics) of a run; (None, {}) when unevaluated."""
    eval_set = choose_eval_set(eval_set_summary(store, run_id))
    if eval_set is None:
        return None, {}
    record = store.run(run_id)
    width = run_config(record).game.width
    metrics = compute_metrics(store.episodes(run_id, eval_set=eval_set), width=width)
    return eval_set, {f"heldout/{name}": m.value for name, m in metrics.items() if m.defined and _finite(m.value)}


def _curve(store, run_id: str) -> pd.DataFrame:
    rows = store.metrics(run_id)
    return rows[rows["value"].notna()].reset_index(drop=True)


def _episode(row) -> int:
    return int(row["episode"]) if pd.notna(row["episode"]) else int(row["step"])


# -- TensorBoard -----------------------------------------------------------------------------------


def export_tensorboard(store, run_ids: Sequence[str], out: str | os.PathLike) -> list[dict]:
    """Event files of the runs under ``out`` (one folder a run); what was written per run."""
    try:
        # lazy: tensorboard is an optional extra (peecctl[tensorboard])
        from torch.utils.tensorboard import SummaryWriter
        from torch.utils.tensorboard.summary import hparams
    except ImportError:
        raise UsageError("--format tensorboard needs TensorBoard: pip install 'peecctl[tensorboard]'") from None
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file; --format tensorboard writes a folder of event files")
    written = []
    for run_id in run_ids:
        record = store.run(run_id)
        folder = out / f"{record['name']}-{run_id}"
        curve = _curve(store, run_id)
        eval_set, metrics = held_out_metrics(store, run_id)
        flat = flatten(run_config(record))
        last = int(curve["episode"].max()) if len(curve) and curve["episode"].notna().any() else 0
        with SummaryWriter(str(folder)) as writer:
            writer.add_text("config", "\n".join(f"    {k} = {v!r}" for k, v in flat.items()), 0)
            params = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in flat.items()}
            params.update({"peecctl.run_id": run_id, "method": record["method"], "seed": record["seed"] or 0,
                           "experiment": record["experiment"]})
            for summary in hparams(params, metrics or {"heldout/P_win": float("nan")}):
                writer.file_writer.add_summary(summary)
            for _, row in curve.iterrows():
                writer.add_scalar(row["key"], float(row["value"]), _episode(row), walltime=float(row["wall_time"]))
            for key, value in metrics.items():
                writer.add_scalar(key, float(value), last)
        written.append({"run": run_id, "name": record["name"], "folder": str(folder), "scalars": len(curve),
                        "eval_set": eval_set, "heldout": len(metrics)})
    return written


# -- MLflow ----------------------------------------------------------------------------------------


def _ms(value) -> int | None:
    return None if value is None or pd.isna(value) else int(pd.Timestamp(value).timestamp() * 1000)


def export_mlflow(store, run_ids: Sequence[str], tracking_uri: str) -> list[dict]:
    """The runs as MLflow runs in the tracking store at ``tracking_uri``; what was written per run."""
    if not tracking_uri or not tracking_uri.startswith(_DATABASE_SCHEMES):
        raise UsageError(f"--tracking-uri {tracking_uri!r}: give a database URI such as sqlite:///mlflow.db "
                         "(MLflow's file store is deprecated)")
    try:
        # lazy: mlflow is an optional extra (peecctl[mlflow])
        from mlflow.entities import Metric, Param, RunTag
        from mlflow.tracking import MlflowClient
    except ImportError:
        raise UsageError("--format mlflow needs MLflow: pip install 'peecctl[mlflow]'") from None
    client = MlflowClient(tracking_uri=tracking_uri)
    written = []
    for run_id in run_ids:
        record = store.run(run_id)
        experiment = client.get_experiment_by_name(record["experiment"])
        if experiment is None:
            location = None
            if tracking_uri.startswith("sqlite:///"):  # artifacts beside the database, not in the working folder
                database = Path(tracking_uri.removeprefix("sqlite:///")).expanduser().absolute()
                location = database.parent.joinpath("mlflow-artifacts").as_uri()
            experiment_id = client.create_experiment(record["experiment"], artifact_location=location)
        else:
            experiment_id = experiment.experiment_id
        found = client.search_runs([experiment_id], filter_string=f"tags.`peecctl.run_id` = '{run_id}'")
        if found:
            written.append({"run": run_id, "name": record["name"], "mlflow_run": found[0].info.run_id,
                            "exported": False})
            continue
        tags = {"peecctl.run_id": run_id, "method": record["method"], "seed": str(record["seed"]),
                "experiment": record["experiment"], "mlflow.runName": record["name"]}
        run = client.create_run(experiment_id, start_time=_ms(record["started_at"] or record["created_at"]),
                                tags=tags, run_name=record["name"])
        mlflow_id = run.info.run_id
        params = [Param(k, str(v)[:6000]) for k, v in flatten(run_config(record)).items()]
        curve = _curve(store, run_id)
        metrics = [Metric(row["key"], float(row["value"]), int(float(row["wall_time"]) * 1000), _episode(row))
                   for _, row in curve.iterrows()]
        eval_set, held_out = held_out_metrics(store, run_id)
        end = _ms(record["ended_at"]) or (metrics[-1].timestamp if metrics else _ms(record["created_at"]))
        last = max((m.step for m in metrics), default=0)
        metrics += [Metric(key, float(value), end, last) for key, value in held_out.items()]
        for start in range(0, len(params), 100):  # MLflow's batch limits: 100 params, 1000 metrics
            client.log_batch(mlflow_id, params=params[start:start + 100])
        for start in range(0, len(metrics), 1000):
            client.log_batch(mlflow_id, metrics=metrics[start:start + 1000])
        if eval_set is not None:
            client.log_batch(mlflow_id, tags=[RunTag("heldout_eval_set", eval_set)])
        validation = curve[curve["key"].str.startswith("validation/")]
        if len(validation):
            frame = pd.DataFrame({"model": record["name"], "metric": validation["key"].str.removeprefix("validation/"),
                                  "episode": validation["episode"], "value": validation["value"]})
            with tempfile.TemporaryDirectory() as folder:
                figure = plot_validation_curves(frame, Path(folder) / "validation_curves.png")
                client.log_artifact(mlflow_id, str(figure))
        client.set_terminated(mlflow_id, status=MLFLOW_STATUS.get(record["status"], "FINISHED"), end_time=end)
        written.append({"run": run_id, "name": record["name"], "mlflow_run": mlflow_id, "exported": True,
                        "params": len(params), "metrics": len(metrics)})
    return written
