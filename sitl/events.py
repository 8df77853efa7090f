"""Observability of the emulator: a JSON-lines event log and per-vehicle counters.

Every command (with its parameters and result), mode change, failsafe, arm/disarm and rejected
setpoint (with the reason) becomes one JSON object per line in the log file, and stays in a
bounded in-memory ring that tests read. Counters (`collections.Counter`) count everything that is
dropped or rejected, so a flood is visible without flooding the log: each event kind is rate
limited and what was suppressed is counted under ``events_suppressed``.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections import Counter, deque
from pathlib import Path
from typing import IO, Any, Callable, Iterator

# Per event kind and vehicle: at most this many log lines per second (a token bucket), so a
# flood of bad setpoints cannot turn the log into the bottleneck of the physics loop.
EVENTS_PER_S = 100.0
EVENT_BURST = 200.0
MEMORY_EVENTS = 5000


def _jsonable(value: Any) -> Any:
    """JSON has no NaN/inf: write them as strings so a PX4 NaN parameter stays visible."""
    if isinstance(value, float):
        if math.isfinite(value):
            return value
        return "NaN" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, (bytes, bytearray)):
        return value.decode("ascii", "replace")
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    try:  # numpy scalars
        return _jsonable(value.item())
    except AttributeError:
        return str(value)


class EventSink:
    """The shared JSON-lines file of one emulator process (None: memory only)."""

    def __init__(self, path: str | Path | None) -> None:
        self.path = Path(path) if path is not None else None
        self._file: IO[str] | None = None
        self._closed = False
        self._lock = threading.Lock()

    def write(self, record: dict[str, Any]) -> None:
        if self.path is None or self._closed:
            return
        line = json.dumps(record, separators=(",", ":"))
        with self._lock:
            if self._file is None:  # opened on first use: an emulator never entered leaves no handle
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._file = open(self.path, "a", encoding="utf-8", buffering=1)  # line-buffered: crash-safe
            self._file.write(line + "\n")

    def close(self) -> None:
        with self._lock:
            self._closed = True
            if self._file is not None:
                self._file.close()
                self._file = None


class VehicleEvents:
    """The events of one emulated vehicle: written to the shared sink and kept in memory."""

    def __init__(self, sink: EventSink, system_id: int, name: str, counters: Counter[str],
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._sink = sink
        self.system_id = system_id
        self.name = name
        self.counters = counters
        self._clock = clock
        self._t0 = clock()
        self.recent: deque[dict[str, Any]] = deque(maxlen=MEMORY_EVENTS)
        self._tokens: dict[str, tuple[float, float]] = {}

    def emit(self, event: str, **fields: Any) -> dict[str, Any] | None:
        """Record one event; returns the record, or None when the kind is over its rate limit."""
        now = self._clock()
        tokens, last = self._tokens.get(event, (EVENT_BURST, now))
        tokens = min(EVENT_BURST, tokens + (now - last) * EVENTS_PER_S)
        if tokens < 1.0:
            self._tokens[event] = (tokens, now)
            self.counters["events_suppressed"] += 1
            return None
        self._tokens[event] = (tokens - 1.0, now)
        record: dict[str, Any] = {
            "t_s": round(now - self._t0, 6),
            "mono_s": now,
            "wall": time.time(),
            "sysid": self.system_id,
            "vehicle": self.name,
            "event": event,
        }
        record.update({k: _jsonable(v) for k, v in fields.items()})
        self.recent.append(record)
        self._sink.write(record)
        return record

    def of(self, event: str) -> list[dict[str, Any]]:
        """The in-memory events of one kind, oldest first."""
        return [r for r in self.recent if r["event"] == event]

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return iter(list(self.recent))
