"""links.mavlink against a second MavlinkLink acting as the autopilot, over real UDP on 127.0.0.1.

The peer (``PeerAutopilot``) is a deliberately small vehicle: it answers commands the way
docs/mavlink.md describes (ACK addressed to the sender, mode in HEARTBEAT), records what it receives,
and can be told to drop, deny or delay. Once ``sitl.emulator`` exists, test_links_emulator.py
runs the same link against the real emulator.
"""

from __future__ import annotations

import asyncio
import math
import os
import socket
import time
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from links.errors import CommandDenied, LinkClosed, LinkConfigError, LinkError, LinkTimeout
from links.mavlink import (
    MASK_ACCEL_ONLY,
    MASK_ACCEL_XY_POS_Z,
    MASK_BODY_VEL_YAWRATE,
    MASK_VEL_YAW,
    HeartbeatSpec,
    MavlinkLink,
    Signing,
    Vehicle,
    parse_url,
)
from links.mavlink.modes import Flavour, decode_mode, encode_mode, px4_custom_mode
from links.vehicle_link import LandedState, VehicleLink
from tests.support import until

KEY = "a1" * 32
WAIT_S = 3.0


class PeerAutopilot:
    """A minimal autopilot on its own MavlinkLink (sysid/compid 1 by default)."""

    def __init__(self, url: str, *, sysid: int = 1, autopilot: int = mav.MAV_AUTOPILOT_PX4, mav_type: int = mav.MAV_TYPE_QUADROTOR,
                 signing: Signing | None = None) -> None:
        self.autopilot, self.mav_type = autopilot, mav_type
        self.armed = False
        self.custom_mode = px4_custom_mode(4, 3) if autopilot == mav.MAV_AUTOPILOT_PX4 else 0
        self.link = MavlinkLink(url, sysid=sysid, compid=1, heartbeat=self._hb(), signing=signing, heartbeat_period_s=0.2)
        self.commands: list[Any] = []
        self.setpoints: list[Any] = []
        self.intervals: dict[int, float] = {}
        self.params: dict[str, float] = {}
        self.drop_first = 0
        self.deny: set[int] = set()
        self.in_progress: set[int] = set()
        self.ack_target: tuple[int, int] | None = None  # override ACK addressing
        self.position_ned = (0.0, 0.0, 0.0)
        self.link.add_handler(self._on)

    def _hb(self) -> HeartbeatSpec:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        return HeartbeatSpec(self.mav_type, self.autopilot, base, self.custom_mode, 4 if self.armed else 3)

    def _state_changed(self) -> None:
        self.link.heartbeat_spec = self._hb()
        self.link.send_heartbeat()  # out-of-band heartbeat on change (docs/mavlink.md, "Parameters")

    def ack(self, m: Any, result: int) -> None:
        ts, tc = self.ack_target or (m.get_srcSystem(), m.get_srcComponent())
        self.link.send(mav.MAVLink_command_ack_message(m.command, result, 0, 0, ts, tc), m.get_srcSystem())

    def _on(self, m: Any, _t: float) -> None:
        name = m.get_type()
        if name == "COMMAND_LONG" and m.target_system == self.link.sysid:
            self.commands.append(m)
            if self.drop_first > 0:
                self.drop_first -= 1
                return
            if m.command in self.deny:
                self.ack(m, mav.MAV_RESULT_DENIED)
                return
            if m.command in self.in_progress:
                self.ack(m, mav.MAV_RESULT_IN_PROGRESS)
            if m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = m.param1 == 1.0
            elif m.command == mav.MAV_CMD_DO_SET_MODE:
                self.custom_mode = px4_custom_mode(int(m.param2), int(m.param3)) if self.autopilot == mav.MAV_AUTOPILOT_PX4 else int(m.param2)
            elif m.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.intervals[int(m.param1)] = m.param2
            elif m.command == mav.MAV_CMD_NAV_TAKEOFF and math.isnan(m.param7):
                # PX4 semantics: NaN altitude means MIS_TAKEOFF_ALT; the peer "teleports" up
                self.position_ned = (0.0, 0.0, -self.params.get("MIS_TAKEOFF_ALT", 2.5))
            self.ack(m, mav.MAV_RESULT_ACCEPTED)
            self._state_changed()
        elif name == "SET_POSITION_TARGET_LOCAL_NED":
            self.setpoints.append(m)
        elif name == "PARAM_SET":
            pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            self.params[pid] = m.param_value
            self.link.send(mav.MAVLink_param_value_message(pid.encode(), m.param_value, m.param_type, 1, 0))

    def send_position_ned(self, x: float, y: float, z: float, vx: float = 0.0, vy: float = 0.0, vz: float = 0.0) -> None:
        self.link.send(mav.MAVLink_local_position_ned_message(self.link.time_boot_ms(), x, y, z, vx, vy, vz))

    def start_streaming(self, rate_hz: float = 50.0) -> None:
        """Stream a hovering-vehicle telemetry set (what MAVSDK needs for health and position)."""

        async def loop() -> None:
            sensors = 0x1 | 0x2 | 0x4 | 0x20 | (1 << 28)  # gyro, accel, mag, GPS, prearm
            while True:
                self.send_position_ned(*self.position_ned)
                self.link.send(mav.MAVLink_attitude_message(self.link.time_boot_ms(), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
                self.link.send(mav.MAVLink_sys_status_message(sensors, sensors, sensors, 500, 12000, -1, -1, 0, 0, 0, 0, 0, 0))
                self.link.send(mav.MAVLink_extended_sys_state_message(0, mav.MAV_LANDED_STATE_ON_GROUND))
                await asyncio.sleep(1.0 / rate_hz)

        self._stream_task = asyncio.ensure_future(loop())

    async def __aenter__(self) -> "PeerAutopilot":
        await self.link.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        task = getattr(self, "_stream_task", None)
        if task is not None:
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass
        await self.link.close()


async def gcs_and_peer(**peer_kw: Any) -> tuple[MavlinkLink, PeerAutopilot]:
    """GCS listens (udpin on an ephemeral loopback port), the peer connects to it (udpout)."""
    gcs = await MavlinkLink("udpin://127.0.0.1:0", signing=peer_kw.pop("gcs_signing", None)).open()
    peer = PeerAutopilot(f"udpout://127.0.0.1:{gcs.local_addr[1]}", **peer_kw)
    await peer.link.open()
    return gcs, peer


async def read_fd(fd: int, timeout_s: float = WAIT_S) -> bytes:
    """Read what is available on ``fd`` through the loop (no thread left blocked if nothing comes)."""
    loop = asyncio.get_running_loop()
    fut: asyncio.Future[bytes] = loop.create_future()

    def readable() -> None:
        if not fut.done():
            fut.set_result(os.read(fd, 65536))

    loop.add_reader(fd, readable)
    try:
        return await asyncio.wait_for(fut, timeout_s)
    finally:
        loop.remove_reader(fd)


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 20.0))


