"""Obstacle motion estimation from positions only (mocap): p, upsilon, upsilon_dot of each obstacle.

The C3BF needs the obstacle velocity (L_f h in relative coordinates) and acceleration (L_t h), and
Assumption ``ass:obstacle_motion`` says each obstacle moves either with constant velocity or on a circle
with constant angular rate. Mocap gives noisy, irregularly timed positions, so per obstacle we run

* a constant-velocity Kalman filter (state [p, v], white-acceleration process noise of spectral density
  ``accel_psd``, exact discretisation for the actual dt of every sample), and
* a circular-motion fit over a sliding window: algebraic circle fit (Taubin, which is unbiased on
  short arcs where Kasa's fit shrinks the radius), then angle vs time by least squares on the unwrapped
  phase, refined by Gauss-Newton on the full model p(t) = c + R [cos(phi0 + w t), sin(phi0 + w t)],

and choose by fit quality: the circle when it explains the window to about the measurement noise, covers
a minimum arc, and beats a straight-line (constant-velocity) fit of the same window clearly; static when
the window's speed is below a threshold; otherwise the Kalman filter's constant velocity. The circle gives
upsilon_dot = -w^2 (p - c). Estimates are predicted to the query time (``age_s`` = query - last sample).

Robustness: non-finite samples are rejected, samples with a timestamp equal to (duplicate) or older than
(out of order) the newest accepted one are dropped, and a gap longer than ``max_gap_s`` restarts the track
(the phase unwrap and the filter would otherwise bridge unknown motion). All counted in ``counters``.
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


class ObstacleTracker:
    """Track one obstacle from position samples; see the module docstring for the method.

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
        if not radius_m >= 0:
            raise ValueError(f"radius_m must be >= 0, got {radius_m}")
        if not meas_std_m > 0:
            raise ValueError(f"meas_std_m must be > 0, got {meas_std_m}")
        if model not in ("auto", "constant_velocity", "circle"):
            raise ValueError(f"estimator model must be auto, constant_velocity or circle, got {model!r}")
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
