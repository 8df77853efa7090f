"""Observers of the tick record: what reads a tick after its setpoint left, never part of the control path.

* :class:`FlightLogObserver`: the crash-safe flight log (``flight.csv`` every tick, ``log.csv`` the
  tracking ticks): the preallocated row encoded once and written with one flushed ``write``;
* :class:`StatusObserver`: the live view's :class:`VehicleStatus` (rates, error, clearance, QP state);
* :class:`StatePublisherObserver`: the vehicle's state on Zenoh (``coneguard/vehicles/<name>/state``) at
  ``[zenoh] publish_rate_hz``.

An observer that raises is counted (``observer_errors``) and skipped for that tick: the control loop goes on.
"""

from __future__ import annotations

import contextlib
import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

from mission.flightlog import FlightLog
from mission.tick import TickRecord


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


Observer = Callable[[TickRecord], None]


class FlightLogObserver:
    """flight.csv (every tick) and log.csv (the tracking ticks, the file plots and metrics read)."""

    def __init__(self, flight: FlightLog, track: FlightLog) -> None:
        self.flight, self.track = flight, track

    def __call__(self, rec: TickRecord) -> None:
        line = rec.encode()
        self.flight.write_line(line)
        if rec.tracking:
            self.track.write_line(line)


class StatusObserver:
    """Keeps a VehicleStatus up to date from the tick record."""

    def __init__(self, status: VehicleStatus, counters: dict[str, int]) -> None:
        self.status = status
        self.counters = counters
        self._sp_times: deque[float] = deque()  # send times of the last second (setpoint rate)
        self._pos_times: deque[float] = deque()  # distinct telemetry position stamps the ticks saw in the last second
        self._ix: dict[str, int] = {}
        self._lay: Any = None

    def __call__(self, rec: TickRecord) -> None:
        s = self.status
        if self._lay is not rec.layout:
            self._lay = rec.layout
            self._ix = {c: rec.layout.index(c) for c in ("e1_x_m", "e1_y_m", "clearance_m", "t_s", "t_mono_s",
                                                         "armed", "active_rows", "tel_age_s")}
            self._on = [i for i, c in enumerate(rec.layout.numeric) if c.startswith("on_")]
        v = rec.values
        ix = self._ix
        s.mode = rec.texts[3]
        s.armed = v[ix["armed"]] > 0.5
        s.failsafe = rec.texts[4]
        s.ticks = self.counters["ticks"]
        s.err_m = math.hypot(v[ix["e1_x_m"]], v[ix["e1_y_m"]])
        s.clearance_m = float(v[ix["clearance_m"]])
        s.nearest = rec.texts[5]
        if rec.filtered:
            s.qp_status = rec.texts[0]
            s.qp_active = int(sum(1 for i in self._on if v[i] > 0.5))
        s.qp_fallbacks = self.counters["qp_fallbacks"]
        now = float(v[ix["t_mono_s"]])
        self._sp_times.append(now)
        while self._sp_times and now - self._sp_times[0] > 1.0:
            self._sp_times.popleft()
        s.setpoint_rate_hz = float(len(self._sp_times))
        # telemetry rate while ticks run: new position stamps per second (at most the tick rate)
        t_pos = now - float(v[ix["tel_age_s"]])
        pt = self._pos_times
        if math.isfinite(t_pos) and (not pt or t_pos > pt[-1]):
            pt.append(t_pos)
        while pt and now - pt[0] > 1.0:
            pt.popleft()
        s.telemetry_rate_hz = float(len(pt))
        s.t_track_s = float(v[ix["t_s"]])


class StatePublisherObserver:
    """The vehicle's state (telemetry position, velocity, heading) on Zenoh at ``rate_hz``."""

    def __init__(self, publisher: Any, name: str, link: Any, rate_hz: float, *, radius_m: float, kind: str) -> None:
        self.publisher, self.name, self.link = publisher, name, link
        self.period_s = 1.0 / rate_hz
        self.radius_m, self.kind = radius_m, kind
        self._next = -math.inf

    def __call__(self, rec: TickRecord) -> None:
        now = float(rec.values[rec.layout.index("t_mono_s")])
        if now < self._next:
            return
        tel = self.link.telemetry()
        if not tel.has_position:
            return
        self._next = now + self.period_s
        with contextlib.suppress(Exception):
            self.publisher.publish_vehicle_state(
                self.name, now, tel.p_enu_m, tel.v_enu_mps, tel.yaw_enu_rad if math.isfinite(tel.yaw_enu_rad) else 0.0,
                radius_m=self.radius_m, kind=self.kind, mode=tel.mode, armed=tel.armed)
