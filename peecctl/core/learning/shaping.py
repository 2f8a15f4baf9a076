"""Potential-based shaping of the learners' rewards: distance and information (opt-in, off by default).

SPEC's rewards give the pursuer nothing for closing in until it captures (+1000), and a
boundary penalty of -10 on every step at a wall; in short runs both navigations learn to
circle away from the walls long before either learns to pursue or to flee (docs/learners.md).
``agents.<player>.distance_shaping = k`` adds

    F = gamma * Phi(s') - Phi(s),   Phi(s) = sign * k * d(s) / W,   Phi(terminal) = 0,

to the reward that player's learners see (sign -1 for the pursuer: closer is better; +1 for
the evader), with d the distance between the players and W the map width.
``agents.<player>.information_shaping = c`` adds the same form with Phi(s) = -c e(s) / W, e the
distance between the opponent position the player's internal state holds (its estimate) and
the true one: a survived query, which sets e to 0, pays the pursuer's learners at once, as a
shot costs at once, instead of through a capture many steps later. Shaping of this form
leaves every player's optimal policies unchanged (Ng, Harada & Russell, 1999), and it never
enters payoffs, metrics or stored episodes: those always use SPEC's rewards.
"""

from __future__ import annotations

import numpy as np

from peecctl.core.simulation.fields import FIELD

SIGN = {"pursuer": -1.0, "evader": 1.0}


def distance_shaping(weight: float, gamma: float, role: str, d_before: np.ndarray, d_after: np.ndarray,
                     terminated: np.ndarray, width: float) -> np.ndarray:
    """F = gamma * Phi(s') - Phi(s) per lane; Phi(s') = 0 where the episode terminated (capture or
    shot; a timeout bootstraps, so its next state keeps its potential)."""
    phi_before = SIGN[role] * weight * d_before / width
    phi_after = np.where(terminated, 0.0, SIGN[role] * weight * d_after / width)
    return gamma * phi_after - phi_before


def information_shaping(weight: float, gamma: float, error_before: np.ndarray, error_after: np.ndarray,
                        terminated: np.ndarray, width: float) -> np.ndarray:
    """F = gamma * Phi(s') - Phi(s) per lane with Phi = -weight * e / W, e the estimate's error (m);
    Phi(s') = 0 where the episode terminated."""
    phi_before = -weight * error_before / width
    phi_after = np.where(terminated, 0.0, -weight * error_after / width)
    return gamma * phi_after - phi_before


def estimate_error(obs: np.ndarray, opponent_xy: np.ndarray, width: float, height: float) -> np.ndarray:
    """Metres between the opponent position internal states ``obs`` hold and the true ``opponent_xy`` (B, 2)."""

    dx = obs[:, FIELD["estimate_x"]].astype(np.float64) * width - opponent_xy[:, 0]
    dy = obs[:, FIELD["estimate_y"]].astype(np.float64) * height - opponent_xy[:, 1]
    return np.sqrt(dx * dx + dy * dy)
