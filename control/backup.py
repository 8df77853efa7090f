"""Backup-maneuver verification ("gatekeeper") for the rovers: a horizon check on top of the C3BF-QP.

Why (measured in tests/test_monte_carlo.py): with the state limits the F1Tenth really has (v >= v_min,
|delta3| <= delta3_max, enforced as a hard per-tick input box, see control.state_limits) the C3BF-QP of
Eq. ``eq:main_qp_tv`` is myopic. The cheapest way to turn the relative velocity out of the collision cone
(Eq. ``eqn:c3bf``) is usually to brake; a car cannot brake below v_min, so against an obstacle that keeps
coming (circular motion, Assumption ``ass:obstacle_motion``) it slows down in front of it, the QP turns
infeasible, and no input within the limits avoids contact any more. 28 of 200 episodes collided that way,
although from their initial state a single constant maneuver (e.g. full throttle straight ahead) stays
clear: the encounters are avoidable, the one-step filter just does not look ahead. The paper's Theorem
``thm:main_tv`` assumes the QP stays feasible under the input box, which is exactly what fails here.

What this module does (the "gatekeeper" pattern of backup-set safety filters): a small family of backup
maneuvers (steer / turn hard left, straight or hard right for a duration, then straight, with full
acceleration, constant speed or full braking down to v_min) is rolled out over a horizon with the vehicle's
kinematics and the obstacles' own motion model (constant velocity or circle, from their p, v, a). At each
tick the filter's input u* is accepted if, after applying it for one control period, at least one backup
maneuver keeps the true clearance >= ``clearance_m`` over the whole horizon (plus a straight-line tail) and,
with a geofence (control.geofence), keeps the robot disk >= ``clearance_m`` inside the keep-in region and
outside every keep-out polygon. Otherwise the safest backup from the current state (or the continuation of
the one executing) is applied instead. If the predictions were exact, the backup validated at tick k is
still valid at tick k+1, so the filter always has a safe continuation (the usual gatekeeper induction);
disturbance and sampling errors are covered by ``clearance_m`` (> 0) and by re-planning every tick.

Implementation: compiled loops (control.jit). Each plan's path is sampled at fixed times (the control
period, then ``dt_s`` steps to the horizon, then the tail); between samples the relative position to each
obstacle is taken as a straight segment and its closest approach is exact on that segment. The arithmetic
is that of the numpy rollout it replaces (same samples, same formulas, same order), so the decisions are
the same (tests/test_backup_decisions.py checks every Monte Carlo tick against a frozen copy of it);
it costs a few microseconds per plan instead of ~100 numpy calls.

Pure math, ENU, SI, no state except what ``Gatekeeper`` keeps between ticks (the committed plan).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from control.jit import kernel

Array = NDArray[np.float64]
_NO_FENCE = np.zeros((0, 3))
_NO_OFFSETS = np.zeros(1, np.int64)


@dataclass(frozen=True)
class BackupParams:
    """horizon_s: maneuver horizon (0 disables the check); tail_s: straight-line continuation checked after it;
    dt_s / tail_dt_s: sample steps (the clearance is exact along straight segments between samples);
    clearance_m: the predicted true clearance a plan must keep (to obstacles and to the geofence);
    durations_s: turn durations of the family; range_m: obstacles whose true clearance is larger are not
    checked (they cost a rollout every tick, and a trap only forms near an obstacle: in the Monte Carlo every
    decision is the same for any range >= 1 m, with 0.6 m collisions come back); they are also skipped when
    they cannot come within clearance_m over the checked span at the vehicle's top speed."""

    horizon_s: float = 3.0
    tail_s: float = 3.0
    dt_s: float = 0.05
    tail_dt_s: float = 0.2
    clearance_m: float = 0.10
    durations_s: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0)
    range_m: float = 2.0

    def __post_init__(self) -> None:
        for name in ("horizon_s", "tail_s", "clearance_m", "range_m"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val >= 0):
                raise ValueError(f"BackupParams.{name} must be finite and >= 0, got {val!r}")
        for name in ("dt_s", "tail_dt_s"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"BackupParams.{name} must be finite and > 0, got {val!r}")
        if not self.durations_s or not all(math.isfinite(d) and d > 0 for d in self.durations_s):
            raise ValueError(f"BackupParams.durations_s must be positive durations, got {self.durations_s!r}")


