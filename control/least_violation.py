"""What the safety filter does when the QP of Eq. ``eq:main_qp_tv`` has no solution: an exact feasibility test
of the hard rows in the input box, the least-violation QP, and, when that fails too, braking (``brake_input``).

Feasibility (``hard_rows_feasible``): the hard rows c_j u >= b_j (normalized, ||c_j|| = 1) and the box
live in the plane of u = (u1, u2) (the soft rows always have a feasible slack), so the feasible set is a
convex polygon: the box clipped by each half-plane. Exact, a few microseconds, and unlike ProxSuite it
tells "infeasible" from "not converged" (ProxSuite runs to max_iter on infeasible problems, see
control.safety).

Least violation (``LeastViolation``): the QP with every hard row relaxed by its own slack sigma_j >= 0,

    min  1/2 ||u - u_nom||^2 + w sum_j sigma_j + 1/2 sum_j sigma_j^2   s.t.  c_j u + sigma_j >= b_j,  u in box,
                                                                            sigma >= 0,

an exact penalty (the multipliers of the hard rows are bounded by ||u - u_nom|| ~ 10 here, w = 1e3: when
the hard problem is feasible its solution is the hard optimum). Each obstacle row's w is scaled by its urgency
(``contact_urgency``: 1 + 1 s / time to contact at the current relative velocity), so when not every row can
hold, the ones that would touch soonest are violated least. Why: with one weight for all, a quadrotor squeezed
by three obstacles (Monte Carlo seed 120020009) spent the violation on the obstacle closing at 1.3 m/s to keep
the cone conditions of two it was not closing on, and touched it (-0.283 m); urgency-weighted it keeps 0.07 m. When the hard problem is infeasible it
returns the input in the box that violates the (normalized) barrier conditions least in sum, the closest
to the nominal among those: it turns the relative velocity out of the collision cone as hard as the limits
allow instead of braking blindly. The soft rows of Eq. ``eq:constraint_generic`` are left out: their
penalty rho would compete with w (rho = 1e3 by default), and in this emergency the vehicle's hard limits
are already in the box (control.state_limits). Units: rows are normalized, so sigma is in units of u.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import proxsuite
from numpy.typing import NDArray

from control.qp_settings import apply_tight_settings

Array = NDArray[np.float64]
_pq = proxsuite.proxqp


def hard_rows_feasible(rows: Sequence[tuple[float, float, float]], lo0: float, lo1: float, hi0: float,
                       hi1: float, tol: float = 1e-9) -> bool:
    """True iff some u in [lo0, hi0] x [lo1, hi1] has c0 u1 + c1 u2 >= b - tol for every (c0, c1, b) in rows."""
    poly = [(lo0, lo1), (hi0, lo1), (hi0, hi1), (lo0, hi1)]
    for c0, c1, b in rows:
        out = []
        n = len(poly)
        for i in range(n):
            p0, p1 = poly[i], poly[(i + 1) % n]
            s0 = c0 * p0[0] + c1 * p0[1] - b + tol
            s1 = c0 * p1[0] + c1 * p1[1] - b + tol
            if s0 >= 0.0:
                out.append(p0)
            if (s0 >= 0.0) != (s1 >= 0.0):
                f = s0 / (s0 - s1)
                out.append((p0[0] + f * (p1[0] - p0[0]), p0[1] + f * (p1[1] - p0[1])))
        if not out:
            return False
        poly = out
    return True


class LeastViolation:
    """The least-violation QP (module doc) with ProxSuite dense, re-initialised cold at every call (it runs
    only on ticks whose hard QP is infeasible). ``weight`` is w; ``max_iter`` / ``max_iter_in`` bound it."""

    def __init__(self, weight: float = 1e3, eps_abs: float = 1e-9, max_iter: int = 200, max_iter_in: int = 50) -> None:
        if not (math.isfinite(weight) and weight > 0):
            raise ValueError(f"LeastViolation weight must be finite and > 0, got {weight!r}")
        self.weight, self.eps_abs, self.max_iter, self.max_iter_in = float(weight), eps_abs, max_iter, max_iter_in
        self._qps: dict[int, object] = {}

    def _qp(self, k: int):
        qp = self._qps.get(k)
        if qp is None:
            qp = _pq.dense.QP(2 + k, 0, k, True)
            apply_tight_settings(qp, self.eps_abs, self.max_iter, self.max_iter_in,
                                 _pq.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS)
            self._qps[k] = qp
        return qp

    def solve(self, u_nom: Sequence[float], rows: Sequence[tuple[float, float, float]], lo0: float, lo1: float,
              hi0: float, hi1: float, proved_infeasible: bool = False, scale: Sequence[float] | None = None
              ) -> tuple[bool, tuple[float, float], list[float], int, int]:
        """The least-violation input for hard rows (c0, c1, b) meaning c u >= b, in the box.

        ``proved_infeasible``: the rows are known to have no solution in the box (``hard_rows_feasible``);
        with a single row the QP is then solved in closed form (``_one_row``, no ProxSuite call).
        ``scale``: per row, a factor >= 1 on the weight w (``contact_urgency``); None: w for every row.
        Returns (solved, u in the box, sigma_j >= 0 = max(0, b_j - c_j u) at that u, inner iterations,
        outer iterations)."""
        k = len(rows)
        w_rows = np.full(k, self.weight) if scale is None else self.weight * np.maximum(np.asarray(scale, float), 1.0)
        if w_rows.shape != (k,) or not np.isfinite(w_rows).all():
            raise ValueError(f"LeastViolation scale must be {k} finite factors, got {scale!r}")
        if k == 0:
            u = (min(max(u_nom[0], lo0), hi0), min(max(u_nom[1], lo1), hi1))
            return True, u, [], 0, 0
        if k == 1 and proved_infeasible:
            c0, c1, b = rows[0]
            u0, u1 = self._one_row(float(u_nom[0]), float(u_nom[1]), c0, c1, b, lo0, lo1, hi0, hi1, float(w_rows[0]))
            return True, (u0, u1), [max(0.0, b - c0 * u0 - c1 * u1)], 0, 0
        n = 2 + k
        H = np.eye(n)
        g = np.concatenate([[-float(u_nom[0]), -float(u_nom[1])], w_rows])
        C = np.zeros((k, n))
        C[:, :2] = [(c0, c1) for c0, c1, _ in rows]
        C[np.arange(k), 2 + np.arange(k)] = 1.0
        lb = np.concatenate([[lo0, lo1], np.zeros(k)])
        ub = np.concatenate([[hi0, hi1], np.full(k, np.inf)])
        qp = self._qp(k)
        qp.init(H, g, None, None, C, np.array([b for _, _, b in rows], float), np.full(k, np.inf), l_box=lb,
                u_box=ub, compute_preconditioner=False)
        qp.solve()
        res = qp.results
        info = res.info
        z = res.x.tolist()
        ok = info.status == _pq.QPSolverOutput.PROXQP_SOLVED and math.isfinite(sum(z))
        u0 = min(max(z[0], lo0), hi0) if ok else lo0
        u1 = min(max(z[1], lo1), hi1) if ok else lo1
        sigma = [max(0.0, b - c0 * u0 - c1 * u1) for c0, c1, b in rows]
        return ok, (u0, u1), sigma, int(info.iter), int(info.iter_ext)

    @staticmethod
    def _one_row(n0: float, n1: float, c0: float, c1: float, b: float, lo0: float, lo1: float, hi0: float,
                 hi1: float, w: float) -> tuple[float, float]:
        """One row with no solution in the box: sigma = b - c u > 0 on the whole box, so the QP is
        min_u f(u) = 1/2 ||u - n||^2 + w (b - c u) + 1/2 (b - c u)^2 over the box: a strictly convex quadratic
        with Hessian I + c c'. Its minimizer is the unconstrained one if that lies in the box, else the best
        of the four edge minimizers (each a clipped 1-D minimizer, exact for a convex f); w is the row's weight."""
        q0, q1 = n0 + (w + b) * c0, n1 + (w + b) * c1          # f = 1/2 u'(I + cc')u - q'u + const
        cc = c0 * c0 + c1 * c1
        cq = (c0 * q0 + c1 * q1) / (1.0 + cc)
        u0, u1 = q0 - c0 * cq, q1 - c1 * cq                    # (I + cc')^-1 q
        if lo0 <= u0 <= hi0 and lo1 <= u1 <= hi1:
            return u0, u1

        def f(a0: float, a1: float) -> float:
            s_ = b - c0 * a0 - c1 * a1
            return 0.5 * ((a0 - n0) ** 2 + (a1 - n1) ** 2) + w * s_ + 0.5 * s_ * s_

        best = None
        for e in (lo0, hi0):   # u0 = e: minimize over u1
            a1 = min(max((q1 - c0 * c1 * e) / (1.0 + c1 * c1), lo1), hi1)
            val = f(e, a1)
            if best is None or val < best[0]:
                best = (val, e, a1)
        for e in (lo1, hi1):   # u1 = e: minimize over u0
            a0 = min(max((q0 - c0 * c1 * e) / (1.0 + c0 * c0), lo0), hi0)
            val = f(a0, e)
            if val < best[0]:
                best = (val, a0, e)
        return best[1], best[2]


