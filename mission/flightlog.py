"""Crash-safe flight log: one CSV row per control tick, appended and flushed to the kernel every tick.

Layout of a run: ``runs/<timestamp>/<vehicle>/flight.csv`` (every tick) and ``log.csv`` (the
tracking-phase ticks, the column contract of ``coneguard simulate``), both written by this module
and both crash-safe; ``meta.json`` (what the columns mean, the vehicle, the config), ``metrics.json`` (mission.metrics) and the plots.

Crash safety: the header is written once, and every row is a
single ``write`` of a complete line followed by ``flush`` (so it sits in the kernel's page cache:
a SIGKILL of the app loses nothing that was flushed; ``fsync=True`` adds a disk sync per tick for
power loss, at a cost). :func:`read_flightlog` ignores a final line without its newline (a write
cut off by the kill) and reports it.

Values: floats with 9 significant digits (``nan``/``inf`` as text), booleans as 0/1, strings as
CSV fields. Missing keys of a row are written empty (read back as NaN / "").
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Iterable, Mapping, NamedTuple, Sequence

import numpy as np

FLIGHT_LOG_NAME = "flight.csv"  # every tick of the flight (all phases)
TRACK_LOG_NAME = "log.csv"  # the tracking-phase ticks: the file mission.plots / mission.metrics read
META_NAME = "meta.json"


def _format(value: Any) -> str:
    t = type(value)
    if t is float or t is np.float64:
        return "%.9g" % value  # nan / inf / -inf come out as text
    if value is None:
        return ""
    if t is bool or t is np.bool_:
        return "1" if value else "0"
    if t is int or isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return "%.9g" % float(value)
    text = str(value)
    if any(c in text for c in ',"\n\r'):
        return '"' + text.replace('"', '""') + '"'  # CSV quoting (RFC 4180)
    return text


class FlightLog:
    """Append-only CSV writer, one flushed line per :meth:`write`.

    Use as a context manager, or call :meth:`close`. ``columns`` fixes the header; a row key that
    is not a column raises KeyError (a typo must not silently vanish from the log). An existing file
    is replaced, or continued (no second header) with ``append=True``.
    """

    def __init__(self, path: str | Path, columns: Sequence[str], *, fsync: bool = False, append: bool = False) -> None:
        if len(set(columns)) != len(columns):
            dup = sorted({c for c in columns if list(columns).count(c) > 1})
            raise ValueError(f"duplicate flight-log columns: {dup}")
        self.path = Path(path)
        self.columns = tuple(columns)
        self._index = {c: i for i, c in enumerate(self.columns)}
        self.fsync = fsync
        self.rows = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # Unbuffered binary file: one os-level write per line, nothing held in a Python buffer.
        self._f: IO[bytes] | None = open(self.path, "ab" if append else "wb", buffering=0)
        if self._f.tell() == 0:
            self.write_line(",".join(_format(c) for c in self.columns).encode("utf-8") + b"\n")
            self.rows = 0

    def encode(self, row: Mapping[str, Any]) -> bytes:
        """One row as a complete CSV line (keys are column names; a key that is not a column raises KeyError)."""
        fields = [""] * len(self.columns)
        index = self._index
        for k, v in row.items():
            try:
                fields[index[k]] = _format(v)
            except KeyError:
                raise KeyError(f"flight-log row key {k!r} is not a column of {self.path.name}") from None
        return (",".join(fields) + "\n").encode("utf-8")

    def write_line(self, line: bytes) -> None:
        """Append an encoded line (from :meth:`encode` of a log with the same columns) in one write."""
        if self._f is None:
            raise ValueError(f"flight log {self.path} is closed")
        self._f.write(line)
        if self.fsync:
            os.fsync(self._f.fileno())
        self.rows += 1

    def write(self, row: Mapping[str, Any]) -> bytes:
        """Append one row and flush it; returns the encoded line (to copy into another log)."""
        line = self.encode(row)
        self.write_line(line)
        return line

    def close(self) -> None:
        if self._f is not None:
            try:
                os.fsync(self._f.fileno())  # once at the end: cheap, and makes a clean close durable
            except OSError:
                pass
            self._f.close()
            self._f = None

    @property
    def closed(self) -> bool:
        return self._f is None

    def __enter__(self) -> "FlightLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class FlightLogData:
    """A flight log read back: ``columns`` name -> array (float where every value parses, else str)."""

    path: Path
    columns: dict[str, np.ndarray] = field(default_factory=dict)
    rows: int = 0
    truncated_tail: bool = False  # the last line was cut off (the process died mid-write) and dropped

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.columns[name]
        except KeyError:
            raise KeyError(f"{self.path}: no column {name!r}") from None

    def __contains__(self, name: str) -> bool:
        return name in self.columns

    def get(self, name: str, default: Any = None) -> Any:
        return self.columns.get(name, default)


def _column(values: list[str]) -> np.ndarray:
    try:
        return np.array([float(v) if v != "" else math.nan for v in values], dtype=float)
    except ValueError:
        return np.array(values, dtype=object)


def read_flightlog(path: str | Path) -> FlightLogData:
    """Read a flight log; a trailing partial line is dropped (``truncated_tail``), earlier rows are intact."""
    path = Path(path)
    if path.is_dir():
        path = path / FLIGHT_LOG_NAME
    raw = path.read_bytes()
    truncated = bool(raw) and not raw.endswith(b"\n")
    if truncated:
        raw = raw[: raw.rfind(b"\n") + 1]
    text = raw.decode("utf-8", errors="replace")
    reader = csv.reader(io.StringIO(text))
    try:
        header = next(reader)
    except StopIteration:
        return FlightLogData(path, {}, 0, truncated)
    cols: list[list[str]] = [[] for _ in header]
    n = 0
    for rec in reader:
        if len(rec) != len(header):
            continue  # cannot happen for lines written by FlightLog; skip rather than misalign
        for i, v in enumerate(rec):
            cols[i].append(v)
        n += 1
    return FlightLogData(path, {h: _column(c) for h, c in zip(header, cols)}, n, truncated)


def write_meta(directory: str | Path, meta: Mapping[str, Any]) -> Path:
    """Write ``meta.json`` atomically (temp file + rename), so a kill never leaves half a JSON."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    target = directory / META_NAME
    tmp = target.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(meta, indent=2, sort_keys=True, default=_json_default) + "\n", encoding="utf-8")
    os.replace(tmp, target)
    return target


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return repr(obj)


