"""Differential drive (TurtleBot3): Eq. ``eqn: converted unicycle model``, x = [px, py, theta, v] ENU,
u = [v_dot, theta_dot].

Telemetry: p from LOCAL_POSITION_NED, theta from ATTITUDE yaw, v = signed forward speed
(velocity . heading). Command: u1 is integrated to a speed (no ground autopilot takes acceleration),
u2 is the turn rate itself:

* PX4 rover: a LOCAL_NED velocity vector of that speed along the integrated heading theta_cmd;
* ArduRover: BODY_NED speed + yaw rate (mask 0x5C7).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from control.models import Unicycle
from mission.vehicles.base import AdapterParams, Array, Flavour, Setpoint, Telemetry, check_dt, check_flavour
from mission.vehicles.rover import (
    HeadingIntegrator,
    SpeedIntegrator,
    body_speed_yaw_rate_setpoint,
    brake_setpoint,
    planar_pose_enu,
    rover_accepts,
    signed_speed,
    velocity_setpoint_along,
)


class DiffDriveAdapter:
    """Telemetry -> [px, py, theta, v]; u* = [v_dot, theta_dot] -> speed + heading / turn-rate setpoint."""

    kind: ClassVar[str] = "diffdrive"

    def __init__(self, flavour: Flavour | str, params: AdapterParams | None = None) -> None:
        self.flavour: Flavour = check_flavour(flavour)
        self.params = params or AdapterParams()
        self.model = Unicycle()
        self._speed = SpeedIntegrator(self.params)
        self._heading = HeadingIntegrator(self.params)

    def reset(self, tel: Telemetry) -> None:
        """Start the integrators at the measured speed and heading."""
        _, v, yaw, _ = planar_pose_enu(tel)
        self._speed.reset(signed_speed(v, yaw))
        self._heading.reset(yaw)

    @property
    def speed_command_mps(self) -> float:
        return self._speed.v_cmd_mps

    def state(self, tel: Telemetry, dt_s: float) -> Array:
        """x = [px, py, theta, v] with v the signed forward speed."""
        p, v, yaw, _ = planar_pose_enu(tel)
        return np.array([p[0], p[1], yaw, signed_speed(v, yaw)])

    def command(self, u: Array, x: Array, tel: Telemetry, dt_s: float) -> Setpoint:
        """Integrate u1 to a speed; u2 is the turn rate (ArduRover) or integrated to a heading (PX4)."""
        check_dt(dt_s)
        u1, u2 = float(u[0]), float(u[1])
        v_sp = self._speed.step(u1, float(x[3]), dt_s)
        if self.flavour == "ardupilot":
            return body_speed_yaw_rate_setpoint(v_sp, u2)
        heading = self._heading.step(u2, float(x[2]), dt_s)
        return velocity_setpoint_along(v_sp, heading + self.params.heading_lead_s * u2)

    def brake(self, tel: Telemetry | None) -> Setpoint:
        return brake_setpoint(self.flavour)

    def accepts(self, sp: Setpoint) -> bool:
        return rover_accepts(self.flavour, sp)
