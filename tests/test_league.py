"""The league (issue 34): past opponents drawn by prioritised fictitious self-play, validation against
reference players, and ``--checkpoint best`` over a window of validations."""

import numpy as np
import pandas as pd
import pytest
import torch

from peecctl.commands.train import profile_file
from peecctl.core.foundation.config import PEECConfig, load_config
from peecctl.core.foundation.errors import ConfigError
from peecctl.core.learning.training import CoTraining, MemorySink
from peecctl.core.simulation.game import CAPTURE, SHOT, TIMEOUT

LEAGUE = ["training.opponents.reference_fraction=0.25", "training.opponents.past_fraction=0.5",
          "training.opponents.past_pool=3", "training.opponents.past_weighting=pfsp",
          "training.validation_reference_episodes=2", "training.best_window=2"]


def test_the_new_fields_default_to_the_measured_recipe_and_check_their_range():
    t = PEECConfig().training
    assert t.opponents.past_weighting == "uniform" and t.validation_reference_episodes == 25 and t.best_window == 4
    for profile in ("quick", "paper"):  # the profiles keep the recipe they were measured with
        p = load_config(profile_file(profile)).training
        assert (p.validation_reference_episodes, p.best_window, p.policy_average) == (0, 1, 1)
    assert t.validation_reference_pursuer == ("scripted-k0", "scripted-k40")
    assert t.validation_reference_evader == ("flee", "random-steering")
    for value, says in (("training.opponents.past_weighting=hardest", "past_weighting"),
                        ("training.validation_reference_episodes=-1", "validation_reference_episodes"),
                        ("training.best_window=0", "best_window"),
                        ("training.validation_reference_pursuer=flee", "scripted-kK"),
                        ("training.validation_reference_evader=scripted-k0", "flee, random-steering")):
        with pytest.raises(ConfigError, match=says):
            load_config(None, [value])


# -- prioritised fictitious self-play -------------------------------------------------------------

def test_pfsp_weights_the_checkpoints_the_learner_beats_least_most():
    from peecctl.core.learning.opponents import past_weights

    # win rates (wins + 1) / (games + 2): 0.5 (never met), 0.9, 0.1 -> (1 - x)^2 = 0.25, 0.01, 0.81
    weights = past_weights([(0, 0), (8, 8), (0, 8)], "pfsp")
    np.testing.assert_allclose(weights, np.array([0.25, 0.01, 0.81]) / 1.07)
    np.testing.assert_allclose(past_weights([(0, 0), (8, 8), (0, 8)], "uniform"), [1 / 3] * 3)


def test_the_draws_follow_the_weights_over_a_long_run():
    from peecctl.core.learning.opponents import draw_past, past_weights

    results = [(0, 0), (8, 8), (0, 8), (3, 6)]
    rng = np.random.default_rng(7)
    draws = np.bincount([draw_past(rng, results, "pfsp") for _ in range(20_000)], minlength=4) / 20_000
    np.testing.assert_allclose(draws, past_weights(results, "pfsp"), atol=0.012)
    uniform = np.bincount([draw_past(rng, results, "uniform") for _ in range(20_000)], minlength=4) / 20_000
    np.testing.assert_allclose(uniform, 0.25, atol=0.012)


def test_an_ended_episode_counts_for_the_past_checkpoint_its_lane_met():
    from peecctl.core.learning.opponents import (
        CO_TRAINED,
        VS_PAST_EVADER,
        VS_PAST_PURSUER,
        VS_REFERENCE_EVADER,
        Opponents,
        learner_wins,
    )

    outcomes = np.array([CAPTURE, SHOT, TIMEOUT])
    assert learner_wins("evader", outcomes).tolist() == [True, False, False]   # the learned pursuer captures
    assert learner_wins("pursuer", outcomes).tolist() == [False, True, True]   # the learned evader is not caught

    class Still:
        features = ()

    opponents = Opponents(load_config(None, ["training.opponents.past_fraction=0.5"]),
                          {"pursuer": Still(), "evader": Still()}, lanes=6, seed=0)
    opponents.modes = np.array([VS_PAST_EVADER, VS_PAST_EVADER, VS_PAST_PURSUER, VS_PAST_PURSUER, CO_TRAINED,
                                VS_REFERENCE_EVADER])
    opponents.active = {"pursuer": 500, "evader": 250}
    outcome = np.array([CAPTURE, TIMEOUT, CAPTURE, SHOT, CAPTURE, CAPTURE])
    opponents.record_outcomes(np.arange(6), outcome)
    opponents.record_outcomes(np.array([0]), outcome)
    assert opponents.results == {"evader": {250: [2, 3]}, "pursuer": {500: [1, 2]}}


