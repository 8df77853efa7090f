"""The mission app: one asyncio.TaskGroup per vehicle flying the SMC + C3BF-QP closed loop over MAVLink.

Per vehicle (:class:`VehicleRunner`), four tasks in one TaskGroup (DESIGN.md data flow):

* ``sequence``: connect -> health (a streaming position) -> obstacle tracks present -> arm ->
  (quadrotor: takeoff) -> stream setpoints -> OFFBOARD/GUIDED -> track for ``run.duration_s`` ->
  land (quadrotor) / stop (rovers) -> disarm.
* ``control``: the fixed-rate tick on a monotonic deadline schedule (``run.control_rate_hz``):
  telemetry -> native state (mission.vehicles) -> SMC u_smc (eqn:control_law_simplified) ->
  C3BF-QP u* (eq:main_qp_tv, control.safety) -> setpoint on the wire -> one flight-log row. Its
  jitter (start - deadline) and its work (compute time) are measured and logged every tick.
* ``watchdog``: carries out the slow failsafe actions the tick decides (mission.failsafe): asking
  the autopilot for HOLD, re-entering OFFBOARD when the mission may resume, ending it otherwise.
* ``telemetry``: follows the position stream (rate for the status) and publishes the vehicle's state
  on Zenoh (``coneguard/vehicles/<name>/state``) and its estimated tracks.

Obstacles come from :class:`mission.tracks.ObstacleHub` (Zenoh mocap -> one tracker per body), the
other vehicles of the mission included; each tick builds the vehicle's ObstacleSet from it.

The clock is injected (:class:`mission.timing.Clock`); it must be the clock the link stamps its
telemetry with (``time.monotonic`` for the real links). A stop request (Ctrl-C) ends tracking and
runs the normal land/stop/disarm path; the flight log is flushed every tick regardless.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Awaitable, Callable, Mapping

import numpy as np

from control.reference import RefSample
from control.safety import InputBox, SafetyFilter, SafetyResult
from control.smc import SlidingModeController
from links.errors import CommandDenied, LinkError, LinkTimeout
from links.vehicle_link import LandedState, Telemetry
from mission.config import MissionConfig, VehicleConfig
from mission.failsafe import FailsafeMonitor, FailsafeParams, FailsafeStatus
from mission.flightlog import (
    FLIGHT_LOG_NAME,
    TRACK_LOG_NAME,
    BodyColumns,
    FlightLog,
    columns_for,
    read_flightlog,
    state_columns,
    write_meta,
)
from mission.runctl import cancel_and_wait
from mission.timing import Clock, MonotonicClock, RunningStats, Tick, TickSchedule
from mission.tracks import BodySpec, ObstacleHub, VehicleObstacles, clearance_m
from mission.vehicles import AdapterParams, make_adapter
from mission.vehicles.base import Setpoint
from mission.vehicles.send import send_setpoint

#: Correction above which the filter counts as not transparent (same tolerance as mission.simulate).
CORRECTION_TOL = 1e-6
SLACK_TOL = 1e-6
#: Rovers: the controller's speed never goes below this (h_v is singular at v = 0, ass:forward_motion).
MIN_CONTROL_SPEED_MPS = 0.05
#: How long a watchdog action (HOLD, OFFBOARD) may take before it is retried.
ACTION_TIMEOUT_S = 3.0
#: Telemetry task: wait for the next position at most this long before re-checking.
TELEMETRY_POLL_S = 0.5
#: An obstacle closes in when its range rate is below -CLOSING_MPS (hover before landing).
CLOSING_MPS = 0.05
#: Disarm may fail while the autopilot still sees motion; retry this often.
DISARM_ATTEMPTS = 3


class MissionError(RuntimeError):
    """A vehicle could not fly its mission (the message says which step and why)."""


@dataclass
class VehicleStatus:
    """What the live view shows for one vehicle (updated by the runner every tick)."""

    name: str
    kind: str
    autopilot: str
    phase: str = "init"
    mode: str = "?"
    armed: bool = False
    err_m: float = math.nan
    clearance_m: float = math.nan
    nearest: str = ""
    qp_status: str = ""
    qp_active: int = 0
    qp_fallbacks: int = 0
    failsafe: str = ""
    setpoint_rate_hz: float = 0.0
    telemetry_rate_hz: float = 0.0
    t_track_s: float = math.nan
    duration_s: float = math.nan
    ticks: int = 0
    error: str = ""
    done: bool = False


@dataclass
class VehicleResult:
    """The outcome of one vehicle's mission."""

    name: str
    completed: bool
    error: str
    phase: str
    run_dir: Path
    metrics: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, Any] = field(default_factory=dict)


def _wait_any(*aws: Awaitable[Any]) -> Awaitable[None]:
    """Wait until the first of several awaitables completes; the others are cancelled."""

    async def run() -> None:
        tasks = [asyncio.ensure_future(a) for a in aws]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            await cancel_and_wait(*tasks)

    return run()


def adapter_params(v: VehicleConfig) -> AdapterParams:
    il = v.inner_loop
    return AdapterParams(
        limits=v.vehicle_limits(), altitude_m=v.altitude_m, alt_kp_per_s2=il.alt_kp_per_s2, alt_kd_per_s=il.alt_kd_per_s,
        alt_accel_max_mps2=il.alt_accel_max_mps2, speed_lead_s=il.speed_lead_s, heading_lead_s=il.heading_lead_s,
        steer_lead_s=il.steer_lead_s, windup_speed_mps=il.windup_speed_mps, windup_heading_rad=il.windup_heading_rad,
        steer_fusion_gain=il.steer_fusion_gain, steer_fusion_min_speed_mps=il.steer_fusion_min_speed_mps,
    )


