"""The autopilot takes control away: a pilot's RC mode switch (held), a kill switch, a geofence breach.

For PX4 and ArduPilot, quadrotor and rover, the way the firmwares see them: RC from a second GCS link
(RC_CHANNELS_OVERRIDE) or the in-process injection helpers, read through the firmware's own RC
parameters. Every change the client did not ask for shows in the next HEARTBEAT and comes with a
STATUSTEXT; both firmwares act on a *change* of the mode switch only, so a GCS request while the
switch is held is obeyed.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from links.mavlink.autopilots import px4_custom_mode
from tests.sitl_support import RawClient, emulated, int32_as_float, run, set_param
from tests.support import until

# wall-clock bounds (a failsafe within 0.8-2.5 s): one at a time under xdist (tests/conftest.py)
pytestmark = pytest.mark.realtime

NAN = math.nan
MASK_VEL_ONLY = 0xDC7
MASK_POS_ONLY = 0xDF8
PX4_OFFBOARD = px4_custom_mode(6)


async def _stream(c: RawClient, duration_s: float, **sp) -> None:
    t_end = time.monotonic() + duration_s
    while time.monotonic() < t_end:
        c.setpoint_local(**sp)
        await asyncio.sleep(0.05)


async def _offboard(v, c: RawClient, **sp) -> None:
    """Armed and in the firmware's offboard mode with a setpoint stream running."""
    assert (await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mavlink.MAV_RESULT_ACCEPTED
    c.setpoint_local(**sp)
    await until(lambda: v.offboard_stream_age_s() is not None or v.counters["setpoints_ignored"] > 0, 1.0, "setpoint")
    ap = v.autopilot
    mc = ap.encode_mode(ap.offboard_mode_name)
    ack = await c.command(mavlink.MAV_CMD_DO_SET_MODE, 129, mc.param2, mc.param3)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    c.setpoint_local(**sp)


def test_rc_mode_switch_held_for_px4_and_ardupilot_quad_and_rover():
    """inject_rc_mode: the mode changes, the HEARTBEAT shows it, a STATUSTEXT says why; with the
    switch still held a GCS request for the offboard mode is obeyed (both firmwares are edge
    triggered); moving the switch again takes control again."""
    cases = [("quadrotor", "px4", "POSCTL", "ALTCTL"), ("quadrotor", "ardupilot", "LOITER", "ALT_HOLD"),
             ("diffdrive", "px4", "POSCTL", "MANUAL"), ("ackermann", "ardupilot", "MANUAL", "ACRO")]

    async def main():
        async with emulated(*(dict(kind=k, autopilot=a) for k, a, _, _ in cases)) as (emu, clients):
            sp = dict(type_mask=MASK_VEL_ONLY, vel=(0.1, 0.0, 0.0))
            for v, c in zip(emu.vehicles, clients):
                await _offboard(v, c, **sp)
            for (kind, ap_name, pilot_mode, second_mode), v, c in zip(cases, emu.vehicles, clients):
                ap = v.autopilot
                pilot = ap.mode(pilot_mode)
                since = time.monotonic()
                v.inject_rc_mode(pilot_mode)
                hb = await c.wait_for("HEARTBEAT", lambda m: m.custom_mode == pilot.custom_mode, 1.5, since)
                assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
                txt = await c.wait_for("STATUSTEXT", lambda m: "RC mode switch" in m.text, 1.0, since)
                assert pilot.gcs_name in txt.text
                ev = v.events.of("mode_change")[-1]
                assert ev["reason"] == "rc_switch" and ev["new"] == pilot.gcs_name
                # the switch is held: the GCS asks for the offboard mode again and gets it
                c.setpoint_local(**sp)
                await asyncio.sleep(0.25)  # longer than ArduPilot's 200 ms debounce: a held switch never re-fires
                mc = ap.encode_mode(ap.offboard_mode_name)
                c.setpoint_local(**sp)
                ack = await c.command(mavlink.MAV_CMD_DO_SET_MODE, 129, mc.param2, mc.param3)
                assert ack.result == mavlink.MAV_RESULT_ACCEPTED, (kind, ap_name)
                await _stream(c, 0.3, **sp)
                assert v.mode_name == ap.offboard_mode.gcs_name, (kind, ap_name, v.mode_name)
                # the pilot moves the switch again: control is taken again
                v.inject_rc_mode(second_mode)
                t_end = time.monotonic() + 1.0
                while v.mode != ap.mode(second_mode) and time.monotonic() < t_end:
                    c.setpoint_local(**sp)
                    await asyncio.sleep(0.05)
                assert v.mode == ap.mode(second_mode), (kind, ap_name, v.mode_name)
                assert v.counters["rc_mode_switches"] == 2

    run(main(), 40.0)


def test_rc_override_from_a_second_gcs_link_drives_the_mode_switch():
    """A second GCS (sysid 250) sends RC_CHANNELS_OVERRIDE; the firmware's RC parameters map it.
    PX4: RC_MAP_FLTMODE + COM_FLTMODEx, the first position is only a baseline. ArduCopter:
    FLTMODE_CH 5 with FLTMODE1..6, the position found is applied after the 200 ms debounce.
    Overrides that stop expire without a mode change."""
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4"),
                            dict(kind="quadrotor", autopilot="ardupilot")) as (emu, (cp, ca)):
            px4, apm = emu.vehicles
            int32 = mavlink.MAV_PARAM_TYPE_INT32
            await set_param(cp, "RC_MAP_FLTMODE", int32_as_float(6), int32)
            await set_param(cp, "COM_FLTMODE1", int32_as_float(2), int32)  # slot 1: Position
            await set_param(cp, "COM_FLTMODE6", int32_as_float(7), int32)  # slot 6: Offboard
            sp = dict(type_mask=MASK_VEL_ONLY)
            await _offboard(px4, cp, **sp)
            await _offboard(apm, ca, **sp)
            pilots = [await RawClient.connect(v.local_port, system_id=250) for v in (px4, apm)]
            try:
                def rc(p: RawClient, ch: int, pwm: int) -> None:
                    vals = [65535] * 18
                    vals[ch - 1] = pwm
                    p.send(mavlink.MAVLink_rc_channels_override_message(0, 0, *vals))

                # PX4: the switch starts in slot 6 (a baseline, nothing happens), then goes to slot 1
                for _ in range(5):
                    rc(pilots[0], 6, 1900)
                    cp.setpoint_local(**sp)
                    await asyncio.sleep(0.05)
                assert px4.mode_name == "OFFBOARD"
                since = time.monotonic()
                rc(pilots[0], 6, 1100)
                await cp.wait_for("HEARTBEAT", lambda m: m.custom_mode == px4_custom_mode(3), 1.5, since)
                # ArduCopter: slot 3 (1425 us) is FLTMODE3 = LOITER (5) by default: applied after the debounce
                since = time.monotonic()
                for _ in range(6):
                    rc(pilots[1], 5, 1425)
                    await asyncio.sleep(0.05)
                hb = await ca.wait_for("HEARTBEAT", lambda m: m.custom_mode == 5, 1.5, since)
                assert hb is not None and apm.events.of("rc_mode_switch")[-1]["slot"] == 3
                t_switch = apm.events.of("mode_change")[-1]["mono_s"]
                assert t_switch - since >= 0.2  # ArduPilot's switch debounce
                # the overrides stop: they expire (ArduPilot RC_OVERRIDE_TIME 3 s), no further mode change
                n = apm.counters["mode_changes"]
                await until(lambda: not apm.rc.pwm, 4.0, "override expired")
                assert apm.counters["mode_changes"] == n
            finally:
                for p in pilots:
                    p.close()

    run(main(), 40.0)


