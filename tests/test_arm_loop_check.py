"""The arming loop check (mission.sequencer.VehicleRunner._wait_loop_keeps_rate): before arming, the vehicle's whole
control tick runs on the app's schedule without sending anything, and the vehicle arms only once its last
``app.arm_loop_check_s`` of deadlines kept the rate as the verdict counts it (at most ``max_late_tick_fraction``
late by more than half a period, or skipped). A machine too slow or too busy for its vehicles is refused before
anything arms, with the numbers and the settings in the error; a loop that settles arms after waiting.

The first tests are on the perfect autopilot in virtual time, the loop starved by ``VirtualTimeLoop.stall``
(deterministic); the last one starves a real-time loop by blocking it, as a CPU-hungry neighbour would."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mission.app import MissionApp
from mission.flightlog import read_flightlog
from mission.timing import LoopClock, run_virtual
from sim.perfect_autopilot import PerfectWorld
from tests.test_mission_virtual import DD, fly, mission

CHECK = {"arm_loop_check_s": 0.5, "arm_loop_wait_s": 2.0}


def events_of(run_dir: Path) -> list[dict[str, Any]]:
    path = run_dir / "events.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.is_file() else []


def starve(until_s: float, block_s: float = 0.025, every_s: float = 0.03):
    """A `during` for fly(): the loop is blocked block_s out of every every_s (virtual time) until until_s."""

    async def during(app: Any, world: PerfectWorld) -> None:
        loop = asyncio.get_running_loop()
        while loop.time() < until_s:
            loop.stall(block_s)  # type: ignore[attr-defined]
            await asyncio.sleep(every_s - block_s)

    return during


def test_a_loop_that_cannot_keep_its_rate_is_refused_before_anything_arms(tmp_path: Path) -> None:
    cfg = mission(tmp_path, [DD], duration_s=2.0, app=CHECK)
    result, world = fly(cfg, tmp_path / "run", starve(until_s=30.0))
    r = result.vehicles[0]
    assert not r.completed and r.verdict == "failed"
    assert "did not keep 50 Hz" in r.error and "app.arm_loop_check_s" in r.error and "app.arm_loop_wait_s" in r.error
    assert "max_late_tick_fraction = 5%" in r.error and "not arming" in r.error, r.error
    link = world.links["dd"]
    assert not link.armed and link.setpoints_sent == 0  # nothing armed, nothing streamed
    assert r.stats["dry_ticks"] > 0 and r.stats["setpoints"] == 0
    assert r.stats["arm_loop_check"]["ok"] is False and r.stats["arm_loop_check"]["late_fraction"] > 0.2
    assert [e["event"] for e in events_of(r.run_dir)] == ["loop_wait"]


def test_a_loop_that_settles_arms_after_waiting_and_its_dry_ticks_send_nothing(tmp_path: Path) -> None:
    cfg = mission(tmp_path, [DD], duration_s=2.0, app=CHECK)
    result, world = fly(cfg, tmp_path / "run", starve(until_s=0.8))
    r = result.vehicles[0]
    assert r.completed, (r.error, r.verdict_reasons)
    ev = events_of(r.run_dir)
    assert [e["event"] for e in ev] == ["loop_wait", "loop_ok"]
    assert ev[1]["waited_s"] > 0.3 and ev[1]["late_fraction"] <= 0.05
    assert r.stats["arm_loop_check"]["ok"] is True
    # every dry tick ran the control path and sent nothing: the setpoints are the streamed ticks', and the flight
    # log starts with the stream
    dry, ticks, sent = r.stats["dry_ticks"], r.stats["ticks"], r.stats["setpoints"]
    assert dry >= 25 and sent == world.links["dd"].setpoints_sent == ticks - dry
    flight = read_flightlog(r.run_dir / "flight.csv")
    assert flight.rows == ticks - dry and flight["phase"][0] == "prestream"


def test_no_check_arms_at_once(tmp_path: Path) -> None:
    cfg = mission(tmp_path, [DD], duration_s=1.0, app={"arm_loop_check_s": 0.0})
    result, _ = fly(cfg, tmp_path / "run", starve(until_s=0.5, block_s=0.005))
    r = result.vehicles[0]
    assert r.stats["dry_ticks"] == 0 and r.stats["arm_loop_check"] == {}
    assert "loop_wait" not in [e["event"] for e in events_of(r.run_dir)]


@pytest.mark.realtime
def test_a_starved_real_time_loop_is_refused_before_arming(tmp_path: Path) -> None:
    """Real time: a neighbour in the app's event loop blocks it 25 ms out of every 30; the vehicle never arms."""
    cfg = mission(tmp_path, [DD], duration_s=2.0, app={"arm_loop_check_s": 0.5, "arm_loop_wait_s": 1.5})

    async def main() -> Any:
        clock = LoopClock()
        world = PerfectWorld(cfg, clock)
        app = MissionApp(cfg, links=world.links, run_dir=tmp_path / "run", clock=clock, plots=False, feed=world)
        world.attach(app.hub.on_sample)
        done = asyncio.Event()

        async def hog() -> None:
            while not done.is_set():
                time.sleep(0.025)  # the loop is blocked: nothing else runs
                await asyncio.sleep(0.005)

        side = asyncio.ensure_future(hog())
        try:
            return await app.run(), world
        finally:
            done.set()
            await side

    result, world = asyncio.run(main())
    r = result.vehicles[0]
    assert not r.completed and "not arming" in r.error, r.error
    assert not world.links["dd"].armed and world.links["dd"].setpoints_sent == 0


