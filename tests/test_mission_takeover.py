"""The autopilot takes control away during a real closed-loop flight (emulator over UDP, mocap over Zenoh, loopback).

PX4 and ArduPilot, quadrotor and rover: a pilot's RC mode switch, held (PX4 from a second GCS link sending
RC_CHANNELS_OVERRIDE through the firmware's RC_MAP_FLTMODE / COM_FLTMODEx; the others by the emulator's RC
injection), a kill switch (PX4 RC_MAP_KILL_SW: lockdown, still armed in OFFBOARD until COM_KILL_DISARM; ArduPilot's
motor emergency stop, RCn_OPTION 31: ArduCopter disarms later, ArduRover stays armed in GUIDED: in both cases the
autopilot's STATUSTEXT is what tells), ArduPilot's arm/disarm switch (RCn_OPTION 153), and the autopilot's own geofence (PX4 GF_MAX_HOR_DIST -> GF_ACTION Hold, flown
into; ArduRover FENCE_ACTION Hold, injected). The emulator's HEARTBEAT goes out at 1 Hz only (``hb_on_change`` off,
as real PX4), so the detection bound is the real one: one HEARTBEAT period + 0.1 s after the change.

For each takeover: the app sees it within that bound, sends no setpoint at all afterwards (counted on the
emulator's side), never asks for OFFBOARD/GUIDED again, logs the new mode with the autopilot's STATUSTEXT, ends
that vehicle's mission as ``interrupted`` and the run exits 3; the other vehicles go on. The default run flies
each fault once per firmware and kind (RC: PX4 quad, ArduRover car; kill: ArduCopter, PX4 rover; fence: PX4 quad,
ArduRover car, with an ArduCopter that dodges a walker beside the wall of the app's own keep-in box); the other
combinations are under the ``campaign`` marker.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("sitl.emulator")
pytestmark = pytest.mark.realtime  # flies on the wall clock: one at a time (tests/conftest.py)

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from mission.flightlog import read_flightlog  # noqa: E402
from mission.verdict import EXIT_INTERRUPTED  # noqa: E402
from tests.mission_support import TruthMonitor, fly, mission, vehicle  # noqa: E402
from tests.sitl_support import RawClient  # noqa: E402
from tests.support import until  # noqa: E402

HEARTBEAT_PERIOD_S = 1.0
SETPOINT_COUNTERS = ("setpoints_accepted", "setpoints_ignored", "setpoints_rejected")
#: PX4's flight-mode switch on channel 6: slot 1 Position, slot 6 Offboard (the pilot starts in Offboard)
PX4_RC = {"RC_MAP_FLTMODE": 6, "COM_FLTMODE1": 2, "COM_FLTMODE6": 7}
PX4_SLOT_PWM = {1: 1100, 6: 1900}


def _received(ev: Any) -> int:
    return sum(ev.counters[k] for k in SETPOINT_COUNTERS)


class Pilot:
    """A second GCS on the vehicle's port holding the RC mode switch (RC_CHANNELS_OVERRIDE at 10 Hz)."""

    def __init__(self, client: RawClient, channel: int, pwm: int) -> None:
        self.client, self.channel, self.pwm = client, channel, pwm
        self.task = asyncio.ensure_future(self._hold())

    async def _hold(self) -> None:
        while True:
            vals = [65535] * 18
            vals[self.channel - 1] = self.pwm
            self.client.send(mavlink.MAVLink_rc_channels_override_message(0, 0, *vals))
            await asyncio.sleep(0.1)

    def close(self) -> None:
        self.task.cancel()
        self.client.close()


async def _tracking(app: Any, name: str, seconds: float) -> Any:
    await until(lambda: any(r.v.name == name for r in app.runners), 30.0, f"{name} runner")
    runner = next(r for r in app.runners if r.v.name == name)
    await until(lambda: runner.phase == "track" and runner.status.t_track_s > seconds, 40.0, f"{name} tracking")
    return runner


