"""The episodes of the Monte Carlo campaign (bench.campaign) and the score of one episode.

A variant is one way of running a vehicle kind's example (``examples/*_obstacle.toml``): which obstacle
motions, whether the filter sees the true obstacle state or the estimator fed by a noisy, lossy 120 Hz mocap,
how noisy the measured vehicle state is. Every episode of every variant:

* has 1-3 simultaneous obstacles, each aimed at the point the reference passes at its own hit time
  (constant velocity, circle through that point, a two-leg waypoint path that turns before it, or static on it);
* starts with clearance >= 0.3 m to every obstacle; with activation "always" (every row on from t = 0) also
  h_c3bf >= 0 for the inflated disk (the Theorem's premise h(0) >= 0); with the other activation rules a row
  switches on when its obstacle comes near, possibly already violated (then it recovers), so h(0) is free;
* a waypoint obstacle turns (a velocity jump, outside Assumption ``ass:obstacle_motion``) outside the sensing
  radius of where the reference is at that time, so the encounter itself is a constant-velocity one;
* is a verified collision course: the same episode without the safety filter (u_smc clipped to the box, the
  same disturbance, no measurement noise, the true obstacle state) makes EVERY obstacle's disk overlap the
  vehicle's (checked at every 1 kHz physics step); candidates that do not are discarded;
* is avoidable: an open-loop escape maneuver of a small family (:func:`escape_clearance`) keeps the true
  clearance >= 0 from the initial state under the episode's disturbance; collision courses without one (e.g.
  three obstacles closing in on the slow diff drive from three sides) are counted as traps and left out;
* runs with the matched disturbance at the bound: a bang-bang square wave, ||d(t)||_inf = d_bar at every
  instant (sim.physics.SquareDisturbance, per-episode switching phases);
* is a pure function of its seed: :func:`make_episode` draws it from ``np.random.default_rng(seed)`` and
  :func:`run_episode` simulates it alone (a batch of one, ``simulate_batch(seed=seed)``), so any episode of a
  campaign is replayed by its seed (``python -m bench.campaign --replay VARIANT SEED``).

Invariance (Theorem ``thm:main_tv``) is monitored per obstacle row over "claimed" ticks: tick k is claimed
for row j when at tick k-1 the QP was solved and verified (ok: no fallback of any kind), row j was on and
not recovering, and since it was last switched on (or since a fallback) h_j had reached >= 0; the claim is
h_j(k) >= -1e-6. Two values of h are monitored over the same ticks: the filter's own (SafetyResult.h on the
state and obstacle estimate it was given: what min_h_active monitors) and the true one (true state, true
obstacle). With the true obstacle state and no noise both are the Theorem's h. A waypoint obstacle's velocity
jumps at its corner (outside Assumption ``ass:obstacle_motion``, so outside the Theorem): a tick whose
interval contains a corner is not claimed for that row and its segment restarts (counted as ``corner_ticks``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from control.cbf import c3bf_value
from mission.config import MissionConfig, MocapConfig, VehicleConfig, load_config
from mission.simulate import Episode, ObstacleTruth, SimResult, simulate_batch, waypoint_states
from sim.physics import SquareDisturbance
from sim.scripted import Circle, ConstantVelocity, ObstacleMotion, Static, Waypoints, motion_states

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
H_TOL = 1e-6
#: velocity change between two ticks not explained by the obstacle's acceleration above which it "jumped" (m/s)
JUMP_TOL_MPS = 1e-3
MOTIONS = ("constant_velocity", "circle", "waypoints", "static")


@dataclass(frozen=True)
class Variant:
    """One family of episodes of one vehicle kind (see the module doc)."""

    name: str                          # "<kind>/<label>"
    kind: str
    case: str                          # examples/ file
    episodes: int                      # in the full campaign
    seed: int
    duration_s: float
    t_hit_s: tuple[float, float]       # when an obstacle meets the reference point
    speed_mps: tuple[float, float]     # obstacle speed
    from_ahead: bool                   # rovers cannot stop: obstacles come from ahead of the reference
    estimator: str = "truth"           # "truth" or the app's tracker model ("auto")
    mocap_noise_m: float = 0.0         # std of each mocap position sample
    mocap_dropout: float = 0.0         # probability that a mocap sample is lost
    mocap_history_s: float = 0.0       # mocap samples fed to the estimator from this long before t = 0
    state_noise: tuple[float, float] = (0.0, 0.0)  # std of the measured position (m) and velocity / speed (m/s)
    safety: tuple[tuple[str, Any], ...] = ()       # overrides of the example's [safety]
    motions: tuple[str, ...] = MOTIONS
    n_obstacles: tuple[int, int] = (1, 3)
    obstacle_radius_m: tuple[float, float] = (0.15, 0.35)

    @property
    def invariance_asserted(self) -> bool:
        """The Theorem's premises hold (true obstacle state, exact state): the claim is asserted, not only reported."""
        return self.estimator == "truth" and self.state_noise == (0.0, 0.0)

    def describe(self) -> str:
        obs = "true obstacle state" if self.estimator == "truth" else (
            f"estimator '{self.estimator}' from 120 Hz mocap, noise {self.mocap_noise_m * 1e3:g} mm, "
            f"dropout {self.mocap_dropout:.0%}")
        noise = ("exact state" if self.state_noise == (0.0, 0.0) else
                 f"state noise {self.state_noise[0] * 1e3:g} mm / {self.state_noise[1]:g} m/s")
        safety = ", ".join(f"{k}={v}" for k, v in self.safety) or "example safety settings"
        return f"{self.case}: {obs}; {noise}; {safety}; {self.duration_s:g} s"


