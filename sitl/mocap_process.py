"""The emulator's mocap in a process of its own: the same publisher, off the physics loop's GIL.

Publishing every body at 120 Hz costs the publishing thread ~10-20 µs per sample (JSON encoding, the
Zenoh put of a frame batch): 53 bodies take a tenth of a core or more, on the thread that also runs the
physics and the MAVLink telemetry. `MocapProcess` is an Emulator extra (``async def run(self,
emulator)``) that starts a child process running :class:`sitl.mocap.MocapPublisher` (its frame read
from shared memory), and feeds it the vehicles' poses:

- the parent looks, on an absolute schedule at four times the mocap rate, whether the physics has stepped
  since its last write, and if so writes the physics time and each vehicle's truth pose (position, roll,
  pitch, yaw: what ``sitl.mocap.vehicle_body`` reads) into a float64 block, guarded by a sequence counter
  (odd while writing): for the emulator's fleet (SimVehicles stepped together) every pose in one compiled
  call (`sitl.vehicle.fleet_poses`, ~0.1 µs per vehicle), for other physics objects ~2 µs per vehicle;
- the child reads a consistent snapshot at each frame (retrying while the counter is odd or changed) and
  publishes the obstacles at that physics time and the vehicles at their poses.

Every frame carries a newer physics time than the one before: a client's obstacle gate drops a repeated
stamp as a duplicate. A frame whose snapshot has not advanced (the physics stepped late, or the parent's
loop was late writing it) polls for the next snapshot for up to 0.8 of a period and goes out as soon as it
comes; if none comes it is skipped (``stale_ticks``), never published twice. A snapshot is written at most a
quarter of a mocap period (~2 ms at 120 Hz, plus the loop's lateness) after the physics step it holds, and
each pose's stamp is the physics time it was true at. The obstacles are computed in the child from their scripted motions at
the same physics time. ``started`` is set once the child's Zenoh session is open and its first sample went
out; ``settings.listen`` then names the endpoints the child bound (a port 0 in them is the free port the
child chose and holds). :meth:`MocapProcess.publisher_counters` reads the child's own counters (frames
published, late and stale ones, samples) and its CPU time while it runs.
"""

from __future__ import annotations

import asyncio
import dataclasses
import math
import multiprocessing as mp
import os
import time
from multiprocessing import shared_memory
from typing import Any, Sequence

import numpy as np

from sitl.mocap import (
    MocapObstacle,
    MocapPublisher,
    MocapSettings,
    check_unique_bodies,
    emulator_vehicle_name,
    obstacle_body,
    quat_wxyz_from_euler_flu_enu_rows,
)
from sitl.vehicle import fleet_poses

_FIELDS = 6  # x, y, z, roll, pitch, yaw (ENU / FLU)
_HEADER = 2  # sequence counter, physics time
# Written by the child after every frame, read by the parent (MocapProcess.publisher_counters): the publisher's
# own account, so a bench can tell frames never published from samples lost between the two processes.
STAT_NAMES = ("ticks", "late_ticks", "stale_ticks", "samples", "sent", "dropped", "errors", "publish_us",
              "last_stamp_us")  # the stamp of the last frame published (µs of physics time; -1 before the first)
# A frame whose snapshot has not advanced looks again every _FRESH_POLL_S for a newer one, for up to this
# share of a period: the physics steps late now and then and catches up, so a frame waits for the step rather
# than be skipped (the sample leaves as soon as the step is written: no added latency); then it is stale.
_FRESH_POLL_S = 0.0005
_FRESH_WAIT_PERIODS = 0.8
# The parent looks for a new physics step this many times per mocap period, and writes the snapshot if so.
_WRITER_POLLS_PER_PERIOD = 4


