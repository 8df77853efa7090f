"""Property tests of SafetyFilter.filter (hypothesis) over the documented input domain.

Domain (SafetyFilter's docstring): finite states with the rovers inside their state limits (v_min <= v <= v_max,
|delta3| <= steer_max), 0-12 obstacles anywhere within 6 m (also overlapping the robot), moving at up to 1.5 m/s
with accelerations up to 1 m/s^2, radii 0.05-0.6 m, nominal inputs up to 3x the actuator box, with or without a
geofence (a box around the start, possibly with a keep-out square), several ticks in a row (hysteresis, warm starts).

For every tick:
- the returned u is inside this tick's input box U (control.state_limits for the rovers);
- either the result is the verified QP solution (ok) and every hard row of the QP it solved (qp_data: obstacle and
  fence rows) holds at u to the acceptance tolerance, or it is flagged (fallback, fallback_action and
  fallback_reason set, ok False), never the unfiltered nominal unless the nominal is itself that verified solution;
- the ProxSuite iterations stay within SafetyResult's documented bound: outer <= 3 qp_max_iter, inner <=
  (qp_max_iter_in + 1) x outer.

Default suite: 200 examples per vehicle kind, derandomized (~5 s); ``pytest -m campaign`` runs 5000 per kind
(random seeds).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from control.cbf import ObstacleSet
from control.geofence import Box, ConvexPolygon, Geofence
from control.models import make_model
from control.safety import InputBox, SafetyFilter, SafetyParams
from sim.physics import rk4_step
from tests.test_safety import KINDS, LIMITS

TICKS = 4

coord = st.floats(-6.0, 6.0, allow_nan=False)
vel = st.floats(-1.5, 1.5, allow_nan=False)
acc = st.floats(-1.0, 1.0, allow_nan=False)
obstacle = st.tuples(coord, coord, vel, vel, acc, acc, st.floats(0.05, 0.6))


@st.composite
def cases(draw, kind: str):
    lim = LIMITS[kind]
    p = (draw(st.floats(-2, 2)), draw(st.floats(-2, 2)))
    yaw = draw(st.floats(-np.pi, np.pi))
    if kind == "quadrotor":
        speed = draw(st.floats(0.0, lim.v_max_mps))
    else:
        speed = draw(st.floats(lim.v_min_mps, lim.v_max_mps))
    steer = draw(st.floats(-lim.steer_max_rad, lim.steer_max_rad)) if kind == "ackermann" else 0.0
    obs = draw(st.lists(obstacle, max_size=12))
    hi = np.array(lim.input_box(kind)[1])
    u_nom = [(draw(st.floats(-3 * hi[0], 3 * hi[0])), draw(st.floats(-3 * hi[1], 3 * hi[1]))) for _ in range(TICKS)]
    fence = None
    if draw(st.booleans()):
        half = draw(st.floats(0.5, 6.0))
        keep_out = ()
        if draw(st.booleans()):
            c = (draw(st.floats(-3, 3)), draw(st.floats(-3, 3)))
            keep_out = (ConvexPolygon([[c[0], c[1]], [c[0] + 0.6, c[1]], [c[0] + 0.6, c[1] + 0.6], [c[0], c[1] + 0.6]]),)
        fence = Geofence(Box([p[0] - half, p[1] - half], [p[0] + half, p[1] + half]), keep_out, margin_m=0.05)
    params = dict(activation=draw(st.sampled_from(["always", "approaching", "distance"])),
                  recovery=draw(st.sampled_from(["distance", "c3bf"])),
                  d_bar=draw(st.floats(0.0, 0.3)), max_obstacles=draw(st.integers(1, 12)))
    return p, yaw, speed, steer, obs, u_nom, fence, params


def _check(kind: str, case) -> None:
    p, yaw, speed, steer, obs_list, u_noms, fence, params = case
    lim = LIMITS[kind]
    model = make_model(kind)
    f = SafetyFilter(model, InputBox.from_limits(lim, kind), SafetyParams(**params), 0.15, lim, geofence=fence)
    prm = f.params
    x = model.state_from_pose(p, yaw, speed, steer)
    n = len(obs_list)
    arr = np.array(obs_list, float).reshape(n, 7)
    for k, u_nom in enumerate(u_noms):
        t = 0.02 * k
        obs = ObstacleSet(arr[:, 0:2] + arr[:, 2:4] * t, arr[:, 2:4], arr[:, 4:6], arr[:, 6])
        res = f.filter(x, np.array(u_nom), obs)
        box = f.tick_box(x)
        assert np.all(res.u >= box.lower - 1e-12) and np.all(res.u <= box.upper + 1e-12), (res.u, box)
        assert np.all(np.isfinite(res.u))
        if res.ok:
            assert not res.fallback and res.status == "solved" and res.fallback_reason == ""
            _, _, C, l, _, _, _ = f.qp_data()
            hard = slice(0, prm.max_obstacles + f.n_fence)
            slack = C[hard, :2] @ res.u - l[hard]
            assert slack.min(initial=np.inf) >= -(prm.row_tighten + prm.accept_tol + 1e-12), slack.min()
        else:
            assert res.fallback and res.fallback_action in ("least_violation", "brake", "hold", "backup"), res
            assert res.fallback_reason, res.status
        assert res.outer_iterations <= 3 * prm.qp_max_iter
        assert res.iterations <= (prm.qp_max_iter_in + 1) * res.outer_iterations
        x = rk4_step(model.native_dynamics, x, res.u, 0.02)
        if kind == "ackermann":
            x[4] = np.clip(x[4], -lim.steer_max_rad, lim.steer_max_rad)
        if kind != "quadrotor":
            x[3] = np.clip(x[3], lim.v_min_mps, lim.v_max_mps)


_FAST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True,
                 database=None)
_LONG = settings(max_examples=5000, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None)


@pytest.mark.parametrize("kind", KINDS)
def test_filter_output_is_in_the_box_and_verified_or_flagged(kind):
    given(cases(kind))(_FAST(lambda case: _check(kind, case)))()


@pytest.mark.campaign
@pytest.mark.parametrize("kind", KINDS)
def test_filter_properties_long(kind):
    given(cases(kind))(_LONG(lambda case: _check(kind, case)))()


def test_compile_kernels_prepares_every_compiled_kernel():
    """control.safety.compile_kernels (for a process that must not compile on its first filter) leaves every kernel
    the filter calls from Python compiled (the others are compiled into them)."""
    import control.backup as backup
    import control.cbf as cbf
    import control.rows as rows
    from control.safety import compile_kernels

    assert compile_kernels() >= 0.0
    entry_points = {"rows._obstacle_tick": rows._obstacle_tick, "cbf.soft_rows": cbf.soft_rows,
                    "cbf._finite_and_nonnegative": cbf._finite_and_nonnegative, "backup._first_plan": backup._first_plan,
                    "backup._rollout": backup._rollout, "backup._segment_clearance": backup._segment_clearance,
                    "backup._near_obstacles": backup._near_obstacles, "backup._fence_clearance": backup._fence_clearance}
    assert [name for name, k in entry_points.items() if not k.signatures] == []


def test_a_strided_obstacle_set_compiles_nothing_new():
    """Obstacle arrays that are views of a larger array (a strided radius column) reach the kernels contiguous:
    after compile_kernels no kernel gains a signature (a second compile is seconds of a stall mid-flight)."""
    import control.backup as backup
    import control.cbf as cbf
    import control.rows as rows
    from control.safety import compile_kernels

    compile_kernels()
    kernels = (rows._obstacle_tick, cbf._finite_and_nonnegative, backup._first_plan, backup._near_obstacles)
    before = [len(k.signatures) for k in kernels]
    arr = np.zeros((3, 8))
    arr[:, 0] = (1.0, 2.0, 3.0)
    arr[:, 6] = 0.2
    obs = ObstacleSet(arr[:, 0:2], arr[:, 2:4], arr[:, 4:6], arr[:, 6])
    assert obs.radius_m.flags.c_contiguous and obs.pva.flags.c_contiguous
    for kind in KINDS:
        f = SafetyFilter(make_model(kind), InputBox.from_limits(LIMITS[kind], kind), SafetyParams(), 0.1, LIMITS[kind])
        x = np.zeros(len(f.model.state_names))
        if kind != "quadrotor":
            x[3] = 0.5
        f.filter(x, np.zeros(2), obs)
    assert [len(k.signatures) for k in kernels] == before

