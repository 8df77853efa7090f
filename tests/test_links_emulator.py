"""links.mavlink and links.mavsdk_backend against the emulator (sitl.emulator) over real UDP on 127.0.0.1.

Each test starts an in-process emulator whose vehicle listens on an ephemeral port (link="listen",
port=0) and connects with ``udpout://``; assertions are on what the emulator accepted and on
the telemetry that came back.
"""

from __future__ import annotations

import asyncio
from typing import Any, Awaitable, Callable

import pytest

emulator = pytest.importorskip("sitl.emulator")
pytestmark = pytest.mark.realtime  # flies on the wall clock: one at a time (tests/conftest.py)
Emulator, VehicleSpec = emulator.Emulator, emulator.VehicleSpec

from links.errors import LinkTimeout  # noqa: E402
from links.mavlink import MavlinkLink, Signing, Vehicle  # noqa: E402
from links.mavlink.modes import Flavour  # noqa: E402
from links.vehicle_link import LandedState, VehicleLink  # noqa: E402
from tests.support import until  # noqa: E402

SETPOINT_PERIOD_S = 0.02  # 50 Hz, the controller's rate


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 45.0))


class Streamer:
    """Streams one setpoint kind at 50 Hz on a deadline schedule until stopped (the app's job)."""

    def __init__(self, send: Callable[[], Awaitable[None]]) -> None:
        self._send = send
        self._task: asyncio.Task[None] | None = None

    async def _loop(self) -> None:
        loop = asyncio.get_running_loop()
        t = loop.time()
        while True:
            await self._send()
            t += SETPOINT_PERIOD_S
            await asyncio.sleep(max(0.0, t - loop.time()))

    async def __aenter__(self) -> "Streamer":
        await self._send()  # one before start_offboard (PX4 and MAVSDK require it)
        self._task = asyncio.ensure_future(self._loop())
        return self

    async def __aexit__(self, *exc: object) -> None:
        assert self._task is not None
        self._task.cancel()
        try:
            await self._task
        except asyncio.CancelledError:
            pass


async def fly_quadrotor(v: VehicleLink, ev: Any) -> None:
    """connect → ready → arm → takeoff → accel offboard east → hold → land, with checks."""
    await v.connect()
    await v.wait_ready()
    assert v.telemetry().landed_state is LandedState.ON_GROUND
    await v.arm()
    assert v.telemetry().armed and ev.armed
    await v.takeoff(1.0)
    assert v.telemetry().p_enu_m[2] >= 0.85
    async with Streamer(lambda: v.send_accel_setpoint_enu((0.6, 0.0), z_enu_m=1.0)):
        await v.start_offboard()
        assert v.telemetry().offboard
        # the emulator accepts the setpoints and the vehicle accelerates east at the held altitude
        await until(lambda: v.telemetry().v_enu_mps[0] > 0.3, 4.0, "eastward velocity from the accel setpoint")
    tel = v.telemetry()
    assert abs(tel.v_enu_mps[1]) < 0.15 and abs(tel.p_enu_m[2] - 1.0) < 0.3
    assert ev.counters["setpoints_accepted"] >= 5 and ev.counters["setpoints_rejected"] == 0
    # telemetry agrees with the emulator's truth (ENU both sides; reported = truth + noise)
    assert tel.p_enu_m[0] == pytest.approx(float(ev.sim.p_enu_m[0]), abs=0.2)
    await v.hold()
    assert not v.telemetry().offboard
    await v.land()
    await until(lambda: v.telemetry().landed_state in (LandedState.LANDING, LandedState.ON_GROUND), 3.0, "landing")


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_mavlink_quadrotor_flies_accel_offboard(autopilot: str):
    async def main():
        async with Emulator([VehicleSpec(kind="quadrotor", autopilot=autopilot, link="listen", port=0)]) as emu:
            ev = emu.vehicles[0]
            async with MavlinkLink(f"udpout://127.0.0.1:{ev.port}") as link:
                v = Vehicle.on(link, ev.system_id)
                await fly_quadrotor(v, ev)
                assert v.flavour is (Flavour.PX4 if autopilot == "px4" else Flavour.ARDUPILOT)
                assert link.counters["bad_crc"] == 0 and link.counters["command_timeouts"] == 0

    run(main())


