"""SMC tests: the S_dot identity behind Eq. eqn: bounded_k, the nonsingular terminal surface, the gain bounds,
and closed-loop reaching of the boundary layer on the true models under a disturbance at the bound."""

from __future__ import annotations

import numpy as np
import pytest

from control.limits import VehicleLimits
from control.models import Ackermann, make_model
from control.reference import CircleRef, LissajousRef, RefSample
from control.smc import (SlidingModeController, SlidingSurface, SMCParams, gain_bounds, gain_lower_bound, sat)
from sim.physics import MatchedDisturbance, rk4_step
from tests.test_models import random_states

KINDS = ("quadrotor", "ackermann", "diffdrive")
F1TENTH = VehicleLimits(v_min_mps=0.25, v_max_mps=3.0, accel_max_mps2=3.0, steer_max_rad=0.4,
                        steer_rate_max_radps=3.0, yaw_rate_max_radps=2.0)
TURTLEBOT = VehicleLimits(v_min_mps=0.01, v_max_mps=0.2, accel_max_mps2=1.0, yaw_rate_max_radps=2.0)
SURFACES = (SMCParams(surface="linear", c=(1.5, 2.0), K=1.0, lambda_=0.05),
            SMCParams(surface="terminal", beta=1.3, p=5, q=3, epsilon_m=0.05, K=1.0, lambda_=0.05))


def surface_value(ctl: SlidingModeController, x: np.ndarray, r: RefSample) -> np.ndarray:
    e1, e2 = ctl.errors(x, r)
    return ctl.surface.value_and_slope(e1)[0] + e2


@pytest.mark.parametrize("params", SURFACES, ids=lambda p: p.surface)
@pytest.mark.parametrize("kind", KINDS)
def test_s_dot_identity_along_true_dynamics(kind: str, params: SMCParams) -> None:
    """Numerically, S_dot = -K sat(S / lambda) - h_v d for u = u_smc (the sign conventions of the law)."""
    model = make_model(kind)
    ctl = SlidingModeController(model, params)
    ref = LissajousRef((0.0, 0.0), (1.0, 0.7), (0.6, 0.9), (0.2, 1.0))
    rng = np.random.default_rng(7)
    x0 = random_states(kind, 50, rng)
    t0 = rng.uniform(0, 10, 50)
    d = rng.uniform(-0.2, 0.2, (50, 2))
    h = 1e-5
    # put the robot near the reference so both the cubic core and the power branch of the terminal surface appear
    r0 = ref(t0)
    x0[:, 0:2] = r0.p + rng.normal(0, 0.1, (50, 2))
    out = ctl(x0, r0)
    w = out.u + d
    S_plus = surface_value(ctl, rk4_step(model.native_dynamics, x0, w, h), ref(t0 + h))
    S_minus = surface_value(ctl, rk4_step(model.native_dynamics, x0, w, -h), ref(t0 - h))
    S_dot = (S_plus - S_minus) / (2 * h)
    expected = -params.K * sat(out.S / params.lambda_) - np.einsum("nij,nj->ni", model.h_v(x0), d)
    np.testing.assert_allclose(S_dot, expected, atol=2e-5)
    np.testing.assert_allclose(out.S, surface_value(ctl, x0, r0), atol=1e-14)


