"""The MAVLink side of one emulated vehicle: the autopilot's protocol state machine.

`EmulatedVehicle` owns one `MavlinkEndpoint`, one `Flavour` (PX4 / ArduCopter / ArduRover), one
`ParamStore` and one physics object (`sitl.vehicle.SimVehicle`, ENU/SI, knows nothing of MAVLink).
It answers commands (COMMAND_LONG / COMMAND_INT, ACK to the sender's ids, idempotent so MAVSDK's
retries are harmless), validates setpoints by the flavour's rules and converts them NED -> ENU
with `links.frames`, runs the autopilot timers (PX4 offboard loss COM_OF_LOSS_T -> COM_OBL_RC_ACT,
ArduPilot GUID_TIMEOUT, auto-disarm), and streams telemetry at the SET_MESSAGE_INTERVAL rates.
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
from sitl.endpoint import COMPONENT_ID, Addr, MavlinkEndpoint
from sitl.events import EventSink, VehicleEvents
from sitl.flavours import (
    ArduRoverFlavour,
    Decision,
    LocalState,
    Mode,
    PX4Flavour,
    SetpointInput,
    StreamDefaults,
    Target,
    make_flavour,
)
from sitl.params import ParamError, ParamStore

EARTH_RADIUS_M = 6378137.0
ACK_RESULT_NAMES = {v.name: k for k, v in mavlink.enums["MAV_RESULT"].items()}
FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM p2: force (disarm in flight / arm without checks)
TAKEOFF_REACHED_TOL_M = 0.15
RTL_ARRIVE_TOL_M = 0.5
PARAMS_PER_TICK = 10
STATUSTEXT_REPEAT_S = 0.5  # the same text at most twice a second (MAVSDK re-sends setpoints at 20 Hz)
DUPLICATE_WINDOW_S = 1.0
MAX_STREAM_HZ = 200.0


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
    hb_on_change: bool = True  # extra HEARTBEAT on arm/mode change (MAVLINK.md A.2; real PX4 does not)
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
        self.counters: Counter[str] = Counter()
        self.events = VehicleEvents(sink, self.system_id, self.name, self.counters, clock)
        self.params = ParamStore(self.flavour.param_defs(self.system_id), self.flavour.encoding,
                                 dict(spec.params))
        self.endpoint = MavlinkEndpoint(self.system_id, self._on_message, self.counters,
                                        signing_key=spec.signing_key, on_error=self._on_internal_error,
                                        on_reject=self._on_signature_reject, clock=clock)
        self.boot_s = clock()
        self.mode: Mode = self.flavour.mode(self.flavour.initial_mode_name)
        # streams: msg id -> [interval_s or None, next due]
        defaults = StreamDefaults().rates_hz
        self._default_rates = dict(defaults)
        self._default_rates.update({int(k): float(v) for k, v in spec.stream_rates_hz.items()})
        self._streams: dict[int, list[float | None]] = {}
        for msg_id, hz in self._default_rates.items():
            self._set_stream(msg_id, 1.0 / hz if hz > 0 else None)
        self._builders: dict[int, Callable[[], Any]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._msg_heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._msg_sys_status,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._msg_gps_raw_int,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._msg_attitude,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._msg_attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._msg_local_position_ned,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._msg_global_position_int,
            mavlink.MAVLINK_MSG_ID_VFR_HUD: self._msg_vfr_hud,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._msg_battery_status,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._msg_home_position,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._msg_extended_sys_state,
            mavlink.MAVLINK_MSG_ID_ODOMETRY: self._msg_odometry,
            mavlink.MAVLINK_MSG_ID_ALTITUDE: self._msg_altitude,
            mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: self._msg_system_time,
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self._msg_position_target_local_ned,
        }
        self._on_request_only: dict[int, Callable[[], Any]] = {
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._msg_autopilot_version,
            mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._msg_gps_global_origin,
        }
        # autopilot state
        p0 = np.asarray(spec.p_enu_m, float)
        self.home_ned_m = tuple(float(v) for v in frames.enu_to_ned(p0))
        self._last_setpoint_s: float | None = None  # PX4 offboard stream: last valid setpoint
        self._last_target: Target | None = None
        self._applied_target: Target | None = None  # what the physics was last given (POSITION_TARGET feedback)
        self._guided_target_s: float | None = None  # ArduPilot: last accepted target and whether it expires
        self._guided_expires = False
        self._guided_expired = False
        self._armed_at_s: float | None = None
        self._airborne_since_arm = False
        self._on_ground_since_s: float | None = None
        self._takeoff_alt_m: float | None = None  # active takeoff (PX4 TAKEOFF mode / ArduCopter GUIDED)
        self._rtl_alt_m: float | None = None
        self._rtl_landing = False
        self._param_queue: list[int] = []
        self._last_cmd: tuple[Any, float] | None = None
        self._statustext_last: dict[str, float] = {}
        self._sample: Any = None
        self._prev_att: tuple[float, float, float] | None = None
        self._rates_frd = (0.0, 0.0, 0.0)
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
            "RC_CHANNELS_OVERRIDE": self._on_ignored,
        }

    # =============================================================================================
    # lifecycle and addressing
    # =============================================================================================
    async def open(self) -> None:
        spec = self.spec
        self.events.emit("boot", kind=spec.kind, autopilot=spec.autopilot, mode=self.mode.name,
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
        return self.mode.name

    @property
    def armed(self) -> bool:
        return bool(self.sim.armed)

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

    def _time_boot_ms(self) -> int:
        return int((self.clock() - self.boot_s) * 1000.0) & 0xFFFFFFFF

    def _time_usec(self) -> int:
        return int((self.clock() - self.boot_s) * 1e6)

    # =============================================================================================
    # state helpers
    # =============================================================================================
    def _truth_local(self) -> LocalState:
        p_ned = frames.enu_to_ned(np.asarray(self.sim.p_enu_m, float))
        return LocalState((float(p_ned[0]), float(p_ned[1]), float(p_ned[2])),
                          frames.yaw_enu_to_ned(float(self.sim.yaw_enu_rad)))

    def _up_above_home_m(self) -> float:
        return float(self.sim.p_enu_m[2]) + self.home_ned_m[2]

    def _on_ground(self) -> bool:
        return bool(self.sim.on_ground)

    def _param(self, name: str, default: float) -> float:
        return float(self.params.get(name)) if name in self.params else default

    def _ned_to_geo(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        lat0 = math.radians(self.spec.home_lat_deg)
        lat = self.spec.home_lat_deg + math.degrees(n / EARTH_RADIUS_M)
        lon = self.spec.home_lon_deg + math.degrees(e / (EARTH_RADIUS_M * math.cos(lat0)))
        return lat, lon, self.spec.home_alt_m - d

    def _geo_to_ned(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        lat0 = math.radians(self.spec.home_lat_deg)
        n = math.radians(lat_deg - self.spec.home_lat_deg) * EARTH_RADIUS_M
        e = math.radians(lon_deg - self.spec.home_lon_deg) * EARTH_RADIUS_M * math.cos(lat0)
        return n, e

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
        now = self.clock()
        key = (cmd.src, cmd.command, tuple(struct_bits(v) for v in cmd.p), cmd.via)
        repeat = self._last_cmd is not None and self._last_cmd[0] == key and now - self._last_cmd[1] < DUPLICATE_WINDOW_S
        self._last_cmd = (key, now)
        if repeat:
            self.counters["commands_repeated"] += 1
        handler = self._commands().get(cmd.command)
        after: list[Callable[[], None]] = []
        if handler is None:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        else:
            out = handler(cmd)
            result, after = (out if isinstance(out, tuple) else (out, []))
        self.send(mavlink.MAVLink_command_ack_message(cmd.command, result, 0, 0, cmd.src[0], cmd.src[1]), cmd.addr)
        self.counters["commands"] += 1
        if result != mavlink.MAV_RESULT_ACCEPTED:
            self.counters["commands_not_accepted"] += 1
        self.events.emit("command", command=cmd.command, name=cmd.name, via=cmd.via, params=list(cmd.p),
                         frame=cmd.frame, src=list(cmd.src), result=mavlink.enums["MAV_RESULT"][result].name,
                         repeat=repeat)
        for fn in after:
            fn()

    def _commands(self) -> dict[int, Callable[[Command], Any]]:
        return {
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

    def _cmd_arm_disarm(self, cmd: Command) -> int:
        p1, p2 = cmd.p[0], cmd.p[1]
        force = math.isfinite(p2) and int(p2) == FORCE_MAGIC
        if p1 == 1.0:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if not self.mode.allows_arming and not force:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, self._arming_denied_text())
                return mavlink.MAV_RESULT_DENIED if self.flavour.autopilot_name == "px4" else mavlink.MAV_RESULT_FAILED
            self._arm("command" if not force else "command_force")
            return mavlink.MAV_RESULT_ACCEPTED
        if p1 == 0.0:
            if not self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if not self.flavour.is_rover and not self._on_ground() and not force:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                return mavlink.MAV_RESULT_DENIED if self.flavour.autopilot_name == "px4" else mavlink.MAV_RESULT_FAILED
            self._disarm("force" if force else "command")
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_DENIED

    def _arming_denied_text(self) -> str:
        if self.flavour.autopilot_name == "px4":
            return f"Arming denied: switch to a mode that allows arming (not {self.mode.name})"
        return f"Arm: Mode not armable ({self.mode.name})"

    def _cmd_do_set_mode(self, cmd: Command) -> int:
        mode = self.flavour.mode_from_command(cmd.p[0], cmd.p[1], cmd.p[2])
        if mode is None:
            if self.flavour.autopilot_name == "ardupilot" and not (math.isfinite(cmd.p[0]) and int(cmd.p[0]) & 1):
                return mavlink.MAV_RESULT_UNSUPPORTED
            return mavlink.MAV_RESULT_DENIED if self.flavour.autopilot_name == "px4" else mavlink.MAV_RESULT_FAILED
        return self.request_mode(mode, "command")

    def _on_set_mode(self, msg: Any, addr: Addr) -> None:
        if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            mode = self.flavour.mode_from_custom(msg.custom_mode)
            result = self.request_mode(mode, "SET_MODE") if mode is not None else mavlink.MAV_RESULT_FAILED
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self.send(mavlink.MAVLink_command_ack_message(self.flavour.set_mode_ack_command, result, 0, 0,
                                                      msg.get_srcSystem(), msg.get_srcComponent()), addr)
        self.events.emit("command", command=mavlink.MAVLINK_MSG_ID_SET_MODE, name="SET_MODE",
                         via="SET_MODE", params=[msg.base_mode, msg.custom_mode],
                         src=[msg.get_srcSystem(), msg.get_srcComponent()],
                         result=mavlink.enums["MAV_RESULT"][result].name, repeat=False)

    def request_mode(self, mode: Mode, source: str) -> int:
        """Mode change with the firmware's entry checks; returns the MAV_RESULT."""
        px4 = self.flavour.autopilot_name == "px4"
        refused = mavlink.MAV_RESULT_DENIED if px4 else mavlink.MAV_RESULT_FAILED
        if mode == self.mode:
            return mavlink.MAV_RESULT_ACCEPTED  # idempotent: MAVSDK retries must not re-trigger anything
        if mode.behaviour == "unavailable":
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Mode {mode.name} not available in the emulator")
            return refused
        if mode.behaviour == "mission":
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Mode change denied: no valid mission")
            return refused
        if self.flavour.is_rover and mode.behaviour in ("takeoff", "land"):
            return refused
        if px4 and mode.behaviour == "offboard":
            age = self.offboard_stream_age_s()
            if age is None or age > float(self.params["COM_OF_LOSS_T"]):
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                self.events.emit("mode_refused", mode=mode.name, reason="no offboard setpoint stream",
                                 setpoint_age_s=age)
                self.counters["offboard_refused"] += 1
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        # PX4 TAKEOFF may be selected disarmed on the ground: arming then starts the climb (see _arm)
        self.set_mode(mode, source)
        return mavlink.MAV_RESULT_ACCEPTED

    def set_mode(self, mode: Mode, reason: str, apply: bool = True) -> None:
        """Enter a mode unconditionally (checks are done by `request_mode` / the failsafes).

        ``apply=False`` changes only the reported mode (PX4 TAKEOFF -> Hold: the physics already
        holds at the takeoff point).
        """
        old = self.mode
        self.mode = mode
        self._rtl_alt_m = None
        self._rtl_landing = False
        if old.behaviour == "takeoff" and mode.behaviour != "takeoff":
            self._takeoff_alt_m = None
        b = mode.behaviour if apply else "none"
        if b in ("hold", "manual"):
            self.sim.hold()
        elif b == "offboard":
            self._guided_target_s = None
            self._guided_expired = False
            if self.flavour.autopilot_name == "px4" and self._last_target is not None:
                self._apply_target(self._last_target)
            else:
                self.sim.hold()
            if self.flavour.autopilot_name == "ardupilot":
                self._takeoff_alt_m = None
        elif b == "takeoff":
            if self.armed:
                self._start_px4_takeoff(float(self.params["MIS_TAKEOFF_ALT"]))
        elif b == "land":
            self._takeoff_alt_m = None
            self.sim.land()
        elif b == "rtl":
            self._takeoff_alt_m = None
            self._start_rtl()
        self.counters["mode_changes"] += 1
        self.events.emit("mode_change", old=old.name, new=mode.name, reason=reason)
        self._heartbeat_on_change()

    def _arm(self, reason: str) -> None:
        self.sim.arm()
        self._armed_at_s = self.clock()
        self._airborne_since_arm = False
        self._on_ground_since_s = self.clock() if self._on_ground() else None
        self.events.emit("armed", reason=reason, mode=self.mode.name)
        if self.mode.behaviour == "takeoff":
            self._start_px4_takeoff(float(self.params["MIS_TAKEOFF_ALT"]))
        elif self.mode.behaviour == "offboard" and self.flavour.autopilot_name == "px4" and self._last_target is not None:
            self._apply_target(self._last_target)
        elif self.flavour.is_rover:
            self.sim.hold()
        # a quad on the ground idles after arming (SimVehicle.arm) until a takeoff or a climbing setpoint
        self._heartbeat_on_change()

    def _disarm(self, reason: str) -> None:
        self.sim.disarm()
        self._armed_at_s = None
        self._takeoff_alt_m = None
        self.counters["disarms_" + reason] += 1
        self.events.emit("disarmed", reason=reason, mode=self.mode.name)
        if reason.startswith("auto"):
            self.statustext(mavlink.MAV_SEVERITY_INFO, "Disarmed by auto disarm" if self.flavour.autopilot_name == "px4"
                            else "Disarming motors")
        self._heartbeat_on_change()

    def _start_px4_takeoff(self, alt_m: float) -> None:
        self._takeoff_alt_m = alt_m
        self.sim.takeoff(alt_m)
        self.events.emit("takeoff_started", altitude_m=alt_m)

    def _cmd_takeoff(self, cmd: Command) -> int:
        if self.flavour.is_rover:
            return mavlink.MAV_RESULT_UNSUPPORTED
        p7 = cmd.p[6]
        if self.flavour.autopilot_name == "px4":
            if not self.armed:
                self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
                return mavlink.MAV_RESULT_DENIED
            default = float(self.params["MIS_TAKEOFF_ALT"])
            home_amsl = self.spec.home_alt_m - self.home_ned_m[2]
            # p7 is AMSL; NaN (MAVSDK) or anything below home + 1 m means MIS_TAKEOFF_ALT (an assumption, pitfall 7)
            alt = default if _nan(p7) or p7 - home_amsl < 1.0 else p7 - home_amsl
            if self.mode.behaviour == "takeoff" and self._takeoff_alt_m is not None and abs(self._takeoff_alt_m - alt) < 1e-6:
                return mavlink.MAV_RESULT_ACCEPTED
            if self.mode.behaviour != "takeoff":
                self.set_mode(self.flavour.mode("TAKEOFF"), "takeoff_command", apply=False)
            self._start_px4_takeoff(alt)
            return mavlink.MAV_RESULT_ACCEPTED
        # ArduCopter: armed, in GUIDED, landed, and the target above the current altitude
        alt = p7
        if self.mode.behaviour != "offboard" or not self.armed or _nan(alt) or alt <= 0.0:
            return mavlink.MAV_RESULT_FAILED
        if self._takeoff_alt_m is not None:
            return mavlink.MAV_RESULT_ACCEPTED if abs(self._takeoff_alt_m - alt) < 1e-6 else mavlink.MAV_RESULT_FAILED
        if not self._on_ground() or alt <= self._up_above_home_m():
            return mavlink.MAV_RESULT_FAILED
        self._takeoff_alt_m = float(alt)
        self._guided_target_s = None
        self.sim.takeoff(float(alt))
        self.events.emit("takeoff_started", altitude_m=float(alt))
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_land(self, cmd: Command) -> int:
        if self.flavour.land_mode_name is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        mode = self.flavour.mode(self.flavour.land_mode_name)
        if self.mode != mode:
            self.set_mode(mode, "land_command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, cmd: Command) -> int:
        return self.request_mode(self.flavour.mode(self.flavour.rtl_mode_name), "rtl_command")

    def _start_rtl(self) -> None:
        if self.flavour.is_rover:
            self._rtl_alt_m = 0.0
        elif self.flavour.autopilot_name == "px4":
            self._rtl_alt_m = max(self._up_above_home_m(), float(self.params["RTL_RETURN_ALT"]))
        else:
            self._rtl_alt_m = max(self._up_above_home_m(), float(self.params["RTL_ALT"]) / 100.0)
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
        else:
            n, e = self._geo_to_ned(lat, lon)
        if _nan(z):
            d = st.pos_ned_m[2]
        elif frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            d = self.home_ned_m[2] - z
        else:
            d = -(z - self.spec.home_alt_m)
        if self.flavour.is_rover:
            d = 0.0
        target = Target("position", pos_ned_m=(n, e, d), yaw_ned_rad=None if _nan(yaw) else yaw, expires=False)
        if self.flavour.autopilot_name == "px4":
            if not self.armed:
                return mavlink.MAV_RESULT_DENIED
            hold = self.flavour.mode(self.flavour.hold_mode_name)
            if self.mode != hold:
                self.set_mode(hold, "reposition")
            self._apply_target(target)
            return mavlink.MAV_RESULT_ACCEPTED
        if self.mode.behaviour != "offboard":
            if not (math.isfinite(flags) and int(flags) & 1):
                return mavlink.MAV_RESULT_FAILED
            self.set_mode(self.flavour.mode(self.flavour.offboard_mode_name), "reposition")
        self._apply_target(target)
        self._guided_target_s = self.clock()
        self._guided_expires = False
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_set_message_interval(self, cmd: Command) -> int:
        msg_id, interval_us = cmd.p[0], cmd.p[1]
        if _nan(msg_id) or msg_id != int(msg_id) or _nan(interval_us):
            return mavlink.MAV_RESULT_DENIED
        msg_id = int(msg_id)
        if msg_id not in self._builders:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if interval_us == 0:
            hz = self._default_rates.get(msg_id, 0.0)
            interval = 1.0 / hz if hz > 0 else None
        elif interval_us < 0:
            interval = None
        else:
            interval = max(interval_us * 1e-6, 1.0 / MAX_STREAM_HZ)
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT and (interval is None or interval > 1.0):
            return mavlink.MAV_RESULT_DENIED  # the heartbeat never goes below 1 Hz: clients time out after 3 s
        self._set_stream(msg_id, interval)
        return mavlink.MAV_RESULT_ACCEPTED

    def _set_stream(self, msg_id: int, interval_s: float | None) -> None:
        self._streams[msg_id] = [interval_s, self.clock()]

    def stream_interval_s(self, msg_id: int) -> float | None:
        entry = self._streams.get(msg_id)
        return None if entry is None else entry[0]

    def _cmd_request_message(self, cmd: Command) -> Any:
        msg_id = cmd.p[0]
        if _nan(msg_id) or msg_id != int(msg_id):
            return mavlink.MAV_RESULT_DENIED
        builder = self._builders.get(int(msg_id)) or self._on_request_only.get(int(msg_id))
        if builder is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        addr = cmd.addr
        return mavlink.MAV_RESULT_ACCEPTED, [lambda: self.send(builder(), addr)]

    def _cmd_request_autopilot_capabilities(self, cmd: Command) -> Any:
        addr = cmd.addr
        return mavlink.MAV_RESULT_ACCEPTED, [lambda: self.send(self._msg_autopilot_version(), addr)]

    def _cmd_get_home_position(self, cmd: Command) -> Any:
        addr = cmd.addr
        return mavlink.MAV_RESULT_ACCEPTED, [lambda: self.send(self._msg_home_position(), addr)]

    def _cmd_do_set_home(self, cmd: Command) -> Any:
        if cmd.p[0] == 1.0:
            st = self._truth_local()
            self.home_ned_m = st.pos_ned_m
        else:
            lat, lon, alt = cmd.p[4], cmd.p[5], cmd.p[6]
            if cmd.via == "COMMAND_INT":
                lat, lon = lat / 1e7, lon / 1e7
            if _nan(lat) or _nan(lon) or _nan(alt):
                return mavlink.MAV_RESULT_DENIED
            n, e = self._geo_to_ned(lat, lon)
            self.home_ned_m = (n, e, -(alt - self.spec.home_alt_m))
        self.events.emit("home_set", home_ned_m=list(self.home_ned_m))
        return mavlink.MAV_RESULT_ACCEPTED, [lambda: self.send(self._msg_home_position())]

    def _cmd_flight_termination(self, cmd: Command) -> int:
        if _nan(cmd.p[0]):
            return mavlink.MAV_RESULT_DENIED
        if cmd.p[0] > 0.5 and self.armed:
            self._disarm("termination")  # motors off at once, wherever the vehicle is
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_mission_start(self, cmd: Command) -> int:
        self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Mission start denied: no valid mission")
        return mavlink.MAV_RESULT_DENIED

    # =============================================================================================
    # setpoints
    # =============================================================================================
    def _on_set_position_target_local_ned(self, msg: Any, addr: Addr) -> None:
        sp = SetpointInput(msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz),
                           (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate)
        decision = self.flavour.setpoint_local(sp, self._truth_local(), self.mode.behaviour == "offboard")
        self._apply_decision(decision, "SET_POSITION_TARGET_LOCAL_NED", msg.type_mask, msg.coordinate_frame)

    def _on_set_position_target_global_int(self, msg: Any, addr: Addr) -> None:
        frame = msg.coordinate_frame
        if frame not in (mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                         mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT):
            self._apply_decision(Decision(reason=f"frame {frame} not supported for GLOBAL_INT targets"),
                                 "SET_POSITION_TARGET_GLOBAL_INT", msg.type_mask, frame)
            return
        n, e = self._geo_to_ned(msg.lat_int / 1e7, msg.lon_int / 1e7)
        if frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT):
            d = self.home_ned_m[2] - msg.alt
        else:
            d = -(msg.alt - self.spec.home_alt_m)
        sp = SetpointInput(mavlink.MAV_FRAME_LOCAL_NED, msg.type_mask, (n, e, d), (msg.vx, msg.vy, msg.vz),
                           (msg.afx, msg.afy, msg.afz), msg.yaw, msg.yaw_rate)
        decision = self.flavour.setpoint_local(sp, self._truth_local(), self.mode.behaviour == "offboard")
        self._apply_decision(decision, "SET_POSITION_TARGET_GLOBAL_INT", msg.type_mask, frame)

    def _on_set_attitude_target(self, msg: Any, addr: Addr) -> None:
        decision = self.flavour.attitude_target(msg.type_mask, tuple(msg.q), msg.body_yaw_rate, msg.thrust,
                                                {n: self.params.get(n) for n in self.params.names()},
                                                self.mode.behaviour == "offboard")
        self._apply_decision(decision, "SET_ATTITUDE_TARGET", msg.type_mask, None)

    def _apply_decision(self, decision: Decision, msg_name: str, type_mask: int, frame: int | None) -> None:
        now = self.clock()
        if decision.target is not None:
            self.counters["setpoints_accepted"] += 1
            target = decision.target
            if self.flavour.autopilot_name == "px4":
                self._last_setpoint_s = now
                self._last_target = target
                if self.mode.behaviour == "offboard":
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
                         reason=decision.reason, mode=self.mode.name, stop=decision.stop)
        if decision.statustext:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, decision.statustext)
        if decision.stop:
            self.sim.hold()
            self._guided_target_s = None

    def _apply_target(self, t: Target) -> None:
        """Hand a NED target to the physics in ENU (links.frames is the only ENU<->NED conversion)."""
        sim = self.sim
        self._applied_target = t
        yaw_enu = None if t.yaw_ned_rad is None else frames.yaw_ned_to_enu(t.yaw_ned_rad)
        rate_enu = None if t.yaw_rate_ned_radps is None else frames.yaw_rate_ned_to_enu(t.yaw_rate_ned_radps)
        if t.kind == "position":
            p_enu = frames.ned_to_enu(t.pos_ned_m)
            if self.flavour.is_rover:
                p_enu[2] = float(sim.p_enu_m[2])
            sim.set_position_target(p_enu, yaw_enu)
        elif t.kind == "velocity":
            sim.set_velocity_target(frames.ned_to_enu(t.vel_ned_mps), yaw_enu, rate_enu)
        elif t.kind == "accel":
            a_enu = frames.ned_to_enu(t.acc_ned_mps2)
            if t.z_ned_m is not None:
                sim.set_accel_target(a_enu[:2], z_enu_m=-t.z_ned_m)
            else:
                az = float(a_enu[2]) if math.isfinite(float(a_enu[2])) else None
                sim.set_accel_target(a_enu[:2], az_enu_mps2=az)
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
        # a restart replaces a running list: a flood of requests cannot multiply the output
        self._param_queue = list(range(len(self.params)))
        self.events.emit("param_list", src=[msg.get_srcSystem(), msg.get_srcComponent()])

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
            self.events.emit("param_rejected", name=name, value=msg.param_value, type=msg.param_type,
                             reason=str(exc), src=list(src))
            self._param_error(addr, src, name.encode("ascii", "replace"), -1, exc.code)
            if name in self.params:  # PX4 and ArduPilot answer with the unchanged value
                self.send(self._param_value_msg(self.params.index_of(name)), addr)
            return
        self.events.emit("param_set", name=name, old=old, new=new, src=list(src))
        self.send(self._param_value_msg(self.params.index_of(name)))  # broadcast, as the autopilots do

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
            now_ns = int((self.clock() - self.boot_s) * 1e9)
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
    # tick: timers, failsafes, telemetry
    # =============================================================================================
    def tick(self, now: float) -> None:
        """After each physics step: autopilot timers and due telemetry. Never raises."""
        try:
            self._sample = None
            self._update_attitude_rates()
            self._timers(now)
            self._telemetry(now)
            self._params_tick()
        except Exception as exc:
            self.counters["tick_errors"] += 1
            self._on_internal_error("tick", exc)

    def _timers(self, now: float) -> None:
        sim = self.sim
        on_ground = self._on_ground()
        if on_ground:
            if self._on_ground_since_s is None:
                self._on_ground_since_s = now
        else:
            self._on_ground_since_s = None
        if self.armed and sim.landed_state == "in_air":
            self._airborne_since_arm = True
        px4 = self.flavour.autopilot_name == "px4"
        b = self.mode.behaviour

        # takeoff completion
        if self._takeoff_alt_m is not None and sim.landed_state == "in_air" \
                and self._up_above_home_m() >= self._takeoff_alt_m - TAKEOFF_REACHED_TOL_M:
            alt = self._takeoff_alt_m
            self._takeoff_alt_m = None
            self.events.emit("takeoff_complete", altitude_m=alt)
            if px4 and b == "takeoff":
                self.set_mode(self.flavour.mode(self.flavour.hold_mode_name), "takeoff_complete", apply=False)

        # offboard / guided setpoint loss
        if b == "offboard" and px4:
            age = self.offboard_stream_age_s()
            loss_t = float(self.params["COM_OF_LOSS_T"])
            if age is None or age > loss_t:
                self._offboard_failsafe(age, loss_t)
        elif b == "offboard" and self._guided_target_s is not None and self._guided_expires and not self._guided_expired:
            timeout = ArduRoverFlavour.GUIDED_TIMEOUT_S if self.flavour.is_rover else float(self.params["GUID_TIMEOUT"])
            age = now - self._guided_target_s
            if age > timeout:
                self._guided_expired = True
                self.sim.hold()
                self.counters["guided_timeouts"] += 1
                self.events.emit("guided_timeout", target_age_s=age, timeout_s=timeout)

        # RTL progress
        if b == "rtl" and self._rtl_alt_m is not None and not self._rtl_landing:
            p_ned = frames.enu_to_ned(np.asarray(sim.p_enu_m, float))
            dist = math.hypot(p_ned[0] - self.home_ned_m[0], p_ned[1] - self.home_ned_m[1])
            if dist < RTL_ARRIVE_TOL_M:
                self._rtl_landing = True
                self.events.emit("rtl_arrived")
                if self.flavour.is_rover:
                    self.sim.hold()
                else:
                    self.sim.land()

        # auto-disarm (multicopters only; the rovers' land detectors never disarm them)
        if self.armed and not self.flavour.is_rover and on_ground and sim.landed_state == "on_ground" \
                and self._takeoff_alt_m is None and self._armed_at_s is not None:
            ground_s = now - (self._on_ground_since_s or now)
            if px4:
                if self._airborne_since_arm:
                    delay = float(self.params["COM_DISARM_LAND"])
                    if delay > 0 and ground_s > delay:
                        self._disarm("auto_land")
                else:
                    delay = float(self.params["COM_DISARM_PRFLT"])
                    if delay > 0 and now - self._armed_at_s > delay:
                        self._disarm("auto_preflight")
            else:
                if b == "land" and self._airborne_since_arm:
                    self._disarm("auto_land")  # ArduCopter LAND disarms at touchdown
                else:
                    delay = float(self.params["DISARM_DELAY"])
                    since = max(self._armed_at_s, self._on_ground_since_s or now)
                    if delay > 0 and now - since > delay:
                        self._disarm("auto_disarm_delay")

    def _offboard_failsafe(self, age: float | None, loss_t: float) -> None:
        action = int(self.params["COM_OBL_RC_ACT"])
        name = PX4Flavour.OBL_ACTIONS.get(action, "LOITER")
        if self.flavour.is_rover and name == "LAND":
            name = "LOITER"
        if not self.armed and name in ("LAND", "RTL"):
            name = "LOITER"
        self.counters["failsafes"] += 1
        self.events.emit("failsafe", cause="offboard_loss", setpoint_age_s=age, com_of_loss_t=loss_t,
                         com_obl_rc_act=action, action=name)
        self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe activated: no offboard signal")
        self.set_mode(self.flavour.mode(name), "failsafe_offboard_loss")

    def _update_attitude_rates(self) -> None:
        """Roll/pitch rates by finite difference of the truth (the physics reports yaw rate only)."""
        roll, pitch, _ = frames.euler_flu_enu_to_frd_ned(float(self.sim.roll_rad), float(self.sim.pitch_rad), 0.0)
        t = float(self.sim.t_s)
        if self._prev_att is not None and t > self._prev_att[2]:
            dt = t - self._prev_att[2]
            self._rates_frd = ((roll - self._prev_att[0]) / dt, (pitch - self._prev_att[1]) / dt,
                               frames.yaw_rate_enu_to_ned(float(self.sim.yaw_rate_enu_radps)))
        self._prev_att = (roll, pitch, t)

    def _telemetry(self, now: float) -> None:
        if not self.endpoint.destinations():
            return
        for msg_id, entry in self._streams.items():
            interval, due = entry
            if interval is None or now < due:
                continue
            builder = self._builders.get(msg_id)
            if builder is None:
                continue
            self.send(builder())
            due += interval
            entry[1] = due if due > now - interval else now + interval  # late: re-anchor, don't burst

    def _params_tick(self) -> None:
        for _ in range(min(PARAMS_PER_TICK, len(self._param_queue))):
            self.send(self._param_value_msg(self._param_queue.pop(0)))

    def _heartbeat_on_change(self) -> None:
        if self.spec.hb_on_change:
            self._send_heartbeat_now()

    def _send_heartbeat_now(self) -> None:
        self.send(self._msg_heartbeat())
        entry = self._streams.get(mavlink.MAVLINK_MSG_ID_HEARTBEAT)
        if entry is not None and entry[0] is not None:
            entry[1] = self.clock() + entry[0]

    # =============================================================================================
    # message builders (reported = truth + the physics' configured noise)
    # =============================================================================================
    def _reported(self) -> Any:
        if self._sample is None:
            self._sample = self.sim.reported()
        return self._sample

    def landed_state_mav(self) -> int:
        if self.flavour.is_rover:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        return {"on_ground": mavlink.MAV_LANDED_STATE_ON_GROUND, "takeoff": mavlink.MAV_LANDED_STATE_TAKEOFF,
                "in_air": mavlink.MAV_LANDED_STATE_IN_AIR, "landing": mavlink.MAV_LANDED_STATE_LANDING
                }.get(str(self.sim.landed_state), mavlink.MAV_LANDED_STATE_UNDEFINED)

    def _msg_heartbeat(self) -> Any:
        armed = self.armed
        return mavlink.MAVLink_heartbeat_message(
            self.flavour.mav_type, self.flavour.mav_autopilot, self.flavour.base_mode(self.mode, armed),
            self.mode.custom_mode, mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY, 3)

    SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
               | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
               | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
               | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
               | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
               | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_GEOFENCE
               | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
               | mavlink.MAV_SYS_STATUS_PREARM_CHECK)

    def _battery_mv(self) -> int:
        return 12150 if self.flavour.is_rover else 16200

    def _msg_sys_status(self) -> Any:
        s = self.SENSORS
        return mavlink.MAVLink_sys_status_message(s, s, s, 120, self._battery_mv(), -1, 85, 0, 0, 0, 0, 0, 0)

    def _global(self) -> tuple[int, int, int, int]:
        r = self._reported()
        n, e, d = frames.enu_to_ned(np.asarray(r.p_enu_m, float))
        lat, lon, alt = self._ned_to_geo(float(n), float(e), float(d))
        rel = alt - (self.spec.home_alt_m - self.home_ned_m[2])
        return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), int(round(rel * 1000))

    def _heading_cdeg(self, yaw_ned: float) -> int:
        return int(round(math.degrees(yaw_ned) % 360.0 * 100)) % 36000

    def _msg_gps_raw_int(self) -> Any:
        r = self._reported()
        lat, lon, alt, _ = self._global()
        v_ned = frames.enu_to_ned(np.asarray(r.v_enu_mps, float))
        gs = math.hypot(v_ned[0], v_ned[1])
        cog = self._heading_cdeg(math.atan2(v_ned[1], v_ned[0])) if gs > 0.2 else 65535
        return mavlink.MAVLink_gps_raw_int_message(self._time_usec(), 3, lat, lon, alt, 70, 110,
                                                   int(round(gs * 100)), cog, 14)

    def _attitude(self) -> tuple[float, float, float]:
        r = self._reported()
        return frames.euler_flu_enu_to_frd_ned(float(r.roll_rad), float(r.pitch_rad), float(r.yaw_enu_rad))

    def _msg_attitude(self) -> Any:
        roll, pitch, yaw = self._attitude()
        p, q, rr = self._rates_frd
        return mavlink.MAVLink_attitude_message(self._time_boot_ms(), roll, pitch, yaw, p, q, rr)

    def _msg_attitude_quaternion(self) -> Any:
        roll, pitch, yaw = self._attitude()
        w, x, y, z = frames.quat_wxyz_from_euler_ned(roll, pitch, yaw)
        p, q, rr = self._rates_frd
        return mavlink.MAVLink_attitude_quaternion_message(self._time_boot_ms(), w, x, y, z, p, q, rr, [0, 0, 0, 0])

    def _msg_local_position_ned(self) -> Any:
        r = self._reported()
        p = frames.enu_to_ned(np.asarray(r.p_enu_m, float))
        v = frames.enu_to_ned(np.asarray(r.v_enu_mps, float))
        return mavlink.MAVLink_local_position_ned_message(self._time_boot_ms(), *(float(c) for c in p),
                                                          *(float(c) for c in v))

    def _msg_global_position_int(self) -> Any:
        r = self._reported()
        lat, lon, alt, rel = self._global()
        v = frames.enu_to_ned(np.asarray(r.v_enu_mps, float))
        vx, vy, vz = (max(-32767, min(32767, int(round(c * 100)))) for c in v)
        hdg = self._heading_cdeg(frames.yaw_enu_to_ned(float(r.yaw_enu_rad)))
        return mavlink.MAVLink_global_position_int_message(self._time_boot_ms(), lat, lon, alt, rel, vx, vy, vz, hdg)

    def _msg_vfr_hud(self) -> Any:
        r = self._reported()
        v = np.asarray(r.v_enu_mps, float)
        gs = float(math.hypot(v[0], v[1]))
        heading = int(round(math.degrees(frames.yaw_enu_to_ned(float(r.yaw_enu_rad))) % 360.0)) % 360
        throttle = 0 if not self.armed else (50 if not self.flavour.is_rover else int(min(100, gs * 20)))
        alt = self.spec.home_alt_m + float(r.p_enu_m[2])
        return mavlink.MAVLink_vfr_hud_message(gs, gs, heading, throttle, alt, float(v[2]))

    def _msg_battery_status(self) -> Any:
        cells = 3 if self.flavour.is_rover else 4
        mv = self._battery_mv() // cells
        voltages = [mv] * cells + [65535] * (10 - cells)
        return mavlink.MAVLink_battery_status_message(0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO,
                                                      32767, voltages, -1, -1, -1, 85)

    def _msg_home_position(self) -> Any:
        n, e, d = self.home_ned_m
        lat, lon, alt = self._ned_to_geo(n, e, d)
        return mavlink.MAVLink_home_position_message(int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                     int(round(alt * 1000)), n, e, d, [1.0, 0.0, 0.0, 0.0],
                                                     0.0, 0.0, 0.0, self._time_usec())

    def _msg_gps_global_origin(self) -> Any:
        return mavlink.MAVLink_gps_global_origin_message(int(round(self.spec.home_lat_deg * 1e7)),
                                                         int(round(self.spec.home_lon_deg * 1e7)),
                                                         int(round(self.spec.home_alt_m * 1000)), self._time_usec())

    def _msg_extended_sys_state(self) -> Any:
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, self.landed_state_mav())

    def _msg_odometry(self) -> Any:
        r = self._reported()
        p = frames.enu_to_ned(np.asarray(r.p_enu_m, float))
        roll, pitch, yaw = self._attitude()
        q = frames.quat_wxyz_from_euler_ned(roll, pitch, yaw)
        v_ned = frames.enu_to_ned(np.asarray(r.v_enu_mps, float))
        c, s = math.cos(yaw), math.sin(yaw)
        v_body = (c * v_ned[0] + s * v_ned[1], -s * v_ned[0] + c * v_ned[1], v_ned[2])  # yaw-only rotation
        rates = self._rates_frd
        nan_cov = [math.nan] + [0.0] * 20
        return mavlink.MAVLink_odometry_message(self._time_usec(), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                                                *(float(c) for c in p), list(q), *(float(c) for c in v_body),
                                                *rates, nan_cov, nan_cov, 0, mavlink.MAV_ESTIMATOR_TYPE_VIO, 100)

    def _msg_position_target_local_ned(self) -> Any:
        """Feedback of the last target handed to the physics, as PX4/ArduPilot echo it (NED)."""
        t = self._applied_target
        z3 = (0.0, 0.0, 0.0)
        pos, vel, acc, mask = z3, z3, z3, 0xFFF
        if t is not None:
            if t.kind == "position" and t.pos_ned_m is not None:
                pos, mask = t.pos_ned_m, 0xDF8
            elif t.kind == "velocity" and t.vel_ned_mps is not None:
                vel, mask = t.vel_ned_mps, 0xDC7
            elif t.kind == "accel" and t.acc_ned_mps2 is not None:
                acc = t.acc_ned_mps2
                mask = 0xC3F
                if t.z_ned_m is not None:
                    pos, mask = (0.0, 0.0, t.z_ned_m), 0xD3B
            elif t.speed_mps is not None or t.body_frd_mps is not None:
                yaw = self._truth_local().yaw_ned_rad
                fwd = t.speed_mps if t.speed_mps is not None else t.body_frd_mps[0]  # type: ignore[index]
                vel, mask = (fwd * math.cos(yaw), fwd * math.sin(yaw), 0.0), 0xDC7
        yaw_v = t.yaw_ned_rad if t is not None and t.yaw_ned_rad is not None else 0.0
        rate_v = t.yaw_rate_ned_radps if t is not None and t.yaw_rate_ned_radps is not None else 0.0
        if t is not None and t.yaw_ned_rad is not None:
            mask &= ~0x400
        if t is not None and t.yaw_rate_ned_radps is not None:
            mask &= ~0x800
        return mavlink.MAVLink_position_target_local_ned_message(self._time_boot_ms(), mavlink.MAV_FRAME_LOCAL_NED, mask,
                                                                 *pos, *vel, *acc, yaw_v, rate_v)

    def _msg_altitude(self) -> Any:
        r = self._reported()
        up = float(r.p_enu_m[2])
        amsl = self.spec.home_alt_m + up
        rel = up + self.home_ned_m[2]
        return mavlink.MAVLink_altitude_message(self._time_usec(), amsl, amsl, up, rel, math.nan, rel)

    def _msg_system_time(self) -> Any:
        return mavlink.MAVLink_system_time_message(int(time.time() * 1e6), self._time_boot_ms())

    def _msg_autopilot_version(self) -> Any:
        uid = 0x434F4E4547554100 | self.system_id  # "CONEGUA" + sysid
        return mavlink.MAVLink_autopilot_version_message(
            self.flavour.capabilities(), self.flavour.sw_version_word(), 0, 0, 0,
            [0] * 8, [0] * 8, [0] * 8, 0x26AC if self.flavour.autopilot_name == "px4" else 0x1209,
            0x0011, uid)


def struct_bits(value: float) -> int:
    """Bit pattern of a float32 parameter, so NaN == NaN when spotting retries."""
    try:
        return struct.unpack("<I", struct.pack("<f", value))[0]
    except OverflowError:
        return -1
