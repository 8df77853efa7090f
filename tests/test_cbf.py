"""control.cbf: the C3BF (Eq. eqn:c3bf), its gradients and Lie derivatives, the recovery and soft barriers.

The Lie derivatives are checked against central finite differences of h along the TRUE motion: the native
model of each vehicle (control.models.native_dynamics, RK4) and a scripted obstacle (sim.scripted),
not against the formulas they were derived from.
"""

from __future__ import annotations

import numpy as np
import pytest

from control.cbf import (
    DEFAULT_VELOCITY_EPS_MPS,
    ObstacleSet,
    N_ROW_COLS,
    c3bf_constraints,
    c3bf_terms,
    c3bf_value,
    distance_hocbf_constraints,
    held_steer_rad,
    obstacle_rows,
    soft_barrier_names,
    soft_barrier_rows,
)
from control.models import make_model
from sim.physics import rk4_step
from sim.scripted import Circle, ConstantVelocity

KINDS = ("quadrotor", "diffdrive", "ackermann")
EPS = DEFAULT_VELOCITY_EPS_MPS
DT_FD = 1e-5


def _random_state(model, rng: np.random.Generator) -> np.ndarray:
    """A native state in the operating set (rovers: v > 0, |delta3| < 0.4)."""
    p = rng.uniform(-2.0, 2.0, 2)
    return model.state_from_pose(p, rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 2.0), rng.uniform(-0.35, 0.35))


def _random_motion(rng: np.random.Generator, robot_p: np.ndarray):
    """A scripted obstacle 1.5-4 m away: constant velocity or circular (Assumption ass:obstacle_motion)."""
    rel = rng.uniform(1.5, 4.0) * np.array([np.cos(th := rng.uniform(0, 2 * np.pi)), np.sin(th)])
    if rng.random() < 0.5:
        return ConstantVelocity(tuple(robot_p + rel), tuple(rng.uniform(-1.0, 1.0, 2)))
    R = rng.uniform(0.3, 1.5)
    th0 = rng.uniform(0, 2 * np.pi)
    centre = robot_p + rel - R * np.array([np.cos(th0), np.sin(th0)])
    return Circle(tuple(centre), R, rng.choice([-1, 1]) * rng.uniform(0.2, 1.0), th0)


def _h_along(model, x0, w, motion, r, t_s: float) -> float:
    """h(a(t), b(t)) with the robot moved by its native dynamics under w = u + d, the obstacle scripted."""
    x = rk4_step(model.native_dynamics, x0, w, t_s) if t_s else x0
    po, vo, _ = motion.state(t_s)
    return float(c3bf_value(po - model.position(x), vo - model.velocity(x), r))


def _obs_at(motion, radius: float) -> ObstacleSet:
    po, vo, ao = motion.state(0.0)
    return ObstacleSet(po[None], vo[None], ao[None], np.array([radius]))


# ---------------------------------------------------------------------------------------------- value


def test_value_matches_the_paper_formula_and_smoothing_is_conservative():
    rng = np.random.default_rng(1)
    for _ in range(200):
        a = rng.uniform(-3, 3, 2)
        b = rng.uniform(-2, 2, 2)
        r = rng.uniform(0.1, 0.9) * np.linalg.norm(a)
        na, nb = np.linalg.norm(a), np.linalg.norm(b)
        cos_phi = np.sqrt(na**2 - r**2) / na
        exact = a @ b + na * nb * cos_phi  # Eq. eqn:c3bf as written
        assert c3bf_value(a, b, r, velocity_eps_mps=0.0) == pytest.approx(exact, rel=1e-12, abs=1e-12)
        smooth = float(c3bf_value(a, b, r))
        assert smooth <= exact + 1e-15  # h_eps <= h: the smoothed safe set is inside the paper's
        assert exact - smooth <= EPS * np.sqrt(na**2 - r**2) + 1e-15