def test_mavsdk_backend_flies_the_px4_quadrotor():
    pytest.importorskip("mavsdk")
    from links.mavsdk_backend import MavsdkVehicle

    async def main():
        async with Emulator([VehicleSpec(kind="quadrotor", autopilot="px4", link="listen", port=0)]) as emu:
            ev = emu.vehicles[0]
            v = MavsdkVehicle(f"udpout://127.0.0.1:{ev.port}")
            try:
                await fly_quadrotor(v, ev)
                assert v.flavour == "px4"
            finally:
                await v.close()

    run(main())


@pytest.mark.parametrize(
    ("kind", "autopilot"),
    [("ackermann", "ardupilot"), ("diffdrive", "px4"), ("diffdrive", "ardupilot"), ("ackermann", "px4")],
)
def test_mavlink_rovers_accept_their_setpoints(kind: str, autopilot: str):
    """ArduRover: BODY_NED speed + yaw rate (0x5C7); PX4 rovers: a LOCAL_NED velocity vector."""

    async def main():
        async with Emulator([VehicleSpec(kind=kind, autopilot=autopilot, link="listen", port=0)]) as emu:
            ev = emu.vehicles[0]
            async with MavlinkLink(f"udpout://127.0.0.1:{ev.port}") as link:
                v = Vehicle.on(link, ev.system_id)
                await v.connect()
                await v.wait_ready()
                await v.arm()
                if autopilot == "ardupilot":
                    send = lambda: v.send_body_velocity_setpoint(0.5, 0.0)  # noqa: E731
                else:
                    send = lambda: v.send_velocity_setpoint_enu((0.5, 0.0), yaw_enu_rad=0.0)  # noqa: E731
                async with Streamer(send):
                    await v.start_offboard()
                    assert v.mode == ("GUIDED" if autopilot == "ardupilot" else "OFFBOARD")
                    await until(lambda: v.telemetry().v_enu_mps[0] > 0.25, 4.0, "rover moving east")
                assert ev.counters["setpoints_accepted"] >= 5 and ev.counters["setpoints_rejected"] == 0
                assert abs(v.telemetry().p_enu_m[1]) < 0.2
                await v.hold()
                await v.disarm()
                assert not ev.armed

    run(main())


def test_signed_link_commands_the_emulator_and_an_unsigned_one_cannot():
    key = bytes(range(32))

    async def main():
        spec = VehicleSpec(kind="quadrotor", autopilot="px4", link="listen", port=0, signing_key=key)
        async with Emulator([spec]) as emu:
            ev = emu.vehicles[0]
            async with MavlinkLink(f"udpout://127.0.0.1:{ev.port}", signing=Signing(key.hex(), link_id=3)) as link:
                v = Vehicle.on(link, ev.system_id)
                hb = await v.wait_heartbeat()
                assert hb._signed
                await v.arm()
                assert ev.armed
                await v.disarm()
            async with MavlinkLink(f"udpout://127.0.0.1:{ev.port}") as plain:
                v = Vehicle.on(plain, ev.system_id)
                await v.wait_heartbeat()  # unsigned side still hears the (signed) vehicle
                with pytest.raises(LinkTimeout, match="COMMAND_ACK"):
                    await v.command(400, 1.0, ack_timeout_s=0.2, attempts=2)
                assert not ev.armed

    run(main())


def test_udpin_link_with_a_px4_sitl_style_vehicle_and_the_backend_factory():
    """PX4-SITL style: the vehicle sends to our udpin port (bound first on port 0, so no race)."""
    from links.errors import LinkConfigError
    from links.backends import connect_vehicle

    async def main():
        async with MavlinkLink("udpin://127.0.0.1:0") as link:
            spec = VehicleSpec(kind="diffdrive", autopilot="px4", link="connect", port=link.local_addr[1])
            async with Emulator([spec]) as emu:
                ev = emu.vehicles[0]
                v = Vehicle.on(link, ev.system_id)
                await v.connect()
                await v.wait_ready()
                await v.arm()
                assert ev.armed and v.telemetry().has_position
                await v.disarm()
        # the config-selectable factory, both backends, against a listening emulator
        async with Emulator([VehicleSpec(kind="quadrotor", autopilot="px4", link="listen", port=0)]) as emu:
            ev = emu.vehicles[0]
            for backend in ("mavlink", "mavsdk"):
                v = await connect_vehicle(backend, f"udpout://127.0.0.1:{ev.port}", ev.system_id)
                try:
                    await v.arm()
                    assert ev.armed
                    await v.disarm()
                finally:
                    await v.close()
            with pytest.raises(LinkConfigError, match="allowed"):
                await connect_vehicle("grpc", "udpin://127.0.0.1:1")

    run(main())
