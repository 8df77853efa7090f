"""Autopilot supervision (mission.supervision), the state machine alone and in the app on the perfect autopilot in
virtual time (sim.perfect_autopilot, mission.timing.VirtualTimeLoop): deterministic, well under a second of CPU per
flight. The same over real MAVLink to the emulator (RC mode switch held, kill switch, the autopilot's geofence,
PX4 and ArduPilot, quadrotor and rover) is tests/test_mission_takeover.py.
"""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mission.flightlog import read_flightlog
from mission.supervision import AutopilotSupervisor, SupervisionParams
from mission.verdict import EXIT_COMPLETED, EXIT_FAILED, EXIT_INTERRUPTED, decide, exit_code
from tests.test_mission_virtual import DD, QUAD, fly, mission, until


# ---------------------------------------------------------------------------------------------- state machine


def test_a_mode_the_app_did_not_ask_for_is_a_takeover_with_the_statustexts_as_reason() -> None:
    sup = AutopilotSupervisor(offboard_mode="OFFBOARD", hold_mode="HOLD")
    assert sup.update(0.0, armed=True, mode="POSCTL", t_heartbeat_s=0.0).state == "idle"  # not engaged yet
    sup.engage(1.0)
    assert sup.update(1.02, armed=True, mode="OFFBOARD", t_heartbeat_s=1.01).follows
    sup.statustext(0.5, "old text, before the last good HEARTBEAT")
    sup.statustext(1.30, "RC mode switch: Position")
    st = sup.update(1.50, armed=True, mode="POSCTL", t_heartbeat_s=1.49)
    assert st.state == "taken" and not st.follows and st.new is not None
    sup.statustext(1.9, "a late one joins the reason")
    sup.statustext(3.0, "too late to join")
    tk = st.new
    assert tk.what == "autopilot switched to POSCTL" and tk.previous_mode == "OFFBOARD"
    assert tk.reasons == ["RC mode switch: Position", "a late one joins the reason"]
    assert tk.summary == "autopilot switched to POSCTL (RC mode switch: Position; a late one joins the reason)"
    assert (tk.t_detected_s, tk.t_heartbeat_s, tk.t_last_ok_s) == (1.50, 1.49, 1.01)
    json.dumps(tk.as_dict(), allow_nan=False)
    # taken stays taken: back in OFFBOARD without a resume allowed changes nothing (hands off)
    for k in range(200):
        assert sup.update(2.0 + 0.02 * k, armed=True, mode="OFFBOARD", t_heartbeat_s=2.0 + 0.02 * k).state == "taken"
    assert len(sup.takeovers) == 1


def test_the_hold_the_app_asked_for_or_a_link_loss_caused_is_not_a_takeover() -> None:
    sup = AutopilotSupervisor(offboard_mode="GUIDED", hold_mode="HOLD")
    sup.engage(0.0)
    sup.hold_requested(True)  # the app's own watchdog asked for HOLD
    assert sup.update(0.1, armed=True, mode="HOLD", t_heartbeat_s=0.1).follows
    sup.hold_requested(False)
    assert sup.update(0.2, armed=True, mode="GUIDED", t_heartbeat_s=0.2).follows
    # a link outage: the autopilot's offboard-loss failsafe holds it; seen when the link returns
    assert sup.update(0.3, armed=True, mode="GUIDED", t_heartbeat_s=0.2, link_lost=True).follows
    st = sup.update(3.0, armed=True, mode="HOLD", t_heartbeat_s=2.99)  # link back, the first HEARTBEAT shows HOLD
    assert st.follows and st.link_loss_hold
    # any other mode after the outage is a takeover (a pilot may have switched during it)
    st = sup.update(3.1, armed=True, mode="MANUAL", t_heartbeat_s=3.05)
    assert st.new is not None and st.new.mode == "MANUAL"


def test_a_disarm_is_a_takeover_and_never_resumes() -> None:
    sup = AutopilotSupervisor(SupervisionParams(resume_after_takeover=True, resume_after_s=0.5))
    sup.engage(0.0)
    st = sup.update(1.0, armed=False, mode="OFFBOARD", t_heartbeat_s=1.0)
    assert st.new is not None and st.new.what == "autopilot disarmed"
    for k in range(100):  # re-armed by someone and in OFFBOARD: a resume after a disarm is never allowed
        assert sup.update(1.1 + 0.02 * k, armed=True, mode="OFFBOARD", t_heartbeat_s=1.1 + 0.02 * k).state == "taken"