def test_a_league_run_meets_past_checkpoints_by_pfsp_and_tallies_every_past_episode(tiny_config):
    from peecctl.core.foundation.serialization import unpack
    from peecctl.core.learning.opponents import VS_PAST_EVADER, VS_PAST_PURSUER

    config = tiny_config(*LEAGUE[:3], "training.opponents.past_pool=100", "training.opponents.past_weighting=pfsp",
                         episodes=48)
    trainer = CoTraining(config)
    sink = MemorySink()
    trainer.run(sink)
    o = trainer.opponents
    pool = {role: [ep for ep, _ in o.pool[role]] for role in o.pool}
    recorded = sorted(int(name.split("-")[1]) for name in sink.checkpoints if name.startswith("step-"))
    assert pool["pursuer"] == pool["evader"] == recorded  # the pool is the run's checkpoints
    for past_role, mode in (("evader", VS_PAST_EVADER), ("pursuer", VS_PAST_PURSUER)):
        games = sum(t[1] for t in o.results[past_role].values())
        running = int((o.modes == mode).sum())
        assert o.episodes[mode] - running <= games <= o.episodes[mode] and games > 0
        assert set(o.results[past_role]) <= set(recorded)
    rows = {r["key"]: r["value"] for r in sink.rows if r["episode"] == trainer.episodes_done}
    assert 0 <= rows["opponents/vs_past_evader_win_rate"] <= 1
    step = int(rows["opponents/past_evader_checkpoint"])
    stored = unpack(sink.checkpoints[f"step-{step}"])["players"]["evader"]
    live = o.past["evader"].policy_state_dict()
    for module, nets in live.items():
        for net, weights in nets.items():
            for key, value in weights.items():
                assert torch.equal(value, stored[module][net][key])


# -- validation against reference players ---------------------------------------------------------

def test_validation_against_reference_players_records_each_pair_and_changes_no_learning(tiny_config):
    plain, sink_plain = CoTraining(tiny_config(episodes=24)), MemorySink()
    plain.run(sink_plain)
    config = tiny_config("training.validation_reference_episodes=3",
                         "training.validation_reference_pursuer=scripted-k0,scripted-k10", episodes=24)
    checked, sink = CoTraining(config), MemorySink()
    checked.run(sink)
    for a, b in zip(plain.pursuer.navigation.actor.parameters(), checked.pursuer.navigation.actor.parameters(),
                    strict=True):
        assert torch.equal(a, b)  # the reference episodes play on separate memory and draw no learning randomness
    same = [(r["key"], r["episode"], r["value"]) for r in sink_plain.rows if not r["key"].startswith(("time/", "speed/"))]
    assert same == [(r["key"], r["episode"], r["value"]) for r in sink.rows
                    if not r["key"].startswith(("time/", "speed/", "reference/"))]
    last = {r["key"]: r["value"] for r in sink.rows if r["episode"] == checked.episodes_done}
    pursuer = [last[f"reference/pursuer_vs_{n}_P_win"] for n in ("flee", "random-steering")]
    evader = [last[f"reference/evader_vs_{n}_P_win"] for n in ("scripted-k0", "scripted-k10")]
    assert all(v in (0, 1 / 3, 2 / 3, 1) for v in pursuer + evader)  # 3 episodes each
    assert last["reference/pursuer_P_win"] == pytest.approx(np.mean(pursuer))
    assert last["reference/evader_P_win"] == pytest.approx(np.mean(evader))
    assert last["reference/score"] == pytest.approx((np.mean(pursuer) + 1 - np.mean(evader)) / 2)
    assert sum(r["key"] == "reference/score" for r in sink.rows) == checked.validations + 1  # episode 0 too


