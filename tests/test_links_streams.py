"""The telemetry the app receives: stream intervals it asks the autopilot for, and the receive path's hot frames.

* Against the emulator (sitl.emulator, in process) over real UDP on 127.0.0.1: the vehicle handle asks for the
  streams its loop reads (SET_MESSAGE_INTERVAL), turns off the ones it never reads, the emulator's stream
  rates follow (-1 stops, 0 restores the default, an unknown id is refused and the rest still goes through), and
  streams at the same interval arrive in one datagram.
* Against a raw UDP socket: the one-call path of LOCAL_POSITION_NED / ATTITUDE keeps the general path's checks
  (bad CRC, foreign source, truncation, a waiter or ``latest`` still gets the decoded message), and a message
  nobody wants is skipped, corrupted or not, without breaking the frames after it.
* The setpoint hot path (``Vehicle.send_setpoint``) puts on the wire exactly what pymavlink packs.
"""

from __future__ import annotations

import asyncio
import math
import socket

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

emulator = pytest.importorskip("sitl.emulator")
pytestmark = pytest.mark.realtime  # the emulator runs on the wall clock (tests/conftest.py)
Emulator, VehicleSpec = emulator.Emulator, emulator.VehicleSpec

from links.mavlink import UNUSED_STREAMS, MavlinkLink, Vehicle  # noqa: E402
from links.mavlink.link import VEHICLE_MESSAGES  # noqa: E402
from links.vehicle_link import AccelSetpoint, SpeedYawRateSetpoint, VelocitySetpoint, encoding_kind  # noqa: E402
from tests.support import until  # noqa: E402

WAIT_S = 3.0


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 45.0))


async def count_for(link: MavlinkLink, window_s: float) -> tuple[int, int]:
    """(datagrams, messages incl. skipped ones) the link received over ``window_s``."""
    c = link.counters
    d0, m0 = c["rx_datagrams"], c["rx_messages"] + c["skipped"]
    await asyncio.sleep(window_s)
    return c["rx_datagrams"] - d0, c["rx_messages"] + c["skipped"] - m0


def test_vehicle_asks_for_its_streams_turns_off_the_rest_and_the_emulator_follows():
    async def main():
        async with Emulator([VehicleSpec(kind="quadrotor", autopilot="px4", link="listen", port=0)]) as emu:
            ev = emu.vehicles[0]
            tel = ev.telemetry
            assert tel.interval_s(mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION) is not None  # streamed by default
            async with MavlinkLink(f"udpout://127.0.0.1:{ev.port}", wanted=VEHICLE_MESSAGES) as link:
                v = Vehicle.on(link, ev.system_id)
                await v.connect()
                res = await v.request_streams()
                assert all(res[n] == "ok" for n in ("LOCAL_POSITION_NED", "ATTITUDE", *UNUSED_STREAMS)), res
                assert tel.interval_s(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED) == pytest.approx(0.02)
                assert tel.interval_s(mav.MAVLINK_MSG_ID_ATTITUDE) == pytest.approx(0.02)
                for name in UNUSED_STREAMS:
                    assert tel.interval_s(mav.mavlink_map[_id(name)].id) is None, name
                # what arrives: LOCAL_POSITION_NED and ATTITUDE in one datagram per period, nothing unread, even when
                # the two were asked for half a period apart (they share the 50 Hz grid)
                await v.request_streams({"ATTITUDE": 50.0})
                await asyncio.sleep(0.011)
                await v.request_streams({"LOCAL_POSITION_NED": 50.0})
                await asyncio.sleep(0.2)
                skipped0 = link.counters["skipped"]
                p0 = v.positions_received
                datagrams, messages = await count_for(link, 1.0)
                p50 = v.positions_received - p0
                assert messages / datagrams > 1.7, (messages, datagrams)  # two frames per datagram (+1-5 Hz singles)
                assert link.counters["skipped"] - skipped0 <= 3  # only the few the emulator sends on its own
                # the rate follows a new interval: 10 Hz gives a fifth of the 50 Hz count
                await v.request_streams({"LOCAL_POSITION_NED": 10.0})
                await asyncio.sleep(0.1)
                p0 = v.positions_received
                await asyncio.sleep(1.0)
                p10 = v.positions_received - p0
                assert 2.5 * p10 < p50, (p10, p50)
                # 0 restores the emulator's default interval, -1 (rate 0) stops the stream
                await link.command_long(ev.system_id, mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                                        [mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0.0], fill=v.fill)
                assert tel.interval_s(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED) == pytest.approx(
                    1.0 / tel.default_rates[mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED])
                await v.request_streams({"LOCAL_POSITION_NED": 0.0})
                await asyncio.sleep(0.1)
                p0 = v.positions_received
                await asyncio.sleep(0.3)
                assert v.positions_received == p0
                # a refusal (an id the autopilot cannot stream) is reported and does not stop the others
                res = await v.request_streams({"AUTOPILOT_VERSION": 1.0, "LOCAL_POSITION_NED": 50.0})
                assert res["LOCAL_POSITION_NED"] == "ok" and "UNSUPPORTED" in res["AUTOPILOT_VERSION"], res
                await until(lambda: v.positions_received > p0, WAIT_S, "the stream back at 50 Hz")

    run(main())