def failsafe_params(v: VehicleConfig) -> FailsafeParams:
    f = v.failsafe
    return FailsafeParams(f.telemetry_timeout_s, f.link_timeout_s, f.track_max_age_s, f.qp_fallback_hold_s,
                          f.hold_mode_after_s, f.resume_after_link_loss)


def body_specs(cfg: MissionConfig) -> tuple[list[BodySpec], dict[str, str]]:
    """Every tracked body (obstacles, then the vehicles' own bodies) and the key aliases."""
    bodies = [BodySpec(o.name, o.radius_m, o.estimator if o.estimator != "truth" else "auto") for o in cfg.obstacles]
    aliases = {o.key: o.name for o in cfg.obstacles if o.key}
    if cfg.app.fleet_obstacles:
        bodies += [BodySpec(v.body, max(v.radius_m, 1e-3), "constant_velocity", v.name) for v in cfg.vehicles]
    return bodies, aliases


def obstacle_rows(cfg: MissionConfig, v: VehicleConfig) -> list[str]:
    """The fixed row order of one vehicle's ObstacleSet: the obstacles, then the other vehicles."""
    rows = [o.name for o in cfg.obstacles]
    if cfg.app.fleet_obstacles:
        rows += [w.body for w in cfg.vehicles if w.name != v.name and w.body != v.body]
    return rows


