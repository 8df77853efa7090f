"""Obstacle motion estimation from noisy, irregularly timed positions (control.obstacles)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.obstacles import (ConstantVelocityKF, NoEstimate, ObstacleTracker, fit_circular_motion, fit_line_motion,
                               taubin_circle)
from sim.scripted import Circle, ConstantVelocity, Static

NOISE_M = 0.005
PAPER_CIRCLE = Circle((2.5, 1.75), 0.8, 0.2, theta0_rad=0.7)  # the TurtleBot case's obstacle (v_obs = 0.16 m/s)


def run_tracker(motion, duration_s: float, seed: int, tracker: ObstacleTracker | None = None, t0: float = 0.0,
                warmup_s: float = 5.0, query_lead_s: float = 0.01):
    """Feed samples at irregular 100-140 Hz with sigma = 5 mm; query at each sample + a small lead after warm-up.
    Returns the tracker and arrays of (pos err, vel err, acc err), the models chosen, the last estimate."""
    rng = np.random.default_rng(seed)
    tr = tracker or ObstacleTracker(0.2, meas_std_m=NOISE_M)
    t = t0
    errs, models, est = [], [], None
    while t < t0 + duration_s:
        t += rng.uniform(1 / 140, 1 / 100)
        p, _, _ = motion.state(t)
        tr.update(t, p + rng.normal(0, NOISE_M, 2))
        if t > t0 + warmup_s:
            est = tr.estimate(t + query_lead_s)
            pt, vt, at = motion.state(t + query_lead_s)
            errs.append([np.linalg.norm(est.p - pt), np.linalg.norm(est.v - vt), np.linalg.norm(est.a - at)])
            models.append(est.model)
    return tr, np.array(errs), models, est


def test_paper_circle_obstacle_is_identified() -> None:
    tr, errs, models, est = run_tracker(PAPER_CIRCLE, 20.0, seed=1)
    assert set(models) == {"circle"}
    assert est.center_enu_m == pytest.approx([2.5, 1.75], abs=0.02)
    assert est.path_radius_m == pytest.approx(0.8, abs=0.02)
    assert est.omega_radps == pytest.approx(0.2, rel=0.03)
    assert errs[:, 0].max() < 0.01  # position (m)
    assert errs[:, 1].max() < 0.01  # velocity (m/s), against 0.16 m/s
    assert errs[:, 2].max() < 0.005  # acceleration (m/s^2), against omega^2 R = 0.032
    assert est.quality == pytest.approx(math.sqrt(2) * NOISE_M, rel=0.3)  # residual ~ the noise
    assert est.age_s == pytest.approx(0.01)


def test_constant_velocity_obstacle_is_identified() -> None:
    motion = ConstantVelocity((0.0, 1.0), (0.3, -0.2))
    tr, errs, models, est = run_tracker(motion, 20.0, seed=2)
    assert set(models) == {"constant_velocity"}
    assert not est.a.any()
    assert np.sqrt(np.mean(errs[:, 1] ** 2)) < 0.02  # velocity rms error (m/s)
    assert errs[:, 1].max() < 0.05
    assert errs[:, 0].max() < 0.01


def test_static_obstacle() -> None:
    tr, errs, models, est = run_tracker(Static((1.0, -2.0)), 8.0, seed=3)
    assert set(models) == {"static"}
    assert not est.v.any() and not est.a.any()
    assert errs[:, 0].max() < 0.003


def test_prediction_to_the_query_time() -> None:
    motion = ConstantVelocity((0.0, 0.0), (0.5, 0.1))
    tr, _, _, _ = run_tracker(motion, 6.0, seed=4)
    last = tr.estimate(tr._last_t)
    later = tr.estimate(tr._last_t + 0.5)
    assert later.age_s == pytest.approx(0.5)
    np.testing.assert_allclose(later.p, last.p + 0.5 * last.v, atol=1e-9)
    assert np.linalg.norm(later.p - motion.state(tr._last_t + 0.5)[0]) < 0.02
    circ, _, _, _ = run_tracker(PAPER_CIRCLE, 8.0, seed=5)
    t_q = circ._last_t + 2.0  # two seconds ahead along the arc
    assert np.linalg.norm(circ.estimate(t_q).p - PAPER_CIRCLE.state(t_q)[0]) < 0.02


def test_bad_samples_are_counted_and_dropped() -> None:
    tr = ObstacleTracker(0.2, meas_std_m=NOISE_M)
    motion = ConstantVelocity((0.0, 0.0), (0.2, 0.0))
    rng = np.random.default_rng(6)
    t = 0.0
    for k in range(600):
        t += rng.uniform(1 / 140, 1 / 100)
        p = motion.state(t)[0] + rng.normal(0, NOISE_M, 2)
        assert tr.update(t, p)
        if k % 50 == 10:
            assert not tr.update(t, p + 1.0)  # duplicate timestamp (with a wild value)
            assert not tr.update(t - 0.05, p - 3.0)  # out of order
            assert not tr.update(t + 0.001, [math.nan, 1.0])  # non-finite
            assert not tr.update(math.inf, p)
            assert not tr.update(t + 0.001, "garbage")  # type: ignore[arg-type]
    c = tr.counters
    assert c["accepted"] == 600
    assert c["dropped_duplicate"] == 12 and c["dropped_out_of_order"] == 12 and c["rejected_nonfinite"] == 36
    est = tr.estimate(t)
    assert est.model == "constant_velocity"
    assert np.linalg.norm(est.v - [0.2, 0.0]) < 0.03 and np.linalg.norm(est.p - motion.state(t)[0]) < 0.01


def test_gap_restarts_the_track() -> None:
    tr, _, _, _ = run_tracker(PAPER_CIRCLE, 8.0, seed=7)
    assert tr.estimate(tr._last_t).model == "circle"
    t_new = tr._last_t + 5.0  # longer than max_gap_s: the window and the filter restart
    tr.update(t_new, [10.0, 10.0])
    est = tr.estimate(t_new)
    assert tr.counters["resets"] == 1 and est.n_samples == 1
    assert est.model == "static" and est.p == pytest.approx([10.0, 10.0])
    with pytest.raises(ValueError, match="finite"):
        tr.estimate(math.nan)


def test_a_moving_track_is_not_called_static_early() -> None:
    """A slow (5 cm/s) track's first fractions of a second: the window speed is noise, not evidence of rest
    (without the minimum span, 3 of these 20 seeds were called static at some early sample)."""
    for seed in range(20):
        motion = ConstantVelocity((0.0, 0.0), (0.05, 0.0))
        rng = np.random.default_rng(seed)
        tr = ObstacleTracker(0.2, meas_std_m=NOISE_M)
        t, early = 0.0, []
        while t < 0.25:
            t += rng.uniform(1 / 140, 1 / 100)
            tr.update(t, motion.state(t)[0] + rng.normal(0, NOISE_M, 2))
            if tr.n_samples >= 2:
                early.append(tr.estimate(t).model)
        assert "static" not in early


def test_irregular_dt_and_gaps_below_the_limit_keep_accuracy() -> None:
    """Bursts and 0.5 s holes (mocap dropouts) within max_gap_s: the dt-aware filter and the fits still track."""
    motion = ConstantVelocity((0.0, 0.0), (-0.25, 0.15))
    rng = np.random.default_rng(8)
    tr = ObstacleTracker(0.2, meas_std_m=NOISE_M)
    t = 0.0
    while t < 15.0:
        t += rng.choice([0.002, 0.008, 0.5], p=[0.3, 0.69, 0.01])
        tr.update(t, motion.state(t)[0] + rng.normal(0, NOISE_M, 2))
    est = tr.estimate(t + 0.02)
    assert tr.counters["resets"] == 0
    assert np.linalg.norm(est.v - [-0.25, 0.15]) < 0.03


def test_model_switches_when_the_motion_changes() -> None:
    tr, _, models, _ = run_tracker(PAPER_CIRCLE, 10.0, seed=9)
    assert models[-1] == "circle"
    # leave the circle tangentially at constant velocity
    t_leave = tr._last_t
    p0, v0, _ = PAPER_CIRCLE.state(t_leave)
    line = ConstantVelocity(tuple(p0 - v0 * t_leave), tuple(v0))
    tr, errs, models, est = run_tracker(line, 10.0, seed=10, tracker=tr, t0=t_leave, warmup_s=0.0)
    assert models[-1] == "constant_velocity"
    assert np.linalg.norm(est.v - v0) < 0.03


def test_forced_models_and_no_samples() -> None:
    with pytest.raises(NoEstimate):
        ObstacleTracker(0.2).estimate(0.0)
    cv, _, models, _ = run_tracker(PAPER_CIRCLE, 8.0, seed=11,
                                   tracker=ObstacleTracker(0.2, meas_std_m=NOISE_M, model="constant_velocity"))
    assert set(models) == {"constant_velocity"}
    circ, _, models, est = run_tracker(PAPER_CIRCLE, 8.0, seed=12,
                                       tracker=ObstacleTracker(0.2, meas_std_m=NOISE_M, model="circle"))
    assert set(models) == {"circle"} and est.path_radius_m == pytest.approx(0.8, abs=0.02)
    with pytest.raises(ValueError, match="estimator"):
        ObstacleTracker(0.2, model="kalman")  # type: ignore[arg-type]


def test_taubin_is_exact_on_noise_free_points_and_better_than_kasa_on_a_short_arc() -> None:
    th = np.linspace(0.3, 2.0, 30)
    P = np.stack([1.0 + 2.0 * np.cos(th), -3.0 + 2.0 * np.sin(th)], 1)
    c, R = taubin_circle(P)
    assert c == pytest.approx([1.0, -3.0], abs=1e-9) and R == pytest.approx(2.0, abs=1e-9)
    with pytest.raises(ValueError):
        taubin_circle(np.stack([np.linspace(0, 1, 10), np.linspace(0, 2, 10)], 1))
    # 0.4 rad of arc with noise: Kasa's algebraic fit is known to shrink the radius; Taubin stays closer
    rng = np.random.default_rng(13)
    r_taubin, r_kasa = [], []
    for _ in range(200):
        th = np.linspace(0.0, 0.4, 60)
        P = np.stack([0.8 * np.cos(th), 0.8 * np.sin(th)], 1) + rng.normal(0, 0.005, (60, 2))
        r_taubin.append(taubin_circle(P)[1])
        A = np.stack([P[:, 0], P[:, 1], np.ones(60)], 1)  # Kasa: x^2 + y^2 + D x + E y + F = 0
        D, E, F = np.linalg.lstsq(A, -(P**2).sum(1), rcond=None)[0]
        r_kasa.append(math.sqrt(D * D / 4 + E * E / 4 - F))
    assert abs(np.median(r_taubin) - 0.8) < abs(np.median(r_kasa) - 0.8)


def test_circular_motion_fit_recovers_parameters_with_timing() -> None:
    rng = np.random.default_rng(14)
    t = np.sort(rng.uniform(10.0, 14.0, 400))
    p = np.stack([2.5 + 0.8 * np.cos(0.2 * t + 0.7), 1.75 + 0.8 * np.sin(0.2 * t + 0.7)], 1)
    fit = fit_circular_motion(t, p + rng.normal(0, NOISE_M, p.shape))
    # 0.8 rad of arc with 5 mm noise: omega and R are each known to ~2 % (1 sigma) from one window
    assert fit.omega_radps == pytest.approx(0.2, rel=0.05)
    assert fit.center_enu_m == pytest.approx([2.5, 1.75], abs=0.04)
    assert fit.radius_m * fit.omega_radps == pytest.approx(0.16, rel=0.005)  # the speed is known much better
    pt = fit.state(20.0)[0]
    assert np.linalg.norm(pt - [2.5 + 0.8 * math.cos(4.7), 1.75 + 0.8 * math.sin(4.7)]) < 0.05
    # clockwise motion gives a negative rate
    fit_cw = fit_circular_motion(t, np.stack([np.cos(-0.5 * t), np.sin(-0.5 * t)], 1))
    assert fit_cw.omega_radps == pytest.approx(-0.5, rel=1e-9) and fit_cw.radius_m == pytest.approx(1.0)
    pm, v, tm, rms = fit_line_motion(t, 0.3 * np.stack([t, -t], 1))
    assert v == pytest.approx([0.3, -0.3]) and rms < 1e-12


def test_kalman_filter_is_dt_aware() -> None:
    """The same track sampled at 20 Hz or at 500 Hz converges to the same velocity (Q and F use the actual dt)."""
    for rate in (20.0, 500.0):
        kf = ConstantVelocityKF(meas_std_m=1e-4, accel_psd=0.01)
        kf.reset(0.0, np.zeros(2))
        for k in range(1, int(4 * rate)):
            t = k / rate
            kf.update(t, np.array([0.4 * t, -0.1 * t]))
        assert kf.x[2:] == pytest.approx([0.4, -0.1], abs=2e-3)
        assert np.allclose(kf.P, kf.P.T) and np.all(np.linalg.eigvalsh(kf.P) > 0)
