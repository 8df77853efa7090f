"""control.backup (backup-maneuver check), control.state_limits and control.least_violation: the parts the safety
filter uses when the rovers' real limits make the C3BF-QP infeasible or myopic. Real ProxSuite, real models.

The rollouts are checked against the true native dynamics integrated at 1 kHz with the maneuver applied tick by
tick through the filter's own input box; the obstacle prediction against sim.scripted motions; the segment
clearance against dense sampling; the least-violation QP against Clarabel; and, in closed loop, the check turns
an Ackermann encounter that the C3BF-QP alone loses (found by tests/test_monte_carlo.py) into a clear pass.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest

from control.backup import BackupParams, Gatekeeper, RoverLimits, min_clearance, predict_obstacles
from control.cbf import ObstacleSet
from control.least_violation import LeastViolation, hard_rows_feasible
from control.limits import VehicleLimits
from control.models import make_model
from control.safety import InputBox, SafetyFilter
from control.smc import SlidingModeController
from control.state_limits import state_input_box
from mission.config import load_config
from sim.physics import rk4_step
from sim.scripted import Circle, ConstantVelocity

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
T = 0.02
F1TENTH = VehicleLimits(v_min_mps=0.25, v_max_mps=3.0, accel_max_mps2=3.0, steer_max_rad=0.4, steer_rate_max_radps=3.0)
TURTLEBOT = VehicleLimits(v_min_mps=0.01, v_max_mps=0.2, accel_max_mps2=1.0, yaw_rate_max_radps=2.0)


def _gatekeeper(kind: str, **kw) -> tuple[Gatekeeper, object, VehicleLimits]:
    model = make_model(kind)
    lim = F1TENTH if kind == "ackermann" else TURTLEBOT
    turn = lim.steer_max_rad if kind == "ackermann" else lim.yaw_rate_max_radps
    rl = RoverLimits(lim.v_min_mps, lim.v_max_mps, lim.accel_max_mps2, turn, lim.steer_rate_max_radps)
    g = Gatekeeper(kind, rl, BackupParams(**kw), 0.2, getattr(model, "l_r_m", 0.0), getattr(model, "kappa", 0.0))
    return g, model, lim


def _tick_box(kind: str, lim: VehicleLimits, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = lim.input_box(kind)
    b = state_input_box(kind, lim, (lo[0], lo[1], hi[0], hi[1]), float(x[3]), float(x[4]) if kind == "ackermann" else 0.0,
                        T, 0.0)
    return np.array([b[0], b[1]]), np.array([b[2], b[3]])


@pytest.mark.parametrize("kind, tol_m", [("ackermann", 0.05), ("diffdrive", 0.01)])
def test_rollout_matches_the_true_dynamics_under_the_maneuver(kind, tol_m):
    """Every maneuver of the family, rolled out from a turning, accelerating state, against the native model
    integrated at 1 kHz with the maneuver executed as the filter does (advance the plan by one tick, apply its
    first input within the tick's box): within a few cm over 3 s (worst: the Ackermann turning at up to 3 m/s,
    where the trapezoid over the steering ramps' kinks costs ~3 cm of arc at 3 s; the diff drive's piecewise
    constant turn rate is integrated exactly)."""
    g, model, lim = _gatekeeper(kind, tail_s=0.0)
    x0 = model.state_from_pose([2.5, 1.9], 1.95, 0.38, 0.26) if kind == "ackermann" else \
        model.state_from_pose([2.5, 1.9], 1.95, 0.1)
    fam = g.family
    K = fam.shape[0]
    lo, hi = _tick_box(kind, lim, x0)
    u0 = g.first_input(x0, fam, T, lo, hi)
    P, t = g.rollout(x0, u0, g.continuation(fam, T), T)         # every maneuver, started now
    a, turn = lim.accel_max_mps2, (lim.steer_max_rad if kind == "ackermann" else lim.yaw_rate_max_radps)
    x, plan = np.repeat(x0[None, :], K, 0), fam.copy()
    pos = [np.full(K, complex(*x0[:2]))]                          # after every 1 ms physics step
    for k in range(math.ceil(t[-1] / T - 1e-9)):
        if k:   # the filter's execution of a backup: advance the plan one tick, apply its first input in the box
            plan = g.continuation(plan, T)
            v = x[:, 3]
            u1 = np.clip(plan[:, 2], np.maximum(-a, (lim.v_min_mps - v) / T), np.minimum(a, (lim.v_max_mps - v) / T))
            target = np.where(plan[:, 1] > 1e-9, plan[:, 0], 0.0)
            if kind == "ackermann":
                d3 = x[:, 4]
                r = lim.steer_rate_max_radps
                u2 = np.clip((target - d3) / T, np.maximum(-r, (-turn - d3) / T), np.minimum(r, (turn - d3) / T))
            else:
                u2 = np.clip(target, -turn, turn)
            u = np.stack([u1, u2], -1)
        else:
            u = u0
        for _ in range(20):
            x = rk4_step(model.native_dynamics, x, u, T / 20)
            pos.append(x[:, 0] + 1j * x[:, 1])
    pos = np.array(pos).T                                       # (K, steps)
    idx = np.round(t / (T / 20)).astype(int)
    worst = float(np.abs(P - pos[:, idx]).max())
    assert worst < tol_m, worst


def test_predicted_obstacles_follow_their_scripted_motion():
    t = np.linspace(0.0, 6.0, 61)
    motions = [Circle((1.0, 2.0), 0.9, -0.7, 0.3), Circle((-0.5, 0.5), 1.4, 0.5, 2.0),
               ConstantVelocity((3.0, -1.0), (-0.4, 0.25))]
    pva = np.array([[*m.state(0.0)] for m in motions])
    O = predict_obstacles(pva, t)
    for j, m in enumerate(motions):
        truth = np.array([complex(*m.state(float(tk))[0]) for tk in t])
        np.testing.assert_allclose(O[j], truth, atol=1e-9)


def test_segment_clearance_is_the_exact_minimum_between_samples():
    rng = np.random.default_rng(5)
    P = rng.normal(size=(4, 7)) + 1j * rng.normal(size=(4, 7))
    O = rng.normal(size=(2, 7)) + 1j * rng.normal(size=(2, 7))
    r = np.array([0.1, 0.3])
    got = min_clearance(P, O, r)
    s = np.linspace(0.0, 1.0, 4001)
    for k in range(4):
        best = np.inf
        for j in range(2):
            q = P[k] - O[j]
            dense = q[:-1, None] + s[None, :] * (q[1:] - q[:-1])[:, None]
            best = min(best, float(np.abs(dense).min()) - r[j])
        assert got[k] == pytest.approx(best, abs=1e-6)
        assert got[k] <= float(np.min(np.abs(P[k][None, :] - O), axis=1).min() - r.max()) + 1.0  # sane scale


def test_leaving_out_far_obstacles_changes_no_decision():
    """Gatekeeper._clear drops obstacles that stay farther from the start than any plan gets: against the exact
    min_clearance over all obstacles, every plan is on the same side of the required clearance and, below
    it, has the same value. Real rollouts of the family among 12 crossing obstacles, 50 random states."""
    g, model, lim = _gatekeeper("ackermann")
    rng = np.random.default_rng(12)
    c_req = g.params.clearance_m
    dropped = 0
    for _ in range(50):
        x = model.state_from_pose(rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 2.5),
                                  rng.uniform(-0.4, 0.4))
        n = 12
        pva = np.zeros((n, 3, 2))
        pva[:, 0] = x[:2] + rng.uniform(-6, 6, (n, 2))
        pva[:, 1] = rng.uniform(-1, 1, (n, 2))
        pva[:n // 2, 2] = rng.uniform(-0.3, 0.3, (n // 2, 2))
        rad = rng.uniform(0.1, 0.4, n)
        lo, hi = _tick_box("ackermann", lim, x)
        P, t = g.rollout(x, g.first_input(x, g.family, T, lo, hi), g.continuation(g.family, T), T)
        O = predict_obstacles(pva, t)
        r = rad + g.robot_radius_m
        p0 = complex(x[0], x[1])
        pruned = g._clear(P, p0, O, g.far_margin(pva, O, r, p0), r)
        exact = min_clearance(P, O, r)
        assert np.array_equal(pruned >= c_req, exact >= c_req)
        below = exact < c_req
        np.testing.assert_allclose(pruned[below], exact[below], atol=1e-12)
        dropped += int((pruned != exact).any())
    assert dropped > 0  # the pruning did leave obstacles out somewhere


def test_check_accepts_a_safe_input_and_ignores_obstacles_out_of_range():
    g, model, lim = _gatekeeper("ackermann")
    x = model.state_from_pose([0.0, 0.0], 0.0, 1.0, 0.0)
    lo, hi = _tick_box("ackermann", lim, x)
    far = np.array([[[30.0, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    d = g.check(x, np.array([0.0, 0.0]), T, lo, hi, far, np.array([0.3]))
    assert not d.override and d.clearance_m == math.inf  # beyond range_m: not rolled out
    side = np.array([[[1.0, 1.5], [0.0, 0.0], [0.0, 0.0]]])  # static, 1.5 m to the left of the straight path
    d = g.check(x, np.array([0.0, 0.0]), T, lo, hi, side, np.array([0.3]))
    assert not d.override and d.valid and d.clearance_m >= g.params.clearance_m and np.array_equal(d.u, [0.0, 0.0])


def test_check_replaces_an_input_that_leaves_no_escape_and_the_backup_escapes():
    """A static wall of obstacles ahead: steering into them at full throttle leaves no backup, so the check
    applies one, and executing the chosen backups tick by tick stays clear of the obstacles."""
    g, model, lim = _gatekeeper("ackermann")
    x = model.state_from_pose([0.0, 0.0], 0.0, 2.0, 0.0)
    ys = np.arange(-0.6, 0.61, 0.3)
    pva = np.array([[[2.6, y], [0.0, 0.0], [0.0, 0.0]] for y in ys])
    rad = np.full(ys.size, 0.15)
    into = np.array([3.0, 0.0])  # full throttle straight at them
    overrides = 0
    clear = np.inf
    for _ in range(150):
        lo, hi = _tick_box("ackermann", lim, x)
        d = g.check(x, np.clip(into, lo, hi), T, lo, hi, pva, rad)
        u = d.u
        overrides += d.override
        for _ in range(20):
            x = rk4_step(model.native_dynamics, x, u, T / 20)
            x[4] = np.clip(x[4], -lim.steer_max_rad, lim.steer_max_rad)
            d = np.abs((pva[:, 0, 0] + 1j * pva[:, 0, 1]) - complex(*x[:2])) - rad - 0.2
            clear = min(clear, float(d.min()))
    assert overrides > 0 and clear > 0.0, (overrides, clear)


def _car_episode(backup_horizon_s: float) -> tuple[float, int]:
    """The example's F1Tenth on its circle (d = 0) against the circular obstacle of Monte Carlo campaign 203,
    episode 58: it sweeps around the car's start. (min true clearance over every 1 ms step, backup ticks)."""
    cfg = load_config(EXAMPLES / "ackermann_circle_obstacle.toml")
    veh = cfg.vehicles[0]
    model, ref, lim = veh.make_model(), veh.make_reference(), veh.vehicle_limits()
    params = dataclasses.replace(veh.safety_params(cfg.run.control_rate_hz), backup_horizon_s=backup_horizon_s)
    f = SafetyFilter(model, InputBox.from_limits(lim, "ackermann"), params, veh.radius_m, lim)
    smc = SlidingModeController(model, veh.smc_params())
    obstacle, r_obs = Circle((2.1428, 1.8528), 0.9476, -0.7789, 9.8207), 0.2904
    x = veh.initial_state(model, ref)
    clear, backups = np.inf, 0
    for k in range(250):
        t = k * T
        p, v, a = obstacle.state(t)
        obs = ObstacleSet(np.array([p]), np.array([v]), np.array([a]), np.array([r_obs]))
        res = f.filter(x, smc(x, ref(t)).u, obs)
        backups += res.fallback_action == "backup"
        for s in range(20):
            x = rk4_step(model.native_dynamics, x, res.u, T / 20)
            x[4] = np.clip(x[4], -lim.steer_max_rad, lim.steer_max_rad)
            po = obstacle.state(t + (s + 1) * T / 20)[0]
            clear = min(clear, math.hypot(po[0] - x[0], po[1] - x[1]) - r_obs - veh.radius_m)
        assert x[3] >= lim.v_min_mps - 1e-9 and abs(x[4]) <= lim.steer_max_rad + 1e-12  # hard limits
    return clear, backups


