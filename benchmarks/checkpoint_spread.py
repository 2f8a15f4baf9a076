"""How much a run's players move between its last checkpoints, and what `--checkpoint best` picks (issue 34).

    python benchmarks/checkpoint_spread.py --db runs.db RUN [RUN ...] [--checkpoints 17000,18000,19000,20000]
        [--episodes 500] [--average N] [--json]

For each run: the panel (``peecctl panel RUN --checkpoint N``'s library; cells are stored in the
store and reused) at each listed checkpoint (default: the last four validations) and at
``--checkpoint best``; one row each with the learned pursuer's P_win against its own evader,
flee and random steering, the P_win its evader concedes to scripted k = 0 and k = 100 and to
flee's best, and the spans (max - min) over the listed checkpoints. The issue's stability target
is the span of P_win against random steering (at most 0.10).

``--average N``: the rows of the weight-averaged policy instead, the elementwise mean of the
stored checkpoints of the N validations that end at each listed one: what
``training.policy_average = N`` would have stored there for a run whose learning does not meet its
own checkpoints (no past lanes: the learners never see the average). Played here on the same
held-out seeds, not stored; no "best" row.
"""

from __future__ import annotations

import argparse
import json


def panel_row(store, run_id: str, checkpoint: str, episodes: int) -> dict:
    from peecctl.core.experiments.crossplay import crossplay_runs
    from peecctl.core.experiments.panel import analyze_panel, collect_panel

    infos = crossplay_runs(store, [run_id], checkpoint, command="the panel")
    config = infos[0].config
    played = collect_panel(store, infos, ks=(0, 10, 20, 40, 100), episodes=episodes,
                           eval_seed=config.evaluation.seed, checkpoint=checkpoint)
    result = analyze_panel(played)
    wins = result.metrics["P_win"]
    evaders = [e.label for e in played.evaders]
    pursuers = [p.label for p in played.pursuers]
    row = {"checkpoint": checkpoint, "episode": infos[0].checkpoint,
           "own": wins[0][0].value, "flee": wins[0][evaders.index("flee")].value,
           "random": wins[0][evaders.index("random steering")].value}
    for k in (0, 100):
        row[f"conceded_k{k}"] = wins[pursuers.index(f"scripted k={k}")][0].value
    return row


def averaged_row(store, run_id: str, step: int, steps: list[int], window: int, episodes: int) -> dict:
    import torch

    from peecctl.core.experiments.evaluation import (
        evaluation_seeds,
        load_players,
        play_held_out,
        stored_policy,
    )
    from peecctl.core.learning.averaging import average_states
    from peecctl.core.simulation.reference import reference_player

    ending = steps[: steps.index(step) + 1][-window:]
    loaded = [stored_policy(store, run_id, s) for s in ending]
    config = loaded[-1][0]
    state = {"players": average_states([s["players"] for _, s in loaded])}
    seeds = evaluation_seeds(config.evaluation.seed, episodes)

    def p_win(pursuer, evader) -> float:
        learned = load_players(config, state)
        pursuer = learned["pursuer"] if pursuer is None else reference_player(pursuer, config.game)
        evader = learned["evader"] if evader is None else reference_player(evader, config.game)
        with torch.no_grad():
            records = play_held_out(config, seeds, pursuer, evader)
        return float((records["outcome"] == "capture").mean())

    return {"checkpoint": f"mean of {ending[0]}..{step}", "episode": step, "own": p_win(None, None),
            "flee": p_win(None, "flee"), "random": p_win(None, "random-steering"),
            "conceded_k0": p_win("scripted-k0", None), "conceded_k100": p_win("scripted-k100", None)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--db", default="runs.db")
    parser.add_argument("--checkpoints", default=None,
                        help="training episodes, comma-separated, each the nearest stored checkpoint (default: the last 4)")
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--average", type=int, default=1, help="rows of the mean of this many checkpoints")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    from peecctl.core.store import Store

    store = Store(args.db)
    out = []
    for name in args.runs:
        run_id = store.resolve_run(name)
        steps = sorted(int(s) for s in store.artifacts(run_id, kind="checkpoint")["step"].dropna())
        # each listed episode count names the stored checkpoint nearest to it (validations land a few
        # episodes past their multiple: 17,001 for 17,000)
        chosen = ([min(steps, key=lambda s, c=int(c): abs(s - c)) for c in args.checkpoints.split(",")]
                  if args.checkpoints else steps[-4:])
        if args.average > 1:
            rows = [averaged_row(store, run_id, c, steps, args.average, args.episodes) for c in chosen]
            best = None
        else:
            rows = [panel_row(store, run_id, str(c), args.episodes) for c in chosen]
            best = panel_row(store, run_id, "best", args.episodes)
        spans = {key: max(r[key] for r in rows) - min(r[key] for r in rows)
                 for key in ("own", "flee", "random", "conceded_k0", "conceded_k100")}
        out.append({"run": run_id, "name": name, "rows": rows, "best": best, "spans": spans})
    if args.json:
        print(json.dumps(out, indent=2))
        return
    for run in out:
        print(f"\n{run['name']} ({run['run']}): P_win own / flee / random; conceded to k=0 / k=100")
        for row in [*run["rows"], *([run["best"]] if run["best"] else [])]:
            label = f"best = {row['episode']}" if row["checkpoint"] == "best" else str(row["checkpoint"])
            print(f"  {label:>20}: {row['own']:.3f} / {row['flee']:.3f} / {row['random']:.3f}; "
                  f"{row['conceded_k0']:.3f} / {row['conceded_k100']:.3f}")
        s = run["spans"]
        print(f"  {'span':>20}: {s['own']:.3f} / {s['flee']:.3f} / {s['random']:.3f}; "
              f"{s['conceded_k0']:.3f} / {s['conceded_k100']:.3f}")


if __name__ == "__main__":
    main()
