"""The paper's ablations: which switches each one flips, its four configurations, and how a
report recognises an ablation experiment from its runs' configs.

An ablation has two switches, one per player: ``opponent-model`` flips
``agents.{pursuer,evader}.opponent_model.enabled`` (true / false), ``lstm`` flips
``agents.{pursuer,evader}.memory`` (lstm / none). Its four configurations are the paper's
"neither / pursuer only / evader only / both" (the player(s) whose switch is on).

``peecctl ablate`` builds the configurations with :func:`ablation_configs`; ``peecctl report``
calls :func:`detect_ablation` on the selected runs: they are an ablation when they share one
method and their configs differ only in one ablation's two switches (and ``training.seed``),
with at least two of its configurations present. No tag is stored: the config is the record.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from peecctl.core.foundation.config import PEECConfig, from_dict

#: The four configurations, in the paper's order (the reference of the ablation tests is the first).
CONFIGURATIONS = ("neither", "pursuer only", "evader only", "both")
#: Which player's switch is on in each configuration: (pursuer, evader).
SWITCHES: dict[str, tuple[bool, bool]] = {
    "neither": (False, False), "pursuer only": (True, False), "evader only": (False, True), "both": (True, True),
}
#: The reference configuration of an ablation report's tests (the paper's baseline: nobody has the component).
ABLATION_REFERENCE = "neither"
#: Config keys that may differ between the runs of one configuration (an ablation's, besides its
#: switches, and the report's seed groups): the seed, and how a run used the machine (its torch
#: threads; running both players' updates at once), which are not part of the recipe.
FREE_KEYS = ("training.seed", "training.torch_threads", "training.parallel_updates")


@dataclass(frozen=True)
class Ablation:
    """One ablation: its name, the pursuer's and the evader's switch keys, their on/off values."""

    name: str
    keys: tuple[str, str]
    on: Any
    off: Any
    component: str  # how the report names what is switched

    def overrides(self, configuration: str) -> dict:
        """The nested config values that make ``configuration`` (one of :data:`CONFIGURATIONS`)."""
        tree: dict = {}
        for key, on in zip(self.keys, SWITCHES[configuration], strict=True):
            node = tree
            *parents, leaf = key.split(".")
            for part in parents:
                node = node.setdefault(part, {})
            node[leaf] = self.on if on else self.off
        return tree

    def configuration_of(self, params: Mapping[str, Any]) -> str | None:
        """The configuration a flattened config is in, or None when a switch has another value."""
        state = []
        for key in self.keys:
            value = params.get(key)
            if value == self.on and type(value) is type(self.on):
                state.append(True)
            elif value == self.off and type(value) is type(self.off):
                state.append(False)
            else:
                return None
        return next(name for name, switches in SWITCHES.items() if switches == tuple(state))


ABLATIONS: dict[str, Ablation] = {
    "opponent-model": Ablation(
        "opponent-model", ("agents.pursuer.opponent_model.enabled", "agents.evader.opponent_model.enabled"),
        True, False, "opponent model"),
    "lstm": Ablation("lstm", ("agents.pursuer.memory", "agents.evader.memory"), "lstm", "none", "LSTM memory"),
}


def slug(configuration: str) -> str:
    """``"pursuer only"`` -> ``"pursuer-only"`` (the job and run name part)."""
    return configuration.replace(" ", "-")


def ablation_configs(name: str, base: PEECConfig) -> dict[str, PEECConfig]:
    """The four configurations of ablation ``name`` on top of ``base``, by configuration name."""
    ablation = ABLATIONS[name]
    return {configuration: from_dict(ablation.overrides(configuration), base) for configuration in CONFIGURATIONS}


@dataclass(frozen=True)
class DetectedAblation:
    """What :func:`detect_ablation` found: the ablation and each run's configuration."""

    ablation: Ablation
    configurations: dict[str, str]  # run id -> configuration

    def present(self) -> list[str]:
        """The configurations among the runs, in :data:`CONFIGURATIONS` order."""
        found = set(self.configurations.values())
        return [c for c in CONFIGURATIONS if c in found]


def detect_ablation(runs: Sequence[Mapping[str, Any]], params: Mapping[str, Mapping[str, Any]]) -> DetectedAblation | None:
    """The ablation the runs make up, or None.

    Args:
        runs: dicts with ``id`` and ``method``.
        params: run id -> its flattened config (dotted key -> value), as the store keeps it.

    The runs are an ablation when they share one method, every run's config is in one of the
    ablation's configurations, no other key but :data:`FREE_KEYS` differs between them, and at
    least two configurations are present.
    """
    if len(runs) < 2 or len({str(r["method"]) for r in runs}) != 1:
        return None
    configs = [params.get(r["id"], {}) for r in runs]
    if not all(configs):
        return None
    missing = object()
    keys = set().union(*configs)
    differing = {k for k in keys if len({repr(c.get(k, missing)) for c in configs}) > 1}
    for ablation in ABLATIONS.values():
        if not differing <= {*ablation.keys, *FREE_KEYS}:
            continue
        found = {r["id"]: ablation.configuration_of(c) for r, c in zip(runs, configs, strict=True)}
        if None in found.values() or len(set(found.values())) < 2:
            continue
        return DetectedAblation(ablation, found)
    return None