def maneuver_family(turn_max: float, accel_max: float, durations_s: tuple[float, ...]) -> Array:
    """(K, 3) rows [turn target, turn duration s, acceleration]: straight, or +-turn_max for each duration,
    each with acceleration +accel_max, 0, -accel_max (the speed saturates at its limits).

    turn target: the steering angle delta3 (Ackermann) or the turn rate theta_dot (diff drive)."""
    rows = []
    for acc in (accel_max, 0.0, -accel_max):
        rows.append((0.0, 0.0, acc))
        for sgn in (-1.0, 1.0):
            for tau in durations_s:
                rows.append((sgn * turn_max, tau, acc))
    return np.array(rows, float)


@dataclass(frozen=True)
class RoverLimits:
    """What the rollouts need: speed range, acceleration, turn limit (steer angle or turn rate), steering rate."""

    v_min: float
    v_max: float
    accel_max: float
    turn_max: float
    steer_rate_max: float = math.inf


class BackupDecision(NamedTuple):
    """One tick's decision. u: the input to apply; clearance_m: predicted min true obstacle clearance of the plan
    that justifies u (+inf when no obstacle was within reach); override: u is a backup input, not the given one;
    valid: that plan meets every requirement (obstacle and fence clearance); fence_m: its predicted min
    clearance of the robot disk to the geofence (+inf without one); committed: index in the family of the
    backup validated last (the next tick's first candidate); plan: the backup being executed
    [turn target, remaining turn s, acceleration], or None."""

    u: Array
    clearance_m: float
    override: bool
    valid: bool
    fence_m: float
    committed: int
    plan: Array | None


# ---------------------------------------------------------------------------------------------- kernels


@kernel
def _predict(pva: Array, t: Array) -> NDArray[np.complex128]:
    """Obstacle positions (M, N) as x + i y at times t (see predict_obstacles). The two branches keep the
    operation order of the numpy implementation they replace (vectorized for M > 3, a loop otherwise)."""
    m, n = pva.shape[0], t.shape[0]
    out = np.empty((m, n), np.complex128)
    for j in range(m):
        px, py, vx, vy, ax, ay = pva[j, 0, 0], pva[j, 0, 1], pva[j, 1, 0], pva[j, 1, 1], pva[j, 2, 0], pva[j, 2, 1]
        nv2 = vx * vx + vy * vy
        w = (vx * ay - vy * ax) / nv2 if nv2 > 1e-12 else 0.0
        p = complex(px, py)
        if abs(w) >= 1e-3:
            c = complex(px + ax / (w * w), py + ay / (w * w))
            d = p - c
            for k in range(n):
                e = w * t[k]
                out[j, k] = d * complex(math.cos(e), math.sin(e)) + c
        elif m > 3:
            v, ha = complex(vx, vy), complex(0.5 * ax, 0.5 * ay)
            for k in range(n):
                tk = t[k]
                out[j, k] = p + v * tk + ha * (tk * tk)
        else:
            v, a = complex(vx, vy), complex(ax, ay)
            acc = ax != 0.0 or ay != 0.0
            for k in range(n):
                tk = t[k]
                z = v * tk + p
                if acc:
                    z += a * (0.5 * tk * tk)
                out[j, k] = z
    return out


@kernel
def _relevant(px: float, py: float, pva: Array, radius_m: Array, R: float, range_m: float, clearance_m: float,
              v_max: float, span: float, out: NDArray[np.intp]) -> int:
    """Writes the indices of the obstacles Gatekeeper.relevant keeps into out; returns how many."""
    k = 0
    for j in range(pva.shape[0]):
        d = math.hypot(pva[j, 0, 0] - px, pva[j, 0, 1] - py) - radius_m[j] - R
        reach = (clearance_m + (v_max + math.hypot(pva[j, 1, 0], pva[j, 1, 1])) * span
                 + 0.5 * math.hypot(pva[j, 2, 0], pva[j, 2, 1]) * span * span)
        if d <= range_m and d <= reach:
            out[k] = j
            k += 1
    return k


