"""The emulator's per-step vehicle tick (EmulatedVehicle.tick), driven on a virtual clock.

The tick skips the parts with nothing to do (telemetry before its next deadline, no parameter queued); a
part that fails is counted and logged, and the others still run on the same step.
"""

from __future__ import annotations

import asyncio
import socket

from sitl.emulator import Emulator, VehicleSpec


class _Clock:
    t = 1000.0

    def __call__(self) -> float:
        return self.t


def _received(sock: socket.socket) -> int:
    n = 0
    try:
        while True:
            sock.recv(65536)
            n += 1
    except BlockingIOError:
        return n


def test_failing_timers_are_counted_and_telemetry_still_goes_out() -> None:
    async def main() -> None:
        sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sink.bind(("127.0.0.1", 0))
        sink.setblocking(False)
        clk = _Clock()
        emu = Emulator(VehicleSpec(kind="quadrotor", autopilot="px4", port=sink.getsockname()[1]), clock=clk)
        v = emu.vehicles[0]
        await v.open()
        try:
            dt = emu.dt_s
            for _ in range(200):  # one second: every default stream due at least once
                clk.t += dt
                emu._step_physics(dt)
                v.tick(clk.t)
            await asyncio.sleep(0)
            healthy = _received(sink)
            assert healthy >= 30 and v.counters["tick_errors"] == 0

            def broken(now: float) -> None:
                raise RuntimeError("timer bug")

            v._timers = broken  # type: ignore[method-assign]
            for _ in range(200):
                clk.t += dt
                emu._step_physics(dt)
                v.tick(clk.t)
            await asyncio.sleep(0)
            assert v.counters["tick_errors"] == 200  # every step's failure counted
            assert _received(sink) >= 0.9 * healthy  # the telemetry of the same steps still went out
            assert any(e["event"] == "internal_error" and "_timers" in str(e) for e in v.events)
        finally:
            v.close()
            sink.close()

    asyncio.run(main())