def test_resume_only_after_the_operator_hands_back_for_the_whole_delay() -> None:
    sup = AutopilotSupervisor(SupervisionParams(resume_after_takeover=True, resume_after_s=1.0))
    sup.engage(0.0)
    assert sup.update(1.0, armed=True, mode="ALTCTL", t_heartbeat_s=1.0).new is not None
    t = 1.0
    # OFFBOARD again, but the position is stale for a moment and the link drops once: the delay restarts each time
    for fresh, lost in [(True, False)] * 30 + [(False, False)] + [(True, False)] * 30 + [(True, True)] + [(True, False)] * 49:
        t += 0.02
        st = sup.update(t, armed=True, mode="OFFBOARD", t_heartbeat_s=t, link_lost=lost, position_fresh=fresh)
        assert st.state == "taken" and not st.resume
    t += 0.05  # 1.03 s after the last interruption of the hand-back
    st = sup.update(t, armed=True, mode="OFFBOARD", t_heartbeat_s=t)
    assert st.resume and st.state == "engaged" and sup.takeovers[0].t_resumed_s == pytest.approx(t)


def test_verdicts_and_exit_codes() -> None:
    ok = {"steps": 100, "reach_time_s": 0.2, "collisions": 0, "max_error_quiet_m": 0.1}
    assert decide(ok, max_tracking_error_m=0.5) == ("completed", [])
    v, why = decide({**ok, "max_error_quiet_m": 0.7}, max_tracking_error_m=0.5)
    assert v == "failed" and "tracking error 0.700 m > max_tracking_error_m = 0.5 m" in why[0]
    v, why = decide({**ok, "collisions": 3, "min_clearance_m": -0.02}, max_tracking_error_m=0.5,
                    interruptions=["autopilot switched to POSCTL"])
    assert v == "failed" and why == ["collision: 3 tick(s) with clearance < 0 (min -0.020 m)"]  # failed wins
    assert decide({**ok, "reach_time_s": None}, max_tracking_error_m=0.5)[0] == "failed"
    assert decide({**ok, "fence_exits": 2, "min_fence_clearance_m": -0.01}, max_tracking_error_m=0.5)[0] == "failed"
    assert decide(ok, max_tracking_error_m=0.5, error="takeoff: timeout")[1] == ["error: takeoff: timeout"]
    v, why = decide(ok, max_tracking_error_m=0.5, interruptions=["autopilot disarmed (Kill-switch engaged)"],
                    finished=False)
    assert v == "interrupted" and why == ["autopilot disarmed (Kill-switch engaged)"]
    assert decide(ok, max_tracking_error_m=0.5, stopped=True, finished=False)[0] == "interrupted"
    assert exit_code(["completed", "completed"]) == EXIT_COMPLETED
    assert exit_code(["completed", "interrupted"]) == EXIT_INTERRUPTED
    assert exit_code(["interrupted", "failed"]) == EXIT_FAILED


# ---------------------------------------------------------------------------------------------- the app


def _count_offboard_requests(world: Any) -> dict[str, int]:
    """Instrument each perfect autopilot's start_offboard (the real method still runs)."""
    calls = {name: 0 for name in world.links}
    for name, ap in world.links.items():
        real = ap.start_offboard

        async def counted(real=real, name=name) -> None:
            calls[name] += 1
            await real()

        ap.start_offboard = counted
    return calls


def _takeover_flight(tmp_path: Path, *, resume: bool, hand_back_after_s: float | None = None,
                     disarm: bool = False) -> dict[str, Any]:
    quad = {**QUAD, "supervision": {"resume_after_takeover": resume, "resume_after_s": 1.0}}
    cfg = mission(tmp_path, [quad, DD], duration_s=10.0)
    out: dict[str, Any] = {}

    async def during(app: Any, world: Any) -> None:
        out["calls"] = _count_offboard_requests(world)
        await until(lambda: len(app.runners) == 2 and all(r.status.t_track_s > 3.0 for r in app.runners), 20.0)
        quad_ap = world.links["quad"]
        loop = asyncio.get_running_loop()
        out["t_change"] = loop.time()
        out["sent_at_change"] = quad_ap.setpoints_sent
        if disarm:
            quad_ap.inject_mode("OFFBOARD", "Kill-switch engaged", armed=False)
        else:
            quad_ap.inject_mode("POSCTL", "RC mode switch: Position")
        runner = app.runners[0]
        await until(lambda: runner.supervisor.taken, 2.0)
        out["sent_at_detection"] = quad_ap.setpoints_sent
        if hand_back_after_s is not None:
            await asyncio.sleep(hand_back_after_s)
            out["sent_before_hand_back"] = quad_ap.setpoints_sent
            quad_ap.inject_mode("OFFBOARD", "the pilot's switch back in Offboard")
        await until(lambda: all(r.status.done for r in app.runners), 60.0)
        out["sent_at_end"] = quad_ap.setpoints_sent

    result, world = fly(cfg, tmp_path / "run", during)
    out["result"], out["world"] = result, world
    return out


