"""Where the co-training time goes: cProfile over a stretch of training with the default config.

    python benchmarks/profile_training.py [--steps 400] [--threads 2] [--set key=value ...]

Runs ``--steps`` batched steps of ``CoTraining`` (all lanes; the warm-up is skipped by
default so that every update runs: ``--keep-warmup`` keeps it) under cProfile and prints
the cumulative time of the acting and update entry points, per learner.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time

import torch

from peecctl.core.foundation.config import load_config
from peecctl.core.learning.training import CoTraining

ENTRY_POINTS = {
    "acting: step_players (game, mediator, every act and estimate)": "rollout.py:.*\\(step_players\\)",
    "  TD3 act": "td3.py:.*\\(act\\)",
    "  PPO act": "ppo.py:.*\\(act\\)",
    "  opponent model predict": "opponent_model.py:.*\\(predict\\)",
    "  game step": "game.py:.*\\(step\\)",
    "experience: observe (replay, rollout)": "shadow.py:.*\\(observe\\)",
    "TD3 update (both players)": "td3.py:.*\\(update\\)",
    "TD3 replay sample": "replay.py:.*\\(sample\\)",
    "PPO update": "ppo.py:.*\\(update\\)",
    "opponent model update": "opponent_model.py:.*\\(update\\)",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--keep-warmup", action="store_true")
    parser.add_argument("--set", action="append", default=[], dest="overrides")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    overrides = list(args.overrides)
    if not args.keep_warmup:
        overrides += ["agents.pursuer.td3.warmup_steps=0", "agents.evader.td3.warmup_steps=0"]
    trainer = CoTraining(load_config(None, overrides))
    profiler = cProfile.Profile()
    tic = time.perf_counter()
    profiler.enable()
    for _ in range(args.steps):
        trainer.step()
    profiler.disable()
    wall = time.perf_counter() - tic
    stats = pstats.Stats(profiler)
    print(f"{args.steps} steps x {trainer.lanes} lanes = {trainer.transitions} transitions, "
          f"{trainer.episodes_done} episodes finished, {wall:.1f} s ({trainer.transitions / wall:,.0f} transitions/s), "
          f"{args.threads} torch threads")
    import re
    for label, pattern in ENTRY_POINTS.items():
        total = sum(v[3] for k, v in stats.stats.items() if re.search(pattern, f"{k[0]}:{k[1]}({k[2]})"))
        print(f"{label:<66} {total:8.2f} s  {100 * total / wall:5.1f} %")


if __name__ == "__main__":
    main()
