"""A vehicle that waits for its tracking start is protected: over real MAVLink to the emulator in its own process
(mission.emulator_process) and real Zenoh mocap, an obstacle closes on a quadrotor that hovers after its takeoff
in the setpoint stream before OFFBOARD (a long ``app.prestream_s``, the autopilot still in its own hold).
The stream is the filtered hold of mission.tick (HOLD_PHASES), and the obstacle closing in cuts it short
(mission.sequencer), so the filter has the vehicle before the obstacle arrives. Before, the prestream streamed
brake setpoints the autopilot did not follow and the obstacle walked through the hovering quadrotor."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sitl.emulator")
pytestmark = pytest.mark.realtime  # flies on the wall clock: one at a time (tests/conftest.py)

from mission.flightlog import read_flightlog  # noqa: E402
from mission.sequencer import ARM_CLEARANCE_M, arming_horizon_s  # noqa: E402
from tests.mission_support import ChildTruthMonitor, fly_child, mission, vehicle  # noqa: E402


def test_an_obstacle_closing_on_a_quadrotor_hovering_before_offboard_is_avoided(tmp_path: Path) -> None:
    APP_START = 2.0  # emulator time at which the app starts
    T_HOVER = APP_START + 2.4  # about when the quadrotor hovers at altitude (connect, arm, takeoff)
    T_HIT = 12.0  # emulator time at which the walker reaches the hover point: inside the 10 s prestream
    spawn = np.array([1.0, 0.0])  # its circle's point at t = 0 (centre 0, radius 1)
    v_obs = np.array([0.0, 0.4])
    p0 = spawn - v_obs * T_HIT
    obstacles = [{"name": "walker", "radius_m": 0.2, "height_m": 2.0, "motion": "constant_velocity",
                  "p0_enu_m": list(p0), "v_enu_mps": list(v_obs)}]
    quad = vehicle("quad", "quadrotor", "px4", (0.0, 0.0))
    cfg = mission([quad], obstacles, duration_s=3.0, log_dir=tmp_path, app={"prestream_s": 10.0})
    # the scenario is what it claims: the walker is no reason to wait on the ground (at the earliest arming
    # time it is farther than the arming horizon reaches), and it meets the hover point while a 10 s prestream
    # still runs
    horizon = arming_horizon_s("quadrotor", cfg.vehicles[0].altitude_m, 10.0)
    gap_at_arm = np.linalg.norm(p0 + v_obs * (APP_START + 0.5 + horizon) - spawn) - 0.4
    assert gap_at_arm > ARM_CLEARANCE_M
    assert T_HOVER < T_HIT - 0.4 / 0.4 and T_HIT + 0.4 / 0.4 < T_HOVER + 10.0
    mon = ChildTruthMonitor()
    result, _em, _final = asyncio.run(fly_child(cfg, tmp_path / "run", monitor=mon, app_start_s=APP_START))
    r = result.vehicles[0]
    assert r.completed, r.error
    assert mon.min_clearance["quad"] >= 0.0, f"ground-truth clearance {mon.min_clearance['quad']:.3f} m"
    events = [json.loads(line) for line in (r.run_dir / "events.jsonl").read_text().splitlines()]
    cut = [e for e in events if e["event"] == "prestream_cut"]
    assert len(cut) == 1 and cut[0]["streamed_s"] < 9.0, events  # the obstacle, not the 10 s, ended the stream
    assert not [e for e in events if e["event"] == "arm_wait"], events
    data = read_flightlog(r.run_dir)
    phase = np.asarray(data["phase"])
    pre = phase == "prestream"
    assert pre.sum() > 20  # it streamed (at 50 Hz) before the cut
    assert np.all(np.asarray(data["status"])[pre] != "")  # ... filtered setpoints: every one went through the step
    assert r.metrics["collisions"] == 0
