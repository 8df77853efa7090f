"""links.mavsdk_backend: MAVSDK 4.x native binding against a peer autopilot over real loopback UDP.

The peer is the small PX4-like ``PeerAutopilot`` of test_links_mavlink.py (commands ACKed to
MAVSDK's 245/190, mode in HEARTBEAT, a telemetry stream with healthy SYS_STATUS).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from typing import AsyncIterator

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

pytest.importorskip("mavsdk")

from links.errors import CommandDenied, LinkConfigError, LinkError, LinkTimeout  # noqa: E402
from links.mavlink import MASK_ACCEL_ONLY, MASK_BODY_VEL_YAWRATE, MASK_VEL_YAW  # noqa: E402
from links.mavsdk_backend import MavsdkVehicle  # noqa: E402
from links.vehicle_link import LandedState, VehicleLink  # noqa: E402
from tests.support import free_udp_port, until  # noqa: E402
from tests.test_links_mavlink import PeerAutopilot  # noqa: E402


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 30.0))


@contextlib.asynccontextmanager
async def mavsdk_and_peer(position_ned: tuple[float, float, float] | None = None,
                          deny: tuple[int, ...] = ()) -> AsyncIterator[tuple[MavsdkVehicle, PeerAutopilot]]:
    """MAVSDK listening on a free loopback port; the peer autopilot (at ``position_ned``, refusing the
    ``deny`` commands) streaming to it at 30 Hz. The vehicle is closed at the end."""
    port = free_udp_port()
    v = MavsdkVehicle(f"udpin://127.0.0.1:{port}")
    async with PeerAutopilot(f"udpout://127.0.0.1:{port}") as peer:
        if position_ned is not None:
            peer.position_ned = position_ned
        peer.deny.update(deny)
        peer.start_streaming(30.0)
        try:
            yield v, peer
        finally:
            await v.close()


def test_bad_url_is_a_config_error():
    with pytest.raises(LinkConfigError, match="udpin"):
        MavsdkVehicle("udp:14540")


def test_connect_arm_offboard_accel_hold_land_against_a_peer():
    async def main():
        async with mavsdk_and_peer(position_ned=(1.0, 2.0, -0.0)) as (v, peer):
            assert isinstance(v, VehicleLink)
            await v.connect()
            await v.wait_ready()
            # ready is a position and health; the landed state is its own stream (EXTENDED_SYS_STATE), which a
            # fresh-clone CI run beside a CPU-bound process read before its first sample had arrived
            await until(lambda: v.telemetry().landed_state is not LandedState.UNKNOWN, timeout_s=5.0,
                        what="MAVSDK's first landed state")
            tel = v.telemetry()
            assert tel.p_enu_m == pytest.approx((2.0, 1.0, 0.0))
            assert tel.landed_state is LandedState.ON_GROUND and tel.mode == "HOLD" and not tel.armed
            assert tel.t_position_mono_s <= time.monotonic()
            # the streams MAVSDK was asked for reach the vehicle as SET_MESSAGE_INTERVAL
            assert peer.intervals.get(32) == pytest.approx(1e6 / 50.0)
            await v.arm()
            assert peer.armed and v.telemetry().armed
            with pytest.raises(LinkError, match="setpoint first"):
                await v.start_offboard()
            await v.send_accel_setpoint_enu((0.5, -0.25))  # east 0.5, south 0.25
            await v.start_offboard()
            assert v.telemetry().mode == "OFFBOARD" and peer.custom_mode == 393216
            sp = peer.setpoints[-1]
            assert (sp.type_mask, sp.afx, sp.afy, sp.afz) == (MASK_ACCEL_ONLY, -0.25, 0.5, 0.0)
            # MAVSDK re-sends the last setpoint by itself (20 Hz): the count grows with no call of ours
            calls, n0 = v.setpoints_sent, len(peer.setpoints)
            await until(lambda: len(peer.setpoints) >= n0 + 5, timeout_s=3.0, what="MAVSDK's own re-sends")
            assert v.setpoints_sent == calls
            # altitude held through the PD loop: peer is at z=0 below a 1 m target -> climb (NED down < 0)
            await v.send_accel_setpoint_enu((0.0, 0.0), z_enu_m=1.0)
            await until(lambda: peer.setpoints[-1].afz < 0.0)
            await v.send_velocity_setpoint_enu((1.0, 0.0), yaw_enu_rad=0.0)
            await until(lambda: peer.setpoints[-1].type_mask == MASK_VEL_YAW)
            sp = peer.setpoints[-1]
            assert (sp.vx, sp.vy) == pytest.approx((0.0, 1.0)) and sp.yaw == pytest.approx(math.pi / 2)
            await v.send_body_velocity_setpoint(0.7, 0.2)
            await until(lambda: peer.setpoints[-1].type_mask == MASK_BODY_VEL_YAWRATE)
            sp = peer.setpoints[-1]
            assert sp.coordinate_frame == 8 and sp.vx == pytest.approx(0.7) and sp.yaw_rate == pytest.approx(-0.2, abs=1e-6)
            await v.hold()
            assert v.telemetry().mode == "HOLD" and peer.custom_mode == 50593792
            await v.land()
            assert peer.commands[-1].command == mav.MAV_CMD_NAV_LAND
            await v.disarm()
            assert not peer.armed

    run(main())


def test_takeoff_uses_mis_takeoff_alt_and_waits_for_the_climb():
    async def main():
        async with mavsdk_and_peer() as (v, peer):
            await v.connect()
            await v.wait_ready()
            await v.arm()
            await v.takeoff(1.5, timeout_s=5.0)
            assert peer.params["MIS_TAKEOFF_ALT"] == pytest.approx(1.5)
            assert v.telemetry().p_enu_m[2] == pytest.approx(1.5)

    run(main())


def test_denied_arm_and_no_autopilot():
    async def main():
        async with mavsdk_and_peer(deny=(mav.MAV_CMD_COMPONENT_ARM_DISARM,)) as (v, _peer):
            await v.connect()
            with pytest.raises(CommandDenied, match="COMMAND_DENIED"):
                await v.arm()
        lonely = MavsdkVehicle(f"udpin://127.0.0.1:{free_udp_port()}")
        with pytest.raises(LinkTimeout, match="no autopilot"):
            await lonely.connect(timeout_s=0.3)

    run(main())
