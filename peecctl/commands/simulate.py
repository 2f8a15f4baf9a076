"""``peecctl simulate``: scripted pursuer against scripted evader, one batch, an outcome table."""

from __future__ import annotations

from typing import Annotated

import typer

from peecctl.commands._common import (
    ConfigFile,
    JsonFlag,
    SetOverrides,
    print_json,
    render,
    resolve_config,
)
from peecctl.core.experiments.simulate import outcome_summary
from peecctl.core.experiments.simulate import simulate as simulate_episodes
from peecctl.core.foundation.errors import UsageError


def simulate(
    episodes: Annotated[int, typer.Option("--episodes", "-n", help="Episodes, all played in one batch.")] = 200,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the episode seeds.")] = 0,
    query_every: Annotated[
        int, typer.Option("--query-every", help="The scripted pursuer queries every K steps (0: never).")
    ] = 30,
    config: ConfigFile = None,
    set_: SetOverrides = None,
    as_json: JsonFlag = False,
) -> None:
    """Play scripted pursuer against scripted evader and print P_win, P_shot, P_timeout."""
    if episodes < 1:
        raise UsageError("--episodes must be at least 1")
    if seed < 0:
        raise UsageError("--seed must be >= 0")
    if query_every < 0:
        raise UsageError("--query-every must be >= 0 (0 means never)")
    cfg = resolve_config(config, set_)
    records = simulate_episodes(cfg, episodes, seed, query_every)
    summary = {"seed": seed, "query_every": query_every, **outcome_summary(records)}
    if as_json:
        print_json(summary)
        return
    columns = ["episodes", "P_win", "P_shot", "P_timeout", "mean_length", "mean_queries"]
    render([summary], as_json=False, columns=columns,
           title=f"scripted pursuer (query every {query_every}) vs scripted evader, seed {seed}")
