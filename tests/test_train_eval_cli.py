"""`peecctl train` and `peecctl eval` through the CLI, against real SQLite stores in tmp_path."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from peecctl.core.experiments.evaluation import load_players
from peecctl.core.foundation.serialization import unpack
from peecctl.core.store import Store
from peecctl.core.store.checkpoints import load_checkpoint
from tests.conftest import TINY_TRAINING

TINY = [a for s in TINY_TRAINING for a in ("--set", s)]


def train(cli, db, *args):
    return cli("--db", db, "train", "shadow", *TINY, *args)


def test_train_writes_a_finished_run_its_curve_and_a_checkpoint_that_loads(cli, tmp_path):
    db = tmp_path / "runs.db"
    result = train(cli, db, "--episodes", 8, "--name", "tiny")
    assert result.exit_code == 0, result.output
    first = result.stdout.splitlines()[0]
    assert first.startswith("run ") and "(tiny)" in first
    store = Store(str(db))
    run = store.runs().iloc[0]
    assert run["status"] == "FINISHED" and run["method"] == "shadow" and run["name"] == "tiny"
    curve = store.metrics(run["id"], key="validation/P_win")
    assert list(curve["episode"]) == [0, 8]
    state = unpack(load_checkpoint(store, run["id"]))
    assert state["episodes"] == 8
    from peecctl.core.foundation.config import from_dict

    players = load_players(from_dict(store.run(run["id"])["config"]), state)
    assert players["pursuer"].query is not None and players["evader"].opponent_model is not None


def test_train_json_and_errors(cli, tmp_path):
    db = tmp_path / "runs.db"
    result = train(cli, db, "--episodes", 8, "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["status"] == "FINISHED" and summary["episodes"] == 8
    assert summary["P_win"] + summary["P_shot"] + summary["P_timeout"] == pytest.approx(1.0)
    for args, message in [
        (["train", "hyarr"], "unknown method 'hyarr'"),
        (["train", "shadow", "--k", "5"], "--k is the period of method periodic"),
        (["train", "periodic", "--k", "0"], "--k must be at least 1"),
        (["train", "all", "--name", "x"], "train all names its runs by method"),
        (["eval"], "name one RUN or --experiment NAME"),
        (["eval", "--experiment", "nosuch"], "has no FINISHED run"),
        (["train", "shadow", "--episodes", "0"], "--episodes must be at least 1"),
        (["train", "shadow", "--profile", "slow"], "unknown --profile 'slow'"),
        (["train", "shadow", "--resume", summary["run"]], "only a KILLED or FAILED run can be resumed"),
        (["train", "shadow", "--resume", summary["run"], "--episodes", "9"], "--resume continues a run"),
        (["train", "shadow", "--resume", "nosuchrun"], "nosuchrun"),
        (["train", "shadow", "--set", "game.dt=0"], "game.dt"),
    ]:
        result = cli("--db", db, *args)
        assert result.exit_code == 2, (args, result.output)
        assert message in result.stderr, (args, result.stderr)
    if not torch.cuda.is_available():
        result = cli("--db", db, "train", "shadow", "--device", "cuda")
        assert result.exit_code == 2 and "no CUDA GPU" in result.stderr


def test_eval_stores_one_record_per_held_out_episode_and_replaces_on_rerun(cli, tmp_path):
    db = tmp_path / "runs.db"
    assert train(cli, db, "--episodes", 8, "--name", "a").exit_code == 0
    assert train(cli, db, "--episodes", 8, "--name", "b", "--seed", "1").exit_code == 0
    result = cli("--db", db, "eval", "a", "--episodes", 24, "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["episodes"] == 24 and summary["eval_set"] == "heldout-n24-s20240601"
    store = Store(str(db))
    run_a, run_b = store.resolve_run("a"), store.resolve_run("b")
    first = store.episodes(run_a)
    assert len(first) == 24 and first["sigma_pursuer"].map(len).tolist() == first["length"].tolist()
    assert cli("--db", db, "eval", "a", "--episodes", 24).exit_code == 0
    again = store.episodes(run_a)
    assert len(again) == 24  # replaced, not appended
    columns = ["seed", "outcome", "length", "queries", "pursuer_payoff", "query_steps"]
    assert again[columns].equals(first[columns])  # deterministic
    assert cli("--db", db, "eval", "b", "--episodes", 24).exit_code == 0
    assert store.episodes(run_b)["seed"].tolist() == first["seed"].tolist()  # same episodes for every model
    pinned = cli("--db", db, "eval", "a", "--episodes", 24, "--set", "game.shooting_radius=50", "--json")
    assert json.loads(pinned.stdout)["eval_set"] == "heldout-n24-s20240601+game.shooting_radius=50"
    radii = store.episodes(run_a, eval_set="heldout-n24-s20240601+game.shooting_radius=50")["shooting_radius"]
    assert set(radii) == {50.0}


def test_eval_errors(cli, tmp_path):
    db = tmp_path / "runs.db"
    store = Store(str(db))
    bare = store.create_run("shadow", name="bare")
    store.end_run(bare, "FINISHED")
    result = cli("--db", db, "eval", "bare")
    assert result.exit_code == 2 and "has no policy checkpoint" in result.stderr
    assert train(cli, db, "--episodes", 8, "--name", "a").exit_code == 0
    for args, message in [
        (["eval", "a", "--checkpoint", "999"], "--checkpoint 999"),
        (["eval", "a", "--set", "agents.pursuer.lr=1"], "may only change game.*, rewards.*"),
        (["eval", "a", "--episodes", "0"], "--episodes must be at least 1"),
        (["eval", "zzz"], "zzz"),
    ]:
        result = cli("--db", db, *args)
        assert result.exit_code == 2, (args, result.output)
        assert message in result.stderr, (args, result.stderr)


def test_resume_after_sigterm_matches_the_uninterrupted_run(cli, tmp_path):
    # long enough that the signal lands mid-run on a loaded machine (7 validations after the first); a
    # TD3 update every 64 transitions, not 16, for time
    episodes = ["--episodes", "64", *(a for p in ("pursuer", "evader") for a in ("--set", f"agents.{p}.td3.update_every=64"))]
    whole_db = tmp_path / "whole.db"
    assert train(cli, whole_db, *episodes).exit_code == 0
    killed_db = tmp_path / "killed.db"
    env = {**os.environ, "PEECCTL_DB": str(killed_db)}
    child = subprocess.Popen([sys.executable, "-c", "from peecctl.cli import main; main()", "train", "shadow",
                              *TINY, *episodes], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 120
    while time.time() < deadline:
        time.sleep(0.2)
        if killed_db.exists():
            try:
                store = Store(str(killed_db))
                runs = store.runs()
                if len(runs) and len(store.metrics(runs.iloc[0]["id"], key="validation/P_win")):
                    break
            except Exception:
                continue
    child.send_signal(signal.SIGTERM)
    child.wait(timeout=60)
    store = Store(str(killed_db))
    run_id = store.runs().iloc[0]["id"]
    status = store.run(run_id)["status"]
    assert status == "KILLED", (status, child.stderr.read().decode()[-2000:])
    result = cli("--db", killed_db, "train", "--resume", run_id[:6])
    assert result.exit_code == 0, result.output
    assert store.run(run_id)["status"] == "FINISHED"
    whole = Store(str(whole_db))
    whole_id = whole.runs().iloc[0]["id"]
    keys = ["validation/P_win", "validation/pursuer_payoff", "train/pursuer/navigation/critic_loss"]
    got = store.metrics(run_id, key=keys)[["key", "episode", "value"]].reset_index(drop=True)
    want = whole.metrics(whole_id, key=keys)[["key", "episode", "value"]].reset_index(drop=True)
    assert got.equals(want)


def test_report_replays_the_stored_episodes_for_its_trajectory_figure(cli, tmp_path):
    from peecctl.core.experiments.evaluation import replay_positions
    from peecctl.core.foundation.config import from_dict

    db = tmp_path / "runs.db"
    assert train(cli, db, "--episodes", 8, "--name", "a").exit_code == 0
    assert cli("--db", db, "eval", "a", "--episodes", 12, "--set", "game.shooting_radius=60").exit_code == 0
    store = Store(str(db))
    run_id = store.resolve_run("a")
    stored = store.episodes(run_id)
    replayed = replay_positions(from_dict(store.run(run_id)["config"]), unpack(load_checkpoint(store, run_id)), stored)
    assert replayed["length"].tolist() == stored["length"].tolist()
    assert replayed["outcome"].tolist() == stored["outcome"].tolist()
    assert replayed["query_steps"].tolist() == stored["query_steps"].tolist()
    assert all(len(xy) == n + 1 for xy, n in zip(replayed["pursuer_xy"], replayed["length"], strict=True))
    out = tmp_path / "report.md"
    result = cli("--db", db, "report", "--runs", "a", "--out", out)
    assert result.exit_code == 0, result.output
    figure = tmp_path / "report_files" / "trajectories.png"
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "report_files/trajectories.png" in out.read_text()