#: time to contact below which every row counts as touching now (s): bounds the urgency at 1 + 1 / 0.05 = 21
CONTACT_TIME_FLOOR_S = 0.05
#: the time to contact at which a row's urgency is 2 (s)
CONTACT_TIME_SCALE_S = 1.0


def contact_urgency(p_enu_m: tuple[float, float], v_enu_mps: tuple[float, float], pva: NDArray[np.float64],
                    radius_sum_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per obstacle, the factor on the least-violation weight: 1 + CONTACT_TIME_SCALE_S / max(tau, floor), where
    tau = clearance / closing speed is the time to contact at the current relative velocity (+inf, factor 1,
    when the range is opening; 0 inside the disk). pva: (N, 3, 2) obstacle position, velocity, acceleration;
    radius_sum_m: (N,) obstacle radius + robot radius (the true disk)."""
    rel = pva[:, 0, :] - np.asarray(p_enu_m, float)
    vrel = pva[:, 1, :] - np.asarray(v_enu_mps, float)
    dist = np.hypot(rel[:, 0], rel[:, 1])
    clearance = dist - radius_sum_m
    closing = -np.einsum("ij,ij->i", rel, vrel) / np.maximum(dist, 1e-9)   # -d(range)/dt
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = np.where(clearance <= 0.0, 0.0, np.where(closing > 0.0, clearance / closing, np.inf))
    tau = np.where(np.isnan(tau), np.inf, tau)
    return 1.0 + CONTACT_TIME_SCALE_S / np.maximum(tau, CONTACT_TIME_FLOOR_S)


def brake_input(kind: str, x: NDArray[np.float64], upsilon: tuple[float, float], box: tuple[float, float, float, float],
                period_s: float, stop_speed_mps: float) -> tuple[NDArray[np.float64], str]:
    """The braking fallback: maximal braking within the box that does not reverse within one control period;
    hold when stopped. Returns (u, "brake" | "hold").

    Rovers: u1 = clip(-v / dt, U) (at most the box's deceleration, never more than stops the car in one tick,
    so v does not cross zero, where h_v is singular; with the state limits U is this tick's box, so braking
    ends at v_min), u2 = 0 projected into U (keep the steering angle / no turn).
    Quadrotor: u = -k upsilon / ||upsilon|| with the largest k <= ||upsilon|| / dt that stays in the box.
    At or below stop_speed_mps (or with a non-finite state): hold (u = 0 projected into the box)."""
    lo0, lo1, hi0, hi1 = box
    lo, hi = np.array([lo0, lo1]), np.array([hi0, hi1])
    u = np.clip(np.zeros(2), lo, hi)
    if kind == "quadrotor":
        speed = math.hypot(upsilon[0], upsilon[1])
        if not math.isfinite(speed) or speed <= stop_speed_mps:
            return u, "hold"
        dirn = -np.asarray(upsilon, float) / speed
        k = speed / period_s
        for i in range(2):  # largest k with k*dirn inside the box
            if dirn[i] > 0:
                k = min(k, hi[i] / dirn[i])
            elif dirn[i] < 0:
                k = min(k, lo[i] / dirn[i])
        return np.clip(max(k, 0.0) * dirn, lo, hi), "brake"
    v = float(x[3]) if x.shape[0] > 3 else math.nan
    if not math.isfinite(v) or abs(v) <= stop_speed_mps:
        return u, "hold"
    u[0] = float(np.clip(-v / period_s, lo[0], hi[0]))
    return u, "brake"