class _SnapshotPublisher(MocapPublisher):
    """MocapPublisher whose vehicles come from the shared-memory snapshot (read at every frame)."""

    def __init__(self, block: np.ndarray, stats: np.ndarray, names: Sequence[str], radii: dict[str, float],
                 settings: MocapSettings, obstacles: Sequence[MocapObstacle]) -> None:
        super().__init__(settings, obstacles)
        self._block = block
        self._stats = stats
        self._names = list(names)
        self._radii = [radii.get(n) for n in self._names]
        self._t = 0.0
        self._p = np.zeros((len(self._names), 3))
        self._rpy = np.zeros((len(self._names), 3))

    def refresh(self) -> bool:
        """Read a consistent snapshot (False: torn 100 times in a row, the previous one kept)."""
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
            return False
        self._t = float(snap[1])
        rows = snap[_HEADER:].reshape(-1, _FIELDS)
        self._p, self._rpy = rows[:, 0:3], rows[:, 3:6]
        return True

    def fresh_snapshot(self, wait_s: float) -> bool:
        """Read the snapshot; True once its physics time is newer than the last frame's (waits up to wait_s)."""
        last = self.last_t_s
        ok = self.refresh()
        if last is None or (ok and self._t > last):
            return True
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            time.sleep(_FRESH_POLL_S)
            if self._block[1] > last and self.refresh() and self._t > last:  # type: ignore[operator]
                return True
        return False

    def sender_time_s(self) -> float:
        return self._t

    def frame(self, t_s: float) -> tuple[list[str], list[tuple[Any, Any, float | None]]]:
        names = [o.name for o in self.obstacles]
        poses: list[tuple[Any, Any, float | None]] = []
        for o in self.obstacles:
            b = obstacle_body(o, t_s)
            poses.append((b.p_enu_m, b.q_wxyz, b.radius_m))
        if self.settings.publish_vehicles and self._names:
            q = quat_wxyz_from_euler_flu_enu_rows(self._rpy).tolist()
            names += self._names
            poses += zip(self._p.tolist(), q, self._radii)
        return names, poses

    def publish_tick(self, t_s: float | None = None) -> int:
        if t_s is None:  # still not newer after most of a period: the frame is skipped as stale
            self.fresh_snapshot(_FRESH_WAIT_PERIODS / self.settings.rate_hz)
        sent = super().publish_tick(t_s)
        self.write_stats()
        return sent

    def write_stats(self) -> None:
        c = self.counters
        last = round(self.last_t_s * 1e6) if self.last_t_s is not None else -1
        self._stats[:] = [c[k] for k in STAT_NAMES[:-1]] + [last]

    def _count_late(self, missed: int) -> None:
        super()._count_late(missed)
        self.write_stats()


def _child_main(shm_name: str, names: list[str], radii: dict[str, float], settings: MocapSettings,
                obstacles: Sequence[MocapObstacle], conn: Any) -> None:  # runs in the child process
    shm = shared_memory.SharedMemory(name=shm_name)
    try:
        n = _HEADER + _FIELDS * len(names)
        block = np.ndarray((n,), np.float64, shm.buf)
        stats = np.ndarray((len(STAT_NAMES),), np.float64, shm.buf, offset=8 * n)
        pub = _SnapshotPublisher(block, stats, names, radii, settings, obstacles)

        async def main() -> None:
            task = asyncio.create_task(pub.run(None))
            await pub.started.wait()
            conn.send({"started": True, "listen": list(pub.settings.listen)})  # the ports it holds (port 0 chosen)
            await task

        asyncio.run(main())
    except KeyboardInterrupt:
        pass
    finally:
        del block, stats
        shm.close()


