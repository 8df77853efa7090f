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
from mission.vehicles.base import AdapterParams, Array, Flavour, Setpoint, Telemetry, check_dt
from mission.vehicles.rover import RoverAdapter, planar_pose_enu, signed_speed


class DiffDriveAdapter(RoverAdapter):
    """Telemetry -> [px, py, theta, v]; u* = [v_dot, theta_dot] -> speed + heading / turn-rate setpoint."""

    kind: ClassVar[str] = "diffdrive"

    def __init__(self, flavour: Flavour | str, params: AdapterParams | None = None) -> None:
        super().__init__(flavour, params, Unicycle())

    def state(self, tel: Telemetry, dt_s: float) -> Array:
        """x = [px, py, theta, v] with v the signed forward speed."""
        p, v, yaw, _ = planar_pose_enu(tel)
        return np.array([p[0], p[1], yaw, signed_speed(v, yaw)])

    def command(self, u: Array, x: Array, tel: Telemetry, dt_s: float) -> Setpoint:
        """Integrate u1 to a speed; u2 is the turn rate (ArduRover) or integrated to a heading (PX4)."""
        check_dt(dt_s)
        u1, u2 = float(u[0]), float(u[1])
        v_sp = self._speed.step(u1, float(x[3]), dt_s)
        return self.turn_setpoint(v_sp, u2, float(x[2]), dt_s)