def test_value_inside_the_disk_is_minus_infinity_and_sign_follows_the_cone():
    assert c3bf_value([0.5, 0.0], [1.0, 0.0], 0.6) == -np.inf
    # obstacle ahead at 2 m, robot driving straight at it: relative velocity inside the cone
    assert c3bf_value([2.0, 0.0], [-1.0, 0.0], 0.5) < 0
    # same geometry, robot moving away or passing wide: outside the cone
    assert c3bf_value([2.0, 0.0], [1.0, 0.0], 0.5) > 0
    assert c3bf_value([2.0, 0.0], [-1.0, 1.0], 0.5) > 0


# ---------------------------------------------------------------------------------------------- gradients


def test_gradients_match_finite_differences():
    rng = np.random.default_rng(2)
    h_fd = 1e-6
    for _ in range(100):
        p = rng.uniform(-1, 1, 2)
        ups = rng.uniform(-1.5, 1.5, 2)
        obs = ObstacleSet((p + rng.uniform(1.0, 3.0, 2) * rng.choice([-1, 1], 2))[None], rng.uniform(-1, 1, (1, 2)),
                          np.zeros((1, 2)), np.array([rng.uniform(0.1, 0.6)]))
        t = c3bf_terms(p, ups, np.zeros(2), np.eye(2), obs, 0.1)
        a, b, r = t.a[0], t.b[0], obs.radius_m[0] + 0.1
        for i in range(2):
            e = np.zeros(2)
            e[i] = h_fd
            dda = (c3bf_value(a + e, b, r) - c3bf_value(a - e, b, r)) / (2 * h_fd)
            ddb = (c3bf_value(a, b + e, r) - c3bf_value(a, b - e, r)) / (2 * h_fd)
            assert t.dh_da[0, i] == pytest.approx(dda, rel=1e-6, abs=1e-7)
            assert t.dh_db[0, i] == pytest.approx(ddb, rel=1e-6, abs=1e-7)


def test_gradient_is_finite_at_zero_relative_velocity():
    # robot moving exactly with the obstacle: ||b|| = 0, where d||b||/db does not exist
    obs = ObstacleSet(np.array([[2.0, 0.0]]), np.array([[0.5, 0.2]]), np.zeros((1, 2)), np.array([0.3]))
    t = c3bf_terms([0.0, 0.0], [0.5, 0.2], np.zeros(2), np.eye(2), obs, 0.1)
    assert t.h[0] == pytest.approx(0.0, abs=1e-15)
    assert np.all(np.isfinite(t.dh_da)) and np.all(np.isfinite(t.dh_db)) and np.all(np.isfinite(t.lg))
    # and L_g h keeps authority: -(a) h_v != 0
    assert np.linalg.norm(t.lg) > 1.0


# ---------------------------------------------------------------------------------------------- Lie derivatives


@pytest.mark.parametrize("kind", KINDS)
def test_lie_derivatives_match_h_dot_along_the_true_motion(kind):
    """h_dot (finite difference along native dynamics + scripted obstacle) = L_f h + L_t h + L_g h w."""
    model = make_model(kind)
    rng = np.random.default_rng({"quadrotor": 3, "diffdrive": 4, "ackermann": 5}[kind])
    checked = 0
    for _ in range(60):
        x0 = _random_state(model, rng)
        motion = _random_motion(rng, model.position(x0))
        w = rng.uniform(-2.0, 2.0, 2)  # total matched input u + d
        radius, robot_r = rng.uniform(0.1, 0.5), 0.15
        r = radius + robot_r
        t = c3bf_terms(model.position(x0), model.velocity(x0), model.f_v(x0), model.h_v(x0),
                       _obs_at(motion, radius), robot_r)
        if t.inside[0]:
            continue
        hdot_fd = (_h_along(model, x0, w, motion, r, DT_FD) - _h_along(model, x0, w, motion, r, -DT_FD)) / (2 * DT_FD)
        hdot = t.lf[0] + t.lt[0] + t.lg[0] @ w
        assert hdot == pytest.approx(hdot_fd, rel=1e-6, abs=1e-6), (kind, x0, motion)
        checked += 1
    assert checked >= 50


