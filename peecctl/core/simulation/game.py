"""The PEEC game as arrays: B episodes stepped at once with NumPy (SPEC sections 1-2).

One game core serves every view: the Gymnasium single-episode envs use B = 1, the vector
env, training and evaluation use large B.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peecctl.core.foundation.config import GameConfig, RewardConfig

# Outcome codes, per episode.
RUNNING, CAPTURE, SHOT, TIMEOUT = 0, 1, 2, 3
# Rows of the player axis of the game's state arrays.
PURSUER, EVADER = 0, 1
OUTCOME_NAMES = {RUNNING: None, CAPTURE: "capture", SHOT: "shot", TIMEOUT: "timeout"}

_TWO_PI = 2.0 * np.pi
_U64 = np.uint64


def wrap_angle(psi):
    """Heading wrapped into [-pi, pi) (floor instead of %: several times faster in NumPy)."""
    return psi - _TWO_PI * np.floor((psi + np.pi) * (1.0 / _TWO_PI))


def splitmix64(x: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser on uint64 arrays (wrapping arithmetic)."""
    with np.errstate(over="ignore"):
        x = x + _U64(0x9E3779B97F4A7C15)  # a new array: the input is left alone, the rest is in place
        x ^= x >> _U64(30)
        x *= _U64(0xBF58476D1CE4E5B9)
        x ^= x >> _U64(27)
        x *= _U64(0x94D049BB133111EB)
        x ^= x >> _U64(31)
    return x


# Counters of an episode's random stream: which draw is which.
_DRAW_SPEED_RATIO = 0
_DRAW_SHOOTING_RADIUS = 1
_DRAW_START = 8             # start attempt k uses counters 8 + 6k ... 13 + 6k
_DRAW_SHOT = 1 << 40        # the shot draw of step t uses counter 2^40 + t
_SHOT_TABLE_STEPS = 1 << 16  # up to this many steps per episode the shot counters are mixed once, at start
_MAX_START_ATTEMPTS = 1000
_START_BLOCK = 4            # start attempts drawn at once
#: What a reset draws first, in one hash: the two parameters, then the first block of start
#: attempts (the counters already mixed, see episode_uniforms).
_FIRST_DRAWS = splitmix64(np.concatenate([[_DRAW_SPEED_RATIO, _DRAW_SHOOTING_RADIUS],
                                          _DRAW_START + np.arange(6 * _START_BLOCK)]).astype(_U64))


def _scale(u, low, high):
    return low + (high - low) * u


def episode_keys(seeds: np.ndarray) -> np.ndarray:
    """The key of each episode's random stream, from its episode seed."""
    return splitmix64(np.asarray(seeds).astype(_U64) ^ _U64(0x5EED5EED5EED5EED))


def episode_uniforms(keys: np.ndarray, counters) -> np.ndarray:
    """Draw number ``counters`` of the random streams with ``keys``: uniforms in [0, 1).

    A counter-based generator (like Philox in JAX or NumPy): draw i of an episode depends only
    on its seed and i, never on how many draws came before or on other episodes, so a whole
    batch draws in one vectorised hash and one episode seed replays one episode exactly,
    whatever the policies do with their own randomness.
    """
    return _mixed_uniforms(keys, splitmix64(np.asarray(counters).astype(_U64)))


def _mixed_uniforms(keys: np.ndarray, mixed_counters: np.ndarray) -> np.ndarray:
    """:func:`episode_uniforms` of counters already mixed by splitmix64 (constants mixed once)."""
    bits = splitmix64(keys ^ mixed_counters)
    return (bits >> _U64(11)).astype(np.float64) * (1.0 / (1 << 53))


