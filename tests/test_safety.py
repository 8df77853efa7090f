"""control.safety: the C3BF-QP safety filter (Eq. eq:main_qp_tv) with the real ProxSuite solver.

References are independent of the filter: the QP is rebuilt from the public control.cbf functions and
solved by cvxpy + Clarabel (an interior-point solver) or by exhaustive active-set enumeration.
"""

from __future__ import annotations

import itertools
import math

import cvxpy as cp
import numpy as np
import pytest

from control.cbf import (
    DEFAULT_VELOCITY_EPS_MPS,
    INSIDE_TOL_M,
    ObstacleSet,
    c3bf_constraints,
    c3bf_terms,
    c3bf_value,
    distance_hocbf_constraints,
    soft_barrier_names,
    soft_barrier_rows,
)
from control.limits import VehicleLimits
from control.models import make_model
from control.safety import InputBox, SafetyFilter, SafetyParams
from sim.physics import rk4_step

KINDS = ("quadrotor", "diffdrive", "ackermann")
LIMITS = {
    "quadrotor": VehicleLimits(v_min_mps=0.0, v_max_mps=2.5, accel_max_mps2=3.0),
    "diffdrive": VehicleLimits(v_min_mps=0.1, v_max_mps=1.5, accel_max_mps2=2.0, yaw_rate_max_radps=2.5),
    "ackermann": VehicleLimits(v_min_mps=0.25, v_max_mps=3.0, accel_max_mps2=3.0, steer_max_rad=0.4,
                               steer_rate_max_radps=3.0),
}
ROBOT_R = 0.15


def _filter(kind: str, **kw) -> SafetyFilter:
    """A filter of the QP itself: the backup-maneuver check (control.backup, which may replace u* by a
    backup input) is off unless asked for; it has its own tests below."""
    lim = LIMITS[kind]
    params = SafetyParams(**{"d_bar": 0.1, "backup_horizon_s": 0.0, **kw})
    return SafetyFilter(make_model(kind), InputBox.from_limits(lim, kind), params, ROBOT_R, lim)


def _state(model, rng):
    return model.state_from_pose(rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 2.0),
                                 rng.uniform(-0.35, 0.35))


def _obstacles(rng, n, p0, min_clear=0.3):
    """n obstacles at least min_clear from the robot's (inflated) disk."""
    ps = []
    while len(ps) < n:
        q = p0 + rng.uniform(-3.5, 3.5, 2)
        if np.linalg.norm(q - p0) > 0.5 + ROBOT_R + 0.05 + min_clear:
            ps.append(q)
    ps = np.array(ps).reshape(n, 2)
    return ObstacleSet(ps, rng.uniform(-1, 1, (n, 2)), rng.uniform(-0.4, 0.4, (n, 2)), rng.uniform(0.05, 0.5, n))


def _reference_rows(f: SafetyFilter, x, obs):
    """The QP rows rebuilt from control.cbf (activation 'always', recovery 'c3bf', outside the disks)."""
    m, prm, lim = f.model, f.params, f.limits
    p, ups, fv, hv = m.position(x), m.velocity(x), m.f_v(x), m.h_v(x)
    if len(obs):  # from the terms (tested against finite differences), not from the filter's fast rows
        t = c3bf_terms(p, ups, fv, hv, obs, ROBOT_R + prm.margin_m)
        A, b = t.lg, -t.lf - t.lt - prm.gamma * t.h + np.abs(t.lg).sum(axis=1) * prm.d_bar
    else:
        A, b = np.zeros((0, 2)), np.zeros(0)
    names = soft_barrier_names(f.kind, lim.v_min_mps, lim.v_max_mps, lim.steer_max_rad)
    s = soft_barrier_rows(f.kind, names, x, ups, fv, hv, lim.v_min_mps, lim.v_max_mps, lim.steer_max_rad,
                          prm.gamma_soft, prm.d_bar, prm.speed_floor)
    return A, b, s


def _reference_cvxpy(f: SafetyFilter, x, u_nom, obs):
    A, b, s = _reference_rows(f, x, obs)
    u = cp.Variable(2)
    box = f.tick_box(x)  # U at this state (the rovers' hard state limits, control.state_limits)
    cons = [u >= box.lower, u <= box.upper]
    if len(b):
        cons.append(A @ u >= b)
    obj = cp.sum_squares(u - u_nom)
    if len(s.names):
        d = cp.Variable(len(s.names))
        cons += [s.A @ u + d >= s.b, d >= 0]
        obj = obj + f.params.rho * cp.sum_squares(d)
    prob = cp.Problem(cp.Minimize(obj), cons)
    try:
        prob.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, max_iter=200)
    except cp.error.SolverError:
        return "error", None
    return prob.status, (None if u.value is None else np.asarray(u.value))


def _reference_enumeration(f: SafetyFilter, x, u_nom, obs):
    """Exact solution by enumerating active sets: min 1/2 z'Hz + g'z s.t. G z >= h (all rows incl. the box)."""
    A, b, s = _reference_rows(f, x, obs)
    box = f.tick_box(x)
    ns = len(s.names)
    n = 2 + ns
    H = np.diag([2.0, 2.0] + [2.0 * f.params.rho] * ns)
    g = np.concatenate([-2.0 * np.asarray(u_nom), np.zeros(ns)])
    rows = [np.concatenate([a, np.zeros(ns)]) for a in A] + [np.concatenate([s.A[i], np.eye(ns)[i]]) for i in range(ns)]
    rhs = list(b) + list(s.b)
    for i in range(2):
        e = np.zeros(n)
        e[i] = 1.0
        rows += [e, -e]
        rhs += [box.lower[i], -box.upper[i]]
    for i in range(ns):
        e = np.zeros(n)
        e[2 + i] = 1.0
        rows.append(e)
        rhs.append(0.0)
    G, hv = np.array(rows), np.array(rhs)
    best = None
    for k in range(n + 1):
        for S in itertools.combinations(range(len(hv)), k):
            S = list(S)
            K = np.zeros((n + k, n + k))
            K[:n, :n] = H
            K[:n, n:] = -G[S].T
            K[n:, :n] = G[S]
            try:
                sol = np.linalg.solve(K, np.concatenate([-g, hv[S]]))
            except np.linalg.LinAlgError:
                continue
            z, lam = sol[:n], sol[n:]
            if np.all(lam >= -1e-9) and np.all(G @ z >= hv - 1e-9):
                val = 0.5 * z @ H @ z + g @ z
                if best is None or val < best[0] - 1e-12:
                    best = (val, z)
    return None if best is None else best[1][:2]


