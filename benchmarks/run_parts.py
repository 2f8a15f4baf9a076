"""Where a training run's time goes, on a short budget, and what that projects for the full one.

    python benchmarks/run_parts.py [--episodes 1000] [--profile quick] [--threads 0] [--set key=value ...]
        [--full 20000] [--json]

Trains the run ``peecctl train shadow`` would (the default recipe, or ``--profile``), for
``--episodes`` episodes, in memory (no store), exactly as the command trains it: the same
config, threads (``training.torch_threads``; ``--threads N`` pins them) and validations. It
prints the seconds of each part the run records (its ``time/*`` rows: acting, experience,
learning, validation), the rest (checkpoints, bookkeeping), and a projection to ``--full``
episodes (default: the config's ``training.episodes``):

- acting, experience and learning per training episode from the stretch after the first
  validation (the TD3 warm-up and the first updates' start-up are in the first stretch), times
  the episodes still to play;
- validation per validation (the untrained one and every later one play the same seeds), times
  the validations of the full run;
- the rest in proportion to the validations (each writes two checkpoints).

Episode lengths change as the players learn, so the projection is a yardstick, not a forecast:
on the AVX-512 bf16 EPYC on 2026-12-21 it projected 53 min from 1,000 default episodes, and the
whole run on the same host took 55 min 17 s (acting 685 s, learning 1,480 s, validation 817 s).
Judge a change with it in minutes (before and after, back to back, on one machine), with the unit
costs it prints beside it (acting and learning per 1,000 transitions, seconds per validation);
the full run's own ``time/*`` rows are the measurement.
"""

from __future__ import annotations

import argparse
import json
import time
from importlib import resources
from pathlib import Path

import torch

from peecctl.core.foundation.config import from_dict, load_config
from peecctl.core.foundation.threads import torch_threads
from peecctl.core.learning.training import CoTraining, MemorySink

PARTS = ("acting", "experience", "learning", "validation")


def cpu_kind() -> str:
    """The CPU's name and whether it runs bf16 LSTMs (what decides ``amp = auto``)."""
    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    name = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name")), "?")
    return f"{name}, {'avx512_bf16' if 'avx512_bf16' in info else 'no avx512_bf16'}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--profile", choices=("quick", "paper"))
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: as peecctl train chooses)")
    parser.add_argument("--set", action="append", default=[], dest="overrides")
    parser.add_argument("--full", type=int, help="the budget to project to (default: training.episodes)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    base = load_config(Path(str(resources.files("peecctl") / "profiles" / f"{args.profile}.toml"))) if args.profile else None
    config = load_config(None, args.overrides, base=base)
    full = args.full or config.training.episodes
    config = from_dict({"training": {"episodes": args.episodes}}, config)
    threads = args.threads or torch_threads(config.training.torch_threads)[0]
    torch.set_num_threads(threads)

    tic = time.perf_counter()
    trainer = CoTraining(config)
    sink = MemorySink()
    trainer.run(sink)
    wall = time.perf_counter() - tic

    timings = [r for r in sink.rows if r["key"].startswith("time/") and r["key"].count("/") == 1]
    at = sorted({r["episode"] for r in timings})
    if len(at) < 2:
        raise SystemExit(f"--episodes {args.episodes} gives {len(at)} validation(s): give at least two "
                         f"validations' worth (training.validate_every = {config.training.validate_every})")

    def part(name: str, episode: int) -> float:
        return next((r["value"] for r in timings if r["key"] == f"time/{name}_s" and r["episode"] == episode), 0.0)

    first, last = at[0], at[-1]
    measured = {name: part(name, last) for name in PARTS}
    measured["rest"] = wall - sum(measured.values())
    validations = trainer.validations + 1  # and the untrained one
    full_validations = -(-full // config.training.validate_every) + 1
    projected = {name: part(name, first) + (part(name, last) - part(name, first)) / (last - first) * (full - first)
                 for name in ("acting", "experience", "learning")}
    projected["validation"] = measured["validation"] / validations * full_validations
    projected["rest"] = measured["rest"] / validations * full_validations
    result = {
        "cpu": cpu_kind(), "torch_threads": threads, "amp": config.evaluation.amp,
        "episodes": trainer.episodes_done, "validations": validations, "wall_s": round(wall, 1),
        "measured_s": {k: round(v, 1) for k, v in measured.items()},
        "full_episodes": full, "projected_s": {k: round(v, 1) for k, v in projected.items()},
        "projected_total_s": round(sum(projected.values()), 1),
        "transitions": trainer.transitions,
        "per_1000_transitions_s": {name: round(1000 * measured[name] / trainer.transitions, 4)
                                   for name in ("acting", "experience", "learning")},
        "per_validation_s": round(measured["validation"] / validations, 2),
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(f"{result['cpu']}; {threads} torch thread(s); {trainer.episodes_done} episodes, {validations} validations "
          f"(with the untrained one), {wall:.1f} s")
    total = sum(projected.values())
    print(f"{'part':<12} {'measured s':>11} {'share':>6}   {'projected to ' + format(full, ',') + ' episodes':>30}")
    for name in (*PARTS, "rest"):
        print(f"{name:<12} {measured[name]:>11.1f} {100 * measured[name] / wall:>5.1f}%   "
              f"{projected[name]:>22.0f} s {100 * projected[name] / total:>5.1f}%")
    print(f"{'total':<12} {wall:>11.1f} {100.0:>5.1f}%   {total:>22.0f} s = {total / 60:.1f} min")
    unit = result["per_1000_transitions_s"]
    print(f"per 1,000 transitions ({trainer.transitions:,} in all): acting {unit['acting']:.3f} s, experience "
          f"{unit['experience']:.3f} s, learning {unit['learning']:.3f} s; {result['per_validation_s']:.2f} s per "
          f"validation of {config.training.validation_episodes} episodes")


if __name__ == "__main__":
    main()