@kernel
def _segment_clearance(P: NDArray[np.complex128], O: NDArray[np.complex128], r: Array, use: NDArray[np.bool_],
                       out: Array) -> None:
    """out[k] = min over obstacles j with use[j] and over segments of the closest approach of P[k] - O[j],
    less r[j] (+inf if no obstacle is used)."""
    K, N = P.shape
    M = O.shape[0]
    for k in range(K):
        best = math.inf
        for j in range(M):
            if not use[j]:
                continue
            d2min = math.inf
            q0r = P[k, 0].real - O[j, 0].real
            q0i = P[k, 0].imag - O[j, 0].imag
            for i in range(N - 1):
                q1r = P[k, i + 1].real - O[j, i + 1].real
                q1i = P[k, i + 1].imag - O[j, i + 1].imag
                dr, di = q1r - q0r, q1i - q0i
                dd = dr * dr + di * di
                s = -(q0r * dr + q0i * di)
                if dd > 0.0:
                    s = s / dd
                s = min(max(s, 0.0), 1.0)
                cr, ci = q0r + s * dr, q0i + s * di
                d2 = cr * cr + ci * ci
                if d2 < d2min:
                    d2min = d2
                q0r, q0i = q1r, q1i
            c = math.sqrt(d2min) - r[j]
            if c < best:
                best = c
        out[k] = best


@kernel
def _near_obstacles(P: NDArray[np.complex128], p0: complex, O_far: Array, use: NDArray[np.bool_]) -> int:
    """use[j] = obstacle j can matter to some plan (see Gatekeeper._clear); returns how many can."""
    K, N = P.shape
    M = O_far.shape[0]
    reach = np.empty(N)
    for i in range(N):
        m = 0.0
        for k in range(K):
            d = abs(P[k, i] - p0)
            if d > m or k == 0:
                m = d
        reach[i] = m
    cnt = 0
    for j in range(M):
        near = False
        for i in range(N):
            if O_far[j, i] <= reach[i]:
                near = True
                break
        use[j] = near
        cnt += near
    return cnt


@kernel
def _rollout(P: NDArray[np.complex128], x: Array, u0: Array, man: Array, T: float, single: bool, t2: Array,
             half_dt: Array, tail_rel: Array, n: int, ackermann: bool, v_min: float, v_max: float,
             steer_rate: float, steer_max: float, kappa: float, l_r: float) -> None:
    """Rows of P (K, N): each plan k applies u0[k] for one period T, then the maneuver man[k], then a straight
    tail at its final velocity (see Gatekeeper.rollout). ``single``: the duration is rounded with tau / T (the
    one-plan check), else with tau * (1 / T) (the family), as the numpy implementation did."""
    K = man.shape[0]
    N = P.shape[1]
    v0, d30, th0 = x[3], (x[4] if ackermann else 0.0), x[2]
    p0 = complex(x[0], x[1])
    inv_T = 1.0 / T
    inv_lr = 1.0 / l_r if ackermann else 0.0
    v = np.empty(n)
    rate = np.empty(n)
    d2 = np.empty(n)
    psi = np.empty(n)
    for k in range(K):
        target, acc, u01, u02 = man[k, 0], man[k, 2], u0[k, 0], u0[k, 1]
        if single:
            tau = math.ceil(man[k, 1] / T - 1e-9) * T
        else:
            tau = math.ceil(man[k, 1] * inv_T - 1e-9) * T
        v1 = min(max(v0 + u01 * T, v_min), v_max)
        for i in range(n):
            vi = v1 + acc * t2[i]
            v[i] = min(max(vi, v_min), v_max)
        v[0] = v0
        if ackermann:
            r, sm = steer_rate, steer_max
            s1 = min(max(d30 + u02 * T, -sm), sm)
            ds = target - s1
            s_end = s1 + min(max(ds, -r * tau), r * tau)
            st_prev, sin_d2, d2_prev = math.nan, 0.0, 0.0
            for i in range(n):
                rt = r * t2[i]
                if t2[i] < tau:
                    st = min(max(ds, -rt), rt) + s1
                else:
                    rb = max(rt - r * tau, 0.0)
                    st = min(max(-s_end, -rb), rb) + s_end
                if i == 0:
                    st = d30
                if st != st_prev:   # the steering angle is constant between its ramps: same values, fewer calls
                    kt = math.tan(st) * kappa
                    sin_d2 = kt / math.sqrt(1.0 + kt * kt)
                    d2_prev = math.atan(kt)
                    st_prev = st
                rate[i] = sin_d2 * v[i]
                d2[i] = d2_prev
            psi[0] = 0.0
            cum = 0.0
            for i in range(n - 1):
                inc = rate[i + 1] + rate[i]
                inc *= half_dt[i]
                inc *= inv_lr
                cum += inc
                psi[i + 1] = cum
            for i in range(n):
                psi[i] = (psi[i] + th0) + d2[i]
        else:
            psi[0] = 0.0
            cum = 0.0
            for i in range(n - 1):
                if i == 0:
                    inc = u02 * T
                else:
                    inc = min(max(tau - t2[i], 0.0), 2.0 * half_dt[i]) * target
                cum += inc
                psi[i + 1] = cum
            for i in range(n):
                psi[i] = psi[i] + th0
        P[k, 0] = p0
        cr, ci = 0.0, 0.0
        for i in range(n - 1):
            pm = (psi[i + 1] + psi[i]) * 0.5
            h = psi[i + 1] - psi[i]
            h *= h
            step = h * (-1.0 / 24.0 + h * (1.0 / 1920.0)) + 1.0
            step *= v[i + 1] + v[i]
            step *= half_dt[i]
            cr += step * math.cos(pm)
            ci += step * math.sin(pm)
            P[k, i + 1] = complex(cr, ci) + p0
        if N > n:
            vl = v[n - 1]
            er, ei = vl * math.cos(psi[n - 1]), vl * math.sin(psi[n - 1])
            last = P[k, n - 1]
            for i in range(N - n):
                P[k, n + i] = complex(er * tail_rel[i], ei * tail_rel[i]) + last


