"""Reference trajectories: derivatives vs finite differences, spline C2 continuity, time scaling and warps,
reference_from_spec, and the feasibility numbers of the paper's case studies (control.feasibility)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from control.feasibility import check_feasibility
from control.limits import VehicleLimits
from control.reference import (CircleRef, LissajousRef, NonUniformTimeScaled, RefSample, SplineRef, TimeScaled,
                               reference_from_spec, speed_limited_warp)

F1TENTH = VehicleLimits(v_min_mps=0.25, v_max_mps=3.0, accel_max_mps2=3.0, steer_max_rad=0.4,
                        steer_rate_max_radps=3.0, yaw_rate_max_radps=2.0)
TURTLEBOT = VehicleLimits(v_min_mps=0.01, v_max_mps=0.2, accel_max_mps2=1.0, yaw_rate_max_radps=2.0)
PAPER_LISSAJOUS = LissajousRef((2.2, 1.5), (1.8, 0.95), (0.23 * math.pi, 0.15 * math.pi), (0.0, math.pi / 2))
SQUARE = [[0.0, 0.0], [2.0, 0.0], [2.5, 1.5], [1.0, 2.5], [-0.5, 1.5]]


def _fd_check(ref, t: np.ndarray, h: float = 1e-5, tol: float = 1e-6) -> None:
    r = ref(t)
    rp, rm = ref(t + h), ref(t - h)
    np.testing.assert_allclose((rp.p - rm.p) / (2 * h), r.v, atol=tol)
    np.testing.assert_allclose((rp.v - rm.v) / (2 * h), r.a, atol=tol)


REFS = {
    "circle": CircleRef((1.58, 1.78), 1.0, 0.2 * math.pi),
    "circle_cw": CircleRef((0.0, 0.0), 2.0, -0.7, 0.4),
    "lissajous": PAPER_LISSAJOUS,
    "spline_loop": SplineRef(SQUARE, 0.5, loop=True),
    "spline_open": SplineRef(SQUARE, 0.8, loop=False),
    "time_scaled": TimeScaled(PAPER_LISSAJOUS, 7.3),
}


@pytest.mark.parametrize("name", sorted(REFS))
def test_derivatives_match_finite_differences(name: str) -> None:
    ref = REFS[name]
    horizon = ref.period_s or getattr(ref, "duration_s", 20.0)
    t = np.random.default_rng(1).uniform(0.01, 0.99, 60) * horizon
    _fd_check(ref, t)
    # scalar times (the per-tick plain-float paths) give (2,) samples equal to the vectorised evaluation
    vec = ref(np.concatenate([t, [-0.5, horizon * 1.7]]))
    for i, ti in enumerate(np.concatenate([t, [-0.5, horizon * 1.7]])):
        s = ref(float(ti))
        assert s.p.shape == (2,)
        for field in ("p", "v", "a"):
            np.testing.assert_allclose(getattr(s, field), getattr(vec, field)[i], rtol=1e-12, atol=1e-12)


def test_lissajous_is_the_papers_with_period_200_s() -> None:
    t = np.linspace(0, 50, 11)
    r = PAPER_LISSAJOUS(t)
    np.testing.assert_allclose(r.p[:, 0], 2.2 + 1.8 * np.sin(0.23 * np.pi * t), atol=1e-12)
    np.testing.assert_allclose(r.p[:, 1], 1.5 + 0.95 * np.cos(0.15 * np.pi * t), atol=1e-12)
    assert PAPER_LISSAJOUS.period_s == pytest.approx(200.0)
    np.testing.assert_allclose(PAPER_LISSAJOUS(200.0 + t).p, r.p, atol=1e-9)
    assert LissajousRef((0, 0), (1, 1), (1.0, math.sqrt(2.0))).period_s is None  # irrational ratio


def test_spline_passes_through_waypoints_at_constant_speed() -> None:
    for loop in (True, False):
        ref = SplineRef(SQUARE, 0.6, loop=loop)
        np.testing.assert_allclose(ref(ref.knot_times_s[: len(SQUARE)]).p, SQUARE, atol=1e-9)
        t = np.linspace(0, ref.duration_s, 2001)[1:-1]
        np.testing.assert_allclose(np.linalg.norm(ref(t).v, axis=1), 0.6, rtol=1e-9)
        # the path length is consistent with the time it takes
        p = ref(np.linspace(0, ref.duration_s, 20001)).p
        assert np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)) == pytest.approx(ref.length_m, rel=1e-6)


@pytest.mark.parametrize("loop", [True, False])
def test_spline_is_c2_at_the_knots(loop: bool) -> None:
    ref = SplineRef(SQUARE, 0.5, loop=loop)
    knots = ref.knot_times_s[1:-1] if not loop else ref.knot_times_s  # includes the wrap for the loop
    eps = 1e-7
    before, after = ref(knots - eps), ref(knots + eps)
    for field in ("p", "v", "a"):
        np.testing.assert_allclose(getattr(before, field), getattr(after, field), atol=1e-5)
    # whereas the third derivative of a cubic spline generally jumps at a knot: the check above is not vacuous
    h = 1e-3
    jerk_l = (ref(knots - h).a - ref(knots - 2 * h).a) / h
    jerk_r = (ref(knots + 2 * h).a - ref(knots + h).a) / h
    assert np.max(np.abs(jerk_l - jerk_r)) > 1e-3


def test_open_spline_holds_its_ends() -> None:
    ref = SplineRef(SQUARE, 1.0, loop=False)
    before, after = ref(-1.0), ref(ref.duration_s + 2.0)
    np.testing.assert_allclose(before.p, SQUARE[0])
    np.testing.assert_allclose(after.p, SQUARE[-1], atol=1e-9)
    assert not before.v.any() and not after.v.any() and not after.a.any()


def test_spline_rejects_bad_waypoints() -> None:
    with pytest.raises(ValueError, match="waypoints_enu_m"):
        SplineRef([[0, 0]], 1.0)
    with pytest.raises(ValueError, match="identical"):
        SplineRef([[0, 0], [1, 0], [1, 0], [2, 2]], 1.0)
    with pytest.raises(ValueError, match="speed_mps"):
        SplineRef(SQUARE, 0.0)


def test_uniform_time_scaling() -> None:
    base = CircleRef((0, 0), 1.0, 1.0)
    ts = TimeScaled(base, 4.0)
    t = np.linspace(0, 30, 31)
    np.testing.assert_allclose(ts(t).p, base(t / 4).p)
    np.testing.assert_allclose(ts(t).v, base(t / 4).v / 4)
    np.testing.assert_allclose(ts(t).a, base(t / 4).a / 16)
    assert ts.period_s == pytest.approx(8 * math.pi)


def test_reference_from_spec_builds_each_type_and_names_bad_keys() -> None:
    circle = reference_from_spec({"type": "circle", "center_enu_m": [1.58, 1.78], "radius_m": 1.0,
                                  "omega_radps": 0.2 * math.pi, "time_scale": 2.0})
    assert isinstance(circle, TimeScaled) and circle.period_s == pytest.approx(20.0)
    liss = reference_from_spec({"type": "lissajous", "center_enu_m": [2.2, 1.5], "amplitude_m": [1.8, 0.95],
                                "omega_radps": [0.23 * math.pi, 0.15 * math.pi], "phase_rad": [0, math.pi / 2]})
    np.testing.assert_allclose(liss(3.3).p, PAPER_LISSAJOUS(3.3).p)
    spline = reference_from_spec({"type": "spline", "waypoints_enu_m": SQUARE, "speed_mps": 0.5, "loop": False})
    assert isinstance(spline, SplineRef) and not spline.loop
    with pytest.raises(ValueError, match="reference.type"):
        reference_from_spec({"type": "figure8"})
    warped_spec = {"type": "lissajous", "center_enu_m": [2.2, 1.5], "amplitude_m": [1.8, 0.95],
                   "omega_radps": [0.23 * math.pi, 0.15 * math.pi], "phase_rad": [0, math.pi / 2], "time_warp": "limits"}
    with pytest.raises(ValueError, match="time_warp"):
        reference_from_spec(warped_spec)
    lim = VehicleLimits(v_min_mps=0.001, v_max_mps=0.2, accel_max_mps2=1.0, yaw_rate_max_radps=2.0)
    warped = reference_from_spec(warped_spec, kind="diffdrive", limits=lim)
    assert isinstance(warped, NonUniformTimeScaled)
    rep = check_feasibility(warped, "diffdrive", lim, dt_s=0.02)  # 50k samples over its ~1000 s period
    assert rep.ok, str(rep)
    # the warp slows only where needed: much shorter than the smallest feasible uniform scaling of the period
    uniform = check_feasibility(PAPER_LISSAJOUS, "diffdrive", lim).smallest_scale * 200.0
    assert warped.period_s < 0.5 * uniform
    with pytest.raises(ValueError, match="radius_m"):
        reference_from_spec({"type": "circle", "center_enu_m": [0, 0], "omega_radps": 1.0})


# ---- non-uniform time warp ------------------------------------------------------------------------


def test_warp_derivatives_path_and_rate_bound() -> None:
    base = SplineRef(SQUARE, 1.5, loop=True)
    warp = speed_limited_warp(base, "diffdrive", VehicleLimits(v_min_mps=0.05, v_max_mps=0.6, accel_max_mps2=0.5,
                                                               yaw_rate_max_radps=0.8))
    assert isinstance(warp, NonUniformTimeScaled) and warp.period_s is not None
    t = np.random.default_rng(4).uniform(0, 2 * warp.period_s, 50)
    _fd_check(warp, t, h=1e-4, tol=1e-6)
    sigma = warp.sigma(t)
    np.testing.assert_allclose(warp(t).p, base(sigma).p, atol=1e-12)  # same path, re-timed
    ratio = np.linalg.norm(warp(t).v, axis=1) / np.linalg.norm(base(sigma).v, axis=1)
    assert np.all(ratio <= 1.0 + 1e-6)  # sigma_dot <= 1: never faster than the base
    np.testing.assert_allclose(warp(warp.period_s + 1.0).p, warp(1.0).p, atol=1e-9)  # periodic


def test_warp_meets_limits_faster_than_any_uniform_scale() -> None:
    """A path with one tight turn: the warp slows down only there, so it is feasible and completes a lap sooner
    than the slowest-point-limited uniform scaling."""
    pts = [[0, 0], [4, 0], [4.3, 0.3], [4, 0.6], [0, 0.6], [-0.3, 0.3]]
    base = SplineRef(pts, 1.0, loop=True)
    lim = VehicleLimits(v_min_mps=0.05, v_max_mps=0.8, accel_max_mps2=1.0, yaw_rate_max_radps=1.0)
    uni = check_feasibility(base, "diffdrive", lim)
    assert not uni.ok and uni.smallest_scale is not None
    warp = speed_limited_warp(base, "diffdrive", lim)
    rep = check_feasibility(warp, "diffdrive", lim)
    assert rep.ok, str(rep)
    assert warp.period_s < uni.smallest_scale * base.period_s


def test_warp_aperiodic_holds_rate_outside_horizon() -> None:
    base = SplineRef(SQUARE, 1.0, loop=False)
    lim = VehicleLimits(v_min_mps=0.05, v_max_mps=0.5, accel_max_mps2=1.0, yaw_rate_max_radps=1.0)
    warp = speed_limited_warp(base, "diffdrive", lim, horizon_s=base.duration_s)
    t = np.linspace(-1.0, warp.duration_s + 1.0, 40)
    _fd_check(warp, t[1:-1], h=1e-4, tol=1e-6)
    assert warp.sigma(warp.duration_s) == pytest.approx(base.duration_s, rel=1e-9)
    rep = check_feasibility(warp, "diffdrive", lim, horizon_s=warp.duration_s * 0.999)
    assert rep.ok, str(rep)


# ---- feasibility of the paper's cases ---------------------------------------------------------------


def test_f1tenth_circle_is_feasible_with_the_expected_numbers() -> None:
    rep = check_feasibility(CircleRef((1.58, 1.78), 1.0, 0.2 * math.pi), "ackermann", F1TENTH)
    assert rep.ok and rep.feasible_by_uniform_scaling
    by = {c.name: c for c in rep.checks}
    assert by["speed v_max"].worst == pytest.approx(0.2 * math.pi, rel=1e-9)  # 0.628 m/s
    # quasi-static steering for a 1 m circle: sin(delta2) = l_r / R, delta3 = atan(tan(delta2) / kappa)
    kappa = 0.15875 / (0.15875 + 0.17145)
    d3 = math.atan(math.tan(math.asin(0.15875)) / kappa)
    assert by["steering angle |delta3|"].worst == pytest.approx(d3, rel=1e-6)
    assert by["steering angle |delta3|"].ok and d3 < 0.4
    # the v_min floor gives an UPPER bound on the time scale: slowing by more than 0.628/0.25 violates it
    assert by["speed v_min"].bound == "upper" and by["speed v_min"].scale == pytest.approx(0.2 * math.pi / 0.25)
    assert rep.scale_range[1] == pytest.approx(0.2 * math.pi / 0.25)


def test_tight_circle_fails_steering_whatever_the_time_scale() -> None:
    rep = check_feasibility(CircleRef((0, 0), 0.3, 1.0), "ackermann", F1TENTH)
    by = {c.name: c for c in rep.checks}
    assert not by["steering angle |delta3|"].ok and by["steering angle |delta3|"].bound == "invariant"
    assert rep.scale_range is None and "no time parametrisation" in str(rep)


def test_paper_lissajous_is_flagged_and_no_uniform_scale_fits() -> None:
    rep = check_feasibility(PAPER_LISSAJOUS, "diffdrive", TURTLEBOT)
    assert not rep.ok and rep.scale_range is None
    by = {c.name: c for c in rep.checks}
    t = np.linspace(0, 200, 400001)
    r = PAPER_LISSAJOUS(t)
    speed = np.linalg.norm(r.v, axis=1)
    assert by["speed v_max"].worst == pytest.approx(speed.max(), rel=1e-6)
    assert by["speed v_max"].worst == pytest.approx(1.38, abs=0.01)  # the hazard's number
    assert by["speed v_max"].scale == pytest.approx(speed.max() / 0.2, rel=1e-6)
    rate = np.abs(r.v[:, 0] * r.a[:, 1] - r.v[:, 1] * r.a[:, 0]) / speed**2
    assert by["turn rate (u2)"].worst >= rate.max() * (1 - 1e-6) and by["turn rate (u2)"].worst > 10 * 2.0
    assert by["speed v_min"].scale == pytest.approx(speed.min() / 0.01, rel=1e-3)
    # the conflict: v_max and the turn rate need time_scale >= 6.9 and >= 16, v_min needs <= 3
    assert by["speed v_min"].scale < by["speed v_max"].scale < by["turn rate (u2)"].scale
    text = str(rep)
    assert "INFEASIBLE" in text and "no single uniform time scale" in text
    # and the path's curvature exceeds yaw_rate_max / v_min: no re-timing at all fixes it with v_min = 0.01
    assert not by["curvature <= yaw_rate_max/v_min (any timing)"].ok


def test_scale_semantics_each_bound_is_tight() -> None:
    """Scaling by the reported bound satisfies the limit, 1% less does not (and the reverse for v_min)."""
    lim = VehicleLimits(v_min_mps=0.001, v_max_mps=0.2, accel_max_mps2=1.0, yaw_rate_max_radps=2.0)
    rep = check_feasibility(PAPER_LISSAJOUS, "diffdrive", lim)
    assert rep.scale_range is not None
    lo, hi = rep.scale_range
    by = {c.name: c for c in rep.checks}
    assert lo == pytest.approx(by["turn rate (u2)"].scale)
    assert check_feasibility(TimeScaled(PAPER_LISSAJOUS, lo * 1.001), "diffdrive", lim).ok
    assert not check_feasibility(TimeScaled(PAPER_LISSAJOUS, lo * 0.99), "diffdrive", lim).ok
    assert not check_feasibility(TimeScaled(PAPER_LISSAJOUS, hi * 1.01), "diffdrive", lim).ok
    # scales are absolute when the base time scale is passed
    rep7 = check_feasibility(TimeScaled(PAPER_LISSAJOUS, 7.0), "diffdrive", lim, base_time_scale=7.0)
    assert rep7.scale_range[0] == pytest.approx(lo, rel=1e-4)


def test_quadrotor_checks_per_axis_acceleration() -> None:
    rep = check_feasibility(CircleRef((0, 0), 1.0, 2.0), "quadrotor", VehicleLimits(v_max_mps=3.0, accel_max_mps2=2.0))
    by = {c.name: c for c in rep.checks}
    assert by["acceleration |a_x|,|a_y|"].worst == pytest.approx(4.0, rel=1e-6)
    assert by["acceleration |a_x|,|a_y|"].scale == pytest.approx(math.sqrt(2.0), rel=1e-6)
    assert "speed v_min" not in by


def test_refsample_is_frozen() -> None:
    s = RefSample(np.zeros(2), np.zeros(2), np.zeros(2))
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.p = np.ones(2)  # type: ignore[misc]
