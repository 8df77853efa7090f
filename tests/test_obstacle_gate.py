"""Untrusted obstacle input: the plausibility gate (control.obstacle_gate) and the hub that uses it (mission.tracks).

The broken-mocap / attacker patterns: a future (or stale) stamp, samples alternating +-100 m, one finite sample
at (1e200, 0), a body that teleports and stays; what each does to the track, the counters and the trust flag.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.obstacle_gate import GatedTrack, GateParams
from control.obstacles import ObstacleTracker
from links.pose_codec import PoseSample
from mission.failsafe import TRACK_STALE, TRACK_UNTRUSTED, FailsafeMonitor
from mission.tracks import BodySpec, ObstacleHub

RATE_HZ = 120.0
V = np.array([0.4, 0.0])  # the walker: (-2, 1) + V t


def walker(t: float) -> tuple[float, float, float]:
    p = np.array([-2.0, 1.0]) + V * t
    return (float(p[0]), float(p[1]), 1.0)


def feed(hub: ObstacleHub, t0: float, t1: float, offset: float = 50.0, body: str = "walker",
         pos=walker, every: int = 1, inject=None) -> float:
    """Genuine samples of ``body`` from local time t0 to t1 (sender clock = local + offset); ``inject(k, t)``
    may return extra (t_sender, t_recv, p) samples to put after sample k. Returns the last local time."""
    k = 0
    t = t0
    while t < t1:
        if k % every == 0:
            hub.on_sample(PoseSample(body, t + offset, pos(t), None, None, t, "json"))
        for extra in (inject(k, t) if inject else ()):
            hub.on_sample(PoseSample(body, extra[0], extra[1], None, None, extra[2], "json"))
        k += 1
        t += 1.0 / RATE_HZ
    return t - 1.0 / RATE_HZ


def make_hub(**kw) -> ObstacleHub:
    return ObstacleHub([BodySpec("walker", 0.2)], meas_std_m=0.005, **kw)


@pytest.mark.parametrize("fake_p", [(30.0, 1.0, 1.0), (0.0, 1.0, 1.0)], ids=["fake_outside_radius", "fake_inside_radius"])
def test_a_future_stamp_is_dropped_and_never_becomes_the_clock(fake_p) -> None:
    """One sample claiming t + 1e6 s: counted and dropped; every later genuine sample is still accepted (before
    the gate the track froze for good: the fake pose stayed the obstacle for the rest of the mission)."""
    hub = make_hub()
    t = feed(hub, 0.0, 2.0)
    hub.on_sample(PoseSample("walker", t + 50.0 + 1e6, fake_p, None, None, t + 0.001, "json"))
    t = feed(hub, t + 1 / RATE_HZ, 4.0)
    assert hub.rejections()["future_stamp"] == 1 and hub.counters["rejected"] == 1
    vo = hub.for_vehicle(["walker"], t + 0.01, np.zeros(2))
    assert vo.age_s[0] == pytest.approx(0.01)  # fresh: the genuine samples kept coming in
    np.testing.assert_allclose(vo.obstacles.p[0], walker(t + 0.01)[:2], atol=0.01)
    np.testing.assert_allclose(vo.obstacles.v[0], V, atol=0.02)
    assert not vo.untrusted[0]


def test_a_stale_stamp_is_dropped_and_a_bogus_first_sample_is_outvoted() -> None:
    hub = make_hub()
    t = feed(hub, 0.0, 1.0)
    hub.on_sample(PoseSample("walker", 50.0 + t - 30.0, walker(t), None, None, t + 0.001, "json"))  # a 30 s old replay
    assert hub.rejections()["stale_stamp"] == 1
    # the very first sample of another body is the bogus one: the genuine ones re-initialise the track
    hub2 = make_hub()
    hub2.on_sample(PoseSample("walker", 1e6, (8.0, 8.0, 1.0), None, None, 0.0, "json"))
    t = feed(hub2, 0.01, 1.0)
    assert hub2.counters["reinit"] == 1 and hub2.rejections()["stale_stamp"] == GateParams().reinit_samples
    vo = hub2.for_vehicle(["walker"], t, np.zeros(2))
    np.testing.assert_allclose(vo.obstacles.p[0], walker(t)[:2], atol=0.01)
    assert not vo.untrusted[0]  # trusted again once the window has cleared


def test_samples_alternating_plus_minus_100_m_do_not_wreck_the_track() -> None:
    """Genuine samples interleaved with +-100 m ghosts: the ghosts are counted (speed) and dropped, the estimate
    stays right (before: 418 m/s), and the track is flagged untrusted while it lasts."""
    hub = make_hub()
    t = feed(hub, 0.0, 2.0)
    sign = [1.0]

    def ghost(k, t):
        sign[0] = -sign[0]
        p = walker(t)
        return [(t + 50.0 + 0.004, (p[0] + 100.0 * sign[0], p[1], p[2]), t + 0.004)]

    t = feed(hub, t + 1 / RATE_HZ, 4.0, inject=ghost)
    vo = hub.for_vehicle(["walker"], t + 0.005, np.zeros(2))
    assert np.linalg.norm(vo.obstacles.v[0] - V) < 0.05
    np.testing.assert_allclose(vo.obstacles.p[0], walker(t + 0.005)[:2], atol=0.02)
    rej = hub.rejections()
    assert rej["speed"] + rej["out_of_bounds"] >= 230 and hub.counters["reinit"] == 0
    assert hub.untrusted("walker") and vo.untrusted[0]
    # the ghosts stop: trusted again within one trust window
    t = feed(hub, t + 1 / RATE_HZ, t + 0.25)
    assert not hub.untrusted("walker")


def test_a_track_whose_samples_all_fail_goes_stale_and_untrusted_and_keeps_its_last_estimate() -> None:
    hub = make_hub()
    t = feed(hub, 0.0, 2.0)
    p_last = hub.for_vehicle(["walker"], t, np.zeros(2)).obstacles.p[0].copy()
    sign = [1.0]

    def garbage(tt):
        sign[0] = -sign[0]
        p = walker(tt)
        return (p[0] + 30.0 * sign[0], p[1], p[2])  # both ghosts inside the bounds: neither builds a candidate

    t = feed(hub, t + 1 / RATE_HZ, 3.0, pos=garbage)
    vo = hub.for_vehicle(["walker"], t, np.zeros(2))
    assert vo.seen[0] and vo.untrusted[0] and vo.age_s[0] > 0.9  # never dropped: stale, flagged
    assert np.linalg.norm(vo.obstacles.p[0] - p_last) < 0.5  # the last trusted estimate, extrapolated 1 s
    ages, untrusted = vo.watched(np.array([-1.0, 1.0]), 0.2, 1.5)
    assert untrusted == ("walker",) and ages["walker"] > 0.9


def test_one_finite_sample_at_1e200_is_out_of_bounds() -> None:
    hub = make_hub()
    t = feed(hub, 0.0, 2.0)
    hub.on_sample(PoseSample("walker", t + 50.0 + 0.004, (1e200, 0.0, 0.0), None, None, t + 0.004, "json"))
    t = feed(hub, t + 1 / RATE_HZ, 3.0)
    assert hub.rejections()["out_of_bounds"] == 1
    vo = hub.for_vehicle(["walker"], t, np.zeros(2))
    assert np.linalg.norm(vo.obstacles.v[0] - V) < 0.03  # before: 4e199 m/s


def test_a_teleport_is_followed_after_n_consistent_samples() -> None:
    """Valid poses that jump 100 m and stay there: rejected (speed) until reinit_samples consistent samples
    agree, then the track re-initialises on them; it neither freezes nor keeps the old place."""
    hub = make_hub()
    t = feed(hub, 0.0, 2.0)
    t = feed(hub, t + 1 / RATE_HZ, 3.0, pos=lambda tt: (walker(tt)[0] + 60.0, walker(tt)[1], 1.0))
    assert hub.counters["reinit"] == 1 and hub.rejections()["speed"] == GateParams().reinit_samples
    vo = hub.for_vehicle(["walker"], t, np.zeros(2))
    np.testing.assert_allclose(vo.obstacles.p[0], (walker(t)[0] + 60.0, walker(t)[1]), atol=0.05)
    assert vo.age_s[0] < 0.02 and not vo.untrusted[0]


def test_speed_and_acceleration_bounds_per_body() -> None:
    slow = ObstacleHub([BodySpec("walker", 0.2, max_speed_mps=0.25)])  # the walker does 0.4 m/s: too fast for it
    feed(slow, 0.0, 1.0)
    assert slow.rejections()["speed"] > 0
    tr = GatedTrack(ObstacleTracker(0.2), GateParams(max_accel_mps2=1.0))
    t = 0.0
    for k in range(240):
        t = k / RATE_HZ
        assert tr.offer(t, t, walker(t)) == ""
    # a sudden 3 m/s sideways step (40 mm in one sample): within the speed bound, not within 1 m/s^2
    assert tr.offer(t + 1 / RATE_HZ, t + 1 / RATE_HZ, (walker(t)[0], walker(t)[1] + 0.025 + 0.05, 1.0)) == "accel"
    with pytest.raises(ValueError, match="max_speed_mps"):
        GateParams(max_speed_mps=0.0)


def test_an_untrusted_track_near_the_vehicle_brakes_like_a_stale_one() -> None:
    m = FailsafeMonitor()
    assert m.update(0.0, heartbeat_age_s=0.1, position_age_s=0.01, track_ages_s={"walker": 0.01}).action == "track"
    st = m.update(0.02, heartbeat_age_s=0.1, position_age_s=0.01, track_ages_s={"walker": 0.01},
                  untrusted_tracks=("walker",))
    assert st.action == "brake" and st.conditions == {TRACK_UNTRUSTED} and "untrusted: walker" in st.reason
    st = m.update(3.0, heartbeat_age_s=0.1, position_age_s=0.01, track_ages_s={"walker": 0.9},
                  untrusted_tracks=("walker",))
    assert st.action == "brake" and st.conditions == {TRACK_UNTRUSTED, TRACK_STALE}  # never HOLD, never abort
    assert m.update(3.1, heartbeat_age_s=0.1, position_age_s=0.01, track_ages_s={"walker": 0.01}).action == "track"


def test_height_aware_rows() -> None:
    """A quadrotor at 1.5 m ignores the ground rovers (0.4 m tall) but still sees a 1.8 m walker; a flying body
    counts around its measured z."""
    hub = ObstacleHub([BodySpec("walker", 0.25, height_m=1.8), BodySpec("car", 0.3, height_m=0.4),
                       BodySpec("drone", 0.2, height_m=0.3, vertical="measured"), BodySpec("pole", 0.1)])
    for k in range(60):
        t = k / RATE_HZ
        for name, p in (("walker", (1.0, 0.0, 1.7)), ("car", (0.0, 1.0, 0.2)), ("drone", (0.0, -1.0, 3.0)),
                        ("pole", (-1.0, 0.0, 0.0))):
            hub.on_sample(PoseSample(name, t, p, None, None, t, "json"))
    names = ["walker", "car", "drone", "pole"]
    quad = hub.for_vehicle(names, 0.5, np.zeros(2), z_interval_m=(1.35, 1.65))
    assert quad.vertical_clear.tolist() == [False, True, True, False]
    assert quad.seen.tolist() == [True, False, False, True]  # no height: a column at every height
    assert np.all(np.linalg.norm(quad.obstacles.p[[1, 2]], axis=1) > 1e4)  # parked: not a row this tick
    rover = hub.for_vehicle(names, 0.5, np.zeros(2), z_interval_m=(0.0, 0.4))
    assert rover.vertical_clear.tolist() == [False, False, True, False]
    assert hub.for_vehicle(names, 0.5, np.zeros(2)).seen.all()  # without the vehicle's interval: every body
    high = hub.for_vehicle(names, 0.5, np.zeros(2), z_interval_m=(2.85, 3.15))
    assert high.vertical_clear.tolist() == [True, True, False, False]


def test_estimates_are_shared_per_query_time() -> None:
    hub = make_hub()
    t = feed(hub, 0.0, 1.0)
    e1 = hub.estimate("walker", t + 0.01)
    assert hub.estimate("walker", t + 0.01) is e1  # a second vehicle at the same tick: the cached object
    assert hub.estimate("walker", t + 0.02) is not e1
    hub.on_sample(PoseSample("walker", t + 50.0 + 0.008, walker(t + 0.008), None, None, t + 0.008, "json"))
    assert hub.estimate("walker", t + 0.02).age_s == pytest.approx(0.012)  # a new sample invalidates it
    assert math.isinf(make_hub().age_s("walker", 0.0))


def test_every_vehicle_shares_one_estimate_per_sample_carried_to_its_own_time() -> None:
    """for_vehicle asks the tracker once per sample; each vehicle's tick carries that estimate to its own time
    (constant acceleration): the same as the tracker's prediction for a walker (constant velocity) and within
    a micrometre of it for a body on a circle; after a long gap the tracker's own prediction is used."""
    hub = make_hub()
    t = feed(hub, 0.0, 1.0)
    t_last = hub._bodies["walker"].track.last_sample[1]  # local receive time of the newest sample
    calls = []
    tracker = hub._bodies["walker"].tracker
    orig = tracker.estimate
    tracker.estimate = lambda ts: calls.append(ts) or orig(ts)  # counts the tracker's work (the real one runs)
    a = hub.for_vehicle(["walker"], t_last + 0.004, np.zeros(2))
    b = hub.for_vehicle(["walker"], t_last + 0.013, np.ones(2))
    assert len(calls) == 1 and a.estimates[0] is b.estimates[0]
    for vo, dt in ((a, 0.004), (b, 0.013)):
        want = orig(tracker.last_t_s + dt)
        np.testing.assert_allclose(vo.obstacles.p[0], want.p, atol=1e-12)
        np.testing.assert_allclose(vo.obstacles.v[0], want.v, atol=1e-12)
    far = hub.for_vehicle(["walker"], t_last + 0.5, np.zeros(2))  # past the shared horizon: the tracker's own
    np.testing.assert_allclose(far.obstacles.p[0], orig(tracker.last_t_s + 0.5).p, atol=1e-12)

    circ = ObstacleHub([BodySpec("circler", 0.25, "circle")], meas_std_m=0.002)
    w, R = 0.5, 2.0
    on_circle = lambda s: (8.0 + R * math.cos(w * s), 2.0 + R * math.sin(w * s), 1.0)  # noqa: E731
    feed(circ, 0.0, 8.0, body="circler", pos=on_circle)
    last = circ._bodies["circler"].track.last_sample[1]
    tr = circ._bodies["circler"].tracker
    for dt in (0.0, 0.008, 0.02, 0.05):
        got = circ.for_vehicle(["circler"], last + dt, np.zeros(2)).obstacles
        want = tr.estimate(tr.last_t_s + dt)
        assert want.model == "circle"
        np.testing.assert_allclose(got.p[0], want.p, atol=1e-6)
        np.testing.assert_allclose(got.v[0], want.v, atol=1e-4)
