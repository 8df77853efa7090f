"""Obstacle motion estimation from positions only (mocap): p, upsilon, upsilon_dot of each obstacle.

The C3BF needs the obstacle velocity (L_f h in relative coordinates) and acceleration (L_t h), and
Assumption ``ass:obstacle_motion`` says each obstacle moves either with constant velocity or on a circle
with constant angular rate (Sawarkar, Sangeerth, Saharsh, Jagtap: "Sliding Mode Control for Safe Trajectory
Tracking with Moving Obstacles Avoidance"). Mocap gives noisy, irregularly timed positions. Per obstacle,
:class:`ObstacleTracker` runs three recursive estimators, each O(1) per sample:

* a constant-velocity Kalman filter (state [p, v], white-acceleration process noise of spectral density
  ``accel_psd``, exact discretisation for the actual dt of every sample; the two axes share one 2x2
  covariance, so the update is a handful of float operations);
* an exponentially weighted least-squares line p = p_m + v (t - t_m) (time constant ``window_s / 2``, the
  same mean age as a ``window_s`` box window), kept as running sums: its residual RMS says how well a
  straight line explains the recent motion, its slope decides "static";
* an extended Kalman filter on the circular motion p = c + R [cos phi, sin phi], phi_dot = omega
  (state [c_x, c_y, R, phi, omega]), which gives upsilon_dot = -omega^2 (p - c). It is initialised once by
  a window fit (Taubin's algebraic circle, unbiased on short arcs where Kasa's shrinks the radius, then the
  phase line and Gauss-Newton on the full model, :func:`fit_circular_motion`) with the fit's least-squares
  covariance, so the filter continues exactly where the batch solution stands; that fit is tried at most
  every ``init_interval_s`` while no circle is established and a straight line does not explain the window.

and chooses by residuals: the circle while its filter's innovation RMS stays within about the measurement
noise and clearly beats the line (entry: fit RMS <= 3 sigma, line RMS > 1.5 x circle RMS and > 2 sigma, an
arc of at least ``min_arc_rad``; staying: circle RMS <= 4 sigma and line RMS > 1.2 x circle RMS, so the
choice does not flap); static when the line's speed is below ``static_speed_mps`` once the track spans
``min_static_span_s``; otherwise the Kalman filter's constant velocity. Estimates are predicted to the query
time (``age_s`` = query - last sample) in closed form.

Robustness: non-finite samples are rejected, samples with a timestamp equal to (duplicate) or older than
(out of order) the newest accepted one are dropped, and a gap longer than ``max_gap_s`` restarts the track
(the phase and the filters would otherwise bridge unknown motion). All counted in ``counters``. Plausibility
(timestamps far off, impossible speeds, positions out of bounds) is the job of
:mod:`control.obstacle_gate`, in front of this estimator.

:class:`WindowFitTracker` is the previous estimator (window refits), kept as the bench's baseline.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
MotionModel = Literal["constant_velocity", "circle", "static"]
EstimatorChoice = Literal["auto", "constant_velocity", "circle"]


class NoEstimate(LookupError):
    """No accepted sample yet: nothing to estimate from."""


@dataclass(frozen=True)
class CircleFit:
    """Uniform circular motion p(t) = c + R [cos(phi0 + w t), sin(phi0 + w t)] (t absolute, s)."""

    center_enu_m: Array
    radius_m: float
    omega_radps: float
    phi0_rad: float
    rms_m: float
    arc_rad: float

    def state(self, t_s: float) -> tuple[Array, Array, Array]:
        th = self.phi0_rad + self.omega_radps * t_s
        e = np.array([math.cos(th), math.sin(th)])
        de = np.array([-math.sin(th), math.cos(th)])
        w, r = self.omega_radps, self.radius_m
        return self.center_enu_m + r * e, r * w * de, -w * w * r * e


@dataclass(frozen=True)
class ObstacleEstimate:
    """One obstacle at time ``t_s``: position, velocity, acceleration (ENU), its body radius and motion model.

    ``age_s``: t_s minus the newest sample used. ``quality``: RMS residual (m) of the chosen model over the
    fit window (nan with fewer than three samples). Circle parameters are set only for the circle model.
    """

    p: Array
    v: Array
    a: Array
    radius_m: float
    model: MotionModel
    t_s: float
    age_s: float
    quality: float
    n_samples: int
    center_enu_m: Array | None = None
    path_radius_m: float | None = None
    omega_radps: float | None = None


def taubin_circle(xy: ArrayLike) -> tuple[Array, float]:
    """Algebraic circle fit of Taubin (1991): centre (2,) and radius of points (N, 2), N >= 3.

    Minimises sum (|p - c|^2 - R^2)^2 / sum |grad|^2, solved through the cubic characteristic polynomial
    by Newton from 0 (Chernov's formulation on centred moments). Raises ValueError on collinear points.
    """
    P = np.asarray(xy, float)
    if P.ndim != 2 or P.shape[1] != 2 or len(P) < 3:
        raise ValueError("taubin_circle needs at least three (x, y) points")
    m = P.mean(axis=0)
    X, Y = P[:, 0] - m[0], P[:, 1] - m[1]
    Z = X * X + Y * Y
    Mxx, Myy, Mxy = np.mean(X * X), np.mean(Y * Y), np.mean(X * Y)
    Mxz, Myz, Mzz = np.mean(X * Z), np.mean(Y * Z), np.mean(Z * Z)
    Mz = Mxx + Myy
    cov_xy = Mxx * Myy - Mxy * Mxy
    var_z = Mzz - Mz * Mz
    A3 = 4.0 * Mz
    A2 = -3.0 * Mz * Mz - Mzz
    A1 = var_z * Mz + 4.0 * cov_xy * Mz - Mxz * Mxz - Myz * Myz
    A0 = Mxz * (Mxz * Myy - Myz * Mxy) + Myz * (Myz * Mxx - Mxz * Mxy) - var_z * cov_xy
    x, y = 0.0, A0
    for _ in range(50):
        dy = A1 + x * (2.0 * A2 + 3.0 * A3 * x)
        if dy == 0.0:
            break
        x_new = x - y / dy
        if not math.isfinite(x_new) or abs(x_new - x) <= 1e-14 * max(1.0, abs(x)):
            x = x_new if math.isfinite(x_new) else x
            break
        y_new = A0 + x_new * (A1 + x_new * (A2 + x_new * A3))
        if abs(y_new) >= abs(y):
            break
        x, y = x_new, y_new
    det = x * x - x * Mz + cov_xy
    if abs(det) < 1e-300 or not math.isfinite(det):
        raise ValueError("taubin_circle: points are collinear")
    cx = (Mxz * (Myy - x) - Myz * Mxy) / det / 2.0
    cy = (Myz * (Mxx - x) - Mxz * Mxy) / det / 2.0
    return np.array([cx + m[0], cy + m[1]]), float(math.sqrt(cx * cx + cy * cy + Mz))


def fit_circular_motion(t_s: ArrayLike, xy: ArrayLike, gauss_newton_iters: int = 3) -> CircleFit:
    """Fit uniform circular motion to timed points: Taubin centre/radius, phase-vs-time line, then Gauss-Newton
    on (cx, cy, R, phi0, w) minimising the position residuals. Times are taken relative to their mean
    internally for conditioning; the returned phi0 refers to absolute t."""
    t = np.asarray(t_s, float)
    P = np.asarray(xy, float)
    c, R = taubin_circle(P)
    tm = float(t.mean())
    tau = t - tm
    phase = np.unwrap(np.arctan2(P[:, 1] - c[1], P[:, 0] - c[0]))
    A = np.stack([np.ones_like(tau), tau], 1)
    (phi_m, w), *_ = np.linalg.lstsq(A, phase, rcond=None)
    theta = np.array([c[0], c[1], R, phi_m, w], float)
    for _ in range(gauss_newton_iters):
        th = theta[3] + theta[4] * tau
        cs, sn = np.cos(th), np.sin(th)
        res = np.concatenate([P[:, 0] - (theta[0] + theta[2] * cs), P[:, 1] - (theta[1] + theta[2] * sn)])
        J = np.zeros((2 * len(t), 5))
        J[: len(t), 0] = 1.0
        J[len(t):, 1] = 1.0
        J[: len(t), 2] = cs
        J[len(t):, 2] = sn
        J[: len(t), 3] = -theta[2] * sn
        J[len(t):, 3] = theta[2] * cs
        J[: len(t), 4] = -theta[2] * sn * tau
        J[len(t):, 4] = theta[2] * cs * tau
        step, *_ = np.linalg.lstsq(J, res, rcond=None)
        if not np.all(np.isfinite(step)):
            break
        theta = theta + step
        if np.max(np.abs(step)) < 1e-12:
            break
    if theta[2] < 0:  # same motion with R > 0
        theta[2] = -theta[2]
        theta[3] += math.pi
    th = theta[3] + theta[4] * tau
    pred = np.stack([theta[0] + theta[2] * np.cos(th), theta[1] + theta[2] * np.sin(th)], 1)
    rms = float(np.sqrt(np.mean(np.sum((P - pred) ** 2, axis=1))))
    return CircleFit(center_enu_m=theta[:2].copy(), radius_m=float(theta[2]), omega_radps=float(theta[4]),
                     phi0_rad=float(theta[3] - theta[4] * tm), rms_m=rms,
                     arc_rad=float(abs(theta[4]) * (t[-1] - t[0])))


def fit_line_motion(t_s: ArrayLike, xy: ArrayLike) -> tuple[Array, Array, float, float]:
    """Least-squares constant-velocity fit p = p_m + v (t - t_m): (p_m, v, t_m, rms residual)."""
    t = np.asarray(t_s, float)
    P = np.asarray(xy, float)
    tm = float(t.mean())
    tau = t - tm
    A = np.stack([np.ones_like(tau), tau], 1)
    coef, *_ = np.linalg.lstsq(A, P, rcond=None)
    rms = float(np.sqrt(np.mean(np.sum((P - A @ coef) ** 2, axis=1))))
    return coef[0], coef[1], tm, rms


@dataclass
class ConstantVelocityKF:
    """Kalman filter on [px, py, vx, vy] with white-acceleration noise (PSD ``accel_psd``, m^2/s^3) and
    position measurements of std ``meas_std_m``; F and Q discretised exactly for each dt."""

    meas_std_m: float = 0.005
    accel_psd: float = 0.002
    init_speed_std_mps: float = 1.0
    x: Array = field(default_factory=lambda: np.zeros(4))
    P: Array = field(default_factory=lambda: np.eye(4))
    t_s: float = math.nan

    def reset(self, t_s: float, p: Array) -> None:
        self.x = np.array([p[0], p[1], 0.0, 0.0])
        r2, v2 = self.meas_std_m**2, self.init_speed_std_mps**2
        self.P = np.diag([r2, r2, v2, v2])
        self.t_s = t_s

    @staticmethod
    def _fq(dt: float, q: float) -> tuple[Array, Array]:
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        Q = np.zeros((4, 4))
        a, b, c = q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt
        Q[0, 0] = Q[1, 1] = a
        Q[0, 2] = Q[2, 0] = Q[1, 3] = Q[3, 1] = b
        Q[2, 2] = Q[3, 3] = c
        return F, Q

    def predict(self, t_s: float) -> tuple[Array, Array]:
        """State and covariance predicted to t_s (does not change the filter)."""
        F, Q = self._fq(t_s - self.t_s, self.accel_psd)
        return F @ self.x, F @ self.P @ F.T + Q

    def update(self, t_s: float, p: Array) -> None:
        x, P = self.predict(t_s)
        H = np.zeros((2, 4))
        H[0, 0] = H[1, 1] = 1.0
        S = H @ P @ H.T + np.eye(2) * self.meas_std_m**2
        K = P @ H.T @ np.linalg.inv(S)
        self.x = x + K @ (p - H @ x)
        I_KH = np.eye(4) - K @ H
        self.P = I_KH @ P @ I_KH.T + K @ K.T * self.meas_std_m**2  # Joseph form: stays symmetric PSD
        self.t_s = t_s


def circle_fit_covariance(t_s: ArrayLike, fit: CircleFit, t_ref_s: float, sigma_m: float) -> list[float]:
    """Least-squares covariance sigma^2 (J^T J)^-1 of the circle parameters [c_x, c_y, R, phi(t_ref), omega]
    at ``fit`` over the sample times ``t_s`` (row-major 5x5 list): the state covariance the circle filter
    starts with, so that it continues the batch solution instead of forgetting it."""
    t = np.asarray(t_s, float)
    tau = t - t_ref_s
    th = fit.phi0_rad + fit.omega_radps * t
    cs, sn = np.cos(th), np.sin(th)
    n = len(t)
    J = np.zeros((2 * n, 5))
    J[:n, 0] = 1.0
    J[n:, 1] = 1.0
    J[:n, 2] = cs
    J[n:, 2] = sn
    J[:n, 3] = -fit.radius_m * sn
    J[n:, 3] = fit.radius_m * cs
    J[:n, 4] = -fit.radius_m * sn * tau
    J[n:, 4] = fit.radius_m * cs * tau
    cov = np.linalg.pinv(J.T @ J) * sigma_m**2
    return [float(c) for c in cov.reshape(-1)]


class _CircleEKF:
    """EKF on uniform circular motion, state [c_x, c_y, R, phi, omega] at time ``t_s`` (phi the phase then).

    Scalar Python on the 15 entries of the symmetric covariance: the measurement Jacobian is sparse
    (dp/d[c, R, phi] only), so one update is ~150 float operations and no numpy call."""

    __slots__ = ("x", "P", "t_s", "r2", "q_c", "q_w")

    def __init__(self, fit: CircleFit, t_s: float, P0: list[float], meas_std_m: float) -> None:
        self.x = [float(fit.center_enu_m[0]), float(fit.center_enu_m[1]), fit.radius_m,
                  fit.phi0_rad + fit.omega_radps * t_s, fit.omega_radps]
        # upper triangle of the covariance, row-major: p00 p01 p02 p03 p04 p11 p12 ... p44
        self.P = tuple(P0[5 * i + j] for i in range(5) for j in range(i, 5))
        self.t_s = t_s
        self.r2 = meas_std_m**2
        # a trickle of process noise keeps the filter from freezing over a long track (per second)
        self.q_c = (1e-4 * max(meas_std_m / 0.005, 1.0)) ** 2
        self.q_w = 1e-8

    def update(self, t_s: float, px: float, py: float) -> float:
        """Predict to ``t_s`` and fold in one position; returns the squared innovation norm (before the update).

        Unrolled on the 15 entries of the symmetric covariance: the measurement Jacobian is sparse
        (H row 0 = [1, 0, cos, -R sin, 0], row 1 = [0, 1, sin, R cos, 0]), F = I + dt e_phi e_omega^T."""
        p00, p01, p02, p03, p04, p11, p12, p13, p14, p22, p23, p24, p33, p34, p44 = self.P
        cx, cy, R, phi, w = self.x
        dt = t_s - self.t_s
        if dt != 0.0:
            phi += w * dt
            p33 += dt * (2.0 * p34 + dt * p44)
            p34 += dt * p44
            p03 += dt * p04
            p13 += dt * p14
            p23 += dt * p24
            qc = self.q_c * abs(dt)
            p00 += qc
            p11 += qc
            p22 += qc
            p44 += self.q_w * abs(dt)
            self.t_s = t_s
        c, s = math.cos(phi), math.sin(phi)
        a3, b3 = -R * s, R * c
        ex, ey = px - (cx + R * c), py - (cy + R * s)
        A0 = p00 + c * p02 + a3 * p03
        B0 = p01 + s * p02 + b3 * p03
        A1 = p01 + c * p12 + a3 * p13
        B1 = p11 + s * p12 + b3 * p13
        A2 = p02 + c * p22 + a3 * p23
        B2 = p12 + s * p22 + b3 * p23
        A3 = p03 + c * p23 + a3 * p33
        B3 = p13 + s * p23 + b3 * p33
        A4 = p04 + c * p24 + a3 * p34
        B4 = p14 + s * p24 + b3 * p34
        s00 = A0 + c * A2 + a3 * A3 + self.r2
        s01 = A1 + s * A2 + b3 * A3
        s11 = B1 + s * B2 + b3 * B3 + self.r2
        det = s00 * s11 - s01 * s01
        if not det > 0.0:
            self.x = [cx, cy, R, phi, w]
            return ex * ex + ey * ey
        i00, i01, i11 = s11 / det, -s01 / det, s00 / det
        K0, M0 = A0 * i00 + B0 * i01, A0 * i01 + B0 * i11
        K1, M1 = A1 * i00 + B1 * i01, A1 * i01 + B1 * i11
        K2, M2 = A2 * i00 + B2 * i01, A2 * i01 + B2 * i11
        K3, M3 = A3 * i00 + B3 * i01, A3 * i01 + B3 * i11
        K4, M4 = A4 * i00 + B4 * i01, A4 * i01 + B4 * i11
        cx += K0 * ex + M0 * ey
        cy += K1 * ex + M1 * ey
        R += K2 * ex + M2 * ey
        phi += K3 * ex + M3 * ey
        w += K4 * ex + M4 * ey
        self.x = [cx, cy, R, phi, w]
        self.P = (p00 - K0 * A0 - M0 * B0, p01 - K0 * A1 - M0 * B1, p02 - K0 * A2 - M0 * B2, p03 - K0 * A3 - M0 * B3, p04 - K0 * A4 - M0 * B4, p11 - K1 * A1 - M1 * B1, p12 - K1 * A2 - M1 * B2, p13 - K1 * A3 - M1 * B3, p14 - K1 * A4 - M1 * B4, p22 - K2 * A2 - M2 * B2, p23 - K2 * A3 - M2 * B3, p24 - K2 * A4 - M2 * B4, p33 - K3 * A3 - M3 * B3, p34 - K3 * A4 - M3 * B4, p44 - K4 * A4 - M4 * B4)
        return ex * ex + ey * ey

    def state(self, t_s: float) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float]]:
        cx, cy, R, phi, w = self.x
        th = phi + w * (t_s - self.t_s)
        c, s = math.cos(th), math.sin(th)
        return (cx + R * c, cy + R * s), (-R * w * s, R * w * c), (-w * w * R * c, -w * w * R * s)


class _EwLine:
    """Exponentially weighted least-squares line through (t, x, y), as running sums (time constant tau_s).

    Times and positions are kept relative to a reference (the first sample, re-based when time runs far)
    so the sums stay well conditioned."""

    __slots__ = ("tau_s", "t0", "x0", "y0", "t_last", "S0", "St", "Stt", "Sx", "Sy", "Stx", "Sty", "Sxx", "Syy")

    REBASE_S = 60.0

    def __init__(self, tau_s: float) -> None:
        self.tau_s = tau_s
        self.clear()

    def clear(self) -> None:
        self.t0 = self.x0 = self.y0 = math.nan
        self.t_last = -math.inf
        self.S0 = self.St = self.Stt = self.Sx = self.Sy = self.Stx = self.Sty = self.Sxx = self.Syy = 0.0

    def add(self, t_s: float, px: float, py: float) -> None:
        if self.S0 == 0.0:
            self.t0, self.x0, self.y0 = t_s, px, py
        else:
            lam = math.exp(-(t_s - self.t_last) / self.tau_s)
            self.S0 *= lam
            self.St *= lam
            self.Stt *= lam
            self.Sx *= lam
            self.Sy *= lam
            self.Stx *= lam
            self.Sty *= lam
            self.Sxx *= lam
            self.Syy *= lam
            if t_s - self.t0 > self.REBASE_S:
                self._rebase(t_s)
        self.t_last = t_s
        t, x, y = t_s - self.t0, px - self.x0, py - self.y0
        self.S0 += 1.0
        self.St += t
        self.Stt += t * t
        self.Sx += x
        self.Sy += y
        self.Stx += t * x
        self.Sty += t * y
        self.Sxx += x * x
        self.Syy += y * y

    def _rebase(self, t_new: float) -> None:
        d = t_new - self.t0
        self.Stt += -2.0 * d * self.St + d * d * self.S0
        self.Stx -= d * self.Sx
        self.Sty -= d * self.Sy
        self.St -= d * self.S0
        self.t0 = t_new

    def fit(self) -> tuple[tuple[float, float], tuple[float, float], float, float]:
        """(p at the weighted mean time, velocity, that time (absolute), residual RMS over both axes)."""
        S0 = self.S0
        tm = self.St / S0
        xm, ym = self.Sx / S0, self.Sy / S0
        var_t = self.Stt / S0 - tm * tm
        if var_t > 1e-18:
            vx = (self.Stx / S0 - tm * xm) / var_t
            vy = (self.Sty / S0 - tm * ym) / var_t
        else:
            vx = vy = 0.0
        rx = self.Sxx / S0 - xm * xm - vx * vx * var_t
        ry = self.Syy / S0 - ym * ym - vy * vy * var_t
        rms = math.sqrt(max(rx + ry, 0.0))
        return (xm + self.x0, ym + self.y0), (vx, vy), tm + self.t0, rms


def _check_tracker_args(radius_m: float, meas_std_m: float, model: str) -> None:
    """The arguments every tracker of this module shares, checked once."""
    if not radius_m >= 0:
        raise ValueError(f"radius_m must be >= 0, got {radius_m}")
    if not meas_std_m > 0:
        raise ValueError(f"meas_std_m must be > 0, got {meas_std_m}")
    if model not in ("auto", "constant_velocity", "circle"):
        raise ValueError(f"estimator model must be auto, constant_velocity or circle, got {model!r}")


class ObstacleTracker:
    """Track one obstacle from position samples, recursively; see the module docstring for the method.

    Parameters: ``radius_m`` the obstacle body radius (passed through to the estimate); ``meas_std_m`` the
    mocap position noise std; ``accel_psd`` the CV filter's white-acceleration PSD; ``window_s`` the memory of
    the line (time constant ``window_s / 2``) and the span of the circle's initialising fit; ``min_arc_rad``
    the arc that fit must cover; ``min_samples`` the samples before a circle is tried; ``static_speed_mps``
    below which (line speed, once the track spans ``min_static_span_s``) the obstacle is static; ``max_gap_s``
    the gap that restarts the track; ``max_path_radius_m`` the largest circle taken as a circle; ``model``
    "auto", or a forced "constant_velocity" / "circle" (the circle still falls back to the filter until a fit
    is possible); ``init_interval_s`` how often the circle's initialising fit is tried (it is the only
    O(window) step, and it stops once a circle is established).
    """

    def __init__(self, radius_m: float, *, meas_std_m: float = 0.005, accel_psd: float = 0.002,
                 window_s: float = 6.0, min_arc_rad: float = 0.3, min_samples: int = 10,
                 static_speed_mps: float = 0.02, max_gap_s: float = 2.0, max_path_radius_m: float = 50.0,
                 model: EstimatorChoice = "auto", init_interval_s: float = 0.5, max_window_samples: int = 2000,
                 min_static_span_s: float = 0.3) -> None:
        _check_tracker_args(radius_m, meas_std_m, model)
        if not (window_s > 0 and max_gap_s > 0 and init_interval_s > 0):
            raise ValueError("window_s, max_gap_s and init_interval_s must be > 0")
        self.radius_m = float(radius_m)
        self.meas_std_m = float(meas_std_m)
        self.accel_psd = float(accel_psd)
        self.window_s, self.min_arc_rad, self.min_samples = float(window_s), float(min_arc_rad), int(min_samples)
        self.static_speed_mps, self.max_gap_s = float(static_speed_mps), float(max_gap_s)
        self.max_path_radius_m, self.model_choice = float(max_path_radius_m), model
        self.init_interval_s = float(init_interval_s)
        self.min_static_span_s = float(min_static_span_s)
        self._buf: deque[tuple[float, float, float]] = deque(maxlen=max_window_samples)
        self._line = _EwLine(self.window_s / 2.0)
        self.counters = {"accepted": 0, "rejected_nonfinite": 0, "dropped_duplicate": 0,
                         "dropped_out_of_order": 0, "resets": 0, "circle_fits": 0}
        self.reset()

    def reset(self) -> None:
        self._buf.clear()
        self._line.clear()
        self._last_t = -math.inf
        self._first_t = math.nan
        # CV filter: per-axis state [p, v], one shared covariance [[p11, p12], [p12, p22]]
        self._kx = self._ky = self._kvx = self._kvy = 0.0
        self._p11 = self._p12 = self._p22 = 0.0
        self._circle: _CircleEKF | None = None
        self._c_w = self._c_r2 = 0.0  # EW sums of the circle filter's squared innovations
        self._try_t = -math.inf

    @property
    def n_samples(self) -> int:
        """Samples within the last ``window_s`` (at most ``max_window_samples``)."""
        return len(self._buf)

    @property
    def last_t_s(self) -> float:
        """Stamp of the newest accepted sample (sender clock); -inf before the first."""
        return self._last_t

    # ---- constant-velocity Kalman filter, scalar -------------------------------------------------
    def _kf_update(self, dt: float, px: float, py: float) -> None:
        q = self.accel_psd
        p11, p12, p22 = self._p11, self._p12, self._p22
        # predict: F = [[1, dt], [0, 1]], Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]
        p11 = p11 + 2.0 * dt * p12 + dt * dt * p22 + q * dt**3 / 3.0
        p12 = p12 + dt * p22 + q * dt * dt / 2.0
        p22 = p22 + q * dt
        xx, yy = self._kx + dt * self._kvx, self._ky + dt * self._kvy
        s = p11 + self.meas_std_m**2
        k1, k2 = p11 / s, p12 / s
        ex, ey = px - xx, py - yy
        self._kx, self._kvx = xx + k1 * ex, self._kvx + k2 * ex
        self._ky, self._kvy = yy + k1 * ey, self._kvy + k2 * ey
        self._p11, self._p12, self._p22 = (1.0 - k1) * p11, (1.0 - k1) * p12, p22 - k2 * p12

    def cv_prediction(self, t_s: float) -> tuple[float, float, float, float]:
        """The constant-velocity filter's (x, y, vx, vy) predicted to ``t_s`` (the gate's prediction)."""
        dt = t_s - self._last_t
        return self._kx + dt * self._kvx, self._ky + dt * self._kvy, self._kvx, self._kvy

    # ---- samples ---------------------------------------------------------------------------------
    def update(self, t_s: float, p_meas_enu_m: ArrayLike) -> bool:
        """Add one position sample; returns whether it was accepted (never raises on bad data)."""
        try:
            t = float(t_s)
            if isinstance(p_meas_enu_m, (tuple, list)) and len(p_meas_enu_m) >= 2:
                px, py = float(p_meas_enu_m[0]), float(p_meas_enu_m[1])
            else:
                p = np.asarray(p_meas_enu_m, float).reshape(-1)
                if p.shape[0] < 2:
                    raise ValueError("need x and y")
                px, py = float(p[0]), float(p[1])
        except (TypeError, ValueError, IndexError):
            self.counters["rejected_nonfinite"] += 1
            return False
        if not (math.isfinite(t) and math.isfinite(px) and math.isfinite(py)):
            self.counters["rejected_nonfinite"] += 1
            return False
        if t == self._last_t:
            self.counters["dropped_duplicate"] += 1
            return False
        if t < self._last_t:
            self.counters["dropped_out_of_order"] += 1
            return False
        self.add_checked(t, px, py)
        return True

    def add_checked(self, t: float, px: float, py: float) -> None:
        """:meth:`update` for a sample already known to be finite and newer than the last one (the gate's path)."""
        if self._buf and t - self._last_t > self.max_gap_s:
            self.reset()
            self.counters["resets"] += 1
        if not self._buf:
            r2, v2 = self.meas_std_m**2, 1.0
            self._kx, self._ky, self._kvx, self._kvy = px, py, 0.0, 0.0
            self._p11, self._p12, self._p22 = r2, 0.0, v2
            self._first_t = t
        else:
            self._kf_update(t - self._last_t, px, py)
        self._line.add(t, px, py)
        buf = self._buf
        buf.append((t, px, py))
        while buf[0][0] < t - self.window_s:
            buf.popleft()
        c = self._circle
        if c is not None:
            lam = math.exp(-(t - self._last_t) / self._line.tau_s)
            e2 = c.update(t, px, py)
            self._c_w = self._c_w * lam + 1.0
            self._c_r2 = self._c_r2 * lam + e2
        self._last_t = t
        self.counters["accepted"] += 1
        if t - self._try_t >= self.init_interval_s:
            self._periodic(t)

    def _line_rms(self) -> float:
        return self._line.fit()[3] if len(self._buf) >= 3 else math.nan

    def circle_rms_m(self) -> float:
        """Innovation RMS of the circle filter (NaN without one)."""
        return math.sqrt(self._c_r2 / self._c_w) if self._circle is not None and self._c_w > 0 else math.nan

    def _circle_fits(self) -> bool:
        c = self._circle
        return c is not None and self.circle_rms_m() <= 4.0 * self.meas_std_m and abs(c.x[2]) <= self.max_path_radius_m

    def _periodic(self, t: float) -> None:
        """At most every ``init_interval_s``: drop a circle the motion has left, try the circle's initialising fit
        (the only O(window) step: while no circle is established and a straight line does not explain the window)."""
        self._try_t = t
        if self.model_choice == "constant_velocity":
            return
        forced = self.model_choice == "circle"
        if self._circle is not None:
            if self._circle_fits():
                return
            if not forced:
                self._circle = None  # the motion left the circle: start over
                return
        if len(self._buf) < self.min_samples:
            return
        line_rms = self._line_rms()
        if not forced and not line_rms > 2.0 * self.meas_std_m:
            return  # a straight line explains the window: no circle to look for
        self._init_circle(forced, line_rms)  # a forced circle that no longer fits is replaced once a fit succeeds

    def _choose_circle(self, line: tuple[tuple[float, float], tuple[float, float], float, float] | None = None
                       ) -> bool:
        """Circle or not, from the residuals now (entry rules were applied when the circle was initialised).
        ``line``: ``self._line.fit()`` when the caller has it (None: computed here, as _line_rms does)."""
        if self._circle is None or self.model_choice == "constant_velocity":
            return False
        if self.model_choice == "circle":
            return True
        if not self._circle_fits():
            return False
        line_rms = self._line_rms() if line is None else line[3]
        return line_rms > 1.2 * self.circle_rms_m()

    def _init_circle(self, forced: bool, line_rms: float) -> None:
        arr = np.asarray(self._buf, float)
        t, P = arr[:, 0], arr[:, 1:]
        self.counters["circle_fits"] += 1
        try:
            fit = fit_circular_motion(t, P)
        except (ValueError, np.linalg.LinAlgError):
            return
        if not (math.isfinite(fit.rms_m) and 0 < fit.radius_m <= self.max_path_radius_m):
            return
        if fit.arc_rad < self.min_arc_rad:
            return  # too short an arc: centre and rate are not determined yet (forced or not)
        if not forced:
            sigma = self.meas_std_m
            if not (fit.rms_m <= 3.0 * sigma and line_rms > 1.5 * fit.rms_m):
                return
        t_last = float(t[-1])
        # the fit's residual, not the nominal noise, scales its covariance (a poor fit is trusted less)
        sigma_fit = max(fit.rms_m / math.sqrt(2.0), self.meas_std_m)
        P0 = circle_fit_covariance(t, fit, t_last, sigma_fit)
        self._circle = _CircleEKF(fit, t_last, P0, self.meas_std_m)
        self._c_w, self._c_r2 = 1.0, fit.rms_m**2

    # ---- estimates -------------------------------------------------------------------------------
    def estimate(self, t_s: float) -> ObstacleEstimate:
        """The estimate predicted to t_s. Raises NoEstimate before the first accepted sample.

        Asked once per mocap sample by the app (mission.tracks shares it among the vehicles), so it is built
        without the dataclass's per-field setattrs and the line fit is computed once."""
        if not self._buf:
            raise NoEstimate("no accepted obstacle sample yet")
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"estimate time must be finite, got {t_s!r}")
        age = t - self._last_t
        n = len(self._buf)
        c = self._circle
        line = self._line.fit() if n >= 3 else None  # _line_rms and the static test share it
        if c is not None and self._choose_circle(line):
            (px, py), (vx, vy), (ax, ay) = c.state(t)
            cx, cy, R, _phi, w = c.x
            return _estimate(np.array([px, py]), np.array([vx, vy]), np.array([ax, ay]), self.radius_m,
                             "circle", t, age, self.circle_rms_m(), n, np.array([cx, cy]), abs(R), w)
        if n == 1:
            p0 = np.array(self._buf[0][1:])
            return _estimate(p0, np.zeros(2), np.zeros(2), self.radius_m, "static", t, age, math.nan, n)
        quality = math.nan
        if line is not None:
            pm, v, _tm, quality = line
            # a short track's line speed is noise-dominated (0.5 m/s std over 3 samples at 5 mm): do not call
            # it static before it has been watched for a while
            if self._last_t - self._first_t >= self.min_static_span_s and math.hypot(*v) < self.static_speed_mps:
                return _estimate(np.array(pm), np.zeros(2), np.zeros(2), self.radius_m, "static", t, age, quality, n)
        x, y, vx, vy = self.cv_prediction(t)
        return _estimate(np.array([x, y]), np.array([vx, vy]), np.zeros(2), self.radius_m, "constant_velocity", t,
                         age, quality, n)