async def _take_over(em: Any, app: Any, name: str, after_s: float, action: Any, marks: dict[str, Any]) -> None:
    """After ``after_s`` of tracking run ``action(ev)``; record the emulator's change, the app's detection and the
    setpoints the emulator received after it."""
    runner = await _tracking(app, name, after_s)
    ev = em.vehicle(name)
    kinds = ("mode_change", "disarmed", "kill_switch")
    n0 = {k: len(ev.events.of(k)) for k in kinds}
    m: dict[str, Any] = {"t_action": time.monotonic()}
    res = action(ev)
    if asyncio.iscoroutine(res):
        await res
    await until(lambda: runner.supervisor.taken, 8.0, f"{name}: takeover seen")
    # the detecting tick sent nothing; the one before left 20 ms earlier and has landed (one loop, loopback)
    m["received_at_detection"] = _received(ev)
    changes = [e for k in kinds for e in ev.events.of(k)[n0[k]:]]  # the kill switch: the motors stop there
    m["t_change"] = min(e["mono_s"] for e in changes)
    m["changes"] = changes
    m["runner"], m["ev"] = runner, ev
    marks[name] = m


def _slow_heartbeats(em: Any) -> None:
    """Real PX4 sends the mode in its next periodic HEARTBEAT only: no out-of-band one on a change."""
    for v in em.emulator.vehicles:
        v.spec = dataclasses.replace(v.spec, hb_on_change=False)


def _check_takeover(result: Any, marks: dict[str, Any], name: str, what: str, text: str) -> float:
    r = next(v for v in result.vehicles if v.name == name)
    assert name in marks, (name, r.verdict, r.verdict_reasons, r.phase, [t.summary for t in r.takeovers])
    m = marks[name]
    tk = r.takeovers[0]
    assert len(r.takeovers) == 1 and tk.what == what, (name, tk.summary)
    delay = tk.t_detected_s - m["t_change"]
    assert 0.0 <= delay <= HEARTBEAT_PERIOD_S + 0.1, (name, delay)
    assert any(text in x for x in tk.reasons), (name, tk.reasons)
    assert _received(m["ev"]) == m["received_at_detection"], f"{name}: setpoints reached the vehicle after the takeover"
    assert r.stats["offboard_entries"] == 1, name  # never asked for OFFBOARD/GUIDED again
    assert r.verdict == "interrupted" and r.verdict_reasons == [tk.summary], (name, r.verdict, r.verdict_reasons)
    data = read_flightlog(r.run_dir / "flight.csv")
    after = data["t_mono_s"] >= tk.t_detected_s - 1e-4  # the detecting tick (the log keeps 0.1 ms), and any after
    kinds = [str(k) for k, a in zip(data["sp_kind"], after) if a]
    assert kinds and set(kinds) == {"none"}, (name, kinds)  # hands off: not one setpoint from the detecting tick on
    return delay


