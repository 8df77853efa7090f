"""Randomized Monte Carlo of the safety filter in the closed loop (fixed seeds, real ProxSuite).

Per vehicle kind, at least 200 episodes, each with one moving obstacle (constant velocity or circular motion,
Assumption ass:obstacle_motion) on a genuine collision course: the same episode run without the safety filter
makes the disks overlap (checked, and episodes that would not collide are discarded). The matched disturbance is
a bang-bang square wave with ||d(t)||_inf = d_bar at EVERY instant (at the bound, not merely below it). Every
episode starts in the safe set of the enforced barrier (h_c3bf >= 0 for the inflated disk, clearance >= 0.3 m).
The obstacle state is the truth (estimator = "truth") and the state is measured without noise, so what is tested is
the filter's guarantee itself (the estimator has its own tests; the examples run with it).

The rovers fly their real limits: the simulated steering servo saturates at |delta3| <= steer_max, and the filter
keeps v >= v_min and |delta3| <= steer_max as hard per-tick bounds (control.state_limits), so when the QP is
infeasible it applies the least-violation input (control.least_violation), and a backup-maneuver check
(control.backup) replaces inputs that would leave no collision-free continuation. Those ticks are fallbacks
(ok False) and are counted in the printed table.

Asserted:
- zero collisions: the true clearance (centre distance minus combined radius), evaluated at every physics step
  (1 kHz), never goes below 0;
- the rovers' state limits: v >= v_min (Assumption ass:forward_motion) and, for the Ackermann, |delta3| <=
  steer_max at every tick (no reversing, no steering past the servo: the failure this file once xfailed);
- the ProxSuite iterations reported per tick stay within SafetyResult's documented bound;
- forward invariance (Theorem thm:main_tv): once an obstacle row is enforced as a C3BF row with h >= 0, h of the
  true obstacle stays >= -1e-6 at every tick that follows a tick where the QP was feasible, for as long as the row
  stays on. With activation = "always" (quadrotor) every row is on from t = 0, so this is h >= -1e-6 at every tick
  after a feasible one. Rovers use their example's "approaching" rule (a row may switch on already violated;
  then the C3BF (recovery = "c3bf") or the distance barrier pulls it back, and the invariance claim starts once
  h >= 0 again).

Budget: about 60 s of CPU for the five batches on a quiet machine (3.5 min on a loaded one): they carry the campaign
marker (``pytest -m campaign``); the default suite runs the fast subset of the larger campaign of bench.campaign
(tests/test_campaign.py: 1-3 obstacles of mixed motions, the estimator in the loop, noisy states), which covers these
single-obstacle episodes' settings as one of its variants.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from control.cbf import c3bf_value
from mission.config import MissionConfig, load_config
from mission.simulate import Episode, ObstacleTruth, SimResult, simulate_batch
from sim.physics import SquareDisturbance
from sim.scripted import Circle, ConstantVelocity

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
EPISODES = 200
H_TOL = 1e-6

#: Campaign 203 (Ackermann vs circular obstacles) was a strict xfail until the filter enforced the car's limits:
#: the hard C3BF row overrode the soft speed floor and steering barrier, the car braked through v = 0 and
#: reversed with |delta3| ~ pi/2, and 5 of 200 episodes collided. With the limits hard and nothing else, 28 of
#: 200 collided (the car slowed to v_min in front of obstacles that kept coming), although from each episode's
#: initial state a constant maneuver within the limits stays clear: the backup-maneuver check removed them.


@dataclass(frozen=True)
class Campaign:
    kind: str
    case: str
    duration_s: float
    t_hit_s: tuple[float, float]       # when the obstacle would meet the reference point
    speed_mps: tuple[float, float]     # obstacle speed
    from_ahead: bool                   # rovers cannot stop: the obstacle comes from ahead of the reference
    seed: int
    safety: tuple[tuple[str, Any], ...] = ()
    motions: tuple[str, ...] = ("constant_velocity", "circle")


CAMPAIGNS = [
    Campaign("quadrotor", "drone_circle_obstacle.toml", 5.0, (1.5, 3.5), (0.2, 1.0), False, 101,
             (("activation", "always"),)),
    Campaign("ackermann", "ackermann_circle_obstacle.toml", 5.0, (1.5, 3.5), (0.2, 1.0), True, 202,
             motions=("constant_velocity",)),
    Campaign("ackermann", "ackermann_circle_obstacle.toml", 5.0, (1.5, 3.5), (0.2, 1.0), True, 203),
    Campaign("diffdrive", "diffdrive_lissajous_obstacle.toml", 8.0, (3.0, 6.0), (0.05, 0.16), True, 303),
    Campaign("diffdrive", "diffdrive_lissajous_obstacle.toml", 8.0, (3.0, 6.0), (0.05, 0.16), True, 304,
             (("sensing_radius_m", 3.0),)),
]


def prepared(c: Campaign) -> tuple[MissionConfig, Any]:
    cfg = load_config(EXAMPLES / c.case)
    veh = cfg.vehicles[0]
    assert veh.kind == c.kind
    veh = dataclasses.replace(
        veh, safety=dataclasses.replace(veh.safety, **dict(c.safety)),
        disturbance=dataclasses.replace(veh.disturbance, position_noise_std_m=0.0, velocity_noise_std_mps=0.0))
    return cfg, veh


def candidates(c: Campaign, veh: Any, n: int, rng: np.random.Generator) -> list[Episode]:
    """Obstacles that reach the reference point p_ref(t_hit) at t_hit, starting in the enforced safe set."""
    model, ref = veh.make_model(), veh.make_reference()
    x0 = veh.initial_state(model, ref)
    p0, v0 = model.position(x0), model.velocity(x0)
    out: list[Episode] = []
    for _ in range(200 * n):
        if len(out) == n:
            break
        t_hit = rng.uniform(*c.t_hit_s)
        s = ref(t_hit)
        speed = rng.uniform(*c.speed_mps)
        if c.from_ahead:
            heading = np.arctan2(s.v[1], s.v[0]) + np.pi + rng.uniform(-np.pi / 2, np.pi / 2)
        else:
            heading = rng.uniform(0.0, 2.0 * np.pi)
        radius = rng.uniform(0.15, 0.35)
        if rng.choice(c.motions) == "constant_velocity":
            v = speed * np.array([np.cos(heading), np.sin(heading)])
            motion: Any = ConstantVelocity(tuple(s.p - v * t_hit), tuple(v))
        else:  # circular motion through p_hit at t_hit, moving along `heading` there
            R = rng.uniform(0.5, 1.5)
            w = speed / R * rng.choice([-1.0, 1.0])
            phase = heading - np.sign(w) * np.pi / 2  # position angle whose tangent is `heading`
            centre = s.p - R * np.array([np.cos(phase), np.sin(phase)])
            motion = Circle(tuple(centre), R, w, phase - w * t_hit)
        po, vo, _ = motion.state(0.0)
        r_enforced = radius + veh.radius_m + veh.safety.margin_m
        if np.linalg.norm(po - p0) - r_enforced < 0.3 or float(c3bf_value(po - p0, vo - v0, r_enforced)) < 0.0:
            continue
        out.append(Episode(x0, (ObstacleTruth(f"o{len(out)}", radius, motion, "truth"),)))
    if len(out) < n:
        raise RuntimeError(f"{c.kind}: only {len(out)} of {n} candidate episodes start in the safe set")
    return out


def invariance_violations(r: SimResult) -> tuple[np.ndarray, float]:
    """Per episode: ticks k where h_true[k] < -H_TOL although tick k-1 was a feasible, enforced C3BF tick of a
    segment that had reached h >= 0 (the forward-invariance claim); and the min of h over all those ticks k."""
    h = r.h_true[..., 0]
    enforced = r.on[..., 0] & ~r.recovering[..., 0] & r.ok
    in_segment = np.zeros(r.batch, bool)
    bad = np.zeros(r.batch, np.int64)
    h_min = np.inf
    for k in range(r.t.size):
        if k:
            bad += in_segment & ~(h[:, k] >= -H_TOL)
            if in_segment.any():
                h_min = min(h_min, float(np.min(h[in_segment, k])))
        in_segment = enforced[:, k] & (in_segment | (h[:, k] >= 0.0))
    return bad, h_min


def _param(c: Campaign) -> Any:
    return pytest.param(c, id=f"{c.kind}-{c.seed}")


@pytest.mark.campaign
@pytest.mark.parametrize("c", [_param(c) for c in CAMPAIGNS])
def test_monte_carlo_no_collision_and_invariance(c: Campaign) -> None:
    cfg, veh = prepared(c)
    rng = np.random.default_rng(c.seed)
    pool = candidates(c, veh, int(1.5 * EPISODES), rng)
    mocap = dataclasses.replace(cfg.mocap, position_noise_std_m=0.0, dropout=0.0)
    d_bar = float(veh.disturbance.d_bar)
    assert d_bar > 0

    free = simulate_batch(veh, cfg.run, pool, duration_s=c.duration_s, mocap=mocap, seed=c.seed,
                          disturbance=SquareDisturbance(d_bar, len(pool), seed=c.seed), safety_filter=False)
    on_course = (free.min_clearance < 0.0).any(axis=1)
    episodes = [ep for ep, hit in zip(pool, on_course) if hit][:EPISODES]
    assert len(episodes) >= EPISODES, f"only {len(episodes)} collision courses in {len(pool)} candidates"

    r = simulate_batch(veh, cfg.run, episodes, duration_s=c.duration_s, mocap=mocap, seed=c.seed,
                       disturbance=SquareDisturbance(d_bar, len(episodes), seed=c.seed + 1))
    assert np.allclose(r.d_max, d_bar)  # at the bound at every tick

    min_clear = r.min_clearance.min(axis=1)
    bad, h_inv = invariance_violations(r)
    h = r.h_true[..., 0]
    backup = r.status == "backup"  # QP solved, its u* replaced by a backup maneuver
    qp_failed = r.fallback & ~backup
    print(f"\n{c.kind} seed {c.seed} ({', '.join(f'{k}={v}' for k, v in c.safety) or 'example settings'}): "
          f"{len(episodes)} collision-course episodes of {c.duration_s} s ({r.ok.size} ticks); "
          f"collisions {int((min_clear < 0).sum())}; min clearance {min_clear.min():.4f} m; "
          f"fallback ticks {int(r.fallback.sum())} in {int(r.fallback.any(axis=1).sum())} episodes "
          f"(QP infeasible/failed {int(qp_failed.sum())}, backup over a solved QP {int(backup.sum())}); "
          f"invariance violations {int(bad.sum())} ticks; min h in the invariance segments after feasible ticks "
          f"{h_inv:.3g}; recovering ticks {int(r.recovering.sum())}; max ProxSuite iterations per tick "
          f"{int(r.iterations.max())}; "
          f"filter active in {int(r.on.any(axis=(1, 2)).sum())} episodes")

    assert r.on.any(axis=(1, 2)).all()  # every episode needed the filter
    sp = veh.safety_params(cfg.run.control_rate_hz)  # SafetyResult.iterations: inner, <= 3 solves x cap x (in + 1)
    assert r.iterations.max() <= 3 * sp.qp_max_iter * (sp.qp_max_iter_in + 1), r.iterations.max()
    if c.kind != "quadrotor":  # the rovers' limits held at every tick (true state)
        lim = veh.vehicle_limits()
        assert r.x[..., 3].min() >= lim.v_min_mps - 1e-9, r.x[..., 3].min()
        assert r.x[..., 3].max() <= lim.v_max_mps + 1e-9, r.x[..., 3].max()
        if c.kind == "ackermann":
            assert np.abs(r.x[..., 4]).max() <= lim.steer_max_rad + 1e-9, np.abs(r.x[..., 4]).max()
    assert (min_clear >= 0.0).all(), f"collisions in episodes {np.flatnonzero(min_clear < 0)[:10]}"
    assert not bad.any(), f"h < -{H_TOL} after feasible ticks in episodes {np.flatnonzero(bad)[:10]}"
    if dict(c.safety).get("activation") == "always":
        # rows on from t = 0 with h(0) >= 0: h >= -1e-6 at every tick that follows a feasible one
        assert (h[:, 1:] >= -H_TOL)[r.ok[:, :-1]].all()
        assert r.ok.all()
