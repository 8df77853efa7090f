"""Collision-cone control barrier functions (Eq. ``eqn:c3bf``), the distance recovery barrier and the
soft actuator / model-regularity barriers (Eq. ``eq:constraint_generic``), as QP rows ``A u >= b``.

Pure numpy, ENU, SI units, vectorized over the N obstacles (no Python loop per obstacle).

Relative coordinates (why they matter: hazard 1 of issue 2)
-----------------------------------------------------------
With a := p_obs - p and b := upsilon_obs - upsilon, the system (Eq. ``eqn: sys``) gives

    a_dot = b,        b_dot = a_obs - f_v - h_v (u + d),

so for any barrier h(a, b)

    h_dot = dh/da . b + dh/db . (a_obs - f_v) - dh/db . h_v (u + d)
          =  L_f h    +     L_t h   +   L_g h (u + d)          with
    L_f h := dh/da . b - dh/db . f_v,    L_t h := dh/db . a_obs,    L_g h := -dh/db . h_v.

The paper defines L_f h over x = [p, upsilon] (and L_t h with the obstacle *acceleration* only). Read
literally, the obstacle's own velocity never enters h_dot: the term dh/da . upsilon_obs is dropped and
a robot facing a moving obstacle under-estimates how fast h falls and collides. Here dh/da . b uses the
full relative velocity, which is the exact derivative (tests check it against finite differences of h
along the true closed-loop motion of all three models).

Robust condition, one row per obstacle (Eq. ``eq:main_qp_tv``, first constraint):

    L_g h u >= -L_f h - L_t h - alpha(h) + ||L_g h||_1 d_bar,       alpha(h) = gamma h,

the worst case of L_g h d over ||d||_inf <= d_bar (Hoelder), computed per row (hazard 2).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterable, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

#: Smoothing of ||b|| (m/s). ||b|| is not differentiable at b = 0, and the cone term of h multiplies it.
#: We use phi(b) = sqrt(||b||^2 + eps^2) - eps, which is C-infinity, satisfies ||b|| - eps <= phi <= ||b||,
#: and so gives h_eps <= h: the smoothed barrier is conservative (h_eps >= 0 implies h >= 0).
DEFAULT_VELOCITY_EPS_MPS = 1e-3

#: Below this value of sqrt(||a||^2 - r^2) (m) the robot is treated as on/inside the obstacle disk:
#: the cone half-angle is undefined there (cos phi -> 0/0 in the gradient), so the row must recover.
INSIDE_TOL_M = 1e-6


@dataclass(frozen=True)
class ObstacleSet:
    """N obstacles as disks (ENU, SI): positions p (N,2), velocities v (N,2), accelerations a (N,2), radii (N,).

    The acceleration is the obstacle's own (Assumption ``ass:obstacle_motion``): 0 for constant velocity,
    -omega^2 (p_obs - p_c) for circular motion. Row i must denote the same track across control ticks
    (the activation hysteresis of the safety filter is kept per index); ``from_estimates`` keeps the order.
    """

    p: Array
    v: Array
    a: Array
    radius_m: Array

    def __post_init__(self) -> None:
        p = np.asarray(self.p, float).reshape(-1, 2)
        n = p.shape[0]
        arrays = {"p": p}
        for name in ("v", "a"):
            arr = np.asarray(getattr(self, name), float)
            if arr.size != 2 * n:
                raise ValueError(f"ObstacleSet.{name} must have shape ({n}, 2), got {arr.shape}")
            arrays[name] = arr.reshape(n, 2)
        rad = np.broadcast_to(np.asarray(self.radius_m, float), (n,)).copy() if n else np.zeros(0)
        if np.any(~np.isfinite(rad)) or np.any(rad < 0):
            raise ValueError(f"ObstacleSet.radius_m must be finite and >= 0, got {rad}")
        for name, arr in arrays.items():
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"ObstacleSet.{name} contains a non-finite value: {arr}")
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "radius_m", rad)

    def __len__(self) -> int:
        return int(self.p.shape[0])

    @classmethod
    def empty(cls) -> "ObstacleSet":
        z = np.zeros((0, 2))
        return cls(z, z, z, np.zeros(0))

    @classmethod
    def from_estimates(cls, estimates: Iterable[Any]) -> "ObstacleSet":
        """From objects with attributes p, v, a (each (2,)) and radius_m (e.g. control.obstacles.ObstacleEstimate)."""
        est = list(estimates)
        if not est:
            return cls.empty()
        return cls(
            np.array([e.p for e in est], float),
            np.array([e.v for e in est], float),
            np.array([e.a for e in est], float),
            np.array([e.radius_m for e in est], float),
        )


class C3BFTerms(NamedTuple):
    """Everything about the C3BF of N obstacles at one state (shapes (N,) or (N,2))."""

    h: Array          # h_c3bf (smoothed, see DEFAULT_VELOCITY_EPS_MPS); -inf where inside the disk
    dh_da: Array      # (N,2) gradient wrt a = p_obs - p
    dh_db: Array      # (N,2) gradient wrt b = v_obs - upsilon
    lf: Array         # L_f h = dh/da . b - dh/db . f_v
    lt: Array         # L_t h = dh/db . a_obs
    lg: Array         # (N,2) L_g h = -dh/db . h_v
    a: Array          # (N,2) relative position p_obs - p
    b: Array          # (N,2) relative velocity v_obs - upsilon
    clearance_m: Array  # ||a|| - r
    range_rate_mps: Array  # d||a||/dt = a.b / ||a||
    inside: Array     # bool (N,): ||a||^2 - r^2 <= INSIDE_TOL_M^2, cone undefined


def c3bf_value(p_rel: ArrayLike, v_rel: ArrayLike, r_m: ArrayLike,
               velocity_eps_mps: float = DEFAULT_VELOCITY_EPS_MPS) -> Array:
    """h_c3bf of Eq. ``eqn:c3bf``: h = <a, b> + ||a|| ||b|| cos(phi),  cos(phi) = sqrt(||a||^2 - r^2)/||a||,

    i.e. h = a.b + ||b|| sqrt(||a||^2 - r^2), with ||b|| smoothed to sqrt(||b||^2 + eps^2) - eps
    (eps = 0 gives the paper's exact value). a = p_obs - p, b = v_obs - upsilon, r = obstacle radius +
    robot radius. h >= 0 iff the relative velocity points outside the collision cone. Returns -inf where
    ||a|| <= r (inside the disk, where the cone is undefined). Broadcasts over leading axes.
    """
    a = np.asarray(p_rel, float)
    b = np.asarray(v_rel, float)
    r = np.asarray(r_m, float)
    s2 = np.einsum("...i,...i->...", a, a) - r * r
    nb2 = np.einsum("...i,...i->...", b, b)
    phi = np.sqrt(nb2 + velocity_eps_mps**2) - velocity_eps_mps
    with np.errstate(invalid="ignore"):
        h = np.einsum("...i,...i->...", a, b) + phi * np.sqrt(np.maximum(s2, 0.0))
    return np.where(s2 <= INSIDE_TOL_M**2, -np.inf, h)


def c3bf_terms(p: ArrayLike, upsilon: ArrayLike, f_v: ArrayLike, h_v: ArrayLike, obs: ObstacleSet,
               robot_radius_m: float, velocity_eps_mps: float = DEFAULT_VELOCITY_EPS_MPS) -> C3BFTerms:
    """h_c3bf (Eq. ``eqn:c3bf``) of every obstacle, its gradients and Lie derivatives in relative coordinates.

    With s = sqrt(||a||^2 - r^2), phi = sqrt(||b||^2 + eps^2) - eps, n_eps = sqrt(||b||^2 + eps^2):
        h = a.b + phi s,   dh/da = b + phi a / s,   dh/db = a + s b / n_eps,
    and L_f h, L_t h, L_g h as in the module docstring. Inside the disk (``inside``), s is clamped to
    INSIDE_TOL_M so the numbers stay finite, h is reported as -inf and the caller must use a recovery row.
    p, upsilon, f_v: (2,); h_v: (2,2) at the robot's current state.
    """
    p = np.asarray(p, float)
    ups = np.asarray(upsilon, float)
    f_v = np.asarray(f_v, float)
    h_v = np.asarray(h_v, float)
    a = obs.p - p
    b = obs.v - ups
    r = obs.radius_m + robot_radius_m
    dist2 = np.einsum("ij,ij->i", a, a)
    s2 = dist2 - r * r
    inside = s2 <= INSIDE_TOL_M**2
    s = np.sqrt(np.maximum(s2, INSIDE_TOL_M**2))
    nb_eps = np.sqrt(np.einsum("ij,ij->i", b, b) + velocity_eps_mps**2)
    phi = nb_eps - velocity_eps_mps
    ab = np.einsum("ij,ij->i", a, b)
    h = ab + phi * s
    dh_da = b + (phi / s)[:, None] * a
    dh_db = a + (s / nb_eps)[:, None] * b
    lf = np.einsum("ij,ij->i", dh_da, b) - dh_db @ f_v
    lt = np.einsum("ij,ij->i", dh_db, obs.a)
    lg = -(dh_db @ h_v)
    dist = np.sqrt(dist2)
    with np.errstate(invalid="ignore", divide="ignore"):
        range_rate = np.where(dist > 0.0, ab / np.where(dist > 0.0, dist, 1.0), 0.0)
    return C3BFTerms(np.where(inside, -np.inf, h), dh_da, dh_db, lf, lt, lg, a, b, dist - r, range_rate, inside)


def c3bf_constraints(p: ArrayLike, upsilon: ArrayLike, f_v: ArrayLike, h_v: ArrayLike, obs: ObstacleSet,
                     robot_radius_m: float, gamma: float, d_bar: float,
                     velocity_eps_mps: float = DEFAULT_VELOCITY_EPS_MPS) -> tuple[Array, Array, Array]:
    """Robust C3BF rows of Eq. ``eq:main_qp_tv``: ``A u >= b`` with, per obstacle,

        A = L_g h,   b = -L_f h - L_t h - gamma h + ||L_g h||_1 d_bar.

    Returns (A (N,2), b (N,), h (N,)). Rows of obstacles inside the disk (h = -inf) get b = +inf so that
    nobody can mistake them for satisfiable constraints: use ``distance_hocbf_constraints`` for them.
    """
    t = c3bf_terms(p, upsilon, f_v, h_v, obs, robot_radius_m, velocity_eps_mps)
    rhs = -t.lf - t.lt - gamma * t.h + np.abs(t.lg).sum(axis=1) * d_bar
    return t.lg, np.where(t.inside, np.inf, rhs), t.h


def distance_hocbf_constraints(p: ArrayLike, upsilon: ArrayLike, f_v: ArrayLike, h_v: ArrayLike, obs: ObstacleSet,
                               robot_radius_m: float, k1: float, k2: float, d_bar: float
                               ) -> tuple[Array, Array, Array]:
    """Recovery rows: the second-order (exponential / high-order) CBF of h_d = ||a||^2 - r^2.

    h_d has relative degree 2: h_d_dot = 2 a.b, h_d_ddot = 2||b||^2 + 2 a.(a_obs - f_v) - 2 a.h_v (u + d).
    With psi1 = h_d_dot + k1 h_d, the condition psi1_dot + k2 psi1 >= 0 (robust to d) is
        -2 a h_v u >= -2||b||^2 - 2 a.(a_obs - f_v) - (k1 + k2) 2 a.b - k1 k2 h_d + ||2 a h_v||_1 d_bar.
    It is defined everywhere (also inside the disk, where it pushes the robot out exponentially) and is
    used for rows that switch on already violated (h_c3bf < 0) or inside the disk; the paper defines no
    such case. For the rovers a h_v != 0 whenever a != 0 and v != 0, so the row keeps control authority.
    Returns (A (N,2), b (N,), h_d (N,)).
    """
    p = np.asarray(p, float)
    ups = np.asarray(upsilon, float)
    a = obs.p - p
    b = obs.v - ups
    r = obs.radius_m + robot_radius_m
    hd = np.einsum("ij,ij->i", a, a) - r * r
    hd_dot = 2.0 * np.einsum("ij,ij->i", a, b)
    drift = 2.0 * np.einsum("ij,ij->i", b, b) + 2.0 * np.einsum("ij,ij->i", a, obs.a - np.asarray(f_v, float))
    lg = -2.0 * (a @ np.asarray(h_v, float))
    rhs = -drift - (k1 + k2) * hd_dot - k1 * k2 * hd + np.abs(lg).sum(axis=1) * d_bar
    return lg, rhs, hd


# --------------------------------------------------------------------------------------------------
# Soft barriers (Eq. eq:constraint_generic):  L_f h_i + L_g h_i u + alpha_i(h_i) >= Delta_i - delta_i
# --------------------------------------------------------------------------------------------------

SpeedFloor = Literal["signed", "paper_symmetric"]


@dataclass(frozen=True)
class SoftRows:
    """Soft barrier rows ``A u + delta >= b`` (delta >= 0 a slack per row), with their barrier values."""

    names: tuple[str, ...]
    A: Array = field(repr=False)   # (n_soft, 2) = L_g h_i
    b: Array = field(repr=False)   # (n_soft,)   = -L_f h_i - gamma_i h_i + ||L_g h_i||_1 d_bar
    h: Array = field(repr=False)   # (n_soft,)


def soft_barrier_names(kind: str, v_min_mps: float, v_max_mps: float, steer_max_rad: float) -> tuple[str, ...]:
    """Which soft barriers a vehicle kind gets (fixed per vehicle: the QP size is fixed at build time).

    quadrotor: "v_max" (||upsilon||^2 <= v_max^2);  diffdrive: "v_min", "v_max";
    ackermann: "v_min", "v_max", "steer". A barrier with an infinite limit is omitted.
    """
    names: list[str] = []
    if kind == "quadrotor":
        if np.isfinite(v_max_mps):
            names.append("v_max")
        return tuple(names)
    if kind not in ("diffdrive", "ackermann"):
        raise ValueError(f"unknown vehicle kind {kind!r}")
    if np.isfinite(v_min_mps):
        names.append("v_min")
    if np.isfinite(v_max_mps):
        names.append("v_max")
    if kind == "ackermann" and np.isfinite(steer_max_rad):
        names.append("steer")
    return tuple(names)


def soft_barrier_rows(kind: str, names: tuple[str, ...], x_native: ArrayLike, upsilon: ArrayLike,
                      f_v: ArrayLike, h_v: ArrayLike, v_min_mps: float, v_max_mps: float, steer_max_rad: float,
                      gamma: float, d_bar: float, speed_floor: SpeedFloor = "signed") -> SoftRows:
    """Rows of Eq. ``eq:constraint_generic`` with alpha_i(h) = gamma h and Delta_i = ||L_g h_i||_1 d_bar.

    Rovers (native v_dot = u1 + d1, delta3_dot = u2 + d2, so L_f = 0 and L_g is a unit row):
      - "v_min":  h = v - v_min,  L_g = [1, 0]. A SIGNED barrier on the longitudinal speed v. The paper's
        h = upsilon'upsilon - v_min^2 is symmetric in v: its L_g = [2v, 0] vanishes at v = 0 (no authority
        where h_v is singular) and for v < 0 it pushes v further negative, so with slack the rover can pass
        through zero and end up reversing (hazard 4; Assumption ``ass:forward_motion`` needs v > 0, and the
        Ackermann's hidden steering dynamic is unstable for v < 0). ``speed_floor="paper_symmetric"`` keeps
        the paper's version only to demonstrate that failure in tests.
      - "v_max":  h = v_max - v,  L_g = [-1, 0]  (equivalent to v_max^2 - v^2 for v > 0, but linear).
      - "steer" (Ackermann): h = delta3_max^2 - delta3^2, L_g = [0, -2 delta3].
    Quadrotor: "v_max": h = v_max^2 - upsilon'upsilon, L_f = -2 upsilon.f_v, L_g = -2 upsilon' h_v.
    """
    x = np.asarray(x_native, float)
    ups = np.asarray(upsilon, float)
    n = len(names)
    A = np.zeros((n, 2))
    lf = np.zeros(n)
    h = np.zeros(n)
    if kind == "quadrotor":
        for i, name in enumerate(names):
            if name != "v_max":
                raise ValueError(f"quadrotor has no soft barrier {name!r}")
            h[i] = v_max_mps**2 - ups @ ups
            lf[i] = -2.0 * ups @ np.asarray(f_v, float)
            A[i] = -2.0 * ups @ np.asarray(h_v, float)
    else:
        v = float(x[3])
        for i, name in enumerate(names):
            if name == "v_min":
                if speed_floor == "signed":
                    h[i], A[i, 0] = v - v_min_mps, 1.0
                elif speed_floor == "paper_symmetric":
                    h[i], A[i, 0] = v * v - v_min_mps**2, 2.0 * v
                else:
                    raise ValueError(f"speed_floor must be 'signed' or 'paper_symmetric', got {speed_floor!r}")
            elif name == "v_max":
                h[i], A[i, 0] = v_max_mps - v, -1.0
            elif name == "steer":
                if kind != "ackermann":
                    raise ValueError("only the ackermann has a steering barrier")
                d3 = float(x[4])
                h[i], A[i, 1] = steer_max_rad**2 - d3 * d3, -2.0 * d3
            else:
                raise ValueError(f"unknown soft barrier {name!r}")
    b = -lf - gamma * h + np.abs(A).sum(axis=1) * d_bar
    return SoftRows(tuple(names), A, b, h)
