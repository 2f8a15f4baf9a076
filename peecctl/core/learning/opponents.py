"""Whom each learner meets during co-training, lane by lane (``training.opponents``, docs/recipe.md).

The paper co-trains from the start: in every lane the learned pursuer plays the learned
evader. ``training.opponents`` lets some lanes pair a learner with another opponent instead,
assigned at each episode start from the lane's index, so the assignment is deterministic:

| mode | pursuer | evader | who learns |
|---|---|---|---|
| ``co-trained`` | learned | learned | both |
| ``vs-reference-evader`` | learned | one of ``opponents.reference_evader`` | the pursuer |
| ``vs-reference-pursuer`` | one of ``opponents.reference_pursuer`` | learned | the evader |
| ``vs-past-evader`` | learned | a past checkpoint of the evader | the pursuer |
| ``vs-past-pursuer`` | a past checkpoint of the pursuer | learned | the evader |

- For the first ``reference_episodes`` training episodes every lane meets a reference
  player, the even lanes one mode, the odd lanes the other.
- Afterwards the first ``reference_fraction`` of the lanes alternate between the two
  reference modes, the next ``past_fraction`` between the two past modes (once a validation
  checkpoint exists), and the rest co-train.
- Where ``reference_pursuer`` (``reference_evader``) names several players, they take the
  lanes of their mode in turn: the j-th such lane (in lane order) meets the (j mod n)-th name.
  The lanes of a mode are the same ones at every episode start, so each lane keeps its player.
- The past opponents are the acting networks of the last ``past_pool`` validation
  checkpoints (exactly what the run stores as its "checkpoint" artifacts), one per role
  at a time, redrawn after every validation: uniformly, or by prioritised fictitious self-play
  (``past_weighting = "pfsp"``, :func:`past_weights`): the checkpoints the learner beats least
  often in its past lanes are drawn most. An episode counts for the checkpoint its lane met
  when it ended.
- A reference may be a stored run's player, ``run:REF[@EPISODE]``: a
  :class:`~peecctl.core.learning.stored.FrozenPlayer` with that checkpoint's weights.
- ``learner = "pursuer"`` (``"evader"``): only that player learns, and every lane is
  ``vs-reference-evader`` (``vs-reference-pursuer``) from the first episode: a best response to
  the reference players of the other role (``peecctl exploit``). It needs ``reference_fraction`` 1
  and ``past_fraction`` 0 (no lane is left for anything else).

:class:`LaneMix` is the rollout Player that plays one role: the learner on its own lanes (its
networks run on those only: ``LearningPlayer.on_lanes``; its memory of the others stands still
until an episode start resets it), the other opponents on theirs; the actions and opponent
estimates of each lane are its player's. Lanes in which a learner does not play are invalid
for its replay, rollout and opponent model.
"""

from __future__ import annotations

import contextlib
import copy

import numpy as np

from peecctl.core.foundation.config import PEECConfig
from peecctl.core.foundation.errors import UsageError
from peecctl.core.learning.agents.networks import LaneSubset
from peecctl.core.learning.methods import build_players
from peecctl.core.learning.stored import FrozenPlayer, check_compatible, is_stored, require
from peecctl.core.simulation.game import CAPTURE
from peecctl.core.simulation.mediator import OpponentEstimate
from peecctl.core.simulation.reference import reference_player

#: A learned player computes only the lanes it plays where its networks are at least this wide
#: (``hidden_dim``): at SPEC's 256 acting costs 17 % less; at 64 and 128 the cut's indexing costs
#: what it saves or more (+4 % at 256 lanes, +37 % at the quick profile's 64 lanes;
#: ``benchmarks/acting_speed.py``, docs/performance.md).
LANE_SUBSET_MIN_HIDDEN = 256

CO_TRAINED, VS_REFERENCE_EVADER, VS_REFERENCE_PURSUER, VS_PAST_EVADER, VS_PAST_PURSUER = range(5)
MODE_NAMES = ("co-trained", "vs-reference-evader", "vs-reference-pursuer", "vs-past-evader", "vs-past-pursuer")
#: The modes in which each role's learner plays (and learns).
LEARNS = {"pursuer": (CO_TRAINED, VS_REFERENCE_EVADER, VS_PAST_EVADER),
          "evader": (CO_TRAINED, VS_REFERENCE_PURSUER, VS_PAST_PURSUER)}