def test_kill_switch_px4_lockdown_then_disarm_ardupilot_estop_and_arm_switch():
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4", params={"MIS_TAKEOFF_ALT": 1.5,
                                                                            "COM_KILL_DISARM": 1.0}),
                            dict(kind="quadrotor", autopilot="ardupilot", params={"DISARM_DELAY": 2}),
                            dict(kind="ackermann", autopilot="ardupilot"),
                            dict(kind="diffdrive", autopilot="px4", params={"COM_KILL_DISARM": 0.5})) as (emu, cl):
            px4, apm, rover, dd = emu.vehicles
            cp, ca, cr, cd = cl
            # two quads in the air
            assert (await cp.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == 0
            assert (await cp.command(mavlink.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN)).result == 0
            assert (await ca.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 0)).result == 0
            assert (await ca.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == 0
            assert (await ca.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.5)).result == 0
            for v in (rover, dd):
                c = cl[emu.vehicles.index(v)]
                await _offboard(v, c, type_mask=MASK_VEL_ONLY, vel=(0.2, 0.0, 0.0))
            await until(lambda: px4.sim.p_enu_m[2] > 1.2 and apm.sim.p_enu_m[2] > 1.2, 6.0, "both quads up")

            # PX4: motors off at once, still armed (lockdown), disarmed COM_KILL_DISARM later
            since = time.monotonic()
            px4.inject_kill_switch()
            await cp.wait_for("STATUSTEXT", lambda m: m.text == "Kill-switch engaged", 1.0, since)
            assert px4.armed and not px4.sim.armed
            hb = await cp.wait_for("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 3.0, since)
            t_dis = time.monotonic()
            assert 0.8 <= t_dis - since <= 2.5, t_dis - since
            await cp.wait_for("STATUSTEXT", lambda m: m.text == "Disarmed by kill-switch", 1.0, since)
            assert px4.sim.p_enu_m[2] < 1.2  # it fell
            ack = await cp.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack.result == mavlink.MAV_RESULT_DENIED  # arming refused while the switch is on
            assert hb is not None

            # ArduCopter motor emergency stop (RC7_OPTION 31): motors off, disarmed DISARM_DELAY / 2 later
            since = time.monotonic()
            apm.inject_kill_switch()
            assert apm.params.get("RC7_OPTION") == 31
            await ca.wait_for("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 3.0, since)
            await ca.wait_for("STATUSTEXT", lambda m: m.text == "Throttle disarmed", 1.0, since)
            assert 0.8 <= time.monotonic() - since <= 2.5

            # ArduRover arm/disarm switch (RCn_OPTION 153) to low: disarmed at once
            since = time.monotonic()
            rover.inject_rc_disarm()
            await cr.wait_for("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 1.5, since)
            assert rover.events.of("disarmed")[-1]["reason"] == "rc_switch"
            # PX4 rover kill switch: lockdown then disarm
            since = time.monotonic()
            dd.inject_kill_switch()
            await cd.wait_for("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 2.5, since)
            for v in emu.vehicles:
                assert v.counters["handler_errors"] == 0 and v.counters["tick_errors"] == 0

    run(main(), 40.0)


def test_geofence_breach_px4_hold_and_ardupilot_rtl_and_arducopter_refuses_targets_outside():
    async def main():
        async with emulated(dict(kind="quadrotor", autopilot="px4",
                                 params={"GF_MAX_HOR_DIST": 1.0, "GF_ACTION": 2}),
                            dict(kind="quadrotor", autopilot="ardupilot",
                                 params={"FENCE_ENABLE": 1, "FENCE_ACTION": 1, "FENCE_RADIUS": 30.0}),
                            dict(kind="ackermann", autopilot="ardupilot",
                                 params={"FENCE_ENABLE": 1, "FENCE_ACTION": 2})) as (emu, (cp, ca, cr)):
            px4, apm, rover = emu.vehicles
            # PX4: climbing east out of a 1 m cylinder in OFFBOARD -> GF_ACTION 2 = Hold
            sp = dict(type_mask=MASK_VEL_ONLY, vel=(0.0, 0.8, -0.3))  # NED: 0.8 m/s east, 0.3 m/s up
            await _offboard(px4, cp, **sp)
            since = time.monotonic()
            t_end = since + 5.0
            while px4.mode_name == "OFFBOARD" and time.monotonic() < t_end:
                cp.setpoint_local(**sp)
                await asyncio.sleep(0.05)
            assert px4.mode_name == "LOITER", px4.mode_name
            await cp.wait_for("STATUSTEXT", lambda m: m.text.startswith("Geofence violated"), 1.0, since)
            ss = await cp.wait_for("SYS_STATUS", lambda m: not m.onboard_control_sensors_health
                                   & mavlink.MAV_SYS_STATUS_GEOFENCE, 2.0, since)
            assert ss.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_GEOFENCE
            assert px4.events.of("failsafe")[-1]["cause"] == "geofence"
            assert math.hypot(*px4.sim.p_enu_m[:2]) > 1.0

            # ArduCopter: a GUIDED position target 50 m away (outside the 30 m fence) is refused ...
            assert (await ca.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 0)).result == 0
            assert (await ca.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == 0
            assert (await ca.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0)).result == 0
            await until(lambda: apm.sim.p_enu_m[2] > 0.8, 5.0, "ArduCopter up")
            ca.setpoint_local(MASK_POS_ONLY, pos=(50.0, 0.0, -1.0))
            await until(lambda: apm.counters["setpoints_rejected"] >= 1, 1.0, "target outside the fence refused")
            assert apm.events.of("setpoint_rejected")[-1]["reason"] == "target outside the fence"
            # ... and an injected breach fires FENCE_ACTION 1 = RTL
            since = time.monotonic()
            apm.inject_geofence_breach()
            await ca.wait_for("HEARTBEAT", lambda m: m.custom_mode == 6, 1.5, since)
            await ca.wait_for("STATUSTEXT", lambda m: m.text.startswith("Fence Breached"), 1.0, since)
            # ArduRover FENCE_ACTION 2 = HOLD
            await _offboard(rover, cr, type_mask=MASK_VEL_ONLY, vel=(0.3, 0.0, 0.0))
            since = time.monotonic()
            rover.inject_geofence_breach()
            await cr.wait_for("HEARTBEAT", lambda m: m.custom_mode == 4, 1.5, since)

    run(main(), 40.0)
