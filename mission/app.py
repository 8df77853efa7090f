"""The mission app: every vehicle of a mission, the obstacle feed, the outputs of a run.

Layout (one job each):

* :mod:`mission.sequencer` — :class:`VehicleRunner`: one vehicle's phase sequencer (connect ... disarm,
  failsafe actions), its control loop (one deadline schedule per vehicle, the vehicles' phases staggered
  over the period so their ticks do not compete for the loop at the same instant), its tick's bookkeeping
  and watchdog;
* :mod:`mission.tick` — the control tick (the control path: telemetry -> state -> control.step -> setpoint);
* :mod:`mission.observers` — what reads each tick's record (flight log, live status, Zenoh state);
* here — :class:`MissionApp` (the Zenoh obstacle feed, one runner per vehicle, metrics and plots) and
  the per-vehicle outputs (metrics.json, plots).

Obstacles come from :class:`mission.tracks.ObstacleHub` (Zenoh mocap -> one tracker per body, shared by
every vehicle), the other vehicles of the mission included. The clock is injected
(:class:`mission.timing.Clock`); it must be the clock the links stamp their telemetry with.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from links.errors import LinkTimeout
from mission.config import MissionConfig, VehicleConfig
from mission.binlog import FLIGHT_BIN_NAME, BinaryLogData, export_logs, read_binlog
from mission.flightlog import FLIGHT_LOG_NAME, TRACK_LOG_NAME, flightlog_data, read_flightlog
from mission.observers import VehicleStatus
from mission.runctl import frozen_heap, start_off_loop_workers
from mission.sequencer import (
    MissionError,
    VehicleResult,
    VehicleRunner,
    adapter_params,
    body_specs,
    failsafe_params,
    obstacle_rows,
)
from mission.simulate import HUB_MIN_MEAS_STD_M  # the same hub as coneguard simulate's
from mission.tick import TickRecord
from mission.timing import Clock, MonotonicClock
from mission.tracks import ObstacleHub

__all__ = ["MissionApp", "MissionResult", "MissionError", "VehicleResult", "VehicleRunner", "VehicleStatus",
           "adapter_params", "body_specs", "failsafe_params", "obstacle_rows", "open_vehicle_link", "new_run_dir",
           "write_vehicle_outputs", "flight_clearance"]


# ---------------------------------------------------------------------- links


def mavlink_options(v: VehicleConfig) -> dict[str, Any]:
    """The MavlinkLink options of a vehicle: its signing, its source policy, and the messages the loop decodes."""
    from links.mavlink.link import VEHICLE_MESSAGES

    return {"signing": v.signing.link_signing() if v.signing is not None else None,
            "source_change_after_s": v.source_change_after_s, "wanted": VEHICLE_MESSAGES}


async def open_vehicle_link(v: VehicleConfig, url: str | None = None, *, system_id: int | None = None) -> Any:
    """Create (not yet connect) the backend of ``v``: links.mavlink.Vehicle or links.mavsdk_backend.MavsdkVehicle."""
    url = url or v.link
    if v.backend == "perfect":
        raise MissionError(f"vehicle {v.name!r}: backend = 'perfect' is the in-process perfect autopilot "
                           "(sim.perfect_autopilot): the caller passes its link")
    if url in ("sim", "sitl"):
        raise MissionError(f"vehicle {v.name!r}: link = {url!r} needs the in-process emulator (coneguard demo / "
                           "tests); give a MAVLink URL (udpin://127.0.0.1:14540, udpout://HOST:PORT, serial://DEV:BAUD)")
    sysid = v.system_id if system_id is None else system_id
    if v.backend == "mavsdk":
        from links.mavsdk_backend import MavsdkVehicle

        return MavsdkVehicle(url)
    from links.mavlink import MavlinkLink, Vehicle

    link = await MavlinkLink(url, **mavlink_options(v)).open()
    if sysid == 0:
        sysid = await _first_autopilot(link, 10.0)
    veh = Vehicle.on(link, sysid)
    veh.owns_link = True
    if not v.stop_unused_streams:
        veh.unused_streams = ()  # a ground station behind the same router still needs them
    return veh


async def _first_autopilot(link: Any, timeout_s: float) -> int:
    """The system id of the first autopilot HEARTBEAT heard on ``link``."""
    fut: asyncio.Future[int] = asyncio.get_running_loop().create_future()

    def handler(m: Any, _t: float) -> None:
        if m.get_type() == "HEARTBEAT" and m.autopilot != 8 and not fut.done():  # 8 = MAV_AUTOPILOT_INVALID (a GCS)
            fut.set_result(m.get_srcSystem())

    remove = link.add_handler(handler, types=("HEARTBEAT",))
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
        """Every vehicle completed (mission.verdict)."""
        return bool(self.vehicles) and all(v.verdict == "completed" for v in self.vehicles)

    @property
    def exit_code(self) -> int:
        """The run's exit code from the verdicts (mission.verdict.exit_code: 0 completed, 1 failed, 3 interrupted)."""
        from mission.verdict import exit_code

        return exit_code(v.verdict for v in self.vehicles)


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
        feed: an obstacle feed already started (an object with ``counters`` and ``drops`` that calls
            ``app.hub.on_sample``, e.g. sim.perfect_autopilot.PerfectWorld): no Zenoh session is opened.
    """

    def __init__(self, cfg: MissionConfig, *, links: Mapping[str, Any] | None = None, run_dir: Path | None = None,
                 zenoh_session: Any = None, clock: Clock | None = None, plots: bool = True,
                 stop: asyncio.Event | None = None,
                 on_tick: Callable[[VehicleRunner, TickRecord], None] | None = None,
                 feed: Any = None) -> None:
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
        self.hub = ObstacleHub(bodies, aliases, meas_std_m=max(cfg.mocap.position_noise_std_m, HUB_MIN_MEAS_STD_M),
                               gate=cfg.tracks.gate_params(cfg.keep_in_bounds()),
                               vertical_margin_m=cfg.tracks.vertical_margin_m)
        self.runners: list[VehicleRunner] = []
        self.feed: Any = feed
        self._own_feed = feed is None
        self.priority: dict[str, object] = {}

    @property
    def statuses(self) -> list[VehicleStatus]:
        return [r.status for r in self.runners]

    async def run(self) -> MissionResult:
        from mission.runctl import scheduling_priority

        # the app's ticks before other load on the computer (the threads it starts, Zenoh's, inherit it)
        with scheduling_priority(self.cfg.app.nice) as priority:
            self.priority = priority
            return await self._run()

    async def _run(self) -> MissionResult:
        cfg = self.cfg
        self.run_dir.mkdir(parents=True, exist_ok=True)
        publisher = None
        results: list[VehicleResult] = []
        counters: dict[str, int] = {}
        drops: dict[str, int] = {}
        try:
            async with contextlib.AsyncExitStack() as stack:
                if self._own_feed:
                    from links.zenoh_feed import POLL_PERIOD_S, PoseFeed, StatePublisher, open_session

                    if self.session is None:
                        z = cfg.zenoh
                        self.session = await asyncio.to_thread(open_session, list(z.connect), list(z.listen),
                                                               mode=z.mode, multicast_scouting=z.multicast_scouting)
                    keys = list(dict.fromkeys([*cfg.zenoh.pose_keys, *(o.key for o in cfg.obstacles if o.key)]))
                    publisher = StatePublisher(self.session) if cfg.zenoh.publish_tracks else None
                    # polled from the loop (and before each tick): no Python on Zenoh's threads, no GIL handoff;
                    # the fleet's own bodies are not decoded when no vehicle tracks them (fleet_obstacles off)
                    tracked = set(self.hub.names) | set(self.hub.aliases)
                    untracked = [v.body for v in cfg.vehicles if v.body not in tracked]
                    self.feed = await stack.enter_async_context(PoseFeed(self.session, keys,
                                                                         on_sample=self.hub.on_sample,
                                                                         poll_period_s=POLL_PERIOD_S,
                                                                         skip_bodies=untracked,
                                                                         only_bodies=self.hub.names
                                                                         if untracked else None))
                feed = self.feed
                poll = getattr(feed, "poll", None)  # drain the mocap before each tick: it sees every sample in
                n = len(cfg.vehicles)
                period = 1.0 / cfg.run.control_rate_hz
                for i, v in enumerate(cfg.vehicles):
                    link = self.links.get(v.name)
                    if link is None:
                        link = await open_vehicle_link(v)
                        self.links[v.name] = link
                    self.runners.append(VehicleRunner(cfg, v, link, self.hub, self.run_dir, clock=self.clock,
                                                      stop=self.stop, phase_s=i * period / n,
                                                      state_publisher=publisher, on_tick=self.on_tick,
                                                      before_tick=poll))
                tracks_task = asyncio.ensure_future(self._publish_tracks(publisher)) if publisher else None
                try:
                    start_off_loop_workers()  # now, not as the first vehicles end (a thread's start holds the loop)
                    with frozen_heap():  # no full collection walks the start-up heap mid-flight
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
            self._export_flight_logs(results)  # normal end, Ctrl-C or failure: the CSVs are written
        exported = {runner.v.name: runner.log_export for runner in self.runners}
        for r in results:
            export = exported.get(r.name)
            raw = export.data if export is not None else None
            if export is not None:
                export.data = None  # read once: for the CSVs and for these metrics, then let go
            r.metrics = write_vehicle_outputs(r, self.cfg, plots=self.plots, raw=raw)
        summary = {
            "vehicles": {r.name: {"verdict": r.verdict, "verdict_reasons": r.verdict_reasons, "completed": r.completed,
                                  "error": r.error, "metrics": r.metrics, "stats": r.stats} for r in results},
            "feed": {"counters": counters, "drops": drops, "hub": dict(self.hub.counters)},
            "gate": self.hub.status(),
            "priority": dict(self.priority),
        }
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str, allow_nan=False) + "\n")
        return MissionResult(self.run_dir, results, counters, drops)

    def _export_flight_logs(self, results: list[VehicleResult]) -> None:
        """flight.csv and log.csv of every vehicle from its flight.bin, once no vehicle flies any more.

        Why at the end and not as each vehicle finishes: the export formats every row (~45 us a row in Python
        when this was measured, ~6-8 us with mission.csvformat now), and in a fleet the first vehicles to land
        would do it while the others still fly, on their event loop: in the fleet bench (N = 25) the ticks after
        the first vehicle finished ran 17.7 ms late at p99, against 3 ms while every vehicle tracked. flight.bin
        is the flight's record from the first tick on (`coneguard log export` turns it into the CSVs at any
        time); a problem here is the vehicle's error."""
        logs = {r.v.name: r.log.path for r in self.runners if r.log is not None}
        done = export_logs(list(logs.values()))
        by_name = {r.name: r for r in results}
        for runner in self.runners:
            path = logs.get(runner.v.name)
            if path is None:
                continue
            runner.log_export, problem = done[path]
            res = by_name.get(runner.v.name)
            if problem and res is not None:
                res.error = "; ".join(e for e in (res.error, problem) if e)

    async def _publish_tracks(self, publisher: Any) -> None:
        """Estimated tracks on coneguard/tracks/<body> at [zenoh] publish_rate_hz."""
        period = 1.0 / self.cfg.zenoh.publish_rate_hz
        names = [o.name for o in self.cfg.obstacles]
        while True:
            await self.clock.sleep_until(self.clock.now() + period)
            now = self.clock.now()
            vo = self.hub.for_vehicle(names, now, np.zeros(2))
            obs = vo.obstacles
            for i, name in enumerate(names):
                e = vo.estimates[i]
                if e is None or not vo.seen[i]:
                    continue
                with contextlib.suppress(Exception):  # p, v, a carried to now (the estimate is at its sample)
                    publisher.publish_track(name, now, obs.p[i], obs.v[i], e.radius_m, obs.a[i], e.model,
                                            {"age_s": float(vo.age_s[i])})


