"""The fields of a player's internal state (SPEC section 3), by name, and their bounds.

The Mediator (:mod:`peecctl.core.simulation.mediator`) builds them; derived features
(:mod:`peecctl.core.simulation.features`) are appended after them.
"""

from __future__ import annotations

import numpy as np

from peecctl.core.foundation.config import GameConfig

#: The internal state, one float per name, in this order (SPEC section 3).
OBSERVATION_FIELDS = (
    "own_x",            # x / W
    "own_y",            # y / H
    "own_cos_psi",
    "own_sin_psi",
    "opponent_x",       # last observed opponent position (at t0) / W, H
    "opponent_y",
    "opponent_cos_psi",
    "opponent_sin_psi",
    "elapsed",          # (t - t0) / T
    "estimate_x",       # estimated current opponent position / W, H
    "estimate_y",
    "sigma",            # its uncertainty / W (0 when just observed)
    "time",             # t / T
    "observed_now",     # 1 if an observation arrived this step (and at t = 0)
    "pursuer_speed",    # v_p / v_ref
    "evader_speed",     # v_e / v_ref
    "capture_radius",   # r_c / W
    "shooting_radius",  # r_sh / W
)
OBSERVATION_DIM = len(OBSERVATION_FIELDS)
FIELD = {name: i for i, name in enumerate(OBSERVATION_FIELDS)}
#: sigma / W is clipped to this in observations (beyond the map diagonal it says nothing more).
SIGMA_MAX = 2.0


def observation_bounds(game: GameConfig) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of every observation field, for a Gymnasium ``Box``."""
    low = np.zeros(OBSERVATION_DIM, dtype=np.float32)
    high = np.ones(OBSERVATION_DIM, dtype=np.float32)
    for name in ("own_cos_psi", "own_sin_psi", "opponent_cos_psi", "opponent_sin_psi"):
        low[FIELD[name]] = -1.0
    high[FIELD["sigma"]] = SIGMA_MAX
    high[FIELD["pursuer_speed"]] = 1.0
    high[FIELD["evader_speed"]] = game.speed_ratio[1]
    high[FIELD["capture_radius"]] = game.capture_radius / game.width
    high[FIELD["shooting_radius"]] = game.shooting_radius[1] / game.width
    return low, high
