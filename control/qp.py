"""The QP of Eq. ``eq:main_qp_tv`` for one vehicle: ProxSuite dense, built once, with two exact shortcuts and a
verification of every answer.

    min_{u in U, delta >= 0}  ||u - u_smc||^2 + rho ||delta||^2
    s.t.  c_j u >= l_j                 (hard rows: obstacles, geofence; normalized, tightened by row_tighten)
          a_i u + delta_i >= b_i       (soft rows of Eq. ``eq:constraint_generic``)

Decision vector z = [u1, u2, delta_1..delta_ns]. ProxSuite's problem holds ``cap`` obstacle rows (at least 4,
grown with a cold solve when more switch on; its dense cost grows with its row count even for rows that are
off, 0 z >= -inf), then one row per geofence slot, then the soft rows; ``qp_data`` shows the full
max_obstacles layout. Each tick only g, C, l (and the box, for the rovers' state limits) change and the solve
is warm-started.

Shortcuts (``skip_qp_if_nominal_safe``), both exact:
- the nominal input in the box satisfying every hard row and every soft row with zero slack is feasible with
  objective 0, hence the unique optimum (``qp_called`` False);
- the previous tick's active set (binding hard rows / box faces, at most 2, and the soft rows with slack)
  giving a KKT point makes that point THE optimum of the strictly convex QP: solved in closed form by 2x2
  solves (iterations 0; within ProxSuite's eps_abs of its answer, tested).

Verification: ProxSuite can report "solved" while violating a row by ~1e-5 at default tolerances, or with a
multiplier of the wrong sign after a warm start (a non-optimal point): eps_abs is tight, eps_rel 0, the
duality gap is checked, the multipliers' signs are checked, u is clipped into the box and every hard row is
re-verified at it with ``accept_tol``. A failed attempt poisons the warm start: it is retried cold once (not
when the first attempt already was cold). ProxSuite does not detect the infeasibility of these small QPs (it
runs to max_iter), so the exact 2-D test of control.least_violation runs first and the iterations are capped.
No verified solution: the least-violation input (control.least_violation), flagged; the caller brakes if that
fails too.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import proxsuite
from numpy.typing import NDArray

from control.least_violation import LeastViolation, hard_rows_feasible
from control.qp_settings import apply_tight_settings
from control.rows import FENCE_KEY, TickRows

Array = NDArray[np.float64]
_pq = proxsuite.proxqp
_SOLVED = _pq.QPSolverOutput.PROXQP_SOLVED
_INFEASIBLE = (_pq.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE, _pq.QPSolverOutput.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE)
_WARM = _pq.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
_COLD = _pq.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS

#: obstacle rows of the ProxSuite problem before it first grows
INITIAL_CAPACITY = 4
#: no active-set guess (first tick, after a reset or a fallback); more than 2 faces: never certified
NO_GUESS: tuple[tuple[int, ...], tuple[int, ...]] = ((-99, -99, -99), ())
#: ProxSuite multipliers (and slacks) beyond this magnitude mark an active constraint in the next guess
_GUESS_Z = 1e-10
#: rounding allowance of the closed-form KKT certificate (multiplier signs, feasibility, slack signs)
_KKT_TOL = 1e-12
#: a row is reported active (binding) when its normalized residual is below this (units of u)
ACTIVE_TOL = 1e-6
#: largest ProxSuite multiplier of a lower-bounded-only row accepted as >= 0 rounding
_DUAL_TOL = 1e-7
#: box faces as rows c u >= l: -1 u0 >= lo0, -2 -u0 >= -hi0, -3 u1 >= lo1, -4 -u1 >= -hi1
_BOX_FACES = {
    -1: lambda lo0, lo1, hi0, hi1: (1.0, 0.0, lo0),
    -2: lambda lo0, lo1, hi0, hi1: (-1.0, 0.0, -hi0),
    -3: lambda lo0, lo1, hi0, hi1: (0.0, 1.0, lo1),
    -4: lambda lo0, lo1, hi0, hi1: (0.0, -1.0, -hi1),
}


class QPOutcome(NamedTuple):
    """The QP's answer for one tick. status: "solved" | "fallback_infeasible" | "fallback_not_converged" |
    "fallback_bound_violation". u: the input (None: no input at all, the caller brakes). active: keys of the
    hard rows binding (or violated) at u; soft_active / slack per soft row. fallback_action: "" or
    "least_violation"; reason: why there is no verified solution ("" when solved)."""

    status: str
    u: tuple[float, float] | None
    active: frozenset[int]
    soft_active: list[bool]
    slack: list[float]
    iterations: int
    outer_iterations: int
    retried: bool
    qp_called: bool
    fallback_action: str
    violation: float
    reason: str


class FilterQP:
    """The QP of one filter (module doc)."""

    def __init__(self, n_soft: int, n_fence: int, params) -> None:
        prm = params
        self.params = prm
        self.n_soft, self.n_fence, self.n = n_soft, n_fence, 2 + n_soft
        self.max_obstacles = prm.max_obstacles
        self._H = np.diag(np.concatenate([[1.0, 1.0], np.full(n_soft, prm.rho)]))
        self._g = np.zeros(self.n)
        self._cap = min(prm.max_obstacles, INITIAL_CAPACITY)
        m = self._cap + n_fence + n_soft
        self._C = np.zeros((m, self.n))
        self._l = np.full(m, -np.inf)
        self._lbox = np.concatenate([[-np.inf, -np.inf], np.zeros(n_soft)])
        self._ubox = np.full(self.n, np.inf)
        self._k_prev = 0
        self._fence_prev: list[int] = []
        # the linear-algebra backend ProxSuite picks for the full problem ("Automatic" depends on the row
        # count): kept for every capacity, so growing changes the size, not the method
        self._backend = _pq.dense.QP(self.n, 0, prm.max_obstacles + n_fence + n_soft, True).which_dense_backend()
        self._qp = self._new_qp()
        self._lv = LeastViolation(prm.violation_weight, max_iter=prm.qp_max_iter, max_iter_in=prm.qp_max_iter_in)
        self._row_index: list[int] = []
        self._pending: tuple[TickRows, tuple[float, float], tuple[float, float, float, float]] | None = None
        self.reset()

    @property
    def capacity(self) -> int:
        """Obstacle rows ProxSuite's problem has now (grown on demand, never shrunk)."""
        return self._cap

    def reset(self) -> None:
        """Forget the warm start and the active-set guess."""
        self._needs_cold = True
        self.guess: tuple[tuple[int, ...], tuple[int, ...]] = NO_GUESS

    def reset_guess(self) -> None:
        """The applied input is not this QP's (a fallback replaced it): its active set is no guess."""
        self.guess = NO_GUESS

    # ------------------------------------------------------------------ ProxSuite plumbing
    def _new_qp(self):
        prm = self.params
        qp = _pq.dense.QP(self.n, 0, self._C.shape[0], True, _pq.dense.HessianType.Dense, self._backend)
        apply_tight_settings(qp, prm.qp_eps_abs, prm.qp_max_iter, prm.qp_max_iter_in, _WARM)
        self._initialized = False
        return qp

    def _grow(self, k: int) -> None:
        """Make room for k obstacle rows (k <= max_obstacles): a larger ProxSuite problem, solved cold next."""
        if k <= self._cap:
            return
        old = self._cap
        cap = min(self.max_obstacles, max(k, 2 * old))
        rest = self.n_fence + self.n_soft
        C = np.zeros((cap + rest, self.n))
        l = np.full(cap + rest, -np.inf)
        C[:old], l[:old] = self._C[:old], self._l[:old]
        C[cap:], l[cap:] = self._C[old:], self._l[old:]
        self._cap, self._C, self._l = cap, C, l
        self._qp = self._new_qp()
        self._needs_cold = True

    def _init_qp(self) -> None:
        # every row is normalized by hand, so equilibration is disabled (update() would not recompute it)
        self._qp.init(self._H, self._g, None, None, self._C, self._l, np.full(self._C.shape[0], np.inf),
                      l_box=self._lbox, u_box=self._ubox, compute_preconditioner=False)
        self._initialized = True

    def _proxsuite(self, cold: bool) -> tuple[object, list[float], int, int]:
        self._write_pending()
        qp = self._qp
        if cold or not self._initialized:
            qp.settings.initial_guess = _COLD
            self._init_qp()
            qp.solve()
            qp.settings.initial_guess = _WARM
        else:
            qp.update(g=self._g, C=self._C, l=self._l, l_box=self._lbox, u_box=self._ubox, update_preconditioner=False)
            qp.solve()
        res = qp.results
        info = res.info
        return info.status, res.x.tolist(), int(info.iter), int(info.iter_ext)

    def _duals_ok(self) -> bool:
        """Every row and every slack has an infinite upper bound, so at a KKT point their ProxSuite
        multipliers (z < 0: lower bound active) are <= 0; ProxSuite 0.8 can report PROXQP_SOLVED after a warm
        start with z > 0 on such a row, at a point that is not the optimum."""
        z = self._qp.results.z.tolist()
        m = self._C.shape[0]
        return max(z[:m] + z[m + 2:], default=0.0) <= _DUAL_TOL

    # ------------------------------------------------------------------ this tick's data
    def load(self, rows: TickRows, u_nom: tuple[float, float], box: tuple[float, float, float, float]) -> None:
        """This tick's g, hard and soft rows and box. Written into ProxSuite's buffers only when something reads
        them (a ProxSuite solve, :meth:`qp_data`): most ticks are answered without ProxSuite (the nominal is the
        optimum, or the closed form), and a skipped write leaves the buffers as the last written tick left them,
        which is what the next write's bookkeeping (rows to clear) starts from."""
        self._pending = (rows, u_nom, box)

    def _write_pending(self) -> None:
        if self._pending is not None:
            rows, u_nom, box = self._pending
            self._pending = None
            self._write(rows, u_nom, box)

    def _write(self, rows: TickRows, u_nom: tuple[float, float], box: tuple[float, float, float, float]) -> None:
        """Write g, the hard and soft rows and the box of this tick into the buffers."""
        tight = self.params.row_tighten
        k = len(rows.obstacle)
        self._grow(k)
        C, l = self._C, self._l
        index = []
        for j, (_, c0, c1, bn) in enumerate(rows.obstacle):
            C[j, 0], C[j, 1], l[j] = c0, c1, bn + tight
            index.append(j)
        if self._k_prev > k:
            C[k:self._k_prev] = 0.0
            l[k:self._k_prev] = -np.inf
        self._k_prev = k
        f0 = self._cap
        for s in self._fence_prev:
            C[f0 + s] = 0.0
            l[f0 + s] = -np.inf
        fence_slots = []
        for key, c0, c1, bn in rows.fence:
            s = key - FENCE_KEY
            C[f0 + s, 0], C[f0 + s, 1], l[f0 + s] = c0, c1, bn + tight
            fence_slots.append(s)
            index.append(f0 + s)
        self._fence_prev = fence_slots
        self._row_index = index
        s0 = self._cap + self.n_fence
        for i, (a0, a1, b, _, sn) in enumerate(rows.soft):
            C[s0 + i, 0], C[s0 + i, 1], C[s0 + i, 2 + i], l[s0 + i] = a0 / sn, a1 / sn, 1.0 / sn, b / sn
        self._g[0], self._g[1] = -u_nom[0], -u_nom[1]
        self._lbox[0], self._lbox[1], self._ubox[0], self._ubox[1] = box[0], box[1], box[2], box[3]

    def qp_data(self) -> tuple[Array, Array, Array, Array, Array, Array, Array]:
        """(H, g, C, l, u, l_box, u_box) of the QP as last loaded: min 1/2 z'Hz + g'z s.t. l <= Cz <= u,
        l_box <= z <= u_box. Rows: max_obstacles obstacle rows (the k on first, the others 0 z >= -inf), one
        per geofence slot, then the soft rows; hard rows are tightened by row_tighten. H, g and the boxes are
        read-only views of the buffers, C, l, u fresh arrays."""
        self._write_pending()
        mo, cap, rest = self.max_obstacles, self._cap, self.n_fence + self.n_soft
        C = np.zeros((mo + rest, self.n))
        l = np.full(mo + rest, -np.inf)
        C[:cap], l[:cap] = self._C[:cap], self._l[:cap]
        C[mo:], l[mo:] = self._C[cap:], self._l[cap:]
        return self._H, self._g, C, l, np.full(mo + rest, np.inf), self._lbox, self._ubox

    # ------------------------------------------------------------------ the solve
    def solve(self, rows: TickRows, u_nom: tuple[float, float], box: tuple[float, float, float, float],
              urgency: Callable[[], NDArray[np.float64]] | None = None) -> QPOutcome:
        """The tick's answer (module doc); ``load`` must have been called with the same data. ``urgency``:
        called only if the hard rows are infeasible, the per-obstacle factors on the least-violation weight
        (control.least_violation.contact_urgency), indexed like the obstacle set."""
        prm = self.params
        hard = rows.hard
        lo0, lo1, hi0, hi1 = box
        if prm.skip_qp_if_nominal_safe:
            done = self._nominal_if_optimal(rows, hard, u_nom, box)
            if done is not None:
                self.guess = NO_GUESS
                return done
            if self.guess is not NO_GUESS:
                done = self._closed_form(rows, hard, u_nom, box)
                if done is not None:
                    return done
        tight = prm.row_tighten
        if hard and not hard_rows_feasible([(c0, c1, bn + tight) for _, c0, c1, bn in hard], lo0, lo1, hi0, hi1):
            # infeasible (exact 2-D test): ProxSuite would only run to max_iter on it and poison its warm start
            return self._infeasible(rows, hard, u_nom, box, "fallback_infeasible", 0, 0, False, proved=True,
                                    urgency=urgency)
        tol = -prm.accept_tol
        iters = outer = 0
        retried = False
        status = "solved"
        self._write_pending()  # may grow the buffers (a new ProxSuite object, which needs a cold start)
        first_cold = self._needs_cold
        for attempt in range(1 if first_cold else 2):
            cold = first_cold or attempt == 1
            retried = attempt == 1
            st, zl, it, it_ext = self._proxsuite(cold)
            iters += it
            outer += it_ext
            self._needs_cold = False
            if st in _INFEASIBLE:
                status = "fallback_infeasible"
            elif st != _SOLVED or not math.isfinite(sum(zl)):
                status = "fallback_not_converged"
            elif not self._duals_ok():
                status = "fallback_not_converged"
            else:
                u0 = min(max(zl[0], lo0), hi0)
                u1 = min(max(zl[1], lo1), hi1)
                resid = [c0 * u0 + c1 * u1 - bn for (_, c0, c1, bn) in hard]
                if not resid or min(resid) >= tol:
                    status = "solved"
                    break
                status = "fallback_bound_violation"
            self._needs_cold = True
        else:
            return self._infeasible(rows, hard, u_nom, box, status, iters, outer, retried, urgency=urgency)
        if prm.skip_qp_if_nominal_safe:
            self.guess = self._guess_from_duals(rows, hard, u0, u1)
        return self._solved(rows, hard, resid, u0, u1, zl[2:], iters, outer, retried)

    def _solved(self, rows: TickRows, hard: list, resid: list[float], u0: float, u1: float, slack_z: list[float],
                iters: int, outer: int, retried: bool, qp_called: bool = True) -> QPOutcome:
        active = frozenset(key for (key, _, _, _), r in zip(hard, resid) if r <= ACTIVE_TOL)
        slack, soft_active = [], []
        for j, (a0, a1, b, _, sn) in enumerate(rows.soft):
            sj = max(slack_z[j], 0.0, b - a0 * u0 - a1 * u1) if slack_z else 0.0
            slack.append(sj)
            soft_active.append((a0 * u0 + a1 * u1 + sj - b) <= ACTIVE_TOL * sn)
        return QPOutcome("solved", (u0, u1), active, soft_active, slack, iters, outer, retried, qp_called, "", 0.0, "")

    def _nominal_if_optimal(self, rows: TickRows, hard: list, u_nom: tuple[float, float],
                            box: tuple[float, float, float, float]) -> QPOutcome | None:
        """u = u_nominal when it is feasible with zero slack (then it is the QP's optimum)."""
        un0, un1 = u_nom
        lo0, lo1, hi0, hi1 = box
        if not (lo0 <= un0 <= hi0 and lo1 <= un1 <= hi1):
            return None
        tight = self.params.row_tighten
        resid = []
        for _, c0, c1, bn in hard:
            r = c0 * un0 + c1 * un1 - bn
            if r < tight:
                return None
            resid.append(r)
        for a0, a1, b, _, _ in rows.soft:
            if a0 * un0 + a1 * un1 - b < 0.0:
                return None
        return self._solved(rows, hard, resid, un0, un1, [], 0, 0, False, qp_called=False)

    def _guess_from_duals(self, rows: TickRows, hard: list, u0: float, u1: float
                          ) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """The active set of ProxSuite's solution, as the next tick's guess for ``_closed_form``: hard rows (by
        key) and box faces with a nonzero multiplier, soft rows with a positive slack."""
        z = self._qp.results.z.tolist()
        m = self._C.shape[0]
        W = [key for (key, _, _, _), j in zip(hard, self._row_index) if z[j] < -_GUESS_Z]
        for c in range(2):
            zb = z[m + c]
            if zb < -_GUESS_Z:
                W.append(-1 - 2 * c)   # u_c >= lower_c
            elif zb > _GUESS_Z:
                W.append(-2 - 2 * c)   # u_c <= upper_c
        P = tuple(j for j, (a0, a1, b, _, _) in enumerate(rows.soft) if b - a0 * u0 - a1 * u1 > _GUESS_Z)
        return tuple(W), P

    def _closed_form(self, rows: TickRows, hard: list, u_nom: tuple[float, float],
                     box: tuple[float, float, float, float]) -> QPOutcome | None:
        """The QP's optimum in closed form when the previous tick's active set is still the optimal one.

        With the slacks eliminated (delta_i = max(0, b_i - a_i u) at the optimum), Eq. ``eq:main_qp_tv`` is
        min_u 1/2 ||u - u_smc||^2 + rho/2 sum_i max(0, b_i - a_i u)^2 over the hard rows and the box: strictly
        convex in u in R^2. For a guessed set W of active constraints (|W| <= 2: hard rows c u >= l, box
        faces) and P of soft rows with positive slack, the stationarity and W's equalities give u and the
        multipliers by 2x2 solves. If every multiplier is >= 0, every other constraint holds and P is
        consistent with u, u is a KKT point, hence THE optimum (to rounding). Otherwise None."""
        W, P = self.guess
        if len(W) > 2:
            return None
        prm = self.params
        rho, tight = prm.rho, prm.row_tighten
        lo0, lo1, hi0, hi1 = box
        un0, un1 = u_nom
        # M = I + rho sum_P a'a,  q = u_smc + rho sum_P b a:  gradient of the objective = M u - q
        m00 = m11 = 1.0
        m01 = 0.0
        q0, q1 = un0, un1
        soft = rows.soft
        for j in P:
            if j >= len(soft):
                return None
            a0, a1, b, _, _ = soft[j]
            m00 += rho * a0 * a0
            m01 += rho * a0 * a1
            m11 += rho * a1 * a1
            q0 += rho * b * a0
            q1 += rho * b * a1
        cons = []
        for key in W:
            if key >= 0:
                for i, c0, c1, bn in hard:
                    if i == key:
                        cons.append((c0, c1, bn + tight))
                        break
                else:
                    return None  # that row is off now
            else:
                cons.append(_BOX_FACES[key](lo0, lo1, hi0, hi1))
        det = m00 * m11 - m01 * m01
        i00, i01, i11 = m11 / det, -m01 / det, m00 / det
        w0, w1 = i00 * q0 + i01 * q1, i01 * q0 + i11 * q1  # M^-1 q: the optimum without constraints
        if not cons:
            u0, u1 = w0, w1
        elif len(cons) == 1:
            c0, c1, L = cons[0]
            v0, v1 = i00 * c0 + i01 * c1, i01 * c0 + i11 * c1  # M^-1 c
            den = c0 * v0 + c1 * v1
            if not den > 1e-12:
                return None
            lam = (L - c0 * w0 - c1 * w1) / den
            if lam < -_KKT_TOL:
                return None
            u0, u1 = w0 + lam * v0, w1 + lam * v1
        else:
            (c0, c1, L0), (d0, d1, L1) = cons
            det2 = c0 * d1 - c1 * d0
            if not abs(det2) > 1e-9:
                return None
            u0, u1 = (L0 * d1 - c1 * L1) / det2, (c0 * L1 - d0 * L0) / det2
            r0, r1 = m00 * u0 + m01 * u1 - q0, m01 * u0 + m11 * u1 - q1  # = lam0 c + lam1 d
            if (r0 * d1 - d0 * r1) / det2 < -_KKT_TOL or (c0 * r1 - c1 * r0) / det2 < -_KKT_TOL:
                return None
        if not (lo0 - _KKT_TOL <= u0 <= hi0 + _KKT_TOL and lo1 - _KKT_TOL <= u1 <= hi1 + _KKT_TOL):
            return None
        u0 = min(max(u0, lo0), hi0)
        u1 = min(max(u1, lo1), hi1)
        resid = [c0 * u0 + c1 * u1 - bn for (_, c0, c1, bn) in hard]
        for r in resid:
            if r < tight - _KKT_TOL:
                return None
        slack_z = []
        for j, (a0, a1, b, _, _) in enumerate(soft):
            d = b - a0 * u0 - a1 * u1
            if (d < -_KKT_TOL) if j in P else (d > _KKT_TOL):
                return None
            slack_z.append(max(d, 0.0))
        return self._solved(rows, hard, resid, u0, u1, slack_z, 0, 0, False)

    def _infeasible(self, rows: TickRows, hard: list, u_nom: tuple[float, float],
                    box: tuple[float, float, float, float], status: str, iters: int, outer: int, retried: bool,
                    proved: bool = False, urgency: Callable[[], NDArray[np.float64]] | None = None) -> QPOutcome:
        """No verified QP solution: the least-violation input, else u None (the caller brakes). Obstacle rows
        are weighted by ``urgency`` (soonest contact violated least); fence rows by the largest obstacle factor,
        so a wall is never given up for an obstacle that is not about to be touched."""
        prm = self.params
        self.guess = NO_GUESS
        lo0, lo1, hi0, hi1 = box
        reason = self._reason(rows, box) if proved else status.removeprefix("fallback_")
        if prm.least_violation and hard:
            scale = None
            if urgency is not None and rows.obstacle:
                factor = urgency()
                top = max(float(factor[key]) for key, _, _, _ in rows.obstacle)
                scale = [float(factor[key]) if key < FENCE_KEY else top for key, _, _, _ in hard]
            solved, (u0, u1), sigma, it, it_ext = self._lv.solve(
                u_nom, [(c0, c1, bn) for _, c0, c1, bn in hard], lo0, lo1, hi0, hi1, proved_infeasible=proved,
                scale=scale)
            iters += it
            outer += it_ext
            if solved:
                active = frozenset(key for key, c0, c1, bn in hard if c0 * u0 + c1 * u1 - bn <= ACTIVE_TOL)
                slack = [max(0.0, b - a0 * u0 - a1 * u1) for (a0, a1, b, _, _) in rows.soft]
                return QPOutcome(status, (u0, u1), active, [False] * len(rows.soft), slack, iters, outer, retried,
                                 True, "least_violation", max(sigma), reason)
        return QPOutcome(status, None, frozenset(), [False] * len(rows.soft), [0.0] * len(rows.soft), iters, outer,
                         retried, iters > 0 or outer > 0, "", 0.0, reason)

    def _reason(self, rows: TickRows, box: tuple[float, float, float, float]) -> str:
        """Which hard rows conflict (exact 2-D tests): "obstacle", "fence" or "obstacle+fence" infeasible."""
        lo0, lo1, hi0, hi1 = box
        tight = self.params.row_tighten
        ob = [(c0, c1, bn + tight) for _, c0, c1, bn in rows.obstacle]
        fe = [(c0, c1, bn + tight) for _, c0, c1, bn in rows.fence]
        if not fe:
            return "infeasible: obstacle rows"
        if not ob:
            return "infeasible: fence rows"
        ob_ok, fe_ok = hard_rows_feasible(ob, lo0, lo1, hi0, hi1), hard_rows_feasible(fe, lo0, lo1, hi0, hi1)
        if ob_ok and fe_ok:
            return "infeasible: fence and obstacle rows together"
        return "infeasible: " + " and ".join(n for n, ok in (("obstacle rows", ob_ok), ("fence rows", fe_ok)) if not ok)