class VehicleRunner:
    """Flies one vehicle's mission on an open :class:`links.vehicle_link.VehicleLink`."""

    def __init__(
        self,
        cfg: MissionConfig,
        vcfg: VehicleConfig,
        link: Any,
        hub: ObstacleHub,
        run_dir: Path,
        *,
        clock: Clock | None = None,
        stop: asyncio.Event | None = None,
        phase_s: float = 0.0,
        state_publisher: Any = None,
        on_tick: Callable[["VehicleRunner", dict[str, Any]], None] | None = None,
    ) -> None:
        self.cfg, self.v, self.link, self.hub = cfg, vcfg, link, hub
        self.clock: Clock = clock or MonotonicClock()
        self.stop = stop or asyncio.Event()
        self.run_dir = Path(run_dir) / vcfg.name
        self.phase_s = phase_s
        self.state_publisher = state_publisher
        self.on_tick = on_tick
        self.period_s = 1.0 / cfg.run.control_rate_hz
        self.model = vcfg.make_model()
        self.reference = vcfg.make_reference()
        self.limits = vcfg.vehicle_limits()
        self.adapter = make_adapter(vcfg.kind, vcfg.autopilot, adapter_params(vcfg), vcfg.geometry.l_f_m,
                                    vcfg.geometry.l_r_m)
        self.smc = SlidingModeController(self.model, vcfg.smc_params())
        self.safety = SafetyFilter(self.model, InputBox.from_limits(self.limits, self.model.kind),
                                   vcfg.safety_params(cfg.run.control_rate_hz), vcfg.radius_m, self.limits)
        self.monitor = FailsafeMonitor(failsafe_params(vcfg))
        self.rows = obstacle_rows(cfg, vcfg)
        self._state_cols = state_columns(self.model.state_names)
        self._row_cols = tuple(BodyColumns.of(name) for name in self.rows)
        self.lambda_ = float(vcfg.smc_params().lambda_)
        self.status = VehicleStatus(vcfg.name, vcfg.kind, vcfg.autopilot, duration_s=cfg.run.duration_s)
        self.phase = "init"
        self.t_ref0 = math.nan
        self.fs = FailsafeStatus("track", frozenset(), math.nan)
        self.jitter = RunningStats()
        self.compute = RunningStats()
        self.latency = RunningStats()  # newest mocap sample receive -> its setpoint sent (s)
        self.counters: dict[str, int] = {"ticks": 0, "setpoints": 0, "tick_errors": 0, "send_errors": 0,
                                         "skipped_deadlines": 0, "holds": 0, "offboard_entries": 0,
                                         "qp_fallbacks": 0, "bad_telemetry": 0}
        self._good_tel: Telemetry | None = None
        self._hold_ref: RefSample | None = None  # the point held (with the filter on) before landing
        self._last_on_s = -math.inf  # last tick with an obstacle closing in (hover before landing)
        self.stop_now: asyncio.Event | None = None  # a second stop request: skip the hover, land now
        self._bad_tel_t = math.nan
        self.log: FlightLog | None = None
        self.track_log: FlightLog | None = None
        self.error = ""
        self.completed = False
        self._done = asyncio.Event()
        self._abort = asyncio.Event()
        self._streaming = asyncio.Event()
        self._hold_requested = False
        self._mode_in_hold = False
        self._last_fallback = False
        self._sp_times: deque[float] = deque()  # send times of the last second (setpoint rate)
        self._tel_times: deque[float] = deque()  # position arrivals of the last second (telemetry rate)
        self._last_tel_t = -math.inf
        self._was_braking = False
        self.last_row: dict[str, Any] = {}

    # ------------------------------------------------------------------ lifecycle
    async def run(self) -> VehicleResult:
        """Fly the mission; never raises for a vehicle failure (the result says what happened)."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        cols = columns_for(self.model.state_names, self.rows)
        self.log = FlightLog(self.run_dir / FLIGHT_LOG_NAME, cols, fsync=self.cfg.app.log_fsync)
        self.track_log = FlightLog(self.run_dir / TRACK_LOG_NAME, cols, fsync=self.cfg.app.log_fsync)
        self._write_meta()
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._sequence_guarded(), name=f"{self.v.name}.sequence")
                tg.create_task(self._control_loop(), name=f"{self.v.name}.control")
                tg.create_task(self._watchdog(), name=f"{self.v.name}.watchdog")
                tg.create_task(self._telemetry(), name=f"{self.v.name}.telemetry")
        except* Exception as eg:  # a bug in a task: record it, the vehicle's mission failed
            self.error = self.error or "; ".join(f"{type(e).__name__}: {e}" for e in eg.exceptions)
        finally:
            for lg in (self.log, self.track_log):
                if lg is not None:
                    lg.close()
            self.status.done = True
            self.status.error = self.error
            self._write_meta()
        return VehicleResult(self.v.name, self.completed, self.error, self.phase, self.run_dir, {}, self.stats())

    def stats(self) -> dict[str, Any]:
        j50, j99 = self.jitter.percentiles()
        c50, c99 = self.compute.percentiles()
        l50, l99 = self.latency.percentiles()
        return {
            **self.counters,
            "jitter_p50_us": _us(j50), "jitter_p99_us": _us(j99), "jitter_max_us": _us(self.jitter.max()),
            "compute_p50_us": _us(c50), "compute_p99_us": _us(c99),
            "sample_to_setpoint_p50_us": _us(l50), "sample_to_setpoint_p99_us": _us(l99),
            "failsafe_counts": dict(self.monitor.counts),
            "completed": self.completed, "error": self.error, "phase": self.phase,
        }

    def _write_meta(self) -> None:
        write_meta(self.run_dir, {
            "vehicle": self.v.name, "kind": self.v.kind, "autopilot": self.v.autopilot, "backend": self.v.backend,
            "link": self.v.link, "config": self.cfg.source, "control_rate_hz": self.cfg.run.control_rate_hz,
            "duration_s": self.cfg.run.duration_s, "obstacle_rows": self.rows, "radius_m": self.v.radius_m,
            "state_names": list(self.model.state_names), "frame": "ENU (x east, y north), SI units, radians",
            "stats": self.stats(),
        })

    def _set_phase(self, phase: str) -> None:
        self.phase = phase
        self.status.phase = phase

    async def _sequence_guarded(self) -> None:
        try:
            await self._sequence()
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # noqa: BLE001 - a vehicle failure must land the vehicle, not crash the app
            self.error = f"{self.phase}: {type(exc).__name__}: {exc}"
            self._set_phase("failed")
            with contextlib.suppress(Exception):
                await self._safe_stop()
        finally:
            self._done.set()

    # ------------------------------------------------------------------ flight sequence
    async def _sequence(self) -> None:
        app = self.cfg.app
        link = self.link
        self._set_phase("connect")
        await asyncio.wait_for(link.connect(), app.connect_timeout_s)
        self._set_phase("health")
        await asyncio.wait_for(link.wait_ready(), app.ready_timeout_s)
        tel = await link.wait_telemetry(app.ready_timeout_s)
        if not tel.has_position:
            raise MissionError("no finite local position from the autopilot: check its estimator / streams")
        self._set_phase("tracks")
        await self._wait_tracks(app.track_wait_s)
        if self.stop.is_set():
            return
        self._set_phase("arm")
        await link.arm()
        if self.v.kind == "quadrotor":
            self._set_phase("takeoff")
            await self._interruptible(link.takeoff(self.v.altitude_m), app.takeoff_timeout_s)
            if self.stop.is_set():
                await self._safe_stop()
                return
        self._set_phase("prestream")
        self.adapter.reset(link.telemetry())
        self._streaming.set()
        await self._sleep(app.prestream_s)
        self._set_phase("offboard")
        await self._enter_offboard()
        self._set_phase("track")
        self.adapter.reset(link.telemetry())
        self.t_ref0 = self.clock.now()
        await _wait_any(self.clock.sleep_until(self.t_ref0 + self.cfg.run.duration_s), self.stop.wait(),
                        self._abort.wait())
        finished = not self.stop.is_set() and not self._abort.is_set()
        await self._safe_stop()
        if self._abort.is_set() and not self.error:
            self.error = f"aborted by failsafe: {self.fs.reason}"
        self.completed = finished and not self.error
        self._set_phase("done" if self.completed else ("stopped" if self.stop.is_set() else "aborted"))

    async def _interruptible(self, aw: Awaitable[Any], timeout_s: float) -> None:
        task = asyncio.ensure_future(asyncio.wait_for(aw, timeout_s))
        stop = asyncio.ensure_future(self.stop.wait())
        try:
            await asyncio.wait([task, stop], return_when=asyncio.FIRST_COMPLETED)
        finally:
            stop.cancel()
        if task.done():
            task.result()  # re-raise a failure
        else:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task

    async def _sleep(self, dt_s: float) -> None:
        await self.clock.sleep_until(self.clock.now() + dt_s)

    async def _wait_tracks(self, timeout_s: float) -> None:
        """Before arming: every configured obstacle must have a track (fleet bodies may come later)."""
        wanted = [o.name for o in self.cfg.obstacles]
        if timeout_s <= 0 or not wanted:
            return
        deadline = self.clock.now() + timeout_s
        while self.hub.missing(wanted):
            if self.clock.now() >= deadline:
                raise MissionError(f"no mocap samples for obstacle(s) {', '.join(self.hub.missing(wanted))} within "
                                   f"{timeout_s} s (keys {list(self.cfg.zenoh.pose_keys)}, endpoints "
                                   f"{list(self.cfg.zenoh.connect)}): not arming")
            await self._sleep(0.02)

    async def _enter_offboard(self) -> None:
        await asyncio.wait_for(self.link.start_offboard(), ACTION_TIMEOUT_S + 1.0)
        self.counters["offboard_entries"] += 1
        self._mode_in_hold = False

    async def _safe_stop(self) -> None:
        """End of the mission or a failure: brake, land (quadrotor) / stop and hold (rovers), disarm."""
        app = self.cfg.app
        link = self.link
        tel = link.telemetry()
        if not tel.armed:
            self._streaming.clear()
            return
        if self.v.kind == "quadrotor":
            await self._hover_until_clear()
            self._set_phase("land")
            self._streaming.clear()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(link.land(), ACTION_TIMEOUT_S + 1.0)
            deadline = self.clock.now() + app.land_timeout_s
            while self.clock.now() < deadline:
                t = link.telemetry()
                if not t.armed or (t.landed_state is LandedState.ON_GROUND and t.p_enu_m[2] < 0.1):
                    break
                await self._sleep(0.05)
        else:
            self._set_phase("stop")  # the control loop streams brake setpoints in this phase
            self._streaming.set()
            deadline = self.clock.now() + app.land_timeout_s
            while self.clock.now() < deadline:
                t = link.telemetry()
                if t.has_position and math.hypot(t.v_enu_mps[0], t.v_enu_mps[1]) < app.stop_speed_mps:
                    break
                await self._sleep(0.02)
            self._streaming.clear()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(link.hold(), ACTION_TIMEOUT_S + 1.0)
        self._set_phase("disarm")
        for _ in range(DISARM_ATTEMPTS):
            if not link.telemetry().armed:
                break
            try:
                await asyncio.wait_for(link.disarm(), ACTION_TIMEOUT_S + 1.0)
                break
            except (LinkTimeout, CommandDenied, LinkError, TimeoutError):
                await self._sleep(0.5)

    async def _hover_until_clear(self) -> None:
        """Before landing (which the autopilot flies on its own, blind to the obstacles): hold the current
        point under the safety filter until no obstacle in the sensing radius has been closing in for
        ``app.hover_clear_s`` (at most ``app.hover_max_s``). Skipped when the inputs are not trustworthy (a failsafe is active) or not in
        OFFBOARD."""
        tel = self.link.telemetry()
        max_s, clear_s = self.cfg.app.hover_max_s, self.cfg.app.hover_clear_s
        if max_s <= 0 or self.fs.action != "track" or not tel.has_position or not tel.offboard or self._second_stop():
            return
        p = np.array(tel.p_enu_m[:2], float)
        self._hold_ref = RefSample(p, np.zeros(2), np.zeros(2))
        self._set_phase("hover")
        self._streaming.set()
        start = self.clock.now()
        self._last_on_s = max(self._last_on_s, start)
        while self.clock.now() - start < max_s and self.fs.action == "track" and not self._second_stop():
            if self.clock.now() - self._last_on_s >= clear_s:
                break
            await self._sleep(0.05)

    def _closing_in(self, vo: VehicleObstacles, p: np.ndarray, ups: np.ndarray) -> bool:
        """Is an obstacle inside the sensing radius getting closer (range rate below -CLOSING_MPS)?

        The hover before landing waits for this to be false: "no row on" would not do, since a C3BF row
        switches on near h = 0, and h -> 0 for any obstacle as the vehicle comes to rest."""
        if not np.any(vo.seen):
            return False
        rel = vo.obstacles.p - p
        dist = np.linalg.norm(rel, axis=1)
        rate = np.einsum("ij,ij->i", rel, vo.obstacles.v - ups) / np.maximum(dist, 1e-9)
        near = vo.seen & (dist - vo.obstacles.radius_m - self.v.radius_m <= self.safety.params.sensing_radius_m)
        return bool(np.any(near & (rate < -CLOSING_MPS)))

    def _second_stop(self) -> bool:
        return self.stop_now is not None and self.stop_now.is_set()

    # ------------------------------------------------------------------ control loop
    async def _control_loop(self) -> None:
        schedule = TickSchedule(self.clock, self.cfg.run.control_rate_hz, phase_s=self.phase_s)
        while not self._done.is_set():
            tick = await schedule.next()
            if self._done.is_set():
                break
            self.counters["skipped_deadlines"] += tick.skipped
            if not self._streaming.is_set():
                continue
            try:
                await self._tick(tick)
            except Exception as exc:  # noqa: BLE001 - the loop must keep braking whatever a tick did
                self.counters["tick_errors"] += 1
                self.error = self.error or f"tick error: {type(exc).__name__}: {exc}"
                with contextlib.suppress(Exception):
                    await send_setpoint(self.link, self.adapter.brake(self.link.telemetry()))

    def _telemetry_sample(self) -> Telemetry:
        """The newest telemetry whose position and velocity are finite; a non-finite one is counted and
        dropped (the last good one ages instead, so only a lasting problem trips the watchdog)."""
        tel: Telemetry = self.link.telemetry()
        finite = all(math.isfinite(c) for c in (*tel.p_enu_m, *tel.v_enu_mps[:2]))
        if finite or not math.isfinite(tel.t_position_mono_s):
            self._good_tel = tel
            return tel
        if tel.t_position_mono_s != self._bad_tel_t:
            self._bad_tel_t = tel.t_position_mono_s
            self.counters["bad_telemetry"] += 1
        good = self._good_tel
        if good is None:
            return tel
        # keep the link's newest mode/armed/heartbeat, the last good position and its age
        return Telemetry(p_enu_m=good.p_enu_m, v_enu_mps=good.v_enu_mps, yaw_enu_rad=good.yaw_enu_rad,
                         yaw_rate_enu_radps=good.yaw_rate_enu_radps, armed=tel.armed, mode=tel.mode,
                         offboard=tel.offboard, landed_state=tel.landed_state,
                         t_position_mono_s=good.t_position_mono_s, t_attitude_mono_s=good.t_attitude_mono_s,
                         t_heartbeat_mono_s=tel.t_heartbeat_mono_s, t_landed_mono_s=tel.t_landed_mono_s,
                         time_boot_ms=good.time_boot_ms)

    def _control_state(self, x: np.ndarray) -> np.ndarray:
        """The state the controller sees: rovers keep v above a small floor (h_v^-1 exists, ass:forward_motion)."""
        if self.model.kind == "quadrotor":
            return x
        xc = x.copy()
        floor = max(self.limits.v_min_mps, MIN_CONTROL_SPEED_MPS)
        xc[3] = max(xc[3], floor)
        return xc

    async def _tick(self, tick: Tick) -> None:
        t_start = time.perf_counter()
        now = tick.start_s
        link = self.link
        tel: Telemetry = self._telemetry_sample()
        dt = self.period_s
        pos_age = now - tel.t_position_mono_s if tel.has_position else math.inf
        hb_age = now - tel.t_heartbeat_mono_s
        tracking = self.phase == "track" and math.isfinite(self.t_ref0)
        controlled = tracking or (self.phase == "hover" and self._hold_ref is not None)
        row: dict[str, Any] = {"tick": tick.index, "t_mono_s": now, "phase": self.phase, "jitter_s": tick.jitter_s,
                               "period_s": tick.period_s, "tel_age_s": pos_age, "mode": tel.mode,
                               "armed": tel.armed, "lambda": self.lambda_, "robot_radius_m": self.v.radius_m}
        res: SafetyResult | None = None
        vo: VehicleObstacles | None = None
        x = None
        have_state = tel.has_position and all(math.isfinite(c) for c in tel.v_enu_mps[:2])
        if have_state:
            x = self.adapter.state(tel, dt)
            p = self.model.position(x)
            ups = self.model.velocity(x)
            row.update(zip(self._state_cols, x.tolist()))
            row.update(p_x_m=p[0], p_y_m=p[1], v_x_mps=ups[0], v_y_mps=ups[1], alt_m=tel.p_enu_m[2],
                       yaw_rad=tel.yaw_enu_rad)
            vo = self.hub.for_vehicle(self.rows, now, p)
            self._obstacle_columns(row, vo, p)
        # watchdogs: which tracks matter (last seen inside the sensing radius)
        track_ages: dict[str, float] = {}
        if vo is not None:
            sensing = self.safety.params.sensing_radius_m
            for i, (name, cols) in enumerate(zip(vo.names, self._row_cols)):
                if vo.seen[i] and row.get(cols.clearance, math.inf) <= sensing:
                    track_ages[name] = float(vo.age_s[i])
        self.fs = self.monitor.update(now, heartbeat_age_s=hb_age, position_age_s=pos_age, track_ages_s=track_ages,
                                      qp_fallback=self._last_fallback and tracking)
        row["failsafe"] = self.fs.label
        if self.fs.action == "abort":
            self._abort.set()
        sp: Setpoint
        if controlled and x is not None and vo is not None:
            t_ref = now - self.t_ref0
            ref = self.reference(t_ref) if tracking else self._hold_ref
            xc = self._control_state(x)
            out = self.smc(xc, ref)
            t_qp = time.perf_counter()
            res = self.safety.filter(xc, out.u, vo.obstacles)
            row["qp_us"] = (time.perf_counter() - t_qp) * 1e6
            # Only the braking fallback arms the QP-fallback watchdog: a least-violation input or a backup
            # maneuver is a deliberate evasion that a brake after qp_fallback_hold_s would cut short.
            self._last_fallback = res.fallback_action in ("brake", "hold")
            if self._closing_in(vo, p, self.model.velocity(xc)):  # xc differs from x in the speed only
                self._last_on_s = now
            if res.fallback:
                self.counters["qp_fallbacks"] += 1
            e1_true = np.asarray(ref.p) - p
            row.update(t_s=t_ref, p_ref_x_m=ref.p[0], p_ref_y_m=ref.p[1], v_ref_x_mps=ref.v[0], v_ref_y_mps=ref.v[1],
                       e1_x_m=e1_true[0], e1_y_m=e1_true[1], e2_x_mps=out.e2[0], e2_y_mps=out.e2[1], S_x=out.S[0],
                       S_y=out.S[1], u_smc_1=out.u[0], u_smc_2=out.u[1], u_1=res.u[0], u_2=res.u[1],
                       status=res.status, fallback=res.fallback, min_h=res.min_h, active_rows=int(np.count_nonzero(res.active_rows)),
                       qp_iterations=res.iterations, correction=res.correction,
                       slack_max=float(np.max(res.slack)) if np.size(res.slack) else 0.0,
                       barrier_active=bool(np.any(res.active_obstacles)) or res.correction > CORRECTION_TOL)
            n_h, n_on = len(res.h), len(res.active_obstacles)
            for i, cols in enumerate(self._row_cols):
                row[cols.h] = float(res.h[i]) if i < n_h else math.nan
                row[cols.on] = bool(res.active_obstacles[i]) if i < n_on else False
            if self.fs.action == "track" and np.all(np.isfinite(res.u)):
                if self._was_braking:
                    self.adapter.reset(tel)  # resume from where the vehicle really is
                    self._was_braking = False
                sp = self.adapter.command(res.u, xc, tel, dt)
            else:
                sp = self.adapter.brake(tel)
                self._was_braking = True
        else:
            sp = self.adapter.brake(tel if tel.has_position else None)
            self._was_braking = True
        try:
            await send_setpoint(link, sp)
            self.counters["setpoints"] += 1
            self._sp_times.append(now)
        except (ValueError, OSError, LinkError) as exc:
            self.counters["send_errors"] += 1
            row["failsafe"] = (row["failsafe"] + " " if row["failsafe"] else "") + f"send_error:{type(exc).__name__}"
        t_end = time.perf_counter()
        row["sent_s"] = self.clock.now()
        compute = t_end - t_start
        row.update(compute_us=compute * 1e6, sp_kind=sp.kind, sp_frame=sp.coordinate_frame, sp_mask=sp.type_mask,
                   sp_x=sp.x, sp_y=sp.y, sp_z=sp.z, sp_vx=sp.vx, sp_vy=sp.vy, sp_vz=sp.vz, sp_afx=sp.afx,
                   sp_afy=sp.afy, sp_afz=sp.afz, sp_yaw_rate=sp.yaw_rate)
        if vo is not None and math.isfinite(vo.newest_recv_t_s):
            row["sample_age_s"] = now - vo.newest_recv_t_s
            row["sample_t_s"] = vo.newest_sender_t_s
            row["sample_recv_s"] = vo.newest_recv_t_s
            if tracking:
                # mocap sample arrival -> the setpoint that used it left (both on the local monotonic clock)
                self.latency.add((now - vo.newest_recv_t_s) + compute)
        self.jitter.add(tick.jitter_s)
        self.compute.add(compute)
        self.counters["ticks"] += 1
        assert self.log is not None and self.track_log is not None
        line = self.log.write(row)
        if tracking and res is not None:
            self.track_log.write_line(line)
        self.last_row = row
        self._update_status(row, tel, res)
        if self.on_tick is not None:
            self.on_tick(self, row)

    def _obstacle_columns(self, row: dict[str, Any], vo: VehicleObstacles, p: np.ndarray) -> None:
        meas_clear = clearance_m(p, self.v.radius_m, vo.p_meas_enu_m, vo.obstacles.radius_m)
        best, best_name = math.inf, ""
        for i, (name, cols) in enumerate(zip(vo.names, self._row_cols)):
            if vo.seen[i]:
                row[cols.x] = vo.p_meas_enu_m[i, 0]
                row[cols.y] = vo.p_meas_enu_m[i, 1]
                row[cols.vx] = vo.obstacles.v[i, 0]
                row[cols.vy] = vo.obstacles.v[i, 1]
                row[cols.clearance] = meas_clear[i]
                row[cols.age] = vo.age_s[i]
                if meas_clear[i] < best:
                    best, best_name = float(meas_clear[i]), name
            row[cols.r] = vo.obstacles.radius_m[i]
        row["clearance_m"] = best if best_name else math.nan
        row["nearest"] = best_name

    def _update_status(self, row: Mapping[str, Any], tel: Telemetry, res: SafetyResult | None) -> None:
        s = self.status
        s.mode, s.armed = tel.mode, tel.armed
        s.failsafe = self.fs.label
        s.ticks = self.counters["ticks"]
        e1x, e1y = row.get("e1_x_m", math.nan), row.get("e1_y_m", math.nan)
        s.err_m = math.hypot(e1x, e1y)
        s.clearance_m = row.get("clearance_m", math.nan)
        s.nearest = row.get("nearest", "")
        if res is not None:
            s.qp_status = res.status
            s.qp_active = int(np.count_nonzero(res.active_obstacles))
        s.qp_fallbacks = self.counters["qp_fallbacks"]
        now = row["t_mono_s"]
        while self._sp_times and now - self._sp_times[0] > 1.0:
            self._sp_times.popleft()
        s.setpoint_rate_hz = float(len(self._sp_times))
        s.t_track_s = row.get("t_s", math.nan)

    # ------------------------------------------------------------------ watchdog and telemetry
    async def _watchdog(self) -> None:
        """Slow failsafe actions, outside the tick: HOLD after a lasting loss, OFFBOARD again on resume."""
        period = self.period_s
        while not self._done.is_set():
            await self._sleep(period)
            if self.phase != "track":
                continue
            fs = self.fs
            try:
                if fs.action == "hold" and not self._mode_in_hold:
                    self.counters["holds"] += 1
                    self._mode_in_hold = True
                    await asyncio.wait_for(self.link.hold(), ACTION_TIMEOUT_S)
                elif fs.action in ("track", "brake") and self._mode_in_hold and not fs.latched_abort:
                    if self.link.telemetry().has_position:
                        await self._enter_offboard()
            except (LinkTimeout, CommandDenied, LinkError, TimeoutError):
                pass  # tried; the tick keeps braking and the next pass retries

    async def _telemetry(self) -> None:
        """Position stream rate for the status, and the vehicle's state on Zenoh."""
        pub_period = 1.0 / self.cfg.zenoh.publish_rate_hz
        next_pub = -math.inf
        while not self._done.is_set():
            try:
                tel = await self.link.wait_telemetry(TELEMETRY_POLL_S)
            except (LinkTimeout, TimeoutError, LinkError):
                self.status.telemetry_rate_hz = 0.0
                continue
            now = self.clock.now()
            self.status.mode, self.status.armed = tel.mode, tel.armed  # also while no tick runs (land, disarm)
            self._tel_times.append(now)
            while now - self._tel_times[0] > 1.0:
                self._tel_times.popleft()
            self.status.telemetry_rate_hz = float(len(self._tel_times))
            if self.state_publisher is not None and now >= next_pub and tel.has_position:
                next_pub = now + pub_period
                with contextlib.suppress(Exception):
                    self.state_publisher.publish_vehicle_state(
                        self.v.name, now, tel.p_enu_m, tel.v_enu_mps,
                        tel.yaw_enu_rad if math.isfinite(tel.yaw_enu_rad) else 0.0,
                        radius_m=self.v.radius_m, kind=self.v.kind, mode=tel.mode, armed=tel.armed)


