"""The pursuers ``peecctl train`` can train (SPEC section 5), by ``method.name``.

The evader is always a SHADOW evader co-trained with the pursuer. No, random and periodic
communication are SHADOW pursuers whose PPO query module is replaced by a fixed rule
(:mod:`peecctl.core.simulation.rules`); MultiHead PPO, P-DQN and HyAR are learners of their own
(:mod:`peecctl.core.learning.agents.mhppo`, ``pdqn``, ``hyar``), each a
:class:`peecctl.core.learning.agents.player.LearningPlayer`.
"""

from __future__ import annotations

from importlib import import_module

from peecctl.core.foundation.config import METHOD_NAMES, PEECConfig
from peecctl.core.learning.agents.networks import learner_seeds
from peecctl.core.learning.agents.player import SAMPLED_QUERY_SEED, LearningPlayer
from peecctl.core.learning.agents.shadow import ShadowPlayer
from peecctl.core.simulation.rules import (
    NoCommunication,
    PeriodicCommunication,
    RandomCommunication,
)

#: The learned baselines' player classes, imported when used.
LEARNED_BASELINES = {
    "mhppo": "peecctl.core.learning.agents.mhppo:MultiHeadPPOPlayer",
    "pdqn": "peecctl.core.learning.agents.pdqn:PDQNPlayer",
    "hyar": "peecctl.core.learning.agents.hyar:HyARPlayer",
}

#: The k of the paper's periodic baselines (Table 1).
PERIODS = (5, 10, 20, 30, 40, 50)


def query_rule(config: PEECConfig, seed: int):
    """The fixed query rule of a heuristic method, or None (the method learns its queries)."""
    name = config.method.name
    if name == "no-comm":
        return NoCommunication(config.game)
    if name == "random-comm":
        return RandomCommunication(config.game, seed)
    if name == "periodic":
        return PeriodicCommunication(config.game, config.method.k)
    return None


def build_pursuer(config: PEECConfig, device="cpu", seed: int = 0, lanes: int = 1,
                  learning: bool = True) -> LearningPlayer:
    """The pursuer of ``config.method.name``, seeded with ``seed``."""
    name = config.method.name
    if name in LEARNED_BASELINES:
        module, cls = LEARNED_BASELINES[name].split(":")
        return getattr(import_module(module), cls)("pursuer", config, device, seed=seed, lanes=lanes, learning=learning)
    rule_seed = learner_seeds(seed, 4)[3]
    return ShadowPlayer("pursuer", config, device, seed, lanes, query_rule=query_rule(config, rule_seed),
                        learning=learning)


def build_players(config: PEECConfig, device="cpu", seed: int = 0, lanes: int = 1,
                  learning: bool = True) -> dict[str, LearningPlayer]:
    """The pursuer of the config's method and its SHADOW evader (seeds derived from ``seed``)."""
    pursuer_seed, evader_seed = learner_seeds(seed, 2)
    return {"pursuer": build_pursuer(config, device, pursuer_seed, lanes, learning),
            "evader": ShadowPlayer("evader", config, device, evader_seed, lanes, learning=learning)}


def policy_players(config: PEECConfig, states: dict, device="cpu", lanes: int = 1,
                   query: str | None = None) -> dict[str, LearningPlayer]:
    """A run's players acting with the weights of a policy checkpoint: ``states`` role -> that
    role's policy state (a checkpoint's ``"players"``), the players of those roles returned. A
    random-communication pursuer draws its queries from the same fixed seed every time; ``query``
    (default: the config's ``evaluation.query``) ``"sampled"`` makes a Bernoulli query policy
    sample its queries likewise."""
    players = {role: p for role, p in build_players(config, device, seed=0, lanes=lanes, learning=False).items()
               if role in states}
    for role, player in players.items():
        player.load_policy_state_dict(states[role])
        if (query or config.evaluation.query) == "sampled":
            player.query_sampling_seed = SAMPLED_QUERY_SEED
    return players


def method_label(config: PEECConfig) -> str:
    """``shadow``, ``periodic k=40``, ...: how a run's method is shown."""
    name = config.method.name
    return f"periodic k={config.method.k}" if name == "periodic" else name


def table_methods() -> list[dict]:
    """The paper's Table 1 rows: every method, periodic once per k, as config overrides."""
    rows = []
    for name in METHOD_NAMES:
        if name == "periodic":
            rows += [{"method": {"name": name, "k": k}} for k in PERIODS]
        else:
            rows.append({"method": {"name": name}})
    return rows
