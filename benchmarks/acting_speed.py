"""The acting part of a training step alone, with the learners on their own lanes and on every lane.

    python benchmarks/acting_speed.py [--steps 300] [--rounds 3] [--threads 2] [--set key=value ...]

Builds the run ``peecctl train shadow`` would (the default recipe, SPEC's sizes: 256 lanes, where
each learner plays half the lanes against a reference player) with no update due (TD3 and the
opponent model never full, PPO's rollout long enough, no warm-up) and times the ``acting`` phase
of ``--steps`` training steps (``CoTraining.phase_seconds``: both players' acting and opponent
estimates, the game, the Mediator), ``--rounds`` times in turn:

- ``own lanes``: as training acts, each learner's networks on the lanes it plays
  (``LearningPlayer.on_lanes``, ``networks.step_on_lanes``);
- ``every lane``: the learners compute every lane, as before 2026-12-21.

The two alternate in one process, so a noisy host slows both alike; the numbers each gives are
the same (tests/test_lanes.py).
"""

from __future__ import annotations

import argparse
import contextlib
import time

import torch

from peecctl.core.foundation.config import load_config
from peecctl.core.learning.training import CoTraining

NO_UPDATES = [*(f"agents.{p}.{k}" for p in ("pursuer", "evader") for k in (
    "td3.update_every=1000000000", "td3.warmup_steps=0", "opponent_model.sequence_length=1000")),
    "agents.pursuer.ppo.rollout_steps=1000"]


def acting_seconds(config, steps: int, every_lane: bool) -> float:
    """Seconds of acting over ``steps`` steps after 20 steps of start-up."""
    trainer = CoTraining(config)
    if every_lane:
        for player in trainer.players.values():
            player.on_lanes = lambda lanes: contextlib.nullcontext()
    for _ in range(20):
        trainer.step()
    before = trainer.phase_seconds["acting"]
    for _ in range(steps):
        trainer.step()
    return trainer.phase_seconds["acting"] - before


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--set", action="append", default=[], dest="overrides")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = load_config(None, [*NO_UPDATES, *args.overrides])
    if args.steps + 20 > 1000:
        raise SystemExit("--steps at most 980 (the rollouts hold 1,000 steps)")
    times: dict[str, list[float]] = {"own lanes": [], "every lane": []}
    tic = time.perf_counter()
    for _ in range(args.rounds):
        for name in times:
            times[name].append(acting_seconds(config, args.steps, every_lane=name == "every lane"))
    print(f"{args.steps} steps x {config.training.parallel_episodes} lanes, {args.threads} torch threads, "
          f"{args.rounds} rounds in turn ({time.perf_counter() - tic:.0f} s in all)")
    for name, values in times.items():
        print(f"{name:<11} acting {min(values):6.2f} s best, {sorted(values)[len(values) // 2]:6.2f} s median "
              f"({', '.join(f'{v:.2f}' for v in values)})")
    print(f"own lanes / every lane (medians): {sorted(times['own lanes'])[args.rounds // 2] / sorted(times['every lane'])[args.rounds // 2]:.2f}")


if __name__ == "__main__":
    main()
