"""`coneguard simulate CASE.toml --out DIR`: the closed loop of the paper without MAVLink.

One control tick (``run.control_rate_hz``, zero-order hold until the next tick):

    measured state (truth + optional noise) --> control.smc (Eq. eqn:control_law_simplified) --> u_smc
    obstacle tracks (control.obstacles fed with mocap samples, or the truth) --> control.safety (Eq. eq:main_qp_tv)
    u* --> true native dynamics (control.models ``native_dynamics``, Eq. eqn: sys with w = u* + d)
           integrated with sim.physics RK4 at ``run.physics_rate_hz`` (>= 1 kHz), d(t) matched, ||d||_inf <= d_bar

The loop is the pure function :func:`simulate_batch` over a BATCH of independent episodes of one vehicle:
the physics, the disturbance and the SMC are vectorized over the leading episode axis; the QP (one
ProxSuite problem per episode, built once) and the obstacle trackers run per episode per tick.
:func:`run_case` runs one vehicle of a mission config (batch of one). Everything is returned as arrays in
a :class:`SimResult`; writing files (``log.csv``, ``metrics.json``, plots) is done by :func:`write_run`.

Ground truth for scoring: the clearance (centre distance minus combined radius) is evaluated at EVERY
physics step against the true obstacle positions (a collision between two control ticks is not missed);
``h_true`` is the C3BF value at each tick with the true obstacle state, beside the filter's own ``h``
computed on the estimated tracks.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from control.cbf import ObstacleSet, c3bf_value
from control.models import PlanarModel
from control.safety import InputBox, SafetyFilter
from control.smc import SlidingModeController
from mission.config import MissionConfig, MocapConfig, RunConfig, VehicleConfig, load_config
from mission.metrics import compute_metrics
from sim.physics import Disturbance, SinusoidDisturbance, rk4_step
from sim.scripted import ObstacleMotion, motion_states

Array = NDArray[np.float64]

#: Slack and correction thresholds below which a QP row / correction counts as inactive.
SLACK_TOL = 1e-6
CORRECTION_TOL = 1e-6
#: Where a track without any sample yet is placed (far beyond every sensing radius).
UNSEEN_M = 1e6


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
    """Arrays of a batch of B episodes over T control ticks and M obstacles (padded with NaN)."""

    kind: str
    state_names: tuple[str, ...]
    obstacle_names: tuple[tuple[str, ...], ...]   # per episode
    obstacle_radius_m: Array                       # (B, M), NaN where padded
    robot_radius_m: float
    lambda_: float
    control_rate_hz: float
    t: Array                  # (T,)
    x: Array                  # (B, T, n) true native state at the tick
    p_ref: Array              # (T, 2)
    v_ref: Array              # (T, 2)
    e1: Array                 # (B, T, 2) on the measured state (what the controller used)
    e2: Array
    S: Array
    e1_true: Array            # (B, T, 2) p_ref - true p (the tracking error that is scored)
    u_smc: Array              # (B, T, 2)
    u: Array                  # (B, T, 2) u* applied over [t, t + dt)
    status: NDArray[np.str_]  # (B, T)
    ok: NDArray[np.bool_]     # (B, T) QP solved and verified
    fallback: NDArray[np.bool_]
    iterations: NDArray[np.int64]
    slack_max: Array          # (B, T)
    correction: Array         # (B, T) ||u* - u_smc||
    active_rows: NDArray[np.int64]   # (B, T) rows binding at the solution (obstacle + soft)
    on: NDArray[np.bool_]     # (B, T, M) obstacle row switched on by the activation rule
    recovering: NDArray[np.bool_]  # (B, T, M) row enforced by the recovery barrier instead of the C3BF
    h: Array                  # (B, T, M) filter's C3BF value on the estimated tracks (NaN if absent)
    min_h: Array              # (B, T) filter's min h (+inf without obstacles)
    h_true: Array             # (B, T, M) C3BF value with the true obstacle state
    clearance: Array          # (B, T, M) min over the physics steps of [t, t + dt) of the true clearance
    obs_p: Array              # (B, T, M, 2) true obstacle positions at the tick
    obs_est_p: Array          # (B, T, M, 2) estimated obstacle positions used by the filter
    d_max: Array              # (B, T) max over the tick's physics steps of ||d||_inf (check of the bound)

    @property
    def batch(self) -> int:
        return self.x.shape[0]

    @property
    def barrier_active(self) -> NDArray[np.bool_]:
        """(B, T): an obstacle row is on, or some row changed the input (the filter was not transparent)."""
        return self.on.any(axis=-1) | (self.correction > CORRECTION_TOL)

    @property
    def min_clearance(self) -> Array:
        """(B, T) min over obstacles of the clearance (+inf without obstacles)."""
        if self.clearance.shape[-1] == 0:
            return np.full(self.clearance.shape[:2], np.inf)
        c = np.where(np.isnan(self.clearance), np.inf, self.clearance)
        return c.min(axis=-1)

    def metrics(self, episode: int = 0) -> dict[str, Any]:
        """metrics.json of one episode (see mission.metrics)."""
        b = episode
        return compute_metrics(
            t_s=self.t, e1=self.e1_true[b], S=self.S[b], lambda_=self.lambda_,
            barrier_active=self.barrier_active[b], clearance=self.clearance[b], h=self.h[b],
            fallback=self.fallback[b], slack_active=self.slack_max[b] > SLACK_TOL, iterations=self.iterations[b])


# --------------------------------------------------------------------------------------------------
# Obstacle truth, vectorized in time
# --------------------------------------------------------------------------------------------------

def _truth_grid(episodes: Sequence[Episode], t_s: Array, m: int) -> tuple[Array, Array, Array]:
    """True obstacle (p, v, a) on a time grid: (B, K, M, 2), NaN where an episode has fewer obstacles."""
    out = np.full((3, len(episodes), t_s.size, m, 2), np.nan)
    for b, ep in enumerate(episodes):
        for j, ob in enumerate(ep.obstacles):
            p, v, a = motion_states(ob.motion, t_s)
            out[0, b, :, j], out[1, b, :, j], out[2, b, :, j] = p, v, a
    return out[0], out[1], out[2]


class _TruthTrack:
    """Bypass of the estimator (``estimator = "truth"``): the exact scripted state."""

    def __init__(self, motion: ObstacleMotion, radius_m: float) -> None:
        self.motion = motion
        self.radius_m = radius_m

    def update(self, t_s: float, p: Array) -> None:
        pass

    def estimate(self, t_s: float) -> tuple[Array, Array, Array]:
        p, v, a = self.motion.state(t_s)
        return np.asarray(p, float), np.asarray(v, float), np.asarray(a, float)


class _EstimatedTrack:
    """control.obstacles.ObstacleTracker behind the same two calls."""

    def __init__(self, radius_m: float, estimator: str) -> None:
        from control.obstacles import ObstacleTracker  # engineer B's estimator

        kwargs: dict[str, Any] = {}
        if estimator != "auto":
            kwargs["model"] = estimator
        self._tracker = ObstacleTracker(radius_m, **kwargs)
        self.radius_m = radius_m
        self._has_data = False

    def update(self, t_s: float, p: Array) -> None:
        self._tracker.update(t_s, p)
        self._has_data = True

    def estimate(self, t_s: float) -> tuple[Array, Array, Array]:
        from control.obstacles import NoEstimate

        try:
            e = self._tracker.estimate(t_s)
        except NoEstimate:
            # not seen yet (mocap dropout at the start): keep the row index, put the track out of reach
            return np.full(2, UNSEEN_M), np.zeros(2), np.zeros(2)
        return np.asarray(e.p, float), np.asarray(e.v, float), np.asarray(e.a, float)


def _make_track(ob: ObstacleTruth) -> Any:
    if ob.estimator == "truth":
        return _TruthTrack(ob.motion, ob.radius_m)
    return _EstimatedTrack(ob.radius_m, ob.estimator)


# --------------------------------------------------------------------------------------------------
# The closed loop
# --------------------------------------------------------------------------------------------------

def simulate_batch(vehicle: VehicleConfig, run: RunConfig, episodes: Sequence[Episode], *,
                   duration_s: float | None = None, mocap: MocapConfig | None = None,
                   disturbance: Disturbance | None = None, seed: int | None = None,
                   model: PlanarModel | None = None, reference: Any = None, safety_filter: bool = True
                   ) -> SimResult:
    """Run B = len(episodes) independent closed loops of one vehicle (a pure function of its inputs).

    ``safety_filter=False`` applies u_smc clipped to the input box instead of u*, without building or calling
    the QP (to show that a scenario is a genuine collision course: without the filter the disks overlap).

    ``disturbance`` defaults to the seeded sinusoid-plus-noise d(t) of sim.physics with the vehicle's
    ``disturbance.d_bar``; ``mocap`` (rate, noise, dropout) feeds the estimators of non-truth obstacles.
    """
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
    n_sub = max(1, int(math.ceil(run.physics_rate_hz / run.control_rate_hz - 1e-9)))
    sub_dt = ctrl_dt / n_sub
    t = np.arange(T) * ctrl_dt

    # controller, filter (one QP per episode), tracks
    limits = vehicle.vehicle_limits()
    smc = SlidingModeController(model, vehicle.smc_params())
    box = InputBox.from_limits(limits, model.kind)
    sparams = vehicle.safety_params(run.control_rate_hz)
    filters = [SafetyFilter(model, box, sparams, vehicle.radius_m, limits) for _ in range(B if safety_filter else 0)]
    tracks = [[_make_track(ob) for ob in ep.obstacles] if safety_filter else [] for ep in episodes]
    radius = np.full((B, M), np.nan)
    for b, ep in enumerate(episodes):
        radius[b, :len(ep.obstacles)] = [ob.radius_m for ob in ep.obstacles]
    r_comb = radius + vehicle.radius_m

    # ground truth on the physics grid (clearance at every physics step) and the mocap grid
    t_phys = (np.arange(T * n_sub) + 1) * sub_dt                  # end of each physics step
    t_tick = t
    truth_phys_p = _truth_grid(episodes, t_phys, M)[0]            # (B, T*n_sub, M, 2)
    tick_p, tick_v, tick_a = _truth_grid(episodes, t_tick, M)     # (B, T, M, 2)
    n_mocap = int(math.floor(duration * mocap.rate_hz + 1e-9)) + 1
    t_mocap = np.arange(n_mocap) / mocap.rate_hz
    mocap_p = _truth_grid(episodes, t_mocap, M)[0]
    if mocap.position_noise_std_m > 0:
        mocap_p = mocap_p + rng.normal(scale=mocap.position_noise_std_m, size=mocap_p.shape)
    mocap_ok = rng.random(mocap_p.shape[:3]) >= mocap.dropout    # (B, K, M)
    mocap_next = 0

    pos_std = vehicle.disturbance.position_noise_std_m
    vel_std = vehicle.disturbance.velocity_noise_std_mps
    vel_idx = {"quadrotor": [2, 3], "ackermann": [3], "diffdrive": [3]}[model.kind]

    # outputs
    f = lambda *shape: np.full(shape, np.nan)  # noqa: E731
    out_x = f(B, T, n)
    ref_p, ref_v = f(T, 2), f(T, 2)
    e1, e2, S, e1_true, u_smc_log, u_log = (f(B, T, 2) for _ in range(6))
    status = np.full((B, T), "", dtype=object)
    ok = np.zeros((B, T), bool)
    fallback = np.zeros((B, T), bool)
    iters = np.zeros((B, T), np.int64)
    slack_max = np.zeros((B, T))
    correction = np.zeros((B, T))
    active_rows = np.zeros((B, T), np.int64)
    on = np.zeros((B, T, M), bool)
    recovering = np.zeros((B, T, M), bool)
    h_f = f(B, T, M)
    min_h = np.full((B, T), np.inf)
    h_true = f(B, T, M)
    clearance = f(B, T, M)
    obs_est = f(B, T, M, 2)
    d_max = np.zeros((B, T))

    x = np.stack([np.asarray(ep.x0, float).reshape(n) for ep in episodes])
    dyn = model.native_dynamics
    # the Ackermann's steering servo stops at its limit, as a real one does (the model's delta3_dot = u2 + d2
    # would let an unfiltered or soft-limited run steer to pi/2); the safety filter keeps inside it anyway
    steer_sat = limits.steer_max_rad if model.kind == "ackermann" and math.isfinite(limits.steer_max_rad) else None
    u_now = np.zeros((B, 2))
    for k in range(T):
        tk = float(t[k])
        out_x[:, k] = x
        # --- measurement
        xm = x.copy()
        if pos_std > 0:
            xm[:, 0:2] += rng.normal(scale=pos_std, size=(B, 2))
        if vel_std > 0:
            xm[:, vel_idx] += rng.normal(scale=vel_std, size=(B, len(vel_idx)))
        # --- reference and SMC (batched)
        ref = reference(tk)
        ref_p[k], ref_v[k] = ref.p, ref.v
        sm = smc(xm, ref)
        e1[:, k], e2[:, k], S[:, k], u_smc_log[:, k] = sm.e1, sm.e2, sm.S, sm.u
        e1_true[:, k] = np.asarray(ref.p) - model.position(x)
        # --- mocap samples up to now feed the estimators
        while mocap_next < n_mocap and t_mocap[mocap_next] <= tk + 1e-12:
            for b in range(B):
                for j, tr in enumerate(tracks[b]):
                    if mocap_ok[b, mocap_next, j]:
                        tr.update(float(t_mocap[mocap_next]), mocap_p[b, mocap_next, j])
            mocap_next += 1
        # --- safety filter per episode
        if not safety_filter:
            u_now[:] = np.clip(sm.u, box.lower, box.upper)
            status[:, k] = "unfiltered"
            correction[:, k] = np.linalg.norm(u_now - sm.u, axis=-1)
        for b in range(B if safety_filter else 0):
            nb = len(tracks[b])
            if nb:
                est = [tr.estimate(tk) for tr in tracks[b]]
                obs = ObstacleSet(np.array([e[0] for e in est]), np.array([e[1] for e in est]),
                                  np.array([e[2] for e in est]), radius[b, :nb])
                obs_est[b, k, :nb] = obs.p
            else:
                obs = ObstacleSet.empty()
            res = filters[b].filter(xm[b], sm.u[b], obs)
            u_now[b] = res.u
            status[b, k] = res.status
            ok[b, k] = res.ok
            fallback[b, k] = res.fallback
            iters[b, k] = res.iterations
            slack_max[b, k] = float(np.max(res.slack)) if np.size(res.slack) else 0.0
            correction[b, k] = res.correction
            active_rows[b, k] = int(np.count_nonzero(res.active_rows))
            if nb:
                on[b, k, :nb] = res.active_obstacles
                if np.size(res.recovering) == nb:
                    recovering[b, k, :nb] = res.recovering
                h_f[b, k, :nb] = res.h
            min_h[b, k] = res.min_h
        u_log[:, k] = u_now
        # --- true C3BF value at the tick (true obstacle state, true robot state)
        if M:
            p_rel = tick_p[:, k] - model.position(x)[:, None, :]
            v_rel = tick_v[:, k] - model.velocity(x)[:, None, :]
            h_true[:, k] = np.where(np.isnan(radius), np.nan, c3bf_value(np.nan_to_num(p_rel),
                                                                         np.nan_to_num(v_rel),
                                                                         np.nan_to_num(r_comb)))
        # --- physics: n_sub RK4 steps with u held, d evaluated at each step start
        cmin = np.full((B, M), np.inf)
        for s in range(n_sub):
            ts = tk + s * sub_dt
            d = np.asarray(disturbance(ts, x), float)
            d_max[:, k] = np.maximum(d_max[:, k], np.abs(d).max(axis=-1))
            x = rk4_step(dyn, x, u_now + d, sub_dt)
            if steer_sat is not None:
                np.clip(x[:, 4], -steer_sat, steer_sat, out=x[:, 4])
            if M:
                gap = np.linalg.norm(truth_phys_p[:, k * n_sub + s] - model.position(x)[:, None, :], axis=-1)
                cmin = np.minimum(cmin, gap - r_comb)
        if M:
            # the tick's clearance also covers its own start instant
            gap0 = np.linalg.norm(tick_p[:, k] - model.position(out_x[:, k])[:, None, :], axis=-1) - r_comb
            clearance[:, k] = np.where(np.isnan(radius), np.nan, np.minimum(cmin, gap0))

    names = tuple(tuple(ob.name for ob in ep.obstacles) for ep in episodes)
    return SimResult(
        kind=model.kind, state_names=tuple(model.state_names), obstacle_names=names, obstacle_radius_m=radius,
        robot_radius_m=vehicle.radius_m, lambda_=float(vehicle.controller.lambda_),
        control_rate_hz=run.control_rate_hz, t=t, x=out_x, p_ref=ref_p, v_ref=ref_v, e1=e1, e2=e2, S=S,
        e1_true=e1_true, u_smc=u_smc_log, u=u_log, status=status.astype(str), ok=ok, fallback=fallback,
        iterations=iters, slack_max=slack_max, correction=correction, active_rows=active_rows, on=on, recovering=recovering, h=h_f,
        min_h=min_h, h_true=h_true, clearance=clearance, obs_p=tick_p, obs_est_p=obs_est, d_max=d_max)


def episode_from_config(cfg: MissionConfig, vehicle: VehicleConfig, model: PlanarModel | None = None,
                        reference: Any = None) -> Episode:
    """The episode a case file describes for one vehicle: its initial state and the file's scripted obstacles."""
    model = model if model is not None else vehicle.make_model()
    obstacles = []
    for ob in cfg.obstacles:
        if ob.source != "scripted":
            raise ValueError(f"{cfg.source}: obstacle {ob.name!r} has source = {ob.source!r}: `coneguard simulate` "
                             "needs scripted obstacles")
        obstacles.append(ObstacleTruth(ob.name, ob.radius_m, ob.make_motion(), ob.estimator))
    return Episode(vehicle.initial_state(model, reference), tuple(obstacles))


