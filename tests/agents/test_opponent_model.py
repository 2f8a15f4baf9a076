"""The opponent model: SPEC's loss, its supervision, its memory, learning on a synthetic opponent."""

import numpy as np
import pytest
import torch
from agent_helpers import small_config

from peecctl.core.foundation.config import GameConfig
from peecctl.core.learning.agents.opponent_model import OpponentModel, opponent_model_loss
from peecctl.core.learning.agents.replay import split_into_sequences
from peecctl.core.simulation.game import PEECGame
from peecctl.core.simulation.mediator import FIELD, Mediator

GAME = GameConfig()


class StraightLineOpponent:
    """Opponents that fly straight at an unknown speed (2..6 m/s) from the middle of the map,
    seen with probability ``p_observe`` per step; a new episode every ``episode_length`` steps."""

    def __init__(self, lanes, seed=0, p_observe=0.1, episode_length=48):
        self.rng = np.random.default_rng(seed)
        self.lanes, self.p_observe, self.episode_length = lanes, p_observe, episode_length
        self.t = 0
        self._new_episodes(np.ones(lanes, bool))

    def _new_episodes(self, mask):
        k = int(mask.sum())
        if not hasattr(self, "position"):
            self.position, self.heading = np.zeros((self.lanes, 2)), np.zeros(self.lanes)
            self.speed, self.own = np.zeros(self.lanes), np.zeros((self.lanes, 3))
            self.last, self.t0 = np.zeros((self.lanes, 3)), np.zeros(self.lanes)
        self.position[mask] = self.rng.uniform(350, 650, size=(k, 2))
        self.heading[mask] = self.rng.uniform(-np.pi, np.pi, size=k)
        self.speed[mask] = self.rng.uniform(2.0, 6.0, size=k)
        self.own[mask] = np.column_stack([self.rng.uniform(0, 1000, (k, 2)), self.rng.uniform(-np.pi, np.pi, k)])
        self.last[mask] = np.column_stack([self.position[mask], self.heading[mask]])
        self.t0[mask] = self.t

    def step(self, model: OpponentModel, starts, record=True):
        """Move, let the model predict and record; returns (position, sigma, elapsed) of the prediction."""
        self.t += 1
        self.position += self.speed[:, None] * np.column_stack([np.cos(self.heading), np.sin(self.heading)])
        inputs = {"last_observed": self.last.copy(), "elapsed": self.t - self.t0, "own": self.own.copy()}
        position, sigma = model.predict(inputs, episode_starts=starts)
        observed = self.rng.random(self.lanes) < self.p_observe
        if record:
            model.record(self.position.copy(), observed)
        self.last[observed] = np.column_stack([self.position[observed], self.heading[observed]])
        self.t0[observed] = self.t
        return position, sigma, inputs["elapsed"]

    def run(self, model, steps, record=True):
        out = []
        for _ in range(steps):
            starts = np.zeros(self.lanes, bool)
            if self.t % self.episode_length == 0:
                starts[:] = True
                self._new_episodes(starts)
            out.append(self.step(model, starts, record))
        return out


def test_the_loss_is_specs_formula():
    # ||s_e - s_e'|| = 3 m, sigma = 1 m, eps = 0.5: 3 / 2.5 + 0.5 log(1.5)
    value = opponent_model_loss(torch.tensor(3.0), torch.tensor(1.0), 0.5)
    assert float(value) == pytest.approx(3 / 2.5 + 0.5 * np.log(1.5))
    # For a fixed error d it is smallest at sigma = d: sigma estimates the distance error.
    sigmas = torch.linspace(0.5, 10, 400)
    assert float(sigmas[opponent_model_loss(torch.tensor(4.0), sigmas, 1e-6).argmin()]) == pytest.approx(4.0, abs=0.05)


def test_the_loss_falls_and_sigma_grows_with_the_time_since_the_last_observation():
    config = small_config(lr=1e-2, opponent_model={"sequence_length": 24, "minibatches": 4, "epochs": 2})
    model = OpponentModel(config, GAME, seed=0, lanes=128)
    opponent = StraightLineOpponent(128, seed=0, p_observe=0.15)
    losses = []
    for _ in range(50):
        opponent.run(model, 24)
        assert model.ready
        stats = model.update()
        assert 0 < stats["targets"] < 128 * 24  # supervised only where observed
        losses.append(stats["loss"])
    assert np.mean(losses[-5:]) < np.mean(losses[:5]) - 0.3
    _, sigma, elapsed = map(np.concatenate, zip(*opponent.run(model, 64, record=False), strict=True))
    assert sigma.min() > 0
    early, late = sigma[elapsed <= 3].mean(), sigma[(elapsed >= 15) & (elapsed <= 40)].mean()
    assert late > 1.5 * early, (early, late)