def _us(seconds: float) -> float | None:
    return round(seconds * 1e6, 1) if math.isfinite(seconds) else None


# ---------------------------------------------------------------------- links


async def open_vehicle_link(v: VehicleConfig, url: str | None = None, *, system_id: int | None = None) -> Any:
    """Create (not yet connect) the backend of ``v``: links.mavlink.Vehicle or links.mavsdk_backend.MavsdkVehicle."""
    url = url or v.link
    if url in ("sim", "sitl"):
        raise MissionError(f"vehicle {v.name!r}: link = {url!r} needs the in-process emulator (coneguard demo / "
                           "tests); give a MAVLink URL (udpin://127.0.0.1:14540, udpout://HOST:PORT, serial://DEV:BAUD)")
    sysid = v.system_id if system_id is None else system_id
    if v.backend == "mavsdk":
        from links.mavsdk_backend import MavsdkVehicle

        return MavsdkVehicle(url)
    from links.mavlink import MavlinkLink, Vehicle

    link = await MavlinkLink(url).open()
    if sysid == 0:
        sysid = await _first_autopilot(link, 10.0)
    veh = Vehicle.on(link, sysid)
    veh.owns_link = True
    return veh


async def _first_autopilot(link: Any, timeout_s: float) -> int:
    """The system id of the first autopilot HEARTBEAT heard on ``link``."""
    fut: asyncio.Future[int] = asyncio.get_running_loop().create_future()

    def handler(m: Any, _t: float) -> None:
        if m.get_type() == "HEARTBEAT" and m.autopilot != 8 and not fut.done():  # 8 = MAV_AUTOPILOT_INVALID (a GCS)
            fut.set_result(m.get_srcSystem())

    remove = link.add_handler(handler)
    try:
        return await asyncio.wait_for(fut, timeout_s)
    except TimeoutError:
        raise LinkTimeout(f"no autopilot HEARTBEAT on {link.url} within {timeout_s} s: is the vehicle up?") from None
    finally:
        remove()