def _diagonal_flight(tmp_path: Path, cases: dict[str, tuple[str, str, str]]) -> dict[str, float]:
    """One flight: every vehicle gets its fault (``rc`` / ``kill`` / ``disarm``) after its own tracking time; returns
    the delays."""
    vehicles, params = [], {}
    for i, (name, (kind, ap, _fault)) in enumerate(cases.items()):
        vehicles.append(vehicle(name, kind, ap, (8.0 * i, 0.0)))  # ArduCopter keeps its DISARM_DELAY (10 s): a
        # shorter one disarms a copter that waits on the ground for its takeoff on a loaded machine
        p: dict[str, float] = {}
        if ap == "px4":
            p.update(PX4_RC)
            p["COM_KILL_DISARM"] = 5.0  # PX4's default: the lockdown's STATUSTEXT is seen long before the disarm
        params[name] = p
    cfg = mission(vehicles, duration_s=14.0, log_dir=tmp_path, app={"land_timeout_s": 8.0})
    marks: dict[str, Any] = {}
    pilots: list[Pilot] = []

    async def during(em: Any, app: Any) -> None:
        _slow_heartbeats(em)
        jobs = []
        for i, (name, (kind, ap, fault)) in enumerate(cases.items()):
            after = 2.0 + 0.7 * i  # staggered: the others are still tracking when one is taken
            if fault == "rc" and ap == "px4":  # the real MAVLink path: RC_CHANNELS_OVERRIDE from a second GCS
                client = await RawClient.connect(em.vehicle(name).port, system_id=250)
                pilot = Pilot(client, 6, PX4_SLOT_PWM[6])  # the switch in Offboard: a baseline, nothing happens
                pilots.append(pilot)

                def flip(ev: Any, pilot: Pilot = pilot) -> None:
                    pilot.pwm = PX4_SLOT_PWM[1]  # to Position, and held there

                action = flip
            elif fault == "rc":  # the emulator's RC injection: the switch moved and held
                action = (lambda ev: ev.inject_rc_mode("MANUAL" if ev.autopilot.vehicle_class == "rover" else "LOITER"))
            elif fault == "disarm":  # ArduPilot's arm/disarm switch (RCn_OPTION 153) to low
                action = (lambda ev: ev.inject_rc_disarm())
            else:
                action = (lambda ev: ev.inject_kill_switch())
            jobs.append(_take_over(em, app, name, after, action, marks))
        try:
            await asyncio.gather(*jobs)
            await until(lambda: all(r.status.done for r in app.runners), 60.0, "every vehicle done")  # switch held
        finally:
            for pilot in pilots:
                pilot.close()

    result, em = asyncio.run(fly(cfg, tmp_path / "run", during=during, timeout_s=150.0, vehicle_params=params))
    delays = {}
    for name, (kind, ap, fault) in cases.items():
        if fault == "rc":
            r = next(v for v in result.vehicles if v.name == name)
            want = "POSCTL" if ap == "px4" else "MANUAL" if kind != "quadrotor" else "LOITER"  # PX4: switch slot 1
            what = f"autopilot switched to {want}"
            delays[name] = _check_takeover(result, marks, name, what, "RC mode switch")
        elif fault == "disarm":
            delays[name] = _check_takeover(result, marks, name, "autopilot disarmed", "Throttle disarmed")
        else:  # the lockdown / emergency stop's STATUSTEXT, before any disarm (PX4 COM_KILL_DISARM, 5 s by default)
            text = "Kill-switch" if ap == "px4" else "Motor emergency stop"
            delays[name] = _check_takeover(result, marks, name, "autopilot stopped the motors", text)
        ev = marks[name]["ev"]
        if fault == "rc":
            assert ev.armed, name  # hands off: the app neither landed nor disarmed the pilot's vehicle
    # the others went on: the last one taken was still tracking after the first takeover
    first = min(marks.values(), key=lambda m: m["t_change"])
    last_name = max(marks, key=lambda n: marks[n]["t_change"])
    last = next(v for v in result.vehicles if v.name == last_name)
    t_track = read_flightlog(last.run_dir / "log.csv")["t_mono_s"]
    assert np.count_nonzero(t_track > first["runner"].supervisor.takeovers[0].t_detected_s) > 25
    assert result.exit_code == EXIT_INTERRUPTED
    print("\ndetection delay after the change (s): " + ", ".join(f"{n} {d:.3f}" for n, d in delays.items()))
    return delays


def test_rc_mode_switch_and_kill_switch_px4_and_ardupilot_quad_and_rover(tmp_path: Path) -> None:
    _diagonal_flight(tmp_path, {"quad_px4": ("quadrotor", "px4", "rc"), "car_ap": ("ackermann", "ardupilot", "rc"),
                                "quad_ap": ("quadrotor", "ardupilot", "kill"), "dd_px4": ("diffdrive", "px4", "kill")})


@pytest.mark.campaign
def test_rc_mode_switch_and_kill_switch_the_other_combinations(tmp_path: Path) -> None:
    # ArduRover's motor emergency stop (RCn_OPTION 31) stays armed in GUIDED (only its STATUSTEXT tells); the
    # differential drive's pilot uses the arm/disarm switch (RCn_OPTION 153) instead
    _diagonal_flight(tmp_path, {"quad_px4": ("quadrotor", "px4", "kill"), "car_ap": ("ackermann", "ardupilot", "kill"),
                                "quad_ap": ("quadrotor", "ardupilot", "rc"), "dd_px4": ("diffdrive", "px4", "rc"),
                                "car_px4": ("ackermann", "px4", "rc"), "dd_ap": ("diffdrive", "ardupilot", "disarm")})


