"""Per-tick cost of the control step: SMC + C3BF constraint build + QP, for 1, 5, 20 and 50 obstacles.

    python -m bench.control_step [--json] [--kind all|quadrotor|diffdrive|ackermann] [--ticks N]
                                 [--sizes 1,5,20,50] [--load K] [--step]

``--step``: instead, the whole control.step.ControlStep tick (prediction, reference and rejoin, SMC, filter, the
tick record) on its fused path (control.step_kernel) against its reference path (``fused = False``), both fed the
very same inputs (the fused step's closed loop in the scene below, with 2 more obstacles parked far away as the app
parks unseen bodies), timed in alternating blocks of 100 ticks by process CPU time; "x" = reference / fused. Columns
"far": the ticks where no row was on, "near": the others; "kernel%": ticks the fused kernel answered itself (u_smc optimal, or the closed form of the
last active set; the others went on to ProxSuite, or for the rovers with a row on, the backup check, in Python).

``--load K`` starts K CPU-bound processes (``python -c "while True: pass"``) beside the benchmark for its whole
run and stops them at the end (by PID): the loaded measurement. Ratios are taken within the same run, so they
survive load; absolute times do not.

Scene (the same kind for every N, and for every vehicle kind): the vehicle tracks a circle at 0.8 m/s
with the SMC (control.smc) through our SafetyFilter among N obstacles, each moving on its own circle
that crosses the reference. The reference circle is sized so that the obstacles are spaced 2.5 m of
path apart (radius max(2 m, N 2.5 m / 2 pi)): the vehicle meets an obstacle every ~3 s whatever N is,
so a larger N is never an easier scene by construction; it means more tracks around the path, the
same encounter rate. Obstacle i crosses the reference at path angle 2 pi (i + 1/2) / N at the very time
the reference passes there on the first lap (a genuine collision course; crossing angle 45-135 deg,
0.3-0.8 m/s), later laps meet it at other phases. The loop is seeded; only the timings vary between runs.
Column "on" is the mean number of obstacle rows the activation rule switched on (sensing radius 2 m):
it stays ~1-3 at every N, the cost growth with N is that of handling N tracks.

At every tick the very same QP (H, g, C, l, box from ``SafetyFilter.qp_data``) is also solved by

- cvxpy + OSQP: the QP as a parametrized cvxpy Problem (g, C, l are cvxpy Parameters, the problem is
  DPP so cvxpy canonicalizes it once), built once, OSQP warm-started, eps_abs = eps_rel = 1e-7 (looser
  than ours, 1e-9: that favours the baseline; "dOSQP" is its largest deviation from our u), no polish;
- DAQP: the dual active-set solver for small dense QPs, called on the numpy arrays directly (it has
  no warm start in its Python API; "dDAQP" is its largest deviation from our u).

A baseline's per-tick time is SMC + build (measured for that tick in our pass) + its own solve of that
tick's recorded QP, so the columns differ only by the solver. The two loops (ours, ours/QP) and the baselines'
replay advance side by side in blocks of 100 ticks (``run_pair``), so a load that drifts during the run hits
both sides of every ratio alike.

"ours" is the SafetyFilter with its defaults, which skip ProxSuite on ticks whose optimum is known
exactly without it: the nominal input already feasible with zero slack (then it IS the QP's optimum),
or the previous tick's active set still satisfying the KKT conditions (the optimum in closed form, a
2x2 solve); "PS%" says on how many ticks ProxSuite ran. "ours/QP" calls ProxSuite on every tick
(skip_qp_if_nominal_safe=False), the like-for-like comparison of solvers with the baselines, which
solve every tick. "xOSQP" = cvxpy+OSQP median / ours median (and /QP).

Printed as a table per vehicle kind; with --json the LAST line is one JSON object. One kind:
{"kind":..., "ticks":..., "sizes": {"N": {"ours": {"median_us", "p99_us"}, "ours_qp_every_tick": {...},
 "cvxpy_osqp": {...}, "daqp": {...}, "ratio_cvxpy_osqp": median ratio (and "_qp_every_tick"),
 "ratio_daqp" (and "_qp_every_tick"), "qp_call_fraction" (ProxSuite ran), "rows_on_mean", "smc_median_us",
 "build_median_us", "qp_median_us", "qp_iterations_median", "fallbacks", "max_du_vs_daqp",
 "max_du_vs_osqp"}}, "growth_last_over_first": ...}; --kind all: {"ticks":..., "kinds": {kind: <that>}}.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace

import numpy as np

from control.cbf import ObstacleSet
from control.limits import VehicleLimits
from control.models import make_model
from control.reference import CircleRef
from control.safety import InputBox, SafetyFilter, SafetyParams, SafetyResult
from control.smc import SlidingModeController, SMCParams

DEFAULT_SIZES = (1, 5, 20, 50)
KINDS = ("quadrotor", "diffdrive", "ackermann")
CONTROL_PERIOD_S = 0.02
ROBOT_RADIUS_M = 0.15
OBSTACLE_RADIUS_M = 0.15
REF_SPEED_MPS = 0.8
REF_MIN_RADIUS_M = 2.0
SPACING_M = 2.5  # path length between two obstacle crossings
INF_BOUND = 1e20  # cvxpy parameters and DAQP bounds must be finite


@dataclass
class Timings:
    smc: list[float] = field(default_factory=list)
    build: list[float] = field(default_factory=list)
    qp: list[float] = field(default_factory=list)
    ours: list[float] = field(default_factory=list)
    ours_cpu: list[float] = field(default_factory=list)
    cvx: list[float] = field(default_factory=list)
    cvx_cpu: list[float] = field(default_factory=list)
    daqp: list[float] = field(default_factory=list)
    iters: list[int] = field(default_factory=list)
    rows_on: list[int] = field(default_factory=list)
    fallbacks: int = 0
    max_du: float = 0.0
    max_du_osqp: float = 0.0
    qp_calls: int = 0


def _limits(kind: str) -> VehicleLimits:
    if kind == "quadrotor":
        return VehicleLimits(v_min_mps=0.0, v_max_mps=2.0, accel_max_mps2=4.0)
    if kind == "ackermann":
        return VehicleLimits(v_min_mps=0.25, v_max_mps=3.0, accel_max_mps2=3.0, steer_max_rad=0.4,
                             steer_rate_max_radps=3.0)
    return VehicleLimits(v_min_mps=0.05, v_max_mps=1.5, accel_max_mps2=2.0, yaw_rate_max_radps=3.0)


def scene(n: int, seed: int) -> tuple[CircleRef, np.ndarray, np.ndarray]:
    """The reference circle and (n, 4) obstacle paths (centre x, centre y, radius, omega) with phases (n,).

    See the module docstring: obstacle i crosses the reference at path angle th_i = 2 pi (i + 1/2) / n
    at the time t_i the reference passes there, with velocity at angle psi (45-135 deg, either side) to
    the path tangent, on a circle of radius 0.6-1.2 m at 0.3-0.8 m/s turning either way.
    """
    rng = np.random.default_rng(seed)
    r_ref = max(REF_MIN_RADIUS_M, n * SPACING_M / (2.0 * math.pi))
    w_ref = REF_SPEED_MPS / r_ref
    ref = CircleRef((0.0, 0.0), r_ref, w_ref)
    th = 2.0 * math.pi * (np.arange(n) + 0.5) / n
    t_cross = th / w_ref
    tangent = np.stack([-np.sin(th), np.cos(th)], 1)
    psi = rng.uniform(math.pi / 4, 3 * math.pi / 4, n) * rng.choice([-1.0, 1.0], n)
    c, s = np.cos(psi), np.sin(psi)
    d = np.stack([c * tangent[:, 0] - s * tangent[:, 1], s * tangent[:, 0] + c * tangent[:, 1]], 1)
    rad = rng.uniform(0.6, 1.2, n)
    w = rng.choice([-1.0, 1.0], n) * rng.uniform(0.3, 0.8, n) / rad
    # the position relative to the path centre at the crossing: velocity = w R (-sin, cos)(angle)
    e = np.sign(w)[:, None] * np.stack([d[:, 1], -d[:, 0]], 1)
    paths = np.empty((n, 4))
    paths[:, 0:2] = r_ref * np.stack([np.cos(th), np.sin(th)], 1) - rad[:, None] * e
    paths[:, 2] = rad
    paths[:, 3] = w
    phase = np.arctan2(e[:, 1], e[:, 0]) - w * t_cross
    return ref, paths, phase


def _obstacle_pva(paths: np.ndarray, phase: np.ndarray, t_s: float) -> np.ndarray:
    th = paths[:, 3] * t_s + phase
    c, s = np.cos(th), np.sin(th)
    R, w = paths[:, 2], paths[:, 3]
    pva = np.empty((paths.shape[0], 3, 2))
    pva[:, 0, 0], pva[:, 0, 1] = paths[:, 0] + R * c, paths[:, 1] + R * s
    pva[:, 1, 0], pva[:, 1, 1] = -R * w * s, R * w * c
    pva[:, 2, 0], pva[:, 2, 1] = -R * w * w * c, -R * w * w * s
    return pva


class _CvxpyBaseline:
    """The same QP as a parametrized (DPP) cvxpy problem solved by OSQP (built once, parameters updated).

    g, C, l and the box on u are Parameters (the filter may tighten the box per tick); the slacks'
    bounds [0, inf) are constant."""

    def __init__(self, H: np.ndarray, C: np.ndarray, lbox: np.ndarray, ubox: np.ndarray) -> None:
        import cvxpy as cp

        n, m = H.shape[0], C.shape[0]
        self.z = cp.Variable(n)
        self.g = cp.Parameter(n)
        self.C = cp.Parameter((m, n))
        self.l = cp.Parameter(m)
        self.lu = cp.Parameter(2)
        self.uu = cp.Parameter(2)
        cons = [self.C @ self.z >= self.l, self.z[:2] >= self.lu, self.z[:2] <= self.uu]
        if n > 2:
            cons.append(self.z[2:] >= lbox[2:])
            fin = np.flatnonzero(np.isfinite(ubox[2:]))
            if fin.size:
                cons.append(self.z[2 + fin] <= ubox[2 + fin])
        self.prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(self.z, H) + self.g @ self.z), cons)
        if not self.prob.is_dpp():  # pragma: no cover - guards the fairness claim of the docstring
            raise RuntimeError("the cvxpy baseline must be DPP (canonicalized once)")

    def solve(self, g: np.ndarray, C: np.ndarray, l: np.ndarray, lbox: np.ndarray, ubox: np.ndarray
              ) -> np.ndarray | None:
        self.g.value = g
        self.C.value = C
        self.l.value = np.maximum(l, -INF_BOUND)
        self.lu.value = lbox[:2]
        self.uu.value = ubox[:2]
        try:
            self.prob.solve(solver="OSQP", warm_start=True, eps_abs=1e-7, eps_rel=1e-7, polish=False, verbose=False)
        except Exception:  # noqa: BLE001 - a baseline failure is counted, not fatal
            return None
        return None if self.z.value is None else np.asarray(self.z.value)


def _daqp_solve(H, g, C, l, lbox, ubox) -> tuple[np.ndarray, int]:
    import daqp

    bu = np.concatenate([np.minimum(ubox, INF_BOUND), np.full(C.shape[0], INF_BOUND)])
    bl = np.concatenate([np.maximum(lbox, -INF_BOUND), np.maximum(l, -INF_BOUND)])
    x, _f, flag, _info = daqp.solve(H, g, C, bu, bl)
    return np.asarray(x), int(flag)


def _loop(kind: str, n_obs: int, ticks: int, seed: int, record: bool, always_solve: bool,
          backup_horizon_s: float | None, tm: Timings, recorded: list, state: dict):
    """The closed loop with our filter, timed; a generator that pauses every BLOCK_TICKS ticks. ``record``: keep
    each tick's QP (qp_data) for the baselines; state["filter"] is the filter."""
    model = make_model(kind)
    lim = _limits(kind)
    params = SafetyParams(gamma=1.0, rho=1e3, d_bar=0.1, max_obstacles=n_obs, activation="approaching",
                          sensing_radius_m=2.0, control_period_s=CONTROL_PERIOD_S,
                          skip_qp_if_nominal_safe=not always_solve)
    if backup_horizon_s is not None:  # rovers: the backup-maneuver check's horizon (0 switches it off)
        params = replace(params, backup_horizon_s=backup_horizon_s)
    filt = SafetyFilter(model, InputBox.from_limits(lim, kind), params, ROBOT_RADIUS_M, lim)
    smc = SlidingModeController(model, SMCParams(K=1.0))
    ref, paths, phase = scene(n_obs, seed)
    r0 = ref(0.0)
    x = model.state_from_pose(r0.p, math.atan2(r0.v[1], r0.v[0]), float(np.hypot(*r0.v)))
    radius = np.full(n_obs, OBSTACLE_RADIUS_M)
    rng = np.random.default_rng(seed + 2)
    state["filter"] = filt
    pc = time.perf_counter
    tc = time.thread_time
    for k in range(ticks):
        t_s = k * CONTROL_PERIOD_S
        rs = ref(t_s)
        pva = _obstacle_pva(paths, phase, t_s)
        c0 = tc()
        t0 = pc()
        u_nom = smc(x, rs).u
        t1 = pc()
        obs = ObstacleSet.from_packed(pva, radius)
        tick = filt.build(x, u_nom, obs)
        t2 = pc()
        res = tick if isinstance(tick, SafetyResult) else filt.solve(tick)
        t3 = pc()
        c3 = tc()
        tm.ours_cpu.append(c3 - c0)
        tm.smc.append(t1 - t0)
        tm.build.append(t2 - t1)
        tm.qp.append(t3 - t2)
        tm.ours.append(t3 - t0)
        tm.iters.append(res.iterations)
        tm.rows_on.append(int(np.count_nonzero(res.active_obstacles)))
        tm.fallbacks += int(res.fallback)
        tm.qp_calls += int(res.iterations > 0 or res.outer_iterations > 0)  # ProxSuite ran
        if record and not isinstance(tick, SafetyResult):
            _H, g, C, l, _u, lb, ub = filt.qp_data()
            recorded.append((k, g.copy(), C.copy(), l.copy(), lb.copy(), ub.copy(), res.u.copy() if res.ok else None))
        # advance the true model one control period (ZOH), disturbance within the bound
        w = res.u + rng.uniform(-params.d_bar, params.d_bar, 2)
        x = _rk4(model, x, w, CONTROL_PERIOD_S)
        if kind != "quadrotor" and x[3] < 0.02:  # a rover that the fallback stopped: restart it on the ref
            x = model.state_from_pose(rs.p, math.atan2(rs.v[1], rs.v[0]), float(np.hypot(*rs.v)))
            filt.reset()
        if (k + 1) % BLOCK_TICKS == 0 or k == ticks - 1:
            yield


