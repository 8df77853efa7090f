"""The terms of Eq. ``eqn: sys`` the safety filter needs at one state, as plain floats.

``kinematics_of(model)`` returns a function x_native -> (px, py, vx, vy, fx, fy, h00, h01, h10, h11, v, delta3):
p, upsilon, f_v, h_v (row-major), the longitudinal speed (rovers; ||upsilon|| for the quadrotor) and the
steering angle (Ackermann; 0 otherwise). They are the closed forms of control.models written for one state
(tests check them against the models); the generic path calls the model itself.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from control.models import Ackermann, DoubleIntegrator, Unicycle

Kin = tuple[float, float, float, float, float, float, float, float, float, float, float, float]


def _quad(x: NDArray[np.float64]) -> Kin:
    px, py, vx, vy = x.tolist()
    return px, py, vx, vy, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, math.hypot(vx, vy), 0.0


def _unicycle(x: NDArray[np.float64]) -> Kin:
    px, py, th, v = x.tolist()
    c, s = math.cos(th), math.sin(th)
    return px, py, v * c, v * s, 0.0, 0.0, c, -v * s, s, v * c, v, 0.0


def _ackermann(model: Ackermann) -> Callable[[NDArray[np.float64]], Kin]:
    kap, l_r = model.kappa, model.l_r_m

    def kin(x: NDArray[np.float64]) -> Kin:
        px, py, d1, v, d3 = x.tolist()
        t = math.tan(d3)
        d2 = math.atan(kap * t)
        c, s = math.cos(d1 + d2), math.sin(d1 + d2)
        kv = kap * (1.0 + t * t) / (1.0 + kap * kap * t * t) * v
        fmag = v * v / l_r * math.sin(d2)
        return px, py, v * c, v * s, -fmag * s, fmag * c, c, -kv * s, s, kv * c, v, d3

    return kin


def _generic(model) -> Callable[[NDArray[np.float64]], Kin]:
    def kin(x: NDArray[np.float64]) -> Kin:
        (px, py), (vx, vy), (fx, fy) = model.position(x).tolist(), model.velocity(x).tolist(), model.f_v(x).tolist()
        (h00, h01), (h10, h11) = np.asarray(model.h_v(x), float).tolist()
        d3 = float(x[4]) if x.shape[0] > 4 else 0.0
        return px, py, vx, vy, fx, fy, h00, h01, h10, h11, float(model.speed(x)), d3

    return kin


def kinematics_of(model) -> Callable[[NDArray[np.float64]], Kin]:
    """The per-state kinematics function of a control.models model (see module doc)."""
    if isinstance(model, DoubleIntegrator):
        return _quad
    if isinstance(model, Unicycle):
        return _unicycle
    if isinstance(model, Ackermann):
        return _ackermann(model)
    return _generic(model)
