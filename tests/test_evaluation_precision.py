"""Precision (agents.*.amp, evaluation.amp): auto is bf16 where the machine runs bf16 LSTMs and fp32
elsewhere; bf16 where it cannot run is refused before anything is stored; fp32 evaluation is its own set."""

import numpy as np
import pytest

from peecctl.core.experiments.evaluation import evaluate
from peecctl.core.foundation.errors import UsageError
from peecctl.core.learning.agents import networks
from peecctl.core.learning.agents.networks import bf16_runs, precision
from peecctl.core.learning.methods import build_players
from peecctl.core.store import Store
from tests.hardware import needs_bf16


def policy_state(config):
    players = build_players(config, learning=False)
    return {"players": {role: p.policy_state_dict() for role, p in players.items()}}


@pytest.fixture
def no_bf16(monkeypatch):
    """A machine whose CPU cannot run bf16 LSTMs (an AVX2-only CPU, like AMD EPYC Milan)."""
    monkeypatch.setattr(networks, "bf16_runs", lambda device_type: False)


def test_auto_is_bf16_exactly_where_the_machine_runs_it(no_bf16):
    assert precision("auto", "cpu") == "off" and precision("off", "cpu") == "off"
    with pytest.raises(UsageError, match=r"^evaluation.amp = bf16: this CPU cannot run bf16 LSTMs.*--set "
                                         r"evaluation.amp=auto\)$"):
        precision("bf16", "cpu", "evaluation.amp")


def test_the_probe_matches_what_an_lstm_under_bf16_autocast_does():
    import torch

    before = torch.random.get_rng_state()
    runs = bf16_runs("cpu")
    assert torch.equal(torch.random.get_rng_state(), before)  # the probe draws from no stream a run uses
    lstm = torch.nn.LSTM(3, 8)
    try:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out, _ = lstm(torch.ones(2, 1, 3))
        worked = out.dtype == torch.bfloat16
    except RuntimeError:
        worked = False
    assert runs == worked


def test_the_probe_answers_the_same_with_and_without_gradients(monkeypatch):
    """Evaluations run under torch.no_grad(); the probe's first answer is cached for the process, so
    it must not depend on the caller's grad mode (it did: on a CPU that runs bf16 LSTMs, `peecctl eval`
    resolved auto to fp32 and a sweep worker, which probes while training, to bf16)."""
    import contextlib

    import torch

    probe = bf16_runs.__wrapped__  # the uncached probe
    with_gradients = probe("cpu")
    with torch.no_grad():
        assert probe("cpu") == with_gradients
    # on any CPU: with autocast a no-op the probe's LSTM runs in fp32, so it must succeed under no_grad too
    monkeypatch.setattr(torch, "autocast", lambda *args, **kwargs: contextlib.nullcontext())
    with torch.no_grad():
        assert probe("cpu") is True


def test_the_default_evaluation_is_the_bare_set_and_fp32_its_own_on_the_same_seeds(tiny_config):
    config = tiny_config()
    state = policy_state(config)
    auto_id, auto = evaluate(config, state, episodes=12)  # the default: auto
    fp32_id, fp32 = evaluate(config, state, episodes=12, overrides=["evaluation.amp=off"])
    assert auto_id == "heldout-n12-s20240601" and fp32_id == auto_id + "+evaluation.amp=off"
    np.testing.assert_array_equal(fp32["seed"], auto["seed"])
    if bf16_runs("cpu"):  # same start states; the policies' outputs differ only by bf16 rounding
        assert np.abs(fp32["steering_cost_pursuer"] - auto["steering_cost_pursuer"]).max() < 0.1
    else:  # auto is fp32 here: the very same numbers
        np.testing.assert_array_equal(fp32["steering_cost_pursuer"], auto["steering_cost_pursuer"])
    again_id, again = evaluate(config, state, episodes=12)
    assert again_id == auto_id and again["length"].tolist() == auto["length"].tolist()


def test_auto_evaluates_in_fp32_where_bf16_cannot_run(tiny_config, no_bf16):
    config = tiny_config()
    state = policy_state(config)
    _, auto = evaluate(config, state, episodes=6)
    _, fp32 = evaluate(config, state, episodes=6, overrides=["evaluation.amp=off"])
    np.testing.assert_array_equal(auto["steering_cost_pursuer"], fp32["steering_cost_pursuer"])
    with pytest.raises(UsageError, match="evaluation.amp = bf16"):
        evaluate(config, state, episodes=6, overrides=["evaluation.amp=bf16"])


@pytest.mark.parametrize("key", ["agents.pursuer.amp", "agents.evader.amp", "evaluation.amp"])
def test_train_refuses_bf16_where_it_cannot_run_and_stores_nothing(cli, tmp_path, no_bf16, key):
    db = tmp_path / "runs.db"
    result = cli("--db", db, "train", "shadow", "--profile", "quick", "--episodes", "4", "--set", f"{key}=bf16",
                 "--set", "training.torch_threads=1")  # pinned: no notice about other peecctl jobs of the host
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().splitlines() == [
        f"Error: {key} = bf16: this CPU cannot run bf16 LSTMs (oneDNN needs AVX-512 on a CPU); set {key} to "
        f"auto or off (--set {key}=auto)"]
    assert not db.exists() or Store(str(db)).runs().empty


def test_an_evaluation_may_not_change_the_learners(tiny_config):
    config = tiny_config()
    with pytest.raises(UsageError, match="evaluation.amp"):
        evaluate(config, policy_state(config), episodes=2, overrides=["agents.pursuer.amp=off"])


@pytest.mark.parametrize("amp", ["off", pytest.param("bf16", marks=needs_bf16)])
def test_validation_plays_in_the_precision_of_evaluation_and_training_episodes_in_fp32(tiny_config, amp):
    """Validation is an evaluation on its own seeds: under ``evaluation.amp`` (what `peecctl eval`
    plays in), while training episodes act in fp32 whatever the updates use."""
    import torch

    from peecctl.core.learning.training import CoTraining, MemorySink

    trainer = CoTraining(tiny_config(f"evaluation.amp={amp}", episodes=4))
    seen = {"validation": set(), "training": set()}
    act = trainer.evader.act

    def spying(obs, deterministic):
        seen["validation" if deterministic else "training"].add(torch.is_autocast_enabled("cpu"))
        return act(obs, deterministic)

    trainer.evader.act = spying
    trainer.run(MemorySink())
    assert seen == {"validation": {amp == "bf16"}, "training": {False}}
