"""Geofence: a keep-in region and keep-out polygons enforced as hard rows of the safety filter's QP.

Geometry (ENU, metres): a convex polygon is given by its vertices in counter-clockwise order; each edge e
is the half-plane n_e . p <= b_e with the outward unit normal n_e. ``Box`` is the axis-aligned special case
(the quadrotor's mocap volume, in the plane).

Barrier (one row per edge that can bind): the signed distance of the robot disk to a wall,
    h = b - n . p - r_robot - margin     (keep-in edge: inside is positive)
    h = n . p - b - r_robot - margin     (keep-out polygon: its separating edge, the one of largest n . p - b),
has relative degree 2 in the input (Eq. ``eqn: sys``: h_dot = -/+ n . upsilon, h_ddot = -/+ n . (f_v +
h_v (u + d))), so a first-order CBF row would have no input in it. The row is the exponential (high-order)
CBF the obstacle recovery barrier uses (control.cbf.distance_hocbf_constraints): with psi1 = h_dot + k1 h,
psi1_dot + k2 psi1 >= 0 under the worst disturbance, i.e.

    L_g h u >= -L_f h - (k1 + k2) h_dot - k1 k2 h + ||L_g h||_1 d_bar,   L_g h = -/+ n h_v,  L_f h = -/+ n . f_v,

robust to ||d||_inf <= d_bar (Hoelder, per row). Its safe set {h >= 0, psi1 >= 0} is forward invariant while
the QP is feasible; a keep-out polygon's separating edge may switch at a corner, where the new edge's h is
the larger one (h is a max over edges), so h >= 0 is kept. Rows are built only for walls within
``rows_within_m`` of the robot (farther walls cannot bind within a tick).

The paper (Sawarkar, Sangeerth, Saharsh, Jagtap, "Sliding Mode Control for Safe Trajectory Tracking with
Moving Obstacles Avoidance") has no geofence; this follows its robust-margin construction for the new rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def _halfplanes(vertices: Array, name: str) -> Array:
    """(E, 3) rows [n_x, n_y, b] of a convex CCW polygon; errors name the field."""
    v = vertices
    n = v.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        p, q = v[i], v[(i + 1) % n]
        e = q - p
        length = math.hypot(e[0], e[1])
        if not length > 1e-9:
            raise ValueError(f"{name}: vertices {i} and {(i + 1) % n} coincide")
        nx, ny = e[1] / length, -e[0] / length   # outward for a counter-clockwise polygon
        out[i] = (nx, ny, nx * p[0] + ny * p[1])
    # convex and counter-clockwise: every vertex inside every edge's half-plane, and positive area
    inside = out[:, :2] @ v.T - out[:, 2:3]
    area2 = float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
    if area2 <= 0.0:
        raise ValueError(f"{name}: vertices must be in counter-clockwise order with a positive area")
    if inside.max() > 1e-9 * max(1.0, float(np.abs(v).max())):
        raise ValueError(f"{name}: the polygon is not convex")
    return out


@dataclass(frozen=True)
class ConvexPolygon:
    """A convex polygon, vertices (K >= 3, 2) in counter-clockwise order, ENU metres."""

    vertices_enu_m: Array
    halfplanes: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices_enu_m, float)
        if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
            raise ValueError(f"ConvexPolygon.vertices_enu_m must have shape (K >= 3, 2), got {v.shape}")
        if not np.isfinite(v).all():
            raise ValueError("ConvexPolygon.vertices_enu_m contains a non-finite value")
        object.__setattr__(self, "vertices_enu_m", v)
        object.__setattr__(self, "halfplanes", _halfplanes(v, "ConvexPolygon.vertices_enu_m"))

    def signed_distance(self, p: ArrayLike) -> float:
        """Distance of point p from the polygon's boundary, positive inside (exact inside; outside, the
        largest distance to an edge's line: a lower bound of the true distance, exact off the corners)."""
        q = np.asarray(p, float)
        return float(np.min(self.halfplanes[:, 2] - self.halfplanes[:, :2] @ q))


def Box(lower_enu_m: ArrayLike, upper_enu_m: ArrayLike) -> ConvexPolygon:
    """The axis-aligned box lower <= p <= upper (ENU, m) as a ConvexPolygon; errors name the field."""
    lo = np.asarray(lower_enu_m, float).reshape(-1)
    hi = np.asarray(upper_enu_m, float).reshape(-1)
    if lo.shape != (2,) or hi.shape != (2,):
        raise ValueError(f"Box needs lower_enu_m and upper_enu_m of shape (2,), got {lo.shape} and {hi.shape}")
    if not (np.isfinite(lo).all() and np.isfinite(hi).all() and np.all(hi > lo)):
        raise ValueError(f"Box needs finite lower_enu_m < upper_enu_m, got {lo.tolist()} and {hi.tolist()}")
    return ConvexPolygon(np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]))


