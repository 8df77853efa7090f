"""The emulator against MAVSDK 4.x (the native `mavsdk` binding) as a real third-party client.

Every flight goes over UDP on 127.0.0.1: MAVSDK listens (``udpin``) on a free port and the
emulator sends there, PX4-SITL style, or the emulator listens and MAVSDK uses ``udpout``. The two
quadrotor flights (PX4, ArduCopter) run concurrently to keep the suite fast, as do the rovers.
Motion profiles are timed by the clock (the commanded acceleration lasts 2 s); every *wait* is a
condition with a timeout.
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any, Awaitable, Callable

import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import (  # noqa: E402
    AccelerationNed,
    OffboardAsync,
    VelocityBodyYawspeed,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402

from sitl.emulator import Emulator, EmulatedVehicle, VehicleSpec  # noqa: E402
from sitl.flavours import ROVER_ACCEL_TEXT  # noqa: E402
from tests.support import free_udp_port  # noqa: E402

pytestmark = pytest.mark.realtime  # flies on the wall clock: one at a time (tests/conftest.py)

TAKEOFF_ALT_M = 1.5


async def poll(getter: Callable[[], Awaitable[Any]], predicate: Callable[[Any], bool], timeout_s: float,
               what: str, period_s: float = 0.02) -> Any:
    """Poll a MAVSDK getter (the native binding's getters return the last cached value)."""
    deadline = time.monotonic() + timeout_s
    value = None
    while time.monotonic() < deadline:
        value = await getter()
        if predicate(value):
            return value
        await asyncio.sleep(period_s)
    raise TimeoutError(f"{what}: not reached within {timeout_s} s (last value {value})")


async def until_time(t_mono: float) -> None:
    """Let a commanded profile run until a clock time (profile timing, not synchronisation)."""
    await asyncio.sleep(max(0.0, t_mono - time.monotonic()))


class Client:
    """One MAVSDK instance (a GCS, 245/190) connected to one vehicle."""

    def __init__(self, url: str) -> None:
        self.url = url

    async def __aenter__(self) -> "Client":
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await self._mavsdk.__aenter__()
        await self._mavsdk.add_any_connection(self.url)
        system = await self._mavsdk.first_autopilot(timeout_s=6.0)
        assert system is not None, f"MAVSDK found no autopilot on {self.url}"
        self.system = system
        self.telemetry = TelemetryAsync(system)
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self._mavsdk.__aexit__(*exc)

    async def wait_healthy(self) -> None:
        def ok(h: Any) -> bool:
            return (h.is_global_position_ok and h.is_local_position_ok and h.is_home_position_ok
                    and h.is_armable and h.is_gyrometer_calibration_ok)
        await poll(self.telemetry.health, ok, 8.0, "health all ok")

    async def ned(self) -> Any:
        return await self.telemetry.position_velocity_ned()


async def fly_quad(v: EmulatedVehicle) -> dict[str, float]:
    """Connect, health, arm, take off, offboard accel +1/-1 north, velocity, stop, land, disarmed."""
    px4 = v.flavour.autopilot_name == "px4"
    out: dict[str, float] = {}
    async with Client(v.client_url) as c:
        assert await c.system.get_system_id() == v.system_id
        await c.wait_healthy()
        await c.action.set_takeoff_altitude(TAKEOFF_ALT_M)
        if px4:  # PX4 keeps the takeoff altitude in MIS_TAKEOFF_ALT: MAVSDK wrote it through PARAM_SET
            assert v.params["MIS_TAKEOFF_ALT"] == pytest.approx(TAKEOFF_ALT_M)
        await c.action.arm()
        await poll(c.telemetry.armed, bool, 2.0, "armed")
        await c.action.takeoff()
        await poll(c.telemetry.in_air, bool, 4.0, "in air")
        await poll(c.ned, lambda p: p.position.down_m < -(TAKEOFF_ALT_M - 0.2), 8.0, "takeoff altitude")
        if px4:  # PX4 goes from TAKEOFF to Hold on its own
            await poll(c.telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 4.0, "HOLD after takeoff")
        # let the takeoff settle before the offboard profile (velocity near zero)
        await poll(c.ned, lambda p: abs(p.velocity.down_m_s) < 0.1, 4.0, "vertical speed settled")

        await c.offboard.set_acceleration_ned(AccelerationNed(0.0, 0.0, 0.0))
        await c.offboard.start()
        await poll(c.telemetry.flight_mode, lambda m: m == FlightMode.OFFBOARD, 2.0, "OFFBOARD in HEARTBEAT")
        p0 = (await c.ned()).position
        t0 = time.monotonic()
        await c.offboard.set_acceleration_ned(AccelerationNed(1.0, 0.0, 0.0))
        await until_time(t0 + 2.0)
        mid = await c.ned()
        out["v_north_at_2s"] = mid.velocity.north_m_s
        await c.offboard.set_acceleration_ned(AccelerationNed(-1.0, 0.0, 0.0))
        await until_time(t0 + 4.0)
        end = await c.ned()
        out["north_after_4s_m"] = end.position.north_m - p0.north_m
        out["east_after_4s_m"] = end.position.east_m - p0.east_m
        assert await c.offboard.is_active()

        await c.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.5, 0.0, 0.0))
        await poll(c.ned, lambda p: abs(p.velocity.east_m_s - 0.5) < 0.05 and abs(p.velocity.north_m_s) < 0.1,
                   3.0, "velocity setpoint east 0.5 m/s")
        await c.offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await poll(c.ned, lambda p: math.hypot(p.velocity.north_m_s, p.velocity.east_m_s) < 0.05, 3.0, "stopped")
        await c.offboard.stop()
        await poll(c.telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 2.0, "HOLD after offboard.stop")

        await c.action.land()
        await poll(c.telemetry.landed_state, lambda s: s == LandedState.ON_GROUND, 6.0, "landed")
        await poll(c.telemetry.armed, lambda a: not a, 4.0, "disarmed after landing")
    return out


