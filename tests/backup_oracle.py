"""FROZEN REFERENCE (test oracle, not product code): the backup-maneuver check exactly as it was before the
compiled rewrite of control.backup, kept verbatim below this note so that tests/test_backup_decisions.py can
compare the new check's decision (accept / replace, and the chosen plan) with the old one on every tick of
the Monte Carlo, generated on the fly. Do not edit the code below; it is the definition of "today's check".

Original module docstring follows.

Backup-maneuver verification ("gatekeeper") for the rovers: a horizon check on top of the C3BF-QP.

Why (measured in tests/test_monte_carlo.py): with the state limits the F1Tenth really has (v >= v_min,
|delta3| <= delta3_max, enforced as a hard per-tick input box, see control.hard_limits) the C3BF-QP of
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
maneuver keeps the true clearance >= ``clearance_m`` over the whole horizon (plus a straight-line tail).
Otherwise the safest backup from the current state (or the continuation of the one already executing) is
applied instead. If the predictions were exact, the backup validated at tick k is still valid at tick k+1,
so the filter always has a collision-free continuation (the usual gatekeeper induction); disturbance and
sampling errors are covered by ``clearance_m`` (> 0) and by re-planning every tick.

Pure numpy, ENU, SI, no state except what ``Gatekeeper`` keeps between ticks (the committed plan).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class BackupParams:
    """horizon_s: maneuver horizon (0 disables the check); tail_s: straight-line continuation checked after it;
    dt_s / tail_dt_s: sample steps (the clearance is exact along straight segments between samples);
    clearance_m: the predicted true clearance a plan must keep; durations_s: turn durations of the family;
    range_m: obstacles whose true clearance is larger are not checked (they cost a rollout every tick, and a
    trap only forms near an obstacle: in the Monte Carlo every decision is the same for any range >= 1 m,
    with 0.6 m collisions come back); they are also skipped when they cannot come within clearance_m over
    the checked span at the vehicle's top speed."""

    horizon_s: float = 3.0
    tail_s: float = 3.0
    dt_s: float = 0.05
    tail_dt_s: float = 0.2
    clearance_m: float = 0.05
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


def predict_obstacles(pva: Array, t: Array) -> NDArray[np.complex128]:
    """Positions (M, N) as complex numbers x + i y of obstacles [p, v, a] (M, 3, 2) at times t (N,) under
    Assumption ``ass:obstacle_motion``: circular motion when the turn rate omega = (v x a) / |v|^2 has
    |omega| >= 1e-3 rad/s (centre p + a / omega^2: exact for uniform circular motion), otherwise constant
    acceleration p + v t + a t^2 / 2 (constant velocity when a = 0)."""
    m = pva.shape[0]
    if m > 3:   # vectorized (few obstacles: the loop below makes fewer numpy calls)
        p = pva[:, 0, 0] + 1j * pva[:, 0, 1]
        v = pva[:, 1, 0] + 1j * pva[:, 1, 1]
        a = pva[:, 2, 0] + 1j * pva[:, 2, 1]
        nv2 = (v * v.conj()).real
        w = np.zeros(m)
        np.divide((v.conj() * a).imag, nv2, out=w, where=nv2 > 1e-12)
        circ = np.abs(w) >= 1e-3
        ws = np.where(circ, w, 1.0)
        c = p + a / (ws * ws)
        tt = t[None, :]
        out = np.where(circ[:, None], c[:, None] + (p - c)[:, None] * np.exp(1j * ws[:, None] * tt),
                       p[:, None] + v[:, None] * tt + (0.5 * a)[:, None] * (tt * tt))
        return out
    out = np.empty((m, t.shape[0]), complex)
    half_t2 = None
    for j, ((px, py), (vx, vy), (ax, ay)) in enumerate(pva.tolist()):
        nv2 = vx * vx + vy * vy
        w = (vx * ay - vy * ax) / nv2 if nv2 > 1e-12 else 0.0
        if abs(w) >= 1e-3:
            c = complex(px + ax / (w * w), py + ay / (w * w))
            np.multiply(complex(px, py) - c, np.exp((1j * w) * t), out=out[j])
            out[j] += c
        else:
            if half_t2 is None:
                half_t2 = 0.5 * t * t
            np.multiply(complex(vx, vy), t, out=out[j])
            out[j] += complex(px, py)
            if ax or ay:
                out[j] += complex(ax, ay) * half_t2
    return out


