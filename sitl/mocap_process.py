"""The emulator's mocap in a process of its own: the same publisher, off the physics loop's GIL.

Publishing every body at 120 Hz costs the publishing thread ~50 µs of Python per sample (JSON
encoding, the Zenoh put): 53 bodies take a third of a core, on the thread that also runs the
physics and the MAVLink telemetry. `MocapProcess` is an Emulator extra (``async def run(self,
emulator)``) that starts a child process running :class:`sitl.mocap.MocapPublisher` unchanged,
and feeds it the vehicles' poses through shared memory:

- the parent writes, at twice the mocap rate, the physics time and each vehicle's truth pose
  (position, roll, pitch, yaw: what ``sitl.mocap.vehicle_body`` reads) into a float64 block,
  guarded by a sequence counter (odd while writing), a few µs per vehicle;
- the child reads a consistent snapshot before each tick (retrying while the counter is odd or
  changed) and publishes the obstacles at that physics time and the vehicles at their poses.

So the poses lag the physics by at most half a mocap period plus the copy (~4 ms at 120 Hz); the
obstacles are computed in the child from their scripted motions at the same physics time.
``started`` is set once the child's Zenoh session is open and its first sample went out; ``settings.listen``
then names the endpoints the child bound (a port 0 in them is the free port the child chose and holds).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import multiprocessing as mp
import time
from multiprocessing import shared_memory
from typing import Any, Sequence

import numpy as np

from sitl.mocap import MocapObstacle, MocapPublisher, MocapSettings, emulator_vehicle_name

_FIELDS = 6  # x, y, z, roll, pitch, yaw (ENU / FLU)
_HEADER = 2  # sequence counter, physics time


class _PoseView:
    """One vehicle as MocapPublisher sees it (p_enu_m, roll/pitch/yaw, t_s), from the snapshot."""

    __slots__ = ("p_enu_m", "roll_rad", "pitch_rad", "yaw_enu_rad", "t_s")

    def __init__(self) -> None:
        self.p_enu_m = np.zeros(3)
        self.roll_rad = self.pitch_rad = self.yaw_enu_rad = self.t_s = 0.0

    def roll_pitch_rad(self) -> tuple[float, float]:
        return self.roll_rad, self.pitch_rad


class _SnapshotPublisher(MocapPublisher):
    """MocapPublisher whose vehicles come from the shared-memory snapshot (refreshed per tick)."""

    def __init__(self, block: np.ndarray, views: list[_PoseView], *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self._block = block
        self._views = views
        self._t = 0.0

    def refresh(self) -> None:
        b = self._block
        for _ in range(100):
            seq = b[0]
            if seq % 2 == 0:
                snap = b.copy()
                if b[0] == seq:
                    break
            time.sleep(0)
        else:
            self.counters["torn_snapshots"] += 1
            return
        self._t = float(snap[1])
        for i, v in enumerate(self._views):
            row = snap[_HEADER + i * _FIELDS:_HEADER + (i + 1) * _FIELDS]
            v.p_enu_m = row[0:3].copy()
            v.roll_rad, v.pitch_rad, v.yaw_enu_rad = float(row[3]), float(row[4]), float(row[5])
            v.t_s = self._t

    def sender_time_s(self) -> float:
        return self._t

    def publish_tick(self, t_s: float | None = None) -> int:
        self.refresh()
        return super().publish_tick(t_s)


def _child_main(shm_name: str, names: list[str], radii: dict[str, float], settings: MocapSettings,
                obstacles: Sequence[MocapObstacle], conn: Any) -> None:  # runs in the child process
    shm = shared_memory.SharedMemory(name=shm_name)
    try:
        block = np.ndarray((_HEADER + _FIELDS * len(names),), np.float64, shm.buf)
        views = [_PoseView() for _ in names]
        pub = _SnapshotPublisher(block, views, settings, obstacles,
                                 vehicles=[(n, v, radii.get(n)) for n, v in zip(names, views)])

        async def main() -> None:
            task = asyncio.create_task(pub.run(None))
            await pub.started.wait()
            conn.send({"started": True, "listen": list(pub.settings.listen)})  # the ports it holds (port 0 chosen)
            await task

        asyncio.run(main())
    except KeyboardInterrupt:
        pass
    finally:
        del block
        shm.close()


class MocapProcess:
    """Emulator extra: the mocap (:class:`sitl.mocap.MocapPublisher`) in a child process (see module doc).

    Attributes:
        settings: the publisher's settings (endpoints, rate, format), as for an in-process mocap.
        started: set once the child publishes.
        counters: ``pose_writes`` (snapshots written by the parent).
    """

    def __init__(self, settings: MocapSettings = MocapSettings(), obstacles: Sequence[MocapObstacle] = (), *,
                 vehicle_radii: dict[str, float] | None = None, start_timeout_s: float = 20.0) -> None:
        self.settings = settings
        self.obstacles = tuple(obstacles)
        self._radii = dict(vehicle_radii or {})
        self.start_timeout_s = start_timeout_s
        self.started = asyncio.Event()
        self.counters: dict[str, int] = {"pose_writes": 0}
        self.process: Any = None

    async def run(self, emulator: Any) -> None:
        vehicles = list(emulator.vehicles) if (emulator is not None and self.settings.publish_vehicles) else []
        names = [emulator_vehicle_name(v) for v in vehicles]
        shm = shared_memory.SharedMemory(create=True, size=8 * (_HEADER + _FIELDS * max(1, len(names))))
        block = np.ndarray((_HEADER + _FIELDS * len(names),), np.float64, shm.buf)
        block[:] = 0.0
        self._write(block, vehicles, emulator)
        ctx = mp.get_context("spawn")
        parent_conn, child_conn = ctx.Pipe(duplex=False)
        self.process = ctx.Process(target=_child_main, name="sitl-mocap", daemon=True,
                                   args=(shm.name, names, self._radii, self.settings, self.obstacles, child_conn))
        self.process.start()
        try:
            ok = await asyncio.to_thread(parent_conn.poll, self.start_timeout_s)
            if not ok:
                raise RuntimeError(f"the mocap process did not start within {self.start_timeout_s} s "
                                   f"(exit code {self.process.exitcode})")
            msg = parent_conn.recv()
            if isinstance(msg, dict) and msg.get("listen"):
                self.settings = dataclasses.replace(self.settings, listen=tuple(msg["listen"]))
            self.started.set()
            period = 0.5 / self.settings.rate_hz
            while True:
                self._write(block, vehicles, emulator)
                if not self.process.is_alive():
                    raise RuntimeError(f"the mocap process exited with {self.process.exitcode}")
                await asyncio.sleep(period)
        finally:
            if self.process.is_alive():
                self.process.terminate()
            await asyncio.to_thread(self.process.join, 5.0)
            if self.process.is_alive():
                self.process.kill()
            del block
            shm.close()
            shm.unlink()

    def _write(self, block: np.ndarray, vehicles: list[Any], emulator: Any) -> None:
        block[0] += 1.0  # odd: a snapshot is being written
        t = getattr(emulator, "t_s", None)
        block[1] = float(t) if isinstance(t, (int, float)) and math.isfinite(t) else 0.0
        for i, ev in enumerate(vehicles):
            sim = ev.sim
            p = sim.p_enu_m
            roll, pitch = sim.roll_pitch_rad() if hasattr(sim, "roll_pitch_rad") else (sim.roll_rad, sim.pitch_rad)
            j = _HEADER + i * _FIELDS
            block[j:j + _FIELDS] = (p[0], p[1], p[2], roll, pitch, sim.yaw_enu_rad)
        block[0] += 1.0  # even: consistent
        self.counters["pose_writes"] += 1
