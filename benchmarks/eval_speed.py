"""Time ``evaluate`` (the held-out set, one batch) for full-size or trained networks.

    python benchmarks/eval_speed.py [--episodes 500] [--threads 2] [--amp off|bf16] [--hidden 256]
        [--no-compact | --compact-fraction F] [--floor] [--players-at-once]
    python benchmarks/eval_speed.py --db runs.db --run RUN      # a trained run's latest checkpoint

Without --run the networks are freshly initialised at the given width; their episodes end
earlier or later than a trained run's, so the step count is printed with the time.

The players take turns on all the threads (``evaluation.play_held_out``); with 2 or more
threads ``--players-at-once`` times them acting at once on two threads of half the threads each
(``threads.player_pool``, as validation in training does).

``--floor`` also prints the time the acting networks' matrix products alone need for the
episodes played (every episode's steps, no finished lane computed: the ideal compaction),
at the rate this machine multiplies a (lanes x (in + hidden)) by ((in + hidden) x 4 hidden)
matrix, measured here, in fp32 (or bf16 under autocast with ``--amp bf16``).
"""

from __future__ import annotations

import argparse
import time

import torch

from peecctl.core.experiments.evaluation import evaluate
from peecctl.core.foundation.config import from_dict, load_config
from peecctl.core.learning.methods import build_players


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
    parser.add_argument("--compact-fraction", type=float, help="drop finished episodes once this share of the batch "
                        "has finished (default: rollout.COMPACT_FRACTION)")
    parser.add_argument("--floor", action="store_true", help="also print the matrix products' floor (see above)")
    parser.add_argument("--players-at-once", action="store_true",
                        help="the players act at once on two threads of half the threads each")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    import peecctl.core.simulation.rollout as rollout

    if args.players_at_once:
        import peecctl.core.experiments.evaluation as evaluation
        from peecctl.core.foundation.threads import player_pool

        pool, play = player_pool("cpu"), rollout.play_episodes
        evaluation.play_episodes = lambda *a, **k: play(*a, **k, pool=pool)

    if args.no_compact:
        rollout.COMPACT_MIN_LANES = 10**9
    if args.compact_fraction is not None:
        rollout.COMPACT_FRACTION = args.compact_fraction
    if args.run:
        from peecctl.core.experiments.evaluation import stored_policy
        from peecctl.core.store import Store

        store = Store(args.db)
        config, state = stored_policy(store, store.resolve_run(args.run))
    else:
        config = load_config(None, [f"agents.{p}.hidden_dim={args.hidden}" for p in ("pursuer", "evader")])
        players = build_players(config, learning=False)
        state = {"players": {role: p.policy_state_dict() for role, p in players.items()}}
    config = from_dict({"evaluation": {"amp": args.amp}}, config)
    for _ in range(args.repeat):
        tic = time.perf_counter()
        _, records = evaluate(config, state, episodes=args.episodes)
        seconds = time.perf_counter() - tic
        print(f"episodes {args.episodes} threads {args.threads} amp {args.amp} compact {not args.no_compact} players "
              f"{'at once' if args.players_at_once else 'taking turns'} hidden "
              f"{config.agents.pursuer.hidden_dim}: {seconds:.2f} s; steps of the batch {records['length'].max()}, "
              f"mean length {records['length'].mean():.0f}, P_win {(records['outcome'] == 'capture').mean():.3f}, "
              f"P_shot {(records['outcome'] == 'shot').mean():.3f}")
    if args.floor:
        flops = flops_per_lane_step(config, state)
        rate = matmul_rate(args.episodes, config.agents.pursuer.hidden_dim, args.amp)
        lane_steps = int(records["length"].sum())
        print(f"floor: {lane_steps} lane-steps x {flops / 1e6:.2f} MFLOP (the acting networks' products) at "
              f"{rate / 1e9:.0f} GFLOP/s = {lane_steps * flops / rate:.2f} s")


def flops_per_lane_step(config, state) -> float:
    """Multiply-add FLOPs of every acting network for one lane and step: each LSTM's gates
    2 x 4H x (in + H) and each linear layer 2 x in x out."""
    players = build_players(config, learning=False)
    total = 0.0
    for role, player in players.items():
        player.load_policy_state_dict(state["players"][role])
        for name, module in player.modules.items():
            for net in player.acting_networks[name]:
                for layer in getattr(module, net).modules():
                    if isinstance(layer, torch.nn.LSTM):
                        total += 2 * 4 * layer.hidden_size * (layer.input_size + layer.hidden_size)
                    elif isinstance(layer, torch.nn.Linear):
                        total += 2 * layer.in_features * layer.out_features
    return total


def matmul_rate(lanes: int, hidden: int, amp: str, inputs: int = 30, repeat: int = 100, rounds: int = 5) -> float:
    """FLOP/s of a (lanes x (inputs + hidden)) @ ((inputs + hidden) x 4 hidden) product on this
    machine: the best of ``rounds`` rounds of ``repeat`` products (the floor is a best case)."""
    a, b = torch.randn(lanes, inputs + hidden), torch.randn(inputs + hidden, 4 * hidden)
    best = float("inf")
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp == "bf16"):
        for _ in range(20):
            a @ b
        for _ in range(rounds):
            tic = time.perf_counter()
            for _ in range(repeat):
                a @ b
            best = min(best, (time.perf_counter() - tic) / repeat)
    return 2 * lanes * (inputs + hidden) * 4 * hidden / best


if __name__ == "__main__":
    main()