class FenceMonitor(TruthMonitor):
    """TruthMonitor that also samples one vehicle's true distance to its keep-in fence and to the walker (from the
    motion the mocap actually publishes: the walk is started during the flight) at every tick it tracks."""

    def __init__(self, name: str, fence: Any, radius_m: float) -> None:
        super().__init__()
        self.name, self.fence, self.radius_m = name, fence, radius_m
        self.fence_truth: list[float] = []
        self.walker_truth: list[float] = []

    def on_tick(self, runner: Any, row: Any) -> None:
        super().on_tick(runner, row)
        if runner.v.name == self.name and self.em is not None and runner.phase in ("track", "hover"):
            p = np.asarray(self.em.sim(self.name).p_enu_m[:2], float)
            self.fence_truth.append(self.fence.clearance(p, self.radius_m))
            ob = next(o for o in self.em.mocap.obstacles if o.name == "walker")
            po = np.asarray(ob.motion.state(self.em.emulator.t_s)[0], float)[:2]
            self.walker_truth.append(float(np.linalg.norm(po - p)) - ob.radius_m - self.radius_m)


#: the scene of the control-level fence campaign (tests/test_geofence.py) on the emulator: the quadrotor flies a
#: straight lane along +x at LANE_MPS, its disk LANE_CLEAR_M from the keep-in box's upper wall (the campaign's closest); a walker (radius 0.3 m)
#: comes from ahead and below, heading up and against it (135 deg), and crosses the lane 0.05 m below it where the
#: reference is at T_HIT_S; it starts WALKER_FROM_M before that point, at WALKER_MPS, and is re-timed on the way
LANE_Y, LANE_MPS, T_HIT_S, LANE_CLEAR_M = 0.0, 0.5, 4.0, 0.15
WALKER_DIR = np.array([math.cos(math.radians(135.0)), math.sin(math.radians(135.0))])
WALKER_FROM_M, WALKER_MPS = 3.5, 0.25


def _fence_scene(x0: float) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any], np.ndarray]:
    """(the quadrotor's lane reference, its keep-in box, the walker, the walker's crossing point)."""
    hit = np.array([x0 + LANE_MPS * T_HIT_S, LANE_Y - 0.05])
    ref = {"type": "spline", "waypoints_enu_m": [[x0, LANE_Y], [x0 + 6.0, LANE_Y], [x0 + 12.0, LANE_Y]],
           "speed_mps": LANE_MPS, "loop": False}
    fence = {"keep_in_box_min_enu_m": [x0 - 1.0, LANE_Y - 1.5], "keep_in_box_max_enu_m": [x0 + 13.0, LANE_Y + 0.2 + LANE_CLEAR_M]}
    walker = {"name": "walker", "radius_m": 0.3, "motion": "constant_velocity",
              "p0_enu_m": list(hit - WALKER_FROM_M * WALKER_DIR), "v_enu_mps": list(WALKER_MPS * WALKER_DIR)}
    return ref, fence, walker, hit


async def _time_walker(em: Any, app: Any, name: str, hit: np.ndarray, t_ref_hit_s: float) -> None:
    """When the vehicle tracks, the walker changes its pace along its line (position continuous: the mocap shows a
    person walking faster, never a jump) so that it reaches ``hit`` when the reference passes it (reference time
    ``t_ref_hit_s``): the startup time of the emulated fleet varies with the load, so this is timed on the vehicle's
    own tracking clock."""
    from sim.scripted import ConstantVelocity

    runner = await _tracking(app, name, 0.02)
    now = em.emulator.t_s
    t_hit = now + max(t_ref_hit_s - runner.status.t_track_s, 0.5)
    i, ob = next((i, o) for i, o in enumerate(em.mocap.obstacles) if o.name == "walker")
    p_now = np.asarray(ob.motion.state(now)[0], float)[:2]
    v = (hit - p_now) / (t_hit - now)
    walk = ConstantVelocity(tuple(p_now - v * now), tuple(v))
    em.mocap.obstacles = em.mocap.obstacles[:i] + (dataclasses.replace(ob, motion=walk),) + em.mocap.obstacles[i + 1:]