def test_px4_and_arducopter_fly_the_offboard_profile_with_mavsdk(tmp_path):
    async def main():
        ports = [free_udp_port(), free_udp_port()]
        specs = [VehicleSpec(kind="quadrotor", autopilot="px4", instance=0, port=ports[0]),
                 VehicleSpec(kind="quadrotor", autopilot="ardupilot", instance=1, port=ports[1])]
        async with Emulator(specs, event_log=tmp_path / "events.jsonl") as emu:
            results = await asyncio.wait_for(asyncio.gather(*(fly_quad(v) for v in emu.vehicles)), 45.0)
            for v, r in zip(emu.vehicles, results):
                # +1 m/s^2 for 2 s then -1 m/s^2 for 2 s: 4 m north, at rest
                assert r["north_after_4s_m"] == pytest.approx(4.0, abs=0.3), (v.name, r)
                assert abs(r["east_after_4s_m"]) < 0.1, (v.name, r)
                assert r["v_north_at_2s"] == pytest.approx(2.0, abs=0.2), (v.name, r)
                assert not v.armed and v.sim.on_ground
                assert v.counters["setpoints_rejected"] == 0, v.counters
                assert v.counters["tick_errors"] == 0 and v.counters["handler_errors"] == 0
            px4, apm = emu.vehicles
            assert px4.events.of("disarmed")[-1]["reason"] == "auto_land"
            assert apm.events.of("disarmed")[-1]["reason"] == "auto_land"
            # MAVSDK talked each autopilot's dialect: PX4 NaN params, ArduPilot zeros
            px4_takeoff = [e for e in px4.events.of("command") if e["name"] == "MAV_CMD_NAV_TAKEOFF"][0]
            apm_takeoff = [e for e in apm.events.of("command") if e["name"] == "MAV_CMD_NAV_TAKEOFF"][0]
            assert px4_takeoff["params"][6] == "NaN"
            assert apm_takeoff["params"][6] == pytest.approx(TAKEOFF_ALT_M)
            assert emu.physics_errors == 0
        log = (tmp_path / "events.jsonl").read_text().splitlines()
        assert any('"event":"mode_change"' in line and '"new":"OFFBOARD"' in line for line in log)
        assert any('"event":"mode_change"' in line and '"new":"GUIDED"' in line for line in log)

    asyncio.run(main())