# ---------------------------------------------------------------------------------------------- kinematics


@pytest.mark.parametrize("kind", KINDS)
def test_scalar_kinematics_equal_the_models(kind):
    f = _filter(kind)
    m = f.model
    rng = np.random.default_rng(20)
    for _ in range(50):
        x = _state(m, rng)
        px, py, vx, vy, fx, fy, h00, h01, h10, h11, v, d3 = f._kin(x)
        np.testing.assert_allclose([px, py], m.position(x), atol=1e-14)
        np.testing.assert_allclose([vx, vy], m.velocity(x), atol=1e-13)
        np.testing.assert_allclose([fx, fy], m.f_v(x), atol=1e-13)
        np.testing.assert_allclose([[h00, h01], [h10, h11]], m.h_v(x), atol=1e-13)
        assert v == pytest.approx(float(m.speed(x)))


# ---------------------------------------------------------------------------------------------- QP vs reference


def test_qp_solution_equals_independent_reference_on_random_instances():
    """>= 100 random instances over the three vehicles, 0-7 obstacles (both row paths), disturbance
    margins and soft barriers: ProxSuite's u equals Clarabel's within 1e-6. One filter per vehicle is
    reused across the unrelated instances, so the warm start is exercised on hard jumps too."""
    rng = np.random.default_rng(21)
    filters = {k: _filter(k, activation="always", recovery="c3bf", d_bar=0.15, max_obstacles=8, rho=50.0)
               for k in KINDS}
    compared = agree_infeasible = 0
    worst = 0.0
    for trial in range(170):
        kind = KINDS[trial % 3]
        f = filters[kind]
        x = _state(f.model, rng)
        obs = _obstacles(rng, int(rng.integers(0, 8)), f.model.position(x))
        u_nom = rng.uniform(-4, 4, 2)
        res = f.filter(x, u_nom, obs)
        box = f.tick_box(x)
        assert np.all(res.u >= box.lower - 1e-12) and np.all(res.u <= box.upper + 1e-12)
        status, u_ref = _reference_cvxpy(f, x, u_nom, obs)
        if status == "infeasible":
            assert res.fallback, (trial, res.status)
            assert not np.allclose(res.u, u_nom)
            agree_infeasible += 1
            continue
        if status != "optimal":
            continue
        assert res.ok, (trial, kind, res.status)
        worst = max(worst, float(np.abs(res.u - u_ref).max()))
        assert res.u == pytest.approx(u_ref, abs=1e-6), (trial, kind)
        assert res.correction == pytest.approx(float(np.linalg.norm(u_ref - u_nom)), abs=1e-6)
        compared += 1
    assert compared >= 100, compared
    assert worst < 1e-6


def test_skipping_the_solver_for_a_safe_nominal_changes_nothing():
    """skip_qp_if_nominal_safe returns exactly what ProxSuite would, on random instances of all kinds."""
    rng = np.random.default_rng(25)
    skipped = 0
    for kind in KINDS:
        fa = _filter(kind, skip_qp_if_nominal_safe=True, max_obstacles=8)
        fb = _filter(kind, skip_qp_if_nominal_safe=False, max_obstacles=8)
        for _ in range(40):
            x = _state(fa.model, rng)
            obs = _obstacles(rng, int(rng.integers(0, 10)), fa.model.position(x))
            u_nom = rng.uniform(-1.5, 1.5, 2)
            ra, rb = fa.filter(x, u_nom, obs), fb.filter(x, u_nom, obs)
            assert rb.qp_called and ra.status == rb.status
            if not ra.qp_called:
                skipped += 1
                assert ra.iterations == 0 and np.array_equal(ra.u, u_nom)
            np.testing.assert_allclose(ra.u, rb.u, atol=1e-7)
            # ProxSuite leaves slacks of ~1e-7 where the exact optimum is 0 (rho delta^2 ~ 1e-11 is below its
            # duality-gap tolerance): compare the slacks at 1e-6
            np.testing.assert_allclose(ra.slack, rb.slack, atol=1e-6)
            np.testing.assert_array_equal(ra.active_obstacles, rb.active_obstacles)
    assert skipped >= 10


def test_warm_started_solves_equal_a_cold_independent_solve_along_a_closed_loop():
    """Every tick of the benchmark's Ackermann scene (5 crossing obstacles, ProxSuite every tick, warm
    starts across 450 ticks): u equals DAQP's cold solve of the same QP (qp_data) within 1e-6. Before
    the multiplier-sign check (SafetyFilter._duals_ok), a warm-started ProxSuite reported "solved" at a
    non-optimal point here (4e-3 off in u)."""
    daqp = pytest.importorskip("daqp")
    from bench.control_step import CONTROL_PERIOD_S, _limits, _obstacle_pva, scene
    from control.smc import SlidingModeController, SMCParams

    kind, n = "ackermann", 5
    model, lim = make_model(kind), _limits(kind)
    f = SafetyFilter(model, InputBox.from_limits(lim, kind),
                     SafetyParams(d_bar=0.1, max_obstacles=n, sensing_radius_m=2.0, skip_qp_if_nominal_safe=False),
                     ROBOT_R, lim)
    smc = SlidingModeController(model, SMCParams(K=1.0))
    ref, paths, phase = scene(n, 0)
    r0 = ref(0.0)
    x = model.state_from_pose(r0.p, math.atan2(r0.v[1], r0.v[0]), float(np.hypot(*r0.v)))
    rng = np.random.default_rng(2)
    compared = 0
    for k in range(450):
        t = k * CONTROL_PERIOD_S
        obs = ObstacleSet.from_packed(_obstacle_pva(paths, phase, t), np.full(n, 0.15))
        res = f.filter(x, smc(x, ref(t)).u, obs)
        H, g, C, l, _, lb, ub = f.qp_data()
        big = 1e20
        z, _, flag, _ = daqp.solve(H, g, C, np.r_[np.minimum(ub, big), np.full(C.shape[0], big)],
                                   np.r_[lb, np.maximum(l, -big)])
        if res.ok and flag == 1:
            assert res.u == pytest.approx(z[:2], abs=1e-6), k
            compared += 1
        x = rk4_step(model.native_dynamics, x, res.u + rng.uniform(-0.1, 0.1, 2), CONTROL_PERIOD_S)
    assert compared >= 400


