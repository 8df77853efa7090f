"""The Monte Carlo campaign of bench.campaign: its episodes, its scoring, and a fast subset of it.

The default suite runs one episode of every variant (3 per vehicle kind) through the campaign's own code (true
and estimated obstacles, noisy states, the disturbance at the bound) and asserts what the full campaign asserts:
no collision, forward invariance where the Theorem's premises hold, the rovers' state limits on the exact-state
variants, ProxSuite within its iteration bound; that the draws cover 1-3 obstacles and every motion model is
checked on the draws alone (no simulation). ``pytest -m campaign`` runs a 12-episode-per-kind run in 2 worker
processes and the full campaign (1000 episodes per kind, the numbers of ``python -m bench.campaign``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench.campaign import KINDS, findings, load_saved, run_campaign
from bench.campaign_scenarios import (BY_NAME, MOTIONS, VARIANTS, TimedWaypoints, collision_courses,
                                      escape_clearance, free_clearance, invariance, make_episode, prepare,
                                      run_episode)
from mission.config import MocapConfig
from mission.simulate import Episode, ObstacleTruth, simulate_batch, waypoint_states
from sim.scripted import ConstantVelocity, Waypoints


def test_vectorized_waypoints_equal_the_scripted_motion_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    t = np.concatenate([np.linspace(0.0, 30.0, 301), [0.0, 1e-9]])
    for trial in range(60):
        pts = [tuple(rng.uniform(-3, 3, 2)) for _ in range(int(rng.integers(2, 5)))]
        if trial % 10 == 0:
            pts = pts[:1] * 2 + pts[1:]  # a zero-length segment
        w = Waypoints(tuple(pts), float(rng.uniform(0.0, 2.0)) if trial % 17 else 0.0, loop=bool(trial % 2))
        p, v, a = waypoint_states(w, t)
        for k in range(t.size):
            ps, vs, as_ = w.state(float(t[k]))
            assert np.array_equal(ps, p[k]) and np.array_equal(vs, v[k]) and np.array_equal(as_, a[k]), (trial, k)


def test_timed_waypoints_extend_the_first_leg_into_the_past() -> None:
    w = TimedWaypoints(((0.0, 0.0), (1.0, 0.0), (1.0, 1.0)), 0.5, loop=False)
    p, v, _ = w.states(np.array([-2.0, 0.0, 3.0]))
    assert np.allclose(p, [[-1.0, 0.0], [0.0, 0.0], [1.0, 0.5]]) and np.allclose(v, [[0.5, 0.0], [0.5, 0.0], [0.0, 0.5]])
    assert np.allclose(w.state(-2.0)[0], [-1.0, 0.0]) and np.allclose(w.state(3.0)[0], [1.0, 0.5])


def test_mocap_history_feeds_the_estimator_before_the_first_tick_and_on_step_sees_every_tick() -> None:
    prep = prepare(BY_NAME["quadrotor/estimated"])
    ob = ObstacleTruth("o", 0.2, ConstantVelocity((4.0, 4.0), (0.1, 0.0)), "auto")
    ep = Episode(prep.x0, (ob,))
    mocap = MocapConfig(rate_hz=100.0)
    seen: list[tuple[int, int, str]] = []
    runs = [simulate_batch(prep.vehicle, prep.cfg.run, [ep], duration_s=0.5, mocap=mocap, seed=1,
                           on_step=lambda b, k, out: seen.append((b, k, out.safety.status)), mocap_history_s=h)
            for h in (0.0, 1.0)]
    accepted = [r.track_counters[0]["accepted"] for r in runs]
    assert accepted[1] - accepted[0] == 100  # 1 s of samples at 100 Hz before t = 0
    T = runs[0].t.size
    assert [(b, k) for b, k, _ in seen] == [(0, k) for k in range(T)] * 2
    assert [s for *_, s in seen[:T]] == list(runs[0].status[0])
    with pytest.raises(ValueError, match="mocap_history_s"):
        simulate_batch(prep.vehicle, prep.cfg.run, [ep], duration_s=0.1, mocap_history_s=-1.0)


def test_invariance_monitor_claims_after_enforced_ticks_and_skips_corners() -> None:
    h = np.array([[-0.1], [0.0], [0.2], [-0.5], [0.1], [-0.2]])
    on = np.array([[True], [True], [True], [True], [True], [False]])
    jump = np.array([[False], [False], [False], [True], [False], [False]])
    # tick 0: h < 0, no segment; tick 1: h >= 0 starts one, so tick 2 is claimed; tick 3 is a corner: not claimed,
    # the segment restarts there (h < 0: none); tick 4: h >= 0 starts one, tick 5 is claimed and violated
    claimed, h_min, bad, corners = invariance(h, on, jump)
    assert (claimed, bad, corners) == (2, 1, 1) and h_min == -0.2


@pytest.mark.parametrize("name", ["quadrotor/truth", "ackermann/estimated", "diffdrive/truth"])
def test_an_episode_is_a_seeded_avoidable_collision_course_and_replays_exactly(name: str) -> None:
    prep = prepare(BY_NAME[name])
    (seed, ep, free), = collision_courses(prep, 7, 1)[0]
    assert make_episode(prep, seed) == ep                      # drawn from its seed alone
    assert len(free) == len(ep.obstacles) and max(free) < 0.0  # every obstacle collides without the filter
    assert np.allclose(free_clearance(prep, [seed], [ep])[0][:len(ep.obstacles)], free)
    assert escape_clearance(prep, ep, seed) >= 0.0             # and an escape maneuver exists
    a, b = run_episode(prep, seed), run_episode(prep, seed)
    for key in ("min_clearance_m", "fallback_ticks", "fallback_reasons", "claimed_ticks", "min_h_claimed"):
        assert a[key] == b[key], key


#: the episodes the 1000-per-kind campaign found colliding before the least-violation fallback was weighted by
#: urgency (the quadrotor, -0.283 m) and the backup check asked for 0.10 m of predicted clearance (the rovers,
#: -2.8 mm and -0.3 mm): each must now keep clear of every obstacle.
FORMER_COLLISIONS = (("quadrotor/truth", 120020009), ("ackermann/estimated", 220570003),
                     ("diffdrive/estimated", 330100005))


@pytest.mark.parametrize(("name", "seed"), FORMER_COLLISIONS)
def test_the_campaigns_former_collisions_keep_clear(name: str, seed: int) -> None:
    prep = prepare(BY_NAME[name])
    ep = make_episode(prep, seed)
    assert max(free_clearance(prep, [seed], [ep])[0][:len(ep.obstacles)]) < 0.0  # still a collision course
    s = run_episode(prep, seed, ep)
    assert not s["collided"] and s["min_clearance_m"] > 0.05, (s["min_clearance_m"], s["fallback_reasons"])


@pytest.mark.parametrize("kind", KINDS)
def test_the_draws_cover_one_to_three_obstacles_and_every_motion(kind: str) -> None:
    preps = [prepare(v) for v in VARIANTS if v.kind == kind]
    eps = [make_episode(p, 1000 * i + s) for i, p in enumerate(preps) for s in range(15)]
    assert {len(ep.obstacles) for ep in eps} == {1, 2, 3}
    assert {o.name.split("_", 1)[1] for ep in eps for o in ep.obstacles} == set(MOTIONS)  # as the score names them


def _check_subset(result: dict, per_kind: int) -> None:
    for kind in KINDS:
        s = result["kinds"][kind]
        print(f"\n{kind}: {s['episodes']} episodes, collisions {s['collisions']}, min clearance "
              f"{s['min_clearance_m']:.4f} m, fallback ticks {s['fallback_ticks']} {s['fallback_reasons']}, "
              f"claimed ticks {s['claimed_ticks']}, min h {s['min_h_claimed']:.3g} (true {s['min_h_true_claimed']:.3g})")
        assert s["episodes"] == per_kind
        assert findings(s) == [], findings(s)
        assert s["filter_active_episodes"] == s["episodes"]
    for name, s in result["variants"].items():
        assert s["claimed_ticks"] > 0, name
        if s["invariance_asserted"]:
            assert s["violations"] == s["violations_true"] == 0 and s["min_h_claimed"] >= -1e-6, name
        else:  # the estimator in the loop: every obstacle was tracked from mocap samples
            assert s["track_samples_accepted"] > 0, name
    assert {v.name for v in VARIANTS} == set(result["variants"])


def test_fast_subset_of_the_campaign(tmp_path) -> None:
    """One episode of every variant, in this process: the full campaign's assertions; the units saved as they
    finished (``--save``) summarize (``--summarize``) to the same numbers."""
    saved = tmp_path / "units.jsonl"
    result = run_campaign(KINDS, 3, workers=1, save=str(saved))
    _check_subset(result, 3)
    again = load_saved([str(saved), str(saved)])  # a unit saved twice counts once
    keys = ("episodes", "ticks", "collisions", "min_clearance_m", "fallback_ticks", "fallback_reasons",
            "claimed_ticks", "min_h_claimed", "violations", "cpu_s")
    for kind in KINDS:
        assert {k: again["kinds"][kind][k] for k in keys} == {k: result["kinds"][kind][k] for k in keys}, kind
    assert again["variants"].keys() == result["variants"].keys()
    size = saved.stat().st_size
    resumed = run_campaign(KINDS, 3, workers=1, save=str(saved), resume=True)  # nothing left to do
    assert saved.stat().st_size == size and not resumed["kinds"]


@pytest.mark.campaign
def test_small_campaign_in_worker_processes() -> None:
    """12 episodes per kind in 2 worker processes (the full campaign's machinery, a few minutes)."""
    result = run_campaign(KINDS, 12, workers=2)
    _check_subset(result, 12)
    for kind in KINDS:
        assert set(result["kinds"][kind]["motions"]) == set(MOTIONS)


@pytest.mark.campaign
def test_full_campaign_1000_episodes_per_kind() -> None:
    """``python -m bench.campaign``: the numbers the README quotes (about 2500 s of CPU, 0.5 / 0.8 / 1.1 s per
    episode for the quadrotor / Ackermann / diff drive: about 20 min on 2 free cores)."""
    from bench.campaign import table

    result = run_campaign(KINDS, 1000, workers=2)
    print("\n" + table(result))
    for kind in KINDS:
        s = result["kinds"][kind]
        assert s["episodes"] == 1000
        assert findings(s) == [], findings(s)
        assert math.isfinite(s["min_clearance_m"]) and s["min_clearance_m"] >= 0.0