_Q = ("quadrotor", "drone_circle_obstacle.toml")
_A = ("ackermann", "ackermann_circle_obstacle.toml")
_D = ("diffdrive", "diffdrive_lissajous_obstacle.toml")
_Q_RUN = dict(duration_s=5.0, t_hit_s=(1.5, 3.5), speed_mps=(0.2, 1.0), from_ahead=False)
_A_RUN = dict(duration_s=5.0, t_hit_s=(1.5, 3.5), speed_mps=(0.2, 1.0), from_ahead=True)
_D_RUN = dict(duration_s=8.0, t_hit_s=(3.0, 6.0), speed_mps=(0.05, 0.16), from_ahead=True)
_EST = dict(estimator="auto", mocap_noise_m=0.005, mocap_dropout=0.05, mocap_history_s=3.0)

VARIANTS: tuple[Variant, ...] = (
    Variant("quadrotor/truth-always", *_Q, 300, 11, **_Q_RUN, safety=(("activation", "always"),)),
    Variant("quadrotor/truth", *_Q, 300, 12, **_Q_RUN),
    Variant("quadrotor/estimated", *_Q, 400, 13, **_Q_RUN, **_EST, state_noise=(0.005, 0.02)),
    Variant("ackermann/truth", *_A, 400, 21, **_A_RUN),
    Variant("ackermann/estimated", *_A, 600, 22, **_A_RUN, **_EST, state_noise=(0.005, 0.02)),
    Variant("diffdrive/truth", *_D, 300, 31, **_D_RUN),
    Variant("diffdrive/truth-sensing3", *_D, 200, 32, **_D_RUN, safety=(("sensing_radius_m", 3.0),)),
    Variant("diffdrive/estimated", *_D, 500, 33, **_D_RUN, **_EST, state_noise=(0.002, 0.005)),
)
BY_NAME = {v.name: v for v in VARIANTS}


# -------------------------------------------------------------------------------------------------- setup
@dataclass
class Prepared:
    """A variant's configuration, built once per process."""

    variant: Variant
    cfg: MissionConfig
    vehicle: VehicleConfig       # with the variant's safety and state noise
    free_vehicle: VehicleConfig  # the same without measurement noise (the collision-course check)
    mocap: MocapConfig
    model: Any
    reference: Any
    x0: np.ndarray
    d_bar: float


def prepare(v: Variant) -> Prepared:
    cfg = load_config(EXAMPLES / v.case)
    veh = cfg.vehicles[0]
    if veh.kind != v.kind:
        raise ValueError(f"{v.case}: vehicle kind {veh.kind}, variant {v.name} expects {v.kind}")
    veh = dataclasses.replace(veh, safety=dataclasses.replace(veh.safety, **dict(v.safety)))
    free = dataclasses.replace(veh, disturbance=dataclasses.replace(
        veh.disturbance, position_noise_std_m=0.0, velocity_noise_std_mps=0.0))
    veh = dataclasses.replace(veh, disturbance=dataclasses.replace(
        veh.disturbance, position_noise_std_m=v.state_noise[0], velocity_noise_std_mps=v.state_noise[1]))
    mocap = dataclasses.replace(cfg.mocap, rate_hz=120.0, position_noise_std_m=v.mocap_noise_m,
                                dropout=v.mocap_dropout)
    model, ref = veh.make_model(), veh.make_reference()
    d_bar = float(veh.disturbance.d_bar or 0.0)
    if not d_bar > 0:
        raise ValueError(f"{v.case}: d_bar must be > 0 for a campaign at the bound")
    return Prepared(v, cfg, veh, free, mocap, model, ref, veh.initial_state(model, ref), d_bar)


