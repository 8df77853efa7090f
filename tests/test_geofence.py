"""control.geofence: keep-in / keep-out regions as hard second-order barrier rows of the safety filter's QP, and the
rovers' fence-aware backup check. Real ProxSuite, real models.

- Geometry and validation (errors name the field; ``contains``).
- The rows against finite differences along the TRUE motion (native dynamics, RK4), as tests/test_cbf.py does for the
  obstacle rows: A w - b = h_ddot + (k1 + k2) h_dot + k1 k2 h - ||A||_1 d_bar.
- Closed loops per vehicle kind in which an obstacle pushes the vehicle toward the fence: the robot disk never
  leaves the keep-in region (checked at every 1 ms physics step), and it never touches the obstacle, or the tick is
  a flagged fallback with its reason. A Monte Carlo of 200 episodes per kind of that scene carries the campaign
  marker (``pytest -m campaign tests/test_geofence.py -s`` prints the numbers); the default suite runs 5 per kind.
  Measured (200 episodes per kind, disturbance at the bound): 0 exits; min distance of the robot disk to the fence
  0.080 m (quad), 0.049 m (diff drive), 0.084 m (Ackermann); collisions 0 / 3 / 1, every contact step inside a
  flagged fallback, and in each of those 4 episodes the filter without the fence avoids the obstacle only by
  leaving the region (by 0.16, 0.17, 0.01 and 1.19 m): the case where both cannot hold. Without the fence 192 of
  200 diff-drive and 149 of 200 Ackermann episodes leave it.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np
import pytest

from control.cbf import ObstacleSet
from control.geofence import Box, ConvexPolygon, FenceRows, Geofence
from control.kinematics import kinematics_of
from control.models import make_model
from control.safety import InputBox, SafetyFilter, SafetyParams
from sim.physics import SquareDisturbance, rk4_step
from tests.test_safety import KINDS, LIMITS

ROBOT_R = 0.2
T = 0.02
SUB = 20


# ---------------------------------------------------------------------------------------------- geometry


def test_polygon_box_and_fence_validation_name_the_field():
    with pytest.raises(ValueError, match="ConvexPolygon.vertices_enu_m must have shape"):
        ConvexPolygon(np.zeros((2, 2)))
    with pytest.raises(ValueError, match="counter-clockwise"):
        ConvexPolygon([[0, 0], [0, 1], [1, 1], [1, 0]])
    with pytest.raises(ValueError, match="not convex"):
        ConvexPolygon([[0, 0], [2, 0], [1, 0.5], [2, 2], [0, 2]])
    with pytest.raises(ValueError, match="non-finite"):
        ConvexPolygon([[0, 0], [1, 0], [np.nan, 1]])
    with pytest.raises(ValueError, match="coincide"):
        ConvexPolygon([[0, 0], [1, 0], [1, 0], [0, 1]])
    with pytest.raises(ValueError, match="lower_enu_m < upper_enu_m"):
        Box([0, 0], [0, 1])
    with pytest.raises(ValueError, match="Geofence.margin_m"):
        Geofence(Box([0, 0], [1, 1]), margin_m=-0.1)
    with pytest.raises(ValueError, match=r"Geofence.keep_out\[0\]"):
        Geofence(None, keep_out=([[0, 0], [1, 0], [0, 1]],))
    with pytest.raises(ValueError, match="Geofence.keep_in"):
        Geofence(keep_in=[[0, 0], [1, 0], [0, 1]])
    with pytest.raises(ValueError, match="geofence"):
        SafetyFilter(make_model("quadrotor"), InputBox.from_limits(LIMITS["quadrotor"], "quadrotor"),
                     geofence="box")


def test_contains_and_clearance():
    fence = Geofence(Box([-2, -1], [3, 2]), keep_out=(ConvexPolygon([[0, 0], [1, 0], [0.5, 1]]),), margin_m=0.1)
    assert fence.contains([2.5, 1.5]) and fence.contains([2.5, 1.5], margin=0.49)
    assert not fence.contains([2.5, 1.5], margin=0.51)
    assert not fence.contains([3.1, 0.0]) and not fence.contains([0.5, 0.3])  # outside the box / in the triangle
    assert fence.clearance([-1.0, 0.5], 0.2) == pytest.approx(0.8)
    assert fence.clearance([0.5, -0.5], 0.0) == pytest.approx(0.5)               # below the triangle's base
    assert Geofence().contains([1e6, -1e6]) and Geofence().empty
    ki, ko, off = fence.halfplanes()
    assert ki.shape == (4, 3) and ko.shape == (3, 3) and off.tolist() == [0, 3]
    # the half-plane form: n.p <= b inside every edge of a convex polygon
    rng = np.random.default_rng(3)
    for p in rng.uniform(-3, 4, (200, 2)):
        inside_box = -2 <= p[0] <= 3 and -1 <= p[1] <= 2
        assert (np.all(ki[:, :2] @ p <= ki[:, 2])) == inside_box


# ---------------------------------------------------------------------------------------------- rows


def _state(model, rng):
    return model.state_from_pose(rng.uniform(-1, 1, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 2.0),
                                 rng.uniform(-0.35, 0.35))


@pytest.mark.parametrize("kind", KINDS)
def test_fence_rows_are_the_second_order_condition_along_the_true_motion(kind):
    """For every wall (keep-in edges, a keep-out polygon's separating edge) and random states and total inputs
    w = u + d: A w - b = h_ddot + (k1 + k2) h_dot + k1 k2 h - ||A||_1 d_bar, h_ddot and h_dot by central finite
    differences of the true distance along the native dynamics."""
    model = make_model(kind)
    rng = np.random.default_rng({"quadrotor": 1, "diffdrive": 2, "ackermann": 3}[kind])
    k1, k2, d_bar, margin = 1.5, 2.5, 0.2, 0.05
    fence = Geofence(Box([-3, -3], [3, 3]), keep_out=(ConvexPolygon([[1.5, -0.5], [2.5, -0.5], [2.5, 0.5], [1.5, 0.5]]),),
                     margin_m=margin)
    rows = FenceRows(fence, ROBOT_R, k1, k2, d_bar, rows_within_m=100.0)
    kin = kinematics_of(model)
    checked = 0
    for _ in range(15):
        x0 = _state(model, rng)
        w = rng.uniform(-1.5, 1.5, 2)
        got, dist, _ = rows.rows(kin(x0))
        assert len(got) == rows.n_rows == 5

        def h_of(t_s):
            x = rk4_step(model.native_dynamics, x0, w, t_s) if t_s else x0
            return np.array(rows.rows(kin(x))[1]) - margin   # distance of the disk less margin, per slot

        dd = 1e-4
        hp, h0, hm = h_of(dd), h_of(0.0), h_of(-dd)
        for slot, a0, a1, b in got:
            hdot = (hp[slot] - hm[slot]) / (2 * dd)
            hddot = (hp[slot] - 2 * h0[slot] + hm[slot]) / dd**2
            lhs = a0 * w[0] + a1 * w[1] - b
            rhs = hddot + (k1 + k2) * hdot + k1 * k2 * h0[slot] - (abs(a0) + abs(a1)) * d_bar
            assert lhs == pytest.approx(rhs, rel=1e-4, abs=1e-4), (kind, slot)
            checked += 1
        assert min(dist) == pytest.approx(fence.clearance(model.position(x0), ROBOT_R), abs=1e-12)
    assert checked == 75


def test_fence_rows_enter_the_qp_and_bind():
    """A quadrotor flying at a wall with a nominal that accelerates into it: the fence row binds, the answer is the
    projection onto it (independently computed), and qp_data carries the row after the obstacle block."""
    lim = LIMITS["quadrotor"]
    f = SafetyFilter(make_model("quadrotor"), InputBox.from_limits(lim, "quadrotor"),
                     SafetyParams(d_bar=0.1, fence_k1=2.0, fence_k2=2.0), ROBOT_R, lim,
                     geofence=Geofence(Box([-5, -5], [1.0, 5]), margin_m=0.05))
    x = np.array([0.2, 0.0, 0.8, 0.0])
    res = f.filter(x, np.array([2.0, 0.5]), ObstacleSet.empty())
    assert res.ok and res.fence_active.tolist() == [False, True, False, False]
    h, hd = 1.0 - 0.2 - ROBOT_R - 0.05, -0.8
    # row (m = (-1, 0)): -u_x >= -(k1 + k2) h_dot - k1 k2 h + d_bar, i.e. u_x <= (k1 + k2) h_dot + k1 k2 h - d_bar
    ux_max = 4.0 * hd + 4.0 * h - 0.1
    assert res.u[0] == pytest.approx(ux_max, abs=1e-7) and res.u[1] == pytest.approx(0.5, abs=1e-7)
    C, l = f.qp_data()[2], f.qp_data()[3]
    mo = f.params.max_obstacles
    assert C.shape[0] == mo + 4 + f.n_soft and np.allclose(C[mo + 1, :2], [-1.0, 0.0])
    assert res.fence_clearance_m == pytest.approx(1.0 - 0.2 - ROBOT_R)


# ---------------------------------------------------------------------------------------------- closed loop


@dataclass(frozen=True)
class Scene:
    """A vehicle driving along the top wall of a keep-in box, an obstacle coming from ahead and below on a course
    that pushes it toward the wall (its natural dodge is outward)."""

    x0: np.ndarray
    obstacle_p: np.ndarray
    obstacle_v: np.ndarray
    obstacle_r: float


FENCE = Geofence(Box([-2.0, -2.5], [14.0, 1.0]), margin_m=0.05)
SPEED = {"quadrotor": 0.8, "diffdrive": 0.6, "ackermann": 1.0}


def scenes(kind: str, n: int, seed: int) -> list[Scene]:
    rng = np.random.default_rng(seed)
    model = make_model(kind)
    out = []
    for _ in range(n):
        y0 = rng.uniform(0.35, 0.6)                        # 0.15-0.4 m from the wall (disk edge)
        v = SPEED[kind] * rng.uniform(0.8, 1.2)
        x0 = model.state_from_pose([0.0, y0], 0.0, v, 0.0)
        t_hit = rng.uniform(2.0, 4.0)
        hit = np.array([v * t_hit, y0 + rng.uniform(-0.15, 0.1)])
        ang = rng.uniform(math.radians(100), math.radians(170))   # from ahead-below, heading up-left
        ov = rng.uniform(0.3, 0.8) * np.array([math.cos(ang), math.sin(ang)])
        op = hit - ov * t_hit
        out.append(Scene(x0, op, ov, rng.uniform(0.15, 0.3)))
    return out


def fence_clearances(points: np.ndarray, radius_m: float) -> np.ndarray:
    """FENCE.clearance(p, radius_m) of every row of ``points`` (B, 2) in one numpy expression: FENCE is a keep-in
    polygon only, so it is ConvexPolygon.signed_distance (the min over the edges of c - n . p) less the radius.
    The closed loops below evaluate it at every physics step (test_fence_clearances_equal_the_fence_s checks it)."""
    hp = FENCE.keep_in.halfplanes
    return np.min(hp[:, 2] - (points[:, 0:1] * hp[:, 0] + points[:, 1:2] * hp[:, 1]), axis=1) - radius_m


def test_fence_clearances_equal_the_fence_s() -> None:
    assert FENCE.keep_in is not None and not FENCE.keep_out
    pts = np.random.default_rng(5).uniform([-4.0, -4.5], [16.0, 3.0], (500, 2))  # inside, outside, past corners
    ref = np.array([FENCE.clearance(q, ROBOT_R) for q in pts])
    np.testing.assert_allclose(fence_clearances(pts, ROBOT_R), ref, rtol=0.0, atol=1e-12)
    assert (ref < 0).any() and (ref > 0).any()


def fly(kind: str, episodes: list[Scene], duration_s: float = 8.0, seed: int = 0, use_fence: bool = True) -> dict:
    """Batched closed loop: a speed-and-lane-keeping nominal (straight along +x at the start speed) through the
    filter with the fence, RK4 at 1 kHz, the disturbance at the bound (bang-bang), the Ackermann's steering servo
    saturated. Returns per-episode min fence clearance and min obstacle clearance (every physics step), the
    fallback ticks by reason, and whether each collision tick was flagged."""
    lim, model = LIMITS[kind], make_model(kind)
    box = InputBox.from_limits(lim, kind)
    d_bar = 0.1
    params = SafetyParams(d_bar=d_bar, sensing_radius_m=3.0, control_period_s=T,
                          activation="always" if kind == "quadrotor" else "approaching")
    filters = [SafetyFilter(model, box, params, ROBOT_R, lim, geofence=FENCE if use_fence else None) for _ in episodes]
    B = len(episodes)
    x = np.stack([e.x0 for e in episodes])
    lane = x[:, 1].copy()
    speed = np.array([float(model.speed(e.x0)) for e in episodes])
    dist = SquareDisturbance(d_bar, B, seed=seed)
    op = np.stack([e.obstacle_p for e in episodes])
    ov = np.stack([e.obstacle_v for e in episodes])
    orad = np.array([e.obstacle_r for e in episodes])
    fence_min = np.full(B, np.inf)
    clear_min = np.full(B, np.inf)
    reasons: Counter = Counter()
    unflagged_contact = 0
    ticks = int(duration_s / T)
    u = np.zeros((B, 2))
    fallback_now = np.zeros(B, bool)
    for k in range(ticks):
        t = k * T
        for b in range(B):
            xb = x[b]
            pos = model.position(xb)
            vel = model.velocity(xb)
            if kind == "quadrotor":
                u_nom = np.array([1.5 * (speed[b] - vel[0]), 2.0 * (lane[b] - pos[1]) - 2.0 * vel[1]])
            else:
                hd = float(model.heading(xb))
                err = math.atan2(math.sin(-hd), math.cos(-hd)) + 0.8 * (lane[b] - pos[1])
                u2 = 2.5 * err - (xb[4] * 5.0 if kind == "ackermann" else 0.0)
                u_nom = np.array([1.5 * (speed[b] - xb[3]), u2])
            obs = ObstacleSet(op[b:b + 1] + ov[b:b + 1] * t, ov[b:b + 1], np.zeros((1, 2)), orad[b:b + 1])
            res = filters[b].filter(xb, u_nom, obs)
            u[b] = res.u
            fallback_now[b] = res.fallback
            if res.fallback:
                reasons[res.fallback_reason or res.status] += 1
        for s in range(SUB):
            ts = t + s * T / SUB
            x = rk4_step(model.native_dynamics, x, u + dist(ts, x), T / SUB)
            if kind == "ackermann":
                np.clip(x[:, 4], -lim.steer_max_rad, lim.steer_max_rad, out=x[:, 4])
            p = model.position(x)
            fence_min = np.minimum(fence_min, fence_clearances(p, ROBOT_R))
            c = np.linalg.norm(op + ov * (ts + T / SUB) - p, axis=1) - orad - ROBOT_R
            unflagged_contact += int(((c < 0.0) & ~fallback_now).sum())
            clear_min = np.minimum(clear_min, c)
    return {"fence_min": fence_min, "clear_min": clear_min, "reasons": reasons, "unflagged_contact": unflagged_contact,
            "fallback_ticks": sum(reasons.values()), "ticks": ticks * B}


def _summary(kind: str, out: dict, n: int, seconds: float) -> str:
    return (f"{kind}: {n} episodes, {out['ticks']} ticks in {seconds:.1f} s; exits {int((out['fence_min'] < 0).sum())}; "
            f"min distance to the fence {out['fence_min'].min():.4f} m; collisions {int((out['clear_min'] < 0).sum())} "
            f"(unflagged contact steps {out['unflagged_contact']}); min clearance {out['clear_min'].min():.4f} m; "
            f"fallback ticks {out['fallback_ticks']} by reason {dict(out['reasons'])}")


def _assert_fenced(out: dict) -> None:
    assert (out["fence_min"] >= 0.0).all(), out["fence_min"].min()          # 0 exits, at every physics step
    assert out["unflagged_contact"] == 0                                     # 0 collisions, or a flagged fallback


def _fly_fenced(kind: str, n: int, seed: int) -> None:
    """n scenes of one kind with the fence: print the summary, assert 0 exits and no unflagged contact."""
    eps = scenes(kind, n, seed=seed)
    t0 = time.perf_counter()
    out = fly(kind, eps, seed=seed)
    print("\n" + _summary(kind, out, len(eps), time.perf_counter() - t0))
    _assert_fenced(out)


@pytest.mark.parametrize("kind", KINDS)
def test_an_obstacle_pushing_toward_the_fence_never_pushes_the_vehicle_out(kind):
    _fly_fenced(kind, 5, seed=11)


def test_without_the_fence_the_same_scenes_leave_the_region():
    """The scenes are genuine: the same loops with the filter unaware of the fence leave the keep-in box (the
    obstacle pushes the vehicle out)."""
    exits = {kind: int((fly(kind, scenes(kind, 5, seed=11), seed=11, use_fence=False)["fence_min"] < 0).sum())
             for kind in KINDS}
    assert min(exits.values()) >= 1, exits


@pytest.mark.campaign
@pytest.mark.parametrize("kind", KINDS)
def test_fence_monte_carlo(kind):
    _fly_fenced(kind, 200, seed=2024)


# ---------------------------------------------------------------------------------------------- fence-aware backup


def test_fence_clearance_of_a_path_is_exact_inside_and_a_lower_bound_outside():
    """control.backup's fence clearance of piecewise-linear paths against dense sampling of the segments: exact for
    the keep-in box (linear along a segment), a lower bound for a keep-out polygon (and within the segment length
    of the dense value)."""
    from control.backup import _fence_clearance

    rng = np.random.default_rng(4)
    fence = Geofence(Box([-2, -2], [2, 2]), keep_out=(ConvexPolygon([[0.2, 0.2], [0.8, 0.2], [0.5, 0.9]]),))
    ki, ko, off = fence.halfplanes()
    s = np.linspace(0.0, 1.0, 201)
    for _ in range(40):
        pts = rng.uniform(-2.2, 2.2, (6, 2))
        P = (pts[:, 0] + 1j * pts[:, 1])[None, :]
        out = np.empty(1)
        _fence_clearance(P, ki, np.zeros((0, 3)), np.zeros(1, np.int64), 0.1, out)
        dense_pts = (pts[:-1, None, :] + s[None, :, None] * (pts[1:] - pts[:-1])[:, None, :]).reshape(-1, 2)
        ki_only = Geofence(fence.keep_in)
        dense = [ki_only.clearance(q, 0.1) for q in dense_pts]
        assert out[0] == pytest.approx(min(dense), abs=1e-12)
        _fence_clearance(P, np.zeros((0, 3)), ko, off, 0.1, out)
        ko_only = Geofence(None, fence.keep_out)
        dense = [ko_only.clearance(q, 0.1) for q in dense_pts]
        seg = float(np.abs(np.diff(P[0])).max())
        assert out[0] <= min(dense) + 1e-12 and out[0] >= min(dense) - seg


@pytest.mark.parametrize("kind", ["ackermann", "diffdrive"])
def test_backup_check_accepts_only_plans_that_stay_inside_the_fence(kind):
    """Random rover states near the walls of a keep-in box with a keep-out square, no obstacle: whenever the
    fence-aware check accepts u (or applies a backup it calls valid), the plan that justified it, rolled out and
    checked against the fence independently (dense sampling of its segments), keeps the robot disk >= clearance_m
    inside; and the check does replace inputs that drive out."""
    from control.backup import BackupParams, Gatekeeper, RoverLimits

    lim, model = LIMITS[kind], make_model(kind)
    fence = Geofence(Box([-3, -3], [3, 3]), keep_out=(ConvexPolygon([[0.5, -0.5], [1.5, -0.5], [1.5, 0.5], [0.5, 0.5]]),))
    turn = lim.steer_max_rad if kind == "ackermann" else lim.yaw_rate_max_radps
    g = Gatekeeper(kind, RoverLimits(lim.v_min_mps, lim.v_max_mps, lim.accel_max_mps2, turn, lim.steer_rate_max_radps),
                   BackupParams(), ROBOT_R, getattr(model, "l_r_m", 0.0), getattr(model, "kappa", 0.0),
                   fence=fence.halfplanes())
    rng = np.random.default_rng(9)
    lo, hi = np.array(lim.input_box(kind))
    replaced = checked = 0
    s = np.linspace(0.0, 1.0, 5)
    for _ in range(100):
        g.reset()
        # near a random wall of the box, heading roughly at it, fast
        wall = rng.integers(4)
        out_dir = [0.0, np.pi / 2, np.pi, -np.pi / 2][wall]
        along = rng.uniform(-2.0, 2.0)
        depth = rng.uniform(0.4, 1.2)
        p = {0: (3 - depth, along), 1: (along, 3 - depth), 2: (-3 + depth, along), 3: (along, -3 + depth)}[wall]
        x = model.state_from_pose(p, out_dir + rng.uniform(-0.6, 0.6), rng.uniform(0.6, 1.5) * lim.v_max_mps / 1.5,
                                  rng.uniform(-0.3, 0.3))
        if fence.clearance(model.position(x), ROBOT_R) < 0.1:
            continue
        u = rng.uniform(lo, hi)
        d = g.check(x, u, T, lo, hi, np.zeros((0, 3, 2)), np.zeros(0))
        replaced += d.override
        if d.override and not d.valid:
            assert d.fence_m < g.params.clearance_m
            continue
        plan = g.family[d.committed:d.committed + 1] if not d.override else d.plan[None, :]
        u0 = u[None, :] if not d.override else d.u[None, :]
        P, _ = g.rollout(x, u0, plan if not d.override else g.continuation(plan, 0.0), T)
        pts = np.stack([P[0].real, P[0].imag], -1)
        dense = min(fence.clearance(pts[i] + t * (pts[i + 1] - pts[i]), ROBOT_R) for i in range(len(pts) - 1) for t in s)
        assert dense >= g.params.clearance_m - 1e-9, (dense, d)
        checked += 1
    assert checked >= 15 and replaced >= 3, (checked, replaced)
