"""Shortest forward paths of bounded curvature between two poses: the Dubins CSC words (LSL, RSR, LSR, RSL).

Dubins (1957): between two poses the shortest path with curvature at most 1/rho (forward motion only) is a
word of arcs of radius rho (L: left, R: right) and straight segments (S): CSC or CCC. The CSC words are
enough for a drivable path to every goal (LSL and RSR always exist; CCC is shorter only for goals within about
4 rho), which is all the rejoin (control.rejoin) needs: a feasible bridge, among many candidate goals the one
reached soonest. Formulas: Shkel and Lumelsky, "Classification of the Dubins set", Robotics and Autonomous
Systems 34 (2001), in normalized coordinates (d = distance / rho, alpha and beta the headings relative to the
line from start to goal); vectorized over goals. ENU, metres, radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

TWO_PI = 2.0 * math.pi
#: Words and their turn directions (+1 left, 0 straight, -1 right).
WORDS = ("LSL", "RSR", "LSR", "RSL")
_TURNS = {"LSL": (1, 0, 1), "RSR": (-1, 0, -1), "LSR": (1, 0, -1), "RSL": (-1, 0, 1)}


def _mod(a: Array) -> Array:
    return np.mod(a, TWO_PI)


def csc_words(start: ArrayLike, goals: ArrayLike, rho: float) -> Array:
    """Normalized segments (4, N, 3) of every CSC word (WORDS order) from a start pose (x, y, heading) to N goal
    poses (N, 3); NaN where a word does not exist."""
    if not (math.isfinite(rho) and rho > 0):
        raise ValueError(f"turning radius must be finite and > 0, got {rho!r}")
    s = np.asarray(start, float).reshape(3)
    g = np.atleast_2d(np.asarray(goals, float))
    dx, dy = g[:, 0] - s[0], g[:, 1] - s[1]
    d = np.hypot(dx, dy) / rho
    phi = np.arctan2(dy, dx)
    a = _mod(s[2] - phi)
    b = _mod(g[:, 2] - phi)
    sa, ca, sb, cb = np.sin(a), np.cos(a), np.sin(b), np.cos(b)
    cab = np.cos(a - b)
    n = g.shape[0]
    seg = np.full((4, n, 3), np.nan)
    # LSL
    tmp = np.arctan2(cb - ca, d + sa - sb)
    p2 = 2.0 + d * d - 2.0 * cab + 2.0 * d * (sa - sb)
    seg[0] = np.stack([_mod(-a + tmp), np.sqrt(np.maximum(p2, 0.0)), _mod(b - tmp)], -1)
    seg[0][p2 < 0] = np.nan
    # RSR
    tmp = np.arctan2(ca - cb, d - sa + sb)
    p2 = 2.0 + d * d - 2.0 * cab + 2.0 * d * (sb - sa)
    seg[1] = np.stack([_mod(a - tmp), np.sqrt(np.maximum(p2, 0.0)), _mod(-b + tmp)], -1)
    seg[1][p2 < 0] = np.nan
    # LSR
    p2 = -2.0 + d * d + 2.0 * cab + 2.0 * d * (sa + sb)
    p = np.sqrt(np.maximum(p2, 0.0))
    tmp = np.arctan2(-ca - cb, d + sa + sb) - np.arctan2(-2.0, p)
    seg[2] = np.stack([_mod(-a + tmp), p, _mod(-_mod(b) + tmp)], -1)
    seg[2][p2 < 0] = np.nan
    # RSL
    p2 = d * d - 2.0 + 2.0 * cab - 2.0 * d * (sa + sb)
    p = np.sqrt(np.maximum(p2, 0.0))
    tmp = np.arctan2(ca + cb, d - sa - sb) - np.arctan2(2.0, p)
    seg[3] = np.stack([_mod(a - tmp), p, _mod(b - tmp)], -1)
    seg[3][p2 < 0] = np.nan
    return seg


def shortest_csc(start: ArrayLike, goals: ArrayLike, rho: float) -> tuple[Array, NDArray[np.int64], Array]:
    """For a start pose (x, y, heading) and N goal poses (N, 3): the length (N,) of the shortest CSC path with
    turning radius rho, its word (index into WORDS) and its normalized segment lengths (N, 3) (t, p, q: arc
    angles in radians for C, length / rho for S)."""
    seg = csc_words(start, goals, rho)
    n = seg.shape[1]
    lengths = np.nansum(seg, axis=2)
    lengths[np.isnan(seg).any(axis=2)] = np.inf
    word = np.argmin(lengths, axis=0)
    idx = np.arange(n)
    return lengths[word, idx] * rho, word.astype(np.int64), seg[word, idx]


@dataclass(frozen=True)
class DubinsPath:
    """One CSC path from ``start`` (x, y, heading) with radius ``rho``, word ``WORDS[word]`` and normalized
    segments (t, p, q) as :func:`shortest_csc` returns them."""

    start: tuple[float, float, float]
    rho: float
    word: int
    segments: tuple[float, float, float]

    @property
    def length_m(self) -> float:
        return float(sum(self.segments)) * self.rho

    def at(self, s_m: float) -> tuple[float, float, float, float]:
        """(x, y, heading, signed curvature) at arc length s (clipped to the path)."""
        x, y, th = self.start
        s = min(max(s_m, 0.0), self.length_m)
        turns = _TURNS[WORDS[self.word]]
        kappa = 0.0
        for turn, seg in zip(turns, self.segments):
            ln = seg * self.rho
            step = min(s, ln)
            if turn == 0:
                x, y = x + step * math.cos(th), y + step * math.sin(th)
            else:
                r = self.rho * turn
                dth = step / r
                x += r * (math.sin(th + dth) - math.sin(th))
                y -= r * (math.cos(th + dth) - math.cos(th))
                th += dth
            kappa = turn / self.rho
            s -= step
            if s <= 0.0 and step < ln:
                break
        return x, y, th, kappa