# ---------------------------------------------------------------------------------------------
# URLs, masks, modes (no sockets)


def test_url_parsing_and_bind_rules():
    u = parse_url("udpin://:14540")
    assert (u.scheme, u.bind_host, u.bind_port) == ("udpin", "127.0.0.1", 14540)
    u = parse_url("udpout://127.0.0.1:14550")
    assert (u.host, u.port, u.bind_host, u.bind_port) == ("127.0.0.1", 14550, "127.0.0.1", 0)
    with pytest.raises(LinkConfigError, match="bind"):
        parse_url("udpout://10.1.2.3:14550")
    u = parse_url("udpout://10.1.2.3:14550?bind=10.1.2.4:7000")
    assert (u.bind_host, u.bind_port) == ("10.1.2.4", 7000)
    u = parse_url("serial:///dev/ttyACM0:921600")
    assert (u.device, u.baud) == ("/dev/ttyACM0", 921600)
    for bad, word in [("udp://127.0.0.1:1", "udpin"), ("udpin://127.0.0.1", "port"), ("udpin://1.2.3.4:99999", "range"),
                      ("tcp://x:1", "scheme"), ("14540", "invalid"), ("serial:///dev/x:fast", "baud")]:
        with pytest.raises(LinkConfigError, match=word):
            parse_url(bad)


