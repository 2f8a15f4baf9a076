"""Time ``evaluate`` (the held-out set, one batch) for full-size or trained networks.

    python benchmarks/eval_speed.py [--episodes 500] [--threads 2] [--amp off|bf16] [--hidden 256] [--no-compact]
    python benchmarks/eval_speed.py --db runs.db --run RUN      # a trained run's latest checkpoint

Without --run the networks are freshly initialised at the given width; their episodes end
earlier or later than a trained run's, so the step count is printed with the time.
"""

from __future__ import annotations

import argparse
import time

import torch

from peecctl.core.config import from_dict, load_config
from peecctl.core.evaluation import evaluate
from peecctl.core.methods import build_players


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--amp", choices=("off", "bf16"), default="off")
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--db")
    parser.add_argument("--run")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--no-compact", action="store_true", help="keep finished episodes in the batch")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.no_compact:
        import peecctl.core.rollout as rollout

        rollout.COMPACT_MIN_LANES = 10**9
    if args.run:
        from peecctl.core.serialization import unpack
        from peecctl.core.store import Store
        from peecctl.core.store.checkpoints import load_checkpoint

        store = Store(args.db)
        run_id = store.resolve_run(args.run)
        config = from_dict(store.run(run_id)["config"])
        state = unpack(load_checkpoint(store, run_id))
    else:
        config = load_config(None, [f"agents.{p}.hidden_dim={args.hidden}" for p in ("pursuer", "evader")])
        players = build_players(config, learning=False)
        state = {"players": {role: p.policy_state_dict() for role, p in players.items()}}
    config = from_dict({"evaluation": {"amp": args.amp}}, config)
    for _ in range(args.repeat):
        tic = time.perf_counter()
        _, records = evaluate(config, state, episodes=args.episodes)
        seconds = time.perf_counter() - tic
        print(f"episodes {args.episodes} threads {args.threads} amp {args.amp} compact {not args.no_compact} hidden "
              f"{config.agents.pursuer.hidden_dim}: {seconds:.2f} s; steps of the batch {records['length'].max()}, "
              f"mean length {records['length'].mean():.0f}, P_win {(records['outcome'] == 'capture').mean():.3f}, "
              f"P_shot {(records['outcome'] == 'shot').mean():.3f}")


if __name__ == "__main__":
    main()