def test_observed_supervision_reads_the_truth_only_when_observed_and_privileged_every_step():
    inputs = {"last_observed": np.zeros((3, 3)), "elapsed": np.ones(3), "own": np.zeros((3, 3))}
    truth = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    observed = np.array([True, False, True])
    paper = OpponentModel(small_config(), GAME, lanes=3)
    paper.predict(inputs)
    paper.record(truth, observed, valid=np.array([True, True, False]))
    np.testing.assert_array_equal(paper.buffer.target_mask[0], [True, False, False])
    np.testing.assert_array_equal(paper.buffer.targets[0], [[1, 2], [0, 0], [0, 0]])
    privileged = OpponentModel(small_config(opponent_model={"supervision": "privileged"}), GAME, lanes=3)
    privileged.predict(inputs)
    privileged.record(truth, observed)
    np.testing.assert_array_equal(privileged.buffer.target_mask[0], [True, True, True])
    with pytest.raises(ValueError, match="predict"):
        privileged.record(truth, observed)  # one record per predicted step
    full = OpponentModel(small_config(opponent_model={"sequence_length": 1}), GAME, lanes=3)
    full.predict(inputs)
    full.record(truth, observed)
    full.predict(inputs)
    with pytest.raises(ValueError, match="update"):
        full.record(truth, observed)


def test_the_update_replays_the_memory_exactly_as_predicting_did():
    model = OpponentModel(small_config(opponent_model={"sequence_length": 30}), GAME, seed=1, lanes=8)
    opponent = StraightLineOpponent(8, seed=1, episode_length=11)
    opponent.run(model, 5)  # the buffer starts mid-episode, from a non-zero memory
    model.update()
    predictions = opponent.run(model, 30)
    buffer = model.buffer
    seqs = split_into_sequences(buffer.episode_starts, buffer.valid)
    assert seqs.count > 8  # episodes start inside the buffer
    position, sigma = model.sequence_outputs(buffer, seqs)
    acted_position = np.stack([p for p, _, _ in predictions]) / GAME.width  # (T, B, 2)
    acted_sigma = np.stack([s for _, s, _ in predictions]) / GAME.width
    mask = seqs.mask
    np.testing.assert_allclose(position.detach().numpy()[mask], seqs.take(acted_position)[mask], atol=1e-5)
    np.testing.assert_allclose(sigma.detach().numpy()[mask], seqs.take(acted_sigma)[mask], atol=1e-5)
    # Without the resets at the episode starts, the replayed sigmas would differ.
    leaky = split_into_sequences(np.zeros_like(buffer.episode_starts), buffer.valid)
    _, leaky_sigma = model.sequence_outputs(buffer, leaky)
    assert np.abs(leaky_sigma.detach().numpy()[leaky.mask] - leaky.take(acted_sigma)[leaky.mask]).max() > 1e-4


def test_the_estimate_plugs_into_the_mediator():
    game = PEECGame(4, GAME)
    game.reset(np.arange(4))
    mediator = Mediator(game)
    mediator.reset()
    model = OpponentModel(small_config(), GAME, seed=0, lanes=4)
    info = game.step(np.zeros(4), np.zeros(4), np.zeros(4))
    estimate = model.estimate(mediator.opponent_model_inputs("pursuer"), episode_starts=np.ones(4, bool))
    assert estimate.position.shape == (4, 2) and estimate.sigma.shape == (4,) and (estimate.sigma > 0).all()
    model.record(game.evader_xy, info.observed, valid=info.active)
    mediator.update(info)
    obs_p, _ = mediator.observations(pursuer_estimate=estimate)
    np.testing.assert_allclose(obs_p[:, FIELD["sigma"]], estimate.sigma / GAME.width, rtol=1e-6)
    np.testing.assert_allclose(obs_p[:, FIELD["estimate_x"]], np.clip(estimate.position[:, 0], 0, 1000) / 1000, rtol=1e-6)


def test_state_dict_round_trip_and_the_acting_state_set_aside():
    config = small_config(opponent_model={"sequence_length": 20})
    model = OpponentModel(config, GAME, seed=0, lanes=5)
    opponent = StraightLineOpponent(5, seed=2)
    opponent.run(model, 7)
    copy = OpponentModel(config, GAME, seed=9, lanes=5)
    copy.load_state_dict(model.state_dict())
    saved = model.acting_state()
    model.reset_hidden(np.ones(3, bool))  # a validation batch of 3 lanes
    model.predict({"last_observed": np.zeros((3, 3)), "elapsed": np.ones(3), "own": np.zeros((3, 3))})
    model.restore_acting_state(saved)
    twin = StraightLineOpponent(5, seed=3)
    a = twin.run(model, 13)
    twin = StraightLineOpponent(5, seed=3)
    b = twin.run(copy, 13)
    for (pa, sa, _), (pb, sb, _) in zip(a, b, strict=True):
        np.testing.assert_array_equal(pa, pb)
        np.testing.assert_array_equal(sa, sb)
    assert model.ready and copy.ready
    assert model.update() == copy.update()
