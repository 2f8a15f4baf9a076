"""Write tests/data/legacy-store/ beside this file: a small store made by an older commit.

The tests make it on demand (``tests/legacy.py``: this file copied into that commit's tree, run
with that tree's code), so no database or checkpoint is committed. By hand, from the root of a
checkout of the commit (``LEGACY_COMMIT`` names it in ``made_by`` where the tree is no git checkout):

    python tests/data/make_legacy_store.py

It trains, as a user would through the CLI, two tiny SHADOW runs with one config: ``whole`` to
the end, ``killed`` interrupted by SIGINT right after its first checkpoint (KILLED, resumable),
then evaluates ``whole`` (whose resume.pt is dropped: it is FINISHED) on 8 held-out episodes and runs its panel, and records what
``runs list``, ``runs show``, ``eval`` and the uninterrupted run's curve said, so that a later
commit can check it reads, evaluates and resumes the same store to the same numbers. Later commits
run it on the old commit's code only (their API may differ).
"""

import json
import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

OUT = Path(__file__).resolve().parent / "legacy-store"
DB = OUT / "runs.db"

TINY = [
    "training.parallel_episodes=4", "training.validate_every=4", "training.validation_episodes=2",
    "training.torch_threads=1", "game.horizon=60", "training.opponents.reference_fraction=0",
    *[f"agents.{p}.{k}" for p in ("pursuer", "evader") for k in (
        "hidden_dim=8", "replay_size=256", "td3.warmup_steps=64", "td3.update_every=16", "td3.sequence_length=8", "td3.burn_in=4",
        "opponent_model.sequence_length=16")],
    "agents.pursuer.ppo.rollout_steps=16",
]
ARGS = [a for s in TINY for a in ("--set", s)] + ["--episodes", "8", "--seed", "3"]

# `peecctl train` interrupted (SIGINT, as Ctrl-C) right after its first checkpoint
CHILD = """
import os, signal
from peecctl.core.training import CoTraining
save, done = CoTraining.save, []
def save_then_interrupt(self, sink):
    save(self, sink)
    if not done:
        done.append(1)
        os.kill(os.getpid(), signal.SIGINT)
CoTraining.save = save_then_interrupt
from peecctl.cli import main
main()
"""


def peecctl(*args: str, child: str | None = None) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", child or "from peecctl.cli import main; main()", "--db", str(DB), *args]
    return subprocess.run(cmd, capture_output=True, text=True)


def json_of(*args: str):
    result = peecctl(*args, "--json")
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed:\n{result.stderr}")
    return json.loads(result.stdout)


def raw_json(*args: str):
    result = peecctl(*args)
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(args)} failed:\n{result.stderr}")
    return json.loads(result.stdout)


def main() -> None:
    OUT.mkdir(exist_ok=True)
    for old in OUT.glob("runs.db*"):
        old.unlink()
    shutil.rmtree(OUT / "artifacts", ignore_errors=True)
    commit = os.environ.get("LEGACY_COMMIT") or subprocess.run(
        ["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    whole = json_of("train", "shadow", *ARGS, "--name", "whole")
    killed = peecctl("train", "shadow", *ARGS, "--name", "killed", child=CHILD)
    assert killed.returncode == 130, killed.stderr
    evaluation = json_of("eval", "whole", "--episodes", "8")
    panel = json_of("panel", "whole", "--episodes", "8", "--ks", "40")
    # the finished run's whole training state is never read again: dropped (through the store) to keep
    # the committed files small; the KILLED run keeps its resume.pt
    from peecctl.core.store import Store

    with Store(DB) as store:
        store.remove_artifact(whole["run"], f"{whole['run']}/resume.pt")
    expected = {
        "made_by": commit,
        "train_args": ARGS,
        "whole": whole,
        "runs_list": json_of("runs", "list"),
        "show_whole": json_of("runs", "show", "whole"),
        "show_killed": json_of("runs", "show", "killed"),
        "curve_whole": raw_json("runs", "curve", "whole", "--format", "json"),
        "eval_whole": evaluation,
        "panel_whole": panel,
    }
    with sqlite3.connect(DB) as connection:  # fold the WAL in, drop free pages: a small file to commit
        connection.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    connection.close()
    with sqlite3.connect(DB, isolation_level=None) as connection:
        connection.execute("VACUUM")
    connection.close()
    (OUT / "expected.json").write_text(json.dumps(expected, indent=1, sort_keys=True) + "\n")
    print(f"wrote {DB} ({DB.stat().st_size} bytes) and expected.json")


if __name__ == "__main__":
    main()