def integrate_arc(x, y, psi, cos_psi, sin_psi, speed, u, dt: float):
    """Exact motion over one step at constant speed v and lateral acceleration u.

    x' = v cos psi, y' = v sin psi, psi' = u / v: a circular arc of radius v^2/|u| (a straight
    line when u = 0). Its chord has length v dt sinc(d/2) along the mid-step heading
    psi + d/2, d = u dt / v. The heading's (cos, sin) is carried and rotated by d/2 twice,
    so a step costs two trigonometric calls per player.
    Returns the new x, y, wrapped psi, cos psi and sin psi.
    """
    # Written with in-place operations (fewer temporaries, the same arithmetic in the same order).
    half = (0.5 * dt) * u
    half /= speed
    sin_h, cos_h = np.sin(half), np.cos(half)
    # sinc h = sin h / h, 1 where h = 0 (a straight line), without a branch or a masked loop:
    # there divide sin 0 = 0 by 0 + 1 and add 1; elsewhere add 0, which changes no bit
    straight = half == 0
    sinc_h = sin_h / (half + straight)
    sinc_h += straight
    chord = speed * dt
    chord *= sinc_h
    term = sin_psi * sin_h
    cos_mid = cos_psi * cos_h
    cos_mid -= term                            # cos psi cos h - sin psi sin h
    sin_mid = sin_psi * cos_h
    sin_mid += np.multiply(cos_psi, sin_h, out=term)    # sin psi cos h + cos psi sin h
    cos_new = cos_mid * cos_h
    cos_new -= np.multiply(sin_mid, sin_h, out=term)
    sin_new = sin_mid * cos_h
    sin_new += np.multiply(cos_mid, sin_h, out=term)
    x_new = x + np.multiply(chord, cos_mid, out=term)
    y_new = np.add(y, np.multiply(chord, sin_mid, out=chord), out=chord)
    half *= 2.0
    half += psi                                # psi + 2 h
    return x_new, y_new, wrap_angle(half), cos_new, sin_new


def min_distance_over_step(dx0, dy0, dx1, dy1) -> np.ndarray:
    """Minimum distance over a step of two players whose relative position (evader minus
    pursuer) moves linearly from (dx0, dy0) to (dx1, dy1)."""
    # in-place operations: the same arithmetic as the comments, fewer temporaries
    ddx, ddy = dx1 - dx0, dy1 - dy0
    denom = ddx * ddx
    term = ddy * ddy
    denom += term
    np.maximum(denom, 1e-300, out=denom)       # max(ddx^2 + ddy^2, 1e-300)
    s = dx0 * ddx
    s += np.multiply(dy0, ddy, out=term)
    np.negative(s, out=s)
    s /= denom
    np.minimum(np.maximum(s, 0.0, out=s), 1.0, out=s)  # clip(-(dx0 ddx + dy0 ddy) / denom, 0, 1)
    cx = np.multiply(s, ddx, out=ddx)
    cx += dx0
    cy = np.multiply(s, ddy, out=ddy)
    cy += dy0                                  # (dx0, dy0) + s (ddx, ddy)
    cx *= cx
    cy *= cy
    cx += cy
    return np.sqrt(cx, out=cx)


@dataclass
class Starts:
    """The start of k episodes, drawn from their episode seeds (:meth:`PEECGame.draw_starts`),
    to be placed into slots (:meth:`PEECGame.start`): drawing many at once and placing a few
    at a time is how the vector env restarts ended episodes cheaply."""

    seeds: np.ndarray            # (k,) int64
    keys: np.ndarray             # (k,) uint64: the keys of their random streams
    speed_ratio: np.ndarray      # (k,) rho
    shooting_radius: np.ndarray  # (k,) r_sh
    x: np.ndarray                # (2, k), the player axis first as in the game: row PURSUER, row EVADER
    y: np.ndarray
    psi: np.ndarray
    cos_psi: np.ndarray
    sin_psi: np.ndarray

    PLAYER_ARRAYS = ("x", "y", "psi", "cos_psi", "sin_psi")

    def __len__(self) -> int:
        return len(self.seeds)

    def take(self, lanes) -> Starts:
        """The starts number ``lanes`` (a slice or indices)."""
        return Starts(self.seeds[lanes], self.keys[lanes], self.speed_ratio[lanes], self.shooting_radius[lanes],
                      *(getattr(self, name)[:, lanes] for name in self.PLAYER_ARRAYS))


