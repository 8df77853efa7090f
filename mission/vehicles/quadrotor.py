"""Quadrotor in altitude hold: the paper's double integrator in the plane (Eq. ``eqn: sys`` with
f_v = 0, h_v = I, case study "Drone"), x = [px, py, vx, vy] ENU, u = [ax, ay] ENU.

Setpoints (typed, ENU; the backend maps them to its wire format):

* PX4 over MAVLink: :class:`AccelSetpoint` with the altitude to hold (PX4 mixes per axis, so the
  autopilot holds the altitude itself).
* ArduCopter GUIDED (no mixed groups) and MAVSDK (no per-axis setpoint): :class:`AccelSetpoint` with the
  vertical acceleration of the altitude-hold PD loop here (:func:`altitude_hold_accel_up`).
* the perfect autopilot: the model input u* itself.

Brake (stale inputs, fallback hold): a zero horizontal velocity, the vertical velocity back toward the
held altitude, which every autopilot's own velocity loop executes with its own estimator.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from control.models import DoubleIntegrator
from links.vehicle_link import (
    AccelSetpoint,
    ModelInputSetpoint,
    Setpoint,
    VelocitySetpoint,
    altitude_hold_accel_enu,
)
from mission.vehicles.base import (AdapterParams, Array, Flavour, Telemetry, check_dt, check_flavour, clip, describe,
                                   executes)

# Vertical speed limit of the brake setpoint's altitude correction.
BRAKE_CLIMB_MAX_MPS = 0.5
BRAKE_ALT_GAIN_PER_S = 1.0


def altitude_hold_accel_up(alt_ref_m: float, alt_m: float, v_up_mps: float, params: AdapterParams) -> float:
    """PD altitude hold: a_up = kp (alt_ref - alt) - kd v_up, clipped to +-alt_accel_max (m/s^2, ENU up),
    with the adapter's gains (the one formula: :func:`links.vehicle_link.altitude_hold_accel_enu`).

    Gravity is the autopilot's job: GUIDED/OFFBOARD accelerations are kinematic.
    """
    return altitude_hold_accel_enu(alt_ref_m, alt_m, v_up_mps, params.alt_kp_per_s2, params.alt_kd_per_s,
                                   params.alt_accel_max_mps2)


class QuadrotorAdapter:
    """Telemetry -> [px, py, vx, vy] (ENU) and u* = planar acceleration (ENU) -> setpoint."""

    kind: ClassVar[str] = "quadrotor"
    keep_indices: tuple[int, ...] = ()

    def __init__(self, flavour: Flavour | str, params: AdapterParams | None = None) -> None:
        self.flavour: Flavour = check_flavour(flavour)
        self.autopilot = describe(self.flavour, "copter")
        self.params = params or AdapterParams()
        self.model = DoubleIntegrator()
        per_axis = self.params.per_axis_accel
        if per_axis is None:  # by the firmware: PX4 takes acceleration x, y with an altitude, ArduCopter does not
            per_axis = self.autopilot is not None and self.autopilot.accepts("accel_xy_alt")
        self.per_axis = bool(per_axis)

    def reset(self, tel: Telemetry) -> None:
        """Nothing to integrate: the quadrotor state is measured directly."""

    def state(self, tel: Telemetry) -> Array:
        """x = [px, py, vx, vy] ENU."""
        p, v = tel.p_enu_m, tel.v_enu_mps
        return np.array([p[0], p[1], v[0], v[1]], dtype=float)

    def command(self, u: Array, x: Array, tel: Telemetry, elapsed_s: float) -> Setpoint:
        """u = [ax, ay] ENU (m/s^2) -> the flavour's setpoint (accelerations are not integrated)."""
        ax, ay = float(u[0]), float(u[1])
        if self.autopilot is None:
            return ModelInputSetpoint(ax, ay)
        alt_ref = self.params.altitude_m
        if self.per_axis:
            return AccelSetpoint(ax, ay, z_enu_m=alt_ref)
        return AccelSetpoint(ax, ay, a_up_mps2=altitude_hold_accel_up(alt_ref, tel.p_enu_m[2], tel.v_enu_mps[2],
                                                                      self.params))

    def brake(self, tel: Telemetry | None) -> Setpoint:
        """Zero horizontal velocity, vertical velocity back toward the held altitude (velocity only: every
        flavour takes it, and the autopilot brakes with its own loops and estimator)."""
        climb = 0.0
        if tel is not None and math.isfinite(tel.p_enu_m[2]):
            climb = clip(BRAKE_ALT_GAIN_PER_S * (self.params.altitude_m - tel.p_enu_m[2]),
                         -BRAKE_CLIMB_MAX_MPS, BRAKE_CLIMB_MAX_MPS)
        return VelocitySetpoint(0.0, 0.0, climb, purpose="brake")

    def accepts(self, sp: Setpoint) -> bool:
        """Whether this firmware executes ``sp`` (its description; ArduCopter GUIDED: no accel + position)."""
        return executes(self.autopilot, sp)

__all__ = ["QuadrotorAdapter", "altitude_hold_accel_up", "check_dt"]
