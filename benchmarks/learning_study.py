"""The learning study (issue 13, docs/learning.md): learning recipes at fixed CPU budgets, scored by the panel.

    python benchmarks/learning_study.py --db study.db --budget 3 --seeds 0,1,2 [--recipes A,B,...]
        [--workers 2] [--panel-episodes 500] [--out study-3m.md] [--list]

For every recipe (a base profile plus ``--set`` overrides, :data:`RECIPES`) and seed, one run
is trained into the store ``--db`` until its process has used ``--budget`` CPU minutes
(``time.process_time``, all its threads; one torch thread per run, ``--workers`` runs at a
time, one per core), then validated and checkpointed where it stopped: a run's budget is
CPU time, not episodes, so its episode count is whatever the recipe reached (recorded with
the run; a budgeted run is not reproducible to the episode, the recipe and seed are).
Then each run is scored with ``peecctl panel``'s library on ``--panel-episodes`` held-out
episodes (the cells are stored in the same store and reused), and one markdown row per
recipe is printed: the learned pursuer's P_win against its own evader, flee and random
steering (mean over seeds, and per seed), its S_P and C_ratio, the learned evader's
concessions to scripted k = 0 / 40 / 100, the pooled verdicts, episodes reached and CPU
minutes. A run already in the store (by name) is not trained again.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass

#: Everything the recipes share: the quick profile's sizes unless a recipe says otherwise.
FEATURES_P = "agents.pursuer.features=bearing,distance,shot_probability,wall_ahead"
FEATURES_E = "agents.evader.features=bearing,distance,wall_ahead"
REF_WARMUP = ["agents.pursuer.td3.warmup=reference", "agents.evader.td3.warmup=reference",
              "agents.pursuer.td3.warmup_steps=20000", "agents.evader.td3.warmup_steps=20000"]
Q05 = "agents.pursuer.ppo.initial_query_probability=0.05"
ALL_REFERENCE = "training.opponents.reference_episodes=1000000"
SHAPING = ["agents.pursuer.distance_shaping=300", "agents.evader.distance_shaping=300"]
LOW_ENTROPY = "agents.pursuer.ppo.entropy_coef=0.001"
NO_ENTROPY = "agents.pursuer.ppo.entropy_coef=0"
PPO_EPOCHS_8 = "agents.pursuer.ppo.epochs=8"
INFO_100 = "agents.pursuer.information_shaping=100"
INFO_300 = "agents.pursuer.information_shaping=300"
INFO_10 = "agents.pursuer.information_shaping=10"
INFO_30 = "agents.pursuer.information_shaping=30"
IMITATE_P = "agents.pursuer.td3.imitation=0.4"
IMITATE_P2 = "agents.pursuer.td3.imitation=2"
SHAPING_E = "agents.evader.distance_shaping=300"
TANH = "agents.pursuer.ppo.activation=tanh"
BALANCE = "agents.pursuer.ppo.imitation_balance=true"
PPO_4X = ("agents.pursuer.ppo.epochs=4", "agents.pursuer.ppo.minibatches=8")
HALF_REFERENCE = ["training.opponents.reference_episodes=200", "training.opponents.reference_fraction=0.5"]


#: With ``paper_base`` (the default) a recipe's profile is laid over ``--profile paper``, so every
#: recipe field starts at the paper's value whatever today's defaults are, and the warm-up is the
#: quick profile's as it was while the study ran (5,000 transitions): each row stays what it says.
#: (parallel_updates as then too; with the study's one torch thread it changes nothing.)
STUDY_BASE = ("agents.pursuer.td3.warmup_steps=5000", "agents.evader.td3.warmup_steps=5000",
              "training.parallel_updates=true")
#: Every recipe also gets the quick profile's query and evader fields as they were before 2026-12-18, so each
#: row reproduces with today's profile (``quick-ppo4x-eimitate-tanh``: imitation 5, ppo.lr 3e-3, 4 epochs of 8
#: minibatches, the evader's td3.imitation 0.4, ppo.activation tanh).
QUICK_AS_STUDIED = ("agents.pursuer.ppo.imitation=0", "agents.pursuer.ppo.lr=0.0003", "agents.pursuer.ppo.epochs=2",
                      "agents.pursuer.ppo.minibatches=4", "agents.evader.td3.imitation=0",
                      "agents.pursuer.ppo.activation=relu")
#: ... and the quick profile's query fields of 2026-12-18 (``default-qimitate5-qlr3e-3``), for the rows built on it.
QUICK_QUERY = ("agents.pursuer.ppo.imitation=5", "agents.pursuer.ppo.lr=0.003")
#: The evening's quick profile over QUICK_AS_STUDIED (``quick-ppo4x-eimitate``), for the rows built on it.
QUICK_EIMITATE = (*QUICK_QUERY, *PPO_4X, "agents.evader.td3.imitation=0.4")


@dataclass(frozen=True)
class Recipe:
    """``profile`` (over the paper profile and :data:`STUDY_BASE` unless ``paper_base`` is False) + ``overrides``."""

    name: str
    what: str
    profile: str | None
    overrides: tuple[str, ...]
    paper_base: bool = True


RECIPES = {r.name: r for r in (
    Recipe("quick-paper", "the quick profile with the paper's recipe (no features, P(q) 0.5, uniform warm-up, co-trained "
           "from the start)", "quick", ()),
    Recipe("default", "`--profile quick` as it was before 2026-12-18 (the defaults the study chose: "
           "references-imitate-eshaped)",
           "quick", (), paper_base=False),
    Recipe("default-shot900", "default + the pursuer's learners see -1,000 when shot (SPEC's -100 plus shot_penalty "
           "900; payoffs keep -100)", "quick", ("agents.pursuer.shot_penalty=900",), paper_base=False),
    Recipe("default-shot900-info30", "default-shot900 + information shaping c = 30", "quick",
           ("agents.pursuer.shot_penalty=900", INFO_30), paper_base=False),
    Recipe("default-qimitate1", "default + ppo.imitation 1: the query policy's PPO loss + BCE to the rule 'ask once the "
           "last observation is 100 steps old' (kickstarting)", "quick", ("agents.pursuer.ppo.imitation=1",),
           paper_base=False),
    Recipe("default-qimitate1-q01", "default-qimitate1 with initial query probability 0.01 (0.05): the last observation "
           "reaches 100 steps old in 37 % of the stretches between queries at the start (0.6 % at 0.05), so the rule's "
           "'ask' targets are common",
           "quick", ("agents.pursuer.ppo.imitation=1", "agents.pursuer.ppo.initial_query_probability=0.01"),
           paper_base=False),
    Recipe("default-qimitate5", "default + ppo.imitation 5", "quick", ("agents.pursuer.ppo.imitation=5",),
           paper_base=False),
    Recipe("default-qimitate5-q01", "default-qimitate5 with initial query probability 0.01", "quick",
           ("agents.pursuer.ppo.imitation=5", "agents.pursuer.ppo.initial_query_probability=0.01"), paper_base=False),
    Recipe("default-qlr3e-3", "default + the query PPO's own learning rate 3e-3 (ppo.lr; the player's lr 3e-4)",
           "quick", ("agents.pursuer.ppo.lr=0.003",), paper_base=False),
    Recipe("default-qimitate5-qlr3e-3", "default-qimitate5 + ppo.lr 3e-3", "quick",
           ("agents.pursuer.ppo.imitation=5", "agents.pursuer.ppo.lr=0.003"), paper_base=False),
    Recipe("default-qimitate20-qlr3e-3", "default-qimitate5-qlr3e-3 with ppo.imitation 20", "quick",
           ("agents.pursuer.ppo.imitation=20", "agents.pursuer.ppo.lr=0.003"), paper_base=False),
    Recipe("default-qimitate5-qlr3e-3-ent0", "default-qimitate5-qlr3e-3 without the PPO entropy bonus (0.01)", "quick",
           ("agents.pursuer.ppo.imitation=5", "agents.pursuer.ppo.lr=0.003", NO_ENTROPY), paper_base=False),
    Recipe("quick-reach", "the quick profile of 2026-12-18 (default-qimitate5-qlr3e-3) + the pursuer's derived feature "
           "evader_reach (v_e (t - t0) / W: the observation's age in a unit 0.8 to 31 times finer than (t - t0) / T, by the evader's speed)",
           "quick", (*QUICK_QUERY, FEATURES_P + ",evader_reach"), paper_base=False),
    Recipe("quick-reach-both", "quick-reach + evader_reach for the evader too", "quick",
           (*QUICK_QUERY, FEATURES_P + ",evader_reach", FEATURES_E + ",evader_reach"), paper_base=False),
    Recipe("quick-tanh", "the quick profile of 2026-12-18 with tanh in place of ReLU in the query policy's and its value "
           "network's heads (ppo.activation): in 2 of 3 quick-reach seeds every ReLU unit of the policy head had died, "
           "a constant P(q = 1)", "quick", (*QUICK_QUERY, TANH), paper_base=False),
    Recipe("quick-reach-tanh", "quick-reach + ppo.activation tanh", "quick",
           (*QUICK_QUERY, FEATURES_P + ",evader_reach", TANH), paper_base=False),
    Recipe("quick-balanced", "the quick profile of 2026-12-18 with class-balanced imitation (ppo.imitation_balance): the "
           "rule's rare 'ask' targets weigh as much as its 'wait' targets; the tanh and ReLU rows collapsed to one "
           "P(q = 1) near the 'ask' targets' rate", "quick", (*QUICK_QUERY, BALANCE), paper_base=False),
    Recipe("quick-reach-balanced", "quick-reach + ppo.imitation_balance", "quick",
           (*QUICK_QUERY, FEATURES_P + ",evader_reach", BALANCE), paper_base=False),
    Recipe("quick-ppo4x", "the quick profile of 2026-12-18 with 4 PPO epochs of 8 minibatches per rollout (2 of 4): four "
           "times the query policy's optimiser steps (it makes ~120 updates in the whole quick budget; its output bias "
           "stayed within 0.1 of its start in every row above)", "quick", (*QUICK_QUERY, *PPO_4X), paper_base=False),
    Recipe("quick-ppo4x-balanced", "quick-ppo4x + ppo.imitation_balance", "quick",
           (*QUICK_QUERY, *PPO_4X, BALANCE), paper_base=False),
    Recipe("quick-ppo4x-eimitate", "quick-ppo4x (the evening's `--profile quick` at 3 CPU minutes) + TD3+BC imitation of the "
           "flee steering in the evader's actor loss (agents.evader.td3.imitation 0.4, the pursuer's weight; today's profile since)", "quick",
           QUICK_EIMITATE, paper_base=False),
    Recipe("quick-ppo4x-eimitate-tanh", "quick-ppo4x-eimitate with tanh in the query policy's and its value "
           "network's heads (ppo.activation; today's `--profile quick`): the ReLU head died in 4 of 9 quick runs",
           "quick", (*QUICK_EIMITATE, "agents.pursuer.ppo.activation=tanh"),
           paper_base=False),
    Recipe("quick-ppo4x-eimitate1", "quick-ppo4x-eimitate with weight 1", "quick",
           (*QUICK_QUERY, *PPO_4X, "agents.evader.td3.imitation=1"), paper_base=False),
    Recipe("quick-ppo4x-eimitate-k0ref", "quick-ppo4x-eimitate with the evader's reference lanes against scripted "
           "k = 0 instead of k = 40 (training.opponents.reference_pursuer)", "quick",
           (*QUICK_EIMITATE, "training.opponents.reference_pursuer=scripted-k0"),
           paper_base=False),
    Recipe("quick-ppo4x-eimitate-mixref", "quick-ppo4x-eimitate with the evader's reference lanes split between "
           "scripted k = 0 and k = 40, lane by lane", "quick",
           (*QUICK_EIMITATE, "training.opponents.reference_pursuer=scripted-k0,scripted-k40"), paper_base=False),
    Recipe("features", "+ derived features (pursuer: bearing, distance, shot probability, wall ahead; evader: bearing, "
           "distance, wall ahead)", "quick", (FEATURES_P, FEATURES_E)),
    Recipe("features-q05", "+ initial query probability 0.05", "quick", (FEATURES_P, FEATURES_E, Q05)),
    Recipe("features-q05-warm", "+ reference warm-up (20,000 transitions)", "quick",
           (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP)),
    Recipe("references", "features, q 0.05, reference warm-up; every lane meets a reference player (pursuer vs random "
           "steering, scripted k=40 vs evader) the whole run", "quick",
           (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP, ALL_REFERENCE)),
    Recipe("references-shaped", "references + distance shaping k = 300 for both learners", "quick",
           (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP, ALL_REFERENCE, *SHAPING)),
    Recipe("references-shaped-ent", "references-shaped + PPO entropy coefficient 0.001 (0.01)", "quick",
           (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP, ALL_REFERENCE, *SHAPING, LOW_ENTROPY)),
    Recipe("references-shaped-ent0-ep8", "references-shaped, no PPO entropy bonus, 8 PPO epochs per rollout (2)",
           "quick", (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP, ALL_REFERENCE, *SHAPING, NO_ENTROPY, PPO_EPOCHS_8)),
    Recipe("references-shaped-ent0-ep8-q10", "references-shaped-ent0-ep8 with initial query probability 0.1", "quick",
           (FEATURES_P, FEATURES_E, "agents.pursuer.ppo.initial_query_probability=0.1", *REF_WARMUP, ALL_REFERENCE,
            *SHAPING, NO_ENTROPY, PPO_EPOCHS_8)),
    Recipe("references-info100", "references + information shaping c = 100 for the pursuer (a survived query at "
           "e = 300 m pays +30)", "quick", (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP, ALL_REFERENCE, INFO_100)),
    Recipe("references-info300", "references + information shaping c = 300", "quick",
           (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP, ALL_REFERENCE, INFO_300)),
    Recipe("references-info10", "references + information shaping c = 10", "quick",
           (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP, ALL_REFERENCE, INFO_10)),
    Recipe("references-info30", "references + information shaping c = 30", "quick",
           (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP, ALL_REFERENCE, INFO_30)),
    Recipe("references-shaped-ent-info30", "references-shaped-ent + information shaping c = 30", "quick",
           (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP, ALL_REFERENCE, *SHAPING, LOW_ENTROPY, INFO_30)),
    Recipe("references-shaped-ent-info100", "references-shaped-ent + information shaping c = 100", "quick",
           (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP, ALL_REFERENCE, *SHAPING, LOW_ENTROPY, INFO_100)),
    Recipe("references-imitate", "references + TD3+BC imitation of the scripted pursuer's steering (0.4, TD3+BC's "
           "alpha 2.5) in the pursuer's actor loss", "quick", (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP, ALL_REFERENCE,
                                                           IMITATE_P)),
    Recipe("references-imitate-eshaped", "references-imitate + distance shaping k = 300 for the evader only", "quick",
           (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP, ALL_REFERENCE, IMITATE_P, SHAPING_E)),
    Recipe("references-imitate2-eshaped", "references-imitate-eshaped with imitation weight 2", "quick",
           (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP, ALL_REFERENCE, IMITATE_P2, SHAPING_E)),
    Recipe("half-reference-shaped-ent", "as references-shaped-ent, but only the first 200 episodes against reference "
           "players, then half the lanes against them and half co-trained", "quick",
           (FEATURES_P, FEATURES_E, Q05, *REF_WARMUP, *HALF_REFERENCE, *SHAPING, LOW_ENTROPY)),
)}


def budget_name(recipe: str, budget: float, seed: int) -> str:
    return f"{recipe}-{budget:g}m-s{seed}"


def recipe_config(recipe: Recipe, seed: int):
    """The config one run of ``recipe`` trains with (its episodes unbounded: the budget is CPU time)."""
    from peecctl.commands.train import profile_file
    from peecctl.core.foundation.config import load_config

    base = load_config(profile_file("paper")) if recipe.paper_base else None
    if recipe.profile:
        base = load_config(profile_file(recipe.profile), base=base)
    overrides = [*(STUDY_BASE if recipe.paper_base else ()), *QUICK_AS_STUDIED, *recipe.overrides]
    return load_config(None, [*overrides, f"training.seed={seed}", "training.episodes=1000000",
                              "training.torch_threads=1"], base=base)


def train_budgeted(db: str, recipe: Recipe, seed: int, budget_min: float, experiment: str) -> str:
    """Train one run until its process has used ``budget_min`` CPU minutes; returns its id."""
    import torch

    from peecctl.core.learning.training import CoTraining
    from peecctl.core.store import Store

    torch.set_num_threads(1)
    config = recipe_config(recipe, seed)
    store = Store(db)
    name = budget_name(recipe.name, budget_min, seed)
    trainer = CoTraining(config)
    start = time.process_time()
    with store.start_run(config.method.name, config=config, experiment=experiment, name=name) as run:
        trainer.validate_untrained(run)
        while not run.should_stop and time.process_time() - start < budget_min * 60:
            trainer.step()
            if trainer.validation_due:
                run.log_metrics(trainer.validate())
                trainer.save(run)
        cpu = time.process_time() - start
        rows = trainer.validate()  # the policies where the budget ran out
        rows.append({"key": "study/cpu_s", "step": trainer.transitions, "episode": trainer.episodes_done,
                     "value": cpu})
        run.log_metrics(rows)
        trainer.save(run)
    print(f"{name}: {trainer.episodes_done} episodes in {cpu / 60:.2f} CPU min", file=sys.stderr, flush=True)
    return run.id


def _worker(args) -> str:
    return train_budgeted(*args)


def score(store, run_ids: list[str], episodes: int) -> dict:
    """The panel of each run (alone with the reference players), as plain numbers."""
    from peecctl.core.experiments.crossplay import crossplay_runs
    from peecctl.core.experiments.panel import analyze_panel, collect_panel

    out = {}
    for run_id in run_ids:
        runs = crossplay_runs(store, [run_id], "latest", command="the study")
        config = runs[0].config
        result = analyze_panel(collect_panel(store, runs, episodes=episodes, eval_seed=config.evaluation.seed))
        panel = result.panel
        p = {e.label if not e.learned else "own": j for j, e in enumerate(panel.evaders)}
        q = {x.label: i for i, x in enumerate(panel.pursuers)}
        win = result.metrics["P_win"]
        curve = store.metrics(run_id, key="study/cpu_s")
        out[run_id] = {
            "own": win[0][p["own"]].value, "flee": win[0][p["flee"]].value, "random": win[0][p["random steering"]].value,
            "S_P": result.metrics["S_P"][0][p["own"]].value, "C_ratio": result.metrics["C_ratio"][0][p["own"]].value,
            "P_shot": result.metrics["P_shot"][0][p["own"]].value,
            "k0": win[q["scripted k=0"]][p["own"]].value, "k40": win[q["scripted k=40"]][p["own"]].value,
            "k100": win[q["scripted k=100"]][p["own"]].value,
            "verdicts": [v.sentence() for v in result.verdicts],
            "beats": [None if v.beats is None else v.beats["reference"] for v in result.verdicts],
            "episodes": int(curve["episode"].iloc[-1]) if len(curve) else None,
            "cpu_min": float(curve["value"].iloc[-1]) / 60 if len(curve) else None,
        }
    return out


def _mean(values):
    values = [v for v in values if v is not None]
    return sum(values) / len(values) if values else float("nan")


def table(rows: dict[str, list[dict]], budget: float) -> str:
    head = ("| recipe | what it changes | P_win vs own / flee / random (mean; per seed) | S_P | C_ratio | P_shot | "
            "evader conceded to k=0 / 40 / 100 | strongest beaten (pursuer; evader) | episodes | CPU min |")
    lines = [f"Budget {budget:g} CPU minutes per run.", "", head, "|" + "---|" * 10]
    for name, scores in rows.items():
        recipe = RECIPES[name]

        def triple(keys, scores=scores):
            mean = " / ".join(f"{_mean([s[k] for s in scores]):.3f}" for k in keys)
            per = "; ".join(" / ".join(f"{s[k]:.2f}" for k in keys) for s in scores)
            return f"{mean} ({per})"

        beats = "; ".join(f"{s['beats'][0] or '-'}, {s['beats'][1] or '-'}" for s in scores)
        lines.append(f"| `{name}` | {recipe.what} | {triple(['own', 'flee', 'random'])} | "
                     f"{_mean([s['S_P'] for s in scores]):.2f} | {_mean([s['C_ratio'] for s in scores]):.3f} | "
                     f"{_mean([s['P_shot'] for s in scores]):.3f} | {triple(['k0', 'k40', 'k100'])} | {beats} | "
                     f"{_mean([s['episodes'] for s in scores]):.0f} | {_mean([s['cpu_min'] for s in scores]):.2f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", default="study.db")
    parser.add_argument("--budget", type=float, default=3.0, help="CPU minutes per run")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--recipes", default=",".join(RECIPES))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--panel-episodes", type=int, default=500)
    parser.add_argument("--experiment", default="learning-study")
    parser.add_argument("--out", default=None)
    parser.add_argument("--list", action="store_true", help="print the recipes and exit")
    args = parser.parse_args()
    if args.list:
        for recipe in RECIPES.values():
            print(f"{recipe.name}: {recipe.what}\n    profile {recipe.profile}, --set {' --set '.join(recipe.overrides)}")
        return
    from peecctl.core.store import Store

    names = [n.strip() for n in args.recipes.split(",") if n.strip()]
    unknown = [n for n in names if n not in RECIPES]
    if unknown:
        sys.exit(f"unknown recipes {unknown}; see --list")
    seeds = [int(s) for s in args.seeds.split(",")]
    store = Store(args.db)
    have = {}
    if len(store.runs()):
        frame = store.runs()
        have = {str(r["name"]): str(r["id"]) for _, r in frame.iterrows() if r["status"] == "FINISHED"}
    todo = [(args.db, RECIPES[n], s, args.budget, args.experiment) for n in names for s in seeds
            if budget_name(n, args.budget, s) not in have]
    if todo:
        with mp.get_context("spawn").Pool(args.workers) as pool:
            for run_id in pool.imap_unordered(_worker, todo):
                print(f"trained {run_id}", file=sys.stderr, flush=True)
    frame = store.runs()
    have = {str(r["name"]): str(r["id"]) for _, r in frame.iterrows() if r["status"] == "FINISHED"}
    rows = {}
    for name in names:
        ids = [have[budget_name(name, args.budget, s)] for s in seeds]
        scores = score(store, ids, args.panel_episodes)
        rows[name] = [scores[i] for i in ids]
    text = table(rows, args.budget)
    print(text)
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            f.write(text)


if __name__ == "__main__":
    main()