def _replay(filt: SafetyFilter, recorded: list, tm: Timings, cvx: "_CvxpyBaseline | None") -> "_CvxpyBaseline":
    """The recorded QPs through cvxpy+OSQP and DAQP (timed; SMC + build of that tick added from our pass)."""
    pc, tc = time.perf_counter, time.thread_time
    if cvx is None:
        H, _g, C0, _l, _u, lbox, ubox = filt.qp_data()
        cvx = _CvxpyBaseline(H, C0, lbox, ubox)
    H = filt.qp_data()[0]
    for k, g, C, l, lb, ub, u_ours in recorded:
        c4 = tc()
        t4 = pc()
        z = cvx.solve(g, C, l, lb, ub)
        tm.cvx.append(tm.smc[k] + tm.build[k] + (pc() - t4))
        tm.cvx_cpu.append(tm.smc[k] + tm.build[k] + (tc() - c4))
        if u_ours is not None and z is not None and cvx.prob.status == "optimal":
            tm.max_du_osqp = max(tm.max_du_osqp, float(np.abs(u_ours - z[:2]).max()))
    for k, g, C, l, lb, ub, u_ours in recorded:
        t5 = pc()
        z, flag = _daqp_solve(H, g, C, l, lb, ub)
        tm.daqp.append(tm.smc[k] + tm.build[k] + (pc() - t5))
        if u_ours is not None and flag == 1:
            tm.max_du = max(tm.max_du, float(np.abs(u_ours - z[:2]).max()))
    return cvx


