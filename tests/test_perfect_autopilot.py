"""The perfect-autopilot backend (sim.perfect_autopilot) on virtual time (mission.timing.VirtualTimeLoop):
the mission app flying it gives `coneguard simulate`'s trajectory tick for tick, and the app's timing
rules hold on an injected clock (a late tick, a skipped tick).

Same mission, same obstacles (estimated by the same ObstacleHub from the same mocap samples), same seed
(the same matched disturbance d(t)), sensor noise off: the app's control step sees what simulate's sees,
so the true states must agree to rounding on every tick of the tracking phase.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mission.app import MissionApp
from mission.config import parse_config
from mission.simulate import run_case
from mission.timing import LoopClock, run_virtual
from sim.perfect_autopilot import PerfectWorld

REFS = {
    "quadrotor": {"type": "circle", "center_enu_m": [0.0, 0.0], "radius_m": 1.0, "omega_radps": 0.5},
    "ackermann": {"type": "circle", "center_enu_m": [0.0, 0.0], "radius_m": 1.5, "omega_radps": 0.5},
    "diffdrive": {"type": "circle", "center_enu_m": [0.0, 0.0], "radius_m": 0.5, "omega_radps": 0.3},
}
LIMITS = {
    "quadrotor": {"v_max_mps": 2.0, "accel_max_mps2": 3.0},
    "ackermann": {"v_min_mps": 0.25, "v_max_mps": 3.0, "accel_max_mps2": 3.0, "steer_max_rad": 0.4},
    "diffdrive": {"v_min_mps": 0.05, "v_max_mps": 0.26, "accel_max_mps2": 1.0, "yaw_rate_max_radps": 2.0},
}
# an obstacle that crosses each reference where the vehicle will be (the filter has to act)
CROSSING = {
    "quadrotor": {"p0_enu_m": [-0.2, 3.0], "v_enu_mps": [0.0, -0.5]},
    "ackermann": {"p0_enu_m": [-0.5, 4.0], "v_enu_mps": [0.0, -0.6]},
    "diffdrive": {"p0_enu_m": [1.5, 0.3], "v_enu_mps": [-0.15, 0.0]},
}


def case(kind: str, tmp_path: Path, duration_s: float = 6.0) -> Any:
    doc = {
        "version": 1, "name": f"perfect-{kind}",
        "run": {"duration_s": duration_s, "control_rate_hz": 50.0, "physics_rate_hz": 1000.0, "seed": 7,
                "log_dir": str(tmp_path)},
        "safety": {"sensing_radius_m": 1.5, "d_bar": 0.1 if kind != "diffdrive" else 0.03},
        "mocap": {"rate_hz": 120.0},
        "app": {"live_view": False, "prestream_s": 0.0, "hover_max_s": 0.0, "fleet_obstacles": False},
        "vehicles": [{"name": "v", "kind": kind, "link": "sim", "backend": "perfect", "radius_m": 0.15,
                      "altitude_m": 1.0, "limits": LIMITS[kind], "reference": REFS[kind],
                      "controller": {"K": 1.0} if kind != "diffdrive" else {"K": 0.3, "c": [1.0, 1.0]}}],
        "obstacles": [{"name": "walker", "radius_m": 0.2, "motion": "constant_velocity", **CROSSING[kind]}],
    }
    return parse_config(doc, f"perfect-{kind}")


def fly_perfect(cfg: Any, run_dir: Path) -> tuple[Any, list[np.ndarray], list[str]]:
    """Fly cfg on the perfect autopilot on virtual time; returns (result, records of the tracking ticks, columns)."""
    rows: list[np.ndarray] = []

    def on_tick(runner: Any, rec: Any) -> None:
        if rec.tracking:
            rows.append(rec.values.copy())

    async def main() -> Any:
        clock = LoopClock()
        world = PerfectWorld(cfg, clock)
        app = MissionApp(cfg, links=world.links, run_dir=run_dir, clock=clock, plots=False, feed=world,
                         on_tick=on_tick)
        world.attach(app.hub.on_sample)
        return await app.run(), app

    result, app = run_virtual(main())
    return result, rows, list(app.runners[0].layout.numeric)


@pytest.mark.parametrize("kind", ["quadrotor", "ackermann", "diffdrive"])
def test_the_app_on_the_perfect_autopilot_flies_the_simulated_trajectory(tmp_path: Path, kind: str) -> None:
    cfg = case(kind, tmp_path)
    result, rows, cols = fly_perfect(cfg, tmp_path / "run")
    r = result.vehicles[0]
    assert r.completed, r.error
    sim = run_case(cfg)
    T = sim.t.size
    assert len(rows) >= T, (len(rows), T)
    app = np.array(rows[:T])
    c = {n: i for i, n in enumerate(cols)}
    np.testing.assert_array_equal(app[:, c["t_s"]], sim.t)  # the same reference times, exactly
    states = np.stack([app[:, c[f"state_{s}"]] for s in sim.state_names], -1)
    err = np.abs(states - sim.x[0])
    assert err.max() < 1e-9, f"state differs by {err.max():.3g} at tick {int(np.argmax(err.max(axis=1)))}"
    u = np.stack([app[:, c["u_1"]], app[:, c["u_2"]]], -1)
    assert np.abs(u - sim.u[0]).max() < 1e-7
    # the scenario is not trivial: the filter acted, the vehicle moved along its reference
    assert sim.on[0].any() and sim.correction[0].max() > 1e-3
    assert np.ptp(sim.x[0, :, 0]) > 0.5
