"""mission.simulate / mission.metrics / mission.plots: the closed loop, its files and its CLI (real ProxSuite)."""

from __future__ import annotations

import copy
import dataclasses
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mission.config import parse_config
from mission.metrics import METRIC_KEYS, MetricsParams, compute_metrics, metrics_from_log, read_log
from sim.physics import SquareDisturbance
from sim.scripted import motion_states
from mission.simulate import (Episode, ObstacleTruth, episode_from_config,
                              run_case, simulate_batch)
from sim.scripted import Circle, ConstantVelocity, Static, Waypoints

REPO = Path(__file__).resolve().parents[1]

QUAD: dict[str, Any] = {
    "version": 1,
    "name": "quad",
    "run": {"duration_s": 3.0, "control_rate_hz": 50.0, "physics_rate_hz": 1000.0, "seed": 4},
    "safety": {"d_bar": 0.2, "sensing_radius_m": 1.0},
    "vehicles": [{
        "name": "q", "kind": "quadrotor", "radius_m": 0.2,
        "initial": {"p_enu_m": [1.8, 0.0], "yaw_rad": 1.5708, "speed_mps": 0.3},
        "limits": {"v_max_mps": 3.0, "accel_max_mps2": 3.0},
        "controller": {"c": [3.0, 3.0], "K": 1.0, "lambda_": 0.05},
        "reference": {"type": "circle", "center_enu_m": [0.0, 0.0], "radius_m": 2.0, "omega_radps": 0.3},
    }],
}


def quad(**run: Any) -> Any:
    d = copy.deepcopy(QUAD)
    d["run"].update(run)
    return parse_config(d, "quad.toml")


def test_result_shapes_and_tracking_converges() -> None:
    r = run_case(quad())
    T = 150
    assert r.t.shape == (T,) and r.x.shape == (1, T, 4) and r.u.shape == (1, T, 2) and r.h.shape == (1, T, 0)
    err = np.linalg.norm(r.e1_true[0], axis=1)
    assert err[0] == pytest.approx(0.2, abs=1e-9)
    assert err[-25:].max() < 0.02 * err[0] + 0.005  # the SMC pulled the 0.2 m offset in
    m = r.metrics()
    assert m["reach_time_s"] is not None and 0.0 < m["reach_time_s"] < 1.0
    assert m["collisions"] == 0 and m["min_clearance_m"] is None and m["steps"] == T
    assert np.all(r.status == "solved") and not r.fallback.any()
    # the disturbance is matched and bounded: ||d||_inf <= d_bar at every physics step
    assert r.d_max.max() <= 0.2 + 1e-12 and r.d_max.max() > 0.1


def test_physics_rk4_matches_the_exact_double_integrator_under_zoh() -> None:
    """With the input held over a tick, the double integrator is integrated exactly by RK4: positions
    follow p + v dt + a dt^2 / 2 tick to tick (checks the physics loop, the ZOH and the disturbance-free path)."""
    d = copy.deepcopy(QUAD)
    d["vehicles"][0]["disturbance"] = {"d_bar": 0.0}
    cfg = parse_config(d)
    r = run_case(cfg, duration_s=1.0)
    dt = 1.0 / 50.0
    x, u = r.x[0], r.u[0]
    pred_p = x[:-1, 0:2] + x[:-1, 2:4] * dt + 0.5 * u[:-1] * dt * dt
    pred_v = x[:-1, 2:4] + u[:-1] * dt
    assert np.allclose(x[1:, 0:2], pred_p, atol=1e-12) and np.allclose(x[1:, 2:4], pred_v, atol=1e-12)


def test_batch_equals_separate_runs() -> None:
    """Episodes of a batch are independent: the vectorized physics gives each one the run it has alone."""
    cfg = quad(duration_s=1.5)
    veh = dataclasses.replace(cfg.vehicles[0], disturbance=dataclasses.replace(cfg.vehicles[0].disturbance, d_bar=0.0))
    model = veh.make_model()
    obs = ObstacleTruth("o", 0.2, ConstantVelocity((0.0, 3.2), (0.0, -0.6)), "truth")
    eps = [Episode(model.state_from_pose([1.8, 0.0], 1.5708, 0.3)),
           Episode(model.state_from_pose([2.1, -0.1], 1.2, 0.5), (obs,))]
    both = simulate_batch(veh, cfg.run, eps, mocap=cfg.mocap)
    for b, ep in enumerate(eps):
        alone = simulate_batch(veh, cfg.run, [ep], mocap=cfg.mocap)
        assert np.allclose(both.x[b], alone.x[0], atol=1e-12)
        assert np.allclose(both.u[b], alone.u[0], atol=1e-12)
    assert np.isnan(both.clearance[0]).all() and np.isfinite(both.clearance[1]).all()


