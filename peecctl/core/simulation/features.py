"""Derived features of a player's internal state (SPEC section 3): functions of its other fields alone.

The Mediator builds SPEC's 18 fields (:data:`peecctl.core.simulation.mediator.OBSERVATION_FIELDS`) and
appends, per player, the derived features its config names (``agents.<player>.features``),
in the order of :data:`DERIVED_FEATURES`. Each is computed from the 18 fields of the same
row and the map size only, so a feature never carries information the player does not have.

| feature | columns | value |
|---|---|---|
| ``bearing`` | 2 | cos, sin of the estimated opponent's bearing in the player's own frame: the angle from the player's heading to the line towards the estimate (0 when the estimate is dead ahead, +pi/2 on its left) |
| ``distance`` | 1 | the distance to the estimate / W |
| ``shot_probability`` | 1 | 2^(-d / r_sh) with d the distance to the estimate: the chance that a query now is shot, were the estimate right |
| ``opponent_heading`` | 2 | cos, sin of the opponent's last observed heading relative to the player's heading |
| ``wall_ahead`` | 1 | the distance to the map's edge straight ahead along the player's heading / W (at most sqrt 2) |
| ``evader_reach`` | 1 | v_e (t - t0) / W, at most 2: how far the evader may be from where it was last observed (for the pursuer, how lost the evader may be; for the evader, how lost its pursuer is) |
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from peecctl.core.foundation.config import GameConfig
from peecctl.core.simulation.fields import FIELD, OBSERVATION_DIM

#: evader_reach is clipped to this (like sigma: beyond the map's diagonal it says nothing more).
REACH_MAX = 2.0
#: Every derived feature and its column names, in the order they are appended.
DERIVED_FEATURES: dict[str, tuple[str, ...]] = {
    "bearing": ("bearing_cos", "bearing_sin"),
    "distance": ("distance",),
    "shot_probability": ("shot_probability",),
    "opponent_heading": ("opponent_heading_cos", "opponent_heading_sin"),
    "wall_ahead": ("wall_ahead",),
    "evader_reach": ("evader_reach",),
}
#: Lower and upper bound of each column (for a Gymnasium Box).
COLUMN_BOUNDS = {"bearing_cos": (-1.0, 1.0), "bearing_sin": (-1.0, 1.0), "distance": (0.0, 2.0),
                 "shot_probability": (0.0, 1.0), "opponent_heading_cos": (-1.0, 1.0),
                 "opponent_heading_sin": (-1.0, 1.0), "wall_ahead": (0.0, float(np.sqrt(2.0))),
                 "evader_reach": (0.0, REACH_MAX)}


def ordered(features: Sequence[str]) -> tuple[str, ...]:
    """The named features in :data:`DERIVED_FEATURES` order (the order of their columns)."""
    unknown = set(features) - set(DERIVED_FEATURES)
    if unknown:
        raise ValueError(f"unknown derived features {sorted(unknown)}; known: {', '.join(DERIVED_FEATURES)}")
    return tuple(name for name in DERIVED_FEATURES if name in features)


def feature_columns(features: Sequence[str]) -> tuple[str, ...]:
    return tuple(column for name in ordered(features) for column in DERIVED_FEATURES[name])


def observation_dim(features: Sequence[str] = ()) -> int:
    """Width of an internal state with these derived features: 18 + their columns."""
    return OBSERVATION_DIM + len(feature_columns(features))


def derived_features(obs: np.ndarray, features: Sequence[str], game: GameConfig) -> np.ndarray:
    """The derived feature columns (B, k) float32 of internal states ``obs`` (B, >= 18)."""
    names = ordered(features)
    out = np.empty((len(obs), len(feature_columns(names))), dtype=np.float32)
    if not names:
        return out
    width, height = game.width, game.height
    cos_psi, sin_psi = obs[:, FIELD["own_cos_psi"]].astype(np.float64), obs[:, FIELD["own_sin_psi"]].astype(np.float64)
    dx = (obs[:, FIELD["estimate_x"]] - obs[:, FIELD["own_x"]]).astype(np.float64) * width
    dy = (obs[:, FIELD["estimate_y"]] - obs[:, FIELD["own_y"]]).astype(np.float64) * height
    distance = np.sqrt(dx * dx + dy * dy)
    column = 0
    for name in names:
        if name == "bearing":
            # rotate the line of sight into the player's frame: (cos b, sin b) = R(-psi) (dx, dy) / d
            safe = np.where(distance > 0, distance, 1.0)
            out[:, column] = np.where(distance > 0, (dx * cos_psi + dy * sin_psi) / safe, 1.0)
            out[:, column + 1] = np.where(distance > 0, (dy * cos_psi - dx * sin_psi) / safe, 0.0)
        elif name == "distance":
            out[:, column] = distance / width
        elif name == "shot_probability":
            out[:, column] = np.exp2(-distance / (obs[:, FIELD["shooting_radius"]].astype(np.float64) * width))
        elif name == "opponent_heading":
            oc = obs[:, FIELD["opponent_cos_psi"]].astype(np.float64)
            os_ = obs[:, FIELD["opponent_sin_psi"]].astype(np.float64)
            out[:, column] = oc * cos_psi + os_ * sin_psi       # cos(psi_o - psi)
            out[:, column + 1] = os_ * cos_psi - oc * sin_psi   # sin(psi_o - psi)
        elif name == "wall_ahead":
            out[:, column] = _wall_ahead(obs, cos_psi, sin_psi, width, height) / width
        elif name == "evader_reach":
            seconds = obs[:, FIELD["elapsed"]].astype(np.float64) * game.horizon  # t - t0
            speed = obs[:, FIELD["evader_speed"]].astype(np.float64) * game.reference_speed  # v_e
            out[:, column] = np.minimum(speed * seconds / width, REACH_MAX)
        column += len(DERIVED_FEATURES[name])
    return out


def _wall_ahead(obs: np.ndarray, cos_psi: np.ndarray, sin_psi: np.ndarray, width: float, height: float) -> np.ndarray:
    """Metres from the player to the map's edge along its heading (a ray from (x, y) in direction psi)."""
    x = obs[:, FIELD["own_x"]].astype(np.float64) * width
    y = obs[:, FIELD["own_y"]].astype(np.float64) * height
    with np.errstate(divide="ignore", invalid="ignore"):
        along_x = np.where(cos_psi > 0, (width - x) / cos_psi, np.where(cos_psi < 0, -x / cos_psi, np.inf))
        along_y = np.where(sin_psi > 0, (height - y) / sin_psi, np.where(sin_psi < 0, -y / sin_psi, np.inf))
    return np.clip(np.minimum(along_x, along_y), 0.0, np.sqrt(2.0) * width)


def feature_bounds(features: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of the derived feature columns (for a Gymnasium Box)."""
    columns = feature_columns(features)
    low = np.array([COLUMN_BOUNDS[c][0] for c in columns], dtype=np.float32)
    high = np.array([COLUMN_BOUNDS[c][1] for c in columns], dtype=np.float32)
    return low, high