def test_terminal_surface_is_c1_odd_and_nonsingular() -> None:
    params = SMCParams(surface="terminal", beta=2.0, p=5, q=3, epsilon_m=0.05)
    surf = SlidingSurface(params)
    r = 3 / 5
    e = np.linspace(-1.0, 1.0, 200001)
    s, ds = surf.value_and_slope(e)
    np.testing.assert_allclose(s, -surf.value_and_slope(-e)[0], atol=1e-15)  # odd
    # outside the core it is exactly sig(beta e)^(q/p)
    out = np.abs(e) >= 0.05
    np.testing.assert_allclose(s[out], np.sign(e[out]) * np.abs(2.0 * e[out]) ** r, rtol=1e-12)
    # the slope is the derivative of the value (finite differences), continuous at |e| = epsilon
    fd = np.gradient(s, e)
    np.testing.assert_allclose(ds[1:-1], fd[1:-1], rtol=1e-3, atol=1e-3)
    below, above = surf.value_and_slope(np.array([0.05 - 1e-12, 0.05 + 1e-12]))
    assert abs(below[1] - below[0]) < 1e-9 and abs(above[1] - above[0]) < 1e-9
    # bounded slope, largest at 0, whereas the pure power's slope r beta^r |e|^(r-1) blows up at 0
    assert ds.max() == pytest.approx(surf.max_slope, rel=1e-9)
    assert surf.max_slope == pytest.approx(2.0**r * 0.05 ** (r - 1) * (3 - r) / 2, rel=1e-12)
    assert np.all(ds > 0)
    assert r * 2.0**r * 1e-9 ** (r - 1) > 100 * surf.max_slope


def test_terminal_manifold_equals_feng_ntsm_outside_the_core() -> None:
    """S = 0 <=> e2 = -s(e1), which outside the core is Feng et al.'s e1 + beta^-1 sig(e2)^(p/q) = 0."""
    beta, p, q = 1.7, 7, 5
    surf = SlidingSurface(SMCParams(surface="terminal", beta=beta, p=p, q=q, epsilon_m=0.02))
    e1 = np.concatenate([np.linspace(-2, -0.02, 50), np.linspace(0.02, 2, 50)])
    e2 = -surf.value_and_slope(e1)[0]
    np.testing.assert_allclose(e1 + np.sign(e2) * np.abs(e2) ** (p / q) / beta, 0.0, atol=1e-12)


def test_params_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="controller.K"):
        SMCParams(K=0.0)
    with pytest.raises(ValueError, match="controller.p"):
        SMCParams(surface="terminal", p=4, q=3)
    with pytest.raises(ValueError, match="controller.p"):
        SMCParams(surface="terminal", p=7, q=3)  # p/q > 2
    with pytest.raises(ValueError, match="controller.surface"):
        SMCParams(surface="quadratic")  # type: ignore[arg-type]
    assert SMCParams.from_spec({"surface": "terminal", "K": 0.3, "c": [1, 2], "unknown": 1}).K == 0.3


@pytest.mark.parametrize("params", SURFACES, ids=lambda p: p.surface)
@pytest.mark.parametrize("kind", KINDS)
def test_scalar_fast_path_equals_vectorised_law(kind: str, params: SMCParams) -> None:
    """One state goes through the plain-float path, a batch through the model's numpy functions: same law."""
    model = make_model(kind)
    ctl = SlidingModeController(model, params)
    rng = np.random.default_rng(3)
    x = random_states(kind, 40, rng)
    ref = CircleRef((0, 0), 1.0, 0.5)
    t = np.linspace(0, 3, 40)
    r = ref(t)
    x[:20, 0:2] = r.p[:20] + rng.normal(0, 0.02, (20, 2))  # errors inside the terminal core too
    batched = ctl(x, r)
    for i in range(40):
        single = ctl(x[i], ref(t[i]))
        for name in ("u", "S", "e1", "e2"):
            np.testing.assert_allclose(getattr(single, name), getattr(batched, name)[i], rtol=1e-12, atol=1e-12)


def test_gain_bounds_f1tenth_and_turtlebot_numbers() -> None:
    kappa = 0.15875 / (0.15875 + 0.17145)
    t2 = np.tan(0.4) ** 2
    g = 3.0 * kappa * (1 + t2) / (1 + kappa**2 * t2)
    b = gain_bounds(Ackermann(), F1TENTH, d_bar=0.2, eta=0.05)
    assert b.sigma_max == pytest.approx(g, rel=1e-12)
    assert b.remark == pytest.approx(np.sqrt(2) * g * 0.2 + 0.05, rel=1e-12)
    assert b.exact == pytest.approx(np.hypot(1, g) * 0.2 + 0.05, rel=1e-12)
    assert b.exact < b.remark
    assert b.satisfied(1.0) and b.satisfied(1.0, "exact")  # the paper's K = 1
    assert not b.satisfied(0.45) and b.satisfied(0.45, "exact")  # between the two bounds
    tb = gain_bounds(make_model("diffdrive"), TURTLEBOT, d_bar=0.1, eta=0.0)
    assert tb.sigma_max == 1.0 and tb.satisfied(0.3)  # the paper's K = 0.3 with sigma_max ~ 1
    assert gain_lower_bound(make_model("quadrotor"), F1TENTH, 0.2) == pytest.approx(np.sqrt(2) * 0.2)
    assert gain_lower_bound(make_model("quadrotor"), F1TENTH, 0.2, rule="exact") == pytest.approx(0.2)


