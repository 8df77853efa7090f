"""Reference trajectories p_ref in C^2 (Problem 1 of the paper): p, p_dot, p_ddot at time t (ENU, SI).

* `CircleRef`      p = c + R [cos(w t + phi), sin(w t + phi)] (the F1Tenth and drone case studies).
* `LissajousRef`   p_i = c_i + A_i sin(w_i t + phi_i) (the TurtleBot case: phase (0, pi/2) gives the
                   paper's [2.2 + 1.8 sin(0.23 pi t), 1.5 + 0.95 cos(0.15 pi t)]).
* `SplineRef`      C^2 cubic spline through waypoints (periodic when looped), traversed at a constant
                   target speed by arc-length reparametrisation.
* `TimeScaled`     uniform time scaling t -> t / time_scale (> 1 slows the reference down).
* `NonUniformTimeScaled` a smooth time warp sigma(t) with 0 < sigma_dot <= 1, slowing the reference only
                   where a limit needs it (see `speed_limited_warp`); needed because no uniform scale makes
                   the paper's TurtleBot Lissajous feasible (see control.feasibility).

Every reference is callable with a float or an array of times; the sample's arrays then have shape
(..., 2). ``period_s`` is the period when the reference is periodic (None otherwise).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.models import Ackermann

Array = NDArray[np.float64]


@dataclass(frozen=True)
class RefSample:
    """p_ref, p_ref_dot, p_ref_ddot (ENU; m, m/s, m/s^2); shape (2,) or (N, 2) for an array of times."""

    p: Array
    v: Array
    a: Array


@runtime_checkable
class Reference(Protocol):
    period_s: float | None

    def __call__(self, t_s: float | ArrayLike) -> RefSample: ...


def _t(t_s: float | ArrayLike) -> Array:
    return np.asarray(t_s, float)[..., None]  # (..., 1) so the (2,) parameters broadcast per axis


def _vec2(name: str, value: Any) -> Array:
    arr = np.asarray(value, float).reshape(-1)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be two finite numbers, got {value!r}")
    return arr


# --------------------------------------------------------------------------------------------------
# analytic references
# --------------------------------------------------------------------------------------------------


class CircleRef:
    """p = c + R [cos(w t + phi), sin(w t + phi)]; speed |w| R, counter-clockwise for w > 0.

    The F1Tenth case: c = (1.58, 1.78), R = 1, w = 0.2 pi (speed 0.628 m/s).
    """

    def __init__(self, center_enu_m: ArrayLike, radius_m: float, omega_radps: float, phase_rad: float = 0.0) -> None:
        self.center = _vec2("center_enu_m", center_enu_m)
        if not (radius_m > 0 and math.isfinite(radius_m)):
            raise ValueError(f"radius_m must be > 0, got {radius_m}")
        if not (math.isfinite(omega_radps) and omega_radps != 0.0):
            raise ValueError(f"omega_radps must be finite and non-zero, got {omega_radps}")
        self.radius_m, self.omega_radps, self.phase_rad = float(radius_m), float(omega_radps), float(phase_rad)
        self.period_s: float | None = 2.0 * math.pi / abs(self.omega_radps)

    def __call__(self, t_s: float | ArrayLike) -> RefSample:
        w, r = self.omega_radps, self.radius_m
        if type(t_s) is float or np.ndim(t_s) == 0:  # per-tick path: plain floats (numpy's per-call cost would dominate)
            th = w * float(t_s) + self.phase_rad  # type: ignore[arg-type]
            c, s = math.cos(th), math.sin(th)
            cx, cy = float(self.center[0]), float(self.center[1])
            return RefSample(np.array([cx + r * c, cy + r * s]), np.array([-r * w * s, r * w * c]),
                             np.array([-r * w * w * c, -r * w * w * s]))
        th = w * np.asarray(t_s, float) + self.phase_rad
        e = np.stack([np.cos(th), np.sin(th)], -1)
        de = np.stack([-np.sin(th), np.cos(th)], -1)
        return RefSample(self.center + r * e, r * w * de, -r * w * w * e)


def _common_period(omegas: Sequence[float], max_den: int = 1000, rtol: float = 1e-9) -> float | None:
    """Smallest T with w_i T / 2pi integer for all i, if the frequency ratio is rational (small denominator)."""
    w0 = abs(omegas[0])
    ratio = Fraction(abs(omegas[1]) / w0).limit_denominator(max_den)
    if ratio == 0 or abs(float(ratio) * w0 - abs(omegas[1])) > rtol * abs(omegas[1]):
        return None
    # w1 / w0 = a / b (lowest terms): T = 2 pi b / w0 = 2 pi a / w1
    return 2.0 * math.pi * ratio.denominator / w0


class LissajousRef:
    """p_i = c_i + A_i sin(w_i t + phi_i) per axis.

    The TurtleBot case: c = (2.2, 1.5), A = (1.8, 0.95), w = (0.23 pi, 0.15 pi), phi = (0, pi/2); its period
    is 200 s and its peak speed 1.3755 m/s.
    """

    def __init__(self, center_enu_m: ArrayLike, amplitude_m: ArrayLike, omega_radps: ArrayLike,
                 phase_rad: ArrayLike = (0.0, 0.0)) -> None:
        self.center = _vec2("center_enu_m", center_enu_m)
        self.amplitude = _vec2("amplitude_m", amplitude_m)
        self.omega = _vec2("omega_radps", omega_radps)
        self.phase = _vec2("phase_rad", phase_rad)
        if np.any(self.omega == 0.0):
            raise ValueError(f"omega_radps must be non-zero, got {omega_radps!r}")
        self.period_s = _common_period(tuple(self.omega))

    def __call__(self, t_s: float | ArrayLike) -> RefSample:
        th = self.omega * _t(t_s) + self.phase
        a, w = self.amplitude, self.omega
        return RefSample(self.center + a * np.sin(th), a * w * np.cos(th), -a * w * w * np.sin(th))


# --------------------------------------------------------------------------------------------------
# waypoint spline
# --------------------------------------------------------------------------------------------------

_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)
_GL_PAIRS = tuple(zip(_GL_X.tolist(), _GL_W.tolist()))


class _CubicSpline2D:
    """Interpolating C^2 cubic spline P(u) in R^2 on knots u_0 < ... < u_n (natural or periodic)."""

    def __init__(self, u: Array, y: Array, periodic: bool) -> None:
        self.u, self.y, self.periodic = u, y, periodic
        h = np.diff(u)
        n = len(u) - 1
        d = np.diff(y, axis=0) / h[:, None]  # slopes per interval (n, 2)
        if periodic:
            # unknowns M_0..M_{n-1}, M_n = M_0; equation k uses h_{k-1} (wrapping) and h_k
            A = np.zeros((n, n))
            rhs = np.zeros((n, 2))
            for k in range(n):
                hp, hk = h[k - 1], h[k]
                A[k, (k - 1) % n] += hp
                A[k, k] += 2.0 * (hp + hk)
                A[k, (k + 1) % n] += hk
                rhs[k] = 6.0 * (d[k] - d[k - 1])
            M = np.linalg.solve(A, rhs)
            self.M = np.vstack([M, M[:1]])
        else:
            M = np.zeros((n + 1, 2))
            if n >= 2:
                A = np.zeros((n - 1, n - 1))
                rhs = np.zeros((n - 1, 2))
                for k in range(1, n):
                    i = k - 1
                    A[i, i] = 2.0 * (h[k - 1] + h[k])
                    if i > 0:
                        A[i, i - 1] = h[k - 1]
                    if i < n - 2:
                        A[i, i + 1] = h[k]
                    rhs[i] = 6.0 * (d[k] - d[k - 1])
                M[1:n] = np.linalg.solve(A, rhs)
            self.M = M
        self.h = h

    def eval(self, u: Array, k: Array) -> tuple[Array, Array, Array]:
        """P, P', P'' at parameters u (N,) lying in intervals k (N,)."""
        h = self.h[k][:, None]
        a = (self.u[k + 1][:, None] - u[:, None])  # distance to the right knot
        b = (u[:, None] - self.u[k][:, None])
        M0, M1, y0, y1 = self.M[k], self.M[k + 1], self.y[k], self.y[k + 1]
        P = (M0 * a**3 + M1 * b**3) / (6.0 * h) + (y0 / h - M0 * h / 6.0) * a + (y1 / h - M1 * h / 6.0) * b
        dP = (-M0 * a**2 + M1 * b**2) / (2.0 * h) - (y0 / h - M0 * h / 6.0) + (y1 / h - M1 * h / 6.0)
        ddP = (M0 * a + M1 * b) / h
        return P, dP, ddP