def test_reference_validation_plays_the_learners_as_a_fresh_evaluation_would(tiny_config, monkeypatch):
    """Its numbers are those of the learner's current policy against the scripted player on the validation
    seeds, played afresh: the training run's memory and exploration do not leak in."""
    from peecctl.core.foundation.seeding import VALIDATION, episode_seeds
    from peecctl.core.learning.opponents import LaneMix
    from peecctl.core.simulation.reference import reference_player
    from peecctl.core.simulation.rollout import play_episodes

    # a capture radius of 300 m, so that some episodes end in a capture and the P_win are not all 0; 16
    # episodes per pair: 64 lanes, so the batch sheds finished episodes (LaneMix.keep_lanes) as it plays
    config = tiny_config("training.validation_reference_episodes=16", "game.capture_radius=300", episodes=16)
    trainer = CoTraining(config)
    for _ in range(40):
        trainer.step()
    shrunk = []
    keep_lanes = LaneMix.keep_lanes
    monkeypatch.setattr(LaneMix, "keep_lanes", lambda self, lanes: (shrunk.append(len(lanes)), keep_lanes(self, lanes)))
    rows = {r["key"]: r["value"] for r in trainer._validate_rows(count=False) if r["key"].startswith("reference/")}
    assert shrunk and shrunk[0] < 4 + 64  # the co-trained pair's 4 validation lanes, then the reference blocks
    seeds = episode_seeds(config.training.seed, 16, VALIDATION)
    # random steering hashes its observation, whose layout is the learned evader's in the batch: not compared
    for role, name in (("pursuer", "flee"), ("evader", "scripted-k0"), ("evader", "scripted-k40")):
        learner, reference = trainer.players[role], reference_player(name, config.game)
        pair = {role: learner, "evader" if role == "pursuer" else "pursuer": reference}
        with learner.separate_memory():
            records = play_episodes(config, seeds, pair["pursuer"], pair["evader"], deterministic=True)
        assert rows[f"reference/{role}_vs_{name}_P_win"] == float((records["outcome"] == "capture").mean())
    pairs = [v for k, v in rows.items() if "_vs_" in k]
    assert len(pairs) == 4 and 0 < np.mean(pairs) < 1 and all(v * 16 == round(v * 16) for v in pairs)


# -- --checkpoint best over a window -------------------------------------------------------------

def _curve(key, points):
    return pd.DataFrame({"key": key, "episode": [e for e, _ in points], "value": [v for _, v in points]})


def test_best_is_the_end_of_the_best_window_of_validations():
    from peecctl.core.experiments.evaluation import best_episode, choose_checkpoint

    points = [(0, 0.9), (250, 0.2), (500, 0.95), (750, 0.1), (1000, 0.6), (1250, 0.7), (1500, 0.3)]
    steps = [250, 500, 750, 1000, 1250, 1500]  # the episode-0 validation has no checkpoint
    curve = _curve("validation/P_win", points)
    assert best_episode(curve, steps, 1) == 500          # the single highest
    assert best_episode(curve, steps, 3) == 1000         # means .42 .55 .47 .53 -> 500..1000
    assert best_episode(curve, steps, 2) == 1250         # .575 .525 .35 .65 .5 -> 1000..1250
    assert best_episode(curve, steps, 10) == 1500        # fewer validations than the window: the last
    tied = _curve("validation/P_win", [(250, 0.5), (500, 0.5)])
    assert best_episode(tied, [250, 500], 1) == 500      # ties: the later
    # the reference score wins over the co-trained validation where the run has it
    both = pd.concat([curve, _curve("reference/score", [(250, 0.3), (500, 0.4), (750, 0.8), (1000, 0.1),
                                                        (1250, 0.2), (1500, 0.3)])])
    assert best_episode(both, steps, 1) == 750
    checkpoints = pd.DataFrame({"step": steps})
    assert choose_checkpoint(checkpoints, both, "best", window=2) == 750   # .35 .6 .45 .15 .25
    assert choose_checkpoint(checkpoints, both, "latest", window=2) == 1500
    assert choose_checkpoint(checkpoints, _curve("validation/P_win", []), "best") == 1500  # no score: latest


# -- weight averaging over checkpoints ------------------------------------------------------------

