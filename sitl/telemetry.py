"""The telemetry streamer of one emulated vehicle: what it reports, at which rate, how it is encoded.

`TelemetryStreamer` owns the stream table (message id -> interval and next due time, changed by
SET_MESSAGE_INTERVAL), builds each message from the physics' reported state (truth + noise, ENU
converted to NED through :mod:`links.frames`) and the autopilot state it is handed
(`AutopilotView`: mode, armed, home, landed state), and sends what is due after each physics step.
One reported sample is read per tick and shared by every message of that tick.

A builder that fails (a value a field cannot carry, a bug) is counted in ``telemetry_errors`` and
logged once per second; the other streams of the tick still go out, so one bad value can never
silence the vehicle. Integer fields are clamped to what the wire type carries.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from links import frames
from sitl.flavours import Flavour, StreamDefaults, Target

EARTH_RADIUS_M = 6378137.0
Fields = tuple[Any, Sequence[Any]]  # (pymavlink message class, constructor-order field values)
MAX_STREAM_HZ = 200.0
INT32_MAX = 2**31 - 1


def clamp_int(value: float, lo: int = -INT32_MAX - 1, hi: int = INT32_MAX) -> int:
    """round(value) within [lo, hi]; a non-finite value becomes 0 (it cannot be sent)."""
    if not math.isfinite(value):
        return 0
    return int(max(lo, min(hi, round(value))))


class Geodesy:
    """Local NED (origin = the ENU world origin) <-> geodetic, on a sphere around the origin."""

    def __init__(self, lat0_deg: float, lon0_deg: float, alt0_m: float) -> None:
        self.lat0_deg, self.lon0_deg, self.alt0_m = lat0_deg, lon0_deg, alt0_m
        self._cos_lat0 = math.cos(math.radians(lat0_deg))

    def ned_to_geo(self, n: float, e: float, d: float) -> tuple[float, float, float]:
        lat = self.lat0_deg + math.degrees(n / EARTH_RADIUS_M)
        lon = self.lon0_deg + math.degrees(e / (EARTH_RADIUS_M * self._cos_lat0))
        return lat, lon, self.alt0_m - d

    def geo_to_ned(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        n = math.radians(lat_deg - self.lat0_deg) * EARTH_RADIUS_M
        e = math.radians(lon_deg - self.lon0_deg) * EARTH_RADIUS_M * self._cos_lat0
        return n, e


class AutopilotView(Protocol):
    """What the streamer reads from the protocol state machine."""

    flavour: Flavour
    system_id: int
    home_ned_m: tuple[float, float, float]
    applied_target: Target | None

    @property
    def armed(self) -> bool: ...

    def heartbeat_fields(self) -> tuple[int, int, int]: ...  # base_mode, custom_mode, system_status

    def landed_state_mav(self) -> int: ...

    def sys_status_sensors(self) -> tuple[int, int, int]: ...  # present, enabled, healthy


class TelemetryStreamer:
    """Streams and one-shot messages of one vehicle (see the module docstring)."""

    SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
               | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
               | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
               | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
               | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
               | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mavlink.MAV_SYS_STATUS_GEOFENCE
               | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
               | mavlink.MAV_SYS_STATUS_PREARM_CHECK)

    def __init__(self, ap: AutopilotView, sim: Any, geo: Geodesy,
                 send_fields: Callable[..., None],
                 counters: Any, on_error: Callable[[str, Exception], None],
                 rate_overrides: Mapping[int, float] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.ap = ap
        self.sim = sim
        self.geo = geo
        self._send_fields = send_fields
        self.counters = counters
        self._on_error = on_error
        self.clock = clock
        self.boot_s = clock()
        self.default_rates = dict(StreamDefaults().rates_hz)
        self.default_rates.update({int(k): float(v) for k, v in (rate_overrides or {}).items()})
        self.streams: dict[int, list[float | None]] = {}
        self._next_due = -math.inf
        for msg_id, hz in self.default_rates.items():
            self.set_stream(msg_id, 1.0 / hz if hz > 0 else None)
        self.builders: dict[int, Callable[[], Any]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw_int,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._attitude_msg,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            mavlink.MAVLINK_MSG_ID_VFR_HUD: self._vfr_hud,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink.MAVLINK_MSG_ID_ODOMETRY: self._odometry,
            mavlink.MAVLINK_MSG_ID_ALTITUDE: self._altitude,
            mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time,
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self._position_target_local_ned,
        }
        self.on_request_only: dict[int, Callable[[], Any]] = {
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._gps_global_origin,
        }
        self._sample: Any = None  # the reported sample of the tick being sent (None outside a tick: read afresh)
        self._ned: tuple[Any, Any] | None = None
        self._att: tuple[float, float, float] | None = None
        self._now: float | None = None  # the tick's clock reading, for the time fields of its messages
        self._prev_att: tuple[float, float, float] | None = None
        self._rates_frd = (0.0, 0.0, 0.0)
        self._last_error_s: dict[str, float] = {}
        f = ap.flavour
        cells = 3 if f.is_rover else 4
        self._battery_mv = 12150 if f.is_rover else 16200
        # constant messages, built once (a message object is packed afresh on every send)
        s = self.SENSORS
        self._battery = (mavlink.MAVLink_battery_status_message, (
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767,
            [self._battery_mv // cells] * cells + [65535] * (10 - cells), -1, -1, -1, 85))
        self._sys_status_fields: dict[tuple[int, int, int], Fields] = {}
        del s

    # ----------------------------------------------------------------------------------- streams
    def set_stream(self, msg_id: int, interval_s: float | None) -> None:
        """Stream ``msg_id`` every ``interval_s`` (None: off): sent at the next tick (as PX4 sends a stream whose
        interval was just set), then on a grid anchored at boot (at boot + k·interval, see :meth:`tick`)."""
        now = self.clock()
        self.streams[msg_id] = [interval_s, now]
        self._active: list[tuple[int, list[Any]]] | None = None
        self._next_due = now

    def interval_s(self, msg_id: int) -> float | None:
        entry = self.streams.get(msg_id)
        return None if entry is None else entry[0]

    def set_message_interval(self, msg_id: float, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: p1 message id, p2 interval in µs (-1 stop, 0 default)."""
        if not math.isfinite(msg_id) or msg_id != int(msg_id) or not math.isfinite(interval_us):
            return mavlink.MAV_RESULT_DENIED
        mid = int(msg_id)
        if mid not in self.builders:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if interval_us == 0:
            hz = self.default_rates.get(mid, 0.0)
            interval = 1.0 / hz if hz > 0 else None
        elif interval_us < 0:
            interval = None
        else:
            interval = max(interval_us * 1e-6, 1.0 / MAX_STREAM_HZ)
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT and (interval is None or interval > 1.0):
            return mavlink.MAV_RESULT_DENIED  # the heartbeat never goes below 1 Hz: clients time out after 3 s
        self.set_stream(mid, interval)
        return mavlink.MAV_RESULT_ACCEPTED

    def builder(self, msg_id: int) -> Callable[[], Any] | None:
        return self.builders.get(msg_id) or self.on_request_only.get(msg_id)

    def fields(self, msg_id: int) -> Fields | None:
        """(message class, constructor-order values); None if it cannot be built (counted and logged)."""
        b = self.builder(msg_id)
        if b is None:
            return None
        try:
            return b()
        except Exception as exc:  # noqa: BLE001 - counted and logged; the caller sends nothing
            self._builder_failed(msg_id, exc)
            return None

    def build(self, msg_id: int) -> Any | None:
        """One message object (REQUEST_MESSAGE and out-of-band sends); None if it cannot be built."""
        self._sample = None  # between ticks: the state now, not a cached one
        f = self.fields(msg_id)
        self._sample = None
        if f is None:
            return None
        try:
            return f[0](*f[1])
        except Exception as exc:  # noqa: BLE001
            self._builder_failed(msg_id, exc)
            return None

    def tick(self, now: float, destinations: Callable[[], list[Any]]) -> None:
        """After a physics step: send every due stream to ``destinations()`` (asked only when
        something is due, once per tick). The reported sample, its NED conversion and the attitude are
        computed once for the tick's messages and dropped after it."""
        if now < self._next_due:
            return  # nothing due this tick (most ticks: ~130 messages a second over 200 ticks)
        self._sample = None
        self._now = now
        try:
            self._send_due(now, destinations)
        finally:
            self._sample = None
            self._now = None

    def _send_due(self, now: float, destinations: Callable[[], list[Any]]) -> None:
        active = self._active
        if active is None:  # the streams that are on (rebuilt when an interval changes)
            active = self._active = [(m, e) for m, e in self.streams.items() if e[0] is not None]
        batch: list[Fields] = []
        next_due = math.inf
        boot = self.boot_s
        builder = self.builder
        for msg_id, entry in active:
            interval, due = entry
            if now >= due:  # type: ignore[operator]
                # the next point of the stream's grid (boot + k·interval) after now: streams at the same interval
                # go out together, as ArduPilot's per-interval deferred-message buckets do, and so do commensurate
                # ones (5 Hz EXTENDED_SYS_STATE with every tenth 50 Hz LOCAL_POSITION_NED): two streams requested
                # milliseconds apart share a datagram instead of costing the receiver two; a late tick does not burst
                entry[1] = due = boot + (math.floor((now - boot) / interval) + 1) * interval  # type: ignore[operator]
                build = builder(msg_id)
                if build is not None:
                    try:
                        batch.append(build())
                    except Exception as exc:  # noqa: BLE001 - counted and logged (as fields()); the others go out
                        self._builder_failed(msg_id, exc)
            next_due = min(next_due, due)  # type: ignore[type-var]
        self._next_due = next_due
        if batch:
            dests = destinations()
            if dests:
                self._send_fields(batch, dests, self._pack_failed)

    def heartbeat_sent_now(self) -> None:
        """An out-of-band HEARTBEAT went out: the next periodic one is a full period later."""
        entry = self.streams.get(mavlink.MAVLINK_MSG_ID_HEARTBEAT)
        if entry is not None and entry[0] is not None:
            entry[1] = self.clock() + entry[0]
            self._next_due = min(self._next_due, entry[1])

    def _pack_failed(self, cls: Any, exc: Exception) -> None:
        self._builder_failed(int(cls.id), exc)

    def _builder_failed(self, msg_id: int, exc: Exception) -> None:
        self.counters["telemetry_errors"] += 1
        entry = mavlink.mavlink_map.get(msg_id)
        name = entry.msgname if entry is not None else str(msg_id)
        now = self.clock()
        if now - self._last_error_s.get(name, -math.inf) >= 1.0:
            self._last_error_s[name] = now
            self._on_error(f"telemetry {name}", exc)

    # ----------------------------------------------------------------------------------- state
    def time_boot_ms(self) -> int:
        now = self._now if self._now is not None else self.clock()
        return int((now - self.boot_s) * 1000.0) & 0xFFFFFFFF

    def time_usec(self) -> int:
        now = self._now if self._now is not None else self.clock()
        return int((now - self.boot_s) * 1e6)

    def reported(self) -> Any:
        if self._sample is None:
            self._sample = self.sim.reported()
            self._ned = None
            self._att = None
        return self._sample

    def _ned_pv(self) -> tuple[Any, Any]:
        """Reported position and velocity in NED as Python floats, converted once per tick (links.frames)."""
        r = self.reported()
        if self._ned is None:
            to_ned = frames.enu_to_ned_xyz
            self._ned = (to_ned(*np.asarray(r.p_enu_m, float).tolist()), to_ned(*np.asarray(r.v_enu_mps, float).tolist()))
        return self._ned

    def _rates(self) -> tuple[float, float, float]:
        """Body rates (FRD): roll and pitch rates as the mean rate of the truth since the last
        attitude report (the physics reports the yaw rate only), the yaw rate from the physics.
        Computed when a message needs them, not every physics step."""
        # the reported sample's attitude and yaw rate: the truth at the sample's physics time (no noise on them)
        r = self.reported()
        t = float(r.t_s)
        prev = self._prev_att
        if prev is not None and not t > prev[2]:
            return self._rates_frd  # already computed at this physics time (several messages of one tick)
        roll, pitch, _ = self._attitude()
        if prev is not None and t > prev[2]:
            dt = t - prev[2]
            self._rates_frd = ((roll - prev[0]) / dt, (pitch - prev[1]) / dt,
                               frames.yaw_rate_enu_to_ned(float(r.yaw_rate_enu_radps)))
            self._prev_att = (roll, pitch, t)
        elif prev is None:
            self._prev_att = (roll, pitch, t)
        return self._rates_frd

    # ----------------------------------------------------------------------------------- builders
    def heartbeat(self) -> Any:
        """The HEARTBEAT message (out-of-band sends)."""
        cls, values = self._heartbeat()
        return cls(*values)

    def _heartbeat(self) -> Fields:
        base, custom, status = self.ap.heartbeat_fields()
        f = self.ap.flavour
        return mavlink.MAVLink_heartbeat_message, (f.mav_type, f.mav_autopilot, base, custom, status, 3,)

    def _sys_status(self) -> Fields:
        key = self.ap.sys_status_sensors()
        f = self._sys_status_fields.get(key)
        if f is None:
            f = self._sys_status_fields[key] = (mavlink.MAVLink_sys_status_message,
                                                (key[0], key[1], key[2], 120, self._battery_mv, -1, 85, 0, 0, 0, 0, 0, 0))
        return f

    def _global(self) -> tuple[int, int, int, int]:
        n, e, d = self._ned_pv()[0]
        lat, lon, alt = self.geo.ned_to_geo(float(n), float(e), float(d))
        rel = alt - (self.geo.alt0_m - self.ap.home_ned_m[2])
        return clamp_int(lat * 1e7), clamp_int(lon * 1e7), clamp_int(alt * 1000), clamp_int(rel * 1000)

    @staticmethod
    def _heading_cdeg(yaw_ned: float) -> int:
        return int(round(math.degrees(yaw_ned) % 360.0 * 100)) % 36000

    def _gps_raw_int(self) -> Any:
        lat, lon, alt, _ = self._global()
        v_ned = self._ned_pv()[1]
        gs = math.hypot(v_ned[0], v_ned[1])
        cog = self._heading_cdeg(math.atan2(v_ned[1], v_ned[0])) if gs > 0.2 else 65535
        return mavlink.MAVLink_gps_raw_int_message, (self.time_usec(), 3, lat, lon, alt, 70, 110,
                                                   clamp_int(gs * 100, 0, 65534), cog, 14,)

    def _attitude(self) -> tuple[float, float, float]:
        r = self.reported()
        if self._att is None:
            self._att = frames.euler_flu_enu_to_frd_ned(float(r.roll_rad), float(r.pitch_rad), float(r.yaw_enu_rad))
        return self._att

    def _attitude_msg(self) -> Any:
        roll, pitch, yaw = self._attitude()
        p, q, rr = self._rates()
        return mavlink.MAVLink_attitude_message, (self.time_boot_ms(), roll, pitch, yaw, p, q, rr,)

    def _attitude_quaternion(self) -> Any:
        roll, pitch, yaw = self._attitude()
        w, x, y, z = frames.quat_wxyz_from_euler_ned(roll, pitch, yaw)
        p, q, rr = self._rates()
        return mavlink.MAVLink_attitude_quaternion_message, (self.time_boot_ms(), w, x, y, z, p, q, rr, [0, 0, 0, 0],)

    def _local_position_ned(self) -> Any:
        p, v = self._ned_pv()
        return mavlink.MAVLink_local_position_ned_message, (self.time_boot_ms(), float(p[0]), float(p[1]), float(p[2]),
                                                          float(v[0]), float(v[1]), float(v[2]),)

    def _global_position_int(self) -> Any:
        r = self.reported()
        lat, lon, alt, rel = self._global()
        v = self._ned_pv()[1]
        vx, vy, vz = (clamp_int(c * 100, -32767, 32767) for c in v)
        hdg = self._heading_cdeg(frames.yaw_enu_to_ned(float(r.yaw_enu_rad)))
        return mavlink.MAVLink_global_position_int_message, (self.time_boot_ms(), lat, lon, alt, rel, vx, vy, vz, hdg,)

    def _vfr_hud(self) -> Any:
        r = self.reported()
        v = np.asarray(r.v_enu_mps, float).tolist()
        gs = float(math.hypot(v[0], v[1]))
        heading = int(round(math.degrees(frames.yaw_enu_to_ned(float(r.yaw_enu_rad))) % 360.0)) % 360
        rover = self.ap.flavour.is_rover
        throttle = 0 if not self.ap.armed else (50 if not rover else int(min(100, gs * 20)))
        alt = self.geo.alt0_m + float(r.p_enu_m[2])
        return mavlink.MAVLink_vfr_hud_message, (gs, gs, heading, throttle, alt, float(v[2]),)

    def _battery_status(self) -> Fields:
        return self._battery

    def _home_position(self) -> Fields:
        n, e, d = self.ap.home_ned_m
        lat, lon, alt = self.geo.ned_to_geo(n, e, d)
        return mavlink.MAVLink_home_position_message, (clamp_int(lat * 1e7), clamp_int(lon * 1e7), clamp_int(alt * 1000),
                                                     n, e, d, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.time_usec(),)

    def _gps_global_origin(self) -> Any:
        g = self.geo
        return mavlink.MAVLink_gps_global_origin_message, (clamp_int(g.lat0_deg * 1e7), clamp_int(g.lon0_deg * 1e7),
                                                         clamp_int(g.alt0_m * 1000), self.time_usec(),)

    def _extended_sys_state(self) -> Any:
        return mavlink.MAVLink_extended_sys_state_message, (mavlink.MAV_VTOL_STATE_UNDEFINED, self.ap.landed_state_mav(),)

    def _odometry(self) -> Any:
        p, v_ned = self._ned_pv()
        roll, pitch, yaw = self._attitude()
        q = frames.quat_wxyz_from_euler_ned(roll, pitch, yaw)
        c, s = math.cos(yaw), math.sin(yaw)
        v_body = (c * v_ned[0] + s * v_ned[1], -s * v_ned[0] + c * v_ned[1], v_ned[2])  # yaw-only rotation
        nan_cov = _NAN_COV
        return mavlink.MAVLink_odometry_message, (self.time_usec(), mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
                                                float(p[0]), float(p[1]), float(p[2]), list(q),
                                                float(v_body[0]), float(v_body[1]), float(v_body[2]),
                                                *self._rates(), nan_cov, nan_cov, 0, mavlink.MAV_ESTIMATOR_TYPE_VIO, 100,)

    def _position_target_local_ned(self) -> Any:
        """Feedback of the last target handed to the physics, as PX4/ArduPilot echo it (NED)."""
        t = self.ap.applied_target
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
                yaw = frames.yaw_enu_to_ned(float(self.sim.yaw_enu_rad))
                fwd = t.speed_mps if t.speed_mps is not None else t.body_frd_mps[0]  # type: ignore[index]
                vel, mask = (fwd * math.cos(yaw), fwd * math.sin(yaw), 0.0), 0xDC7
        yaw_v = t.yaw_ned_rad if t is not None and t.yaw_ned_rad is not None else 0.0
        rate_v = t.yaw_rate_ned_radps if t is not None and t.yaw_rate_ned_radps is not None else 0.0
        if t is not None and t.yaw_ned_rad is not None:
            mask &= ~0x400
        if t is not None and t.yaw_rate_ned_radps is not None:
            mask &= ~0x800
        f32 = _float32_sat
        return mavlink.MAVLink_position_target_local_ned_message, (
            self.time_boot_ms(), mavlink.MAV_FRAME_LOCAL_NED, mask, *(f32(v) for v in (*pos, *vel, *acc)),
            f32(yaw_v), f32(rate_v),)

    def _altitude(self) -> Any:
        r = self.reported()
        up = float(r.p_enu_m[2])
        amsl = self.geo.alt0_m + up
        rel = up + self.ap.home_ned_m[2]
        return mavlink.MAVLink_altitude_message, (self.time_usec(), amsl, amsl, up, rel, math.nan, rel,)

    def _system_time(self) -> Any:
        return mavlink.MAVLink_system_time_message, (int(time.time() * 1e6), self.time_boot_ms(),)

    def _autopilot_version(self) -> Fields:
        f = self.ap.flavour
        uid = 0x434F4E4547554100 | self.ap.system_id  # "CONEGUA" + sysid
        return mavlink.MAVLink_autopilot_version_message, (
            f.capabilities(), f.sw_version_word(), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, f.vendor_id, 0x0011, uid,)


_NAN_COV = (math.nan,) + (0.0,) * 20  # ODOMETRY covariances: unknown (first element NaN)
_F32_MAX = 3.4028234663852886e38


def _float32_sat(v: float) -> float:
    """A float32 field's value: saturated at +-FLT_MAX (a finite double beyond it cannot be packed)."""
    return v if -_F32_MAX <= v <= _F32_MAX or not math.isfinite(v) else math.copysign(_F32_MAX, v)
