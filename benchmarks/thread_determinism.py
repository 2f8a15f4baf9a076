"""Does the torch thread count change what training learns? Train the same short co-training
twice, with 1 and with 2 torch threads, and compare the policies tensor by tensor.

    python benchmarks/thread_determinism.py                    # SPEC's sizes: 256 lanes, hidden 256
    python benchmarks/thread_determinism.py --profile quick    # the quick profile's sizes

The run is short (``--episodes`` in as many parallel lanes, ``--horizon`` steps, early TD3 and
PPO updates) so that it takes minutes; what it shows is whether the two thread counts give
bit-identical networks. Result in docs/experiments.md ("Thread count and reproducibility").
"""

from __future__ import annotations

import argparse

import torch

from peecctl.commands.train import profile_file
from peecctl.core.foundation.config import load_config
from peecctl.core.learning.training import CoTraining, MemorySink


def train(threads: int, overrides: list[str], profile: str | None) -> dict:
    torch.set_num_threads(threads)
    config = load_config(profile_file(profile) if profile else None, overrides)
    trainer = CoTraining(config, "cpu")
    trainer.run(MemorySink())
    return trainer.policy_state_dict()


def tensors(tree, path: str = ""):
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from tensors(value, f"{path}.{key}" if path else str(key))
    elif isinstance(tree, torch.Tensor):
        yield path, tree


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=256, help="training episodes, all in parallel lanes")
    parser.add_argument("--horizon", type=float, default=200.0, help="episode horizon T (s)")
    parser.add_argument("--profile", default=None, help="a shipped preset, e.g. quick")
    args = parser.parse_args()
    overrides = [f"training.episodes={args.episodes}", f"training.parallel_episodes={args.episodes}",
                 "training.validate_every=100000", f"game.horizon={args.horizon}",
                 "agents.pursuer.ppo.rollout_steps=64",
                 *[f"agents.{p}.td3.{k}" for p in ("pursuer", "evader") for k in ("warmup_steps=500", "update_every=64")]]
    one, two = (dict(tensors(train(t, overrides, args.profile))) for t in (1, 2))
    differing = [(name, (one[name].float() - two[name].float()).abs().max().item())
                 for name in one if not torch.equal(one[name], two[name])]
    print(f"{len(one)} tensors compared; {len(differing)} differ between 1 and 2 torch threads")
    for name, gap in sorted(differing, key=lambda x: -x[1]):
        print(f"  {name}: max |difference| {gap:.3g}")


if __name__ == "__main__":
    main()