@kernel
def _fence_clearance(P: NDArray[np.complex128], keep_in: Array, keep_out: Array, offsets: NDArray[np.int64],
                     r: float, out: Array) -> None:
    """out[k]: a lower bound of the signed distance of the robot disk (radius r) to the geofence along the
    piecewise-linear path P[k]: inside the keep-in half-planes n.p <= b (exact: linear along a segment, so
    the minimum is at a sample) and outside every keep-out polygon (per segment, max over its edges of the
    smaller end value of n.p - b: each edge's value is linear along the segment)."""
    K, N = P.shape
    E = keep_in.shape[0]
    n_out = offsets.shape[0] - 1
    for k in range(K):
        best = math.inf
        for i in range(N):
            px, py = P[k, i].real, P[k, i].imag
            for e in range(E):
                d = keep_in[e, 2] - keep_in[e, 0] * px - keep_in[e, 1] * py
                if d < best:
                    best = d
        for q in range(n_out):
            for i in range(max(N - 1, 1)):
                j = min(i + 1, N - 1)
                ax, ay, bx, by = P[k, i].real, P[k, i].imag, P[k, j].real, P[k, j].imag
                sep = -math.inf
                for e in range(offsets[q], offsets[q + 1]):
                    nx, ny, b = keep_out[e, 0], keep_out[e, 1], keep_out[e, 2]
                    d = min(nx * ax + ny * ay - b, nx * bx + ny * by - b)
                    if d > sep:
                        sep = d
                if sep < best:
                    best = sep
        out[k] = best - r