def test_backup_check_turns_a_lost_encounter_into_a_clear_pass():
    clear_qp_only, backups = _car_episode(0.0)
    assert clear_qp_only < -0.05 and backups == 0  # the C3BF-QP within the real limits collides
    clear, backups = _car_episode(3.0)
    assert clear > 0.0 and backups > 0, (clear, backups)


# ---------------------------------------------------------------------------------------------- least violation


def test_feasibility_test_equals_an_lp_solver():
    rng = np.random.default_rng(8)
    disagreements = infeasible = 0
    for _ in range(300):
        k = int(rng.integers(1, 5))
        ang = rng.uniform(0, 2 * np.pi, k)
        c, b = np.stack([np.cos(ang), np.sin(ang)], -1), rng.normal(size=k) * 3
        lo, hi = -rng.uniform(0.5, 3, 2), rng.uniform(0.5, 3, 2)
        u = cp.Variable(2)
        prob = cp.Problem(cp.Minimize(0), [c @ u >= b, u >= lo, u <= hi])
        prob.solve(solver="CLARABEL")
        ours = hard_rows_feasible([tuple(ci) + (bi,) for ci, bi in zip(c, b)], lo[0], lo[1], hi[0], hi[1])
        disagreements += ours != (prob.status == "optimal")
        infeasible += not ours
    assert disagreements == 0 and 30 < infeasible < 270


