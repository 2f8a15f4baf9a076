"""Speed of SHADOW's learners on this machine: per-update milliseconds (fp32 vs bf16 autocast),
acting milliseconds per batched step, and what they project for the 20,000-episode co-training.

    python benchmarks/learner_speed.py                 # the tables in docs/learners.md
    python benchmarks/learner_speed.py --quick         # fewer repeats
    python benchmarks/learner_speed.py --td3-grid      # also TD3 at other sequence lengths / burn-ins
    python benchmarks/learner_speed.py --learning-check --hidden 64 --update-every 16
                                                       # does TD3 learn the same with bf16 as with fp32?

Data are synthetic but shaped like training's: 18-float observations, episodes of about
``--mean-length`` steps per lane, SPEC's networks (hidden 256) and the config defaults. The
machine is shared and noisy: each figure is the median over ``--repeats`` timed runs, with the
best run beside it; the projection uses the medians.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import numpy as np
import torch

from peecctl.core.foundation.config import AgentConfig, GameConfig
from peecctl.core.foundation.threads import player_threads
from peecctl.core.learning.agents.networks import bf16_runs
from peecctl.core.learning.agents.opponent_model import OpponentModel
from peecctl.core.learning.agents.ppo import RecurrentPPO
from peecctl.core.learning.agents.replay import SequenceReplay
from peecctl.core.learning.agents.td3 import RecurrentTD3
from peecctl.core.simulation.game import CAPTURE, PEECGame
from peecctl.core.simulation.mediator import FIELD, OBSERVATION_DIM, Mediator
from peecctl.core.simulation.scripted import ScriptedEvader

#: the update precisions this machine runs (bf16 only where its CPU runs bf16 LSTMs)
AMPS = ("off", "bf16") if bf16_runs("cpu") else ("off",)

GAME = GameConfig()


class Timing(float):
    """Milliseconds: the median over the timed runs (the value), with their minimum beside it."""

    def __new__(cls, runs):
        self = super().__new__(cls, statistics.median(runs))
        self.best = min(runs)
        return self

    def __sub__(self, other):
        return Timing([float(self) - float(other), self.best - float(other)])


def timed(fn, repeats: int, number: int = 1) -> Timing:
    """Milliseconds of one ``fn()`` call over ``repeats`` runs of ``number`` calls (after a warm-up)."""
    fn()
    runs = []
    for _ in range(repeats):
        tic = time.perf_counter()
        for _ in range(number):
            fn()
        runs.append((time.perf_counter() - tic) / number * 1000)
    return Timing(runs)


def episode_flags(rng, steps, lanes, mean_length):
    """starts, terminated, truncated (steps, lanes) with episodes of geometric length ~mean_length."""
    done = rng.random((steps, lanes)) < 1.0 / mean_length
    truncated = done & (rng.random((steps, lanes)) < 0.1)
    starts = np.zeros((steps, lanes), bool)
    starts[0] = True
    starts[1:] = done[:-1]
    return starts, done & ~truncated, truncated


def filled_replay(rng, lanes=64, steps=2000, mean_length=300) -> SequenceReplay:
    replay = SequenceReplay(lanes, OBSERVATION_DIM, capacity=lanes * steps)
    starts, terminated, truncated = episode_flags(rng, steps, lanes, mean_length)
    obs = rng.random((lanes, OBSERVATION_DIM), dtype=np.float32)
    for t in range(steps):
        next_obs = rng.random((lanes, OBSERVATION_DIM), dtype=np.float32)
        replay.add(obs, rng.uniform(-1, 1, lanes), rng.normal(size=lanes), next_obs, terminated[t], truncated[t],
                   starts[t])
        obs = next_obs
    return replay


def td3_rows(config: AgentConfig, replay, repeats, grid: bool):
    rows = []
    settings = [(config.td3.sequence_length, config.td3.burn_in)]
    if grid:
        settings += [(16, 8), (24, 8), (32, 8), (48, 16), (64, 16)]
    for seq, burn in settings:
        for amp in AMPS:
            cfg = dataclasses.replace(config, amp=amp, td3=dataclasses.replace(config.td3, sequence_length=seq,
                                                                               burn_in=burn))
            agent = RecurrentTD3(OBSERVATION_DIM, cfg, seed=0)
            delay = cfg.td3.policy_delay
            # One cycle of policy_delay updates: policy_delay critic steps and one actor step.
            ms = timed(lambda agent=agent: agent.update(agent.sample(replay)), repeats, number=delay)
            rows.append(("TD3 update (avg over a policy-delay cycle)", f"batch {cfg.batch_size} x {burn}+{seq} steps",
                         amp, ms))
    rng = np.random.default_rng(0)
    rows.append(("TD3 replay sample", f"batch {config.batch_size} x {config.td3.burn_in}+{config.td3.sequence_length}",
                 "-", timed(lambda: replay.sample(config.batch_size, config.td3.sequence_length, config.td3.burn_in,
                                                  rng), repeats, number=20)))
    return rows


def ppo_rollout(agent: RecurrentPPO, rng, steps, lanes, mean_length):
    starts, terminated, truncated = episode_flags(rng, steps, lanes, mean_length)
    rollout = agent.new_rollout(steps)
    for t in range(steps):
        agent.reset_hidden(starts[t])
        obs = rng.random((lanes, OBSERVATION_DIM), dtype=np.float32)
        q, logp, value = agent.act(obs)
        rollout.add(obs, q, logp, value, rng.normal(size=lanes), terminated[t], truncated[t], starts[t],
                    bootstrap_value=np.zeros(lanes, np.float32))
    return rollout


def ppo_rows(config: AgentConfig, lanes, repeats, mean_length):
    rows = []
    rng = np.random.default_rng(0)
    for amp in AMPS:
        agent = RecurrentPPO(OBSERVATION_DIM, dataclasses.replace(config, amp=amp), seed=0, lanes=lanes)
        rollout = ppo_rollout(agent, rng, config.ppo.rollout_steps, lanes, mean_length)
        last = np.zeros(lanes, np.float32)
        ms = timed(lambda agent=agent, rollout=rollout, last=last: agent.update(rollout, last), max(1, repeats // 3))
        shape = f"{config.ppo.rollout_steps} x {lanes} lanes, {config.ppo.epochs} epochs x {config.ppo.minibatches} minibatches"
        rows.append(("PPO update (one rollout)", shape, amp, ms))
        with player_threads("cpu") as pool:  # as co-training runs it: half the threads each, policy and value at once
            if pool is not None:
                ms = timed(lambda agent=agent, rollout=rollout, last=last, pool=pool: agent.update(rollout, last, pool),
                           max(1, repeats // 3))
                rows.append(("PPO update, policy and value halves at once",
                             f"{shape}, {torch.get_num_threads()} thread each", amp, ms))
    return rows


def opponent_model_rows(config: AgentConfig, lanes, repeats, mean_length):
    rows = []
    rng = np.random.default_rng(0)
    steps = config.opponent_model.sequence_length
    for amp in AMPS:
        model = OpponentModel(dataclasses.replace(config, amp=amp), GAME, seed=0, lanes=lanes)
        starts, _, _ = episode_flags(rng, steps, lanes, mean_length)
        inputs = [{"last_observed": rng.uniform(0, 1000, (lanes, 3)), "elapsed": rng.integers(1, 60, lanes) * 1.0,
                   "own": rng.uniform(0, 1000, (lanes, 3))} for _ in range(steps)]
        truth = rng.uniform(0, 1000, (lanes, 2))

        def one_update(model=model, starts=starts, inputs=inputs, truth=truth):
            for t in range(steps):
                model.predict(inputs[t], starts[t])
                model.record(truth, rng.random(lanes) < 0.15)
            return model.update()

        predict_ms = timed(lambda model=model, inputs=inputs: model.predict(inputs[0]), repeats, number=20)
        ms = timed(one_update, max(1, repeats // 3)) - steps * predict_ms
        rows.append(("opponent-model update (one buffer)", f"{steps} x {lanes} lanes, "
                     f"{config.opponent_model.epochs} epoch x {config.opponent_model.minibatches} minibatches",
                     amp, ms))
    return rows


def acting_rows(config: AgentConfig, lane_counts, repeats):
    rows = []
    rng = np.random.default_rng(0)
    for lanes in lane_counts:
        obs = rng.random((lanes, OBSERVATION_DIM), dtype=np.float32)
        td3 = RecurrentTD3(OBSERVATION_DIM, config, seed=0, lanes=lanes)
        ppo = RecurrentPPO(OBSERVATION_DIM, config, seed=0, lanes=lanes)
        model = OpponentModel(config, GAME, seed=0, lanes=lanes)
        inputs = {"last_observed": rng.uniform(0, 1000, (lanes, 3)), "elapsed": np.full(lanes, 5.0),
                  "own": rng.uniform(0, 1000, (lanes, 3))}
        rows.append(("TD3 act", f"B = {lanes}", "fp32", timed(lambda td3=td3, obs=obs: td3.act(obs), repeats, 50)))
        rows.append(("PPO act", f"B = {lanes}", "fp32", timed(lambda ppo=ppo, obs=obs: ppo.act(obs), repeats, 50)))
        rows.append(("opponent-model predict", f"B = {lanes}", "fp32",
                     timed(lambda model=model, inputs=inputs: model.predict(inputs), repeats, 50)))
    return rows


def projection(config: AgentConfig, rows, lanes, episodes, mean_length, amp):
    """Seconds of learner work in a co-training of ``episodes`` episodes of ``mean_length`` steps."""
    get = {(r[0], r[1], r[2]): r[3] for r in rows}

    def find(prefix, precision, detail=None):
        for (name, det, prec), ms in get.items():
            if name.startswith(prefix) and prec == precision and (detail is None or detail in det):
                return ms
        raise KeyError(prefix)

    transitions = episodes * mean_length  # per player
    td3 = config.td3
    td3_updates = max(0, transitions - td3.warmup_steps) / td3.update_every
    default = f"{td3.burn_in}+{td3.sequence_length} steps"
    parts = {
        "TD3 updates, both players": 2 * td3_updates * find("TD3 update", amp, default) / 1000,
        "PPO updates (pursuer)": transitions / (config.ppo.rollout_steps * lanes) * find("PPO update", amp) / 1000,
        "opponent-model updates, both players": 2 * transitions / (config.opponent_model.sequence_length * lanes)
        * find("opponent-model update", amp) / 1000,
        "acting (2 TD3 + PPO + 2 opponent models)": transitions / lanes * (
            2 * find("TD3 act", "fp32", f"B = {lanes}") + find("PPO act", "fp32", f"B = {lanes}")
            + 2 * find("opponent-model predict", "fp32", f"B = {lanes}")) / 1000,
    }
    return td3_updates, parts


def learning_check(amp: str, hidden: int, memory: str, lr: float, update_every: int, steps: int, seed: int,
                   lanes: int = 64) -> dict:
    """Train a TD3 pursuer to chase a slower scripted evader, then evaluate it deterministically.

    A dense task that TD3 learns in a few thousand updates, so precisions can be compared:
    rho in [0.3, 0.8], no shooting (r_sh pinned to 1 cm), queries every 10 steps, reward =
    progress towards the evader (m / v_ref per step) + 10 on capture. Evaluation: 128
    held-out episodes, deterministic steering; the scripted pursuer reaches P_win 0.98.
    """
    game_config = dataclasses.replace(GAME, speed_ratio=(0.3, 0.8), shooting_radius=(0.01, 0.01))
    config = dataclasses.replace(AgentConfig(), amp=amp, hidden_dim=hidden, memory=memory, lr=lr,
                                 td3=dataclasses.replace(AgentConfig().td3, warmup_steps=5000,
                                                         update_every=update_every))
    agent = RecurrentTD3(OBSERVATION_DIM, config, seed=seed, lanes=lanes)
    replay = SequenceReplay(lanes, OBSERVATION_DIM, 1_000_000)
    evader = ScriptedEvader()

    def queries(obs):
        t = np.rint(obs[:, FIELD["time"]] * GAME.max_steps).astype(int)
        return (t > 0) & (t % 10 == 0)

    game = PEECGame(lanes, game_config)
    mediator = Mediator(game)
    next_seed = [10**6 * (seed + 1)]

    def start(slots):
        game.reset(np.arange(next_seed[0], next_seed[0] + len(slots)), slots)
        mediator.reset(slots)
        next_seed[0] += len(slots)

    start(np.arange(lanes))
    starts = np.ones(lanes, bool)
    agent.reset_hidden(starts)
    obs, obs_e = mediator.observations()
    transitions = updates = 0
    tic = time.perf_counter()
    for _ in range(steps):
        action = agent.act(obs, explore=True, uniform=transitions < config.td3.warmup_steps)
        before = game.distance()
        info = game.step(action, evader(obs_e), queries(obs))
        mediator.update(info)
        # the learner scales rewards by reward_scale (0.01): this adds 1 per v_ref of progress
        reward = np.where(info.active, (before - info.distance) / GAME.reference_speed * 100
                          + 1000.0 * (info.outcome == CAPTURE), 0.0)
        next_obs, next_obs_e = mediator.observations()
        replay.add(obs, action, reward, next_obs, info.terminated, info.truncated, starts, valid=info.active)
        transitions += int(info.active.sum())
        ended = np.flatnonzero(info.terminated | info.truncated)
        starts = np.zeros(lanes, bool)
        if len(ended):
            start(ended)
            starts[ended] = True
            agent.reset_hidden(starts)
            next_obs, next_obs_e = mediator.observations()
        obs, obs_e = next_obs, next_obs_e
        if transitions >= config.td3.warmup_steps:
            for _ in range((transitions - config.td3.warmup_steps) // update_every - updates):
                agent.update(agent.sample(replay))
                updates += 1
    episodes = 128
    game = PEECGame(episodes, game_config)
    game.reset(np.arange(episodes) + 99_000_000)
    mediator = Mediator(game)
    mediator.reset()
    agent.reset_hidden(np.ones(episodes, bool))
    obs, obs_e = mediator.observations()
    while not game.done.all():
        info = game.step(agent.act(obs, explore=False), evader(obs_e), queries(obs))
        mediator.update(info)
        obs, obs_e = mediator.observations()
    return {"amp": amp, "updates": updates, "P_win": float(np.mean(game.outcome == CAPTURE)),
            "mean_length": float(game.step_count.mean()), "seconds": time.perf_counter() - tic}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--quick", action="store_true", help="3 repeats")
    parser.add_argument("--td3-grid", action="store_true", help="TD3 at several sequence lengths and burn-ins")
    parser.add_argument("--lanes", type=int, default=256, help="parallel episodes of the projection")
    parser.add_argument("--episodes", type=int, default=20_000)
    parser.add_argument("--mean-length", type=int, default=300, help="mean episode length (steps)")
    parser.add_argument("--learning-check", action="store_true", help="TD3 chase task, bf16 vs fp32")
    parser.add_argument("--hidden", type=int, default=64, help="learning check: hidden width")
    parser.add_argument("--memory", default="lstm", help="learning check: lstm or none")
    parser.add_argument("--lr", type=float, default=1e-3, help="learning check: learning rate")
    parser.add_argument("--update-every", type=int, default=16, help="learning check: transitions per update")
    parser.add_argument("--steps", type=int, default=1500, help="learning check: batched steps of 64 lanes")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.learning_check:
        print("| precision | updates | P_win (128 held-out) | mean length | seconds |\n|---|---|---|---|---|")
        for amp in reversed(AMPS):
            r = learning_check(amp, args.hidden, args.memory, args.lr, args.update_every, args.steps, args.seed)
            print(f"| {amp} | {r['updates']} | {r['P_win']:.3f} | {r['mean_length']:.0f} | {r['seconds']:.0f} |",
                  flush=True)
        return
    repeats = 3 if args.quick else args.repeats
    config = AgentConfig()
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, hidden {config.hidden_dim}, "
          f"batch {config.batch_size}; median of {repeats} runs\n")

    rows = td3_rows(config, filled_replay(rng, mean_length=args.mean_length), repeats, args.td3_grid)
    rows += ppo_rows(config, args.lanes, repeats, args.mean_length)
    rows += opponent_model_rows(config, args.lanes, repeats, args.mean_length)
    rows += acting_rows(config, (64, 256, 512), repeats)
    print("| what | shape | precision | ms (median) | ms (best) |\n|---|---|---|---|---|")
    for name, detail, amp, ms in rows:
        print(f"| {name} | {detail} | {amp} | {ms:.2f} | {ms.best:.2f} |")

    for amp in AMPS:
        updates, parts = projection(config, rows, args.lanes, args.episodes, args.mean_length, amp)
        print(f"\nProjection, updates {amp}: {args.episodes} episodes x {args.mean_length} steps, "
              f"B = {args.lanes}, td3.update_every = {config.td3.update_every} "
              f"({updates:,.0f} TD3 updates per player)")
        print("| part | seconds |\n|---|---|")
        for part, seconds in parts.items():
            print(f"| {part} | {seconds:,.0f} |")
        print(f"| **learners in all** | **{sum(parts.values()):,.0f}** |")


if __name__ == "__main__":
    main()
