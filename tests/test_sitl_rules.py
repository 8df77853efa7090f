"""The autopilot rules of docs/mavlink.md, checked on the wire with an independent raw MAVLink client.

PX4 refuses OFFBOARD without a setpoint stream and fails safe COM_OF_LOSS_T after it stops;
ArduPilot's velocity targets expire after GUID_TIMEOUT while position targets persist; the
auto-disarm timers; and each flavour's type_mask rules (docs/mavlink.md, "Offboard / guided setpoints"), both on the wire and
as a table against the pure flavour functions.
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.flavours import LocalState, SetpointInput, make_flavour
from tests.sitl_support import RawClient, emulated, int32_as_float, run, set_param
from tests.support import until

# wall-clock timer bounds (failsafe and GUIDED timeouts to 0.1-0.15 s): one at a time under xdist (tests/conftest.py)
pytestmark = pytest.mark.realtime

PX4_OFFBOARD = 0x00060000
PX4_LOITER = 0x03040000
PX4_LAND = 0x06040000
# type_masks (bit set = ignore): x,y acceleration + z position, as the altitude-held quadrotor flies
MASK_ACC_XY_POS_Z = 0b1101_0011_1011  # ignore x,y pos, all vel, az, yaw, yaw rate = 0xD3B
MASK_ACC_ONLY = 0x0C3F
MASK_VEL_ONLY = 0x0DC7
MASK_POS_ONLY = 0x0DF8
NAN = math.nan


async def stream(c: RawClient, duration_s: float, rate_hz: float = 20.0, **setpoint: Any) -> float:
    """Send a setpoint at rate_hz for duration_s; returns the clock time of the last one sent."""
    t_end = time.monotonic() + duration_s
    last = time.monotonic()
    while True:
        c.setpoint_local(**setpoint)
        last = time.monotonic()
        if last >= t_end:
            return last
        await asyncio.sleep(1.0 / rate_hz)


# ------------------------------------------------------------------------------------------------
def test_px4_refuses_offboard_without_a_recent_setpoint_stream():
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4")) as (emu, (c,)):
            v = emu.vehicles[0]
            ack = await c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, NAN)
            assert ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            text = await c.wait_for("STATUSTEXT", lambda m: "Offboard" in m.text, 1.0)
            assert text.severity == mavlink.MAV_SEVERITY_CRITICAL
            assert v.mode_name == "LOITER" and v.counters["offboard_refused"] == 1
            assert v.events.of("mode_refused")[-1]["reason"] == "no offboard setpoint stream"
            # one setpoint makes the stream "recent": now the mode is accepted and shown in HEARTBEAT
            c.setpoint_local(MASK_VEL_ONLY)
            await until(lambda: v.counters["setpoints_accepted"] == 1, 1.0, "setpoint received")
            since = time.monotonic()
            ack = await c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, NAN)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED
            await c.wait_for("HEARTBEAT", lambda m: m.custom_mode == PX4_OFFBOARD, 1.0, since)
            # the stream stops: failsafe to Hold; a later OFFBOARD request sees a stale stream
            await c.wait_for("HEARTBEAT", lambda m: m.custom_mode == PX4_LOITER, 2.0, since)
            ack = await c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0)
            assert ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            assert v.counters["offboard_refused"] == 2

    run(main())


def test_px4_offboard_loss_failsafe_fires_com_of_loss_t_after_the_stream_stops():
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4")) as (emu, (c,)):
            v = emu.vehicles[0]
            assert (await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mavlink.MAV_RESULT_ACCEPTED
            sp = dict(type_mask=MASK_ACC_XY_POS_Z, pos=(0.0, 0.0, -1.0), acc=(0.0, 0.0, 0.0))
            c.setpoint_local(**sp)
            await until(lambda: v.counters["setpoints_accepted"] >= 1, 1.0, "first setpoint")
            assert (await c.command(mavlink.MAV_CMD_DO_SET_MODE, 129, 6, 0)).result == mavlink.MAV_RESULT_ACCEPTED
            # the per-axis PX4 mask flies: x,y by acceleration, z by position (climbs to 1 m)
            t_last = await stream(c, 1.2, **sp)
            hb_t, _ = await c.wait_stamped("HEARTBEAT", lambda m: m.custom_mode == PX4_LOITER, 2.0, t_last)
            assert hb_t - t_last == pytest.approx(1.0, abs=0.1)
            fs = v.events.of("failsafe")[-1]
            assert fs["action"] == "LOITER" and fs["setpoint_age_s"] == pytest.approx(1.0, abs=0.02)
            assert c.last("LOCAL_POSITION_NED").z < -0.4  # it was climbing toward z = -1 m
            assert v.counters["setpoints_rejected"] == 0

            # the failsafe action is COM_OBL_RC_ACT: 4 = Land
            pv = await set_param(c, "COM_OBL_RC_ACT", int32_as_float(4), mavlink.MAV_PARAM_TYPE_INT32)
            assert pv.param_value == int32_as_float(4)
            c.setpoint_local(**sp)
            await until(lambda: v.offboard_stream_age_s() < 0.5, 1.0, "fresh stream")
            assert (await c.command(mavlink.MAV_CMD_DO_SET_MODE, 129, 6, 0)).result == mavlink.MAV_RESULT_ACCEPTED
            t_last = await stream(c, 0.5, **sp)
            hb_t, _ = await c.wait_stamped("HEARTBEAT", lambda m: m.custom_mode == PX4_LAND, 2.0, t_last)
            assert hb_t - t_last == pytest.approx(1.0, abs=0.1)
            await c.wait_for("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_LANDING, 1.0)
            # in the air: a plain disarm is refused, a forced one (21196) is obeyed
            ack = await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0)
            assert ack.result == mavlink.MAV_RESULT_DENIED and v.armed
            ack = await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED and not v.armed
            assert v.events.of("disarmed")[-1]["reason"] == "force"

    run(main())


def test_arducopter_guided_velocity_target_expires_after_guid_timeout_position_target_persists():
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="ardupilot")) as (emu, (c,)):
            v = emu.vehicles[0]
            # setpoints outside GUIDED are ignored (not even counted as accepted)
            c.setpoint_local(MASK_VEL_ONLY, vel=(0.5, 0.0, 0.0))
            await until(lambda: v.counters["setpoints_ignored"] == 1, 1.0, "ignored outside GUIDED")
            assert (await c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4)).result == mavlink.MAV_RESULT_ACCEPTED
            assert (await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mavlink.MAV_RESULT_ACCEPTED
            assert (await c.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0)).result == mavlink.MAV_RESULT_ACCEPTED
            await until(lambda: v.events.of("takeoff_complete"), 6.0, "takeoff complete")
            assert float(v.params["GUID_TIMEOUT"]) == 3.0
            c.setpoint_local(MASK_VEL_ONLY, vel=(0.5, 0.0, 0.0))  # one shot, north 0.5 m/s
            t_sent = time.monotonic()
            await c.wait_for("LOCAL_POSITION_NED", lambda m: m.vx > 0.4, 2.0)
            await until(lambda: v.counters["guided_timeouts"] == 1, 4.0, "GUIDED timeout")
            assert time.monotonic() - t_sent == pytest.approx(3.0, abs=0.15)
            assert v.events.of("guided_timeout")[-1]["target_age_s"] == pytest.approx(3.0, abs=0.02)
            await c.wait_for("LOCAL_POSITION_NED", lambda m: abs(m.vx) < 0.05, 2.0)

            # position targets do not expire, whatever GUID_TIMEOUT is
            await set_param(c, "GUID_TIMEOUT", 0.5, mavlink.MAV_PARAM_TYPE_REAL32)
            x0 = c.last("LOCAL_POSITION_NED").x
            c.setpoint_local(MASK_POS_ONLY, pos=(x0 + 1.0, 0.0, -1.0))
            await c.wait_for("LOCAL_POSITION_NED", lambda m: m.x > x0 + 0.9, 6.0)
            assert v.counters["guided_timeouts"] == 1

            # DO_REPOSITION (COMMAND_INT, what MAVSDK's goto_location sends): 1 m further north, 1 m above home
            lat = v.spec.home_lat_deg + math.degrees((x0 + 2.0) / 6378137.0)
            ack = await c.command_int(mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                      -1, 1, 0, NAN, round(lat * 1e7), round(v.spec.home_lon_deg * 1e7), 1.0)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED
            await c.wait_for("LOCAL_POSITION_NED", lambda m: m.x > x0 + 1.9 and abs(m.z + 1.0) < 0.1, 6.0)
            # RTL: mode 6 in HEARTBEAT, heading home
            since = time.monotonic()
            assert (await c.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)).result == mavlink.MAV_RESULT_ACCEPTED
            await c.wait_for("HEARTBEAT", lambda m: m.custom_mode == 6, 1.0, since)
            await c.wait_for("LOCAL_POSITION_NED", lambda m: m.vx < -0.3, 2.0, since)

    run(main())


def test_auto_disarm_px4_preflight_and_arducopter_disarm_delay():
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4"),
                            dict(kind="quadrotor", autopilot="ardupilot")) as (emu, (c_px4, c_apm)):
            px4, apm = emu.vehicles
            assert float(px4.params["COM_DISARM_PRFLT"]) == 10.0 and int(apm.params["DISARM_DELAY"]) == 10
            await set_param(c_px4, "COM_DISARM_PRFLT", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
            await set_param(c_apm, "DISARM_DELAY", 1.0, mavlink.MAV_PARAM_TYPE_INT8)  # C-cast encoding

            async def armed_for(c: RawClient) -> float:
                t_arm = time.monotonic()
                assert (await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mavlink.MAV_RESULT_ACCEPTED
                await c.wait_for("HEARTBEAT", lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 1.0, t_arm)
                t_dis, _ = await c.wait_stamped(
                    "HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 3.0, t_arm + 0.01)
                return t_dis - t_arm

            d_px4, d_apm = await asyncio.gather(armed_for(c_px4), armed_for(c_apm))
            assert d_px4 == pytest.approx(1.0, abs=0.1) and d_apm == pytest.approx(1.0, abs=0.1)
            assert px4.events.of("disarmed")[-1]["reason"] == "auto_preflight"
            assert apm.events.of("disarmed")[-1]["reason"] == "auto_disarm_delay"
            # a disabled timer (COM_DISARM_PRFLT <= 0) keeps the vehicle armed
            await set_param(c_px4, "COM_DISARM_PRFLT", -1.0, mavlink.MAV_PARAM_TYPE_REAL32)
            assert (await c_px4.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mavlink.MAV_RESULT_ACCEPTED
            t_arm = time.monotonic()
            with pytest.raises(TimeoutError):
                await c_px4.wait_for("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                                     1.5, t_arm + 0.01)
            assert px4.armed

    run(main())


def test_masks_on_the_wire_px4_per_axis_and_arducopter_groups():
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4"),
                            dict(kind="quadrotor", autopilot="ardupilot")) as (emu, (c_px4, c_apm)):
            px4, apm = emu.vehicles
            # PX4: x by acceleration, y by velocity is not a valid pair -> rejected, stream not refreshed
            bad = 0b1101_1010_1111  # ignore pos, vx, vz, ay, az, yaw, rate: x accel + y vel + nothing on z
            c_px4.setpoint_local(bad)
            await until(lambda: px4.counters["setpoints_rejected"] == 1, 1.0, "PX4 rejection")
            assert px4.offboard_stream_age_s() is None
            assert "axis z" in px4.events.of("setpoint_rejected")[-1]["reason"]
            c_px4.setpoint_local(MASK_ACC_XY_POS_Z, pos=(0, 0, -1))
            await until(lambda: px4.counters["setpoints_accepted"] == 1, 1.0, "PX4 per-axis mask accepted")

            # ArduCopter GUIDED: the PX4 per-axis mask mixes groups -> rejected and the copter stops
            assert (await c_apm.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4)).result == mavlink.MAV_RESULT_ACCEPTED
            c_apm.setpoint_local(MASK_ACC_XY_POS_Z, pos=(0, 0, -1))
            await until(lambda: apm.counters["setpoints_rejected"] == 1, 1.0, "ArduCopter rejection")
            ev = apm.events.of("setpoint_rejected")[-1]
            assert ev["stop"] is True and ev["type_mask"] == "0xD3B"
            assert apm.sim.target_kind == "hold"
            c_apm.setpoint_local(MASK_ACC_ONLY, acc=(0.5, 0, 0))
            await until(lambda: apm.counters["setpoints_accepted"] == 1, 1.0, "accel-only accepted")
            assert apm.sim.target_kind == "accel"
            # an unsupported frame is refused by name
            c_apm.setpoint_local(MASK_ACC_ONLY, frame=mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT, acc=(0.5, 0, 0))
            await until(lambda: apm.counters["setpoints_rejected"] == 2, 1.0, "frame rejection")
            assert "frame 10" in apm.events.of("setpoint_rejected")[-1]["reason"]

    run(main())


# ------------------------------------------------------------------------------------------------
# The mask table against the pure flavour functions (docs/mavlink.md, "Offboard / guided setpoints")
_ST = LocalState((1.0, 2.0, -3.0), math.pi / 2)  # facing east


def _sp(mask: int, frame: int = 1, pos=(4.0, 5.0, -6.0), vel=(0.5, -0.5, 0.1), acc=(1.0, 2.0, 0.0),
        yaw: float = 0.3, yaw_rate: float = 0.2) -> SetpointInput:
    return SetpointInput(frame, mask, pos, vel, acc, yaw, yaw_rate)


@pytest.mark.parametrize("autopilot,kind,mask,frame,expect", [
    # MAVSDK's masks (A.4)
    ("px4", "quadrotor", 0x9F8, 1, "position"), ("px4", "quadrotor", 0x9C7, 1, "velocity"),
    ("px4", "quadrotor", 0x5C7, 8, "velocity"), ("px4", "quadrotor", 0x9C0, 1, "position"),
    ("px4", "quadrotor", 0x800, 1, "position"), ("px4", "quadrotor", 0xC3F, 1, "accel"),
    ("px4", "quadrotor", MASK_ACC_XY_POS_Z, 1, "accel"),
    ("px4", "quadrotor", 0xDFF, 1, None),  # nothing set
    ("px4", "quadrotor", 0xC3F | 0x200, 1, None),  # FORCE
    ("px4", "quadrotor", 0xC3F, 7, None),  # LOCAL_OFFSET_NED: not a PX4 frame
    ("ardupilot", "quadrotor", 0x9F8, 1, "position"), ("ardupilot", "quadrotor", 0x9C7, 1, "velocity"),
    ("ardupilot", "quadrotor", 0x5C7, 8, "velocity"), ("ardupilot", "quadrotor", 0x9C0, 1, "position"),
    ("ardupilot", "quadrotor", 0x800, 1, "position"), ("ardupilot", "quadrotor", 0xC3F, 1, "accel"),
    ("ardupilot", "quadrotor", MASK_ACC_XY_POS_Z, 1, None),  # mixed groups
    ("ardupilot", "quadrotor", 0xDF8, 1, "position"),  # pos only
    ("ardupilot", "quadrotor", 0xC38, 1, None),  # pos + acc without vel
    ("ardupilot", "quadrotor", 0xC3F | 0x200, 1, None),  # FORCE with accel
    ("ardupilot", "ackermann", 0x5C7, 8, "turn_rate_speed"), ("ardupilot", "ackermann", 0x9C7, 1, "heading_speed"),
    ("ardupilot", "ackermann", 0xDC7, 1, "heading_speed"), ("ardupilot", "ackermann", 0x9F8, 1, "position"),
    ("ardupilot", "ackermann", 0xC3F, 1, None), ("ardupilot", "ackermann", 0x800, 1, None),
    ("px4", "diffdrive", 0x9C7, 1, "velocity"), ("px4", "diffdrive", 0x5C7, 8, "body_velocity"),
    ("px4", "ackermann", 0x9F8, 1, "position"), ("px4", "ackermann", 0xC3F, 1, None),
])
def test_flavour_mask_table(autopilot, kind, mask, frame, expect):
    d = make_flavour(autopilot, kind).setpoint_local(_sp(mask, frame), _ST, in_offboard=True)
    if expect is None:
        assert not d.accepted and d.reason
    else:
        assert d.accepted and d.target.kind == expect, d


def test_flavour_frame_resolution_and_rover_semantics():
    px4 = make_flavour("px4", "quadrotor")
    # BODY_NED velocity is rotated by the heading at reception: forward 1 m/s facing east -> east
    t = px4.setpoint_local(_sp(0x5C7, 8, vel=(1.0, 0.0, 0.0)), _ST, True).target
    assert t.vel_ned_mps == pytest.approx((0.0, 1.0, 0.0), abs=1e-12)
    apm = make_flavour("ardupilot", "quadrotor")
    # LOCAL_OFFSET_NED positions are offsets from the current position
    t = apm.setpoint_local(_sp(0xDF8, 7, pos=(1.0, 0.0, 0.0)), _ST, True).target
    assert t.pos_ned_m == pytest.approx((2.0, 2.0, -3.0)) and t.expires is False
    rover = make_flavour("ardupilot", "ackermann")
    # vel + yaw: heading from the yaw field, not the velocity direction; vx < 0 drives backwards
    t = rover.setpoint_local(_sp(0x9C7, 1, vel=(-1.0, 0.0, 0.0), yaw=1.0), _ST, True).target
    assert t.kind == "heading_speed" and t.yaw_ned_rad == pytest.approx(1.0) and t.speed_mps == pytest.approx(-1.0)
    d = rover.setpoint_local(_sp(0xC3F), _ST, True)
    assert not d.accepted and "ACC_IGNORE" in d.statustext
    # outside GUIDED ArduPilot ignores targets; PX4 accepts them for its stream check
    assert not apm.setpoint_local(_sp(0xC3F), _ST, False).accepted
    assert px4.setpoint_local(_sp(0xC3F), _ST, False).accepted
    # non-finite values never reach the physics
    d = apm.setpoint_local(_sp(0xC3F, acc=(NAN, 0.0, 0.0)), _ST, True)
    assert not d.accepted and d.stop
    d = px4.setpoint_local(_sp(0xC3F, acc=(math.inf, 0.0, 0.0)), _ST, True)
    assert not d.accepted
