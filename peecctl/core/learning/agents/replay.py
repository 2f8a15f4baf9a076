"""Sequence buffers of the recurrent learners: TD3's sequence replay, and whole-episode sequences.

**Design (TD3).** Recurrent replay after LSTM-TD3 (Meng et al. 2021) and R2D2's burn-in
(Kapturowski et al. 2019) with a zero initial state: transitions are stored per parallel lane
in time order, and a sampled sequence is a window of one lane that lies inside one episode.
It begins at the episode's first step when that is at most ``burn_in`` steps before the
first trained step (the history is then complete), otherwise ``burn_in`` steps before it
(those steps only rebuild the LSTM state from zeros); then come ``sequence_length`` trained
steps, cut short at the episode's end and padded. No stored hidden states: a stored state
goes stale as the networks learn, costs 2 x hidden floats per network per transition
(about 6 GB for 10^6 transitions and three LSTMs), and would need the critics run while
acting. Because no window crosses an episode start, every LSTM in the update runs as one
fused call with no resets (measured 2.2-2.5x faster than resetting inside the sequence, see
docs/learners.md), and the TD3 target reads the next-step history of every step k,
``obs_0 .. obs_k, next_obs_k``, from one pass over ``[obs_0, next_obs_0, ..., next_obs_{W-1}]``
(inside an episode ``next_obs_{k-1} == obs_k``).

The first trained step is drawn uniformly over stored transitions, so every step with at
least ``sequence_length - 1`` steps before it in its episode, the terminal step of every
episode included, is trained with the same probability; the first steps of an episode
somewhat less.

Public API:

- :class:`SequenceReplay` ``(lanes, obs_dim, capacity, action_dim=1, device="cpu")``:
  ``add(obs, action, reward, next_obs, terminated, truncated, episode_start, valid=None)``
  with arrays of shape (lanes, ...) for one step of every lane; ``sample(batch_size,
  sequence_length, burn_in, rng) -> SequenceBatch``; ``len()`` (stored transitions);
  ``state_dict()`` / ``load_state_dict()``.
- :class:`SequenceBatch`: tensors (W, batch, ...) with W = burn_in + sequence_length.
- :func:`split_into_sequences` ``(episode_starts (T, B), valid (T, B)) -> EpisodeSequences``:
  a rollout cut into whole-episode sequences (for PPO and the opponent model).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class SequenceBatch:
    """Replayed sequences, time-major: W = burn_in + sequence_length steps of ``batch`` lanes.

    Every sequence lies inside one episode and starts from a zero memory state, so the
    networks run over it without resets. Steps after its episode ended (or after the
    newest stored step) are padding: ``in_episode`` False, values meaningless.
    """

    obs: torch.Tensor         # (W, batch, obs_dim) observation at each step
    actions: torch.Tensor     # (W, batch, action_dim) action taken
    rewards: torch.Tensor     # (W, batch) reward of the step, unscaled
    next_obs: torch.Tensor    # (W, batch, obs_dim) observation after the step (the terminal one at an episode end)
    terminated: torch.Tensor  # (W, batch) bool: capture or shot after the step (no bootstrap)
    truncated: torch.Tensor   # (W, batch) bool: time limit after the step (bootstrap)
    mask: torch.Tensor        # (W, batch) bool: the step is trained (after its burn-in, inside the episode)
    in_episode: torch.Tensor  # (W, batch) bool: the step belongs to the sampled episode (burn-in or trained)


class SequenceReplay:
    """A ring buffer of transitions per lane, shaped (capacity_per_lane, lanes, ...).

    Parameters: ``lanes`` parallel episode slots that add one transition each per call;
    ``obs_dim`` observation width; ``capacity`` total transitions kept (SPEC's replay 10^6),
    split evenly over lanes (rounded up); ``action_dim`` action width; ``device`` where
    sampled tensors go.

    ``add`` must be called once per environment step with every lane; a lane with no running
    episode passes ``valid[lane] = False`` and is never sampled. ``episode_start[lane]`` marks
    the first transition of an episode (a step after a terminated, truncated or invalid step
    begins one too). Within an episode the caller's ``next_obs`` of a step must be the
    ``obs`` of the next step, which is what the acting loop naturally stores.
    """

    def __init__(self, lanes: int, obs_dim: int, capacity: int, action_dim: int = 1, device="cpu"):
        if lanes < 1 or capacity < 1:
            raise ValueError("lanes and capacity must be >= 1")
        self.lanes, self.obs_dim, self.action_dim = lanes, obs_dim, action_dim
        self.capacity_per_lane = -(-capacity // lanes)
        self.device = torch.device(device)
        rows = self.capacity_per_lane
        self.obs = np.zeros((rows, lanes, obs_dim), np.float32)        # (capacity_per_lane, lanes, obs_dim)
        self.next_obs = np.zeros((rows, lanes, obs_dim), np.float32)   # (capacity_per_lane, lanes, obs_dim)
        self.actions = np.zeros((rows, lanes, action_dim), np.float32)  # (capacity_per_lane, lanes, action_dim)
        self.rewards = np.zeros((rows, lanes), np.float32)             # (capacity_per_lane, lanes)
        self.terminated = np.zeros((rows, lanes), bool)                # (capacity_per_lane, lanes)
        self.truncated = np.zeros((rows, lanes), bool)                 # (capacity_per_lane, lanes)
        self.episode_starts = np.zeros((rows, lanes), bool)            # (capacity_per_lane, lanes)
        self.valid = np.zeros((rows, lanes), bool)                     # (capacity_per_lane, lanes)
        self.steps_added = 0  # add() calls so far; step k is row k % capacity_per_lane

    _ARRAYS = ("obs", "next_obs", "actions", "rewards", "terminated", "truncated", "episode_starts", "valid")

    # -- writing ---------------------------------------------------------------------------

    def add(self, obs, action, reward, next_obs, terminated, truncated, episode_start, valid=None) -> None:
        """Store one step of every lane; arrays (lanes, ...) as numpy or CPU tensors."""
        row = self.steps_added % self.capacity_per_lane
        n = self.lanes
        self.obs[row] = np.asarray(obs, np.float32).reshape(n, self.obs_dim)
        self.next_obs[row] = np.asarray(next_obs, np.float32).reshape(n, self.obs_dim)
        self.actions[row] = np.asarray(action, np.float32).reshape(n, self.action_dim)
        self.rewards[row] = np.asarray(reward, np.float32).reshape(n)
        self.terminated[row] = np.asarray(terminated, bool).reshape(n)
        self.truncated[row] = np.asarray(truncated, bool).reshape(n)
        self.episode_starts[row] = np.asarray(episode_start, bool).reshape(n)
        self.valid[row] = True if valid is None else np.asarray(valid, bool).reshape(n)
        self.steps_added += 1

    @property
    def stored_steps(self) -> int:
        """Steps (rows) currently held per lane."""
        return min(self.steps_added, self.capacity_per_lane)

    def __len__(self) -> int:
        """Valid transitions currently held."""
        return int(self.valid[: self.stored_steps].sum())

    # -- sampling --------------------------------------------------------------------------

    def _begins_episode(self, steps: np.ndarray, lanes: np.ndarray, oldest: int) -> np.ndarray:
        """True where absolute step ``steps`` of ``lanes`` begins an episode or the stored history."""
        clipped = np.clip(steps, oldest, self.steps_added - 1)
        rows = clipped % self.capacity_per_lane
        prev = (np.maximum(clipped - 1, oldest)) % self.capacity_per_lane
        after_end = self.terminated[prev, lanes] | self.truncated[prev, lanes] | ~self.valid[prev, lanes]
        return (steps <= oldest) | self.episode_starts[rows, lanes] | after_end

    def sample(self, batch_size: int, sequence_length: int, burn_in: int, rng: np.random.Generator) -> SequenceBatch:
        """``batch_size`` sequences of ``burn_in + sequence_length`` steps (see the module docstring)."""
        stored = self.stored_steps
        if stored == 0 or not self.valid[:stored].any():
            raise ValueError("the replay holds no valid transition yet")
        oldest = self.steps_added - stored  # absolute index of the oldest stored step
        rows_of = self.capacity_per_lane

        # 1. The first trained step of each sequence: uniform over stored valid transitions.
        lanes = rng.integers(0, self.lanes, size=batch_size)
        first = rng.integers(oldest, self.steps_added, size=batch_size)
        bad = ~self.valid[first % rows_of, lanes]
        while bad.any():
            k = int(bad.sum())
            lanes[bad] = rng.integers(0, self.lanes, size=k)
            first[bad] = rng.integers(oldest, self.steps_added, size=k)
            bad = ~self.valid[first % rows_of, lanes]

        # 2. Its episode's first step, if within burn_in steps before: the window starts there.
        back = first[:, None] - burn_in + np.arange(burn_in + 1)  # (batch, burn_in + 1), ends at first
        begins = self._begins_episode(back, lanes[:, None], oldest)
        last_begin = burn_in - np.argmax(begins[:, ::-1], axis=1)
        start = np.where(begins.any(axis=1), back[np.arange(batch_size), last_begin], first - burn_in)

        # 3. The window; steps after the episode's end or the newest step are padding.
        width = burn_in + sequence_length
        steps = start[:, None] + np.arange(width)  # (batch, W) absolute steps
        new_episode = self._begins_episode(steps, lanes[:, None], oldest)
        new_episode[:, 0] = False
        rows = np.clip(steps, oldest, self.steps_added - 1) % rows_of
        in_episode = (np.cumprod(~new_episode, axis=1).astype(bool)
                      & (steps < self.steps_added) & self.valid[rows, lanes[:, None]])
        trained = in_episode & (steps >= first[:, None]) & (steps < first[:, None] + sequence_length)

        def take(array: np.ndarray) -> torch.Tensor:
            out = array[rows, lanes[:, None]]  # (batch, W, ...)
            out = np.ascontiguousarray(np.swapaxes(out, 0, 1))  # (W, batch, ...)
            return torch.from_numpy(out).to(self.device)

        return SequenceBatch(
            obs=take(self.obs),
            actions=take(self.actions),
            rewards=take(self.rewards),
            next_obs=take(self.next_obs),
            terminated=take(self.terminated),
            truncated=take(self.truncated),
            mask=torch.from_numpy(np.ascontiguousarray(trained.T)).to(self.device),
            in_episode=torch.from_numpy(np.ascontiguousarray(in_episode.T)).to(self.device),
        )

    # -- checkpoints -----------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Everything needed to resume exactly: the filled rows of every array and the write counter."""
        stored = self.stored_steps
        state = {name: getattr(self, name)[:stored].copy() for name in self._ARRAYS}
        state.update(steps_added=self.steps_added, lanes=self.lanes, capacity_per_lane=self.capacity_per_lane)
        return state

    def load_state_dict(self, state: dict) -> None:
        if state["lanes"] != self.lanes or state["capacity_per_lane"] != self.capacity_per_lane:
            raise ValueError(
                f"replay checkpoint has {state['lanes']} lanes x {state['capacity_per_lane']} rows, "
                f"this replay {self.lanes} x {self.capacity_per_lane}"
            )
        stored = len(state["rewards"])
        for name in self._ARRAYS:
            getattr(self, name)[:stored] = state[name]
            getattr(self, name)[stored:] = 0
        self.steps_added = int(state["steps_added"])


@dataclass
class EpisodeSequences:
    """A (T, B) rollout cut into N whole-episode sequences, time-major and padded to L steps.

    A sequence is a run of consecutive valid steps of one lane inside one episode. It starts
    from the rollout's initial memory state when it begins at rollout step 0 and that step is
    no episode start (``continues``), from zeros otherwise; so no memory is reset inside it.
    """

    steps: np.ndarray      # (L, N) int: rollout step of position l of sequence n (padding repeats the last)
    lanes: np.ndarray      # (N,) int: the lane of sequence n
    mask: np.ndarray       # (L, N) bool: position l is a real step of sequence n
    continues: np.ndarray  # (N,) bool: sequence n starts from the rollout's initial state

    @property
    def count(self) -> int:
        return len(self.lanes)

    def take(self, array):
        """``array`` (T, B, ...) -> (L, N, ...), numpy or torch (indices follow the tensor's device)."""
        if isinstance(array, torch.Tensor):
            steps = torch.as_tensor(self.steps, device=array.device)
            lanes = torch.as_tensor(self.lanes, device=array.device)
            return array[steps, lanes[None, :]]
        return array[self.steps, self.lanes[None, :]]

    def subset(self, index) -> EpisodeSequences:
        """The sequences ``index``, trimmed to the longest of them."""
        mask = self.mask[:, index]
        length = int(mask.sum(axis=0).max())
        return EpisodeSequences(self.steps[:length, index], self.lanes[index], mask[:length], self.continues[index])

    def minibatches(self, count: int, rng: np.random.Generator) -> list[EpisodeSequences]:
        """The sequences in random order, split into ``count`` minibatches (fewer if there are fewer sequences)."""
        order = rng.permutation(self.count)
        return [self.subset(part) for part in np.array_split(order, min(count, self.count)) if len(part)]


def split_into_sequences(episode_starts: np.ndarray, valid: np.ndarray) -> EpisodeSequences:
    """Cut a rollout into whole-episode sequences (see :class:`EpisodeSequences`).

    ``episode_starts`` (T, B) bool: lane b begins an episode at step t; ``valid`` (T, B) bool:
    the step holds data (False: padding, e.g. a lane whose episodes are all done).
    """
    episode_starts = np.asarray(episode_starts, bool)
    valid = np.asarray(valid, bool)
    steps, lanes_count = valid.shape
    prev_valid = np.zeros_like(valid)
    prev_valid[1:] = valid[:-1]
    begins = episode_starts | ~prev_valid  # (T, B)
    lane, t = np.nonzero(valid.T)  # valid steps, lane-major then time
    if len(t) == 0:
        empty = np.zeros((0, 0), np.int64)
        return EpisodeSequences(empty, np.zeros(0, np.int64), empty.astype(bool), np.zeros(0, bool))
    is_first = begins[t, lane]
    seq = np.cumsum(is_first) - 1
    first_index = np.flatnonzero(is_first)
    position = np.arange(len(t)) - first_index[seq]
    lengths = np.bincount(seq)
    count, length = len(lengths), int(lengths.max())
    last_step = t[first_index + lengths - 1]
    seq_steps = np.broadcast_to(last_step, (length, count)).copy()
    mask = np.zeros((length, count), bool)
    seq_steps[position, seq] = t
    mask[position, seq] = True
    seq_lanes = lane[first_index]
    continues = (t[first_index] == 0) & ~episode_starts[0, seq_lanes]
    return EpisodeSequences(seq_steps, seq_lanes, mask, continues)