class SplineRef:
    """C^2 cubic spline through waypoints, traversed at constant speed ``speed_mps``.

    Knots are placed at cumulative chord length; the curve is then re-parametrised by arc length
    u(s) (solved by Newton on Gauss-Legendre arc lengths), s = speed t. With u_dot = v / |P'| one has
    p_dot = P' u_dot (|p_dot| = v exactly) and p_ddot = P'' u_dot^2 + P' u_ddot, u_ddot = -v^2 (P'.P'') / |P'|^4,
    continuous because P is C^2. ``loop=True``: periodic spline through the points and back to the first
    (period = length / speed). ``loop=False``: natural spline; before t = 0 and after the end the reference
    holds the end point with zero velocity (a velocity step: keep it out of a rover's mission, which
    needs v >= v_min).
    """

    _SUB = 8  # sub-intervals per knot interval for the cumulative arc-length table

    def __init__(self, waypoints_enu_m: ArrayLike, speed_mps: float, loop: bool = True) -> None:
        pts = np.asarray(waypoints_enu_m, float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2 or not np.all(np.isfinite(pts)):
            raise ValueError("waypoints_enu_m must be a list of at least two finite [x, y] points")
        if loop and len(pts) < 3:
            raise ValueError("a looped spline needs at least three waypoints")
        if not (speed_mps > 0 and math.isfinite(speed_mps)):
            raise ValueError(f"speed_mps must be > 0, got {speed_mps}")
        if loop and np.linalg.norm(pts[0] - pts[-1]) < 1e-9:
            pts = pts[:-1]  # the closing point is implied
        y = np.vstack([pts, pts[:1]]) if loop else pts
        chord = np.linalg.norm(np.diff(y, axis=0), axis=1)
        if np.any(chord < 1e-9):
            raise ValueError("waypoints_enu_m has two consecutive identical points")
        u = np.concatenate([[0.0], np.cumsum(chord)])
        self.spline = _CubicSpline2D(u, y, periodic=loop)
        self.loop, self.speed_mps = bool(loop), float(speed_mps)
        # cumulative arc length at sub-knots
        m = self._SUB
        n = len(u) - 1
        sub = (u[:-1, None] + np.diff(u)[:, None] * np.arange(m + 1)[None, :] / m)  # (n, m+1)
        self._sub_u = np.concatenate([sub[:, :-1].reshape(-1), [u[-1]]])  # (n m + 1,)
        k = np.repeat(np.arange(n), m)
        seg = self._arc(self._sub_u[:-1], self._sub_u[1:], k)
        self._sub_s = np.concatenate([[0.0], np.cumsum(seg)])
        self._sub_k = np.concatenate([k, [n - 1]])
        self.length_m = float(self._sub_s[-1])
        self.period_s: float | None = self.length_m / self.speed_mps if loop else None
        self.duration_s = self.length_m / self.speed_mps
        # time at which the reference passes each waypoint (the spline knots)
        self.knot_times_s = self._sub_s[:: m] / self.speed_mps
        # plain-float tables for the per-tick scalar path: local power-basis coefficients per knot interval
        # P(u_k + b) = c0 + c1 b + c2 b^2 + c3 b^3, and du/ds = 1/|P'| at the sub-knots (Hermite start for Newton)
        sp = self.spline
        hk = sp.h[:, None]
        c1 = np.diff(sp.y, axis=0) / hk - hk * (2.0 * sp.M[:-1] + sp.M[1:]) / 6.0
        self._coef = [tuple(map(float, np.concatenate([sp.y[i], c1[i], sp.M[i] / 2.0,
                                                        (sp.M[i + 1] - sp.M[i]) / (6.0 * sp.h[i])])))
                      for i in range(n)]
        _, dP_sub, _ = sp.eval(self._sub_u, self._sub_k)
        self._sub_duds = (1.0 / np.linalg.norm(dP_sub, axis=1)).tolist()
        self._sub_s_list, self._sub_u_list = self._sub_s.tolist(), self._sub_u.tolist()
        self._sub_k_list, self._knot_u = self._sub_k.tolist(), sp.u.tolist()

    def _arc(self, u0: Array, u1: Array, k: Array) -> Array:
        """Arc length between u0 and u1 inside knot interval k (8-point Gauss-Legendre)."""
        half = 0.5 * (u1 - u0)
        nodes = (0.5 * (u0 + u1))[:, None] + half[:, None] * _GL_X[None, :]
        kk = np.repeat(k, len(_GL_X))
        _, dP, _ = self.spline.eval(nodes.reshape(-1), kk)
        speed = np.linalg.norm(dP, axis=1).reshape(nodes.shape)
        return half * (speed @ _GL_W)

    def _u_of_s(self, s: Array) -> tuple[Array, Array]:
        """Knot parameter u and interval k at arc lengths s (N,) in [0, L]."""
        j = np.clip(np.searchsorted(self._sub_s, s, side="right") - 1, 0, len(self._sub_s) - 2)
        k = self._sub_k[j]
        s0, s1 = self._sub_s[j], self._sub_s[j + 1]
        u0, u1 = self._sub_u[j], self._sub_u[j + 1]
        u = u0 + (u1 - u0) * np.where(s1 > s0, (s - s0) / np.where(s1 > s0, s1 - s0, 1.0), 0.0)
        for _ in range(6):
            _, dP, _ = self.spline.eval(u, k)
            f = s0 + self._arc(u0, u, k) - s
            u = np.clip(u - f / np.linalg.norm(dP, axis=1), u0, u1)
        return u, k

    def _scalar(self, t: float) -> RefSample:
        """One time in plain floats: same arc-length parametrisation as the vectorised path."""
        v = self.speed_mps
        s = v * t
        L = self.length_m
        if self.loop:
            s = s % L
            moving = True
        else:
            moving = 0.0 <= s <= L
            s = min(max(s, 0.0), L)
        ss = self._sub_s_list
        j = min(max(bisect.bisect_right(ss, s) - 1, 0), len(ss) - 2)
        k = self._sub_k_list[j]
        s0, s1, u0, u1 = ss[j], ss[j + 1], self._sub_u_list[j], self._sub_u_list[j + 1]
        # cubic Hermite guess of u(s) from the end values and slopes du/ds, then Newton on the GL arc length
        ds = s1 - s0
        x = (s - s0) / ds if ds > 0 else 0.0
        h00, h10, h01, h11 = 2 * x**3 - 3 * x**2 + 1, x**3 - 2 * x**2 + x, -2 * x**3 + 3 * x**2, x**3 - x**2
        u = h00 * u0 + h10 * ds * self._sub_duds[j] + h01 * u1 + h11 * ds * self._sub_duds[j + 1]
        uk = self._knot_u[k]
        ax, ay, bx, by, cx, cy, dx, dy = self._coef[k]

        def speed_at(b: float) -> float:
            return math.hypot(bx + b * (2 * cx + 3 * dx * b), by + b * (2 * cy + 3 * dy * b))

        for _ in range(2):  # the Hermite guess is already close: two steps reach rounding
            half, mid = 0.5 * (u - u0), 0.5 * (u + u0) - uk
            arc = half * sum(w * speed_at(mid + half * xg) for xg, w in _GL_PAIRS)
            u = min(max(u - (s0 + arc - s) / speed_at(u - uk), u0), u1)
        b = u - uk
        P = (ax + b * (bx + b * (cx + b * dx)), ay + b * (by + b * (cy + b * dy)))
        if not moving:
            return RefSample(np.array(P), np.zeros(2), np.zeros(2))
        d1 = (bx + b * (2 * cx + 3 * dx * b), by + b * (2 * cy + 3 * dy * b))
        d2 = (2 * cx + 6 * dx * b, 2 * cy + 6 * dy * b)
        nrm = math.hypot(*d1)
        u_dot = v / nrm
        u_ddot = -v * v * (d1[0] * d2[0] + d1[1] * d2[1]) / nrm**4
        return RefSample(np.array(P), np.array([d1[0] * u_dot, d1[1] * u_dot]),
                         np.array([d2[0] * u_dot**2 + d1[0] * u_ddot, d2[1] * u_dot**2 + d1[1] * u_ddot]))

    def __call__(self, t_s: float | ArrayLike) -> RefSample:
        if type(t_s) is float or np.ndim(t_s) == 0:
            return self._scalar(float(t_s))  # type: ignore[arg-type]
        t = np.asarray(t_s, float)
        shape = t.shape
        s = self.speed_mps * t.reshape(-1)
        if self.loop:
            s = np.mod(s, self.length_m)
            moving = np.ones_like(s, bool)
        else:
            moving = (s >= 0.0) & (s <= self.length_m)
            s = np.clip(s, 0.0, self.length_m)
        u, k = self._u_of_s(s)
        P, dP, ddP = self.spline.eval(u, k)
        nrm = np.linalg.norm(dP, axis=1)
        v = self.speed_mps
        u_dot = v / nrm
        u_ddot = -v * v * np.einsum("ij,ij->i", dP, ddP) / nrm**4
        pd = dP * u_dot[:, None]
        pdd = ddP * (u_dot**2)[:, None] + dP * u_ddot[:, None]
        pd = np.where(moving[:, None], pd, 0.0)
        pdd = np.where(moving[:, None], pdd, 0.0)
        return RefSample(P.reshape(shape + (2,)), pd.reshape(shape + (2,)), pdd.reshape(shape + (2,)))


# --------------------------------------------------------------------------------------------------
# time scaling
# --------------------------------------------------------------------------------------------------


class TimeScaled:
    """Uniform time scaling: p(t) = ref(t / T), p_dot = ref_dot / T, p_ddot = ref_ddot / T^2 (T > 1 slows).

    Speeds and turn rates scale by 1/T, accelerations by 1/T^2; the path (hence its curvature and the
    Ackermann steering angle it needs) is unchanged.
    """

    def __init__(self, ref: Reference, time_scale: float) -> None:
        if not (time_scale > 0 and math.isfinite(time_scale)):
            raise ValueError(f"time_scale must be > 0, got {time_scale}")
        self.ref, self.time_scale = ref, float(time_scale)
        self.period_s = None if ref.period_s is None else ref.period_s * self.time_scale

    def __call__(self, t_s: float | ArrayLike) -> RefSample:
        T = self.time_scale
        r = self.ref(np.asarray(t_s, float) / T)
        return RefSample(r.p, r.v / T, r.a / (T * T))



def hold_sample(p_enu_m: ArrayLike) -> RefSample:
    """A held point: p_ref = p, p_ref_dot = p_ref_ddot = 0 (what the mission app's waiting phases track under the
    filter: the vehicle's position when the phase began)."""
    return RefSample(_vec2("p_enu_m", p_enu_m), np.zeros(2), np.zeros(2))


class HeldUntil:
    """A point held until ``t_start_s``, then ``ref`` from its own t = 0: p(t) = p_hold for t < t_start_s, else
    ref(t - t_start_s). The simulator's model of a vehicle that waits at its spawn point under the filter (the
    mission app's prestream / offboard phases) before it starts tracking; the step between the held point and
    ref(0) is the app's too (it holds its position, then samples the reference from t = 0)."""

    def __init__(self, ref: Reference, p_hold_enu_m: ArrayLike, t_start_s: float) -> None:
        if not (math.isfinite(t_start_s) and t_start_s >= 0):
            raise ValueError(f"t_start_s must be finite and >= 0, got {t_start_s!r}")
        self.ref, self.t_start_s = ref, float(t_start_s)
        self.p_hold = _vec2("p_hold_enu_m", p_hold_enu_m)
        self.period_s = None  # the hold breaks the periodicity

    def __call__(self, t_s: float | ArrayLike) -> RefSample:
        t = np.asarray(t_s, float)
        r = self.ref(np.maximum(t - self.t_start_s, 0.0))
        held = (t < self.t_start_s)[..., None]
        zero = np.zeros_like(r.v)
        return RefSample(np.where(held, self.p_hold, r.p), np.where(held, zero, r.v), np.where(held, zero, r.a))

class _UniformBSpline:
    """C^2 uniform cubic B-spline g(tau) quasi-interpolating samples on tau_j = tau0 + j h.

    Control points c_j = (-g_{j-1} + 8 g_j - g_{j+1}) / 6 make g(tau_j) = g_j + O(h^4). ``periodic``:
    indices wrap with the sample count; otherwise the samples are padded with their end values, so g is
    constant (and still C^2) outside the sampled range.
    """

    _PAD = 4

    def __init__(self, tau0: float, h: float, samples: Array, periodic: bool) -> None:
        g = np.asarray(samples, float)
        self.tau0, self.h, self.periodic, self.n = float(tau0), float(h), periodic, len(g)
        if periodic:
            ext = np.concatenate([g[-1:], g, g[:1]])
        else:
            ext = np.concatenate([np.full(self._PAD + 1, g[0]), g, np.full(self._PAD + 1, g[-1])])
        c = (-ext[:-2] + 8.0 * ext[1:-1] - ext[2:]) / 6.0
        if not periodic:
            c[: self._PAD] = g[0]  # exact constants in the padding
            c[-self._PAD:] = g[-1]
        self.c = c

    def _index(self, tau: Array) -> tuple[Array, Array]:
        x = (tau - self.tau0) / self.h
        if self.periodic:
            x = np.mod(x, self.n)
            i = np.minimum(np.floor(x).astype(int), self.n - 1)
            return i, x - i
        # segments i <= 1 - PAD and i >= n + 1 have four equal control points (constant g): clamp into them
        lo, hi = float(1 - self._PAD), float(self.n + 2)
        x = np.clip(x, lo, hi)
        i = np.minimum(np.floor(x), hi - 1).astype(int)
        return i + self._PAD, x - i

    def __call__(self, tau: ArrayLike) -> tuple[Array, Array]:
        """(g, dg/dtau) at tau."""
        tau = np.asarray(tau, float)
        i, u = self._index(tau)
        if self.periodic:
            idx = [np.mod(i + k - 1, self.n) for k in range(4)]
            cc = [self.c[j] for j in idx]
        else:
            cc = [self.c[i + k - 1] for k in range(4)]
        u2, u3 = u * u, u * u * u
        b = [(1 - u) ** 3 / 6.0, (3 * u3 - 6 * u2 + 4) / 6.0, (-3 * u3 + 3 * u2 + 3 * u + 1) / 6.0, u3 / 6.0]
        db = [-(1 - u) ** 2 / 2.0, (9 * u2 - 12 * u) / 6.0, (-9 * u2 + 6 * u + 3) / 6.0, u2 / 2.0]
        val = sum(ck * bk for ck, bk in zip(cc, b))
        der = sum(ck * dk for ck, dk in zip(cc, db)) / self.h
        return val, der


class NonUniformTimeScaled:
    """A smooth time warp: p(t) = ref(sigma(t)) with sigma_dot = g(sigma) > 0, g a C^2 rate on the base time.

    p_dot = ref_dot g, p_ddot = ref_ddot g^2 + ref_dot g' g (the second term is along the velocity, so the
    heading rate is exactly g times the base heading rate and the path is unchanged). sigma(t) inverts
    t(sigma) = integral_0^sigma dtau / g(tau) (Gauss-Legendre on the B-spline grid, then Newton).
    ``rate`` samples g on tau_j = j h over the base period (periodic) or over [0, horizon] (g held at its end
    values outside). Build one from the vehicle limits with `speed_limited_warp`.
    """

    def __init__(self, ref: Reference, rate_samples: ArrayLike, h_s: float, periodic: bool) -> None:
        g = np.asarray(rate_samples, float)
        if g.ndim != 1 or len(g) < 4 or not np.all(np.isfinite(g)) or np.any(g <= 0):
            raise ValueError("rate_samples must be at least four finite positive numbers")
        if periodic and ref.period_s is None:
            raise ValueError("a periodic warp needs a periodic reference")
        self.ref, self.h_s, self.periodic = ref, float(h_s), bool(periodic)
        self.g = _UniformBSpline(0.0, self.h_s, g, self.periodic)
        if self.periodic and abs(len(g) * self.h_s - float(ref.period_s)) > 1e-9 * float(ref.period_s):
            raise ValueError("periodic warp: len(rate_samples) * h_s must equal the reference period")
        if np.any(self.g.c <= 0):
            raise ValueError("rate_samples vary too fast for the grid (the B-spline rate is not positive)")
        # t at the grid nodes; the grid covers the padding too when aperiodic
        if self.periodic:
            nodes = np.arange(len(g) + 1) * self.h_s
        else:
            pad = _UniformBSpline._PAD - 1
            nodes = np.arange(-pad, len(g) + pad) * self.h_s
        seg = self._inv_integral(nodes[:-1], nodes[1:])
        t_nodes = np.concatenate([[0.0], np.cumsum(seg)])
        if not self.periodic:
            t_nodes -= np.interp(0.0, nodes, t_nodes)
        self._tau_nodes, self._t_nodes = nodes, t_nodes
        self.period_s: float | None = float(t_nodes[-1]) if self.periodic else None
        self.duration_s = self.period_s if self.periodic else float(np.interp(len(g) * self.h_s, nodes, t_nodes))

    def _inv_integral(self, a: Array, b: Array) -> Array:
        half = 0.5 * (b - a)
        x = (0.5 * (a + b))[..., None] + half[..., None] * _GL_X
        g, _ = self.g(x)
        return half * ((1.0 / g) @ _GL_W)

    def sigma(self, t_s: ArrayLike) -> Array:
        """Base time sigma(t) (the warp)."""
        t = np.asarray(t_s, float).reshape(-1)
        tn, sn = self._t_nodes, self._tau_nodes
        if self.periodic:
            k = np.floor(t / tn[-1])
            tt = t - k * tn[-1]
            base = k * sn[-1]
        else:
            tt, base = t, np.zeros_like(t)
        # outside the node table (aperiodic) g is constant: linear extension
        j = np.clip(np.searchsorted(tn, tt, side="right") - 1, 0, len(tn) - 2)
        g0, _ = self.g(sn[j])
        s = sn[j] + (tt - tn[j]) * g0
        for _ in range(5):
            g, _ = self.g(s)
            f = tn[j] + self._inv_integral(sn[j], s) - tt
            s = s - f * g
        return (base + s).reshape(np.shape(t_s))

    def __call__(self, t_s: float | ArrayLike) -> RefSample:
        s = self.sigma(t_s)
        g, dg = self.g(s)
        r = self.ref(s)
        g, dg = g[..., None], dg[..., None]
        return RefSample(r.p, r.v * g, r.a * g * g + r.v * dg * g)


def speed_limited_warp(ref: Reference, kind: str, limits: Any, *, margin: float = 0.9, horizon_s: float | None = None,
                       dt_s: float = 0.01, sharpness: float = 8.0, l_f_m: float = 0.17145,
                       l_r_m: float = 0.15875) -> NonUniformTimeScaled:
    """A non-uniform time warp of ``ref`` that respects the vehicle limits where the path allows it.

    The warped speed along the (unchanged) path is a smooth soft-min of caps, each scaled by ``margin``:
    v_max; the base speed (sigma_dot <= 1: never faster than ``ref``); diff drive: turn rate
    |theta_dot| = kappa v <= yaw_rate_max, i.e. v <= yaw_rate_max / |kappa|; Ackermann: steering rate
    |d delta3/ds| v <= steer_rate_max; quadrotor: centripetal kappa v^2 <= accel_max. The tangential
    acceleration v dv/ds is then limited to margin * accel_max by a forward/backward pass on v^2 along the arc
    length (the profile only slows down ahead of the slow parts and speeds up after them at that rate).
    The soft-min uses |kappa|^n with even ``sharpness`` n so the rate is smooth where kappa changes sign.
    v_min is NOT enforced: a path whose curvature exceeds yaw_rate_max / v_min somewhere (the paper's
    TurtleBot Lissajous) cannot be timed to satisfy both; check the result with
    control.feasibility.check_feasibility.
    """
    if not 0 < margin <= 1:
        raise ValueError(f"margin must be in (0, 1], got {margin}")
    periodic = horizon_s is None and ref.period_s is not None
    H = float(ref.period_s) if periodic else float(horizon_s if horizon_s is not None else 120.0)
    n = max(8, int(math.ceil(H / dt_s)))
    h = H / n
    tau = np.arange(n) * h
    r = ref(tau)
    speed = np.maximum(np.linalg.norm(r.v, axis=1), 1e-9)
    cross = r.v[:, 0] * r.a[:, 1] - r.v[:, 1] * r.a[:, 0]
    kappa = cross / speed**3
    inv_caps: list[Array] = []  # caps that scale with the common factor, as 1/cap (0 = no cap)
    inv_caps.append(np.full(n, 1.0 / (margin * limits.v_max_mps)))
    if kind == "diffdrive":
        inv_caps.append(np.abs(kappa) / (margin * limits.yaw_rate_max_radps))
    elif kind == "ackermann":
        d3 = Ackermann(l_f_m=l_f_m, l_r_m=l_r_m).steer_for_curvature(kappa)
        if np.all(np.isfinite(d3)):
            dd3_ds = np.gradient(np.unwrap(d3), tau) / speed
            inv_caps.append(np.abs(dd3_ds) / (margin * limits.steer_rate_max_radps))
    elif kind == "quadrotor":
        inv_caps.append(np.sqrt(np.abs(kappa) / (margin * limits.accel_max_mps2)))
    else:
        raise ValueError(f"unknown vehicle kind {kind!r}")

    def profile(scale: float) -> Array:
        # soft-min of caps written with inverse caps: (speed^-n + sum (inv/scale)^n)^(-1/n)
        acc = speed ** (-sharpness)
        for ic in inv_caps:
            acc = acc + (ic / scale) ** sharpness
        return acc ** (-1.0 / sharpness)


    ds = speed * h  # arc length per grid step

    def limit_accel(v_cap: Array, a_lim: float) -> Array:
        """Largest profile below v_cap with |d(v^2)/ds| <= 2 a (forward then backward pass, as in time-optimal
        path parametrisation), then a short Hann smoothing of v^2 behind a min-filter, both of which keep it
        below the pass result and do not raise its slope."""
        w = v_cap**2
        lap = 2 if periodic else 1  # a periodic profile needs the passes to wrap around once more
        for _ in range(lap):
            for j in range(-n + 1 if periodic else 1, n):
                w[j] = min(w[j], w[j - 1] + 2.0 * a_lim * ds[j - 1])
            for j in range(n - 2 + (n if periodic else 0), -1, -1):
                jj, nxt = j % n, (j + 1) % n
                w[jj] = min(w[jj], w[nxt] + 2.0 * a_lim * ds[jj])
        m = 3
        pad = (np.concatenate([w[-m:], w, w[:m]]) if periodic
               else np.concatenate([np.full(m, w[0]), w, np.full(m, w[-1])]))
        low = np.lib.stride_tricks.sliding_window_view(pad, 2 * m + 1).min(axis=1)
        kern = np.hanning(2 * m + 3)[1:-1]
        kern /= kern.sum()
        pad = (np.concatenate([low[-m:], low, low[:m]]) if periodic
               else np.concatenate([np.full(m, low[0]), low, np.full(m, low[-1])]))
        return np.sqrt(np.convolve(pad, kern, mode="valid"))

    def peak_accel(v: Array) -> float:
        dv = (np.roll(v, -1) - np.roll(v, 1)) / (2 * h) if periodic else np.gradient(v, tau, edge_order=2)
        return float(np.max(np.abs(v * dv / speed)))

    cap = profile(1.0)
    target = margin * limits.accel_max_mps2
    a_lim = 0.97 * target  # the smoothing may add a little: start just below the target
    v_des = limit_accel(cap, a_lim)
    for _ in range(20):
        a_peak = peak_accel(v_des)
        if a_peak <= target:
            break
        a_lim *= 0.98 * target / a_peak
        v_des = limit_accel(cap, a_lim)
    return NonUniformTimeScaled(ref, v_des / speed, h, periodic)


# --------------------------------------------------------------------------------------------------
# config
# --------------------------------------------------------------------------------------------------


def _get(spec: Any, key: str, default: Any = ...) -> Any:
    if isinstance(spec, Mapping):
        if key in spec:
            return spec[key]
    elif hasattr(spec, key):
        return getattr(spec, key)
    if default is ...:
        raise ValueError(f"reference: missing key {key!r}")
    return default


def reference_from_spec(spec: Mapping[str, Any] | Any, *, kind: str | None = None, limits: Any = None,
                        l_f_m: float = 0.17145, l_r_m: float = 0.15875) -> Reference:
    """Build the reference of a ``[vehicles.reference]`` table (a mapping or a config dataclass).

    type = "circle": center_enu_m, radius_m, omega_radps, phase_rad (0);
    type = "lissajous": center_enu_m, amplitude_m, omega_radps, phase_rad ([0, 0]);
    type = "spline": waypoints_enu_m, speed_mps, loop (true);
    all: time_scale (1.0, uniform t -> t / time_scale, applied first), and optionally
    time_warp = "none" (default) | "limits": then the (time-scaled) reference is re-timed by
    `speed_limited_warp` for the vehicle ``kind`` and ``limits`` (both required then), with
    time_warp_margin (0.9) and, for aperiodic references, time_warp_horizon_s.
    Raises ValueError naming the key.
    """
    kind_ = _get(spec, "type")
    if kind_ == "circle":
        ref: Reference = CircleRef(_get(spec, "center_enu_m"), float(_get(spec, "radius_m")),
                                   float(_get(spec, "omega_radps")), float(_get(spec, "phase_rad", 0.0)))
    elif kind_ == "lissajous":
        ref = LissajousRef(_get(spec, "center_enu_m"), _get(spec, "amplitude_m"), _get(spec, "omega_radps"),
                           _get(spec, "phase_rad", (0.0, 0.0)))
    elif kind_ == "spline":
        ref = SplineRef(_get(spec, "waypoints_enu_m"), float(_get(spec, "speed_mps")), bool(_get(spec, "loop", True)))
    else:
        raise ValueError(f"reference.type must be 'circle', 'lissajous' or 'spline', got {kind_!r}")
    scale = float(_get(spec, "time_scale", 1.0))
    if scale != 1.0:
        ref = TimeScaled(ref, scale)
    warp = _get(spec, "time_warp", "none")
    if warp == "limits":
        if kind is None or limits is None:
            raise ValueError("reference.time_warp = 'limits' needs the vehicle kind and limits")
        horizon = _get(spec, "time_warp_horizon_s", None)
        if horizon is None and ref.period_s is None:
            horizon = getattr(ref, "duration_s", None)
        ref = speed_limited_warp(ref, kind, limits, margin=float(_get(spec, "time_warp_margin", 0.9)),
                                 horizon_s=None if horizon is None else float(horizon), l_f_m=l_f_m, l_r_m=l_r_m)
    elif warp not in ("none", None):
        raise ValueError(f"reference.time_warp must be 'none' or 'limits', got {warp!r}")
    return ref