@dataclass
class StepInfo:
    """What one step did, per episode (all arrays of length B).

    Episodes that were already over before the step are marked ``active = False`` and
    everything else about them is zero / unchanged.
    """

    active: np.ndarray          # bool: the episode was running at the start of the step
    reward_pursuer: np.ndarray  # r_p of this step, terminal reward included
    reward_evader: np.ndarray   # r_e of this step, terminal reward included
    outcome: np.ndarray         # int: RUNNING, CAPTURE, SHOT or TIMEOUT after this step
    terminated: np.ndarray      # bool: capture or shot (no bootstrap)
    truncated: np.ndarray       # bool: the time limit (bootstrap)
    query: np.ndarray           # bool: the pursuer queried in this step
    shot: np.ndarray            # bool: the query got the pursuer shot
    observed: np.ndarray        # bool: both players observed the full state after the step
    distance: np.ndarray        # distance between the players after the move (m)
    min_distance: np.ndarray    # minimum distance over the step (m)
    hit_boundary_pursuer: np.ndarray
    hit_boundary_evader: np.ndarray
    steering_cost_pursuer: np.ndarray  # c_p = |u_p| / U
    steering_cost_evader: np.ndarray


class PEECGame:
    """B pursuit-evasion episodes with communication under threat, stepped at once.

    **Players.** Pursuer P at speed v_p = v_ref and evader E at v_e = rho * v_ref on the map
    [0, W] x [0, H]; state (x, y, psi), psi in [-pi, pi).

    **Actions** (per episode, per step):

    | array | shape | range | meaning |
    |---|---|---|---|
    | ``steer_pursuer`` | (B,) | [-1, 1] | u_p = a * U |
    | ``steer_evader`` | (B,) | [-1, 1] | u_e = a * U |
    | ``query`` | (B,) | {0, 1} | the pursuer asks for the evader's state |

    **Step** t -> t+1: both move along exact arcs and are clipped onto the map (flagging a
    boundary hit); capture if the minimum distance over the step is below r_c; otherwise a
    query is shot with probability 2^(-r/r_sh) (r after the move), and if it survives both
    players observe the full state; otherwise the episode times out at t+1 = T/dt.

    **Rewards** (SPEC section 2): pursuer -alpha_T dt - alpha_Q q - alpha_B [boundary] -
    alpha_A c_p, +capture on capture, -shot when shot; evader +alpha_T dt - alpha_B
    [boundary] - alpha_A c_e, -capture when captured.

    **Start.** ``reset(seeds)`` gives each episode its own random stream keyed by its episode
    seed (:func:`episode_uniforms`), which draws rho ~ U(speed_ratio), r_sh ~
    U(shooting_radius), both initial states (uniform positions and headings, redrawn until the
    players are ``min_initial_distance`` apart) and every shot draw. Pinned values replace
    draws without shifting the others, so one episode seed gives the same start whatever is
    pinned. Episodes that end stay frozen (inactive) until reset individually.
    """

    def __init__(self, num_episodes: int, game: GameConfig | None = None, rewards: RewardConfig | None = None):
        if num_episodes < 1:
            raise ValueError("num_episodes must be >= 1")
        self.config = game or GameConfig()
        self.rewards = rewards or RewardConfig()
        self.num_episodes = n = num_episodes
        self.max_steps = self.config.max_steps
        # Player states with a player axis first: row PURSUER, row EVADER; (2, B) each.
        self.x, self.y, self.psi = np.zeros((2, n)), np.zeros((2, n)), np.zeros((2, n))
        self.cos_psi, self.sin_psi = np.ones((2, n)), np.zeros((2, n))  # carried with psi (see integrate_arc)
        self.speed = np.full((2, n), self.config.reference_speed)       # (v_p, v_e)
        self.speed_ratio = np.ones(n)  # rho = v_e / v_p
        self.shooting_radius = np.full(n, self.config.shooting_radius[0])
        self.step_count = np.zeros(n, dtype=np.int64)  # t, in steps
        self.outcome = np.full(n, TIMEOUT, dtype=np.int8)  # not started counts as over
        self.seeds = np.zeros(n, dtype=np.int64)
        self.keys = np.zeros(n, dtype=_U64)
        # bounds of a block of start attempts: (x, y, psi) of both players, _START_BLOCK times
        self._start_low = np.tile([0.0, 0.0, -np.pi], 2 * _START_BLOCK)
        self._start_high = np.tile([self.config.width, self.config.height, np.pi], 2 * _START_BLOCK)
        # the shot counters of every step, mixed (see episode_uniforms), when there are not too many
        self._shot_counters = (splitmix64(_DRAW_SHOT + np.arange(self.max_steps, dtype=_U64))
                               if self.max_steps <= _SHOT_TABLE_STEPS else None)

    # -- state -----------------------------------------------------------------------------

    def _state(self, player: int) -> np.ndarray:
        return np.column_stack([self.x[player], self.y[player], self.psi[player]])

    @property
    def pursuer_state(self) -> np.ndarray:
        """(B, 3): x, y, psi (a copy)."""
        return self._state(PURSUER)

    @property
    def evader_state(self) -> np.ndarray:
        """(B, 3): x, y, psi (a copy)."""
        return self._state(EVADER)

    @property
    def pursuer_xy(self) -> np.ndarray:
        """(B, 2) positions (a copy)."""
        return np.column_stack([self.x[PURSUER], self.y[PURSUER]])

    @property
    def evader_xy(self) -> np.ndarray:
        return np.column_stack([self.x[EVADER], self.y[EVADER]])

    @property
    def pursuer_psi(self) -> np.ndarray:
        return self.psi[PURSUER]

    @property
    def evader_psi(self) -> np.ndarray:
        return self.psi[EVADER]

    @property
    def done(self) -> np.ndarray:
        return self.outcome != RUNNING

    def distance(self) -> np.ndarray:
        dx, dy = self.x[EVADER] - self.x[PURSUER], self.y[EVADER] - self.y[PURSUER]
        return np.sqrt(dx * dx + dy * dy)

    # -- checkpoints ------------------------------------------------------------------------

    #: Everything that changes while episodes run (the configs are the run's).
    STATE_ARRAYS = ("x", "y", "psi", "cos_psi", "sin_psi", "speed", "speed_ratio", "shooting_radius",
                    "step_count", "outcome", "seeds", "keys")

    def state_dict(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name).copy() for name in self.STATE_ARRAYS}

    def load_state_dict(self, state: dict) -> None:
        for name in self.STATE_ARRAYS:
            setattr(self, name, np.array(state[name]))

    #: State arrays with the player axis first, (2, B); the others have the episode axis first.
    PLAYER_ARRAYS = ("x", "y", "psi", "cos_psi", "sin_psi", "speed")

    def keep_lanes(self, lanes) -> None:
        """Keep only the episode slots ``lanes`` (indices, in their order): the batch shrinks to them."""
        lanes = np.asarray(lanes, dtype=np.int64)
        for name in self.STATE_ARRAYS:
            array = getattr(self, name)
            setattr(self, name, array[:, lanes] if name in self.PLAYER_ARRAYS else array[lanes])
        self.num_episodes = len(lanes)

    # -- reset -----------------------------------------------------------------------------

    def reset(
        self,
        seeds,
        indices=None,
        *,
        speed_ratio=None,
        shooting_radius=None,
        pursuer_state=None,
        evader_state=None,
        speed_ratio_range=None,
    ) -> None:
        """Start new episodes in the slots ``indices`` (default: all) from their ``seeds``.

        ``speed_ratio``, ``shooting_radius`` (scalars or one value per slot) and
        ``pursuer_state`` / ``evader_state`` ((3,) or (k, 3): x, y, psi) pin a scenario.
        ``speed_ratio_range`` ``(low, high)`` (scalars or one per slot) draws rho from that range
        instead of ``game.speed_ratio``, with the episode's own draw (a curriculum).
        """
        idx = None if indices is None else np.atleast_1d(np.asarray(indices, dtype=np.int64))
        k = self.num_episodes if idx is None else len(idx)
        self.start(self.draw_starts(np.broadcast_to(np.asarray(seeds, dtype=np.int64), (k,)),
                                    speed_ratio=speed_ratio, shooting_radius=shooting_radius,
                                    pursuer_state=pursuer_state, evader_state=evader_state,
                                    speed_ratio_range=speed_ratio_range), idx)

    def draw_starts(self, seeds, *, speed_ratio=None, shooting_radius=None, pursuer_state=None,
                    evader_state=None, speed_ratio_range=None) -> Starts:
        """The starts of the episodes ``seeds`` (k,), with the pins of :meth:`reset`; changes nothing."""
        cfg = self.config
        seeds = np.array(seeds, dtype=np.int64, ndmin=1)
        if (seeds < 0).any():
            raise ValueError("episode seeds must be >= 0")
        k = len(seeds)
        keys = episode_keys(seeds)
        first = _mixed_uniforms(keys[:, None], _FIRST_DRAWS[None, :])  # (k, 2 + 6 * _START_BLOCK)
        rho_range = cfg.speed_ratio if speed_ratio_range is None else speed_ratio_range
        rho = (_scale(first[:, 0], *rho_range) if speed_ratio is None
               else np.broadcast_to(np.asarray(speed_ratio, dtype=float), (k,)))
        r_sh = (_scale(first[:, 1], *cfg.shooting_radius) if shooting_radius is None
                else np.broadcast_to(np.asarray(shooting_radius, dtype=float), (k,)))
        start = self._draw_starts(keys, first[:, 2:], pursuer_state, evader_state)  # (k, 6)
        psi = wrap_angle(start[:, [2, 5]].T)
        return Starts(seeds, keys, rho, r_sh, start[:, [0, 3]].T, start[:, [1, 4]].T, psi, np.cos(psi), np.sin(psi))

    def start(self, starts: Starts, indices=None) -> None:
        """Start the episodes ``starts`` in the slots ``indices`` (default: all), one start per slot."""
        idx = slice(None) if indices is None else indices
        for name in Starts.PLAYER_ARRAYS:
            getattr(self, name)[:, idx] = getattr(starts, name)
        self.speed_ratio[idx] = starts.speed_ratio
        self.speed[EVADER, idx] = starts.speed_ratio * self.config.reference_speed
        self.shooting_radius[idx] = starts.shooting_radius
        self.seeds[idx] = starts.seeds
        self.keys[idx] = starts.keys
        self.step_count[idx] = 0
        self.outcome[idx] = RUNNING

    def _draw_starts(self, keys, first_block, pursuer_state, evader_state) -> np.ndarray:
        """(k, 6) start states: uniform positions and headings, redrawn until the players are
        ``min_initial_distance`` apart; attempts are drawn in blocks of four for all episodes
        (``first_block``: the uniforms of the first block, drawn with the parameters)."""
        cfg = self.config
        k = len(keys)
        block = _START_BLOCK
        low, high = self._start_low, self._start_high
        pins_p = None if pursuer_state is None else np.broadcast_to(np.asarray(pursuer_state, float), (k, 3))
        pins_e = None if evader_state is None else np.broadcast_to(np.asarray(evader_state, float), (k, 3))
        start = np.empty((k, 6))
        pending = np.arange(k)
        for first in range(0, _MAX_START_ATTEMPTS, block):
            if first == 0:
                uniforms = first_block
            else:
                counters = _DRAW_START + 6 * first + np.arange(6 * block)
                uniforms = episode_uniforms(keys[pending, None], counters[None, :])
            cand = _scale(uniforms, low, high)
            cand = cand.reshape(len(pending), block, 6)
            if pins_p is not None:
                cand[:, :, :3] = pins_p[pending, None, :]
            if pins_e is not None:
                cand[:, :, 3:] = pins_e[pending, None, :]
            ok = np.hypot(cand[..., 3] - cand[..., 0], cand[..., 4] - cand[..., 1]) >= cfg.min_initial_distance
            if pins_p is not None and pins_e is not None:
                ok[:] = True  # a fully pinned start is taken as given
            found = ok.any(axis=1)
            first_ok = ok.argmax(axis=1)
            start[pending[found]] = cand[found, first_ok[found]]
            pending = pending[~found]
            if len(pending) == 0:
                return start
        raise ValueError("no start state with the players min_initial_distance apart; the map is too small")

    # -- step ------------------------------------------------------------------------------

    def step(self, steer_pursuer, steer_evader, query) -> StepInfo:
        """Advance every running episode by one step (see the class docstring for the order)."""
        cfg, rw = self.config, self.rewards
        n = self.num_episodes
        active = self.outcome == RUNNING
        all_active = bool(active.all())
        steer = np.empty((2, n))
        steer[PURSUER] = steer_pursuer
        steer[EVADER] = steer_evader
        np.minimum(np.maximum(steer, -1.0, out=steer), 1.0, out=steer)  # (2, B): a_p, a_e
        query = np.asarray(query)
        q = query.astype(bool) if query.shape == (n,) else np.broadcast_to(query.reshape(-1), (n,)).astype(bool)
        if not all_active:
            frozen = ~active
            q &= active
        dt, W, H = cfg.dt, cfg.width, cfg.height

        # 1. both players move along exact arcs; positions outside the map are clipped onto its edge.
        x0, y0 = self.x, self.y
        x1, y1, psi1, cos1, sin1 = integrate_arc(
            x0, y0, self.psi, self.cos_psi, self.sin_psi, self.speed, steer * cfg.lateral_acceleration, dt)
        xc, yc = np.minimum(np.maximum(x1, 0.0), W), np.minimum(np.maximum(y1, 0.0), H)
        hit = (xc != x1) | (yc != y1)  # (2, B)

        # 2. capture by the minimum distance over the step (positions linearly interpolated).
        dx1, dy1 = xc[EVADER] - xc[PURSUER], yc[EVADER] - yc[PURSUER]
        min_dist = min_distance_over_step(x0[EVADER] - x0[PURSUER], y0[EVADER] - y0[PURSUER], dx1, dy1)
        distance = np.sqrt(dx1 * dx1 + dy1 * dy1)
        capture = min_dist < cfg.capture_radius
        if not all_active:
            capture &= active

        # 3. a query (not in a capture step) is shot with probability 2^(-r / r_sh).
        asks = q & ~capture
        shot = np.zeros(n, dtype=bool)
        asking = np.flatnonzero(asks)
        if len(asking):
            p_shot = np.exp2(-distance[asking] / self.shooting_radius[asking])
            t = self.step_count[asking]
            if self._shot_counters is None:
                draw = episode_uniforms(self.keys[asking], _DRAW_SHOT + t)
            else:
                draw = _mixed_uniforms(self.keys[asking], self._shot_counters[t])
            shot[asking] = draw < p_shot
        observed = asks & ~shot

        # 4. timeout at t+1 = T/dt.
        new_t = self.step_count + active
        timeout = ~capture & ~shot & (new_t >= self.max_steps)
        if not all_active:
            timeout &= active

        outcome = self.outcome.copy()
        outcome[capture] = CAPTURE
        outcome[shot] = SHOT
        outcome[timeout] = TIMEOUT

        cost = np.abs(steer)  # (2, B): c_p, c_e
        r_p = (-rw.time * dt) - rw.query * q - rw.boundary * hit[PURSUER] - rw.acceleration * cost[PURSUER]
        r_p += rw.capture * capture - rw.shot * shot
        r_e = (rw.time * dt) - rw.boundary * hit[EVADER] - rw.acceleration * cost[EVADER] - rw.capture * capture

        if all_active:
            self.x, self.y, self.psi, self.cos_psi, self.sin_psi = xc, yc, psi1, cos1, sin1
        else:  # only running episodes move; the ended ones are frozen and earn nothing
            for new, old in ((xc, x0), (yc, y0), (psi1, self.psi), (cos1, self.cos_psi), (sin1, self.sin_psi)):
                np.copyto(new, old, where=frozen)
            self.x, self.y, self.psi, self.cos_psi, self.sin_psi = xc, yc, psi1, cos1, sin1
            hit &= active
            r_p *= active
            r_e *= active
            cost *= active
            still = np.flatnonzero(frozen)
            dx, dy = x0[EVADER, still] - x0[PURSUER, still], y0[EVADER, still] - y0[PURSUER, still]
            distance[still] = np.sqrt(dx * dx + dy * dy)
            min_dist[frozen] = np.nan
        self.step_count = new_t
        self.outcome = outcome

        return StepInfo(
            active=active,
            reward_pursuer=r_p,
            reward_evader=r_e,
            outcome=outcome,
            terminated=capture | shot,
            truncated=timeout,
            query=q,
            shot=shot,
            observed=observed,
            distance=distance,
            min_distance=min_dist,
            hit_boundary_pursuer=hit[PURSUER],
            hit_boundary_evader=hit[EVADER],
            steering_cost_pursuer=cost[PURSUER],
            steering_cost_evader=cost[EVADER],
        )
