"""Ackermann car (F1Tenth): Eq. ``eqn: ackermann drive`` / ``eqn: converted ackermann drive``,
x = [px, py, delta1, v, delta3] ENU, u = [v_dot, delta3_dot].

Telemetry gives p, the heading delta1 (attitude yaw), the yaw rate and the velocity; the signed speed
is |v| with the sign of v . heading. The steering angle delta3 is used as measured when the vehicle
reports it (``Telemetry.steer_rad``: the perfect autopilot does); no MAVLink autopilot does, so it is
then estimated by fusing two sources (a fixed-gain complementary filter):

* prediction: the integrated steering command, delta3 += u2 dt (the model's delta3_dot = u2 + d2), the
  previous u2 over the time it was really held;
* measurement: the yaw rate inverted through delta1_dot = v / l_r sin(delta2) for delta2, then
  delta3 = atan(tan(delta2) / kappa) (``control.models.Ackermann.steer_for_yaw_rate``), used only above a
  speed where the yaw rate carries information.

Command: u1 integrates to a speed, the steering estimate plus u2 dt gives the steering command, and
delta1_dot = v / l_r sin(delta2(delta3_cmd)) the turn rate (v measured, as the autopilot inverts it):
ArduRover gets forward speed + yaw rate, a PX4 rover a velocity vector along the integrated heading
(PX4's Ackermann rover points its body at the direction of the velocity setpoint).
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from control.models import Ackermann
from links.vehicle_link import ModelInputSetpoint, Setpoint
from mission.vehicles.base import AdapterParams, Array, Flavour, HeldInput, Telemetry, clip
from mission.vehicles.rover import RoverAdapter, planar_pose_enu, signed_speed


class AckermannAdapter(RoverAdapter):
    """Telemetry -> [px, py, delta1, v, delta3]; u* = [v_dot, delta3_dot] -> speed + turn setpoint."""

    kind: ClassVar[str] = "ackermann"
    model: Ackermann

    def __init__(self, flavour: Flavour | str, params: AdapterParams | None = None, l_f_m: float = 0.17145,
                 l_r_m: float = 0.15875) -> None:
        super().__init__(flavour, params, Ackermann(l_f_m=l_f_m, l_r_m=l_r_m))
        self.steer_estimate_rad = 0.0
        self.steer_measured_rad = math.nan
        self._held_u2 = HeldInput()
        self.keep_indices = (4,)  # the estimate is integrated up to now: not predicted again

    def reset(self, tel: Telemetry, steer_rad: float = 0.0) -> None:
        """Start the integrators at the measured speed and heading and a known steering angle."""
        super().reset(tel)
        smax = self.params.limits.steer_max_rad
        self.steer_estimate_rad = clip(tel.steer_rad if math.isfinite(tel.steer_rad) else steer_rad, -smax, smax)
        self._held_u2.reset()

    def state(self, tel: Telemetry) -> Array:
        """x = [px, py, delta1, v, delta3]; delta3 measured, or the estimate corrected with the yaw rate."""
        p, v, yaw, rate = planar_pose_enu(tel)
        speed = signed_speed(v, yaw)
        if math.isfinite(tel.steer_rad):
            self.keep_indices = ()
            self.steer_measured_rad = self.steer_estimate_rad = float(tel.steer_rad)
            return np.array([p[0], p[1], yaw, speed, self.steer_estimate_rad])
        self.keep_indices = (4,)
        self.steer_measured_rad = math.nan
        if abs(speed) >= self.params.steer_fusion_min_speed_mps and math.isfinite(tel.yaw_rate_enu_radps):
            meas = self.model.steer_for_yaw_rate(rate, speed, self.params.limits.steer_max_rad)
            self.steer_measured_rad = meas
            self.steer_estimate_rad += self.params.steer_fusion_gain * (meas - self.steer_estimate_rad)
        return np.array([p[0], p[1], yaw, speed, self.steer_estimate_rad])

    def command(self, u: Array, x: Array, tel: Telemetry, elapsed_s: float) -> Setpoint:
        """Integrate u1 to a speed and u2 to a steering angle, then to a turn rate (ArduRover) or heading (PX4)."""
        u1, u2 = float(u[0]), float(u[1])
        if self.autopilot is None:  # the perfect autopilot takes u* itself
            return ModelInputSetpoint(u1, u2)
        period = self.params.period_s
        smax = self.params.limits.steer_max_rad
        v_sp = self._speed.step(u1, float(x[3]), elapsed_s, period)
        steer0 = self.steer_estimate_rad + self._held_u2.correction(elapsed_s)
        self.steer_estimate_rad = clip(steer0 + u2 * period, -smax, smax)
        self._held_u2.hold(u2, period)
        steer_sp = clip(self.steer_estimate_rad + self.params.steer_lead_s * u2, -smax, smax)
        # The autopilot turns a yaw rate into a steering angle with the speed it measures now, so
        # the rate is computed with the measured speed: it maps back to exactly steer_sp.
        rate = self.model.yaw_rate(float(x[3]), steer_sp)
        return self.turn_setpoint(v_sp, rate, float(x[2]), elapsed_s)
