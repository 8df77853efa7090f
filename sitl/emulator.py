"""The MAVLink vehicle emulator: N emulated autopilots over one physics task, in one task group.

    async with Emulator([VehicleSpec(kind="quadrotor", autopilot="px4", port=free_port)]) as emu:
        v = emu.vehicles[0]          # EmulatedVehicle: .sim .system_id .port .client_url .events .counters
        ...                          # MAVSDK: await mavsdk.add_any_connection(v.client_url)

One asyncio task steps every `SimVehicle` on a monotonic deadline schedule at ``physics_rate_hz``
(>= 200 Hz) and then runs each vehicle's autopilot timers and telemetry (`EmulatedVehicle.tick`).
MAVLink input is handled in the datagram callbacks of each vehicle's endpoint, between physics
steps, so a flood of datagrams delays the physics by at most one datagram's handling time and
never stalls it. When the loop falls behind (a busy machine) the schedule catches up with extra
fixed steps, yielding to the datagrams and the extras between them, for at most ``max_catchup_s``
(default 0.5 s) and then re-anchors, counting an overrun: physics time then lags wall time by the
dropped amount. Why 0.5 s and not less: a real vehicle's time never stops, and the emulator's mocap
stamps its samples with physics time, so every dropped interval ages them for good. On this 2-core
machine beside two CPU-bound processes the process is starved for up to ~0.2 s at a time; with a
0.05 s bound physics fell 0.8 s behind wall time in 20 s, past the 0.25 s stamp skew a client's
plausibility gate allows (its mocap tracks then turn untrusted and the app brakes), with 0.5 s it
stayed within one physics step (5 ms). Only a longer stall (a suspended process) re-anchors.

``extras`` are objects with ``async def run(self, emulator)`` (the mocap publisher, scripted
obstacles) started in the same task group; a failure in any task cancels the rest.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from sitl.events import EventSink
from sitl.mavlink_vehicle import EmulatedVehicle, VehicleSpec
from sitl.physics_kernel import compile_kernels
from sitl.vehicle import SimVehicle, step_batch

__all__ = ["Emulator", "VehicleSpec", "EmulatedVehicle", "default_sim_factory"]

SimFactory = Callable[[VehicleSpec], Any]


def default_sim_factory(spec: VehicleSpec) -> Any:
    """The physics half's `SimVehicle` for a spec (its defaults for the kind unless sim_params is given)."""
    from sitl.vehicle import SimVehicleParams

    params = spec.sim_params if spec.sim_params is not None else SimVehicleParams(kind=spec.kind)
    if params.kind != spec.kind:
        raise ValueError(f"vehicle {spec.vehicle_name}: sim_params.kind {params.kind!r} != spec.kind {spec.kind!r}")
    return SimVehicle(params, p_enu_m=spec.p_enu_m, yaw_enu_rad=spec.yaw_enu_rad)