@pytest.mark.parametrize("kind", KINDS)
def test_the_literal_reading_of_the_paper_misses_the_obstacle_velocity(kind):
    """Hazard 1: L_f h over x = [p, upsilon] with the obstacle fixed drops dh/da . v_obs."""
    model = make_model(kind)
    rng = np.random.default_rng(6)
    big_miss = 0
    for _ in range(40):
        x0 = _random_state(model, rng)
        p0 = model.position(x0)
        motion = ConstantVelocity(tuple(p0 + rng.uniform(1.5, 3.0, 2)), tuple(rng.uniform(-1.0, 1.0, 2)))
        w = rng.uniform(-1.0, 1.0, 2)
        t = c3bf_terms(p0, model.velocity(x0), model.f_v(x0), model.h_v(x0), _obs_at(motion, 0.3), 0.1)
        hdot_fd = (_h_along(model, x0, w, motion, 0.4, DT_FD) - _h_along(model, x0, w, motion, 0.4, -DT_FD)) / (2 * DT_FD)
        lf_literal = -t.dh_da[0] @ model.velocity(x0) - t.dh_db[0] @ model.f_v(x0)
        miss = hdot_fd - (lf_literal + t.lt[0] + t.lg[0] @ w)
        v_obs = np.asarray(motion.v_enu_mps)
        assert miss == pytest.approx(t.dh_da[0] @ v_obs, rel=1e-5, abs=1e-6)
        big_miss += abs(miss) > 0.05
    assert big_miss >= 30


def test_obstacle_acceleration_term_is_needed_for_circular_obstacles():
    model = make_model("quadrotor")
    motion = Circle((3.0, 0.0), 1.0, 0.8, 0.3)
    x0 = np.array([0.0, 0.0, 0.7, 0.1])
    w = np.array([0.2, -0.1])
    obs = _obs_at(motion, 0.3)
    t = c3bf_terms(model.position(x0), model.velocity(x0), model.f_v(x0), model.h_v(x0), obs, 0.1)
    hdot_fd = (_h_along(model, x0, w, motion, 0.4, DT_FD) - _h_along(model, x0, w, motion, 0.4, -DT_FD)) / (2 * DT_FD)
    assert t.lf[0] + t.lt[0] + t.lg[0] @ w == pytest.approx(hdot_fd, rel=1e-6)
    assert abs(t.lt[0]) > 0.05  # and without L_t h the derivative would be off by that much
    np.testing.assert_allclose(obs.a[0], -0.8**2 * (obs.p[0] - np.array([3.0, 0.0])))


# ---------------------------------------------------------------------------------------------- rows


def _random_set(rng, n, p0):
    return ObstacleSet(p0 + rng.uniform(-4, 4, (n, 2)), rng.uniform(-1, 1, (n, 2)), rng.uniform(-0.5, 0.5, (n, 2)),
                       rng.uniform(0.05, 0.5, n))


def _kernel_rows(model, x, obs, r_true, r_enf, gamma, d_bar, k1=2.0, k2=2.0):
    from control.kinematics import kinematics_of

    out = np.empty((len(obs), N_ROW_COLS))
    obstacle_rows(np.array(kinematics_of(model)(x)), obs.pva, obs.radius_m, r_true, r_enf, gamma, d_bar, EPS, k1, k2,
                  out)
    return out


