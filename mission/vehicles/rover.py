"""Shared rover logic: no ground autopilot takes acceleration, so u is integrated over time.

The rovers' paper inputs are u1 = v_dot and u2 = delta3_dot (Ackermann, Eq. ``eqn: ackermann drive``)
or u2 = theta_dot (diff drive, Eq. ``eqn: converted unicycle model``). The adapters integrate u1 to a
speed command and turn u2 into a heading (course) or yaw-rate command, then write (typed, ENU):

* PX4 rover: a velocity vector of length v along the commanded course (PX4 rovers steer to the
  velocity direction);
* ArduRover GUIDED: forward speed + yaw rate;
* the perfect autopilot: u* itself (nothing to integrate).

Timing: a command integrates the previous input over the time it was really held (``elapsed_s``, the
measured time since the previous setpoint) and plans the new one over the nominal period: a late or
early tick leaves the integrators where the vehicle's commanded motion really is.

The integrators are anchored to the measurement (anti-windup): a command may lead the measured
speed/heading by at most ``windup_*``, so after a hold, a brake or a blocked wheel the command
restarts from where the vehicle really is.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from control.models import PlanarModel
from links.frames import wrap_pi
from links.mavlink.autopilots import Autopilot
from links.vehicle_link import Setpoint, SpeedYawRateSetpoint, VelocitySetpoint
from mission.vehicles.base import AdapterParams, Flavour, HeldInput, Telemetry, check_flavour, clip, describe, executes


def planar_pose_enu(tel: Telemetry) -> tuple[np.ndarray, np.ndarray, float, float]:
    """(p_enu_m (2,), v_enu_mps (2,), yaw_enu_rad, yaw_rate_enu_radps) of a telemetry snapshot.

    Without an ATTITUDE yaw (NaN) the heading falls back to the velocity direction (forward motion
    assumed), and the yaw rate to 0.
    """
    p = np.asarray(tel.p_enu_m[:2], dtype=float)
    v = np.asarray(tel.v_enu_mps[:2], dtype=float)
    yaw = tel.yaw_enu_rad if math.isfinite(tel.yaw_enu_rad) else math.atan2(v[1], v[0])
    rate = tel.yaw_rate_enu_radps if math.isfinite(tel.yaw_rate_enu_radps) else 0.0
    return p, v, float(yaw), float(rate)


def signed_speed(v_enu_mps: np.ndarray, heading_enu_rad: float) -> float:
    """Signed forward speed: |v| with the sign of v . [cos heading, sin heading] (reverse < 0)."""
    speed = float(math.hypot(v_enu_mps[0], v_enu_mps[1]))
    along = float(v_enu_mps[0] * math.cos(heading_enu_rad) + v_enu_mps[1] * math.sin(heading_enu_rad))
    return -speed if along < 0.0 else speed


def velocity_setpoint_along(speed_mps: float, course_enu_rad: float, purpose: str = "track") -> VelocitySetpoint:
    """PX4 rover: a velocity vector of length ``speed_mps`` along ``course_enu_rad`` (ENU)."""
    return VelocitySetpoint(speed_mps * math.cos(course_enu_rad), speed_mps * math.sin(course_enu_rad), 0.0,
                            purpose=purpose)


def brake_setpoint(autopilot: Autopilot | None) -> Setpoint:
    """Zero speed in the firmware's rover command: a zero velocity vector (PX4, and the perfect autopilot's
    velocity brake), or zero speed and turn rate (ArduRover)."""
    if autopilot is not None and autopilot.rover_command == "body_velocity_yaw_rate":
        return SpeedYawRateSetpoint(0.0, 0.0, purpose="brake")
    return VelocitySetpoint(0.0, 0.0, 0.0, purpose="brake")


class SpeedIntegrator:
    """v_cmd += u1 dt, inside [0, v_max] and within windup of the measured speed.

    The rovers never reverse under the controller: the speed floor v_min of Assumption
    ``ass:forward_motion`` is the QP's soft barrier; the integrator itself only stops at 0.
    """

    def __init__(self, params: AdapterParams) -> None:
        self.params = params
        self.v_cmd_mps = 0.0
        self._held = HeldInput()

    def reset(self, v_meas_mps: float) -> None:
        self.v_cmd_mps = clip(v_meas_mps, 0.0, self.params.limits.v_max_mps)
        self._held.reset()

    def step(self, u1_mps2: float, v_meas_mps: float, elapsed_s: float, period_s: float | None = None) -> float:
        """Advance to the end of the coming period; returns the speed setpoint held over it.

        The previous u1 is integrated over the time it was really held (``elapsed_s``; the plan assumed
        the previous period), the new u1 over ``period_s`` (default: ``elapsed_s``). The setpoint is the
        integrated speed at mid-period (the value a zero-order hold is centred on) plus the lead
        ``speed_lead_s * u1``: a first-order loop of that time constant then realises v_dot = u1.
        """
        period = elapsed_s if period_s is None else period_s
        w = self.params.windup_speed_mps
        v_max = self.params.limits.v_max_mps
        v0 = self.v_cmd_mps + self._held.correction(elapsed_s)
        v = clip(v0 + u1_mps2 * period, v_meas_mps - w, v_meas_mps + w)
        self.v_cmd_mps = clip(v, 0.0, v_max)
        self._held.hold(u1_mps2, period)
        return clip(self.v_cmd_mps + (self.params.speed_lead_s - 0.5 * period) * u1_mps2, 0.0, v_max)


class HeadingIntegrator:
    """psi_cmd += rate dt (the previous rate over the elapsed time, the new one over the period), kept
    within windup of the measured angle (wrapped)."""

    def __init__(self, params: AdapterParams) -> None:
        self.params = params
        self.angle_rad = 0.0
        self._held = HeldInput()

    def reset(self, angle_meas_rad: float) -> None:
        self.angle_rad = wrap_pi(angle_meas_rad)
        self._held.reset()

    def step(self, rate_radps: float, angle_meas_rad: float, elapsed_s: float, period_s: float | None = None) -> float:
        period = elapsed_s if period_s is None else period_s
        w = self.params.windup_heading_rad
        a0 = self.angle_rad + self._held.correction(elapsed_s)
        err = clip(wrap_pi(a0 + rate_radps * period - angle_meas_rad), -w, w)
        self.angle_rad = wrap_pi(angle_meas_rad + err)
        self._held.hold(rate_radps, period)
        return self.angle_rad


class RoverAdapter:
    """What the Ackermann and diff-drive adapters share: the speed and heading integrators, the last step
    from (speed, turn rate) to the flavour's setpoint, the brake and the flavour's rules.

    Subclasses give ``state`` and ``command`` (how u2 becomes a turn rate is the model's business).
    """

    kind: ClassVar[str]
    keep_indices: tuple[int, ...] = ()

    def __init__(self, flavour: Flavour | str, params: AdapterParams | None, model: PlanarModel) -> None:
        self.flavour: Flavour = check_flavour(flavour)
        self.autopilot = describe(self.flavour, "rover")
        self.params = params or AdapterParams()
        self.model = model
        self._speed = SpeedIntegrator(self.params)
        self._heading = HeadingIntegrator(self.params)

    @property
    def speed_command_mps(self) -> float:
        return self._speed.v_cmd_mps

    def reset(self, tel: Telemetry) -> None:
        """Start the integrators at the measured speed and heading."""
        _, v, yaw, _ = planar_pose_enu(tel)
        self._speed.reset(signed_speed(v, yaw))
        self._heading.reset(yaw)

    def turn_setpoint(self, speed_mps: float, yaw_rate_enu_radps: float, heading_meas_rad: float,
                      elapsed_s: float) -> Setpoint:
        """The firmware's rover command: speed and turn rate as they are (ArduRover), or the rate integrated to a
        course along which a velocity vector points, with its lead (PX4)."""
        if self.autopilot is not None and self.autopilot.rover_command == "body_velocity_yaw_rate":
            return SpeedYawRateSetpoint(speed_mps, yaw_rate_enu_radps)
        heading = self._heading.step(yaw_rate_enu_radps, heading_meas_rad, elapsed_s, self.params.period_s)
        return velocity_setpoint_along(speed_mps, heading + self.params.heading_lead_s * yaw_rate_enu_radps)

    def brake(self, tel: Telemetry | None) -> Setpoint:
        return brake_setpoint(self.autopilot)

    def accepts(self, sp: Setpoint) -> bool:
        """Whether this firmware executes ``sp`` (no ground autopilot executes acceleration targets)."""
        return executes(self.autopilot, sp)