@pytest.mark.parametrize("kind", KINDS)
def test_closed_form_certificate_equals_proxsuite_along_a_closed_loop(kind):
    """The default filter (nominal skip + closed-form certificate of the previous active set) and one
    that calls ProxSuite every tick, fed the same inputs along the benchmark's closed loop (20 crossing
    obstacles, disturbance): same status, activation and binding rows at every tick, u within 1e-7,
    slacks within 1e-6; the certificate must actually carry most of the ticks that need a QP."""
    from bench.control_step import CONTROL_PERIOD_S, _limits, _obstacle_pva, scene
    from control.smc import SlidingModeController, SMCParams

    n = 20
    model, lim = make_model(kind), _limits(kind)
    box = InputBox.from_limits(lim, kind)
    mk = lambda skip: SafetyFilter(model, box, SafetyParams(d_bar=0.1, max_obstacles=n, sensing_radius_m=2.0,  # noqa: E731
                                                            skip_qp_if_nominal_safe=skip), ROBOT_R, lim)
    fa, fb = mk(True), mk(False)
    smc = SlidingModeController(model, SMCParams(K=1.0))
    ref, paths, phase = scene(n, 0)
    r0 = ref(0.0)
    x = model.state_from_pose(r0.p, math.atan2(r0.v[1], r0.v[0]), float(np.hypot(*r0.v)))
    rng = np.random.default_rng(3)
    closed_form = qp_ticks = 0
    for k in range(600):
        t = k * CONTROL_PERIOD_S
        obs = ObstacleSet.from_packed(_obstacle_pva(paths, phase, t), np.full(n, 0.15))
        u_nom = smc(x, ref(t)).u
        ra, rb = fa.filter(x, u_nom, obs), fb.filter(x, u_nom, obs)
        assert ra.status == rb.status, k
        np.testing.assert_array_equal(ra.active_obstacles, rb.active_obstacles)
        if rb.ok:
            np.testing.assert_allclose(ra.u, rb.u, atol=1e-7, err_msg=str(k))
            np.testing.assert_allclose(ra.slack, rb.slack, atol=1e-6, err_msg=str(k))
            np.testing.assert_array_equal(ra.active_rows, rb.active_rows)
            assert ra.correction == pytest.approx(rb.correction, abs=1e-7)
        if ra.qp_called and not ra.fallback:
            qp_ticks += 1
            closed_form += ra.iterations == 0
        x = rk4_step(model.native_dynamics, x, ra.u + rng.uniform(-0.1, 0.1, 2), CONTROL_PERIOD_S)
        if kind != "quadrotor" and x[3] < 0.02:
            x = model.state_from_pose(ref(t).p, math.atan2(ref(t).v[1], ref(t).v[0]), float(np.hypot(*ref(t).v)))
            fa.reset()
            fb.reset()
    assert qp_ticks >= 200 and closed_form >= 0.8 * qp_ticks, (qp_ticks, closed_form)


def test_closed_form_certificate_never_accepts_a_wrong_active_set():
    """Random instances with random guessed active sets (hard rows, box faces, soft rows): whenever the
    certificate accepts a guess its u is the optimum (Clarabel within 1e-6); the right guess is accepted."""
    rng = np.random.default_rng(29)
    accepted = rejected = 0
    for trial in range(150):
        kind = KINDS[trial % 3]
        f = _filter(kind, activation="always", recovery="c3bf", d_bar=0.15, max_obstacles=8, rho=50.0)
        x = _state(f.model, rng)
        obs = _obstacles(rng, int(rng.integers(0, 5)), f.model.position(x))
        u_nom = rng.uniform(-4, 4, 2)
        tick = f.build(x, u_nom, obs)
        status, u_ref = _reference_cvxpy(f, x, u_nom, obs)
        if status != "optimal":
            continue
        res = f.solve(tick)  # ProxSuite (no guess yet): its active set becomes the guess
        assert res.ok and res.u == pytest.approx(u_ref, abs=1e-6)
        right = f.qp.guess if res.qp_called else ((), ())
        guesses = [right]
        for _ in range(6):
            keys = [i for i in range(len(obs))] + [-1, -2, -3, -4]
            W = tuple(rng.choice(keys, int(rng.integers(0, 3)), replace=False).tolist())
            P = tuple(j for j in range(f.n_soft) if rng.random() < 0.5)
            guesses.append((W, P))
        for g in guesses:
            f.qp.guess = g
            out = f.qp._closed_form(tick.rows, tick.rows.hard, tuple(u_nom), tick.box)
            rejected += out is None
            if out is not None:
                accepted += 1
                assert out.status == "solved" and out.iterations == 0 and out.qp_called
                assert out.u == pytest.approx(u_ref, abs=1e-6), (trial, g, right)
                assert out.active == {i for i in range(len(obs)) if res.active_rows[i]}
                assert out.soft_active == res.active_rows[len(obs):].tolist()
    assert accepted >= 100 and rejected >= 300, (accepted, rejected)


def test_solver_problem_grows_past_its_initial_rows_and_qp_data_keeps_the_full_layout():
    """ProxSuite's problem starts with a few obstacle rows and grows when more are on (never shrinks);
    qp_data() always shows max_obstacles + n_soft rows, and the answers equal Clarabel's before,
    across and after the growth."""
    rng = np.random.default_rng(31)
    f = _filter("ackermann", activation="always", recovery="c3bf", d_bar=0.1, max_obstacles=12, rho=50.0,
                skip_qp_if_nominal_safe=False)
    shape = (12 + f.n_soft, 2 + f.n_soft)
    grown = False
    for n in (1, 3, 11, 2, 12, 0):
        for _ in range(3):
            x = _state(f.model, rng)
            obs = _obstacles(rng, n, f.model.position(x))
            res = f.filter(x, rng.uniform(-3, 3, 2), obs)
            C, l = f.qp_data()[2], f.qp_data()[3]
            assert C.shape == shape and l.shape == (shape[0],)
            assert np.all(C[n:12] == 0.0) and np.all(l[n:12] == -np.inf)
            grown |= f.qp.capacity > 4
            status, u_ref = _reference_cvxpy(f, x, res.u_nominal, obs)
            if status == "optimal":
                assert res.ok and res.u == pytest.approx(u_ref, abs=1e-6), (n, res.status)
    assert grown and f.qp.capacity == 12


