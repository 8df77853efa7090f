"""No arming into a threat (mission.sequencer ``arm_wait``): a vehicle on the ground waits while a tracked obstacle
could reach it before the filter has it, then arms; one that never clears fails without arming. On the perfect
autopilot in virtual time (tests/test_mission_virtual.py), so deterministic and well under a second of CPU."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mission.flightlog import read_flightlog
from mission.sequencer import ARM_CLEARANCE_M, arming_horizon_s
from mission.tick import arming_threat
from tests.test_mission_virtual import QUAD, fly, mission

#: At rest on the ground at (1, 0): the perfect autopilot otherwise starts it moving along its reference, and
#: applies its disturbance d(t) to a disarmed vehicle too (it would drift while it waits)
PARKED = dict(QUAD, initial={"p_enu_m": [1.0, 0.0], "yaw_rad": 1.5708, "speed_mps": 0.0}, disturbance={"d_bar": 0.0})


def events_of(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "events.jsonl").read_text().splitlines()]


def test_arming_threat_is_the_closest_approach_over_the_horizon() -> None:
    names, r = ["a"], np.array([0.2])
    me = np.zeros(2)
    # 3 m away, coming straight at 0.5 m/s: within 0.45 + 0.5 m after 4.1 s
    assert arming_threat(names, [[3.0, 0.0]], [[-0.5, 0.0]], r, me, 0.25, 5.0, 0.5) == "a"
    assert arming_threat(names, [[3.0, 0.0]], [[-0.5, 0.0]], r, me, 0.25, 3.0, 0.5) == ""
    # moving away, or passing 2 m to the side: no threat; inside the clearance now: a threat whatever it does
    assert arming_threat(names, [[1.2, 0.0]], [[0.5, 0.0]], r, me, 0.25, 10.0, 0.5) == ""
    assert arming_threat(names, [[3.0, 2.0]], [[-0.5, 0.0]], r, me, 0.25, 10.0, 0.5) == ""
    assert arming_threat(names, [[0.8, 0.0]], [[0.5, 0.0]], r, me, 0.25, 10.0, 0.5) == "a"
    assert arming_threat(names, [[np.nan, 0.0]], [[0.0, 0.0]], r, me, 0.25, 10.0, 0.5) == ""  # no estimate


def test_a_quadrotor_waits_on_the_ground_until_the_obstacle_has_passed_then_arms(tmp_path: Path) -> None:
    # the walker crosses the quadrotor's spawn point (1, 0) at t = 1.6 s, 0.5 m/s; at t = 0 it is already within
    # the clearance (a track of one sample has no velocity yet: it is judged where it is)
    walker = {"name": "walker", "radius_m": 0.2, "motion": "constant_velocity", "p0_enu_m": [0.2, 0.0],
              "v_enu_mps": [0.5, 0.0]}
    cfg = mission(tmp_path, [PARKED], [walker], duration_s=4.0)
    result, _world = fly(cfg, tmp_path / "run")
    r = result.vehicles[0]
    assert r.completed, r.error
    ev = events_of(r.run_dir)
    assert [e["event"] for e in ev][:2] == ["arm_wait", "arm_clear"], ev
    assert ev[0]["body"] == "walker"
    # it armed once the walker had left the clearance, moving away: 0.8 m + radii + ARM_CLEARANCE_M at 0.5 m/s
    assert ev[1]["waited_s"] == pytest.approx((0.8 + 0.2 + 0.2 + ARM_CLEARANCE_M) / 0.5, abs=0.1), ev
    phases = [str(p) for p in read_flightlog(r.run_dir)["phase"]]
    assert "track" in phases and r.metrics["collisions"] == 0
    assert arming_horizon_s("quadrotor", 1.2, 0.3) > arming_horizon_s("diffdrive", 1.2, 0.3)  # + the climb


def test_an_obstacle_that_never_clears_fails_the_mission_without_arming(tmp_path: Path) -> None:
    parked = {"name": "parked", "radius_m": 0.2, "motion": "constant_velocity", "p0_enu_m": [1.3, 0.0],
              "v_enu_mps": [0.0, 0.0]}
    cfg = mission(tmp_path, [PARKED], [parked], duration_s=4.0, app={"takeoff_timeout_s": 2.0})
    result, world = fly(cfg, tmp_path / "run")
    r = result.vehicles[0]
    assert not r.completed and "not arming" in r.error and "'parked'" in r.error, r.error
    assert not world.links["quad"].armed
    assert [e["event"] for e in events_of(r.run_dir)] == ["arm_wait"]