def test_square_disturbance_is_always_at_the_bound() -> None:
    d = SquareDisturbance(0.3, 5, seed=1)
    for t in np.linspace(0.0, 4.0, 41):
        v = d(float(t), np.zeros((5, 4)))
        assert v.shape == (5, 2) and np.allclose(np.abs(v), 0.3)


def test_motion_states_closed_forms_match_the_scripted_motions() -> None:
    t = np.linspace(0.0, 7.0, 15)
    for motion in (Circle((1.0, 2.0), 0.8, -0.4, 0.3), ConstantVelocity((0.5, -1.0), (0.2, 0.1)), Static((3.0, 1.0)),
                   Waypoints(((0.0, 0.0), (1.0, 0.0), (1.0, 1.0)), 0.5, True)):
        p, v, a = motion_states(motion, t)
        for k, tk in enumerate(t):
            ps, vs, as_ = motion.state(float(tk))
            assert np.allclose(p[k], ps) and np.allclose(v[k], vs) and np.allclose(a[k], as_)


def obstacle_case(estimator: str = "auto", noise: float = 0.002) -> Any:
    d = copy.deepcopy(QUAD)
    d["run"]["duration_s"] = 5.0
    d["mocap"] = {"rate_hz": 120.0, "position_noise_std_m": noise}
    # crosses the circle's top, (0, 2), southwards when the drone gets there (t = 5.24 s from angle 0)
    d["vehicles"][0]["initial"] = {"p_enu_m": [2.0 * np.cos(0.6), 2.0 * np.sin(0.6)], "yaw_rad": 0.6 + np.pi / 2,
                                   "speed_mps": 0.6}
    d["vehicles"][0]["reference"]["phase_rad"] = 0.6
    d["obstacles"] = [{"name": "ob", "radius_m": 0.3, "motion": "constant_velocity", "p0_enu_m": [0.0, 5.0],
                       "v_enu_mps": [0.0, -1.0], "estimator": estimator}]
    return parse_config(d, "obst.toml")


def test_filter_prevents_the_collision_that_happens_without_it() -> None:
    cfg = obstacle_case()
    free = run_case(cfg, safety_filter=False).metrics()
    safe = run_case(cfg)
    m = safe.metrics()
    assert free["collisions"] > 0 and free["min_clearance_m"] < -0.1
    assert m["collisions"] == 0 and m["min_clearance_m"] >= 0.0 and m["qp_fallbacks"] == 0
    assert safe.on[0, :, 0].any() and safe.correction[0].max() > 0.1  # the filter acted
    # the estimator followed the obstacle (mocap noise 2 mm): position estimate within 2 cm once tracking
    later = safe.t > 1.0
    est_err = np.linalg.norm(safe.obs_est_p[0, later, 0] - safe.obs_p[0, later, 0], axis=-1)
    assert est_err.max() < 0.02
    # the clearance of a tick covers its physics steps: never above the tick-instant clearance
    tick = np.linalg.norm(safe.obs_p[0, :, 0] - safe.x[0, :, 0:2], axis=-1) - 0.5
    assert np.all(safe.clearance[0, :, 0] <= tick + 1e-12)


def test_truth_estimator_bypasses_the_tracker() -> None:
    r = run_case(obstacle_case("truth", noise=0.05))
    assert np.allclose(r.obs_est_p[0, :, 0], r.obs_p[0, :, 0], atol=1e-12)  # noise never reaches the filter


def test_episode_from_config_rejects_zenoh_obstacles() -> None:
    d = copy.deepcopy(QUAD)
    d["obstacles"] = [{"name": "z", "radius_m": 0.2, "source": "zenoh"}]
    cfg = parse_config(d, "z.toml")
    with pytest.raises(ValueError, match="obstacle 'z' has source = 'zenoh'"):
        episode_from_config(cfg, cfg.vehicles[0])