def test_average_states_is_the_elementwise_mean_and_keeps_the_last_counter():
    from peecctl.core.learning.averaging import average_states, clone_state

    states = [{"net": {"w": torch.tensor([1.0, 2.0]), "n": torch.tensor(3)}},
              {"net": {"w": torch.tensor([3.0, 6.0]), "n": torch.tensor(5)}}]
    mean = average_states(states)
    assert torch.equal(mean["net"]["w"], torch.tensor([2.0, 4.0])) and int(mean["net"]["n"]) == 5
    copy = clone_state(states[0])
    states[0]["net"]["w"] += 1
    assert torch.equal(copy["net"]["w"], torch.tensor([1.0, 2.0]))


def test_a_checkpoint_with_weight_averaging_is_the_mean_of_the_last_validations_weights(tiny_config):
    from peecctl.core.foundation.serialization import unpack
    from peecctl.core.learning.averaging import average_states

    assert PEECConfig().training.policy_average == 5
    with pytest.raises(ConfigError, match="policy_average"):
        load_config(None, ["training.policy_average=0"])
    config = tiny_config("training.policy_average=3", episodes=40)
    trainer, sink = CoTraining(config), MemorySink()
    trainer.run(sink)
    assert [episodes for episodes, _ in trainer.snapshots] == sorted(
        int(name.split("-")[1]) for name in sink.checkpoints if name.startswith("step-"))[-3:]
    stored = unpack(sink.checkpoints[f"step-{trainer.episodes_done}"])["players"]
    expected = {role: average_states([s[role] for _, s in trainer.snapshots]) for role in ("pursuer", "evader")}
    live = trainer.pursuer.policy_state_dict()["navigation"]["actor"]
    moved = False
    for role in ("pursuer", "evader"):
        for module, nets in expected[role].items():
            for net, weights in nets.items():
                for key, value in weights.items():
                    assert torch.equal(stored[role][module][net][key], value), (role, module, net, key)
    for key, value in live.items():
        moved |= not torch.equal(value, stored["pursuer"]["navigation"]["actor"][key])
    assert moved  # the learner goes on from its own weights, not the average
    # validation played the average: its weights are the checkpoint's
    for key, value in trainer.averaged["pursuer"].policy_state_dict()["navigation"]["actor"].items():
        assert torch.equal(value, stored["pursuer"]["navigation"]["actor"][key])


def test_eval_checkpoint_best_follows_the_runs_own_window_and_reference_score(cli, tmp_path):
    import json

    from peecctl.core.experiments.evaluation import BEST_KEYS, best_episode
    from peecctl.core.store import Store
    from tests.conftest import TINY_SET

    db = tmp_path / "runs.db"
    result = cli("--db", db, "train", "shadow", *TINY_SET, "--episodes", 32, "--json",
                 "--set", "training.validation_reference_episodes=2", "--set", "training.best_window=2")
    assert result.exit_code == 0, result.output
    run = json.loads(result.stdout)["run"]
    store = Store(db)
    steps = sorted(int(s) for s in store.artifacts(run, kind="checkpoint")["step"].dropna())
    curve = store.metrics(run, key=list(BEST_KEYS))
    assert len(steps) >= 4 and set(curve["key"]) == set(BEST_KEYS)
    expected = best_episode(curve, steps, window=2)
    assert expected == best_episode(curve[curve["key"] == "reference/score"], steps, window=2)
    result = cli("--db", db, "eval", run, "--checkpoint", "best", "--episodes", 4, "--json")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    summary = summary[0] if isinstance(summary, list) else summary
    assert summary["checkpoint"] == expected and summary["eval_set"].endswith(f"+checkpoint={expected}")


def test_a_single_learner_validates_against_the_reference_players_of_the_other_role_only(tiny_config):
    config = tiny_config("training.opponents.learner=pursuer", "training.opponents.reference_fraction=1",
                         "training.validation_reference_episodes=3", episodes=16)
    trainer, sink = CoTraining(config), MemorySink()
    trainer.run(sink)
    last = {r["key"]: r["value"] for r in sink.rows if r["episode"] == trainer.episodes_done}
    reference = sorted(k for k in last if k.startswith("reference/"))
    assert reference == ["reference/pursuer_P_win", "reference/pursuer_vs_flee_P_win",
                         "reference/pursuer_vs_random-steering_P_win", "reference/score"]
    assert last["reference/score"] == last["reference/pursuer_P_win"]
    assert "validation/P_win" in last  # its own validation against the frozen opponent, as before