def run_size(kind: str, n_obs: int, ticks: int, seed: int = 0, baselines: bool = True,
             always_solve: bool = False, backup_horizon_s: float | None = None) -> Timings:
    """One closed loop with our filter (timed), then its QPs replayed through the baselines (timed)."""
    tm, recorded, state = Timings(), [], {}
    for _ in _loop(kind, n_obs, ticks, seed, baselines, always_solve, backup_horizon_s, tm, recorded, state):
        pass
    if baselines:
        _replay(state["filter"], recorded, tm, None)
    return tm


def run_pair(kind: str, n_obs: int, ticks: int, seed: int = 0, backup_horizon_s: float | None = None
             ) -> tuple[Timings, Timings]:
    """(ours with its defaults, ours calling ProxSuite every tick + the baselines), advanced side by side in
    blocks of BLOCK_TICKS: each block of both loops, then that block's QPs through the baselines. A load that
    drifts during the run (other processes) then hits both sides of every ratio alike; within a block the
    solvers do not share the caches (interleaved per tick, cvxpy's working set evicted ours: ~2x slower), and
    every solver sees exactly the same QP sequence."""
    tm, tq, recorded, state = Timings(), Timings(), [], {}
    ours = _loop(kind, n_obs, ticks, seed, False, False, backup_horizon_s, tm, [], {})
    every = _loop(kind, n_obs, ticks, seed, True, True, backup_horizon_s, tq, recorded, state)
    cvx = None
    for _ in zip(ours, every):
        cvx = _replay(state["filter"], recorded, tq, cvx)
        recorded.clear()
    return tm, tq


