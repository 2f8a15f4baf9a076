"""`peecctl train METHOD` for every method through the CLI: a FINISHED run that records its
method and hyperparameters, evaluates, and reports under its label."""

import json

import pytest

from peecctl.core.foundation.config import METHOD_NAMES, from_dict
from peecctl.core.learning.methods import LEARNED_BASELINES, method_label
from peecctl.core.store import Store
from tests.conftest import TINY_TRAINING

TINY = [a for s in TINY_TRAINING for a in ("--set", s)]


def available(method: str) -> bool:
    """A learned baseline whose module is not written yet is skipped, not failed."""
    if method not in LEARNED_BASELINES:
        return True
    import importlib.util

    return importlib.util.find_spec(LEARNED_BASELINES[method].split(":")[0]) is not None


@pytest.mark.parametrize("method", METHOD_NAMES)
def test_train_method_writes_a_finished_run_that_evaluates(cli, tmp_path, method):
    if not available(method):
        pytest.skip(f"{method} is not built")
    db = tmp_path / "runs.db"
    extra = ["--k", "5"] if method == "periodic" else []
    result = cli("--db", db, "train", method, *TINY, "--episodes", 8, *extra, "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["status"] == "FINISHED" and summary["episodes"] == 8
    store = Store(str(db))
    run = store.run(summary["run"])
    config = from_dict(run["config"])
    assert run["method"] == method and config.method.name == method
    assert summary["method"] == method_label(config)
    if method == "periodic":
        assert config.method.k == 5 and summary["method"] == "periodic k=5"
    keys = set(store.metrics(summary["run"])["key"])
    assert "validation/P_win" in keys and any(k.startswith("train/pursuer/") and k.endswith("loss") for k in keys)
    evaluated = cli("--db", db, "eval", summary["run"], "--episodes", 6, "--json")
    assert evaluated.exit_code == 0, evaluated.output
    episodes = store.episodes(summary["run"])
    assert len(episodes) == 6
    if method == "no-comm":
        assert episodes["queries"].sum() == 0
    if method == "periodic":
        assert all(all(t % 5 == 0 and t > 0 for t in steps) for steps in episodes["query_steps"])


def test_eval_experiment_and_report_label_every_periodic_run_by_k(cli, tmp_path):
    db = tmp_path / "runs.db"
    for k in (5, 10):
        result = cli("--db", db, "train", "periodic", "--k", k, *TINY, "--episodes", 4, "--experiment", "table")
        assert result.exit_code == 0, result.output
    result = cli("--db", db, "eval", "--experiment", "table", "--episodes", 4, "--json")
    assert result.exit_code == 0, result.output
    assert [s["method"] for s in json.loads(result.stdout)] == ["periodic k=5", "periodic k=10"]
    out = tmp_path / "report.md"
    result = cli("--db", db, "report", "--experiment", "table", "--out", out)
    assert result.exit_code == 0, result.output
    text = out.read_text()
    assert "periodic k=5" in text and "periodic k=10" in text


@pytest.mark.parametrize("method", [m for m in METHOD_NAMES if m in LEARNED_BASELINES or m == "shadow"])
def test_every_learned_pursuer_acts_in_bf16_and_fp32_evaluation(tiny_config, method):
    """Evaluation acts under bf16 autocast by default: every player's outputs must leave as fp32 arrays."""
    from peecctl.core.experiments.evaluation import evaluate
    from peecctl.core.learning.methods import build_players

    config = tiny_config(f"method.name={method}")
    players = build_players(config, learning=False)
    state = {"players": {role: p.policy_state_dict() for role, p in players.items()}}
    for overrides in ([], ["evaluation.amp=off"]):
        _, records = evaluate(config, state, episodes=4, overrides=overrides)
        assert len(records) == 4 and records["length"].min() >= 1


@pytest.mark.parametrize("method", [m for m in METHOD_NAMES if m in LEARNED_BASELINES or m == "shadow"])
def test_a_player_that_only_acts_builds_no_optimiser_and_acts_as_the_learner(tiny_config, method):
    """learning=False (evaluation, frozen and past players): no optimiser (the first one a process
    builds costs seconds), the same acting networks and actions as the learner of the same seed."""
    import numpy as np
    import torch

    from peecctl.core.learning.methods import build_players

    config = tiny_config(f"method.name={method}")
    acting, learning = build_players(config, learning=False), build_players(config, learning=True)
    for role in ("pursuer", "evader"):
        obs = np.random.default_rng(0).uniform(0, 1, (3, acting[role].obs_dim)).astype(np.float32)
        optimisers = [(name, key) for name, module in acting[role].modules.items() for key, value in vars(module).items()
                      if isinstance(value, torch.optim.Optimizer)]
        assert optimisers == [], optimisers
        assert any(isinstance(v, torch.optim.Optimizer) for m in learning[role].modules.values() for v in vars(m).values())
        a, b = acting[role].policy_state_dict(), learning[role].policy_state_dict()
        assert all(torch.equal(a[m][n][k], b[m][n][k]) for m in a for n in a[m] for k in a[m][n])
        for player in (acting[role], learning[role]):
            player.begin(3)
        got, want = acting[role].act(obs, deterministic=True), learning[role].act(obs, deterministic=True)
        assert all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(np.atleast_1d(got), np.atleast_1d(want), strict=True))
