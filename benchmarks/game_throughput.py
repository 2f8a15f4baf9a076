"""Game steps per second of the batched PEEC game against a Python loop over the Gymnasium view.

    python benchmarks/game_throughput.py [--seconds 2] [--json]

Runs on one core (BLAS threads pinned to 1; the game itself is single-threaded NumPy).
Each measurement steps the game with random steering and a query on 3% of steps, resets the
episodes that end (the reset cost is included), and counts one game step per running episode;
the "step only" rows measure the step alone (no episode ends, no queries).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from peecctl.core.foundation.config import GameConfig  # noqa: E402
from peecctl.core.simulation.envs import PEECPursuerEnv  # noqa: E402
from peecctl.core.simulation.game import PEECGame  # noqa: E402


def batched_steps_per_second(batch: int, seconds: float, resets: bool = True) -> float:
    """With ``resets=False`` no episode ends (capture radius 1 mm, no time limit, no queries):
    the cost of the step alone."""
    rng = np.random.default_rng(0)
    game = PEECGame(batch) if resets else PEECGame(
        batch, dataclasses.replace(GameConfig(), capture_radius=1e-3, horizon=1e12))
    game.reset(np.arange(batch))
    next_seed = batch
    steers = rng.uniform(-1, 1, (64, 2, batch))
    queries = (rng.random((64, batch)) < 0.03) & resets
    steps, k = 0, 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(16):
            info = game.step(steers[k % 64, 0], steers[k % 64, 1], queries[k % 64])
            steps += int(info.active.sum())
            ended = np.flatnonzero(game.done)
            if len(ended):
                game.reset(np.arange(next_seed, next_seed + len(ended)), ended)
                next_seed += len(ended)
            k += 1
    return steps / (time.perf_counter() - start)


def gym_loop_steps_per_second(seconds: float) -> float:
    """One PEECPursuerEnv stepped from Python (its default scripted evader included)."""
    rng = np.random.default_rng(0)
    env = PEECPursuerEnv(evader_policy=lambda obs: np.zeros(1))
    env.reset(seed=0)
    actions = [(np.array([a], np.float32), int(q)) for a, q in zip(rng.uniform(-1, 1, 256), rng.random(256) < 0.03, strict=True)]
    steps = 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, terminated, truncated, _ = env.step(actions[steps % 256])
        steps += 1
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    loop = gym_loop_steps_per_second(args.seconds)
    rows = [{"form": "Gymnasium view, Python loop (B=1)", "batch": 1, "steps_per_s": loop, "vs_loop": 1.0}]
    for batch in (1, 64, 1024, 4096, 16384):
        for resets, form in ((True, "PEECGame, ended episodes reset"), (False, "PEECGame, step only")):
            rate = batched_steps_per_second(batch, args.seconds, resets)
            rows.append({"form": form, "batch": batch, "steps_per_s": rate, "vs_loop": rate / loop})
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'form':<36} {'B':>6} {'steps/s':>14} {'x loop':>8}")
    for r in rows:
        print(f"{r['form']:<36} {r['batch']:>6} {r['steps_per_s']:>14,.0f} {r['vs_loop']:>8.1f}")


if __name__ == "__main__":
    main()