def test_compute_metrics_definitions() -> None:
    """Every window of mission.metrics on a hand-made 10 s log at 10 Hz: reach at 0.3 s, a steady-state window from
    3.3 s, an obstacle row on at 5.0-5.1 s (the encounter lasts to 8.1 s with a 3 s window), a soft-barrier
    correction elsewhere (which leaves nothing out), the watchdog braking at 9.0-9.4 s (a new segment)."""
    t = np.arange(100) * 0.1
    err = np.full(100, 0.01)
    err[:3] = [0.5, 0.3, 0.1]
    err[40] = 0.2           # in the steady state, no obstacle: counted by ss and quiet
    err[50:52] = 0.9        # the encounter itself: ss only
    err[70] = 0.6           # 2 s after the row went off: still the encounter (ss only)
    err[85] = 0.3           # after the encounter window: quiet again
    e1 = np.stack([err, np.zeros(100)], -1)
    S = np.zeros((100, 2))
    S[:3, 1] = [1.0, 0.5, 0.2]
    S[90:95, 1] = 1.0       # braking: out of the layer (and not scored)
    on = np.zeros(100, bool)
    on[50:52] = True
    suspended = np.zeros(100, bool)
    suspended[90:95] = True
    clearance = np.full((100, 2), np.nan)
    clearance[:, 0] = 1.0
    clearance[50, 0] = -0.01
    h = np.full((100, 2), np.nan)
    h[:, 0] = 1.0
    h[50, 0], h[51, 0] = -np.inf, 0.0
    fence = np.full(100, 0.4)
    fence[20] = -0.02
    offset = np.zeros(100)
    offset[60:] = -0.7
    state = np.zeros(100)
    state[55:60] = 1
    m = compute_metrics(t_s=t, e1=e1, S=S, lambda_=0.05, obstacle_on=on, clearance=clearance, h=h,
                        fallback=np.eye(100, dtype=bool)[3], slack_active=np.eye(100, dtype=bool)[1] | np.eye(100, dtype=bool)[2],
                        iterations=np.arange(100), fence_clearance=fence, schedule_offset=offset, rejoin_state=state,
                        suspended=suspended, params=MetricsParams(steady_state_after_s=3.0, encounter_window_s=3.0))
    assert list(m) == list(METRIC_KEYS)
    assert m["reach_time_s"] == pytest.approx(0.3)
    assert m["rmse_all_m"] == pytest.approx(float(np.sqrt(np.mean(err ** 2))))
    # steady state: 3.3 s .. 9.0 s (first segment) and nothing after the brake (9.5 s .. 9.9 s is < 3 s after its reach)
    ss = (t >= 3.3 - 1e-9) & (t < 9.0 - 1e-9)
    assert m["rmse_ss_m"] == pytest.approx(float(np.sqrt(np.mean(err[ss] ** 2)))) and m["max_error_ss_m"] == 0.9
    quiet = ss & ~((t >= 5.0 - 1e-9) & (t <= 8.1 + 1e-9))
    assert m["rmse_quiet_m"] == pytest.approx(float(np.sqrt(np.mean(err[quiet] ** 2))))
    assert m["max_error_quiet_m"] == 0.3 and m["quiet_fraction"] == pytest.approx(quiet.sum() / 100)
    assert (m["encounters"], m["encounter_ticks"]) == (1, 2)
    assert m["min_clearance_m"] == pytest.approx(-0.01) and m["collisions"] == 1
    assert m["min_h"] == 0.0  # finite values only; the -inf (inside the disk) is a collision
    assert m["min_fence_clearance_m"] == pytest.approx(-0.02) and m["fence_exits"] == 1
    assert (m["rejoins"], m["max_schedule_offset_s"], m["final_schedule_offset_s"]) == (1, 0.7, -0.7)
    assert (m["qp_fallbacks"], m["slack_active_steps"], m["qp_iterations_max"], m["steps"]) == (1, 2, 99, 100)
    never = compute_metrics(t_s=t, e1=e1, S=S + 1.0, lambda_=0.05, obstacle_on=np.zeros(100, bool))
    assert never["reach_time_s"] is None and never["rmse_ss_m"] is None and never["rmse_quiet_m"] is None
    assert never["min_clearance_m"] is None and never["min_fence_clearance_m"] is None
    json.dumps(never, allow_nan=False)


