"""The reference players of SPEC section 4b, by name: the yardstick a learned player is measured against.

| name | role | plays |
|---|---|---|
| ``scripted-k{K}`` | pursuer | :class:`~peecctl.core.simulation.scripted.ScriptedPursuer` (K): steers at the estimate (the last observed evader position: no opponent model) with a = clip(2 x heading error, -1, 1) and queries at t = K, 2K, ... (K = 0: never) |
| ``oracle`` | pursuer | the same steering towards the evader's *true* position; never queries, so it is never shot. Not a legal player: an upper reference of how catchable an evader is |
| ``flee`` | evader | :class:`~peecctl.core.simulation.scripted.ScriptedEvader`: turns away from the pursuer's last known position and from walls closer than 0.12 W |
| ``random-steering`` | evader | :class:`~peecctl.core.simulation.scripted.RandomSteeringEvader`: a ~ U(-1, 1) every step, from a hash of a fixed seed and its internal state |

Every one is a :class:`peecctl.core.simulation.rollout.Player`, so it plays wherever a learned player
does (``play_episodes``, the co-training loop's opponents, ``peecctl panel``).
"""

from __future__ import annotations

import numpy as np

from peecctl.core.foundation.config import GameConfig
from peecctl.core.foundation.errors import UsageError
from peecctl.core.simulation.fields import FIELD
from peecctl.core.simulation.rollout import ScriptedPlayer
from peecctl.core.simulation.scripted import RandomSteeringEvader, ScriptedEvader, ScriptedPursuer

#: The query periods k of the scripted reference pursuers (SPEC 4b); 0: never queries.
REFERENCE_KS = (0, 10, 20, 40, 100)
ORACLE = "oracle"
FLEE = "flee"
RANDOM_STEERING = "random-steering"
#: The reference evaders, in SPEC 4b's order.
REFERENCE_EVADERS = (FLEE, RANDOM_STEERING)
#: The hash seed of the random-steering evader: the same state steers the same way in every panel.
RANDOM_STEERING_SEED = 20_241_216
_SCRIPTED = "scripted-k"


class OraclePursuer(ScriptedPlayer):
    """Steers as the scripted pursuer does, but towards the evader's true position.

    ``sees_opponent`` asks :func:`peecctl.core.simulation.rollout.step_players` for the true position as
    its estimate (sigma 0) on every step; its queries are always 0, whatever the steering
    policy would ask, so it can never be shot.
    """

    sees_opponent = True

    def __init__(self, game: GameConfig | None = None):
        super().__init__(ScriptedPursuer(0, game))

    def act(self, obs, deterministic: bool):
        steer, _ = self.policy(np.atleast_2d(obs))
        return steer, np.zeros(len(steer), dtype=np.int64)


def scripted_name(k: int) -> str:
    """``scripted-k40``: the name of the scripted reference pursuer that queries every k steps."""
    return f"{_SCRIPTED}{int(k)}"


def reference_pursuer_names(ks=REFERENCE_KS) -> list[str]:
    """The scripted pursuers of ``ks``, then the oracle."""
    return [*(scripted_name(k) for k in ks), ORACLE]


def scripted_k(name: str) -> int | None:
    """k of a ``scripted-kK`` name, None for another name."""
    if name.startswith(_SCRIPTED) and name[len(_SCRIPTED):].isdigit():
        return int(name[len(_SCRIPTED):])
    return None


def is_reference(name: str) -> bool:
    return name in (ORACLE, *REFERENCE_EVADERS) or scripted_k(name) is not None


def reference_role(name: str) -> str:
    """"pursuer" or "evader"."""
    if name in REFERENCE_EVADERS:
        return "evader"
    if name == ORACLE or scripted_k(name) is not None:
        return "pursuer"
    raise UsageError(f"unknown reference player {name!r}; use scripted-kK (K >= 0), {ORACLE}, "
                     f"{', '.join(REFERENCE_EVADERS)}")


def reference_label(name: str) -> str:
    """How a report shows the player: ``scripted k=40``, ``oracle``, ``flee``, ``random steering``."""
    k = scripted_k(name)
    if k is not None:
        return f"scripted k={k}"
    return name.replace("-", " ")


def reference_player(name: str, game: GameConfig | None = None) -> ScriptedPlayer:
    """The reference player ``name`` (see the module docstring) as a rollout Player."""
    game = game or GameConfig()
    reference_role(name)  # refuses an unknown name
    k = scripted_k(name)
    if k is not None:
        return ScriptedPlayer(ScriptedPursuer(k, game))
    if name == ORACLE:
        return OraclePursuer(game)
    if name == FLEE:
        return ScriptedPlayer(ScriptedEvader())
    return ScriptedPlayer(RandomSteeringEvader(RANDOM_STEERING_SEED))


def reference_steering(role: str, game: GameConfig | None = None):
    """``obs (B, obs_dim) -> steering (B,)`` of the role's reference player: the scripted pursuer's
    pursuit of the estimate, or the flee evader (the steering of a reference warm-up, td3.warmup)."""
    if role == "pursuer":
        pursue = ScriptedPursuer(0, game)
        return lambda obs: pursue(obs)[0]
    if role == "evader":
        return ScriptedEvader()
    raise ValueError(f"role must be pursuer or evader, not {role!r}")


def reference_query(period: int, game: GameConfig | None = None):
    """``obs (..., obs_dim) -> q_ref (...)`` float: 1 where the last observation of the evader is at
    least ``period`` steps old (t - t0 >= period), else 0. The scripted pursuer's rule counted from
    the last observation instead of from t = 0 (the two agree while every query survives, up to
    one step): the target of ``ppo.imitation``."""
    max_steps = (game or GameConfig()).max_steps
    elapsed = FIELD["elapsed"]

    def rule(obs: np.ndarray) -> np.ndarray:
        steps = np.rint(np.asarray(obs)[..., elapsed] * max_steps)
        return (steps >= period).astype(np.float32)

    return rule


def parse_ks(text: str) -> tuple[int, ...]:
    """``"0,10,40"`` -> (0, 10, 40): distinct integers >= 0, in the order given."""
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    try:
        ks = tuple(int(p) for p in parts)
    except ValueError:
        raise UsageError(f"--ks {text!r}: give query periods as integers >= 0, e.g. --ks 0,10,20,40,100") from None
    if not ks or any(k < 0 for k in ks):
        raise UsageError(f"--ks {text!r}: give at least one query period, each an integer >= 0 (0: never queries)")
    if len(set(ks)) != len(ks):
        raise UsageError(f"--ks {text!r}: a period is named twice; name each once")
    return ks
