"""Scripted pursuer against scripted evader: the episodes of ``peecctl simulate`` and their summary."""

from __future__ import annotations

import pandas as pd

from peecctl.core.analysis.metrics import compute_metrics
from peecctl.core.foundation.config import PEECConfig
from peecctl.core.foundation.seeding import SIMULATION, episode_seeds
from peecctl.core.simulation.rollout import ScriptedPlayer, play_episodes
from peecctl.core.simulation.scripted import ScriptedEvader, ScriptedPursuer


def simulate(config: PEECConfig, episodes: int, seed: int, query_every: int) -> pd.DataFrame:
    """``episodes`` scripted episodes in one batch; one record per episode (see ``play_episodes``)."""
    seeds = episode_seeds(seed, episodes, SIMULATION)
    pursuer = ScriptedPlayer(ScriptedPursuer(query_every, config.game))
    evader = ScriptedPlayer(ScriptedEvader())
    return play_episodes(config, seeds, pursuer, evader)


def outcome_summary(episodes: pd.DataFrame) -> dict:
    """P_win, P_shot, P_timeout (as ``metrics.compute_metrics``), mean length and queries."""
    metrics = compute_metrics(episodes)
    return {
        "episodes": int(len(episodes)),
        **{name: metrics[name].value for name in ("P_win", "P_shot", "P_timeout")},
        "mean_length": float(episodes["length"].mean()),
        "mean_queries": float(episodes["queries"].mean()),
    }
