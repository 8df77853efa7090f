"""One vehicle's mission in the app: the phase sequencer, its control loop and its watchdog.

Per vehicle (:class:`VehicleRunner`), four tasks in one TaskGroup:

* ``sequence``: connect -> health (a streaming position) -> obstacle tracks present -> no tracked body on
  course to the vehicle (``arm_wait``) -> the control loop keeps its rate (``loop_wait``, the arming loop check:
  :meth:`VehicleRunner._wait_loop_keeps_rate`) -> arm -> (quadrotor: takeoff) -> stream setpoints (holding the
  point under the filter; with the loop check on, until the streamed ticks kept the rate too) -> OFFBOARD/GUIDED -> track for ``run.duration_s`` ->
  (quadrotor: hover until no obstacle closes in) -> land (quadrotor) / stop (rovers) -> disarm; a failure
  in any phase lands / stops the vehicle.
* ``control``: the fixed-rate tick (mission.tick) on a monotonic deadline schedule (``run.control_rate_hz``);
  after each tick its record goes to the observers (mission.observers: flight log, live status, Zenoh state),
  which are never part of the control path. From the ``tracks`` phase to the first streamed setpoint the ticks
  are dry (TickPlan.dry: the control path runs, nothing is sent, no watchdog, no flight-log row) for the arming
  loop check; from the first streamed setpoint on, every tick sends.
* ``watchdog``: carries out the slow failsafe actions the tick decides (mission.failsafe): asking
  the autopilot for HOLD, re-entering OFFBOARD when the mission may resume, ending it otherwise. It
  sleeps until a tick finds such an action due (an event, not a timer: no wake-up per tick).
* ``telemetry``: follows the position stream (rate, mode and armed state for the status) while no tick
  runs; while ticks run the status observer keeps them from the tick record.

Autopilot supervision (mission.supervision): from the confirmed OFFBOARD/GUIDED on, every tick checks that the
autopilot still follows; when it does not (a pilot's mode switch, a failsafe, its geofence, a kill switch) the
tick sends no tracking setpoint, the takeover is logged (``events.jsonl``, meta.json, metrics.json) and that
vehicle's mission ends hands off (no land, hold or disarm: the operator or the autopilot has it), unless
``supervision.resume_after_takeover`` lets the operator hand it back.

The clock is injected (:class:`mission.timing.Clock`); it must be the clock the link stamps its
telemetry with (``time.monotonic`` for the real links, the loop's time for the perfect autopilot). A stop
request (Ctrl-C) ends tracking and runs the normal land/stop/disarm path; the flight log is flushed every
tick regardless.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Awaitable, Callable

import numpy as np

from control.reference import RefSample, hold_sample
from control.step import ControlStep, record_columns
from links.errors import CommandDenied, LinkError, LinkTimeout
from links.vehicle_link import LandedState, tick_telemetry_reader
from mission.config import MissionConfig, VehicleConfig
from mission.failsafe import FailsafeMonitor, FailsafeParams, FailsafeStatus
from mission.supervision import AutopilotSupervisor, Takeover
from mission.preflight import link_failure_message
from mission import binlog
from mission.flightlog import vehicle_layout, write_meta
from mission.observers import FlightLogObserver, Observer, StatePublisherObserver, StatusObserver, VehicleStatus
from mission.runctl import cancel_and_wait, run_off_loop
from mission.tick import TickPlan, TickRecord, VehicleTick, arming_threat
from mission.metrics import LATE_TICK_PERIODS

#: the in-flight loop watch's window (VehicleRunner._watch_loop): one second of deadlines
LOOP_WATCH_S = 1.0
from mission.timing import Clock, MonotonicClock, RunningStats, Tick, TickSchedule
from mission.tracks import BodySpec, ObstacleHub, vertical_interval
from mission.vehicles import AdapterParams, make_adapter

#: How long a watchdog action (HOLD, OFFBOARD) may take before it is retried.
ACTION_TIMEOUT_S = 3.0
#: Telemetry task: wait for the next position at most this long before re-checking.
TELEMETRY_POLL_S = 0.5
#: Disarm may fail while the autopilot still sees motion; retry this often.
DISARM_ATTEMPTS = 3
#: Before arming: no tracked body may be (or come, over the arming horizon) closer than this to the vehicle's disk.
ARM_CLEARANCE_M = 0.5
#: The slowest climb the arming horizon assumes for a quadrotor's takeoff (m/s).
TAKEOFF_CLIMB_MPS = 0.5
#: The shortest setpoint stream before OFFBOARD/GUIDED when an obstacle cuts the prestream short (PX4 takes the
#: mode with a stream of > 2 Hz; this is 5 setpoints at 50 Hz).
MIN_PRESTREAM_S = 0.1
#: The arming wait and the arming loop check run again after the loop check waited, this many rounds at most.
ARM_CHECK_ROUNDS = 10


class MissionError(RuntimeError):
    """A vehicle could not fly its mission (the message says which step and why)."""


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
    takeovers: list[Takeover] = field(default_factory=list)  # the autopilot took control away (mission.supervision)
    stopped: bool = False    # a stop request ended tracking early
    finished: bool = False   # tracked for the whole run.duration_s
    verdict: str = ""        # mission.verdict, set with the metrics
    verdict_reasons: list[str] = field(default_factory=list)


def _wait_any(*aws: Awaitable[Any]) -> Awaitable[None]:
    """Wait until the first of several awaitables completes; the others are cancelled."""

    async def run() -> None:
        tasks = [asyncio.ensure_future(a) for a in aws]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            await cancel_and_wait(*tasks)

    return run()


def adapter_flavour(v: VehicleConfig) -> str:
    """The setpoint flavour of a vehicle: its autopilot's, or the model input for the perfect autopilot."""
    return "model" if v.backend == "perfect" else v.autopilot


