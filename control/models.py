"""Vehicle models in the strict-feedback form of the paper (Eq. ``eqn: sys``):

    p_dot = upsilon,    upsilon_dot = f_v(x) + h_v(x) (u + d),    ||d||_inf <= d_bar

Each model gives the map native state -> (p, upsilon), f_v, h_v, h_v^-1, the TRUE native
dynamics used by the simulator and the emulator, and the singular-value bounds of Lemma 3.1.

Native states (ENU world frame, SI units, radians), all functions broadcast over leading axes:

- ``DoubleIntegrator`` (quadrotor in altitude hold): x = [px, py, vx, vy], u = [ax, ay].
- ``Unicycle`` (differential drive, Eq. ``eqn: converted unicycle model``):
  x = [px, py, theta, v], u = [v_dot, theta_dot].
- ``Ackermann`` (kinematic bicycle, Eq. ``eqn: ackermann drive`` / ``eqn: converted ackermann drive``):
  x = [px, py, delta1, v, delta3], u = [v_dot, delta3_dot], with slip angle
  delta2 = atan(kappa tan delta3), kappa = l_r / (l_r + l_f), and psi = delta1 + delta2.

For the rovers h_v is singular at v = 0 (Assumption ``ass:forward_motion``): callers keep v >= v_min > 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, ClassVar, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
VehicleKind = Literal["quadrotor", "ackermann", "diffdrive"]


def _mat2(a00: Array, a01: Array, a10: Array, a11: Array) -> Array:
    """Stack four broadcastable arrays into (..., 2, 2)."""
    a00, a01, a10, a11 = np.broadcast_arrays(a00, a01, a10, a11)
    return np.stack([np.stack([a00, a01], -1), np.stack([a10, a11], -1)], -2)


class PlanarModel(Protocol):
    """What the SMC, the C3BF and the simulators need from a vehicle model."""

    kind: ClassVar[VehicleKind]
    state_names: ClassVar[tuple[str, ...]]

    def position(self, x: ArrayLike) -> Array:
        """p of Eq. ``eqn: sys``: planar position (..., 2), ENU, m."""
        ...

    def velocity(self, x: ArrayLike) -> Array:
        """upsilon = p_dot of Eq. ``eqn: sys`` (..., 2), ENU, m/s."""
        ...

    def f_v(self, x: ArrayLike) -> Array:
        """Drift f_v(x) of Eq. ``eqn: sys`` (..., 2), m/s^2."""
        ...

    def h_v(self, x: ArrayLike) -> Array:
        """Input matrix h_v(x) of Eq. ``eqn: sys`` (..., 2, 2): upsilon_dot = f_v + h_v (u + d)."""
        ...

    def h_v_inv(self, x: ArrayLike) -> Array:
        """h_v(x)^-1 (..., 2, 2), used by the SMC law (Eq. ``eqn:control_law_simplified``)."""
        ...

    def native_dynamics(self, x: ArrayLike, w: ArrayLike) -> Array:
        """True native x_dot for the total matched input w = u + d (what the simulator integrates)."""
        ...

    def state_from_pose(self, p_enu_m: ArrayLike, yaw_enu_rad: float, speed_mps: float, steer_rad: float = 0.0) -> Array:
        """Native state from a pose (ENU, m, rad), a signed speed (m/s) and, for the Ackermann, a steering
        angle (rad)."""
        ...

    def speed(self, x: ArrayLike) -> Array:
        """Speed (m/s): signed forward speed v for the rovers, |upsilon| for the quadrotor."""
        ...

    def heading(self, x: ArrayLike) -> Array:
        """Heading (rad, ENU, counter-clockwise from x): the body yaw for the rovers, the velocity direction
        for the quadrotor."""
        ...


@dataclass(frozen=True)
class DoubleIntegrator:
    """Quadrotor in altitude hold: p_dot = v, v_dot = a + d (f_v = 0, h_v = I)."""

    kind: ClassVar[VehicleKind] = "quadrotor"
    state_names: ClassVar[tuple[str, ...]] = ("px", "py", "vx", "vy")

    def position(self, x: ArrayLike) -> Array:
        return np.asarray(x, float)[..., 0:2]

    def velocity(self, x: ArrayLike) -> Array:
        return np.asarray(x, float)[..., 2:4]

    def f_v(self, x: ArrayLike) -> Array:
        return np.zeros(np.shape(x)[:-1] + (2,))

    def h_v(self, x: ArrayLike) -> Array:
        return np.broadcast_to(np.eye(2), np.shape(x)[:-1] + (2, 2)).copy()

    def h_v_inv(self, x: ArrayLike) -> Array:
        return self.h_v(x)

    def native_dynamics(self, x: ArrayLike, w: ArrayLike) -> Array:
        """x_dot for total matched input w = u + d."""
        x = np.asarray(x, float)
        w = np.asarray(w, float)
        return np.concatenate([x[..., 2:4], np.broadcast_to(w, x.shape[:-1] + (2,))], -1)

    def state_from_pose(self, p_enu_m: ArrayLike, yaw_enu_rad: float, speed_mps: float, steer_rad: float = 0.0) -> Array:
        p = np.asarray(p_enu_m, float)[:2]
        return np.array([p[0], p[1], speed_mps * np.cos(yaw_enu_rad), speed_mps * np.sin(yaw_enu_rad)])

    def speed(self, x: ArrayLike) -> Array:
        return np.linalg.norm(self.velocity(x), axis=-1)

    def heading(self, x: ArrayLike) -> Array:
        v = self.velocity(x)
        return np.arctan2(v[..., 1], v[..., 0])

    def sigma_bounds(self) -> tuple[float, float]:
        """Singular values of h_v = I: both 1."""
        return 1.0, 1.0


@dataclass(frozen=True)
class Unicycle:
    """Differential drive, Eq. ``eqn: converted unicycle model``.

    upsilon = v [cos theta, sin theta];  upsilon_dot = [[c, -v s], [s, v c]] (u + d), f_v = 0.
    """

    kind: ClassVar[VehicleKind] = "diffdrive"
    state_names: ClassVar[tuple[str, ...]] = ("px", "py", "theta", "v")

    def position(self, x: ArrayLike) -> Array:
        return np.asarray(x, float)[..., 0:2]

    def velocity(self, x: ArrayLike) -> Array:
        x = np.asarray(x, float)
        return x[..., 3:4] * np.stack([np.cos(x[..., 2]), np.sin(x[..., 2])], -1)

    def f_v(self, x: ArrayLike) -> Array:
        return np.zeros(np.shape(x)[:-1] + (2,))

    def h_v(self, x: ArrayLike) -> Array:
        x = np.asarray(x, float)
        c, s, v = np.cos(x[..., 2]), np.sin(x[..., 2]), x[..., 3]
        return _mat2(c, -v * s, s, v * c)

    def h_v_inv(self, x: ArrayLike) -> Array:
        """Inverse of h_v = R(theta) diag(1, v): diag(1, 1/v) R(theta)^T; singular at v = 0."""
        x = np.asarray(x, float)
        c, s, v = np.cos(x[..., 2]), np.sin(x[..., 2]), x[..., 3]
        return _mat2(c, s, -s / v, c / v)

    def native_dynamics(self, x: ArrayLike, w: ArrayLike) -> Array:
        """[x_dot, y_dot, theta_dot, v_dot] = [v c, v s, w2, w1] for w = u + d."""
        x = np.asarray(x, float)
        w = np.broadcast_to(np.asarray(w, float), x.shape[:-1] + (2,))
        th, v = x[..., 2], x[..., 3]
        return np.stack([v * np.cos(th), v * np.sin(th), w[..., 1], w[..., 0]], -1)

    def state_from_pose(self, p_enu_m: ArrayLike, yaw_enu_rad: float, speed_mps: float, steer_rad: float = 0.0) -> Array:
        p = np.asarray(p_enu_m, float)[:2]
        return np.array([p[0], p[1], yaw_enu_rad, speed_mps])

    def speed(self, x: ArrayLike) -> Array:
        return np.asarray(x, float)[..., 3]

    def heading(self, x: ArrayLike) -> Array:
        return np.asarray(x, float)[..., 2]

    def sigma_bounds(self, v_min: float, v_max: float) -> tuple[float, float]:
        """Singular values of h_v are 1 and |v| (the unicycle analogue of Lemma 3.1)."""
        return min(1.0, v_min), max(1.0, v_max)


@dataclass(frozen=True)
class Ackermann:
    """Kinematic bicycle (F1Tenth), Eqs. ``eqn: ackermann drive`` and ``eqn: converted ackermann drive``.

    delta2 = atan(kappa tan delta3), psi = delta1 + delta2,
    f_v = (v^2 / l_r) sin(delta2) [-sin psi, cos psi],
    h_v = [[cos psi, -K(delta3) v sin psi], [sin psi, K(delta3) v cos psi]],
    K(delta3) = d delta2 / d delta3 = kappa sec^2(delta3) / (1 + kappa^2 tan^2(delta3)).

    The steering angle delta3 is a state outside (p, upsilon): with (p, upsilon) fixed it evolves as
    delta3_dot = u2 + d2, a hidden dynamic that is stable only for v > 0 (keep v > 0).
    """

    l_f_m: float = 0.17145
    l_r_m: float = 0.15875

    kind: ClassVar[VehicleKind] = "ackermann"
    state_names: ClassVar[tuple[str, ...]] = ("px", "py", "delta1", "v", "delta3")

    @property
    def kappa(self) -> float:
        return self.l_r_m / (self.l_r_m + self.l_f_m)

    def slip(self, delta3: ArrayLike) -> Array:
        """Slip angle delta2 = atan(kappa tan delta3)."""
        return np.arctan(self.kappa * np.tan(np.asarray(delta3, float)))

    def steer_gain(self, delta3: ArrayLike) -> Array:
        """K(delta3) = d delta2 / d delta3 (the paper's script-K)."""
        t = np.tan(np.asarray(delta3, float))
        k = self.kappa
        return k * (1.0 + t * t) / (1.0 + k * k * t * t)

    def steer_for_curvature(self, curvature_per_m: ArrayLike) -> Array:
        """Quasi-static steering angle delta3 that drives a path of curvature kappa_path (1/m).

        Eq. ``eqn: ackermann drive``: the course turns at delta1_dot = v sin(delta2) / l_r, so a path of
        curvature c needs sin(delta2) = c l_r and delta3 = atan(tan(delta2) / kappa). NaN where |c| l_r > 1
        (no steering angle gives that curvature). The one place this inverse is written.
        """
        x = np.asarray(curvature_per_m, float) * self.l_r_m
        d2 = np.where(np.abs(x) <= 1.0, np.arcsin(np.clip(x, -1.0, 1.0)), np.nan)
        return np.arctan(np.tan(d2) / self.kappa)

    def yaw_rate(self, speed_mps: float, delta3_rad: float) -> float:
        """Body yaw rate delta1_dot = v sin(delta2) / l_r, delta2 = atan(kappa tan delta3) (scalar)."""
        return speed_mps / self.l_r_m * math.sin(math.atan(self.kappa * math.tan(delta3_rad)))

    def steer_for_yaw_rate(self, yaw_rate_radps: float, speed_mps: float, steer_max_rad: float) -> float:
        """Steering angle giving body yaw rate r at speed v: :meth:`steer_for_curvature` of r / v, clipped to
        +-steer_max (scalar). At |v| < 1e-3 m/s no steering angle gives a yaw rate: 0 (wheels straight)."""
        if abs(speed_mps) < 1e-3:
            return 0.0
        k = self.kappa
        # sin(delta2) beyond the largest reachable slip angle is clipped first (no asin domain error)
        s2_max = math.sin(math.atan(k * math.tan(steer_max_rad)))
        s2 = max(-s2_max, min(s2_max, yaw_rate_radps * self.l_r_m / speed_mps))
        delta3 = math.atan(math.tan(math.asin(s2)) / k)
        return max(-steer_max_rad, min(steer_max_rad, delta3))

    def course(self, x: ArrayLike) -> Array:
        """Velocity direction psi = delta1 + delta2."""
        x = np.asarray(x, float)
        return x[..., 2] + self.slip(x[..., 4])

    def position(self, x: ArrayLike) -> Array:
        return np.asarray(x, float)[..., 0:2]

    def velocity(self, x: ArrayLike) -> Array:
        x = np.asarray(x, float)
        psi = self.course(x)
        return x[..., 3:4] * np.stack([np.cos(psi), np.sin(psi)], -1)

    def f_v(self, x: ArrayLike) -> Array:
        x = np.asarray(x, float)
        psi, v = self.course(x), x[..., 3]
        mag = v * v / self.l_r_m * np.sin(self.slip(x[..., 4]))
        return mag[..., None] * np.stack([-np.sin(psi), np.cos(psi)], -1)

    def h_v(self, x: ArrayLike) -> Array:
        x = np.asarray(x, float)
        psi, v = self.course(x), x[..., 3]
        kv = self.steer_gain(x[..., 4]) * v
        c, s = np.cos(psi), np.sin(psi)
        return _mat2(c, -kv * s, s, kv * c)

    def h_v_inv(self, x: ArrayLike) -> Array:
        """h_v = R(psi) diag(1, K v) (Lemma 3.1 proof) so h_v^-1 = diag(1, 1/(K v)) R(psi)^T."""
        x = np.asarray(x, float)
        psi, v = self.course(x), x[..., 3]
        kv = self.steer_gain(x[..., 4]) * v
        c, s = np.cos(psi), np.sin(psi)
        return _mat2(c, s, -s / kv, c / kv)

    def native_dynamics(self, x: ArrayLike, w: ArrayLike) -> Array:
        """[x_dot, y_dot, delta1_dot, v_dot, delta3_dot] of Eq. ``eqn: ackermann drive`` for w = u + d."""
        x = np.asarray(x, float)
        w = np.broadcast_to(np.asarray(w, float), x.shape[:-1] + (2,))
        psi, v = self.course(x), x[..., 3]
        d1_dot = v / self.l_r_m * np.sin(self.slip(x[..., 4]))
        return np.stack([v * np.cos(psi), v * np.sin(psi), d1_dot, w[..., 0], w[..., 1]], -1)

    def state_from_pose(self, p_enu_m: ArrayLike, yaw_enu_rad: float, speed_mps: float, steer_rad: float = 0.0) -> Array:
        """Native state from a body heading delta1 (the mocap/autopilot yaw), speed and steering angle."""
        p = np.asarray(p_enu_m, float)[:2]
        return np.array([p[0], p[1], yaw_enu_rad, speed_mps, steer_rad])

    def speed(self, x: ArrayLike) -> Array:
        return np.asarray(x, float)[..., 3]

    def heading(self, x: ArrayLike) -> Array:
        return np.asarray(x, float)[..., 2]

    def sigma_bounds(self, v_min: float, v_max: float, delta3_max: float) -> tuple[float, float]:
        """Lemma 3.1: sigma_min >= min{1, kappa v_min}, sigma_max <= max{1, K(delta3_max) v_max}.

        For the F1Tenth (v_max = 3 m/s, delta3_max = 0.4 rad) this is max{1, 0.5442 * 3} = 1.633;
        the paper's case study quotes 1.68, which does not follow from its own lemma.
        """
        return min(1.0, self.kappa * v_min), max(1.0, float(self.steer_gain(delta3_max)) * v_max)


def make_model(kind: VehicleKind, l_f_m: float = 0.17145, l_r_m: float = 0.15875) -> PlanarModel:
    """The model of a vehicle kind (geometry used only by the Ackermann)."""
    if kind == "quadrotor":
        return DoubleIntegrator()
    if kind == "diffdrive":
        return Unicycle()
    if kind == "ackermann":
        return Ackermann(l_f_m=l_f_m, l_r_m=l_r_m)
    raise ValueError(f"unknown vehicle kind {kind!r}: expected 'quadrotor', 'ackermann' or 'diffdrive'")


# ---------------------------------------------------------------------------------------------- one state in floats
ScalarDyn = Callable[[tuple[float, ...], float, float], tuple[float, ...]]


def _di(model: DoubleIntegrator) -> ScalarDyn:
    def f(x: tuple[float, ...], w0: float, w1: float) -> tuple[float, ...]:
        return (x[2], x[3], w0, w1)

    return f


def _uni(model: Unicycle) -> ScalarDyn:
    cos, sin = math.cos, math.sin

    def f(x: tuple[float, ...], w0: float, w1: float) -> tuple[float, ...]:
        th, v = x[2], x[3]
        return (v * cos(th), v * sin(th), w1, w0)

    return f


def _ack(model: Ackermann) -> ScalarDyn:
    cos, sin, atan, tan = math.cos, math.sin, math.atan, math.tan
    k, l_r = model.kappa, model.l_r_m

    def f(x: tuple[float, ...], w0: float, w1: float) -> tuple[float, ...]:
        d2 = atan(k * tan(x[4]))
        psi, v = x[2] + d2, x[3]
        return (v * cos(psi), v * sin(psi), v / l_r * sin(d2), w0, w1)

    return f


_SCALAR: dict[type, Callable[[Any], ScalarDyn]] = {DoubleIntegrator: _di, Unicycle: _uni, Ackermann: _ack}


def scalar_dynamics(model: PlanarModel) -> ScalarDyn:
    """``model.native_dynamics`` of one state in plain floats: f(x, w0, w1) -> x_dot (the per-tick and
    per-physics-step path, where numpy's per-call overhead on 5-element arrays would dominate; equal to the
    array form to rounding, tests/test_models.py)."""
    try:
        return _SCALAR[type(model)](model)
    except KeyError:
        raise TypeError(f"no scalar dynamics for {type(model).__name__}") from None
