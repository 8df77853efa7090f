"""`coneguard simulate CASE.toml --out DIR`: the closed loop of the paper without MAVLink.

One control tick (``run.control_rate_hz``, zero-order hold until the next tick) is the mission app's:

    measured state (truth + optional noise) --+
    obstacle tracks (mocap samples -> mission.tracks.ObstacleHub, or the truth) --> control.step.ControlStep:
        SMC u_smc (Eq. eqn:control_law_simplified) -> C3BF-QP u* (Eq. eq:main_qp_tv) -> one tick record
    u* --> the true native dynamics (sim.plant.Plant: Eq. eqn: sys with w = u* + d, RK4 at
           ``run.physics_rate_hz`` >= 1 kHz, d(t) matched, ||d||_inf <= d_bar)

The app and this simulator differ only in where the state comes from and where the input goes: the app
flying the perfect autopilot (sim.perfect_autopilot) gives this trajectory tick for tick.

The loop is the pure function :func:`simulate_batch` over a BATCH of independent episodes of one vehicle:
the physics and the disturbance are vectorized over the leading episode axis (one episode runs in floats);
the control step (one ProxSuite problem per episode, built once) and the obstacle hubs run per episode per
tick. :func:`run_case` runs one vehicle of a mission config (batch of one). Everything is returned as arrays
in a :class:`SimResult` (the step's records plus the ground truth); :func:`write_run` writes ``log.csv``
(the app's vehicle log schema, mission.flightlog.vehicle_layout), ``metrics.json`` and the plots.

Ground truth for scoring: the clearance (centre distance minus combined radius) is evaluated at EVERY
physics step against the true obstacle positions (a collision between two control ticks is not missed);
``h_true`` is the C3BF value at each tick with the true obstacle state, beside the filter's own ``h``
computed on the estimated tracks.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from control.cbf import ObstacleSet, c3bf_value
from control.models import PlanarModel
from control.step import SLACK_TOL, ControlStep, StepOutput, record_columns
from links.pose_codec import PoseSample
from mission.config import MissionConfig, MocapConfig, RunConfig, VehicleConfig, load_config
from mission.metrics import MetricsParams, compute_metrics
from mission.tracks import PARK_DISTANCE_M, VERTICAL_MARGIN_M, BodySpec, ObstacleHub, intervals_overlap, vertical_interval
from sim.physics import Disturbance, SinusoidDisturbance
from sim.plant import Plant, substeps
from sim.scripted import ObstacleMotion, Waypoints, motion_states

Array = NDArray[np.float64]



# --------------------------------------------------------------------------------------------------
# Episode description
# --------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ObstacleTruth:
    """A scripted obstacle of one episode: its true motion and how the controller sees it."""

    name: str
    radius_m: float
    motion: ObstacleMotion
    estimator: str = "auto"    # auto | constant_velocity | circle | truth
    height_m: float = math.inf  # vertical extent (inf: a column at every height)
    vertical: str = "ground"    # ground: z in [0, height_m]; measured: z +- height_m / 2 (scripted z = 0)

    def z_interval(self) -> tuple[float, float]:
        return vertical_interval(self.vertical, self.height_m, 0.0)


@dataclass(frozen=True)
class Episode:
    """One closed-loop run: native initial state and its obstacles."""

    x0: Array
    obstacles: tuple[ObstacleTruth, ...] = ()


# --------------------------------------------------------------------------------------------------
# Result
# --------------------------------------------------------------------------------------------------

@dataclass
class SimResult:
    """Arrays of a batch of B episodes over T control ticks and M obstacles (padded with NaN).

    ``records`` (B, T, C) holds every tick's control-step record (control.step, columns ``columns``); the
    named fields below are views of it, beside the ground truth that only a simulation has.
    """

    kind: str
    state_names: tuple[str, ...]
    obstacle_names: tuple[tuple[str, ...], ...]   # per episode
    obstacle_radius_m: Array                       # (B, M), NaN where padded
    robot_radius_m: float
    lambda_: float
    control_rate_hz: float
    columns: tuple[str, ...]  # of records (the obstacle columns of the widest episode)
    records: Array            # (B, T, C) control-step records
    status: NDArray[np.str_]  # (B, T)
    t: Array                  # (T,)
    x: Array                  # (B, T, n) true native state at the tick
    e1_true: Array            # (B, T, 2) p_ref - true p (the tracking error that is scored)
    h_true: Array             # (B, T, M) C3BF value with the true obstacle state
    clearance: Array          # (B, T, M) min over the physics steps of [t, t + dt) of the true clearance
    obs_p: Array              # (B, T, M, 2) true obstacle positions at the tick
    obs_v: Array              # (B, T, M, 2) true obstacle velocities at the tick
    obs_est_p: Array          # (B, T, M, 2) estimated obstacle positions used by the filter
    d_max: Array              # (B, T) max over the tick's physics steps of ||d||_inf (check of the bound)
    fence_clearance: Array | None = None   # (B, T) min over [t, t + dt) of the true distance to the fence
    vertical_clear: NDArray[np.bool_] | None = None  # (B, M) obstacle above / below the vehicle: no row, not scored
    track_counters: tuple[dict[str, int], ...] = ()  # per episode: its obstacle hub's counters (gate drops etc.)

    def col(self, name: str) -> Array:
        """(B, T) view of one record column."""
        return self.records[..., self.columns.index(name)]

    def _pair(self, a: str, b: str) -> Array:
        i = self.columns.index(a)
        assert self.columns[i + 1] == b
        return self.records[..., i:i + 2]

    @property
    def batch(self) -> int:
        return self.x.shape[0]

    @property
    def e1(self) -> Array:
        """(B, T, 2) on the measured state (what the controller used)."""
        return self._pair("e1_x_m", "e1_y_m")

    @property
    def e2(self) -> Array:
        return self._pair("e2_x_mps", "e2_y_mps")

    @property
    def S(self) -> Array:
        return self._pair("S_x", "S_y")

    @property
    def u_smc(self) -> Array:
        return self._pair("u_smc_1", "u_smc_2")

    @property
    def u(self) -> Array:
        """(B, T, 2) u* applied over [t, t + dt)."""
        return self._pair("u_1", "u_2")

    @property
    def ok(self) -> NDArray[np.bool_]:
        return self.col("ok") > 0.5

    @property
    def fallback(self) -> NDArray[np.bool_]:
        return self.col("fallback") > 0.5

    @property
    def iterations(self) -> NDArray[np.int64]:
        return self.col("qp_iterations").astype(np.int64)

    @property
    def slack_max(self) -> Array:
        return self.col("slack_max")

    @property
    def correction(self) -> Array:
        return self.col("correction")

    @property
    def active_rows(self) -> NDArray[np.int64]:
        return self.col("active_rows").astype(np.int64)

    @property
    def min_h(self) -> Array:
        return self.col("min_h")

    def _obstacle_cols(self, prefix: str) -> Array:
        m = self.obstacle_radius_m.shape[1]
        first = len(self.columns) - 3 * m
        return self.records[..., first:].reshape(self.records.shape[:2] + (m, 3))[..., ("h", "on", "rec").index(prefix)]

    @property
    def on(self) -> NDArray[np.bool_]:
        """(B, T, M) obstacle row switched on by the activation rule."""
        return self._obstacle_cols("on") > 0.5

    @property
    def recovering(self) -> NDArray[np.bool_]:
        """(B, T, M) row enforced by the recovery barrier instead of the C3BF."""
        return self._obstacle_cols("rec") > 0.5

    @property
    def h(self) -> Array:
        """(B, T, M) the filter's C3BF value on the estimated tracks (NaN if absent)."""
        return self._obstacle_cols("h")

    @property
    def min_clearance(self) -> Array:
        """(B, T) min over obstacles of the clearance (+inf without obstacles)."""
        if self.clearance.shape[-1] == 0:
            return np.full(self.clearance.shape[:2], np.inf)
        c = np.where(np.isnan(self.clearance), np.inf, self.clearance)
        return c.min(axis=-1)

    def metrics(self, episode: int = 0, params: MetricsParams | None = None) -> dict[str, Any]:
        """metrics.json of one episode (see mission.metrics), scored on the truth (true position and clearance,
        the fence distance of the true disk at every physics step)."""
        b = episode
        return compute_metrics(
            t_s=self.t, e1=self.e1_true[b], S=self.S[b], lambda_=self.lambda_,
            obstacle_on=self.on[b].any(axis=-1) if self.on.shape[-1] else np.zeros(self.t.size, bool),
            clearance=self.clearance[b], h=self.h[b],
            fallback=self.fallback[b], slack_active=self.slack_max[b] > SLACK_TOL, iterations=self.iterations[b],
            fence_clearance=None if self.fence_clearance is None else self.fence_clearance[b],
            schedule_offset=self.col("ref_offset_s")[b], rejoin_state=self.col("rejoin_state")[b], params=params)

    def verdict(self, episode: int = 0, params: MetricsParams | None = None) -> dict[str, Any]:
        """metrics.json of one episode with its verdict (mission.verdict; a simulation runs to its end)."""
        from mission.verdict import decide

        prm = params or MetricsParams()
        m = self.metrics(episode, prm)
        m["verdict"], m["verdict_reasons"] = decide(m, max_tracking_error_m=prm.max_tracking_error_m)
        return m