def test_a_pilots_mode_switch_ends_that_vehicles_mission_hands_off_and_the_other_goes_on(tmp_path: Path) -> None:
    out = _takeover_flight(tmp_path, resume=False)
    result = out["result"]
    quad, dd = result.vehicles
    tk = quad.takeovers[0]
    # seen at the first tick after the change (the perfect autopilot's telemetry is immediate): within 20 ms
    assert 0.0 <= tk.t_detected_s - out["t_change"] <= 0.02 + 1e-9
    assert tk.summary == "autopilot switched to POSCTL (RC mode switch: Position)"
    # no setpoint at all after the detection (the tick that saw it sent nothing), no OFFBOARD request again
    assert out["sent_at_end"] == out["sent_at_detection"] <= out["sent_at_change"] + 1
    assert out["calls"]["quad"] == 1 and out["calls"]["dd"] == 1
    assert out["world"].links["quad"].mode == "POSCTL" and out["world"].links["quad"].armed  # not landed by us
    assert quad.verdict == "interrupted" and quad.verdict_reasons == [tk.summary] and quad.phase == "interrupted"
    assert dd.verdict == "completed", dd.verdict_reasons
    assert result.exit_code == EXIT_INTERRUPTED and not result.ok
    data = read_flightlog(quad.run_dir / "flight.csv")
    fs = [str(f) for f in data["failsafe"]]
    assert fs[-1] == "takeover:POSCTL" and fs.count("takeover:POSCTL") == 1  # the detecting tick, then no ticks
    events = [json.loads(line) for line in (quad.run_dir / "events.jsonl").read_text().splitlines()]
    assert events[0]["event"] == "takeover" and events[0]["mode"] == "POSCTL"
    doc = json.loads((quad.run_dir / "metrics.json").read_text())
    assert doc["verdict"] == "interrupted" and doc["takeovers"][0]["reasons"] == ["RC mode switch: Position"]


def test_a_disarm_is_seen_and_ends_the_mission(tmp_path: Path) -> None:
    out = _takeover_flight(tmp_path, resume=True, disarm=True)  # a resume is allowed, but never after a disarm
    quad = out["result"].vehicles[0]
    assert quad.verdict == "interrupted" and quad.verdict_reasons == ["autopilot disarmed (Kill-switch engaged)"]
    assert out["calls"]["quad"] == 1
    # the resume policy keeps a brake stream going (never a tracking setpoint); nothing tracked after the disarm
    data = read_flightlog(quad.run_dir / "log.csv")
    assert float(np.max(data["t_mono_s"])) < quad.takeovers[0].t_detected_s


def test_with_resume_allowed_the_operator_hands_back_and_tracking_resumes(tmp_path: Path) -> None:
    out = _takeover_flight(tmp_path, resume=True, hand_back_after_s=2.0)
    quad = out["result"].vehicles[0]
    tk = quad.takeovers[0]
    assert out["calls"]["quad"] == 1  # the operator switched back; the app never asked
    assert math.isfinite(tk.t_resumed_s) and tk.t_resumed_s - (tk.t_detected_s + 2.0) == pytest.approx(1.0, abs=0.03)
    data = read_flightlog(quad.run_dir / "flight.csv")
    t, kind = data["t_mono_s"], [str(k) for k in data["sp_kind"]]
    between = (t > tk.t_detected_s) & (t < tk.t_resumed_s)
    assert between.any() and all(k.endswith("/brake") for k, b in zip(kind, between) if b)  # brakes only
    after = t > tk.t_resumed_s + 0.05
    assert any(k.endswith("/track") for k, a in zip(kind, after) if a)  # tracking again
    assert quad.verdict == "interrupted"
    assert quad.verdict_reasons == [tk.summary + " (handed back: tracking resumed)"]
    assert out["world"].links["quad"].landed.value == "on_ground"  # a normal end of mission: hover, land, disarm