def run_cli(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "mission.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def write_toml(path: Path, data: dict[str, Any]) -> Path:
    """A minimal TOML writer for the test cases (tables, arrays of tables, inline values)."""
    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + " }"
        return repr(float(v)) if isinstance(v, float) else str(v)

    lines: list[str] = []

    def table(prefix: str, d: dict[str, Any], header: str | None) -> None:
        if header:
            lines.append(header)
        subs = []
        for k, v in d.items():
            if isinstance(v, dict) and k not in ("initial",):
                subs.append((k, v))
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                subs.append((k, v))
            else:
                lines.append(f"{k} = {val(v)}")
        for k, v in subs:
            name = f"{prefix}.{k}" if prefix else k
            if isinstance(v, list):
                for item in v:
                    table(name, item, f"[[{name}]]")
            else:
                table(name, v, f"[{name}]")

    table("", data, None)
    path.write_text("\n".join(lines) + "\n")
    return path


def test_cli_writes_log_metrics_and_plots(tmp_path: Path) -> None:
    d = copy.deepcopy(QUAD)
    d["obstacles"] = [{"name": "ob", "radius_m": 0.3, "motion": "constant_velocity", "p0_enu_m": [0.0, 5.0],
                       "v_enu_mps": [0.0, -1.0]}]
    case = write_toml(tmp_path / "case.toml", d)
    out = tmp_path / "run"
    p = run_cli("simulate", str(case), "--out", str(out), "--duration", "2", "--seed", "9")
    assert p.returncode == 0, p.stderr
    assert "q: completed rmse_ss_m=" in p.stdout and str(out) in p.stdout
    doc = json.loads((out / "metrics.json").read_text())
    assert [k for k in doc if k != "case"] == [*METRIC_KEYS, "verdict", "verdict_reasons"]
    assert doc["verdict"] == "completed" and doc["verdict_reasons"] == []
    assert doc["steps"] == 100 and doc["case"]["seed"] == 9 and doc["case"]["duration_s"] == 2.0
    # the log's columns are the contract plots and metrics read; recomputing the metrics from it agrees
    cols = read_log(out / "log.csv")
    for c in ("t_s", "state_px", "state_vy", "p_ref_x_m", "e1_x_m", "S_y", "u_smc_1", "u_2", "status", "min_h",
              "clearance_m", "active_rows", "qp_iterations", "h_ob", "clearance_ob_m", "on_ob", "obs_ob_x_m"):
        assert c in cols, c
    assert cols["t_s"].size == 100 and set(cols["status"]) <= {"solved"}
    again = metrics_from_log(out / "log.csv")
    for k in METRIC_KEYS:
        if isinstance(doc[k], float):
            assert again[k] == pytest.approx(doc[k], rel=1e-6, abs=1e-9), k
        else:
            assert again[k] == doc[k], k
    for png in ("xy.png", "surface.png", "barrier.png"):
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, png


def test_cli_several_vehicles_and_plot_command(tmp_path: Path) -> None:
    d = copy.deepcopy(QUAD)
    second = copy.deepcopy(d["vehicles"][0])
    second["name"] = "q2"
    second["initial"] = {"p_enu_m": [2.2, 0.0], "yaw_rad": 1.5708, "speed_mps": 0.6}
    d["vehicles"].append(second)
    case = write_toml(tmp_path / "two.toml", d)
    out = tmp_path / "run2"
    p = run_cli("simulate", str(case), "--out", str(out), "--duration", "1", "--no-plots")
    assert p.returncode == 0, p.stderr
    summary = json.loads((out / "metrics.json").read_text())
    assert set(summary["vehicles"]) == {"q", "q2"}
    assert (out / "q" / "log.csv").is_file() and (out / "q2" / "metrics.json").is_file()
    assert not (out / "q" / "xy.png").exists()
    p = run_cli("plot", str(out))
    assert p.returncode == 0, p.stderr
    for v in ("q", "q2"):
        for png in ("xy.png", "surface.png", "barrier.png"):
            assert (out / v / png).stat().st_size > 10_000
    empty = tmp_path / "empty"
    empty.mkdir()
    p = run_cli("plot", str(empty))
    assert p.returncode == 2 and "no log.csv" in p.stderr


def test_cli_errors_name_the_problem(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('version = 1\n[[vehicles]]\nname = "q"\nkind = "boat"\n')
    p = run_cli("simulate", str(bad), "--out", str(tmp_path / "o"))
    assert p.returncode == 2 and "bad.toml: vehicles[0].kind" in p.stderr
    p = run_cli("simulate", str(write_toml(tmp_path / "ok.toml", QUAD)), "--out", str(tmp_path / "o"),
                "--duration", "-1")
    assert p.returncode == 2 and "--duration" in p.stderr
