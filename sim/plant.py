"""The true vehicle of a simulation: native state, RK4 under a zero-order-hold input and the matched
disturbance, shared by `coneguard simulate` (a batch of episodes) and the perfect-autopilot backend
(one vehicle), so both integrate the same way (Eq. ``eqn: sys`` with w = u + d held over a control tick).

Why not ``sim.physics.rk4_step`` on arrays for one vehicle: a batch of one makes every RK4 stage a
handful of numpy calls on 5-element arrays, where numpy's per-call overhead is most of the cost (it was
~60 % of a `coneguard simulate` run). For one episode the same RK4 runs on plain floats with the
model's native dynamics in floats (``control.models.scalar_dynamics``, tested against the array form);
batches keep the vectorised path.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from control.models import PlanarModel, ScalarDyn, scalar_dynamics
from sim.physics import rk4_step

Array = NDArray[np.float64]


def substeps(control_rate_hz: float, physics_rate_hz: float) -> tuple[int, float]:
    """(physics steps per control tick, their length): the tick split into equal RK4 steps of at most
    1 / physics_rate_hz."""
    ctrl_dt = 1.0 / control_rate_hz
    n_sub = max(1, int(math.ceil(physics_rate_hz / control_rate_hz - 1e-9)))
    return n_sub, ctrl_dt / n_sub


def _rk4_scalar(f: ScalarDyn, x: tuple[float, ...], w0: float, w1: float, h: float) -> tuple[float, ...]:
    k1 = f(x, w0, w1)
    h2 = 0.5 * h
    k2 = f(tuple(a + h2 * b for a, b in zip(x, k1)), w0, w1)
    k3 = f(tuple(a + h2 * b for a, b in zip(x, k2)), w0, w1)
    k4 = f(tuple(a + h * b for a, b in zip(x, k3)), w0, w1)
    h6 = h / 6.0
    return tuple(a + h6 * (b + 2.0 * c + 2.0 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4))


# ---------------------------------------------------------------------------------------------- the plant
class Plant:
    """B independent true vehicles of one model: x (B, n), integrated with RK4 steps of ``step_s``.

    ``disturbance(t, x) -> (B, 2)`` is the matched disturbance (sim.physics), evaluated at each step's
    start; one with a ``grid(ts) -> (K, B, 2)`` method is evaluated for a whole tick at once. The
    Ackermann's steering servo stops at ``steer_max_rad`` (as a real one does; the model's
    delta3_dot = u2 + d2 alone would let it steer to pi/2).
    """

    def __init__(self, model: PlanarModel, x0: Array, disturbance: Any, step_s: float,
                 steer_max_rad: float | None = None) -> None:
        self.model = model
        self.x = np.array(x0, float, ndmin=2)
        self.disturbance = disturbance
        self.step_s = float(step_s)
        self.steer_max_rad = steer_max_rad if model.kind == "ackermann" else None
        self._f = scalar_dynamics(model) if self.x.shape[0] == 1 else None

    def _d(self, t0_s: float, n: int) -> Array:
        ts = t0_s + np.arange(n) * self.step_s
        grid = getattr(self.disturbance, "grid", None)
        if grid is not None:
            return np.asarray(grid(ts), float)
        return np.stack([np.asarray(self.disturbance(float(t), self.x), float) for t in ts])

    def integrate(self, x: Array, u: Array, t0_s: float, n: int, positions: Array | None = None) -> tuple[Array, Array]:
        """x after ``n`` steps from time ``t0_s`` with u (B, 2) held; returns (x, max ||d||_inf per episode).

        ``positions`` (n, B, 2), when given, receives the position after each step (the clearance is
        checked at every physics step, so a collision between two ticks is not missed). ``x`` is not
        modified; :meth:`advance` commits.
        """
        u = np.asarray(u, float).reshape(x.shape[0], 2)
        d = self._d(t0_s, n)  # (n, B, 2)
        d_max = np.abs(d).max(axis=(0, 2)) if n else np.zeros(x.shape[0])
        h = self.step_s
        smax = self.steer_max_rad
        if self._f is not None:
            f = self._f
            xs = tuple(float(v) for v in x[0])
            u0, u1 = float(u[0, 0]), float(u[0, 1])
            dl = d[:, 0, :].tolist()
            for s in range(n):
                xs = _rk4_scalar(f, xs, u0 + dl[s][0], u1 + dl[s][1], h)
                if smax is not None and not -smax <= xs[4] <= smax:
                    xs = (*xs[:4], min(smax, max(-smax, xs[4])))
                if positions is not None:
                    positions[s, 0, 0], positions[s, 0, 1] = xs[0], xs[1]
            return np.array([xs]), d_max
        dyn = self.model.native_dynamics
        for s in range(n):
            x = rk4_step(dyn, x, u + d[s], h)
            if smax is not None:
                np.clip(x[:, 4], -smax, smax, out=x[:, 4])
            if positions is not None:
                positions[s] = x[:, 0:2]
        return x, d_max

    def advance(self, u: Array, t0_s: float, n: int, positions: Array | None = None) -> Array:
        """Integrate the plant's own state ``n`` steps from ``t0_s`` with u held; returns max ||d||_inf."""
        self.x, d_max = self.integrate(self.x, u, t0_s, n, positions)
        return d_max