def run_case(cfg: MissionConfig, vehicle: int | str = 0, *, duration_s: float | None = None,
             seed: int | None = None, safety_filter: bool = True) -> SimResult:
    """Simulate one vehicle of a case file (a batch of one episode)."""
    veh = cfg.vehicles[vehicle] if isinstance(vehicle, int) else cfg.vehicle(vehicle)
    model = veh.make_model()
    reference = veh.make_reference()
    ep = episode_from_config(cfg, veh, model, reference)
    return simulate_batch(veh, cfg.run, [ep], duration_s=duration_s, mocap=cfg.mocap, seed=seed, model=model,
                          reference=reference, safety_filter=safety_filter)


# --------------------------------------------------------------------------------------------------
# Files: log.csv, metrics.json, plots
# --------------------------------------------------------------------------------------------------

def log_columns(result: SimResult, episode: int = 0) -> list[str]:
    cols = ["t_s", *(f"state_{s}" for s in result.state_names), "p_x_m", "p_y_m", "p_ref_x_m", "p_ref_y_m",
            "v_ref_x_mps", "v_ref_y_mps", "e1_x_m", "e1_y_m", "e2_x_mps", "e2_y_mps", "S_x", "S_y",
            "u_smc_1", "u_smc_2", "u_1", "u_2", "status", "fallback", "min_h", "clearance_m", "active_rows",
            "qp_iterations", "correction", "slack_max", "barrier_active", "lambda", "robot_radius_m"]
    for name in result.obstacle_names[episode]:
        cols += [f"obs_{name}_x_m", f"obs_{name}_y_m", f"obs_{name}_r_m", f"h_{name}", f"clearance_{name}_m",
                 f"on_{name}"]
    return cols