def _rk4(model, x, w, dt):
    k1 = model.native_dynamics(x, w)
    k2 = model.native_dynamics(x + 0.5 * dt * k1, w)
    k3 = model.native_dynamics(x + 0.5 * dt * k2, w)
    k4 = model.native_dynamics(x + dt * k3, w)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def _stats(samples: list[float], skip: int) -> dict[str, float]:
    a = np.asarray(samples[skip:]) * 1e6
    if a.size == 0:
        return {"median_us": float("nan"), "p99_us": float("nan")}
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99))}


BLOCK_TICKS = 100  # ticks per block of run_pair
SKIP_TICKS = 50  # warm-up ticks (first cold init, cvxpy canonicalization)
HEADER = (f"{'N':>4} {'ours':>14} {'cpu':>5} {'ours/QP':>14} {'cvxpy+OSQP':>15} {'DAQP':>13} {'xOSQP':>6} {'xcpu':>5} {'xOSQP/QP':>8}"
          f" {'DAQP/QP':>7} {'PS%':>4} {'on':>4} {'smc':>4} {'build':>5} {'qp':>5} {'it':>2} {'fb':>3}"
          f" {'dOSQP':>7} {'dDAQP':>7}")


def bench_kind(kind: str, sizes: list[int], ticks: int, seed: int, backup_horizon_s: float | None = None
               ) -> tuple[dict[str, object], list[str]]:
    """One vehicle kind: the per-size JSON entries and the table lines."""
    skip = SKIP_TICKS
    out: dict[str, object] = {"kind": kind, "ticks": ticks, "sizes": {}}
    lines = [f"{kind}: median / p99 us per tick"]
    for n in sizes:
        tm, tq = run_pair(kind, n, ticks, seed, backup_horizon_s)
        ours, ours_qp = _stats(tm.ours, skip), _stats(tq.ours, skip)
        cvx, dq = _stats(tq.cvx, skip), _stats(tq.daqp, skip)
        entry = {
            "ours": ours, "ours_qp_every_tick": ours_qp, "cvxpy_osqp": cvx, "daqp": dq,
            "ratio_cvxpy_osqp": cvx["median_us"] / ours["median_us"],
            "ratio_cvxpy_osqp_qp_every_tick": cvx["median_us"] / ours_qp["median_us"],
            "ratio_daqp": dq["median_us"] / ours["median_us"],
            "ratio_daqp_qp_every_tick": dq["median_us"] / ours_qp["median_us"],
            "qp_call_fraction": tm.qp_calls / ticks,
            "rows_on_mean": float(np.mean(tm.rows_on)),
            "ours_cpu_median_us": _stats(tm.ours_cpu, skip)["median_us"],
            "cvxpy_osqp_cpu_median_us": _stats(tq.cvx_cpu, skip)["median_us"],
            "ratio_cvxpy_osqp_cpu": _stats(tq.cvx_cpu, skip)["median_us"] / _stats(tm.ours_cpu, skip)["median_us"],
            "smc_median_us": _stats(tm.smc, skip)["median_us"],
            "build_median_us": _stats(tm.build, skip)["median_us"],
            "qp_median_us": _stats(tm.qp, skip)["median_us"],
            "qp_every_tick_median_us": _stats(tq.qp, skip)["median_us"],
            "qp_iterations_median": float(np.median(tq.iters[skip:])),
            "qp_iterations_max": int(max(tq.iters[skip:])),
            "fallbacks": tm.fallbacks, "fallbacks_qp_every_tick": tq.fallbacks,
            "max_du_vs_daqp": tq.max_du, "max_du_vs_osqp": tq.max_du_osqp,
        }
        out["sizes"][str(n)] = entry  # type: ignore[index]
        lines.append(f"{n:>4} {ours['median_us']:5.1f} /{ours['p99_us']:7.1f} {entry['ours_cpu_median_us']:5.1f}"
                     f" {ours_qp['median_us']:5.1f} /{ours_qp['p99_us']:7.1f}"
                     f" {cvx['median_us']:6.0f} /{cvx['p99_us']:7.0f} {dq['median_us']:5.1f} /{dq['p99_us']:6.1f}"
                     f" {entry['ratio_cvxpy_osqp']:5.1f}x {entry['ratio_cvxpy_osqp_cpu']:4.1f}x"
                     f" {entry['ratio_cvxpy_osqp_qp_every_tick']:7.1f}x"
                     f" {entry['ratio_daqp_qp_every_tick']:6.2f}x {100 * entry['qp_call_fraction']:3.0f}%"
                     f" {entry['rows_on_mean']:4.1f} {entry['smc_median_us']:4.1f} {entry['build_median_us']:5.1f}"
                     f" {entry['qp_median_us']:5.1f} {entry['qp_iterations_median']:2.0f} {tm.fallbacks:3d}"
                     f" {tq.max_du_osqp:7.1e} {tq.max_du:7.1e}")
    if len(sizes) > 1:
        first, last = out["sizes"][str(sizes[0])], out["sizes"][str(sizes[-1])]  # type: ignore[index]
        out["growth_last_over_first"] = last["ours"]["median_us"] / first["ours"]["median_us"]
        out["growth_last_over_first_qp_every_tick"] = (last["ours_qp_every_tick"]["median_us"]
                                                      / first["ours_qp_every_tick"]["median_us"])
        lines.append(f"     cost growth {sizes[-1]} vs {sizes[0]} obstacles: {out['growth_last_over_first']:.2f}x "
                     f"(ours/QP {out['growth_last_over_first_qp_every_tick']:.2f}x) "
                     f"for {sizes[-1] / sizes[0]:.0f}x the obstacles")
    return out, lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.control_step", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    ap.add_argument("--kind", default="all", choices=("all",) + KINDS)
    ap.add_argument("--ticks", type=int, default=1500, help="control ticks per obstacle count (50 Hz)")
    ap.add_argument("--sizes", default=",".join(map(str, DEFAULT_SIZES)), help="comma-separated obstacle counts")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backup-horizon", type=float, default=None, metavar="S",
                    help="rovers: horizon of the backup-maneuver check in s (default: the filter's, 3; 0 switches it "
                         "off to time the QP path alone)")
    ap.add_argument("--step", action="store_true",
                    help="time the whole ControlStep tick, fused path against reference path (module doc)")
    ap.add_argument("--load", type=int, default=0, metavar="K",
                    help="start K CPU-bound processes beside the benchmark for its run (the loaded measurement)")
    args = ap.parse_args(argv)
    try:
        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    except ValueError:
        ap.error(f"--sizes must be comma-separated integers, got {args.sizes!r}")
    if args.backup_horizon is not None and not (math.isfinite(args.backup_horizon) and args.backup_horizon >= 0):
        ap.error(f"--backup-horizon must be a finite number of seconds >= 0, got {args.backup_horizon}")
    if not sizes or min(sizes) < 1 or args.ticks < 100:
        ap.error("--sizes must be positive integers and --ticks >= 100")
    if not 0 <= args.load <= 16:
        ap.error(f"--load must be 0..16 processes, got {args.load}")
    kinds = KINDS if args.kind == "all" else (args.kind,)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    try:
        return _run_step(args, sizes, kinds) if args.step else _run(args, sizes, kinds)
    finally:
        for h in hogs:
            h.kill()
            h.wait()