#: role -> the mode in which a reference / past player takes that role.
REFERENCE_MODE = {"pursuer": VS_REFERENCE_PURSUER, "evader": VS_REFERENCE_EVADER}
PAST_MODE = {"pursuer": VS_PAST_PURSUER, "evader": VS_PAST_EVADER}


#: ``training.opponents.learner`` -> the one mode of every lane when a single player learns.
ALONE = {"pursuer": VS_REFERENCE_EVADER, "evader": VS_REFERENCE_PURSUER}
OTHER_ROLE = {"pursuer": "evader", "evader": "pursuer"}


def uses_others(config: PEECConfig) -> bool:
    """True when some lane meets an opponent other than the co-trained one."""
    o = config.training.opponents
    return o.reference_episodes > 0 or o.reference_fraction > 0 or o.past_fraction > 0 or o.learner != "both"


def check_learner(config: PEECConfig) -> None:
    """Refuse (one line) a single learner with lanes left for co-training or past checkpoints."""
    o = config.training.opponents
    if o.learner != "both" and (o.reference_fraction != 1 or o.past_fraction != 0):
        raise UsageError(f"training.opponents.learner = {o.learner}: every lane meets a reference "
                         f"{OTHER_ROLE[o.learner]}, so set training.opponents.reference_fraction=1 and past_fraction=0")


def lane_modes(lanes: int, config: PEECConfig, episodes_started: int, have_past: bool) -> np.ndarray:
    """The mode (B,) of an episode starting now in each lane (see the module docstring)."""
    o = config.training.opponents
    if o.learner != "both":
        return np.full(lanes, ALONE[o.learner], dtype=np.int64)
    modes = np.full(lanes, CO_TRAINED, dtype=np.int64)
    index = np.arange(lanes)
    if episodes_started < o.reference_episodes:
        return np.where(index % 2 == 0, VS_REFERENCE_EVADER, VS_REFERENCE_PURSUER)
    n_reference = int(round(o.reference_fraction * lanes))
    n_past = int(round(o.past_fraction * lanes)) if have_past else 0
    reference = index < n_reference
    past = (index >= n_reference) & (index < n_reference + n_past)
    modes[reference] = np.where(index[reference] % 2 == 0, VS_REFERENCE_EVADER, VS_REFERENCE_PURSUER)
    modes[past] = np.where((index[past] - n_reference) % 2 == 0, VS_PAST_EVADER, VS_PAST_PURSUER)
    return modes


def learner_wins(past_role: str, outcome: np.ndarray) -> np.ndarray:
    """(n,) bool: the episodes with these outcomes that the learner facing a past ``past_role`` won
    (a pursuer wins by capture; an evader by anything else: escape to the time limit or a shot)."""
    captured = outcome == CAPTURE
    return captured if past_role == "evader" else ~captured


def past_weights(results: list[tuple[int, int]], weighting: str) -> np.ndarray:
    """The probability of drawing each checkpoint of the pool, from the learner's (wins, games) against
    each: uniform, or PFSP's (1 - x)^2 with x = (wins + 1) / (games + 2) (0.5 before any game)."""
    if weighting == "uniform":
        weights = np.ones(len(results))
    else:
        wins, games = np.array(results, dtype=float).reshape(-1, 2).T
        weights = (1.0 - (wins + 1.0) / (games + 2.0)) ** 2
    return weights / weights.sum()


def draw_past(rng: np.random.Generator, results: list[tuple[int, int]], weighting: str) -> int:
    """The index of the pool's checkpoint a learner meets next, drawn by :func:`past_weights`
    (uniform: one integer draw, as before ``past_weighting`` existed, so those runs draw the same)."""
    if weighting == "uniform":
        return int(rng.integers(len(results)))
    return int(rng.choice(len(results), p=past_weights(results, weighting)))


