"""Game steps per second of the Gymnasium vector views (default scripted opponent) and of the game alone.

    taskset -c 1 python benchmarks/vector_env_throughput.py [--seconds 1] [--repeats 5] [--json]
        [--forms game,pursuer,evader,mediator]
    taskset -c 1 python benchmarks/vector_env_throughput.py --profile pursuer --batch 4096

Rows (the median of ``--repeats`` timings of ``--seconds`` each, one core: BLAS/OpenMP threads
pinned to 1; pin the process to a core with ``taskset``):

- ``PEECGame.step``: the game alone, random steering, queries on 3% of steps, ended episodes
  reset in their slots (as ``benchmarks/game_throughput.py``'s "ended episodes reset" rows);
- ``pursuer view`` / ``evader view``: ``gym.make_vec(id, num_envs=B,
  vectorization_mode="vector_entry_point")`` with its default scripted opponent (the flee
  evader, the pursuer querying every 30 steps), stepped with random actions (the pursuer
  view's queries on 3% of steps); autoreset in NEXT_STEP mode, so a step that restarts an
  episode is not a game step of it and is not counted;
- ``Mediator``: one ``update`` and one ``observations`` (with both players' estimates, as in
  training) per step of a game of B episodes, in microseconds per step, at the small batches
  training uses (B = 64 ... 512).

``--profile VIEW`` prints a cProfile of the view instead (the functions by own time).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import statistics
import time

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from game_throughput import batched_steps_per_second  # noqa: E402  (benchmarks/, beside this file)

from peecctl.core.simulation.envs import EVADER_ID, PURSUER_ID  # noqa: E402  (importing it registers the ids)
from peecctl.core.simulation.game import PEECGame  # noqa: E402
from peecctl.core.simulation.mediator import Mediator, OpponentEstimate  # noqa: E402

VIEW_BATCHES = (1024, 4096, 16384)
MEDIATOR_BATCHES = (64, 256, 512)
QUERY_RATE = 0.03
_ACTIONS = 64  # distinct random actions, cycled


def game_rate(batch: int, seconds: float) -> float:
    """Game steps/s of ``PEECGame.step`` with the ended episodes reset in their slots."""
    return batched_steps_per_second(batch, seconds, resets=True)


def make_view(view: str, batch: int):
    """The vector view and a list of random actions for it."""
    env = gym.make_vec(PURSUER_ID if view == "pursuer" else EVADER_ID, num_envs=batch,
                       vectorization_mode="vector_entry_point")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    steers = rng.uniform(-1, 1, (_ACTIONS, batch, 1)).astype(np.float32)
    if view == "pursuer":
        queries = (rng.random((_ACTIONS, batch)) < QUERY_RATE).astype(np.int64)
        return env, list(zip(steers, queries, strict=True))
    return env, list(steers)


def view_rate(view: str, batch: int, seconds: float) -> float:
    """Game steps/s through the vector view: every slot steps except the ones restarting."""
    env, actions = make_view(view, batch)
    restarting = 0
    steps, k = 0, 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(16):
            _, _, terminated, truncated, _ = env.step(actions[k % _ACTIONS])
            steps += batch - restarting
            restarting = int(np.count_nonzero(terminated | truncated))
            k += 1
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def mediator_us(batch: int, seconds: float) -> float:
    """Microseconds of one ``Mediator.update`` + ``observations`` (both estimates given) per step."""
    rng = np.random.default_rng(0)
    game = PEECGame(batch)
    game.reset(np.arange(batch))
    mediator = Mediator(game)
    mediator.reset()
    steers = rng.uniform(-1, 1, (_ACTIONS, 2, batch))
    queries = rng.random((_ACTIONS, batch)) < QUERY_RATE
    infos = []
    for k in range(_ACTIONS):  # step infos of a running game (the game itself is not timed)
        infos.append(game.step(steers[k, 0], steers[k, 1], queries[k]))
    estimate_p = OpponentEstimate(rng.uniform(0, 1000, (batch, 2)), rng.uniform(0, 100, batch))
    estimate_e = OpponentEstimate(rng.uniform(0, 1000, (batch, 2)), rng.uniform(0, 100, batch))
    calls, k = 0, 0
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(16):
            mediator.update(infos[k % _ACTIONS])
            mediator.observations(estimate_p, estimate_e)
            k += 1
        calls += 16
    return 1e6 * (time.perf_counter() - start) / calls


def median_of(repeats: int, measure, *args) -> tuple[float, list[float]]:
    values = [measure(*args) for _ in range(repeats)]
    return statistics.median(values), values


def profile(view: str, batch: int, seconds: float) -> None:
    env, actions = make_view(view, batch)
    profiler = cProfile.Profile()
    k = 0
    start = time.perf_counter()
    profiler.enable()
    while time.perf_counter() - start < seconds:
        env.step(actions[k % _ACTIONS])
        k += 1
    profiler.disable()
    print(f"{view} view, B = {batch}: {k} steps in {time.perf_counter() - start:.2f} s")
    pstats.Stats(profiler).sort_stats("tottime").print_stats(25)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="time per timing")
    parser.add_argument("--repeats", type=int, default=5, help="timings per row (the median is reported)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--profile", choices=("pursuer", "evader"), help="print a cProfile of this view instead")
    parser.add_argument("--batch", type=int, default=4096, help="B for --profile")
    parser.add_argument("--forms", default="game,pursuer,evader,mediator",
                        help="which rows, comma-separated: game, pursuer, evader, mediator")
    args = parser.parse_args()
    if args.profile:
        profile(args.profile, args.batch, max(args.seconds, 3.0))
        return
    forms = set(args.forms.split(","))
    rows = []
    for batch in VIEW_BATCHES:
        for key, form, measure, extra in (("game", "PEECGame.step", game_rate, ()),
                                          ("pursuer", "pursuer view", view_rate, ("pursuer",)),
                                          ("evader", "evader view", view_rate, ("evader",))):
            if key not in forms:
                continue
            median, values = median_of(args.repeats, measure, *extra, batch, args.seconds)
            rows.append({"form": form, "batch": batch, "unit": "game steps/s", "median": median, "values": values})
    for batch in MEDIATOR_BATCHES if "mediator" in forms else ():
        median, values = median_of(args.repeats, mediator_us, batch, args.seconds)
        rows.append({"form": "Mediator update + observations", "batch": batch, "unit": "us/step",
                     "median": median, "values": values})
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print(f"{'form':<32} {'B':>6} {'median':>12}  unit  (all timings)")
    for r in rows:
        spread = ", ".join(f"{v:,.0f}" if r["unit"] != "us/step" else f"{v:.1f}" for v in r["values"])
        value = f"{r['median']:,.0f}" if r["unit"] != "us/step" else f"{r['median']:.1f}"
        print(f"{r['form']:<32} {r['batch']:>6} {value:>12}  {r['unit']}  ({spread})")


if __name__ == "__main__":
    main()