def _run(args: argparse.Namespace, sizes: list[int], kinds: tuple[str, ...]) -> int:
    print(f"control step: SMC + C3BF rows + QP, {args.ticks} ticks per size, median / p99 microseconds per tick"
          f"{f', {args.load} CPU-bound processes beside it' if args.load else ''}\n"
          "ours: SafetyFilter defaults (ProxSuite skipped when the optimum is exact without it: nominal feasible, or"
          " the last active set passes KKT; PS%: ticks ProxSuite ran); ours/QP: ProxSuite every tick\n"
          "cpu: median thread CPU time of ours per tick (us); xOSQP: cvxpy+OSQP median / ours median; xcpu: the same"
          " ratio of thread CPU times (the baseline's SMC + build counted at their wall time; thread_time itself is a"
          " syscall of several us here, so it is read only outside the timed intervals); DAQP/QP: DAQP median / ours/QP median; on: mean rows on;"
          " dOSQP, dDAQP: max |u - u_ours|", flush=True)
    results = {}
    for kind in kinds:
        out, lines = bench_kind(kind, sizes, args.ticks, args.seed, args.backup_horizon)
        results[kind] = out
        print("\n".join([lines[0], HEADER] + lines[1:]), flush=True)
    if args.json:
        print(json.dumps(results[kinds[0]] if len(kinds) == 1 else {"ticks": args.ticks, "load": args.load,
                                                                    "kinds": results}))
    return 0