def test_least_violation_equals_clarabel_and_its_closed_form_equals_proxsuite():
    rng = np.random.default_rng(9)
    lv = LeastViolation()
    one_row = 0
    for _ in range(150):
        k = int(rng.integers(1, 4))
        ang = rng.uniform(0, 2 * np.pi, k)
        c = np.stack([np.cos(ang), np.sin(ang)], -1)
        lo, hi = -rng.uniform(0.5, 3, 2), rng.uniform(0.5, 3, 2)
        corners = np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])
        b = (corners @ c.T).max(axis=0) + rng.uniform(-1.0, 2.0, k)  # some rows unreachable in the box
        rows = [tuple(ci) + (bi,) for ci, bi in zip(c, b)]
        u_nom = rng.normal(size=2) * 3
        ok, u_ours, sigma, _, _ = lv.solve(u_nom, rows, lo[0], lo[1], hi[0], hi[1])
        u, s = cp.Variable(2), cp.Variable(k)
        cp.Problem(cp.Minimize(0.5 * cp.sum_squares(u - u_nom) + lv.weight * cp.sum(s) + 0.5 * cp.sum_squares(s)),
                   [c @ u + s >= b, s >= 0, u >= lo, u <= hi]).solve(solver="CLARABEL", tol_gap_abs=1e-10,
                                                                       tol_gap_rel=1e-10, tol_feas=1e-10)
        assert ok and np.allclose(u_ours, u.value, atol=1e-6)
        assert np.allclose(sigma, np.maximum(b - c @ np.array(u_ours), 0.0))
        if k == 1 and not hard_rows_feasible(rows, lo[0], lo[1], hi[0], hi[1]):
            one_row += 1
            _, u_cf, _, it, _ = lv.solve(u_nom, rows, lo[0], lo[1], hi[0], hi[1], proved_infeasible=True)
            assert it == 0 and np.allclose(u_cf, u_ours, atol=1e-8)
    assert one_row >= 10