# ---------------------------------------------------------------------- the whole mission


@dataclass
class MissionResult:
    run_dir: Path
    vehicles: list[VehicleResult]
    feed_counters: dict[str, int] = field(default_factory=dict)
    feed_drops: dict[str, int] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return bool(self.vehicles) and all(v.completed and (v.metrics.get("collisions") or 0) == 0 for v in self.vehicles)


class MissionApp:
    """All vehicles of a mission: the Zenoh obstacle feed, one runner per vehicle, metrics and plots.

    Args:
        cfg: the validated mission.
        links: vehicle name -> an (unconnected) VehicleLink; vehicles missing here get one from their
            ``link`` URL (:func:`open_vehicle_link`).
        run_dir: where the run is written (default ``<run.log_dir>/<UTC timestamp>``).
        zenoh_session: an open session to use (not closed here); None opens one from ``[zenoh]``.
        clock: the injected clock (must match the links' telemetry stamps).
        plots: draw the plots at the end.
    """

    def __init__(self, cfg: MissionConfig, *, links: Mapping[str, Any] | None = None, run_dir: Path | None = None,
                 zenoh_session: Any = None, clock: Clock | None = None, plots: bool = True,
                 stop: asyncio.Event | None = None,
                 on_tick: Callable[[VehicleRunner, dict[str, Any]], None] | None = None) -> None:
        self.cfg = cfg
        self.links = dict(links or {})
        self.run_dir = Path(run_dir) if run_dir is not None else new_run_dir(cfg.run.log_dir)
        self.session = zenoh_session
        self._own_session = zenoh_session is None
        self.clock = clock or MonotonicClock()
        self.plots = plots
        self.stop = stop or asyncio.Event()
        self.on_tick = on_tick
        bodies, aliases = body_specs(cfg)
        self.hub = ObstacleHub(bodies, aliases, meas_std_m=max(cfg.mocap.position_noise_std_m, 0.002))
        self.runners: list[VehicleRunner] = []
        self.feed: Any = None

    @property
    def statuses(self) -> list[VehicleStatus]:
        return [r.status for r in self.runners]

    async def run(self) -> MissionResult:
        from links.zenoh_feed import PoseFeed, StatePublisher, open_session

        cfg = self.cfg
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.session is None:
            z = cfg.zenoh
            self.session = await asyncio.to_thread(open_session, list(z.connect), list(z.listen), mode=z.mode,
                                                   multicast_scouting=z.multicast_scouting)
        keys = list(dict.fromkeys([*cfg.zenoh.pose_keys, *(o.key for o in cfg.obstacles if o.key)]))
        publisher = StatePublisher(self.session) if cfg.zenoh.publish_tracks else None
        results: list[VehicleResult] = []
        try:
            async with PoseFeed(self.session, keys, on_sample=self.hub.on_sample) as feed:
                self.feed = feed
                n = len(cfg.vehicles)
                period = 1.0 / cfg.run.control_rate_hz
                for i, v in enumerate(cfg.vehicles):
                    link = self.links.get(v.name)
                    if link is None:
                        link = await open_vehicle_link(v)
                        self.links[v.name] = link
                    self.runners.append(VehicleRunner(cfg, v, link, self.hub, self.run_dir, clock=self.clock,
                                                      stop=self.stop, phase_s=i * period / n,
                                                      state_publisher=publisher, on_tick=self.on_tick))
                tracks_task = asyncio.ensure_future(self._publish_tracks(publisher)) if publisher else None
                try:
                    results = list(await asyncio.gather(*(r.run() for r in self.runners)))
                finally:
                    if tracks_task is not None:
                        tracks_task.cancel()
                        with contextlib.suppress(asyncio.CancelledError):
                            await tracks_task
                counters, drops = dict(feed.counters), dict(feed.drops)
        finally:
            if publisher is not None:
                publisher.close()
            for v in cfg.vehicles:
                link = self.links.get(v.name)
                if link is not None:
                    with contextlib.suppress(Exception):
                        await link.close()
            if self._own_session and self.session is not None:
                with contextlib.suppress(Exception):
                    self.session.close()
        for r in results:
            r.metrics = write_vehicle_outputs(r, self.cfg, plots=self.plots)
        summary = {
            "vehicles": {r.name: {"completed": r.completed, "error": r.error, "metrics": r.metrics, "stats": r.stats}
                         for r in results},
            "feed": {"counters": counters, "drops": drops, "hub": dict(self.hub.counters)},
        }
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str, allow_nan=False) + "\n")
        return MissionResult(self.run_dir, results, counters, drops)

    async def _publish_tracks(self, publisher: Any) -> None:
        """Estimated tracks on coneguard/tracks/<body> at [zenoh] publish_rate_hz."""
        period = 1.0 / self.cfg.zenoh.publish_rate_hz
        names = [o.name for o in self.cfg.obstacles]
        while True:
            await self.clock.sleep_until(self.clock.now() + period)
            now = self.clock.now()
            vo = self.hub.for_vehicle(names, now, np.zeros(2))
            for i, name in enumerate(names):
                e = vo.estimates[i]
                if e is None:
                    continue
                with contextlib.suppress(Exception):
                    publisher.publish_track(name, now, e.p, e.v, e.radius_m, e.a, e.model,
                                            {"age_s": float(vo.age_s[i])})


