"""Held-out evaluation: a run's policies on the same N episodes for every model, one record each (SPEC 6).

The evaluation set is N episode seeds from the "evaluation" stream of one fixed evaluation
seed (``evaluation.seed``), a stream training and validation never draw from, all played in
one batch with deterministic policies (``evaluation.query = sampled`` samples a Bernoulli query
policy's q instead, from uniforms hashed from the observation). Overrides of ``game.*`` / ``rewards.*`` (e.g.
``game.shooting_radius=50``) pin a parameter for every episode; because each episode's
draws are counter-based, the other draws (start states, rho) stay the same. The set's id says
which seeds and overrides produced it, so re-running the same evaluation replaces its rows.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
import torch

from peecctl.core.analysis.trajectory import Trajectory
from peecctl.core.experiments.evalsets import EvalSetId
from peecctl.core.foundation.config import (
    PEECConfig,
    flatten,
    from_dict,
    from_stored,
    parse_override,
)
from peecctl.core.foundation.errors import UsageError
from peecctl.core.foundation.seeding import EVALUATION, episode_seeds
from peecctl.core.foundation.serialization import unpack
from peecctl.core.learning.agents.networks import autocast
from peecctl.core.learning.agents.player import LearningPlayer
from peecctl.core.learning.methods import policy_players
from peecctl.core.simulation.rollout import play_episodes
from peecctl.core.store.checkpoints import load_checkpoint

#: Sections an evaluation may override: the game and the rewards, never the learners.
EVALUATION_SECTIONS = ("game", "rewards")
#: Evaluation settings an evaluation may also change (they change the numbers, so the set id names them).
EVALUATION_KEYS = ("evaluation.amp", "evaluation.query")


def _dotted(tree: dict, prefix: str = "") -> list[str]:
    """``{"game": {"dt": 1}}`` -> ``["game.dt"]``."""
    out = []
    for key, value in tree.items():
        out += _dotted(value, f"{prefix}{key}.") if isinstance(value, dict) else [f"{prefix}{key}"]
    return out


def override_keys(text: str) -> list[str]:
    """The dotted keys one ``--set`` override names: ``"game.dt=2"`` -> ``["game.dt"]``."""
    return _dotted(parse_override(text))


def evaluation_config(run_config: PEECConfig, overrides: list[str] | tuple[str, ...] = ()) -> PEECConfig:
    """The run's config with the evaluation's ``game.*`` / ``rewards.*`` / ``evaluation.*`` overrides applied."""
    config = run_config
    for text in overrides:
        tree = parse_override(text)
        keys = _dotted(tree)
        if any(k.split(".")[0] not in EVALUATION_SECTIONS and k not in EVALUATION_KEYS for k in keys):
            allowed = ", ".join([*(s + ".*" for s in EVALUATION_SECTIONS), *EVALUATION_KEYS])
            raise UsageError(f"--set {text!r}: an evaluation may only change {allowed}")
        config = from_dict(tree, config)
    return config


def evaluation_set_id(episodes: int, eval_seed: int, run_config: PEECConfig, config: PEECConfig,
                      kind: str = "heldout") -> EvalSetId:
    """``heldout-n500-s20240601`` plus the settings of ``config`` that differ from the run's, e.g.
    ``+game.shooting_radius=50`` (and ``evaluation.*`` settings that differ from the defaults)."""
    base, new = flatten(run_config), flatten(config)
    defaults = flatten(PEECConfig())
    changed_keys = [k for k in new if k.split(".")[0] in EVALUATION_SECTIONS and new[k] != base[k]]
    changed_keys += [k for k in EVALUATION_KEYS if new[k] != defaults[k]]
    changed = []
    for key in sorted(changed_keys):
        value = new[key]
        if isinstance(value, list) and value[0] == value[1]:
            value = value[0]
        text = ",".join(f"{v:g}" for v in value) if isinstance(value, list) else (
            f"{value:g}" if isinstance(value, float) else str(value))
        changed.append(f"{key}={text}")
    return EvalSetId(kind, episodes, eval_seed, tuple(changed))


def evaluation_seeds(eval_seed: int, episodes: int) -> np.ndarray:
    """The held-out episode seeds: the same for every model evaluated with this seed."""
    return episode_seeds(eval_seed, episodes, EVALUATION)


def load_players(run_config: PEECConfig, policy_state: dict, device="cpu", query: str | None = None,
                 ) -> dict[str, LearningPlayer]:
    """The run's pursuer and evader with the weights of a policy checkpoint, one lane
    (:func:`peecctl.core.learning.methods.policy_players`)."""
    return policy_players(run_config, policy_state["players"], device, query=query)


@torch.no_grad()
def evaluate(run_config: PEECConfig, policy_state: dict, *, episodes: int | None = None,
             eval_seed: int | None = None, overrides=(), device="cpu") -> tuple[str, pd.DataFrame]:
    """Play the held-out set with a run's policies; returns (eval set id, one record per episode)."""
    episodes = run_config.evaluation.episodes if episodes is None else episodes
    eval_seed = run_config.evaluation.seed if eval_seed is None else eval_seed
    if episodes < 1:
        raise UsageError("--episodes must be at least 1")
    config = evaluation_config(run_config, overrides)
    players = load_players(run_config, policy_state, device, query=config.evaluation.query)
    seeds = evaluation_seeds(eval_seed, episodes)
    records = play_held_out(config, seeds, players["pursuer"], players["evader"], device)
    return str(evaluation_set_id(episodes, eval_seed, run_config, config)), records


