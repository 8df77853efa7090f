"""ObstacleHub.for_vehicle against a straightforward implementation of its rules, field by field, bit for bit."""

from __future__ import annotations

import math

import numpy as np

from control.cbf import ObstacleSet
from links.pose_codec import PoseSample
from mission.tracks import (
    PARK_DISTANCE_M,
    SHARED_HORIZON_S,
    BodySpec,
    ObstacleHub,
    _finite_estimate,
    intervals_overlap,
)


def reference_rows(hub: ObstacleHub, names: list[str], now: float, p_self: np.ndarray,
                   z_interval: tuple[float, float] | None) -> dict[str, object]:
    """The rules of for_vehicle written out one body at a time, each array built from a list."""
    pva, r, age, seen, untrusted, vclear, meas, ests = [], [], [], [], [], [], [], []
    newest_recv, newest_sender = -math.inf, -math.inf
    for i, name in enumerate(names):
        b = hub._bodies[name]
        r.append(b.spec.radius_m)
        untrusted.append(b.track.untrusted)
        last = b.track.last_sample
        k = e0 = None
        if b.samples and last is not None:
            e0 = _finite_estimate(b.tracker, last[0])  # the estimate at the newest sample's own stamp
            if e0 is not None:
                dt = now - last[1]
                if 0.0 <= dt <= SHARED_HORIZON_S:
                    p, v, a = e0.p, e0.v, e0.a
                    h = 0.5 * dt * dt  # constant acceleration from the sample's stamp
                    k = [p[0] + v[0] * dt + a[0] * h, p[1] + v[1] * dt + a[1] * h,
                         v[0] + a[0] * dt, v[1] + a[1] * dt, a[0], a[1]]
                else:
                    e = _finite_estimate(b.tracker, last[0] + (now - last[1]))
                    k = None if e is None else [*e.p, *e.v, *e.a]
        clear = False
        if k is not None and z_interval is not None:
            if not intervals_overlap(b.spec.vertical_interval(last[2][2]), z_interval, hub.vertical_margin_m):
                clear, k = True, None
        vclear.append(clear)
        if k is None:
            pva.append([p_self[0] + PARK_DISTANCE_M + 10.0 * i, p_self[1] + PARK_DISTANCE_M + 10.0 * i, 0, 0, 0, 0])
            age.append(math.inf)
            seen.append(False)
            meas.append((math.nan, math.nan))
            ests.append(None)
            continue
        pva.append([float(c) for c in k])
        age.append(now - last[1])
        seen.append(True)
        meas.append((last[2][0], last[2][1]))
        ests.append(e0)
        if last[1] > newest_recv:
            newest_recv, newest_sender = last[1], last[0]
    n = len(names)
    return {"obstacles": ObstacleSet.from_packed(np.array(pva, float).reshape(n, 3, 2), np.array(r, float)),
            "age_s": np.array(age, float), "seen": np.array(seen, bool), "untrusted": np.array(untrusted, bool),
            "vertical_clear": np.array(vclear, bool), "p_meas_enu_m": np.array(meas, float).reshape(n, 2),
            "estimates": ests, "newest": (newest_sender, newest_recv)}


def same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