def test_a_body_that_comes_on_course_during_the_loop_wait_is_waited_for_before_arming(tmp_path: Path) -> None:
    """The loop is starved for the first 3.2 s; meanwhile a walker heads for the rover (closest approach at 6 s).
    When the loop check passes the walker is on course: the arming wait runs again and the rover arms after it."""
    walker = {"name": "walker", "radius_m": 0.2, "motion": "constant_velocity", "p0_enu_m": [2.5, 0.0],
              "v_enu_mps": [1.0, 0.0]}
    cfg = mission(tmp_path, [DD], [walker], duration_s=2.0, app={**CHECK, "arm_loop_wait_s": 5.0})
    result, world = fly(cfg, tmp_path / "run", starve(until_s=3.2))
    r = result.vehicles[0]
    assert r.completed, (r.error, r.verdict_reasons)
    ev = events_of(r.run_dir)
    assert [e["event"] for e in ev][:4] == ["loop_wait", "loop_ok", "arm_wait", "arm_clear"], ev
    assert ev[2]["t_mono_s"] >= ev[1]["t_mono_s"] and ev[3]["waited_s"] > 1.0, ev  # armed once the walker had passed


def test_a_loop_that_falls_behind_once_streaming_gets_no_mode_switch(tmp_path: Path) -> None:
    """The loop keeps its rate until the vehicle is armed and streaming, then is starved (the load of flight): the
    check runs again on the streamed ticks before the switch to OFFBOARD/GUIDED, the app does not take control,
    and the vehicle stops and disarms."""
    cfg = mission(tmp_path, [DD], duration_s=2.0, app=CHECK)
    seen = {"offboard": False, "starved": False}

    async def during(app: Any, world: PerfectWorld) -> None:
        loop = asyncio.get_running_loop()
        runner = app.runners[0] if app.runners else None
        while runner is None or runner.phase != "prestream":
            await asyncio.sleep(0.01)
            runner = app.runners[0] if app.runners else None
        seen["starved"] = True
        end = loop.time() + 5.0
        while loop.time() < end:
            seen["offboard"] |= world.links["dd"].offboard
            loop.stall(0.025)  # type: ignore[attr-defined]
            await asyncio.sleep(0.005)

    result, world = fly(cfg, tmp_path / "run", during)
    r = result.vehicles[0]
    assert seen["starved"] and not seen["offboard"]
    assert not r.completed and "not switching to the offboard mode" in r.error, r.error
    assert r.stats["arm_loop_check"]["ok"] is False and not world.links["dd"].armed