def shares(lanes: np.ndarray, n: int) -> list[np.ndarray]:
    """``lanes`` (B,) bool split into n masks: the j-th true lane (in lane order) goes to mask j mod n."""
    turn = (np.cumsum(lanes) - 1) % n
    return [lanes & (turn == j) for j in range(n)]


class LaneMix:
    """One role of the game, played per lane by the learner or by another opponent (a rollout Player).

    ``learner``: the role's learning player; ``others``: mode -> the players that take the role
    in lanes of that mode, in turn (:func:`shares`). :attr:`modes` (B,) is set by the training
    loop at episode starts.
    """

    def __init__(self, role: str, learner, others: dict[int, list], lanes: int):
        self.role, self.learner, self.others = role, learner, others
        self.features = learner.features
        self._assigned: np.ndarray | None = None  # the modes the lanes below were built for
        self.modes = np.full(lanes, CO_TRAINED, dtype=np.int64)

    @property
    def modes(self) -> np.ndarray:
        return self._modes

    @modes.setter
    def modes(self, modes: np.ndarray) -> None:
        """Set at episode starts; the lanes of each other player follow from them once, not every step,
        and only when some lane's mode changed (``Opponents`` assigns in place, so a copy is kept)."""
        self._modes = modes
        if self._assigned is not None and np.array_equal(self._assigned, modes):
            return
        self._assigned = modes.copy()
        count = len(modes)
        self._lanes = [(lanes, player, LaneSubset.of(np.flatnonzero(lanes), count))
                       for mode, players in self.others.items()
                       for lanes, player in zip(shares(modes == mode, len(players)), players, strict=True)
                       if lanes.any()]
        self._own_lanes()

    def _players(self):
        return [self.learner, *(player for players in self.others.values() for player in players)]

    def begin(self, lanes: int) -> None:
        for player in self._players():
            player.begin(lanes)

    def reset_lanes(self, mask) -> None:
        for player in self._players():
            player.reset_lanes(mask)

    def keep_lanes(self, lanes) -> None:
        """The batch shrinks to ``lanes`` (indices; evaluation drops finished episodes, as validation against
        reference players does): every player keeps those lanes, and each lane keeps its player."""
        lanes = np.asarray(lanes, dtype=np.int64)
        for player in self._players():
            player.keep_lanes(lanes)
        self._lanes = [(mask[lanes], player, LaneSubset.of(np.flatnonzero(mask[lanes]), len(lanes)))
                       for mask, player, _ in self._lanes if mask[lanes].any()]
        self._modes = self._modes[lanes]
        self._assigned = self._modes.copy()
        self._own_lanes()

    def _own_lanes(self) -> None:
        """The learner's lanes: those whose mode no other player takes."""
        own = np.flatnonzero(~np.isin(self._modes, list(self.others)))
        self._learner_plays = len(own) > 0  # none: a single learner's other player, never computed
        self._own = LaneSubset.of(own, len(self._modes))

    def estimate(self, inputs: dict) -> OpponentEstimate | None:
        own = None
        if self._learner_plays:
            with _on_lanes(self.learner, self._own):
                own = self.learner.estimate(inputs)
        if not self._lanes:
            return own
        fallback = OpponentEstimate(inputs["last_observed"][:, :2], np.zeros(len(self.modes)))  # no opponent model
        own = own or fallback
        position, sigma = np.array(own.position, dtype=float), np.array(own.sigma, dtype=float)
        for lanes, player, subset in self._lanes:
            with _on_lanes(player, subset):
                theirs = player.estimate(inputs) or fallback
            position[lanes], sigma[lanes] = np.asarray(theirs.position)[lanes], np.asarray(theirs.sigma)[lanes]
        return OpponentEstimate(position, sigma)

    def act(self, obs: np.ndarray, deterministic: bool):
        if self._learner_plays:
            with _on_lanes(self.learner, self._own):
                out = self.learner.act(obs, deterministic)
        else:  # every lane is another player's: they fill all of it
            steer = np.zeros(len(self.modes), dtype=np.float32)
            out = (steer, np.zeros(len(self.modes), dtype=np.int64)) if self.role == "pursuer" else steer
        for lanes, player, subset in self._lanes:
            with _on_lanes(player, subset):
                theirs = player.act(obs, True)
            if self.role == "pursuer":
                out = (np.where(lanes, theirs[0], out[0]), np.where(lanes, theirs[1], out[1]).astype(np.int64))
            else:
                out = np.where(lanes, theirs, out).astype(np.float32)
        return out


