"""mission.tick's compiled per-body passes (_body_columns, _closing) against the plain-Python rules they replaced,
on random rows: the same record columns, nearest body, watched tracks and closing-in answer."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np

from control.cbf import ObstacleSet
from mission.tick import CLOSING_MPS, TEXT_NEAREST, VehicleTick, _body_columns, _closing, warm_tick_kernels
from mission.tracks import VehicleObstacles


def reference_columns(vals, texts, vo, p, body_ix, clearance_ix, rr, reach):
    """The per-body loop as it was written in Python."""
    best, best_name = math.inf, ""
    px, py = float(p[0]), float(p[1])
    watched, untrusted = {}, []
    for i, (name, cx) in enumerate(zip(vo.names, body_ix)):
        r = float(vo.obstacles.radius_m[i])
        vals[cx[4]] = r
        if vo.seen[i]:
            mx, my = vo.p_meas_enu_m[i].tolist()
            c = math.hypot(mx - px, my - py) - (r + rr)
            vals[cx[0]], vals[cx[1]] = mx, my
            vals[cx[2]], vals[cx[3]] = vo.obstacles.v[i].tolist()
            vals[cx[5]] = c
            vals[cx[6]] = float(vo.age_s[i])
            if c < best:
                best, best_name = c, name
            if c <= reach:
                watched[name] = float(vo.age_s[i])
                if vo.untrusted.size and vo.untrusted[i]:
                    untrusted.append(name)
    vals[clearance_ix] = best if best_name else math.nan
    texts[TEXT_NEAREST] = best_name
    return watched, tuple(untrusted)


def reference_closing(vo, p, ups, reach):
    obs = vo.obstacles
    for (ox, oy), (vx, vy), r, seen in zip(obs.p.tolist(), obs.v.tolist(), obs.radius_m.tolist(), vo.seen.tolist()):
        if not seen:
            continue
        rx, ry = ox - p[0], oy - p[1]
        d = math.hypot(rx, ry)
        if d - r <= reach and (rx * (vx - ups[0]) + ry * (vy - ups[1])) / max(d, 1e-9) < -CLOSING_MPS:
            return True
    return False


def test_body_columns_and_closing_match_the_python_rules() -> None:
    rng = np.random.default_rng(3)
    closing = watched_any = 0
    for trial in range(400):
        n = int(rng.integers(0, 6))
        m = n if trial % 4 else int(rng.integers(0, 6))  # now and then fewer or more record rows than bodies
        names = tuple(f"b{i}" for i in range(n))
        seen = rng.random(n) < 0.7
        p_meas = np.where(seen[:, None], rng.uniform(-4, 4, (n, 2)), np.nan)
        pva = rng.uniform(-4, 4, (n, 3, 2))
        obs = ObstacleSet.from_packed(pva, rng.uniform(0.1, 0.5, n))
        vo = VehicleObstacles(names, obs, np.where(seen, rng.uniform(0, 0.2, n), math.inf), seen, p_meas, (None,) * n,
                              0.0, 0.0, rng.random(n) < 0.3, np.zeros(n, bool))
        body_ix = [[8 + 7 * i + c for c in range(7)] for i in range(m)]
        tick = SimpleNamespace(_body_ix=body_ix, _body_cols=np.array(body_ix, np.int64).reshape(m, 7),
                               _ix={"clearance_m": 0}, robot_radius_m=0.15, sensing_radius_m=2.0)
        p, ups = rng.uniform(-2, 2, 2), rng.uniform(-1, 1, 2)
        got_vals, want_vals = np.full(8 + 7 * m, np.nan), np.full(8 + 7 * m, np.nan)
        got_texts, want_texts = [""] * 6, [""] * 6
        got = VehicleTick._obstacle_columns(tick, got_vals, got_texts, vo, p)  # type: ignore[arg-type]
        want = reference_columns(want_vals, want_texts, vo, p, body_ix, 0, 0.15, 2.0)
        assert got == want and got_texts == want_texts, trial
        np.testing.assert_allclose(got_vals, want_vals, rtol=1e-12, atol=1e-12, equal_nan=True)
        c = VehicleTick._closing_in(tick, vo, p, ups)  # type: ignore[arg-type]
        assert c == reference_closing(vo, p, ups, 2.15), trial
        closing += c
        watched_any += bool(got[0])
    assert closing > 20 and watched_any > 50  # both answers occurred
    # the start-up warm-up compiled the very signatures the tick uses: nothing compiles mid-flight
    warm_tick_kernels()
    assert len(_body_columns.signatures) == 1 and len(_closing.signatures) == 1


def test_for_vehicle_compiles_nothing_new_after_the_hub_is_built() -> None:
    """ObstacleHub's start-up query compiled the one signature every later query uses (with or without a vertical
    interval, integer heights included): nothing compiles mid-flight."""
    from links.pose_codec import PoseSample
    from mission.tracks import BodySpec, ObstacleHub, _vehicle_rows

    hub = ObstacleHub([BodySpec("a", 0.2, height_m=2), BodySpec("b", 0.3)])
    before = len(_vehicle_rows.signatures)
    for k in range(20):
        t = 0.01 * k
        hub.on_sample(PoseSample("a", t, (t, 0.0, 0.0), None, None, t, "json"))
        for z in (None, (0, 1), (0.5, 1.5)):
            hub.for_vehicle(["a", "b"], t + 0.002, np.zeros(2), z_interval_m=z)  # type: ignore[arg-type]
    assert len(_vehicle_rows.signatures) == before == 1
