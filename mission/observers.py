"""Observers of the tick record: what reads a tick after its setpoint left, never part of the control path.

* :class:`FlightLogObserver`: the crash-safe binary flight log (``flight.bin``, mission.binlog): the
  preallocated row copied into a batch, one ``write`` per batch (0.2 s); ``flight.csv`` (every tick) and
  ``log.csv`` (the tracking ticks) are exported from it when the run ends;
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

import numpy as np

from mission.binlog import FLAG_FILTERED, FLAG_TRACKING, BinaryFlightLog
from mission.tick import TickRecord


@dataclass(slots=True)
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
    #: the control loop is overloaded now (mission.sequencer VehicleRunner._watch_loop)
    loop_late: bool = False


Observer = Callable[[TickRecord], None]


class FlightLogObserver:
    """Every tick into ``flight.bin``, flagged when it is a tracking tick (the rows exported to log.csv)."""

    def __init__(self, log: BinaryFlightLog) -> None:
        self.log = log
        self._append = log.append

    def __call__(self, rec: TickRecord) -> None:
        self._append(rec.values, rec.texts, FLAG_TRACKING * rec.tracking + FLAG_FILTERED * rec.filtered)


class StatusObserver:
    """Keeps a VehicleStatus up to date from the tick record (the values it needs gathered by one fancy index
    and read as Python floats: a tick pays two numpy calls, not one per value)."""

    def __init__(self, status: VehicleStatus, counters: dict[str, int]) -> None:
        self.status = status
        self.counters = counters
        self._sp_times: deque[float] = deque()  # send times of the last second (setpoint rate)
        self._pos_times: deque[float] = deque()  # distinct telemetry position stamps the ticks saw in the last second
        self._lay: Any = None

    def _bind(self, layout: Any) -> None:
        self._lay = layout
        ix = layout.index
        on = [i for i, c in enumerate(layout.numeric) if c.startswith("on_")]
        self._take = np.array([ix("e1_x_m"), ix("e1_y_m"), ix("clearance_m"), ix("t_s"), ix("t_mono_s"),
                               ix("armed"), ix("tel_age_s"), *on], dtype=np.intp)

    def __call__(self, rec: TickRecord) -> None:
        s = self.status
        if self._lay is not rec.layout:
            self._bind(rec.layout)
        ex, ey, clear, t_s, now, armed, age, *on = rec.values[self._take].tolist()
        texts = rec.texts
        s.mode = texts[3]
        s.armed = armed > 0.5
        s.failsafe = texts[4]
        counters = self.counters
        s.ticks = counters["ticks"]
        s.err_m = math.hypot(ex, ey)
        s.clearance_m = clear
        s.nearest = texts[5]
        if rec.filtered:
            s.qp_status = texts[0]
            n_on = 0
            for x in on:
                if x > 0.5:
                    n_on += 1
            s.qp_active = n_on
        s.qp_fallbacks = counters["qp_fallbacks"]
        sp = self._sp_times
        sp.append(now)
        while now - sp[0] > 1.0:
            sp.popleft()
        s.setpoint_rate_hz = float(len(sp))
        # telemetry rate while ticks run: new position stamps per second (at most the tick rate)
        t_pos = now - age
        pt = self._pos_times
        if math.isfinite(t_pos) and (not pt or t_pos > pt[-1]):
            pt.append(t_pos)
        while pt and now - pt[0] > 1.0:
            pt.popleft()
        s.telemetry_rate_hz = float(len(pt))
        s.t_track_s = t_s


class StatePublisherObserver:
    """The vehicle's state (telemetry position, velocity, heading) on Zenoh at ``rate_hz``."""

    def __init__(self, publisher: Any, name: str, link: Any, rate_hz: float, *, radius_m: float, kind: str) -> None:
        self.publisher, self.name, self.link = publisher, name, link
        self.period_s = 1.0 / rate_hz
        self.radius_m, self.kind = radius_m, kind
        self._next = -math.inf
        self._lay: Any = None
        self._i_mono = -1

    def __call__(self, rec: TickRecord) -> None:
        if self._lay is not rec.layout:
            self._lay, self._i_mono = rec.layout, rec.layout.index("t_mono_s")
        now = float(rec.values[self._i_mono])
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