def write_log(path: Path, result: SimResult, episode: int = 0) -> None:
    """One row per control tick (the column contract that mission.plots and mission.metrics read)."""
    b = episode
    names = result.obstacle_names[b]
    p = result.x[b, :, 0:2]
    cmin = result.min_clearance[b]
    barrier = result.barrier_active[b]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(log_columns(result, b))
        for k in range(result.t.size):
            row: list[Any] = [f"{result.t[k]:.6f}", *(f"{v:.9g}" for v in result.x[b, k]),
                              *(f"{v:.9g}" for v in p[k]), *(f"{v:.9g}" for v in result.p_ref[k]),
                              *(f"{v:.9g}" for v in result.v_ref[k]), *(f"{v:.9g}" for v in result.e1_true[b, k]),
                              *(f"{v:.9g}" for v in result.e2[b, k]), *(f"{v:.9g}" for v in result.S[b, k]),
                              *(f"{v:.9g}" for v in result.u_smc[b, k]), *(f"{v:.9g}" for v in result.u[b, k]),
                              result.status[b, k], int(result.fallback[b, k]), f"{result.min_h[b, k]:.9g}",
                              f"{cmin[k]:.9g}", int(result.active_rows[b, k]), int(result.iterations[b, k]),
                              f"{result.correction[b, k]:.9g}", f"{result.slack_max[b, k]:.9g}", int(barrier[k]),
                              f"{result.lambda_:.9g}", f"{result.robot_radius_m:.9g}"]
            for j in range(len(names)):
                row += [f"{result.obs_p[b, k, j, 0]:.9g}", f"{result.obs_p[b, k, j, 1]:.9g}",
                        f"{result.obstacle_radius_m[b, j]:.9g}", f"{result.h[b, k, j]:.9g}",
                        f"{result.clearance[b, k, j]:.9g}", int(result.on[b, k, j])]
            w.writerow(row)


def write_run(out_dir: Path, result: SimResult, *, plots: bool = True, extra: dict[str, Any] | None = None
              ) -> dict[str, Any]:
    """Write log.csv, metrics.json and (optionally) the plots of episode 0 into out_dir; returns the metrics."""
    out_dir.mkdir(parents=True, exist_ok=True)
    write_log(out_dir / "log.csv", result)
    metrics = result.metrics(0)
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
        summary[veh.name] = write_run(target, result, plots=not args.no_plots, extra=case)
    if len(vehicles) > 1:
        (out / "metrics.json").write_text(json.dumps({"vehicles": summary}, indent=2, allow_nan=False) + "\n")
    for name, m in summary.items():
        fmt = lambda v: "n/a" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))  # noqa: E731
        print(f"{name}: rmse_m={fmt(m['rmse_m'])} max_error_m={fmt(m['max_error_m'])} "
              f"reach_time_s={fmt(m['reach_time_s'])} min_clearance_m={fmt(m['min_clearance_m'])} "
              f"collisions={m['collisions']} qp_fallbacks={m['qp_fallbacks']} steps={m['steps']}")
    print(f"wrote {out}")
    return 0
