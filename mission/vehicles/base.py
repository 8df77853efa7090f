"""What every vehicle adapter shares: the telemetry it reads, the setpoint it writes, the contract.

A vehicle adapter sits between MAVLink and the control core (DESIGN.md, "Vehicle -> setpoint mapping"):

* telemetry (:class:`links.vehicle_link.Telemetry`: LOCAL_POSITION_NED + ATTITUDE, already
  converted to ENU by the link with :mod:`links.frames`) -> the model's native state x in ENU
  (``control.models``: quadrotor [px, py, vx, vy], diff drive [px, py, theta, v], Ackermann
  [px, py, delta1, v, delta3]);
* the filtered input u* of the C3BF-QP (Eq. ``eq:main_qp_tv``) -> the one setpoint message that the
  autopilot flavour accepts (SET_POSITION_TARGET_LOCAL_NED with a frame and a type_mask).

Adapters are plain synchronous objects: no clock (every step takes ``dt_s``), no I/O. The setpoint
is described at the wire level (frame, type_mask, NED fields: what the autopilot receives), converted
from ENU with :mod:`links.frames`; :mod:`mission.vehicles.send` puts it on a link.

MAVLink type_mask bits (POSITION_TARGET_TYPEMASK): a set bit means "ignore this field".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from control.limits import VehicleLimits
from control.models import PlanarModel
from links.vehicle_link import Telemetry

Array = NDArray[np.float64]
Flavour = Literal["px4", "ardupilot"]

# MAV_FRAME
FRAME_LOCAL_NED = 1
FRAME_BODY_NED = 8

# POSITION_TARGET_TYPEMASK bits (set = ignore)
IGNORE_X = 1
IGNORE_Y = 2
IGNORE_Z = 4
IGNORE_VX = 8
IGNORE_VY = 16
IGNORE_VZ = 32
IGNORE_AX = 64
IGNORE_AY = 128
IGNORE_AZ = 256
FORCE_SET = 512
IGNORE_YAW = 1024
IGNORE_YAW_RATE = 2048

IGNORE_POS = IGNORE_X | IGNORE_Y | IGNORE_Z
IGNORE_VEL = IGNORE_VX | IGNORE_VY | IGNORE_VZ
IGNORE_ACC = IGNORE_AX | IGNORE_AY | IGNORE_AZ
IGNORE_YAWS = IGNORE_YAW | IGNORE_YAW_RATE

# The masks of DESIGN.md / MAVLINK.md A.4.
MASK_ACC_XY_POS_Z = IGNORE_X | IGNORE_Y | IGNORE_VEL | IGNORE_AZ | IGNORE_YAWS  # 0xD3B: PX4 quad
MASK_ACC_ONLY = IGNORE_POS | IGNORE_VEL | IGNORE_YAWS  # 0xC3F: ArduCopter GUIDED accel branch
MASK_VEL_ONLY = IGNORE_POS | IGNORE_ACC | IGNORE_YAWS  # 0xDC7: velocity vector (PX4 rovers, brakes)
MASK_VEL_POS_Z = IGNORE_X | IGNORE_Y | IGNORE_ACC | IGNORE_YAWS  # 0xDC3: PX4 quad brake at altitude
MASK_BODY_VEL_YAW_RATE = IGNORE_POS | IGNORE_ACC | IGNORE_YAW  # 0x5C7: ArduRover speed + turn rate

assert MASK_ACC_XY_POS_Z == 0xD3B and MASK_ACC_ONLY == 0xC3F and MASK_VEL_ONLY == 0xDC7
assert MASK_BODY_VEL_YAW_RATE == 0x5C7 and MASK_VEL_POS_Z == 0xDC3


@dataclass(frozen=True, slots=True)
class Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED: frame, type_mask and the fields (NED or BODY_NED, SI, rad).

    Ignored fields are sent as 0.0 (ArduPilot and PX4 both accept 0 for masked fields; NaN is not
    safe in every stack). ``kind`` names what the setpoint is for the log: "track", "brake", "hold".
    """

    coordinate_frame: int
    type_mask: int
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    afx: float = 0.0
    afy: float = 0.0
    afz: float = 0.0
    yaw: float = 0.0
    yaw_rate: float = 0.0
    kind: str = "track"

    def fields(self) -> dict[str, float | int]:
        """Keyword arguments of pymavlink's set_position_target_local_ned_encode (minus time/targets)."""
        return {
            "coordinate_frame": self.coordinate_frame,
            "type_mask": self.type_mask,
            "x": self.x, "y": self.y, "z": self.z,
            "vx": self.vx, "vy": self.vy, "vz": self.vz,
            "afx": self.afx, "afy": self.afy, "afz": self.afz,
            "yaw": self.yaw, "yaw_rate": self.yaw_rate,
        }

    def is_finite(self) -> bool:
        # checked before every send: the float fields directly, without building fields()
        return all(map(math.isfinite, (self.x, self.y, self.z, self.vx, self.vy, self.vz, self.afx, self.afy,
                                       self.afz, self.yaw, self.yaw_rate)))

    @property
    def p_ned_m(self) -> tuple[float, float, float]:
        return (self.x, self.y, self.z)

    @property
    def v_ned_mps(self) -> tuple[float, float, float]:
        return (self.vx, self.vy, self.vz)

    @property
    def a_ned_mps2(self) -> tuple[float, float, float]:
        return (self.afx, self.afy, self.afz)


