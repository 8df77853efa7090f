"""Shared helpers of the mission tests: small missions, the in-process emulator, ground-truth monitors.

Every flight is the real thing on loopback: MAVLink over UDP to sitl.emulator, obstacle poses over
Zenoh from its mocap (mission.inprocess), the real SMC / ProxSuite QP (mission.app). Waits are on
conditions with timeouts; the only timed quantity is the mission duration itself.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any, Awaitable, Callable

from mission.config import MissionConfig, parse_config

REFS = {
    "quadrotor": {"type": "circle", "radius_m": 1.0, "omega_radps": 0.5},
    "ackermann": {"type": "circle", "radius_m": 1.5, "omega_radps": 0.5},
    "diffdrive": {"type": "circle", "radius_m": 0.5, "omega_radps": 0.3},
}
LIMITS = {
    "quadrotor": {"v_max_mps": 2.0, "accel_max_mps2": 3.0},
    "ackermann": {"v_min_mps": 0.25, "v_max_mps": 3.0, "accel_max_mps2": 3.0, "steer_max_rad": 0.4},
    "diffdrive": {"v_min_mps": 0.05, "v_max_mps": 0.26, "accel_max_mps2": 1.0, "yaw_rate_max_radps": 2.0},
}
CONTROLLER = {"quadrotor": {"K": 1.0}, "ackermann": {"K": 1.0}, "diffdrive": {"K": 0.3, "c": [1.0, 1.0]}}
D_BAR = {"quadrotor": 0.2, "ackermann": 0.2, "diffdrive": 0.05}


def vehicle(name: str, kind: str, autopilot: str, center: tuple[float, float], **extra: Any) -> dict[str, Any]:
    ref = dict(REFS[kind], center_enu_m=list(center))
    v: dict[str, Any] = {"name": name, "kind": kind, "autopilot": autopilot, "link": "sitl", "altitude_m": 1.2,
                         "radius_m": 0.2 if kind != "diffdrive" else 0.12, "limits": dict(LIMITS[kind]),
                         "controller": dict(CONTROLLER[kind]), "reference": ref,
                         "safety": {"d_bar": D_BAR[kind]}, "disturbance": {"d_bar": D_BAR[kind]}}
    for k, val in extra.items():
        if isinstance(val, dict) and isinstance(v.get(k), dict):
            v[k] = {**v[k], **val}
        else:
            v[k] = val
    return v


def mission(vehicles: list[dict[str, Any]], obstacles: list[dict[str, Any]] | None = None, *, duration_s: float = 10.0,
            log_dir: Path, **top: Any) -> MissionConfig:
    doc: dict[str, Any] = {
        "version": 1, "name": "test",
        "run": {"duration_s": duration_s, "control_rate_hz": 50.0, "seed": 3, "log_dir": str(log_dir)},
        "safety": {"sensing_radius_m": 1.5, "max_obstacles": 8},
        # the scenarios are timed on the emulator's clock from its start: no arming loop check, which delays arming
        # by up to its window (tests/test_arm_loop_check.py; the closed-loop flights keep it on)
        "app": {"live_view": False, "track_wait_s": 5.0, "land_timeout_s": 15.0, "hover_max_s": 3.0,
                "arm_loop_check_s": 0.0},
        "vehicles": vehicles, "obstacles": obstacles or [],
    }
    for k, val in top.items():
        doc[k] = {**doc.get(k, {}), **val} if isinstance(val, dict) else val
    return parse_config(doc, "test-mission")


class TruthMonitor:
    """Samples the emulator's ground truth at every control tick of the app (on_tick hook)."""

    def __init__(self) -> None:
        self.em: Any = None
        self.min_clearance: dict[str, float] = {}
        self.targets: dict[str, set[str]] = {}
        self.track_rows: dict[str, list[dict[str, Any]]] = {}

    def on_tick(self, runner: Any, row: dict[str, Any]) -> None:
        from mission.inprocess import truth_clearance

        name = runner.v.name
        if self.em is None:
            return
        if runner.phase in ("track", "offboard", "prestream", "stop", "land"):
            c = truth_clearance(self.em, name)
            self.min_clearance[name] = min(self.min_clearance.get(name, math.inf), c)
        if runner.phase == "track":
            self.targets.setdefault(name, set()).add(self.em.sim(name).target_kind)
            self.track_rows.setdefault(name, []).append(row)


