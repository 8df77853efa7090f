"""The safety filter of Eq. ``eq:main_qp_tv``: a QP over robust C3BF rows and soft barrier rows, ProxSuite dense.

    min_{u in U, delta >= 0}  ||u - u_smc||^2 + rho ||delta||^2
    s.t.  L_g h_j u >= -L_f h_j - L_t h_j - gamma h_j + ||L_g h_j||_1 d_bar      (active obstacles j, hard)
          L_g h_i u + delta_i >= -L_f h_i - gamma_i h_i + ||L_g h_i||_1 d_bar    (soft barriers i)

Decision vector z = [u1, u2, delta_1..delta_ns]; the QP has n = 2 + ns variables and
m = max_obstacles + ns inequality rows. It is built ONCE per vehicle; each tick only g, C and l change
(``qp.update``) and the solve is warm-started from the previous result. Unused obstacle rows are
0 z >= -inf. U is a ProxSuite box constraint (slacks boxed to [0, inf)).

What the paper leaves open and this module defines (issue 2 hazards):
- Activation (``SafetyParams.activation``): "always", "distance" or "approaching" with hysteresis.
- Rows that switch on already violated (h < 0) or a robot inside the obstacle disk: ``recovery`` =
  "distance" (second-order distance CBF until h_c3bf >= 0 again), "brake" (fallback braking) or "c3bf"
  (keep the C3BF row; its extended class-K alpha pulls h back up; distance barrier only inside the disk).
- Feasibility is not guaranteed under the input box: on an infeasible / not converged / bound-violating
  solve the QP is re-initialised cold and retried once, then the result is the braking fallback
  (maximal deceleration within U that does not reverse within one control period, then hold at rest).
  The unfiltered nominal is never returned.
- ProxSuite can report "solved" while violating a row by ~1e-5 at default tolerances: eps_abs is tight,
  eps_rel = 0, the duality gap is checked, hard rows are tightened by ``row_tighten`` and the returned u
  is clipped into the box and re-verified against every hard row with ``accept_tol``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import proxsuite
from numpy.typing import ArrayLike, NDArray

from control.cbf import (
    DEFAULT_VELOCITY_EPS_MPS,
    ObstacleSet,
    SpeedFloor,
    c3bf_terms,
    distance_hocbf_constraints,
    soft_barrier_names,
    soft_barrier_rows,
)
from control.limits import VehicleLimits

Array = NDArray[np.float64]
Activation = Literal["always", "approaching", "distance"]
Recovery = Literal["distance", "brake", "c3bf"]

_pq = proxsuite.proxqp
_SOLVED = _pq.QPSolverOutput.PROXQP_SOLVED
_INFEASIBLE = (_pq.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE, _pq.QPSolverOutput.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE)
_WARM = _pq.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
_COLD = _pq.InitialGuess.NO_INITIAL_GUESS


@dataclass(frozen=True)
class SafetyParams:
    """Parameters of the safety filter (SI units). Validated at construction; errors name the field.

    gamma: alpha(h) = gamma h of the C3BF rows (1/s).  gamma_soft: alpha_i of the soft barriers (1/s).
    rho: slack weight of Eq. ``eq:main_qp_tv``.  d_bar: disturbance bound ||d||_inf <= d_bar.
    max_obstacles: obstacle rows reserved in the QP (the most critical by clearance are kept beyond it).
    activation: "always" | "distance" (clearance <= sensing_radius_m, off beyond + hysteresis_m) |
      "approaching" (clearance <= sensing_radius_m AND (range rate < 0 OR h <= h_on); off when beyond
      sensing_radius_m + hysteresis_m OR (h > h_off AND range rate > range_rate_off_mps)).
    recovery: what a row that switches on with h < 0 (or a robot inside the disk) does, see module doc.
    recovery_k1, recovery_k2: gains (1/s) of the second-order distance barrier.
    speed_floor: "signed" (v - v_min, correct) or "paper_symmetric" (v^2 - v_min^2, hazard 4 demo only).
    control_period_s: the tick length, used by the braking fallback so it does not reverse within a tick.
    stop_speed_mps: at or below this speed the fallback holds (zero acceleration) instead of braking.
    """

    gamma: float = 1.0
    gamma_soft: float = 2.0
    rho: float = 1e3
    d_bar: float = 0.0
    max_obstacles: int = 8
    activation: Activation = "approaching"
    sensing_radius_m: float = 3.0
    hysteresis_m: float = 0.25
    h_on: float = 0.05
    h_off: float = 0.2
    range_rate_off_mps: float = 0.02
    recovery: Recovery = "distance"
    recovery_k1: float = 2.0
    recovery_k2: float = 2.0
    speed_floor: SpeedFloor = "signed"
    velocity_eps_mps: float = DEFAULT_VELOCITY_EPS_MPS
    qp_max_iter: int = 200
    qp_eps_abs: float = 1e-9
    row_tighten: float = 1e-9
    accept_tol: float = 1e-7
    control_period_s: float = 0.02
    stop_speed_mps: float = 0.02

    def __post_init__(self) -> None:
        positive = ("gamma", "gamma_soft", "rho", "recovery_k1", "recovery_k2", "qp_eps_abs", "accept_tol",
                    "control_period_s", "velocity_eps_mps")
        for name in positive:
            val = getattr(self, name)
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"SafetyParams.{name} must be finite and > 0, got {val!r}")
        for name in ("d_bar", "hysteresis_m", "row_tighten", "stop_speed_mps", "range_rate_off_mps"):
            val = getattr(self, name)
            if not (np.isfinite(val) and val >= 0):
                raise ValueError(f"SafetyParams.{name} must be finite and >= 0, got {val!r}")
        if not self.sensing_radius_m > 0:
            raise ValueError(f"SafetyParams.sensing_radius_m must be > 0, got {self.sensing_radius_m!r}")
        if not (isinstance(self.max_obstacles, int) and self.max_obstacles >= 0):
            raise ValueError(f"SafetyParams.max_obstacles must be an int >= 0, got {self.max_obstacles!r}")
        if not (isinstance(self.qp_max_iter, int) and self.qp_max_iter >= 1):
            raise ValueError(f"SafetyParams.qp_max_iter must be an int >= 1, got {self.qp_max_iter!r}")
        if self.activation not in ("always", "approaching", "distance"):
            raise ValueError(f"SafetyParams.activation must be 'always', 'approaching' or 'distance', "
                             f"got {self.activation!r}")
        if self.recovery not in ("distance", "brake", "c3bf"):
            raise ValueError(f"SafetyParams.recovery must be 'distance', 'brake' or 'c3bf', got {self.recovery!r}")
        if self.speed_floor not in ("signed", "paper_symmetric"):
            raise ValueError(f"SafetyParams.speed_floor must be 'signed' or 'paper_symmetric', "
                             f"got {self.speed_floor!r}")
        if not self.h_off >= self.h_on:
            raise ValueError(f"SafetyParams.h_off ({self.h_off}) must be >= h_on ({self.h_on}) for hysteresis")


@dataclass(frozen=True)
class InputBox:
    """The input set U of Eq. ``eq:main_qp_tv``: lower <= u <= upper, each (2,)."""

    lower: Array
    upper: Array

    def __post_init__(self) -> None:
        lo = np.asarray(self.lower, float).reshape(2)
        hi = np.asarray(self.upper, float).reshape(2)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            raise ValueError(f"InputBox needs finite lower <= upper, got lower={lo}, upper={hi}")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @classmethod
    def from_limits(cls, limits: VehicleLimits, kind: str) -> "InputBox":
        lo, hi = limits.input_box(kind)
        return cls(lo, hi)


@dataclass(frozen=True)
class SafetyResult:
    """The outcome of one filter tick.

    status: "solved" | "fallback_infeasible" | "fallback_not_converged" | "fallback_bound_violation" |
      "fallback_invalid_input" | "recovery_brake". ok is True only for "solved" (status, box and every
      hard row verified). active_obstacles: rows switched on by the activation rule (N,). active_rows:
      rows binding at the solution, obstacles first then soft barriers (N + n_soft,). recovering: obstacles
      handled by the recovery barrier (N,). h: C3BF value per obstacle (-inf inside the disk).
    """

    u: Array
    u_nominal: Array
    ok: bool
    status: str
    fallback: bool
    iterations: int
    slack: Array
    active_obstacles: NDArray[np.bool_]
    active_rows: NDArray[np.bool_]
    h: Array
    min_h: float
    correction: float
    recovering: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    clearance_m: Array = field(default_factory=lambda: np.zeros(0))
    soft_h: Array = field(default_factory=lambda: np.zeros(0))
    fallback_action: str = ""      # "", "brake" or "hold"
    dropped_obstacles: int = 0     # active obstacles beyond max_obstacles (least critical dropped)
    retried: bool = False          # a cold re-initialisation was needed


class SafetyFilter:
    """C3BF-QP safety filter for one vehicle (Eq. ``eq:main_qp_tv``), the ProxSuite QP built once.

    ``filter(x_native, u_nominal, obstacles)`` is the single entry point; it keeps the activation /
    recovery state of each obstacle index and the warm start between ticks.
    """

    def __init__(self, model, box: InputBox, params: SafetyParams | None = None, robot_radius_m: float = 0.0,
                 limits: VehicleLimits | None = None) -> None:
        if not (np.isfinite(robot_radius_m) and robot_radius_m >= 0):
            raise ValueError(f"robot_radius_m must be finite and >= 0, got {robot_radius_m!r}")
        self.model = model
        self.kind: str = model.kind
        self.box = box
        self.params = params if params is not None else SafetyParams()
        self.robot_radius_m = float(robot_radius_m)
        self.limits = limits if limits is not None else VehicleLimits(v_min_mps=-np.inf, v_max_mps=np.inf,
                                                                      steer_max_rad=np.inf)
        lim = self.limits
        self.soft_names = soft_barrier_names(self.kind, lim.v_min_mps, lim.v_max_mps, lim.steer_max_rad)
        ns = len(self.soft_names)
        mo = self.params.max_obstacles
        self.n_soft, self.n, self.m = ns, 2 + ns, mo + ns
        self._H = np.diag(np.concatenate([[1.0, 1.0], np.full(ns, self.params.rho)]))
        self._g = np.zeros(self.n)
        self._C = np.zeros((self.m, self.n))
        self._l = np.full(self.m, -np.inf)
        self._u = np.full(self.m, np.inf)
        self._lbox = np.concatenate([box.lower, np.zeros(ns)])
        self._ubox = np.concatenate([box.upper, np.full(ns, np.inf)])
        self._n_rows_prev = 0
        qp = _pq.dense.QP(self.n, 0, self.m, True)
        s = qp.settings
        s.eps_abs = self.params.qp_eps_abs
        s.eps_rel = 0.0
        s.check_duality_gap = True
        s.eps_duality_gap_abs = self.params.qp_eps_abs
        s.eps_duality_gap_rel = 0.0
        s.max_iter = self.params.qp_max_iter
        s.max_iter_in = self.params.qp_max_iter
        s.verbose = False
        s.initial_guess = _WARM
        self._qp = qp
        self._init_qp()
        self._needs_cold = True
        self._on = np.zeros(0, bool)
        self._rec = np.zeros(0, bool)

    # ------------------------------------------------------------------ QP plumbing
    def _init_qp(self) -> None:
        # The preconditioner is computed on whatever rows exist now and then frozen (update() does not
        # recompute it); the rows are normalized by hand, so no equilibration is needed: disable it.
        self._qp.init(self._H, self._g, None, None, self._C, self._l, self._u,
                      l_box=self._lbox, u_box=self._ubox, compute_preconditioner=False)

    def _solve(self, cold: bool) -> tuple[object, Array, int]:
        qp = self._qp
        if cold:
            qp.settings.initial_guess = _COLD
            self._init_qp()
            qp.solve()
            qp.settings.initial_guess = _WARM
        else:
            qp.update(g=self._g, C=self._C, l=self._l, update_preconditioner=False)
            qp.solve()
        res = qp.results
        return res.info.status, res.x, int(res.info.iter)

    def reset(self) -> None:
        """Forget activation/recovery state and the warm start (e.g. after a teleport or a new mission)."""
        self._on = np.zeros(0, bool)
        self._rec = np.zeros(0, bool)
        self._needs_cold = True

    # ------------------------------------------------------------------ activation
    def _activate(self, h: Array, clearance: Array, range_rate: Array, inside: Array) -> tuple[Array, Array]:
        p = self.params
        n = h.shape[0]
        prev_on = np.zeros(n, bool)
        prev_rec = np.zeros(n, bool)
        k = min(n, self._on.shape[0])
        prev_on[:k] = self._on[:k]
        prev_rec[:k] = self._rec[:k]
        if p.activation == "always":
            on = np.ones(n, bool)
        elif p.activation == "distance":
            on = np.where(prev_on, clearance <= p.sensing_radius_m + p.hysteresis_m, clearance <= p.sensing_radius_m)
        else:
            want_on = (clearance <= p.sensing_radius_m) & ((range_rate < 0.0) | (h <= p.h_on))
            want_off = (clearance > p.sensing_radius_m + p.hysteresis_m) | (
                (h > p.h_off) & (range_rate > p.range_rate_off_mps))
            on = np.where(prev_on, ~want_off, want_on)
        on = on | inside  # a robot inside a disk always has that row on (it must get out)
        if p.recovery == "c3bf":
            rec = on & inside
        else:
            newly_on = on & ~prev_on
            rec = np.where(newly_on, h < 0.0, prev_rec & on)
            rec = (rec & ~(h >= 0.0)) | (on & inside)  # leave recovery once the cone condition holds again
        self._on, self._rec = on, rec
        return on, rec

    # ------------------------------------------------------------------ fallback
    def _brake(self, x: Array, upsilon: Array) -> tuple[Array, str]:
        """Maximal braking within U that does not reverse within one control period; hold when stopped."""
        lo, hi = self.box.lower, self.box.upper
        dt = self.params.control_period_s
        stop = self.params.stop_speed_mps
        u = np.clip(np.zeros(2), lo, hi)
        if self.kind == "quadrotor":
            speed = float(np.hypot(upsilon[0], upsilon[1]))
            if speed <= stop:
                return u, "hold"
            dirn = -upsilon / speed
            k = speed / dt
            for i in range(2):  # largest k with k*dirn inside the box
                if dirn[i] > 0:
                    k = min(k, hi[i] / dirn[i])
                elif dirn[i] < 0:
                    k = min(k, lo[i] / dirn[i])
            return np.clip(max(k, 0.0) * dirn, lo, hi), "brake"
        v = float(x[3])
        if abs(v) <= stop:
            return u, "hold"
        u[0] = float(np.clip(-v / dt, lo[0], hi[0]))
        return u, "brake"

    # ------------------------------------------------------------------ the entry point
    def filter(self, x_native: ArrayLike, u_nominal: ArrayLike, obstacles: ObstacleSet) -> SafetyResult:
        """One tick of Eq. ``eq:main_qp_tv`` at native state x for the nominal (SMC) input u_nominal."""
        prm = self.params
        x = np.asarray(x_native, float)
        u_nom = np.asarray(u_nominal, float).reshape(2)
        model = self.model
        n_obs = len(obstacles)
        ns = self.n_soft
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u_nom))):
            ups = np.nan_to_num(model.velocity(x)) if np.all(np.isfinite(x)) else np.zeros(2)
            return self._fallback_result(x, ups, u_nom, "fallback_invalid_input", n_obs, 0, None)
        p = model.position(x)
        ups = model.velocity(x)
        f_v = model.f_v(x)
        h_v = model.h_v(x)

        t = c3bf_terms(p, ups, f_v, h_v, obstacles, self.robot_radius_m, prm.velocity_eps_mps)
        on, rec = self._activate(t.h, t.clearance_m, t.range_rate_mps, t.inside)
        soft = soft_barrier_rows(self.kind, self.soft_names, x, ups, f_v, h_v, self.limits.v_min_mps,
                                 self.limits.v_max_mps, self.limits.steer_max_rad, prm.gamma_soft, prm.d_bar,
                                 prm.speed_floor)
        if prm.recovery == "brake" and np.any(rec):
            return self._fallback_result(x, ups, u_nom, "recovery_brake", n_obs, 0, t, on, rec, soft.h)

        # Obstacle rows: C3BF where valid, the distance barrier where recovering.
        A = t.lg
        b = -t.lf - t.lt - prm.gamma * t.h + np.abs(t.lg).sum(axis=1) * prm.d_bar
        if np.any(rec):
            Ad, bd, _ = distance_hocbf_constraints(p, ups, f_v, h_v, obstacles, self.robot_radius_m,
                                                   prm.recovery_k1, prm.recovery_k2, prm.d_bar)
            A = np.where(rec[:, None], Ad, A)
            b = np.where(rec, bd, b)
        idx = np.flatnonzero(on)
        dropped = 0
        if idx.size > prm.max_obstacles:
            dropped = idx.size - prm.max_obstacles
            keep = np.argpartition(t.clearance_m[idx], prm.max_obstacles - 1)[: prm.max_obstacles] \
                if prm.max_obstacles > 0 else np.zeros(0, int)
            idx = np.sort(idx[keep])
        k = idx.size
        A_sel = A[idx]
        norm = np.sqrt(np.einsum("ij,ij->i", A_sel, A_sel))
        norm = np.where(norm > 1e-12, norm, 1.0)
        b_sel = b[idx] / norm
        C, l = self._C, self._l
        C[:k, :2] = A_sel / norm[:, None]
        l[:k] = b_sel + prm.row_tighten
        if self._n_rows_prev > k:
            C[k:self._n_rows_prev, :] = 0.0
            l[k:self._n_rows_prev] = -np.inf
        self._n_rows_prev = k
        mo = prm.max_obstacles
        snorm = np.sqrt(np.einsum("ij,ij->i", soft.A, soft.A) + 1.0)
        C[mo:, :2] = soft.A / snorm[:, None]
        C[mo + np.arange(ns), 2 + np.arange(ns)] = 1.0 / snorm
        l[mo:] = soft.b / snorm
        self._g[:2] = -u_nom

        lo, hi = self.box.lower, self.box.upper
        iters = 0
        retried = False
        status = "solved"
        u = slack = None
        for attempt in range(2):
            cold = self._needs_cold or attempt == 1
            retried = retried or attempt == 1
            st, z, it = self._solve(cold)
            iters += it
            self._needs_cold = False
            if st in _INFEASIBLE:
                status = "fallback_infeasible"
            elif st != _SOLVED or not np.all(np.isfinite(z)):
                status = "fallback_not_converged"
            else:
                u = np.clip(z[:2], lo, hi)
                resid = C[:k, :2] @ u - b_sel
                if k and resid.min() < -prm.accept_tol:
                    status = "fallback_bound_violation"
                    u = None
                else:
                    status = "solved"
                    slack = np.maximum(z[2:], 0.0)
                    # the slack may absorb the tiny change from clipping u into the box
                    slack = np.maximum(slack, soft.b - soft.A @ u)
                    break
            # a failed solve poisons the warm start: the next attempt (and the next tick) start cold
            self._needs_cold = True
        if u is None:
            return self._fallback_result(x, ups, u_nom, status, n_obs, iters, t, on, rec, soft.h, dropped, True)

        active_rows = np.zeros(n_obs + ns, bool)
        if k:
            active_rows[idx] = (C[:k, :2] @ u - b_sel) <= 1e-6
        if ns:
            active_rows[n_obs:] = (soft.A @ u + slack - soft.b) <= 1e-6 * snorm
        return SafetyResult(
            u=u, u_nominal=u_nom, ok=True, status=status, fallback=False, iterations=iters, slack=slack,
            active_obstacles=on, active_rows=active_rows, h=t.h, min_h=float(t.h.min()) if n_obs else np.inf,
            correction=float(np.hypot(*(u - u_nom))), recovering=rec, clearance_m=t.clearance_m, soft_h=soft.h,
            dropped_obstacles=dropped, retried=retried,
        )

    def _fallback_result(self, x: Array, ups: Array, u_nom: Array, status: str, n_obs: int, iters: int, t,
                         on=None, rec=None, soft_h=None, dropped: int = 0, retried: bool = False) -> SafetyResult:
        u, action = self._brake(x, ups)
        h = t.h if t is not None else np.full(n_obs, np.nan)
        finite_nom = np.all(np.isfinite(u_nom))
        return SafetyResult(
            u=u, u_nominal=u_nom, ok=False, status=status, fallback=True, iterations=iters,
            slack=np.zeros(self.n_soft),
            active_obstacles=on if on is not None else np.zeros(n_obs, bool),
            active_rows=np.zeros(n_obs + self.n_soft, bool), h=h,
            min_h=float(np.min(h)) if n_obs else np.inf,
            correction=float(np.hypot(*(u - u_nom))) if finite_nom else np.inf,
            recovering=rec if rec is not None else np.zeros(n_obs, bool),
            clearance_m=t.clearance_m if t is not None else np.full(n_obs, np.nan),
            soft_h=soft_h if soft_h is not None else np.zeros(self.n_soft),
            fallback_action=action, dropped_obstacles=dropped, retried=retried,
        )