@dataclass(frozen=True)
class AdapterParams:
    """What an adapter needs beyond the model: limits, geometry, and inner-loop compensation.

    Attributes:
        limits: the vehicle's limits (speed floor/ceiling, steering, accelerations).
        altitude_m: held altitude above the local origin (quadrotor, ENU up).
        alt_kp_per_s2, alt_kd_per_s, alt_accel_max_mps2: altitude-hold PD loop of the app when the
            flavour takes acceleration only (ArduCopter, mask 0xC3F).
        speed_lead_s: rovers: the speed setpoint leads the integrated speed by ``speed_lead_s * u1``,
            which cancels a first-order speed loop of that time constant in the autopilot
            (the emulator's ``speed_tau_s``).
        heading_lead_s: PX4 rovers: the heading setpoint leads the integrated heading by
            ``heading_lead_s * rate``, so a P heading loop of gain 1 / heading_lead_s turns at the
            commanded rate (the emulator's ``1 / k_heading_per_s``).
        steer_lead_s: Ackermann: the steering command leads the integrated steering by
            ``steer_lead_s * u2`` (a first-order steering servo, the emulator's ``steer_tau_s``).
        windup_speed_mps, windup_heading_rad: how far the integrated commands may run ahead of the
            measured speed / heading before they are pulled back (anti-windup when the vehicle
            cannot follow, e.g. while the autopilot holds).
        steer_fusion_gain: Ackermann steering estimate: weight of the yaw-rate measurement against
            the integrated u2 per tick, in [0, 1] (0 = trust the command only).
        steer_fusion_min_speed_mps: below this speed the yaw rate says nothing about the steering.
    """

    limits: VehicleLimits = field(default_factory=VehicleLimits)
    altitude_m: float = 1.5
    alt_kp_per_s2: float = 4.0
    alt_kd_per_s: float = 3.0
    alt_accel_max_mps2: float = 3.0
    speed_lead_s: float = 0.25
    heading_lead_s: float = 0.5
    steer_lead_s: float = 0.05
    windup_speed_mps: float = 0.5
    windup_heading_rad: float = 0.6
    steer_fusion_gain: float = 0.1
    steer_fusion_min_speed_mps: float = 0.2


class VehicleAdapter(Protocol):
    """The contract of ``mission.vehicles.<kind>``.

    ``state`` is called once per control tick with the newest telemetry, then ``command`` once with
    the filtered input for that same tick; ``dt_s`` is the control period. ``brake`` and ``hold``
    need no state (they are used when telemetry is stale) and make the autopilot stop by itself.
    """

    kind: ClassVar[str]
    flavour: Flavour
    model: PlanarModel
    params: AdapterParams

    def reset(self, tel: Telemetry) -> None: ...
    def state(self, tel: Telemetry, dt_s: float) -> Array: ...
    def command(self, u: Array, x: Array, tel: Telemetry, dt_s: float) -> Setpoint: ...
    def brake(self, tel: Telemetry | None) -> Setpoint: ...
    def accepts(self, sp: Setpoint) -> bool: ...


def check_flavour(flavour: str) -> Flavour:
    if flavour not in ("px4", "ardupilot"):
        raise ValueError(f"autopilot flavour {flavour!r} is invalid; allowed: 'px4', 'ardupilot'")
    return flavour  # type: ignore[return-value]


def check_dt(dt_s: float) -> float:
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be a positive finite period, got {dt_s!r}")
    return dt_s


def clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x
