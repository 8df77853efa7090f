"""The mission app in closed loop against the emulator over real UDP and real Zenoh on loopback.

The emulator and its mocap run in a process of their own (mission.emulator_process), as deployed: the
app's loop never shares a GIL with the physics; the ground truth comes over the emulator's control
channel (``status``).

* every vehicle kind in each autopilot flavour (and the quadrotor once more over the MAVSDK backend),
  flown together in one mission: each completes connect -> arm -> (takeoff) -> OFFBOARD/GUIDED ->
  track -> land/stop -> disarm, tracks its circle, and the emulator executed the setpoint type the
  flavour takes (acceleration for the copters, velocity for PX4 rovers, speed + turn rate for ArduRover)
  without rejecting a single setpoint;
* a moving obstacle on a collision course with the reference is avoided (ground-truth clearance >= 0,
  the filter was active) and tracking recovers afterwards.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sitl.emulator")
pytestmark = pytest.mark.realtime  # flies on the wall clock: one at a time (tests/conftest.py)

from mission.flightlog import read_flightlog  # noqa: E402
from tests.mission_support import ChildTruthMonitor, fly_child, mission, vehicle  # noqa: E402

# two flights (copters, rovers) rather than one: seven vehicles beside the emulator's seven on a shared 2-core
# machine
FLIGHTS = {
    "copters": [("quad_px4", "quadrotor", "px4", "mavlink"),
                ("quad_ap", "quadrotor", "ardupilot", "mavlink"),
                ("quad_mavsdk", "quadrotor", "px4", "mavsdk")],
    "rovers": [("car_px4", "ackermann", "px4", "mavlink"),
               ("car_ap", "ackermann", "ardupilot", "mavlink"),
               ("dd_px4", "diffdrive", "px4", "mavlink"),
               ("dd_ap", "diffdrive", "ardupilot", "mavlink")],
}
# what the emulator's physics ends up following while the app tracks (sitl.vehicle target kinds)
EXPECTED_TARGET = {("quadrotor", "px4"): "accel", ("quadrotor", "ardupilot"): "accel",
                   ("ackermann", "px4"): "velocity", ("diffdrive", "px4"): "velocity",
                   ("ackermann", "ardupilot"): "body_velocity", ("diffdrive", "ardupilot"): "body_velocity"}
# tracking error bound after the start transient: the vehicles start at rest on a reference that is
# already moving (0.5-0.75 m/s), the linear surface closes the lag with a time constant of 1/c s
ERR_BOUND_M = {"quadrotor": 0.15, "ackermann": 0.15, "diffdrive": 0.1}


@pytest.mark.parametrize("flight", list(FLIGHTS))
def test_every_kind_and_flavour_flies_its_mission(tmp_path: Path, flight: str) -> None:
    flavours = FLIGHTS[flight]
    if any(b == "mavsdk" for *_, b in flavours):
        pytest.importorskip("mavsdk")
    vehicles = [vehicle(name, kind, ap, (8.0 * i, 0.0), backend=backend)
                for i, (name, kind, ap, backend) in enumerate(flavours)]
    from mission.config import AppConfig

    check_s = AppConfig().arm_loop_check_s  # the app's default
    cfg = mission(vehicles, duration_s=10.0, log_dir=tmp_path, app={"arm_loop_check_s": check_s})
    mon = ChildTruthMonitor()
    result, em, final = asyncio.run(fly_child(cfg, tmp_path / "run", monitor=mon, timeout_s=120.0))
    for name, kind, ap, _backend in flavours:
        r = next(v for v in result.vehicles if v.name == name)
        assert r.completed, f"{name}: {r.error} (phase {r.phase})"
        # its whole tick ran for the arming loop check's window before it armed, and it kept the rate
        assert r.stats["dry_ticks"] >= 50 * check_s and r.stats["arm_loop_check"]["ok"], (name, r.stats["arm_loop_check"])
        ev = final["vehicles"][name]
        assert ev["counters"].get("setpoints_rejected", 0) == 0, f"{name}: the emulator rejected setpoints"
        assert ev["counters"]["setpoints_accepted"] >= 450, name  # 10 s at 50 Hz (MAVSDK adds its own resends)
        assert EXPECTED_TARGET[(kind, ap)] in mon.targets[name], (name, mon.targets[name])
        assert not ev["armed"], f"{name} still armed after the mission"
        if kind == "quadrotor":
            assert ev["on_ground"], f"{name} did not land"
        data = read_flightlog(r.run_dir / "log.csv")
        t = data["t_s"]
        err = np.hypot(data["e1_x_m"], data["e1_y_m"])
        late = t > 3.0
        assert late.sum() > 300, name
        assert float(np.max(err[late])) < ERR_BOUND_M[kind], f"{name}: max error {np.max(err[late]):.3f} m"
        assert float(np.sqrt(np.mean(err[late] ** 2))) < ERR_BOUND_M[kind] / 2, name
        # the log is the run: one row per tick at the control rate, flight-long
        assert data["tick"].size == data.rows and np.all(np.diff(data["tick"]) >= 1)
        assert abs(np.median(data["period_s"]) - 0.02) < 0.002, name
        assert r.metrics["steps"] == data.rows and r.metrics["collisions"] == 0
        assert (r.run_dir / "metrics.json").is_file() and (r.run_dir / "flight.csv").is_file()


def test_moving_obstacle_on_a_collision_course_is_avoided_and_tracking_recovers(tmp_path: Path) -> None:
    """A walker crossing the quadrotor's circle where the quadrotor will be: avoided, then back on track."""
    center = np.array([0.0, 0.0])
    R, w = 1.0, 0.5  # the reference: p_ref(t) = c + R [cos wt, sin wt], 0.5 m/s
    APP_START = 3.0  # emulator time at which the app starts (the child is up well before)
    T_START = APP_START + 2.4  # emulator time at which the quadrotor starts tracking (connect, arm, takeoff)
    T_HIT = APP_START + 5.5  # the walker reaches the reference point p_ref(T_HIT - T_START) at emulator time T_HIT
    phase = w * (T_HIT - T_START)
    p_hit = center + R * np.array([math.cos(phase), math.sin(phase)])
    v_obs = 0.6 * (p_hit - center) / R  # radially outward: it crosses the circle there and leaves
    p0 = p_hit - v_obs * T_HIT
    obstacles = [{"name": "walker", "radius_m": 0.2, "motion": "constant_velocity", "p0_enu_m": list(p0),
                  "v_enu_mps": list(v_obs)}]
    quad = vehicle("quad", "quadrotor", "px4", tuple(center), reference={"radius_m": R, "omega_radps": w})
    cfg = mission([quad], obstacles, duration_s=12.0, log_dir=tmp_path)
    # the course really collides without a filter: the walker passes through the reference point while the
    # reference is there (within +-0.3 s of the assumed start time the disks still overlap)
    for dt in (-0.3, 0.0, 0.3):
        ts = np.linspace(0.0, APP_START + 14.0, 2801)
        ref = center + R * np.stack([np.cos(w * (ts - T_START - dt)), np.sin(w * (ts - T_START - dt))], -1)
        obs = p0 + np.outer(ts, v_obs)
        assert np.min(np.linalg.norm(ref - obs, axis=1)) < 0.2 + 0.2
    mon = ChildTruthMonitor()
    result, em, _final = asyncio.run(fly_child(cfg, tmp_path / "run", monitor=mon, app_start_s=APP_START))
    r = result.vehicles[0]
    assert r.completed, r.error
    assert mon.min_clearance["quad"] >= 0.0, f"ground-truth clearance {mon.min_clearance['quad']:.3f} m"
    data = read_flightlog(r.run_dir / "log.csv")
    on = data["on_walker"] > 0.5
    assert on.any() and np.max(data["correction"][on]) > 0.05  # the filter really changed the input
    assert r.metrics["collisions"] == 0 and r.metrics["min_clearance_m"] >= 0.0
    err = np.hypot(data["e1_x_m"], data["e1_y_m"])
    t = data["t_s"]
    assert np.max(err[on]) > 0.05  # it deviated to avoid
    t_last_on = float(np.max(t[on]))
    recovered = t > t_last_on + 4.0
    assert recovered.sum() > 50, "too little flight left after the encounter"
    assert float(np.max(err[recovered])) < 0.1, f"tracking did not recover: {np.max(err[recovered]):.3f} m"