def test_every_result_path_fills_every_field():
    """Results built without the dataclass __init__ (nominal skip, closed form, ProxSuite, fallback) carry
    exactly the SafetyResult fields."""
    import dataclasses

    from control.safety import SafetyResult

    names = {fl.name for fl in dataclasses.fields(SafetyResult)}
    f = _filter("quadrotor", activation="always", recovery="c3bf")
    obs = ObstacleSet(np.array([[2.0, 0.0]]), np.zeros((1, 2)), np.zeros((1, 2)), np.array([0.3]))
    x = np.array([0.0, 0.0, 0.5, 0.0])
    seen = set()
    for u_nom in ([0.0, 0.0], [2.0, 0.0], [2.0, 0.01], [-1.0, 0.0], [np.nan, 0.0]):
        res = f.filter(x, np.array(u_nom), obs)
        assert set(vars(res)) == names
        repr(res)
        seen.add("fallback" if res.fallback else "nominal" if not res.qp_called else
                 "closed_form" if res.iterations == 0 else "proxsuite")
    assert seen == {"nominal", "closed_form", "proxsuite", "fallback"}, seen


def test_qp_solution_equals_exhaustive_active_set_enumeration():
    rng = np.random.default_rng(22)
    f = _filter("quadrotor", activation="always", recovery="c3bf", d_bar=0.2, max_obstacles=4, rho=20.0)
    compared = 0
    for _ in range(40):
        x = _state(f.model, rng)
        obs = _obstacles(rng, int(rng.integers(1, 4)), f.model.position(x), min_clear=0.05)
        u_nom = rng.uniform(-5, 5, 2)
        res = f.filter(x, u_nom, obs)
        u_ref = _reference_enumeration(f, x, u_nom, obs)
        if u_ref is None:
            assert res.fallback
            continue
        assert res.ok and res.u == pytest.approx(u_ref, abs=1e-6)
        compared += 1
    assert compared >= 25


def _reference_activation(mode, rec_mode, prm, prev_on, prev_rec, h, clr, dist, ab, inside):
    """The activation rule of control.activation written out independently, per obstacle."""
    on, rec = [], []
    sens, sens_h = prm.sensing_radius_m, prm.sensing_radius_m + prm.hysteresis_m
    for i in range(len(h)):
        was_on, was_rec = prev_on.get(i, False), prev_rec.get(i, False)
        if mode == "always":
            o = True
        elif mode == "distance":
            o = clr[i] <= (sens_h if was_on else sens)
        elif was_on:
            o = clr[i] <= sens_h and (h[i] <= prm.h_off or ab[i] <= prm.range_rate_off_mps * dist[i])
        else:
            o = clr[i] <= sens and (ab[i] < 0 or h[i] <= prm.h_on)
        o = o or inside[i]
        r = inside[i] or (rec_mode != "c3bf" and o and h[i] < 0 and (was_rec or not was_on))
        on.append(o)
        rec.append(r)
    return on, rec


@pytest.mark.parametrize("mode,rec_mode", [("approaching", "distance"), ("distance", "distance"),
                                           ("approaching", "c3bf")])
def test_enforced_rows_and_activation_equal_the_reference_formulas_along_closed_loops(mode, rec_mode):
    """Closed-loop-like random sequences with activation, hysteresis, recovery and a changing track count: the
    rows the filter hands the QP (qp_data) are exactly control.cbf's reference rows (c3bf_constraints, or the
    distance barrier for rows in recovery) of the obstacles the independent activation rule switches on;
    h, clearance and min_h_active are the true disk's."""
    rng = np.random.default_rng(23)
    recovered = 0
    for kind in KINDS:
        f = _filter(kind, max_obstacles=6, sensing_radius_m=2.0, activation=mode, recovery=rec_mode)
        m, prm = f.model, f.params
        x = _state(m, rng)
        obs_p = m.position(x) + rng.uniform(-3, 3, (7, 2))
        obs_v = rng.uniform(-0.8, 0.8, (7, 2))
        prev_on, prev_rec = {}, {}
        for k in range(60):
            n = 7 if k < 40 else 3  # the track count changes mid-sequence
            obs = ObstacleSet(obs_p[:n] + obs_v[:n] * 0.05 * k, obs_v[:n], np.zeros((n, 2)), np.full(n, 0.3))
            u_nom = rng.uniform(-1.5, 1.5, 2)
            res = f.filter(x, u_nom, obs)
            p, ups, fv, hv = m.position(x), m.velocity(x), m.f_v(x), m.h_v(x)
            r_enf = ROBOT_R + prm.margin_m
            t = c3bf_terms(p, ups, fv, hv, obs, r_enf)
            h_true = c3bf_value(obs.p - p, obs.v - ups, obs.radius_m + ROBOT_R)
            clr = np.linalg.norm(obs.p - p, axis=1) - obs.radius_m - ROBOT_R
            on, rec = _reference_activation(mode, rec_mode, prm, prev_on, prev_rec, t.h, clr,
                                            np.linalg.norm(t.a, axis=1), np.einsum("ij,ij->i", t.a, t.b), t.inside)
            prev_on, prev_rec = dict(enumerate(on)), dict(enumerate(rec))
            np.testing.assert_array_equal(res.active_obstacles, on)
            np.testing.assert_array_equal(res.recovering, rec)
            np.testing.assert_allclose(res.h, h_true, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(res.clearance_m, clr, atol=1e-12)
            act = res.active_obstacles & ~res.recovering
            assert res.min_h_active == (res.h[act].min() if act.any() else np.inf)
            A, b, _ = c3bf_constraints(p, ups, fv, hv, obs, r_enf, prm.gamma, prm.d_bar)
            Ad, bd, _ = distance_hocbf_constraints(p, ups, fv, hv, obs, r_enf, prm.recovery_k1, prm.recovery_k2,
                                                   prm.d_bar)
            C, l = f.qp_data()[2], f.qp_data()[3]
            for j, i in enumerate(np.flatnonzero(on)):
                if t.inside[i] and rec_mode == "c3bf":
                    continue  # the cone is undefined inside: a C3BF row with s clamped, no reference to match
                Ai, bi = (Ad[i], bd[i]) if rec[i] and rec_mode == "distance" else (A[i], b[i])
                recovered += bool(rec[i])
                nrm = np.linalg.norm(Ai)
                np.testing.assert_allclose(C[j, :2], Ai / nrm, rtol=1e-9, atol=1e-10)
                assert l[j] == pytest.approx(bi / nrm + prm.row_tighten, rel=1e-9, abs=1e-9)
            assert np.all(C[len(np.flatnonzero(on)):prm.max_obstacles] == 0.0)
            x = rk4_step(m.native_dynamics, x, res.u, 0.05)
            if kind != "quadrotor" and x[3] < 0.2:
                x[3] = 0.5
    assert recovered > 0 or rec_mode == "c3bf"


# ---------------------------------------------------------------------------------------------- infeasibility


def _infeasible_case(kind: str):
    """Driving at 2.5 m/s straight at a close static obstacle with a weak box: no u in the box satisfies
    the C3BF row (recovery 'c3bf' keeps the C3BF row although h < 0)."""
    f = _filter(kind, activation="always", recovery="c3bf", d_bar=0.2, qp_max_iter=50)
    x = f.model.state_from_pose([0.0, 0.0], 0.0, 2.5, 0.0)
    obs = ObstacleSet(np.array([[1.2, 0.0], [1.2, 0.5]]), np.zeros((2, 2)), np.zeros((2, 2)), np.array([0.3, 0.3]))
    return f, x, obs


def _least_violation_reference(f: SafetyFilter, x, u_nom, obs):
    """min 1/2 ||u - u_nom||^2 + sum w_j sigma_j + 1/2 sum sigma^2 s.t. c_j u + sigma_j >= b_j (rows normalized),
    u in the tick's box, sigma >= 0: the least-violation QP of control.least_violation, by Clarabel. w_j is w
    times row j's urgency, 1 + 1 s / (time to contact at the current relative velocity), computed here from
    the state (every row on: one row per obstacle, in order)."""
    A, b, _ = _reference_rows(f, x, obs)
    nrm = np.linalg.norm(A, axis=1)
    c, bn = A / nrm[:, None], b / nrm
    box = f.tick_box(x)
    u, sig = cp.Variable(2), cp.Variable(len(bn))
    p, ups = f.model.position(x), f.model.velocity(x)
    rel, vrel = obs.pva[:, 0] - p, obs.pva[:, 1] - ups
    dist = np.linalg.norm(rel, axis=1)
    closing = -(rel * vrel).sum(axis=1) / dist
    tau = np.where(closing > 0, (dist - obs.radius_m - ROBOT_R) / np.where(closing > 0, closing, 1.0), np.inf)
    w = f.params.violation_weight * (1.0 + 1.0 / np.maximum(tau, 0.05))
    assert len(set(np.round(w, 6))) == len(w)  # the two rows really are weighted differently
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(u - u_nom) + w @ sig + 0.5 * cp.sum_squares(sig)),
                      [c @ u + sig >= bn, sig >= 0, u >= box.lower, u <= box.upper])
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return np.asarray(u.value), float(np.max(np.maximum(bn - c @ u.value, 0.0)))