def adapter_params(v: VehicleConfig, control_rate_hz: float = 50.0) -> AdapterParams:
    il = v.inner_loop
    return AdapterParams(
        limits=v.vehicle_limits(), altitude_m=v.altitude_m, period_s=1.0 / control_rate_hz,
        per_axis_accel=None if v.backend == "mavlink" else False,  # MAVSDK: acceleration only
        alt_kp_per_s2=il.alt_kp_per_s2, alt_kd_per_s=il.alt_kd_per_s,
        alt_accel_max_mps2=il.alt_accel_max_mps2, speed_lead_s=il.speed_lead_s, heading_lead_s=il.heading_lead_s,
        steer_lead_s=il.steer_lead_s, windup_speed_mps=il.windup_speed_mps, windup_heading_rad=il.windup_heading_rad,
        steer_fusion_gain=il.steer_fusion_gain, steer_fusion_min_speed_mps=il.steer_fusion_min_speed_mps,
    )


def failsafe_params(v: VehicleConfig) -> FailsafeParams:
    f = v.failsafe
    return FailsafeParams(f.telemetry_timeout_s, f.link_timeout_s, f.track_max_age_s, f.qp_fallback_hold_s,
                          f.hold_mode_after_s, f.resume_after_link_loss)


def supervisor_for(v: VehicleConfig) -> AutopilotSupervisor:
    """The autopilot supervision of a vehicle, with its firmware's offboard and hold mode names."""
    params = v.supervision_params()
    if v.backend == "perfect":
        return AutopilotSupervisor(params)  # sim.perfect_autopilot: OFFBOARD / HOLD
    from links.mavlink.autopilots import autopilot_for, vehicle_class_of_kind

    ap = autopilot_for(v.autopilot, vehicle_class_of_kind(v.kind))
    return AutopilotSupervisor(params, offboard_mode=ap.offboard_mode.name, hold_mode=ap.hold_mode.name)


def statustext_feed(link: Any, on_text: Callable[[float, str], None]) -> Callable[[], None]:
    """Call ``on_text(t_recv_s, text)`` for every STATUSTEXT of this vehicle; returns a remover (a no-op for a
    backend that reports none, e.g. MAVSDK here)."""
    if hasattr(link, "add_statustext_handler"):  # sim.perfect_autopilot
        return link.add_statustext_handler(on_text)
    inner, sysid = getattr(link, "link", None), getattr(link, "sysid", None)
    if inner is None or sysid is None or not hasattr(inner, "add_handler"):
        return lambda: None

    def handler(m: Any, t: float) -> None:
        if m.get_type() == "STATUSTEXT" and m.get_srcSystem() == sysid:
            text = m.text.decode("utf-8", "replace") if isinstance(m.text, (bytes, bytearray)) else str(m.text)
            on_text(t, text.rstrip("\x00"))

    try:
        return inner.add_handler(handler, types=("STATUSTEXT",))
    except TypeError:  # a link whose handlers take every message
        return inner.add_handler(handler)


def body_specs(cfg: MissionConfig) -> tuple[list[BodySpec], dict[str, str]]:
    """Every tracked body (obstacles, then the vehicles' own bodies) and the key aliases."""
    bodies = [BodySpec(o.name, o.radius_m, o.estimator if o.estimator != "truth" else "auto",
                       max_speed_mps=o.max_speed_mps, max_accel_mps2=o.max_accel_mps2,
                       height_m=o.height_m if o.height_m is not None else math.inf, vertical=o.vertical)  # type: ignore[arg-type]
              for o in cfg.obstacles]
    aliases = {o.key: o.name for o in cfg.obstacles if o.key}
    if cfg.app.fleet_obstacles:
        bodies += [BodySpec(v.body, max(v.radius_m, 1e-3), "constant_velocity", v.name,
                            height_m=v.height_m if v.height_m is not None else math.inf, vertical=vertical_mode(v))
                   for v in cfg.vehicles]
    return bodies, aliases


def vertical_mode(v: VehicleConfig) -> str:
    """How a vehicle's vertical extent is placed: the quadrotor around its measured altitude, rovers on the ground."""
    return "measured" if v.kind == "quadrotor" else "ground"


def obstacle_rows(cfg: MissionConfig, v: VehicleConfig) -> list[str]:
    """The fixed row order of one vehicle's ObstacleSet: the obstacles, then the other vehicles."""
    rows = [o.name for o in cfg.obstacles]
    if cfg.app.fleet_obstacles:
        rows += [w.body for w in cfg.vehicles if w.name != v.name and w.body != v.body]
    return rows


