"""One description per autopilot firmware: PX4 (multicopter, rover), ArduCopter and ArduRover.

Everything that differs between the firmwares, as data, in one place, read by both sides of the
wire: the app's MAVLink link (:mod:`links.mavlink.vehicle`) asks it how to encode a mode, which
mode is "offboard" and which is "hold", which type_mask and frame to send for a setpoint kind and
what to put in unused command parameters; the emulator (:mod:`sitl.flavours`,
:mod:`sitl.mavlink_vehicle`) asks it the same things plus its failsafe timers, auto-disarm rules,
parameter encoding and RC mapping, so that neither side branches on a firmware's name.

    ap = autopilot_for("px4", "copter")        # or autopilot_of_heartbeat(hb.autopilot, hb.type)
    ap.offboard_mode.name                      # "OFFBOARD"   (ArduPilot: "GUIDED")
    ap.encode_mode(ap.hold_mode.name)          # ModeCommand(param2=4, param3=3, custom_mode=50593792)
    ap.setpoint("accel_xy_alt")                # SetpointEncoding(frame=1, type_mask=0xD3B)
    ap.offboard_loss                           # OffboardLoss("COM_OF_LOSS_T", "COM_OBL_RC_ACT", ...)

Sources of every rule are named where it is defined; ``docs``-level detail is in the docstrings.
Mode tables: PX4 ``px4_custom_mode.h`` (``custom_mode = main << 16 | sub << 24``), ArduPilot
``ArduCopter/mode.h`` and ``Rover/mode.h`` (``custom_mode`` = mode number).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Literal, Mapping

from links.errors import LinkConfigError
from links.mavlink import masks


class AutopilotFamily(str, Enum):
    """Autopilot firmware family, from HEARTBEAT.autopilot. A ``str`` enum: ``AutopilotFamily.PX4 == "px4"``."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"
    OTHER = "other"


MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2
MAV_TYPE_GROUND_ROVER = 10
COPTER_TYPES = frozenset({2, 3, 4, 13, 14, 15, 29, 35})
ROVER_TYPES = frozenset({10, 11})
MAV_RESULT_DENIED = 2
MAV_RESULT_FAILED = 4
MAV_CMD_DO_SET_MODE = 176
MAVLINK_MSG_ID_SET_MODE = 11

VehicleClass = Literal["copter", "rover"]
#: What a mode does (the emulator implements each role once).
ModeRole = Literal["offboard", "hold", "takeoff", "land", "rtl", "manual", "mission", "unavailable"]
#: The setpoint kinds the app sends (links.mavlink.vehicle), each with one encoding per firmware.
SetpointKind = Literal["accel", "accel_xy_alt", "velocity", "velocity_yaw", "body_velocity_yaw_rate", "position"]


def family_of(mav_autopilot: int) -> AutopilotFamily:
    """HEARTBEAT.autopilot -> family (OTHER for anything but PX4 and ArduPilot)."""
    if mav_autopilot == MAV_AUTOPILOT_PX4:
        return AutopilotFamily.PX4
    if mav_autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return AutopilotFamily.ARDUPILOT
    return AutopilotFamily.OTHER