def min_clearance(P: NDArray[np.complex128], O: NDArray[np.complex128], r_comb: Array) -> Array:
    """(K,) min over obstacles and time of the centre distance minus r_comb, taken exactly along each straight
    segment between consecutive samples of the relative position. P (K, N), O (M, N) complex x + i y."""
    q = P[:, None, :] - O[None, :, :]          # (K, M, N)
    q0 = q[..., :-1]
    dq = q[..., 1:] - q0
    dd = dq.real * dq.real
    dd += dq.imag * dq.imag
    s = q0.real * dq.real
    s += q0.imag * dq.imag
    np.negative(s, out=s)
    np.divide(s, dd, out=s, where=dd > 0.0)
    np.clip(s, 0.0, 1.0, out=s)
    c = q0 + s * dq
    d2 = c.real * c.real
    d2 += c.imag * c.imag
    return (np.sqrt(d2.min(axis=-1)) - r_comb[None, :]).min(axis=-1)


@dataclass(frozen=True)
class RoverLimits:
    """What the rollouts need: speed range, acceleration, turn limit (steer angle or turn rate), steering rate."""

    v_min: float
    v_max: float
    accel_max: float
    turn_max: float
    steer_rate_max: float = math.inf


class Gatekeeper:
    """Backup-maneuver verification for one rover (Ackermann kinematic bicycle or diff drive), see module doc.

    ``check(x, u, T, lo, hi, pva, radius_m)`` returns (u to apply, predicted min clearance of the plan that
    justifies it, True if u is a backup input instead of the given u). ``lo``/``hi`` is this tick's input
    box, which also bounds every backup input.
    """

    def __init__(self, kind: str, limits: RoverLimits, params: BackupParams, robot_radius_m: float,
                 l_r_m: float = 0.0, kappa: float = 0.0) -> None:
        if kind not in ("ackermann", "diffdrive"):
            raise ValueError(f"Gatekeeper is for the rovers, got kind {kind!r}")
        if kind == "ackermann" and not (l_r_m > 0 and kappa > 0):
            raise ValueError("an Ackermann Gatekeeper needs l_r_m > 0 and kappa > 0")
        self.kind, self.lim, self.params, self.robot_radius_m = kind, limits, params, float(robot_radius_m)
        self.l_r_m, self.kappa = float(l_r_m), float(kappa)
        self.family = maneuver_family(limits.turn_max, limits.accel_max, params.durations_s)
        self._T = math.nan
        self.reset()

    def reset(self) -> None:
        self._committed = 0           # index of the backup validated last (checked first: the cheap common case)
        self._plan: Array | None = None  # the backup being executed: [turn target, remaining turn s, accel]

    @property
    def executing(self) -> bool:
        """A backup maneuver was applied at the last check (and not yet released by an accepted input)."""
        return self._plan is not None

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
        self._t2 = np.maximum(t - T, 0.0)[None, :]              # time since the end of the current tick
        self._rt2 = self.lim.steer_rate_max * self._t2 if math.isfinite(self.lim.steer_rate_max) else None
        self._half_dt = 0.5 * np.diff(t)[None, :]
        self._tail_rel = (tail - t[-1])[None, :]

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
        """Positions (K, N) as complex x + i y and their times (N,): u0 (K, 2) for one control period, then the maneuver
        (K, 3), then a straight-line tail at the final velocity. Kinematics of Eq. ``eqn: ackermann drive``
        (slip angle delta2 = atan(kappa tan delta3), heading rate v sin(delta2) / l_r, course delta1 + delta2)
        or of the unicycle, speed saturated at [v_min, v_max], steering ramped at the steering-rate limit;
        integrated per sample step with the exact arc of a linearly varying course at the mean speed.
        (Written for few numpy calls: at K = 1 the cost is the number of calls, not the arithmetic.)"""
        self._prepare(T)
        lim = self.lim
        t2 = self._t2
        v0 = float(x[3])
        K1 = man.shape[0] == 1
        # per-maneuver quantities: (K, 1) arrays, or floats for a single plan (the common check: fewer calls).
        # A turn of duration tau executed tick by tick lasts ceil(tau / T) whole ticks (see continuation).
        if K1:
            (target, tau, acc), (u01, u02) = man[0].tolist(), u0[0].tolist()
            tau = math.ceil(tau / T - 1e-9) * T
            v1 = min(max(v0 + u01 * T, lim.v_min), lim.v_max)
        else:
            target, acc, u01, u02 = man[:, 0:1], man[:, 2:3], u0[:, 0:1], u0[:, 1:2]
            tau = np.ceil(man[:, 1:2] * (1.0 / T) - 1e-9) * T
            v1 = np.minimum(np.maximum(v0 + u01 * T, lim.v_min), lim.v_max)
        # samples: t_0 = 0 (the state now), t_1 = T (after u0), then the maneuver from T on
        v = v1 + acc * t2
        np.maximum(v, lim.v_min, out=v)
        np.minimum(v, lim.v_max, out=v)
        v[:, 0] = v0
        turning = t2 < tau
        if self.kind == "ackermann":
            r, sm = lim.steer_rate_max, lim.turn_max
            d30 = float(x[4])
            if K1:
                s1 = min(max(d30 + u02 * T, -sm), sm)
                ds = target - s1
                s_end = s1 + min(max(ds, -r * tau), r * tau)                                     # at the turn's end
            else:
                s1 = np.minimum(np.maximum(d30 + u02 * T, -sm), sm)
                ds = target - s1
                s_end = s1 + np.minimum(np.maximum(ds, -r * tau), r * tau)
            rt = self._rt2
            steer = np.minimum(np.maximum(ds, -rt), rt)
            steer += s1                                                                          # ramp to target
            rb = np.maximum(rt - r * tau, 0.0)
            back = np.minimum(np.maximum(-s_end, -rb), rb)
            back += s_end                                                                        # ramp back to 0
            np.copyto(steer, back, where=~turning)
            steer[:, 0] = d30
            kt = np.tan(steer)
            kt *= self.kappa                                    # tan(delta2)
            rate = kt / np.sqrt(1.0 + kt * kt)                  # sin(delta2)
            rate *= v
            inc = rate[:, 1:] + rate[:, :-1]                    # trapezoid of delta1_dot = v sin(delta2) / l_r
            inc *= self._half_dt
            inc *= 1.0 / self.l_r_m
            d2 = np.arctan(kt)
        else:
            # the turn rate is piecewise constant: u0 over [0, T], the target over [T, T + tau], then 0. Each
            # sample step (t_j, t_j+1] (t_j >= T) turns for its overlap with [T, T + tau]: exact
            inc = np.minimum(np.maximum(tau - self._t2[:, :-1], 0.0), 2.0 * self._half_dt)
            inc *= target
            inc[:, 0:1] = u02 * T
            d2 = None
        K, n = v.shape
        psi = np.empty((K, n))
        psi[:, 0] = 0.0
        np.cumsum(inc, axis=1, out=psi[:, 1:])
        psi += float(x[2])
        if d2 is not None:
            psi += d2
        # a step with the course varying linearly from psi_j to psi_j+1 at the mean speed moves by
        # v dt [cos, sin](psi_mid) sin(h)/h, h = (psi_j+1 - psi_j)/2 (|h| < 0.1 here: 3-term series, error < 1e-9)
        pm = psi[:, 1:] + psi[:, :-1]
        pm *= 0.5
        h = psi[:, 1:] - psi[:, :-1]
        h *= h
        step = h * (-1.0 / 24.0 + h * (1.0 / 1920.0))          # sin(x)/x - 1, x = dpsi/2, h = dpsi^2
        step += 1.0
        step *= v[:, 1:] + v[:, :-1]
        step *= self._half_dt
        N = self._t_all.shape[0]
        P = np.empty((K, N), complex)
        p0 = complex(float(x[0]), float(x[1]))
        P[:, 0] = p0
        step = step * np.exp(1j * pm)
        np.cumsum(step, axis=1, out=P[:, 1:n])
        P[:, 1:n] += p0
        if N > n:
            np.multiply(v[:, -1:] * np.exp(1j * psi[:, -1:]), self._tail_rel, out=P[:, n:])
            P[:, n:] += P[:, n - 1:n]
        return P, self._t_all

    def clearance(self, x: Array, u0: Array, man: Array, T: float, pva: Array, radius_m: Array) -> Array:
        """(K,) predicted min true clearance of each (u0, maneuver) plan against the obstacles."""
        P, t = self.rollout(x, u0, man, T)
        return min_clearance(P, predict_obstacles(pva, t), radius_m + self.robot_radius_m)

    def relevant(self, x: Array, pva: Array, radius_m: Array) -> list[int]:
        """Obstacles within range_m of true clearance that could come within clearance_m of the robot during
        the checked span (robot at its top speed, obstacle at its speed and acceleration)."""
        p = self.params
        span = p.horizon_s + p.tail_s
        px, py = float(x[0]), float(x[1])
        R = self.robot_radius_m
        out = []
        for j, (((ox, oy), (vx, vy), (ax, ay)), r) in enumerate(zip(pva.tolist(), radius_m.tolist())):
            d = math.hypot(ox - px, oy - py) - r - R
            reach = p.clearance_m + (self.lim.v_max + math.hypot(vx, vy)) * span + 0.5 * math.hypot(ax, ay) * span * span
            if d <= p.range_m and d <= reach:
                out.append(j)
        return out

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
        reach = np.abs(P - p0).max(axis=0)                 # (N,) farthest any plan is from p0 at each sample
        near = (O_far <= reach[None, :]).any(axis=1)
        if near.all():
            return min_clearance(P, O, r)
        if not near.any():
            return np.full(P.shape[0], np.inf)
        return min_clearance(P, O[near], r[near])

    def check(self, x: Array, u: Array, T: float, lo: Array, hi: Array, pva: Array, radius_m: Array
              ) -> tuple[Array, float, bool]:
        """The gatekeeper decision for one tick (see class doc)."""
        p = self.params
        if p.horizon_s <= 0.0 or pva.shape[0] == 0:
            self._plan = None
            return u, math.inf, False
        idx = self.relevant(x, pva, radius_m)
        if not idx:
            self._plan = None
            return u, math.inf, False
        self._prepare(T)
        if len(idx) < pva.shape[0]:
            pva, radius_m = pva[idx], radius_m[idx]
        O = predict_obstacles(pva, self._t_all)
        r = radius_m + self.robot_radius_m
        p0 = complex(float(x[0]), float(x[1]))
        fam = self.family
        # 1. u now, then the backup validated last tick (the common case: one rollout, one or two obstacles:
        # the exact clearance costs less than deciding which obstacles could be left out)
        u0 = np.asarray(u, float).reshape(1, 2)
        b = self._committed
        P = self.rollout(x, u0, fam[b:b + 1], T)[0]
        O_far = None
        if O.shape[0] <= 2:
            c = min_clearance(P, O, r)
        else:
            O_far = self.far_margin(pva, O, r, p0)
            c = self._clear(P, p0, O, O_far, r)
        if c[0] >= p.clearance_m:
            self._plan = None
            return u, float(c[0]), False
        # 2. u now, then any backup; and 3. (used if 2 finds none) the backups from now, or the continuation of
        # the one executing: one rollout for both (2 alone rarely succeeds once 1 failed)
        K = fam.shape[0]
        cand = fam if self._plan is None else np.vstack([self._plan[None, :], fam])
        u0s = self.first_input(x, cand, T, lo, hi)
        nxt = self.continuation(cand, T)
        P = self.rollout(x, np.vstack([np.repeat(u0, K, 0), u0s]), np.vstack([fam, nxt]), T)[0]
        if O_far is None:
            O_far = self.far_margin(pva, O, r, p0)
        c = self._clear(P, p0, O, O_far, r)
        k = int(np.argmax(c[:K]))
        if c[k] >= p.clearance_m:
            self._committed, self._plan = k, None
            return u, float(c[k]), False
        c = c[K:]
        k = int(np.argmax(c))
        self._plan = nxt[k].copy()
        if k >= cand.shape[0] - K:
            self._committed = k - (cand.shape[0] - K)
        return u0s[k].copy(), float(c[k]), True