@pytest.mark.parametrize("kind", KINDS)
def test_the_filters_compiled_rows_equal_the_reference_terms(kind):
    """control.cbf.obstacle_rows (the one formula the filter uses) against c3bf_terms / c3bf_value /
    distance_hocbf_constraints (checked against finite differences above and below): the true disk's h and
    clearance, and the enforced disk's C3BF row, h, inside flag and distance recovery row."""
    model = make_model(kind)
    rng = np.random.default_rng(7)
    gamma, d_bar, R, margin, k1, k2 = 1.7, 0.2, 0.15, 0.05, 1.5, 2.5
    inside_seen = 0
    for _ in range(30):
        x = _random_state(model, rng)
        p, ups, fv, hv = model.position(x), model.velocity(x), model.f_v(x), model.h_v(x)
        obs = _random_set(rng, int(rng.integers(1, 12)), p)
        if rng.random() < 0.3:  # one obstacle on top of the robot: inside the enforced disk
            pva = obs.pva.copy()
            pva[0, 0] = p + 0.01
            obs = ObstacleSet.from_packed(pva, obs.radius_m)
        out = _kernel_rows(model, x, obs, R, R + margin, gamma, d_bar, k1, k2)
        t = c3bf_terms(p, ups, fv, hv, obs, R + margin)
        ref_b = -t.lf - t.lt - gamma * t.h + np.abs(t.lg).sum(1) * d_bar
        ok = ~t.inside
        inside_seen += int(t.inside.sum())
        np.testing.assert_array_equal(out[:, 4] != 0.0, t.inside)
        np.testing.assert_allclose(out[:, 6:8], t.lg, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out[ok, 8], ref_b[ok], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(out[ok, 5], t.h[ok], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out[:, 2], np.linalg.norm(t.a, axis=1), rtol=1e-14)
        np.testing.assert_allclose(out[:, 3], np.einsum("ij,ij->i", t.a, t.b), rtol=1e-12, atol=1e-12)
        h_true = c3bf_value(obs.p - p, obs.v - ups, obs.radius_m + R)
        np.testing.assert_array_equal(np.isinf(out[:, 0]), np.isinf(h_true))
        fin = np.isfinite(h_true)
        np.testing.assert_allclose(out[fin, 0], h_true[fin], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out[:, 1], np.linalg.norm(t.a, axis=1) - obs.radius_m - R, atol=1e-14)
        Ad, bd, _ = distance_hocbf_constraints(p, ups, fv, hv, obs, R + margin, k1, k2, d_bar)
        np.testing.assert_allclose(out[:, 9:11], Ad, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(out[:, 11], bd, rtol=1e-10, atol=1e-10)
        A, b, h = c3bf_constraints(p, ups, fv, hv, obs, R + margin, gamma, d_bar)
        assert np.all(np.isinf(b[t.inside])) and np.all(h[t.inside] == -np.inf)
    assert inside_seen > 0


def test_robust_margin_is_exactly_what_the_worst_disturbance_takes():
    """Hazard 2: with u on the row boundary, the worst d = -d_bar sign(L_g h) gives h_dot + gamma h = 0
    with the margin, and < 0 without it."""
    model = make_model("ackermann")
    rng = np.random.default_rng(8)
    gamma, d_bar = 1.0, 0.2
    for _ in range(30):
        x = _random_state(model, rng)
        motion = _random_motion(rng, model.position(x))
        obs = _obs_at(motion, 0.3)
        args = (model.position(x), model.velocity(x), model.f_v(x), model.h_v(x), obs, 0.1)
        A, b, h = c3bf_constraints(*args, gamma, d_bar)
        A0, b0, _ = c3bf_constraints(*args, gamma, 0.0)
        d_worst = -d_bar * np.sign(A[0])
        for row_b, sign in ((b[0], 0.0), (b0[0], -1.0)):
            u = row_b * A[0] / (A[0] @ A[0])  # A u = b: the constraint is active
            w = u + d_worst
            hdot = (_h_along(model, x, w, motion, 0.4, DT_FD) - _h_along(model, x, w, motion, 0.4, -DT_FD)) / (2 * DT_FD)
            slack = hdot + gamma * h[0]
            if sign == 0.0:
                assert slack == pytest.approx(0.0, abs=1e-6)
            else:
                assert slack == pytest.approx(-np.abs(A[0]).sum() * d_bar, rel=1e-5, abs=1e-6)
                assert slack < -1e-3


@pytest.mark.parametrize("kind", KINDS)
def test_distance_recovery_rows_are_the_second_order_condition(kind):
    """A w - b = h_d_ddot + (k1 + k2) h_d_dot + k1 k2 h_d - ||L_g h_d||_1 d_bar, h_d_ddot by finite differences."""
    model = make_model(kind)
    rng = np.random.default_rng(9)
    k1, k2, d_bar = 1.5, 2.5, 0.1
    for _ in range(20):
        x0 = _random_state(model, rng)
        motion = _random_motion(rng, model.position(x0))
        w = rng.uniform(-1.5, 1.5, 2)
        obs = _obs_at(motion, 0.3)
        A, b, hd = distance_hocbf_constraints(model.position(x0), model.velocity(x0), model.f_v(x0), model.h_v(x0),
                                              obs, 0.1, k1, k2, d_bar)

        def hd_dot(t_s):
            x = rk4_step(model.native_dynamics, x0, w, t_s) if t_s else x0
            po, vo, _ = motion.state(t_s)
            return 2.0 * (po - model.position(x)) @ (vo - model.velocity(x))

        dd = 1e-4
        hdd = (hd_dot(dd) - hd_dot(-dd)) / (2 * dd)
        lhs = A[0] @ w - b[0]
        rhs = hdd + (k1 + k2) * hd_dot(0.0) + k1 * k2 * hd[0] - np.abs(A[0]).sum() * d_bar
        assert lhs == pytest.approx(rhs, rel=1e-5, abs=1e-5)


# ---------------------------------------------------------------------------------------------- soft barriers


def _soft_h(kind, name, model, x, v_min, v_max, steer_max):
    if kind == "quadrotor":
        u = model.velocity(x)
        return v_max**2 - u @ u
    v = model.speed(x)
    if name == "v_min":
        return v - v_min
    if name == "v_max":
        return v_max - v
    return steer_max**2 - x[4] ** 2


@pytest.mark.parametrize("kind", KINDS)
def test_soft_barrier_rows_match_the_true_motion(kind):
    """A w - b = h_dot + gamma h - ||L_g h||_1 d_bar for every soft barrier, h_dot by finite differences."""
    model = make_model(kind)
    rng = np.random.default_rng(10)
    v_min, v_max, steer_max, gamma, d_bar = 0.25, 3.0, 0.4, 2.0, 0.2
    names = soft_barrier_names(kind, v_min, v_max, steer_max)
    assert names == {"quadrotor": ("v_max",), "diffdrive": ("v_min", "v_max"),
                     "ackermann": ("v_min", "v_max", "steer")}[kind]
    for _ in range(20):
        x = _random_state(model, rng)
        w = rng.uniform(-2, 2, 2)
        rows = soft_barrier_rows(kind, names, x, model.velocity(x), model.f_v(x), model.h_v(x), v_min, v_max,
                                 steer_max, gamma, d_bar)
        for i, name in enumerate(names):
            hp = _soft_h(kind, name, model, rk4_step(model.native_dynamics, x, w, DT_FD), v_min, v_max, steer_max)
            hm = _soft_h(kind, name, model, rk4_step(model.native_dynamics, x, w, -DT_FD), v_min, v_max, steer_max)
            h0 = _soft_h(kind, name, model, x, v_min, v_max, steer_max)
            assert rows.h[i] == pytest.approx(h0, abs=1e-12)
            expect = (hp - hm) / (2 * DT_FD) + gamma * h0 - np.abs(rows.A[i]).sum() * d_bar
            assert rows.A[i] @ w - rows.b[i] == pytest.approx(expect, rel=1e-6, abs=1e-6), (kind, name)
    if kind != "quadrotor":  # L_g of v is [1, 0] for both rovers (native v_dot = u1 + d1)
        rows = soft_barrier_rows(kind, names, x, model.velocity(x), model.f_v(x), model.h_v(x), v_min, v_max,
                                 steer_max, gamma, d_bar)
        np.testing.assert_array_equal(rows.A[0], [1.0, 0.0])


def test_symmetric_speed_floor_pushes_a_reversing_rover_further_back():
    """Hazard 4: the paper's h = v^2 - v_min^2 has L_g = [2v, 0]: zero authority at v = 0 and, for v < 0,
    its row asks for u1 < 0 (more reversing). The signed barrier asks for u1 > 0 in both cases."""
    model = make_model("diffdrive")
    names = ("v_min",)
    for v in (0.0, -0.1):
        x = np.array([0.0, 0.0, 0.0, v])
        sym = soft_barrier_rows("diffdrive", names, x, model.velocity(x), model.f_v(x), model.h_v(x), 0.25, 1.0,
                                0.4, 1.0, 0.1, speed_floor="paper_symmetric")
        sig = soft_barrier_rows("diffdrive", names, x, model.velocity(x), model.f_v(x), model.h_v(x), 0.25, 1.0,
                                0.4, 1.0, 0.1)
        assert sig.A[0, 0] == 1.0 and sig.b[0] > 0  # u1 >= positive: accelerate forward
        assert sym.A[0, 0] == pytest.approx(2 * v)
        if v < 0:  # 2 v u1 >= b > 0 needs u1 < 0
            assert sym.b[0] > 0 and sym.A[0, 0] < 0


# ---------------------------------------------------------------------------------------------- ObstacleSet


def test_obstacle_set_validation_names_the_field():
    z = np.zeros((2, 2))
    with pytest.raises(ValueError, match=r"ObstacleSet.v must have shape \(2, 2\)"):
        ObstacleSet(z, np.zeros((3, 2)), z, np.ones(2))
    with pytest.raises(ValueError, match=r"ObstacleSet.p must have shape \(N, 2\)"):
        ObstacleSet(np.zeros(2), z, z, np.ones(2))
    with pytest.raises(ValueError, match="ObstacleSet.a contains a non-finite"):
        ObstacleSet(z, z, np.array([[0.0, np.nan], [0, 0]]), np.ones(2))
    with pytest.raises(ValueError, match="radius_m"):
        ObstacleSet(z, z, z, np.array([0.1, -0.2]))
    with pytest.raises(ValueError, match="radius_m"):
        ObstacleSet(z, z, z, np.ones(3))
    with pytest.raises(ValueError, match="pva"):
        ObstacleSet.from_packed(np.zeros((2, 2, 2)), np.ones(2))


def test_obstacle_set_constructors_agree():
    class Est:
        def __init__(self, k):
            self.p, self.v, self.a, self.radius_m = np.array([k, 1.0]), np.array([0.1, k]), np.array([0.0, -k]), 0.2 + k

    est = [Est(0.0), Est(1.0), Est(2.0)]
    a = ObstacleSet.from_estimates(est)
    b = ObstacleSet(np.array([e.p for e in est]), np.array([e.v for e in est]), np.array([e.a for e in est]),
                    np.array([e.radius_m for e in est]))
    c = ObstacleSet.from_packed(np.stack([b.p, b.v, b.a], axis=1), b.radius_m)
    for o in (a, c):
        np.testing.assert_array_equal(o.pva, b.pva)
        np.testing.assert_array_equal(o.radius_m, b.radius_m)
    assert len(a) == 3 and len(ObstacleSet.empty()) == 0 and len(ObstacleSet.from_estimates([])) == 0
    np.testing.assert_array_equal(a.v[1], [0.1, 1.0])


@pytest.mark.parametrize("rate", [0.0, 0.25, 1.0])
@pytest.mark.parametrize("d_bar", [0.0, 0.2])
def test_held_steer_angle_is_where_the_steering_row_stops_admitting_that_rate(rate, d_bar):
    """control.cbf.held_steer_rad: at that |delta3| the robust soft steering row admits turning further out at
    `rate` with zero slack (A u >= b holds with equality), just beyond it no longer; 0.312 rad of 0.4 at rate 0."""
    model = make_model("ackermann")
    steer_max, gamma = 0.4, 2.0
    names = soft_barrier_names("ackermann", 0.25, 3.0, steer_max)
    i = names.index("steer")
    d = held_steer_rad(steer_max, gamma, d_bar, rate)
    assert 0.0 < d <= steer_max
    for sign in (1.0, -1.0):
        for delta3, admits in ((d - 1e-4, True), (d + 1e-4, False)):
            x = model.state_from_pose(np.zeros(2), 0.3, 1.0, sign * delta3)
            rows = soft_barrier_rows("ackermann", names, x, model.velocity(x), model.f_v(x), model.h_v(x), 0.25, 3.0,
                                     steer_max, gamma, d_bar)
            u = np.array([0.0, sign * rate])
            assert bool(rows.A[i] @ u >= rows.b[i]) is admits, (sign, delta3, rows.A[i] @ u, rows.b[i])
    if rate == 0.0:
        assert held_steer_rad(steer_max, gamma, d_bar) == (pytest.approx(0.31231, abs=1e-5) if d_bar else steer_max)
    with pytest.raises(ValueError, match="gamma_soft"):
        held_steer_rad(steer_max, 0.0, d_bar)
