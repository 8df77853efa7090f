"""The emulator's physics keeps wall time through a stall of its process (sitl.emulator: catch-up)."""

from __future__ import annotations

import asyncio
import time

import pytest

from sitl.emulator import Emulator, VehicleSpec

pytestmark = pytest.mark.realtime  # on the wall clock (tests/conftest.py)


async def _lag_after_stall(stall_s: float, **kw: float) -> tuple[float, int]:
    specs = [VehicleSpec(kind="quadrotor", autopilot="px4", instance=0, link="listen", port=0),
             VehicleSpec(kind="ackermann", autopilot="ardupilot", instance=1, link="listen", port=0)]
    async with Emulator(specs, **kw) as emu:
        await asyncio.sleep(1.0)  # past the start (first steps, kernels)
        t0, s0, n0 = time.monotonic(), emu.vehicles[0].sim.t_s, emu.physics_overruns
        time.sleep(stall_s)  # the process starved: the loop runs nothing for stall_s
        await asyncio.sleep(0.3)
        lag = (time.monotonic() - t0) - (emu.vehicles[0].sim.t_s - s0)
        return lag, emu.physics_overruns - n0


def test_a_starved_emulator_catches_up_instead_of_falling_behind_wall_time() -> None:
    """A 0.3 s stall (a busy machine starves the process for ~0.2 s at a time) is integrated, not dropped:
    physics time ends within a few steps of wall time and no overrun is counted. With the old 0.05 s
    bound it fell behind by the stall less 0.05 s, for good."""
    lag, overruns = asyncio.run(_lag_after_stall(0.3))
    assert overruns == 0 and abs(lag) < 0.05, (lag, overruns)
    lag_old, overruns_old = asyncio.run(_lag_after_stall(0.3, max_catchup_s=0.05))
    assert overruns_old >= 1 and lag_old > 0.2, (lag_old, overruns_old)