# --------------------------------------------------------------------------------------------------
# Obstacle truth, vectorized in time
# --------------------------------------------------------------------------------------------------

def waypoint_states(motion: Waypoints, t_s: Array) -> tuple[Array, Array, Array]:
    """(p, v, a) of a Waypoints motion at an array of times t >= 0, each (K, 2): Waypoints.state vectorized
    (the same arithmetic per element, so the same values; sim.scripted.motion_states calls state per time,
    ~80 us each, which made a waypoint obstacle most of a simulation's cost on the 1 kHz truth grid)."""
    t = np.asarray(t_s, float)
    pts = np.asarray(motion.points_enu_m, float)
    if motion.loop:
        pts = np.vstack([pts, pts[:1]])
    seg = np.diff(pts, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    total = float(lengths.sum())
    zero = np.zeros((t.size, 2))
    if total == 0.0 or motion.speed_mps == 0.0:
        return np.broadcast_to(pts[0], (t.size, 2)).copy(), zero, zero.copy()
    s = motion.speed_mps * t
    s = np.mod(s, total) if motion.loop else np.minimum(s, total)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    i = np.minimum(np.searchsorted(cum, s, side="right") - 1, len(lengths) - 1)
    safe = np.where(lengths > 0, lengths, 1.0)
    u = np.where((lengths > 0)[:, None], seg / safe[:, None], 0.0)[i]
    p = pts[i] + u * (s - cum[i])[:, None]
    moving = np.full(t.size, True) if motion.loop else s < total
    v = np.where(moving[:, None], u * motion.speed_mps, 0.0)
    return p, v, zero.copy()


def _motion_grid(motion: ObstacleMotion, t_s: Array) -> tuple[Array, Array, Array]:
    """(p, v, a) at an array of times: a motion's own vectorized ``states(t)`` if it has one, the vectorized
    Waypoints for t >= 0, else sim.scripted.motion_states."""
    states = getattr(motion, "states", None)
    if states is not None:
        return states(t_s)
    if type(motion) is Waypoints and t_s.size and float(np.min(t_s)) >= 0.0:
        return waypoint_states(motion, t_s)
    return motion_states(motion, t_s)


def _truth_grid(episodes: Sequence[Episode], t_s: Array, m: int) -> tuple[Array, Array, Array]:
    """True obstacle (p, v, a) on a time grid: (B, K, M, 2), NaN where an episode has fewer obstacles."""
    out = np.full((3, len(episodes), t_s.size, m, 2), np.nan)
    for b, ep in enumerate(episodes):
        for j, ob in enumerate(ep.obstacles):
            p, v, a = _motion_grid(ob.motion, t_s)
            out[0, b, :, j], out[1, b, :, j], out[2, b, :, j] = p, v, a
    return out[0], out[1], out[2]


#: The obstacle hub's measurement noise floor (the mission app's hub uses it too).
HUB_MIN_MEAS_STD_M = 0.002


class EpisodeObstacles:
    """The ObstacleSet of one episode each tick, the way the mission app gets it: the estimated obstacles
    through mission.tracks.ObstacleHub fed with mocap samples (one tracker per body, the same refits and
    query-time extrapolation), the ``estimator = "truth"`` ones from their scripted motion."""

    def __init__(self, obstacles: Sequence[ObstacleTruth], meas_std_m: float,
                 z_interval_m: tuple[float, float] | None = None, vertical_margin_m: float = VERTICAL_MARGIN_M) -> None:
        self.obstacles = tuple(obstacles)
        self.names = tuple(o.name for o in obstacles)
        self.radius = np.array([o.radius_m for o in obstacles], float)
        est = [o for o in obstacles if o.estimator != "truth"]
        self.truth_rows = [j for j, o in enumerate(obstacles) if o.estimator == "truth"]
        self.hub = ObstacleHub([BodySpec(o.name, o.radius_m, o.estimator, height_m=o.height_m,
                                         vertical=o.vertical) for o in est],  # type: ignore[arg-type]
                               meas_std_m=max(meas_std_m, HUB_MIN_MEAS_STD_M),
                               vertical_margin_m=vertical_margin_m) if est else None
        self.est_names = tuple(o.name for o in est)
        self.z_interval = z_interval_m
        # the vehicle's own z interval against each body's (scripted bodies stay at z = 0): which are no rows
        self.vertical_clear = np.array([z_interval_m is not None and
                                        not intervals_overlap(o.z_interval(), z_interval_m, vertical_margin_m)
                                        for o in obstacles], bool)

    def feed(self, j: int, t_s: float, p: Array) -> None:
        """A mocap sample of obstacle j (local receive time = its stamp: no transport in a simulation)."""
        if self.hub is not None and self.obstacles[j].estimator != "truth":
            self.hub.on_sample(PoseSample(self.names[j], t_s, (float(p[0]), float(p[1]), 0.0), None, None, t_s, "sim"))

    def at(self, t_s: float, p_self: Array, truth_p: Array, truth_v: Array, truth_a: Array) -> ObstacleSet:
        if not self.names:
            return ObstacleSet.empty()
        if not self.truth_rows:
            return self.hub.for_vehicle(self.names, t_s, p_self, self.z_interval).obstacles  # type: ignore[union-attr]
        p, v, a = truth_p.copy(), truth_v.copy(), truth_a.copy()
        if self.hub is not None:
            vo = self.hub.for_vehicle(self.est_names, t_s, p_self, self.z_interval).obstacles
            rows = [j for j in range(len(self.names)) if j not in self.truth_rows]
            p[rows], v[rows], a[rows] = vo.p, vo.v, vo.a
        for j in self.truth_rows:  # a vertically clear truth row is parked like the hub parks its bodies
            if self.vertical_clear[j]:
                p[j] = np.asarray(p_self, float)[:2] + PARK_DISTANCE_M + 10.0 * j
                v[j] = a[j] = 0.0
        return ObstacleSet(p, v, a, self.radius)


# --------------------------------------------------------------------------------------------------
# The closed loop
# --------------------------------------------------------------------------------------------------

def make_step(vehicle: VehicleConfig, run: RunConfig, obstacle_names: Sequence[str], *, model: PlanarModel | None = None,
              reference: Any = None, timer: Any = None, record: Array | None = None) -> ControlStep:
    """The control step of a vehicle (the one the mission app builds for it too): its controller, filter (with
    its geofence) and rejoin."""
    model = model if model is not None else vehicle.make_model()
    reference = reference if reference is not None else vehicle.make_reference()
    return ControlStep(model, reference, vehicle.smc_params(), vehicle.safety_params(run.control_rate_hz),
                       vehicle.vehicle_limits(), vehicle.radius_m, obstacle_names, record=record, timer=timer,
                       rejoin=vehicle.rejoin_params(), geofence=vehicle.make_geofence())


def vehicle_z_interval(vehicle: VehicleConfig) -> tuple[float, float] | None:
    """The vehicle's own vertical interval in the simulation (the quadrotor around altitude_m, rovers from the
    ground); None without a height (every obstacle is a row)."""
    if vehicle.height_m is None:
        return None
    return vertical_interval("measured" if vehicle.kind == "quadrotor" else "ground", vehicle.height_m,
                             vehicle.altitude_m if vehicle.kind == "quadrotor" else 0.0)


def fence_clearance_of(fence: Any, p: Array, radius_m: float) -> Array:
    """control.geofence.Geofence.clearance vectorized over points p (..., 2)."""
    ki, ko, off = fence.halfplanes()
    best = np.full(p.shape[:-1], np.inf)
    if ki.shape[0]:
        best = np.min(ki[:, 2] - p @ ki[:, :2].T, axis=-1)
    for q in range(len(off) - 1):
        e = ko[off[q]:off[q + 1]]
        best = np.minimum(best, np.max(p @ e[:, :2].T - e[:, 2], axis=-1))
    return best - radius_m


def simulate_batch(vehicle: VehicleConfig, run: RunConfig, episodes: Sequence[Episode], *,
                   duration_s: float | None = None, mocap: MocapConfig | None = None,
                   disturbance: Disturbance | None = None, seed: int | None = None,
                   model: PlanarModel | None = None, reference: Any = None, safety_filter: bool = True,
                   vertical_margin_m: float = VERTICAL_MARGIN_M,
                   on_step: Callable[[int, int, StepOutput], None] | None = None,
                   mocap_history_s: float = 0.0) -> SimResult:
    """Run B = len(episodes) independent closed loops of one vehicle (a pure function of its inputs).

    Every tick of every episode is one :class:`control.step.ControlStep` call (the mission app's step),
    and the true vehicles are one :class:`sim.plant.Plant` (the perfect-autopilot backend's physics).
    ``safety_filter=False`` applies u_smc clipped to the input box instead of u*, without calling the QP
    (to show that a scenario is a genuine collision course: without the filter the disks overlap).

    ``disturbance`` defaults to the seeded sinusoid-plus-noise d(t) of sim.physics with the vehicle's
    ``disturbance.d_bar``; ``mocap`` (rate, noise, dropout) feeds the estimators of non-truth obstacles.
    ``on_step(episode, tick, output)``, when given, sees every step's full output (e.g. the filter's
    fallback_reason, which the record does not carry); it must not modify it. ``mocap_history_s`` > 0 feeds
    the estimators the mocap samples of [-mocap_history_s, 0) before the first tick (a mocap that tracked the
    obstacles before the episode started; their motions must be defined for t < 0); 0 starts them at t = 0.
    """
    if not (math.isfinite(mocap_history_s) and mocap_history_s >= 0.0):
        raise ValueError(f"mocap_history_s must be finite and >= 0, got {mocap_history_s!r}")
    if not episodes:
        raise ValueError("simulate_batch needs at least one episode")
    model = model if model is not None else vehicle.make_model()
    reference = reference if reference is not None else vehicle.make_reference()
    mocap = mocap if mocap is not None else MocapConfig()
    seed = run.seed if seed is None else seed
    duration = run.duration_s if duration_s is None else duration_s
    B = len(episodes)
    M = max((len(ep.obstacles) for ep in episodes), default=0)
    n = len(model.state_names)
    rng = np.random.default_rng([seed, 0x5EED])
    d_bar = float(vehicle.disturbance.d_bar or 0.0)
    if disturbance is None:
        disturbance = SinusoidDisturbance(d_bar, B, seed=seed)

    ctrl_dt = 1.0 / run.control_rate_hz
    T = int(math.floor(duration * run.control_rate_hz + 1e-9))
    n_sub, sub_dt = substeps(run.control_rate_hz, run.physics_rate_hz)
    t = np.arange(T) * ctrl_dt

    radius = np.full((B, M), np.nan)
    for b, ep in enumerate(episodes):
        radius[b, :len(ep.obstacles)] = [ob.radius_m for ob in ep.obstacles]
    r_comb = radius + vehicle.radius_m
    widest = max(episodes, key=lambda ep: len(ep.obstacles))
    pad_names = [ob.name for ob in widest.obstacles]
    limits = vehicle.vehicle_limits()
    steps = []
    for ep in episodes:
        names = [ob.name for ob in ep.obstacles]
        st = make_step(vehicle, run, names, model=model, reference=reference)
        st.filtered = safety_filter
        steps.append(st)
    columns = record_columns(model.state_names, pad_names)
    C = len(columns)
    records = np.full((B, T, C), np.nan)
    status = np.full((B, T), "", dtype=object)
    z_self = vehicle_z_interval(vehicle)
    views = [EpisodeObstacles(ep.obstacles, mocap.position_noise_std_m, z_self, vertical_margin_m) for ep in episodes]
    vclear = np.zeros((B, M), bool)
    for b, view in enumerate(views):
        vclear[b, :len(view.vertical_clear)] = view.vertical_clear
    fence = vehicle.make_geofence()
    fence_clr = np.full((B, T), np.nan) if fence is not None else None

    # ground truth on the physics grid (clearance at every physics step) and the mocap grid
    t_phys = (np.arange(T * n_sub) + 1) * sub_dt                  # end of each physics step
    truth_phys_p = _truth_grid(episodes, t_phys, M)[0]            # (B, T*n_sub, M, 2)
    tick_p, tick_v, tick_a = _truth_grid(episodes, t, M)          # (B, T, M, 2)
    n_hist = int(math.floor(mocap_history_s * mocap.rate_hz + 1e-9))
    n_mocap = int(math.floor(duration * mocap.rate_hz + 1e-9)) + 1 + n_hist
    t_mocap = (np.arange(n_mocap) - n_hist) / mocap.rate_hz
    mocap_p = _truth_grid(episodes, t_mocap, M)[0]
    if mocap.position_noise_std_m > 0:
        mocap_p = mocap_p + rng.normal(scale=mocap.position_noise_std_m, size=mocap_p.shape)
    mocap_ok = rng.random(mocap_p.shape[:3]) >= mocap.dropout    # (B, K, M)
    mocap_next = 0

    pos_std = vehicle.disturbance.position_noise_std_m
    vel_std = vehicle.disturbance.velocity_noise_std_mps
    vel_idx = {"quadrotor": [2, 3], "ackermann": [3], "diffdrive": [3]}[model.kind]

    out_x = np.full((B, T, n), np.nan)
    e1_true = np.full((B, T, 2), np.nan)
    h_true = np.full((B, T, M), np.nan)
    clearance = np.full((B, T, M), np.nan)
    obs_est = np.full((B, T, M, 2), np.nan)
    d_max = np.zeros((B, T))
    steer_sat = limits.steer_max_rad if model.kind == "ackermann" and math.isfinite(limits.steer_max_rad) else None
    plant = Plant(model, np.stack([np.asarray(ep.x0, float).reshape(n) for ep in episodes]), disturbance, sub_dt,
                  steer_sat)
    u_now = np.zeros((B, 2))
    positions = np.empty((n_sub, B, 2))
    track_positions = bool(M) or fence is not None
    for k in range(T):
        tk = float(t[k])
        x = plant.x
        out_x[:, k] = x
        # --- measurement
        xm = x.copy()
        if pos_std > 0:
            xm[:, 0:2] += rng.normal(scale=pos_std, size=(B, 2))
        if vel_std > 0:
            xm[:, vel_idx] += rng.normal(scale=vel_std, size=(B, len(vel_idx)))
        # --- mocap samples up to now feed the estimators
        while mocap_next < n_mocap and t_mocap[mocap_next] <= tk + 1e-12:
            tm = float(t_mocap[mocap_next])
            for b in range(B):
                for j in range(len(episodes[b].obstacles)):
                    if mocap_ok[b, mocap_next, j]:
                        views[b].feed(j, tm, mocap_p[b, mocap_next, j])
            mocap_next += 1
        # --- the control step of each episode
        for b in range(B):
            st = steps[b]
            st.record = records[b, k, :len(st.columns)]  # a narrower episode: a prefix of the widest layout
            nb = len(episodes[b].obstacles)
            obs = views[b].at(tk, xm[b, 0:2], tick_p[b, k, :nb], tick_v[b, k, :nb], tick_a[b, k, :nb])
            res = st(xm[b], tk, obs, dt_s=ctrl_dt, tel_age_s=0.0)
            if on_step is not None:
                on_step(b, k, res)
            st.applied(res.u)
            u_now[b] = res.u
            status[b, k] = res.safety.status
            obs_est[b, k, :nb] = obs.p[:nb]
        e1_true[:, k] = records[:, k, 5:7] - model.position(x)  # p_ref - true p
        # --- true C3BF value at the tick (true obstacle state, true robot state)
        if M:
            p_rel = tick_p[:, k] - model.position(x)[:, None, :]
            v_rel = tick_v[:, k] - model.velocity(x)[:, None, :]
            h_true[:, k] = np.where(np.isnan(radius) | vclear, np.nan, c3bf_value(np.nan_to_num(p_rel),
                                                                         np.nan_to_num(v_rel),
                                                                         np.nan_to_num(r_comb)))
        # --- physics: n_sub RK4 steps with u held, d evaluated at each step start
        d_max[:, k] = plant.advance(u_now, tk, n_sub, positions if track_positions else None)
        if fence_clr is not None:
            p_tick = np.concatenate([model.position(out_x[:, k])[None], positions])  # (1 + n_sub, B, 2)
            fence_clr[:, k] = fence_clearance_of(fence, p_tick, vehicle.radius_m).min(axis=0)
        if M:
            # min over the tick's physics steps and its own start instant
            gap = np.linalg.norm(truth_phys_p[:, k * n_sub:(k + 1) * n_sub] - positions.transpose(1, 0, 2)[:, :, None, :],
                                 axis=-1).min(axis=1) - r_comb
            gap0 = np.linalg.norm(tick_p[:, k] - model.position(out_x[:, k])[:, None, :], axis=-1) - r_comb
            clearance[:, k] = np.where(np.isnan(radius) | vclear, np.nan, np.minimum(gap, gap0))

    names = tuple(tuple(ob.name for ob in ep.obstacles) for ep in episodes)
    return SimResult(
        kind=model.kind, state_names=tuple(model.state_names), obstacle_names=names, obstacle_radius_m=radius,
        robot_radius_m=vehicle.radius_m, lambda_=float(vehicle.controller.lambda_),
        control_rate_hz=run.control_rate_hz, columns=columns, records=records, status=status.astype(str), t=t,
        x=out_x, e1_true=e1_true, h_true=h_true, clearance=clearance, obs_p=tick_p, obs_v=tick_v,
        obs_est_p=obs_est, d_max=d_max, fence_clearance=fence_clr, vertical_clear=vclear,
        track_counters=tuple(dict(v.hub.counters) if v.hub is not None else {} for v in views))


def episode_from_config(cfg: MissionConfig, vehicle: VehicleConfig, model: PlanarModel | None = None,
                        reference: Any = None) -> Episode:
    """The episode a case file describes for one vehicle: its initial state and the file's scripted obstacles."""
    model = model if model is not None else vehicle.make_model()
    obstacles = []
    for ob in cfg.obstacles:
        if ob.source != "scripted":
            raise ValueError(f"{cfg.source}: obstacle {ob.name!r} has source = {ob.source!r}: `coneguard simulate` "
                             "needs scripted obstacles")
        obstacles.append(ObstacleTruth(ob.name, ob.radius_m, ob.make_motion(), ob.estimator,
                                       ob.height_m if ob.height_m is not None else math.inf, ob.vertical))
    return Episode(vehicle.initial_state(model, reference), tuple(obstacles))


def run_case(cfg: MissionConfig, vehicle: int | str = 0, *, duration_s: float | None = None,
             seed: int | None = None, safety_filter: bool = True) -> SimResult:
    """Simulate one vehicle of a case file (a batch of one episode)."""
    veh = cfg.vehicles[vehicle] if isinstance(vehicle, int) else cfg.vehicle(vehicle)
    model = veh.make_model()
    reference = veh.make_reference()
    ep = episode_from_config(cfg, veh, model, reference)
    return simulate_batch(veh, cfg.run, [ep], duration_s=duration_s, mocap=cfg.mocap, seed=seed, model=model,
                          reference=reference, safety_filter=safety_filter,
                          vertical_margin_m=cfg.tracks.vertical_margin_m)


# --------------------------------------------------------------------------------------------------
# Files: log.csv, metrics.json, plots
# --------------------------------------------------------------------------------------------------

def log_rows(result: SimResult, episode: int = 0) -> tuple[Any, Array, list[list[str]]]:
    """(layout, numeric rows (T, C), text rows) of one episode in the one vehicle log schema
    (mission.flightlog.vehicle_layout: what the mission app writes). A simulation knows the truth, so the
    position, state and e1 columns are the true ones (the controller's measured view is in the records),
    ``obs_*`` and ``clearance_*`` are the true obstacles, and the app-only columns hold their simulated
    equivalents (tick k, t_mono_s = t, no jitter, the input applied as a model input)."""
    from mission.flightlog import BodyColumns, vehicle_layout

    b = episode
    names = result.obstacle_names[b]
    layout = vehicle_layout(result.state_names, names)
    T = result.t.size
    rows = np.full((T, len(layout.numeric)), np.nan)
    ncol = len(record_columns(result.state_names, names))
    rows[:, :ncol] = result.records[b, :, :ncol]
    ix = layout.index
    x = result.x[b]
    from control.models import make_model

    model = make_model(result.kind)  # type: ignore[arg-type]
    p = x[:, 0:2]
    rows[:, ix("p_x_m")], rows[:, ix("p_y_m")] = p[:, 0], p[:, 1]
    for j, sname in enumerate(result.state_names):
        rows[:, ix(f"state_{sname}")] = x[:, j]
    rows[:, ix("e1_x_m")], rows[:, ix("e1_y_m")] = result.e1_true[b, :, 0], result.e1_true[b, :, 1]
    if result.kind != "ackermann":
        ups = model.velocity(x)
        rows[:, ix("v_x_mps")], rows[:, ix("v_y_mps")] = ups[:, 0], ups[:, 1]
    dt = 1.0 / result.control_rate_hz
    rows[:, ix("tick")] = np.arange(T)
    rows[:, ix("t_mono_s")] = result.t
    rows[:, ix("sent_s")] = result.t
    rows[:, ix("jitter_s")] = 0.0
    rows[:, ix("period_s")] = dt
    rows[:, ix("skipped")] = 0.0
    rows[:, ix("armed")] = 1.0
    rows[:, ix("yaw_rad")] = model.heading(x) if result.kind != "quadrotor" else np.nan
    rows[:, ix("sp_ax_mps2")], rows[:, ix("sp_ay_mps2")] = result.u[b, :, 0], result.u[b, :, 1]
    if result.fence_clearance is not None:
        rows[:, ix("fence_clearance_m")] = result.fence_clearance[b]
    cmin = result.min_clearance[b]
    rows[:, ix("clearance_m")] = np.where(np.isfinite(cmin), cmin, np.nan)
    nearest = [""] * T
    if names:
        c = np.where(np.isnan(result.clearance[b, :, :len(names)]), np.inf, result.clearance[b, :, :len(names)])
        near = np.argmin(c, axis=1)
        nearest = [names[int(j)] for j in near]
    for j, name in enumerate(names):
        cols = BodyColumns.of(name)
        rows[:, ix(cols.x)], rows[:, ix(cols.y)] = result.obs_p[b, :, j, 0], result.obs_p[b, :, j, 1]
        rows[:, ix(cols.vx)], rows[:, ix(cols.vy)] = result.obs_v[b, :, j, 0], result.obs_v[b, :, j, 1]
        rows[:, ix(cols.r)] = result.obstacle_radius_m[b, j]
        rows[:, ix(cols.clearance)] = result.clearance[b, :, j]
        rows[:, ix(cols.age)] = 0.0
    texts = [[str(result.status[b, k]), "track", "model_input/track", "SIM", "", nearest[k]] for k in range(T)]
    return layout, rows, texts


def write_log(path: Path, result: SimResult, episode: int = 0) -> None:
    """One row per control tick in the vehicle log schema (mission.flightlog.vehicle_layout), the columns
    mission.plots and mission.metrics read."""
    layout, rows, texts = log_rows(result, episode)
    with open(path, "wb") as fh:
        fh.write((",".join(layout.columns) + "\n").encode())
        fh.write(b"".join(layout.encode(rows[k], texts[k]) for k in range(rows.shape[0])))


def write_run(out_dir: Path, result: SimResult, *, plots: bool = True, extra: dict[str, Any] | None = None,
              params: MetricsParams | None = None) -> dict[str, Any]:
    """Write log.csv, metrics.json (with the verdict) and (optionally) the plots of episode 0 into out_dir;
    returns the metrics."""
    out_dir.mkdir(parents=True, exist_ok=True)
    write_log(out_dir / "log.csv", result)
    metrics = result.verdict(0, params)
    doc = dict(metrics)
    if extra:
        doc["case"] = extra
    (out_dir / "metrics.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    if plots:
        from mission.plots import plot_log_dir

        plot_log_dir(out_dir)
    return metrics


# --------------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("case", type=Path, help="case / mission TOML file (vehicles with link = 'sim')")
    parser.add_argument("--out", type=Path, required=True, help="run directory to write")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="override run.duration_s")
    parser.add_argument("--seed", type=int, default=None, metavar="N", help="override run.seed")
    parser.add_argument("--vehicle", action="append", default=None, metavar="NAME",
                        help="simulate only this vehicle (repeatable; default: all)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.case)
    if args.duration is not None and not 0.0 < args.duration <= 3600.0:
        raise ValueError(f"--duration {args.duration}: allowed (0, 3600] s")
    vehicles = [cfg.vehicle(n) for n in args.vehicle] if args.vehicle else list(cfg.vehicles)
    out: Path = args.out
    summary: dict[str, Any] = {}
    for veh in vehicles:
        result = run_case(cfg, veh.name, duration_s=args.duration, seed=args.seed)
        target = out if len(vehicles) == 1 else out / veh.name
        case = {"file": str(args.case), "name": cfg.name, "vehicle": veh.name, "kind": veh.kind,
                "duration_s": float(result.t.size / cfg.run.control_rate_hz),
                "seed": cfg.run.seed if args.seed is None else args.seed}
        summary[veh.name] = write_run(target, result, plots=not args.no_plots, extra=case, params=veh.metrics_params())
    if len(vehicles) > 1:
        (out / "metrics.json").write_text(json.dumps({"vehicles": summary}, indent=2, allow_nan=False) + "\n")
    for name, m in summary.items():
        fmt = lambda v: "n/a" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))  # noqa: E731
        print(f"{name}: {m['verdict']}{': ' + '; '.join(m['verdict_reasons']) if m['verdict_reasons'] else ''} "
              f"rmse_ss_m={fmt(m['rmse_ss_m'])} max_error_quiet_m={fmt(m['max_error_quiet_m'])} "
              f"rmse_all_m={fmt(m['rmse_all_m'])} reach_time_s={fmt(m['reach_time_s'])} "
              f"min_clearance_m={fmt(m['min_clearance_m'])} collisions={m['collisions']} "
              f"min_fence_clearance_m={fmt(m['min_fence_clearance_m'])} rejoins={m['rejoins']} "
              f"qp_fallbacks={m['qp_fallbacks']} steps={m['steps']}")
    print(f"wrote {out}")
    return 0