def _iteration_bounds_hold(f: SafetyFilter, res) -> bool:
    """SafetyResult's documented bounds: outer <= 3 qp_max_iter (warm, cold retry, least violation),
    inner <= (qp_max_iter_in + 1) per outer iteration (ProxSuite's inner loop runs max_iter_in + 1 times)."""
    p = f.params
    return (res.outer_iterations <= 3 * p.qp_max_iter
            and res.iterations <= (p.qp_max_iter_in + 1) * res.outer_iterations)


@pytest.mark.parametrize("kind", KINDS)
def test_infeasible_instance_returns_the_least_violation_input_in_bounded_iterations(kind):
    """No u in the box satisfies the hard rows: the filter applies the least-violation input (equal to an
    independent Clarabel solve of that QP), flagged as a fallback, within the documented iteration bounds;
    on the next ticks the exact 2-D test skips the doomed ProxSuite solve."""
    f, x, obs = _infeasible_case(kind)
    u_nom = np.array([1.0, 0.3])
    assert _reference_cvxpy(f, x, u_nom, obs)[0] == "infeasible"
    u_lv, viol = _least_violation_reference(f, x, u_nom, obs)
    assert viol > 1e-3  # really infeasible: the least violation is not ~0
    for tick in range(3):  # repeatedly: never the nominal, bounded iterations
        res = f.filter(x, u_nom, obs)
        assert res.fallback and not res.ok
        assert res.status in ("fallback_infeasible", "fallback_not_converged", "fallback_bound_violation")
        assert res.fallback_action == "least_violation"
        assert _iteration_bounds_hold(f, res), (res.iterations, res.outer_iterations)
        if tick:  # proved infeasible without ProxSuite's max_iter run: only the least-violation solve
            assert res.outer_iterations <= f.params.qp_max_iter
        box = f.tick_box(x)
        assert np.all(res.u >= box.lower - 1e-12) and np.all(res.u <= box.upper + 1e-12)
        assert res.u == pytest.approx(u_lv, abs=1e-6)
        assert res.violation == pytest.approx(viol, abs=1e-6)
        assert not np.allclose(res.u, u_nom)


@pytest.mark.parametrize("kind", KINDS)
def test_infeasible_instance_without_least_violation_brakes(kind):
    f, x, obs = _infeasible_case(kind)
    f = _filter(kind, activation="always", recovery="c3bf", d_bar=0.2, qp_max_iter=50, least_violation=False)
    u_nom = np.array([1.0, 0.3])
    for _ in range(3):
        res = f.filter(x, u_nom, obs)
        assert res.fallback and not res.ok and res.fallback_action == "brake"
        assert _iteration_bounds_hold(f, res)
        assert not np.allclose(res.u, u_nom)
        box = f.tick_box(x)
        lo, hi = box.lower, box.upper
        assert np.all(res.u >= lo - 1e-12) and np.all(res.u <= hi + 1e-12)
        if kind == "quadrotor":  # decelerate along -upsilon, as hard as the box allows
            ups = f.model.velocity(x)
            assert res.u @ ups < 0 and abs(res.u[0] * ups[1] - res.u[1] * ups[0]) < 1e-12
            assert np.max(np.abs(res.u) - hi) == pytest.approx(0.0, abs=1e-12)
        else:  # maximal deceleration within this tick's box, no steering / turning
            assert res.u[0] == pytest.approx(lo[0]) and res.u[1] == pytest.approx(float(np.clip(0.0, lo[1], hi[1])))


def test_recovery_after_infeasibility():
    """After an infeasible tick the next feasible ticks solve correctly (the warm start is re-initialised)."""
    f, x_bad, obs_bad = _infeasible_case("quadrotor")
    rng = np.random.default_rng(24)
    for cycle in range(4):
        assert f.filter(x_bad, np.array([1.0, 0.0]), obs_bad).fallback
        for k in range(3):
            x = _state(f.model, rng)
            obs = _obstacles(rng, 2, f.model.position(x))
            u_nom = rng.uniform(-3, 3, 2)
            res = f.filter(x, u_nom, obs)
            status, u_ref = _reference_cvxpy(f, x, u_nom, obs)
            if status == "optimal":
                assert res.ok, (cycle, k, res.status)
                assert res.u == pytest.approx(u_ref, abs=1e-6)