def step_ab(kind: str, n_obs: int, ticks: int, seed: int = 0) -> dict[str, float]:
    """ControlStep fused vs reference on the same inputs (module doc, ``--step``): median process CPU per tick
    (us) of each over its blocks, on far and near ticks, and the fraction of ticks the fused kernel answered."""
    from control.step import ControlStep

    model = make_model(kind)
    lim = _limits(kind)
    params = SafetyParams(d_bar=0.1, max_obstacles=n_obs + 2, sensing_radius_m=2.0, control_period_s=CONTROL_PERIOD_S)
    ref, paths, phase = scene(n_obs, seed)
    names = [f"o{i}" for i in range(n_obs + 2)]
    steps = {}
    for fused in (True, False):
        steps[fused] = ControlStep(model, ref, SMCParams(K=1.0), params, lim, ROBOT_RADIUS_M, names)
        steps[fused].fused = fused
    r0 = ref(0.0)
    x = model.state_from_pose(r0.p, math.atan2(r0.v[1], r0.v[0]), float(np.hypot(*r0.v)))
    radius = np.full(n_obs + 2, OBSTACLE_RADIUS_M)
    rng = np.random.default_rng(seed + 2)
    inputs = []
    for k in range(ticks):  # the fused step's closed loop, recorded
        t_s = k * CONTROL_PERIOD_S
        pva = np.zeros((n_obs + 2, 3, 2))
        pva[:n_obs] = _obstacle_pva(paths, phase, t_s)
        pva[n_obs:, 0] = x[:2] + 1e5 + 10.0 * np.arange(n_obs, n_obs + 2)[:, None]
        obs = ObstacleSet.from_packed(pva, radius)
        inputs.append((x.copy(), t_s, obs))
        out = steps[True](x, t_s, obs, dt_s=CONTROL_PERIOD_S, tel_age_s=0.004)
        steps[True].applied(out.u)
        x = _rk4(model, x, out.u + rng.uniform(-params.d_bar, params.d_bar, 2), CONTROL_PERIOD_S)
        if kind != "quadrotor" and x[3] < 0.02:
            rs = ref(t_s)
            x = model.state_from_pose(rs.p, math.atan2(rs.v[1], rs.v[0]), float(np.hypot(*rs.v)))
    cpu: dict[tuple[bool, bool], list[float]] = {}
    kernel_done = 0
    for fused in (True, False):  # fresh steps for the timed replay
        steps[fused] = ControlStep(model, ref, SMCParams(K=1.0), params, lim, ROBOT_RADIUS_M, names)
        steps[fused].fused = fused
    pt = time.process_time
    for b0 in range(0, ticks, BLOCK_TICKS):
        for fused in ((True, False) if (b0 // BLOCK_TICKS) % 2 == 0 else (False, True)):
            st = steps[fused]
            for k in range(b0, min(b0 + BLOCK_TICKS, ticks)):
                x, t_s, obs = inputs[k]
                c0 = pt()
                out = st(x, t_s, obs, dt_s=CONTROL_PERIOD_S, tel_age_s=0.004)
                st.applied(out.u)
                c1 = pt()
                near = bool(out.safety.active_obstacles.any())
                cpu.setdefault((fused, near), []).append(c1 - c0)
                if fused and st.kernel_answered:
                    kernel_done += 1
    med = {key: float(np.median(v)) * 1e6 if v else math.nan for key, v in cpu.items()}
    res = {"fused_far_us": med.get((True, False), math.nan), "reference_far_us": med.get((False, False), math.nan),
           "fused_near_us": med.get((True, True), math.nan), "reference_near_us": med.get((False, True), math.nan),
           "near_fraction": len(cpu.get((True, True), [])) / ticks, "kernel_answered_fraction": kernel_done / ticks}
    res["ratio_far"] = res["reference_far_us"] / res["fused_far_us"]
    res["ratio_near"] = res["reference_near_us"] / res["fused_near_us"]
    return res


def _run_step(args: argparse.Namespace, sizes: list[int], kinds: tuple[str, ...]) -> int:
    print(f"control step, whole tick: fused (control.step_kernel) vs reference path, same inputs, {args.ticks} ticks,"
          f" median process CPU per tick (us){f', {args.load} CPU-bound processes beside it' if args.load else ''}",
          flush=True)
    print(f"{'kind':10s} {'N':>3s} {'fused far':>10s} {'ref far':>8s} {'x':>5s} {'fused near':>11s} {'ref near':>9s}"
          f" {'x':>5s} {'near%':>6s} {'kernel%':>8s}")
    results: dict[str, dict[str, dict[str, float]]] = {}
    for kind in kinds:
        for n in sizes:
            r = step_ab(kind, n, args.ticks, args.seed)
            results.setdefault(kind, {})[str(n)] = r
            print(f"{kind:10s} {n:3d} {r['fused_far_us']:10.1f} {r['reference_far_us']:8.1f} {r['ratio_far']:5.2f}"
                  f" {r['fused_near_us']:11.1f} {r['reference_near_us']:9.1f} {r['ratio_near']:5.2f}"
                  f" {100 * r['near_fraction']:6.1f} {100 * r['kernel_answered_fraction']:8.1f}", flush=True)
    if args.json:
        print(json.dumps({"ticks": args.ticks, "load": args.load, "step": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
