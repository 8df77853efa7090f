"""Hostile but well-formed input the emulator must handle as PX4 / ArduPilot do, on the wire.

NaN in an ignored setpoint field, absurd magnitudes, DO_SET_HOME out of range, a stranger's
PARAM_REQUEST_LIST, parameter values out of range, and the landed state when offboard starts
during a takeoff. Each check is made with an independent raw MAVLink client on 127.0.0.1.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.sitl_support import RawClient, emulated, run, set_param
from tests.support import until

NAN = math.nan
MASK_ACC_XY_POS_Z = 0xD3B  # accel x,y + position z; az ignored
MASK_ACC_ONLY = 0xC3F
MASK_VEL_ONLY = 0xDC7
MASK_POS_ONLY = 0xDF8
PX4_OFFBOARD = 0x00060000


def _no_internal_errors(v) -> None:
    errs = [e for e in v.events if e["event"] == "internal_error"]
    assert v.counters["handler_errors"] == 0 and v.counters["tick_errors"] == 0, errs[:3]
    assert v.counters["telemetry_errors"] == 0, errs[:3]


def test_nan_in_an_ignored_field_is_ignored_and_never_poisons_the_stored_target():
    """Mask 0xD3B with a_z = NaN: PX4 never reads an ignored field, so the setpoint flies; the next
    OFFBOARD request is ACKed and shown; ArduCopter's accel-only mask with NaN positions likewise."""
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4"),
                            dict(kind="quadrotor", autopilot="ardupilot")) as (emu, (px4, apm)):
            v, w = emu.vehicles
            assert (await px4.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mavlink.MAV_RESULT_ACCEPTED
            sp = dict(type_mask=MASK_ACC_XY_POS_Z, pos=(NAN, math.inf, -1.0), acc=(0.3, 0.0, NAN), vel=(NAN,) * 3,
                      yaw=NAN, yaw_rate=math.inf)
            px4.setpoint_local(**sp)
            await until(lambda: v.counters["setpoints_accepted"] >= 1, 1.0, "the setpoint accepted")
            since = time.monotonic()
            ack = await px4.command(mavlink.MAV_CMD_DO_SET_MODE, 129, 6, 0)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED
            await px4.wait_for("HEARTBEAT", lambda m: m.custom_mode == PX4_OFFBOARD, 1.5, since)
            for _ in range(15):
                px4.setpoint_local(**sp)
                await asyncio.sleep(0.05)
            assert v.sim.target_kind == "accel" and v.sim.p_enu_m[2] > 0.2  # climbing to z = 1 m, x accelerating
            assert all(math.isfinite(c) for c in v.applied_target.acc_ned_mps2)
            assert v.counters["setpoints_rejected"] == 0 and v.counters["targets_refused_by_physics"] == 0
            _no_internal_errors(v)

            assert (await apm.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 0)).result == mavlink.MAV_RESULT_ACCEPTED
            assert (await apm.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mavlink.MAV_RESULT_ACCEPTED
            apm.setpoint_local(MASK_ACC_ONLY, pos=(NAN, NAN, NAN), vel=(math.inf,) * 3, acc=(0.2, 0.0, -1.0), yaw=NAN)
            await until(lambda: w.counters["setpoints_accepted"] >= 1, 1.0, "ArduCopter accepted the accel target")
            assert w.sim.target_kind == "accel"
            _no_internal_errors(w)

    run(main())


def test_do_set_home_out_of_range_is_refused_and_every_stream_keeps_going():
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4"),
                            dict(kind="ackermann", autopilot="ardupilot")) as (emu, clients):
            for v, c in zip(emu.vehicles, clients):
                home0 = v.home_ned_m
                for p5, p6, p7, expect in ((47.4, 8.5, 1e30, mavlink.MAV_RESULT_FAILED),
                                           (47.4, 8.5, -3.4e38, mavlink.MAV_RESULT_FAILED),
                                           (91.0, 8.5, 500.0, mavlink.MAV_RESULT_DENIED),
                                           (47.4, 181.0, 500.0, mavlink.MAV_RESULT_DENIED),
                                           (47.4, 8.5, NAN, mavlink.MAV_RESULT_DENIED),
                                           (12.0, 8.5, 500.0, mavlink.MAV_RESULT_FAILED)):  # 3900 km away
                    ack = await c.command(mavlink.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, p5, p6, p7)
                    assert ack.result == expect, (v.name, p5, p6, p7, ack)
                assert v.home_ned_m == home0
                # COMMAND_INT carries lat/lon as 1e7 integers: out of range there too
                ack = await c.command_int(mavlink.MAV_CMD_DO_SET_HOME, mavlink.MAV_FRAME_GLOBAL, 0, 0, 0, 0,
                                          int(95e7), int(8.5e7), 500.0)
                assert ack.result == mavlink.MAV_RESULT_DENIED
                # a sane home is accepted and reported
                ack = await c.command(mavlink.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, 47.397742, 8.545594, 490.0)
                assert ack.result == mavlink.MAV_RESULT_ACCEPTED
                hp = await c.wait_for("HOME_POSITION", lambda m: abs(m.altitude - 490_000) <= 1, 2.0)
                assert hp is not None
            # every nominal stream still flows (the defect: a 1e30 home stopped seven streams)
            await asyncio.sleep(0.1)
            for v, c in zip(emu.vehicles, clients):
                t0 = time.monotonic()
                counts0 = {n: c.count(n) for n in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE",
                                                   "GPS_RAW_INT", "HEARTBEAT", "SYS_STATUS", "EXTENDED_SYS_STATE")}
                await asyncio.sleep(1.2)
                for n, k in counts0.items():
                    assert c.count(n) > k, (v.name, n)
                assert time.monotonic() - t0 >= 1.2
                _no_internal_errors(v)

    run(main())