def test_braking_fallback_does_not_reverse_a_slow_rover_and_holds_when_stopped():
    # below v_min (0.1 here), where the hard state limits would demand acceleration: this tests _brake itself
    f = _filter("diffdrive", activation="always", recovery="brake", control_period_s=0.02, stop_speed_mps=0.02,
                hard_state_limits=False)
    obs = ObstacleSet(np.array([[0.6, 0.0]]), np.zeros((1, 2)), np.zeros((1, 2)), np.array([0.3]))
    # inside the disk -> recovery -> brake: at 0.03 m/s, -v/dt = -1.5 > -a_max
    res = f.filter(np.array([0.0, 0.0, 0.0, 0.03]), np.array([1.0, 0.0]), obs)
    assert res.status == "recovery_brake" and res.fallback and res.fallback_action == "brake"
    assert res.u[0] == pytest.approx(-1.5) and res.u[1] == 0.0
    res = f.filter(np.array([0.0, 0.0, 0.0, 0.01]), np.array([1.0, 0.0]), obs)
    assert res.fallback_action == "hold" and np.all(res.u == 0.0)


def test_invalid_input_falls_back_and_never_returns_the_nominal():
    f = _filter("ackermann")
    obs = ObstacleSet(np.array([[3.0, 0.0]]), np.zeros((1, 2)), np.zeros((1, 2)), np.array([0.3]))
    x = f.model.state_from_pose([0, 0], 0.0, 1.0, 0.1)
    for xx, un in ((x, np.array([np.nan, 0.0])), (np.array([0, 0, np.nan, 1.0, 0.0]), np.array([0.5, 0.0]))):
        res = f.filter(xx, un, obs)
        assert res.status == "fallback_invalid_input" and res.fallback and np.all(np.isfinite(res.u))
    # and the filter keeps working afterwards
    assert f.filter(x, np.array([0.5, 0.0]), obs).ok
    # wrong shapes are programming errors: a clear exception naming the argument
    with pytest.raises(ValueError, match="x_native must have shape \\(5,\\)"):
        f.filter(np.zeros(4), np.zeros(2), obs)
    with pytest.raises(ValueError, match="u_nominal"):
        f.filter(x, np.zeros(3), obs)


# ---------------------------------------------------------------------------------------------- speed floor


def _speed_floor_run(speed_floor: str) -> float:
    """Unicycle below v_min with a braking nominal and the disturbance pushing back, moderate slack weight,
    the soft barriers alone (hard_state_limits=False: the paper's formulation)."""
    lim = VehicleLimits(v_min_mps=0.25, v_max_mps=1.0, accel_max_mps2=2.0, yaw_rate_max_radps=2.0)
    m = make_model("diffdrive")
    f = SafetyFilter(m, InputBox.from_limits(lim, "diffdrive"),
                     SafetyParams(d_bar=0.2, rho=10.0, gamma_soft=1.0, speed_floor=speed_floor,
                                  hard_state_limits=False), 0.1, lim)
    x = np.array([0.0, 0.0, 0.0, 0.1])
    v_min_seen = x[3]
    for _ in range(100):  # 2 s at 50 Hz
        res = f.filter(x, np.array([-1.0, 0.0]), ObstacleSet.empty())
        assert res.ok
        x = rk4_step(m.native_dynamics, x, res.u + np.array([-0.2, 0.0]), 0.02)
        v_min_seen = min(v_min_seen, x[3])
    return v_min_seen


def test_signed_speed_floor_keeps_v_positive_where_the_symmetric_one_lets_it_cross():
    assert _speed_floor_run("signed") > 0.09  # v rises back toward v_min
    assert _speed_floor_run("paper_symmetric") < 0.0  # the paper's v^2 - v_min^2 lets the rover reverse


def _car_pushed_by_a_hard_row(hard_state_limits: bool, speed_floor: str) -> tuple[float, float]:
    """(min v, max |delta3|) over every 1 ms physics step of 3 s: F1Tenth at 0.5 m/s facing an obstacle that
    drives at it (the hard C3BF row wants braking and turning), a nominal that brakes and steers hard, and
    the disturbance at the bound pushing the same way (d = (-d_bar, +d_bar)): the Monte Carlo's failure."""
    kind = "ackermann"
    lim = LIMITS[kind]
    m = make_model(kind)
    f = SafetyFilter(m, InputBox.from_limits(lim, kind),
                     SafetyParams(d_bar=0.2, activation="always", recovery="c3bf", speed_floor=speed_floor,
                                  hard_state_limits=hard_state_limits, backup_horizon_s=0.0), ROBOT_R, lim)
    x = m.state_from_pose([0.0, 0.0], 0.0, 0.5, 0.3)
    d = np.array([-0.2, 0.2])
    v_lo, d3_hi = x[3], abs(x[4])
    for k in range(150):
        t = 0.02 * k
        obs = ObstacleSet(np.array([[2.5 - 0.8 * t, 0.05]]), np.array([[-0.8, 0.0]]), np.zeros((1, 2)), np.array([0.3]))
        res = f.filter(x, np.array([-3.0, 3.0]), obs)
        for _ in range(20):
            x = rk4_step(m.native_dynamics, x, res.u + d, 0.001)
            v_lo, d3_hi = min(v_lo, x[3]), max(d3_hi, abs(x[4]))
    return v_lo, d3_hi


@pytest.mark.parametrize("speed_floor", ["signed", "paper_symmetric"])
def test_hard_state_limits_hold_against_a_hard_row_and_the_worst_disturbance(speed_floor):
    """control.state_limits: v >= v_min and |delta3| <= delta3_max at every physics step, whatever the hard
    rows, the nominal and the (bounded) disturbance ask; with the soft barriers alone (the paper's
    formulation) the same scene drives v below v_min or the steering past its limit."""
    lim = LIMITS["ackermann"]
    v_lo, d3_hi = _car_pushed_by_a_hard_row(True, speed_floor)
    assert v_lo >= lim.v_min_mps - 1e-12 and d3_hi <= lim.steer_max_rad + 1e-12, (v_lo, d3_hi)
    v_lo, d3_hi = _car_pushed_by_a_hard_row(False, speed_floor)
    assert v_lo < lim.v_min_mps - 0.05 or d3_hi > lim.steer_max_rad + 0.05, (v_lo, d3_hi)


# ---------------------------------------------------------------------------------------------- activation