def arming_horizon_s(kind: str, altitude_m: float, prestream_s: float) -> float:
    """How long after the decision to arm a vehicle is in the autopilot's hands, not the filter's: the arm and
    mode-switch acknowledgements (ACTION_TIMEOUT_S for both: each takes well under a second), the shortest
    prestream, and a quadrotor's climb to altitude_m at TAKEOFF_CLIMB_MPS (slower than PX4's MPC_TKO_SPEED and
    ArduPilot's WPNAV_SPEED_UP defaults)."""
    h = ACTION_TIMEOUT_S + min(MIN_PRESTREAM_S, prestream_s)
    if kind == "quadrotor":
        h += altitude_m / TAKEOFF_CLIMB_MPS
    return h


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _us(seconds: float) -> float | None:
    return round(seconds * 1e6, 1) if math.isfinite(seconds) else None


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
        on_tick: Callable[["VehicleRunner", TickRecord], None] | None = None,
        before_tick: Callable[[], object] | None = None,
    ) -> None:
        self.cfg, self.v, self.link, self.hub = cfg, vcfg, link, hub
        self.before_tick = before_tick  # e.g. drain the obstacle feed, so the tick sees every sample arrived
        self.clock: Clock = clock or MonotonicClock()
        self.stop = stop or asyncio.Event()
        self.run_dir = Path(run_dir) / vcfg.name
        self.phase_s = phase_s
        self.period_s = 1.0 / cfg.run.control_rate_hz
        self.rows = obstacle_rows(cfg, vcfg)
        self.adapter = make_adapter(vcfg.kind, adapter_flavour(vcfg), adapter_params(vcfg, cfg.run.control_rate_hz),
                                    vcfg.geometry.l_f_m, vcfg.geometry.l_r_m)
        self.model = self.adapter.model
        self.layout = vehicle_layout(self.model.state_names, self.rows)
        self.record = TickRecord(self.layout)
        n_ctrl = len(record_columns(self.model.state_names, self.rows))  # the row starts with the step's record
        self.step = ControlStep(self.model, vcfg.make_reference(), vcfg.smc_params(),
                                vcfg.safety_params(cfg.run.control_rate_hz), vcfg.vehicle_limits(), vcfg.radius_m,
                                self.rows, record=self.record.values[:n_ctrl], timer=time.perf_counter,
                                rejoin=vcfg.rejoin_params(), geofence=vcfg.make_geofence())
        self.supervisor = supervisor_for(vcfg)
        self.safety = self.step.safety
        self.monitor = FailsafeMonitor(failsafe_params(vcfg))
        self.counters: dict[str, int] = {"ticks": 0, "setpoints": 0, "tick_errors": 0, "send_errors": 0,
                                         "skipped_deadlines": 0, "holds": 0, "offboard_entries": 0,
                                         "qp_fallbacks": 0, "bad_telemetry": 0, "observer_errors": 0,
                                         "dry_ticks": 0, "loop_overloads": 0}
        self.tick = VehicleTick(link=link, adapter=self.adapter, step=self.step, hub=hub, rows=self.rows,
                                monitor=self.monitor, record=self.record, robot_radius_m=vcfg.radius_m,
                                sensing_radius_m=self.safety.params.sensing_radius_m, counters=self.counters,
                                clock_now=self.clock.now, vertical=vertical_mode(vcfg), height_m=vcfg.height_m,
                                supervisor=self.supervisor)
        self.status = VehicleStatus(vcfg.name, vcfg.kind, vcfg.autopilot, duration_s=cfg.run.duration_s)
        self.plan = TickPlan()
        self.observers: list[Observer] = [StatusObserver(self.status, self.counters)]
        if state_publisher is not None:
            self.observers.append(StatePublisherObserver(state_publisher, vcfg.name, link, cfg.zenoh.publish_rate_hz,
                                                         radius_m=vcfg.radius_m, kind=vcfg.kind))
        self.on_tick = on_tick
        self.jitter = RunningStats()
        self.compute = RunningStats()
        self.latency = RunningStats()  # newest mocap sample receive -> its setpoint sent (s)
        self.stop_now: asyncio.Event | None = None  # a second stop request: skip the hover, land now
        # flight.bin; flight.csv and log.csv are exported from it by the app once no vehicle flies (MissionApp)
        self.log: binlog.BinaryFlightLog | None = None
        self.log_export: binlog.ExportResult | None = None
        self.error = ""
        self.completed = False
        self._done = asyncio.Event()
        self._abort = asyncio.Event()
        self._streaming = asyncio.Event()
        self._ticking = asyncio.Event()  # dry ticks before the stream (the arming loop check)
        # the last arm_loop_check_s of deadlines of the dry ticks: 1 late (more than half a period) or skipped, else 0
        self._loop_window: deque[int] = deque(maxlen=max(1, round(cfg.app.arm_loop_check_s * cfg.run.control_rate_hz)))
        # the in-flight loop watch (_watch_loop): the last LOOP_WATCH_S of streamed deadlines, 1 = late or skipped
        self._flight_window: deque[int] = deque(maxlen=max(1, round(LOOP_WATCH_S * cfg.run.control_rate_hz)))
        self._flight_late = 0
        self._events_fd: int | None = None  # events.jsonl, open from the first event on (_log_event)
        self._events_closed = False
        self._overloaded_since = math.nan
        self._late_bound = self.v.metrics_params().max_late_tick_fraction
        self.loop_check: dict[str, Any] = {}  # how the arming loop check went (stats)
        self._ref_started = asyncio.Event()
        self._takeover = asyncio.Event()  # the autopilot took control away (set by the control loop)
        self._resumed = asyncio.Event()   # ... and the operator handed it back (resume_after_takeover)
        self.stopped = self.finished = False
        self._mode_in_hold = False
        self._watch = asyncio.Event()  # a tick found a watchdog action due (or the mission ended)
        self._tel_times: deque[float] = deque()  # position arrivals of the last second (telemetry rate)

    # ------------------------------------------------------------------ state the tests and views read
    @property
    def phase(self) -> str:
        return self.plan.phase

    @property
    def fs(self) -> FailsafeStatus:
        return self.tick.fs

    @property
    def t_ref0(self) -> float:
        return self.plan.t_ref0

    # ------------------------------------------------------------------ lifecycle
    async def run(self) -> VehicleResult:
        """Fly the mission; never raises for a vehicle failure (the result says what happened)."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.log = binlog.BinaryFlightLog(self.run_dir / binlog.FLIGHT_BIN_NAME, self.layout,
                                          rows_per_flush=max(1, round(binlog.FLUSH_S / self.period_s)),
                                          fsync=self.cfg.app.log_fsync, writer="thread")
        self._log_observer = FlightLogObserver(self.log)
        self.observers.insert(0, self._log_observer)
        self._write_meta()
        unfeed = statustext_feed(self.link, self.supervisor.statustext)
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._sequence_guarded(), name=f"{self.v.name}.sequence")
                tg.create_task(self._control_loop(), name=f"{self.v.name}.control")
                tg.create_task(self._watchdog(), name=f"{self.v.name}.watchdog")
                tg.create_task(self._telemetry(), name=f"{self.v.name}.telemetry")
        except* Exception as eg:  # a bug in a task: record it, the vehicle's mission failed
            self.error = self.error or "; ".join(f"{type(e).__name__}: {e}" for e in eg.exceptions)
        finally:
            unfeed()
            self._close_events()
            problem = ""
            try:  # close flight.bin (its CSVs wait for the end of the mission: the other vehicles may still fly)
                _, problem = await binlog.finish_async(self.log, export=False)
            finally:  # cancelled meanwhile: the close finished all the same, and this is still written
                self.error = self.error or problem
                self.status.done = True
                self.status.error = self.error
                meta = self._meta()  # built here, written off the loop (a rename can wait on the disk)
                await run_off_loop(lambda: write_meta(self.run_dir, meta), name=f"meta-{self.v.name}")
        result = VehicleResult(self.v.name, self.completed, self.error, self.phase, self.run_dir, {}, self.stats(),
                               list(self.supervisor.takeovers), self.stopped, self.finished)
        park = getattr(self.link, "park", None)  # MAVLink: its telemetry is no longer read (the others still fly)
        if park is not None:
            with contextlib.suppress(Exception):
                park()
        return result

    def stats(self) -> dict[str, Any]:
        j50, j99 = self.jitter.percentiles()
        c50, c99 = self.compute.percentiles()
        l50, l99 = self.latency.percentiles()
        return {
            **self.counters,
            "jitter_p50_us": _us(j50), "jitter_p99_us": _us(j99), "jitter_max_us": _us(self.jitter.max()),
            "compute_p50_us": _us(c50), "compute_p99_us": _us(c99),
            "sample_to_setpoint_p50_us": _us(l50), "sample_to_setpoint_p99_us": _us(l99),
            "failsafe_counts": dict(self.monitor.counts), "arm_loop_check": dict(self.loop_check),
            "completed": self.completed, "error": self.error, "phase": self.phase,
            "takeovers": [t.as_dict() for t in self.supervisor.takeovers],
            "link": self._link_counters(),
        }

    def _link_counters(self) -> dict[str, int]:
        """The link's own counters (received, sent, dropped per reason: a bad CRC, a forged or replayed frame, a
        foreign source, a send the kernel refused), where the backend keeps them; {} otherwise."""
        counters = getattr(self.link, "link_counters", None)
        if counters is None:
            return {}
        try:
            return {k: int(v) for k, v in counters().items()}
        except Exception:  # noqa: BLE001 - statistics must never fail a run
            return {}

    def _write_meta(self) -> None:
        write_meta(self.run_dir, self._meta())

    def _meta(self) -> dict[str, Any]:
        return {
            "vehicle": self.v.name, "kind": self.v.kind, "autopilot": self.v.autopilot, "backend": self.v.backend,
            "link": self.v.link, "config": self.cfg.source, "control_rate_hz": self.cfg.run.control_rate_hz,
            "duration_s": self.cfg.run.duration_s, "obstacle_rows": self.rows, "radius_m": self.v.radius_m,
            "state_names": list(self.model.state_names), "frame": "ENU (x east, y north), SI units, radians",
            "columns": list(self.layout.columns), "stats": self.stats(),
        }

    def _set_phase(self, phase: str) -> None:
        self.plan.phase = phase
        self.status.phase = phase

    async def _sequence_guarded(self) -> None:
        try:
            await self._sequence()
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # noqa: BLE001 - a vehicle failure must land the vehicle, not crash the app
            if self.phase == "connect":  # name the config key, the URL and what was heard
                self.error = f"connect: {link_failure_message(self.cfg, self.v.name, exc, self.link)}"
            else:
                self.error = f"{self.phase}: {type(exc).__name__}: {exc}"
            self._set_phase("failed")
            with contextlib.suppress(Exception):
                await self._safe_stop()
        finally:
            # the status's last word is the autopilot's state now (landed and disarmed, or not), not that of the
            # last tick or telemetry poll before the safe stop: nothing updates it once this vehicle is done
            with contextlib.suppress(Exception):
                tel = self.link.telemetry()
                self.status.mode, self.status.armed = tel.mode, tel.armed
            self._done.set()
            self._watch.set()

    # ------------------------------------------------------------------ flight sequence
    async def _sequence(self) -> None:
        app = self.cfg.app
        link = self.link
        if app.arm_loop_check_s > 0:  # the loop check's dry ticks from the start (the whole path once it has a position)
            self.plan.dry = True
            self._ticking.set()
        self._set_phase("connect")
        await asyncio.wait_for(link.connect(), app.connect_timeout_s)
        self._set_phase("health")
        await asyncio.wait_for(link.wait_ready(), app.ready_timeout_s)
        tel = link.telemetry()
        if not tel.has_position:  # wait_ready saw one stream; wait for a position on it
            tel = await link.wait_telemetry(app.ready_timeout_s)
        if not tel.has_position:
            raise MissionError("no finite local position from the autopilot: check its estimator / streams")
        if app.arm_loop_check_s > 0:
            self.plan.hold_ref = hold_sample(tel.p_enu_m[:2])
        self._set_phase("tracks")
        await self._wait_tracks(app.track_wait_s)
        if self.stop.is_set():
            return
        # both before arming, and both again after a wait for the loop (a body may have come on course meanwhile)
        for _round in range(ARM_CHECK_ROUNDS):
            await self._wait_clear_to_arm()
            if self.stop.is_set():
                return
            waited_for_loop = await self._wait_loop_keeps_rate()
            if self.stop.is_set():
                return
            if not waited_for_loop:
                break
        else:
            raise MissionError(f"the arming checks kept waiting on each other ({ARM_CHECK_ROUNDS} rounds of a body on "
                               "course to the vehicle and a loop late): not arming")
        self._set_phase("arm")
        await link.arm()
        if self.v.kind == "quadrotor":
            self._set_phase("takeoff")
            await self._interruptible(link.takeoff(self.v.altitude_m), app.takeoff_timeout_s)
            if self.stop.is_set():
                await self._safe_stop()
                return
        tel = link.telemetry()
        self.adapter.reset(tel)
        # from the first streamed setpoint on, the vehicle holds where it is under the filter (mission.tick,
        # HOLD_PHASES) until its tracking starts
        self.plan.hold_ref = hold_sample(tel.p_enu_m[:2])
        self.tick.last_on_s = -math.inf
        if app.prestream_s > 0:
            # PX4 refuses OFFBOARD without a live setpoint stream: filtered hold setpoints first. The autopilot
            # does not follow them before the mode switch, so an obstacle closing in cuts the prestream short
            # (after MIN_PRESTREAM_S of stream): the switch hands the vehicle to the filter sooner.
            # With the arming loop check on, the stream also lasts until its own deadlines (the prestream's, at most
            # arm_loop_check_s of them) kept the rate (the load of flight: the sends, the autopilots flying; the
            # check before arming saw dry ticks only): at most arm_loop_wait_s more, then no switch
            # (_stream_keeps_rate).
            self._set_phase("prestream")
            self.plan.dry = False
            # from here on the window counts the streamed ticks, over the prestream (at least one deadline)
            self._loop_window = deque(maxlen=max(1, min(self._loop_window.maxlen or 1,
                                                        round(app.prestream_s * self.cfg.run.control_rate_hz))))
            self._streaming.set()
            t0 = self.clock.now()
            while True:
                streamed = self.clock.now() - t0
                if self.tick.last_on_s >= t0 and streamed >= min(MIN_PRESTREAM_S, app.prestream_s):
                    self._log_event({"event": "prestream_cut", "t_mono_s": self.clock.now(),
                                     "streamed_s": round(streamed, 3)})
                    break
                if streamed >= app.prestream_s and self._stream_keeps_rate(streamed - app.prestream_s):
                    break
                await self._sleep(self.period_s)
            self._set_phase("offboard")
            await self._enter_offboard()
        else:
            self._set_phase("offboard")
            await self._enter_offboard()
        self.adapter.reset(link.telemetry())
        # the reference clock starts at the first tracking tick's deadline (t_s = 0 there, on the tick grid)
        self._set_phase("track")
        self.plan.dry = False
        self._streaming.set()
        await _wait_any(self._ref_started.wait(), self.stop.wait(), self._abort.wait(), self._takeover.wait())
        if self._ref_started.is_set():
            await self._track_until(self.plan.t_ref0 + self.cfg.run.duration_s)
        finished = not self.stop.is_set() and not self._abort.is_set() and not self.supervisor.takeovers
        self.stopped, self.finished = self.stop.is_set(), finished
        if self.supervisor.taken:  # hands off: the operator or the autopilot has the vehicle
            self._streaming.clear()
            self._set_phase("interrupted")
            return
        await self._safe_stop()
        if self._abort.is_set() and not self.error:
            self.error = f"aborted by failsafe: {self.fs.reason}"
        self.finished = finished = finished and not self.supervisor.takeovers  # none during the hover / stop
        self.completed = finished and not self.error
        self._set_phase("done" if self.completed else "stopped" if self.stop.is_set() else
                        "interrupted" if self.supervisor.takeovers else "aborted")

    async def _track_until(self, end_s: float) -> None:
        """Track until end_s, a stop request or a failsafe abort; a takeover ends it unless a resume is allowed,
        then the vehicle waits (brake setpoints, phase 'interrupted') for the operator to hand it back."""
        while True:
            await _wait_any(self.clock.sleep_until(end_s), self.stop.wait(), self._abort.wait(), self._takeover.wait())
            if not self._takeover.is_set() or self.stop.is_set() or self._abort.is_set() or self.clock.now() >= end_s:
                return
            self._set_phase("interrupted")
            if not self.supervisor.params.resume_after_takeover:
                return
            await _wait_any(self.clock.sleep_until(end_s), self.stop.wait(), self._abort.wait(), self._resumed.wait())
            if not self._resumed.is_set():
                return
            self._takeover.clear()
            self._resumed.clear()
            self.adapter.reset(self.link.telemetry())
            self.step.rejoin.encounter(self.clock.now() - self.plan.t_ref0)  # may bridge back to the path
            self._set_phase("track")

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

    def _arming_horizon_s(self) -> float:
        return arming_horizon_s(self.v.kind, self.v.altitude_m, self.cfg.app.prestream_s)

    def arming_threat(self) -> str:
        """The tracked body (obstacle or other vehicle) that the vehicle, at rest where it is, must not arm
        beside now (mission.tick.arming_threat over :meth:`_arming_horizon_s`, ARM_CLEARANCE_M); "" if none."""
        tel = self.link.telemetry()
        if not tel.has_position:
            return ""
        if self.before_tick is not None:
            self.before_tick()  # every mocap sample arrived so far
        p = np.array(tel.p_enu_m[:2], float)
        if self.v.kind == "quadrotor":  # everything from the ground up to its flight altitude
            top = self.v.altitude_m + (self.v.height_m or 0.0) / 2.0
            z_int = (-math.inf, math.inf) if self.v.height_m is None else (0.0, top)
        else:
            z_int = vertical_interval(vertical_mode(self.v), self.v.height_m, tel.p_enu_m[2])
        vo = self.hub.for_vehicle(self.rows, self.clock.now(), p, z_interval_m=z_int)
        seen = vo.seen
        obs = vo.obstacles
        names = [n for n, s in zip(vo.names, seen.tolist()) if s]
        return arming_threat(names, obs.p[seen], obs.v[seen], obs.radius_m[seen], p, self.v.radius_m,
                             self._arming_horizon_s(), ARM_CLEARANCE_M)

    async def _wait_clear_to_arm(self) -> None:
        """Before arming: wait (phase ``arm_wait``, events ``arm_wait`` / ``arm_clear``) while a tracked body is
        within ARM_CLEARANCE_M of the vehicle or could come within it before the filter has the vehicle
        (:meth:`arming_threat`), as the hover before landing waits for a clear sky; at most
        ``app.takeoff_timeout_s``, then the mission of this vehicle fails without arming."""
        name = self.arming_threat()
        if not name:
            return
        start = self.clock.now()
        self._set_phase("arm_wait")
        self.status.failsafe = f"arm_wait:{name}"
        self._log_event({"event": "arm_wait", "t_mono_s": start, "body": name,
                         "horizon_s": round(self._arming_horizon_s(), 3)})
        while name and not self.stop.is_set():
            if self.clock.now() - start >= self.cfg.app.takeoff_timeout_s:
                raise MissionError(f"{name!r} stayed within {ARM_CLEARANCE_M} m of the vehicle (or on course to it) "
                                   f"for {self.cfg.app.takeoff_timeout_s} s (app.takeoff_timeout_s): not arming")
            await self._sleep(0.05)
            name = self.arming_threat()
        self.status.failsafe = ""
        self._log_event({"event": "arm_clear", "t_mono_s": self.clock.now(),
                         "waited_s": round(self.clock.now() - start, 3)})

    async def _wait_loop_keeps_rate(self) -> bool:
        """The arming loop check: arm only once the control loop keeps its rate with this vehicle's whole tick
        running (the dry ticks since the sequence started: every part of a tick but the send and the watchdogs once the
        vehicle has a position; before, the tick's telemetry read and brake: a coarse gate that a loop too slow or
        too busy anyway does not pass, the stream check before the mode switch is the precise one).

        Why: a tick that comes late leaves the vehicle on its previous input longer than the filter's margins were
        sized for, and on a machine too slow or too busy for its vehicles every tick does (the verdict counts it
        afterwards: ``max_late_tick_fraction``). PX4 refuses to arm above a CPU load (COM_CPU_MAX); what matters
        here is the ticks themselves, so the check counts them as the verdict does: of the last
        ``app.arm_loop_check_s`` of deadlines, at most ``max_late_tick_fraction`` may be late (started more than
        LATE_TICK_PERIODS of a period after the deadline) or skipped; every vehicle of a mission ticks dry from the
        start of its sequence, so each window holds the whole fleet's ticks. A dry tick is the cheaper for its missing send, watchdogs and log row: the check is a lower
        bound of the load, which is why the stream before the mode switch is checked again
        (:meth:`_stream_keeps_rate`). A loop still settling (imports, the other
        vehicles starting) is waited for, at most ``app.arm_loop_wait_s`` (phase ``loop_wait``, events
        ``loop_wait`` / ``loop_ok``); then the mission of this vehicle fails without arming. Returns whether it
        waited (the window filling counts): the arming wait is then checked again."""
        app = self.cfg.app
        if app.arm_loop_check_s <= 0:
            return False
        bound = self.v.metrics_params().max_late_tick_fraction
        window = self._loop_window
        start = self.clock.now()
        waiting = slept = False
        late = math.nan
        while not self.stop.is_set():
            full = len(window) == window.maxlen
            if full:
                late = sum(window) / len(window)
                if late <= bound:
                    break
                if not waiting:
                    waiting = True
                    self._set_phase("loop_wait")
                    self.status.failsafe = f"loop_wait:{late:.0%} late"
                    self._log_event({"event": "loop_wait", "t_mono_s": self.clock.now(), "late_fraction": late})
            if self.clock.now() - start >= app.arm_loop_wait_s:
                n = len(self.cfg.vehicles)
                what = (f"{late:.0%} of its last {len(window)} deadlines were late (started more than half a period "
                        f"after them) or skipped, more than max_late_tick_fraction = {bound:.0%}" if full else
                        f"only {len(window)} of {window.maxlen} ticks ran")
                self.loop_check = {"ok": False, "late_fraction": _finite(late), "waited_s": round(self.clock.now() - start, 3)}
                raise MissionError(f"the control loop did not keep {self.cfg.run.control_rate_hz:g} Hz over "
                                   f"{app.arm_loop_check_s:g} s (app.arm_loop_check_s) within {app.arm_loop_wait_s:g} s "
                                   f"(app.arm_loop_wait_s): {what}; the machine is too slow or too busy for this "
                                   f"mission's {n} vehicle{'s' if n != 1 else ''}: not arming")
            await self._sleep(self.period_s)
            slept = True
        waited = self.clock.now() - start
        self.loop_check = {"ok": not self.stop.is_set(), "late_fraction": _finite(late), "waited_s": round(waited, 3)}
        if waiting:
            self.status.failsafe = ""
            self._log_event({"event": "loop_ok", "t_mono_s": self.clock.now(), "waited_s": round(waited, 3),
                             "late_fraction": late})
        return slept

    def _stream_keeps_rate(self, waited_s: float) -> bool:
        """The arming loop check again before the switch to OFFBOARD/GUIDED, on the streamed ticks (a window of the
        prestream's length, at most arm_loop_check_s): True once the window is full and at most
        max_late_tick_fraction of it late or skipped (or the check is off); raises after
        ``app.arm_loop_wait_s`` of waiting (the app does not take control: the vehicle lands or stops, disarms).
        An obstacle closing in cuts the prestream short before this is asked: the filter then needs the vehicle."""
        app = self.cfg.app
        if app.arm_loop_check_s <= 0:
            return True
        window = self._loop_window
        bound = self.v.metrics_params().max_late_tick_fraction
        full = len(window) == window.maxlen
        late = sum(window) / len(window) if full else math.nan
        if full and late <= bound:
            self.loop_check["stream_late_fraction"] = late
            return True
        if waited_s >= app.arm_loop_wait_s:
            self.loop_check.update(ok=False, stream_late_fraction=_finite(late))
            raise MissionError(f"the control loop did not keep {self.cfg.run.control_rate_hz:g} Hz over "
                               f"{app.arm_loop_check_s:g} s of the setpoint stream (app.arm_loop_check_s) within "
                               f"{app.arm_loop_wait_s:g} s (app.arm_loop_wait_s): "
                               + (f"{late:.0%} of its deadlines late or skipped, more than max_late_tick_fraction = "
                                  f"{bound:.0%}" if full else f"only {len(window)} of {window.maxlen} ticks ran")
                               + "; the machine is too slow or too busy for this mission in flight: not switching "
                               "to the offboard mode")
        return False

    async def _enter_offboard(self) -> None:
        if self.supervisor.taken:
            raise MissionError("the autopilot took control away: the app does not ask for OFFBOARD/GUIDED again")
        await asyncio.wait_for(self.link.start_offboard(), ACTION_TIMEOUT_S + 1.0)
        self.counters["offboard_entries"] += 1
        self._mode_in_hold = False
        self.supervisor.hold_requested(False)
        self.supervisor.engage(self.clock.now())

    async def _safe_stop(self) -> None:
        """End of the mission or a failure: brake, land (quadrotor) / stop and hold (rovers), disarm."""
        app = self.cfg.app
        link = self.link
        tel = link.telemetry()
        if not tel.armed or self.supervisor.taken:  # disarmed, or hands off after a takeover
            self._streaming.clear()
            return
        if self.v.kind == "quadrotor":
            await self._hover_until_clear()
            if self.supervisor.taken:
                self._streaming.clear()
                return
            self.supervisor.release()  # the app itself leaves the offboard mode now
            self._set_phase("land")
            self._streaming.clear()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(link.land(), ACTION_TIMEOUT_S + 1.0)
            deadline = self.clock.now() + app.land_timeout_s
            # read at each look (a tick read: the socket stays out of the selector between them), not on every
            # datagram: no control tick runs while the autopilot lands, and event-driven reading of its 50 Hz
            # streams woke the loop ~100 times a second per landing quadrotor while the rest of the fleet flew
            poll = tick_telemetry_reader(link)
            while self.clock.now() < deadline:
                t = poll()
                if not t.armed or (t.landed_state is LandedState.ON_GROUND and t.p_enu_m[2] < 0.1):
                    break
                await self._sleep(0.05)
        else:
            # brake setpoints, unless an obstacle closes in: then the filter's evasion (mission.tick, HOLD_PHASES);
            # stopped = slow, and nothing closed in since the stop began or for hover_clear_s (the autopilot's HOLD,
            # asked for next, is blind to obstacles)
            if tel.has_position:
                self.plan.hold_ref = hold_sample(tel.p_enu_m[:2])
            self._set_phase("stop")
            self._streaming.set()
            start = self.clock.now()
            self.tick.last_on_s = -math.inf
            deadline = start + app.land_timeout_s
            while self.clock.now() < deadline:
                t = link.telemetry()
                last_on = self.tick.last_on_s
                if (t.has_position and math.hypot(t.v_enu_mps[0], t.v_enu_mps[1]) < app.stop_speed_mps
                        and (last_on < start or self.clock.now() - last_on >= app.hover_clear_s)):
                    break
                await self._sleep(0.02)
            self._streaming.clear()
            if self.supervisor.taken:
                return
            self.supervisor.release()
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
        ``app.hover_clear_s`` (at most ``app.hover_max_s``). Skipped when the inputs are not trustworthy (a
        failsafe is active) or not in OFFBOARD."""
        tel = self.link.telemetry()
        max_s, clear_s = self.cfg.app.hover_max_s, self.cfg.app.hover_clear_s
        if max_s <= 0 or self.fs.action != "track" or not tel.has_position or not tel.offboard or self._second_stop():
            return
        p = np.array(tel.p_enu_m[:2], float)
        self.plan.hold_ref = RefSample(p, np.zeros(2), np.zeros(2))
        self._set_phase("hover")
        self._streaming.set()
        start = self.clock.now()
        self.tick.last_on_s = max(self.tick.last_on_s, start)
        while (self.clock.now() - start < max_s and self.fs.action == "track" and not self._second_stop()
               and not self.supervisor.taken):
            if self.clock.now() - self.tick.last_on_s >= clear_s:
                break
            await self._sleep(0.05)

    def _second_stop(self) -> bool:
        return self.stop_now is not None and self.stop_now.is_set()

    # ------------------------------------------------------------------ control loop
    async def _control_loop(self) -> None:
        """From the first streamed setpoint on: one tick per deadline, then its observers."""
        origin = self.clock.now()  # every runner starts at the same instant: their phases stagger the ticks
        await _wait_any(self._ticking.wait(), self._streaming.wait(), self._done.wait())
        period = self.period_s
        k0 = max(0, math.ceil((self.clock.now() - origin - self.phase_s) / period - 1e-9))
        schedule = TickSchedule(self.clock, self.cfg.run.control_rate_hz, t0_s=origin + k0 * period,
                                phase_s=self.phase_s)
        while not self._done.is_set():
            tick = await schedule.next()
            if self._done.is_set():
                break
            self._on_tick(tick)

    def _on_tick(self, tick: Tick) -> None:
        """One deadline of the control loop: the tick, then the runner's bookkeeping and the observers."""
        self.counters["skipped_deadlines"] += tick.skipped
        plan = self.plan
        dry = plan.dry and not self._streaming.is_set()
        if not (dry or self._streaming.is_set()):
            return
        if plan.phase == "track" and not self._ref_started.is_set():
            plan.t_ref0 = tick.deadline_s  # the reference starts on the tick grid
            self._ref_started.set()
        try:
            if self.before_tick is not None:
                self.before_tick()
            rec = self.tick.run(tick, plan)
        except Exception as exc:  # noqa: BLE001 - the loop must keep braking whatever a tick did
            self.counters["tick_errors"] += 1
            self.error = self.error or f"tick error: {type(exc).__name__}: {exc}"
            with contextlib.suppress(Exception):
                self.tick.brake_now()
            return
        fs = self.tick.fs
        if fs.action == "abort":
            self._abort.set()
        sup = self.tick.sup
        if sup.link_loss_hold and not self._mode_in_hold:
            self._mode_in_hold = True  # the autopilot's offboard-loss failsafe held it: as if the app had asked
            self.supervisor.hold_requested(True)
            self.counters["link_loss_holds"] = self.counters.get("link_loss_holds", 0) + 1
        if sup.new is not None:
            self._on_takeover(sup.new)
        elif sup.resume:
            self._resumed.set()
            self._log_event({"event": "resumed", "t_mono_s": self.clock.now()})
        if plan.phase == "track" and not self.supervisor.taken and self._watchdog_due(fs):
            self._watch.set()
        if not dry:
            self._watch_loop(tick)
        if dry or plan.phase == "prestream":
            window = self._loop_window
            window.extend((1,) * min(tick.skipped, window.maxlen or 0))
            window.append(1 if tick.jitter_s > LATE_TICK_PERIODS * self.period_s else 0)
        self.jitter.add(tick.jitter_s)
        self.compute.add(self.tick.compute_s)
        if math.isfinite(self.tick.latency_s):
            self.latency.add(self.tick.latency_s)
        for obs in self.observers:
            if dry and obs is self._log_observer:
                continue  # the flight log starts with the stream (the flight's clearance is over the flight)
            try:
                obs(rec)
            except Exception:  # noqa: BLE001 - an observer never stops the control loop
                self.counters["observer_errors"] += 1
        if self.on_tick is not None:
            try:
                self.on_tick(self, rec)
            except Exception:  # noqa: BLE001
                self.counters["observer_errors"] += 1

    def _watch_loop(self, tick: Tick) -> None:
        """The in-flight loop watch, on the streamed ticks: when more than ``max_late_tick_fraction`` of the last
        LOOP_WATCH_S of deadlines were late (started more than LATE_TICK_PERIODS of a period after them) or skipped,
        an overload episode begins (event ``loop_overloaded``, counter ``loop_overloads``, the live view's
        ``loop_late``); it ends when the share is back to half the bound (event ``loop_recovered``).

        It changes nothing in the control, by decision: each tick already acts for its real timing (the reference
        at its real start, the state predicted over the telemetry's real age, the rovers' integration over the
        real time since the previous setpoint), and a brake is no safer among moving obstacles (a stopped
        vehicle cannot get out of the way; the filter's input can). A loop that stops sending altogether meets
        the autopilot's own offboard-loss failsafe (PX4 COM_OF_LOSS_T, ArduPilot's guided timeout). What the
        watch adds is that the operator knows while it happens, not only from the verdict afterwards (which
        fails the mission over ``max_late_tick_fraction`` of the tracking ticks: mission.verdict)."""
        w = self._flight_window
        n = w.maxlen or 1
        flags = (1,) * min(tick.skipped, n) + (1 if tick.jitter_s > LATE_TICK_PERIODS * self.period_s else 0,)
        for flag in flags:
            if len(w) == n:
                self._flight_late -= w[0]
            w.append(flag)
            self._flight_late += flag
        if len(w) < n:
            return
        late = self._flight_late / n
        overloaded = self._overloaded_since == self._overloaded_since  # not NaN
        if not overloaded and late > self._late_bound:
            now = self.clock.now()
            self._overloaded_since = now
            self.counters["loop_overloads"] += 1
            self.status.loop_late = True
            self._log_event({"event": "loop_overloaded", "t_mono_s": now, "phase": self.plan.phase,
                             "late_fraction": round(late, 3), "window_s": LOOP_WATCH_S,
                             "max_late_tick_fraction": self._late_bound})
        elif overloaded and late <= 0.5 * self._late_bound:
            now = self.clock.now()
            self._log_event({"event": "loop_recovered", "t_mono_s": now, "phase": self.plan.phase,
                             "late_fraction": round(late, 3), "lasted_s": round(now - self._overloaded_since, 3)})
            self._overloaded_since = math.nan
            self.status.loop_late = False

    def _on_takeover(self, tk: Takeover) -> None:
        """The tick saw the autopilot take control away: log it, end (or suspend) tracking."""
        self.counters["takeovers"] = self.counters.get("takeovers", 0) + 1
        self.status.failsafe = f"takeover: {tk.what}"
        self._log_event({"event": "takeover", **tk.as_dict()})
        self._takeover.set()

    def _log_event(self, doc: dict[str, Any]) -> None:
        """One JSON line appended to the vehicle's events.jsonl; never raises.

        One ``write`` to a descriptor opened (O_APPEND) at the first event and closed at the end of :meth:`run`:
        the line is in the kernel when this returns (nothing is buffered here for a crash to lose), and an event
        costs the loop no open and close (an open waited up to 17 ms on a disk busy with the flight logs of 50
        vehicles, with the loop already behind: the loop watch's events come exactly then)."""
        with contextlib.suppress(OSError, TypeError, ValueError):
            line = (json.dumps(doc, default=str, allow_nan=False) + "\n").encode("utf-8")
            if self._events_closed:  # after the run (nothing should log then): open, append, close
                with open(self.run_dir / "events.jsonl", "ab") as fh:
                    fh.write(line)
                return
            if self._events_fd is None:
                self._events_fd = os.open(self.run_dir / "events.jsonl",
                                          os.O_WRONLY | os.O_CREAT | os.O_APPEND | getattr(os, "O_CLOEXEC", 0), 0o644)
            os.write(self._events_fd, line)

    def _close_events(self) -> None:
        self._events_closed = True
        fd, self._events_fd = self._events_fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)

    # ------------------------------------------------------------------ watchdog and telemetry
    def _watchdog_due(self, fs: FailsafeStatus) -> bool:
        """Has the watchdog something to do: HOLD not yet asked for, or OFFBOARD to re-enter?"""
        if fs.action == "hold":
            return not self._mode_in_hold
        return fs.action in ("track", "brake") and self._mode_in_hold and not fs.latched_abort

    async def _watchdog(self) -> None:
        """Slow failsafe actions, outside the tick: HOLD after a lasting loss, OFFBOARD again on resume. Woken by
        the tick that finds one due; a failed attempt is retried when the next tick finds it still due."""
        while not self._done.is_set():
            await self._watch.wait()
            self._watch.clear()
            if self._done.is_set():
                return
            if self.phase != "track" or self.supervisor.taken:
                continue
            fs = self.fs
            try:
                if fs.action == "hold" and not self._mode_in_hold:
                    self.counters["holds"] += 1
                    self._mode_in_hold = True
                    self.supervisor.hold_requested(True)
                    await asyncio.wait_for(self.link.hold(), ACTION_TIMEOUT_S)
                elif fs.action in ("track", "brake") and self._mode_in_hold and not fs.latched_abort:
                    if self.link.telemetry().has_position:
                        await self._enter_offboard()
                        # the hold left the vehicle where the autopilot stopped it, the reference moved on: a rover
                        # that cannot turn onto it bridges back to the path (control.rejoin), as after a hand-back
                        self.step.rejoin.encounter(self.clock.now() - self.plan.t_ref0)
            except (LinkTimeout, CommandDenied, LinkError, TimeoutError):
                pass  # tried; the tick keeps braking and the next pass retries

    async def _telemetry(self) -> None:
        """Position stream rate, mode and armed state for the status while no tick runs (then the ticks do).

        A backend that counts its position messages (``positions_received``: links.mavlink.Vehicle) is sampled
        every TELEMETRY_POLL_S (no wake-up per message); another one is followed message by message."""
        counted = isinstance(getattr(self.link, "positions_received", None), int)
        last_n, last_t = -1, math.nan
        while not self._done.is_set():
            if self._streaming.is_set():
                self._tel_times.clear()
                last_n = -1
                await self._sleep(TELEMETRY_POLL_S)  # StatusObserver keeps mode, armed and the rate
                continue
            if counted:
                await self._sleep(TELEMETRY_POLL_S)
                tel, n, now = self.link.telemetry(), self.link.positions_received, self.clock.now()
                self.status.mode, self.status.armed = tel.mode, tel.armed
                if last_n >= 0 and now > last_t:
                    self.status.telemetry_rate_hz = (n - last_n) / (now - last_t)
                last_n, last_t = n, now
                continue
            try:
                tel = await self.link.wait_telemetry(TELEMETRY_POLL_S)
            except (LinkTimeout, TimeoutError, LinkError):
                self.status.telemetry_rate_hz = 0.0
                continue
            now = self.clock.now()
            self.status.mode, self.status.armed = tel.mode, tel.armed
            self._tel_times.append(now)
            while now - self._tel_times[0] > 1.0:
                self._tel_times.popleft()
            self.status.telemetry_rate_hz = float(len(self._tel_times))