class Emulator:
    """In-process emulator of one or more MAVLink vehicles (an async context manager).

    Args:
        specs: one `VehicleSpec` or several (unique system ids and client ports).
        event_log: path of the JSON-lines event log (appended), or None for memory only.
        physics_rate_hz: rate of the physics task, 200..2000 Hz (each SimVehicle sub-steps at its
            own ``physics_rate_hz`` inside ``step``).
        extras: objects with ``async def run(self, emulator)`` run in the emulator's task group.
        sim_factory: builds the physics object for a spec (default: `sitl.vehicle.SimVehicle`).
        clock: monotonic clock in seconds (injected for the schedule, the timers and the log).
        max_catchup_s: how far behind the schedule may fall before it re-anchors.
    """

    def __init__(self, specs: VehicleSpec | Sequence[VehicleSpec], *, event_log: str | Path | None = None,
                 physics_rate_hz: float = 200.0, extras: Iterable[Any] = (),
                 sim_factory: SimFactory | None = None, clock: Callable[[], float] = time.monotonic,
                 max_catchup_s: float = 0.5) -> None:
        spec_list = [specs] if isinstance(specs, VehicleSpec) else list(specs)
        if not spec_list:
            raise ValueError("Emulator needs at least one VehicleSpec")
        if not 200.0 <= physics_rate_hz <= 2000.0:
            raise ValueError(f"physics_rate_hz must be within [200, 2000], got {physics_rate_hz}")
        for attr, what in ((lambda s: s.sysid, "system id"), (lambda s: (s.link, s.client_port), "port"),
                           (lambda s: s.vehicle_name, "name")):
            seen: dict[Any, str] = {}
            for s in spec_list:
                key = attr(s)
                if what == "port" and s.link == "listen" and s.client_port == 0:
                    continue
                if key in seen:
                    raise ValueError(f"vehicles {seen[key]} and {s.vehicle_name} share the {what} {key!r}")
                seen[key] = s.vehicle_name
        self.specs = spec_list
        self.event_log = Path(event_log) if event_log is not None else None
        self.physics_rate_hz = float(physics_rate_hz)
        self.dt_s = 1.0 / self.physics_rate_hz
        self.extras = list(extras)
        self.clock = clock
        self.max_catchup_s = float(max_catchup_s)
        factory = sim_factory or default_sim_factory
        compile_kernels()  # the compiled physics loaded (or, first run on a machine, compiled) before the first step
        self._sink = EventSink(self.event_log)
        self.vehicles: list[EmulatedVehicle] = [EmulatedVehicle(s, factory(s), self._sink, clock=clock)
                                                for s in spec_list]
        self._batched = [v.sim for v in self.vehicles if isinstance(v.sim, SimVehicle)]
        self._unbatched = [v for v in self.vehicles if not isinstance(v.sim, SimVehicle)]
        self._by_sim = {id(v.sim): v for v in self.vehicles}
        # physics statistics (read by tests and the bench)
        self.physics_steps = 0
        self.physics_overruns = 0
        self.physics_dropped_s = 0.0
        self.physics_errors = 0
        self.max_step_gap_s = 0.0
        self.started_s: float | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._tasks: list[asyncio.Task[Any]] = []
        self._running = False

    # ----------------------------------------------------------------------------------- access
    def vehicle(self, key: int | str) -> EmulatedVehicle:
        """A vehicle by system id or by name."""
        for v in self.vehicles:
            if v.system_id == key or v.name == key:
                return v
        raise KeyError(f"no emulated vehicle with system id or name {key!r}")

    @property
    def t_s(self) -> float:
        """Physics time (s) since start: steps x dt."""
        return self.physics_steps * self.dt_s

    def real_time_factor(self) -> float:
        """Physics time / wall time since start (1.0 when the schedule keeps up)."""
        if self.started_s is None:
            return 0.0
        wall = self.clock() - self.started_s
        return self.t_s / wall if wall > 0 else 0.0

    def stats(self) -> dict[str, float]:
        return {"physics_steps": self.physics_steps, "t_s": self.t_s, "overruns": self.physics_overruns,
                "dropped_s": self.physics_dropped_s, "max_step_gap_s": self.max_step_gap_s,
                "physics_errors": self.physics_errors, "real_time_factor": self.real_time_factor()}

    # -------------------------------------------------------------------------------- lifecycle
    async def __aenter__(self) -> "Emulator":
        try:
            for v in self.vehicles:
                await v.open()
        except BaseException:
            self._close()
            raise
        self._tg = asyncio.TaskGroup()
        await self._tg.__aenter__()
        self._running = True
        self.started_s = self.clock()
        self._tasks.append(self._tg.create_task(self._physics(), name="sitl-physics"))
        for i, extra in enumerate(self.extras):
            self._tasks.append(self._tg.create_task(extra.run(self), name=f"sitl-extra-{i}"))
        return self

    async def __aexit__(self, exc_type: Any, exc: Any, tb: Any) -> bool | None:
        self._running = False
        for t in self._tasks:
            t.cancel()
        try:
            assert self._tg is not None
            return await self._tg.__aexit__(exc_type, exc, tb)
        finally:
            self._tasks.clear()
            self._tg = None
            self._close()

    def _close(self) -> None:
        for v in self.vehicles:
            v.close()
        self._sink.close()

    # ---------------------------------------------------------------------------------- physics
    def _step_physics(self, dt: float) -> None:
        """Every vehicle's physics by dt: the SimVehicles in one vectorised RK4 call per kind
        (`sitl.vehicle.step_batch`), any other physics object one by one. A failure is counted and
        logged for its vehicle; the other vehicles keep flying."""
        failed: list[tuple[Any, BaseException]] = []
        if self._batched:
            failed.extend(step_batch(self._batched, dt))
        for v in self._unbatched:
            try:
                v.sim.step(dt)
            except Exception as exc:  # noqa: BLE001
                failed.append((v.sim, exc))
        for sim, exc in failed:
            self.physics_errors += 1
            v = self._by_sim[id(sim)]
            v.counters["physics_errors"] += 1
            v.events.emit("physics_error", error=repr(exc))

    async def _physics(self) -> None:
        dt = self.dt_s
        clock = self.clock
        next_t = clock()
        last_step = next_t
        while True:
            next_t += dt
            delay = next_t - clock()
            # always yield, even when late, so datagrams and extras get their turn
            await asyncio.sleep(delay if delay > 0 else 0)
            now = clock()
            if now - next_t > self.max_catchup_s:
                self.physics_overruns += 1
                self.physics_dropped_s += now - next_t
                next_t = now
            self.max_step_gap_s = max(self.max_step_gap_s, now - last_step)
            last_step = now
            self._step_physics(dt)
            for v in self.vehicles:
                v.tick(now)
            self.physics_steps += 1