def new_run_dir(log_dir: str | Path) -> Path:
    """``<log_dir>/<UTC timestamp>`` (a suffix keeps two runs in the same second apart)."""
    base = Path(log_dir) / time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    path, k = base, 1
    while path.exists():
        path = base.with_name(f"{base.name}-{k}")
        k += 1
    return path


def write_vehicle_outputs(r: VehicleResult, cfg: MissionConfig, *, plots: bool = True) -> dict[str, Any]:
    """metrics.json (mission.metrics over log.csv, the tracking phase: the keys of coneguard simulate) plus
    the whole flight's clearance from flight.csv, and the plots (mission.plots) of one vehicle."""
    from mission.metrics import metrics_from_log

    metrics: dict[str, Any] = {}
    track_log = r.run_dir / TRACK_LOG_NAME
    try:
        if read_flightlog(track_log).rows:
            metrics = metrics_from_log(track_log)
        else:
            metrics = {"error": "no tracking-phase ticks were logged"}
    except (OSError, ValueError, KeyError, IndexError) as exc:
        metrics = {"error": f"cannot compute metrics from {track_log}: {exc}"}
    with contextlib.suppress(OSError, ValueError, KeyError):
        metrics.update(clear_tracking_error(read_flightlog(track_log)))
    with contextlib.suppress(OSError, ValueError, KeyError):
        metrics.update(flight_clearance(read_flightlog(r.run_dir / FLIGHT_LOG_NAME)))
    metrics["completed"] = r.completed
    metrics["stats"] = r.stats
    (r.run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, default=str, allow_nan=False) + "\n")
    if plots and metrics.get("steps"):
        try:
            from mission.plots import plot_log

            plot_log(track_log, out_dir=r.run_dir, title=r.name)
        except Exception as exc:  # noqa: BLE001 - a plotting problem must not lose the metrics
            metrics["plot_error"] = f"{type(exc).__name__}: {exc}"
    return metrics


