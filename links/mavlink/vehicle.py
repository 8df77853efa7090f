"""Per-system handle on a :class:`~links.mavlink.link.MavlinkLink`: state, commands, setpoints.

Implements :class:`links.vehicle_link.VehicleLink`. Inputs and telemetry are ENU; the conversion
to MAVLink's NED happens here through :mod:`links.frames` only.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from typing import Any, Callable, Mapping, Sequence

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from links import frames
from links.errors import CommandDenied, LinkError, LinkTimeout
from links.mavlink import masks
from links.mavlink.autopilots import GENERIC_SETPOINTS, Autopilot, SetpointEncoding, autopilot_of_heartbeat
from links.mavlink.link import (
    HEARTBEAT_LOSS_S,
    HEARTBEAT_WAIT_TIMEOUT_S,
    MESSAGE_WAIT_TIMEOUT_S,
    MavlinkLink,
)
from links.mavlink.modes import (
    HOLD_ROLE,
    OFFBOARD_ROLE,
    Flavour,
    decode_mode,
    encode_mode,
    describe,
    flavour_of,
)
from links.vehicle_link import (
    TAKEOFF_DONE_FRACTION,
    TAKEOFF_TIMEOUT_MARGIN_S,
    TAKEOFF_TIMEOUT_PER_M_S,
    AccelSetpoint,
    LandedState,
    ModelInputSetpoint,
    Setpoint,
    SpeedYawRateSetpoint,
    Telemetry,
    VelocitySetpoint,
    altitude_hold_accel_enu,
    encoding_kind,
)

#: after an accepted DO_SET_MODE, the HEARTBEAT must show the mode within this time (MAVSDK: 3 s).
MODE_CONFIRM_TIMEOUT_S = 3.0
#: after an accepted arm/disarm, the HEARTBEAT must show it within this time.
ARM_CONFIRM_TIMEOUT_S = 3.0
#: a position stream must arrive within this time after the streams are requested.
READY_TIMEOUT_S = 5.0
#: PX4 refuses OFFBOARD unless a setpoint arrived within COM_OF_LOSS_T (1 s); stay well inside it.
SETPOINT_FRESH_FOR_OFFBOARD_S = 0.5
#: PARAM_SET echo wait.
PARAM_TIMEOUT_S = 1.0
PARAM_ATTEMPTS = 3

#: Streams the controller needs, message -> rate (Hz), requested with SET_MESSAGE_INTERVAL.
DEFAULT_STREAMS: Mapping[str, float] = {
    "LOCAL_POSITION_NED": 50.0,
    "ATTITUDE": 50.0,
    "EXTENDED_SYS_STATE": 5.0,
    "GLOBAL_POSITION_INT": 2.0,  # home altitude for ArduPilot's NAV_TAKEOFF (one sample is enough)
}
#: Streams an autopilot sends by default that nothing in this handle reads: turned off (SET_MESSAGE_INTERVAL -1)
#: after DEFAULT_STREAMS, so a datagram the link receives carries what the loop uses. PX4 and ArduPilot apply the
#: interval per MAVLink instance/channel: other links (a GCS radio) keep their streams. On a link *shared* with
#: a GCS (one UDP port behind a router), set ``Vehicle.unused_streams = ()``.
UNUSED_STREAMS: tuple[str, ...] = ("ATTITUDE_QUATERNION", "ODOMETRY", "GPS_RAW_INT", "VFR_HUD", "BATTERY_STATUS",
                                   "SYSTEM_TIME", "HOME_POSITION", "SYS_STATUS")

MAV_FORCE_DISARM_MAGIC = 21196.0

_LANDED = {
    mavlink2.MAV_LANDED_STATE_UNDEFINED: LandedState.UNKNOWN,
    mavlink2.MAV_LANDED_STATE_ON_GROUND: LandedState.ON_GROUND,
    mavlink2.MAV_LANDED_STATE_IN_AIR: LandedState.IN_AIR,
    mavlink2.MAV_LANDED_STATE_TAKEOFF: LandedState.TAKING_OFF,
    mavlink2.MAV_LANDED_STATE_LANDING: LandedState.LANDING,
}


#: wire positions of the fields _on_fields reads from the slower hot streams (as _on_message reads them by name)
_EXT_LANDED = mavlink2.MAVLink_extended_sys_state_message.ordered_fieldnames.index("landed_state")
_GPI_ALT = mavlink2.MAVLink_global_position_int_message.ordered_fieldnames.index("alt")
_GPI_REL_ALT = mavlink2.MAVLink_global_position_int_message.ordered_fieldnames.index("relative_alt")

_SPT = mavlink2.MAVLink_set_position_target_local_ned_message
_SPT_PACK = _SPT.unpacker.pack
_enu_to_ned_xyz = frames.enu_to_ned_xyz
_ned_to_enu_pv, _yaw_and_rate_ned_to_enu = frames.ned_to_enu_position_velocity, frames.yaw_and_rate_ned_to_enu


def _telemetry_builder() -> Callable[[dict[str, Any]], Telemetry]:
    """``Telemetry(**fields)`` at half the cost (once per tick with new telemetry): the frozen dataclass's
    ``__init__`` sets each of its slots through ``object.__setattr__`` after parsing keywords; this sets the same
    slots through their descriptors on an instance made by ``object.__new__``, generated once for the slot list
    (as dataclasses generates ``__init__``). Used only while Telemetry is a slots dataclass without
    ``__post_init__`` whose fields are exactly its slots (anything else: the constructor itself);
    tests compare both."""
    import dataclasses

    names = tuple(Telemetry.__slots__)  # type: ignore[attr-defined]
    if (getattr(Telemetry, "__post_init__", None) is not None
            or tuple(f.name for f in dataclasses.fields(Telemetry)) != names):
        return lambda f: Telemetry(**f)
    env: dict[str, Any] = {"_new": object.__new__, "_cls": Telemetry}
    env.update({f"_s{k}": getattr(Telemetry, n).__set__ for k, n in enumerate(names)})
    body = "".join(f"    _s{k}(o, f[{n!r}])\n" for k, n in enumerate(names))
    exec(f"def build(f):\n    o = _new(_cls)\n{body}    return o\n", env)  # noqa: S102 - generated from the slot names only
    return env["build"]


_build_telemetry = _telemetry_builder()


def _finite(name: str, values: Sequence[float]) -> list[float]:
    out = [float(v) for v in values]
    for i, v in enumerate(out):
        if not math.isfinite(v):
            raise ValueError(f"{name}[{i}] is not finite ({v}); refusing to send it as a setpoint")
    return out


class Vehicle:
    """One autopilot (sysid, compid) reached through a link. Create with ``Vehicle.on(link, sysid)``.

    Attributes:
        sysid, compid: the autopilot's ids.
        flavour: PX4 / ArduPilot / OTHER (from its HEARTBEAT; OTHER until one arrived).
        autopilot: the firmware's description (:mod:`links.mavlink.autopilots`) for its HEARTBEAT's
            autopilot and type, None until one arrived (or for other autopilots / vehicle types).
        mav_type: HEARTBEAT.type (2 quadrotor, 10 ground rover, ...).
        statustexts: the last 32 STATUSTEXT strings (deque), useful in error reports.
        setpoints_sent: number of setpoint messages sent.
    """

    def __init__(self, link: MavlinkLink, sysid: int, compid: int = 1) -> None:
        self.link = link
        self.sysid = sysid
        self.compid = compid
        self.flavour: Flavour = Flavour.OTHER
        self.autopilot: Autopilot | None = None
        self.mav_type: int = mavlink2.MAV_TYPE_GENERIC
        self.base_mode = 0
        self.custom_mode = 0
        self.system_status = 0
        self.statustexts: deque[str] = deque(maxlen=32)
        self.setpoints_sent = 0
        self.last_setpoint_mono_s = -math.inf
        self.home_amsl_m: float | None = None
        self.owns_link = False
        #: send MASK_ACCEL_XY_POS_Z even to non-PX4 autopilots (for autopilots that accept per-axis masks)
        self.force_per_axis_accel = False
        # the telemetry fields, updated per message; the Telemetry snapshot is built when asked for (a tick reads
        # it once per tick, several messages arrive per tick)
        self._tel_fields: dict[str, Any] = {f: getattr(_EMPTY_TELEMETRY, f) for f in Telemetry.__slots__}  # type: ignore[attr-defined]
        self._tel_obj: Telemetry | None = _EMPTY_TELEMETRY
        self.positions_received = 0  # LOCAL_POSITION_NED messages (the stream rate, without a wake-up per message)
        self._hb_key: tuple[int, int] = (-1, -1)
        self._streams: dict[str, float] = dict(DEFAULT_STREAMS)
        self.unused_streams: tuple[str, ...] = UNUSED_STREAMS
        # (kind, autopilot, force_per_axis_accel) -> its encoding: send_setpoint's per-tick lookup, memoised
        self._enc_memo: dict[tuple[str, Any, bool], SetpointEncoding] = {}

    @classmethod
    def on(cls, link: MavlinkLink, sysid: int, compid: int = 1) -> "Vehicle":
        """The handle of ``sysid`` on ``link``: the one already attached, or a new one attached now."""
        v = link.attached(sysid)
        if v is None:
            v = cls(link, sysid, compid)
            link.attach(v)
        return v

    # ---- inbound -------------------------------------------------------------------------------
    @property
    def _tel(self) -> Telemetry:
        if self.link.tick_reading:
            self.link.refresh()  # between tick reads: what waits in the socket first
        tel = self._tel_obj
        if tel is None:
            tel = self._tel_obj = _build_telemetry(self._tel_fields)
        return tel

    def _on_fields(self, name: str, fields: tuple, t: float) -> None:
        """A hot stream's payload fields in wire order (MavlinkLink's path without a pymavlink object): what
        _on_message does with LOCAL_POSITION_NED, ATTITUDE, EXTENDED_SYS_STATE and GLOBAL_POSITION_INT, in one
        call (this runs for every 50 Hz sample)."""
        f = self._tel_fields
        if name == "LOCAL_POSITION_NED":
            time_boot_ms, x, y, z, vx, vy, vz = fields
            f["p_enu_m"], f["v_enu_mps"] = _ned_to_enu_pv(x, y, z, vx, vy, vz)
            f["t_position_mono_s"] = t
            f["time_boot_ms"] = time_boot_ms
            self.positions_received += 1
        elif name == "ATTITUDE":
            # body z rate ~ world yaw rate (small tilts)
            f["yaw_enu_rad"], f["yaw_rate_enu_radps"] = _yaw_and_rate_ned_to_enu(fields[3], fields[6])
            f["t_attitude_mono_s"] = t
        elif name == "EXTENDED_SYS_STATE":
            f["landed_state"] = _LANDED.get(fields[_EXT_LANDED], LandedState.UNKNOWN)
            f["t_landed_mono_s"] = t
        elif name == "GLOBAL_POSITION_INT":
            self.home_amsl_m = (fields[_GPI_ALT] - fields[_GPI_REL_ALT]) / 1000.0
            return
        else:
            return
        self._tel_obj = None

    def _position(self, x: float, y: float, z: float, vx: float, vy: float, vz: float, time_boot_ms: int,
                  t: float) -> None:
        f = self._tel_fields
        f["p_enu_m"] = frames.ned_to_enu_xyz(x, y, z)
        f["v_enu_mps"] = frames.ned_to_enu_xyz(vx, vy, vz)
        f["t_position_mono_s"] = t
        f["time_boot_ms"] = int(time_boot_ms)
        self._tel_obj = None
        self.positions_received += 1

    def _attitude(self, yaw_ned_rad: float, yawspeed_ned_radps: float, t: float) -> None:
        f = self._tel_fields
        f["yaw_enu_rad"] = frames.yaw_ned_to_enu(yaw_ned_rad)
        # body z rate ~ world yaw rate for the small tilts of these vehicles
        f["yaw_rate_enu_radps"] = frames.yaw_rate_ned_to_enu(yawspeed_ned_radps)
        f["t_attitude_mono_s"] = t
        self._tel_obj = None

    def _on_message(self, m: Any, t: float) -> None:
        name = m.get_type()
        f = self._tel_fields
        if name == "LOCAL_POSITION_NED":
            self._position(m.x, m.y, m.z, m.vx, m.vy, m.vz, m.time_boot_ms, t)
        elif name == "ATTITUDE":
            self._attitude(m.yaw, m.yawspeed, t)
        elif name == "HEARTBEAT":
            if m.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
                return  # a GCS or peripheral sharing our sysid/compid: not the autopilot
            if m.autopilot != self._hb_key[0] or m.type != self._hb_key[1]:
                self._hb_key = (m.autopilot, m.type)
                self.flavour = flavour_of(m.autopilot)
                self.autopilot = autopilot_of_heartbeat(m.autopilot, m.type)
            self.mav_type = m.type
            self.base_mode, self.custom_mode, self.system_status = m.base_mode, m.custom_mode, m.system_status
            mode = decode_mode(m.custom_mode, self.flavour, m.type, m.base_mode)
            ap = self.autopilot
            f["armed"] = bool(m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            f["mode"] = mode
            f["offboard"] = ap is not None and ap.is_offboard(mode)
            f["t_heartbeat_mono_s"] = t
            self._tel_obj = None
        elif name == "EXTENDED_SYS_STATE":
            f["landed_state"] = _LANDED.get(m.landed_state, LandedState.UNKNOWN)
            f["t_landed_mono_s"] = t
            self._tel_obj = None
        elif name == "GLOBAL_POSITION_INT":
            self.home_amsl_m = (m.alt - m.relative_alt) / 1000.0
        elif name == "STATUSTEXT":
            text = m.text.decode("utf-8", "replace") if isinstance(m.text, (bytes, bytearray)) else str(m.text)
            self.statustexts.append(text.rstrip("\x00"))

    # ---- state ---------------------------------------------------------------------------------
    def telemetry(self) -> Telemetry:
        return self._tel

    def tick_telemetry(self) -> Telemetry:
        """The control tick's telemetry: the socket drained first (:meth:`MavlinkLink.tick_read`: while the
        control loop ticks, its telemetry is read at the tick instead of one loop wake-up per datagram); the
        receive stamps stay each datagram's arrival time."""
        self.link.tick_read()
        tel = self._tel_obj
        if tel is None:
            tel = self._tel_obj = _build_telemetry(self._tel_fields)
        return tel

    def link_counters(self) -> dict[str, int]:
        """The link's receive and send counters (MavlinkLink.counters_snapshot): what was dropped and why."""
        return self.link.counters_snapshot()

    @property
    def armed(self) -> bool:
        return self._tel.armed

    @property
    def mode(self) -> str:
        return self._tel.mode

    @property
    def fill(self) -> float:
        """Value for unused command params: the description's (PX4 NaN, ArduPilot 0; docs/mavlink.md, "Commands")."""
        if self.autopilot is not None:
            return self.autopilot.unused_param
        return math.nan if self.flavour is Flavour.PX4 else 0.0

    def heartbeat_age_s(self) -> float:
        return self.link._clock() - self._tel.t_heartbeat_mono_s

    def is_connected(self) -> bool:
        """A heartbeat arrived within HEARTBEAT_LOSS_S."""
        return self.heartbeat_age_s() < HEARTBEAT_LOSS_S

    # ---- connection ----------------------------------------------------------------------------
    async def wait_heartbeat(self, timeout_s: float = HEARTBEAT_WAIT_TIMEOUT_S) -> Any:
        """Wait for a heartbeat of this autopilot (returns immediately if one is fresh)."""
        if self.is_connected():
            return self.link.latest(self.sysid, "HEARTBEAT", self.compid)
        try:
            return await self.link.wait_message(
                self.sysid, "HEARTBEAT", timeout_s, predicate=lambda m: m.autopilot != mavlink2.MAV_AUTOPILOT_INVALID
            )
        except LinkTimeout:
            heard = self.link.systems()
            raise LinkTimeout(
                f"no HEARTBEAT from sysid {self.sysid} on {self.link.url} within {timeout_s} s"
                f" (systems heard: {heard or 'none'}; for udpin the vehicle must send first, for udpout check the port)"
            ) from None

    async def connect(self, timeout_s: float = HEARTBEAT_WAIT_TIMEOUT_S) -> None:
        if self.link._transport is None:
            await self.link.open()
        await self.wait_heartbeat(timeout_s)

    async def request_streams(self, rates_hz: Mapping[str, float] | None = None) -> dict[str, str]:
        """SET_MESSAGE_INTERVAL for each stream; returns message -> "ok", the refusal text, or "no answer".

        Without ``rates_hz``: the streams the loop needs (DEFAULT_STREAMS), then ``unused_streams`` turned off.
        A refusal of one stream does not stop the others (ArduPilot builds refuse some ids). A needed stream
        whose request goes unanswered raises LinkTimeout (as before); turning off an unused one is best effort:
        refused or unanswered, the link still works, it only receives (and skips) more. The first unanswered one
        ends the turning off (an autopilot that ignores the command would cost 2 s per message).
        """
        rates = dict(self._streams if rates_hz is None else rates_hz)
        out: dict[str, str] = {}
        for name, hz in rates.items():
            try:
                await self.link.set_message_interval(self.sysid, name, hz, fill=self.fill)
                out[name] = "ok"
            except CommandDenied as exc:
                out[name] = str(exc)
        if rates_hz is not None:
            return out
        for name in self.unused_streams:
            if name in rates:
                continue
            try:
                await self.link.set_message_interval(self.sysid, name, 0.0, fill=self.fill)
                out[name] = "ok"
            except CommandDenied as exc:
                out[name] = str(exc)
            except LinkTimeout:
                out[name] = "no answer"
                break
        return out

    async def wait_ready(self, timeout_s: float = READY_TIMEOUT_S, streams: Mapping[str, float] | None = None) -> None:
        """Heartbeat seen, streams requested, and a LOCAL_POSITION_NED received."""
        await self.wait_heartbeat()
        await self.request_streams(streams)
        if self._tel.has_position and self._tel.position_age_s(self.link._clock()) < 1.0:
            return
        try:
            await self.link.wait_message(self.sysid, "LOCAL_POSITION_NED", timeout_s)
        except LinkTimeout:
            raise LinkTimeout(
                f"sysid {self.sysid}: no LOCAL_POSITION_NED within {timeout_s} s after requesting streams;"
                " the autopilot has no local position estimate (EKF/GPS/mocap) or ignores SET_MESSAGE_INTERVAL"
            ) from None

    async def wait_telemetry(self, timeout_s: float = MESSAGE_WAIT_TIMEOUT_S) -> Telemetry:
        """The snapshot after the next LOCAL_POSITION_NED."""
        await self.link.wait_message(self.sysid, "LOCAL_POSITION_NED", timeout_s)
        return self._tel

    # ---- commands ------------------------------------------------------------------------------
    async def command(self, command: int, *params: float, **kwargs: Any) -> Any:
        """COMMAND_LONG to this autopilot with the flavour's fill for unused params."""
        kwargs.setdefault("fill", self.fill)
        return await self.link.command_long(self.sysid, command, params, target_compid=self.compid, **kwargs)

    async def _wait_on_messages(self, cond: Callable[[], bool], msg_type: str, timeout_s: float,
                                timeout_text: Callable[[], str], max_wait_s: float = math.inf) -> None:
        """Re-check ``cond`` on each ``msg_type`` from this system (at least every ``max_wait_s``) until it
        holds; LinkTimeout(timeout_text()) after ``timeout_s`` (the text is built then, with the state then)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while not cond():
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise LinkTimeout(timeout_text())
            try:
                await self.link.wait_message(self.sysid, msg_type, min(remaining, max_wait_s))
            except LinkTimeout:
                continue  # loop re-checks the condition and raises with the full message

    async def _wait_state(self, what: str, cond: Callable[[], bool], timeout_s: float) -> None:
        await self._wait_on_messages(
            cond, "HEARTBEAT", timeout_s,
            lambda: f"sysid {self.sysid}: {what} not confirmed by HEARTBEAT within {timeout_s} s"
                    f" (mode {self.mode}, armed {self.armed}; last STATUSTEXT: {list(self.statustexts)[-3:]})")

    async def arm(self, timeout_s: float = ARM_CONFIRM_TIMEOUT_S) -> None:
        await self.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0)
        await self._wait_state("arming", lambda: self.armed, timeout_s)

    async def disarm(self, force: bool = False, timeout_s: float = ARM_CONFIRM_TIMEOUT_S) -> None:
        """Disarm; ``force`` sends the 21196 magic that disarms even in the air (a kill)."""
        await self.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, MAV_FORCE_DISARM_MAGIC if force else 0.0)
        await self._wait_state("disarming", lambda: not self.armed, timeout_s)

    async def set_mode(self, name: str, timeout_s: float = MODE_CONFIRM_TIMEOUT_S) -> None:
        """DO_SET_MODE to ``name`` (or a role: "OFFBOARD_ROLE", "HOLD_ROLE"), then wait for the HEARTBEAT to show it."""
        if self.flavour is Flavour.OTHER:
            await self.wait_heartbeat()
        mc = encode_mode(name, self.flavour, self.mav_type)
        flags = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        await self.command(mavlink2.MAV_CMD_DO_SET_MODE, float(flags), mc.param2, mc.param3)
        await self._wait_state(f"mode {mc.name}", lambda: self.mode == mc.name, timeout_s)

    async def start_offboard(self, timeout_s: float = MODE_CONFIRM_TIMEOUT_S) -> None:
        """The offboard mode (PX4 OFFBOARD / ArduPilot GUIDED). A firmware with an offboard-loss
        failsafe (PX4) enters it only with a live stream: a setpoint must have gone out in the last 0.5 s."""
        if self.flavour is Flavour.OTHER:
            await self.wait_heartbeat()
        ap = describe(self.flavour, self.mav_type)
        if ap.offboard_loss is not None:
            age = self.link._clock() - self.last_setpoint_mono_s
            if age > SETPOINT_FRESH_FOR_OFFBOARD_S:
                raise LinkError(
                    f"sysid {self.sysid}: {ap} enters {ap.offboard_mode_name} only with a live setpoint stream; "
                    f"last setpoint {age:.2f} s ago: start streaming setpoints before start_offboard()"
                )
        await self.set_mode(OFFBOARD_ROLE, timeout_s)

    async def hold(self, timeout_s: float = MODE_CONFIRM_TIMEOUT_S) -> None:
        await self.set_mode(HOLD_ROLE, timeout_s)

    async def land(self) -> None:
        """MAV_CMD_NAV_LAND at the current position (returns on ACK; the vehicle descends and disarms).
        p4 (yaw) NaN = keep the heading; the others the firmware's unused value (PX4 NaN, ArduPilot 0)."""
        f = self.fill
        await self.command(mavlink2.MAV_CMD_NAV_LAND, f, f, f, math.nan, f, f, f)

    async def takeoff(self, alt_m: float, wait: bool = True, timeout_s: float | None = None) -> None:
        """Take off to ``alt_m`` above the current position.

        PX4: NAV_TAKEOFF p7 is AMSL, computed from GLOBAL_POSITION_INT's home altitude; without
        it MIS_TAKEOFF_ALT is set to ``alt_m`` and p7 = NaN. ArduPilot: GUIDED first, then
        NAV_TAKEOFF with p7 = relative altitude. With ``wait``, returns once the local
        altitude rose by TAKEOFF_DONE_FRACTION × ``alt_m``.
        """
        if not (math.isfinite(alt_m) and alt_m > 0):
            raise ValueError(f"takeoff altitude must be > 0 m, got {alt_m}")
        if self.flavour is Flavour.OTHER:
            await self.wait_heartbeat()
        ap = describe(self.flavour, self.mav_type)
        z0 = self._tel.p_enu_m[2] if self._tel.has_position else math.nan
        if ap.takeoff_altitude == "amsl":
            if self.home_amsl_m is not None:
                await self.command(mavlink2.MAV_CMD_NAV_TAKEOFF, math.nan, 0.0, 0.0, math.nan, math.nan, math.nan, self.home_amsl_m + alt_m)
            else:
                await self.param_set(ap.takeoff_alt_param or "MIS_TAKEOFF_ALT", alt_m)
                await self.command(mavlink2.MAV_CMD_NAV_TAKEOFF)
        else:
            if ap.takeoff_mode_name is None and self.mode != ap.offboard_mode_name:
                await self.set_mode(ap.offboard_mode_name)  # ArduCopter takes off in GUIDED only
            await self.command(mavlink2.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, alt_m)
        if not wait:
            return
        if not math.isfinite(z0):
            z0 = 0.0
        target = z0 + TAKEOFF_DONE_FRACTION * alt_m
        limit = timeout_s if timeout_s is not None else TAKEOFF_TIMEOUT_MARGIN_S + TAKEOFF_TIMEOUT_PER_M_S * alt_m
        await self._wait_on_messages(
            lambda: self._tel.has_position and self._tel.p_enu_m[2] >= target, "LOCAL_POSITION_NED", limit,
            lambda: f"sysid {self.sysid}: takeoff to {alt_m} m not reached within {limit:.1f} s"
                    f" (z = {self._tel.p_enu_m[2]:.2f} m, mode {self.mode}, last STATUSTEXT: {list(self.statustexts)[-3:]})",
            max_wait_s=1.0)

    # ---- parameters ----------------------------------------------------------------------------
    async def param_set(self, name: str, value: float, param_type: int = mavlink2.MAV_PARAM_TYPE_REAL32) -> float:
        """PARAM_SET and wait for the PARAM_VALUE echo; returns the echoed value (float params only)."""
        if len(name) > 16:
            raise ValueError(f"parameter name {name!r} longer than 16 characters")
        if param_type != mavlink2.MAV_PARAM_TYPE_REAL32:
            raise ValueError("only REAL32 parameters are supported (integer encodings differ between PX4 and ArduPilot)")
        enc = name.encode("ascii")
        msg = mavlink2.MAVLink_param_set_message(self.sysid, self.compid, enc, float(value), param_type)
        return await self._param_exchange(name, msg, f"no PARAM_VALUE echo for {name} after {PARAM_ATTEMPTS} PARAM_SET attempts")

    async def _param_exchange(self, name: str, request: Any, failure: str) -> float:
        """Send ``request`` until the PARAM_VALUE of ``name`` answers (the expectation registered before
        each send), at most PARAM_ATTEMPTS times; returns its raw float field."""
        for _ in range(PARAM_ATTEMPTS):
            with self.link.expect(self.sysid, "PARAM_VALUE", lambda m: _param_name(m) == name) as w:
                self.link.send(request, self.sysid)
                try:
                    m = await w.wait(PARAM_TIMEOUT_S)
                except LinkTimeout:
                    continue
                return float(m.param_value)
        raise LinkTimeout(f"sysid {self.sysid}: {failure}")

    # ---- setpoints -----------------------------------------------------------------------------
    def send_position_target_local_ned(
        self,
        type_mask: int,
        frame: int = masks.MAV_FRAME_LOCAL_NED,
        p_ned_m: Sequence[float] = (0.0, 0.0, 0.0),
        v_ned_mps: Sequence[float] = (0.0, 0.0, 0.0),
        a_ned_mps2: Sequence[float] = (0.0, 0.0, 0.0),
        yaw_ned_rad: float = 0.0,
        yaw_rate_ned_radps: float = 0.0,
    ) -> None:
        """Raw SET_POSITION_TARGET_LOCAL_NED (NED, already converted). Non-blocking."""
        self._send_target(type_mask, frame,
                          float(p_ned_m[0]), float(p_ned_m[1]), float(p_ned_m[2]),
                          float(v_ned_mps[0]), float(v_ned_mps[1]), float(v_ned_mps[2]),
                          float(a_ned_mps2[0]), float(a_ned_mps2[1]), float(a_ned_mps2[2]),
                          float(yaw_ned_rad), float(yaw_rate_ned_radps))

    def _send_target(self, type_mask: int, frame: int, x: float, y: float, z: float, vx: float, vy: float, vz: float,
                     afx: float, afy: float, afz: float, yaw: float, yaw_rate: float) -> None:
        """SET_POSITION_TARGET_LOCAL_NED from NED floats: the payload packed in wire order (floats first, then the
        small ints) and framed by MavlinkLink.send_payload; the 50 Hz hot path (one clock read, no object)."""
        link = self.link
        t = link._clock()
        payload = _SPT_PACK(int((t - link._t0) * 1000.0) & 0xFFFFFFFF, x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate,
                            type_mask, self.sysid, self.compid, frame)
        link.send_payload(_SPT, payload, self.sysid)
        self.setpoints_sent += 1
        self.last_setpoint_mono_s = t

    def _encoding(self, kind: str) -> SetpointEncoding:
        """Frame and type_mask of a setpoint kind for this firmware (its links.mavlink.autopilots description,
        which raises LinkConfigError for a kind it does not take); an autopilot without a description (another
        firmware, or before its first HEARTBEAT) gets the generic MAVLink encoding."""
        if self.force_per_axis_accel and kind == "accel_xy_alt":
            return GENERIC_SETPOINTS[kind]
        if self.autopilot is not None:
            return self.autopilot.setpoint(kind)
        return GENERIC_SETPOINTS[kind]

    def accepts(self, kind: str) -> bool:
        """Whether this vehicle's firmware takes a setpoint kind (False before its HEARTBEAT)."""
        return self.autopilot is not None and self.autopilot.accepts(kind)

    def send_setpoint(self, sp: Setpoint) -> None:
        """A typed ENU setpoint (links.vehicle_link) as one SET_POSITION_TARGET_LOCAL_NED: the one place
        where this backend chooses the frame and type_mask (from the firmware's description) and converts
        to NED (links.frames). Non-blocking.

        =====================================  ========================  ==========================
        setpoint                               kind (frame, type_mask)   NED fields
        =====================================  ========================  ==========================
        AccelSetpoint with z_enu_m             accel_xy_alt (PX4 only)   afx, afy; z = -z_enu
        AccelSetpoint with a_up_mps2 (or no z) accel                     afx, afy, afz = -a_up
        VelocitySetpoint                       velocity                  vx, vy, vz = -vz_enu
        VelocitySetpoint with yaw_enu_rad      velocity_yaw              ... and yaw (NED)
        SpeedYawRateSetpoint                   body_velocity_yaw_rate    vx = speed, yaw_rate (NED)
        =====================================  ========================  ==========================
        """
        t = type(sp)
        if t is ModelInputSetpoint or isinstance(sp, ModelInputSetpoint):
            raise ValueError("a model input has no MAVLink form: it goes to the perfect autopilot only")
        kind = encoding_kind(sp)
        key = (kind, self.autopilot, self.force_per_axis_accel)
        enc = self._enc_memo.get(key)
        if enc is None:
            enc = self._encoding(kind)  # raises for a kind the firmware refuses (not memoised)
            self._enc_memo[key] = enc
        if t is AccelSetpoint or isinstance(sp, AccelSetpoint):
            a_up = sp.a_up_mps2 if sp.a_up_mps2 is not None else 0.0
            ax, ay, az = _enu_to_ned_xyz(sp.ax_enu_mps2, sp.ay_enu_mps2, a_up)
            if sp.z_enu_m is not None:
                self._send_target(enc.type_mask, enc.frame, 0.0, 0.0, -float(sp.z_enu_m), 0.0, 0.0, 0.0,
                                  ax, ay, 0.0, 0.0, 0.0)
            else:
                self._send_target(enc.type_mask, enc.frame, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, ax, ay, az, 0.0, 0.0)
        elif t is VelocitySetpoint or isinstance(sp, VelocitySetpoint):
            vx, vy, vz = _enu_to_ned_xyz(sp.vx_enu_mps, sp.vy_enu_mps, sp.vz_enu_mps)
            yaw = float(frames.yaw_enu_to_ned(sp.yaw_enu_rad)) if sp.yaw_enu_rad is not None else 0.0
            self._send_target(enc.type_mask, enc.frame, 0.0, 0.0, 0.0, vx, vy, vz, 0.0, 0.0, 0.0, yaw, 0.0)
        else:
            self._send_target(enc.type_mask, enc.frame, 0.0, 0.0, 0.0, float(sp.speed_mps), 0.0, 0.0, 0.0, 0.0, 0.0,
                              0.0, float(frames.yaw_rate_enu_to_ned(sp.yaw_rate_enu_radps)))

    # convenience forms (scripts, tests): each builds one typed setpoint
    def accel_setpoint_enu(self, a_enu_mps2: Sequence[float], z_enu_m: float | None = None) -> None:
        """Acceleration setpoint (sync). u = υ̇ of Eq. sys for the altitude-held quadrotor.

        With ``z_enu_m`` on PX4: ``MASK_ACCEL_XY_POS_Z`` (planar accel + held altitude, per axis).
        With ``z_enu_m`` elsewhere (ArduCopter GUIDED accepts no mixed groups): ``MASK_ACCEL_ONLY``
        with a_z from :func:`links.vehicle_link.altitude_hold_accel_enu` on the latest telemetry.
        Without ``z_enu_m``: ``MASK_ACCEL_ONLY`` (0xC3F); a 2-vector then means a_z = 0.
        """
        a = _finite("a_enu_mps2", a_enu_mps2)
        if len(a) not in (2, 3):
            raise ValueError(f"a_enu_mps2 must have 2 or 3 components, got {len(a)}")
        a_up = a[2] if len(a) == 3 else 0.0
        if z_enu_m is not None:
            (z,) = _finite("z_enu_m", [z_enu_m])
            if self.accepts("accel_xy_alt") or self.force_per_axis_accel:
                self.send_setpoint(AccelSetpoint(a[0], a[1], z_enu_m=z))
                return
            tel = self._tel
            a_up = altitude_hold_accel_enu(z, tel.p_enu_m[2], tel.v_enu_mps[2])
        self.send_setpoint(AccelSetpoint(a[0], a[1], a_up_mps2=a_up))

    def velocity_setpoint_enu(self, v_enu_mps: Sequence[float], yaw_enu_rad: float | None = None) -> None:
        """Velocity setpoint (sync): ``MASK_VEL_YAW`` with a yaw, ``MASK_VEL_ONLY`` without."""
        v = _finite("v_enu_mps", v_enu_mps)
        if len(v) not in (2, 3):
            raise ValueError(f"v_enu_mps must have 2 or 3 components, got {len(v)}")
        self.send_setpoint(VelocitySetpoint(v[0], v[1], v[2] if len(v) == 3 else 0.0, yaw_enu_rad))

    def body_velocity_setpoint(self, forward_mps: float, yaw_rate_enu_radps: float) -> None:
        """Forward speed + yaw rate in BODY_NED (frame 8, ``MASK_BODY_VEL_YAWRATE`` 0x5C7), sync."""
        f, r = _finite("body setpoint", [forward_mps, yaw_rate_enu_radps])
        self.send_setpoint(SpeedYawRateSetpoint(f, r))

    async def send_accel_setpoint_enu(self, a_enu_mps2: Sequence[float], z_enu_m: float | None = None) -> None:
        self.accel_setpoint_enu(a_enu_mps2, z_enu_m)

    async def send_velocity_setpoint_enu(self, v_enu_mps: Sequence[float], yaw_enu_rad: float | None = None) -> None:
        self.velocity_setpoint_enu(v_enu_mps, yaw_enu_rad)

    async def send_body_velocity_setpoint(self, forward_mps: float, yaw_rate_enu_radps: float) -> None:
        self.body_velocity_setpoint(forward_mps, yaw_rate_enu_radps)

    def park(self) -> bool:
        """This vehicle's mission is over: the link stops reading its socket once no other vehicle on it reads
        (MavlinkLink.park: our heartbeat goes on; a later wait or tick read reads again). Returns whether the
        socket is parked."""
        return self.link.park(self.sysid)

    async def close(self) -> None:
        """Close the link if this handle owns it (``connect_vehicle``); otherwise nothing."""
        if self.owns_link:
            await self.link.close()


def _param_name(m: Any) -> str:
    pid = m.param_id
    if isinstance(pid, (bytes, bytearray)):
        pid = pid.decode("ascii", "replace")
    return str(pid).rstrip("\x00")


_EMPTY_TELEMETRY = Telemetry()


async def connect_vehicle(url: str, sysid: int = 1, *, timeout_s: float = HEARTBEAT_WAIT_TIMEOUT_S, **link_kwargs: Any) -> Vehicle:
    """Open a link of its own and return the connected vehicle handle (``await v.close()`` closes the link)."""
    link = await MavlinkLink(url, **link_kwargs).open()
    v = Vehicle.on(link, sysid)
    v.owns_link = True
    try:
        await v.connect(timeout_s)
    except BaseException:
        await link.close()
        raise
    return v