# ---------------------------------------------------------------------------------------------- state limits


def test_state_box_keeps_the_limits_over_one_tick_under_the_worst_disturbance():
    """For random states inside (and slightly outside) the limits, every corner of the per-tick box driven by
    the worst disturbance keeps v and delta3 within the limits after the tick (or moves them toward them)."""
    rng = np.random.default_rng(10)
    lim, d_bar = F1TENTH, 0.2
    lo_a, hi_a = lim.input_box("ackermann")
    for _ in range(500):
        v = rng.uniform(lim.v_min_mps - 0.05, lim.v_max_mps + 0.05)
        d3 = rng.uniform(-lim.steer_max_rad - 0.02, lim.steer_max_rad + 0.02)
        lo0, lo1, hi0, hi1 = state_input_box("ackermann", lim, (lo_a[0], lo_a[1], hi_a[0], hi_a[1]), v, d3, T, d_bar)
        assert lo_a[0] <= lo0 <= hi0 <= hi_a[0] and lo_a[1] <= lo1 <= hi1 <= hi_a[1]
        for u1 in (lo0, hi0):
            for d in (-d_bar, d_bar):
                v1 = v + T * (u1 + d)
                assert v1 >= min(v, lim.v_min_mps) - 1e-12 and v1 <= max(v, lim.v_max_mps) + 1e-12
        for u2 in (lo1, hi1):
            for d in (-d_bar, d_bar):
                s1 = d3 + T * (u2 + d)
                assert abs(s1) <= max(abs(d3), lim.steer_max_rad) + 1e-12


def test_parameter_errors_name_the_field():
    with pytest.raises(ValueError, match="BackupParams.dt_s"):
        BackupParams(dt_s=0.0)
    with pytest.raises(ValueError, match="BackupParams.range_m"):
        BackupParams(range_m=-1.0)
    with pytest.raises(ValueError, match="weight"):
        LeastViolation(weight=0.0)
    with pytest.raises(ValueError, match="rovers"):
        Gatekeeper("quadrotor", RoverLimits(0.1, 1.0, 1.0, 1.0), BackupParams(), 0.1)