def test_autopilot_geofence_breach_is_a_takeover_and_the_app_fence_holds_while_dodging(tmp_path: Path) -> None:
    ref, fence, walker, hit = _fence_scene(16.0)
    # the quadrotor brakes to let the walker pass and then catches up with its point at the SMC's pace (K = 1), for
    # longer than the 3 s encounter window on a loaded machine: its tracking bound here is 1 m (measured 0.3-0.76 m)
    lane = vehicle("quad_ap", "quadrotor", "ardupilot", (16.0, 0.0), geofence=fence,
                   metrics={"max_tracking_error_m": 1.0})
    lane["reference"] = ref
    cfg = mission([vehicle("quad_px4", "quadrotor", "px4", (0.0, 0.0)),
                   vehicle("car_ap", "ackermann", "ardupilot", (8.0, 0.0)),
                   lane],
                  [walker], duration_s=12.0, log_dir=tmp_path, app={"land_timeout_s": 8.0})
    params = {"quad_px4": {"GF_MAX_HOR_DIST": 1.5, "GF_ACTION": 2}, "car_ap": {"FENCE_ENABLE": 1, "FENCE_ACTION": 2}}
    marks: dict[str, Any] = {}
    mon = FenceMonitor("quad_ap", cfg.vehicle("quad_ap").make_geofence(), 0.2)

    async def during(em: Any, app: Any) -> None:
        _slow_heartbeats(em)
        await asyncio.gather(
            _take_over(em, app, "quad_px4", 0.5, lambda ev: None, marks),  # it flies out of its 1.5 m cylinder
            _take_over(em, app, "car_ap", 3.0, lambda ev: ev.inject_geofence_breach(), marks),
            _time_walker(em, app, "quad_ap", hit, T_HIT_S))

    result, em = asyncio.run(fly(cfg, tmp_path / "run", monitor=mon, during=during, timeout_s=150.0,
                                 vehicle_params=params))
    d1 = _check_takeover(result, marks, "quad_px4", "autopilot switched to HOLD", "Geofence violated")
    d2 = _check_takeover(result, marks, "car_ap", "autopilot switched to HOLD", "Fence")
    print(f"\ngeofence breach: detection delay quad_px4 {d1:.3f} s, car_ap {d2:.3f} s")
    # the third vehicle went on and kept inside its keep-in box while the walker pushed it toward the wall
    q = next(v for v in result.vehicles if v.name == "quad_ap")
    data = read_flightlog(q.run_dir / "log.csv")
    print(f"app keep-in fence on the emulator: min truth distance to the fence {min(mon.fence_truth):.3f} m "
          f"(measured {np.nanmin(data['fence_clearance_m']):.3f} m), min truth clearance to the walker "
          f"{min(mon.walker_truth):.3f} m")
    print(f"quad_ap max_error_quiet_m {q.metrics['max_error_quiet_m']}")
    assert q.verdict == "completed", q.verdict_reasons
    assert mon.fence_truth and min(mon.fence_truth) >= 0.0, min(mon.fence_truth)
    assert min(mon.walker_truth) >= 0.0, min(mon.walker_truth)
    # it was pushed there: the walker's row was on and the disk came closer to the wall than its lane (the SMC keeps it within ~5 mm of the lane otherwise); the
    # dodge is mostly braking (a holonomic vehicle lets a crossing walker pass), the fence binds in the control-level
    # campaign (tests/test_geofence.py)
    assert (data["on_walker"] > 0.5).any() and min(mon.fence_truth) < LANE_CLEAR_M - 0.02, min(mon.fence_truth)
    assert q.metrics["min_fence_clearance_m"] >= 0.0 and q.metrics["fence_exits"] == 0
    assert result.exit_code == EXIT_INTERRUPTED