@kernel
def _first_plan(x: Array, u0: Array, man: Array, T: float, t2: Array, half_dt: Array, tail_rel: Array, n: int,
                t_all: Array, ackermann: bool, lim: Array, pva: Array, radius_m: Array, R: float, range_m: float,
                clearance_m: float, span: float, slack_rate: float, keep_in: Array, keep_out: Array,
                offsets: NDArray[np.int64], fenced: bool, idx: NDArray[np.intp], O_out: NDArray[np.complex128],
                P: NDArray[np.complex128], res: Array) -> int:
    """Step 1 of Gatekeeper.check in one call: the relevant obstacles (written to idx), their predictions
    (O_out[:M]), the one-plan rollout (P), its obstacle clearance (res[0], with the far-obstacle pruning for
    M > 2) and fence clearance (res[1]). lim = [v_min, v_max, steer_rate, steer_max, kappa, l_r]. Returns M."""
    M = _relevant(x[0], x[1], pva, radius_m, R, range_m, clearance_m, lim[1], span, idx)
    res[0] = math.inf
    res[1] = math.inf
    if M == 0 and not fenced:
        return 0
    sub = np.empty((M, 3, 2))
    r = np.empty(M)
    vmax_obs = 0.0
    for j in range(M):
        sub[j] = pva[idx[j]]
        r[j] = radius_m[idx[j]] + R
        vo = abs(complex(sub[j, 1, 0], sub[j, 1, 1]))
        if vo > vmax_obs or j == 0:
            vmax_obs = vo
    O = _predict(sub, t_all)
    O_out[:M] = O
    _rollout(P, x, u0, man, T, True, t2, half_dt, tail_rel, n, ackermann, lim[0], lim[1], lim[2], lim[3], lim[4],
             lim[5])
    c = np.empty(1)
    if M:
        use = np.ones(M, np.bool_)
        if M > 2:
            p0 = complex(x[0], x[1])
            slack = clearance_m + slack_rate * (lim[1] + vmax_obs)
            O_far = np.empty((M, t_all.shape[0]))
            for j in range(M):
                for i in range(t_all.shape[0]):
                    O_far[j, i] = abs(O[j, i] - p0) - r[j] - slack
            if _near_obstacles(P, p0, O_far, use) == 0:
                c[0] = math.inf
            else:
                _segment_clearance(P, O, r, use, c)
        else:
            _segment_clearance(P, O, r, use, c)
        res[0] = c[0]
    if fenced:
        _fence_clearance(P, keep_in, keep_out, offsets, R, c)
        res[1] = c[0]
    return M


# ---------------------------------------------------------------------------------------------- public helpers


def predict_obstacles(pva: Array, t: Array) -> NDArray[np.complex128]:
    """Positions (M, N) as complex numbers x + i y of obstacles [p, v, a] (M, 3, 2) at times t (N,) under
    Assumption ``ass:obstacle_motion``: circular motion when the turn rate omega = (v x a) / |v|^2 has
    |omega| >= 1e-3 rad/s (centre p + a / omega^2: exact for uniform circular motion), otherwise constant
    acceleration p + v t + a t^2 / 2 (constant velocity when a = 0)."""
    return _predict(np.ascontiguousarray(pva, float), np.ascontiguousarray(t, float))


def min_clearance(P: NDArray[np.complex128], O: NDArray[np.complex128], r_comb: Array) -> Array:
    """(K,) min over obstacles and time of the centre distance minus r_comb, taken exactly along each straight
    segment between consecutive samples of the relative position. P (K, N), O (M, N) complex x + i y."""
    out = np.empty(P.shape[0])
    _segment_clearance(np.ascontiguousarray(P), np.ascontiguousarray(O), np.asarray(r_comb, float),
                       np.ones(O.shape[0], np.bool_), out)
    return out


