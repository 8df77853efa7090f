"""Randomized Monte Carlo of the safety filter in the closed loop (fixed seeds, real ProxSuite).

Per vehicle kind, at least 200 episodes, each with one moving obstacle (constant velocity or circular motion,
Assumption ass:obstacle_motion) on a genuine collision course: the same episode run without the safety filter
makes the disks overlap (checked, and episodes that would not collide are discarded). The matched disturbance is
a bang-bang square wave with ||d(t)||_inf = d_bar at EVERY instant (at the bound, not merely below it). Every
episode starts in the safe set of the enforced barrier (h_c3bf >= 0 for the inflated disk, clearance >= 0.3 m).
The obstacle state is the truth (estimator = "truth") and the state is measured without noise, so what is tested is
the filter's guarantee itself (the estimator has its own tests; the examples run with it).

Asserted:
- zero collisions: the true clearance (centre distance minus combined radius), evaluated at every physics step
  (1 kHz), never goes below 0;
- forward invariance (Theorem thm:main_tv): once an obstacle row is enforced as a C3BF row with h >= 0, h of the
  true obstacle stays >= -1e-6 at every tick that follows a tick where the QP was feasible, for as long as the row
  stays on. With activation = "always" (quadrotor) every row is on from t = 0, so this is h >= -1e-6 at every tick
  after a feasible one. Rovers use their example's "approaching" rule (a row may switch on already violated;
  then the C3BF (recovery = "c3bf") or the distance barrier pulls it back, and the invariance claim starts once
  h >= 0 again).

Budget: about 45 s on one core for the four batches.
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
from mission.simulate import Episode, ObstacleTruth, SimResult, SquareDisturbance, simulate_batch
from sitl.scripted import Circle, ConstantVelocity

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
EPISODES = 200
H_TOL = 1e-6

#: Found by this Monte Carlo, reported to the owner of control/safety.py: with circular obstacles that curve
#: into the car, the hard C3BF row overrides the soft speed floor and the soft steering barrier; the car brakes
#: through v = 0 and reverses (to -1.5 m/s) with |delta3| driven to ~pi/2 (limit 0.4 rad), h_v becomes singular,
#: ProxSuite stops converging and the braking fallback cannot avoid the obstacle (6 of 200 episodes collide; no
#: config setting tried (rho, gamma, gamma_soft, sensing radius, recovery) removes it).
ACKERMANN_CIRCLE_FAILURE = ("Ackermann vs circular obstacles: soft speed floor / steering barrier overridden, car "
                            "reverses, QP fallback, collisions (control.safety)")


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
    known_failure: str = ""            # non-empty: the campaign is expected to fail for this reason (strict xfail)


CAMPAIGNS = [
    Campaign("quadrotor", "drone_circle_obstacle.toml", 5.0, (1.5, 3.5), (0.2, 1.0), False, 101,
             (("activation", "always"),)),
    Campaign("ackermann", "ackermann_circle_obstacle.toml", 5.0, (1.5, 3.5), (0.2, 1.0), True, 202,
             motions=("constant_velocity",)),
    Campaign("ackermann", "ackermann_circle_obstacle.toml", 5.0, (1.5, 3.5), (0.2, 1.0), True, 203,
             known_failure=ACKERMANN_CIRCLE_FAILURE),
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


def invariance_violations(r: SimResult) -> np.ndarray:
    """Per episode: ticks k where h_true[k] < -H_TOL although tick k-1 was a feasible, enforced C3BF tick of a
    segment that had reached h >= 0 (the forward-invariance claim)."""
    h = r.h_true[..., 0]
    enforced = r.on[..., 0] & ~r.recovering[..., 0] & r.ok
    in_segment = np.zeros(r.batch, bool)
    bad = np.zeros(r.batch, np.int64)
    for k in range(r.t.size):
        if k:
            bad += in_segment & ~(h[:, k] >= -H_TOL)
        in_segment = enforced[:, k] & (in_segment | (h[:, k] >= 0.0))
    return bad


def _param(c: Campaign) -> Any:
    marks = [pytest.mark.xfail(reason=c.known_failure, strict=True)] if c.known_failure else []
    return pytest.param(c, id=f"{c.kind}-{c.seed}", marks=marks)


@pytest.mark.slow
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
    bad = invariance_violations(r)
    h = r.h_true[..., 0]
    print(f"\n{c.kind} seed {c.seed} ({', '.join(f'{k}={v}' for k, v in c.safety) or 'example settings'}): "
          f"{len(episodes)} collision-course episodes of {c.duration_s} s; collisions {int((min_clear < 0).sum())}; "
          f"min clearance {min_clear.min():.4f} m; invariance violations {int(bad.sum())} ticks in "
          f"{int((bad > 0).sum())} episodes; min h after a feasible tick {np.nanmin(np.where(r.ok[:, :-1], h[:, 1:], np.inf)):.3g}; "
          f"QP fallbacks {int(r.fallback.sum())} ticks in {int(r.fallback.any(axis=1).sum())} episodes; "
          f"recovering ticks {int(r.recovering.sum())}; filter active in {int(r.on.any(axis=(1, 2)).sum())} episodes")

    assert r.on.any(axis=(1, 2)).all()  # every episode needed the filter
    assert (min_clear >= 0.0).all(), f"collisions in episodes {np.flatnonzero(min_clear < 0)[:10]}"
    assert not bad.any(), f"h < -{H_TOL} after feasible ticks in episodes {np.flatnonzero(bad)[:10]}"
    if dict(c.safety).get("activation") == "always":
        # rows on from t = 0 with h(0) >= 0: h >= -1e-6 at every tick that follows a feasible one
        assert (h[:, 1:] >= -H_TOL)[r.ok[:, :-1]].all()
        assert r.ok.all()
