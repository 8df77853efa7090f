"""The mission app's sequencer, watchdogs and stop paths on the perfect autopilot, in virtual time (no UDP, no
Zenoh: mission.timing.VirtualTimeLoop, sim.perfect_autopilot). The same paths over real UDP to the emulator
are in tests/test_mission_closed_loop.py and tests/test_mission_faults.py; these run in well under a second
of CPU per flight and are deterministic."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any, Awaitable, Callable

import numpy as np

from links.vehicle_link import LandedState
from mission.app import MissionApp
from mission.config import parse_config
from mission.flightlog import read_flightlog
from mission.timing import LoopClock, run_virtual
from sim.perfect_autopilot import PerfectWorld

QUAD = {"name": "quad", "kind": "quadrotor", "link": "sim", "backend": "perfect", "radius_m": 0.2, "altitude_m": 1.2,
        "limits": {"v_max_mps": 2.0, "accel_max_mps2": 3.0},
        "reference": {"type": "circle", "center_enu_m": [0.0, 0.0], "radius_m": 1.0, "omega_radps": 0.5}}
DD = {"name": "dd", "kind": "diffdrive", "link": "sim", "backend": "perfect", "radius_m": 0.12,
      "limits": {"v_min_mps": 0.05, "v_max_mps": 0.26, "accel_max_mps2": 1.0, "yaw_rate_max_radps": 2.0},
      "controller": {"K": 0.3, "c": [1.0, 1.0]}, "safety": {"d_bar": 0.05}, "disturbance": {"d_bar": 0.05},
      "reference": {"type": "circle", "center_enu_m": [8.0, 0.0], "radius_m": 0.5, "omega_radps": 0.3}}


def mission(tmp_path: Path, vehicles: list[dict], obstacles: list[dict] | None = None, duration_s: float = 10.0,
            **top: Any) -> Any:
    doc: dict[str, Any] = {"version": 1, "run": {"duration_s": duration_s, "seed": 3, "log_dir": str(tmp_path)},
                           "safety": {"sensing_radius_m": 1.5, "max_obstacles": 8, "d_bar": 0.2},
                           # scenarios timed from the start of the run: no arming loop check (it would delay
                           # arming by up to its window; tests/test_arm_loop_check.py)
                           "app": {"live_view": False, "prestream_s": 0.3, "hover_max_s": 3.0, "arm_loop_check_s": 0.0},
                           "vehicles": vehicles, "obstacles": obstacles or []}
    for k, v in top.items():
        doc[k] = {**doc.get(k, {}), **v}
    return parse_config(doc, "virtual")


def fly(cfg: Any, run_dir: Path, during: Callable[[Any, PerfectWorld], Awaitable[None]] | None = None) -> tuple[Any, PerfectWorld]:
    async def main() -> tuple[Any, PerfectWorld]:
        clock = LoopClock()
        world = PerfectWorld(cfg, clock)
        app = MissionApp(cfg, links=world.links, run_dir=run_dir, clock=clock, plots=False, feed=world)
        world.attach(app.hub.on_sample)
        side = asyncio.ensure_future(during(app, world)) if during else None
        result = await app.run()
        if side is not None:
            await side
        return result, world

    return run_virtual(main())


async def until(cond: Callable[[], bool], timeout_s: float) -> None:
    async with asyncio.timeout(timeout_s):  # virtual seconds
        while not cond():
            await asyncio.sleep(0.01)


def test_stop_request_hovers_while_an_obstacle_closes_in_then_lands_and_the_rover_stops(tmp_path: Path) -> None:
    walker = {"name": "walker", "radius_m": 0.2, "motion": "constant_velocity", "p0_enu_m": [4.0, 3.0],
              "v_enu_mps": [-0.3, -0.3]}
    cfg = mission(tmp_path, [QUAD, DD], [walker], duration_s=30.0, app={"hover_max_s": 8.0})

    async def during(app: Any, world: PerfectWorld) -> None:
        await until(lambda: len(app.runners) == 2 and all(r.phase == "track" and r.status.t_track_s > 2.0
                                                          for r in app.runners), 20.0)
        app.stop.set()

    result, world = fly(cfg, tmp_path / "run", during)
    for r in result.vehicles:
        assert not r.completed and r.error == "" and r.phase == "stopped", (r.name, r.phase, r.error)
        assert not world.links[r.name].armed
        assert (r.run_dir / "metrics.json").is_file() and r.metrics["steps"] > 50
    quad, dd = world.links["quad"], world.links["dd"]
    assert quad.landed is LandedState.ON_GROUND and dd.mode == "HOLD"
    phases = [str(p) for p in read_flightlog(result.vehicles[0].run_dir / "flight.csv")["phase"]]
    assert "hover" in phases and phases.index("hover") > phases.index("track")  # held its point, then landed
    data = read_flightlog(result.vehicles[1].run_dir / "flight.csv")
    stop = np.array([str(p) == "stop" for p in data["phase"]])
    assert stop.any() and abs(float(dd.plant.x[0, 3])) < cfg.app.stop_speed_mps  # braked to a stop, then HOLD


def test_telemetry_loss_brakes_at_once_then_holds_and_ends_the_mission(tmp_path: Path) -> None:
    cfg = mission(tmp_path, [QUAD], duration_s=20.0, app={"land_timeout_s": 5.0})
    marks: dict[str, float] = {}

    async def during(app: Any, world: PerfectWorld) -> None:
        await until(lambda: bool(app.runners) and app.runners[0].status.t_track_s > 2.0, 20.0)
        runner = app.runners[0]
        loop = asyncio.get_running_loop()
        world.links["quad"].position_stream = False
        t_off = world.links["quad"].telemetry().t_position_mono_s  # the last position that will reach the app
        await until(lambda: runner.fs.action == "brake", 2.0)
        marks["brake"] = loop.time() - t_off
        await until(lambda: world.links["quad"].mode == "HOLD", 5.0)
        marks["hold"] = loop.time() - t_off
        world.links["quad"].position_stream = True

    result, world = fly(cfg, tmp_path / "run", during)
    r = result.vehicles[0]
    # telemetry_timeout_s = 0.25 s: the first tick past it brakes; hold_mode_after_s = 1 s later the watchdog holds
    assert 0.25 <= marks["brake"] <= 0.25 + 0.02 + 1e-9, marks
    assert 0.25 + 1.0 <= marks["hold"] <= 0.25 + 1.0 + 0.05, marks
    assert not r.completed and "telemetry_stale" in r.error, r.error
    fs = [str(f) for f in read_flightlog(r.run_dir / "flight.csv")["failsafe"]]
    assert any(f.startswith("brake:telemetry_stale") for f in fs) and any(f.startswith("hold:") for f in fs)
    assert r.stats["tick_errors"] == 0 and r.stats["holds"] == 1
    assert world.links["quad"].landed is LandedState.ON_GROUND and not world.links["quad"].armed


def test_infeasible_qp_falls_back_and_the_loop_keeps_its_rate(tmp_path: Path) -> None:
    quad = {**QUAD, "limits": {"accel_max_mps2": 0.2, "v_max_mps": 1.0},
            "reference": {**QUAD["reference"], "radius_m": 0.3}}
    rush = {"name": "rush", "radius_m": 0.3, "motion": "constant_velocity", "p0_enu_m": [-12.0, 0.0],
            "v_enu_mps": [2.0, 0.0]}
    cfg = mission(tmp_path, [quad], [rush], duration_s=8.0, safety={"sensing_radius_m": 5.0})
    result, _ = fly(cfg, tmp_path / "run")
    r = result.vehicles[0]
    data = read_flightlog(r.run_dir / "log.csv")
    fb = data["fallback"] > 0.5
    assert fb.any() and all(str(s).startswith("fallback") for s, f in zip(data["status"], fb) if f)
    assert r.metrics["qp_fallbacks"] == int(fb.sum()) and r.finished and r.stats["tick_errors"] == 0
    # the obstacle is too fast for 0.2 m/s^2: it hits, and the verdict says so (flown to the end, yet failed)
    assert r.verdict == "failed" and any(x.startswith("collision") for x in r.verdict_reasons), r.verdict_reasons
    np.testing.assert_allclose(np.diff(data["t_mono_s"]), 0.02, atol=1e-6)  # virtual time: not one tick late
    u = np.stack([data["u_1"][fb], data["u_2"][fb]], -1)
    assert np.all(np.abs(u) <= 0.2 + 1e-6)  # what went out is inside the box: never the nominal


def test_the_csvs_wait_for_the_last_vehicle_and_are_written_then(tmp_path: Path) -> None:
    """A vehicle that finishes first has its flight.bin closed at once, but no CSV export runs while the other
    still flies (the formatting would hold the flying vehicle's ticks up); at the end both vehicles' CSVs are
    there, row for row the binary log."""
    from mission.binlog import read_binlog

    cfg = mission(tmp_path, [QUAD, DD], duration_s=6.0)
    seen: dict[str, Any] = {}

    async def during(app: Any, world: PerfectWorld) -> None:
        await until(lambda: len(app.runners) == 2, 20.0)
        quad, dd = app.runners
        await until(lambda: quad.status.done or dd.status.done, 60.0)
        first, other = (quad, dd) if quad.status.done else (dd, quad)
        seen.update(first=first.v.name, other_flying=not other.status.done,
                    bin_closed=(first.run_dir / "flight.bin").is_file(),
                    csv_while_flying=(first.run_dir / "flight.csv").exists() or (first.run_dir / "log.csv").exists())
        await until(lambda: other.status.done, 60.0)  # the last one's ticks ran with no export beside them

    result, _world = fly(cfg, tmp_path / "run", during)
    assert seen["other_flying"] and seen["bin_closed"], seen  # the scenario: one finished while the other flew
    assert not seen["csv_while_flying"], seen
    for r in result.vehicles:
        assert r.error == "", (r.name, r.error)
        raw = read_binlog(r.run_dir / "flight.bin")
        flight = read_flightlog(r.run_dir / "flight.csv")
        track = read_flightlog(r.run_dir / "log.csv")
        assert len(flight["t_mono_s"]) == raw.rows > 100
        assert len(track["t_mono_s"]) == int(raw.tracking.sum()) > 50


def test_a_cancelled_mission_still_writes_every_vehicle_s_csvs(tmp_path: Path) -> None:
    """Ctrl-C (the app's task cancelled) mid-flight: the runners close their logs and the app exports them all the
    same, before the cancellation goes on."""
    cfg = mission(tmp_path, [QUAD, DD], duration_s=30.0)
    run_dir = tmp_path / "run"

    async def main() -> None:
        clock = LoopClock()
        world = PerfectWorld(cfg, clock)
        app = MissionApp(cfg, links=world.links, run_dir=run_dir, clock=clock, plots=False, feed=world)
        world.attach(app.hub.on_sample)
        task = asyncio.ensure_future(app.run())
        await until(lambda: len(app.runners) == 2 and all(r.phase == "track" and r.status.t_track_s > 1.0
                                                          for r in app.runners), 30.0)
        task.cancel()
        try:
            await task
        except asyncio.CancelledError:
            pass
        else:
            raise AssertionError("the mission was not cancelled")

    run_virtual(main())
    for name in ("quad", "dd"):
        flight = read_flightlog(run_dir / name / "flight.csv")
        track = read_flightlog(run_dir / name / "log.csv")
        assert len(flight["t_mono_s"]) > len(track["t_mono_s"]) > 40, name


def test_the_status_of_a_finished_vehicle_shows_its_final_armed_state_and_mode(tmp_path: Path) -> None:
    """The live view's status of a vehicle whose mission ended says what its autopilot says then: the quadrotor
    landed and disarmed, the rover disarmed at its stop; not the armed state of the last tick before the disarm
    (the status is not updated once the vehicle's tasks end)."""
    cfg = mission(tmp_path, [QUAD, DD], duration_s=4.0)
    final: dict[str, Any] = {}

    async def during(app: Any, world: PerfectWorld) -> None:
        await until(lambda: len(app.runners) == 2, 20.0)
        await until(lambda: all(r.status.done for r in app.runners), 60.0)
        for r in app.runners:
            tel = r.link.telemetry()
            final[r.v.name] = (r.status.armed, r.status.mode, tel.armed, tel.mode, r.status.phase)

    result, _world = fly(cfg, tmp_path / "run", during)
    assert [r.error for r in result.vehicles] == ["", ""]
    for name, (shown_armed, shown_mode, armed, mode, phase) in final.items():
        assert phase == "done", (name, phase)
        assert not armed, (name, "the scenario: the mission ends disarmed")
        assert (shown_armed, shown_mode) == (armed, mode), (name, final[name])
