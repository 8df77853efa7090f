"""sim.plant (the true vehicles of simulate and the perfect autopilot), the scalar dynamics it runs, the
disturbance grid it evaluates, and the virtual-time loop the perfect-autopilot flights run on."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from control.models import make_model, scalar_dynamics
from mission.timing import LoopClock, TickSchedule, VirtualTimeLoop, run_virtual
from sim.physics import SinusoidDisturbance, SquareDisturbance
from sim.plant import Plant, substeps


@pytest.mark.parametrize("kind", ["quadrotor", "ackermann", "diffdrive"])
def test_scalar_dynamics_is_the_array_form(kind: str) -> None:
    m = make_model(kind)
    f = scalar_dynamics(m)
    rng = np.random.default_rng(1)
    for _ in range(200):
        x = rng.normal(size=len(m.state_names))
        if kind == "ackermann":
            x[4] = rng.uniform(-0.6, 0.6)
        w = rng.normal(size=2)
        np.testing.assert_allclose(f(tuple(x), w[0], w[1]), m.native_dynamics(x, w), rtol=1e-13, atol=1e-14)


class Wave:
    """The same matched disturbance for every episode of a batch, per-step calls only (no grid)."""

    def __init__(self, batch: int) -> None:
        self.batch = batch

    def __call__(self, t_s: float, x: np.ndarray) -> np.ndarray:
        return np.tile([0.2 * math.sin(3.0 * t_s), -0.15 * math.cos(2.0 * t_s)], (self.batch, 1))


@pytest.mark.parametrize("kind", ["quadrotor", "ackermann", "diffdrive"])
def test_one_episode_in_floats_integrates_like_the_batch(kind: str) -> None:
    """The float path (B = 1) and the vectorised path (B > 1) are the same RK4 with the same d(t)."""
    m = make_model(kind)
    x0 = m.state_from_pose([0.3, -0.2], 0.4, 0.8, 0.2 if kind == "ackermann" else 0.0)
    n_sub, h = substeps(50.0, 1000.0)
    one = Plant(m, x0[None], Wave(1), h, 0.4)
    two = Plant(m, np.stack([x0, x0 + 0.1]), Wave(2), h, 0.4)
    u = np.array([0.5, 2.5])  # steers into the stop
    for k in range(100):
        one.advance(u, k * 0.02, n_sub)
        two.advance(np.stack([u, u]), k * 0.02, n_sub)
    assert one._f is not None and two._f is None
    np.testing.assert_allclose(one.x[0], two.x[0], rtol=1e-11, atol=1e-12)
    if kind == "ackermann":
        assert abs(one.x[0, 4]) <= 0.4 + 1e-12  # the steering servo stops at its limit


def test_disturbance_grid_equals_the_sequence_of_calls_and_is_bounded() -> None:
    ts = np.arange(2000) * 0.001
    a, b = SinusoidDisturbance(0.3, 3, seed=2), SinusoidDisturbance(0.3, 3, seed=2)
    seq = np.stack([a(float(t), None) for t in ts])
    grid = np.concatenate([b.grid(ts[i:i + 13]) for i in range(0, ts.size, 13)])  # chunks across noise periods
    np.testing.assert_array_equal(seq, grid)
    assert np.abs(grid).max() <= 0.3 + 1e-15
    sq = SquareDisturbance(0.3, 3, seed=2)
    np.testing.assert_array_equal(np.stack([sq(float(t), None) for t in ts[:50]]), sq.grid(ts[:50]))


def test_virtual_time_jumps_to_exact_deadlines_and_every_timer_is_virtual() -> None:
    async def main() -> tuple[list[float], float, int]:
        sched = TickSchedule(LoopClock(), 50.0)
        starts = [(await sched.next()).start_s for _ in range(250)]
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(asyncio.Event().wait(), 30.0)  # a timeout is virtual too
        loop = asyncio.get_running_loop()
        assert isinstance(loop, VirtualTimeLoop)
        return starts, loop.time(), loop.jumps

    starts, end, jumps = run_virtual(main())
    assert starts == [k * 0.02 for k in range(250)]  # bit for bit the times coneguard simulate uses
    assert end == pytest.approx(4.98 + 30.0) and jumps >= 250
    assert not math.isnan(end)


def test_virtual_time_waits_for_real_work_off_the_loop() -> None:
    """An off-loop call (mission.runctl.run_off_loop: a file closed by a worker thread) takes no virtual time: the
    loop waits for it instead of running its clock through the timers meanwhile, whatever the machine's load (a
    fleet test's first finished vehicle would otherwise see the others' whole flight pass while its log closed)."""
    import time

    from mission.runctl import run_off_loop

    async def main() -> tuple[float, list[float], float]:
        loop = asyncio.get_running_loop()
        ticks: list[float] = []

        async def ticker() -> None:  # a vehicle flying beside it: a timer every 20 ms of virtual time
            while True:
                await asyncio.sleep(0.02)
                ticks.append(loop.time())

        t = asyncio.ensure_future(ticker())
        await asyncio.sleep(0.05)
        t0 = loop.time()
        await run_off_loop(lambda: time.sleep(0.2))  # 0.2 s of real time
        t1 = loop.time()
        n = len(ticks)
        await asyncio.sleep(1.0)
        t.cancel()
        return t1 - t0, ticks[:n], float(len(ticks) - n)

    during, before, after = run_virtual(main())
    assert during == 0.0  # the clock stood still while the worker ran
    assert before == pytest.approx([0.02, 0.04]) and after == pytest.approx(50, abs=1)  # and went on after it
