"""Shared fixtures."""

import os

import pytest
from filelock import FileLock

os.environ.setdefault("MPLBACKEND", "Agg")


def pytest_collection_modifyitems(items):
    """The suite runs on one pytest-xdist worker per core (pyproject's addopts); the tests on the
    one scratch PostgreSQL database (tests/store/conftest.py) run on one worker, one at a time."""
    for item in items:
        callspec = getattr(item, "callspec", None)
        if item.nodeid.startswith("tests/store/test_store_postgres.py") or (
                callspec is not None and callspec.params.get("backend") == "postgresql"):
            item.add_marker(pytest.mark.xdist_group("postgresql"))


@pytest.fixture(scope="session")
def legacy_store(tmp_path_factory):
    """The folder of the store an older peecctl wrote (tests/legacy.py), made once per test run: the
    pytest-xdist workers share it through the run's common temporary folder, one making it under a lock."""
    from tests.legacy import legacy_store as make

    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the folder every worker's own sits in
    with FileLock(str(root / "legacy-store.lock")):
        try:
            return make(root / "legacy-store")
        except LookupError as error:
            pytest.skip(f"the legacy store needs the repository's history: {error}")


@pytest.fixture
def cli():
    """Invoke the peecctl CLI in-process; returns click's Result."""
    from typer.testing import CliRunner

    from peecctl.cli import app

    runner = CliRunner()

    def invoke(*args, **kwargs):
        return runner.invoke(app, [str(a) for a in args], **kwargs)

    return invoke


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tests run torch on one thread: deterministic, and no spinning against a busy machine."""
    try:
        import torch
    except ImportError:  # pragma: no cover
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


#: A tiny but complete training config: real updates of every learner within seconds.
TINY_TRAINING = [
    "training.parallel_episodes=8", "training.validate_every=8", "training.validation_episodes=4",
    "training.torch_threads=1", "game.horizon=150",
    *[f"agents.{p}.{k}" for p in ("pursuer", "evader") for k in (
        "hidden_dim=16", "td3.warmup_steps=300", "td3.update_every=16", "td3.sequence_length=8", "td3.burn_in=4",
        "opponent_model.sequence_length=32")],
    "agents.pursuer.ppo.rollout_steps=32",
    # co-trained in every lane, so every learner sees all 8 lanes within a tiny budget; the default's
    # lanes against reference players are tested in test_recipe.py
    "training.opponents.reference_fraction=0",
    # no validation against reference players (2 x 2 x 25 episodes a validation), no weight averaging and the
    # single best validation: each has its own tests (test_league.py, test_recipe.py)
    "training.validation_reference_episodes=0", "training.policy_average=1", "training.best_window=1",
]


#: TINY_TRAINING as command-line options.
TINY_SET = [a for s in TINY_TRAINING for a in ("--set", s)]


def invoke_cli(*args):
    """The peecctl CLI in-process, outside a test (module fixtures); returns click's Result."""
    from typer.testing import CliRunner

    from peecctl.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture
def tiny_config():
    from peecctl.core.foundation.config import load_config

    def make(*extra: str, episodes: int = 16):
        return load_config(None, [*TINY_TRAINING, f"training.episodes={episodes}", *extra])

    return make
