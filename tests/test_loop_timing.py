"""A control loop that does not keep its rate is reported, and fails the verdict (mission.metrics.loop_timing,
mission.verdict): the filter's guarantee is per tick, so a machine too slow or too busy for its vehicles must
not pass for a good run because the tracking error happened to stay small."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mission.app import MissionApp
from mission.metrics import LATE_TICK_PERIODS, MetricsParams, loop_timing
from mission.timing import LoopClock
from mission.verdict import decide
from sim.perfect_autopilot import PerfectWorld
from tests.test_mission_virtual import DD, mission

pytestmark = pytest.mark.realtime  # on the wall clock (tests/conftest.py)


def test_late_and_skipped_ticks_are_counted_against_half_the_median_period() -> None:
    period = np.full(200, 0.02)
    jitter = np.zeros(200)
    jitter[[3, 50, 51]] = 0.6 * 0.02      # late: more than half a period after the deadline
    jitter[[7, 8]] = 0.4 * 0.02           # merely jittery
    skipped = np.zeros(200)
    skipped[100] = 2                      # the tick before overran two whole periods
    t = loop_timing({"jitter_s": jitter, "period_s": period, "skipped": skipped})
    assert LATE_TICK_PERIODS == 0.5
    assert t["late_ticks"] == 3 and t["skipped_deadlines"] == 2
    assert t["late_tick_fraction"] == pytest.approx(5 / 202)
    assert loop_timing({"t_s": np.zeros(3)}) == {}  # a log without timing (coneguard simulate's has zeros)


def test_the_verdict_fails_a_run_whose_loop_was_late_too_often() -> None:
    base = {"steps": 100, "reach_time_s": 1.0, "max_error_quiet_m": 0.01}
    ok = {**base, "late_tick_fraction": 0.04, "late_ticks": 4, "skipped_deadlines": 0}
    bad = {**base, "late_tick_fraction": 0.2, "late_ticks": 15, "skipped_deadlines": 5}
    prm = MetricsParams()
    assert prm.max_late_tick_fraction == 0.05
    assert decide(ok, max_tracking_error_m=0.5, max_late_tick_fraction=prm.max_late_tick_fraction) == ("completed", [])
    verdict, reasons = decide(bad, max_tracking_error_m=0.5, max_late_tick_fraction=prm.max_late_tick_fraction)
    assert verdict == "failed" and reasons[0].startswith("control loop overloaded: 20.0%"), reasons
    assert "15 late" in reasons[0] and "5 skipped" in reasons[0]
    with pytest.raises(ValueError, match="max_late_tick_fraction"):
        MetricsParams(max_late_tick_fraction=1.5)


def test_a_mission_on_a_starved_loop_fails_on_its_timing_in_real_time(tmp_path: Path) -> None:
    """The app in real time on the perfect autopilot, with a neighbour in its own event loop that blocks it
    25 ms out of every 30 (as a CPU-hungry task would): its ticks come late, the tracking error of a slow rover
    stays small, and the verdict still fails, naming the timing."""
    cfg = mission(tmp_path, [DD], duration_s=3.0)

    async def main() -> Any:
        clock = LoopClock()
        world = PerfectWorld(cfg, clock)
        app = MissionApp(cfg, links=world.links, run_dir=tmp_path / "run", clock=clock, plots=False, feed=world)
        world.attach(app.hub.on_sample)
        done = asyncio.Event()

        async def hog() -> None:
            while not done.is_set():
                time.sleep(0.025)  # the loop is blocked: nothing else runs
                await asyncio.sleep(0.005)

        side = asyncio.ensure_future(hog())
        try:
            return await app.run()
        finally:
            done.set()
            await side

    result = asyncio.run(main())
    r = result.vehicles[0]
    m = json.loads((r.run_dir / "metrics.json").read_text())
    assert m["late_tick_fraction"] > 0.3, m.get("late_tick_fraction")
    assert r.verdict == "failed", r.verdict_reasons
    assert any(x.startswith("control loop overloaded") for x in r.verdict_reasons), r.verdict_reasons
