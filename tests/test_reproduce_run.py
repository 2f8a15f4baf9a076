"""`peecctl reproduce` running a plan at a tiny budget: a killed plan resumes without redoing its
finished jobs, and the analyses (panel, exploit, uncertainty, sensitivity) run on its runs."""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import sqlite3
import threading
import time

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from peecctl.cli import app
from peecctl.commands.reproduce import budget_config
from peecctl.core.experiments.reproduce import plan_reproduction
from peecctl.core.experiments.reproduce_results import Configuration, collect_configurations
from peecctl.core.experiments.reproduce_steps import (
    best_baseline,
    finished_runs,
    run_sensitivity,
    run_uncertainty,
)
from peecctl.core.store import Store
from tests.conftest import TINY_SET

TINY = [*TINY_SET, "--set", "training.episodes=16", "--set", "training.validate_every=4"]
#: one worker runs this module, so its module fixture (a plan with best responses) is built once
pytestmark = pytest.mark.xdist_group("reproduce")
EVAL = 6


def cli(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def _kill_once_a_second_job_saved(db, experiment: str, folder, stopped: threading.Event) -> None:
    """SIGKILL the worker processes once one job is FINISHED and another (unfinished) job has written
    its resume state (a job's state folder is named after the job)."""
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        saved = {path.parent.name for path in folder.glob("*/resume.pt")} if folder.exists() else set()
        if db.exists() and saved:
            try:
                runs = Store(str(db)).runs(experiment=experiment, status="FINISHED")
            except Exception:  # the driver is writing the schema or a result: look again
                runs = pd.DataFrame({"name": []})
            if len(runs) and saved - set(runs["name"]):
                break
        time.sleep(0.02)
    for child in multiprocessing.active_children():
        os.kill(child.pid, signal.SIGKILL)
    stopped.set()


def test_a_plan_killed_mid_job_resumes_without_redoing_finished_jobs(tmp_path):
    db = tmp_path / "runs.db"
    args = ["--db", db, "reproduce", "--seeds", "0", "--only", "ablate-lstm", "--workers", 1, "--eval-episodes", EVAL,
            *TINY]
    folder = tmp_path / "artifacts" / "sweeps" / "reproduce-quick"
    killed = threading.Event()
    killer = threading.Thread(target=_kill_once_a_second_job_saved, args=(db, "reproduce-quick", folder, killed))
    killer.start()
    first = cli(*args)
    killer.join()
    assert killed.is_set() and first.exit_code != 0
    store = Store(str(db))
    before = store.runs(experiment="reproduce-quick")
    finished = before.loc[before["status"] == "FINISHED", "name"].tolist()
    assert len(finished) >= 1 and set(before["status"]) <= {"FINISHED", "FAILED"}  # none left RUNNING
    again = cli(*args)
    assert again.exit_code == 2 and "--resume" in again.output  # nothing redone silently
    # resumed with the panel asked too: the same jobs, then each run's panel
    resumed = cli(*[a if a != "ablate-lstm" else "ablate-lstm,panel" for a in args], "--resume", "--json")
    assert resumed.exit_code == 0, resumed.output
    data = json.loads(resumed.stdout)
    jobs = {s["job"]: s for s in data["jobs"]}
    assert [p["pursuers"][0]["run"] for p in data["panel"]] == [jobs[n]["run"] for n in jobs]
    assert set(jobs) == {"lstm-neither-seed0", "lstm-pursuer-only-seed0", "lstm-evader-only-seed0", "shadow-seed0"}
    assert all(s["status"] == "FINISHED" for s in jobs.values())
    for name in finished:
        assert jobs[name]["skipped"] and jobs[name]["run"] == before.loc[before["name"] == name, "id"].iloc[0]
    resumed_from = [s["resumed_from"] for s in jobs.values() if not s["skipped"] and s["resumed_from"]]
    assert resumed_from and min(resumed_from) >= 4  # the killed job went on from its last validation
    after = store.runs(experiment="reproduce-quick")
    assert (after["status"] == "FINISHED").sum() == 4


def test_a_plan_stopped_by_sigterm_exports_its_finished_runs(tmp_path):
    """SIGTERM once a job has finished: exit 130, the unfinished runs KILLED, and --export's bundle
    holds exactly the FINISHED runs, so `peecctl import` + `--resume` go on elsewhere."""
    import subprocess
    import sys

    db, results = tmp_path / "runs.db", tmp_path / "results"
    results.mkdir()
    child = subprocess.Popen([sys.executable, "-c", "from peecctl.cli import main; main()", "--db", str(db),
                              "reproduce", "--seeds", "0", "--only", "ablate-lstm", "--workers", "1",
                              "--eval-episodes", str(EVAL), *TINY, "--export", str(results)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and child.poll() is None:
        try:
            if len(Store(str(db)).runs(experiment="reproduce-quick", status="FINISHED")):
                break
        except Exception:  # the driver is writing the schema or a result: look again
            pass
        time.sleep(0.1)
    child.send_signal(signal.SIGTERM)
    _, err = child.communicate(timeout=120)
    assert child.returncode == 130, err
    runs = Store(str(db)).runs(experiment="reproduce-quick")
    finished = sorted(runs.loc[runs["status"] == "FINISHED", "id"])
    assert finished and set(runs["status"]) <= {"FINISHED", "KILLED"} and len(finished) < 4
    (bundle,) = results.iterdir()
    assert bundle.name == "reproduce-quick-seed0.bundle.db.gz" and "wrote" in err
    fresh = tmp_path / "fresh.db"
    imported = json.loads(cli("--db", fresh, "import", bundle, "--json").stdout)
    assert sorted(r["id"] for r in imported) == finished


@pytest.fixture(scope="module")
def exploited(tmp_path_factory):
    """A store where `reproduce --only exploit,uncertainty` ran on seed 0: SHADOW's run, its best responses."""
    folder = tmp_path_factory.mktemp("reproduce")
    db = folder / "runs.db"
    result = cli("--db", db, "reproduce", "--seeds", "0", "--only", "exploit", "--workers", 1, "--eval-episodes", EVAL,
                 *TINY, "--export", folder / "results", "--json")
    assert result.exit_code == 0, result.output
    return db, json.loads(result.stdout)


def test_exploit_freezes_each_seeds_shadow_and_measures_both_roles(exploited):
    db, out = exploited
    (job,) = out["jobs"]
    assert job["job"] == "shadow-seed0" and job["status"] == "FINISHED"
    (result,) = out["exploit"].values()
    assert result["target"]["run"] == job["run"]
    roles = {r["frozen"]: r for r in result["roles"]}
    assert set(roles) == {"pursuer", "evader"}
    for role in roles.values():
        best = [row for row in role["rows"] if row["kind"] == "best response"]
        assert len(best) == 1 and best[0]["seeds"] == 3  # fresh, seeds 0-2
        assert 0.0 <= role["bound"]["P_win"] <= 1.0
    assert out["unfinished"] == []
    store = Store(str(db))
    assert (store.runs(experiment=f"exploit-{job['run']}")["status"] == "FINISHED").sum() == 6
    # the held-out Table 1 row of the SHADOW run
    (row,) = out["parts"]["table1"]
    assert row["configuration"] == "shadow" and row["runs"] == {"0": job["run"]}
    assert 0.0 <= row["iqm"]["P_win"] <= 1.0 and out["claims"] == []  # one row: no claim to test
    # asked again, nothing is trained or played again
    again = cli("--db", db, "reproduce", "--seeds", "0", "--only", "exploit", "--workers", 1, "--eval-episodes", EVAL,
                *TINY, "--resume", "--json")
    assert again.exit_code == 0, again.output
    assert json.loads(again.stdout)["jobs"][0]["skipped"] is True
    assert json.loads(again.stdout)["exploit"] == out["exploit"]


def _without_artifacts(db, folder):
    """A copy of the store ``db`` in ``folder`` (its WAL pages included) without the artifacts folder
    beside it, as runs imported from their bundles."""
    moved = folder / "runs.db"
    with sqlite3.connect(db) as source, sqlite3.connect(moved) as copy:
        source.backup(copy)
    return moved


def test_a_shadow_run_without_its_checkpoint_reads_its_stored_best_responses(exploited, tmp_path):
    db, out = exploited
    moved = _without_artifacts(db, tmp_path)
    again = cli("--db", moved, "reproduce", "--seeds", "0", "--only", "exploit", "--workers", 1, "--eval-episodes",
                EVAL, *TINY, "--resume", "--json")
    assert again.exit_code == 0, again.output
    assert json.loads(again.stdout)["exploit"] == out["exploit"]
    assert not (tmp_path / "artifacts").exists() or not any((tmp_path / "artifacts").rglob("*.pt"))


def test_a_run_without_its_checkpoint_or_panel_cells_is_left_out_of_the_panel_with_a_note(exploited, tmp_path):
    from peecctl.core.experiments.reproduce_steps import run_panel

    db, out = exploited
    moved = _without_artifacts(db, tmp_path)
    store = Store(str(moved))
    plan = plan_reproduction("quick", [0], ("panel",), budget_config("quick", TINY[1::2]), eval_episodes=EVAL)
    finished = finished_runs(store, plan)
    # exploit stored the run's panel cells: one of them gone, as from a bundle exported before its panel
    assert store.delete_eval_sets([(finished["shadow-seed0"], f"panel-n{EVAL}-s20240601+pursuer=scripted-k40")]) == EVAL
    results, notes = run_panel(store, plan, finished)
    assert results == [] and len(notes) == 1
    assert notes[0].startswith("shadow") and finished["shadow-seed0"] in notes[0] and "not on this machine" in notes[0]
    with_checkpoints, none = run_panel(Store(str(db)), plan, finished_runs(Store(str(db)), plan))
    assert none == [] and len(with_checkpoints) == 1


def test_uncertainty_and_sensitivity_run_on_shadows_runs(exploited):
    db, out = exploited
    store = Store(str(db))
    plan = plan_reproduction("quick", [0], ("exploit",), budget_config("quick", TINY[1::2]), eval_episodes=EVAL)
    finished = finished_runs(store, plan)
    assert finished == {"shadow-seed0": out["jobs"][0]["run"]}
    results, notes = run_uncertainty(store, plan, finished, None)
    assert notes == [] and list(results) == [finished["shadow-seed0"]]
    assert results[finished["shadow-seed0"]].counts["episodes"] == EVAL
    sensitivity = run_sensitivity(store, plan, finished, None)
    assert sensitivity.models == ("shadow",) and set(sensitivity.sweeps) == {"shooting-radius", "speed-ratio"}
    sweep = sensitivity.sweeps["shooting-radius"]
    assert sorted(sweep.sweep.eval_sets["value"].unique()) == [25.0, 50.0, 75.0, 100.0]
    assert set(sweep.sweep.eval_sets["episodes"]) == {EVAL}
    rows = collect_configurations(store, plan, "table1", finished)
    assert rows["shadow"].per_seed("P_win").tolist() == out["parts"]["table1"][0]["per_seed"]["P_win"]


def test_the_best_baseline_is_the_highest_iqm_p_win_but_never_shadow():
    def rows(values: dict[str, list[float]]) -> dict[str, Configuration]:
        out = {}
        for name, wins in values.items():
            c = Configuration(name)
            for seed, w in enumerate(wins):
                c.runs[seed] = f"{name}{seed}"
                c.means[seed] = {"P_win": w}
            out[name] = c
        return out

    # IQM of 3 values cuts none (int(0.75) = 0): periodic 0.4, pdqn 0.67
    table = rows({"shadow": [0.9, 0.9, 0.9], "periodic-k40": [0.5, 0.6, 0.1], "pdqn": [0.55, 0.56, 0.9]})
    assert best_baseline(table) == "pdqn"
    assert best_baseline({"shadow": table["shadow"]}) is None
    assert best_baseline(rows({"a": [0.5], "b": [0.5]})) == "a"  # a tie: the earlier row
    assert np.isclose(table["pdqn"].aggregate("P_win")[0], np.mean([0.55, 0.56, 0.9]))


def test_the_report_of_the_experiment_is_made_from_the_store_without_training(exploited, tmp_path):
    db, out = exploited
    store = Store(str(db))
    before = len(store.runs())
    report = cli("--db", db, "report", "--experiment", "reproduce-quick", "--out", tmp_path / "results.md", "--json")
    assert report.exit_code == 0, report.output
    assert len(store.runs()) == before  # nothing trained
    data = json.loads(report.stdout)
    assert data["exploit"] == out["exploit"] and data["parts"] == out["parts"]
    text = (tmp_path / "results.md").read_text()
    assert "# The SHADOW paper reproduced: quick budget, seeds 0" in text and "## Exploitability" in text
    assert "## Table 1" in text and "(0.620)" in text  # SHADOW's row beside the paper's P_win
    marl = json.loads((tmp_path / "results_marl_eval.json").read_text())
    run = marl["PEEC"]["table1"]["shadow"]["run_0"]
    assert run["step_1"]["step_count"] == 16 and len(run["absolute_metrics"]["P_win"]) == EVAL
    assert (tmp_path / "results_files" / "table1_intervals.png").exists()
    bad = cli("--db", db, "report", "--experiment", "reproduce-huge", "--out", tmp_path / "x.md")
    assert bad.exit_code == 2 and "not a reproduction" in bad.output


def test_the_exported_bundles_carry_the_results_to_a_new_store(exploited, tmp_path):
    db, out = exploited
    names = sorted(b["file"].rsplit("/", 1)[-1] for b in out["bundles"])
    run_id = out["jobs"][0]["run"]
    assert names == [f"exploit-{run_id}.bundle.db.gz", "reproduce-quick-seed0.bundle.db.gz"]
    assert all(b["checkpoints"] == 0 for b in out["bundles"])
    # the per-step series only where the uncertainty part reads them: SHADOW's plain held-out set
    series = {b["file"].rsplit("/", 1)[-1]: b["series_sets"] for b in out["bundles"]}
    assert series == {f"exploit-{run_id}.bundle.db.gz": [],
                      "reproduce-quick-seed0.bundle.db.gz": [[run_id, f"heldout-n{EVAL}-s20240601"]]}
    # the query lists on every set but the cross-play and panel ones (the pool's, the panel's)
    queries = [name for b in out["bundles"] for _, name in b["query_sets"]]
    assert queries and all(name.startswith("heldout-") for name in queries)
    fresh = tmp_path / "fresh.db"
    for bundle in out["bundles"]:
        assert cli("--db", fresh, "import", bundle["file"]).exit_code == 0
    report = cli("--db", fresh, "report", "--experiment", "reproduce-quick", "--out", tmp_path / "r.md", "--json")
    assert report.exit_code == 0, report.output
    data = json.loads(report.stdout)
    assert data["exploit"] == out["exploit"] and data["parts"]["table1"][0]["runs"] == {"0": run_id}
    # the uncertainty analysis reads the same series in the new store
    plan = plan_reproduction("quick", [0], ("uncertainty",), budget_config("quick", TINY[1::2]), eval_episodes=EVAL)
    ours, theirs = (run_uncertainty(Store(str(d)), plan, finished_runs(Store(str(d)), plan), None)[0][run_id]
                    for d in (fresh, db))
    assert ours.counts == theirs.counts and ours.correlation == theirs.correlation


def test_table1_against_a_common_pool_per_seed(exploited, tmp_path):
    import shutil

    from peecctl.core.experiments.executors import make_executor, run_sweep
    from peecctl.core.experiments.reproduce_steps import run_pool
    from peecctl.core.experiments.runs import stored_runs
    from peecctl.core.experiments.sensitivity import held_out_records

    db, _ = exploited
    shutil.copytree(db.parent, tmp_path / "store")
    store = Store(str(tmp_path / "store" / "runs.db"))
    plan = plan_reproduction("quick", [0], ("table1", "pool"), budget_config("quick", TINY[1::2]), eval_episodes=EVAL)
    job = next(j for j in plan.sweep() if j.name == "no-comm-seed0")
    with make_executor("local", workers=1) as pool:
        (summary,) = run_sweep(store, plan.experiment, [job], pool, progress=False)
    assert summary["status"] == "FINISHED"
    finished = finished_runs(store, plan)
    assert set(finished) == {"shadow-seed0", "no-comm-seed0"}
    (seed,), notes = run_pool(store, plan, finished)
    assert notes == []
    assert seed.seed == 0 and seed.evaders == ["shadow", "no-comm", "flee", "random-steering"]
    for name in ("shadow", "no-comm"):
        (info,) = stored_runs(store, [finished[f"{name}-seed0"]], "latest")
        _, records, evaluated = held_out_records(store, info, episodes=EVAL)
        assert not evaluated and seed.own[name] == pytest.approx((records["outcome"] == "capture").mean())
        assert 0.0 <= seed.pool[name] <= 1.0
    again, _ = run_pool(store, plan, finished)  # every cell stored: the same numbers, nothing played
    assert again[0].pool == seed.pool
    # imported without checkpoints, one cross-play set gone (a bundle exported before its pool): a note
    (tmp_path / "moved").mkdir()
    moved = Store(str(_without_artifacts(tmp_path / "store" / "runs.db", tmp_path / "moved")))
    sets = moved.eval_sets(finished["shadow-seed0"])
    crossplay = next(s for s in sets["eval_set"]  # against no-comm's evader (exploit's best responses have sets too)
                     if s.startswith("crossplay-") and s.endswith(f"evader={finished['no-comm-seed0']}"))
    assert moved.delete_eval_sets([(finished["shadow-seed0"], crossplay)]) == EVAL
    left_out, notes = run_pool(moved, plan, finished)
    assert left_out == [] and len(notes) == 1
    assert notes[0].startswith("seed 0: left out of the pool") and finished["no-comm-seed0"] in notes[0]


def test_the_results_tables_are_in_the_results_json(exploited, tmp_path):
    """`peecctl report --experiment reproduce-quick` prints Table 1's IQMs; its --json carries each row."""
    from peecctl.core.analysis.metrics import format_value

    db, out = exploited
    shown = []
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("peecctl.commands.reproduce.render",
                      lambda rows, **options: shown.append((options.get("title"), rows)))
        report = cli("--db", db, "report", "--experiment", "reproduce-quick", "--out", tmp_path / "r.md")
    assert report.exit_code == 0, report.output
    ((title, rows),) = shown  # one Table 1 row and no claim: one table
    assert title.startswith("Table 1")
    (entry,) = out["parts"]["table1"]
    (row,) = rows
    assert row["model"] == entry["configuration"] and row["seeds"] == len(entry["seeds"])
    for metric in ("P_win", "P_shot"):
        low_high = entry["ci95"][metric]
        assert row[metric] == ("—" if low_high is None else
                               f"{format_value(entry['iqm'][metric])} [{format_value(low_high[0])}, "
                               f"{format_value(low_high[1])}]")


def test_the_dry_run_prices_only_the_analyses_the_store_does_not_hold(exploited, tmp_path):
    from peecctl.core.experiments.rates import estimate_plan

    db, _ = exploited
    plan = plan_reproduction("quick", [0], ("panel", "exploit"), budget_config("quick", TINY[1::2]), eval_episodes=EVAL)
    others = len(plan.jobs) - 1  # the panel asks for Table 1's runs; the store has SHADOW's only
    response = budget_config("quick")({"name": "shadow"})
    _, fresh, _ = estimate_plan(plan, None, "avx512-bf16", response)
    assert {a["part"]: (a["held_out_episodes"], a["best_responses"]) for a in fresh} == {
        "panel": ((others + 1) * 9 * EVAL, 0), "exploit": (14 * EVAL, 6)}  # nothing stored: everything priced
    _, analyses, _ = estimate_plan(plan, Store(str(db)), "avx512-bf16", response)
    assert [(a["held_out_episodes"], a["best_responses"]) for a in analyses] == [(others * 9 * EVAL, 0), (0, 0)]
    assert analyses[1]["seconds"] == 0.0 and analyses[0]["seconds"] > 0.0
    assert f"{9 * EVAL} of {(others + 1) * 9 * EVAL} episodes stored" in analyses[0]["source"]
    assert f"{14 * EVAL} of {14 * EVAL} episodes stored, 6 of 6 best responses" in analyses[1]["source"]
    moved = _without_artifacts(db, tmp_path)
    store = Store(str(moved))
    run = finished_runs(store, plan)["shadow-seed0"]
    assert store.delete_eval_sets([(run, f"panel-n{EVAL}-s20240601+pursuer=scripted-k40")]) == EVAL
    _, analyses, _ = estimate_plan(plan, store, "avx512-bf16", response)
    assert [(a["held_out_episodes"], a["best_responses"]) for a in analyses] == [
        (others * 9 * EVAL + EVAL, 0), (EVAL, 0)]