@dataclass(frozen=True)
class Geofence:
    """keep_in: the region the robot disk must stay in (None: no keep-in); keep_out: polygons it must stay out
    of; margin_m: extra distance the QP keeps from every wall (as SafetyParams.margin_m does for obstacles).
    ``contains(p, margin)`` tells whether a point is valid for the robot (config checks use it)."""

    keep_in: ConvexPolygon | None = None
    keep_out: tuple[ConvexPolygon, ...] = ()
    margin_m: float = 0.05

    def __post_init__(self) -> None:
        if self.keep_in is not None and not isinstance(self.keep_in, ConvexPolygon):
            raise ValueError(f"Geofence.keep_in must be a ConvexPolygon (or Box) or None, got {type(self.keep_in).__name__}")
        ko = tuple(self.keep_out)
        for i, poly in enumerate(ko):
            if not isinstance(poly, ConvexPolygon):
                raise ValueError(f"Geofence.keep_out[{i}] must be a ConvexPolygon, got {type(poly).__name__}")
        object.__setattr__(self, "keep_out", ko)
        if not (math.isfinite(self.margin_m) and self.margin_m >= 0):
            raise ValueError(f"Geofence.margin_m must be finite and >= 0, got {self.margin_m!r}")

    @property
    def empty(self) -> bool:
        return self.keep_in is None and not self.keep_out

    @property
    def n_rows(self) -> int:
        """QP rows this fence can need at once: one per keep-in edge, one per keep-out polygon."""
        return (0 if self.keep_in is None else self.keep_in.halfplanes.shape[0]) + len(self.keep_out)

    def clearance(self, p: ArrayLike, radius_m: float = 0.0) -> float:
        """Signed distance of a disk of radius_m at p to the fence: min over the keep-in edges of the distance
        inside, and over the keep-out polygons of the distance outside (their separating edge), less the
        radius; +inf without a fence. >= 0 iff the disk is valid (keep-out: a lower bound near corners)."""
        q = np.asarray(p, float).reshape(2)
        best = math.inf
        if self.keep_in is not None:
            best = self.keep_in.signed_distance(q)
        for poly in self.keep_out:
            best = min(best, -poly.signed_distance(q))
        return best - radius_m

    def contains(self, p: ArrayLike, margin: float = 0.0) -> bool:
        """True iff point p is inside the keep-in region and outside every keep-out polygon by at least
        ``margin`` (m), e.g. robot radius + margin_m for a reference point or an initial position."""
        return self.clearance(p) >= margin

    def halfplanes(self) -> tuple[Array, Array, NDArray[np.int64]]:
        """(keep-in rows (E, 3), keep-out rows (F, 3), offsets (Q + 1,)) as [n_x, n_y, b] with n.p <= b
        meaning inside each half-plane: the form control.backup's fence-aware check takes."""
        ki = self.keep_in.halfplanes if self.keep_in is not None else np.zeros((0, 3))
        ko = np.concatenate([q.halfplanes for q in self.keep_out]) if self.keep_out else np.zeros((0, 3))
        off = np.cumsum([0] + [q.halfplanes.shape[0] for q in self.keep_out]).astype(np.int64)
        return ki, ko, off


class FenceRows:
    """The fence's QP rows at one state (module doc), for a filter with robot radius r_robot."""

    def __init__(self, fence: Geofence, robot_radius_m: float, k1: float, k2: float, d_bar: float,
                 rows_within_m: float) -> None:
        self.fence, self.k1, self.k2, self.d_bar = fence, float(k1), float(k2), float(d_bar)
        self._off = float(robot_radius_m) + fence.margin_m   # distance every wall is kept at
        self._r_robot = float(robot_radius_m)
        self._within = float(rows_within_m)
        ki = fence.keep_in.halfplanes.tolist() if fence.keep_in is not None else []
        self._keep_in = [tuple(r) for r in ki]
        self._keep_out = [[tuple(r) for r in q.halfplanes.tolist()] for q in fence.keep_out]
        self.n_rows = len(self._keep_in) + len(self._keep_out)

    def rows(self, kin: tuple[float, ...]) -> tuple[list[tuple[int, float, float, float]], list[float], float]:
        """(rows [(slot, A0, A1, b)] meaning A u >= b, unnormalized, for the walls within reach; the true
        signed distance of the robot disk to each slot's wall (n_rows,); the min of those)."""
        px, py, vx, vy, fx, fy, h00, h01, h10, h11 = kin[:10]
        rows = []
        dist = []
        for slot, (nx, ny, b) in enumerate(self._keep_in):
            dist.append(self._row(rows, slot, -nx, -ny, b, px, py, vx, vy, fx, fy, h00, h01, h10, h11))
        for q, edges in enumerate(self._keep_out):
            nx, ny, b = max(edges, key=lambda e: e[0] * px + e[1] * py - e[2])   # the separating edge
            dist.append(self._row(rows, len(self._keep_in) + q, nx, ny, -b, px, py, vx, vy, fx, fy, h00, h01, h10, h11))
        return rows, dist, min(dist, default=math.inf)

    def _row(self, rows: list, slot: int, mx: float, my: float, c: float, px: float, py: float, vx: float,
             vy: float, fx: float, fy: float, h00: float, h01: float, h10: float, h11: float) -> float:
        """One wall as g(p) = m . p + c >= 0 (m a unit vector): appends its HOCBF row if within reach and returns
        the true signed distance of the robot disk, g - r_robot."""
        g = mx * px + my * py + c
        if g - self._off <= self._within:
            h = g - self._off
            hd = mx * vx + my * vy                               # h_dot
            lf = mx * fx + my * fy                               # L_f h (the part of h_ddot without u + d)
            a0 = mx * h00 + my * h10                             # L_g h = m h_v
            a1 = mx * h01 + my * h11
            b = -lf - (self.k1 + self.k2) * hd - self.k1 * self.k2 * h + (abs(a0) + abs(a1)) * self.d_bar
            rows.append((slot, a0, a1, b))
        return g - self._r_robot
