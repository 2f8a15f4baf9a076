"""SHADOW's opponent model: a recurrent estimate of the opponent's current position and its sigma.

SPEC section 4: (last observed opponent state, t - t0, own state) -> (x', y', sigma > 0),
trained on

    L = ||s_e - s_e'|| / (2 sigma + eps) + 0.5 log(sigma + eps)

whenever the true opponent position is observed (``opponent_model.supervision =
"observed"``, the paper), or on every step (``"privileged"``, for comparison), co-trained
through the whole run. The loss is minimised by sigma = the expected distance error, so
sigma is an uncertainty in metres. It is computed with distances and sigma in units of the
map width W, which equals the loss in metres minus the constant 0.5 log W.

Inputs per step (12 floats, :data:`INPUT_FIELDS`, all functions of
:meth:`Mediator.opponent_model_inputs`): last observed opponent x/W, y/H, cos psi, sin psi;
elapsed e = (t - t0) v_ref / W (the distance covered at the reference speed since the
observation, in map widths: an opponent at speed ratio rho has moved at most rho e);
log(1 + (t - t0)/s) (so that sigma ~ t - t0 is a small-weight function: log sigma linear in it);
e cos psi, e sin psi (dead reckoning along the last observed heading, which makes "kept
flying straight" a linear function of the input); own x/W, y/H, cos psi, sin psi.
Outputs: the position as an offset from the last observed position (in units of W), so that
"nothing moved" is the easy start, and sigma = W * softplus(raw - 3) (about 50 m untrained).

When to call (the estimate of step t+1 must be made before the Mediator learns of an
observation in that step, or its input would contain the answer):

    info = game.step(...)
    inputs = mediator.opponent_model_inputs("pursuer")     # before mediator.update(info)
    estimate = model.estimate(inputs, episode_starts)      # starts: lanes whose episode began since the last call
    model.record(game.evader_state[:, :2], info.observed, valid=info.active)
    mediator.update(info)
    obs_p, obs_e = mediator.observations(pursuer_estimate=estimate, ...)
    if model.ready: model.update()

``record`` reads the true position only where it is observed (everywhere when privileged).

Public API (B lanes, T = ``opponent_model.sequence_length``):

| call | shapes |
|---|---|
| ``OpponentModel(config: AgentConfig, game: GameConfig, device="cpu", seed=0, lanes=1, learning=True)`` | learning=False: no optimiser |
| ``predict(inputs, episode_starts=None) -> (position, sigma)`` | inputs dict of (B, 3), (B,), (B, 3) -> (B, 2) m, (B,) m |
| ``estimate(inputs, episode_starts=None) -> OpponentEstimate`` | the same, for ``Mediator.observations`` |
| ``reset_hidden(mask)`` | mask (B,) bool |
| ``record(true_position, observed, valid=None)`` | (B, 2) m, (B,) bool, (B,) bool: completes the last predicted step |
| ``ready`` / ``update() -> dict`` | after T recorded steps: loss, sigma_m, error_m, targets |
| ``loss(buffer) -> tensor``, ``sequence_outputs(buffer, seqs)`` | |
| ``state_dict()`` / ``load_state_dict(state)`` | weights, optimiser, counters, rng, memory, recorded steps |
| ``acting_state()`` / ``restore_acting_state(state)`` | the memory and pending step, set aside and put back |
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from peecctl.core.foundation.config import AgentConfig, GameConfig
from peecctl.core.learning.agents.networks import (
    Hidden,
    SequenceNet,
    adam,
    autocast,
    build_seeded,
    learner_seeds,
    reset_lanes,
    reset_memory,
    select_lanes,
    step_on_lanes,
)
from peecctl.core.learning.agents.replay import EpisodeSequences, split_into_sequences
from peecctl.core.simulation.mediator import OpponentEstimate

#: The model's input per step, in this order.
INPUT_FIELDS = (
    "last_x", "last_y", "last_cos_psi", "last_sin_psi",  # opponent at t0, / W, H
    "elapsed",                                          # (t - t0) v_ref / W
    "log_elapsed",                                      # log(1 + (t - t0) / 1 s)
    "reckoning_x", "reckoning_y",                       # elapsed * (cos, sin) of the last heading
    "own_x", "own_y", "own_cos_psi", "own_sin_psi",     # own state now, / W, H
)
INPUT_DIM = len(INPUT_FIELDS)

#: Added to the raw sigma output before the softplus: an untrained model says sigma ~ 50 m.
SIGMA_OFFSET = -3.0


def opponent_model_loss(distance: torch.Tensor, sigma: torch.Tensor, eps: float) -> torch.Tensor:
    """SPEC's per-step loss ||s_e - s_e'|| / (2 sigma + eps) + 0.5 log(sigma + eps)."""
    return distance / (2.0 * sigma + eps) + 0.5 * torch.log(sigma + eps)


_BUFFER_ARRAYS = ("features", "last_xy", "targets", "target_mask", "episode_starts", "valid")


@dataclass
class OpponentModelBuffer:
    """The steps recorded since the last update, and the memory state they began from."""

    features: np.ndarray        # (T, B, INPUT_DIM)
    last_xy: np.ndarray         # (T, B, 2) last observed opponent position (m)
    targets: np.ndarray         # (T, B, 2) true opponent position (m) where target_mask, else 0
    target_mask: np.ndarray     # (T, B) bool: the step is supervised
    episode_starts: np.ndarray  # (T, B) bool: the lane's memory was reset before this step
    valid: np.ndarray           # (T, B) bool
    initial_hidden: Hidden | None = None  # (1, B, hidden) x 2, the memory before step 0
    step: int = 0

    @classmethod
    def empty(cls, steps: int, lanes: int) -> OpponentModelBuffer:
        z = np.zeros
        return cls(z((steps, lanes, INPUT_DIM), np.float32), z((steps, lanes, 2), np.float32),
                   z((steps, lanes, 2), np.float32), z((steps, lanes), bool), z((steps, lanes), bool),
                   z((steps, lanes), bool))

    @property
    def full(self) -> bool:
        return self.step >= self.features.shape[0]


class OpponentModel:
    """One player's recurrent opponent model (SPEC section 4).

    Parameters: ``config`` the player's :class:`AgentConfig` (hidden_dim, lr, amp, memory and
    the ``opponent_model`` section); ``game`` the :class:`GameConfig` (map size and horizon
    for the normalisation); ``device``; ``seed`` fixes the weights and minibatch order;
    ``lanes`` parallel episodes.
    """

    def __init__(self, config: AgentConfig, game: GameConfig, device="cpu", seed: int = 0, lanes: int = 1,
                 learning: bool = True):
        self.config, self.cfg, self.game = config, config.opponent_model, game
        self.device = torch.device(device)
        init_seed, rng_seed = learner_seeds(seed, 2)
        self.net = build_seeded(
            init_seed, lambda: SequenceNet(INPUT_DIM, config.hidden_dim, 3, config.memory)
        ).to(self.device)
        self.optimizer = adam(self.net.parameters(), lr=config.lr) if learning else None
        self.rng = np.random.default_rng(rng_seed)  # minibatch order
        self.updates = 0
        self.hidden = self.net.initial_state(lanes, self.device)
        self.buffer = OpponentModelBuffer.empty(self.cfg.sequence_length, lanes)
        self._pending = None  # (features, last_xy, episode_starts) of the last predicted step

    # -- inputs and outputs ------------------------------------------------------------------

    def features(self, inputs: dict) -> np.ndarray:
        """The (B, INPUT_DIM) model input from ``Mediator.opponent_model_inputs`` (SI units)."""
        g = self.game
        last, own = np.asarray(inputs["last_observed"], float), np.asarray(inputs["own"], float)
        out = np.empty((len(last), INPUT_DIM), np.float32)
        out[:, 0], out[:, 1] = last[:, 0] / g.width, last[:, 1] / g.height
        out[:, 2], out[:, 3] = np.cos(last[:, 2]), np.sin(last[:, 2])
        elapsed = np.asarray(inputs["elapsed"], float)
        out[:, 4] = elapsed * g.reference_speed / g.width
        out[:, 5] = np.log1p(elapsed)
        out[:, 6], out[:, 7] = out[:, 4] * out[:, 2], out[:, 4] * out[:, 3]
        out[:, 8], out[:, 9] = own[:, 0] / g.width, own[:, 1] / g.height
        out[:, 10], out[:, 11] = np.cos(own[:, 2]), np.sin(own[:, 2])
        return out

    def _decode(self, raw: torch.Tensor, last_xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw outputs (..., 3) -> position (..., 2) and sigma (...), both in units of W."""
        position = last_xy / self.game.width + raw[..., :2]
        sigma = F.softplus(raw[..., 2] + SIGMA_OFFSET)
        return position, sigma

    # -- acting ------------------------------------------------------------------------------

    def reset_hidden(self, mask) -> None:
        """Zero the memory of the lanes in ``mask`` (B,) bool: they start a new episode.

        A mask of another batch size that resets every lane gives a fresh memory of that size.
        """
        self.hidden = reset_memory(self.hidden, mask, lambda b: self.net.initial_state(b, self.device), self.device)

    def acting_state(self) -> dict:
        """A copy of what predicting changes (memory, the pending step), for :meth:`restore_acting_state`."""
        return {"hidden": tuple(h.clone() for h in self.hidden), "pending": self._pending,
                "initial_hidden": self.buffer.initial_hidden}

    def restore_acting_state(self, state: dict) -> None:
        """Put back an :meth:`acting_state` (e.g. after validation episodes on a memory of their own)."""
        self.hidden = tuple(h.clone() for h in state["hidden"])
        self._pending = state["pending"]
        self.buffer.initial_hidden = state["initial_hidden"]

    @torch.no_grad()
    def predict(self, inputs: dict, episode_starts=None, lanes=None) -> tuple[np.ndarray, np.ndarray]:
        """Estimated opponent position (B, 2) and sigma (B,), in metres; the memory advances.

        ``episode_starts`` (B,) bool: lanes whose episode began since the last call; their
        memory is reset first (and the reset recorded with the step). ``lanes`` (a ``LaneSubset``): the
        network runs on those lanes only (:func:`step_on_lanes`); the others' estimates are
        placeholders (the last observed position, the sigma of a zero output).
        """
        features = self.features(inputs)
        starts = np.zeros(len(features), bool) if episode_starts is None else np.asarray(episode_starts, bool)
        self.reset_hidden(starts)  # hidden-state reset at episode starts, recorded for the update
        if self.buffer.step == 0:
            self.buffer.initial_hidden = tuple(h.clone() for h in self.hidden)
        last_xy = np.asarray(inputs["last_observed"], np.float32)[:, :2]
        self._pending = (features, last_xy, starts)
        x = torch.as_tensor(features, device=self.device)[None]
        raw, self.hidden = step_on_lanes(self.net, x, self.hidden, lanes)
        position, sigma = self._decode(raw[0].float(), torch.as_tensor(last_xy, device=self.device))
        width = self.game.width
        return (position.float() * width).cpu().numpy().astype(np.float64), (sigma.float() * width).cpu().numpy().astype(np.float64)

    def estimate(self, inputs: dict, episode_starts=None, lanes=None) -> OpponentEstimate:
        """:meth:`predict` as an :class:`OpponentEstimate` for ``Mediator.observations``."""
        position, sigma = self.predict(inputs, episode_starts, lanes)
        return OpponentEstimate(position=position, sigma=sigma)

    def record(self, true_position, observed, valid=None) -> None:
        """Complete the last predicted step with its supervision: the true position (B, 2) in metres,
        read only where ``observed`` (B,) (every step under privileged supervision)."""
        if self._pending is None:
            raise ValueError("record() follows a predict() of the same step")
        if self.buffer.full:
            raise ValueError(f"the opponent model has recorded {self.buffer.step} steps; call update() first")
        features, last_xy, starts = self._pending
        self._pending = None
        lanes = len(features)
        valid = np.ones(lanes, bool) if valid is None else np.asarray(valid, bool)
        if self.cfg.supervision == "privileged":
            supervised = valid.copy()
        else:
            supervised = np.asarray(observed, bool) & valid
        b, t = self.buffer, self.buffer.step
        b.features[t], b.last_xy[t], b.episode_starts[t], b.valid[t] = features, last_xy, starts, valid
        b.target_mask[t] = supervised
        b.targets[t] = np.where(supervised[:, None], np.asarray(true_position, np.float32), 0.0)
        b.step += 1

    @property
    def ready(self) -> bool:
        """True when ``sequence_length`` steps are recorded and ``update`` should run."""
        return self.buffer.full

    # -- learning ----------------------------------------------------------------------------

    def sequence_outputs(self, buffer: OpponentModelBuffer, seqs: EpisodeSequences):
        """Position and sigma (L, N, 2), (L, N) in units of W for the sequences ``seqs`` of ``buffer``."""
        x = torch.as_tensor(seqs.take(buffer.features[: buffer.step]), device=self.device)
        last_xy = torch.as_tensor(seqs.take(buffer.last_xy[: buffer.step]), device=self.device)
        h0 = select_lanes(buffer.initial_hidden, torch.as_tensor(seqs.lanes, device=self.device))
        h0 = reset_lanes(h0, torch.as_tensor(~seqs.continues, device=self.device))
        with autocast(self.device, self.config.amp):
            raw = self.net(x, h0)[0].float()
        return self._decode(raw, last_xy)

    def _sequence_loss(self, buffer: OpponentModelBuffer, seqs: EpisodeSequences):
        position, sigma = self.sequence_outputs(buffer, seqs)
        targets = torch.as_tensor(seqs.take(buffer.targets[: buffer.step]), device=self.device) / self.game.width
        mask = (torch.as_tensor(seqs.take(buffer.target_mask[: buffer.step]), device=self.device)
                & torch.as_tensor(seqs.mask, device=self.device))
        distance = torch.linalg.vector_norm(targets - position, dim=-1)
        per_step = opponent_model_loss(distance, sigma, self.cfg.eps / self.game.width)
        m = mask.float()
        count = m.sum().clamp(min=1.0)
        return (per_step * m).sum() / count, (distance * m).sum() / count, (sigma * m).sum() / count, m.sum()

    def loss(self, buffer: OpponentModelBuffer | None = None) -> torch.Tensor:
        """SPEC's loss averaged over the supervised steps of ``buffer`` (default: the current one)."""
        buffer = buffer or self.buffer
        seqs = split_into_sequences(buffer.episode_starts[: buffer.step], buffer.valid[: buffer.step])
        return self._sequence_loss(buffer, seqs)[0]

    def update(self) -> dict:
        """``epochs`` passes of ``minibatches`` minibatches of whole sequences over the recorded steps;
        then a new buffer starts from the current memory."""
        buffer = self.buffer
        self.buffer = OpponentModelBuffer.empty(self.cfg.sequence_length, buffer.features.shape[1])
        seqs = split_into_sequences(buffer.episode_starts[: buffer.step], buffer.valid[: buffer.step])
        targets = int(buffer.target_mask[: buffer.step].sum())
        if targets == 0 or seqs.count == 0:
            return {"targets": targets}
        totals = np.zeros(3)
        batches = 0
        for _ in range(self.cfg.epochs):
            for mb_seqs in seqs.minibatches(self.cfg.minibatches, self.rng):
                loss, error, sigma, n = self._sequence_loss(buffer, mb_seqs)
                if n == 0:
                    continue
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.cfg.max_grad_norm)
                self.optimizer.step()
                totals += (float(loss.detach()), float(error.detach()), float(sigma.detach()))
                batches += 1
        self.updates += 1
        loss, error, sigma = totals / max(batches, 1)
        return {"loss": loss, "error_m": error * self.game.width, "sigma_m": sigma * self.game.width,
                "targets": targets}

    # -- checkpoints -------------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Weights, optimiser, counters, rng, memory and the steps recorded since the last update."""
        b = self.buffer
        return {
            "net": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
            "rng": self.rng.bit_generator.state,
            "hidden": tuple(h.clone() for h in self.hidden),
            "buffer": {
                **{name: getattr(b, name)[: b.step].copy() for name in _BUFFER_ARRAYS},
                "step": b.step,
                "initial_hidden": None if b.initial_hidden is None else tuple(h.clone() for h in b.initial_hidden),
            },
        }

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = int(state["updates"])
        self.rng.bit_generator.state = state["rng"]
        self.hidden = tuple(h.to(self.device).clone() for h in state["hidden"])
        self.buffer = OpponentModelBuffer.empty(self.cfg.sequence_length, self.hidden[0].shape[1])
        saved = state["buffer"]
        for name in _BUFFER_ARRAYS:
            getattr(self.buffer, name)[: saved["step"]] = saved[name]
        self.buffer.step = int(saved["step"])
        if saved["initial_hidden"] is not None:
            self.buffer.initial_hidden = tuple(h.to(self.device).clone() for h in saved["initial_hidden"])
        self._pending = None