def test_stop_request_mid_flight_stops_lands_disarms_and_writes_everything(tmp_path: Path) -> None:
    """What Ctrl-C does (the CLI sets the app's stop event): the rover brakes to a stop and holds, the
    quadrotor holds its point under the filter while an obstacle closes in, then lands; all disarm."""
    # the walker heads for the quadrotor's circle start at 0.4 m/s and passes ~1 m from its hold point
    obstacles = [{"name": "walker", "radius_m": 0.2, "motion": "constant_velocity", "p0_enu_m": [4.0, 3.0],
                  "v_enu_mps": [-0.3, -0.3]}]
    vehicles = [vehicle("quad", "quadrotor", "px4", (0.0, 0.0)), vehicle("dd", "diffdrive", "ardupilot", (8.0, 0.0))]
    cfg = mission(vehicles, obstacles, duration_s=30.0, log_dir=tmp_path, app={"hover_max_s": 8.0})
    mon = ChildTruthMonitor()

    async def during(em, app) -> None:
        from tests.support import until

        await until(lambda: len(app.runners) == 2 and all(r.phase == "track" for r in app.runners) and
                    min(r.status.t_track_s for r in app.runners) > 2.0, 30.0, "both tracking")
        app.stop.set()
        await until(lambda: all(r.status.done for r in app.runners), 40.0, "all done")

    result, em, final = asyncio.run(fly_child(cfg, tmp_path / "run", monitor=mon, during=during))
    for r in result.vehicles:
        assert not r.completed and r.error == "" and r.phase == "stopped", (r.name, r.phase, r.error)
        assert not final["vehicles"][r.name]["armed"], r.name
        assert (r.run_dir / "metrics.json").is_file() and (r.run_dir / "flight.csv").is_file()
        assert r.metrics["steps"] > 50
    assert final["vehicles"]["quad"]["on_ground"] and final["vehicles"]["dd"]["mode"] == "HOLD"
    phases = [str(p) for p in read_flightlog(result.vehicles[0].run_dir / "flight.csv")["phase"]]
    assert "hover" in phases and phases.index("hover") > phases.index("track")
    assert mon.min_clearance["quad"] >= 0.0 and mon.min_clearance["dd"] >= 0.0
