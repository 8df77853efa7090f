"""The MAVLink side of one emulated vehicle: the autopilot's protocol state machine.

`EmulatedVehicle` owns one `MavlinkEndpoint`, one `Flavour` (PX4 / ArduCopter / ArduRover: the
firmware's description from :mod:`links.mavlink.autopilots` plus the emulator's setpoint rules),
one `ParamStore`, one `TelemetryStreamer` (:mod:`sitl.telemetry`: what is reported and when) and
one physics object (`sitl.vehicle.SimVehicle`, ENU/SI, knows nothing of MAVLink). It answers
commands (COMMAND_LONG / COMMAND_INT, ACK to the sender's ids, idempotent so MAVSDK's retries are
harmless), validates setpoints by the flavour's rules and converts them NED -> ENU with
`links.frames`, and runs the autopilot's own decisions: the failsafe timers the description names
(PX4 COM_OF_LOSS_T -> COM_OBL_RC_ACT, ArduPilot GUID_TIMEOUT, auto-disarm), the pilot's RC mode
switch and kill switch (:mod:`sitl.rc`), and the geofence. It never branches on a firmware's name:
it asks the description.

Every mode change or disarm the client did not ask for (failsafe, RC switch, kill switch, fence)
goes out in a HEARTBEAT at once (with ``hb_on_change``) and is announced with a STATUSTEXT
carrying the reason, and is an event (``mode_change`` with ``reason``).

`tick(now)` is called by the emulator's physics task after every physics step; message handlers
run from the datagram callback. Both run on the event loop thread, so no locking is needed.

Local frame: the local NED origin is the ENU world origin of the physics (the mocap frame),
whose geodetic position is the configured ``home_lat_deg / home_lon_deg / home_alt_m``
(GPS_GLOBAL_ORIGIN). HOME_POSITION is where the vehicle stood at start-up (or DO_SET_HOME).
"""

from __future__ import annotations

import math
import struct
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Callable, Literal, Mapping

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from links import frames
from links.mavlink.autopilots import Mode
from sitl.endpoint import COMPONENT_ID, Addr, MavlinkEndpoint
from sitl.events import EventSink, VehicleEvents
from sitl.flavours import Decision, LocalState, SetpointInput, Target, make_flavour
from sitl.params import ParamError, ParamStore
from sitl.rc import RcInput
from sitl.telemetry import Geodesy, TelemetryStreamer

FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM p2: force (disarm in flight / arm without checks)
TAKEOFF_REACHED_TOL_M = 0.15
RTL_ARRIVE_TOL_M = 0.5
PARAMS_PER_TICK = 10
STATUSTEXT_REPEAT_S = 0.5  # the same text at most twice a second (MAVSDK re-sends setpoints at 20 Hz)
DUPLICATE_WINDOW_S = 1.0
# DO_SET_HOME bounds: what HOME_POSITION can carry (int32 mm altitude) and a sane distance from the
# local origin (ArduPilot refuses a home far from the EKF origin; 50 km here)
HOME_ALT_LIMIT_M = 1.0e5
HOME_DISTANCE_LIMIT_M = 5.0e4


@dataclass(frozen=True)
class VehicleSpec:
    """Everything needed to emulate one vehicle.

    ``port`` is the number a client puts in its URL. link="connect" (PX4 SITL): the vehicle
    sends to udp ``port`` on ``host`` (default ``base_port + instance`` = 14540 + i) from an
    ephemeral port and answers whoever talks to it; clients use ``udpin://127.0.0.1:port``.
    link="listen": the vehicle binds ``port`` (0 = any free port, read it back from
    `EmulatedVehicle.port`) and answers whoever talks to it; clients use ``udpout://...``.
    """

    kind: Literal["quadrotor", "ackermann", "diffdrive"] = "quadrotor"
    autopilot: Literal["px4", "ardupilot"] = "px4"
    instance: int = 0
    system_id: int | None = None  # default instance + 1
    name: str | None = None  # default "<kind><instance>"
    link: Literal["connect", "listen"] = "connect"
    port: int | None = None
    base_port: int = 14540
    host: str = "127.0.0.1"
    allow_non_loopback: bool = False
    signing_key: bytes | None = None
    home_lat_deg: float = 47.397742  # PX4 SITL's default origin (Zurich)
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    p_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_enu_rad: float = 0.0
    params: Mapping[str, float] = field(default_factory=dict)
    sim_params: Any = None  # sitl.vehicle.SimVehicleParams; None: the physics half's defaults for `kind`
    hb_on_change: bool = True  # extra HEARTBEAT on arm/mode change (docs/mavlink.md, "HEARTBEAT"; real PX4 does not)
    stream_rates_hz: Mapping[int, float] = field(default_factory=dict)  # msg id -> Hz overrides

    def __post_init__(self) -> None:
        if self.kind not in ("quadrotor", "ackermann", "diffdrive"):
            raise ValueError(f"VehicleSpec.kind: must be quadrotor, ackermann or diffdrive, got {self.kind!r}")
        if self.autopilot not in ("px4", "ardupilot"):
            raise ValueError(f"VehicleSpec.autopilot: must be px4 or ardupilot, got {self.autopilot!r}")
        if self.link not in ("connect", "listen"):
            raise ValueError(f"VehicleSpec.link: must be connect or listen, got {self.link!r}")
        if not 0 <= self.instance <= 254:
            raise ValueError(f"VehicleSpec.instance: must be in 0..254, got {self.instance}")
        if self.system_id is not None and not 1 <= self.system_id <= 254:
            raise ValueError(f"VehicleSpec.system_id: must be in 1..254, got {self.system_id}")
        if self.port is not None and not 0 <= self.port <= 65535:
            raise ValueError(f"VehicleSpec.port: must be in 0..65535, got {self.port}")
        if self.link == "connect" and self.port == 0:
            raise ValueError("VehicleSpec.port: 0 is only valid with link='listen'")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError(f"VehicleSpec.signing_key: must be 32 bytes, got {len(self.signing_key)}")
        if not (-90.0 <= self.home_lat_deg <= 90.0 and -180.0 <= self.home_lon_deg <= 180.0):
            raise ValueError("VehicleSpec.home_lat_deg/home_lon_deg: out of range")

    @property
    def sysid(self) -> int:
        return self.system_id if self.system_id is not None else self.instance + 1

    @property
    def vehicle_name(self) -> str:
        return self.name or f"{self.kind}{self.instance}"

    @property
    def client_port(self) -> int:
        return self.port if self.port is not None else self.base_port + self.instance


@dataclass
class Command:
    """A COMMAND_LONG or COMMAND_INT, normalised (COMMAND_INT's x/y stay integers in p5/p6)."""

    command: int
    p: tuple[float, float, float, float, float, float, float]
    src: tuple[int, int]
    addr: Addr
    via: str
    frame: int | None = None

    @property
    def name(self) -> str:
        entry = mavlink.enums["MAV_CMD"].get(self.command)
        return entry.name if entry is not None else f"MAV_CMD_{self.command}"


def _nan(x: float) -> bool:
    return not math.isfinite(x)


def struct_bits(value: float) -> int:
    """Bit pattern of a float32 parameter, so NaN == NaN when spotting retries."""
    try:
        return struct.unpack("<I", struct.pack("<f", value))[0]
    except OverflowError:
        return -1


