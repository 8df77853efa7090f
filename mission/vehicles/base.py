"""What every vehicle adapter shares: the telemetry it reads, the typed setpoint it writes, the contract.

A vehicle adapter sits between the vehicle link and the control step (data flow: telemetry -> adapter
-> control.step -> adapter -> link):

* telemetry (:class:`links.vehicle_link.Telemetry`, ENU, converted by the link with :mod:`links.frames`)
  -> the model's native state x in ENU (``control.models``: quadrotor [px, py, vx, vy], diff drive
  [px, py, theta, v], Ackermann [px, py, delta1, v, delta3]);
* the filtered input u* of the C3BF-QP (Eq. ``eq:main_qp_tv``) -> the typed ENU setpoint the autopilot
  flavour executes (:data:`links.vehicle_link.Setpoint`). Adapters never build wire messages: each backend
  maps the typed setpoint to its wire format in one place (frames, masks and NED signs live there).

Flavours: the autopilot families of :mod:`links.mavlink.autopilots` ("px4", "ardupilot"), whose description
of each firmware says which setpoint kinds it executes (the adapters ask it, they keep no firmware rules of
their own), and "model" (the perfect autopilot of ``sim.perfect_autopilot``: u* goes out as it is, a
:class:`~links.vehicle_link.ModelInputSetpoint`).

Adapters are plain synchronous objects: no clock, no I/O. ``command`` gets the measured time since the
previous setpoint (``elapsed_s``): the rovers integrate the previous input over the time it really
was held, and plan the new one over the nominal period ``params.period_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, Protocol

import numpy as np
from numpy.typing import NDArray

from control.limits import VehicleLimits
from control.models import PlanarModel
from links.mavlink.autopilots import Autopilot, AutopilotFamily, autopilot_for
from links.vehicle_link import Setpoint, Telemetry, encoding_kind

Array = NDArray[np.float64]
#: An autopilot family's value, or MODEL_INPUT for the perfect autopilot.
Flavour = str
MODEL_INPUT = "model"
FLAVOURS: tuple[str, ...] = (AutopilotFamily.PX4.value, AutopilotFamily.ARDUPILOT.value, MODEL_INPUT)


@dataclass(frozen=True)
class AdapterParams:
    """What an adapter needs beyond the model: limits, geometry, timing and inner-loop compensation.

    The defaults are the config's (mission.config.InnerLoopConfig reads them from here).

    Attributes:
        limits: the vehicle's limits (speed floor/ceiling, steering, accelerations).
        altitude_m: held altitude above the local origin (quadrotor, ENU up).
        period_s: the nominal control period (1 / run.control_rate_hz) a new command is planned over.
        per_axis_accel: the autopilot takes "acceleration x, y + position z" (PX4 over MAVLink); False:
            acceleration only, with the z acceleration from the altitude loop here (ArduCopter, MAVSDK);
            None: by flavour.
        alt_kp_per_s2, alt_kd_per_s, alt_accel_max_mps2: that altitude-hold PD loop.
        speed_lead_s: rovers: the speed setpoint leads the integrated speed by ``speed_lead_s * u1``,
            which cancels a first-order speed loop of that time constant in the autopilot.
        heading_lead_s: PX4 rovers: the heading setpoint leads the integrated heading by
            ``heading_lead_s * rate``, so a P heading loop of gain 1 / heading_lead_s turns at the rate.
        steer_lead_s: Ackermann: the steering command leads the integrated steering by
            ``steer_lead_s * u2`` (a first-order steering servo).
        windup_speed_mps, windup_heading_rad: how far the integrated commands may run ahead of the
            measured speed / heading before they are pulled back (anti-windup).
        steer_fusion_gain: Ackermann steering estimate: weight of the yaw-rate measurement per tick, in [0, 1].
        steer_fusion_min_speed_mps: below this speed the yaw rate says nothing about the steering.
    """

    limits: VehicleLimits = field(default_factory=VehicleLimits)
    altitude_m: float = 1.5
    period_s: float = 0.02
    per_axis_accel: bool | None = None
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

    def __post_init__(self) -> None:
        check_dt(self.period_s)


class VehicleAdapter(Protocol):
    """The contract of ``mission.vehicles.<kind>``.

    ``state`` is called once per control tick with the newest telemetry, then ``command`` once with the
    filtered input for that same tick and the measured time since the previous setpoint. ``brake``
    needs no state (it is used when telemetry is stale) and makes the autopilot stop by itself.
    ``keep_indices``: state components estimated up to now (not to be predicted over the telemetry age).
    """

    kind: ClassVar[str]
    flavour: Flavour
    model: PlanarModel
    params: AdapterParams
    keep_indices: tuple[int, ...]

    def reset(self, tel: Telemetry) -> None: ...
    def state(self, tel: Telemetry) -> Array: ...
    def command(self, u: Array, x: Array, tel: Telemetry, elapsed_s: float) -> Setpoint: ...
    def brake(self, tel: Telemetry | None) -> Setpoint: ...
    def accepts(self, sp: Setpoint) -> bool: ...


def check_flavour(flavour: str) -> Flavour:
    if flavour not in FLAVOURS:
        raise ValueError(f"autopilot flavour {flavour!r} is invalid; allowed: {', '.join(map(repr, FLAVOURS))}")
    return str(flavour)


def describe(flavour: Flavour, vehicle_class: str) -> Autopilot | None:
    """The firmware description of a flavour for 'copter' / 'rover' (None for the perfect autopilot)."""
    return None if flavour == MODEL_INPUT else autopilot_for(flavour, vehicle_class)


def executes(autopilot: Autopilot | None, sp: Setpoint) -> bool:
    """Whether that firmware executes ``sp``; the perfect autopilot executes every kind (model inputs exactly,
    the others through ideal loops: sim.perfect_autopilot)."""
    return autopilot is None or autopilot.accepts(encoding_kind(sp))


def check_dt(dt_s: float) -> float:
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        raise ValueError(f"dt_s must be a positive finite period, got {dt_s!r}")
    return dt_s


def clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


class HeldInput:
    """The previous command's input and the period it was planned over: the correction of a late or early
    tick is prev_rate * (elapsed - planned), the part of the previous period the plan got wrong."""

    def __init__(self) -> None:
        self.rate = 0.0
        self.planned_s = math.nan

    def reset(self) -> None:
        self.rate, self.planned_s = 0.0, math.nan

    def correction(self, elapsed_s: float) -> float:
        if not (math.isfinite(self.planned_s) and math.isfinite(elapsed_s)):
            return 0.0
        return self.rate * (elapsed_s - self.planned_s)

    def hold(self, rate: float, planned_s: float) -> None:
        self.rate, self.planned_s = rate, planned_s