def vehicle_class_of(mav_type: int) -> VehicleClass | None:
    if mav_type in ROVER_TYPES:
        return "rover"
    if mav_type in COPTER_TYPES:
        return "copter"
    return None


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode: main mode in byte 2, sub mode in byte 3 (px4_custom_mode.h)."""
    return (main << 16) | (sub << 24)


def px4_main_sub(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


@dataclass(frozen=True)
class Mode:
    """One flight mode.

    ``name`` is what the app and MAVSDK call it; ``gcs_name`` what mavutil/MAVProxy print (PX4's
    AUTO.LOITER is "HOLD" in MAVSDK and "LOITER" in mavutil); ``aliases`` are other accepted names.
    """

    name: str
    custom_mode: int
    role: ModeRole
    allows_arming: bool = True
    gcs_name: str = ""
    aliases: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.gcs_name:
            object.__setattr__(self, "gcs_name", self.name)


@dataclass(frozen=True, slots=True)
class ModeCommand:
    """Parameters of MAV_CMD_DO_SET_MODE (param1 flags are added by the caller: 1 | 128 if armed)."""

    name: str
    param2: float
    param3: float
    custom_mode: int


@dataclass(frozen=True)
class SetpointEncoding:
    """How one setpoint kind goes on the wire: SET_POSITION_TARGET_LOCAL_NED frame and type_mask."""

    frame: int
    type_mask: int


@dataclass(frozen=True)
class OffboardLoss:
    """PX4's offboard-loss failsafe (commander_params.c, docs "Offboard Mode"): no setpoint for
    ``timeout_param`` seconds in OFFBOARD -> the mode ``actions[int(action_param)]``; the same
    timeout gates entering OFFBOARD (a setpoint stream must already be running)."""

    timeout_param: str
    action_param: str
    actions: Mapping[int, str]
    statustext: str


@dataclass(frozen=True)
class GuidedTimeout:
    """ArduPilot's guided-target timeout: velocity/acceleration/attitude targets older than the
    timeout are dropped and the vehicle stops (Copter ``GUID_TIMEOUT``, ``mode_guided.cpp``;
    Rover: a fixed 3 s, ``Rover/mode_guided.cpp``). Position targets persist."""

    timeout_param: str | None
    fixed_timeout_s: float | None = None


@dataclass(frozen=True)
class AutoDisarm:
    """Multicopter auto-disarm on the ground.

    PX4 (``commander_params.c``): ``after_landing_param`` s after touchdown (COM_DISARM_LAND),
    ``preflight_param`` s after arming without a takeoff (COM_DISARM_PRFLT). ArduCopter
    (``motors.cpp`` auto_disarm_check): ``delay_param`` s on the ground (DISARM_DELAY, counted
    from arming or touchdown), and at once on touchdown in LAND (``land_mode_disarms``).
    """

    after_landing_param: str | None = None
    preflight_param: str | None = None
    delay_param: str | None = None
    land_mode_disarms: bool = False
    statustext: str = ""


@dataclass(frozen=True)
class RcMapping:
    """How the pilot's transmitter reaches the autopilot's mode and kill switches.

    ``mode_channel_param``: the channel number of the 6-position mode switch (PX4 RC_MAP_FLTMODE,
    ArduCopter FLTMODE_CH, ArduRover MODE_CH); ``slot_params``: the mode of each slot;
    ``slot_value_modes``: PX4's COM_FLTMODEx enum -> mode name (ArduPilot: the value *is* the mode
    number, None here). ``kill_channel_param``: PX4 RC_MAP_KILL_SW; ArduPilot has none, a channel
    gets ``RCn_OPTION`` = ``estop_option`` (31, motor emergency stop) or ``arm_disarm_option`` (153).
    Both firmwares act on a *change* of the mode switch position only (PX4 ``ManualControl.cpp``:
    ``mode_slot != _previous_switches.mode_slot``; ArduPilot ``RC_Channel::read_mode_switch`` with
    its debounce), so a GCS mode request while the switch is held is obeyed.
    """

    mode_channel_param: str
    slot_params: tuple[str, ...]
    slot_value_modes: Mapping[int, str] | None
    kill_channel_param: str | None
    estop_option: int | None = None
    arm_disarm_option: int | None = None
    kill_disarm_param: str | None = None  # PX4 COM_KILL_DISARM: disarm this long after the kill
    kill_texts: tuple[str, str] = ("", "")  # STATUSTEXT on engage / release
    #: upper PWM edges of slots 1..5 (slot 6 above the last). ArduPilot RC_Channel::read_6pos_switch;
    #: PX4 cuts the normalised channel into six equal slots (rc_update.cpp)
    slot_edges_pwm: tuple[int, int, int, int, int] = (1167, 1333, 1500, 1667, 1833)
    #: a two-position switch is on above this PWM (PX4 RC_KILLSWITCH_TH 0.75 of [0, 1]; ArduPilot aux HIGH > 1800)
    switch_on_pwm: int = 1750
    switch_off_pwm: int = 1200  # ArduPilot aux LOW < 1200
    #: a switch position must hold this long before it acts (ArduPilot SWITCH_DEBOUNCE_TIME_MS 200)
    debounce_s: float = 0.0
    #: ArduPilot applies the mode switch position when RC first appears (reset_mode_switch); PX4 only on a change
    applies_first_position: bool = False
    #: RC_CHANNELS_OVERRIDE values expire after this (ArduPilot RC_OVERRIDE_TIME 3 s; PX4 COM_RC_LOSS_T 0.5 s)
    override_timeout_s: float = 0.5

    def slot_of(self, pwm: int) -> int | None:
        """The 1-based slot of a mode-switch PWM; None outside 900..2100 (an invalid channel)."""
        if not 900 < pwm < 2100:
            return None
        for i, edge in enumerate(self.slot_edges_pwm):
            if pwm < edge:
                return i + 1
        return 6

    def slot_pwm(self, slot: int) -> int:
        """A PWM in the middle of a 1-based slot (what a pilot's switch position sends)."""
        edges = (1000, *self.slot_edges_pwm, 2000)
        return (edges[slot - 1] + edges[slot]) // 2


@dataclass(frozen=True)
class Geofence:
    """The autopilot's own fence: a cylinder around home (PX4 GF_MAX_HOR_DIST / GF_MAX_VER_DIST,
    action GF_ACTION; ArduPilot FENCE_ENABLE, FENCE_RADIUS / FENCE_ALT_MAX, FENCE_ACTION)."""

    enable_param: str | None
    radius_param: str
    alt_param: str
    action_param: str
    actions: Mapping[int, str | None]  # action value -> mode name ("" = disarm, None = report only)
    statustext: str


class Autopilot:
    """One firmware for one vehicle class. Subclasses set the class attributes (see the module doc)."""

    family: AutopilotFamily
    mav_autopilot: int
    vehicle_class: VehicleClass
    mav_type: int
    modes: tuple[Mode, ...]
    initial_mode: str
    offboard_mode_name: str
    hold_mode_name: str
    land_mode_name: str | None = None
    takeoff_mode_name: str | None = None  # None: takes off inside the offboard mode (ArduCopter)
    rtl_mode_name: str = "RTL"
    #: unused COMMAND_LONG params: PX4 NaN, ArduPilot 0 (MAVSDK does the same, docs/mavlink.md, "Commands")
    unused_param: float = 0.0
    #: COMMAND_ACK result of a refused command (arming, mode change)
    refused_result: int = MAV_RESULT_DENIED
    #: COMMAND_ACK.command for a SET_MODE *message*: PX4 converts it to DO_SET_MODE and acks that;
    #: ArduPilot acks the message id 11 (GCS_Common.cpp handle_set_mode)
    set_mode_ack_command: int = MAV_CMD_DO_SET_MODE
    #: integer parameters in PARAM_VALUE's float: PX4 copies the bytes, ArduPilot casts (docs/mavlink.md, "Parameters")
    param_encoding: Literal["bytewise", "c_cast"] = "c_cast"
    #: PX4 stores setpoints in any mode (and needs a stream before OFFBOARD); ArduPilot ignores them outside GUIDED
    setpoints_outside_offboard: Literal["kept", "ignored"] = "ignored"
    #: NAV_TAKEOFF p7: PX4 AMSL (NaN = ``takeoff_alt_param``), ArduPilot height above home
    takeoff_altitude: Literal["amsl", "relative"] = "relative"
    takeoff_alt_param: str | None = None
    #: RTL climb: (parameter, metres per unit)
    rtl_alt: tuple[str, float] | None = None
    #: rovers: the setpoint kind this firmware's ground controller follows best (the app's rover command).
    #: PX4 rovers steer to the direction of a velocity vector; ArduRover's velocity+yaw steers to the yaw
    #: field, so it gets forward speed + turn rate (Rover/GCS_MAVLink_Rover.cpp).
    rover_command: str | None = None
    offboard_loss: OffboardLoss | None = None
    guided_timeout: GuidedTimeout | None = None
    auto_disarm: AutoDisarm | None = None
    rc: RcMapping | None = None
    geofence: Geofence | None = None
    #: how each setpoint kind is encoded for this firmware (the app's side); a missing kind is not accepted
    setpoints: Mapping[str, SetpointEncoding] = {}
    disarm_statustext: str = ""

    def __init__(self) -> None:
        self._by_custom = {m.custom_mode: m for m in self.modes}
        self._by_name: dict[str, Mode] = {}
        for m in self.modes:
            for n in (m.name, m.gcs_name, *m.aliases):
                self._by_name.setdefault(n, m)

    # -- modes ------------------------------------------------------------------------------------
    @property
    def offboard_mode(self) -> Mode:
        return self.mode(self.offboard_mode_name)

    @property
    def hold_mode(self) -> Mode:
        return self.mode(self.hold_mode_name)

    def mode(self, name: str) -> Mode:
        """A mode by name, gcs name or alias (upper case); LinkConfigError naming the allowed ones."""
        m = self._by_name.get(name.strip().upper())
        if m is None:
            raise LinkConfigError(f"unknown {self} mode {name!r}; allowed: {sorted(x.name for x in self.modes)}")
        return m

    def mode_from_custom(self, custom_mode: int) -> Mode | None:
        return self._by_custom.get(int(custom_mode))

    def encode_mode(self, name: str) -> ModeCommand:
        """Mode name -> DO_SET_MODE parameters."""
        m = self.mode(name)
        p2, p3 = self._command_params(m.custom_mode)
        return ModeCommand(m.name, p2, p3, m.custom_mode)

    def decode_mode(self, custom_mode: int, base_mode: int = 1) -> str:
        """HEARTBEAT custom_mode -> mode name ("UNKNOWN" without the CUSTOM_MODE_ENABLED bit)."""
        if not base_mode & 1:
            return "UNKNOWN"
        m = self._lookup_custom(custom_mode)
        return m.name if m is not None else f"UNKNOWN({custom_mode})"

    def mode_from_command(self, p1: float, p2: float, p3: float) -> Mode | None:
        """The mode a DO_SET_MODE(p1 base_mode, p2, p3) asks for; None if it names no mode."""
        raise NotImplementedError

    def is_offboard(self, mode_name: str) -> bool:
        return mode_name == self.offboard_mode_name

    def _command_params(self, custom_mode: int) -> tuple[float, float]:
        raise NotImplementedError

    def _lookup_custom(self, custom_mode: int) -> Mode | None:
        return self._by_custom.get(int(custom_mode))

    # -- setpoints --------------------------------------------------------------------------------
    def setpoint(self, kind: str) -> SetpointEncoding:
        """The SET_POSITION_TARGET_LOCAL_NED frame and type_mask of a setpoint kind; LinkConfigError
        if this firmware does not accept that kind."""
        enc = self.setpoints.get(kind)
        if enc is None:
            raise LinkConfigError(f"{self} accepts no {kind!r} setpoint; it accepts {sorted(self.setpoints)}")
        return enc

    def accepts(self, kind: str) -> bool:
        return kind in self.setpoints

    def __str__(self) -> str:
        return f"{self.family.value} {self.vehicle_class}"


# The encodings of the setpoint kinds (MAVSDK's masks, docs/mavlink.md, "Offboard / guided setpoints"); each firmware takes a subset.
_VELOCITY_POSITION_SETPOINTS = {
    "velocity": SetpointEncoding(masks.MAV_FRAME_LOCAL_NED, masks.MASK_VEL_ONLY),
    "velocity_yaw": SetpointEncoding(masks.MAV_FRAME_LOCAL_NED, masks.MASK_VEL_YAW),
    "body_velocity_yaw_rate": SetpointEncoding(masks.MAV_FRAME_BODY_NED, masks.MASK_BODY_VEL_YAWRATE),
    "position": SetpointEncoding(masks.MAV_FRAME_LOCAL_NED, masks.MASK_POS_YAW),
}
_ACCEL_SETPOINTS = {"accel": SetpointEncoding(masks.MAV_FRAME_LOCAL_NED, masks.MASK_ACCEL_ONLY)}
#: acceleration x, y with the altitude held by position z: per-axis masks (PX4 only)
_ACCEL_XY_ALT = SetpointEncoding(masks.MAV_FRAME_LOCAL_NED, masks.MASK_ACCEL_XY_POS_Z)
#: the generic MAVLink encodings (a firmware without a description, or before its HEARTBEAT): PX4's set
GENERIC_SETPOINTS: dict[str, SetpointEncoding] = {**_VELOCITY_POSITION_SETPOINTS, **_ACCEL_SETPOINTS,
                                                  "accel_xy_alt": _ACCEL_XY_ALT}

# =================================================================================================
# PX4
# =================================================================================================
_PX4_MODES = (
    Mode("MANUAL", px4_custom_mode(1), "manual"),
    Mode("ALTCTL", px4_custom_mode(2), "manual"),
    Mode("POSCTL", px4_custom_mode(3), "manual", aliases=("POSITION",)),
    Mode("READY", px4_custom_mode(4, 1), "hold", aliases=("AUTO.READY",)),
    Mode("TAKEOFF", px4_custom_mode(4, 2), "takeoff", aliases=("AUTO.TAKEOFF",)),
    Mode("HOLD", px4_custom_mode(4, 3), "hold", gcs_name="LOITER", aliases=("AUTO.LOITER",)),
    Mode("MISSION", px4_custom_mode(4, 4), "mission", allows_arming=False, aliases=("AUTO.MISSION",)),
    Mode("RTL", px4_custom_mode(4, 5), "rtl", allows_arming=False, aliases=("AUTO.RTL",)),
    Mode("LAND", px4_custom_mode(4, 6), "land", allows_arming=False, aliases=("AUTO.LAND",)),
    Mode("FOLLOW_TARGET", px4_custom_mode(4, 8), "unavailable", allows_arming=False, gcs_name="FOLLOWME"),
    Mode("ACRO", px4_custom_mode(5), "manual"),
    Mode("OFFBOARD", px4_custom_mode(6), "offboard"),
    Mode("STABILIZED", px4_custom_mode(7), "manual"),
)

# COM_FLTMODE1..6 values (commander_params.c): the PX4 mode of each RC switch slot.
_PX4_FLTMODE_VALUES = {0: "MANUAL", 1: "ALTCTL", 2: "POSCTL", 3: "MISSION", 4: "HOLD", 5: "RTL", 6: "ACRO",
                       7: "OFFBOARD", 8: "STABILIZED", 10: "TAKEOFF", 11: "LAND", 12: "FOLLOW_TARGET"}
# COM_OBL_RC_ACT (PX4 v1.14+; the meaning changed across versions, docs/mavlink.md, "Entry rules and failsafes")
_PX4_OBL_ACTIONS = {0: "POSCTL", 1: "ALTCTL", 2: "STABILIZED", 3: "RTL", 4: "LAND", 5: "HOLD"}
# GF_ACTION (geofence_params.c): 0 none, 1 warning, 2 hold, 3 return, 4 terminate, 5 land
_PX4_GF_ACTIONS: dict[int, str | None] = {0: None, 1: None, 2: "HOLD", 3: "RTL", 4: "", 5: "LAND"}


class PX4(Autopilot):
    family = AutopilotFamily.PX4
    mav_autopilot = MAV_AUTOPILOT_PX4
    modes = _PX4_MODES
    initial_mode = "HOLD"
    offboard_mode_name = "OFFBOARD"
    hold_mode_name = "HOLD"
    unused_param = math.nan
    refused_result = MAV_RESULT_DENIED
    param_encoding = "bytewise"
    setpoints_outside_offboard = "kept"
    takeoff_altitude = "amsl"
    takeoff_alt_param = "MIS_TAKEOFF_ALT"
    offboard_loss = OffboardLoss("COM_OF_LOSS_T", "COM_OBL_RC_ACT", _PX4_OBL_ACTIONS,
                                 "Failsafe activated: no offboard signal")
    rc = RcMapping("RC_MAP_FLTMODE", tuple(f"COM_FLTMODE{i}" for i in range(1, 7)), _PX4_FLTMODE_VALUES,
                   "RC_MAP_KILL_SW", kill_disarm_param="COM_KILL_DISARM",
                   kill_texts=("Kill-switch engaged", "Kill-switch disengaged"))
    geofence = Geofence(None, "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST", "GF_ACTION", _PX4_GF_ACTIONS,
                        "Geofence violated")
    disarm_statustext = "Disarmed by {reason}"

    def mode_from_command(self, p1: float, p2: float, p3: float) -> Mode | None:
        if not (math.isfinite(p1) and math.isfinite(p2)) or not int(p1) & 1:
            return None
        sub = int(p3) if math.isfinite(p3) else 0  # MAVSDK sends NaN for an unused sub mode
        main = int(p2)
        if not (0 <= main <= 255 and 0 <= sub <= 255):
            return None
        return self.mode_from_custom(px4_custom_mode(main, sub))

    def _command_params(self, custom_mode: int) -> tuple[float, float]:
        main, sub = px4_main_sub(custom_mode)
        return float(main), float(sub)

    def _lookup_custom(self, custom_mode: int) -> Mode | None:
        m = self._by_custom.get(int(custom_mode))
        if m is None:  # manual modes may carry a sub mode PX4 does not name here
            main, _sub = px4_main_sub(custom_mode)
            if main != 4:
                m = self._by_custom.get(px4_custom_mode(main))
        return m


class PX4Multicopter(PX4):
    """PX4 multicopter: per-axis setpoints (PositionControl::_inputValid), TAKEOFF mode, auto-disarm."""

    vehicle_class = "copter"
    mav_type = MAV_TYPE_QUADROTOR
    land_mode_name = "LAND"
    takeoff_mode_name = "TAKEOFF"
    rtl_alt = ("RTL_RETURN_ALT", 1.0)
    auto_disarm = AutoDisarm(after_landing_param="COM_DISARM_LAND", preflight_param="COM_DISARM_PRFLT")
    setpoints = GENERIC_SETPOINTS


class PX4Rover(PX4):
    """PX4 rover: position or velocity setpoints (no acceleration), no takeoff/land, no auto-disarm."""

    vehicle_class = "rover"
    mav_type = MAV_TYPE_GROUND_ROVER
    setpoints = _VELOCITY_POSITION_SETPOINTS  # no acceleration targets
    rover_command = "velocity"


# =================================================================================================
# ArduPilot
# =================================================================================================
# FENCE_ACTION (AC_Fence.cpp): 0 report only, 1 RTL or land, 2 always land, 3 SmartRTL or RTL or land,
# 4 brake or land, 5 SmartRTL or land; Rover: 1 RTL, 2 hold
_COPTER_FENCE_ACTIONS: dict[int, str | None] = {0: None, 1: "RTL", 2: "LAND", 3: "SMART_RTL", 4: "BRAKE", 5: "SMART_RTL"}
_ROVER_FENCE_ACTIONS: dict[int, str | None] = {0: None, 1: "RTL", 2: "HOLD", 3: "SMART_RTL", 4: "HOLD", 5: "SMART_RTL"}


class ArduPilot(Autopilot):
    family = AutopilotFamily.ARDUPILOT
    mav_autopilot = MAV_AUTOPILOT_ARDUPILOTMEGA
    unused_param = 0.0
    refused_result = MAV_RESULT_FAILED
    set_mode_ack_command = MAVLINK_MSG_ID_SET_MODE
    param_encoding = "c_cast"
    setpoints_outside_offboard = "ignored"
    disarm_statustext = "Throttle disarmed"  # AP_Arming_*::disarm, send_arm_disarm_statustext

    def mode_from_command(self, p1: float, p2: float, p3: float) -> Mode | None:
        if not (math.isfinite(p1) and math.isfinite(p2)) or not int(p1) & 1 or p2 < 0 or p2 != int(p2):
            return None
        return self.mode_from_custom(int(p2))

    def _command_params(self, custom_mode: int) -> tuple[float, float]:
        return float(custom_mode), 0.0


class ArduCopter(ArduPilot):
    """ArduCopter: GUIDED takes whole pos/vel/acc groups only (GCS_MAVLink_Copter.cpp), GUID_TIMEOUT."""

    vehicle_class = "copter"
    mav_type = MAV_TYPE_QUADROTOR
    modes = (
        Mode("STABILIZE", 0, "manual"),
        Mode("ACRO", 1, "manual"),
        Mode("ALT_HOLD", 2, "manual"),
        Mode("AUTO", 3, "mission", allows_arming=False),
        Mode("GUIDED", 4, "offboard"),
        Mode("LOITER", 5, "hold"),
        Mode("RTL", 6, "rtl", allows_arming=False),
        Mode("CIRCLE", 7, "unavailable", allows_arming=False),
        Mode("LAND", 9, "land", allows_arming=False),
        Mode("POSHOLD", 16, "hold"),
        Mode("BRAKE", 17, "hold", allows_arming=False),  # what MAVSDK 4.1.0 sends for Hold (docs/mavlink.md, "Mode encodings")
        Mode("GUIDED_NOGPS", 20, "unavailable"),
        Mode("SMART_RTL", 21, "rtl", allows_arming=False),
        Mode("FOLLOW", 23, "unavailable", allows_arming=False),
        Mode("AUTO_RTL", 27, "unavailable", allows_arming=False),
    )
    initial_mode = "STABILIZE"
    offboard_mode_name = "GUIDED"
    hold_mode_name = "BRAKE"
    land_mode_name = "LAND"
    takeoff_mode_name = None
    takeoff_altitude = "relative"
    rtl_alt = ("RTL_ALT", 0.01)
    guided_timeout = GuidedTimeout("GUID_TIMEOUT")
    auto_disarm = AutoDisarm(delay_param="DISARM_DELAY", land_mode_disarms=True)
    rc = RcMapping("FLTMODE_CH", tuple(f"FLTMODE{i}" for i in range(1, 7)), None, None,
                   estop_option=31, arm_disarm_option=153, slot_edges_pwm=(1231, 1361, 1491, 1621, 1750),
                   switch_on_pwm=1800, debounce_s=0.2, applies_first_position=True, override_timeout_s=3.0)
    geofence = Geofence("FENCE_ENABLE", "FENCE_RADIUS", "FENCE_ALT_MAX", "FENCE_ACTION", _COPTER_FENCE_ACTIONS,
                        "Fence Breached")
    setpoints = {**_VELOCITY_POSITION_SETPOINTS, **_ACCEL_SETPOINTS}  # GUIDED takes whole groups only


class ArduRover(ArduPilot):
    """ArduRover: no acceleration targets (GCS_MAVLink_Rover.cpp), a fixed 3 s guided timeout."""

    vehicle_class = "rover"
    mav_type = MAV_TYPE_GROUND_ROVER
    modes = (
        Mode("MANUAL", 0, "manual"),
        Mode("ACRO", 1, "manual"),
        Mode("STEERING", 3, "manual"),
        Mode("HOLD", 4, "hold"),
        Mode("LOITER", 5, "hold"),
        Mode("FOLLOW", 6, "unavailable"),
        Mode("SIMPLE", 7, "manual"),
        Mode("AUTO", 10, "mission"),
        Mode("RTL", 11, "rtl"),
        Mode("SMART_RTL", 12, "rtl"),
        Mode("GUIDED", 15, "offboard"),
        Mode("INITIALISING", 16, "unavailable", allows_arming=False),
    )
    initial_mode = "MANUAL"
    offboard_mode_name = "GUIDED"
    hold_mode_name = "HOLD"
    guided_timeout = GuidedTimeout(None, fixed_timeout_s=3.0)
    rc = RcMapping("MODE_CH", tuple(f"MODE{i}" for i in range(1, 7)), None, None,
                   estop_option=31, arm_disarm_option=153, slot_edges_pwm=(1231, 1361, 1491, 1621, 1750),
                   switch_on_pwm=1800, debounce_s=0.2, applies_first_position=True, override_timeout_s=3.0)
    geofence = Geofence("FENCE_ENABLE", "FENCE_RADIUS", "FENCE_ALT_MAX", "FENCE_ACTION", _ROVER_FENCE_ACTIONS,
                        "Fence Breached")
    setpoints = _VELOCITY_POSITION_SETPOINTS  # no acceleration targets
    rover_command = "body_velocity_yaw_rate"


_BY_KEY: dict[tuple[AutopilotFamily, VehicleClass], type[Autopilot]] = {
    (AutopilotFamily.PX4, "copter"): PX4Multicopter,
    (AutopilotFamily.PX4, "rover"): PX4Rover,
    (AutopilotFamily.ARDUPILOT, "copter"): ArduCopter,
    (AutopilotFamily.ARDUPILOT, "rover"): ArduRover,
}
_INSTANCES: dict[type[Autopilot], Autopilot] = {}


def autopilot_for(family: str | AutopilotFamily, vehicle_class: str) -> Autopilot:
    """The description of a family ('px4' / 'ardupilot') for a vehicle class ('copter' / 'rover')."""
    try:
        fam = AutopilotFamily(family)
    except ValueError:
        raise LinkConfigError(f"autopilot must be 'px4' or 'ardupilot', got {family!r}") from None
    cls = _BY_KEY.get((fam, vehicle_class))  # type: ignore[arg-type]
    if cls is None:
        raise LinkConfigError(f"no autopilot description for {family!r} / {vehicle_class!r}; "
                              "families px4, ardupilot; classes copter, rover")
    inst = _INSTANCES.get(cls)
    if inst is None:
        inst = _INSTANCES[cls] = cls()
    return inst


def autopilot_of_heartbeat(mav_autopilot: int, mav_type: int) -> Autopilot | None:
    """The description for a HEARTBEAT's (autopilot, type); None for other autopilots or vehicle types."""
    fam = family_of(mav_autopilot)
    cls = vehicle_class_of(mav_type)
    if fam is AutopilotFamily.OTHER or cls is None:
        return None
    return autopilot_for(fam, cls)


def vehicle_class_of_kind(kind: str) -> VehicleClass:
    """The app's vehicle kinds: quadrotor -> copter, ackermann / diffdrive -> rover."""
    if kind == "quadrotor":
        return "copter"
    if kind in ("ackermann", "diffdrive"):
        return "rover"
    raise LinkConfigError(f"vehicle kind must be quadrotor, ackermann or diffdrive, got {kind!r}")


__all__ = [
    "ArduCopter", "ArduPilot", "ArduRover", "AutoDisarm", "Autopilot", "AutopilotFamily", "Geofence",
    "GuidedTimeout", "Mode", "ModeCommand", "OffboardLoss", "PX4", "PX4Multicopter", "PX4Rover", "RcMapping",
    "SetpointEncoding", "autopilot_for", "autopilot_of_heartbeat", "family_of", "px4_custom_mode", "px4_main_sub",
    "vehicle_class_of", "vehicle_class_of_kind",
]