_new = object.__new__


def _estimate(p: Array, v: Array, a: Array, radius_m: float, model: MotionModel, t_s: float, age_s: float,
              quality: float, n_samples: int, center_enu_m: Array | None = None, path_radius_m: float | None = None,
              omega_radps: float | None = None) -> ObstacleEstimate:
    """ObstacleEstimate(...) with its fields set through __dict__ (what the frozen dataclass's __init__ sets, at
    a third of its cost: twelve frozen setattrs are most of an estimate's price)."""
    e = _new(ObstacleEstimate)
    e.__dict__.update(p=p, v=v, a=a, radius_m=radius_m, model=model, t_s=t_s, age_s=age_s, quality=quality,
                      n_samples=n_samples, center_enu_m=center_enu_m, path_radius_m=path_radius_m,
                      omega_radps=omega_radps)
    return e

class WindowFitTracker:
    """The window-refit estimator (the speed and accuracy baseline of :class:`ObstacleTracker`): a CV Kalman
    filter plus circle and line fits over the whole sliding window, redone at most every ``refit_interval_s``.

    Parameters: ``radius_m`` the obstacle body radius (passed through to the estimate); ``meas_std_m`` the
    mocap position noise std; ``accel_psd`` the CV filter's white-acceleration PSD; ``window_s`` the circle /
    line fit window; ``min_arc_rad`` the arc the window must cover before the circle is trusted;
    ``static_speed_mps`` below which (window line-fit speed, once the window spans ``min_static_span_s``) the
    obstacle is static; ``max_gap_s`` the gap that
    restarts the track; ``model`` "auto", or a forced "constant_velocity" / "circle" (the circle still falls
    back to the filter until a fit is possible); ``refit_interval_s`` rate limit of the window fits.
    """

    def __init__(self, radius_m: float, *, meas_std_m: float = 0.005, accel_psd: float = 0.002,
                 window_s: float = 6.0, min_arc_rad: float = 0.3, min_samples: int = 10,
                 static_speed_mps: float = 0.02, max_gap_s: float = 2.0, max_path_radius_m: float = 50.0,
                 model: EstimatorChoice = "auto", refit_interval_s: float = 0.05, max_window_samples: int = 2000,
                 min_static_span_s: float = 0.3) -> None:
        _check_tracker_args(radius_m, meas_std_m, model)
        self.radius_m = float(radius_m)
        self.meas_std_m = float(meas_std_m)
        self.window_s, self.min_arc_rad, self.min_samples = float(window_s), float(min_arc_rad), int(min_samples)
        self.static_speed_mps, self.max_gap_s = float(static_speed_mps), float(max_gap_s)
        self.max_path_radius_m, self.model_choice = float(max_path_radius_m), model
        self.refit_interval_s = float(refit_interval_s)
        self.min_static_span_s = float(min_static_span_s)
        self.kf = ConstantVelocityKF(meas_std_m=meas_std_m, accel_psd=accel_psd)
        self._buf: deque[tuple[float, float, float]] = deque(maxlen=max_window_samples)
        self.counters = {"accepted": 0, "rejected_nonfinite": 0, "dropped_duplicate": 0,
                         "dropped_out_of_order": 0, "resets": 0}
        self._last_t = -math.inf
        self._fit_t = -math.inf
        self._fit_n = -1
        self._circle: CircleFit | None = None
        self._line: tuple[Array, Array, float, float] | None = None
        self._is_circle = False

    def reset(self) -> None:
        self._buf.clear()
        self._last_t = -math.inf
        self._circle, self._line, self._is_circle = None, None, False
        self._fit_t, self._fit_n = -math.inf, -1

    @property
    def n_samples(self) -> int:
        return len(self._buf)

    def update(self, t_s: float, p_meas_enu_m: ArrayLike) -> bool:
        """Add one position sample; returns whether it was accepted (never raises on bad data)."""
        try:
            t = float(t_s)
            p = np.asarray(p_meas_enu_m, float).reshape(-1)[:2]
        except (TypeError, ValueError):
            self.counters["rejected_nonfinite"] += 1
            return False
        if p.shape != (2,) or not (math.isfinite(t) and np.all(np.isfinite(p))):
            self.counters["rejected_nonfinite"] += 1
            return False
        if t == self._last_t:
            self.counters["dropped_duplicate"] += 1
            return False
        if t < self._last_t:
            self.counters["dropped_out_of_order"] += 1
            return False
        if self._buf and t - self._last_t > self.max_gap_s:
            self.reset()
            self.counters["resets"] += 1
        if not self._buf:
            self.kf.reset(t, p)
        else:
            self.kf.update(t, p)
        self._buf.append((t, float(p[0]), float(p[1])))
        while self._buf and self._buf[0][0] < t - self.window_s:
            self._buf.popleft()
        self._last_t = t
        self.counters["accepted"] += 1
        return True

    def _refit(self) -> None:
        n = len(self._buf)
        if self._fit_t == self._last_t:
            return  # nothing new since the last fit
        if (self._fit_t > -math.inf and self._fit_n >= self.min_samples
                and self._last_t - self._fit_t < self.refit_interval_s):
            return  # rate-limited: the window fits cost O(window) each
        self._fit_t, self._fit_n = self._last_t, n
        if n < 3:
            self._line, self._circle, self._is_circle = None, None, False
            return
        arr = np.asarray(self._buf, float)
        t, P = arr[:, 0], arr[:, 1:]
        self._line = fit_line_motion(t, P)
        self._circle = None
        if n >= self.min_samples and self.model_choice != "constant_velocity":
            try:
                fit = fit_circular_motion(t, P)
            except (ValueError, np.linalg.LinAlgError):
                fit = None
            if fit is not None and math.isfinite(fit.rms_m) and 0 < fit.radius_m <= self.max_path_radius_m:
                self._circle = fit
        self._is_circle = self._choose_circle()

    def _choose_circle(self) -> bool:
        c, line = self._circle, self._line
        if c is None or line is None:
            return False
        if self.model_choice == "circle":
            return True
        sigma = self.meas_std_m
        # hysteresis: easier to stay a circle than to become one (no flapping at the thresholds)
        rms_ok = c.rms_m <= (4.0 if self._is_circle else 3.0) * sigma
        better = line[3] > (1.2 if self._is_circle else 1.5) * c.rms_m and line[3] > 2.0 * sigma
        return rms_ok and better and c.arc_rad >= self.min_arc_rad

    def estimate(self, t_s: float) -> ObstacleEstimate:
        """The estimate predicted to t_s. Raises NoEstimate before the first accepted sample."""
        if not self._buf:
            raise NoEstimate("no accepted obstacle sample yet")
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"estimate time must be finite, got {t_s!r}")
        self._refit()
        age = t - self._last_t
        n = len(self._buf)
        if self._is_circle and self._circle is not None:
            c = self._circle
            p, v, a = c.state(t)
            return ObstacleEstimate(p, v, a, self.radius_m, "circle", t, age, c.rms_m, n,
                                    c.center_enu_m.copy(), c.radius_m, c.omega_radps)
        line = self._line
        span = self._last_t - self._buf[0][0]
        # a short window's line-fit speed is noise-dominated (0.5 m/s std over 3 samples at 5 mm): do not call a
        # track static before it has been watched for a while
        if line is not None and span >= self.min_static_span_s and np.linalg.norm(line[1]) < self.static_speed_mps:
            return ObstacleEstimate(line[0].copy(), np.zeros(2), np.zeros(2), self.radius_m, "static", t, age,
                                    line[3], n)
        if n == 1:
            p0 = np.array(self._buf[0][1:])
            return ObstacleEstimate(p0, np.zeros(2), np.zeros(2), self.radius_m, "static", t, age, math.nan, n)
        x, _ = self.kf.predict(t)
        quality = line[3] if line is not None else math.nan
        return ObstacleEstimate(x[:2].copy(), x[2:].copy(), np.zeros(2), self.radius_m, "constant_velocity", t, age,
                                quality, n)