class BodyColumns(NamedTuple):
    """The log columns of one obstacle body (formatted once per vehicle, not per tick)."""

    x: str
    y: str
    vx: str
    vy: str
    r: str
    h: str
    clearance: str
    on: str
    age: str

    @classmethod
    def of(cls, body: str) -> "BodyColumns":
        return cls(f"obs_{body}_x_m", f"obs_{body}_y_m", f"obs_{body}_vx_mps", f"obs_{body}_vy_mps", f"obs_{body}_r_m",
                   f"h_{body}", f"clearance_{body}_m", f"on_{body}", f"age_{body}_s")


def state_columns(state_names: Iterable[str]) -> tuple[str, ...]:
    return tuple(f"state_{n}" for n in state_names)


def columns_for(state_names: Iterable[str], bodies: Iterable[str]) -> list[str]:
    """The columns of a vehicle's log: :data:`BASE_COLUMNS`, its native state, then 9 per obstacle body."""
    cols = list(BASE_COLUMNS)
    cols += state_columns(state_names)
    for b in bodies:
        cols += BodyColumns.of(b)
    return cols


#: Columns every vehicle log has. The first block is the log contract of mission.simulate.write_log
#: (read by mission.plots and mission.metrics); the rest is what only a real flight has (timings,
#: setpoint on the wire, autopilot mode, failsafe). ENU world frame, SI units, times in seconds.
BASE_COLUMNS: tuple[str, ...] = (
    # -- shared with coneguard simulate
    "t_s",             # mission time: seconds since the reference clock started (NaN before)
    "p_x_m", "p_y_m",  # p (Eq. eqn: sys)
    "p_ref_x_m", "p_ref_y_m", "v_ref_x_mps", "v_ref_y_mps",
    "e1_x_m", "e1_y_m",          # e1 = p_ref - p
    "e2_x_mps", "e2_y_mps",      # e2 = p_ref_dot - upsilon
    "S_x", "S_y",                # sliding variable
    "u_smc_1", "u_smc_2",        # nominal SMC input (eqn:control_law_simplified)
    "u_1", "u_2",                # filtered input u* (eq:main_qp_tv) that went out
    "status",                    # safety filter status (solved, fallback_*)
    "fallback", "min_h", "clearance_m", "active_rows", "qp_iterations", "correction", "slack_max",
    "barrier_active",            # an obstacle row on, or the filter changed u
    "lambda", "robot_radius_m",
    # -- mission app only
    "tick",            # control tick index since the vehicle's control loop started
    "t_mono_s",        # monotonic clock at the tick start
    "phase",           # flight sequence phase (prestream, offboard, track, stop, ...)
    "jitter_s",        # tick start - scheduled deadline
    "period_s",        # time since the previous tick start
    "compute_us",      # tick work: telemetry -> state -> SMC -> QP -> setpoint sent
    "qp_us",           # of which the safety filter
    "tel_age_s",       # age of the position telemetry used
    "sample_age_s",    # age of the newest mocap sample used (local receive time -> tick start)
    "sample_t_s",      # its stamp (sender clock)
    "sample_recv_s",   # its arrival (monotonic clock)
    "sent_s",          # monotonic clock when the tick's setpoint had been sent (on the wire)
    "v_x_mps", "v_y_mps", "alt_m", "yaw_rad",
    "nearest",         # body of the smallest clearance
    "sp_kind", "sp_frame", "sp_mask",
    "sp_x", "sp_y", "sp_z", "sp_vx", "sp_vy", "sp_vz", "sp_afx", "sp_afy", "sp_afz", "sp_yaw_rate",
    "mode", "armed", "failsafe",
)