def test_type_masks_mean_what_their_names_say():
    def used(mask: int) -> set[str]:
        names = ["x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "force", "yaw", "yaw_rate"]
        # bit 9 (FORCE) is a flag, not a field: clear means "accelerations, not forces"
        assert not mask & (1 << 9)
        return {n for i, n in enumerate(names) if not mask & (1 << i) and n != "force"}

    assert used(MASK_ACCEL_ONLY) == {"afx", "afy", "afz"} and MASK_ACCEL_ONLY == 0xC3F
    assert used(MASK_ACCEL_XY_POS_Z) == {"z", "afx", "afy"}
    assert used(MASK_BODY_VEL_YAWRATE) == {"vx", "vy", "vz", "yaw_rate"} and MASK_BODY_VEL_YAWRATE == 0x5C7
    assert used(MASK_VEL_YAW) == {"vx", "vy", "vz", "yaw"}


def test_mode_tables_match_mavlink_md():
    px4 = encode_mode("OFFBOARD", Flavour.PX4, 2)
    assert (px4.param2, px4.param3, px4.custom_mode) == (6.0, 0.0, 393216)
    assert encode_mode("HOLD_ROLE", Flavour.PX4, 2).custom_mode == 50593792
    assert decode_mode(50593792, Flavour.PX4, 2) == "HOLD" and decode_mode(100925440, Flavour.PX4, 2) == "LAND"
    assert decode_mode(393216, Flavour.PX4, 2, base_mode=0) == "UNKNOWN"  # no CUSTOM_MODE_ENABLED bit
    assert encode_mode("OFFBOARD_ROLE", Flavour.ARDUPILOT, 2).param2 == 4.0  # ArduCopter GUIDED
    assert encode_mode("OFFBOARD_ROLE", Flavour.ARDUPILOT, 10).param2 == 15.0  # ArduRover GUIDED
    assert encode_mode("HOLD_ROLE", Flavour.ARDUPILOT, 2).param2 == 17.0  # BRAKE, as MAVSDK 4.1.0
    assert encode_mode("HOLD_ROLE", Flavour.ARDUPILOT, 10).param2 == 4.0
    assert decode_mode(15, Flavour.ARDUPILOT, 10) == "GUIDED" and decode_mode(15, Flavour.ARDUPILOT, 2) == "UNKNOWN(15)"
    with pytest.raises(LinkConfigError, match="allowed"):
        encode_mode("WARP", Flavour.PX4, 2)
    with pytest.raises(LinkConfigError, match="MAV_TYPE"):
        encode_mode("GUIDED", Flavour.ARDUPILOT, 1)


# ---------------------------------------------------------------------------------------------
# connection, heartbeat, telemetry


def test_heartbeats_both_ways_and_vehicle_identity():
    async def main():
        gcs, peer = await gcs_and_peer()
        async with gcs, peer:
            v = Vehicle.on(gcs, 1)
            assert isinstance(v, VehicleLink)
            await v.wait_heartbeat()
            assert v.flavour is Flavour.PX4 and v.mav_type == mav.MAV_TYPE_QUADROTOR and v.mode == "HOLD" and not v.armed
            assert math.isnan(v.fill)
            # our heartbeat reaches the peer as soon as it has spoken (udpin learns the address then)
            await until(lambda: peer.link.latest(255, "HEARTBEAT", 190) is not None, what="GCS heartbeat at the peer")
            hb = peer.link.latest(255, "HEARTBEAT", 190).msg
            assert (hb.type, hb.autopilot, hb.get_srcComponent()) == (mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 190)
            assert hb.get_header().mlen > 0 and hb._header.incompat_flags == 0 and hb.get_msgbuf()[0] == 0xFD  # MAVLink 2

    run(main())


def test_udpout_gcs_to_listening_vehicle():
    async def main():
        peer = PeerAutopilot("udpin://127.0.0.1:0")
        async with peer:
            async with MavlinkLink(f"udpout://127.0.0.1:{peer.link.local_addr[1]}") as gcs:
                v = Vehicle.on(gcs, 1)
                await v.wait_heartbeat()  # peer answers our heartbeat's address
                await v.arm()
                assert peer.armed and v.armed

    run(main())


def test_telemetry_is_converted_to_enu_with_receive_times():
    async def main():
        gcs, peer = await gcs_and_peer()
        async with gcs, peer:
            v = Vehicle.on(gcs, 1)
            await v.wait_heartbeat()
            t0 = time.monotonic()
            wait = gcs.expect(1, "LOCAL_POSITION_NED")
            peer.send_position_ned(1.0, 2.0, -3.0, vx=0.5, vy=-0.25, vz=-1.0)  # north 1, east 2, up 3
            await wait.wait(WAIT_S)
            peer.link.send(mav.MAVLink_attitude_message(0, 0.0, 0.0, math.pi / 2, 0.0, 0.0, 0.3))  # facing east
            peer.link.send(mav.MAVLink_extended_sys_state_message(0, mav.MAV_LANDED_STATE_IN_AIR))
            await until(lambda: v.telemetry().landed_state is LandedState.IN_AIR and math.isfinite(v.telemetry().yaw_enu_rad))
            tel = v.telemetry()
            assert tel.p_enu_m == (2.0, 1.0, 3.0)
            assert tel.v_enu_mps == (-0.25, 0.5, 1.0)
            assert tel.yaw_enu_rad == pytest.approx(0.0, abs=1e-6)
            assert tel.yaw_rate_enu_radps == pytest.approx(-0.3)
            assert t0 <= tel.t_position_mono_s <= tel.t_attitude_mono_s <= time.monotonic()
            rec = gcs.latest(1, "LOCAL_POSITION_NED")
            assert rec is not None and rec.msg.x == 1.0 and rec.t_recv_mono_s == tel.t_position_mono_s
            assert gcs.latest(1, "LOCAL_POSITION_NED", compid=2) is None
            nxt = asyncio.ensure_future(v.wait_telemetry(WAIT_S))
            await asyncio.sleep(0)
            peer.send_position_ned(5.0, 0.0, 0.0)
            assert (await nxt).p_enu_m == (0.0, 5.0, -0.0)
            # nobody waits: the 50 Hz streams take the hot path (fields straight to the handle, the cached frame
            # decoded only when asked), and a typed handler still sees its type
            seen = []
            remove = gcs.add_handler(lambda m, t: seen.append(m.get_type()), types=("ATTITUDE",))
            peer.send_position_ned(-1.0, 4.0, -2.0, vx=0.125)
            peer.link.send(mav.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            await until(lambda: v.telemetry().p_enu_m == (4.0, -1.0, 2.0) and seen == ["ATTITUDE"])
            assert v.telemetry().v_enu_mps == (0.0, 0.125, -0.0)
            rec = gcs.latest(1, "LOCAL_POSITION_NED")
            assert (rec.msg.x, rec.msg.vx, rec.msg.get_srcSystem(), rec.msg._signed) == (-1.0, 0.125, 1, False)
            assert rec.t_recv_mono_s == v.telemetry().t_position_mono_s
            remove()
            t_removed = time.monotonic()
            peer.link.send(mav.MAVLink_attitude_message(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            await until(lambda: gcs.latest(1, "ATTITUDE").t_recv_mono_s > t_removed)
            assert seen == ["ATTITUDE"]

    run(main())


def test_wait_message_times_out_with_a_helpful_message():
    async def main():
        gcs, peer = await gcs_and_peer()
        async with gcs, peer:
            with pytest.raises(LinkTimeout, match="ODOMETRY from sysid 1"):
                await gcs.wait_message(1, "ODOMETRY", 0.05)
            with pytest.raises(LinkTimeout, match="systems heard"):
                await Vehicle.on(gcs, 7).wait_heartbeat(0.05)

    run(main())


# ---------------------------------------------------------------------------------------------
# commands


def test_arm_mode_and_streams_reach_the_peer():
    async def main():
        gcs, peer = await gcs_and_peer()
        async with gcs, peer:
            v = Vehicle.on(gcs, 1)
            await v.wait_heartbeat()
            res = await v.request_streams({"LOCAL_POSITION_NED": 50.0, "ATTITUDE": 25.0, "EXTENDED_SYS_STATE": 0.0})
            assert set(res.values()) == {"ok"}
            assert peer.intervals == {32: 20000.0, 30: 40000.0, 245: -1.0}
            await v.arm()
            assert peer.armed and v.armed and v.telemetry().armed
            arm_cmd = peer.commands[-1]
            assert (arm_cmd.command, arm_cmd.param1) == (400, 1.0) and math.isnan(arm_cmd.param3)  # PX4: NaN fill
            with pytest.raises(LinkError, match="setpoint"):
                await v.start_offboard()  # PX4 needs a live setpoint stream first
            await v.send_accel_setpoint_enu((0.0, 0.0), z_enu_m=1.5)
            await v.start_offboard()
            sm = peer.commands[-1]
            assert (sm.command, sm.param1, sm.param2, sm.param3) == (176, 129.0, 6.0, 0.0)
            assert v.mode == "OFFBOARD" and v.telemetry().offboard
            await v.hold()
            assert v.mode == "HOLD" and peer.custom_mode == 50593792
            await v.land()
            assert peer.commands[-1].command == mav.MAV_CMD_NAV_LAND
            await v.disarm(force=True)
            assert peer.commands[-1].param2 == 21196.0 and not v.armed

    run(main())


def test_retries_keep_the_registered_wait_and_bump_confirmation():
    async def main():
        gcs, peer = await gcs_and_peer()
        async with gcs, peer:
            v = Vehicle.on(gcs, 1)
            await v.wait_heartbeat()
            peer.drop_first = 2
            await v.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, ack_timeout_s=0.1, attempts=4)
            assert [c.confirmation for c in peer.commands] == [0, 1, 2]
            assert gcs.counters["command_retries"] == 2 and gcs.counters["commands_sent"] == 3

    run(main())


def test_no_ack_raises_link_timeout_after_all_attempts():
    async def main():
        gcs, peer = await gcs_and_peer()
        async with gcs, peer:
            v = Vehicle.on(gcs, 1)
            await v.wait_heartbeat()
            peer.drop_first = 100
            with pytest.raises(LinkTimeout, match=r"MAV_CMD_NAV_TAKEOFF\(22\).*3 attempts") as ei:
                await v.command(mav.MAV_CMD_NAV_TAKEOFF, ack_timeout_s=0.05, attempts=3)
            assert isinstance(ei.value, TimeoutError)
            await until(lambda: len(peer.commands) == 3)
            assert gcs.counters["command_timeouts"] == 1

    run(main())


def test_denied_in_progress_and_misaddressed_acks():
    async def main():
        gcs, peer = await gcs_and_peer()
        async with gcs, peer:
            v = Vehicle.on(gcs, 1)
            await v.wait_heartbeat()
            peer.deny.add(mav.MAV_CMD_COMPONENT_ARM_DISARM)
            with pytest.raises(CommandDenied, match="DENIED") as ei:
                await v.arm()
            assert ei.value.result == mav.MAV_RESULT_DENIED and ei.value.command == 400 and isinstance(ei.value, RuntimeError)
            peer.deny.clear()
            # IN_PROGRESS first, then ACCEPTED: the command succeeds on the final ACK
            peer.in_progress.add(mav.MAV_CMD_DO_SET_MODE)
            await v.set_mode("POSCTL")
            assert v.mode == "POSCTL"
            # an ACK addressed to another GCS is not ours: the command times out
            peer.ack_target = (200, 190)
            with pytest.raises(LinkTimeout):
                await v.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, ack_timeout_s=0.05, attempts=2)

    run(main())


def test_param_set_and_px4_takeoff_altitude():
    async def main():
        gcs, peer = await gcs_and_peer()
        async with gcs, peer:
            v = Vehicle.on(gcs, 1)
            await v.wait_heartbeat()
            assert await v.param_set("MIS_TAKEOFF_ALT", 2.5) == 2.5 and peer.params["MIS_TAKEOFF_ALT"] == 2.5
            # home at 488 m AMSL: PX4's NAV_TAKEOFF p7 is AMSL
            peer.link.send(mav.MAVLink_global_position_int_message(0, 473977420, 85455940, 488000, 0, 0, 0, 0, 0))
            peer.send_position_ned(0.0, 0.0, 0.0)
            await until(lambda: v.home_amsl_m is not None and v.telemetry().has_position)
            task = asyncio.ensure_future(v.takeoff(2.0, timeout_s=WAIT_S))
            await until(lambda: any(c.command == mav.MAV_CMD_NAV_TAKEOFF for c in peer.commands))
            assert peer.commands[-1].param7 == pytest.approx(490.0)
            assert not task.done()  # waits for the climb
            peer.send_position_ned(0.0, 0.0, -1.0)
            await until(lambda: v.telemetry().p_enu_m[2] == 1.0, what="1 m climb received")
            await asyncio.sleep(0)  # one loop pass: the takeoff task re-checks its condition on that message
            assert not task.done()  # 1 m of 2 m is not done
            peer.send_position_ned(0.0, 0.0, -1.9)
            await task

    run(main())


def test_ardupilot_rover_modes_and_zero_fill():
    async def main():
        gcs, peer = await gcs_and_peer(autopilot=mav.MAV_AUTOPILOT_ARDUPILOTMEGA, mav_type=mav.MAV_TYPE_GROUND_ROVER)
        async with gcs, peer:
            v = Vehicle.on(gcs, 1)
            await v.wait_heartbeat()
            assert v.flavour is Flavour.ARDUPILOT and v.fill == 0.0 and v.mode == "MANUAL"
            await v.start_offboard()  # GUIDED 15; no PX4 stream rule
            assert peer.custom_mode == 15 and v.mode == "GUIDED" and v.telemetry().offboard
            assert peer.commands[-1].param3 == 0.0
            await v.hold()
            assert peer.custom_mode == 4 and v.mode == "HOLD"

    run(main())


# ---------------------------------------------------------------------------------------------
# setpoints


def test_setpoints_are_converted_to_ned_with_named_masks():
    async def main():
        gcs, peer = await gcs_and_peer()
        async with gcs, peer:
            v = Vehicle.on(gcs, 1)
            await v.wait_heartbeat()
            await v.send_accel_setpoint_enu((1.0, -2.0), z_enu_m=1.5)  # east 1, north -2, hold 1.5 m up
            await v.send_accel_setpoint_enu((0.5, 0.25, -0.1))
            await v.send_velocity_setpoint_enu((3.0, 4.0), yaw_enu_rad=0.0)
            await v.send_body_velocity_setpoint(0.8, 0.5)  # forward, turning left (CCW)
            await until(lambda: len(peer.setpoints) == 4)
            a, b, c, d = peer.setpoints
            assert (a.type_mask, a.coordinate_frame, a.afx, a.afy, a.z) == (MASK_ACCEL_XY_POS_Z, 1, -2.0, 1.0, -1.5)
            assert (b.type_mask, b.afx, b.afy) == (MASK_ACCEL_ONLY, 0.25, 0.5) and b.afz == pytest.approx(0.1)
            assert (c.type_mask, c.vx, c.vy, c.vz) == (MASK_VEL_YAW, 4.0, 3.0, 0.0) and c.yaw == pytest.approx(math.pi / 2)
            assert (d.type_mask, d.coordinate_frame, d.vx, d.vy) == (MASK_BODY_VEL_YAWRATE, 8, pytest.approx(0.8), 0.0)
            assert d.yaw_rate == pytest.approx(-0.5)
            assert all(s.target_system == 1 and s.target_component == 1 for s in peer.setpoints)
            assert v.setpoints_sent == 4
            with pytest.raises(ValueError, match="not finite"):
                await v.send_accel_setpoint_enu((math.nan, 0.0))
            with pytest.raises(ValueError, match="components"):
                await v.send_velocity_setpoint_enu((1.0,))

    run(main())


def test_setpoint_frames_are_byte_for_byte_what_pymavlink_packs():
    """The setpoint hot path (MavlinkLink.send_payload, no pymavlink object) puts on the wire exactly the frame
    pymavlink's pack makes for the same fields and sequence number; a signed link still signs its setpoints."""
    import random

    rng = random.Random(11)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(WAIT_S)

    async def main():
        gcs = await MavlinkLink(f"udpout://127.0.0.1:{rx.getsockname()[1]}", heartbeat=None).open()
        async with gcs:
            v = Vehicle(gcs, 7, 1)
            sent = []
            for i in range(200):
                vals = [rng.choice((0.0, -0.0, rng.uniform(-50, 50), math.nan, 1e-30)) for _ in range(11)]
                mask, frame = rng.randrange(0, 1 << 16), rng.choice((1, 8, 9))
                v.send_position_target_local_ned(mask, frame, vals[0:3], vals[3:6], vals[6:9], vals[9], vals[10])
                sent.append((mask, frame, vals))
        return sent, gcs.sysid, gcs.compid

    sent, sysid, compid = run(main())
    ref = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    for mask, frame, vals in sent:
        got = rx.recv(300)
        assert got[7] == mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
        t_boot = ref.decode(bytearray(got)).time_boot_ms
        ref.seq = got[4]
        want = mav.MAVLink_set_position_target_local_ned_message(t_boot, 7, 1, frame, mask, *vals).pack(ref)
        assert got == want
    rx.close()

    async def signed():
        gcs, peer = await gcs_and_peer(gcs_signing=Signing(KEY, link_id=1), signing=Signing(KEY, link_id=2))
        async with gcs, peer:
            v = Vehicle.on(gcs, 1)
            await v.wait_heartbeat()
            v.send_position_target_local_ned(MASK_ACCEL_ONLY, 1, a_ned_mps2=(0.5, -0.25, 0.0))
            await until(lambda: len(peer.setpoints) == 1)
            assert peer.setpoints[0].afx == 0.5 and peer.setpoints[0]._signed

    run(signed())


# ---------------------------------------------------------------------------------------------
# several systems on one link


def test_one_link_carries_several_system_ids():
    async def main():
        gcs = await MavlinkLink("udpin://127.0.0.1:0").open()
        url = f"udpout://127.0.0.1:{gcs.local_addr[1]}"
        p1 = PeerAutopilot(url, sysid=1)
        p2 = PeerAutopilot(url, sysid=2, autopilot=mav.MAV_AUTOPILOT_ARDUPILOTMEGA, mav_type=mav.MAV_TYPE_GROUND_ROVER)
        async with gcs, p1, p2:
            v1, v2 = Vehicle.on(gcs, 1), Vehicle.on(gcs, 2)
            await asyncio.gather(v1.wait_heartbeat(), v2.wait_heartbeat())
            assert Vehicle.on(gcs, 1) is v1 and gcs.systems() == [1, 2]
            assert (v1.flavour, v2.flavour) == (Flavour.PX4, Flavour.ARDUPILOT)
            await asyncio.gather(v1.arm(), v2.start_offboard())
            assert p1.armed and not p2.armed and p2.custom_mode == 15 and p1.custom_mode != 15
            # each peer saw only commands addressed to it (sent to its own address)
            assert all(c.target_system == 1 for c in p1.commands) and all(c.target_system == 2 for c in p2.commands)
            await v2.send_body_velocity_setpoint(1.0, 0.0)
            await until(lambda: len(p2.setpoints) == 1)
            assert p1.setpoints == []

    run(main())


# ---------------------------------------------------------------------------------------------
# malformed input, signing, teardown, serial


def test_malformed_datagrams_are_counted_and_dropped():
    async def main():
        gcs, peer = await gcs_and_peer()
        async with gcs, peer:
            codec = mav.MAVLink(None, 7, 1)  # a second system on the link, behind the raw socket
            good = mav.MAVLink_local_position_ned_message(0, 1.0, 2.0, 3.0, 0, 0, 0).pack(codec)
            bad_crc = bytearray(good)
            bad_crc[-1] ^= 0xFF
            port = gcs.local_addr[1]
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
                raw.bind(("127.0.0.1", 0))
                v = Vehicle.on(gcs, 7)
                raw.sendto(mav.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(codec), ("127.0.0.1", port))
                await v.wait_heartbeat()
                for d in (bytes(bad_crc), b"\x01\x02\x03 hello", good[: len(good) - 5], bytes(good[:10]) + b"\xfd", os.urandom(0)):
                    raw.sendto(d, ("127.0.0.1", port))
                raw.sendto(good, ("127.0.0.1", port))  # a good one after the bad ones
                await until(lambda: v.telemetry().has_position, what="good packet after garbage")
            c = gcs.counters
            assert c["bad_crc"] == 1 and c["bad_prefix"] >= 1 and c["truncated"] >= 2
            assert v.telemetry().p_enu_m == (2.0, 1.0, -3.0)

    run(main())


def test_signing_accepts_the_right_key_and_drops_others():
    async def main():
        gcs, peer = await gcs_and_peer(gcs_signing=Signing(KEY, link_id=1), signing=Signing(KEY, link_id=2))
        async with gcs, peer:
            v = Vehicle.on(gcs, 1)
            hb = await v.wait_heartbeat()
            assert hb._signed
            await v.arm()  # commands and ACKs signed both ways
            assert peer.armed
        # wrong key and unsigned peers are dropped
        gcs2 = await MavlinkLink("udpin://127.0.0.1:0", signing=Signing(KEY)).open()
        url = f"udpout://127.0.0.1:{gcs2.local_addr[1]}"
        wrong, unsigned = PeerAutopilot(url, sysid=3, signing=Signing("b2" * 32)), PeerAutopilot(url, sysid=4)
        async with gcs2, wrong, unsigned:
            await until(lambda: gcs2.counters["bad_signature"] >= 4, what="rejected heartbeats")
            assert gcs2.systems() == [] and gcs2.counters["rx_messages"] == 0
        with pytest.raises(LinkConfigError, match="32 bytes"):
            Signing("abcd").key()

    run(main())


def test_close_fails_pending_waits_and_releases_the_port():
    async def main():
        link = await MavlinkLink("udpin://127.0.0.1:0").open()
        port = link.local_addr[1]
        w = asyncio.ensure_future(link.wait_message(1, "HEARTBEAT", 10.0))
        await asyncio.sleep(0)
        await link.close()
        with pytest.raises(LinkClosed):
            await w
        with pytest.raises(LinkClosed):
            link.send_heartbeat()
        async with MavlinkLink(f"udpin://127.0.0.1:{port}") as again:  # port free again
            assert again.local_addr[1] == port

    run(main())


def test_serial_url_over_a_pty():
    pytest.importorskip("serial")

    async def main():
        master, slave = os.openpty()
        try:
            async with MavlinkLink(f"serial://{os.ttyname(slave)}:115200", heartbeat_period_s=0.05) as gcs:
                codec = mav.MAVLink(None, 1, 1)
                hb = mav.MAVLink_heartbeat_message(2, 12, 1, px4_custom_mode(6), 4, 3).pack(codec)
                # one heartbeat split across two writes: serial is a byte stream
                os.write(master, hb[:5])
                os.write(master, hb[5:])
                v = Vehicle.on(gcs, 1)
                await v.wait_heartbeat()
                assert v.mode == "OFFBOARD"
                parser = mav.MAVLink(None)
                loop = asyncio.get_running_loop()
                deadline = loop.time() + WAIT_S
                got = None
                while got is None and loop.time() < deadline:
                    data = await read_fd(master)
                    for m in parser.parse_buffer(data) or []:
                        if m.get_type() == "HEARTBEAT":
                            got = m
                assert got is not None and got.type == mav.MAV_TYPE_GCS
        finally:
            os.close(master)
            os.close(slave)

    run(main())


def test_serial_device_unplugged_and_replugged_is_reopened(tmp_path):
    """A USB radio unplugged mid-flight: the port is closed (not spun on at 100 % CPU), sends are counted
    and dropped, and when a device appears again under the same name the link re-opens it and traffic
    flows both ways. The device name is a symlink to a pty, re-pointed at a new pty for the replug."""
    pytest.importorskip("serial")

    def heartbeat(custom_mode: int) -> bytes:
        return mav.MAVLink_heartbeat_message(2, 12, 1, custom_mode, 4, 3).pack(mav.MAVLink(None, 1, 1))

    async def gcs_heartbeat(master: int) -> Any:
        parser = mav.MAVLink(None)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + WAIT_S
        while loop.time() < deadline:
            for m in parser.parse_buffer(await read_fd(master)) or []:
                if m.get_type() == "HEARTBEAT":
                    return m
        raise AssertionError("no GCS heartbeat on the serial port")

    async def main():
        dev = tmp_path / "ttyRADIO"
        m1, s1 = os.openpty()
        os.symlink(os.ttyname(s1), dev)
        m2 = s2 = -1
        try:
            async with MavlinkLink(f"serial://{dev}:57600", heartbeat_period_s=0.05) as gcs:
                tr = gcs._transport
                v = Vehicle.on(gcs, 1)
                os.write(m1, heartbeat(px4_custom_mode(6)))
                await v.wait_heartbeat()
                assert v.mode == "OFFBOARD" and (await gcs_heartbeat(m1)).type == mav.MAV_TYPE_GCS
                os.close(m1)  # unplugged: the device node's other end is gone
                os.close(s1)
                m1 = s1 = -1
                await until(lambda: tr.disconnects == 1, what="the loss noticed")
                assert not tr.connected
                cpu0, dropped0 = time.process_time(), tr.dropped
                await asyncio.sleep(1.0)
                assert time.process_time() - cpu0 < 0.5, "the loop spins on a dead port"  # the old code: ~1.0
                assert tr.dropped > dropped0 + 5  # the link's 20 Hz heartbeats, counted while the port is gone
                m2, s2 = os.openpty()  # replugged: a new node under the same name
                os.symlink(os.ttyname(s2), tmp_path / "new")
                os.replace(tmp_path / "new", dev)
                await until(lambda: tr.reconnects == 1, timeout_s=3.0, what="the port re-opened")
                assert tr.connected and (await gcs_heartbeat(m2)).type == mav.MAV_TYPE_GCS
                os.write(m2, heartbeat(px4_custom_mode(4, 3)))  # AUTO.LOITER, from the vehicle on the new port
                await until(lambda: v.mode == "HOLD", what="the vehicle heard again")
        finally:
            for fd in (m1, s1, m2, s2):
                if fd >= 0:
                    os.close(fd)

    run(main())


def test_arducopter_accel_with_altitude_uses_accel_only_and_an_altitude_loop():
    """ArduCopter GUIDED rejects mixed pos/accel groups (docs/mavlink.md, "Offboard / guided setpoints"): z comes from a PD loop."""

    async def main():
        gcs, peer = await gcs_and_peer(autopilot=mav.MAV_AUTOPILOT_ARDUPILOTMEGA, mav_type=mav.MAV_TYPE_QUADROTOR)
        async with gcs, peer:
            v = Vehicle.on(gcs, 1)
            await v.wait_heartbeat()
            peer.send_position_ned(0.0, 0.0, -1.0)  # 1 m up, target 1.5 m: must accelerate upwards
            await until(lambda: v.telemetry().has_position)
            await v.send_accel_setpoint_enu((0.2, 0.0), z_enu_m=1.5)
            peer.send_position_ned(0.0, 0.0, -2.0)  # now above the target: downwards
            await until(lambda: v.telemetry().p_enu_m[2] == 2.0)
            await v.send_accel_setpoint_enu((0.2, 0.0), z_enu_m=1.5)
            await until(lambda: len(peer.setpoints) == 2)
            up, down = peer.setpoints
            assert up.type_mask == down.type_mask == MASK_ACCEL_ONLY
            assert up.afy == pytest.approx(0.2) and up.afz < 0.0 < down.afz  # NED: negative is up

    run(main())


def test_serial_writes_never_block_and_never_cut_a_packet():
    """A serial peer that does not read: the pty fills up, the link buffers whole packets up to a
    bound and then drops new ones; what comes out later parses without a single CRC error."""
    pytest.importorskip("serial")

    async def main():
        master, slave = os.openpty()
        try:
            async with MavlinkLink(f"serial://{os.ttyname(slave)}:115200", heartbeat=None) as gcs:
                tr = gcs._transport
                n = 3000
                for i in range(n):  # ~50 bytes each: far more than the pty and the bounded buffer hold
                    gcs.send(mav.MAVLink_set_position_target_local_ned_message(i, 1, 1, 1, MASK_ACCEL_ONLY, 0, 0, 0, 0, 0, 0, 0.1, 0, 0, 0, 0))
                assert tr.dropped > 0 and len(tr._out) <= tr.MAX_PENDING_BYTES
                parser = mav.MAVLink(None)
                parser.robust_parsing = True
                got, bad = 0, 0
                loop = asyncio.get_running_loop()
                deadline = loop.time() + WAIT_S
                while got + tr.dropped < n and loop.time() < deadline:
                    data = await read_fd(master)
                    for m in parser.parse_buffer(data) or []:
                        if m.get_type() == "BAD_DATA":
                            bad += 1
                        else:
                            got += 1
                assert bad == 0 and got + tr.dropped == n
        finally:
            os.close(master)
            os.close(slave)

    run(main())
