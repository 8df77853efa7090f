"""The flight-log schema of a vehicle (one row per control tick), the CSV writer and the reader of both formats.

Layout of a run: ``runs/<timestamp>/<vehicle>/flight.bin`` (the binary log the app writes while it flies,
every tick, crash-safe: mission.binlog, docs/flightlog.md), and exported from it when the vehicle's run ends
(normally, at Ctrl-C, on a failure; `coneguard log export RUN_DIR` after a crash) ``flight.csv`` (every tick)
and ``log.csv`` (the tracking-phase ticks: what mission.plots and mission.metrics read), both in the one
vehicle log schema (:func:`vehicle_layout`, the schema `coneguard simulate` writes too); ``meta.json``
(the vehicle, the config, the columns), ``metrics.json`` (mission.metrics) and the plots.

:class:`FlightLog` (a CSV written a line at a time) stays for small logs: every row is a single ``write`` of
a complete line (unbuffered, so a SIGKILL loses nothing written; ``fsync=True`` adds a disk sync per row).
:func:`read_flightlog` reads either format; of a CSV it ignores a final line without its newline (a write
cut off by a kill) and reports it.

Rows: a :class:`RowLayout` row is a preallocated float64 buffer (the control step writes its record
straight into it) plus a few text fields, encoded by one precompiled ``%``-format: floats with 9 significant
digits (the monotonic-clock columns with microseconds), ``nan``/``inf`` as text, booleans as 0/1, text
as CSV fields. :meth:`FlightLog.write` (a dict per row) stays for small logs.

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

from mission import binlog
from mission.binlog import FLIGHT_LOG_NAME, TRACK_LOG_NAME  # the CSV export's names (flight.bin is the log)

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
        return np.array(values, dtype=float)  # "nan", "inf" parse; "" does not
    except ValueError:
        pass
    try:
        return np.array([float(v) if v != "" else math.nan for v in values], dtype=float)
    except ValueError:
        return np.array(values, dtype=object)


def read_flightlog(path: str | Path) -> FlightLogData:
    """Read a flight log: a CSV (a trailing partial line is dropped, ``truncated_tail``; earlier rows are intact)
    or a binary ``flight.bin`` (mission.binlog; a torn tail is dropped, ``truncated_tail``), told apart by
    their first bytes. A directory: its ``flight.bin`` if there is one (what the app writes during the flight:
    it is there after a crash too), else its ``flight.csv``."""
    path = Path(path)
    if path.is_dir():
        path = path / binlog.FLIGHT_BIN_NAME if (path / binlog.FLIGHT_BIN_NAME).is_file() else path / FLIGHT_LOG_NAME
    with open(path, "rb") as fh:
        binary = fh.read(len(binlog.MAGIC)) == binlog.MAGIC
    if binary:
        return flightlog_data(binlog.read_binlog(path))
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
    width = len(header)
    recs = [rec for rec in reader if len(rec) == width]  # other lengths cannot come from FlightLog: skipped
    cols = list(zip(*recs)) if recs else [()] * width
    return FlightLogData(path, {h: _column(list(c)) for h, c in zip(header, cols)}, len(recs), truncated)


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


class RowLayout:
    """A fixed log row: numeric columns held in a preallocated float64 buffer, then a few text columns.

    :meth:`encode` formats the whole row with one precompiled ``%``-format (9 significant digits, the
    monotonic-clock columns with microseconds), so a tick costs one C-level format call, not a dict per row.
    Non-finite values come out as ``nan`` / ``inf`` (read back as floats); booleans are stored as 0.0 / 1.0.
    """

    def __init__(self, numeric: Sequence[str], text: Sequence[str] = ()) -> None:
        cols = tuple(numeric) + tuple(text)
        if len(set(cols)) != len(cols):
            dup = sorted({c for c in cols if cols.count(c) > 1})
            raise ValueError(f"duplicate flight-log columns: {dup}")
        self.numeric = tuple(numeric)
        self.text = tuple(text)
        self.columns = cols
        self._index = {c: i for i, c in enumerate(self.numeric)}
        self.numeric_formats = tuple("%.6f" if c in CLOCK_COLUMNS else "%.9g" for c in self.numeric)
        self._fmt = ",".join([*self.numeric_formats, *["%s"] * len(self.text)]) + "\n"

    def index(self, name: str) -> int:
        """Position of a numeric column in the buffer."""
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"{name!r} is not a numeric column of this log") from None

    def buffer(self) -> np.ndarray:
        return np.full(len(self.numeric), np.nan)

    def encode(self, values: np.ndarray, texts: Sequence[str] = ()) -> bytes:
        """One complete CSV line from the numeric buffer and the text values (in :attr:`text` order)."""
        return (self._fmt % (*values.tolist(), *map(_text, texts))).encode("utf-8")


def _text(value: Any) -> str:
    s = "" if value is None else str(value)
    if "," in s or '"' in s or "\n" in s or "\r" in s:
        return '"' + s.replace('"', '""') + '"'  # CSV quoting (RFC 4180)
    return s


#: Columns on the local monotonic clock (large values): written with microseconds, not 9 digits.
CLOCK_COLUMNS = frozenset({"t_mono_s", "sent_s", "sample_t_s", "sample_recv_s"})


class BodyColumns(NamedTuple):
    """The measurement columns of one obstacle body (the filter's h/on/recovering come from the control step)."""

    x: str
    y: str
    vx: str
    vy: str
    r: str
    clearance: str
    age: str

    @classmethod
    def of(cls, body: str) -> "BodyColumns":
        return cls(f"obs_{body}_x_m", f"obs_{body}_y_m", f"obs_{body}_vx_mps", f"obs_{body}_vy_mps",
                   f"obs_{body}_r_m", f"clearance_{body}_m", f"age_{body}_s")


def vehicle_layout(state_names: Sequence[str], bodies: Sequence[str]) -> RowLayout:
    """The one log schema of a vehicle (flight.csv, log.csv of the app and of `coneguard simulate`).

    Numeric columns: the control step's record (:func:`control.step.record_columns`: reference, errors,
    S, u_smc, u*, filter summary, dt and telemetry age, native state, h/on/recovering per body), then
    :data:`APP_COLUMNS`, then :class:`BodyColumns` per body; text columns: :data:`TEXT_COLUMNS`.
    """
    from control.step import record_columns

    numeric = list(record_columns(state_names, bodies)) + list(APP_COLUMNS)
    for b in bodies:
        numeric += BodyColumns.of(b)
    return RowLayout(numeric, TEXT_COLUMNS)


def columns_for(state_names: Iterable[str], bodies: Iterable[str]) -> list[str]:
    """The column names of :func:`vehicle_layout`."""
    return list(vehicle_layout(tuple(state_names), tuple(bodies)).columns)


#: What a real flight adds to the control step's record (ENU world frame, SI units, times in seconds).
#: `coneguard simulate` fills them with its own equivalents (tick = k, t_mono_s = t, no jitter).
APP_COLUMNS: tuple[str, ...] = (
    "tick",            # control tick index since the vehicle's control loop started
    "t_mono_s",        # monotonic clock at the tick start
    "jitter_s",        # tick start - scheduled deadline
    "period_s",        # time since the previous tick start
    "skipped",         # deadlines skipped just before this tick (the loop overran)
    "compute_us",      # tick work: telemetry -> state -> SMC -> QP -> setpoint sent
    "sample_age_s",    # age of the newest mocap sample used (local receive time -> tick start)
    "sample_t_s",      # its stamp (sender clock)
    "sample_recv_s",   # its arrival (monotonic clock)
    "sent_s",          # monotonic clock when the tick's setpoint had been sent (on the wire)
    "alt_m", "yaw_rad", "armed",
    "clearance_m",     # smallest measured clearance over the bodies (NaN if none seen)
    # the setpoint that went out, typed and in ENU (links.vehicle_link); fields a kind does not use are NaN
    "sp_ax_mps2", "sp_ay_mps2", "sp_aup_mps2", "sp_z_m", "sp_vx_mps", "sp_vy_mps", "sp_vup_mps",
    "sp_speed_mps", "sp_yaw_rate_radps", "sp_yaw_rad",
)

#: Text columns (at the end of every row).
TEXT_COLUMNS: tuple[str, ...] = (
    "status",          # safety filter status (solved, fallback_*, backup, ...); empty when no step ran
    "phase",           # flight sequence phase (prestream, offboard, track, stop, ...)
    "sp_kind",         # setpoint type and purpose, e.g. accel/track, velocity/brake
    "mode", "failsafe",
    "nearest",         # body of the smallest clearance
)


def flightlog_data(data: binlog.BinaryLogData, *, tracking_only: bool = False) -> FlightLogData:
    """The rows of a binary log (mission.binlog.read_binlog) as :func:`read_flightlog` reads the exported CSV
    (same column types)."""
    sel = np.flatnonzero(data.tracking) if tracking_only else slice(None)
    vals = data.values[sel]
    cols: dict[str, np.ndarray] = {name: vals[:, i].copy() for i, name in enumerate(data.numeric)}
    codes = data.codes[sel]
    for j, name in enumerate(data.text):
        table = data.strings[j]
        cols[name] = _column([table[c] for c in codes[:, j].tolist()])
    return FlightLogData(data.path, cols, int(vals.shape[0]), data.torn_bytes > 0)