def test_distance_activation_hysteresis():
    f = _filter("quadrotor", activation="distance", sensing_radius_m=3.0, hysteresis_m=0.25)
    obs = ObstacleSet(np.array([[0.0, 0.0]]), np.zeros((1, 2)), np.zeros((1, 2)), np.array([0.2]))
    r = 0.2 + ROBOT_R
    seq = [(3.1, False), (2.9, True), (3.1, True), (3.2, True), (3.3, False), (3.1, False), (2.95, True)]
    for clearance, expect in seq:
        x = np.array([-(clearance + r), 0.0, 0.0, 0.3])
        res = f.filter(x, np.zeros(2), obs)
        assert res.clearance_m[0] == pytest.approx(clearance)
        assert bool(res.active_obstacles[0]) is expect, clearance


def test_approaching_activation_with_hysteresis():
    f = _filter("quadrotor", activation="approaching", sensing_radius_m=3.0, h_on=0.05, h_off=0.2,
                range_rate_off_mps=0.02, margin_m=0.0)
    obs = ObstacleSet(np.array([[0.0, 0.0]]), np.zeros((1, 2)), np.zeros((1, 2)), np.array([0.05]))
    r = 0.05 + ROBOT_R
    seq = [  # (robot x velocity at p = (-2, 0), expected on)
        (1.0, True),      # closing -> on
        (-1.0, False),    # opening fast, h large -> off
        (-0.01, True),    # h <= h_on although opening -> on
        (-0.05, True),    # h_on < h < h_off: stays on (hysteresis)
        (-0.06, False),   # h > h_off and opening -> off
        (-0.05, False),   # h_on < h < h_off: stays off (hysteresis)
        (0.2, True),      # closing again -> on
    ]
    for vx, expect in seq:
        x = np.array([-2.0, 0.0, vx, 0.0])
        h = float(c3bf_value(np.array([2.0, 0.0]), np.array([-vx, 0.0]), r))
        res = f.filter(x, np.zeros(2), obs)
        assert res.h[0] == pytest.approx(h, rel=1e-9)
        assert bool(res.active_obstacles[0]) is expect, (vx, h)
    # beyond the sensing radius (+ hysteresis) nothing is on, even when closing
    res = f.filter(np.array([-4.0, 0.0, 1.0, 0.0]), np.zeros(2), obs)
    assert not res.active_obstacles[0]


def test_always_activation_and_too_many_obstacles_keep_the_closest():
    f = _filter("quadrotor", activation="always", max_obstacles=3, recovery="c3bf")
    x = np.array([0.0, 0.0, 0.5, 0.0])
    dists = np.array([4.0, 1.0, 3.0, 2.0, 5.0, 1.5])
    ang = np.linspace(0, 2 * np.pi, 6, endpoint=False)
    obs = ObstacleSet(np.c_[dists * np.cos(ang), dists * np.sin(ang)], np.zeros((6, 2)), np.zeros((6, 2)),
                      np.full(6, 0.2))
    res = f.filter(x, np.zeros(2), obs)
    assert res.ok and res.dropped_obstacles == 3 and res.active_obstacles.all()
    A, b, _ = c3bf_constraints(x[:2], x[2:], np.zeros(2), np.eye(2), obs, ROBOT_R + f.params.margin_m,
                               f.params.gamma, f.params.d_bar)
    kept = np.sort(np.argsort(dists)[:3])
    C = f.qp_data()[2]
    np.testing.assert_allclose(C[:3, :2], A[kept] / np.linalg.norm(A[kept], axis=1)[:, None], atol=1e-12)


# ---------------------------------------------------------------------------------------------- recovery


def test_row_switching_on_violated_uses_the_distance_barrier_until_h_is_back():
    f = _filter("quadrotor", activation="always", recovery="distance", recovery_k1=2.0, recovery_k2=3.0, d_bar=0.1)
    obs = ObstacleSet(np.array([[2.0, 0.0]]), np.zeros((1, 2)), np.zeros((1, 2)), np.array([0.3]))
    x = np.array([0.0, 0.0, 1.0, 0.0])  # heading straight at it: h < 0 when the row switches on
    res = f.filter(x, np.zeros(2), obs)
    assert res.h[0] < 0 and res.recovering[0] and res.ok
    A, b, _ = distance_hocbf_constraints(x[:2], x[2:], np.zeros(2), np.eye(2), obs, ROBOT_R + f.params.margin_m,
                                         2.0, 3.0, 0.1)
    C, l = f.qp_data()[2], f.qp_data()[3]
    nrm = np.linalg.norm(A[0])
    np.testing.assert_allclose(C[0, :2], A[0] / nrm, atol=1e-12)
    assert l[0] == pytest.approx(b[0] / nrm + f.params.row_tighten, abs=1e-12)
    # still violated: stays in recovery
    assert f.filter(np.array([0.1, 0.0, 0.9, 0.0]), np.zeros(2), obs).recovering[0]
    # velocity turned out of the cone: h >= 0, back to the C3BF row
    x2 = np.array([0.2, 0.0, 0.3, 1.0])
    res = f.filter(x2, np.zeros(2), obs)
    assert res.h[0] >= 0 and not res.recovering[0]
    A2, b2, _ = c3bf_constraints(x2[:2], x2[2:], np.zeros(2), np.eye(2), obs, ROBOT_R + f.params.margin_m,
                                 f.params.gamma, 0.1)
    np.testing.assert_allclose(f.qp_data()[2][0, :2], A2[0] / np.linalg.norm(A2[0]), atol=1e-12)
    # a row already on whose h dips slightly below 0 stays a C3BF row (alpha pulls it back)
    x3 = np.array([0.2, 0.0, 0.3, 0.0])
    t = c3bf_terms(x3[:2], x3[2:], np.zeros(2), np.eye(2), obs, ROBOT_R + f.params.margin_m)
    assert t.h[0] < 0
    assert not f.filter(x3, np.zeros(2), obs).recovering[0]


def test_inside_the_disk_always_recovers_and_brake_recovery_brakes():
    obs = ObstacleSet(np.array([[0.3, 0.0]]), np.zeros((1, 2)), np.zeros((1, 2)), np.array([0.3]))
    x = np.array([0.0, 0.0, 0.5, 0.0])
    for rec_mode in ("distance", "c3bf"):
        f = _filter("quadrotor", activation="approaching", recovery=rec_mode)
        res = f.filter(x, np.array([1.0, 0.0]), obs)
        assert res.active_obstacles[0] and res.recovering[0] and res.h[0] == -np.inf
        assert res.clearance_m[0] == pytest.approx(0.3 - 0.3 - ROBOT_R)
        if res.ok:  # the distance barrier pushes the robot out (away from the obstacle, +x is toward it)
            assert res.u[0] < 0
    f = _filter("quadrotor", activation="approaching", recovery="brake")
    res = f.filter(x, np.array([1.0, 0.0]), obs)
    assert res.status == "recovery_brake" and res.u[0] < 0 and res.u[1] == pytest.approx(0.0)