def _id(name: str) -> int:
    return next(mid for mid, cls in mav.mavlink_map.items() if cls.msgname == name)


def test_streams_left_alone_when_the_link_is_shared():
    async def main():
        async with Emulator([VehicleSpec(kind="quadrotor", autopilot="ardupilot", link="listen", port=0)]) as emu:
            ev = emu.vehicles[0]
            async with MavlinkLink(f"udpout://127.0.0.1:{ev.port}", wanted=VEHICLE_MESSAGES) as link:
                v = Vehicle.on(link, ev.system_id)
                v.unused_streams = ()  # a GCS behind the same router still reads them
                await v.connect()
                await v.request_streams()
                assert ev.telemetry.interval_s(mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION) is not None

    run(main())


# ---------------------------------------------------------------------------------------------
# the receive path's hot frames, from a raw socket


def _frames(enc: mav.MAVLink) -> dict[str, bytes]:
    return {
        "hb": mav.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(enc),
        "lpn": mav.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -1.5, 0.1, 0.2, -0.3).pack(enc),
        "att": mav.MAVLink_attitude_message(1000, 0.01, 0.02, 1.0, 0.0, 0.0, 0.25).pack(enc),
        "attq": mav.MAVLink_attitude_quaternion_message(1000, 1, 0, 0, 0, 0.1, 0.2, 0.3).pack(enc),
    }


def _corrupt(frame: bytes, at: int) -> bytes:
    b = bytearray(frame)
    b[at] ^= 0x5A
    return bytes(b)


def test_hot_frames_keep_every_check_and_waiters_still_get_messages():
    async def main():
        link = await MavlinkLink("udpin://127.0.0.1:0", wanted=VEHICLE_MESSAGES, heartbeat=None).open()
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tx.bind(("127.0.0.1", 0))
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.bind(("127.0.0.1", 0))
        dest = link.local_addr
        c = link.counters
        try:
            v = Vehicle.on(link, 1)
            f = _frames(mav.MAVLink(None, srcSystem=1, srcComponent=1))
            tx.sendto(f["hb"], dest)
            await until(lambda: v.is_connected(), WAIT_S, "heartbeat")
            # a corrupted LOCAL_POSITION_NED, then a good ATTITUDE in the same datagram: the first is counted and
            # dropped, the second still arrives
            tx.sendto(_corrupt(f["lpn"], 14) + f["att"], dest)
            await until(lambda: c["bad_crc"] == 1 and v.telemetry().t_attitude_mono_s > 0, WAIT_S, "bad crc + att")
            assert not v.telemetry().has_position
            assert v.telemetry().yaw_enu_rad == pytest.approx(math.pi / 2 - 1.0)
            # the good one: the hot path fills the telemetry; latest() decodes the kept frame on demand
            tx.sendto(f["lpn"], dest)
            await until(lambda: v.positions_received == 1, WAIT_S, "position")
            assert v.telemetry().p_enu_m == pytest.approx((2.0, 1.0, 1.5))
            assert v.telemetry().v_enu_mps == pytest.approx((0.2, 0.1, 0.3))
            m = link.latest(1, "LOCAL_POSITION_NED").msg
            assert (m.x, m.y, m.z, m.vz) == pytest.approx((1.0, 2.0, -1.5, -0.3)) and m.get_srcSystem() == 1
            # the same system id from another address: dropped before anything is decoded
            stranger.sendto(mav.MAVLink_local_position_ned_message(1000, 9.0, 9.0, 9.0, 0, 0, 0).pack(
                mav.MAVLink(None, srcSystem=1, srcComponent=1)), dest)
            await until(lambda: c["foreign_source"] == 1, WAIT_S, "foreign source")
            assert v.telemetry().p_enu_m == pytest.approx((2.0, 1.0, 1.5)) and v.positions_received == 1
            # a waiter on the hot stream gets the decoded message (and the handle its fields)
            wait = asyncio.ensure_future(link.wait_message(1, "LOCAL_POSITION_NED", WAIT_S))
            await asyncio.sleep(0.01)
            tx.sendto(f["lpn"], dest)
            got = await wait
            assert got.y == pytest.approx(2.0) and v.positions_received == 2
            # an unwanted message is skipped after the header, a corrupted one too, and neither stops the next
            skipped0 = c["skipped"]
            tx.sendto(f["attq"] + _corrupt(f["attq"], 12) + f["lpn"], dest)
            await until(lambda: v.positions_received == 3, WAIT_S, "position after skipped frames")
            assert c["skipped"] - skipped0 == 2 and c["bad_crc"] == 1 and c["handler_error"] == 0
            # a truncated hot frame: counted, nothing delivered
            tx.sendto(f["lpn"][:-3], dest)
            await until(lambda: c["truncated"] == 1, WAIT_S, "truncated")
            assert v.positions_received == 3
        finally:
            tx.close()
            stranger.close()
            await link.close()

    run(main())