def test_absurd_finite_setpoints_are_flown_within_the_vehicle_limits_and_echoed_saturated():
    """Neither firmware range-checks a finite target; their position / velocity controllers clamp
    what it asks for (PX4 PositionControl velocity and tilt limits, ArduPilot AC_PosControl's
    kinematic limits). The emulator's inner loops do the same; its POSITION_TARGET_LOCAL_NED echo
    saturates at the float32 range instead of failing."""
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="ardupilot", yaw_enu_rad=math.pi / 4),
                            dict(kind="ackermann", autopilot="ardupilot"),
                            dict(kind="quadrotor", autopilot="px4", params={"MIS_TAKEOFF_ALT": 1.0})) as (emu, cl):
            (q, car, px4q), (cq, cc, cp) = emu.vehicles, cl
            for c, guided in ((cq, 4), (cc, 15)):
                assert (await c.command(mavlink.MAV_CMD_DO_SET_MODE, 1, guided, 0)).result == mavlink.MAV_RESULT_ACCEPTED
                assert (await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mavlink.MAV_RESULT_ACCEPTED
            # ArduCopter, heading north-east: a BODY_OFFSET_NED position (3.4e38, 3.4e38) ahead, i.e.
            # 4.8e38 m east once rotated: beyond what a float32 field can carry
            cq.setpoint_local(MASK_POS_ONLY, frame=mavlink.MAV_FRAME_BODY_OFFSET_NED, pos=(3.4e38, 3.4e38, -3.4e38))
            cc.setpoint_local(MASK_VEL_ONLY, vel=(1e30, -1e30, 0.0))
            # PX4 in flight: velocity 3.4e38 (x) and 1e30 (up)
            assert (await cp.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mavlink.MAV_RESULT_ACCEPTED
            assert (await cp.command(mavlink.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN)).result == 0
            await until(lambda: px4q.mode_name == "LOITER", 6.0, "PX4 takeoff done")
            sp = dict(type_mask=MASK_VEL_ONLY, vel=(3.4e38, 0.0, -1e30))
            cp.setpoint_local(**sp)
            await until(lambda: px4q.counters["setpoints_accepted"] >= 1, 1.0, "PX4 setpoint")
            assert (await cp.command(mavlink.MAV_CMD_DO_SET_MODE, 129, 6, 0)).result == mavlink.MAV_RESULT_ACCEPTED
            vmax = {id(v): v.sim.params for v in (q, car, px4q)}
            peak = {id(v): 0.0 for v in (q, car, px4q)}
            t_end = time.monotonic() + 2.0
            while time.monotonic() < t_end:
                cp.setpoint_local(**sp)
                cc.setpoint_local(MASK_VEL_ONLY, vel=(1e30, -1e30, 0.0))
                for v in (q, car, px4q):
                    vel = v.sim.v_enu_mps
                    peak[id(v)] = max(peak[id(v)], math.hypot(vel[0], vel[1]))
                    assert all(math.isfinite(x) for x in (*v.sim.p_enu_m, *vel))
                await asyncio.sleep(0.05)
            for v in (q, car, px4q):
                p = vmax[id(v)]
                assert peak[id(v)] <= p.v_max_mps * 1.05 + 1e-9, (v.name, peak[id(v)], p.v_max_mps)
                assert v.sim.v_enu_mps[2] <= p.vz_up_max_mps * 1.05
            assert peak[id(px4q)] > 0.5 * vmax[id(px4q)].v_max_mps  # it did fly the demand, at its limit
            # the feedback of the absurd target: saturated, finite, delivered
            ack = await cq.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED
            pt = await cq.wait_for("POSITION_TARGET_LOCAL_NED", timeout_s=1.0)
            assert pt.y == pytest.approx(3.4028234663852886e38, rel=1e-6) and math.isfinite(pt.x) and math.isfinite(pt.z)
            for v in (q, car, px4q):
                _no_internal_errors(v)

    run(main(), 40.0)


def test_param_request_list_is_answered_to_the_requester_only():
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4")) as (emu, (c,)):
            v = emu.vehicles[0]
            c.heartbeat()
            await until(lambda: v.counters["gcs_heartbeats"] >= 1, 1.0, "client is a peer")
            stranger = await RawClient.connect(v.local_port, system_id=77)
            try:
                stranger.send(mavlink.MAVLink_param_request_list_message(1, 1))
                n = len(v.params)
                await until(lambda: stranger.count("PARAM_VALUE") >= n, 3.0, "the stranger's list")
                await asyncio.sleep(0.2)
                assert c.count("PARAM_VALUE") == 0
                # the client's own list goes to it alone, concurrently with a stranger's restart
                c.send(mavlink.MAVLink_param_request_list_message(1, 1))
                stranger.send(mavlink.MAVLink_param_request_list_message(1, 1))
                await until(lambda: c.count("PARAM_VALUE") >= n, 3.0, "the client's list")
                idx = sorted({m.param_index for _, m in c.received["PARAM_VALUE"]})
                assert idx == list(range(n))
            finally:
                stranger.close()

    run(main())


def test_parameter_values_out_of_range_are_refused_with_the_old_value_echoed():
    """Neither firmware enforces the documented range on PARAM_SET (PX4 MavlinkParametersManager,
    ArduPilot GCS_Param: only NaN/inf are dropped); the emulator refuses a value outside it with
    PARAM_ERROR VALUE_OUT_OF_RANGE and the unchanged PARAM_VALUE, so a fuzzer cannot disable its own
    failsafe timers. In range values are stored."""
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4"),
                            dict(kind="quadrotor", autopilot="ardupilot")) as (emu, (px4, apm)):
            v, w = emu.vehicles
            for c, veh, name, bad in ((px4, v, "COM_OF_LOSS_T", 1e30), (px4, v, "COM_OF_LOSS_T", -1.0),
                                      (px4, v, "COM_OF_LOSS_T", NAN), (apm, w, "GUID_TIMEOUT", 100.0),
                                      (apm, w, "GUID_TIMEOUT", math.inf)):
                old = veh.params.get(name)
                since = time.monotonic()
                pv = await set_param(c, name, bad, mavlink.MAV_PARAM_TYPE_REAL32)
                assert pv.param_value == pytest.approx(old)
                err = await c.wait_for("PARAM_ERROR", lambda m: m.param_id == name, 1.0, since)
                assert err.error == mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
                assert veh.params.get(name) == old
            pv = await set_param(px4, "COM_OF_LOSS_T", 0.5, mavlink.MAV_PARAM_TYPE_REAL32)
            assert pv.param_value == pytest.approx(0.5) and v.params.get("COM_OF_LOSS_T") == pytest.approx(0.5)

    run(main())


def test_landed_state_reaches_in_air_when_offboard_starts_before_the_takeoff_altitude():
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4", params={"MIS_TAKEOFF_ALT": 3.0})) as (emu, (c,)):
            v = emu.vehicles[0]
            assert (await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mavlink.MAV_RESULT_ACCEPTED
            assert (await c.command(mavlink.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN)).result == 0
            await c.wait_for("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_TAKEOFF, 2.0)
            await until(lambda: v.sim.p_enu_m[2] > 0.5, 3.0, "half a metre up")
            sp = dict(type_mask=MASK_ACC_XY_POS_Z, pos=(0.0, 0.0, -1.0), acc=(0.0, 0.0, 0.0))
            c.setpoint_local(**sp)
            await until(lambda: v.counters["setpoints_accepted"] >= 1, 1.0, "setpoint")
            assert (await c.command(mavlink.MAV_CMD_DO_SET_MODE, 129, 6, 0)).result == mavlink.MAV_RESULT_ACCEPTED
            since = time.monotonic()
            got = None
            t_end = since + 2.0
            while got is None and time.monotonic() < t_end:
                c.setpoint_local(**sp)
                m = c.last("EXTENDED_SYS_STATE")
                if m is not None and m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR:
                    got = m
                await asyncio.sleep(0.05)
            assert got is not None, v.sim.landed_state
            assert v.mode_name == "OFFBOARD"

    run(main())
