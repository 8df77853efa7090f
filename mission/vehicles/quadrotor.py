"""Quadrotor in altitude hold: the paper's double integrator in the plane (Eq. ``eqn: sys`` with
f_v = 0, h_v = I, case study "Drone"), x = [px, py, vx, vy] ENU, u = [ax, ay] ENU.

Setpoints (DESIGN.md table):

* PX4: SET_POSITION_TARGET_LOCAL_NED, acceleration x, y + position z (mask 0xD3B): PX4 mixes
  per axis, so the autopilot holds the altitude itself.
* ArduCopter GUIDED accepts no mixed groups, so acceleration only (mask 0xC3F) and the z
  acceleration comes from the altitude-hold PD loop here (:func:`altitude_hold_accel_up`).

Brake (stale inputs, fallback hold): a zero horizontal velocity setpoint (velocity only, mask 0xDC7,
the vertical velocity from the altitude error), which both autopilots' own velocity loops execute
with their own estimator.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from control.models import DoubleIntegrator
from links.frames import enu_to_ned
from links.vehicle_link import altitude_hold_accel_enu
from mission.vehicles.base import (
    FRAME_LOCAL_NED,
    MASK_ACC_ONLY,
    MASK_ACC_XY_POS_Z,
    MASK_VEL_ONLY,
    AdapterParams,
    Array,
    Flavour,
    Setpoint,
    Telemetry,
    check_dt,
    check_flavour,
    clip,
)

# Vertical speed limit of the brake setpoint's altitude correction (ArduCopter brake).
BRAKE_CLIMB_MAX_MPS = 0.5
BRAKE_ALT_GAIN_PER_S = 1.0


def altitude_hold_accel_up(alt_ref_m: float, alt_m: float, v_up_mps: float, params: AdapterParams) -> float:
    """PD altitude hold: a_up = kp (alt_ref - alt) - kd v_up, clipped to +-alt_accel_max (m/s^2, ENU up),
    with the adapter's gains: the links' loop (:func:`links.vehicle_link.altitude_hold_accel_enu`).

    Gravity is the autopilot's job: GUIDED/OFFBOARD accelerations are kinematic.
    """
    return altitude_hold_accel_enu(alt_ref_m, alt_m, v_up_mps, params.alt_kp_per_s2, params.alt_kd_per_s,
                                   params.alt_accel_max_mps2)


class QuadrotorAdapter:
    """Telemetry -> [px, py, vx, vy] (ENU) and u* = planar acceleration (ENU) -> setpoint."""

    kind: ClassVar[str] = "quadrotor"

    def __init__(self, flavour: Flavour | str, params: AdapterParams | None = None) -> None:
        self.flavour: Flavour = check_flavour(flavour)
        self.params = params or AdapterParams()
        self.model = DoubleIntegrator()

    def reset(self, tel: Telemetry) -> None:
        """Nothing to integrate: the quadrotor state is measured directly."""

    def state(self, tel: Telemetry, dt_s: float) -> Array:
        """x = [px, py, vx, vy] ENU (LOCAL_POSITION_NED, converted by the link with links.frames)."""
        p, v = tel.p_enu_m, tel.v_enu_mps
        return np.array([p[0], p[1], v[0], v[1]], dtype=float)

    def command(self, u: Array, x: Array, tel: Telemetry, dt_s: float) -> Setpoint:
        """u = [ax, ay] ENU (m/s^2) -> the flavour's setpoint (accelerations are not integrated)."""
        check_dt(dt_s)
        a_ned = enu_to_ned([float(u[0]), float(u[1]), 0.0])
        alt_ref = self.params.altitude_m
        if self.flavour == "px4":
            return Setpoint(FRAME_LOCAL_NED, MASK_ACC_XY_POS_Z, z=-alt_ref, afx=a_ned[0], afy=a_ned[1])
        a_up = altitude_hold_accel_up(alt_ref, tel.p_enu_m[2], tel.v_enu_mps[2], self.params)
        return Setpoint(FRAME_LOCAL_NED, MASK_ACC_ONLY, afx=a_ned[0], afy=a_ned[1], afz=-a_up)

    def brake(self, tel: Telemetry | None) -> Setpoint:
        """Zero horizontal velocity, vertical velocity back toward the held altitude (velocity only,
        mask 0xDC7: both flavours take it, and the autopilot brakes with its own loops and estimator)."""
        vz_ned = 0.0
        if tel is not None and math.isfinite(tel.p_enu_m[2]):
            climb = clip(BRAKE_ALT_GAIN_PER_S * (self.params.altitude_m - tel.p_enu_m[2]),
                         -BRAKE_CLIMB_MAX_MPS, BRAKE_CLIMB_MAX_MPS)
            vz_ned = -climb
        return Setpoint(FRAME_LOCAL_NED, MASK_VEL_ONLY, vz=vz_ned, kind="brake")

    def accepts(self, sp: Setpoint) -> bool:
        """Whether this flavour executes ``sp`` (MAVLINK.md A.4; ArduCopter: whole groups only)."""
        if sp.coordinate_frame != FRAME_LOCAL_NED:
            return False
        if self.flavour == "px4":
            return True
        groups = [(sp.type_mask >> s) & 7 for s in (0, 3, 6)]
        if any(g not in (0, 7) for g in groups):
            return False
        pos, vel, acc = (g == 0 for g in groups)
        return (pos or vel or acc) and not (pos and acc and not vel)