def play_held_out(config: PEECConfig, seeds, pursuer, evader, device="cpu") -> pd.DataFrame:
    """``seeds`` played deterministically, with sigma series, in ``evaluation.amp``. The players
    take turns on all the torch threads: acting at once on two threads of one each (as validation
    does) was slower for 500 episodes on the 2-core EPYC (docs/performance.md)."""
    with autocast(device, config.evaluation.amp, "evaluation.amp"):
        return play_episodes(config, seeds, pursuer, evader, deterministic=True, series=True)


@torch.no_grad()
def replay_positions(run_config: PEECConfig, policy_state: dict, episodes: pd.DataFrame, device="cpu") -> pd.DataFrame:
    """Play stored episodes again (their seeds, with r_sh and rho pinned to the recorded
    values) with the policies that produced them, keeping every position: the policies are
    deterministic, so each replay is its stored episode step by step."""
    players = load_players(run_config, policy_state, device)
    pins = {"speed_ratio": episodes["speed_ratio"].to_numpy(), "shooting_radius": episodes["shooting_radius"].to_numpy()}
    return play_episodes(run_config, episodes["seed"].to_numpy(), players["pursuer"], players["evader"],
                         deterministic=True, pins=pins, positions=True)


#: What ``--checkpoint best`` ranks: the first of these keys the run's curve has.
BEST_KEYS = ("reference/score", "validation/P_win")


def best_episode(curve: pd.DataFrame, steps: Sequence[int], window: int = 1) -> int | None:
    """The checkpoint (its training episodes) that ends the ``window`` consecutive validations with the highest
    mean score (ties: the later), the score being the first of :data:`BEST_KEYS` in ``curve`` (metric rows),
    among the validations at ``steps``; a run with fewer validations: their mean, so its last. None: no score."""
    for key in BEST_KEYS:
        scores = curve[(curve["key"] == key) & curve["episode"].isin(steps)].sort_values("episode")
        if len(scores):
            break
    else:
        return None
    values, episodes = scores["value"].to_numpy(dtype=float), scores["episode"].to_numpy()
    width = min(window, len(values))
    means = np.convolve(values, np.ones(width) / width, mode="valid")  # means[j]: validations j .. j + width - 1
    last = len(means) - 1 - int(np.argmax(means[::-1]))                 # the highest, the later of ties
    return int(episodes[last + width - 1])


def choose_checkpoint(checkpoints: pd.DataFrame, curve: pd.DataFrame, which: str, window: int = 1) -> int:
    """The step (training episodes) of the policy checkpoint named by ``which``.

    ``latest``: the last one; ``best``: :func:`best_episode` over ``window`` validations (``training.best_window``;
    1: the highest validation score, ties the later); a number: the checkpoint at that many training episodes.
    """
    steps = sorted(int(s) for s in checkpoints["step"].dropna())
    if not steps:
        raise UsageError("the run has no policy checkpoint: train it first (`peecctl train`)")
    if which == "latest":
        return steps[-1]
    if which == "best":
        best = best_episode(curve, steps, window)
        return steps[-1] if best is None else best
    try:
        step = int(which)
    except ValueError:
        raise UsageError(f"--checkpoint {which!r}: use latest, best or a number of training episodes") from None
    if step not in steps:
        raise UsageError(f"--checkpoint {step}: the run has checkpoints at {', '.join(map(str, steps))}")
    return step


def stored_policy(store, run_id: str, step: int | None = None) -> tuple[PEECConfig, dict]:
    """A stored run's config (as it ran, :func:`from_stored`) and the policy state of its
    checkpoint after ``step`` training episodes (None: the latest), verified by sha256: what
    every evaluation of a run loads."""
    record = store.run(run_id)
    config = from_stored(record["config"], record.get("config_schema"))
    return config, unpack(load_checkpoint(store, run_id, step=step))


def replay_trajectories(store, run_id: str, episodes: pd.DataFrame) -> list[Trajectory]:
    """The report's example trajectories: ``episodes`` (stored records of ``run_id``) replayed
    with the policies that played them: the run's latest, or the checkpoint and query rule its
    evaluation set names."""
    eval_set = str(episodes["eval_set"].iloc[0]) if "eval_set" in episodes and len(episodes) else ""
    ident = EvalSetId.read(eval_set)
    step = ident.checkpoint if ident is not None else None
    query = ident.query if ident is not None else "greedy"
    config, state = stored_policy(store, run_id, step)
    config = from_dict({"evaluation": {"query": query}}, config)
    played = replay_positions(config, state, episodes.reset_index(drop=True))
    return [Trajectory(pursuer_xy=row["pursuer_xy"], evader_xy=row["evader_xy"],
                       query_steps=[t + 1 for t in row["query_steps"]], outcome=row["outcome"], seed=int(row["seed"]))
            for _, row in played.iterrows()]
