"""The PEEC game as arrays: B episodes stepped at once with NumPy (SPEC sections 1-2).

One game core serves every view: the Gymnasium single-episode envs use B = 1, the vector
env, training and evaluation use large B.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peecctl.core.config import GameConfig, RewardConfig

# Outcome codes, per episode.
RUNNING, CAPTURE, SHOT, TIMEOUT = 0, 1, 2, 3
OUTCOME_NAMES = {RUNNING: None, CAPTURE: "capture", SHOT: "shot", TIMEOUT: "timeout"}

_TWO_PI = 2.0 * np.pi
_U64 = np.uint64


def wrap_angle(psi: np.ndarray) -> np.ndarray:
    """Heading wrapped into [-pi, pi)."""
    return (psi + np.pi) % _TWO_PI - np.pi


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """The splitmix64 finaliser on uint64 arrays (wrapping arithmetic)."""
    x = x + _U64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> _U64(30))) * _U64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> _U64(27))) * _U64(0x94D049BB133111EB)
    return x ^ (x >> _U64(31))


def shot_uniforms(shot_keys: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """The uniform in [0, 1) that decides a shot in step ``steps`` of the episodes with ``shot_keys``.

    A counter-based stream: the draw of step t depends only on the episode's key (drawn from
    its seeded generator at reset) and t, never on how many draws came before, so it is the
    same whatever the policies do and costs one vectorised hash per step for the whole batch.
    """
    with np.errstate(over="ignore"):
        bits = _splitmix64(shot_keys ^ _splitmix64(steps.astype(_U64)))
    return (bits >> _U64(11)).astype(np.float64) * (1.0 / (1 << 53))


def integrate_arc(xy: np.ndarray, psi: np.ndarray, speed: np.ndarray, u: np.ndarray, dt: float):
    """Exact motion over one step at constant speed and lateral acceleration u.

    x' = v cos psi, y' = v sin psi, psi' = u / v: a circular arc of radius v^2/|u|, or a
    straight line when u = 0. Returns the new positions (B, 2) and wrapped headings (B,).
    """
    omega = u / speed  # turn rate (rad/s)
    new_psi = psi + omega * dt
    straight = np.abs(omega * dt) < 1e-9
    safe_omega = np.where(straight, 1.0, omega)
    radius = speed / safe_omega
    dx_arc = radius * (np.sin(new_psi) - np.sin(psi))
    dy_arc = -radius * (np.cos(new_psi) - np.cos(psi))
    dx = np.where(straight, speed * dt * np.cos(psi), dx_arc)
    dy = np.where(straight, speed * dt * np.sin(psi), dy_arc)
    return np.stack([xy[:, 0] + dx, xy[:, 1] + dy], axis=1), wrap_angle(new_psi)


def min_distance_over_step(p0: np.ndarray, p1: np.ndarray, e0: np.ndarray, e1: np.ndarray) -> np.ndarray:
    """Minimum distance between two players whose positions move linearly from *0 to *1."""
    d0 = e0 - p0
    delta = (e1 - p1) - d0
    denom = np.einsum("ij,ij->i", delta, delta)
    s = np.where(denom > 0, -np.einsum("ij,ij->i", d0, delta) / np.where(denom > 0, denom, 1.0), 0.0)
    s = np.clip(s, 0.0, 1.0)
    closest = d0 + s[:, None] * delta
    return np.sqrt(np.einsum("ij,ij->i", closest, closest))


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

    **Start.** ``reset(seeds)`` gives each episode its own ``numpy.random.Generator`` seeded
    from its episode seed, which draws, always in this order, rho ~ U(speed_ratio), r_sh ~
    U(shooting_radius), the key of its shot draws, then both initial states (uniform
    positions and headings, redrawn until the players are ``min_initial_distance`` apart).
    Pinned values replace draws without shifting the others, so one episode seed gives the
    same start whatever is pinned. Episodes that end stay frozen until reset individually.
    """

    def __init__(self, num_episodes: int, game: GameConfig | None = None, rewards: RewardConfig | None = None):
        if num_episodes < 1:
            raise ValueError("num_episodes must be >= 1")
        self.config = game or GameConfig()
        self.rewards = rewards or RewardConfig()
        self.num_episodes = n = num_episodes
        self.max_steps = self.config.max_steps
        self.pursuer_xy = np.zeros((n, 2))
        self.pursuer_psi = np.zeros(n)
        self.evader_xy = np.zeros((n, 2))
        self.evader_psi = np.zeros(n)
        self.speed_ratio = np.ones(n)
        self.shooting_radius = np.full(n, self.config.shooting_radius[0])
        self.step_count = np.zeros(n, dtype=np.int64)  # t, in steps
        self.outcome = np.full(n, TIMEOUT, dtype=np.int8)  # not started counts as over
        self.seeds = np.zeros(n, dtype=np.int64)
        self.shot_keys = np.zeros(n, dtype=_U64)

    # -- state -----------------------------------------------------------------------------

    @property
    def pursuer_speed(self) -> np.ndarray:
        return np.full(self.num_episodes, self.config.reference_speed)

    @property
    def evader_speed(self) -> np.ndarray:
        return self.speed_ratio * self.config.reference_speed

    @property
    def pursuer_state(self) -> np.ndarray:
        """(B, 3): x, y, psi."""
        return np.column_stack([self.pursuer_xy, self.pursuer_psi])

    @property
    def evader_state(self) -> np.ndarray:
        """(B, 3): x, y, psi."""
        return np.column_stack([self.evader_xy, self.evader_psi])

    @property
    def done(self) -> np.ndarray:
        return self.outcome != RUNNING

    def distance(self) -> np.ndarray:
        return np.linalg.norm(self.evader_xy - self.pursuer_xy, axis=1)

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
    ) -> None:
        """Start new episodes in the slots ``indices`` (default: all) from their ``seeds``.

        ``speed_ratio``, ``shooting_radius`` (scalars or one value per slot) and
        ``pursuer_state`` / ``evader_state`` ((3,) or (k, 3): x, y, psi) pin a scenario.
        """
        idx = np.arange(self.num_episodes) if indices is None else np.atleast_1d(np.asarray(indices, dtype=np.int64))
        seeds = np.broadcast_to(np.asarray(seeds, dtype=np.int64), idx.shape)
        if np.any(seeds < 0):
            raise ValueError("episode seeds must be >= 0")
        k = len(idx)
        pins = {
            "rho": None if speed_ratio is None else np.broadcast_to(np.asarray(speed_ratio, float), (k,)),
            "r_sh": None if shooting_radius is None else np.broadcast_to(np.asarray(shooting_radius, float), (k,)),
            "p": None if pursuer_state is None else np.broadcast_to(np.asarray(pursuer_state, float), (k, 3)),
            "e": None if evader_state is None else np.broadcast_to(np.asarray(evader_state, float), (k, 3)),
        }
        cfg = self.config
        for j, (slot, seed) in enumerate(zip(idx, seeds)):
            rng = np.random.default_rng(int(seed))
            rho = rng.uniform(*cfg.speed_ratio)
            r_sh = rng.uniform(*cfg.shooting_radius)
            key = rng.integers(0, 2**63, dtype=np.int64)
            p, e = self._draw_start(rng, None if pins["p"] is None else pins["p"][j],
                                    None if pins["e"] is None else pins["e"][j])
            self.speed_ratio[slot] = rho if pins["rho"] is None else pins["rho"][j]
            self.shooting_radius[slot] = r_sh if pins["r_sh"] is None else pins["r_sh"][j]
            self.shot_keys[slot] = _U64(key)
            self.pursuer_xy[slot], self.pursuer_psi[slot] = p[:2], wrap_angle(p[2])
            self.evader_xy[slot], self.evader_psi[slot] = e[:2], wrap_angle(e[2])
            self.seeds[slot] = seed
        self.step_count[idx] = 0
        self.outcome[idx] = RUNNING

    def _draw_start(self, rng: np.random.Generator, pursuer, evader):
        cfg = self.config
        low = np.array([0.0, 0.0, -np.pi])
        high = np.array([cfg.width, cfg.height, np.pi])
        for _ in range(10_000):
            p = rng.uniform(low, high)
            e = rng.uniform(low, high)
            if pursuer is not None:
                p = np.asarray(pursuer, float)
            if evader is not None:
                e = np.asarray(evader, float)
            if (pursuer is not None and evader is not None) or np.hypot(*(e[:2] - p[:2])) >= cfg.min_initial_distance:
                return p, e
        raise ValueError("no start state with the players min_initial_distance apart; the map is too small")

    # -- step ------------------------------------------------------------------------------

    def step(self, steer_pursuer, steer_evader, query) -> StepInfo:
        """Advance every running episode by one step (see the class docstring for the order)."""
        cfg, rw = self.config, self.rewards
        n = self.num_episodes
        active = self.outcome == RUNNING
        a_p = np.clip(np.broadcast_to(np.asarray(steer_pursuer, float).reshape(-1), (n,)), -1.0, 1.0)
        a_e = np.clip(np.broadcast_to(np.asarray(steer_evader, float).reshape(-1), (n,)), -1.0, 1.0)
        q = np.broadcast_to(np.asarray(query).reshape(-1), (n,)).astype(bool) & active
        U, dt = cfg.lateral_acceleration, cfg.dt

        # 1. both players move; positions outside the map are clipped onto its edge.
        p0, e0 = self.pursuer_xy, self.evader_xy
        p1, psi_p = integrate_arc(p0, self.pursuer_psi, self.pursuer_speed, a_p * U, dt)
        e1, psi_e = integrate_arc(e0, self.evader_psi, self.evader_speed, a_e * U, dt)
        upper = np.array([cfg.width, cfg.height])
        p1c, e1c = np.clip(p1, 0.0, upper), np.clip(e1, 0.0, upper)
        hit_p = np.any(p1c != p1, axis=1) & active
        hit_e = np.any(e1c != e1, axis=1) & active

        # 2. capture by the minimum distance over the step.
        min_dist = min_distance_over_step(p0, p1c, e0, e1c)
        distance = np.linalg.norm(e1c - p1c, axis=1)
        capture = active & (min_dist < cfg.capture_radius)

        # 3. a query (not in a capture step) is shot with probability 2^(-r / r_sh).
        asks = q & ~capture
        p_shot = np.exp2(-distance / self.shooting_radius)
        shot = asks & (shot_uniforms(self.shot_keys, self.step_count) < p_shot)
        observed = asks & ~shot

        # 4. timeout at t+1 = T/dt.
        new_t = self.step_count + active
        timeout = active & ~capture & ~shot & (new_t >= self.max_steps)

        outcome = np.where(capture, CAPTURE, np.where(shot, SHOT, np.where(timeout, TIMEOUT, RUNNING)))
        outcome = np.where(active, outcome, self.outcome).astype(np.int8)

        cost_p = np.where(active, np.abs(a_p), 0.0)
        cost_e = np.where(active, np.abs(a_e), 0.0)
        r_p = (-rw.time * dt - rw.query * q - rw.boundary * hit_p - rw.acceleration * cost_p
               + rw.capture * capture - rw.shot * shot)
        r_e = rw.time * dt - rw.boundary * hit_e - rw.acceleration * cost_e - rw.capture * capture
        r_p, r_e = np.where(active, r_p, 0.0), np.where(active, r_e, 0.0)

        # Only running episodes move.
        self.pursuer_xy = np.where(active[:, None], p1c, p0)
        self.evader_xy = np.where(active[:, None], e1c, e0)
        self.pursuer_psi = np.where(active, psi_p, self.pursuer_psi)
        self.evader_psi = np.where(active, psi_e, self.evader_psi)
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
            distance=np.where(active, distance, self.distance()),
            min_distance=np.where(active, min_dist, np.nan),
            hit_boundary_pursuer=hit_p,
            hit_boundary_evader=hit_e,
            steering_cost_pursuer=cost_p,
            steering_cost_evader=cost_e,
        )