def test_for_vehicle_matches_its_rules_row_by_row() -> None:
    bodies = [BodySpec("person", 0.2, height_m=1.8), BodySpec("drone", 0.15, height_m=0.4, vertical="measured"),
              BodySpec("pillar", 0.3), BodySpec("never", 0.25), BodySpec("circler", 0.2, estimator="circle")]
    hub = ObstacleHub(bodies)
    rng = np.random.default_rng(7)
    names = [b.name for b in bodies]
    offset = 1000.0  # the sender's clock has another epoch
    t, checked, cleared, stale = 0.0, 0, 0, 0
    for step in range(600):
        t += 1.0 / 120.0 + (0.3 if step % 150 == 149 else 0.0)  # now and then a gap beyond the shared horizon
        for j, name in enumerate(names[:3] + names[4:]):
            th = 0.6 * t + j
            p = (j + math.cos(th), math.sin(th) + 0.01 * rng.normal(), 1.5 + 0.5 * math.sin(0.3 * t) if j == 1 else 0.0)
            hub.on_sample(PoseSample(name, t + offset, p, None, None, t, "json"))
        if step % 7 == 0:  # an outlier now and then: untrusted flags, rejected samples
            hub.on_sample(PoseSample("person", t + offset + 0.001, (50.0, 50.0, 0.0), None, None, t + 0.001, "json"))
        for q in range(3):
            now = t + float(rng.choice([0.0, 0.004, 0.02, -0.003, 0.08]))
            p_self = rng.uniform(-5, 5, 2)
            z_int = [None, (0.0, 0.3), (1.3, 1.7), (3.0, 3.5)][q + step % 2]
            order = list(rng.permutation(names))
            got = hub.for_vehicle(order, now, p_self, z_interval_m=z_int)
            want = reference_rows(hub, order, now, p_self, z_int)
            assert got.names == tuple(order)
            for f in ("pva", "radius_m"):
                assert same(getattr(got.obstacles, f), getattr(want["obstacles"], f)), (step, f)  # type: ignore[attr-defined]
            for f in ("age_s", "seen", "untrusted", "vertical_clear", "p_meas_enu_m"):
                assert same(getattr(got, f), want[f]), (step, f)  # type: ignore[arg-type]
            assert [e is None for e in got.estimates] == [e is None for e in want["estimates"]]  # type: ignore[union-attr]
            for a, b in zip(got.estimates, want["estimates"]):  # type: ignore[call-overload]
                if a is not None:
                    assert np.array_equal(a.p, b.p) and np.array_equal(a.v, b.v) and a.model == b.model
            assert (got.newest_sender_t_s, got.newest_recv_t_s) == want["newest"]
            checked += 1
            cleared += int(got.vertical_clear.sum())
            stale += int(np.sum(got.seen & (got.age_s > SHARED_HORIZON_S)))
    assert checked == 1800 and cleared > 100 and stale > 10  # every branch was exercised
    assert hub.untrusted("person") or hub.body_counters("person").get("speed", 0) > 0


def test_for_vehicle_without_rows() -> None:
    vo = ObstacleHub([BodySpec("a", 0.2)]).for_vehicle([], 0.0, np.zeros(2))
    assert len(vo.obstacles) == 0 and vo.seen.dtype == bool and vo.untrusted.shape == (0,) and vo.age_s.shape == (0,)


def test_obstacle_sets_built_for_a_vehicle_are_what_from_packed_builds() -> None:
    """for_vehicle assembles its ObstacleSet without from_packed's compiled check when every value is finite:
    it must be the very structure from_packed returns (fields, dtypes, contiguity, p/v/a views of pva), and the
    non-finite cases must still be refused by from_packed with its error."""
    import pytest

    from mission.tracks import _obstacle_set

    rng = np.random.default_rng(3)
    for n in (0, 1, 2, 7):
        values = list(rng.normal(size=10 * n))
        for i in range(n):
            values[6 * n + i] = abs(values[6 * n + i])  # radii
        packed = np.array(values, float)
        got = _obstacle_set(values, packed, n)
        want = ObstacleSet.from_packed(packed[:6 * n].reshape(n, 3, 2), packed[6 * n:7 * n])
        assert set(got.__dict__) == set(want.__dict__)
        for k, w in want.__dict__.items():
            g = got.__dict__[k]
            assert g.dtype == w.dtype and g.shape == w.shape and g.flags.c_contiguous == w.flags.c_contiguous
            assert np.array_equal(g, w)
        for k in ("p", "v", "a"):
            assert n == 0 or np.shares_memory(getattr(got, k), got.pva)
    values = [0.0] * 10
    values[3] = math.nan  # a non-finite velocity
    with pytest.raises(ValueError, match="ObstacleSet.v"):
        _obstacle_set(values, np.array(values), 1)
