"""Several processes writing one runs.db (or one PostgreSQL database) at the same time lose nothing."""

from __future__ import annotations

import time

from peecctl.core.store import Store

WRITER = """
    import sys, time
    from pathlib import Path
    from peecctl.core.store import Store
    db, run_id, worker, rows, go = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), Path(sys.argv[5])
    store = Store(db)
    print("ready", flush=True)
    while not go.exists():  # start together, so the writes really overlap
        time.sleep(0.005)
    for step in range(rows):  # one transaction per row: the most lock contention
        store.log_metrics(run_id, [{"key": f"worker{worker}", "step": step, "value": float(step)}])
"""


def test_four_processes_writing_1000_metric_rows_each_lose_none(store, db, tmp_path, run_python):
    run_id = store.create_run("concurrency")
    go = tmp_path / "go"
    writers = [run_python(WRITER, db, run_id, w, 1000, go) for w in range(4)]
    for writer in writers:
        assert writer.stdout.readline().strip() == "ready", writer.stderr.read()
    go.touch()
    started = time.time()
    for writer in writers:
        _, stderr = writer.communicate(timeout=120)
        assert writer.returncode == 0, stderr
    elapsed = time.time() - started

    metrics = store.metrics(run_id)
    assert len(metrics) == 4000
    for w in range(4):
        assert metrics[metrics["key"] == f"worker{w}"]["step"].tolist() == list(range(1000))
    # The writers overlapped in time (otherwise this tested nothing about concurrency).
    spans = metrics.groupby("key")["wall_time"].agg(["min", "max"])
    assert spans["min"].max() < spans["max"].min()
    assert elapsed < 60


OPENER = """
    import sys, time
    from pathlib import Path
    from peecctl.core.store import Store
    db, go = sys.argv[1], Path(sys.argv[2])
    print("ready", flush=True)
    while not go.exists():
        time.sleep(0.005)
    store = Store(db)  # all four find no database and create it at the same moment
    print(store.create_run("opener"), flush=True)
"""


def test_processes_that_create_a_new_runs_db_at_once_create_it_once(tmp_path, run_python):
    db, go = tmp_path / "new" / "runs.db", tmp_path / "go"
    openers = [run_python(OPENER, db, go) for _ in range(4)]
    for opener in openers:
        assert opener.stdout.readline().strip() == "ready", opener.stderr.read()
    go.touch()
    ids = []
    for opener in openers:
        out, stderr = opener.communicate(timeout=120)
        assert opener.returncode == 0, stderr
        ids.append(out.strip())
    with Store(db) as store:
        assert store.schema().state == "current"
        assert sorted(store.runs()["id"]) == sorted(ids)
        assert store.experiments()["runs"].tolist() == [4]  # one "default" experiment, not four
