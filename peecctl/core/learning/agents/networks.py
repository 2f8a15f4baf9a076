"""The networks of SHADOW's learners: a memory core (LSTM, or feed-forward for the ablation) and heads.

Everything is time-major and batch-second, like ``torch.nn.LSTM``:

| tensor | shape | meaning |
|---|---|---|
| ``x`` | (T, B, in_dim) | one input per step and lane (episode slot) |
| ``episode_starts`` | (T, B) bool | lane b begins a new episode at step t: its memory is zeroed before step t |
| ``hidden`` | ``(h, c)``, each (1, B, hidden_dim) | the LSTM state carried between calls |
| ``out`` | (T, B, hidden_dim) | the memory's output at every step |

``memory = "none"`` (SPEC section 4's ablation) keeps every layer and width and replaces the
LSTM by ``Linear(in_dim, hidden_dim)`` + tanh (the LSTM's output is tanh-bounded too); its
hidden state is a pair of zero-width tensors (1, B, 0), so every caller carries, resets and
checkpoints it exactly as an LSTM state.

Public API:

- :class:`MemoryCore` ``(in_dim, hidden_dim, memory)``: ``forward(x, hidden=None,
  episode_starts=None) -> (out, hidden)``, ``initial_state(batch, device) -> hidden``.
- :func:`reset_lanes` ``(hidden, mask (B,) bool) -> hidden``: zero the lanes that start anew.
- :func:`select_lanes` ``(hidden, index) -> hidden``: the state of some lanes.
- :class:`LaneSubset`, :func:`step_on_lanes` ``(net, x, hidden, subset) -> (out, hidden)``: a net's step on some lanes only.
- :class:`SequenceNet` ``(in_dim, hidden_dim, out_dim, memory, activation="relu")``: memory ->
  Linear+ReLU (or tanh) -> Linear; the TD3 actor, the PPO policy and value, and the opponent model.
- :class:`QNet` ``(obs_dim, action_dim, hidden_dim, memory)``: a TD3 critic whose memory reads
  the observations only and whose head reads (memory output, action).
- :func:`autocast`, :func:`precision`, :func:`bf16_runs`, :func:`adam`, :func:`learner_seeds`,
  :func:`build_seeded`: the learners' shared plumbing (update and evaluation precision,
  optimiser, seeds).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from peecctl.core.foundation.config import ACTIVATION_NAMES
from peecctl.core.foundation.errors import UsageError
from peecctl.core.simulation.rollout import COMPACT_MIN_LANES

Hidden = tuple[torch.Tensor, torch.Tensor]

MEMORIES = ("lstm", "none")
#: The nonlinearity between a head's two linear layers (``ppo.activation`` picks the PPO learners'), one per
#: name of :data:`peecctl.core.foundation.config.ACTIVATION_NAMES`, in its order.
ACTIVATIONS = dict(zip(ACTIVATION_NAMES, (nn.ReLU, nn.Tanh), strict=True))


def reset_lanes(hidden: Hidden, mask: torch.Tensor) -> Hidden:
    """``hidden`` with the lanes where ``mask`` (B,) is True set to zero (a new episode starts there)."""
    keep = (~mask.to(device=hidden[0].device, dtype=torch.bool)).to(hidden[0].dtype).view(1, -1, 1)
    return hidden[0] * keep, hidden[1] * keep


def reset_memory(hidden: Hidden, mask, fresh, device) -> Hidden:
    """``hidden`` with the lanes in ``mask`` (B,) bool zeroed (they start new episodes).

    A mask of another batch size that resets every lane gives ``fresh(B)``: a new memory of
    that size (validation and evaluation act on batches of their own).
    """
    mask = torch.as_tensor(np.asarray(mask, bool), device=device)
    lanes = hidden[0].shape[1]
    if mask.shape[0] != lanes:
        if not bool(mask.all()):
            raise ValueError(f"reset_hidden got {mask.shape[0]} lanes, the memory holds {lanes}")
        return fresh(mask.shape[0])
    if not bool(mask.any()):  # most steps: nothing starts, the memory stays as it is (bit for bit the same)
        return hidden
    return reset_lanes(hidden, mask)


def select_lanes(hidden: Hidden, index) -> Hidden:
    """The state of the lanes ``index`` (an index or bool mask over B)."""
    return hidden[0][:, index], hidden[1][:, index]


@dataclass(frozen=True)
class LaneSubset:
    """Some lanes of a batch, in the form :func:`step_on_lanes` uses (built once per lane assignment).

    ``lanes`` the lanes (sorted indices); ``computed`` those and as many others as bring the count
    to ``COMPACT_MIN_LANES`` (sorted); ``mine`` where ``lanes`` sit in ``computed``; ``batch`` B.
    """

    batch: int
    lanes: torch.Tensor
    computed: torch.Tensor
    mine: torch.Tensor

    @classmethod
    def of(cls, lanes, batch: int) -> LaneSubset | None:
        """The subset ``lanes`` (indices) of ``batch`` lanes; None when it is every lane."""
        lanes = np.unique(np.asarray(lanes, np.int64))
        if len(lanes) == batch:
            return None
        filler = np.setdiff1d(np.arange(batch), lanes)[: max(0, COMPACT_MIN_LANES - len(lanes))]
        computed = np.union1d(lanes, filler)
        return cls(batch, torch.as_tensor(lanes), torch.as_tensor(computed),
                   torch.as_tensor(np.searchsorted(computed, lanes)))


def step_on_lanes(net: SequenceNet, x: torch.Tensor, hidden: Hidden,
                  subset: LaneSubset | None) -> tuple[torch.Tensor, Hidden]:
    """``net(x, hidden)`` computed for the lanes of ``subset`` (None: every lane).

    ``x`` (T, B, in_dim). Returns ``out`` (T, B, out_dim), a placeholder in the other lanes (the
    last layer's bias), and the state in which only those lanes advanced. Each computed lane's
    numbers are those of the whole batch: the memory and the head's hidden layer run on at least
    ``COMPACT_MIN_LANES`` lanes (``subset.computed``: other lanes fill it up, their results dropped),
    the batch size down to which a row of those products does not depend on the others
    (evaluation's compaction rests on it too); the last layer runs on the whole batch, because a
    product with one output column (a steering, a logit, a value) rounds a row by its place in the
    batch (tests/test_lanes.py). Training acts this way where another player takes a learner's
    lanes (``training.opponents``).
    """
    if subset is None:
        return net(x, hidden)
    device = x.device
    computed, mine, lanes = subset.computed.to(device), subset.mine.to(device), subset.lanes.to(device)
    features, new = net.memory(x[:, computed], select_lanes(hidden, computed))
    inner = net.hidden_layer(features)
    full = inner.new_zeros((inner.shape[0], subset.batch, inner.shape[2]))
    full[:, lanes] = inner[:, mine]
    return net.output_layer(full), tuple(h.index_copy(1, lanes, n[:, mine]) for h, n in zip(hidden, new, strict=True))


class MemoryCore(nn.Module):
    """The Memory Unit of every SHADOW module (paper Fig. 1): an LSTM, or one feed-forward layer.

    Parameters: ``in_dim`` input features per step; ``hidden_dim`` width of the memory (and of
    its output); ``memory`` "lstm" or "none" (the ablation: ``Linear(in_dim, hidden_dim)`` +
    tanh, no state).

    ``forward`` zeroes the state of lane b before step t wherever ``episode_starts[t, b]``;
    between such steps the sequence runs through one fused ``nn.LSTM`` call per segment
    (a single call when no episode starts inside the sequence, the fast path the learners'
    updates use by replaying sequences that lie inside one episode).
    """

    def __init__(self, in_dim: int, hidden_dim: int, memory: str = "lstm"):
        super().__init__()
        if memory not in MEMORIES:
            raise ValueError(f"memory must be one of {MEMORIES}, not {memory!r}")
        self.in_dim, self.hidden_dim, self.memory = in_dim, hidden_dim, memory
        if memory == "lstm":
            self.lstm = nn.LSTM(in_dim, hidden_dim)
        else:
            self.feedforward = nn.Sequential(nn.Linear(in_dim, hidden_dim), nn.Tanh())

    @property
    def state_width(self) -> int:
        """Width of h and c: hidden_dim for the LSTM, 0 for the feed-forward ablation."""
        return self.hidden_dim if self.memory == "lstm" else 0

    def initial_state(self, batch: int, device: torch.device | str | None = None) -> Hidden:
        """The zero state of ``batch`` lanes: ``(h, c)``, each (1, batch, state_width), float32."""
        if device is None:
            device = next(self.parameters()).device
        shape = (1, batch, self.state_width)
        return torch.zeros(shape, device=device), torch.zeros(shape, device=device)

    def forward(
        self,
        x: torch.Tensor,
        hidden: Hidden | None = None,
        episode_starts: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, Hidden]:
        """``x`` (T, B, in_dim), ``hidden`` (h, c) or None (zeros), ``episode_starts`` (T, B) bool or None.

        Returns ``out`` (T, B, hidden_dim) and the state after the last step.
        """
        steps, batch = x.shape[0], x.shape[1]
        if hidden is None:
            hidden = self.initial_state(batch, x.device)
        if self.memory == "none":
            return self.feedforward(x), hidden
        if episode_starts is None:
            out, (h, c) = self.lstm(x, hidden)
            return out, (h, c)
        episode_starts = episode_starts.to(device=x.device, dtype=torch.bool)
        # Split the sequence at every step where some lane starts an episode; reset those lanes
        # there, and run each segment through the fused LSTM.
        start_steps = torch.nonzero(episode_starts.any(dim=1)).flatten().tolist()
        bounds = sorted({0, steps, *start_steps})
        outs = []
        for begin, end in zip(bounds[:-1], bounds[1:], strict=True):
            hidden = reset_lanes(hidden, episode_starts[begin])  # hidden-state reset at episode starts
            out, hidden = self.lstm(x[begin:end], hidden)
            outs.append(out)
        return torch.cat(outs), hidden


class SequenceNet(nn.Module):
    """Memory core, then ``Linear(hidden, hidden)`` + ReLU (or tanh: ``activation``), then ``Linear(hidden, out_dim)``.

    ``forward(x (T, B, in_dim), hidden, episode_starts) -> (out (T, B, out_dim), hidden)``;
    raw outputs (the learner applies tanh, softplus, or reads logits).
    """

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int, memory: str = "lstm", activation: str = "relu"):
        super().__init__()
        self.memory = MemoryCore(in_dim, hidden_dim, memory)
        self.head = nn.Sequential(nn.Linear(hidden_dim, hidden_dim), ACTIVATIONS[activation](),
                                  nn.Linear(hidden_dim, out_dim))

    def initial_state(self, batch: int, device=None) -> Hidden:
        return self.memory.initial_state(batch, device)

    def forward(self, x, hidden=None, episode_starts=None):
        features, hidden = self.memory(x, hidden, episode_starts)
        return self.head(features), hidden

    def hidden_layer(self, features: torch.Tensor) -> torch.Tensor:
        """The head's first layer and nonlinearity (``head`` is hidden_layer, then output_layer)."""
        return self.head[1](self.head[0](features))

    @property
    def output_layer(self) -> nn.Linear:
        """The head's last layer: hidden -> out_dim."""
        return self.head[2]


class QNet(nn.Module):
    """A TD3 critic Q(history, a): memory over the observations, head over (memory output, action).

    The action enters after the memory, so the memory of a history does not depend on the
    action taken last; the TD3 target can then evaluate Q(next history, a') for every step
    of a sequence from one pass of the memory over the next observations.

    ``features(obs (T, B, obs_dim), hidden, episode_starts) -> (f (T, B, hidden), hidden)``;
    ``q(f, action (T, B, action_dim)) -> (T, B)``.
    """

    def __init__(self, obs_dim: int, action_dim: int, hidden_dim: int, memory: str = "lstm"):
        super().__init__()
        self.memory = MemoryCore(obs_dim, hidden_dim, memory)
        self.head = nn.Sequential(
            nn.Linear(hidden_dim + action_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, 1)
        )

    def initial_state(self, batch: int, device=None) -> Hidden:
        return self.memory.initial_state(batch, device)

    def features(self, obs, hidden=None, episode_starts=None):
        return self.memory(obs, hidden, episode_starts)

    def q(self, features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([features, action.to(features.dtype)], dim=-1)).squeeze(-1)

    def forward(self, obs, action, hidden=None, episode_starts=None):
        features, hidden = self.features(obs, hidden, episode_starts)
        return self.q(features, action), hidden


def start_near_probability(layer: nn.Linear, probability: float) -> None:
    """Make a Bernoulli logit layer start near P = ``probability`` in every state: its weights
    scaled by 0.01 and its bias set to logit(p). ``probability = 0`` leaves the layer as built
    (PyTorch's default initialisation, P near 0.5)."""
    if probability <= 0:
        return
    with torch.no_grad():
        layer.weight.mul_(0.01)
        layer.bias.fill_(float(np.log(probability / (1.0 - probability))))


def random_discrete(rng: np.random.Generator, count: int, query_probability: float, actions: int = 2) -> np.ndarray:
    """``count`` random discrete actions k in {0: no query, 1: query}: uniform (the default,
    ``query_probability = 0``), or k = 1 with probability ``query_probability``."""
    if query_probability <= 0:
        return rng.integers(0, actions, size=count)
    return (rng.random(count) < query_probability).astype(np.int64)


@functools.cache
def bf16_runs(device_type: str) -> bool:
    """Whether this machine runs the networks (LSTM included) under bf16 autocast on ``device_type``.

    CUDA: the GPU supports bf16. CPU: a tiny LSTM forward and backward under autocast works;
    oneDNN's bf16 LSTM needs AVX-512 (e.g. Sapphire Rapids), and on an AVX2-only CPU (e.g. AMD
    EPYC Milan) it raises. The probe draws from no random stream the run uses, and runs with
    gradients on whatever the caller's mode: the first call is cached for the process, and under
    ``torch.no_grad()`` (an evaluation) its backward would fail on any CPU, so a bf16 machine
    would evaluate in fp32 or bf16 by which came first."""
    if device_type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    try:
        with (torch.random.fork_rng(devices=[]), torch.enable_grad(),
              torch.autocast(device_type, dtype=torch.bfloat16)):
            out, _ = torch.nn.LSTM(2, 4)(torch.zeros(3, 1, 2))
            out.float().sum().backward()
    except RuntimeError:
        return False
    return True


def precision(amp: str, device, key: str = "amp") -> str:
    """What an ``amp`` setting means on ``device``: ``"bf16"`` or ``"off"`` (fp32).

    ``auto`` (the default) is bf16 where :func:`bf16_runs`, else fp32; ``bf16`` where it cannot
    run is a usage error (before anything is trained or stored)."""
    kind = torch.device(device).type
    if amp == "auto":
        return "bf16" if bf16_runs(kind) else "off"
    if amp == "bf16" and not bf16_runs(kind):
        raise UsageError(f"{key} = bf16: this {kind.upper()} cannot run bf16 LSTMs (oneDNN needs AVX-512 on a "
                         f"CPU); set {key} to auto or off (--set {key}=auto)")
    return amp


def autocast(device, amp: str, key: str = "amp"):
    """The autocast context of an update or an evaluation: bf16 where :func:`precision` says
    so, else a no-op (fp32); ``key`` names the setting in its error."""
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16,
                          enabled=precision(amp, device, key) == "bf16")


def adam(params, lr: float) -> torch.optim.Adam:
    """Adam, fused where this torch supports it (one kernel for all tensors: 2.77 -> 0.59 ms per
    LSTM(18, 256) step on this CPU, same numbers to 3e-8)."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):  # torch < 2.4 on CPU
        return torch.optim.Adam(params, lr=lr)


def learner_seeds(seed: int, count: int) -> list[int]:
    """``count`` independent 63-bit seeds derived from one learner seed (init, noise, sampling, ...)."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(count, dtype=np.uint64) >> np.uint64(1)]


def build_seeded(seed: int, factory):
    """``factory()`` with torch's global generator seeded by ``seed`` and restored afterwards."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return factory()