async def drive_ardurover(v: EmulatedVehicle) -> dict[str, Any]:
    out: dict[str, Any] = {}
    async with Client(v.client_url) as c:
        texts: list[str] = []

        async def collect() -> None:
            async for st in c.telemetry.subscribe_status_text():
                texts.append(st.text)

        collector = asyncio.create_task(collect())
        try:
            await c.wait_healthy()
            await c.action.arm()
            await c.offboard.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, 0.0))
            await c.offboard.start()
            await poll(c.telemetry.flight_mode, lambda m: m == FlightMode.OFFBOARD, 2.0, "GUIDED in HEARTBEAT")
            assert v.mode_name == "GUIDED"
            p0 = (await c.ned()).position
            t0 = time.monotonic()
            await until_time(t0 + 2.0)
            p1 = (await c.ned()).position
            out["east_m"], out["north_m"] = p1.east_m - p0.east_m, p1.north_m - p0.north_m
            yaw0 = (await c.telemetry.attitude_euler()).yaw_deg
            await c.offboard.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, -30.0))  # turn left (NED yaw rate < 0)
            await until_time(t0 + 3.5)
            out["yaw_change_deg"] = (await c.telemetry.attitude_euler()).yaw_deg - yaw0
            # acceleration is what ArduRover refuses: only a STATUSTEXT says so
            rejected0 = v.counters["setpoints_rejected"]
            await c.offboard.set_acceleration_ned(AccelerationNed(1.0, 0.0, 0.0))
            await poll(lambda: _async(texts), lambda t: any(ROVER_ACCEL_TEXT in s for s in t), 3.0,
                       "ArduRover STATUSTEXT for an acceleration setpoint")
            out["rejected"] = v.counters["setpoints_rejected"] - rejected0
            # the last accepted (turn-rate) target expires after 3 s: the rover stops by itself
            await poll(c.ned, lambda p: math.hypot(p.velocity.north_m_s, p.velocity.east_m_s) < 0.05, 6.0,
                       "rover stopped after the GUIDED timeout")
            out["guided_timeouts"] = v.counters["guided_timeouts"]
            await c.offboard.stop()
            await poll(c.telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 2.0, "HOLD")
            await c.action.disarm()
            await poll(c.telemetry.armed, lambda a: not a, 2.0, "disarmed")
        finally:
            collector.cancel()
    return out


async def _async(value: Any) -> Any:
    return value


async def drive_px4_rover(v: EmulatedVehicle) -> dict[str, Any]:
    out: dict[str, Any] = {}
    async with Client(v.client_url) as c:
        await c.wait_healthy()
        await c.action.arm()
        # 0.2 m/s north; the robot starts facing east and turns toward the velocity direction
        await c.offboard.set_velocity_ned(VelocityNedYaw(0.2, 0.0, 0.0, 0.0))
        await c.offboard.start()
        await poll(c.telemetry.flight_mode, lambda m: m == FlightMode.OFFBOARD, 2.0, "OFFBOARD")
        p0 = (await c.ned()).position
        await poll(c.ned, lambda p: p.position.north_m - p0.north_m > 0.4, 6.0, "0.4 m north")
        p1 = (await c.ned()).position
        out["east_m"] = p1.east_m - p0.east_m
        out["heading_deg"] = (await c.telemetry.heading()).heading_deg
        await c.offboard.stop()
        await poll(c.telemetry.flight_mode, lambda m: m == FlightMode.HOLD, 2.0, "HOLD")
        await c.action.disarm()
        await poll(c.telemetry.armed, lambda a: not a, 2.0, "disarmed")
    return out


def test_rovers_drive_with_mavsdk_setpoints_and_ardurover_refuses_acceleration():
    async def main():
        specs = [VehicleSpec(kind="ackermann", autopilot="ardupilot", instance=0, port=free_udp_port()),
                 # listen mode: the emulator binds a free port, MAVSDK uses udpout
                 VehicleSpec(kind="diffdrive", autopilot="px4", instance=1, link="listen", port=0)]
        async with Emulator(specs) as emu:
            car, bot = emu.vehicles
            assert bot.client_url.startswith("udpout://127.0.0.1:") and bot.port != 0
            r_car, r_bot = await asyncio.wait_for(asyncio.gather(drive_ardurover(car), drive_px4_rover(bot)), 40.0)
        # body velocity 1 m/s forward along yaw 0 (east) for 2 s: > 1.2 m east (speed-loop lag), no drift north
        assert r_car["east_m"] > 1.2 and abs(r_car["north_m"]) < 0.1, r_car
        assert r_car["yaw_change_deg"] < -15.0, r_car  # -30 deg/s for 1.5 s, heading decreasing in NED
        assert r_car["rejected"] >= 1 and r_car["guided_timeouts"] >= 1, r_car
        assert abs(r_bot["east_m"]) < 0.15 and abs(((r_bot["heading_deg"] + 180) % 360) - 180) < 10, r_bot

    asyncio.run(main())
