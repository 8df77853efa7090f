"""Model tests: the strict-feedback form (Eq. eqn: sys) of every model against its native dynamics,
h_v h_v^-1 = I, and the Lemma 3.1 singular-value bounds against numpy's SVD on random states."""

from __future__ import annotations

import numpy as np
import pytest

from control.limits import VehicleLimits
from control.models import Ackermann, DoubleIntegrator, Unicycle, make_model
from control.smc import h_inf_bound, sigma_max_bound
from sim.physics import rk4_step

RNG_SEED = 20240611
KINDS = ("quadrotor", "ackermann", "diffdrive")
LIMITS = VehicleLimits(v_min_mps=0.25, v_max_mps=3.0, accel_max_mps2=3.0, steer_max_rad=0.4,
                       steer_rate_max_radps=3.0, yaw_rate_max_radps=2.0)


def random_states(kind: str, n: int, rng: np.random.Generator, lim: VehicleLimits = LIMITS) -> np.ndarray:
    """Random native states inside the operating set (rovers: v in [v_min, v_max], |delta3| <= delta3_max)."""
    p = rng.uniform(-5, 5, (n, 2))
    if kind == "quadrotor":
        return np.concatenate([p, rng.uniform(-lim.v_max_mps, lim.v_max_mps, (n, 2))], 1)
    heading = rng.uniform(-np.pi, np.pi, (n, 1))
    v = rng.uniform(lim.v_min_mps, lim.v_max_mps, (n, 1))
    if kind == "diffdrive":
        return np.concatenate([p, heading, v], 1)
    d3 = rng.uniform(-lim.steer_max_rad, lim.steer_max_rad, (n, 1))
    return np.concatenate([p, heading, v, d3], 1)


@pytest.mark.parametrize("kind", KINDS)
def test_h_v_times_inverse_is_identity(kind: str) -> None:
    model = make_model(kind)
    x = random_states(kind, 500, np.random.default_rng(RNG_SEED))
    prod = np.einsum("nij,njk->nik", model.h_v(x), model.h_v_inv(x))
    np.testing.assert_allclose(prod, np.broadcast_to(np.eye(2), prod.shape), atol=1e-12)


@pytest.mark.parametrize("kind", KINDS)
def test_strict_feedback_form_matches_native_dynamics(kind: str) -> None:
    """d/dt upsilon along the TRUE native dynamics equals f_v + h_v (u + d) (Eq. eqn: sys), and p_dot = upsilon."""
    model = make_model(kind)
    rng = np.random.default_rng(RNG_SEED + 1)
    x = random_states(kind, 200, rng)
    w = rng.uniform(-2, 2, (200, 2))
    h = 1e-5
    xp = rk4_step(model.native_dynamics, x, w, h)
    xm = rk4_step(model.native_dynamics, x, w, -h)
    ups_dot = (model.velocity(xp) - model.velocity(xm)) / (2 * h)
    expected = model.f_v(x) + np.einsum("nij,nj->ni", model.h_v(x), w)
    np.testing.assert_allclose(ups_dot, expected, atol=1e-7)
    p_dot = (model.position(xp) - model.position(xm)) / (2 * h)
    np.testing.assert_allclose(p_dot, model.velocity(x), atol=1e-8)


def test_ackermann_singular_values_and_lemma_3_1_bounds() -> None:
    """sigma(h_v) = {1, |K(delta3) v|} and min{1, kappa v_min} <= sigma <= max{1, K(delta3_max) v_max} (Lemma 3.1)."""
    model = Ackermann(l_f_m=0.17145, l_r_m=0.15875)
    x = random_states("ackermann", 2000, np.random.default_rng(RNG_SEED + 2))
    sv = np.linalg.svd(model.h_v(x), compute_uv=False)  # (n, 2) descending
    kv = np.abs(model.steer_gain(x[:, 4]) * x[:, 3])
    np.testing.assert_allclose(np.sort(sv, axis=1), np.sort(np.stack([np.ones_like(kv), kv], 1), axis=1), atol=1e-12)
    lo, hi = model.sigma_bounds(LIMITS.v_min_mps, LIMITS.v_max_mps, LIMITS.steer_max_rad)
    assert sv.min() >= lo - 1e-12 and sv.max() <= hi + 1e-12
    # the bounds are attained at the corners of the operating set
    corner_hi = model.state_from_pose((0, 0), 0.3, LIMITS.v_max_mps, LIMITS.steer_max_rad)
    corner_lo = model.state_from_pose((0, 0), 0.3, LIMITS.v_min_mps, 0.0)
    assert np.linalg.svd(model.h_v(corner_hi), compute_uv=False)[0] == pytest.approx(hi, rel=1e-12)
    assert np.linalg.svd(model.h_v(corner_lo), compute_uv=False)[1] == pytest.approx(lo, rel=1e-12)


def test_f1tenth_lemma_value_is_1633_not_the_papers_168() -> None:
    kappa = 0.15875 / (0.15875 + 0.17145)
    t2 = np.tan(0.4) ** 2
    K_04 = kappa * (1 + t2) / (1 + kappa**2 * t2)  # the paper's script-K at delta3_max, computed independently
    hi = Ackermann().sigma_bounds(0.25, 3.0, 0.4)[1]
    assert hi == pytest.approx(3.0 * K_04, rel=1e-12)
    assert hi == pytest.approx(1.633, abs=5e-4)
    assert abs(hi - 1.68) > 0.04


def test_unicycle_and_double_integrator_singular_values() -> None:
    x = random_states("diffdrive", 1000, np.random.default_rng(RNG_SEED + 3))
    sv = np.linalg.svd(Unicycle().h_v(x), compute_uv=False)
    np.testing.assert_allclose(np.sort(sv, axis=1), np.sort(np.stack([np.ones(1000), np.abs(x[:, 3])], 1), axis=1),
                               atol=1e-12)
    lo, hi = Unicycle().sigma_bounds(LIMITS.v_min_mps, LIMITS.v_max_mps)
    assert sv.min() >= lo - 1e-12 and sv.max() <= hi + 1e-12
    xq = random_states("quadrotor", 10, np.random.default_rng(RNG_SEED + 4))
    np.testing.assert_allclose(np.linalg.svd(DoubleIntegrator().h_v(xq), compute_uv=False), 1.0)


@pytest.mark.parametrize("kind", KINDS)
def test_infinity_norm_bounds_against_random_states(kind: str) -> None:
    """max abs row sum of h_v <= sup ||h_v||_inf <= sqrt(2) sigma_max (the Remark's norm inequality), and the sup
    is approached by the sampled maximum (it is the tight value, not just a bound)."""
    model = make_model(kind)
    x = random_states(kind, 20000, np.random.default_rng(RNG_SEED + 5))
    rowsum = np.abs(model.h_v(x)).sum(axis=2).max(axis=1)
    sup = h_inf_bound(model, LIMITS)
    smax = sigma_max_bound(model, LIMITS)
    assert rowsum.max() <= sup + 1e-12
    assert sup <= np.sqrt(2.0) * smax + 1e-12
    sv = np.linalg.svd(model.h_v(x), compute_uv=False)[:, 0]
    assert np.all(rowsum <= np.sqrt(2.0) * sv + 1e-12)  # ||A||_inf <= sqrt(m) sigma_max(A), m = 2
    assert rowsum.max() >= 0.97 * sup
