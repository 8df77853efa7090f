"""The small vehicle interface the mission app uses, shared by the MAVLink and MAVSDK backends.

Everything here is in the ENU world frame (x east, y north, z up, yaw counter-clockwise from
east), SI units; the backends convert to NED with :mod:`links.frames`.

Setpoint semantics (DESIGN.md, "Vehicle → setpoint mapping"):

* :meth:`VehicleLink.send_accel_setpoint_enu` — planar acceleration a = υ̇ (the input u of
  Eq. sys for the altitude-held quadrotor) plus, optionally, a z position to hold.
* :meth:`VehicleLink.send_velocity_setpoint_enu` — a velocity vector (PX4 rovers steer to it).
* :meth:`VehicleLink.send_body_velocity_setpoint` — forward speed + yaw rate (ArduRover GUIDED).

Streaming: the MAVLink backend sends exactly one message per call; the app owns the rate.
The MAVSDK backend additionally re-sends the last setpoint at 20 Hz by itself (MAVSDK does that
internally and it cannot be turned off), so with MAVSDK a stalled app still looks alive to the
autopilot until MAVSDK's own watchdog stops (3 s after the mode leaves OFFBOARD); the app's
watchdogs must hold/brake explicitly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Protocol, Sequence, runtime_checkable


class LandedState(str, Enum):
    """MAV_LANDED_STATE (EXTENDED_SYS_STATE) / MAVSDK LandedState."""

    UNKNOWN = "unknown"
    ON_GROUND = "on_ground"
    IN_AIR = "in_air"
    TAKING_OFF = "taking_off"
    LANDING = "landing"


_NAN3 = (math.nan, math.nan, math.nan)


@dataclass(frozen=True, slots=True)
class Telemetry:
    """Snapshot of what the vehicle last reported, in ENU.

    Time stamps are the local ``time.monotonic()`` at reception of the message that carried the
    field (``-inf`` when never received), so staleness is ``now - t_*``.

    Attributes:
        p_enu_m: position in the local ENU frame (origin: the autopilot's local origin), m.
        v_enu_mps: velocity in ENU, m/s.
        yaw_enu_rad: heading, counter-clockwise from east, rad.
        yaw_rate_enu_radps: yaw rate about up, rad/s.
        armed: HEARTBEAT SAFETY_ARMED.
        mode: mode name (``links.mavlink.modes``; MAVSDK FlightMode names mapped to the same names).
        offboard: True in PX4 OFFBOARD / ArduPilot GUIDED.
        landed_state: from EXTENDED_SYS_STATE.
        t_position_mono_s, t_attitude_mono_s, t_heartbeat_mono_s, t_landed_mono_s: receive times.
        time_boot_ms: autopilot time of the position message (0 if unknown).
    """

    p_enu_m: tuple[float, float, float] = _NAN3
    v_enu_mps: tuple[float, float, float] = _NAN3
    yaw_enu_rad: float = math.nan
    yaw_rate_enu_radps: float = math.nan
    armed: bool = False
    mode: str = "UNKNOWN"
    offboard: bool = False
    landed_state: LandedState = LandedState.UNKNOWN
    t_position_mono_s: float = -math.inf
    t_attitude_mono_s: float = -math.inf
    t_heartbeat_mono_s: float = -math.inf
    t_landed_mono_s: float = -math.inf
    time_boot_ms: int = 0

    @property
    def has_position(self) -> bool:
        return math.isfinite(self.t_position_mono_s) and all(math.isfinite(c) for c in self.p_enu_m)

    def position_age_s(self, now_mono_s: float) -> float:
        return now_mono_s - self.t_position_mono_s


#: takeoff(): climb time allowed per metre of altitude plus a fixed margin; done at this fraction
#: of the requested altitude (both backends).
TAKEOFF_TIMEOUT_PER_M_S = 4.0
TAKEOFF_TIMEOUT_MARGIN_S = 5.0
TAKEOFF_DONE_FRACTION = 0.9

#: altitude PD loop used where an autopilot takes no "accel xy + position z" setpoint
#: (ArduCopter GUIDED, MAVSDK's set_acceleration_ned): a_z = kp (z_ref - z) - kd v_z, clipped.
ALT_HOLD_KP = 4.0  # 1/s^2
ALT_HOLD_KD = 3.0  # 1/s
ALT_HOLD_MAX_ACCEL_MPS2 = 3.0


def altitude_hold_accel_enu(
    z_ref_enu_m: float,
    z_enu_m: float,
    vz_enu_mps: float,
    kp: float = ALT_HOLD_KP,
    kd: float = ALT_HOLD_KD,
    max_accel_mps2: float = ALT_HOLD_MAX_ACCEL_MPS2,
) -> float:
    """Vertical acceleration (ENU, up positive) that holds ``z_ref_enu_m``: a critically damped-ish PD.

    Returns 0 when the state is not finite (no telemetry yet): better no vertical demand than NaN.
    """
    if not (math.isfinite(z_enu_m) and math.isfinite(vz_enu_mps)):
        return 0.0
    az = kp * (z_ref_enu_m - z_enu_m) - kd * vz_enu_mps
    return max(-max_accel_mps2, min(max_accel_mps2, az))


@runtime_checkable
class VehicleLink(Protocol):
    """What the mission app needs from a vehicle backend (MAVLink: ``links.mavlink.Vehicle``,
    MAVSDK: ``links.mavsdk_backend.MavsdkVehicle``).

    All waits have named default timeouts in the backend module and raise
    ``links.errors.LinkTimeout``; refusals raise ``links.errors.CommandDenied``.
    """

    async def connect(self) -> None:
        """Open the transport if needed and wait for the vehicle's first heartbeat."""

    async def wait_ready(self) -> None:
        """Wait until a local position estimate is streaming (and request the streams needed)."""

    async def arm(self) -> None: ...

    async def disarm(self, force: bool = False) -> None: ...

    async def takeoff(self, alt_m: float) -> None:
        """Climb to ``alt_m`` above the current position and return when (nearly) there."""

    async def start_offboard(self) -> None:
        """Enter the mode that follows our setpoints (PX4 OFFBOARD, ArduPilot GUIDED).

        Call after at least one setpoint was sent and while they keep streaming (PX4 refuses
        OFFBOARD without a live setpoint stream; MAVSDK refuses locally with NO_SETPOINT_SET).
        """

    async def send_accel_setpoint_enu(self, a_enu_mps2: Sequence[float], z_enu_m: float | None = None) -> None: ...

    async def send_velocity_setpoint_enu(self, v_enu_mps: Sequence[float], yaw_enu_rad: float | None = None) -> None: ...

    async def send_body_velocity_setpoint(self, forward_mps: float, yaw_rate_enu_radps: float) -> None: ...

    def telemetry(self) -> Telemetry:
        """The latest snapshot (never blocks)."""

    async def wait_telemetry(self, timeout_s: float = ...) -> Telemetry:
        """Wait for the next position update and return the snapshot."""

    async def hold(self) -> None:
        """Leave offboard: PX4 Hold, ArduCopter BRAKE, ArduRover HOLD."""

    async def land(self) -> None: ...

    async def close(self) -> None: ...