# -------------------------------------------------------------------------------------------------- episodes
@dataclass(frozen=True)
class TimedWaypoints(Waypoints):
    """A Waypoints path (no loop) that also has a past: before t = 0 it comes along its first leg at its speed
    (the estimator variants feed the tracker the mocap samples of the seconds before an episode starts)."""

    def state(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if t_s >= 0.0:
            return super().state(t_s)
        p, v, a = self.states(np.array([t_s]))
        return p[0], v[0], a[0]

    def states(self, t_s: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t = np.asarray(t_s, float)
        p, v, a = waypoint_states(self, np.maximum(t, 0.0))
        past = t < 0.0
        if past.any():
            pts = np.asarray(self.points_enu_m, float)
            u = pts[1] - pts[0]
            u = u / max(float(np.linalg.norm(u)), 1e-12) * self.speed_mps
            p[past] = pts[0] + u * t[past, None]
            v[past] = u
        return p, v, a


def _unit(theta: float) -> np.ndarray:
    return np.array([math.cos(theta), math.sin(theta)])


def _motion(kind: str, p_hit: np.ndarray, heading: float, speed: float, t_hit: float,
            rng: np.random.Generator) -> ObstacleMotion:
    """A motion that passes p_hit at t_hit moving along ``heading`` (static: sits on p_hit)."""
    if kind == "static":
        return Static((float(p_hit[0]), float(p_hit[1])))
    if kind == "constant_velocity":
        v = speed * _unit(heading)
        return ConstantVelocity(tuple(p_hit - v * t_hit), tuple(v))
    if kind == "circle":
        R = rng.uniform(0.5, 1.5)
        w = speed / R * rng.choice([-1.0, 1.0])
        phase = heading - math.copysign(math.pi / 2, w)  # position angle whose tangent is `heading`
        centre = p_hit - R * _unit(phase)
        return Circle(tuple(centre), R, w, phase - w * t_hit)
    if kind == "waypoints":  # A -> B (the corner, tau before the hit) -> p_hit -> far beyond, no loop
        tau = rng.uniform(0.5, max(0.5, t_hit - 0.3))
        turn = rng.uniform(math.pi / 6, math.pi / 2) * rng.choice([-1.0, 1.0])
        b = p_hit - speed * tau * _unit(heading)
        a = b - speed * (t_hit - tau) * _unit(heading + turn)
        c = p_hit + speed * 60.0 * _unit(heading)
        return TimedWaypoints((tuple(a), tuple(b), tuple(p_hit), tuple(c)), speed, loop=False)
    raise ValueError(f"unknown motion {kind!r}")


#: a waypoint obstacle turns at least this far outside the sensing radius of the reference point of that time (m)
CORNER_MARGIN_M = 0.3


def _corner_outside(prep: Prepared, motion: Waypoints, radius_m: float) -> bool:
    """Does the obstacle turn outside the sensing radius (plus CORNER_MARGIN_M) of where the reference is then?

    A turn is a velocity jump, outside Assumption ``ass:obstacle_motion``: made next to the vehicle it is an
    ambush that no causal controller anticipates (the Monte Carlo found such collisions, 12 cm from the
    vehicle, with an escape only for a controller that knew the turn was coming). Turning outside the sensing
    radius, the encounter itself is a constant-velocity one, the Theorem's setting."""
    pts = np.asarray(motion.points_enu_m, float)
    t_c = float(np.linalg.norm(pts[1] - pts[0])) / motion.speed_mps
    p_ref = np.asarray(prep.reference(t_c).p, float)
    gap = float(np.linalg.norm(pts[1] - p_ref)) - radius_m - prep.vehicle.radius_m
    return gap >= prep.vehicle.safety.sensing_radius_m + CORNER_MARGIN_M


def make_episode(prep: Prepared, seed: int) -> Episode:
    """The candidate episode of ``seed``: 1-3 obstacles on course for the reference, clearance >= 0.3 m, and
    with activation "always" (every row on from t = 0) h_c3bf >= 0 for the inflated disk.

    Each obstacle's motion model is drawn first (uniformly) and its parameters are redrawn until it starts in the
    safe set (and, for waypoints, turns outside the sensing radius), so the mix stays uniform: redrawing the
    model too would favour circles, which start in the safe set most easily. A static obstacle sits on the
    reference at a hit time up to 1 s before the end (near ones lie in the collision cone of the initial
    velocity: h(0) < 0). A model that finds no such start in 300 draws is replaced by another."""
    v = prep.variant
    rng = np.random.default_rng(seed)
    n = int(rng.integers(v.n_obstacles[0], v.n_obstacles[1] + 1))
    model, ref, x0 = prep.model, prep.reference, prep.x0
    p0, v0 = model.position(x0), model.velocity(x0)
    inflate = prep.vehicle.radius_m + prep.vehicle.safety.margin_m
    sp = prep.vehicle.safety
    # with activation "always" every row is on from t = 0 and the Theorem needs h(0) >= 0; the other rules switch
    # a row on when the obstacle comes near, violated or not (then it recovers), and the invariance claim of a
    # row starts only once its h >= 0, so h(0) may be < 0 (a static obstacle ahead always starts so)
    watch = math.inf if sp.activation == "always" else -math.inf
    out: list[ObstacleTruth] = []
    for _ in range(20 * n):
        if len(out) == n:
            break
        kind = str(rng.choice(v.motions))
        for _ in range(300):
            hi = max(v.t_hit_s[1], v.duration_s - 1.0) if kind == "static" else v.t_hit_s[1]
            t_hit = rng.uniform(v.t_hit_s[0], hi)
            s = ref(t_hit)
            speed = rng.uniform(*v.speed_mps)
            if v.from_ahead:
                heading = math.atan2(s.v[1], s.v[0]) + math.pi + rng.uniform(-math.pi / 2, math.pi / 2)
            else:
                heading = rng.uniform(0.0, 2.0 * math.pi)
            radius = rng.uniform(*v.obstacle_radius_m)
            motion = _motion(kind, np.asarray(s.p, float), heading, speed, t_hit, rng)
            po, vo, _ = motion.state(0.0)
            r_enf = radius + inflate
            gap = float(np.linalg.norm(po - p0)) - r_enf
            if gap < 0.3 or (gap <= watch and float(c3bf_value(po - p0, vo - v0, r_enf)) < 0.0):
                continue
            if isinstance(motion, Waypoints) and not _corner_outside(prep, motion, radius):
                continue
            out.append(ObstacleTruth(f"o{len(out)}_{kind}", radius, motion, v.estimator))
            break
    if len(out) < n:
        raise RuntimeError(f"{v.name} seed {seed}: no obstacle set starting in the safe set")
    return Episode(x0, tuple(out))


def episode_seed(v: Variant, chunk: int, j: int) -> int:
    """The seed of candidate j of chunk ``chunk`` (unique within the campaign)."""
    return v.seed * 10_000_000 + chunk * 10_000 + j


class EpisodeSquares:
    """The SquareDisturbance of each episode's own seed, stacked over a batch (the collision-course check runs a
    batch of candidates with exactly the disturbance each will have alone)."""

    def __init__(self, d_bar: float, seeds: Sequence[int]) -> None:
        parts = [SquareDisturbance(d_bar, 1, seed=int(s)) for s in seeds]
        self.d_bar = d_bar
        self._f = np.concatenate([p._f for p in parts])
        self._phi = np.concatenate([p._phi for p in parts])

    def __call__(self, t_s: float, x: np.ndarray) -> np.ndarray:
        return self.d_bar * np.where(np.sin(2.0 * np.pi * self._f * t_s + self._phi) >= 0.0, 1.0, -1.0)

    def grid(self, ts: Any) -> np.ndarray:
        t = np.asarray(ts, float)[:, None, None]
        return self.d_bar * np.where(np.sin(2.0 * np.pi * self._f * t + self._phi) >= 0.0, 1.0, -1.0)


def free_clearance(prep: Prepared, seeds: Sequence[int], episodes: Sequence[Episode]) -> np.ndarray:
    """(B, M) min true clearance per obstacle without the safety filter (NaN where an episode has fewer)."""
    truth = [Episode(ep.x0, tuple(dataclasses.replace(o, estimator="truth") for o in ep.obstacles))
             for ep in episodes]
    r = simulate_batch(prep.free_vehicle, prep.cfg.run, truth, duration_s=prep.variant.duration_s,
                       mocap=MocapConfig(), seed=0, disturbance=EpisodeSquares(prep.d_bar, seeds),
                       safety_filter=False, model=prep.model, reference=prep.reference)
    c = np.where(np.isnan(r.clearance), np.inf, r.clearance).min(axis=1)
    return np.where(np.isnan(r.obstacle_radius_m), np.nan, c)


def collision_courses(prep: Prepared, chunk: int, n: int, per_round: int | None = None
                      ) -> tuple[list[tuple[int, Episode, list[float]]], int, int]:
    """The first ``n`` candidates of a chunk (in seed order) on which every obstacle collides without the
    filter and that an escape maneuver avoids (:func:`escape_clearance`): [(seed, episode, free clearance per
    obstacle)], how many candidates were examined, and how many of those collision courses were traps (no
    escape of the family)."""
    per_round = per_round or max(2 * n, 4)
    out: list[tuple[int, Episode, list[float]]] = []
    drawn = examined = traps = 0
    for _ in range(40):
        seeds = [episode_seed(prep.variant, chunk, drawn + j) for j in range(per_round)]
        eps = [make_episode(prep, s) for s in seeds]
        drawn += per_round
        free = free_clearance(prep, seeds, eps)
        for s, ep, c in zip(seeds, eps, free):
            examined += 1
            c = c[:len(ep.obstacles)]
            if not (c < 0.0).all():
                continue
            if escape_clearance(prep, ep, s) < 0.0:
                traps += 1
                continue
            out.append((s, ep, [float(x) for x in c]))
            if len(out) == n:
                return out, examined, traps
    raise RuntimeError(f"{prep.variant.name} chunk {chunk}: only {len(out)} of {n} collision courses in {drawn}")


# -------------------------------------------------------------------------------------------------- escapes
ESCAPE_RATE_HZ = 100.0     # the escape check's RK4 step (the episodes run at 1 kHz)
ESCAPE_GAIN = 10.0         # 1/s, the saturated speed / steering loops of the escape maneuvers
TURN_DURATIONS_S = (0.5, 1.0, 2.0, math.inf)


def _escape_targets(prep: Prepared) -> list[tuple[float, ...]]:
    """The escape family: quadrotor (vx, vy) velocity targets (rest, 16 directions at 1 and 2 m/s); rovers
    (speed target, turn target, turn duration): speed v_min / initial / v_max, turn hard or half either way or
    straight, held for 0.5 / 1 / 2 s (then straight) or for the whole episode."""
    lim = prep.vehicle.vehicle_limits()
    if prep.variant.kind == "quadrotor":
        out = [(0.0, 0.0)]
        for speed in (1.0, 2.0):
            for i in range(16):
                th = 2.0 * math.pi * i / 16
                out.append((speed * math.cos(th), speed * math.sin(th)))
        return out
    turn = lim.steer_max_rad if prep.variant.kind == "ackermann" else lim.yaw_rate_max_radps
    v0 = float(prep.model.speed(prep.x0))
    floor = lim.v_min_mps + prep.d_bar / ESCAPE_GAIN + 1e-3  # the loop's steady-state offset under d
    out = []
    for vt in (floor, min(max(v0, floor), lim.v_max_mps), lim.v_max_mps):
        out.append((vt, 0.0, math.inf))
        for tt in (-turn, -turn / 2, turn / 2, turn):
            for dur in TURN_DURATIONS_S:
                out.append((vt, tt, dur))
    return out


def escape_clearance(prep: Prepared, ep: Episode, seed: int) -> float:
    """The largest min true clearance over the episode that an open-loop escape maneuver of the family keeps,
    from the episode's initial state, under the episode's own disturbance and the vehicle's limits (RK4 at
    100 Hz, clearance at every step against the true obstacle paths). >= 0: the collision course is avoidable
    (a sufficient test: a scenario it finds no escape for may still be avoidable)."""
    v = prep.variant
    kind = v.kind
    lim = prep.vehicle.vehicle_limits()
    box_lo, box_hi = lim.input_box(kind)
    targets = np.array(_escape_targets(prep), float)
    B = targets.shape[0]
    n_tick = int(round(v.duration_s * prep.cfg.run.control_rate_hz))
    n_sub = max(1, int(round(ESCAPE_RATE_HZ / prep.cfg.run.control_rate_hz)))
    h = 1.0 / (prep.cfg.run.control_rate_hz * n_sub)
    t_steps = (np.arange(n_tick * n_sub) + 1) * h
    obs_p = np.stack([_grid(o.motion, t_steps)[0] for o in ep.obstacles], axis=1)  # (K, M, 2)
    r_comb = np.array([o.radius_m for o in ep.obstacles]) + prep.vehicle.radius_m
    dist = EpisodeSquares(prep.d_bar, [seed] * B)
    x = np.repeat(np.asarray(prep.x0, float)[None, :], B, axis=0)
    dyn = prep.model.native_dynamics
    best = np.full(B, math.inf)
    p0 = prep.model.position(x)
    best = np.minimum(best, (np.linalg.norm(obs_p[0][None] - p0[:, None], axis=-1) - r_comb).min(axis=1))
    from sim.physics import rk4_step

    smax = lim.steer_max_rad if kind == "ackermann" else None
    for k in range(n_tick):
        t0 = k * n_sub * h
        if kind == "quadrotor":
            u = np.clip(ESCAPE_GAIN * (targets - x[:, 2:4]), box_lo, box_hi)
        else:
            turning = t0 < targets[:, 2]
            tt = np.where(turning, targets[:, 1], 0.0)
            u1 = ESCAPE_GAIN * (targets[:, 0] - x[:, 3])
            u2 = ESCAPE_GAIN * (tt - x[:, 4]) if kind == "ackermann" else tt
            u = np.clip(np.stack([u1, u2], -1), box_lo, box_hi)
        d = dist.grid(t0 + np.arange(n_sub) * h)
        for j in range(n_sub):
            x = rk4_step(dyn, x, u + d[j], h)
            if smax is not None:
                np.clip(x[:, 4], -smax, smax, out=x[:, 4])
            pk = prep.model.position(x)
            gap = np.linalg.norm(obs_p[k * n_sub + j][None] - pk[:, None], axis=-1) - r_comb
            best = np.minimum(best, gap.min(axis=1))
    return float(best.max())


def _grid(motion: Any, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    states = getattr(motion, "states", None)
    return states(t) if states is not None else motion_states(motion, t)


# -------------------------------------------------------------------------------------------------- scoring
def invariance(h: np.ndarray, enforced: np.ndarray, jump: np.ndarray) -> tuple[int, float, int, int]:
    """Forward invariance over the claimed ticks (module doc). h, enforced (on, not recovering, QP ok), jump:
    (T, M). Returns (claimed ticks, min h over them, ticks with h < -H_TOL, corner ticks not claimed)."""
    T, M = h.shape
    seg = np.zeros(M, bool)
    claimed = bad = corners = 0
    h_min = math.inf
    for k in range(T):
        if k:
            corners += int(np.count_nonzero(seg & jump[k]))
            seg = seg & ~jump[k]
            if seg.any():
                hk = h[k, seg]
                claimed += int(seg.sum())
                bad += int(np.count_nonzero(~(hk >= -H_TOL)))
                h_min = min(h_min, float(np.min(hk)))
        seg = enforced[k] & (seg | (h[k] >= 0.0))
    return claimed, h_min, bad, corners


class FallbackTap:
    """simulate_batch's on_step hook: the filter's fallback_reason / fallback_action per fallback tick."""

    def __init__(self) -> None:
        self.reasons: Counter[str] = Counter()
        self.actions: Counter[str] = Counter()
        self.min_h_active = math.inf   # SafetyResult.min_h_active over every tick (also non-claimed ones)

    def __call__(self, b: int, k: int, out: Any) -> None:
        s = out.safety
        if s.fallback:
            self.reasons[s.fallback_reason or s.status] += 1
            self.actions[s.fallback_action or "?"] += 1
        if s.min_h_active < self.min_h_active:
            self.min_h_active = float(s.min_h_active)


def run_episode(prep: Prepared, seed: int, episode: Episode | None = None, *, keep: bool = False
                ) -> dict[str, Any]:
    """Simulate one episode with the filter, alone (batch of one, seeded by its own seed); its score."""
    v = prep.variant
    ep = episode if episode is not None else make_episode(prep, seed)
    tap = FallbackTap()
    c0, w0 = time.process_time(), time.perf_counter()
    r = simulate_batch(prep.vehicle, prep.cfg.run, [ep], duration_s=v.duration_s, mocap=prep.mocap, seed=seed,
                       disturbance=SquareDisturbance(prep.d_bar, 1, seed=seed), model=prep.model,
                       reference=prep.reference, on_step=tap, mocap_history_s=v.mocap_history_s)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    score = score_episode(prep, r, seed, ep, tap)
    score.update(cpu_s=cpu, wall_s=wall)
    if keep:
        score["result"] = r
    return score


def score_episode(prep: Prepared, r: SimResult, seed: int, ep: Episode, tap: FallbackTap) -> dict[str, Any]:
    v = prep.variant
    M = len(ep.obstacles)
    dt = 1.0 / r.control_rate_hz
    # the velocity-jump (waypoint corner) test needs the true obstacle acceleration at the ticks
    acc = np.stack([motion_states(o.motion, r.t)[2] for o in ep.obstacles], axis=1)
    vel = r.obs_v[0, :, :M]
    jump = np.zeros((r.t.size, M), bool)
    dv = vel[1:] - vel[:-1] - 0.5 * (acc[1:] + acc[:-1]) * dt
    jump[1:] = np.linalg.norm(dv, axis=-1) > JUMP_TOL_MPS
    enforced = r.on[0, :, :M] & ~r.recovering[0, :, :M] & r.ok[0][:, None]
    claimed, h_min_f, bad_f, corners = invariance(r.h[0, :, :M], enforced, jump)
    _, h_min_t, bad_t, _ = invariance(r.h_true[0, :, :M], enforced, jump)
    clear = r.clearance[0, :, :M]
    cmin = float(np.min(clear))
    k_min, j_min = np.unravel_index(int(np.argmin(clear)), clear.shape)
    x = r.x[0]
    limits: dict[str, int] = {}
    excess: dict[str, float] = {}
    if v.kind != "quadrotor":
        lim = prep.vehicle.vehicle_limits()
        limits["v_below_min"] = int(np.count_nonzero(x[:, 3] < lim.v_min_mps - 1e-9))
        limits["v_above_max"] = int(np.count_nonzero(x[:, 3] > lim.v_max_mps + 1e-9))
        excess["v_below_min_mps"] = float(max(0.0, lim.v_min_mps - x[:, 3].min()))
        excess["v_above_max_mps"] = float(max(0.0, x[:, 3].max() - lim.v_max_mps))
        if v.kind == "ackermann":
            limits["steer_beyond_max"] = int(np.count_nonzero(np.abs(x[:, 4]) > lim.steer_max_rad + 1e-9))
            excess["steer_beyond_max_rad"] = float(max(0.0, np.abs(x[:, 4]).max() - lim.steer_max_rad))
    sp = prep.vehicle.safety_params(prep.cfg.run.control_rate_hz)
    track = r.track_counters[0] if r.track_counters else {}
    return {
        "variant": v.name, "seed": int(seed), "obstacles": M,
        "motions": [o.name.split("_", 1)[1] for o in ep.obstacles],
        "ticks": int(r.t.size), "collided": bool(cmin < 0.0), "min_clearance_m": cmin,
        "min_clearance_t_s": float(r.t[k_min]), "min_clearance_obstacle": ep.obstacles[int(j_min)].name,
        "fallback_ticks": int(r.fallback[0].sum()), "fallback_reasons": dict(tap.reasons),
        "fallback_actions": dict(tap.actions), "recovering_ticks": int(r.recovering[0].sum()),
        "filter_active": bool(r.on[0].any()),
        "claimed_ticks": claimed, "corner_ticks": corners,
        "min_h_claimed": h_min_f, "violations": bad_f,
        "min_h_true_claimed": h_min_t, "violations_true": bad_t,
        "min_h_active": tap.min_h_active,
        "max_iterations": int(r.iterations[0].max()),
        "iteration_bound": int(3 * sp.qp_max_iter * (sp.qp_max_iter_in + 1)),
        "d_at_bound": bool(np.allclose(r.d_max[0], prep.d_bar)),
        "limit_violations": limits, "limit_excess": excess,
        "track_rejected": int(track.get("rejected", 0)), "track_accepted": int(track.get("accepted", 0)),
    }