#: "No obstacle near" (rmse_clear_m): no obstacle row on, every clearance above NEAR_M, and RECOVER_S since.
NEAR_M = 0.5
RECOVER_S = 3.0


def clear_tracking_error(data: Any) -> dict[str, Any]:
    """Tracking error with no obstacle near: from the first reach of the boundary layer |S| <= lambda on,
    over the ticks with no obstacle row on, every measured clearance >= NEAR_M, and at least RECOVER_S
    after the last tick that was not so (the recovery from an avoidance manoeuvre is excluded too).

    ``rmse_m`` of mission.metrics excludes the barrier ticks only; both are reported.
    """
    t = np.asarray(data["t_s"], float)
    if t.size == 0:
        return {"rmse_clear_m": None, "max_error_clear_m": None, "clear_fraction": 0.0}
    err = np.hypot(np.asarray(data["e1_x_m"], float), np.asarray(data["e1_y_m"], float))
    S = np.maximum(np.abs(np.asarray(data["S_x"], float)), np.abs(np.asarray(data["S_y"], float)))
    lam = float(np.asarray(data["lambda"], float)[0])
    names = [c[len("clearance_"):-len("_m")] for c in data.columns if c.startswith("clearance_") and c.endswith("_m")
             and c != "clearance_m"]
    cmin = np.full(t.size, np.inf)
    for n in names:
        c = np.asarray(data[f"clearance_{n}_m"], float)
        cmin = np.minimum(cmin, np.where(np.isnan(c), np.inf, c))
    on = np.zeros(t.size, bool)
    for n in names:
        if f"on_{n}" in data:
            on |= np.asarray(data[f"on_{n}"], float) > 0.5
    near = on | (cmin < NEAR_M)  # soft-barrier corrections (speed, steering) do not make an obstacle near
    last_near = -np.inf
    ok = np.zeros(t.size, bool)
    reached = False
    for k in range(t.size):
        reached = reached or S[k] <= lam
        if near[k]:
            last_near = t[k]
        ok[k] = reached and not near[k] and t[k] - last_near >= RECOVER_S and np.isfinite(err[k])
    if not ok.any():
        return {"rmse_clear_m": None, "max_error_clear_m": None, "clear_fraction": 0.0}
    return {"rmse_clear_m": float(np.sqrt(np.mean(err[ok] ** 2))), "max_error_clear_m": float(err[ok].max()),
            "clear_fraction": float(np.count_nonzero(ok) / t.size)}


def flight_clearance(data: Any) -> dict[str, Any]:
    """Smallest measured clearance over every logged tick (takeoff and landing included)."""
    names = [c[len("clearance_"):-len("_m")] for c in data.columns if c.startswith("clearance_") and c.endswith("_m")
             and c != "clearance_m"]
    if not names or not data.rows:
        return {"min_clearance_flight_m": None, "collisions_flight": 0}
    c = np.stack([np.asarray(data[f"clearance_{n}_m"], float) for n in names], -1)
    cmin = np.where(np.isnan(c), np.inf, c).min(axis=1)
    finite = cmin[np.isfinite(cmin)]
    return {"min_clearance_flight_m": float(finite.min()) if finite.size else None,
            "collisions_flight": int(np.count_nonzero(cmin < 0.0))}