# ---------------------------------------------------------------------------------------------- closed loop


def _worst_sign(p, v, po, vo, r: float) -> tuple[float, float]:
    """sign(L_g h) of the C3BF (Eq. ``eqn:c3bf``) of one obstacle for the double integrator (h_v = I, so
    L_g h = -dh/db, dh/db = a + s b / n_eps): control.cbf.c3bf_terms in scalars, ~20x cheaper per 1 kHz sub-step
    (test_worst_sign_is_the_sign_of_c3bf_terms_lg checks the two agree)."""
    ax, ay, bx, by = po[0] - p[0], po[1] - p[1], vo[0] - v[0], vo[1] - v[1]
    s = math.sqrt(max(ax * ax + ay * ay - r * r, INSIDE_TOL_M**2))
    k = s / math.sqrt(bx * bx + by * by + DEFAULT_VELOCITY_EPS_MPS**2)
    gx, gy = -(ax + k * bx), -(ay + k * by)
    return float(np.sign(gx)), float(np.sign(gy))


def test_worst_sign_is_the_sign_of_c3bf_terms_lg():
    rng = np.random.default_rng(5)
    for _ in range(300):
        p, v, po, vo = (rng.normal(0.0, 1.5, 2) for _ in range(4))
        r = ROBOT_R + float(rng.uniform(0.05, 0.5))
        obs = ObstacleSet(po[None], vo[None], np.zeros((1, 2)), np.array([r - ROBOT_R]))
        tk = c3bf_terms(p, v, np.zeros(2), np.eye(2), obs, ROBOT_R)
        assert _worst_sign(p, v, po, vo, r) == tuple(np.sign(tk.lg[0])), (p, v, po, vo, r)


def _pursuit_run(motion: str, margin_m: float = 0.05, d_bar_filter: float = 0.2):
    """A nominal that pursues a moving obstacle, and the worst disturbance -d_bar sign(L_g h), d_bar = 0.2,
    applied at every sub-step (1 kHz) under zero-order hold at 50 Hz. Returns (min h, min clearance,
    active ticks). The double integrator is integrated exactly over each sub-step (constant input: RK4 is exact
    there too, p += v h + w h^2 / 2, v += w h)."""
    m = make_model("quadrotor")
    lim = VehicleLimits(v_max_mps=np.inf, accel_max_mps2=6.0)
    d_bar, dt, sub = 0.2, 0.02, 20
    f = SafetyFilter(m, InputBox.from_limits(lim, "quadrotor"),
                     SafetyParams(gamma=1.0, d_bar=d_bar_filter, activation="approaching", sensing_radius_m=4.0,
                                  control_period_s=dt, margin_m=margin_m), ROBOT_R, lim)

    def obstacle(t):
        if motion == "circle":
            th = 0.4 * t
            e, de = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
            return np.array([3.0, 1.0]) + e, 0.4 * de, -0.16 * e
        return np.array([4.0, 1.5]) + np.array([-0.6, 0.0]) * t, np.array([-0.6, 0.0]), np.zeros(2)

    x = np.array([0.0, 0.0, 0.0, 0.0])
    po, vo, _ = obstacle(0.0)
    assert c3bf_value(po - x[:2], vo - x[2:], 0.3 + ROBOT_R) > 0  # starts safe
    t_s, min_h, min_clear, active = 0.0, np.inf, np.inf, 0
    h = dt / sub
    r = 0.3 + ROBOT_R
    for _ in range(500):
        po, vo, ao = obstacle(t_s)
        obs = ObstacleSet(po[None], vo[None], ao[None], np.array([0.3]))
        res = f.filter(x, 2.0 * (po - x[:2]) + 2.0 * (vo - x[2:]), obs)
        assert res.ok, res.status
        min_h = min(min_h, res.min_h)
        assert res.min_h_active >= res.min_h
        active += int(res.active_rows[0])
        px, py, vx, vy = (float(c) for c in x)
        ux, uy = float(res.u[0]), float(res.u[1])
        for k in range(sub):
            ps, vs, _ = obstacle(t_s + k * dt / sub)
            sx, sy = _worst_sign((px, py), (vx, vy), ps, vs, r)
            wx, wy = ux - d_bar * sx, uy - d_bar * sy
            px, py = px + vx * h + 0.5 * wx * h * h, py + vy * h + 0.5 * wy * h * h
            vx, vy = vx + wx * h, vy + wy * h
            min_clear = min(min_clear, math.hypot(ps[0] - px, ps[1] - py) - 0.3 - ROBOT_R)
        x = np.array([px, py, vx, vy])
        t_s += dt
    return min_h, min_clear, active


@pytest.mark.parametrize("motion", ["circle", "crossing"])
def test_closed_loop_double_integrator_stays_safe_with_disturbance_at_the_bound(motion):
    min_h, min_clear, active = _pursuit_run(motion)
    assert min_h >= -1e-6
    assert min_clear > 0.0
    assert active > 50  # the barrier really was what kept it out


def test_closed_loop_needs_the_robust_margin_and_the_inflation():
    # docs/method.md, erratum 2: the same run with the filter unaware of the disturbance (no ||L_g h||_1 d_bar) collides
    min_h, min_clear, _ = _pursuit_run("circle", d_bar_filter=0.0)
    assert min_h < -1e-3 and min_clear < 0.0
    # the paper's barrier without inflation only guarantees no penetration: it grazes the disk
    _, min_clear0, _ = _pursuit_run("circle", margin_m=0.0)
    assert min_clear0 < 2e-3
    _, min_clear5, _ = _pursuit_run("circle", margin_m=0.05)
    assert min_clear5 > 0.03


# ---------------------------------------------------------------------------------------------- parameters


@pytest.mark.parametrize("field,value", [("gamma", 0.0), ("rho", -1.0), ("d_bar", -0.1), ("activation", "near"),
                                         ("recovery", "stop"), ("max_obstacles", -1), ("qp_max_iter", 0),
                                         ("speed_floor", "abs"), ("margin_m", -0.01), ("h_off", 0.01)])
def test_parameter_errors_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        SafetyParams(**{field: value})


def test_input_box_validation():
    with pytest.raises(ValueError, match="InputBox"):
        InputBox(np.array([1.0, 0.0]), np.array([0.0, 1.0]))
    lo, hi = LIMITS["ackermann"].input_box("ackermann")
    box = InputBox.from_limits(LIMITS["ackermann"], "ackermann")
    np.testing.assert_array_equal(box.lower, lo)
    np.testing.assert_array_equal(box.upper, hi)
