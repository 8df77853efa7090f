"""Protocol details of docs/mavlink.md on the wire: identity, ACK addressing and retries,
message intervals, one-shot requests, telemetry frames around the configured home, small protocols.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from links import frames
from sitl.emulator import Emulator, VehicleSpec
from sitl.endpoint import LoopbackOnlyError
from sitl.flavours import ArduRoverFlavour
from tests.sitl_support import emulated, run
from tests.support import free_udp_port, until

# wall-clock bounds (an answer within 0.5 s): one at a time under xdist (tests/conftest.py)
pytestmark = pytest.mark.realtime

NAN = math.nan
EARTH_R = 6378137.0


def test_identity_ack_addressing_retries_unknown_commands_and_wrong_targets():
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4", system_id=42)) as (emu, (c,)):
            v = emu.vehicles[0]
            hb = c.last("HEARTBEAT")
            assert hb.get_srcSystem() == 42 and hb.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1
            assert (hb.type, hb.autopilot, hb.custom_mode) == (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                                              0x03040000)
            assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert hb.system_status == mavlink.MAV_STATE_STANDBY and hb.mavlink_version == 3
            # ACK to the sender's ids, fast; a retry (same command, same params) is harmless
            t0 = time.monotonic()
            ack = await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, NAN, NAN, NAN, NAN, NAN, NAN)
            assert time.monotonic() - t0 < 0.5
            assert (ack.result, ack.target_system, ack.target_component) == (mavlink.MAV_RESULT_ACCEPTED, 255, 190)
            ack = await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, NAN, NAN, NAN, NAN, NAN, NAN)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED
            assert len(v.events.of("armed")) == 1 and v.counters["commands_repeated"] == 1
            hb = await c.wait_for("HEARTBEAT", lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 1.0)
            assert hb.system_status == mavlink.MAV_STATE_ACTIVE
            # a command for someone else gets no ACK and is counted
            with pytest.raises(TimeoutError):
                await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, target=(7, 1), timeout_s=0.3)
            assert v.counters["rx_wrong_target"] == 1 and v.armed
            # broadcast (0/0) is for us, as MAVProxy sends before it knows the vehicle
            ack = await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, target=(0, 0))
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED and not v.armed
            # unknown commands: UNSUPPORTED, logged
            ack = await c.command(31999, 1, 2, 3)
            assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
            assert v.events.of("command")[-1]["result"] == "MAV_RESULT_UNSUPPORTED"
            # takeoff refused while disarmed; SET_MODE message works and is ACKed with its message id
            assert (await c.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[NAN] * 7)).result == mavlink.MAV_RESULT_DENIED
            since = time.monotonic()
            c.send(mavlink.MAVLink_set_mode_message(42, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0x00030000))
            # PX4 acks a SET_MODE message as DO_SET_MODE (ArduPilot as message id 11: see the flavour test)
            ack = await c.wait_for("COMMAND_ACK", lambda m: m.command == mavlink.MAV_CMD_DO_SET_MODE, 1.0, since)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED and v.mode_name == "POSCTL"
            await c.wait_for("HEARTBEAT", lambda m: m.custom_mode == 0x00030000, 1.0, since)
            # a mode that needs a mission is refused
            ack = await c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 4)
            assert ack.result == mavlink.MAV_RESULT_DENIED and v.mode_name == "POSCTL"
            # COMMAND_INT goes through the same handlers
            since = time.monotonic()
            ack = await c.command_int(mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0.0)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED
            av = await c.wait_for("AUTOPILOT_VERSION", timeout_s=1.0, since=since)
            assert av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            assert av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            assert not av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_FTP
            assert av.flight_sw_version >> 24 == 1

    run(main())


def test_message_intervals_and_one_shot_requests():
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="ardupilot")) as (emu, (c,)):
            lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
            ack = await c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 1e6 / 100.0)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED
            t0 = time.monotonic()
            await c.wait_for("LOCAL_POSITION_NED", timeout_s=2.0, since=t0 + 1.0)
            n = sum(1 for t, _ in c.received["LOCAL_POSITION_NED"] if t0 + 0.05 <= t < t0 + 1.0)
            assert 80 <= n <= 105, n  # 100 Hz (was 30 Hz)
            ack = await c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, -1)
            t_off = time.monotonic()
            await c.wait_for("ATTITUDE", timeout_s=2.0, since=t_off + 0.5)
            assert not [t for t, _ in c.received["LOCAL_POSITION_NED"] if t > t_off + 0.05]
            assert (await c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 0)).result == mavlink.MAV_RESULT_ACCEPTED
            await c.wait_for("LOCAL_POSITION_NED", timeout_s=1.0, since=time.monotonic())
            assert emu.vehicles[0].stream_interval_s(lpn) == pytest.approx(1 / 30.0)
            # the heartbeat can go faster, never slower than 1 Hz; unknown streams are UNSUPPORTED
            assert (await c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 5e6)).result == mavlink.MAV_RESULT_DENIED
            assert (await c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1e5)).result == \
                mavlink.MAV_RESULT_UNSUPPORTED
            assert (await c.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, NAN, 1e5)).result == mavlink.MAV_RESULT_DENIED
            # REQUEST_MESSAGE: ACK first, then the message (ArduPilot: zeros, not NaN, in unused params)
            since = time.monotonic()
            ack = await c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED
            await c.wait_for("HOME_POSITION", timeout_s=1.0, since=since)
            av_ack = await c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            av = await c.wait_for("AUTOPILOT_VERSION", timeout_s=1.0, since=since)
            assert av_ack.result == mavlink.MAV_RESULT_ACCEPTED
            assert av.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            assert (await c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 12345)).result == mavlink.MAV_RESULT_UNSUPPORTED
            # ArduPilot acks a SET_MODE message with command = 11 (its message id), and shows the mode
            since = time.monotonic()
            c.send(mavlink.MAVLink_set_mode_message(c.vehicle_sysid, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4))
            ack = await c.wait_for("COMMAND_ACK", lambda m: m.command == mavlink.MAVLINK_MSG_ID_SET_MODE, 1.0, since)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED
            await c.wait_for("HEARTBEAT", lambda m: m.custom_mode == 4, 1.0, since)
            # POSITION_TARGET_LOCAL_NED echoes the active GUIDED target on request
            c.setpoint_local(0x0DC7, vel=(0.5, -0.25, 0.0))
            await until(lambda: emu.vehicles[0].counters["setpoints_accepted"] == 1, 1.0, "target accepted")
            since = time.monotonic()
            ack = await c.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED)
            pt = await c.wait_for("POSITION_TARGET_LOCAL_NED", timeout_s=1.0, since=since)
            assert (pt.type_mask, pt.vx, pt.vy) == (0x0DC7, 0.5, -0.25)

    run(main())


def test_telemetry_frames_and_geodesy_around_the_configured_home():
    home = (52.0, 4.0, 10.0)
    yaw_enu = 0.3

    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4", p_enu_m=(10.0, 20.0, 0.0), yaw_enu_rad=yaw_enu,
                                 home_lat_deg=home[0], home_lon_deg=home[1], home_alt_m=home[2])) as (emu, (c,)):
            for name in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE", "ATTITUDE_QUATERNION",
                         "HOME_POSITION", "SYS_STATUS", "EXTENDED_SYS_STATE", "ODOMETRY", "GPS_RAW_INT"):
                await c.wait_for(name, timeout_s=3.0)
            lpn = c.last("LOCAL_POSITION_NED")
            assert (lpn.x, lpn.y, lpn.z) == pytest.approx((20.0, 10.0, 0.0))  # north = y_enu, east = x_enu
            gpi = c.last("GLOBAL_POSITION_INT")
            assert gpi.lat / 1e7 == pytest.approx(home[0] + math.degrees(20.0 / EARTH_R), abs=1e-7)
            assert gpi.lon / 1e7 == pytest.approx(home[1] + math.degrees(10.0 / (EARTH_R * math.cos(math.radians(home[0])))),
                                                  abs=1e-7)
            assert gpi.alt == 10000 and gpi.relative_alt == 0
            yaw_ned = frames.yaw_enu_to_ned(yaw_enu)
            assert gpi.hdg == round(math.degrees(yaw_ned) * 100)
            att = c.last("ATTITUDE")
            assert att.yaw == pytest.approx(yaw_ned, abs=1e-6) and att.roll == 0.0
            q = c.last("ATTITUDE_QUATERNION")
            assert frames.yaw_from_quat_wxyz((q.q1, q.q2, q.q3, q.q4)) == pytest.approx(yaw_ned, abs=1e-6)
            hp = c.last("HOME_POSITION")  # home = where the vehicle started, in both frames
            assert (hp.x, hp.y, hp.z) == pytest.approx((20.0, 10.0, 0.0)) and hp.latitude == gpi.lat
            ss = c.last("SYS_STATUS")
            for bit in (mavlink.MAV_SYS_STATUS_SENSOR_GPS, mavlink.MAV_SYS_STATUS_PREARM_CHECK,
                        mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO, mavlink.MAV_SYS_STATUS_GEOFENCE):
                assert ss.onboard_control_sensors_present & bit and ss.onboard_control_sensors_health & bit
            assert c.last("EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
            odo = c.last("ODOMETRY")
            assert (odo.frame_id, odo.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD)
            assert (odo.x, odo.y) == pytest.approx((20.0, 10.0))
            assert c.last("GPS_RAW_INT").fix_type == 3
            # HEARTBEAT at 1 Hz
            t0 = time.monotonic()
            await c.wait_for("HEARTBEAT", timeout_s=3.0, since=t0 + 2.0)
            hbs = [t for t, _ in c.received["HEARTBEAT"] if t >= t0]
            gaps = [b - a for a, b in zip(hbs, hbs[1:])]
            assert gaps and all(0.9 < g < 1.1 for g in gaps), gaps

    run(main())


def test_ping_timesync_mission_and_ftp_stubs():
    async def main():
        async with emulated(dict(kind="ackermann", autopilot="ardupilot")) as (emu, (c,)):
            v = emu.vehicles[0]
            since = time.monotonic()
            c.send(mavlink.MAVLink_ping_message(123456, 7, 0, 0))
            ping = await c.wait_for("PING", lambda m: m.seq == 7, 1.0, since)
            assert (ping.time_usec, ping.target_system, ping.target_component) == (123456, 255, 190)
            c.send(mavlink.MAVLink_timesync_message(0, 987654321))
            ts = await c.wait_for("TIMESYNC", lambda m: m.ts1 == 987654321, 1.0, since)
            assert ts.tc1 > 0
            c.send(mavlink.MAVLink_mission_request_list_message(v.system_id, 1, 0))
            mc = await c.wait_for("MISSION_COUNT", timeout_s=1.0, since=since)
            assert mc.count == 0 and mc.target_system == 255
            c.send(mavlink.MAVLink_mission_count_message(v.system_id, 1, 3, 0))
            ma = await c.wait_for("MISSION_ACK", timeout_s=1.0, since=since)
            assert ma.type == mavlink.MAV_MISSION_DENIED
            # FTP OpenFileRO of @PARAM/param.pck: NAK FileNotFound, so MAVProxy falls back at once
            payload = bytearray(251)
            payload[0:2] = (5).to_bytes(2, "little")
            payload[3] = 4
            c.send(mavlink.MAVLink_file_transfer_protocol_message(0, v.system_id, 1, list(payload)))
            ftp = await c.wait_for("FILE_TRANSFER_PROTOCOL", timeout_s=1.0, since=since)
            reply = bytes(ftp.payload)
            assert int.from_bytes(reply[0:2], "little") == 6 and reply[3] == 129 and reply[5] == 4 and reply[12] == 10
            # REQUEST_DATA_STREAM (MAVProxy) is accepted silently
            c.send(mavlink.MAVLink_request_data_stream_message(v.system_id, 1, 0, 4, 1))
            await until(lambda: v.counters["request_data_stream"] == 1, 1.0, "REQUEST_DATA_STREAM")

    run(main())


def test_loopback_only_unless_allowed_and_spec_validation():
    async def main():
        with pytest.raises(LoopbackOnlyError, match="not a loopback"):
            async with Emulator(VehicleSpec(host="192.0.2.1", port=free_udp_port())):
                pass
        with pytest.raises(LoopbackOnlyError, match="IP address"):
            async with Emulator(VehicleSpec(host="example.com", port=free_udp_port())):
                pass

    run(main())
    with pytest.raises(ValueError, match="kind"):
        VehicleSpec(kind="boat")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="use ArduCopter"):
        ArduRoverFlavour("quadrotor")
    with pytest.raises(ValueError, match="share the system id"):
        Emulator([VehicleSpec(instance=0, system_id=3), VehicleSpec(instance=1, system_id=3)])
    with pytest.raises(ValueError, match="share the port"):
        Emulator([VehicleSpec(instance=0, port=15000), VehicleSpec(instance=1, port=15000)])


def test_fast_framing_is_byte_for_byte_what_pymavlink_packs():
    """Every telemetry message of every firmware: sitl.wire frames exactly pymavlink's bytes."""
    from sitl.events import EventSink
    from sitl.emulator import default_sim_factory
    from sitl.mavlink_vehicle import EmulatedVehicle
    from sitl.wire import packer_for

    for kind, ap in (("quadrotor", "px4"), ("quadrotor", "ardupilot"), ("ackermann", "ardupilot"), ("diffdrive", "px4")):
        spec = VehicleSpec(kind=kind, autopilot=ap, system_id=7)
        v = EmulatedVehicle(spec, default_sim_factory(spec), EventSink(None))
        v.sim.arm()
        v.sim.step(0.05)
        mav = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
        ids = list(v.telemetry.builders) + list(v.telemetry.on_request_only)
        for seq, msg_id in enumerate(ids):
            cls, values = v.telemetry.fields(msg_id)
            mav.seq = seq
            assert packer_for(cls).frame(values, seq, 7, 1) == cls(*values).pack(mav), (kind, ap, cls.msgname)


def test_a_listening_vehicle_greets_a_new_ground_station_with_a_heartbeat_at_once():
    """A vehicle listening for its ground station answers the station's first message with a HEARTBEAT at once
    (``hb_on_change``, the default; without it only the periodic 1 Hz one is sent, as real PX4 / ArduPilot do):
    the app's connect does not wait up to a second per vehicle."""
    from tests.sitl_support import RawClient

    async def main():
        port = free_udp_port()
        async with Emulator([VehicleSpec(kind="quadrotor", autopilot="px4", link="listen", port=port)]):
            c = await RawClient.connect(port)
            try:
                await asyncio.sleep(0.05)
                since = time.monotonic()
                c.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))  # a GCS says hello
                hb = await c.wait_for("HEARTBEAT", timeout_s=2.0, since=since)
                return hb, time.monotonic() - since
            finally:
                c.close()

    hb, waited = run(main())
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.get_srcSystem() == 1
    assert waited < 0.25  # the greeting, not the periodic HEARTBEAT (up to 1 s away)
