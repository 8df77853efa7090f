"""Differential drive (TurtleBot3): Eq. ``eqn: converted unicycle model``, x = [px, py, theta, v] ENU,
u = [v_dot, theta_dot].

Telemetry: p, theta (attitude yaw), v = signed forward speed (velocity . heading). Command: u1 is
integrated to a speed (no ground autopilot takes acceleration), u2 is the turn rate itself:

* PX4 rover: a velocity vector of that speed along the integrated heading theta_cmd;
* ArduRover: forward speed + yaw rate;
* the perfect autopilot: u* itself.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from control.models import Unicycle
from links.vehicle_link import ModelInputSetpoint, Setpoint
from mission.vehicles.base import AdapterParams, Array, Flavour, Telemetry
from mission.vehicles.rover import RoverAdapter, planar_pose_enu, signed_speed


class DiffDriveAdapter(RoverAdapter):
    """Telemetry -> [px, py, theta, v]; u* = [v_dot, theta_dot] -> speed + heading / turn-rate setpoint."""

    kind: ClassVar[str] = "diffdrive"

    def __init__(self, flavour: Flavour | str, params: AdapterParams | None = None) -> None:
        super().__init__(flavour, params, Unicycle())

    def state(self, tel: Telemetry) -> Array:
        """x = [px, py, theta, v] with v the signed forward speed."""
        p, v, yaw, _ = planar_pose_enu(tel)
        return np.array([p[0], p[1], yaw, signed_speed(v, yaw)])

    def command(self, u: Array, x: Array, tel: Telemetry, elapsed_s: float) -> Setpoint:
        """Integrate u1 to a speed; u2 is the turn rate (ArduRover) or integrated to a heading (PX4)."""
        u1, u2 = float(u[0]), float(u[1])
        if self.autopilot is None:  # the perfect autopilot takes u* itself
            return ModelInputSetpoint(u1, u2)
        v_sp = self._speed.step(u1, float(x[3]), elapsed_s, self.params.period_s)
        return self.turn_setpoint(v_sp, u2, float(x[2]), elapsed_s)
