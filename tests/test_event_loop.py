"""mission.eventloop: the app's loop choice, and what the app uses on uvloop: MAVLink over UDP to the emulator
(tick reads included), the Zenoh feed's thread-to-loop wake (call_soon_threadsafe), a child process, a signal
handler, the MAVSDK backend. (``coneguard demo`` and ``run`` take ``auto``: tests/test_demo.py flies it.)"""

from __future__ import annotations

import asyncio
import os
import signal
import sys
import threading

import pytest

from mission import eventloop
from mission.config import ConfigError, parse_config

pytestmark = pytest.mark.realtime  # flies the emulator on the wall clock (tests/conftest.py)
uvloop = pytest.importorskip("uvloop")


def test_the_choice_resolves_and_a_bad_one_is_refused():
    assert eventloop.loop_factory("asyncio") is None
    assert eventloop.loop_factory("auto") is uvloop.new_event_loop  # installed here
    assert eventloop.loop_factory("uvloop") is uvloop.new_event_loop
    with pytest.raises(ValueError, match="'tokio' unknown"):
        eventloop.loop_factory("tokio")

    async def kind() -> str:
        return type(asyncio.get_running_loop()).__module__

    assert eventloop.run(kind(), "uvloop").startswith("uvloop")
    assert eventloop.run(kind(), "asyncio").startswith("asyncio")
    base = {"version": 1, "vehicles": [{"name": "quad", "kind": "quadrotor", "link": "udpin://127.0.0.1:14540",
                                        "reference": {"type": "circle", "center_enu_m": [0.0, 0.0], "radius_m": 1.0,
                                                      "omega_radps": 0.5}}]}
    assert parse_config(base).app.event_loop == "auto"
    with pytest.raises(ConfigError) as e:
        parse_config({**base, "app": {"event_loop": "tokio"}})
    assert e.value.key == "app.event_loop"


def test_mavlink_to_the_emulator_with_tick_reads_on_uvloop():
    from links.mavlink import MavlinkLink, Vehicle
    from sitl.emulator import Emulator, VehicleSpec

    async def main() -> None:
        async with Emulator([VehicleSpec(kind="quadrotor", autopilot="px4", link="listen", port=0)]) as emu:
            ev = emu.vehicles[0]
            async with MavlinkLink(f"udpout://127.0.0.1:{ev.port}") as link:
                v = Vehicle.on(link, ev.system_id)
                await v.connect()
                await v.wait_ready()
                for _ in range(15):  # ticks: the socket out of uvloop's poll handle, read at the tick
                    v.tick_telemetry()
                    assert link.tick_reading
                    v.velocity_setpoint_enu((0.0, 0.0))
                    await asyncio.sleep(0.02)
                await asyncio.wait_for(v.arm(), 3.0)  # its ACK: events back at once
                assert ev.armed and link.counters["command_timeouts"] == 0
                v.tick_telemetry()
                assert link.counters["rx_datagrams"] == ev.counters["tx_datagrams"]
                assert ev.counters["setpoints_accepted"] >= 10

    eventloop.run(asyncio.wait_for(main(), 30.0), "uvloop")


def test_child_process_signal_and_thread_wakes_on_uvloop():
    async def main() -> None:
        loop = asyncio.get_running_loop()
        child = await asyncio.create_subprocess_exec(sys.executable, "-c", "print(6 * 7)",
                                                     stdout=asyncio.subprocess.PIPE)
        out, _ = await child.communicate()
        assert out.strip() == b"42" and child.returncode == 0
        got: asyncio.Future[str] = loop.create_future()
        loop.add_signal_handler(signal.SIGUSR1, lambda: got.done() or got.set_result("signal"))
        try:
            os.kill(os.getpid(), signal.SIGUSR1)
            assert await asyncio.wait_for(got, 2.0) == "signal"
        finally:
            loop.remove_signal_handler(signal.SIGUSR1)
        woke: asyncio.Future[str] = loop.create_future()
        threading.Thread(target=lambda: loop.call_soon_threadsafe(woke.set_result, "thread")).start()
        assert await asyncio.wait_for(woke, 2.0) == "thread"

    eventloop.run(main(), "uvloop")


def test_zenoh_feed_on_uvloop():
    from links.zenoh_feed import DEFAULT_POSE_KEY, PoseFeed, PosePublisher, open_session
    from tests.support import free_tcp_port

    port = free_tcp_port()
    pub_s = open_session(connect=[], listen=[f"tcp/127.0.0.1:{port}"])
    sub_s = open_session(connect=[f"tcp/127.0.0.1:{port}"])

    async def main() -> None:
        async with PoseFeed(sub_s, DEFAULT_POSE_KEY) as feed:  # callbacks on Zenoh's threads -> the loop
            pub = PosePublisher(pub_s)
            for _ in range(200):
                pub.publish("obst1", 1.0, (1.0, 2.0, 0.0))
                try:
                    s = await feed.wait_next("obst1", timeout_s=0.05)
                    break
                except Exception:  # noqa: BLE001 - the route between the sessions is still being set up
                    continue
            else:
                raise AssertionError("no pose over Zenoh on uvloop")
            assert s.p_enu_m == (1.0, 2.0, 0.0) and not feed.drops

    try:
        eventloop.run(main(), "uvloop")
    finally:
        sub_s.close()
        pub_s.close()


def test_mavsdk_backend_on_uvloop():
    pytest.importorskip("mavsdk")
    from links.mavsdk_backend import MavsdkVehicle
    from sitl.emulator import Emulator, VehicleSpec

    async def main() -> None:
        async with Emulator([VehicleSpec(kind="quadrotor", autopilot="px4", link="listen", port=0)]) as emu:
            ev = emu.vehicles[0]
            v = MavsdkVehicle(f"udpout://127.0.0.1:{ev.port}")
            try:
                await v.connect()
                await v.wait_ready()
                await v.arm()
                assert ev.armed and v.telemetry().armed
            finally:
                await v.close()

    eventloop.run(asyncio.wait_for(main(), 60.0), "uvloop")