def new_run_dir(log_dir: str | Path) -> Path:
    """``<log_dir>/<UTC timestamp>`` (a suffix keeps two runs in the same second apart)."""
    base = Path(log_dir) / time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    path, k = base, 1
    while path.exists():
        path = base.with_name(f"{base.name}-{k}")
        k += 1
    return path


def write_vehicle_outputs(r: VehicleResult, cfg: MissionConfig, *, plots: bool = True,
                          raw: BinaryLogData | None = None) -> dict[str, Any]:
    """metrics.json (mission.metrics over log.csv, the tracking phase: the keys of coneguard simulate) plus
    the whole flight's clearance from flight.csv, the autopilot's takeovers and the verdict (mission.verdict, also
    set on ``r``), and the plots (mission.plots) of one vehicle. ``raw``: the vehicle's flight.bin as the CSV
    export read it (else it is read here)."""
    from mission.metrics import metrics_from_columns
    from mission.verdict import decide

    vcfg = cfg.vehicle(r.name)
    params = vcfg.metrics_params()
    metrics: dict[str, Any] = {}
    track_log = r.run_dir / TRACK_LOG_NAME
    problem = ""
    flight: Any = None
    try:
        # the rows of log.csv / flight.csv straight from flight.bin when there is one (full precision, and
        # ~15x cheaper than parsing the CSV text back), else from the CSV
        if raw is None and (r.run_dir / FLIGHT_BIN_NAME).is_file():
            raw = read_binlog(r.run_dir / FLIGHT_BIN_NAME)
        data = flightlog_data(raw, tracking_only=True) if raw is not None else read_flightlog(track_log)
        flight = flightlog_data(raw) if raw is not None else None
        seen = [t.t_detected_s for t in r.takeovers]
        metrics = metrics_from_columns(data.columns, params, seen) if data.rows else {"steps": 0}
    except (OSError, ValueError, KeyError, IndexError) as exc:
        problem = f"cannot compute metrics from {track_log}: {exc}"
        metrics = {"error": problem}
    with contextlib.suppress(OSError, ValueError, KeyError):
        metrics.update(flight_clearance(flight if flight is not None else read_flightlog(r.run_dir / FLIGHT_LOG_NAME)))
    metrics["takeovers"] = [t.as_dict() for t in r.takeovers]
    error = "; ".join(e for e in (r.error, problem) if e)
    if not r.takeovers and not r.stopped and not error and not metrics.get("steps"):
        error = "no tracking-phase ticks were logged"
    interruptions = [t.summary + (" (handed back: tracking resumed)" if t.t_resumed_s == t.t_resumed_s else "")
                     for t in r.takeovers]
    if r.stats.get("holds") or r.stats.get("link_loss_holds"):  # the watchdog's HOLD (or the autopilot's, in an outage)
        conds = sorted(k for k in r.stats.get("failsafe_counts", {}) if k in ("link_lost", "telemetry_stale"))
        interruptions.append(f"held in the autopilot's hold mode by a watchdog ({', '.join(conds) or 'failsafe'}), "
                             "then tracking resumed")
    r.verdict, r.verdict_reasons = decide(metrics, max_tracking_error_m=params.max_tracking_error_m, error=error,
                                          interruptions=interruptions, stopped=r.stopped, finished=r.finished,
                                          max_late_tick_fraction=params.max_late_tick_fraction)
    r.completed = r.verdict == "completed"
    metrics["verdict"], metrics["verdict_reasons"] = r.verdict, r.verdict_reasons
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