def _closed_loop(kind: str, params: SMCParams, d_bar: float, duration_s: float, *, constant_d: np.ndarray | None = None,
                 control_hz: float = 200.0, physics_hz: float = 1000.0):
    """Run u_smc (ZOH) on the true native model with RK4; returns times, ||S||_inf, states."""
    model = make_model(kind)
    ctl = SlidingModeController(model, params)
    ref = CircleRef((0.0, 0.0), 1.0, 0.5)  # 0.5 m/s
    r0 = ref(0.0)
    # start off the reference: 0.3 m outside the circle, slower and turned away
    yaw = float(np.arctan2(r0.v[1], r0.v[0])) - 0.3
    x = model.state_from_pose(r0.p + np.array([0.3, 0.0]), yaw, 0.35, 0.0)
    dist = MatchedDisturbance(d_bar, seed=11)
    n_sub = int(physics_hz / control_hz)
    dt = 1.0 / physics_hz
    ts, S_inf, xs = [], [], []
    for k in range(int(duration_s * control_hz)):
        t = k / control_hz
        out = ctl(x, ref(t))
        ts.append(t)
        S_inf.append(float(np.max(np.abs(out.S))))
        xs.append(x.copy())
        for j in range(n_sub):
            d = constant_d if constant_d is not None else dist(t + j * dt)
            x = rk4_step(model.native_dynamics, x, out.u + d, dt)
    return np.array(ts), np.array(S_inf), np.array(xs), model


@pytest.mark.parametrize("params", SURFACES, ids=lambda p: p.surface)
@pytest.mark.parametrize("kind", KINDS)
def test_closed_loop_reaches_boundary_layer_under_disturbance_at_bound(kind: str, params: SMCParams) -> None:
    d_bar = 0.2
    ts, S_inf, xs, model = _closed_loop(kind, params, d_bar, 8.0)
    lam = params.lambda_
    assert S_inf[0] > 3 * lam  # a real reaching phase
    reached = np.nonzero(S_inf <= lam)[0]
    assert reached.size, "||S||_inf never reached the boundary layer"
    t_reach = ts[reached[0]]
    # finite-time bound: outside the layer |S_i| shrinks at >= K - sup||h_v d||_inf per second
    # (sup over the states actually visited, computed from them)
    hinf_visited = float(np.abs(model.h_v(xs)).sum(axis=2).max())
    rate = params.K - hinf_visited * d_bar
    assert rate > 0
    assert t_reach <= (S_inf[0] - lam) / rate + 0.05
    # and it stays there (up to the ZOH of the control period)
    assert S_inf[reached[0]:].max() <= 1.1 * lam


def test_gain_below_the_disturbance_does_not_reach() -> None:
    """The condition matters: with h_v = I and a constant d = d_bar above K, S drifts away."""
    params = SMCParams(surface="linear", c=(1.5, 1.5), K=0.15, lambda_=0.05)
    ts, S_inf, _, _ = _closed_loop("quadrotor", params, 0.2, 6.0, constant_d=np.array([0.2, -0.2]))
    assert S_inf[-1] > S_inf[0] and S_inf.min() > params.lambda_
    ok = SMCParams(surface="linear", c=(1.5, 1.5), K=0.4, lambda_=0.05)
    _, S_ok, _, _ = _closed_loop("quadrotor", ok, 0.2, 6.0, constant_d=np.array([0.2, -0.2]))
    assert S_ok[-1] <= ok.lambda_
