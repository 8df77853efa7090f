"""The emulator's side of each autopilot firmware: PX4 (multicopter, rover), ArduCopter and ArduRover.

The firmware's *description* (modes and their roles, offboard / hold modes, fill values, failsafe
timers and their parameters, auto-disarm, RC and fence parameters) is shared with the app's link:
:mod:`links.mavlink.autopilots`, ``Flavour.autopilot``. This module adds what only an emulator
needs: the parameter tables with their ranges and wire encoding, AUTOPILOT_VERSION, and which
SET_POSITION_TARGET_* type_masks and frames each firmware accepts and how it reads them
(docs/mavlink.md, "Offboard / guided setpoints"), as pure functions. The protocol state machine (`sitl.mavlink_vehicle`) asks a
`Flavour` and its description and never branches on firmware names itself.

All setpoint quantities here are MAVLink's: local NED (x north, y east, z down), yaw clockwise
from north, body FRD. The conversion to the physics' ENU happens in `sitl.mavlink_vehicle`
through `links.frames`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from links.mavlink.autopilots import Autopilot, Mode, autopilot_for, vehicle_class_of_kind
from sitl.params import INT32, REAL32, ParamDef

Kind = Literal["quadrotor", "ackermann", "diffdrive"]
AutopilotName = Literal["px4", "ardupilot"]

# type_mask bits (POSITION_TARGET_TYPEMASK)
POS_BITS = 0b000_000_111
VEL_BITS = 0b000_111_000
ACC_BITS = 0b111_000_000
FORCE_BIT = mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET
YAW_BIT = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
YAW_RATE_BIT = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

FRAME_LOCAL_NED = mavlink.MAV_FRAME_LOCAL_NED
FRAME_LOCAL_OFFSET_NED = mavlink.MAV_FRAME_LOCAL_OFFSET_NED
FRAME_BODY_NED = mavlink.MAV_FRAME_BODY_NED
FRAME_BODY_OFFSET_NED = mavlink.MAV_FRAME_BODY_OFFSET_NED

ROVER_ACCEL_TEXT = "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask"

BASE_CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
BASE_ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


@dataclass(frozen=True)
class Target:
    """A resolved setpoint in the vehicle's local NED frame, ready for conversion to the physics.

    kind:
      position        pos_ned_m (+ yaw_ned_rad)
      velocity        vel_ned_mps (+ yaw_ned_rad / yaw_rate_ned_radps)
      accel           acc_ned_mps2 (x, y used; z: z_ned_m position hold, or acc z, or neither)
      body_velocity   body_frd_mps (forward, right, down) + yaw_rate_ned_radps   (rovers)
      heading_speed   yaw_ned_rad + speed_mps (signed: negative drives backwards)   (ArduRover)
      turn_rate_speed yaw_rate_ned_radps + speed_mps                               (ArduRover)
    ``expires``: subject to ArduPilot's GUID_TIMEOUT (velocity/accel/attitude; not position).
    """

    kind: Literal["position", "velocity", "accel", "body_velocity", "heading_speed", "turn_rate_speed"]
    pos_ned_m: tuple[float, float, float] | None = None
    vel_ned_mps: tuple[float, float, float] | None = None
    acc_ned_mps2: tuple[float, float, float] | None = None
    z_ned_m: float | None = None
    body_frd_mps: tuple[float, float, float] | None = None
    yaw_ned_rad: float | None = None
    yaw_rate_ned_radps: float | None = None
    speed_mps: float | None = None
    expires: bool = True


@dataclass(frozen=True)
class Decision:
    """What a firmware does with one setpoint message.

    target set: accepted. Otherwise ``reason`` says why it was dropped; ``statustext`` is sent to
    the GCS (ArduRover's accel warning); ``stop`` means the firmware stops the vehicle (ArduCopter
    calls ``mode_guided.init(true)`` on an unsupported mask).
    """

    target: Target | None = None
    reason: str = ""
    statustext: str | None = None
    stop: bool = False

    @property
    def accepted(self) -> bool:
        return self.target is not None


@dataclass(frozen=True)
class SetpointInput:
    """The fields of SET_POSITION_TARGET_LOCAL_NED (or GLOBAL_INT already mapped to local NED)."""

    frame: int
    type_mask: int
    pos: tuple[float, float, float]
    vel: tuple[float, float, float]
    acc: tuple[float, float, float]
    yaw: float
    yaw_rate: float


@dataclass(frozen=True)
class LocalState:
    """What frame resolution needs to know about the vehicle: NED position and yaw (NED)."""

    pos_ned_m: tuple[float, float, float]
    yaw_ned_rad: float


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _rot_yaw(x: float, y: float, yaw_ned_rad: float) -> tuple[float, float]:
    """Body (forward, right) to NED (north, east) by the current heading."""
    c, s = math.cos(yaw_ned_rad), math.sin(yaw_ned_rad)
    return c * x - s * y, s * x + c * y


def without_ignored_fields(sp: SetpointInput) -> SetpointInput:
    """The message with every field its type_mask ignores set to 0.

    Neither firmware reads an ignored field: PX4's mavlink_receiver.cpp overwrites each ignored
    component with NaN from the mask before anything uses it, ArduPilot (GCS_MAVLink_Copter.cpp,
    GCS_MAVLink_Rover.cpp) reads a pos / vel / acc group only when its ignore bits are clear. So a
    NaN, inf or 1e38 in an ignored field is harmless on a real autopilot; zeroing it here keeps it
    out of every later computation (frame rotation, ENU conversion, the stored target).
    """
    m = sp.type_mask
    (px, py, pz), (vx, vy, vz), (ax, ay, az) = sp.pos, sp.vel, sp.acc
    # bit 3 g + i ignores component i of group g (pos, vel, acc); unrolled: this runs for every setpoint
    pos = (0.0 if m & 0x001 else float(px), 0.0 if m & 0x002 else float(py), 0.0 if m & 0x004 else float(pz))
    vel = (0.0 if m & 0x008 else float(vx), 0.0 if m & 0x010 else float(vy), 0.0 if m & 0x020 else float(vz))
    acc = (0.0 if m & 0x040 else float(ax), 0.0 if m & 0x080 else float(ay), 0.0 if m & 0x100 else float(az))
    yaw = 0.0 if m & YAW_BIT else float(sp.yaw)
    rate = 0.0 if m & YAW_RATE_BIT else float(sp.yaw_rate)
    return SetpointInput(sp.frame, m, pos, vel, acc, yaw, rate)


def resolve_frame(sp: SetpointInput, st: LocalState) -> tuple[tuple[float, float, float], tuple[float, float, float],
                                                            tuple[float, float, float], float]:
    """(pos, vel, acc, yaw) in local NED from a LOCAL_NED / LOCAL_OFFSET_NED / BODY_NED / BODY_OFFSET_NED message.

    As ArduCopter and PX4 do it: in the body frames vectors are rotated by the current heading
    once, at reception; positions in the offset and body frames are offsets from the current
    position; yaw in the body frames is relative to the current heading.
    """
    px, py, pz = sp.pos
    vx, vy, vz = sp.vel
    ax, ay, az = sp.acc
    yaw = sp.yaw
    if sp.frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
        px, py = _rot_yaw(px, py, st.yaw_ned_rad)
        vx, vy = _rot_yaw(vx, vy, st.yaw_ned_rad)
        ax, ay = _rot_yaw(ax, ay, st.yaw_ned_rad)
        yaw = yaw + st.yaw_ned_rad
    if sp.frame in (FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
        cx, cy, cz = st.pos_ned_m
        px, py, pz = px + cx, py + cy, pz + cz
    return (px, py, pz), (vx, vy, vz), (ax, ay, az), yaw


class Flavour:
    """One autopilot firmware for one vehicle kind, as the emulator runs it.

    The firmware's *description* (modes, mode roles, fill values, failsafe timers and their
    parameters, RC mapping, fence) is ``self.autopilot``, the same object the app's link reads
    (:mod:`links.mavlink.autopilots`); this class adds what only an emulator needs: the parameter
    table, the setpoint acceptance rules and the identity (AUTOPILOT_VERSION).
    """

    flight_sw_version: tuple[int, int, int]

    def __init__(self, kind: Kind) -> None:
        if kind not in ("quadrotor", "ackermann", "diffdrive"):
            raise ValueError(f"vehicle kind must be quadrotor, ackermann or diffdrive, got {kind!r}")
        self.kind: Kind = kind
        self.is_rover = kind != "quadrotor"
        self.autopilot: Autopilot = autopilot_for(self.autopilot_name, vehicle_class_of_kind(kind))
        ap = self.autopilot
        self.mav_autopilot = ap.mav_autopilot
        self.mav_type = ap.mav_type
        self.encoding = ap.param_encoding
        self.modes = ap.modes
        self.frames_local = self.FRAMES_LOCAL
        self.set_mode_ack_command = ap.set_mode_ack_command

    autopilot_name: AutopilotName
    FRAMES_LOCAL: frozenset[int]

    # -- modes ----------------------------------------------------------------------------------
    def mode(self, name: str) -> Mode:
        return self.autopilot.mode(name)

    def mode_from_custom(self, custom_mode: int) -> Mode | None:
        return self.autopilot.mode_from_custom(custom_mode)

    def mode_from_command(self, p1: float, p2: float, p3: float) -> Mode | None:
        """The mode a DO_SET_MODE(p1 base_mode, p2, p3) asks for; None if it names no mode."""
        return self.autopilot.mode_from_command(p1, p2, p3)

    def base_mode(self, mode: Mode, armed: bool) -> int:
        flags = BASE_CUSTOM | (BASE_ARMED if armed else 0)
        if mode.role != "manual":
            flags |= mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if mode.role in ("takeoff", "land", "rtl", "mission", "hold"):
            flags |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        return flags

    # -- identity ---------------------------------------------------------------------------------
    def capabilities(self) -> int:
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
        # No FTP bit: the emulator NAKs FTP (docs/mavlink.md, "Other clients").
        if self.encoding == "bytewise":
            return caps | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
        return caps | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST

    def sw_version_word(self) -> int:
        major, minor, patch = self.flight_sw_version
        return (major << 24) | (minor << 16) | (patch << 8) | 255  # 255 = FIRMWARE_VERSION_TYPE_OFFICIAL

    vendor_id: int = 0
    #: DO_SET_MODE without the CUSTOM_MODE flag: PX4 DENIED, ArduPilot UNSUPPORTED (GCS_Common.cpp)
    no_custom_mode_result: int = mavlink.MAV_RESULT_DENIED
    #: where DO_REPOSITION flies: PX4 in Hold (Commander), ArduPilot in GUIDED
    reposition_in: Literal["hold", "offboard"] = "hold"
    #: ArduCopter refuses a GUIDED destination outside an enabled fence (check_destination_within_fence)
    fence_checks_destination: bool = False
    arming_denied_kill_text = "Arming denied: kill switch engaged"

    def arming_denied_text(self, mode: Mode) -> str:
        return f"Arming denied: switch to a mode that allows arming (not {mode.gcs_name})"

    # -- parameters ---------------------------------------------------------------------------------
    def param_defs(self, system_id: int) -> list[ParamDef]:
        raise NotImplementedError

    # -- setpoints ------------------------------------------------------------------------------------
    def setpoint_local(self, sp: SetpointInput, st: LocalState, in_offboard: bool) -> Decision:
        raise NotImplementedError

    def attitude_target(self, type_mask: int, q: tuple[float, float, float, float], body_yaw_rate: float,
                        thrust: float, params: dict[str, float], in_offboard: bool) -> Decision:
        return Decision(reason="SET_ATTITUDE_TARGET is not modelled by the emulator for this vehicle")


def _rc_params(ap: Autopilot) -> list[ParamDef]:
    """The RC mode-switch and kill-switch parameters of a description, with the firmware defaults
    (PX4: channels unassigned, COM_FLTMODEx -1; ArduCopter FLTMODE_CH 5, ArduRover MODE_CH 8, modes as
    the firmware ships them; no RCn_OPTION set)."""
    rc = ap.rc
    if rc is None:
        return []
    out = []
    if ap.family == "px4":
        out.append(ParamDef(rc.mode_channel_param, 0, INT32, 0, 18))
        out += [ParamDef(n, -1, INT32, -1, 13) for n in rc.slot_params]
        if rc.kill_channel_param:
            out.append(ParamDef(rc.kill_channel_param, 0, INT32, 0, 18))
        if rc.kill_disarm_param:
            out.append(ParamDef(rc.kill_disarm_param, 5.0, REAL32, 0.0, 30.0))
        return out
    copter = ap.vehicle_class == "copter"
    out.append(ParamDef(rc.mode_channel_param, 5 if copter else 8, mavlink.MAV_PARAM_TYPE_INT8, 0, 16))
    defaults = (0, 2, 5, 6, 4, 9) if copter else (0, 0, 0, 0, 0, 0)
    for n, d in zip(rc.slot_params, defaults):
        out.append(ParamDef(n, d, mavlink.MAV_PARAM_TYPE_INT8, 0, 30))
    out += [ParamDef(f"RC{i}_OPTION", 0, mavlink.MAV_PARAM_TYPE_INT16, 0, 400) for i in range(5, 17)]
    return out


def _fence_params(ap: Autopilot) -> list[ParamDef]:
    """Fence parameters with the firmware defaults, the fence off (PX4 GF_ACTION 2 Hold with both
    distances 0 = disabled; ArduPilot FENCE_ENABLE 0, FENCE_ACTION 1 RTL, radius 300 m, alt 100 m)."""
    gf = ap.geofence
    if gf is None:
        return []
    if gf.enable_param is None:
        return [ParamDef(gf.action_param, 2, INT32, 0, 5), ParamDef(gf.radius_param, 0.0, REAL32, 0.0, 10000.0),
                ParamDef(gf.alt_param, 0.0, REAL32, 0.0, 10000.0)]
    return [ParamDef(gf.enable_param, 0, mavlink.MAV_PARAM_TYPE_INT8, 0, 1),
            ParamDef("FENCE_TYPE", 3, mavlink.MAV_PARAM_TYPE_INT8, 0, 15),  # bit 0 max altitude, bit 1 circle
            ParamDef(gf.action_param, 1, mavlink.MAV_PARAM_TYPE_INT8, 0, 5),
            ParamDef(gf.radius_param, 300.0, REAL32, 30.0, 10000.0),
            ParamDef(gf.alt_param, 100.0, REAL32, 10.0, 1000.0)]


# =================================================================================================
# PX4
# =================================================================================================
class PX4Flavour(Flavour):
    autopilot_name = "px4"
    flight_sw_version = (1, 15, 4)
    vendor_id = 0x26AC
    FRAMES_LOCAL = frozenset({FRAME_LOCAL_NED, FRAME_BODY_NED})

    def param_defs(self, system_id: int) -> list[ParamDef]:
        autostart = {"quadrotor": 4001, "ackermann": 51000, "diffdrive": 50000}[self.kind]
        defs = [
            ParamDef("MAV_SYS_ID", system_id, INT32, 1, 250, used=False),
            ParamDef("SYS_AUTOSTART", autostart, INT32, 0, 9999999, used=False),
            ParamDef("COM_OF_LOSS_T", 1.0, REAL32, 0.0, 60.0),
            # The firmware default is 0 (Position); the emulator has no RC, so Hold (5) is the default here.
            ParamDef("COM_OBL_RC_ACT", 5, INT32, 0, 5),
            ParamDef("COM_DISARM_LAND", 2.0, REAL32, -1.0, 20.0),
            ParamDef("COM_DISARM_PRFLT", 10.0, REAL32, -1.0, 30.0),
            ParamDef("MIS_TAKEOFF_ALT", 2.5, REAL32, 0.0, 80.0),
            ParamDef("MPC_XY_CRUISE", 5.0, REAL32, 3.0, 20.0, used=False),  # MAVSDK get/set_maximum_speed
            ParamDef("RTL_RETURN_ALT", 30.0, REAL32, 0.0, 150.0),
            ParamDef("NAV_DLL_ACT", 0, INT32, 0, 6, used=False),
            ParamDef("COM_RC_IN_MODE", 4, INT32, 0, 4, used=False),  # 4: no RC needed
            ParamDef("MAV_SIGN_CFG", 0, INT32, 0, 2, used=False),
        ] + _rc_params(self.autopilot) + _fence_params(self.autopilot)
        if self.is_rover:
            defs = [d for d in defs if d.name not in ("MIS_TAKEOFF_ALT", "MPC_XY_CRUISE", "COM_DISARM_LAND",
                                                      "RTL_RETURN_ALT")]
        return defs

    def setpoint_local(self, sp: SetpointInput, st: LocalState, in_offboard: bool) -> Decision:
        """PX4's rules (mavlink_receiver + PositionControl::_inputValid).

        Multicopter: each axis may take position, velocity or acceleration independently (NaN =
        ignored), every axis needs at least one, and x/y must be controlled the same way. So
        accel x,y + position z (the altitude-held quadrotor) is valid; FORCE is not supported.
        Rover: position or velocity (steer to the velocity direction); no acceleration.
        PX4 keeps valid setpoints in any mode (they feed the offboard-stream check) and applies
        them only in OFFBOARD, which is the caller's business.
        """
        if sp.frame not in self.frames_local:
            return Decision(reason=f"frame {sp.frame} not supported by PX4 (LOCAL_NED 1 or BODY_NED 8)")
        sp = without_ignored_fields(sp)
        m = sp.type_mask
        if m & FORCE_BIT and (m & ACC_BITS) != ACC_BITS:
            return Decision(reason="force setpoints (FORCE_SET bit) are not supported by PX4")
        pos, vel, acc, yaw = resolve_frame(sp, st)
        # per group (pos, vel, acc) and axis: set (its ignore bit clear) and finite (PX4 propagates NaN: a
        # non-finite value counts as "not set"); explicit, not a dict of lists: this runs for every setpoint
        isf = math.isfinite
        use = {"pos": [not m & 0x001 and isf(pos[0]), not m & 0x002 and isf(pos[1]), not m & 0x004 and isf(pos[2])],
               "vel": [not m & 0x008 and isf(vel[0]), not m & 0x010 and isf(vel[1]), not m & 0x020 and isf(vel[2])],
               "acc": [not m & 0x040 and isf(acc[0]), not m & 0x080 and isf(acc[1]), not m & 0x100 and isf(acc[2])]}
        yaw_v = None if (m & YAW_BIT or not isf(yaw)) else yaw
        rate_v = None if (m & YAW_RATE_BIT or not isf(sp.yaw_rate)) else sp.yaw_rate
        if self.is_rover:
            return self._rover(sp, use, pos, vel, yaw_v, rate_v)
        up, uv, ua = use["pos"], use["vel"], use["acc"]
        for i in range(3):
            if not (up[i] or uv[i] or ua[i]):
                return Decision(reason=f"axis {'xyz'[i]} has no position, velocity or acceleration setpoint")
        for k, u in use.items():
            if u[0] != u[1]:
                return Decision(reason=f"x and y {k} setpoints must come in pairs")
        xy = "pos" if up[0] else ("vel" if uv[0] else "acc")
        z = "pos" if up[2] else ("vel" if uv[2] else "acc")
        if xy == "pos" and z == "pos":  # velocity/acceleration are feed-forward here
            return Decision(Target("position", pos_ned_m=pos, yaw_ned_rad=yaw_v))
        if xy == "vel" and z == "vel":
            return Decision(Target("velocity", vel_ned_mps=vel, yaw_ned_rad=yaw_v, yaw_rate_ned_radps=rate_v))
        if xy == "acc" and z in ("pos", "acc"):
            return Decision(Target("accel", acc_ned_mps2=acc, z_ned_m=pos[2] if z == "pos" else None))
        # PX4 would fly these; the emulator's physics interface has no such target (say so loudly).
        return Decision(reason=f"emulator limitation: xy by {xy} with z by {z} is not modelled")

    def _rover(self, sp: SetpointInput, use: dict[str, list[bool]], pos: tuple[float, float, float],
               vel: tuple[float, float, float], yaw_v: float | None, rate_v: float | None) -> Decision:
        if use["pos"][0] and use["pos"][1]:
            return Decision(Target("position", pos_ned_m=pos, yaw_ned_rad=yaw_v))
        if use["vel"][0] and use["vel"][1]:
            if sp.frame == FRAME_BODY_NED:
                return Decision(Target("body_velocity", body_frd_mps=(sp.vel[0], sp.vel[1], 0.0),
                                       yaw_rate_ned_radps=rate_v))
            return Decision(Target("velocity", vel_ned_mps=(vel[0], vel[1], 0.0), yaw_ned_rad=yaw_v))
        if any(use["acc"]):
            return Decision(reason="PX4 rover does not support acceleration setpoints")
        return Decision(reason="rover setpoint needs a position or velocity in x and y")


# =================================================================================================
# ArduPilot
# =================================================================================================
class ArduPilotFlavour(Flavour):
    autopilot_name = "ardupilot"
    vendor_id = 0x1209
    no_custom_mode_result = mavlink.MAV_RESULT_UNSUPPORTED
    reposition_in = "offboard"
    arming_denied_kill_text = "Arm: Motor Emergency Stopped"

    def arming_denied_text(self, mode: Mode) -> str:
        return f"Arm: Mode not armable ({mode.gcs_name})"

    def _identity_params(self, system_id: int, format_version: int) -> list[ParamDef]:
        """What every ArduPilot vehicle reports first (SYSID_THISMAV, FORMAT_VERSION, FRAME_CLASS)."""
        return [
            ParamDef("SYSID_THISMAV", system_id, mavlink.MAV_PARAM_TYPE_INT16, 1, 255, used=False),
            ParamDef("FORMAT_VERSION", format_version, mavlink.MAV_PARAM_TYPE_INT16, used=False),
            ParamDef("FRAME_CLASS", 1, mavlink.MAV_PARAM_TYPE_INT8, used=False),
        ]

    def _safety_params(self) -> list[ParamDef]:
        return [ParamDef("ARMING_CHECK", 1, INT32, used=False),
                ParamDef("FS_GCS_ENABLE", 0, mavlink.MAV_PARAM_TYPE_INT8, used=False)]
    FRAMES_LOCAL = frozenset({FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED})


class ArduCopterFlavour(ArduPilotFlavour):
    flight_sw_version = (4, 5, 7)
    fence_checks_destination = True

    def __init__(self, kind: Kind) -> None:
        if kind != "quadrotor":
            raise ValueError("ArduCopter flies a quadrotor; use ArduRover for ackermann/diffdrive")
        super().__init__(kind)

    def param_defs(self, system_id: int) -> list[ParamDef]:
        return self._identity_params(system_id, 120) + [
            ParamDef("GUID_TIMEOUT", 3.0, REAL32, 0.1, 5.0),
            ParamDef("GUID_OPTIONS", 0, INT32, used=False),
            ParamDef("DISARM_DELAY", 10, mavlink.MAV_PARAM_TYPE_INT8, 0, 127),
            ParamDef("RTL_ALT", 1500, mavlink.MAV_PARAM_TYPE_INT32, 30, 300000),
            ParamDef("WPNAV_SPEED", 500.0, REAL32, 20.0, 2000.0, used=False),
        ] + self._safety_params() + [
            ParamDef("PILOT_TKOFF_ALT", 0.0, REAL32, 0.0, 1000.0, used=False),
        ] + _rc_params(self.autopilot) + _fence_params(self.autopilot)

    def setpoint_local(self, sp: SetpointInput, st: LocalState, in_offboard: bool) -> Decision:
        """ArduCopter GUIDED (GCS_MAVLink_Copter.cpp): all-or-nothing groups.

        A group (pos / vel / acc) is used only if none of its three ignore bits is set. Accepted:
        pos, pos+vel(+acc), vel(+acc), acc; FORCE with acceleration is rejected; yaw and yaw rate
        are independent. Any other combination stops the vehicle (``mode_guided.init(true)``).
        Outside GUIDED the message is ignored.
        """
        if not in_offboard:
            return Decision(reason="not in GUIDED: ignored")
        if sp.frame not in self.frames_local:
            return Decision(reason=f"frame {sp.frame} not supported by ArduCopter")
        sp = without_ignored_fields(sp)
        m = sp.type_mask
        pos_on, vel_on, acc_on = not m & POS_BITS, not m & VEL_BITS, not m & ACC_BITS
        if acc_on and m & FORCE_BIT:
            return Decision(reason="force (FORCE_SET) with acceleration is not supported", stop=True)
        pos, vel, acc, yaw = resolve_frame(sp, st)
        yaw_v = None if (m & YAW_BIT or not math.isfinite(yaw)) else yaw
        rate_v = None if (m & YAW_RATE_BIT or not math.isfinite(sp.yaw_rate)) else sp.yaw_rate
        if pos_on and not (acc_on and not vel_on):
            if not _finite(*pos):
                return Decision(reason="non-finite position", stop=True)
            return Decision(Target("position", pos_ned_m=pos, yaw_ned_rad=yaw_v, expires=False))
        if not pos_on and vel_on:
            if not _finite(*vel):
                return Decision(reason="non-finite velocity", stop=True)
            return Decision(Target("velocity", vel_ned_mps=vel, yaw_ned_rad=yaw_v, yaw_rate_ned_radps=rate_v))
        if not pos_on and not vel_on and acc_on:
            if not _finite(*acc):
                return Decision(reason="non-finite acceleration", stop=True)
            return Decision(Target("accel", acc_ned_mps2=acc))
        return Decision(reason=f"type_mask 0x{m:03X}: no accepted pos/vel/acc group combination", stop=True)


class ArduRoverFlavour(ArduPilotFlavour):
    flight_sw_version = (4, 5, 7)

    def __init__(self, kind: Kind) -> None:
        if kind == "quadrotor":
            raise ValueError("ArduRover drives ackermann/diffdrive; use ArduCopter for a quadrotor")
        super().__init__(kind)

    def param_defs(self, system_id: int) -> list[ParamDef]:
        return self._identity_params(system_id, 16) + [
            ParamDef("WP_SPEED", 2.0, REAL32, 0.0, 100.0),
            ParamDef("CRUISE_SPEED", 2.0, REAL32, 0.0, 100.0, used=False),
        ] + self._safety_params() + _rc_params(self.autopilot) + _fence_params(self.autopilot)

    def setpoint_local(self, sp: SetpointInput, st: LocalState, in_offboard: bool) -> Decision:
        """ArduRover GUIDED (GCS_MAVLink_Rover.cpp).

        An acceleration that is not ignored drops the message with a STATUSTEXT. A position
        (all pos bits clear or partly clear) wins over everything. Otherwise velocity alone steers
        along the velocity vector; velocity + yaw rate = speed + turn rate; velocity + yaw =
        speed + heading (the yaw field, not the velocity direction); yaw rate or yaw alone turn
        on the spot; with yaw/yaw-rate the sign of vx selects reverse. Anything else stops.
        """
        if not in_offboard:
            return Decision(reason="not in GUIDED: ignored")
        if sp.frame not in self.frames_local:
            return Decision(reason=f"frame {sp.frame} not supported by ArduRover")
        sp = without_ignored_fields(sp)
        m = sp.type_mask
        pos_ignore = (m & POS_BITS) == POS_BITS
        vel_ignore = (m & VEL_BITS) == VEL_BITS
        acc_ignore = (m & ACC_BITS) == ACC_BITS
        yaw_ignore = bool(m & YAW_BIT)
        rate_ignore = bool(m & YAW_RATE_BIT)
        if not acc_ignore:
            return Decision(reason="acceleration not ignored (ArduRover accepts no acceleration targets)",
                            statustext=ROVER_ACCEL_TEXT)
        pos, vel, _acc, yaw = resolve_frame(sp, st)
        if sp.frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED):
            speed = math.hypot(sp.vel[0], sp.vel[1])
        else:
            speed = math.hypot(vel[0], vel[1])
        speed_dir = -1.0 if (not vel_ignore and (not yaw_ignore or not rate_ignore) and sp.vel[0] < 0) else 1.0
        if not pos_ignore:
            if not _finite(pos[0], pos[1]):
                return Decision(reason="non-finite position", stop=True)
            return Decision(Target("position", pos_ned_m=(pos[0], pos[1], 0.0), expires=False))
        if not vel_ignore and not _finite(*sp.vel[:2]):
            return Decision(reason="non-finite velocity", stop=True)
        if not vel_ignore and yaw_ignore and rate_ignore:
            heading = math.atan2(vel[1], vel[0])
            return Decision(Target("heading_speed", yaw_ned_rad=heading, speed_mps=speed))
        if not vel_ignore and yaw_ignore and not rate_ignore and math.isfinite(sp.yaw_rate):
            return Decision(Target("turn_rate_speed", yaw_rate_ned_radps=sp.yaw_rate, speed_mps=speed_dir * speed))
        if not vel_ignore and not yaw_ignore and rate_ignore and math.isfinite(yaw):
            return Decision(Target("heading_speed", yaw_ned_rad=yaw, speed_mps=speed_dir * speed))
        if vel_ignore and yaw_ignore and not rate_ignore and math.isfinite(sp.yaw_rate):
            return Decision(Target("turn_rate_speed", yaw_rate_ned_radps=sp.yaw_rate, speed_mps=0.0))
        if vel_ignore and not yaw_ignore and rate_ignore and math.isfinite(yaw):
            return Decision(Target("heading_speed", yaw_ned_rad=yaw, speed_mps=0.0))
        return Decision(reason=f"type_mask 0x{m:03X}: unsupported combination", stop=True)

    def attitude_target(self, type_mask: int, q: tuple[float, float, float, float], body_yaw_rate: float,
                        thrust: float, params: dict[str, float], in_offboard: bool) -> Decision:
        """ArduRover SET_ATTITUDE_TARGET: speed = thrust * WP_SPEED; heading from q, or turn rate."""
        if not in_offboard:
            return Decision(reason="not in GUIDED: ignored")
        if type_mask & mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE:
            return Decision(reason="thrust ignored: ArduRover needs thrust in SET_ATTITUDE_TARGET")
        if not _finite(thrust, *q):
            return Decision(reason="non-finite thrust or quaternion")
        speed = max(-1.0, min(1.0, thrust)) * float(params.get("WP_SPEED", 2.0))
        if type_mask & mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE:
            w, x, y, z = q
            heading = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
            return Decision(Target("heading_speed", yaw_ned_rad=heading, speed_mps=speed))
        if not math.isfinite(body_yaw_rate):
            return Decision(reason="non-finite body yaw rate")
        return Decision(Target("turn_rate_speed", yaw_rate_ned_radps=body_yaw_rate, speed_mps=speed))


def make_flavour(autopilot: str, kind: str) -> Flavour:
    """The personality for an autopilot name ('px4' or 'ardupilot') and a vehicle kind."""
    if autopilot == "px4":
        return PX4Flavour(kind)  # type: ignore[arg-type]
    if autopilot == "ardupilot":
        if kind == "quadrotor":
            return ArduCopterFlavour(kind)
        return ArduRoverFlavour(kind)  # type: ignore[arg-type]
    raise ValueError(f"autopilot must be 'px4' or 'ardupilot', got {autopilot!r}")


@dataclass
class StreamDefaults:
    """Default telemetry rates in Hz per message id (what MAVSDK saw from PX4/ArduPilot, docs/mavlink.md, "Telemetry the app reads")."""

    rates_hz: dict[int, float] = field(default_factory=lambda: {
        mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
        mavlink.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
        mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
        mavlink.MAVLINK_MSG_ID_ATTITUDE: 20.0,
        mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 20.0,
        mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
        mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 20.0,
        mavlink.MAVLINK_MSG_ID_VFR_HUD: 4.0,
        mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
        mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
        mavlink.MAVLINK_MSG_ID_ODOMETRY: 30.0,
        mavlink.MAVLINK_MSG_ID_ALTITUDE: 0.0,  # 0: off by default, available by SET_MESSAGE_INTERVAL / REQUEST_MESSAGE
        mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 0.0,
        mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    })
