"""Collision-cone control barrier functions (Eq. ``eqn:c3bf``), the distance recovery barrier and the
soft actuator / model-regularity barriers (Eq. ``eq:constraint_generic``), as QP rows ``A u >= b``.

Pure numpy, ENU, SI units, vectorized over the N obstacles (no Python loop per obstacle).

Relative coordinates (why they matter: docs/method.md, erratum 1)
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

the worst case of L_g h d over ||d||_inf <= d_bar (Hoelder), computed per row (docs/method.md, erratum 2).

Other points where the paper is silent or inexact, and what is implemented:
- ||b|| is not differentiable at b = 0 (robot moving with the obstacle): smoothed conservatively, see
  DEFAULT_VELOCITY_EPS_MPS. Inside the disk (||a|| <= r) the cone is undefined: ``c3bf_value`` is -inf
  there and the filter switches the row to the distance barrier of ``distance_hocbf_constraints``.
- The soft barriers' margins Delta_i of Eq. ``eq:constraint_generic`` are left open: Delta_i =
  ||L_g h_i||_1 d_bar, the same worst case as the C3BF rows.
- The speed floor upsilon'upsilon - v_min^2 is symmetric in v and lets a rover pass through v = 0 and
  reverse (docs/method.md, erratum 4): the floor is the signed v - v_min (see ``soft_barrier_rows``).
- Remark ``rem:c3bf_validity`` (L_g h != 0 for sign-definite v) does hold: dh/db = a + s b / ||b|| cannot
  vanish for r > 0 (s < ||a||), and h_v is nonsingular for v != 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.jit import kernel

Array = NDArray[np.float64]

#: Smoothing of ||b|| (m/s). ||b|| is not differentiable at b = 0, and the cone term of h multiplies it.
#: We use phi(b) = sqrt(||b||^2 + eps^2) - eps, which is C-infinity, satisfies ||b|| - eps <= phi <= ||b||,
#: and so gives h_eps <= h: the smoothed barrier is conservative (h_eps >= 0 implies h >= 0).
DEFAULT_VELOCITY_EPS_MPS = 1e-3

#: Below this value of sqrt(||a||^2 - r^2) (m) the robot is treated as on/inside the obstacle disk:
#: the cone half-angle is undefined there (cos phi -> 0/0 in the gradient), so the row must recover.
INSIDE_TOL_M = 1e-6


@kernel
def _finite_and_nonnegative(pva: Array, radius_m: Array) -> bool:
    """Every p, v, a finite and every radius finite and >= 0 (ObstacleSet's per-tick validation)."""
    for i in range(pva.shape[0]):
        for j in range(3):
            for k in range(2):
                if not math.isfinite(pva[i, j, k]):
                    return False
        r = radius_m[i]
        if not (math.isfinite(r) and r >= 0.0):
            return False
    return True


@dataclass(frozen=True)
class ObstacleSet:
    """N obstacles as disks (ENU, SI): positions p (N,2), velocities v (N,2), accelerations a (N,2), radii (N,).

    The acceleration is the obstacle's own (Assumption ``ass:obstacle_motion``): 0 for constant velocity,
    -omega^2 (p_obs - p_c) for circular motion. Row i must denote the same track across control ticks
    (the activation hysteresis of the safety filter is kept per index); ``from_estimates`` keeps the order.
    The three are stored packed in ``pva`` (N, 3, 2) (p, v, a are views of it) so the row build is a few
    vectorized operations.
    """

    p: Array
    v: Array
    a: Array
    radius_m: Array
    pva: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        arrs = []
        n = -1
        for name in ("p", "v", "a"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.ndim != 2 or arr.shape[1] != 2 or (n >= 0 and arr.shape[0] != n):
                want = "(N, 2)" if n < 0 else f"({n}, 2) like p"
                raise ValueError(f"ObstacleSet.{name} must have shape {want}, got {arr.shape}")
            n = arr.shape[0]
            arrs.append(arr)
        pva = np.concatenate(arrs, axis=1).reshape(n, 3, 2)
        self._finish(pva, self.radius_m)

    def _finish(self, pva: Array, radius_m: ArrayLike) -> None:
        n = pva.shape[0]
        # contiguous float64 whatever the caller passed (a column view of a larger array is strided): the
        # kernels were compiled for C-contiguous arrays, and another layout would compile a second version of
        # them on first use, seconds of a stall in the middle of a flight
        pva = np.ascontiguousarray(pva, dtype=float)
        rad = np.ascontiguousarray(radius_m, dtype=float)
        if rad.shape != (n,):
            if rad.ndim == 0:
                rad = np.full(n, float(rad))
            else:
                raise ValueError(f"ObstacleSet.radius_m must have shape ({n},), got {rad.shape}")
        if n and not _finite_and_nonnegative(pva, rad):
            # slow path only for bad input: name the field
            for k, nm in enumerate(("p", "v", "a")):
                if not np.isfinite(pva[:, k]).all():
                    raise ValueError(f"ObstacleSet.{nm} contains a non-finite value")
            if not (np.isfinite(rad).all() and rad.min() >= 0.0):
                raise ValueError(f"ObstacleSet.radius_m must be finite and >= 0, got {rad}")
        # one dict update instead of five frozen-dataclass object.__setattr__ calls (per-tick path)
        self.__dict__.update(pva=pva, p=pva[:, 0, :], v=pva[:, 1, :], a=pva[:, 2, :], radius_m=rad)

    @classmethod
    def from_packed(cls, pva: ArrayLike, radius_m: ArrayLike) -> "ObstacleSet":
        """From a packed (N, 3, 2) array [p, v, a] per obstacle (no copy if already float64 and contiguous)."""
        arr = np.ascontiguousarray(pva, dtype=float)
        if arr.ndim != 3 or arr.shape[1:] != (3, 2):
            raise ValueError(f"ObstacleSet pva must have shape (N, 3, 2), got {arr.shape}")
        obj = cls.__new__(cls)
        obj._finish(arr, radius_m)
        return obj

    def __len__(self) -> int:
        return int(self.pva.shape[0])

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
    h = np.where(t.inside, 0.0, t.h)
    b = -t.lf - t.lt - gamma * h + np.abs(t.lg).sum(axis=1) * d_bar
    return t.lg, np.where(t.inside, np.inf, b), t.h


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
    a = obs.p - np.asarray(p, float)
    b = obs.v - np.asarray(upsilon, float)
    w = obs.a - np.asarray(f_v, float)
    r = obs.radius_m + robot_radius_m
    hd = np.einsum("ij,ij->i", a, a) - r * r
    drift = 2.0 * np.einsum("ij,ij->i", b, b) + 2.0 * np.einsum("ij,ij->i", a, w)
    lg = a @ (-2.0 * np.asarray(h_v, float))
    rhs = -drift - 2.0 * (k1 + k2) * np.einsum("ij,ij->i", a, b) - k1 * k2 * hd + np.abs(lg).sum(axis=1) * d_bar
    return lg, rhs, hd


# --------------------------------------------------------------------------------------------------
# The filter's obstacle rows: one compiled formula per obstacle (h of the true and the enforced disk,
# the C3BF row and the distance recovery row), tested against c3bf_terms / distance_hocbf_constraints.
# --------------------------------------------------------------------------------------------------

#: columns of ``obstacle_rows``' output
ROW_H_TRUE, ROW_CLEARANCE, ROW_DIST, ROW_AB, ROW_INSIDE, ROW_H, ROW_A0, ROW_A1, ROW_B, ROW_D0, ROW_D1, ROW_DB = range(12)
N_ROW_COLS = 12


@kernel
def _cone_value(aa: float, ab: float, bb: float, r: float, eps: float) -> float:
    """h of Eq. ``eqn:c3bf`` from the Gram terms a.a, a.b, b.b (smoothed ||b||); -inf inside the disk."""
    s2 = aa - r * r
    if s2 <= INSIDE_TOL_M * INSIDE_TOL_M:
        return -math.inf
    return ab + (math.sqrt(bb + eps * eps) - eps) * math.sqrt(s2)


@kernel
def obstacle_rows(kin: Array, pva: Array, radius_m: Array, r_true_add: float, r_enf_add: float, gamma: float,
                  d_bar: float, eps: float, k1: float, k2: float, out: Array) -> None:
    """Per obstacle i, out[i] = [h of the true disk, true clearance ||a|| - r_true, ||a||, a.b, inside (1.0 if
    the robot is inside the enforced disk), h of the enforced disk (s clamped to INSIDE_TOL_M inside it),
    the robust C3BF row A0, A1, b of Eq. ``eq:main_qp_tv`` and the distance recovery row D0, D1, db of
    ``distance_hocbf_constraints``], both for the enforced disk r = radius + r_enf_add (the true one uses
    radius + r_true_add). kin: the 12 terms of control.kinematics. Formulas: ``c3bf_terms`` (module doc):
        h = a.b + phi s,  L_f h + L_t h = b.b + phi a.b / s + a.w + (s / n_eps) b.w,
        L_g h = -(a + (s / n_eps) b) h_v,  with w = a_obs - f_v."""
    px, py, vx, vy, fx, fy, h00, h01, h10, h11 = kin[0], kin[1], kin[2], kin[3], kin[4], kin[5], kin[6], kin[7], kin[8], kin[9]
    tol2 = INSIDE_TOL_M * INSIDE_TOL_M
    for i in range(pva.shape[0]):
        ax, ay = pva[i, 0, 0] - px, pva[i, 0, 1] - py
        bx, by = pva[i, 1, 0] - vx, pva[i, 1, 1] - vy
        wx, wy = pva[i, 2, 0] - fx, pva[i, 2, 1] - fy
        aa = ax * ax + ay * ay
        ab = ax * bx + ay * by
        bb = bx * bx + by * by
        dist = math.sqrt(aa)
        r_true = radius_m[i] + r_true_add
        r = radius_m[i] + r_enf_add
        out[i, 0] = _cone_value(aa, ab, bb, r_true, eps)
        out[i, 1] = dist - r_true
        out[i, 2] = dist
        out[i, 3] = ab
        s2 = aa - r * r
        inside = s2 <= tol2
        out[i, 4] = 1.0 if inside else 0.0
        s = math.sqrt(tol2 if inside else s2)
        ne = math.sqrt(bb + eps * eps)
        phi = ne - eps
        h = ab + phi * s
        out[i, 5] = h
        c = s / ne
        lflt = bb + phi * ab / s + ax * wx + ay * wy + c * (bx * wx + by * wy)
        gx, gy = ax + c * bx, ay + c * by
        a0 = -(gx * h00 + gy * h10)
        a1 = -(gx * h01 + gy * h11)
        out[i, 6] = a0
        out[i, 7] = a1
        out[i, 8] = (abs(a0) + abs(a1)) * d_bar - lflt - gamma * h
        d0 = -2.0 * (ax * h00 + ay * h10)
        d1 = -2.0 * (ax * h01 + ay * h11)
        drift = 2.0 * bb + 2.0 * (ax * wx + ay * wy)
        out[i, 9] = d0
        out[i, 10] = d1
        out[i, 11] = -drift - 2.0 * (k1 + k2) * ab - k1 * k2 * s2 + (abs(d0) + abs(d1)) * d_bar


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


#: formula codes of the soft rows (``soft_code``)
SOFT_VMIN_SIGNED, SOFT_VMIN_SYMMETRIC, SOFT_VMAX_ROVER, SOFT_STEER, SOFT_VMAX_QUAD = range(5)


def soft_code(name: str, kind: str, speed_floor: SpeedFloor = "signed") -> int:
    """Which formula of ``soft_rows`` a soft barrier uses; errors name the barrier."""
    if kind == "quadrotor":
        if name != "v_max":
            raise ValueError(f"quadrotor has no soft barrier {name!r}")
        return SOFT_VMAX_QUAD
    if name == "v_min":
        if speed_floor not in ("signed", "paper_symmetric"):
            raise ValueError(f"speed_floor must be 'signed' or 'paper_symmetric', got {speed_floor!r}")
        return SOFT_VMIN_SIGNED if speed_floor == "signed" else SOFT_VMIN_SYMMETRIC
    if name == "v_max":
        return SOFT_VMAX_ROVER
    if name == "steer":
        if kind != "ackermann":
            raise ValueError("only the ackermann has a steering barrier")
        return SOFT_STEER
    raise ValueError(f"unknown soft barrier {name!r}")


@kernel
def soft_rows(codes: NDArray[np.int64], kin: Array, v_min_mps: float, v_max_mps: float, steer_max_rad: float,
              gamma: float, d_bar: float, out: Array) -> None:
    """out[i] = [A0, A1, b, h, ||(A0, A1, 1)||]: soft row i of Eq. ``eq:constraint_generic`` (A u + delta >= b,
    formula ``codes[i]``, see ``soft_barrier_rows``) at the state whose control.kinematics terms are kin."""
    vx, vy, fx, fy, h00, h01, h10, h11, v, d3 = kin[2], kin[3], kin[4], kin[5], kin[6], kin[7], kin[8], kin[9], kin[10], kin[11]
    for i in range(codes.shape[0]):
        c = codes[i]
        lf = 0.0
        a1 = 0.0
        if c == SOFT_VMIN_SIGNED:
            h, a0 = v - v_min_mps, 1.0
        elif c == SOFT_VMIN_SYMMETRIC:
            h, a0 = v * v - v_min_mps * v_min_mps, 2.0 * v
        elif c == SOFT_VMAX_ROVER:
            h, a0 = v_max_mps - v, -1.0
        elif c == SOFT_STEER:
            h, a0, a1 = steer_max_rad * steer_max_rad - d3 * d3, 0.0, -2.0 * d3
        else:  # SOFT_VMAX_QUAD: v_max^2 - ||upsilon||^2
            h = v_max_mps * v_max_mps - vx * vx - vy * vy
            lf = -2.0 * (vx * fx + vy * fy)
            a0 = -2.0 * (vx * h00 + vy * h10)
            a1 = -2.0 * (vx * h01 + vy * h11)
        out[i, 0] = a0
        out[i, 1] = a1
        out[i, 2] = -lf - gamma * h + (abs(a0) + abs(a1)) * d_bar
        out[i, 3] = h
        out[i, 4] = math.sqrt(a0 * a0 + a1 * a1 + 1.0)


def held_steer_rad(steer_max_rad: float, gamma_soft: float, d_bar: float, rate_radps: float = 0.0) -> float:
    """The largest |delta3| at which the robust soft steering barrier (``soft_rows``, SOFT_STEER) still admits
    steering further out at ``rate_radps`` (0: holding it, u2 = 0) with zero slack. The row is
    -2 delta3 u2 >= -gamma_soft (delta3_max^2 - delta3^2) + 2 |delta3| d_bar (alpha(h) = gamma_soft h and the
    margin ||L_g h||_1 d_bar of Eq. ``eq:constraint_generic``), so |u2| = rate needs
    gamma_soft (delta3_max^2 - delta3^2) >= 2 |delta3| (d_bar + rate), i.e.

        |delta3| <= (sqrt((d_bar + rate)^2 + gamma_soft^2 delta3_max^2) - (d_bar + rate)) / gamma_soft.

    The allowed rate falls to 0 there: the filter turns the steering in more and more slowly, and a steady turn
    beyond the rate-0 angle (0.312 rad of the F1Tenth's 0.4 at gamma_soft 2, d_bar 0.2) is held only by paying
    slack. Turns planned for a car under this filter (control.rejoin's bridges) use an angle it can still reach
    at a useful rate. delta3_max itself when it is infinite, or when d_bar and the rate are 0."""
    if not math.isfinite(steer_max_rad):
        return steer_max_rad
    if not (gamma_soft > 0.0 and math.isfinite(gamma_soft)):
        raise ValueError(f"gamma_soft must be finite and > 0, got {gamma_soft!r}")
    if not (rate_radps >= 0.0 and math.isfinite(rate_radps)):
        raise ValueError(f"rate_radps must be finite and >= 0, got {rate_radps!r}")
    k = max(d_bar, 0.0) + rate_radps
    return (math.sqrt(k * k + gamma_soft * gamma_soft * steer_max_rad * steer_max_rad) - k) / gamma_soft


def soft_barrier_rows(kind: str, names: tuple[str, ...], x_native: ArrayLike, upsilon: ArrayLike,
                      f_v: ArrayLike, h_v: ArrayLike, v_min_mps: float, v_max_mps: float, steer_max_rad: float,
                      gamma: float, d_bar: float, speed_floor: SpeedFloor = "signed") -> SoftRows:
    """Rows of Eq. ``eq:constraint_generic`` with alpha_i(h) = gamma h and Delta_i = ||L_g h_i||_1 d_bar.

    Rovers (native v_dot = u1 + d1, delta3_dot = u2 + d2, so L_f = 0 and L_g is a unit row):
      - "v_min":  h = v - v_min,  L_g = [1, 0]. A SIGNED barrier on the longitudinal speed v. The paper's
        h = upsilon'upsilon - v_min^2 is symmetric in v: its L_g = [2v, 0] vanishes at v = 0 (no authority
        where h_v is singular) and for v < 0 it pushes v further negative, so with slack the rover can pass
        through zero and end up reversing (docs/method.md, erratum 4; Assumption ``ass:forward_motion`` needs v > 0, and the
        Ackermann's hidden steering dynamic is unstable for v < 0). ``speed_floor="paper_symmetric"`` keeps
        the paper's version only to demonstrate that failure in tests.
      - "v_max":  h = v_max - v,  L_g = [-1, 0]  (equivalent to v_max^2 - v^2 for v > 0, but linear).
      - "steer" (Ackermann): h = delta3_max^2 - delta3^2, L_g = [0, -2 delta3].
    Quadrotor: "v_max": h = v_max^2 - upsilon'upsilon, L_f = -2 upsilon.f_v, L_g = -2 upsilon' h_v.
    """
    x = np.asarray(x_native, float)
    (vx, vy), (fx, fy) = np.asarray(upsilon, float).tolist(), np.asarray(f_v, float).tolist()
    (h00, h01), (h10, h11) = np.asarray(h_v, float).tolist()
    v = float(x[3]) if kind != "quadrotor" else math.hypot(vx, vy)
    d3 = float(x[4]) if kind == "ackermann" else 0.0
    kin = np.array([0.0, 0.0, vx, vy, fx, fy, h00, h01, h10, h11, v, d3])
    out = np.empty((len(names), 5))
    soft_rows(np.array([soft_code(n, kind, speed_floor) for n in names], np.int64), kin, v_min_mps, v_max_mps,
              steer_max_rad, gamma, d_bar, out)
    return SoftRows(tuple(names), out[:, :2].copy(), out[:, 2].copy(), out[:, 3].copy())