def test_the_stream_before_the_switch_is_checked_over_the_prestream(tmp_path: Path) -> None:
    cfg = mission(tmp_path, [DD], duration_s=2.0, app=CHECK)
    result, _ = fly(cfg, tmp_path / "run")
    r = result.vehicles[0]
    assert r.completed, (r.error, r.verdict_reasons)
    phases = list(read_flightlog(r.run_dir / "flight.csv")["phase"])
    assert phases.count("prestream") >= 15  # app.prestream_s = 0.3 s of deadlines, each kept
    assert r.stats["arm_loop_check"]["stream_late_fraction"] == 0.0


def starve_while_tracking(block_for_s: float, block_s: float = 0.025, every_s: float = 0.03):
    """A `during` for fly(): once the vehicle tracks, the loop is blocked block_s out of every every_s (virtual
    time) for block_for_s, then left alone."""

    async def during(app: Any, world: PerfectWorld) -> None:
        loop = asyncio.get_running_loop()
        async with asyncio.timeout(60.0):
            while not (app.runners and app.runners[0].status.phase == "track"):
                await asyncio.sleep(0.01)
        await asyncio.sleep(1.0)
        end = loop.time() + block_for_s
        while loop.time() < end:
            loop.stall(block_s)  # type: ignore[attr-defined]
            await asyncio.sleep(every_s - block_s)

    return during


def test_an_overloaded_loop_in_flight_is_reported_while_it_lasts_and_the_vehicle_keeps_flying(tmp_path: Path) -> None:
    """The in-flight loop watch: a loop starved for 1.5 s while the rover tracks is an overload episode (event,
    counter, live status) that ends when the loop keeps its rate again; the setpoints kept going meanwhile (the
    watch changes nothing in the control) and the verdict counts the late ticks as before."""
    cfg = mission(tmp_path, [DD], duration_s=6.0)
    shown: list[bool] = []

    async def during(app: Any, world: PerfectWorld) -> None:
        starving = asyncio.ensure_future(starve_while_tracking(1.5)(app, world))
        while not starving.done():
            if app.runners:
                shown.append(app.runners[0].status.loop_late)
            await asyncio.sleep(0.05)
        await starving

    result, world = fly(cfg, tmp_path / "run", during)
    r = result.vehicles[0]
    events = [e for e in events_of(r.run_dir) if e["event"] in ("loop_overloaded", "loop_recovered")]
    assert [e["event"] for e in events] == ["loop_overloaded", "loop_recovered"], events
    assert all(e["phase"] == "track" for e in events), events
    assert events[0]["late_fraction"] > 0.05 and events[1]["late_fraction"] <= 0.025, events
    assert 1.0 <= events[1]["t_mono_s"] - events[0]["t_mono_s"] <= 3.0, events
    assert r.stats["loop_overloads"] == 1 and True in shown
    # the rover flew on: ticks and setpoints all through the episode, and the verdict as the metrics count it
    log = read_flightlog(r.run_dir / "flight.csv")
    t = np.asarray(log["t_mono_s"])
    during_episode = (t > events[0]["t_mono_s"]) & (t < events[1]["t_mono_s"])
    kinds = set(np.asarray(log["sp_kind"])[during_episode].tolist())
    assert during_episode.sum() > 20 and kinds == {"model_input/track"}, kinds
    assert r.verdict == "failed" and any("control loop overloaded" in why for why in r.verdict_reasons), r.verdict_reasons


def test_a_loop_that_keeps_its_rate_reports_no_overload(tmp_path: Path) -> None:
    cfg = mission(tmp_path, [DD], duration_s=3.0)
    result, _world = fly(cfg, tmp_path / "run")
    r = result.vehicles[0]
    assert r.completed, r.verdict_reasons
    assert r.stats["loop_overloads"] == 0
    assert not [e for e in events_of(r.run_dir) if e["event"].startswith("loop_")]
