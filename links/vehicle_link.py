"""The small vehicle interface the mission app uses, shared by the MAVLink and MAVSDK backends.

Everything here is in the ENU world frame (x east, y north, z up, yaw counter-clockwise from
east), SI units; the backends convert to NED with :mod:`links.frames`.

Setpoints are typed and in ENU (:data:`Setpoint`); each backend maps them to its wire format in one
place (``links.mavlink.Vehicle.send_setpoint``: SET_POSITION_TARGET_LOCAL_NED through links.frames;
``links.mavsdk_backend.MavsdkVehicle.send_setpoint``: its offboard calls; the perfect autopilot of
``sim.perfect_autopilot``: the model input itself):

* :class:`AccelSetpoint` — planar acceleration a = υ̇ (the input u of Eq. sys for the altitude-held
  quadrotor) plus either an altitude to hold (autopilots that mix per axis: PX4) or the vertical
  acceleration itself (accel-only autopilots: ArduCopter GUIDED, MAVSDK; the adapter closes the
  altitude loop, :func:`altitude_hold_accel_enu`).
* :class:`VelocitySetpoint` — a velocity vector, optionally with a heading (PX4 rovers steer to it; brakes).
* :class:`SpeedYawRateSetpoint` — forward speed + yaw rate (ArduRover GUIDED).
* :class:`ModelInputSetpoint` — the paper's input u* itself (only the perfect-autopilot backend).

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
from typing import Any, Callable, Protocol, Union, runtime_checkable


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
        steer_rad: front-wheel steering angle (Ackermann delta3) when the vehicle reports it (NaN: not
            reported; the Ackermann adapter then estimates it).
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
    steer_rad: float = math.nan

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


def _check_finite(what: str, **values: float | None) -> None:
    for name, v in values.items():
        if v is not None and not math.isfinite(v):
            raise ValueError(f"{what}.{name} = {v!r} is not finite; refusing to send it as a setpoint")


@dataclass(frozen=True, slots=True)
class AccelSetpoint:
    """Planar acceleration (ENU, m/s^2) with the vertical axis given as exactly one of: an altitude to
    hold (``z_enu_m``, ENU up) or a vertical acceleration (``a_up_mps2``); neither: a_up = 0."""

    ax_enu_mps2: float
    ay_enu_mps2: float
    z_enu_m: float | None = None
    a_up_mps2: float | None = None
    purpose: str = "track"

    def __post_init__(self) -> None:
        _check_finite("AccelSetpoint", ax_enu_mps2=self.ax_enu_mps2, ay_enu_mps2=self.ay_enu_mps2,
                      z_enu_m=self.z_enu_m, a_up_mps2=self.a_up_mps2)
        if self.z_enu_m is not None and self.a_up_mps2 is not None:
            raise ValueError("AccelSetpoint: give z_enu_m (altitude hold) or a_up_mps2, not both")


@dataclass(frozen=True, slots=True)
class VelocitySetpoint:
    """Velocity vector (ENU, m/s), optionally with a heading to point at (ENU yaw, rad)."""

    vx_enu_mps: float
    vy_enu_mps: float
    vz_enu_mps: float = 0.0
    yaw_enu_rad: float | None = None
    purpose: str = "track"

    def __post_init__(self) -> None:
        _check_finite("VelocitySetpoint", vx_enu_mps=self.vx_enu_mps, vy_enu_mps=self.vy_enu_mps,
                      vz_enu_mps=self.vz_enu_mps, yaw_enu_rad=self.yaw_enu_rad)


@dataclass(frozen=True, slots=True)
class SpeedYawRateSetpoint:
    """Forward speed along the body x axis (m/s) and yaw rate about up (ENU, counter-clockwise, rad/s)."""

    speed_mps: float
    yaw_rate_enu_radps: float
    purpose: str = "track"

    def __post_init__(self) -> None:
        _check_finite("SpeedYawRateSetpoint", speed_mps=self.speed_mps, yaw_rate_enu_radps=self.yaw_rate_enu_radps)


@dataclass(frozen=True, slots=True)
class ModelInputSetpoint:
    """The model input u* of the paper's native model (u1, u2 in the model's units), applied as it is."""

    u1: float
    u2: float
    purpose: str = "track"

    def __post_init__(self) -> None:
        _check_finite("ModelInputSetpoint", u1=self.u1, u2=self.u2)


Setpoint = Union[AccelSetpoint, VelocitySetpoint, SpeedYawRateSetpoint, ModelInputSetpoint]

def encoding_kind(sp: Setpoint) -> str:
    """The setpoint kind an autopilot description (links.mavlink.autopilots) encodes or refuses: "accel_xy_alt"
    (acceleration x, y + an altitude to hold), "accel", "velocity", "velocity_yaw", "body_velocity_yaw_rate",
    or "model_input" (the perfect autopilot only)."""
    t = type(sp)
    if t is AccelSetpoint:
        return "accel_xy_alt" if sp.z_enu_m is not None else "accel"  # type: ignore[union-attr]
    if t is VelocitySetpoint:
        return "velocity" if sp.yaw_enu_rad is None else "velocity_yaw"  # type: ignore[union-attr]
    if t is SpeedYawRateSetpoint:
        return "body_velocity_yaw_rate"
    if t is ModelInputSetpoint:
        return "model_input"
    raise TypeError(f"{t.__name__} is not a setpoint")


#: The name of each setpoint type in logs (``sp_kind`` = ``<kind>/<purpose>``).
SETPOINT_KIND: dict[type, str] = {AccelSetpoint: "accel", VelocitySetpoint: "velocity",
                                  SpeedYawRateSetpoint: "speed_yaw_rate", ModelInputSetpoint: "model_input"}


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

    def send_setpoint(self, sp: Setpoint) -> None:
        """Put one typed ENU setpoint on the wire (never blocks). Raises ValueError for a type this backend
        cannot express (e.g. a ModelInputSetpoint to a real autopilot)."""

    def telemetry(self) -> Telemetry:
        """The latest snapshot (never blocks)."""

    # optional: ``link_counters() -> dict[str, int]``, the wire's counters (received, sent, dropped per reason);
    # the MAVLink backend has it (the mission's stats report it as ``link``), MAVSDK's parsing is mavsdk_server's

    async def wait_telemetry(self, timeout_s: float = ...) -> Telemetry:
        """Wait for the next position update and return the snapshot."""

    async def hold(self) -> None:
        """Leave offboard: PX4 Hold, ArduCopter BRAKE, ArduRover HOLD."""

    async def land(self) -> None: ...

    async def close(self) -> None: ...


def tick_telemetry_reader(link: Any) -> Callable[[], Telemetry]:
    """What a control tick calls for its telemetry: the backend's ``tick_telemetry`` when it has one (the
    MAVLink backend drains its socket there and keeps it out of the event loop's selector while the loop
    ticks: links.mavlink.link.MavlinkLink.tick_read), else its ``telemetry``."""
    return getattr(link, "tick_telemetry", None) or link.telemetry