def _on_lanes(player, lanes: LaneSubset | None):
    """A learned player (the learner, a past checkpoint, a stored run's) at least
    ``LANE_SUBSET_MIN_HIDDEN`` wide computes the lanes ``lanes`` only; a narrower one, and any other
    player (scripted), computes every lane (the same numbers either way: tests/test_lanes.py)."""
    if not hasattr(player, "on_lanes"):
        return contextlib.nullcontext()
    return player.on_lanes(lanes if player.hidden_dim >= LANE_SUBSET_MIN_HIDDEN else None)


def opponent_player(name: str, role: str, config: PEECConfig, stored, device, lanes: int):
    """The reference player ``name`` of ``role``: scripted, or a stored run's frozen player (``run:...``,
    from ``stored``; it acts in ``evaluation.amp``)."""
    if not is_stored(name):
        return reference_player(name, config.game)
    player = require(stored, name, role)
    check_compatible(player, config, "opponent")
    return FrozenPlayer(player, device, lanes, config.evaluation.amp)


class Opponents:
    """The lane modes, the reference players and the pool of past checkpoints of one training run.

    ``stored``: (role, name) -> :class:`~peecctl.core.learning.stored.StoredPlayer` of every
    ``run:...`` reference the config names."""

    def __init__(self, config: PEECConfig, learners: dict, lanes: int, seed: int, device="cpu", stored=None):

        o = config.training.opponents
        check_learner(config)
        self.config, self.lanes, self.device, self.stored = config, lanes, device, dict(stored or {})
        self.modes = np.full(lanes, CO_TRAINED, dtype=np.int64)
        self.rng = np.random.default_rng(seed)
        self.pool: dict[str, list[tuple[int, dict]]] = {"pursuer": [], "evader": []}  # (episode, policy state)
        self.active: dict[str, int | None] = {"pursuer": None, "evader": None}
        # past player's role -> its checkpoint's episode -> [the learner's wins, games] against it
        self.results: dict[str, dict[int, list[int]]] = {"pursuer": {}, "evader": {}}
        self.past = None
        if o.past_fraction > 0:
            self.past = build_players(config, device, seed=0, lanes=lanes, learning=False)
        references = {role: [opponent_player(name, role, config, self.stored, device, lanes) for name in names]
                      for role, names in (("pursuer", o.reference_pursuer), ("evader", o.reference_evader))}
        self.references = references
        self.players = {}
        for role, learner in learners.items():
            others = {REFERENCE_MODE[role]: references[role]}
            if self.past is not None:
                others[PAST_MODE[role]] = [self.past[role]]
            self.players[role] = LaneMix(role, learner, others, lanes)
        self.episodes = np.zeros(len(MODE_NAMES), dtype=np.int64)  # episodes started per mode, all run

    def validation_opponent(self, role: str):
        """The opponent a single learner validates against: a fresh instance (own memory) of the first
        reference player of ``role``."""
        names = getattr(self.config.training.opponents, f"reference_{role}")
        return opponent_player(names[0], role, self.config, self.stored, self.device, 1)

    def learns(self, role: str) -> np.ndarray:
        """(B,) bool: the lanes in which ``role``'s learner plays."""
        return np.isin(self.modes, LEARNS[role])

    def start(self, lanes: np.ndarray, episodes_started: int) -> None:
        """Assign the modes of episodes starting in ``lanes`` (indices)."""
        have_past = all(self.active[role] is not None for role in self.pool)
        fresh = lane_modes(self.lanes, self.config, episodes_started, have_past)
        self.modes[lanes] = fresh[lanes]
        np.add.at(self.episodes, fresh[lanes], 1)
        for player in self.players.values():
            player.modes = self.modes

    def record_outcomes(self, lanes: np.ndarray, outcome: np.ndarray) -> None:
        """Episodes that ended in ``lanes`` (indices; ``outcome`` (B,) the game's): those of past lanes count
        for the checkpoint their lane meets now (:func:`past_weights`). Call before new episodes start there."""
        for role, mode in PAST_MODE.items():
            met = lanes[self.modes[lanes] == mode]
            if len(met) and self.active[role] is not None:
                tally = self.results[role].setdefault(self.active[role], [0, 0])
                tally[0] += int(learner_wins(role, outcome[met]).sum())
                tally[1] += len(met)

    def add_checkpoint(self, episode: int, policy_state: dict) -> None:
        """A validation checkpoint joins the pool; each role's past opponent is redrawn from it."""
        if self.past is None:
            return
        o = self.config.training.opponents
        for role in self.pool:
            self.pool[role] = (self.pool[role] + [(episode, copy.deepcopy(policy_state["players"][role]))])[-o.past_pool:]
            kept = {ep for ep, _ in self.pool[role]}
            self.results[role] = {ep: tally for ep, tally in self.results[role].items() if ep in kept}
            results = [tuple(self.results[role].get(ep, (0, 0))) for ep, _ in self.pool[role]]
            chosen = draw_past(self.rng, results, o.past_weighting)
            self.active[role], state = self.pool[role][chosen]
            self.past[role].load_policy_state_dict(state)
            self.past[role].begin(self.lanes)

    def metric_rows(self, step: int, episode: int) -> list[dict]:
        """Whom the learners met so far (episodes per mode) and the past checkpoints they meet now."""
        rows = [{"key": f"opponents/{name}_episodes", "step": step, "episode": episode, "value": float(n)}
                for name, n in zip(MODE_NAMES, self.episodes, strict=True)]
        rows += [{"key": f"opponents/past_{role}_checkpoint", "step": step, "episode": episode, "value": float(ep)}
                 for role, ep in self.active.items() if ep is not None]
        for role, results in self.results.items():  # the learner's win rate against the past players so far
            wins, games = (sum(t[i] for t in results.values()) for i in (0, 1))
            if games:
                rows.append({"key": f"opponents/vs_past_{role}_win_rate", "step": step, "episode": episode,
                             "value": wins / games})
        return rows

    # -- checkpoints --------------------------------------------------------------------------

    def state_dict(self) -> dict:
        past_memory = None if self.past is None else {
            role: {name: m.acting_state() for name, m in player.modules.items()} | {"starts": player.starts.copy()}
            for role, player in self.past.items()}
        return {"modes": self.modes.copy(), "rng": copy.deepcopy(self.rng.bit_generator.state),
                "pool": copy.deepcopy(self.pool), "active": dict(self.active), "episodes": self.episodes.copy(),
                "results": copy.deepcopy(self.results),
                "past_memory": past_memory,
                "reference_memory": {role: [p.acting_state() if hasattr(p, "acting_state") else None for p in players]
                                     for role, players in self.references.items()}}

    def load_state_dict(self, state: dict) -> None:
        self.modes = np.array(state["modes"])
        self.rng.bit_generator.state = state["rng"]
        self.pool = copy.deepcopy(state["pool"])
        self.active = dict(state["active"])
        self.episodes = np.array(state["episodes"])
        self.results = {role: {int(ep): list(t) for ep, t in results.items()}
                        for role, results in state.get("results", {"pursuer": {}, "evader": {}}).items()}
        for player in self.players.values():
            player.modes = self.modes
        for role, memories in state.get("reference_memory", {}).items():
            for player, memory in zip(self.references[role], memories, strict=True):
                if memory is not None:
                    player.restore_acting_state(memory)
        if self.past is not None:
            for role, player in self.past.items():
                for episode, policy in self.pool[role]:
                    if episode == self.active[role]:
                        player.load_policy_state_dict(policy)
                memory = state["past_memory"][role]
                for name, module in player.modules.items():
                    module.restore_acting_state(memory[name])
                player.starts = np.array(memory["starts"])