class Gatekeeper:
    """Backup-maneuver verification for one rover (Ackermann kinematic bicycle or diff drive), see module doc.

    ``check(x, u, T, lo, hi, pva, radius_m)`` returns a BackupDecision. ``lo``/``hi`` is this tick's input box,
    which also bounds every backup input. ``fence``: the keep-in half-planes (E, 3) rows [n_x, n_y, b]
    meaning n.p <= b, and the keep-out polygons' edges (F, 3) with offsets (Q + 1,) into them, as
    control.geofence.Geofence.halfplanes gives them; None: no fence.
    """

    def __init__(self, kind: str, limits: RoverLimits, params: BackupParams, robot_radius_m: float,
                 l_r_m: float = 0.0, kappa: float = 0.0,
                 fence: tuple[Array, Array, NDArray[np.int64]] | None = None) -> None:
        if kind not in ("ackermann", "diffdrive"):
            raise ValueError(f"Gatekeeper is for the rovers, got kind {kind!r}")
        if kind == "ackermann" and not (l_r_m > 0 and kappa > 0):
            raise ValueError("an Ackermann Gatekeeper needs l_r_m > 0 and kappa > 0")
        self.kind, self.lim, self.params, self.robot_radius_m = kind, limits, params, float(robot_radius_m)
        self.l_r_m, self.kappa = float(l_r_m), float(kappa)
        self.family = maneuver_family(limits.turn_max, limits.accel_max, params.durations_s)
        if fence is None:
            self._fence: tuple[Array, Array, NDArray[np.int64]] | None = None
        else:
            ki, ko, off = fence
            self._fence = (np.ascontiguousarray(ki, float).reshape(-1, 3), np.ascontiguousarray(ko, float).reshape(-1, 3),
                           np.ascontiguousarray(off, np.int64))
            if not (self._fence[0].shape[0] or self._fence[2].shape[0] > 1):
                self._fence = None
        self._lim = np.array([limits.v_min, limits.v_max, limits.steer_rate_max, limits.turn_max, self.kappa, self.l_r_m])
        self._ki, self._ko, self._off = self._fence if self._fence is not None else (_NO_FENCE, _NO_FENCE, _NO_OFFSETS)
        self._res = np.empty(2)
        self._idx = np.empty(0, np.intp)
        self._O = np.empty((0, 0), np.complex128)
        self._T = math.nan
        self.reset()

    def reset(self) -> None:
        self._committed = 0           # index of the backup validated last (checked first: the cheap common case)
        self._plan: Array | None = None  # the backup being executed: [turn target, remaining turn s, accel]

    @property
    def executing(self) -> bool:
        """A backup maneuver was applied at the last check (and not yet released by an accepted input)."""
        return self._plan is not None

    def warm_up(self, x: Array, T: float, lo: Array, hi: Array) -> None:
        """Run both steps of the check once (compiles or loads the kernels), then forget it (see
        control.safety.SafetyFilter._warm_up)."""
        pva = np.array([[[x[0] + 0.5, x[1]], [0.0, 0.0], [0.0, 0.0]], [[x[0] + 0.5, x[1] + 0.3], [0.0, 0.0], [0.0, 0.0]],
                        [[x[0] + 0.5, x[1] - 0.3], [0.0, 0.0], [0.0, 0.0]]])
        for _ in range(2):
            self.check(x, np.asarray(hi, float), T, lo, hi, pva, np.full(3, 0.2))
        self.reset()

    @property
    def state(self) -> tuple[int, Array | None]:
        """(committed family index, executing plan or None): everything the next decision depends on."""
        return self._committed, (None if self._plan is None else self._plan.copy())

    def _prepare(self, T: float) -> None:
        """The sample grid for control period T (cached): [0, T, T + dt, ..., >= horizon] then the tail."""
        if self._T == T:
            return
        p = self.params
        n = max(1, math.ceil((p.horizon_s - T) / p.dt_s - 1e-9))
        t = np.concatenate([[0.0, T], T + p.dt_s * np.arange(1, n + 1)])
        m = math.ceil(p.tail_s / p.tail_dt_s - 1e-9) if p.tail_s > 0 else 0
        tail = t[-1] + p.tail_dt_s * np.arange(1, m + 1)
        self._T, self._t, self._t_all = T, t, np.concatenate([t, tail])
        self._t2 = np.maximum(t - T, 0.0)                         # time since the end of the current tick
        self._half_dt = 0.5 * np.diff(t)
        self._tail_rel = tail - t[-1]
        self._n = t.shape[0]
        self._P1 = np.empty((1, self._t_all.shape[0]), np.complex128)
        self._O = np.empty((self._O.shape[0], self._t_all.shape[0]), np.complex128)

    @staticmethod
    def continuation(man: Array, T: float) -> Array:
        """What is left of maneuvers (K, 3) after their first control period: the turn shortened by T. A
        maneuver started now is u0 = first_input(man) for this tick, then continuation(man) from T on; the
        executing plan is advanced the same way every tick, so the rollout and the execution agree."""
        out = man.copy()
        out[:, 1] = np.maximum(out[:, 1] - T, 0.0)
        return out

    def first_input(self, x: Array, man: Array, T: float, lo: Array, hi: Array) -> Array:
        """(K, 2) the input each maneuver applies during the current control period (within the box)."""
        u1 = np.clip(man[:, 2], lo[0], hi[0])
        target = np.where(man[:, 1] > 1e-9, man[:, 0], 0.0)  # (the remaining turn is a sum of -T steps)
        if self.kind == "ackermann":
            u2 = np.clip((target - float(x[4])) / T, lo[1], hi[1])
        else:
            u2 = np.clip(target, lo[1], hi[1])
        return np.stack([u1, u2], -1)

    def rollout(self, x: Array, u0: Array, man: Array, T: float) -> tuple[NDArray[np.complex128], Array]:
        """Positions (K, N) as complex x + i y and their times (N,): u0 (K, 2) for one control period, then the
        maneuver (K, 3), then a straight-line tail at the final velocity. Kinematics of Eq. ``eqn: ackermann
        drive`` (slip angle delta2 = atan(kappa tan delta3), heading rate v sin(delta2) / l_r, course
        delta1 + delta2) or of the unicycle, speed saturated at [v_min, v_max], steering ramped at the
        steering-rate limit; integrated per sample step with the exact arc of a linearly varying course at the
        mean speed (the diff drive's piecewise-constant turn rate exactly, the Ackermann's heading rate by the
        trapezoid rule)."""
        self._prepare(T)
        x = np.ascontiguousarray(x, float)
        u0 = np.ascontiguousarray(u0, float).reshape(-1, 2)
        man = np.ascontiguousarray(man, float).reshape(-1, 3)
        P = np.empty((man.shape[0], self._t_all.shape[0]), np.complex128)
        self._roll(P, x, u0, man, T, man.shape[0] == 1)
        return P, self._t_all

    def _roll(self, P: NDArray[np.complex128], x: Array, u0: Array, man: Array, T: float, single: bool) -> None:
        lim = self.lim
        _rollout(P, x, u0, man, T, single, self._t2, self._half_dt, self._tail_rel, self._n,
                 self.kind == "ackermann", lim.v_min, lim.v_max, lim.steer_rate_max, lim.turn_max, self.kappa,
                 self.l_r_m)

    def clearance(self, x: Array, u0: Array, man: Array, T: float, pva: Array, radius_m: Array) -> Array:
        """(K,) predicted min true clearance of each (u0, maneuver) plan against the obstacles."""
        P, t = self.rollout(x, u0, man, T)
        return min_clearance(P, predict_obstacles(pva, t), radius_m + self.robot_radius_m)

    def relevant(self, x: Array, pva: Array, radius_m: Array) -> NDArray[np.intp]:
        """Obstacles within range_m of true clearance that could come within clearance_m of the robot during
        the checked span (robot at its top speed, obstacle at its speed and acceleration)."""
        p = self.params
        out = np.empty(pva.shape[0], np.intp)
        k = _relevant(float(x[0]), float(x[1]), pva, radius_m, self.robot_radius_m, p.range_m, p.clearance_m,
                      self.lim.v_max, p.horizon_s + p.tail_s, out)
        return out[:k]

    def far_margin(self, pva: Array, O: NDArray[np.complex128], r: Array, p0: complex) -> Array:
        """(M, N) how far each predicted obstacle sample is from p0 beyond what can matter (see _clear): its
        distance from p0 minus r, the required clearance and the largest relative motion over half a sample
        step (top speed plus the obstacle's speed)."""
        p = self.params
        slack = p.clearance_m + 0.5 * max(p.dt_s, p.tail_dt_s) * (
            self.lim.v_max + float(np.abs(pva[:, 1, 0] + 1j * pva[:, 1, 1]).max()))
        return np.abs(O - p0) - r[:, None] - slack

    @staticmethod
    def _clear(P: NDArray[np.complex128], p0: complex, O: NDArray[np.complex128], O_far: Array, r: Array) -> Array:
        """min_clearance of the plans P (K, N) against the obstacles that can matter to them: obstacle j is
        left out when at every sample its distance from p0, less r_j, the required clearance and the largest
        relative motion over half a sample step (O_far), exceeds the farthest any plan has got from p0 by then;
        then every plan keeps more than the required clearance from it, so no decision changes (+inf if no
        obstacle is left)."""
        use = np.empty(O.shape[0], np.bool_)
        out = np.empty(P.shape[0])
        if _near_obstacles(P, p0, O_far, use) == 0:
            out[:] = math.inf
        else:
            _segment_clearance(P, O, r, use, out)
        return out

    def _fence_m(self, P: NDArray[np.complex128]) -> Array | None:
        if self._fence is None:
            return None
        out = np.empty(P.shape[0])
        ki, ko, off = self._fence
        _fence_clearance(P, ki, ko, off, self.robot_radius_m, out)
        return out

    def _score(self, c: Array, f: Array | None) -> Array:
        """What a plan is ranked by: its obstacle clearance alone without a fence (so the ranking is exactly
        the obstacle check's), else its worst margin over both requirements."""
        if f is None:
            return c
        cm = self.params.clearance_m
        return np.minimum(c - cm, f - cm)

    def _ok(self, score: float) -> bool:
        return score >= (0.0 if self._fence is not None else self.params.clearance_m)

    def check(self, x: Array, u: Array, T: float, lo: Array, hi: Array, pva: Array, radius_m: Array
              ) -> BackupDecision:
        """The gatekeeper decision for one tick (see class doc)."""
        p = self.params
        u = np.asarray(u, float)
        fenced = self._fence is not None
        nobs = pva.shape[0]
        if p.horizon_s <= 0.0 or (nobs == 0 and not fenced):
            self._plan = None
            return BackupDecision(u, math.inf, False, True, math.inf, self._committed, None)
        self._prepare(T)
        if self._idx.shape[0] < nobs:
            self._idx = np.empty(nobs, np.intp)
            self._O = np.empty((nobs, self._t_all.shape[0]), np.complex128)
        x = np.ascontiguousarray(x, float)
        u0 = u.reshape(1, 2)
        fam = self.family
        b = self._committed
        P1, res = self._P1, self._res
        # 1. u now, then the backup validated last tick (the common case: one rollout, one or two obstacles)
        M = _first_plan(x, u0, fam[b:b + 1], T, self._t2, self._half_dt, self._tail_rel, self._n, self._t_all,
                        self.kind == "ackermann", self._lim, np.ascontiguousarray(pva, float), radius_m,
                        self.robot_radius_m, p.range_m, p.clearance_m, p.horizon_s + p.tail_s,
                        0.5 * max(p.dt_s, p.tail_dt_s), self._ki, self._ko, self._off, fenced, self._idx, self._O, P1,
                        res)
        if M == 0 and not fenced:
            self._plan = None
            return BackupDecision(u, math.inf, False, True, math.inf, self._committed, None)
        c0, f0 = float(res[0]), float(res[1])
        if (min(c0 - p.clearance_m, f0 - p.clearance_m) >= 0.0) if fenced else c0 >= p.clearance_m:
            self._plan = None
            return BackupDecision(u, c0, False, True, f0, self._committed, None)
        return self._all_plans(x, u0, T, lo, hi, pva[self._idx[:M]], radius_m[self._idx[:M]], self._O[:M])

    def _all_plans(self, x: Array, u0: Array, T: float, lo: Array, hi: Array, pva: Array, radius_m: Array,
                   O: NDArray[np.complex128]) -> BackupDecision:
        """Steps 2 and 3 of the check: u now, then any backup; and (used if none) the backups from now, or the
        continuation of the one executing: one rollout for both (2 alone rarely succeeds once 1 failed)."""
        fam = self.family
        r = radius_m + self.robot_radius_m
        p0 = complex(float(x[0]), float(x[1]))
        M = O.shape[0]
        K = fam.shape[0]
        cand = fam if self._plan is None else np.vstack([self._plan[None, :], fam])
        u0s = self.first_input(x, cand, T, lo, hi)
        nxt = self.continuation(cand, T)
        P = np.empty((K + cand.shape[0], self._t_all.shape[0]), np.complex128)
        self._roll(P, x, np.ascontiguousarray(np.vstack([np.repeat(u0, K, 0), u0s])), np.vstack([fam, nxt]), T,
                   False)
        if M:
            c = self._clear(P, p0, O, self.far_margin(pva, O, r, p0), r)
        else:
            c = np.full(P.shape[0], math.inf)
        f = self._fence_m(P)
        s = self._score(c, f)
        k = int(np.argmax(s[:K]))
        if self._ok(float(s[k])):
            self._committed, self._plan = k, None
            return BackupDecision(u0[0], float(c[k]), False, True, math.inf if f is None else float(f[k]), k, None)
        s = s[K:]
        k = int(np.argmax(s))
        self._plan = nxt[k].copy()
        if k >= cand.shape[0] - K:
            self._committed = k - (cand.shape[0] - K)
        return BackupDecision(u0s[k].copy(), float(c[K + k]), True, self._ok(float(s[k])),
                              math.inf if f is None else float(f[K + k]), self._committed, self._plan.copy())
