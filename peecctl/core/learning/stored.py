"""Stored runs' players inside a training run: frozen opponents and starting points (SPEC 4c).

A config names a stored player as ``run:REF[@EPISODE]`` (``config.STORED_PLAYER``) in
``training.opponents.reference_pursuer`` / ``reference_evader`` (the lanes it takes play that
run's player of that role, frozen) or in ``training.init_pursuer`` / ``init_evader`` (the
learner starts from that player's acting networks). The learning layer never reads the store:
whoever builds :class:`~peecctl.core.learning.training.CoTraining` resolves every such name
into a :class:`StoredPlayer` first (``peecctl.core.experiments.stored_players``) and hands
them over as ``stored``, by (role, name): one name may give both roles (a best response that
starts from a run's pursuer and plays against that run's evader).

A frozen player (:class:`FrozenPlayer`) acts deterministically, with its own run's config
and the weights of that checkpoint, in the precision held-out evaluation uses
(``evaluation.amp`` of the training run); it never learns and nothing it computes reaches a
learner's gradients.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from peecctl.core.foundation.config import PEECConfig, from_dict
from peecctl.core.foundation.errors import UsageError
from peecctl.core.learning.agents.networks import autocast
from peecctl.core.learning.methods import method_label, policy_players

PREFIX = "run:"


def is_stored(name: str) -> bool:
    return str(name).startswith(PREFIX)


def parse_stored(name: str) -> tuple[str, int | None]:
    """``run:abc@1000`` -> ``("abc", 1000)``; ``run:abc`` -> ``("abc", None)`` (its latest checkpoint)."""
    ref, _, episode = str(name).removeprefix(PREFIX).partition("@")
    return ref, (int(episode) if episode else None)


@dataclass(frozen=True)
class StoredPlayer:
    """One stored run's player at one policy checkpoint (plain data: it travels to sweep workers).

    Attributes: ``name`` the config's text (``run:abc@1000``); ``role``; ``run_id``; ``episode``
    the checkpoint's training episodes; ``sha256`` the checkpoint file's; ``config`` that run's
    config (``to_dict``); ``policy`` that role's policy state (``LearningPlayer.policy_state_dict``);
    ``learner`` (a starting point only, where the run kept its resume state at that very
    checkpoint) that role's learner state without experience (``LearningPlayer.state_dict``:
    critics, value network, optimisers), with ``learner_sha256`` its file's.
    """

    name: str
    role: str
    run_id: str
    episode: int
    sha256: str
    config: dict
    policy: dict
    learner: dict | None = None
    learner_sha256: str | None = None

    @property
    def key(self) -> tuple[str, str]:
        return self.role, self.name

    def record(self) -> dict[str, Any]:
        """What a run keeps of it (its params, ``stored_players.<role>.<name>``)."""
        return {"role": self.role, "run": self.run_id, "episode": self.episode, "sha256": self.sha256,
                "learner_sha256": self.learner_sha256}


def stored_uses(config: PEECConfig) -> Iterator[tuple[str, str, str]]:
    """(name, role, use) of every stored player ``config`` names; use is ``opponent`` or ``init``."""
    o, tc = config.training.opponents, config.training
    for name in o.reference_pursuer:
        if is_stored(name):
            yield name, "pursuer", "opponent"
    for name in o.reference_evader:
        if is_stored(name):
            yield name, "evader", "opponent"
    for role, name in (("pursuer", tc.init_pursuer), ("evader", tc.init_evader)):
        if is_stored(name):
            yield name, role, "init"


def require(stored: Mapping[tuple[str, str], StoredPlayer], name: str, role: str) -> StoredPlayer:
    """The stored player ``name`` of ``role``; refused when it was not resolved from the store."""
    player = stored.get((role, name))
    if player is None:
        raise UsageError(f"{name}: a stored player must be loaded from the experiment store before training "
                         "(peecctl train and peecctl exploit do it)")
    return player


def stored_config(player: StoredPlayer) -> PEECConfig:
    return from_dict(player.config)


def check_compatible(player: StoredPlayer, config: PEECConfig, use: str) -> None:
    """Refuse (one line) a stored player that cannot play in ``config``'s game: another game or
    other features in its role; as a starting point, another method or other network sizes."""
    theirs = stored_config(player)
    for section in ("game", "rewards"):
        if getattr(theirs, section) != getattr(config, section):
            raise UsageError(f"{player.name} was trained with another {section} section than this run: give this run "
                             f"that run's {section} (peecctl exploit does)")
    mine, its = getattr(config.agents, player.role), getattr(theirs.agents, player.role)
    if tuple(mine.features) != tuple(its.features):
        raise UsageError(f"{player.name}'s {player.role} sees the features {', '.join(its.features) or 'none'}, this "
                         f"run's {player.role} {', '.join(mine.features) or 'none'}: set agents.{player.role}.features "
                         "to that run's")
    if use == "init":
        if player.role == "pursuer" and method_label(theirs) != method_label(config):
            raise UsageError(f"{player.name} is a {method_label(theirs)} pursuer; this run trains "
                             f"{method_label(config)}: start from a pursuer of the same method")
        if mine != its:
            raise UsageError(f"{player.name}'s {player.role} has other agents.{player.role} settings than this run: "
                             f"give this run that run's agents.{player.role} section to start from it")


class FrozenPlayer:
    """A stored run's player of one role as a rollout Player: deterministic, in ``amp``, never learning."""

    def __init__(self, player: StoredPlayer, device, lanes: int, amp: str):
        config = stored_config(player)
        self.stored, self.device, self.amp = player, device, amp
        # as `peecctl eval` loads it (an evader always greedy, as cross-play plays one)
        query = None if player.role == "pursuer" else "greedy"
        self.player = policy_players(config, {player.role: player.policy}, device, lanes, query)[player.role]
        self.features = self.player.features

    def begin(self, lanes: int) -> None:
        self.player.begin(lanes)

    def reset_lanes(self, mask) -> None:
        self.player.reset_lanes(mask)

    def keep_lanes(self, lanes) -> None:
        self.player.keep_lanes(lanes)

    def on_lanes(self, lanes):
        return self.player.on_lanes(lanes)

    @property
    def hidden_dim(self) -> int:
        return self.player.hidden_dim

    def estimate(self, inputs: dict):
        with autocast(self.device, self.amp, "evaluation.amp"):
            return self.player.estimate(inputs)

    def act(self, obs, deterministic: bool):
        with autocast(self.device, self.amp, "evaluation.amp"):
            return self.player.act(obs, True)

    def policy_state_dict(self) -> dict:
        return self.player.policy_state_dict()

    def acting_state(self) -> dict:
        """Its memory of the lanes in play (a training run's resume state keeps it)."""
        return {name: m.acting_state() for name, m in self.player.modules.items()} | {"starts": self.player.starts.copy()}

    def restore_acting_state(self, state: dict) -> None:
        for name, module in self.player.modules.items():
            module.restore_acting_state(state[name])
        self.player.starts = state["starts"].copy()
