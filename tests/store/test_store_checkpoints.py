"""Checkpoints: atomic writes, sha256 recorded and verified, torch.load(weights_only=True)."""

from __future__ import annotations

import signal

import pytest
import torch

from peecctl.core.foundation.errors import CheckpointError, UsageError
from peecctl.core.store import file_sha256, find_checkpoint, load_checkpoint, save_checkpoint


class NotWeights:
    """An arbitrary Python object: torch.save pickles it, weights_only loading must refuse it."""

    def __init__(self) -> None:
        self.payload = "runs code on unpickling in a full torch.load"


class Unsaveable:
    """Fails halfway through torch.save, after part of the file is written."""

    def __reduce__(self):
        raise RuntimeError("this object refuses to be saved")


def _state(value: float) -> dict:
    return {"actor": {"weight": torch.full((4, 3), value), "bias": torch.zeros(4)}, "step": int(value)}


def _assert_state(loaded: dict, value: float) -> None:
    assert loaded["step"] == int(value)
    torch.testing.assert_close(loaded["actor"]["weight"], torch.full((4, 3), value))


def test_a_checkpoint_is_written_hashed_recorded_and_loaded_back(store):
    run_id = store.create_run("shadow")
    first = save_checkpoint(store, run_id, _state(10.0), step=10)
    second = save_checkpoint(store, run_id, _state(20.0), step=20)

    assert first.path == f"{run_id}/step-00000010.pt"
    assert first.file == store.artifacts_dir / run_id / "step-00000010.pt"
    assert first.sha256 == file_sha256(first.file) and first.size == first.file.stat().st_size
    rows = store.artifacts(run_id)
    assert rows[["kind", "path", "sha256", "size", "step"]].to_dict("records") == [
        {"kind": "checkpoint", "path": first.path, "sha256": first.sha256, "size": first.size, "step": 10},
        {"kind": "checkpoint", "path": second.path, "sha256": second.sha256, "size": second.size, "step": 20},
    ]
    _assert_state(load_checkpoint(store, run_id), 20.0)  # the latest by default
    _assert_state(load_checkpoint(store, run_id, step=10), 10.0)
    assert find_checkpoint(store, run_id, step=10) == first
    assert sorted(p.name for p in (store.artifacts_dir / run_id).iterdir()) == [
        "step-00000010.pt", "step-00000020.pt"]


def test_a_changed_checkpoint_is_refused(store):
    run_id = store.create_run("shadow")
    info = save_checkpoint(store, run_id, _state(1.0), step=1)
    data = bytearray(info.file.read_bytes())
    data[len(data) // 2] ^= 0xFF
    info.file.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="does not match runs.db .*refusing to load it"):
        load_checkpoint(store, run_id)


def test_a_missing_checkpoint_file_says_where_the_artifacts_folder_is_expected(store):
    run_id = store.create_run("shadow")
    info = save_checkpoint(store, run_id, _state(1.0), step=1)
    info.file.unlink()
    with pytest.raises(CheckpointError, match="is missing.*--artifacts"):
        load_checkpoint(store, run_id)
    with pytest.raises(CheckpointError, match="has no checkpoint at step 5"):
        load_checkpoint(store, run_id, step=5)


def test_loading_is_weights_only_so_pickled_objects_are_refused(store):
    run_id = store.create_run("shadow")
    save_checkpoint(store, run_id, {"obj": NotWeights()}, step=1)
    with pytest.raises(CheckpointError, match="weights_only=True"):
        load_checkpoint(store, run_id)


CHILD_KILLED_MID_WRITE = """
    import io, os, signal, sys
    import torch
    from peecctl.core.store import Store, save_checkpoint
    store = Store(sys.argv[1])
    run_id = store.create_run("shadow")
    print(run_id, flush=True)
    save_checkpoint(store, run_id, {"w": torch.full((256, 256), 1.0), "step": 1}, name="latest.pt", step=1)

    real_save = torch.save
    def save_then_die(obj, f):
        buffer = io.BytesIO()
        real_save(obj, buffer)
        data = buffer.getvalue()
        f.write(data[: len(data) // 2])  # half of the new checkpoint is on disk ...
        f.flush()
        os.kill(os.getpid(), signal.SIGKILL)  # ... when the process is killed
    torch.save = save_then_die
    save_checkpoint(store, run_id, {"w": torch.full((256, 256), 2.0), "step": 2}, name="latest.pt", step=2)
"""


def test_a_write_killed_halfway_leaves_the_previous_checkpoint_valid(store, db_path, run_python):
    child = run_python(CHILD_KILLED_MID_WRITE, db_path)
    run_id = child.stdout.readline().strip()
    _, stderr = child.communicate(timeout=60)
    assert child.returncode == -signal.SIGKILL, stderr

    folder = store.artifacts_dir / run_id
    leftovers = list(folder.glob(".latest.pt.*.tmp"))
    assert len(leftovers) == 1 and leftovers[0].stat().st_size > 0  # the write was under way
    loaded = load_checkpoint(store, run_id, name="latest.pt")  # verified against the recorded hash
    assert loaded["step"] == 1 and torch.equal(loaded["w"], torch.full((256, 256), 1.0))

    save_checkpoint(store, run_id, {"w": torch.zeros(1), "step": 3}, name="latest.pt", step=3)
    assert not list(folder.glob("*.tmp"))  # the next save of that name clears the leftover
    assert load_checkpoint(store, run_id, name="latest.pt")["step"] == 3


def test_a_write_that_raises_leaves_the_previous_checkpoint_and_no_temp_file(store):
    run_id = store.create_run("shadow")
    info = save_checkpoint(store, run_id, _state(1.0), name="latest.pt")
    with pytest.raises(RuntimeError, match="refuses to be saved"):
        save_checkpoint(store, run_id, {"obj": Unsaveable()}, name="latest.pt")
    assert file_sha256(info.file) == info.sha256
    _assert_state(load_checkpoint(store, run_id, name="latest.pt"), 1.0)
    assert not list(info.file.parent.glob("*.tmp"))


def test_keep_last_deletes_older_checkpoints_rows_and_files(store):
    run_id = store.create_run("shadow")
    infos = [save_checkpoint(store, run_id, _state(float(s)), step=s, keep_last=2) for s in (1, 2, 3, 4)]
    assert store.artifacts(run_id)["step"].tolist() == [3, 4]
    assert [i.file.exists() for i in infos] == [False, False, True, True]


def test_the_run_recorder_saves_and_loads_its_own_checkpoints(store):
    with store.start_run("shadow", heartbeat_interval=0) as run:
        run.save_checkpoint(_state(5.0), step=5)
        _assert_state(run.load_checkpoint(), 5.0)


@pytest.mark.parametrize("name", ["../escape.pt", "a/b.pt", ".hidden.pt", ""])
def test_checkpoint_names_stay_inside_the_run_folder(store, name):
    run_id = store.create_run("shadow")
    with pytest.raises(UsageError, match="plain file name"):
        save_checkpoint(store, run_id, _state(1.0), name=name)
