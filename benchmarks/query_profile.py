"""P(q = 1) of a run's query policy by the age of its last observation (t - t0), on held-out episodes.

    python benchmarks/query_profile.py --db study.db --run RUN [--evader random-steering] [--episodes 100]
        [--query greedy|sampled]

Plays ``--episodes`` held-out episodes (evaluation seed 1, not the panel's) of the run's latest
pursuer against a reference evader (or ``--evader own``: its co-trained evader), deterministic as
in ``peecctl eval`` (``--query sampled``: q drawn from P(q = 1), as ``--set
evaluation.query=sampled`` does), and prints the outcome rates and, per band of t - t0, how many
steps fell there and the query policy's mean and largest P(q = 1). The greedy decision asks where
P(q = 1) > 0.5, so a policy whose P(q = 1) rises with t - t0 but stays below 0.5 asks during
training (sampled q) and never in evaluation (docs/recipe.md). It also counts the units of the
policy head's hidden layer that pass a gradient on some step (ReLU: positive; tanh: not saturated):
where none does, P(q = 1) is a constant.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from peecctl.core.experiments.evaluation import evaluation_seeds, load_players, stored_policy
from peecctl.core.simulation.fields import FIELD
from peecctl.core.simulation.reference import REFERENCE_EVADERS, reference_player
from peecctl.core.simulation.rollout import play_episodes
from peecctl.core.store import Store

BANDS = ((0, 20), (20, 50), (50, 100), (100, 150), (150, 300), (300, 1001))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--db", required=True)
    parser.add_argument("--run", required=True)
    parser.add_argument("--evader", default="random-steering", choices=(*REFERENCE_EVADERS, "own"))
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--query", default="greedy", choices=("greedy", "sampled"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    store = Store(args.db)
    run_id = store.resolve_run(args.run)
    config, state = stored_policy(store, run_id)
    players = load_players(config, state, query=args.query)
    pursuer = players["pursuer"]
    query = pursuer.query
    elapsed, probability = [], []
    decide = query.decide

    def recording_decide(obs, uniforms=None):
        with torch.no_grad():
            logits, _ = query.policy(torch.as_tensor(np.asarray(obs, np.float32))[None], query.hidden[0])
        elapsed.append(np.rint(np.asarray(obs)[:, FIELD["elapsed"]] * config.game.max_steps))
        probability.append(torch.sigmoid(logits[0, :, 0].float()).numpy())
        return decide(obs, uniforms)

    query.decide = recording_decide
    activation = query.policy.head[1]  # the nonlinearity between the head's two linear layers
    live = torch.zeros(query.policy.head[0].out_features, dtype=torch.bool)

    def record_units(module, inputs, out):
        # a unit passes a gradient where ReLU's output is positive, or tanh's is not saturated
        passing = out > 0 if isinstance(module, torch.nn.ReLU) else out.abs() < 0.99
        live.logical_or_(passing.reshape(-1, passing.shape[-1]).any(dim=0))

    activation.register_forward_hook(record_units)
    evader = players["evader"] if args.evader == "own" else reference_player(args.evader, config.game)
    with torch.no_grad():
        records = play_episodes(config, evaluation_seeds(1, args.episodes), pursuer, evader)
    age, p = np.concatenate(elapsed), np.concatenate(probability)
    outcome = records["outcome"]
    print(f"run {args.run} against {args.evader}, {args.episodes} episodes, {args.query} queries: P_win "
          f"{(outcome == 'capture').mean():.3f}, P_shot {(outcome == 'shot').mean():.3f}, C_ratio "
          f"{(records['queries'] / records['length']).mean():.4f}")
    dead = " (none: P(q = 1) is the last layer's bias, the same in every state)" if not live.any() else ""
    print(f"units of the policy head that pass a gradient on some step ({type(activation).__name__}): "
          f"{int(live.sum())} of {len(live)}{dead}")
    print("| t - t0 (steps) | steps | mean P(q = 1) | largest P(q = 1) |\n|---|---|---|---|")
    for low, high in BANDS:
        band = (age >= low) & (age < high)
        if band.any():
            print(f"| {low}-{high - 1} | {int(band.sum())} | {p[band].mean():.3f} | {p[band].max():.3f} |")


if __name__ == "__main__":
    main()