def _process_cpu_s(pid: int) -> float | None:
    """CPU time (user + system, every thread) of a running process, from /proc (Linux); None elsewhere."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


class MocapProcess:
    """Emulator extra: the mocap (:class:`sitl.mocap.MocapPublisher`) in a child process (see module doc).

    Attributes:
        settings: the publisher's settings (endpoints, rate, format), as for an in-process mocap.
        started: set once the child publishes.
        counters: ``pose_writes`` (snapshots written by the parent).

    :meth:`publisher_counters` reads the child publisher's own counters (``STAT_NAMES``) while it runs.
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
        self._stats: np.ndarray | None = None
        self._t0 = time.monotonic()

    async def run(self, emulator: Any) -> None:
        vehicles = list(emulator.vehicles) if (emulator is not None and self.settings.publish_vehicles) else []
        names = [emulator_vehicle_name(v) for v in vehicles]
        check_unique_bodies([o.name for o in self.obstacles] + names)
        n = _HEADER + _FIELDS * len(names)
        shm = shared_memory.SharedMemory(create=True, size=8 * (n + len(STAT_NAMES)))
        block = np.ndarray((n,), np.float64, shm.buf)
        block[:] = 0.0
        self._stats = np.ndarray((len(STAT_NAMES),), np.float64, shm.buf, offset=8 * n)
        self._stats[:] = 0.0
        self._t0 = time.monotonic()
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
            # absolute deadlines (a relative sleep drifts by the loop's lateness every time); a write only
            # when the physics stepped since the last one: the child needs a newer snapshot per frame
            period = 1.0 / (_WRITER_POLLS_PER_PERIOD * self.settings.rate_hz)
            next_t = time.monotonic()
            written = getattr(emulator, "physics_steps", None)
            while True:
                steps = getattr(emulator, "physics_steps", None)
                if steps is None or steps != written:
                    self._write(block, vehicles, emulator)
                    written = steps
                if not self.process.is_alive():
                    raise RuntimeError(f"the mocap process exited with {self.process.exitcode}")
                next_t += period
                now = time.monotonic()
                if now > next_t + period:  # the loop was blocked: carry on from now, no burst of writes
                    next_t = now
                await asyncio.sleep(max(0.0, next_t - now))
        finally:
            if self.process.is_alive():
                self.process.terminate()
            await asyncio.to_thread(self.process.join, 5.0)
            if self.process.is_alive():
                self.process.kill()
            self._stats = None
            del block
            shm.close()
            shm.unlink()

    def publisher_counters(self) -> dict[str, int]:
        """The child publisher's counters as of its last frame (``STAT_NAMES``) and ``cpu_us``, the child
        process's CPU time (every thread: Zenoh's too; from /proc, 10 ms resolution); empty when not running."""
        st = self._stats
        if st is None:
            return {}
        out = {k: int(v) for k, v in zip(STAT_NAMES, st.copy())}
        cpu = _process_cpu_s(self.process.pid) if self.process is not None and self.process.pid else None
        if cpu is not None:
            out["cpu_us"] = int(cpu * 1e6)
        return out

    def _write(self, block: np.ndarray, vehicles: list[Any], emulator: Any) -> None:
        block[0] += 1.0  # odd: a snapshot is being written
        t = getattr(emulator, "t_s", None)
        # no physics time (run without an emulator): seconds since start, as a standalone MocapPublisher
        block[1] = float(t) if isinstance(t, (int, float)) and math.isfinite(t) else time.monotonic() - self._t0
        poses = fleet_poses([ev.sim for ev in vehicles])  # the emulator's fleet: every pose in one call
        if poses is not None:
            block[_HEADER:] = poses.ravel()
            block[0] += 1.0  # even: consistent
            self.counters["pose_writes"] += 1
            return
        rows: list[float] = []  # one copy into the block: a slice assignment per vehicle costs more than its reads
        for ev in vehicles:
            sim = ev.sim
            p = sim.p_enu_m
            roll, pitch = sim.roll_pitch_rad() if hasattr(sim, "roll_pitch_rad") else (sim.roll_rad, sim.pitch_rad)
            rows += p.tolist()[:3] if isinstance(p, np.ndarray) else (p[0], p[1], p[2])
            rows += (roll, pitch, sim.yaw_enu_rad)
        if rows:
            block[_HEADER:] = rows
        block[0] += 1.0  # even: consistent
        self.counters["pose_writes"] += 1
