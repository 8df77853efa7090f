"""When an obstacle row of the safety filter is on, and when it recovers: the rule the paper leaves open.

The paper (Sawarkar, Sangeerth, Saharsh, Jagtap, "Sliding Mode Control for Safe Trajectory Tracking with
Moving Obstacles Avoidance") states no rule for when the C3BF row of Eq. ``eq:main_qp_tv`` is on. With every
row always on, a rover cannot turn its velocity past an obstacle it is not approaching; with a sensing radius
a row can switch on already violated. ``Activation`` makes both explicit and holds the hysteresis state:

- "always": every row is on;
- "distance": on when the true clearance <= sensing radius, off beyond sensing radius + hysteresis;
- "approaching": on when the clearance <= sensing radius AND (the range is closing, a.b < 0, OR h <= h_on);
  a row that is on stays on while the clearance <= sensing radius + hysteresis AND (h <= h_off OR the range
  rate <= range_rate_off). At a.b = 0, h = ||b|| s >= 0, so along a continuous motion a row switches on
  with h >= 0.

A robot inside an (enforced) disk always has that row on, in recovery. A row that switches on with h < 0
(it entered the sensing radius already in the cone, or after a discrete-time jump) starts in recovery
(recovery = "distance" or "brake"), which ends once h >= 0 and the robot is outside the disk; a row already
on whose h dips slightly below 0 (sampling) stays a C3BF row: its extended class-K alpha pulls h back.
With recovery = "c3bf" only the inside case recovers.

The state is kept per obstacle index (ObstacleSet row i must be the same track across ticks); indices beyond
the current count are forgotten.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from control.jit import kernel

MODES = {"always": 0, "distance": 1, "approaching": 2}
RECOVERY = {"distance": 0, "brake": 1, "c3bf": 2}
Bool = NDArray[np.bool_]


@kernel
def activate(mode: int, recovery: int, prev_on: Bool, prev_rec: Bool, h: NDArray[np.float64],
              clearance: NDArray[np.float64], dist: NDArray[np.float64], ab: NDArray[np.float64], inside: Bool,
              sens: float, sens_h: float, h_on: float, h_off: float, rr_off: float, on: Bool, rec: Bool) -> int:
    """Writes on / rec for every obstacle (module doc); returns how many rows are on."""
    n_prev = prev_on.shape[0]
    count = 0
    for i in range(h.shape[0]):
        was_on = i < n_prev and prev_on[i]
        was_rec = i < n_prev and prev_rec[i]
        c = clearance[i]
        if mode == 2:
            if was_on:
                o = c <= sens_h and (h[i] <= h_off or ab[i] <= rr_off * dist[i])
            else:
                o = c <= sens and (ab[i] < 0.0 or h[i] <= h_on)
        elif mode == 1:
            o = c <= (sens_h if was_on else sens)
        else:
            o = True
        if inside[i]:
            o = True
            r = True
        elif recovery == 2:
            r = False
        else:
            r = o and h[i] < 0.0 and (was_rec or not was_on)
        on[i] = o
        rec[i] = r
        count += o
    return count


class Activation:
    """The activation rule and its hysteresis state for one filter (module doc)."""

    def __init__(self, mode: str, recovery: str, sensing_radius_m: float, hysteresis_m: float, h_on: float,
                 h_off: float, range_rate_off_mps: float) -> None:
        if mode not in MODES:
            raise ValueError(f"activation must be one of {sorted(MODES)}, got {mode!r}")
        if recovery not in RECOVERY:
            raise ValueError(f"recovery must be one of {sorted(RECOVERY)}, got {recovery!r}")
        self._mode, self._recovery = MODES[mode], RECOVERY[recovery]
        self._sens, self._sens_h = float(sensing_radius_m), float(sensing_radius_m + hysteresis_m)
        self._h_on, self._h_off, self._rr_off = float(h_on), float(h_off), float(range_rate_off_mps)
        self.reset()

    def reset(self) -> None:
        """Forget which rows were on / recovering."""
        self._on = np.zeros(0, np.bool_)
        self._rec = np.zeros(0, np.bool_)

    @property
    def state(self) -> tuple[int, int, Bool, Bool, float, float, float, float, float]:
        """(mode, recovery, previous on, previous recovering, sensing radius, + hysteresis, h_on, h_off,
        range_rate_off): what ``activate`` takes, for callers that run it inside their own kernel."""
        return (self._mode, self._recovery, self._on, self._rec, self._sens, self._sens_h, self._h_on, self._h_off,
                self._rr_off)

    def commit(self, on: Bool, rec: Bool) -> None:
        """Store this tick's result as the hysteresis state (after ``activate`` ran elsewhere)."""
        self._on, self._rec = on, rec

    def update(self, h: NDArray[np.float64], clearance: NDArray[np.float64], dist: NDArray[np.float64],
               ab: NDArray[np.float64], inside: Bool) -> tuple[Bool, Bool, int]:
        """This tick's (on, recovering, number on) from the enforced-disk h, the true clearance, ||a||, a.b and
        the inside flags (each (N,)); becomes the state the next tick's hysteresis uses."""
        n = h.shape[0]
        on = np.empty(n, np.bool_)
        rec = np.empty(n, np.bool_)
        k = activate(self._mode, self._recovery, self._on, self._rec, h, clearance, dist, ab, inside, self._sens,
                      self._sens_h, self._h_on, self._h_off, self._rr_off, on, rec)
        self._on, self._rec = on, rec
        return on, rec, k