async def fly(cfg: MissionConfig, run_dir: Path, *, monitor: TruthMonitor | None = None,
              during: Callable[[Any, Any], Awaitable[None]] | None = None, timeout_s: float = 90.0,
              **emkw: Any) -> tuple[Any, Any]:
    """Fly ``cfg`` on the in-process emulator; ``during(em, app)`` runs concurrently. Returns (result, em)."""
    from mission.app import MissionApp
    from mission.inprocess import emulated_mission

    monitor = monitor or TruthMonitor()

    async def main() -> tuple[Any, Any]:
        async with emulated_mission(cfg, **emkw) as em:
            monitor.em = em
            app = MissionApp(em.cfg, links=em.links, run_dir=run_dir, plots=False, on_tick=monitor.on_tick)
            if during is None:
                return await app.run(), em
            side = asyncio.ensure_future(during(em, app))
            try:
                result = await app.run()
            finally:
                if not side.done():
                    side.cancel()
            if side.done() and not side.cancelled() and side.exception() is not None:
                raise side.exception()  # type: ignore[misc]
            return result, em

    return await asyncio.wait_for(main(), timeout_s)


#: Ground-truth sampling of the child-process emulator (Hz): its control channel's ``status``.
TRUTH_RATE_HZ = 50.0
TRUTH_PHASES = ("track", "offboard", "prestream", "hover", "stop", "land")


class ChildTruthMonitor:
    """Samples the ground truth of the emulator child (mission.emulator_process: ``status`` over its control
    channel) while the app flies: the true clearance of each vehicle and the setpoint kind its physics follows."""

    def __init__(self) -> None:
        self.em: Any = None
        self.min_clearance: dict[str, float] = {}
        self.targets: dict[str, set[str]] = {}
        self.samples = 0

    def sample(self, app: Any, status: dict[str, Any]) -> None:
        from mission.emulator_process import truth_clearance_from_status

        self.samples += 1
        for r in app.runners:
            name = r.v.name
            if r.phase in TRUTH_PHASES:
                c = truth_clearance_from_status(self.em.cfg, status, name)
                self.min_clearance[name] = min(self.min_clearance.get(name, math.inf), c)
            if r.phase == "track" and name in status["vehicles"]:
                self.targets.setdefault(name, set()).add(status["vehicles"][name]["target_kind"])

    async def run(self, app: Any) -> None:
        period = 1.0 / TRUTH_RATE_HZ
        while True:
            self.sample(app, await self.em.status())
            await asyncio.sleep(period)


async def fly_child(cfg: MissionConfig, run_dir: Path, *, monitor: ChildTruthMonitor | None = None,
                    during: Callable[[Any, Any], Awaitable[None]] | None = None, timeout_s: float = 90.0,
                    app_start_s: float = 0.0, **emkw: Any) -> tuple[Any, Any, dict[str, Any]]:
    """Fly ``cfg`` against the emulator in its own process (mission.emulator_process, as deployed);
    ``during(em, app)`` runs concurrently; the app starts once the emulator's physics time reaches
    ``app_start_s`` (scripted obstacles are timed in it). Returns (result, em, its status after the flight)."""
    from mission.app import MissionApp
    from mission.emulator_process import emulator_process
    from mission.runctl import cancel_and_wait

    monitor = monitor or ChildTruthMonitor()

    async def main() -> tuple[Any, Any, dict[str, Any]]:
        async with emulator_process(cfg, work_dir=run_dir.parent / f"{run_dir.name}-sitl", **emkw) as em:
            monitor.em = em
            while (await em.status())["t_s"] < app_start_s:
                await asyncio.sleep(0.01)
            app = MissionApp(em.cfg, links=em.links, run_dir=run_dir, plots=False)
            watch = asyncio.ensure_future(monitor.run(app))
            side = asyncio.ensure_future(during(em, app)) if during is not None else None
            try:
                result = await app.run()
            finally:
                if side is not None and not side.done():
                    side.cancel()
                await cancel_and_wait(watch)
            if side is not None and side.done() and not side.cancelled() and side.exception() is not None:
                raise side.exception()  # type: ignore[misc]
            final = await em.status()
            return result, em, final

    return await asyncio.wait_for(main(), timeout_s)


async def until_status(em: Any, pred: Callable[[dict[str, Any]], bool], timeout_s: float, what: str,
                       period_s: float = 0.005) -> tuple[float, dict[str, Any]]:
    """Poll the emulator child's ``status`` until ``pred(status)``; returns (the monotonic time, that status).
    The time is taken when the status request went out (the child answered within the poll)."""
    import time

    deadline = time.monotonic() + timeout_s
    while True:
        t = time.monotonic()
        st = await em.status()
        if pred(st):
            return t, st
        if t > deadline:
            raise AssertionError(f"{what}: not within {timeout_s} s")
        await asyncio.sleep(period_s)
