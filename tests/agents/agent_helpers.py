"""Helpers of the learner tests: small configs and a replay filled with numbered episodes."""

import dataclasses

import numpy as np

from peecctl.core.foundation.config import AgentConfig
from peecctl.core.learning.agents.replay import SequenceReplay


def small_config(**changes) -> AgentConfig:
    """SPEC's AgentConfig with narrow networks and fp32 updates; ``td3=``/``ppo=``/``opponent_model=``
    take dicts of changes to those sections."""
    base = AgentConfig()
    # the PyTorch-initialised query head (P(q) near 1/2, the paper's), not the default recipe's 0.05
    changes.setdefault("ppo", {}).setdefault("initial_query_probability", 0.0)
    sections = {}
    for name in ("td3", "ppo", "opponent_model"):
        if name in changes:
            sections[name] = dataclasses.replace(getattr(base, name), **changes.pop(name))
    defaults = {"hidden_dim": 32, "amp": "off"}
    defaults.update(changes)
    return dataclasses.replace(base, **defaults, **sections)


def fill(replay: SequenceReplay, steps: int, seed=0, idle_lane=None, mean_length=12):
    """Episodes of random length in every lane; obs = (episode id, step in episode, ...).

    Returns the absolute step at which each episode id ended and whether it was truncated.
    """
    rng = np.random.default_rng(seed)
    lanes = replay.lanes
    episode = np.arange(lanes, dtype=np.float32)
    t_in = np.zeros(lanes, np.float32)
    next_id = lanes
    start = np.ones(lanes, bool)
    ends = {}
    for step in range(steps):
        obs = np.zeros((lanes, replay.obs_dim), np.float32)
        obs[:, 0], obs[:, 1] = episode, t_in
        next_obs = obs.copy()
        next_obs[:, 1] += 1
        done = rng.random(lanes) < 1.0 / mean_length
        truncated = done & (rng.random(lanes) < 0.5)
        terminated = done & ~truncated
        valid = np.ones(lanes, bool)
        if idle_lane is not None:
            valid[idle_lane] = False
        replay.add(obs, rng.uniform(-1, 1, lanes), rng.normal(size=lanes), next_obs, terminated, truncated,
                   start, valid=valid)
        for lane in np.flatnonzero(done):
            ends[int(episode[lane])] = (step, bool(truncated[lane]))
        t_in += 1
        start = done.copy()
        episode = np.where(done, np.arange(next_id, next_id + lanes), episode).astype(np.float32)
        next_id += lanes
        t_in[done] = 0
    return ends
