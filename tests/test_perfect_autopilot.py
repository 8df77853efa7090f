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
        # the scenario is timed from the start of the run: no arming loop check, which would delay arming by up
        # to its window (tests/test_arm_loop_check.py)
        "app": {"live_view": False, "prestream_s": 0.0, "hover_max_s": 0.0, "fleet_obstacles": False,
                "arm_loop_check_s": 0.0},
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


@pytest.mark.parametrize("stall_s,skipped", [(0.015, 0), (0.045, 2)], ids=["late-15ms", "skipped"])
def test_a_late_or_skipped_tick_is_logged_and_uses_the_real_time(tmp_path: Path, stall_s: float, skipped: int) -> None:
    """The loop stalls just before a tick's deadline (virtual time: deterministic). That tick runs late (or its
    deadline is skipped and the next one runs), is logged as such, and computes its input for the real time:
    the reference at the real elapsed time, the state the vehicle really has then (the previous input was
    held the whole time: the perfect autopilot integrated it), the measured time since the previous setpoint."""
    import asyncio

    cfg = case("quadrotor", tmp_path, duration_s=2.0)
    seen: list[dict[str, float]] = []
    K = 40  # the tick whose deadline the stall straddles (0.8 s into tracking)

    async def main() -> Any:
        clock = LoopClock()
        world = PerfectWorld(cfg, clock)

        def on_tick(runner: Any, rec: Any) -> None:
            if rec.tracking:
                x = world.links["v"].true_state()
                seen.append({**{c: rec[c] for c in ("t_s", "t_mono_s", "jitter_s", "period_s", "skipped", "dt_s",
                                                     "tel_age_s", "prediction_s", "p_ref_x_m", "p_ref_y_m", "state_px",
                                                     "state_py")},
                             "true_px": float(x[0]), "true_py": float(x[1]), "true_vx": float(x[2]),
                             "true_vy": float(x[3])})

        app = MissionApp(cfg, links=world.links, run_dir=tmp_path / "run", clock=clock, plots=False, feed=world,
                         on_tick=on_tick)
        world.attach(app.hub.on_sample)
        loop = asyncio.get_running_loop()
        loop.call_at(K * 0.02 - 1e-4, loop.stall, stall_s)  # type: ignore[attr-defined]
        return await app.run()

    result = run_virtual(main())
    assert result.vehicles[0].completed, result.vehicles[0].error
    ref = cfg.vehicles[0].make_reference()
    late = next(i for i, s in enumerate(seen) if s["jitter_s"] > 1e-6)
    s, before = seen[late], seen[late - 1]
    wake = K * 0.02 - 1e-4 + stall_s  # when the loop could run again
    assert s["t_mono_s"] == pytest.approx(wake, abs=1e-9) and s["skipped"] == 0
    assert s["jitter_s"] == pytest.approx(wake - K * 0.02, abs=1e-9)  # start - its deadline: measured
    assert s["period_s"] == pytest.approx(wake - before["t_mono_s"], abs=1e-9)
    assert s["dt_s"] == pytest.approx(wake - before["t_mono_s"], abs=1e-9)  # measured since the previous setpoint
    assert s["t_s"] == pytest.approx(wake, abs=1e-9)  # the reference clock started at 0: the real time, not k T
    rp = ref(s["t_s"]).p
    assert (s["p_ref_x_m"], s["p_ref_y_m"]) == pytest.approx((float(rp[0]), float(rp[1])), abs=1e-12)
    # the telemetry is the state of the last whole physics step (1 ms grid): its age is measured and the step
    # predicts over it; the state used is the true state at the tick (true_* read after the tick), to O(age^2)
    age = s["tel_age_s"]
    assert 0.0 < age < 1e-3 + 1e-9 and s["prediction_s"] == age
    speed = math.hypot(s["true_vx"], s["true_vy"])
    err = math.hypot(s["state_px"] - s["true_px"], s["state_py"] - s["true_py"])
    assert speed * age > 1e-4 and err < 0.02 * speed * age, (err, speed * age)  # unpredicted: err = speed * age
    nxt = seen[late + 1]
    if skipped:  # the deadlines the late tick ran past are skipped (counted), not burst out
        assert nxt["skipped"] == skipped and nxt["t_mono_s"] == pytest.approx((K + 1 + skipped) * 0.02, abs=1e-9)
        assert nxt["dt_s"] == pytest.approx(nxt["t_mono_s"] - wake, abs=1e-9)
    on_grid = seen[late + 2:late + 6] if skipped else seen[late + 1:late + 5]
    assert all(abs(q["jitter_s"]) < 1e-9 and q["skipped"] == 0 for q in on_grid)  # back on the grid, no drift