class EmulatedVehicle:
    """One emulated autopilot: protocol state machine over a physics `SimVehicle` (see module doc)."""

    def __init__(self, spec: VehicleSpec, sim: Any, sink: EventSink, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.spec = spec
        self.sim = sim
        self.system_id = spec.sysid
        self.name = spec.vehicle_name
        self.clock = clock
        self.flavour = make_flavour(spec.autopilot, spec.kind)
        self.autopilot = self.flavour.autopilot  # the firmware's description (links.mavlink.autopilots)
        self.counters: Counter[str] = Counter()
        self.events = VehicleEvents(sink, self.system_id, self.name, self.counters, clock)
        self.params = ParamStore(self.flavour.param_defs(self.system_id), self.flavour.encoding,
                                 dict(spec.params))
        self.endpoint = MavlinkEndpoint(self.system_id, self._on_message, self.counters,
                                        signing_key=spec.signing_key, on_error=self._on_internal_error,
                                        on_reject=self._on_signature_reject, clock=clock)
        if spec.hb_on_change:
            self.endpoint.on_new_peer = self._greet_peer
        self.geo = Geodesy(spec.home_lat_deg, spec.home_lon_deg, spec.home_alt_m)
        self.telemetry = TelemetryStreamer(self, sim, self.geo, self.endpoint.send_fields, self.counters,
                                           self._on_internal_error,
                                           spec.stream_rates_hz, clock=clock)
        self.mode: Mode = self.autopilot.mode(self.autopilot.initial_mode)
        self.rc = RcInput(self.autopilot)
        # autopilot state
        p0 = np.asarray(spec.p_enu_m, float)
        self.home_ned_m: tuple[float, float, float] = tuple(float(v) for v in frames.enu_to_ned(p0))  # type: ignore[assignment]
        self._armed = False
        self._lockdown_since_s: float | None = None  # kill switch engaged: motors off, still armed
        self._estop = False  # ArduPilot motor emergency stop engaged
        self._estop_since_s = 0.0
        self._kill_engaged = False  # the pilot's kill / emergency-stop switch is on
        self._last_setpoint_s: float | None = None  # PX4 offboard stream: last valid setpoint
        self._last_target: Target | None = None
        self.applied_target: Target | None = None  # what the physics was last given (POSITION_TARGET feedback)
        self._guided_target_s: float | None = None  # ArduPilot: last accepted target and whether it expires
        self._guided_expires = False
        self._guided_expired = False
        self._armed_at_s: float | None = None
        self._airborne_since_arm = False
        self._on_ground_since_s: float | None = None
        self._takeoff_alt_m: float | None = None  # active takeoff (PX4 TAKEOFF mode / ArduCopter GUIDED)
        self._rtl_alt_m: float | None = None
        self._rtl_landing = False
        self._fence_breached = False
        self._fence_cfg: tuple[int, tuple[float, float] | None] = (-1, None)
        self._param_queue: list[tuple[int, Addr]] = []
        self._last_cmd: tuple[Any, float] | None = None
        self._statustext_last: dict[str, float] = {}
        self._handlers: dict[str, Callable[[Any, Addr], None]] = {
            "HEARTBEAT": self._on_heartbeat,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_set_position_target_local_ned,
            "SET_POSITION_TARGET_GLOBAL_INT": self._on_set_position_target_global_int,
            "SET_ATTITUDE_TARGET": self._on_set_attitude_target,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_SET": self._on_param_set,
            "PING": self._on_ping,
            "TIMESYNC": self._on_timesync,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_COUNT": self._on_mission_count,
            "MISSION_CLEAR_ALL": self._on_mission_clear_all,
            "MISSION_REQUEST_INT": self._on_mission_request,
            "MISSION_REQUEST": self._on_mission_request,
            "MISSION_ITEM_INT": self._on_mission_item,
            "MISSION_ITEM": self._on_mission_item,
            "MISSION_SET_CURRENT": self._on_ignored,
            "MISSION_ACK": self._on_ignored,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
            "REQUEST_DATA_STREAM": self._on_request_data_stream,
            "COMMAND_ACK": self._on_ignored,
            "SYSTEM_TIME": self._on_ignored,
            "RADIO_STATUS": self._on_ignored,
            "MANUAL_CONTROL": self._on_ignored,
            "RC_CHANNELS_OVERRIDE": self._on_rc_channels_override,
        }
        self._commands: dict[int, Callable[[Command], Any]] = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_do_set_mode,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            mavlink.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_autopilot_capabilities,
            mavlink.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home_position,
            mavlink.MAV_CMD_DO_SET_HOME: self._cmd_do_set_home,
            mavlink.MAV_CMD_DO_FLIGHTTERMINATION: self._cmd_flight_termination,
            mavlink.MAV_CMD_MISSION_START: self._cmd_mission_start,
        }

    # =============================================================================================
    # lifecycle and addressing
    # =============================================================================================
    async def open(self) -> None:
        spec = self.spec
        self.events.emit("boot", kind=spec.kind, autopilot=spec.autopilot, mode=self.mode_name,
                         signing=spec.signing_key is not None)
        if spec.link == "connect":
            await self.endpoint.open(spec.host, 0, (spec.host, spec.client_port), spec.allow_non_loopback)
        else:
            await self.endpoint.open(spec.host, spec.client_port, None, spec.allow_non_loopback)
        self.events.emit("link_open", link=spec.link, local=list(self.endpoint.local_addr or ()),
                         target=list(self.endpoint.target) if self.endpoint.target else None)
        self._send_heartbeat_now()

    def close(self) -> None:
        self.endpoint.close()

    def set_link_down(self, down: bool) -> None:
        """Fault injection: lose every datagram to and from this vehicle while ``down`` (a radio out of
        range); the physics and the autopilot's own failsafes (offboard loss, GUIDED timeout) run on."""
        if bool(down) != self.endpoint.link_down:
            self.endpoint.link_down = bool(down)
            self.events.emit("link_down" if down else "link_up")

    @property
    def port(self) -> int:
        """The port a client uses: the target port (connect) or the bound port (listen)."""
        if self.spec.link == "connect":
            return self.spec.client_port
        assert self.endpoint.local_addr is not None, "vehicle not open yet"
        return self.endpoint.local_addr[1]

    @property
    def local_port(self) -> int:
        assert self.endpoint.local_addr is not None, "vehicle not open yet"
        return self.endpoint.local_addr[1]

    @property
    def client_url(self) -> str:
        """The MAVSDK URL that reaches this vehicle."""
        scheme = "udpin" if self.spec.link == "connect" else "udpout"
        return f"{scheme}://{self.spec.host}:{self.port}"

    @property
    def mavproxy_master(self) -> str:
        """The MAVProxy/mavutil --master string that reaches this vehicle."""
        kind = "udpin" if self.spec.link == "connect" else "udpout"
        return f"{kind}:{self.spec.host}:{self.port}"

    @property
    def mode_name(self) -> str:
        """The mode as mavutil/MAVProxy name it (PX4 AUTO.LOITER is "LOITER")."""
        return self.mode.gcs_name

    @property
    def armed(self) -> bool:
        return self._armed

    def stream_interval_s(self, msg_id: int) -> float | None:
        return self.telemetry.interval_s(msg_id)

    # =============================================================================================
    # sending helpers
    # =============================================================================================
    def send(self, msg: Any, addr: Addr | None = None) -> None:
        self.endpoint.send(msg, addr)

    def statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT to every peer; texts over 50 bytes go out in chunks with a shared id."""
        now = self.clock()
        last = self._statustext_last.get(text)
        if last is not None and now - last < STATUSTEXT_REPEAT_S:
            self.counters["statustext_suppressed"] += 1
            return
        self._statustext_last[text] = now
        if len(self._statustext_last) > 256:
            self._statustext_last.clear()
        raw = text.encode("ascii", "replace")
        chunks = [raw[i:i + 50] for i in range(0, max(len(raw), 1), 50)]
        msg_id = 0 if len(chunks) == 1 else (self.counters["statustext_sent"] % 65535) + 1
        for seq, chunk in enumerate(chunks):
            self.send(mavlink.MAVLink_statustext_message(severity, chunk, msg_id, seq))
        self.counters["statustext_sent"] += 1
        self.events.emit("statustext", severity=severity, text=text)

    # =============================================================================================
    # state the telemetry streamer reads (sitl.telemetry.AutopilotView)
    # =============================================================================================
    def heartbeat_fields(self) -> tuple[int, int, int]:
        armed = self._armed
        return (self.flavour.base_mode(self.mode, armed), self.mode.custom_mode,
                mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY)

    def landed_state_mav(self) -> int:
        if self.flavour.is_rover:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        return {"on_ground": mavlink.MAV_LANDED_STATE_ON_GROUND, "takeoff": mavlink.MAV_LANDED_STATE_TAKEOFF,
                "in_air": mavlink.MAV_LANDED_STATE_IN_AIR, "landing": mavlink.MAV_LANDED_STATE_LANDING
                }.get(str(self.sim.landed_state), mavlink.MAV_LANDED_STATE_UNDEFINED)

    def sys_status_sensors(self) -> tuple[int, int, int]:
        s = TelemetryStreamer.SENSORS
        if self._fence_breached:  # present and enabled, not healthy: MAVProxy prints "fence breach"
            return s, s, s & ~mavlink.MAV_SYS_STATUS_GEOFENCE
        return s, s, s

    # =============================================================================================
    # state helpers
    # =============================================================================================
    def _truth_local(self) -> LocalState:
        # floats, no array math: read for every inbound setpoint (50 Hz per vehicle in offboard)
        xyz = getattr(self.sim, "p_enu_xyz", None)  # (a physics object of a custom factory may lack it)
        p_ned = frames.enu_to_ned_xyz(*(xyz() if xyz is not None else np.asarray(self.sim.p_enu_m, float).tolist()))
        return LocalState(p_ned, frames.yaw_enu_to_ned(float(self.sim.yaw_enu_rad)))

    def _up_above_home_m(self) -> float:
        return float(self.sim.p_enu_m[2]) + self.home_ned_m[2]

    def _on_ground(self) -> bool:
        return bool(self.sim.on_ground)

    def _param(self, name: str | None, default: float) -> float:
        return float(self.params.get(name)) if name is not None and name in self.params else default

    def _param_table(self) -> dict[str, float]:
        return {n: float(self.params.get(n)) for n in self.params.names()}

    def offboard_stream_age_s(self) -> float | None:
        return None if self._last_setpoint_s is None else self.clock() - self._last_setpoint_s

    # =============================================================================================
    # inbound dispatch
    # =============================================================================================
    def _on_internal_error(self, where: str, exc: Exception) -> None:
        self.events.emit("internal_error", where=where, error=repr(exc),
                         trace=traceback.format_exception(type(exc), exc, exc.__traceback__)[-3:])

    def _on_signature_reject(self, kind: str, msg_id: int, addr: Addr) -> None:
        entry = mavlink.mavlink_map.get(msg_id)
        self.events.emit("rejected_" + kind, msg_id=msg_id, msg=entry.msgname if entry else None,
                         src_addr=list(addr))

    def _on_message(self, msg: Any, addr: Addr) -> None:
        name = msg.get_type()
        ts = getattr(msg, "target_system", None)
        tc = getattr(msg, "target_component", None)
        if name != "PING" and ((ts is not None and ts not in (0, self.system_id))
                               or (tc is not None and tc not in (0, COMPONENT_ID))):
            self.counters["rx_wrong_target"] += 1
            return
        handler = self._handlers.get(name)
        if handler is None:
            self.counters["rx_unhandled"] += 1
            return
        self.counters["rx_" + name] += 1
        try:
            handler(msg, addr)
        except Exception as exc:  # a handler bug must not kill the endpoint: count, log, go on
            self.counters["handler_errors"] += 1
            self._on_internal_error(name, exc)

    def _on_ignored(self, msg: Any, addr: Addr) -> None:
        pass

    def _on_heartbeat(self, msg: Any, addr: Addr) -> None:
        self.counters["gcs_heartbeats"] += 1

    # =============================================================================================
    # commands
    # =============================================================================================
    def _on_command_long(self, msg: Any, addr: Addr) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._run_command(Command(msg.command, p, (msg.get_srcSystem(), msg.get_srcComponent()), addr,
                                  "COMMAND_LONG"))

    def _on_command_int(self, msg: Any, addr: Addr) -> None:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._run_command(Command(msg.command, p, (msg.get_srcSystem(), msg.get_srcComponent()), addr,
                                  "COMMAND_INT", frame=msg.frame))

    def _run_command(self, cmd: Command) -> None:
        """Run a command and ACK it to its sender. The ACK goes out whatever the handler does: a
        handler failure is counted and answered FAILED, never left unanswered."""
        now = self.clock()
        key = (cmd.src, cmd.command, tuple(struct_bits(v) for v in cmd.p), cmd.via)
        repeat = self._last_cmd is not None and self._last_cmd[0] == key and now - self._last_cmd[1] < DUPLICATE_WINDOW_S
        self._last_cmd = (key, now)
        if repeat:
            self.counters["commands_repeated"] += 1
        handler = self._commands.get(cmd.command)
        after: list[Callable[[], None]] = []
        if handler is None:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            try:
                out = handler(cmd)
                result, after = (out if isinstance(out, tuple) else (out, []))
            except Exception as exc:  # noqa: BLE001 - counted and logged; the client still gets its ACK
                self.counters["handler_errors"] += 1
                self._on_internal_error(cmd.name, exc)
                result = mavlink.MAV_RESULT_FAILED
        self.send(mavlink.MAVLink_command_ack_message(cmd.command, result, 0, 0, cmd.src[0], cmd.src[1]), cmd.addr)
        self.counters["commands"] += 1
        if result != mavlink.MAV_RESULT_ACCEPTED:
            self.counters["commands_not_accepted"] += 1
        self.events.emit("command", command=cmd.command, name=cmd.name, via=cmd.via, params=list(cmd.p),
                         frame=cmd.frame, src=list(cmd.src), result=mavlink.enums["MAV_RESULT"][result].name,
                         repeat=repeat)
        for fn in after:
            fn()

    def _cmd_arm_disarm(self, cmd: Command) -> int:
        p1, p2 = cmd.p[0], cmd.p[1]
        force = math.isfinite(p2) and int(p2) == FORCE_MAGIC
        refused = self.autopilot.refused_result
        if p1 == 1.0:
            if self._armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if self._kill_engaged:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, self.flavour.arming_denied_kill_text)
                return refused
            if not self.mode.allows_arming and not force:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, self.flavour.arming_denied_text(self.mode))
                return refused
            self._arm("command" if not force else "command_force")
            return mavlink.MAV_RESULT_ACCEPTED
        if p1 == 0.0:
            if not self._armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if not self.flavour.is_rover and not self._on_ground() and not force:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                return refused
            self._disarm("force" if force else "command")
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_DENIED

    def _cmd_do_set_mode(self, cmd: Command) -> int:
        mode = self.flavour.mode_from_command(cmd.p[0], cmd.p[1], cmd.p[2])
        if mode is None:
            if not (math.isfinite(cmd.p[0]) and int(cmd.p[0]) & 1):
                return self.flavour.no_custom_mode_result
            return self.autopilot.refused_result
        return self.request_mode(mode, "command")

    def _on_set_mode(self, msg: Any, addr: Addr) -> None:
        if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            mode = self.flavour.mode_from_custom(msg.custom_mode)
            result = self.request_mode(mode, "SET_MODE") if mode is not None else mavlink.MAV_RESULT_FAILED
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self.send(mavlink.MAVLink_command_ack_message(self.autopilot.set_mode_ack_command, result, 0, 0,
                                                      msg.get_srcSystem(), msg.get_srcComponent()), addr)
        self.events.emit("command", command=mavlink.MAVLINK_MSG_ID_SET_MODE, name="SET_MODE",
                         via="SET_MODE", params=[msg.base_mode, msg.custom_mode],
                         src=[msg.get_srcSystem(), msg.get_srcComponent()],
                         result=mavlink.enums["MAV_RESULT"][result].name, repeat=False)

    def request_mode(self, mode: Mode, source: str) -> int:
        """Mode change with the firmware's entry checks; returns the MAV_RESULT."""
        refused = self.autopilot.refused_result
        if mode == self.mode:
            return mavlink.MAV_RESULT_ACCEPTED  # idempotent: MAVSDK retries must not re-trigger anything
        if mode.role == "unavailable":
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Mode {mode.gcs_name} not available in the emulator")
            return refused
        if mode.role == "mission":
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Mode change denied: no valid mission")
            return refused
        if self.flavour.is_rover and mode.role in ("takeoff", "land"):
            return refused
        loss = self.autopilot.offboard_loss
        if loss is not None and mode.role == "offboard":
            age = self.offboard_stream_age_s()
            if age is None or age > self._param(loss.timeout_param, 1.0):
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                self.events.emit("mode_refused", mode=mode.gcs_name, reason="no offboard setpoint stream",
                                 setpoint_age_s=age)
                self.counters["offboard_refused"] += 1
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        # PX4 TAKEOFF may be selected disarmed on the ground: arming then starts the climb (see _arm)
        self.set_mode(mode, source)
        return mavlink.MAV_RESULT_ACCEPTED

    def set_mode(self, mode: Mode, reason: str, apply: bool = True, announce: str | None = None) -> None:
        """Enter a mode unconditionally (checks are done by `request_mode` / the failsafes).

        ``apply=False`` changes only the reported mode (PX4 TAKEOFF -> Hold: the physics already
        holds at the takeoff point). ``announce``: the STATUSTEXT of a change the client did not ask
        for (failsafe, RC switch, fence).
        """
        old = self.mode
        self.mode = mode
        self._rtl_alt_m = None
        self._rtl_landing = False
        if old.role == "takeoff" and mode.role != "takeoff":
            self._takeoff_alt_m = None
        b = mode.role if apply else "none"
        if self._lockdown_since_s is not None or self._estop:
            b = "none"  # motors stopped: nothing to fly
        if b in ("hold", "manual"):
            self.sim.hold()
        elif b == "offboard":
            self._guided_target_s = None
            self._guided_expired = False
            if self.autopilot.setpoints_outside_offboard == "kept" and self._last_target is not None:
                self._apply_target(self._last_target)
            else:
                self.sim.hold()
                self._takeoff_alt_m = None
        elif b == "takeoff":
            if self._armed:
                self._start_takeoff(self._param(self.autopilot.takeoff_alt_param, 2.5))
        elif b == "land":
            self._takeoff_alt_m = None
            self.sim.land()
        elif b == "rtl":
            self._takeoff_alt_m = None
            self._start_rtl()
        self.counters["mode_changes"] += 1
        self.events.emit("mode_change", old=old.gcs_name, new=mode.gcs_name, reason=reason)
        if announce:
            self.statustext(mavlink.MAV_SEVERITY_WARNING if mode.role != "manual" else mavlink.MAV_SEVERITY_INFO,
                            announce)
        self._heartbeat_on_change()

    def _arm(self, reason: str) -> None:
        self._armed = True
        self.sim.arm()
        self._armed_at_s = self.clock()
        self._airborne_since_arm = False
        self._on_ground_since_s = self.clock() if self._on_ground() else None
        self.events.emit("armed", reason=reason, mode=self.mode_name)
        if self.mode.role == "takeoff":
            self._start_takeoff(self._param(self.autopilot.takeoff_alt_param, 2.5))
        elif (self.mode.role == "offboard" and self.autopilot.setpoints_outside_offboard == "kept"
              and self._last_target is not None):
            self._apply_target(self._last_target)
        elif self.flavour.is_rover:
            self.sim.hold()
        # a quad on the ground idles after arming (SimVehicle.arm) until a takeoff or a climbing setpoint
        self._heartbeat_on_change()

    def _disarm(self, reason: str, text: str | None = None) -> None:
        """Disarm; ``text`` is the firmware's STATUSTEXT for a disarm the client did not ask for."""
        self._armed = False
        self._lockdown_since_s = None
        self.sim.disarm()
        self._armed_at_s = None
        self._takeoff_alt_m = None
        self.counters["disarms_" + reason] += 1
        self.events.emit("disarmed", reason=reason, mode=self.mode_name)
        if text:
            self.statustext(mavlink.MAV_SEVERITY_INFO, text)
        self._heartbeat_on_change()

    def _start_takeoff(self, alt_m: float) -> None:
        self._takeoff_alt_m = alt_m
        self.sim.takeoff(alt_m)
        self.events.emit("takeoff_started", altitude_m=alt_m)

    def _cmd_takeoff(self, cmd: Command) -> int:
        if self.flavour.is_rover:
            return mavlink.MAV_RESULT_UNSUPPORTED
        ap = self.autopilot
        p7 = cmd.p[6]
        if ap.takeoff_mode_name is not None:  # PX4: NAV_TAKEOFF selects the TAKEOFF mode
            if not self._armed:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
                return mavlink.MAV_RESULT_DENIED
            default = self._param(ap.takeoff_alt_param, 2.5)
            home_amsl = self.spec.home_alt_m - self.home_ned_m[2]
            # p7 is AMSL; NaN (MAVSDK) or anything below home + 1 m means the default (an assumption, pitfall 7)
            alt = default if _nan(p7) or p7 - home_amsl < 1.0 else p7 - home_amsl
            if self.mode.role == "takeoff" and self._takeoff_alt_m is not None and abs(self._takeoff_alt_m - alt) < 1e-6:
                return mavlink.MAV_RESULT_ACCEPTED
            if self.mode.role != "takeoff":
                self.set_mode(ap.mode(ap.takeoff_mode_name), "takeoff_command", apply=False)
            self._start_takeoff(alt)
            return mavlink.MAV_RESULT_ACCEPTED
        # ArduCopter: armed, in GUIDED, landed, and the target above the current altitude
        alt = p7
        if self.mode.role != "offboard" or not self._armed or _nan(alt) or alt <= 0.0 or alt > HOME_ALT_LIMIT_M:
            return mavlink.MAV_RESULT_FAILED
        if self._takeoff_alt_m is not None:
            return mavlink.MAV_RESULT_ACCEPTED if abs(self._takeoff_alt_m - alt) < 1e-6 else mavlink.MAV_RESULT_FAILED
        if not self._on_ground() or alt <= self._up_above_home_m():
            return mavlink.MAV_RESULT_FAILED
        self._guided_target_s = None
        self._start_takeoff(float(alt))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_land(self, cmd: Command) -> int:
        name = self.autopilot.land_mode_name
        if name is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        mode = self.autopilot.mode(name)
        if self.mode != mode:
            self.set_mode(mode, "land_command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, cmd: Command) -> int:
        return self.request_mode(self.autopilot.mode(self.autopilot.rtl_mode_name), "rtl_command")

    def _start_rtl(self) -> None:
        rtl = self.autopilot.rtl_alt
        if self.flavour.is_rover or rtl is None:
            self._rtl_alt_m = 0.0
        else:
            self._rtl_alt_m = max(self._up_above_home_m(), self._param(rtl[0], 30.0 / rtl[1]) * rtl[1])
        n, e, d = self.home_ned_m
        target = frames.ned_to_enu([n, e, d - self._rtl_alt_m])
        self.sim.set_position_target(target)
        self.events.emit("rtl_started", altitude_m=self._rtl_alt_m)

    def _cmd_reposition(self, cmd: Command) -> int:
        """DO_REPOSITION: PX4 goes to Hold and flies there; ArduPilot needs (or switches to) GUIDED."""
        _speed, flags, _r, yaw, x, y, z = cmd.p
        st = self._truth_local()
        if cmd.via == "COMMAND_INT":
            lat, lon = x / 1e7, y / 1e7
            frame = cmd.frame if cmd.frame is not None else mavlink.MAV_FRAME_GLOBAL_INT
        else:
            lat, lon, frame = x, y, mavlink.MAV_FRAME_GLOBAL
        if x == 0 and y == 0 or _nan(lat) or _nan(lon):
            n, e = st.pos_ned_m[0], st.pos_ned_m[1]
        elif not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            return mavlink.MAV_RESULT_DENIED  # check_latlng (ArduPilot); PX4 rejects an invalid global position too
        else:
            n, e = self.geo.geo_to_ned(lat, lon)
        if _nan(z):
            d = st.pos_ned_m[2]
        elif frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            d = self.home_ned_m[2] - z
        else:
            d = -(z - self.spec.home_alt_m)
        if self.flavour.is_rover:
            d = 0.0
        if abs(d) > HOME_ALT_LIMIT_M:
            return mavlink.MAV_RESULT_DENIED
        target = Target("position", pos_ned_m=(n, e, d), yaw_ned_rad=None if _nan(yaw) else yaw, expires=False)
        ap = self.autopilot
        if self.flavour.reposition_in == "hold":
            if not self._armed:
                return mavlink.MAV_RESULT_DENIED
            if self.mode != ap.hold_mode:
                self.set_mode(ap.hold_mode, "reposition")
            self._apply_target(target)
            return mavlink.MAV_RESULT_ACCEPTED
        if self.mode.role != "offboard":
            if not (math.isfinite(flags) and int(flags) & 1):
                return mavlink.MAV_RESULT_FAILED
            self.set_mode(ap.offboard_mode, "reposition")
        self._apply_target(target)
        self._guided_target_s = self.clock()
        self._guided_expires = False
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_message_interval(self, cmd: Command) -> int:
        return self.telemetry.set_message_interval(cmd.p[0], cmd.p[1])

    def _one_shot(self, msg_id: int, addr: Addr | None) -> Callable[[], None]:
        def send() -> None:
            msg = self.telemetry.build(msg_id)
            if msg is not None:
                self.send(msg, addr)
        return send

    def _cmd_request_message(self, cmd: Command) -> Any:
        msg_id = cmd.p[0]
        if _nan(msg_id) or msg_id != int(msg_id):
            return mavlink.MAV_RESULT_DENIED
        if self.telemetry.builder(int(msg_id)) is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        return mavlink.MAV_RESULT_ACCEPTED, [self._one_shot(int(msg_id), cmd.addr)]

    def _cmd_request_autopilot_capabilities(self, cmd: Command) -> Any:
        return mavlink.MAV_RESULT_ACCEPTED, [self._one_shot(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, cmd.addr)]

    def _cmd_get_home_position(self, cmd: Command) -> Any:
        return mavlink.MAV_RESULT_ACCEPTED, [self._one_shot(mavlink.MAVLINK_MSG_ID_HOME_POSITION, cmd.addr)]

    def _cmd_do_set_home(self, cmd: Command) -> Any:
        """DO_SET_HOME: p1 = 1 the current position, else p5/p6/p7 lat, lon, altitude AMSL.

        Refused, with nothing changed: a non-finite value (PX4 Commander: DENIED), a latitude or
        longitude out of range (ArduPilot check_latlng: DENIED), an altitude HOME_POSITION cannot
        carry or a home more than 50 km from the local origin (ArduPilot refuses a home far from the
        EKF origin: FAILED; the emulator applies the same bounds to PX4, which has none).
        """
        if cmd.p[0] == 1.0:
            st = self._truth_local()
            self.home_ned_m = st.pos_ned_m
        else:
            lat, lon, alt = cmd.p[4], cmd.p[5], cmd.p[6]
            if cmd.via == "COMMAND_INT":
                lat, lon = lat / 1e7, lon / 1e7
            if _nan(lat) or _nan(lon) or _nan(alt):
                return mavlink.MAV_RESULT_DENIED
            if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
                self.counters["home_refused"] += 1
                self.events.emit("home_refused", lat=lat, lon=lon, alt=alt, reason="latitude/longitude out of range")
                return mavlink.MAV_RESULT_DENIED
            n, e = self.geo.geo_to_ned(lat, lon)
            d = -(alt - self.spec.home_alt_m)
            if abs(d) > HOME_ALT_LIMIT_M or math.hypot(n, e) > HOME_DISTANCE_LIMIT_M:
                self.counters["home_refused"] += 1
                self.events.emit("home_refused", lat=lat, lon=lon, alt=alt, reason="too far from the local origin")
                return mavlink.MAV_RESULT_FAILED
            self.home_ned_m = (n, e, d)
        self.events.emit("home_set", home_ned_m=list(self.home_ned_m))
        return mavlink.MAV_RESULT_ACCEPTED, [self._one_shot(mavlink.MAVLINK_MSG_ID_HOME_POSITION, None)]

    def _cmd_flight_termination(self, cmd: Command) -> int:
        if _nan(cmd.p[0]):
            return mavlink.MAV_RESULT_DENIED
        if cmd.p[0] > 0.5 and self._armed:
            self._disarm("termination")  # motors off at once, wherever the vehicle is
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_mission_start(self, cmd: Command) -> int:
        self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Mission start denied: no valid mission")
        return mavlink.MAV_RESULT_DENIED

    # =============================================================================================
    # setpoints
    # =============================================================================================
    def _in_offboard(self) -> bool:
        return self.mode.role == "offboard"

    def _on_set_position_target_local_ned(self, msg: Any, addr: Addr) -> None:
        sp = SetpointInput(msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                           (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate)
        decision = self.flavour.setpoint_local(sp, self._truth_local(), self._in_offboard())
        self._apply_decision(decision, "SET_POSITION_TARGET_LOCAL_NED", msg.type_mask, msg.coordinate_frame)

    def _on_set_position_target_global_int(self, msg: Any, addr: Addr) -> None:
        frame = msg.coordinate_frame
        if frame not in (mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                         mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT):
            self._apply_decision(Decision(reason=f"frame {frame} not supported for GLOBAL_INT targets"),
                                 "SET_POSITION_TARGET_GLOBAL_INT", msg.type_mask, frame)
            return
        n, e = self.geo.geo_to_ned(msg.lat_int / 1e7, msg.lon_int / 1e7)
        if frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT):
            d = self.home_ned_m[2] - msg.alt
        else:
            d = -(msg.alt - self.spec.home_alt_m)
        sp = SetpointInput(mavlink.MAV_FRAME_LOCAL_NED, msg.type_mask, (n, e, d), (msg.vx, msg.vy, msg.vz),
                           (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate)
        decision = self.flavour.setpoint_local(sp, self._truth_local(), self._in_offboard())
        self._apply_decision(decision, "SET_POSITION_TARGET_GLOBAL_INT", msg.type_mask, frame)

    def _on_set_attitude_target(self, msg: Any, addr: Addr) -> None:
        decision = self.flavour.attitude_target(msg.type_mask, tuple(msg.q), msg.body_yaw_rate, msg.thrust,
                                                self._param_table(), self._in_offboard())
        self._apply_decision(decision, "SET_ATTITUDE_TARGET", msg.type_mask, None)

    def _apply_decision(self, decision: Decision, msg_name: str, type_mask: int, frame: int | None) -> None:
        now = self.clock()
        if decision.target is not None:
            target = decision.target
            if not self._fence_allows(target):
                decision = Decision(reason="target outside the fence", statustext=None)
            else:
                self.counters["setpoints_accepted"] += 1
                if self.autopilot.setpoints_outside_offboard == "kept":
                    self._last_setpoint_s = now
                    self._last_target = target
                    if self._in_offboard():
                        self._apply_target(target)
                else:
                    if self._takeoff_alt_m is not None:
                        self._takeoff_alt_m = None  # a new guided target ends ArduCopter's takeoff
                    self._apply_target(target)
                    self._guided_target_s = now
                    self._guided_expires = target.expires
                    self._guided_expired = False
                return
        if decision.reason.startswith("not in GUIDED"):
            self.counters["setpoints_ignored"] += 1
            return
        self.counters["setpoints_rejected"] += 1
        self.events.emit("setpoint_rejected", msg=msg_name, type_mask=f"0x{type_mask:03X}", frame=frame,
                         reason=decision.reason, mode=self.mode_name, stop=decision.stop)
        if decision.statustext:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, decision.statustext)
        if decision.stop:
            self.sim.hold()
            self._guided_target_s = None

    def _apply_target(self, t: Target) -> None:
        """Hand a NED target to the physics in ENU (links.frames is the only ENU<->NED conversion).

        The physics refuses what it cannot fly (a non-finite value): then the vehicle holds, the
        refusal is counted, and the stored target is dropped, so nothing later re-applies it."""
        if self._lockdown_since_s is not None or self._estop:
            return  # motors stopped by the kill switch: the target is kept for nothing
        try:
            self._hand_to_physics(t)
        except ValueError as exc:
            self.counters["targets_refused_by_physics"] += 1
            self.events.emit("target_refused", kind=t.kind, error=str(exc))
            if self._last_target is t:
                self._last_target = None
            self.sim.hold()
            return
        self.applied_target = t

    def _hand_to_physics(self, t: Target) -> None:
        sim = self.sim
        yaw_enu = None if t.yaw_ned_rad is None else frames.yaw_ned_to_enu(t.yaw_ned_rad)
        rate_enu = None if t.yaw_rate_ned_radps is None else frames.yaw_rate_ned_to_enu(t.yaw_rate_ned_radps)
        # the vectors as float tuples (links.frames' per-message conversions: no arrays for each setpoint)
        if t.kind == "position":
            px, py, pz = frames.ned_to_enu_xyz(*t.pos_ned_m)
            if self.flavour.is_rover:
                pz = float(sim.p_enu_m[2])
            sim.set_position_target((px, py, pz), yaw_enu)
        elif t.kind == "velocity":
            sim.set_velocity_target(frames.ned_to_enu_xyz(*t.vel_ned_mps), yaw_enu, rate_enu)
        elif t.kind == "accel":
            ax, ay, az = frames.ned_to_enu_xyz(*t.acc_ned_mps2)
            if t.z_ned_m is not None:
                sim.set_accel_target((ax, ay), z_enu_m=-t.z_ned_m)
            else:
                sim.set_accel_target((ax, ay), az_enu_mps2=az if math.isfinite(az) else None)
        elif t.kind == "body_velocity":
            f, l, u = frames.body_frd_to_flu(t.body_frd_mps)
            sim.set_body_velocity_target(float(f), float(l), float(u), rate_enu)
        elif t.kind == "heading_speed":
            assert yaw_enu is not None and t.speed_mps is not None
            v = t.speed_mps * np.array([math.cos(yaw_enu), math.sin(yaw_enu), 0.0])
            sim.set_velocity_target(v, yaw_enu, None)
        elif t.kind == "turn_rate_speed":
            assert t.speed_mps is not None
            sim.set_body_velocity_target(float(t.speed_mps), 0.0, 0.0, rate_enu)
        else:  # pragma: no cover - Target.kind is a closed set
            raise ValueError(f"unknown target kind {t.kind}")

    # =============================================================================================
    # parameters
    # =============================================================================================
    def _param_value_msg(self, index: int) -> Any:
        name = self.params.names()[index]
        value, ptype = self.params.encode(name)
        return mavlink.MAVLink_param_value_message(name.encode("ascii"), value, ptype, len(self.params), index)

    def _param_error(self, addr: Addr, src: tuple[int, int], name: bytes, index: int, code: int) -> None:
        self.counters["param_errors"] += 1
        self.send(mavlink.MAVLink_param_error_message(src[0], src[1], name[:16], index, code), addr)

    def _on_param_request_list(self, msg: Any, addr: Addr) -> None:
        """The whole list, to the requester only (a stranger's request must not flood every other
        peer); a new request from the same address restarts its list, so a flood cannot multiply it."""
        self._param_queue = [q for q in self._param_queue if q[1] != addr]
        self._param_queue.extend((i, addr) for i in range(len(self.params)))
        self.events.emit("param_list", src=[msg.get_srcSystem(), msg.get_srcComponent()], src_addr=list(addr))

    @staticmethod
    def _param_name(raw: Any) -> str:
        if isinstance(raw, bytes):
            raw = raw.decode("ascii", "replace")
        return str(raw).split("\x00", 1)[0]

    def _on_param_request_read(self, msg: Any, addr: Addr) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        name = self._param_name(msg.param_id)
        if msg.param_index >= 0:
            if msg.param_index >= len(self.params):
                self._param_error(addr, src, name.encode("ascii", "replace"), msg.param_index,
                                  mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
                return
            index = msg.param_index
        else:
            if name not in self.params:
                self._param_error(addr, src, name.encode("ascii", "replace"), -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
                return
            index = self.params.index_of(name)
        self.send(self._param_value_msg(index), addr)

    def _on_param_set(self, msg: Any, addr: Addr) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        name = self._param_name(msg.param_id)
        try:
            old = self.params.get(name)
            new = self.params.set_from_wire(name, msg.param_value, msg.param_type)
        except ParamError as exc:
            self.counters["params_rejected"] += 1
            self.events.emit("param_rejected", name=name, value=msg.param_value, type=msg.param_type,
                             reason=str(exc), src=list(src))
            self._param_error(addr, src, name.encode("ascii", "replace"), -1, exc.code)
            if name in self.params:  # PX4 and ArduPilot answer with the unchanged value
                self.send(self._param_value_msg(self.params.index_of(name)), addr)
            return
        self.events.emit("param_set", name=name, old=old, new=new, src=list(src))
        self.send(self._param_value_msg(self.params.index_of(name)))  # broadcast, as the autopilots do

    def set_param(self, name: str, value: float, source: str = "injection") -> float | int:
        """Set a parameter locally (fault injection / tests), with the same range checks as PARAM_SET;
        the new value is broadcast as PARAM_VALUE, as a GCS-side change would be."""
        old = self.params.get(name)
        new = self.params.set(name, value)
        self.events.emit("param_set", name=name, old=old, new=new, src=source)
        self.send(self._param_value_msg(self.params.index_of(name)))
        return new

    # =============================================================================================
    # small protocols: ping, timesync, mission and FTP stubs
    # =============================================================================================
    def _on_ping(self, msg: Any, addr: Addr) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            self.send(mavlink.MAVLink_ping_message(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                                   msg.get_srcComponent()), addr)
        elif msg.target_system not in (0, self.system_id):
            self.counters["rx_wrong_target"] += 1

    def _on_timesync(self, msg: Any, addr: Addr) -> None:
        if msg.tc1 == 0:
            now_ns = int((self.clock() - self.telemetry.boot_s) * 1e9)
            self.send(mavlink.MAVLink_timesync_message(now_ns, msg.ts1), addr)

    def _mission_ack(self, msg: Any, addr: Addr, result: int) -> None:
        self.send(mavlink.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(), result,
                                                      getattr(msg, "mission_type", 0)), addr)

    def _on_mission_request_list(self, msg: Any, addr: Addr) -> None:
        self.send(mavlink.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                        msg.mission_type), addr)

    def _on_mission_count(self, msg: Any, addr: Addr) -> None:
        if msg.count == 0:
            self._mission_ack(msg, addr, mavlink.MAV_MISSION_ACCEPTED)
            return
        self.statustext(mavlink.MAV_SEVERITY_WARNING, "Mission upload not supported by the emulator")
        self.events.emit("mission_refused", count=msg.count)
        self._mission_ack(msg, addr, mavlink.MAV_MISSION_DENIED)

    def _on_mission_clear_all(self, msg: Any, addr: Addr) -> None:
        self._mission_ack(msg, addr, mavlink.MAV_MISSION_ACCEPTED)

    def _on_mission_request(self, msg: Any, addr: Addr) -> None:
        self._mission_ack(msg, addr, mavlink.MAV_MISSION_INVALID_SEQUENCE)

    def _on_mission_item(self, msg: Any, addr: Addr) -> None:
        self._mission_ack(msg, addr, mavlink.MAV_MISSION_DENIED)

    FTP_ACK, FTP_NAK = 128, 129
    FTP_ERR_UNKNOWN_COMMAND, FTP_ERR_FILE_NOT_FOUND = 7, 10

    def _on_ftp(self, msg: Any, addr: Addr) -> None:
        """MAVLink FTP stub: NAK everything (MAVProxy then falls back to PARAM_REQUEST_LIST at once)."""
        payload = bytes(msg.payload)
        if len(payload) < 12:
            self.counters["rx_malformed"] += 1
            return
        seq = payload[0] | (payload[1] << 8)
        session, opcode = payload[2], payload[3]
        if opcode in (self.FTP_ACK, self.FTP_NAK):
            return
        reply = bytearray(251)
        reply[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        reply[2] = session
        reply[5] = opcode
        if opcode in (1, 2):  # TerminateSession, ResetSessions: nothing to reset
            reply[3], reply[4] = self.FTP_ACK, 0
        else:
            error = self.FTP_ERR_FILE_NOT_FOUND if opcode in (3, 4, 6, 7, 13, 14, 15) else self.FTP_ERR_UNKNOWN_COMMAND
            reply[3], reply[4], reply[12] = self.FTP_NAK, 1, error
        self.counters["ftp_naks"] += 1
        self.send(mavlink.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                                 list(reply)), addr)

    def _on_request_data_stream(self, msg: Any, addr: Addr) -> None:
        self.counters["request_data_stream"] += 1  # ArduPilot-era stream control: keep streaming as configured

    # =============================================================================================
    # the pilot: RC mode switch, kill switch (sitl.rc) and their in-process injection
    # =============================================================================================
    def _on_rc_channels_override(self, msg: Any, addr: Addr) -> None:
        values = [getattr(msg, f"chan{i}_raw", 65535) for i in range(1, 19)]
        self.rc.override(values, self.clock())

    def inject_rc_mode(self, mode_name: str) -> int:
        """Fault injection: the pilot flips the mode switch to the slot of ``mode_name`` and holds it
        there. If no slot selects that mode, the pilot's radio setup is made first (the mode channel
        assigned and slot 6 set to the mode, as a parameter change). Returns the PWM held."""
        rc = self.autopilot.rc
        if rc is None:
            raise ValueError(f"{self.autopilot} has no RC mode switch")
        mode = self.autopilot.mode(mode_name)
        params = self._param_table()
        if int(params.get(rc.mode_channel_param, 0)) <= 0:
            self.set_param(rc.mode_channel_param, 5)
        channel = int(self.params.get(rc.mode_channel_param))
        held = rc.slot_of(self.rc.pwm[channel]) if channel in self.rc.pwm else None
        slot = self.rc.slot_for_mode(mode.name, self._param_table())
        if slot is None or slot == held:
            slot = next(k for k in (6, 5, 4, 3, 2, 1) if k != held)
            if rc.slot_value_modes is not None:
                value = next(k for k, v in rc.slot_value_modes.items() if v == mode.name)
            else:
                value = mode.custom_mode
            self.set_param(rc.slot_params[slot - 1], value)
        channel = int(self.params.get(rc.mode_channel_param))
        if channel not in self.rc.pwm:  # the radio was on, the switch in another slot (already acted on)
            self.rc.assume_mode_switch_at(1 if slot != 1 else 2)
        pwm = rc.slot_pwm(slot)
        self.rc.hold(channel, pwm)
        self.events.emit("rc_injected", what="mode_switch", mode=mode.gcs_name, channel=channel, pwm=pwm)
        self._rc_tick(self.clock())
        return pwm

    def inject_kill_switch(self, engaged: bool = True) -> None:
        """Fault injection: the pilot's kill switch (PX4 RC_MAP_KILL_SW; ArduPilot a channel with
        RCn_OPTION 31, motor emergency stop), assigned to channel 7 first if none is."""
        rc = self.autopilot.rc
        if rc is None:
            raise ValueError(f"{self.autopilot} has no RC kill switch")
        channel = self.rc._kill_channel(rc, self._param_table())
        if channel is None:
            channel = 7
            self.set_param(rc.kill_channel_param or f"RC{channel}_OPTION",
                           channel if rc.kill_channel_param else rc.estop_option)  # type: ignore[arg-type]
        self.rc.hold(channel, 2000 if engaged else 1000)
        self.events.emit("rc_injected", what="kill_switch", engaged=engaged, channel=channel)
        self._rc_tick(self.clock())

    def inject_rc_disarm(self) -> None:
        """Fault injection, ArduPilot: the pilot's arm/disarm switch (RCn_OPTION 153) to low."""
        rc = self.autopilot.rc
        if rc is None or rc.arm_disarm_option is None:
            raise ValueError(f"{self.autopilot} has no RC arm/disarm switch option")
        channel = self.rc._option_channel(rc.arm_disarm_option, self._param_table())
        if channel is None:
            channel = 8 if int(self._param(rc.mode_channel_param, 0)) != 8 else 9
            self.set_param(f"RC{channel}_OPTION", rc.arm_disarm_option)
            self.rc.hold(channel, 2000)  # the switch was up (armed) before the pilot moves it
            self._rc_tick(self.clock())
        self.rc.hold(channel, 1000)
        self.events.emit("rc_injected", what="arm_disarm_switch", engaged=False, channel=channel)
        self._rc_tick(self.clock())

    def release_rc(self) -> None:
        """Fault injection: the pilot lets go of every injected channel (the switches stay where they are)."""
        self.rc.release()
        self.events.emit("rc_released")

    def inject_geofence_breach(self) -> None:
        """Fault injection: the vehicle crossed the autopilot's own fence (whatever its geometry)."""
        self._fence_breach("injected")

    def _rc_tick(self, now: float) -> None:
        if not self.rc.pwm:
            return  # no transmitter: nothing to read (the common case, kept cheap)
        for ev in self.rc.poll(now, self._param_table()):
            if ev[0] == "mode":
                mode = self.autopilot.mode(ev[1])
                if mode == self.mode:
                    continue
                self.counters["rc_mode_switches"] += 1
                result = self._rc_request_mode(mode)
                self.events.emit("rc_mode_switch", mode=mode.gcs_name, slot=ev[2],
                                 result=mavlink.enums["MAV_RESULT"][result].name)
            elif ev[0] == "kill":
                self._kill_switch(bool(ev[1]))
            elif ev[0] == "arm_switch":
                if not ev[1] and self._armed:
                    self._disarm("rc_switch", self.autopilot.disarm_statustext.format(reason="RC switch"))

    def _rc_request_mode(self, mode: Mode) -> int:
        """A mode switch change: the firmware's entry checks apply as for a GCS request."""
        refused = self.autopilot.refused_result
        if mode.role in ("unavailable", "mission") or (self.flavour.is_rover and mode.role in ("takeoff", "land")):
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"RC mode switch: {mode.gcs_name} not available")
            return refused
        if mode.role == "offboard" and self.autopilot.offboard_loss is not None:
            age = self.offboard_stream_age_s()
            if age is None or age > self._param(self.autopilot.offboard_loss.timeout_param, 1.0):
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        self.set_mode(mode, "rc_switch", announce=f"RC mode switch: {mode.gcs_name}")
        return mavlink.MAV_RESULT_ACCEPTED

    def _kill_switch(self, engaged: bool) -> None:
        rc = self.autopilot.rc
        assert rc is not None
        on_text, off_text = rc.kill_texts
        self._kill_engaged = engaged
        if engaged:
            self.counters["kill_switch"] += 1
            self.events.emit("kill_switch", engaged=True, armed=self._armed)
            if rc.kill_channel_param is not None:  # PX4: lockdown, disarm after COM_KILL_DISARM
                if self._armed:
                    self._lockdown_since_s = self.clock()
                    self.sim.disarm()  # motors off; the autopilot stays armed
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, on_text)
            else:  # ArduPilot motor emergency stop: motors off; Copter disarms after DISARM_DELAY / 2
                self._estop = True
                self._estop_since_s = self.clock()
                if self._armed:
                    self.sim.disarm()
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Motor emergency stop")
            self._heartbeat_on_change()
        else:
            self.events.emit("kill_switch", engaged=False, armed=self._armed)
            if self._lockdown_since_s is not None:
                self._lockdown_since_s = None
                if self._armed:
                    self.sim.arm()
                    self.sim.hold()
            if self._estop:
                self._estop = False
                if self._armed:
                    self.sim.arm()
                    self.sim.hold()
            if off_text:
                self.statustext(mavlink.MAV_SEVERITY_INFO, off_text)

    # =============================================================================================
    # geofence (the autopilot's own: a cylinder around home)
    # =============================================================================================
    def _fence_enabled(self) -> tuple[float, float] | None:
        """(radius, max altitude above home) of the active fence, 0 = that limit off; None: no fence.
        Derived from the parameters once per change of them."""
        if self._fence_cfg[0] != self.params.version:
            self._fence_cfg = (self.params.version, self._fence_config())
        return self._fence_cfg[1]

    def _fence_config(self) -> tuple[float, float] | None:
        gf = self.autopilot.geofence
        if gf is None:
            return None
        if gf.enable_param is not None and int(self._param(gf.enable_param, 0)) != 1:
            return None
        radius = self._param(gf.radius_param, 0.0)
        alt = self._param(gf.alt_param, 0.0)
        if gf.enable_param is not None:
            ftype = int(self._param("FENCE_TYPE", 3))
            radius = radius if ftype & 2 else 0.0
            alt = alt if ftype & 1 and not self.flavour.is_rover else 0.0
        if radius <= 0.0 and alt <= 0.0:
            return None
        return radius, alt

    def _outside_fence(self, n: float, e: float, d: float) -> bool:
        fence = self._fence_enabled()
        if fence is None:
            return False
        radius, alt = fence
        hn, he, hd = self.home_ned_m
        return (radius > 0.0 and math.hypot(n - hn, e - he) > radius) or (alt > 0.0 and hd - d > alt)

    def _fence_allows(self, t: Target) -> bool:
        """ArduCopter refuses a GUIDED position target outside an enabled fence
        (mode_guided.cpp, check_destination_within_fence); PX4 takes it and breaches."""
        if t.kind != "position" or t.pos_ned_m is None or self.flavour.fence_checks_destination is False:
            return True
        return not self._outside_fence(*t.pos_ned_m)

    def _fence_tick(self) -> None:
        if self._fence_enabled() is None:
            self._fence_breached = False
            return
        st = self._truth_local()
        outside = self._outside_fence(*st.pos_ned_m)
        if outside and not self._fence_breached and self._armed and not (self._on_ground() and not self.flavour.is_rover):
            self._fence_breach("position")
        elif not outside and self._fence_breached:
            self._fence_breached = False
            self.events.emit("fence_cleared")

    def _fence_breach(self, cause: str) -> None:
        gf = self.autopilot.geofence
        if gf is None:
            raise ValueError(f"{self.autopilot} has no geofence")
        self._fence_breached = True
        action = int(self._param(gf.action_param, 0))
        target = gf.actions.get(action)
        if self.flavour.is_rover and target == "LAND":
            target = self.autopilot.hold_mode_name
        self.counters["fence_breaches"] += 1
        self.events.emit("failsafe", cause="geofence", trigger=cause, action_param=action, action=target)
        if target is None:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, gf.statustext)
            self._heartbeat_on_change()
            return
        if target == "":
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, gf.statustext)
            if self._armed:
                self._disarm("fence_terminate", self.autopilot.disarm_statustext.format(reason="geofence"))
            return
        mode = self.autopilot.mode(target)
        if mode != self.mode:
            self.set_mode(mode, "failsafe_geofence", announce=f"{gf.statustext}: {mode.gcs_name}")
        else:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, gf.statustext)

    # =============================================================================================
    # tick: timers, failsafes, telemetry
    # =============================================================================================
    def tick(self, now: float) -> None:
        """After each physics step: the pilot's switches, the autopilot timers, due telemetry and the
        parameter list. Never raises: each part's failure is counted and the others still run.

        Called for every vehicle after every physics step (200 Hz x the fleet), so a part with nothing to
        do is not called: no transmitter (RC), no telemetry due before the streamer's next deadline, no
        parameter queued."""
        if self.rc.pwm:
            try:
                self._rc_tick(now)
            except Exception as exc:  # noqa: BLE001 - counted and logged; the vehicle goes on
                self._tick_failed("_rc_tick", exc)
        try:
            self._timers(now)
        except Exception as exc:  # noqa: BLE001
            self._tick_failed("_timers", exc)
        if now >= self.telemetry._next_due:
            try:
                self._telemetry_tick(now)
            except Exception as exc:  # noqa: BLE001
                self._tick_failed("_telemetry_tick", exc)
        if self._param_queue:
            try:
                self._params_tick(now)
            except Exception as exc:  # noqa: BLE001
                self._tick_failed("_params_tick", exc)

    def _tick_failed(self, part: str, exc: Exception) -> None:
        self.counters["tick_errors"] += 1
        self._on_internal_error(f"tick {part}", exc)

    def _telemetry_tick(self, now: float) -> None:
        self.telemetry.tick(now, self.endpoint.destinations)

    def _timers(self, now: float) -> None:
        sim = self.sim
        ap = self.autopilot
        on_ground = self._on_ground()
        if on_ground:
            if self._on_ground_since_s is None:
                self._on_ground_since_s = now
        else:
            self._on_ground_since_s = None
        if self._armed and sim.landed_state == "in_air":
            self._airborne_since_arm = True
        role = self.mode.role

        # takeoff completion (PX4: TAKEOFF -> Hold)
        if self._takeoff_alt_m is not None and sim.landed_state == "in_air" \
                and self._up_above_home_m() >= self._takeoff_alt_m - TAKEOFF_REACHED_TOL_M:
            alt = self._takeoff_alt_m
            self._takeoff_alt_m = None
            self.events.emit("takeoff_complete", altitude_m=alt)
            if role == "takeoff":
                self.set_mode(ap.hold_mode, "takeoff_complete", apply=False)

        # offboard setpoint loss (PX4) / guided target timeout (ArduPilot)
        if role == "offboard" and ap.offboard_loss is not None:
            age = self.offboard_stream_age_s()
            loss_t = self._param(ap.offboard_loss.timeout_param, 1.0)
            if age is None or age > loss_t:
                self._offboard_failsafe(age, loss_t)
        elif role == "offboard" and ap.guided_timeout is not None and self._guided_target_s is not None \
                and self._guided_expires and not self._guided_expired:
            gt = ap.guided_timeout
            timeout = self._param(gt.timeout_param, gt.fixed_timeout_s or 3.0)
            age = now - self._guided_target_s
            if age > timeout:
                self._guided_expired = True
                self.sim.hold()
                self.counters["guided_timeouts"] += 1
                self.events.emit("guided_timeout", target_age_s=age, timeout_s=timeout)

        # RTL progress
        if role == "rtl" and self._rtl_alt_m is not None and not self._rtl_landing:
            p_ned = frames.enu_to_ned(np.asarray(sim.p_enu_m, float))
            dist = math.hypot(p_ned[0] - self.home_ned_m[0], p_ned[1] - self.home_ned_m[1])
            if dist < RTL_ARRIVE_TOL_M:
                self._rtl_landing = True
                self.events.emit("rtl_arrived")
                if self.flavour.is_rover:
                    self.sim.hold()
                else:
                    self.sim.land()

        self._kill_timers(now)
        self._fence_tick()
        self._auto_disarm(now, on_ground)

    def _kill_timers(self, now: float) -> None:
        rc = self.autopilot.rc
        if self._lockdown_since_s is not None and rc is not None:
            delay = self._param(rc.kill_disarm_param, 5.0)
            if now - self._lockdown_since_s > delay:
                self._disarm("kill_switch", self.autopilot.disarm_statustext.format(reason="kill-switch"))
        if self._estop and self._armed and self.autopilot.auto_disarm is not None:
            delay = self._param(self.autopilot.auto_disarm.delay_param, 10.0) / 2.0
            if delay > 0 and now - self._estop_since_s > delay:
                self._disarm("estop", self.autopilot.disarm_statustext)

    def _auto_disarm(self, now: float, on_ground: bool) -> None:
        """The description's auto-disarm rule (multicopters; a rover's land detector never disarms it)."""
        rule = self.autopilot.auto_disarm
        sim = self.sim
        if rule is None or not self._armed or not on_ground or sim.landed_state != "on_ground" \
                or self._takeoff_alt_m is not None or self._armed_at_s is None or self._lockdown_since_s is not None:
            return
        ground_s = now - (self._on_ground_since_s or now)
        text = self.autopilot.disarm_statustext
        if rule.after_landing_param is not None and self._airborne_since_arm:
            delay = self._param(rule.after_landing_param, 2.0)
            if delay > 0 and ground_s > delay:
                self._disarm("auto_land", text.format(reason="landing"))
            return
        if rule.preflight_param is not None and not self._airborne_since_arm:
            delay = self._param(rule.preflight_param, 10.0)
            if delay > 0 and now - self._armed_at_s > delay:
                self._disarm("auto_preflight", text.format(reason="auto preflight disarming"))
            return
        if rule.land_mode_disarms and self.mode.role == "land" and self._airborne_since_arm:
            self._disarm("auto_land", text)  # ArduCopter LAND disarms at touchdown
            return
        if rule.delay_param is not None:
            delay = self._param(rule.delay_param, 10.0)
            since = max(self._armed_at_s, self._on_ground_since_s or now)
            if delay > 0 and now - since > delay:
                self._disarm("auto_disarm_delay", text)

    def _offboard_failsafe(self, age: float | None, loss_t: float) -> None:
        loss = self.autopilot.offboard_loss
        assert loss is not None
        action = int(self._param(loss.action_param, 5))
        name = loss.actions.get(action, self.autopilot.hold_mode_name)
        if (self.flavour.is_rover and name == "LAND") or (not self._armed and name in ("LAND", "RTL")):
            name = self.autopilot.hold_mode_name
        mode = self.autopilot.mode(name)
        self.counters["failsafes"] += 1
        self.events.emit("failsafe", cause="offboard_loss", setpoint_age_s=age, com_of_loss_t=loss_t,
                         com_obl_rc_act=action, action=mode.gcs_name)
        self.set_mode(mode, "failsafe_offboard_loss", announce=loss.statustext)

    def _params_tick(self, now: float) -> None:
        for _ in range(min(PARAMS_PER_TICK, len(self._param_queue))):
            index, addr = self._param_queue.pop(0)
            self.send(self._param_value_msg(index), addr)

    def _heartbeat_on_change(self) -> None:
        """An out-of-band HEARTBEAT after an arm or mode change (``hb_on_change``; real PX4 waits for
        the next periodic one, which is what ``--no-hb-on-change`` emulates)."""
        if self.spec.hb_on_change:
            self._send_heartbeat_now()

    def _greet_peer(self, addr: Addr) -> None:
        """A HEARTBEAT at once to a ground station heard for the first time (with ``hb_on_change``): it learns
        the vehicle now, not at the next 1 Hz HEARTBEAT (real PX4 and ArduPilot wait for the periodic one,
        which ``--no-hb-on-change`` emulates). The periodic schedule is unchanged."""
        self.send(self.telemetry.heartbeat(), addr)

    def _send_heartbeat_now(self) -> None:
        self.send(self.telemetry.heartbeat())
        self.telemetry.heartbeat_sent_now()
