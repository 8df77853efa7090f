"""Per-tick cost of the control step: SMC + C3BF constraint build + QP, for 1, 5, 20 and 50 obstacles.

    python -m bench.control_step [--json] [--kind quadrotor|diffdrive|ackermann] [--ticks N] [--sizes 1,5,20,50]

Closed loop: the vehicle tracks a circle with the SMC (control.smc) through our SafetyFilter
(ProxSuite dense, built once, warm-started) among N obstacles on circular paths crossing the reference.
At every tick the very same QP (H, g, C, l, box from ``SafetyFilter.qp_data``) is also solved by

- cvxpy + OSQP: a parametrized cvxpy Problem built once (what most CBF code does), warm-started,
  OSQP eps_abs = eps_rel = 1e-7 (no polishing: OSQP prints on stdout when it has nothing to polish);
- DAQP: the dual active-set solver for small dense QPs, called on the numpy arrays directly.

A baseline's per-tick time is SMC + build (measured for that tick in our pass) + its own solve of that
tick's recorded QP, so the columns differ only by the solver. Only the wall-clock timings vary between runs; the loop is seeded.
Printed as a table; with --json the LAST line is one JSON object:
{"kind":..., "sizes": {"N": {"ours": {"median_us", "p99_us"}, "ours_qp_every_tick": {...},
 "cvxpy_osqp": {...}, "daqp": {...}, "ratio_cvxpy_osqp": median ratio (and "_qp_every_tick"),
 "ratio_daqp" (and "_qp_every_tick"), "qp_call_fraction", "smc_median_us", "build_median_us",
 "qp_median_us", "qp_iterations_median", "fallbacks", "max_du_vs_daqp"}}, "growth_last_over_first": ...}

"ours" is the SafetyFilter with its defaults, which skip ProxSuite on ticks where the nominal input is
already feasible with zero slack (then it IS the QP's optimum; ``qp_call_fraction`` says how often the
solver ran); "ours_qp_every_tick" calls ProxSuite on every tick, the fair like-for-like comparison with
the baselines, which solve every tick.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from control.cbf import ObstacleSet
from control.limits import VehicleLimits
from control.models import make_model
from control.reference import CircleRef
from control.safety import InputBox, SafetyFilter, SafetyParams, SafetyResult

try:  # engineer B's controller; the bench times the QP path alone if it is missing
    from control.smc import SlidingModeController, SMCParams
except ImportError:  # pragma: no cover - only before control.smc exists
    SlidingModeController = None  # type: ignore[assignment,misc]

DEFAULT_SIZES = (1, 5, 20, 50)
CONTROL_PERIOD_S = 0.02
ROBOT_RADIUS_M = 0.15
OBSTACLE_RADIUS_M = 0.15
INF_BOUND = 1e20  # cvxpy parameters and DAQP bounds must be finite


@dataclass
class Timings:
    smc: list[float]
    build: list[float]
    qp: list[float]
    ours: list[float]
    cvx: list[float]
    daqp: list[float]
    iters: list[int]
    fallbacks: int
    max_du: float
    qp_calls: int = 0


def _limits(kind: str) -> VehicleLimits:
    if kind == "quadrotor":
        return VehicleLimits(v_min_mps=0.0, v_max_mps=2.0, accel_max_mps2=4.0)
    if kind == "ackermann":
        return VehicleLimits(v_min_mps=0.25, v_max_mps=3.0, accel_max_mps2=3.0, steer_max_rad=0.4,
                             steer_rate_max_radps=3.0)
    return VehicleLimits(v_min_mps=0.05, v_max_mps=1.5, accel_max_mps2=2.0, yaw_rate_max_radps=3.0)


def _obstacle_paths(n: int, seed: int) -> np.ndarray:
    """(n, 4): centre x, centre y, path radius, omega of circular obstacle paths.

    The centres are spread over a square of half-width max(3, 1.5 sqrt(n)) m around the 2 m reference
    circle, so the obstacle density (and so the number of rows the activation rule switches on, a few)
    stays about the same while n grows: the cost growth measured is that of handling n tracks.
    """
    rng = np.random.default_rng(seed)
    half = max(3.0, 1.5 * math.sqrt(n))
    paths = np.empty((n, 4))
    paths[:, 0:2] = rng.uniform(-half, half, (n, 2))
    paths[:, 2] = rng.uniform(0.3, 1.2, n)
    paths[:, 3] = rng.choice([-1.0, 1.0], n) * rng.uniform(0.2, 0.6, n)
    return paths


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
    """The same QP as a parametrized cvxpy problem solved by OSQP (built once, parameters updated)."""

    def __init__(self, H: np.ndarray, C: np.ndarray, lbox: np.ndarray, ubox: np.ndarray) -> None:
        import cvxpy as cp

        n, m = H.shape[0], C.shape[0]
        self.z = cp.Variable(n)
        self.g = cp.Parameter(n)
        self.C = cp.Parameter((m, n))
        self.l = cp.Parameter(m)
        cons = [self.C @ self.z >= self.l, self.z >= lbox]
        fin = np.isfinite(ubox)
        if fin.any():
            cons.append(self.z[np.flatnonzero(fin)] <= ubox[fin])
        self.prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(self.z, H) + self.g @ self.z), cons)

    def solve(self, g: np.ndarray, C: np.ndarray, l: np.ndarray) -> np.ndarray | None:
        self.g.value = g
        self.C.value = C
        self.l.value = np.maximum(l, -INF_BOUND)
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


def run_size(kind: str, n_obs: int, ticks: int, seed: int = 0, baselines: bool = True,
             always_solve: bool = False) -> Timings:
    """Closed loop with our filter (timed), then the recorded QPs replayed through the baselines (timed).

    Replaying instead of interleaving keeps cvxpy's large working set from evicting ours from the caches
    between our timed calls (interleaved, our solve measured ~2x slower), and every solver sees exactly
    the same QP sequence.
    """
    model = make_model(kind)
    lim = _limits(kind)
    params = SafetyParams(gamma=1.0, rho=1e3, d_bar=0.1, max_obstacles=n_obs, activation="approaching",
                          sensing_radius_m=2.0, control_period_s=CONTROL_PERIOD_S,
                          skip_qp_if_nominal_safe=not always_solve)
    filt = SafetyFilter(model, InputBox.from_limits(lim, kind), params, ROBOT_RADIUS_M, lim)
    smc = SlidingModeController(model, SMCParams(K=1.0)) if SlidingModeController is not None else None
    ref = CircleRef((0.0, 0.0), 2.0, 0.4)
    r0 = ref(0.0)
    x = model.state_from_pose(r0.p, math.atan2(r0.v[1], r0.v[0]), float(np.hypot(*r0.v)))
    paths = _obstacle_paths(n_obs, seed)
    phase = np.random.default_rng(seed + 1).uniform(0, 2 * np.pi, n_obs)
    radius = np.full(n_obs, OBSTACLE_RADIUS_M)
    rng = np.random.default_rng(seed + 2)
    tm = Timings([], [], [], [], [], [], [], 0, 0.0)
    recorded: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]] = []
    pc = time.perf_counter
    for k in range(ticks):
        t_s = k * CONTROL_PERIOD_S
        rs = ref(t_s)
        pva = _obstacle_pva(paths, phase, t_s)
        t0 = pc()
        u_nom = smc(x, rs).u if smc is not None else np.zeros(2)
        t1 = pc()
        obs = ObstacleSet.from_packed(pva, radius)
        tick = filt.build(x, u_nom, obs)
        t2 = pc()
        res = tick if isinstance(tick, SafetyResult) else filt.solve(tick)
        t3 = pc()
        tm.smc.append(t1 - t0)
        tm.build.append(t2 - t1)
        tm.qp.append(t3 - t2)
        tm.ours.append(t3 - t0)
        tm.iters.append(res.iterations)
        tm.fallbacks += int(res.fallback)
        tm.qp_calls += int(res.qp_called)
        if baselines and not isinstance(tick, SafetyResult):
            _H, g, C, l, _u, _lb, _ub = filt.qp_data()
            recorded.append((k, g.copy(), C.copy(), l.copy(), res.u.copy() if res.ok else None))
        # advance the true model one control period (ZOH), disturbance within the bound
        w = res.u + rng.uniform(-params.d_bar, params.d_bar, 2)
        x = _rk4(model, x, w, CONTROL_PERIOD_S)
        if kind != "quadrotor" and x[3] < 0.02:  # a rover that the fallback stopped: restart it on the ref
            x = model.state_from_pose(rs.p, math.atan2(rs.v[1], rs.v[0]), float(np.hypot(*rs.v)))
            filt.reset()
    if baselines:
        H, _g, C0, _l, _u, lbox, ubox = filt.qp_data()
        cvx = _CvxpyBaseline(H, C0, lbox, ubox)
        for k, g, C, l, _ in recorded:
            t4 = pc()
            cvx.solve(g, C, l)
            tm.cvx.append(tm.smc[k] + tm.build[k] + (pc() - t4))
        for k, g, C, l, u_ours in recorded:
            t5 = pc()
            z, flag = _daqp_solve(H, g, C, l, lbox, ubox)
            tm.daqp.append(tm.smc[k] + tm.build[k] + (pc() - t5))
            if u_ours is not None and flag == 1:
                tm.max_du = max(tm.max_du, float(np.abs(u_ours - z[:2]).max()))
    return tm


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.control_step", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    ap.add_argument("--kind", default="quadrotor", choices=("quadrotor", "diffdrive", "ackermann"))
    ap.add_argument("--ticks", type=int, default=1500, help="control ticks per obstacle count (50 Hz)")
    ap.add_argument("--sizes", default=",".join(map(str, DEFAULT_SIZES)), help="comma-separated obstacle counts")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    if not sizes or min(sizes) < 1 or args.ticks < 100:
        ap.error("--sizes must be positive integers and --ticks >= 100")
    skip = 50  # warm-up ticks (first cold init, cvxpy canonicalization)
    out: dict[str, object] = {"kind": args.kind, "ticks": args.ticks, "smc_included": SlidingModeController is not None,
                              "sizes": {}}
    lines = [f"control step, {args.kind}, {args.ticks} ticks per size (median / p99 microseconds per tick)",
             "ours: SafetyFilter defaults (ProxSuite skipped on ticks whose nominal is already the optimum);"
             " ours/QP: ProxSuite every tick",
             f"{'N':>4} {'ours':>15} {'ours/QP':>15} {'cvxpy+OSQP':>17} {'DAQP':>15} {'xOSQP':>6} {'xOSQP/QP':>8}"
             f" {'xDAQP/QP':>8} {'QP%':>4} {'smc':>5} {'build':>5} {'qp':>5} {'it':>3} {'fb':>3}"]
    for n in sizes:
        tq = run_size(args.kind, n, args.ticks, args.seed, baselines=True, always_solve=True)
        tm = run_size(args.kind, n, args.ticks, args.seed, baselines=False)
        ours, ours_qp = _stats(tm.ours, skip), _stats(tq.ours, skip)
        cvx, dq = _stats(tq.cvx, skip), _stats(tq.daqp, skip)
        entry = {
            "ours": ours, "ours_qp_every_tick": ours_qp, "cvxpy_osqp": cvx, "daqp": dq,
            "ratio_cvxpy_osqp": cvx["median_us"] / ours["median_us"],
            "ratio_cvxpy_osqp_qp_every_tick": cvx["median_us"] / ours_qp["median_us"],
            "ratio_daqp": dq["median_us"] / ours["median_us"],
            "ratio_daqp_qp_every_tick": dq["median_us"] / ours_qp["median_us"],
            "qp_call_fraction": tm.qp_calls / args.ticks,
            "smc_median_us": _stats(tm.smc, skip)["median_us"],
            "build_median_us": _stats(tm.build, skip)["median_us"],
            "qp_median_us": _stats(tm.qp, skip)["median_us"],
            "qp_every_tick_median_us": _stats(tq.qp, skip)["median_us"],
            "qp_iterations_median": float(np.median(tq.iters[skip:])),
            "qp_iterations_max": int(max(tq.iters[skip:])),
            "fallbacks": tm.fallbacks, "max_du_vs_daqp": tq.max_du,
        }
        out["sizes"][str(n)] = entry  # type: ignore[index]
        lines.append(f"{n:>4} {ours['median_us']:6.1f} /{ours['p99_us']:7.1f} {ours_qp['median_us']:6.1f} /{ours_qp['p99_us']:7.1f}"
                     f" {cvx['median_us']:7.1f} /{cvx['p99_us']:8.1f} {dq['median_us']:6.1f} /{dq['p99_us']:7.1f}"
                     f" {entry['ratio_cvxpy_osqp']:5.1f}x {entry['ratio_cvxpy_osqp_qp_every_tick']:7.1f}x"
                     f" {entry['ratio_daqp_qp_every_tick']:7.2f}x {100 * entry['qp_call_fraction']:3.0f}%"
                     f" {entry['smc_median_us']:5.1f} {entry['build_median_us']:5.1f} {entry['qp_median_us']:5.1f}"
                     f" {entry['qp_iterations_median']:3.0f} {tm.fallbacks:3d}")
    if len(sizes) > 1:
        first, last = out["sizes"][str(sizes[0])], out["sizes"][str(sizes[-1])]  # type: ignore[index]
        out["growth_last_over_first"] = last["ours"]["median_us"] / first["ours"]["median_us"]
        out["growth_last_over_first_qp_every_tick"] = (last["ours_qp_every_tick"]["median_us"]
                                                      / first["ours_qp_every_tick"]["median_us"])
        lines.append(f"cost growth {sizes[-1]} vs {sizes[0]} obstacles: {out['growth_last_over_first']:.2f}x "
                     f"(QP every tick: {out['growth_last_over_first_qp_every_tick']:.2f}x) "
                     f"for {sizes[-1] / sizes[0]:.0f}x the obstacles")
    print("\n".join(lines))
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
