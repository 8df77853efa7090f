"""Shared deadlines (mission.tickgroup) on virtual time: one wake-up per period for the group, each member's
tick with its own timing, a failing member dropped without stopping the others, idle deadlines not counted as
skipped; and the app deals its vehicles to staggered groups."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

from mission.flightlog import read_flightlog
from mission.tickgroup import TickGroup, member_tick
from mission.timing import LoopClock, Tick, run_virtual
from tests.test_mission_virtual import DD, QUAD, fly, mission


def test_members_tick_in_join_order_on_one_wake_up_per_deadline() -> None:
    async def main() -> tuple[list[tuple[str, int, float]], int]:
        clock = LoopClock()
        group = TickGroup(clock, 50.0, t0_s=clock.now(), phase_s=0.004)
        seen: list[tuple[str, int, float]] = []
        leaves = [group.join(lambda t, name=name: seen.append((name, t.index, t.deadline_s))) for name in "abc"]
        await asyncio.sleep(0.1)
        leaves[1]()  # b leaves: a and c go on
        await asyncio.sleep(0.1)
        for leave in leaves:
            leave()
        await asyncio.sleep(0.05)
        return seen, group.wakeups

    seen, wakeups = run_virtual(main())
    deadlines = sorted({d for _, _, d in seen})
    assert wakeups == len(deadlines) >= 9
    for d in deadlines:
        names = [n for n, _, dd in seen if dd == d]
        assert names in (["a", "b", "c"], ["a", "c"]), names
    assert all(math.isclose((d - 0.004) / 0.02, round((d - 0.004) / 0.02), abs_tol=1e-9) for d in deadlines)


def test_a_member_that_raises_is_dropped_and_the_others_keep_ticking() -> None:
    async def main() -> tuple[int, int]:
        clock = LoopClock()
        group = TickGroup(clock, 50.0, t0_s=clock.now())
        n = {"bad": 0, "good": 0}

        def bad(t: Tick) -> None:
            n["bad"] += 1
            raise RuntimeError("a broken tick")

        group.join(bad)
        leave = group.join(lambda t: n.__setitem__("good", n["good"] + 1))
        await asyncio.sleep(0.2)
        leave()
        return n["bad"], n["good"]

    bad, good = run_virtual(main())
    assert bad == 1 and good >= 9


def test_a_group_restarted_after_an_idle_while_counts_no_skipped_deadline() -> None:
    async def main() -> list[Tick]:
        clock = LoopClock()
        group = TickGroup(clock, 50.0, t0_s=clock.now())
        got: list[Tick] = []
        leave = group.join(got.append)
        await asyncio.sleep(0.05)
        leave()
        await asyncio.sleep(1.0)  # nobody ticks: the group's task ends
        leave = group.join(got.append)
        await asyncio.sleep(0.05)
        leave()
        return got

    got = run_virtual(main())
    assert got and all(t.skipped == 0 for t in got)


def test_member_tick_times_the_member_not_the_group() -> None:
    g = Tick(7, 1.0, 1.0, 0.0, 0.02, 0)
    t = member_tick(g, 1.0015, 0.981, 0.02)
    assert (t.index, t.deadline_s, t.skipped) == (7, 1.0, 0)
    assert math.isclose(t.jitter_s, 0.0015) and math.isclose(t.period_s, 0.0205)
    assert member_tick(g, 1.0, math.nan, 0.02).period_s == 0.02


def test_the_app_deals_its_vehicles_to_staggered_groups_and_flies_them(tmp_path: Path) -> None:
    vehicles = []
    for i in range(3):
        v = dict(QUAD if i % 2 == 0 else DD)
        v["name"] = f"v{i}"
        v["reference"] = {**v["reference"], "center_enu_m": [10.0 * i, 0.0]}
        vehicles.append(v)
    cfg = mission(tmp_path, vehicles, duration_s=3.0, app={"tick_group_size": 2})
    result, _ = fly(cfg, tmp_path / "run")
    assert [r.verdict for r in result.vehicles] == ["completed"] * 3, [r.verdict_reasons for r in result.vehicles]

    grids = []
    for r in result.vehicles:
        t = read_flightlog(r.run_dir / "flight.csv")["t_mono_s"]
        grids.append(round(float(t[-1]) % 0.02, 6))
    # groups of two: v0 and v2 share a deadline grid, v1 is half a period away
    assert math.isclose(grids[0], grids[2], abs_tol=1e-6), grids
    assert math.isclose(abs(grids[1] - grids[0]), 0.01, abs_tol=1e-5), grids
