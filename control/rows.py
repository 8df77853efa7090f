"""The rows of one tick of the safety filter's QP (Eq. ``eq:main_qp_tv``): obstacle rows, geofence rows, soft rows.

- Obstacle rows (control.cbf.obstacle_rows, one compiled formula): the robust C3BF row of each obstacle that
  the activation rule (control.activation) switched on, or its distance recovery row while it recovers, for
  the enforced disk (obstacle + robot radius + margin_m); h and the clearance are reported for the true disk.
  Beyond max_obstacles the rows on with the smallest clearance are kept (the others counted as dropped).
- Geofence rows (control.geofence.FenceRows): the second-order distance barrier of each wall within reach.
- Soft rows (control.cbf.soft_rows): the actuator / model-regularity barriers of Eq.
  ``eq:constraint_generic`` with their slack.

Hard rows are normalized (||A|| = 1) so that tolerances are in units of u; each is keyed (obstacle index >= 0,
or FENCE_KEY + fence slot) so the QP's active-set guess can follow a row across ticks.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from control.activation import Activation, activate
from control.cbf import N_ROW_COLS, ObstacleSet, obstacle_rows, soft_code, soft_rows
from control.geofence import FenceRows
from control.jit import kernel

Array = NDArray[np.float64]
#: key of fence slot j in the hard-row list (obstacle rows use their obstacle index)
FENCE_KEY = 1 << 20
_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)
_EMPTY_BOOL = np.zeros(0, bool)
_EMPTY_BOOL.setflags(write=False)


class TickRows(NamedTuple):
    """What the row builder produced for one tick."""

    obstacle: list[tuple[int, float, float, float]]   # [(obstacle index, c0, c1, b)] normalized, untightened
    fence: list[tuple[int, float, float, float]]      # [(FENCE_KEY + slot, c0, c1, b)] normalized, untightened
    soft: list[tuple[float, float, float, float, float]]  # [(a0, a1, b, h, ||(a0, a1, 1)||)] A u + delta >= b
    h: Array               # (N,) C3BF of the true disk, -inf inside it
    clearance: Array       # (N,) true clearance
    on: NDArray[np.bool_]  # (N,) rows the activation rule switched on
    rec: NDArray[np.bool_]  # (N,) rows in recovery
    dropped: int           # rows on beyond max_obstacles (least critical, left out)
    min_h_active: float    # min h over rows on and not recovering
    fence_h: Array         # (n_fence,) signed distance of the robot disk to each fence wall (slot order)
    fence_clearance: float  # min of fence_h (+inf without a fence)
    n_on: int              # obstacle rows on (before the max_obstacles cut)
    min_h: float           # min of h (+inf without obstacles)
    soft_h: Array          # (n_soft,) the soft barriers' h

    @property
    def hard(self) -> list[tuple[int, float, float, float]]:
        return self.obstacle + self.fence


def _normalized(rows: list, key_add: int = 0) -> list[tuple[int, float, float, float]]:
    out = []
    for key, a0, a1, b in rows:
        nrm = math.hypot(a0, a1)
        if nrm < 1e-12:
            nrm = 1.0  # 0 u >= b: left as is, the solver then reports infeasible if b > 0
        out.append((key + key_add, a0 / nrm, a1 / nrm, b / nrm))
    return out


@kernel
def _obstacle_tick(kin: Array, pva: Array, radius_m: Array, r_true: float, r_enf: float, gamma: float, d_bar: float,
                   eps: float, k1: float, k2: float, mode: int, recovery: int, prev_on: NDArray[np.bool_],
                   prev_rec: NDArray[np.bool_], sens: float, sens_h: float, h_on: float, h_off: float, rr_off: float,
                   max_rows: int, out: Array, on: NDArray[np.bool_], rec: NDArray[np.bool_], sel: Array
                   ) -> tuple[int, int, float, float]:
    """The obstacle part of one tick in one compiled call: every obstacle's terms (control.cbf.obstacle_rows), the
    activation rule (control.activation.activate), and the rows on, normalized, in sel[:k] = [index, c0, c1, b]
    (the distance row for a row recovering with recovery "distance"); beyond max_rows those with the smallest
    clearance are kept. Returns (k, dropped, min h of the true disk over rows on and not recovering, min h of the
    true disk over all obstacles)."""
    n = pva.shape[0]
    obstacle_rows(kin, pva, radius_m, r_true, r_enf, gamma, d_bar, eps, k1, k2, out)
    k = activate(mode, recovery, prev_on, prev_rec, out[:, 5], out[:, 1], out[:, 2], out[:, 3], out[:, 4] != 0.0,
                 sens, sens_h, h_on, h_off, rr_off, on, rec)
    idx = np.flatnonzero(on)
    dropped = 0
    if k > max_rows:
        keep = np.argsort(out[idx, 1], kind="mergesort")[:max_rows]
        idx = np.sort(idx[keep])
        dropped = k - max_rows
    min_act = math.inf
    min_all = math.inf
    for i in range(n):
        if on[i] and not rec[i] and out[i, 0] < min_act:
            min_act = out[i, 0]
        if out[i, 0] < min_all:
            min_all = out[i, 0]
    for j in range(idx.shape[0]):
        i = idx[j]
        if rec[i] and recovery == 0:
            a0, a1, b = out[i, 9], out[i, 10], out[i, 11]
        else:
            a0, a1, b = out[i, 6], out[i, 7], out[i, 8]
        nrm = math.hypot(a0, a1)
        if nrm < 1e-12:
            nrm = 1.0  # 0 u >= b: left as is, the solver then reports infeasible if b > 0
        sel[j, 0] = i
        sel[j, 1] = a0 / nrm
        sel[j, 2] = a1 / nrm
        sel[j, 3] = b / nrm
    return idx.shape[0], dropped, min_act, min_all


class RowBuilder:
    """Builds TickRows for one vehicle (see module doc); holds the activation state."""

    def __init__(self, kind: str, params, limits, soft_names: tuple[str, ...], robot_radius_m: float,
                 fence: FenceRows | None) -> None:
        p = params
        self.kind, self.params, self.limits, self.soft_names = kind, p, limits, soft_names
        self.activation = Activation(p.activation, p.recovery, p.sensing_radius_m, p.hysteresis_m, p.h_on, p.h_off,
                                     p.range_rate_off_mps)
        self._r_true, self._r_enf = float(robot_radius_m), float(robot_radius_m) + p.margin_m
        self.robot_radius_m = self._r_true   # the true disk's robot part (the enforced one adds margin_m)
        self._distance_recovery = p.recovery == "distance"
        self.fence = fence
        self._kin_buf = np.empty(12)
        self._soft_codes = np.array([soft_code(n, kind, p.speed_floor) for n in soft_names], np.int64)
        self._soft_out = np.empty((len(soft_names), 5))
        self._sel: Array = np.empty((0, 4))

    def reset(self) -> None:
        self.activation.reset()

    def soft_rows(self, kb: Array) -> list[tuple[float, float, float, float, float]]:
        """Eq. ``eq:constraint_generic``'s rows at this state (kb: the kinematics terms as an array), with their
        slack-row norm: [(a0, a1, b, h, ||(a0, a1, 1)||)]."""
        p, lim = self.params, self.limits
        out = self._soft_out
        soft_rows(self._soft_codes, kb, lim.v_min_mps, lim.v_max_mps, lim.steer_max_rad, p.gamma_soft, p.d_bar, out)
        return out.tolist()

    def build(self, kin: tuple[float, ...], obstacles: ObstacleSet) -> TickRows:
        p = self.params
        n = obstacles.pva.shape[0]
        kb = self._kin_buf
        kb[:] = kin
        obstacle_list: list[tuple[int, float, float, float]] = []
        dropped = k = 0
        min_h = math.inf
        min_act = math.inf
        if n:
            if self._sel.shape[0] < n:
                self._sel = np.empty((n, 4))
            out, sel = np.empty((n, N_ROW_COLS)), self._sel   # out: fresh, the result keeps views of it
            mode, recovery, prev_on, prev_rec, sens, sens_h, h_on, h_off, rr_off = self.activation.state
            on = np.empty(n, np.bool_)
            rec = np.empty(n, np.bool_)
            k, dropped, min_act, min_h = _obstacle_tick(kb, obstacles.pva, obstacles.radius_m, self._r_true, self._r_enf,
                                                 p.gamma, p.d_bar, p.velocity_eps_mps, p.recovery_k1, p.recovery_k2,
                                                 mode, recovery, prev_on, prev_rec, sens, sens_h, h_on, h_off, rr_off,
                                                 p.max_obstacles, out, on, rec, sel)
            self.activation.commit(on, rec)
            h_true = out[:, 0]
            clearance = out[:, 1]
            if k:
                obstacle_list = [(int(i), c0, c1, b) for i, c0, c1, b in sel[:k].tolist()]
        else:
            h_true = clearance = _EMPTY
            on = rec = _EMPTY_BOOL
        if self.fence is not None:
            frows, fence_h, fence_clr = self.fence.rows(kin)
            fence_list = _normalized(frows, FENCE_KEY)
            fence_arr = np.array(fence_h)
        else:
            fence_list, fence_arr, fence_clr = [], _EMPTY, math.inf
        soft = self.soft_rows(kb)
        return TickRows(obstacle_list, fence_list, soft, h_true, clearance, on, rec, dropped, min_act,
                        fence_arr, fence_clr, k, min_h, self._soft_out[:, 3].copy())