# ---------------------------------------------------------------------------------------------
# setpoints


def test_send_setpoint_frames_are_byte_for_byte_what_pymavlink_packs():
    """Each setpoint kind through Vehicle.send_setpoint against pymavlink packing the NED fields the typed
    setpoint means (links.frames conventions: x_ned = y_enu, y_ned = x_enu, z_ned = -z_enu, yaw_ned = pi/2 - yaw_enu)."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(WAIT_S)
    cases = [
        (AccelSetpoint(0.3, -0.7, z_enu_m=1.5), dict(z=-1.5, afx=-0.7, afy=0.3)),
        (AccelSetpoint(0.3, -0.7, a_up_mps2=0.25), dict(afx=-0.7, afy=0.3, afz=-0.25)),
        (VelocitySetpoint(1.0, 2.0, 0.5, yaw_enu_rad=0.4), dict(vx=2.0, vy=1.0, vz=-0.5, yaw=math.pi / 2 - 0.4)),
        (VelocitySetpoint(1.0, 2.0), dict(vx=2.0, vy=1.0, vz=-0.0)),
        (SpeedYawRateSetpoint(0.8, 0.3), dict(vx=0.8, yaw_rate=-0.3)),
    ]

    async def main():
        gcs = await MavlinkLink(f"udpout://127.0.0.1:{rx.getsockname()[1]}", heartbeat=None).open()
        async with gcs:
            v = Vehicle(gcs, 7, 1)
            encs = []
            for sp, _ in cases * 3:  # repeated: the memoised encoding gives the same frames
                v.send_setpoint(sp)
                encs.append(v._encoding(encoding_kind(sp)))
            return encs, gcs.sysid, gcs.compid

    encs, sysid, compid = run(main())
    ref = mav.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    for (sp, want_fields), enc in zip(cases * 3, encs):
        got = rx.recv(300)
        t_boot = ref.decode(bytearray(got)).time_boot_ms
        ref.seq = got[4]
        fld = dict(x=0.0, y=0.0, z=0.0, vx=0.0, vy=0.0, vz=0.0, afx=0.0, afy=0.0, afz=0.0, yaw=0.0, yaw_rate=0.0)
        fld.update(want_fields)
        want = mav.MAVLink_set_position_target_local_ned_message(
            t_boot, 7, 1, enc.frame, enc.type_mask, fld["x"], fld["y"], fld["z"], fld["vx"], fld["vy"], fld["vz"],
            fld["afx"], fld["afy"], fld["afz"], fld["yaw"], fld["yaw_rate"]).pack(ref)
        assert got == want, sp
    rx.close()


def test_a_vehicle_on_a_shared_link_leaves_the_other_streams_on(tmp_path):
    """``stop_unused_streams = false`` (a ground station behind the same router needs them): the app's vehicle link
    still asks for its own streams, and turns nothing off."""
    from mission.app import open_vehicle_link
    from mission.config import parse_config

    async def main():
        async with Emulator([VehicleSpec(kind="quadrotor", autopilot="px4", link="listen", port=0)]) as emu:
            ev = emu.vehicles[0]
            tel = ev.telemetry
            results = {}
            for stop in (False, True):
                cfg = parse_config({"version": 1, "run": {"log_dir": str(tmp_path)}, "vehicles": [
                    {"name": "q", "kind": "quadrotor", "link": f"udpout://127.0.0.1:{ev.port}",
                     "system_id": ev.system_id, "stop_unused_streams": stop,
                     "reference": {"type": "circle", "center_enu_m": [0, 0], "radius_m": 1.0, "omega_radps": 0.5}}]},
                    "shared-link")
                v = await open_vehicle_link(cfg.vehicles[0])
                try:
                    await v.connect()
                    res = await v.request_streams()
                    results[stop] = (res, tel.interval_s(mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION),
                                     tel.interval_s(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED))
                finally:
                    await v.close()
            return results

    results = run(main())
    res, quat, lpn = results[False]
    assert set(res) == {"LOCAL_POSITION_NED", "ATTITUDE", "EXTENDED_SYS_STATE", "GLOBAL_POSITION_INT"}, res
    assert quat is not None and lpn == pytest.approx(0.02)  # its own streams asked for, the others left on
    res, quat, lpn = results[True]
    assert quat is None and all(res[n] == "ok" for n in UNUSED_STREAMS), res  # the default turns them off
