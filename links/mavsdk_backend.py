"""Vehicle backend over MAVSDK 4.x (the native ctypes binding, ``mavsdk`` package) for PX4 users.

Implements :class:`links.vehicle_link.VehicleLink` with the same ENU conventions as the MAVLink
backend (conversion through :mod:`links.frames`).

How it maps onto MAVSDK, and what to know (docs/mavlink.md, "MAVSDK 4.x"):

* The *synchronous* native plugins are used (``mavsdk.plugins.*``). Blocking calls (actions,
  offboard start/stop, rate requests) run in a worker thread via ``asyncio.to_thread``.
  Setpoint calls (``Offboard.set_*``) only pack and send a datagram (~5 µs) and are called
  directly on the loop: the executor hop of ``mavsdk.asyncio`` costs ~0.1 ms and bounds the
  rate at ~10 k calls/s.
* Telemetry comes from ``subscribe_*`` callbacks, which run on MAVSDK's threads: each stores the
  latest value with a ``time.monotonic()`` receive stamp under a short lock; the loop is woken
  (``call_soon_threadsafe``, at most one pending wake) only when someone waits.
* **MAVSDK re-sends the last setpoint at 20 Hz on its own** and cannot be told not to. A stalled
  app therefore still looks alive to PX4 (its COM_OF_LOSS_T failsafe does not trip) until MAVSDK's
  own offboard watchdog gives up 3 s after the HEARTBEAT stops showing OFFBOARD. The mission app's
  watchdogs must brake/hold explicitly; do not rely on the autopilot's setpoint-loss failsafe.
* ``offboard.start()`` fails locally with NO_SETPOINT_SET unless a ``set_*`` was called first.
* Acceleration with a held altitude: MAVSDK has no per-axis mask (``set_acceleration_ned`` is
  0xC3F, accel only), so the app's quadrotor adapter gives the vertical acceleration of its altitude
  loop (``links.vehicle_link.altitude_hold_accel_enu``); :meth:`MavsdkVehicle.send_setpoint` only converts.
* Flight modes are MAVSDK's FlightMode names mapped to the PX4 names of ``links.mavlink.modes``.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from typing import Any, Callable, Sequence

from links import frames
from links.errors import CommandDenied, LinkClosed, LinkConfigError, LinkError, LinkTimeout
from links.vehicle_link import (
    TAKEOFF_DONE_FRACTION,
    TAKEOFF_TIMEOUT_MARGIN_S,
    TAKEOFF_TIMEOUT_PER_M_S,
    AccelSetpoint,
    LandedState,
    Setpoint,
    SpeedYawRateSetpoint,
    Telemetry,
    VelocitySetpoint,
    altitude_hold_accel_enu,
)

#: MAVSDK waits for an autopilot heartbeat (1 Hz) this long.
CONNECT_TIMEOUT_S = 5.0
#: health (local position) must become OK within this time.
READY_TIMEOUT_S = 10.0
#: after an accepted action, the state (armed, mode) must show in telemetry within this time.
STATE_CONFIRM_TIMEOUT_S = 3.0
#: default wait for the next position update.
TELEMETRY_WAIT_TIMEOUT_S = 2.0
#: telemetry rates requested (Hz).
POSITION_RATE_HZ = 50.0
ATTITUDE_RATE_HZ = 50.0
LANDED_RATE_HZ = 5.0

_FLIGHT_MODE_NAMES = {
    "RETURN_TO_LAUNCH": "RTL",
    "FOLLOW_ME": "FOLLOW_TARGET",
}
_LANDED = {
    "UNKNOWN": LandedState.UNKNOWN,
    "ON_GROUND": LandedState.ON_GROUND,
    "IN_AIR": LandedState.IN_AIR,
    "TAKING_OFF": LandedState.TAKING_OFF,
    "LANDING": LandedState.LANDING,
}


def _mavsdk() -> Any:
    try:
        import mavsdk
    except ImportError as exc:  # pragma: no cover - mavsdk is a declared dependency
        raise LinkConfigError("backend 'mavsdk' needs the mavsdk package (pip install 'mavsdk>=4,<5')") from exc
    return mavsdk


class MavsdkVehicle:
    """One PX4 vehicle through MAVSDK. ``url`` uses MAVSDK's syntax (udpin://, udpout://, serial://).

    Usage::

        v = MavsdkVehicle("udpin://127.0.0.1:14540")
        await v.connect(); await v.wait_ready(); await v.arm(); await v.takeoff(1.5)
        await v.send_accel_setpoint_enu((0, 0), z_enu_m=1.5); await v.start_offboard()
        ...
        await v.hold(); await v.land(); await v.close()

    Attributes:
        setpoints_sent: number of ``set_*`` calls made (MAVSDK's own 20 Hz re-sends are not counted).
    """

    def __init__(self, url: str, *, sysid: int = 245, compid: int = 190, clock: Callable[[], float] = time.monotonic) -> None:
        if not isinstance(url, str) or not url.startswith(("udpin://", "udpout://", "serial://", "tcpin://", "tcpout://")):
            raise LinkConfigError(f"mavsdk url {url!r} is invalid; expected udpin://HOST:PORT, udpout://HOST:PORT or serial:///dev/X:BAUD")
        self.url = url
        self.sysid, self.compid = sysid, compid
        self._clock = clock
        self._lock = threading.Lock()
        self._tel = Telemetry()
        self._health: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pos_waiters: list[asyncio.Future[None]] = []
        self._state_waiters: list[asyncio.Future[None]] = []
        self._wake_scheduled = False
        self._mav: Any = None
        self._system: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._telemetry: Any = None
        self._subs: list[tuple[Callable[[Any], None], Any]] = []
        self._closed = False
        self.setpoints_sent = 0
        self.rate_errors: list[str] = []  # telemetry rates the autopilot refused (reported, not fatal)
        self.last_setpoint_mono_s = -math.inf

    # ---- MAVSDK thread -> loop --------------------------------------------------------------
    def _update(self, state_change: bool = False, **fields: Any) -> None:
        """Called on MAVSDK's threads: store, then wake the loop if anyone waits."""
        t = self._clock()
        with self._lock:
            d = {f: getattr(self._tel, f) for f in Telemetry.__slots__}  # type: ignore[attr-defined]
            for k, v in fields.items():
                d[k] = t if v is _NOW else v
            self._tel = Telemetry(**d)
            wake = (bool(self._pos_waiters) or bool(self._state_waiters)) and not self._wake_scheduled
            if wake:
                self._wake_scheduled = True
        if wake and self._loop is not None:
            try:
                self._loop.call_soon_threadsafe(self._wake)
            except RuntimeError:
                pass  # loop closed during teardown

    def _wake(self) -> None:
        with self._lock:
            self._wake_scheduled = False
            pos, self._pos_waiters = self._pos_waiters, []
            st, self._state_waiters = self._state_waiters, []
        for f in pos + st:
            if not f.done():
                f.set_result(None)

    async def _wait_update(self, position: bool, timeout_s: float) -> None:
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        with self._lock:
            (self._pos_waiters if position else self._state_waiters).append(fut)
        await asyncio.wait_for(fut, timeout_s)

    def _on_position(self, pv: Any, _ud: Any = None) -> None:
        p = frames.ned_to_enu((pv.position.north_m, pv.position.east_m, pv.position.down_m))
        v = frames.ned_to_enu((pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s))
        self._update(
            p_enu_m=(float(p[0]), float(p[1]), float(p[2])),
            v_enu_mps=(float(v[0]), float(v[1]), float(v[2])),
            t_position_mono_s=_NOW,
        )

    def _on_attitude(self, e: Any, _ud: Any = None) -> None:
        self._update(yaw_enu_rad=frames.yaw_ned_to_enu(math.radians(e.yaw_deg)), t_attitude_mono_s=_NOW)

    def _on_rates(self, w: Any, _ud: Any = None) -> None:
        self._update(yaw_rate_enu_radps=frames.yaw_rate_ned_to_enu(w.yaw_rad_s))

    def _on_armed(self, armed: bool, _ud: Any = None) -> None:
        # MAVSDK derives armed and flight mode from HEARTBEAT only (docs/mavlink.md, "HEARTBEAT")
        self._update(armed=bool(armed), t_heartbeat_mono_s=_NOW)

    def _on_mode(self, mode: Any, _ud: Any = None) -> None:
        name = _FLIGHT_MODE_NAMES.get(mode.name, mode.name)
        self._update(mode=name, offboard=name == "OFFBOARD", t_heartbeat_mono_s=_NOW)

    def _on_landed(self, ls: Any, _ud: Any = None) -> None:
        self._update(landed_state=_LANDED.get(ls.name, LandedState.UNKNOWN), t_landed_mono_s=_NOW)

    def _on_health(self, h: Any, _ud: Any = None) -> None:
        with self._lock:
            self._health = h
        self._update()

    # ---- lifecycle -------------------------------------------------------------------------
    async def connect(self, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
        """Create the MAVSDK instance (as a ground station), add the connection, wait for the autopilot."""
        if self._system is not None:
            return
        if self._closed:
            raise LinkClosed("MAVSDK vehicle closed")
        mavsdk = _mavsdk()
        from mavsdk.plugins.action import Action
        from mavsdk.plugins.offboard import Offboard
        from mavsdk.plugins.telemetry import Telemetry as MTelemetry

        self._loop = asyncio.get_running_loop()
        cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        self._mav = mavsdk.Mavsdk(cfg)
        result = await asyncio.to_thread(self._mav.add_any_connection, self.url)
        if getattr(result, "name", "SUCCESS") != "SUCCESS":
            await self.close()
            raise LinkError(f"MAVSDK could not add connection {self.url}: {result}")
        fut: asyncio.Future[Any] = self._loop.create_future()
        loop = self._loop

        def on_result(system: Any) -> None:  # MAVSDK thread
            loop.call_soon_threadsafe(lambda: fut.done() or fut.set_result(system))

        handle = self._mav.first_autopilot_async(timeout_s, on_result)
        try:
            system = await asyncio.wait_for(fut, timeout_s + 1.0)
        except TimeoutError:
            system = None
        finally:
            self._mav.cancel_first_autopilot(handle)
        if system is None:
            await self.close()
            raise LinkTimeout(
                f"MAVSDK found no autopilot on {self.url} within {timeout_s} s"
                " (compid must be 1; for udpin the vehicle must send first)"
            )
        self._system = system
        self._action = Action(system)
        self._offboard = Offboard(system)
        self._telemetry = MTelemetry(system)
        tm = self._telemetry
        for sub, unsub, cb in (
            (tm.subscribe_position_velocity_ned, tm.unsubscribe_position_velocity_ned, self._on_position),
            (tm.subscribe_attitude_euler, tm.unsubscribe_attitude_euler, self._on_attitude),
            (tm.subscribe_attitude_angular_velocity_body, tm.unsubscribe_attitude_angular_velocity_body, self._on_rates),
            (tm.subscribe_armed, tm.unsubscribe_armed, self._on_armed),
            (tm.subscribe_flight_mode, tm.unsubscribe_flight_mode, self._on_mode),
            (tm.subscribe_landed_state, tm.unsubscribe_landed_state, self._on_landed),
            (tm.subscribe_health, tm.unsubscribe_health, self._on_health),
        ):
            self._subs.append((unsub, sub(cb)))

    async def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> None:
        """Request the telemetry rates, then wait for health.is_local_position_ok and a position sample."""
        self._require()
        tm = self._telemetry
        for setter, hz in ((tm.set_rate_position_velocity_ned, POSITION_RATE_HZ), (tm.set_rate_attitude_euler, ATTITUDE_RATE_HZ),
                           (tm.set_rate_landed_state, LANDED_RATE_HZ)):
            try:
                await asyncio.to_thread(setter, hz)
            except Exception as exc:  # noqa: BLE001 - a refused rate is reported, not fatal
                self.rate_errors.append(str(exc))
        await self._wait_for(
            lambda: self._health is not None and self._health.is_local_position_ok and self._tel.has_position,
            False, timeout_s, 0.5,
            lambda: f"MAVSDK vehicle on {self.url} not ready within {timeout_s} s (local position ok:"
                    f" {getattr(self._health, 'is_local_position_ok', None)}, position received: {self._tel.has_position})")

    def _require(self) -> None:
        if self._closed:
            raise LinkClosed(f"MAVSDK vehicle on {self.url} closed")
        if self._system is None:
            raise LinkError(f"MAVSDK vehicle on {self.url}: call connect() first")

    async def close(self) -> None:
        """Unsubscribe, destroy the plugins and the MAVSDK instance (stops MAVSDK's setpoint re-sends)."""
        if self._closed:
            return
        self._closed = True
        for unsub, handle in self._subs:
            try:
                unsub(handle)
            except Exception:  # noqa: BLE001 - teardown must finish
                pass
        self._subs.clear()
        for plugin in (self._offboard, self._action, self._telemetry):
            if plugin is not None:
                try:
                    plugin.destroy()
                except Exception:  # noqa: BLE001
                    pass
        if self._mav is not None:
            await asyncio.to_thread(self._mav.destroy)
        self._mav = self._system = self._offboard = self._action = self._telemetry = None
        with self._lock:
            waiters, self._pos_waiters, self._state_waiters = self._pos_waiters + self._state_waiters, [], []
        for f in waiters:
            if not f.done():
                f.set_exception(LinkClosed("MAVSDK vehicle closed"))

    async def __aenter__(self) -> "MavsdkVehicle":
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ---- state -----------------------------------------------------------------------------
    def telemetry(self) -> Telemetry:
        with self._lock:
            return self._tel

    def is_connected(self) -> bool:
        """MAVSDK's view: a HEARTBEAT within its 3 s timeout."""
        return self._system is not None and not self._closed and bool(self._system.is_connected())

    @property
    def system_id(self) -> int:
        """The autopilot's MAVLink system id (0 before connect)."""
        return int(self._system.get_system_id()) if self._system is not None else 0

    @property
    def flavour(self) -> str:
        """"px4", "ardupilot" or "other" (``links.mavlink.modes.Flavour`` values)."""
        if self._system is None:
            return "other"
        name = self._system.autopilot_type().name
        return {"PX4": "px4", "ARDUPILOT": "ardupilot"}.get(name, "other")

    async def wait_telemetry(self, timeout_s: float = TELEMETRY_WAIT_TIMEOUT_S) -> Telemetry:
        try:
            await self._wait_update(True, timeout_s)
        except TimeoutError:
            raise LinkTimeout(f"no telemetry from the MAVSDK vehicle on {self.url} within {timeout_s} s") from None
        return self.telemetry()

    async def _wait_for(self, cond: Callable[[], bool], position: bool, timeout_s: float, max_wait_s: float,
                        timeout_text: Callable[[], str]) -> None:
        """Re-check ``cond`` on each position (``position``) or state update, at least every ``max_wait_s``,
        until it holds; LinkTimeout(timeout_text()) after ``timeout_s`` (built then, with the state then)."""
        deadline = self._clock() + timeout_s
        while not cond():
            remaining = deadline - self._clock()
            if remaining <= 0:
                raise LinkTimeout(timeout_text())
            try:
                await self._wait_update(position, min(remaining, max_wait_s))
            except TimeoutError:
                pass

    async def _confirm(self, what: str, cond: Callable[[Telemetry], bool], timeout_s: float = STATE_CONFIRM_TIMEOUT_S) -> None:
        def text() -> str:
            t = self.telemetry()
            return f"MAVSDK vehicle on {self.url}: {what} not confirmed within {timeout_s} s (mode {t.mode}, armed {t.armed})"

        await self._wait_for(lambda: cond(self.telemetry()), False, timeout_s, 0.5, text)

    async def _action_call(self, name: str, fn: Callable[..., Any], *args: Any) -> None:
        self._require()
        from mavsdk.plugins.action import ActionError
        from mavsdk.plugins.offboard import OffboardError

        try:
            await asyncio.to_thread(fn, *args)
        except (ActionError, OffboardError) as exc:
            result = exc.result.name
            if result in ("TIMEOUT", "CONNECTION_ERROR", "NO_SYSTEM"):
                raise LinkTimeout(f"MAVSDK {name} on {self.url}: {result}; is the vehicle still connected?") from exc
            raise CommandDenied(f"MAVSDK {name} on {self.url} failed: {result}", command=name, result=result) from exc

    # ---- actions ---------------------------------------------------------------------------
    async def arm(self) -> None:
        await self._action_call("arm", self._action.arm)
        await self._confirm("arming", lambda t: t.armed)

    async def disarm(self, force: bool = False) -> None:
        """Disarm; ``force`` uses MAVSDK's kill (ARM_DISARM p2 = 21196, disarms in the air)."""
        await self._action_call("kill" if force else "disarm", self._action.kill if force else self._action.disarm)
        await self._confirm("disarming", lambda t: not t.armed)

    async def takeoff(self, alt_m: float, wait: bool = True, timeout_s: float | None = None) -> None:
        """set_takeoff_altitude(alt_m) + takeoff; with ``wait``, until z rose by 0.9 × alt_m."""
        if not (math.isfinite(alt_m) and alt_m > 0):
            raise ValueError(f"takeoff altitude must be > 0 m, got {alt_m}")
        z0 = self._tel.p_enu_m[2] if self._tel.has_position else 0.0
        await self._action_call("set_takeoff_altitude", self._action.set_takeoff_altitude, float(alt_m))
        await self._action_call("takeoff", self._action.takeoff)
        if not wait:
            return
        limit = timeout_s if timeout_s is not None else TAKEOFF_TIMEOUT_MARGIN_S + TAKEOFF_TIMEOUT_PER_M_S * alt_m
        target = z0 + TAKEOFF_DONE_FRACTION * alt_m
        await self._wait_for(
            lambda: self._tel.has_position and self._tel.p_enu_m[2] >= target, True, limit, 1.0,
            lambda: f"MAVSDK takeoff to {alt_m} m not reached within {limit:.1f} s (z = {self._tel.p_enu_m[2]:.2f} m)")

    async def start_offboard(self) -> None:
        """offboard.start(): needs a prior set_* call (else NO_SETPOINT_SET); confirmed by flight mode."""
        if self.setpoints_sent == 0:
            raise LinkError("MAVSDK offboard.start() needs a setpoint first: call a send_*_setpoint method before start_offboard()")
        await self._action_call("offboard.start", self._offboard.start)
        await self._confirm("mode OFFBOARD", lambda t: t.mode == "OFFBOARD")

    async def hold(self) -> None:
        """Leave offboard to Hold (offboard.stop() if active, else action.hold())."""
        self._require()
        if self.telemetry().offboard:
            await self._action_call("offboard.stop", self._offboard.stop)
        else:
            await self._action_call("hold", self._action.hold)
        await self._confirm("mode HOLD", lambda t: t.mode == "HOLD")

    async def land(self) -> None:
        await self._action_call("land", self._action.land)

    # ---- setpoints (sync MAVSDK calls: pack + send, no blocking) -----------------------------
    def _offboard_call(self, fn_name: str, arg: Any) -> None:
        self._require()
        getattr(self._offboard, fn_name)(arg)
        self.setpoints_sent += 1
        self.last_setpoint_mono_s = self._clock()

    def send_setpoint(self, sp: Setpoint) -> None:
        """A typed ENU setpoint (links.vehicle_link) as its MAVSDK offboard call, converted once with
        links.frames (ENU -> NED); the one place this backend maps setpoints. Non-blocking.

        ==================================  ==========================================================
        setpoint                            MAVSDK call
        ==================================  ==========================================================
        AccelSetpoint with a_up_mps2        set_acceleration_ned(n, e, -a_up) (mask 0xC3F)
        AccelSetpoint with z_enu_m          refused: MAVSDK has no per-axis mask; the adapter gives a_up
        VelocitySetpoint                    set_velocity_ned(n, e, d, yaw) (0x9C7: MAVSDK always sends a
                                            yaw; without one the current heading is held)
        SpeedYawRateSetpoint                set_velocity_body(speed, 0, 0, yawspeed NED in deg/s)
        ==================================  ==========================================================
        """
        from mavsdk.plugins.offboard import AccelerationNed, VelocityBodyYawspeed, VelocityNedYaw

        t = type(sp)
        if t is AccelSetpoint:
            if sp.z_enu_m is not None:
                raise ValueError("MAVSDK has no 'acceleration x, y + position z' setpoint: send a_up_mps2 (the "
                                 "adapter's altitude loop, links.vehicle_link.altitude_hold_accel_enu)")
            n, e, d = frames.enu_to_ned((sp.ax_enu_mps2, sp.ay_enu_mps2, sp.a_up_mps2 or 0.0)).tolist()
            self._offboard_call("set_acceleration_ned", AccelerationNed(n, e, d))
        elif t is VelocitySetpoint:
            yaw = sp.yaw_enu_rad
            if yaw is None:
                yaw = self.telemetry().yaw_enu_rad
                if not math.isfinite(yaw):
                    yaw = math.pi / 2  # north, until attitude arrives
            n, e, d = frames.enu_to_ned((sp.vx_enu_mps, sp.vy_enu_mps, sp.vz_enu_mps)).tolist()
            self._offboard_call("set_velocity_ned", VelocityNedYaw(n, e, d, math.degrees(frames.yaw_enu_to_ned(yaw))))
        elif t is SpeedYawRateSetpoint:
            yawspeed_deg_s = math.degrees(frames.yaw_rate_enu_to_ned(sp.yaw_rate_enu_radps))
            self._offboard_call("set_velocity_body", VelocityBodyYawspeed(float(sp.speed_mps), 0.0, 0.0, yawspeed_deg_s))
        else:
            raise ValueError(f"{type(sp).__name__} has no MAVSDK form (a model input goes to the perfect autopilot only)")

    # convenience forms (scripts, tests): each builds one typed setpoint
    async def send_accel_setpoint_enu(self, a_enu_mps2: Sequence[float], z_enu_m: float | None = None) -> None:
        """Acceleration setpoint (u = υ̇ of Eq. sys), sent as set_acceleration_ned (mask 0xC3F).

        With ``z_enu_m`` the z acceleration comes from the altitude PD loop on the latest telemetry
        (:func:`links.vehicle_link.altitude_hold_accel_enu`); a 3-vector's z component is then replaced.
        """
        a = [float(c) for c in a_enu_mps2]
        if len(a) not in (2, 3) or not all(math.isfinite(c) for c in a):
            raise ValueError(f"a_enu_mps2 must be 2 or 3 finite components, got {a}")
        az = a[2] if len(a) == 3 else 0.0
        if z_enu_m is not None:
            if not math.isfinite(z_enu_m):
                raise ValueError(f"z_enu_m is not finite ({z_enu_m})")
            tel = self.telemetry()
            az = altitude_hold_accel_enu(z_enu_m, tel.p_enu_m[2], tel.v_enu_mps[2])
        self.send_setpoint(AccelSetpoint(a[0], a[1], a_up_mps2=az))

    async def send_velocity_setpoint_enu(self, v_enu_mps: Sequence[float], yaw_enu_rad: float | None = None) -> None:
        """set_velocity_ned (mask 0x9C7: MAVSDK always sends a yaw; without one, the current yaw is held)."""
        v = [float(c) for c in v_enu_mps]
        if len(v) not in (2, 3) or not all(math.isfinite(c) for c in v):
            raise ValueError(f"v_enu_mps must be 2 or 3 finite components, got {v}")
        self.send_setpoint(VelocitySetpoint(v[0], v[1], v[2] if len(v) == 3 else 0.0, yaw_enu_rad))

    async def send_body_velocity_setpoint(self, forward_mps: float, yaw_rate_enu_radps: float) -> None:
        """set_velocity_body (BODY_NED, mask 0x5C7): forward speed + yaw rate."""
        self.send_setpoint(SpeedYawRateSetpoint(float(forward_mps), float(yaw_rate_enu_radps)))


class _Now:
    """Marker: stamp this field with the receive time."""


_NOW = _Now()
