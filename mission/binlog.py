"""The binary flight log a mission writes while it flies (``flight.bin``), its reader, and its CSV export.

Why binary: formatting ~100 floats to text and two ``write`` calls per vehicle-tick cost the app ~70 µs of CPU
per tick; copying the preallocated float64 row into a batch and coding six short strings costs a few µs, one
``write`` per batch. The CSV files the rest of the code reads (``flight.csv`` every tick, ``log.csv`` the
tracking ticks) are exported from this file after the run, byte for byte what the row-per-tick CSV writer
(:meth:`mission.flightlog.RowLayout.encode`) produced. The format is specified in docs/flightlog.md.

File (little-endian throughout)::

    magic  b"CGFLOG1\\n"                               8 bytes
    u32    header length H
    H bytes of UTF-8 JSON: format, version, numeric, numeric_formats, text, record_bytes
    chunk*                                             until the end of the file

    chunk  = magic b"CGCK" | u8 kind | 3 zero bytes | u32 payload length | u32 CRC-32 of the payload | payload
    kind S = string definitions: (u16 text column, u32 code, u32 byte length, UTF-8 bytes)*
    kind R = rows: fixed-size records (u32 flags | u32 code per text column | padding to 8 | f64 per numeric column)

A text value is stored as a code into its column's string table; code 0 is the empty string, and a new string
gets the next code of its column, defined (kind S) in the same write as, and before, the first row using it.
Flags: bit 0 a tracking tick (the row goes to log.csv too), bit 1 the safety filter ran.

Where the bytes are written: with ``writer="thread"`` (what the app uses) a batch goes to a queue and a thread of
its own does the ``write`` and the ``fsync``, as a flight stack's logger does: a file system that stalls (an SD
card or a VM disk writing back, an ``fsync`` at close: 10-60 ms measured beside the fleet bench) then never
holds up the event loop the other vehicles' ticks run on. The thread releases the GIL in those calls. A failed
write is reported by the next :meth:`BinaryFlightLog.flush` (or :meth:`~BinaryFlightLog.close`) as the
``OSError`` it was; every batch queued after it is dropped and counted too (``lost_rows``) and the strings they
defined are taken back, so the file stays a valid log of the rows before the failure and those after it.

Crash safety: :class:`BinaryFlightLog` holds at most ``rows_per_flush - 1`` rows (the sequencer picks 0.2 s
of ticks: 10 at 50 Hz) before one ``write`` hands the batch to the kernel. A SIGKILL of the app loses only
those rows (< 0.2 s of ticks, more only if the ticks themselves ran late); the OS page cache outlives the
process. A power loss loses what the kernel had not yet written back (seconds), unless ``fsync=True``
(``[app] log_fsync``): then each batch is synced as it is written, and a power loss too loses < 0.2 s.
The reader (:func:`read_binlog`) walks the chunks: a final chunk cut short or failing its CRC (a torn write:
disk full, power loss), or zero bytes after the last chunk (a file system's zero fill after a power loss),
is dropped and counted (``torn_bytes``, ``torn_rows``); anything
else that is not a valid chunk raises :class:`FlightLogFormatError` naming the byte offset and the field.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import queue
import re
import struct
import sys
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generator, Iterator, Sequence

import numpy as np

from mission.csvformat import RowFormatter

FLIGHT_BIN_NAME = "flight.bin"
MAGIC = b"CGFLOG1\n"
FORMAT = "coneguard.flightlog"
FLIGHT_LOG_NAME = "flight.csv"  # the export: every tick of the flight (all phases)
TRACK_LOG_NAME = "log.csv"  # the export's tracking-phase ticks: the file mission.plots / coneguard simulate read
VERSION = 1
CHUNK_MAGIC = b"CGCK"
KIND_STRINGS, KIND_ROWS = ord("S"), ord("R")
FLAG_TRACKING, FLAG_FILTERED = 1, 2
#: How much of the flight a crash of the app may lose: the app writes a batch every FLUSH_S of ticks. One
#: write per 0.2 s (~7 KB into the page cache) costs ~4 us per vehicle-tick in the 10-vehicle fleet bench.
FLUSH_S = 0.2

_CHUNK = struct.Struct("<4sB3xII")  # magic, kind, payload length, crc32
_STRING = struct.Struct("<HII")  # column, code, byte length
_U32 = struct.Struct("<I")
MAX_HEADER_BYTES = 1 << 20
MAX_CHUNK_BYTES = 1 << 30
#: Strings a column's writer table keeps before it forgets them (a string seen again then gets a new code):
#: bounds the writer's memory whatever text an autopilot reports, at no cost to the log (codes never repeat).
MAX_TABLE = 4096
#: Batches the background writer may hold before a new one is dropped (and counted): 200 s of a 0.2 s flush
#: cadence, ~1.6 MB for a 100-column vehicle; a disk that stalls longer loses the rows, not the app's memory.
MAX_QUEUED_BATCHES = 1000
#: The numeric formats an export accepts from a file's header (a header is input like any other).
_FORMAT_RE = re.compile(r"%\.\d{1,2}[fge]\Z")


class FlightLogFormatError(ValueError):
    """A binary flight log that is not one: ``offset`` is the byte where the problem is, ``field`` what is wrong."""

    def __init__(self, path: str | Path, offset: int, field_name: str, problem: str) -> None:
        self.path, self.offset, self.field = Path(path), offset, field_name
        super().__init__(f"{path}: byte {offset}: {field_name}: {problem}")


def record_dtype(n_numeric: int, n_text: int) -> np.dtype:
    """One row record: flags, a code per text column, padding to 8 bytes, the float64 row."""
    head = 4 + 4 * n_text
    pad = (-head) % 8
    fields: list[tuple[Any, ...]] = [("flags", "<u4"), ("codes", "<u4", (n_text,))]
    if pad:
        fields.append(("pad", "V%d" % pad))
    fields.append(("values", "<f8", (n_numeric,)))
    return np.dtype(fields)


def _chunk(kind: int, payload: bytes | memoryview) -> bytes:
    return _CHUNK.pack(CHUNK_MAGIC, kind, len(payload), zlib.crc32(payload))


class BinaryFlightLog:
    """Append-only writer of ``flight.bin`` for rows of a :class:`mission.flightlog.RowLayout`.

    :meth:`append` adds the record to a batch (a bytearray: the record head, then the float64 row's bytes);
    every ``rows_per_flush`` rows one ``write`` puts the batch, preceded by the definitions of the strings it
    introduced, into the file. :meth:`close` flushes, syncs and closes. The caller picks ``rows_per_flush``
    for its tick rate (the sequencer: 0.2 s of ticks). ``writer``: ``"inline"`` writes in :meth:`flush` itself (a
    failed write raises there, its batch cut off again); ``"thread"`` hands the batch to a writer thread (module
    doc: where the bytes are written).
    """

    def __init__(self, path: str | Path, layout: Any, *, rows_per_flush: int = 10, fsync: bool = False,
                 writer: str = "inline") -> None:
        if writer not in ("inline", "thread"):
            raise ValueError(f"writer {writer!r}: expected 'inline' or 'thread'")
        if sys.byteorder != "little":
            raise ValueError("the binary flight log stores the row buffer's bytes: little-endian machines only")
        self.path = Path(path)
        self.layout = layout
        self.numeric, self.text = tuple(layout.numeric), tuple(layout.text)
        self.fsync = fsync
        self.rows = 0  # rows handed to the kernel
        self.lost_rows = 0  # rows of batches whose write failed
        self.dtype = record_dtype(len(self.numeric), len(self.text))
        self.record_bytes = self.dtype.itemsize
        head = self.record_bytes - 8 * len(self.numeric)
        self._head_struct = struct.Struct("<%dI%dx" % (1 + len(self.text), head - 4 - 4 * len(self.text)))
        self._flush_bytes = max(1, int(rows_per_flush)) * self.record_bytes
        self._batch = bytearray()
        self._tables: list[dict[Any, int]] = [{"": 0} for _ in self.text]
        self._next_code = [1] * len(self.text)
        self._strings = bytearray()
        self._pending: list[tuple[int, Any, int]] = []  # strings defined since the last write (column, text, code)
        self._last_texts: list[Any] | None = None
        self._last_flags = -1
        self._head = b""
        header = json.dumps({
            "format": FORMAT, "version": VERSION, "byteorder": "little",
            "numeric": list(self.numeric), "numeric_formats": list(layout.numeric_formats),
            "text": list(self.text), "record_bytes": self.record_bytes,
        }, separators=(",", ":")).encode("utf-8")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._size = 0
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0),
                                       0o644)
        self._write(MAGIC + _U32.pack(len(header)) + header)
        # the writer thread's side (writer="thread"): batches in order, each with its sequence number
        self._thread: threading.Thread | None = None
        self._queue: queue.SimpleQueue[tuple[int, bytes, int] | None] = queue.SimpleQueue()
        self._seq = 0  # batches queued
        self._queued: dict[int, tuple[int, list[tuple[int, Any, int]]]] = {}  # seq -> (rows, strings it defined)
        self._written_seq = 0  # the last batch in the file (the writer thread's; frozen after a failure)
        self._failure: OSError | None = None  # set by the writer thread: it drops every batch until the take-back
        self._drop_through = 0  # the writer drops the batches up to this one (those a take-back took back)
        if writer == "thread":
            self._thread = threading.Thread(target=self._writer, name=f"flightlog-{self.path.parent.name}",
                                            daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ the tick's part
    def append(self, values: np.ndarray, texts: Sequence[Any], flags: int) -> None:
        """One row: ``values`` the float64 row in layout order (C-contiguous), ``texts`` in :attr:`text` order,
        ``flags`` FLAG_*. The texts rarely change from a tick to the next: then the previous record head is
        reused (no allocation; an unchanged list compares by identity, string by string)."""
        if texts != self._last_texts or flags != self._last_flags:
            codes = [tab.get(s) for tab, s in zip(self._tables, texts)]
            if None in codes:
                codes = self._define(texts)
            self._head = self._head_struct.pack(flags, *codes)
            self._last_texts, self._last_flags = list(texts), flags
        batch = self._batch
        batch += self._head
        batch.extend(values)  # the buffer's bytes (little-endian float64 on every platform this runs on)
        if len(batch) >= self._flush_bytes:
            self.flush()

    def _define(self, texts: Sequence[Any]) -> list[int]:
        codes = []
        for j, s in enumerate(texts):
            tab = self._tables[j]
            c = tab.get(s)
            if c is None:
                if len(tab) >= MAX_TABLE:
                    tab.clear()
                    tab[""] = 0
                c = self._next_code[j]
                self._next_code[j] = c + 1
                raw = ("" if s is None else str(s)).encode("utf-8", errors="replace")
                self._strings += _STRING.pack(j, c, len(raw)) + raw
                self._pending.append((j, s, c))
                tab[s] = c
            codes.append(c)
        return codes

    def flush(self) -> None:
        """Hand the batch (and the strings it defined) to the kernel in one write (or to the writer thread); fsync
        if asked."""
        strings, batch = self._strings, self._batch
        if not batch and not strings:
            return
        self._strings, self._batch = bytearray(), bytearray()
        k, odd = divmod(len(batch), self.record_bytes)
        if odd:  # a row of another size: never let it corrupt the file
            self.lost_rows += k
            self._forget_pending()
            raise ValueError(f"flight log {self.path}: {len(batch)} bytes are not whole {self.record_bytes}-byte "
                             "rows (a row of the wrong length or dtype was appended); batch dropped")
        parts = []
        if strings:
            parts += [_chunk(KIND_STRINGS, strings), strings]
        if k:
            parts += [_chunk(KIND_ROWS, batch), batch]
        if self._thread is not None:
            self._hand_over(b"".join(parts), k)
            return
        try:
            self._write(b"".join(parts))
        except OSError:
            # (disk full, I/O error) cut a partly written chunk off again and forget the strings it defined:
            # the rows after it stay readable (their strings are defined again when they recur)
            self.lost_rows += k
            self._forget_pending()
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self._size)  # type: ignore[arg-type]
                os.lseek(self._fd, self._size, os.SEEK_SET)  # type: ignore[arg-type]
            raise
        self._pending.clear()
        self.rows += k
        if self.fsync:
            os.fsync(self._fd)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ the writer thread (writer="thread")
    def _hand_over(self, data: bytes, k: int) -> None:
        """Queue one batch for the writer thread. A failure the writer had since the last call is reported here
        (raised, after :meth:`_take_back`; this batch is dropped with the others: its strings' codes come after
        theirs)."""
        if self._failure is not None:
            self._pending_rows_lost(k)
            raise self._take_back()
        if len(self._queued) >= MAX_QUEUED_BATCHES:  # the disk has not kept up for minutes: drop the newest
            self._reap()
            if len(self._queued) >= MAX_QUEUED_BATCHES:
                self._pending_rows_lost(k)
                raise OSError(f"flight log {self.path}: {MAX_QUEUED_BATCHES} batches wait for the disk; the "
                              f"newest {k} rows were dropped")
        self._seq += 1
        self._queued[self._seq] = (k, self._pending)
        self._pending = []
        self._queue.put((self._seq, data, k))
        if len(self._queued) > 64:
            self._reap()

    def _pending_rows_lost(self, k: int) -> None:
        self.lost_rows += k
        self._forget_pending()

    def _take_back(self) -> OSError:
        """After a failed write: every batch not in the file (the failed one and those queued after it, which the
        writer drops) is taken back, newest first, so the string codes go on from where the file's stop; their
        rows are counted lost. Returns the failure."""
        failure = self._failure
        assert failure is not None
        self._reap()  # what is in the file stays (the writer's count is frozen until the failure is cleared)
        self._drop_through = self._seq  # before the failure is cleared: the writer drops all of these
        for seq in sorted(self._queued, reverse=True):
            k, pending = self._queued.pop(seq)
            self.lost_rows += k
            for j, text, code in reversed(pending):
                self._tables[j].pop(text, None)
                self._next_code[j] = code
        self._last_texts = None
        self._failure = None
        return failure

    def _reap(self) -> None:
        """Forget the batches the writer has put into the file."""
        done = self._written_seq
        for seq in [q for q in self._queued if q <= done]:
            del self._queued[seq]

    def _writer(self) -> None:
        """The writer thread: each batch in order into the file (and synced, with fsync); after a failure, every
        batch up to the caller's take-back is dropped (:meth:`_take_back`)."""
        q = self._queue
        while True:
            item = q.get()
            if item is None:
                return
            seq, data, k = item
            if self._failure is not None or seq <= self._drop_through:
                continue
            try:
                self._write(data)
                if self.fsync:
                    os.fsync(self._fd)  # type: ignore[arg-type]
            except OSError as exc:
                with contextlib.suppress(OSError):  # cut a partly written chunk off again
                    os.ftruncate(self._fd, self._size)  # type: ignore[arg-type]
                    os.lseek(self._fd, self._size, os.SEEK_SET)  # type: ignore[arg-type]
                self._failure = exc
                continue
            self.rows += k
            self._written_seq = seq

    def _forget_pending(self) -> None:
        """The strings defined since the last write never reached the file: take their codes back."""
        for j, text, code in reversed(self._pending):
            self._tables[j].pop(text, None)
            self._next_code[j] = code
        self._pending.clear()
        self._last_texts = None

    def _write(self, data: bytes) -> None:
        if self._fd is None:
            raise ValueError(f"flight log {self.path} is closed")
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        self._size += len(data)  # whole chunks in the file

    def close(self) -> None:
        """Flush, sync (a clean close is durable) and close; idempotent. With the writer thread: waits for it
        (every queued batch written), and raises a failure it had in the last batches after closing."""
        if self._fd is None:
            return
        try:
            self.flush()
        finally:
            late: OSError | None = None
            if self._thread is not None:
                self._queue.put(None)
                self._thread.join()
                self._thread = None
                self._reap()
                if self._failure is not None:
                    late = self._take_back()
            try:
                os.fsync(self._fd)
            except OSError:
                pass
            os.close(self._fd)
            self._fd = None
            if late is not None:
                raise late

    @property
    def failed_write(self) -> OSError | None:
        """The writer thread's failed write that the next flush (or close) will report; None if there is none."""
        return self._failure

    @property
    def closed(self) -> bool:
        return self._fd is None

    def __enter__(self) -> "BinaryFlightLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------- reading


@dataclass
class BinaryLogData:
    """A binary flight log read back: the rows as arrays, the text columns decoded."""

    path: Path
    numeric: tuple[str, ...]
    numeric_formats: tuple[str, ...]
    text: tuple[str, ...]
    values: np.ndarray  # (rows, numeric) float64
    codes: np.ndarray  # (rows, text) uint32
    flags: np.ndarray  # (rows,) uint32
    strings: list[list[str]]  # per text column: code -> string
    torn_bytes: int = 0  # bytes after the last valid chunk (a torn final write), dropped
    torn_rows: int = 0  # whole rows those bytes claimed (rows the crash cut off)
    header: dict[str, Any] = field(default_factory=dict)

    @property
    def rows(self) -> int:
        return int(self.values.shape[0])

    @property
    def columns(self) -> tuple[str, ...]:
        return self.numeric + self.text

    @property
    def tracking(self) -> np.ndarray:
        return (self.flags & FLAG_TRACKING) != 0


def _read_header(path: Path, raw: memoryview) -> tuple[dict[str, Any], int]:
    if len(raw) < len(MAGIC) + 4:
        if bytes(raw) != MAGIC[: len(raw)]:
            raise FlightLogFormatError(path, 0, "magic", f"not a coneguard binary flight log (expected {MAGIC!r})")
        raise FlightLogFormatError(path, len(raw), "header", f"file ends after {len(raw)} bytes, inside the header")
    if bytes(raw[:8]) != MAGIC:
        raise FlightLogFormatError(path, 0, "magic", f"{bytes(raw[:8])!r} is not {MAGIC!r}: not a coneguard binary "
                                   "flight log (or another version)")
    (h,) = _U32.unpack_from(raw, 8)
    if h > MAX_HEADER_BYTES:
        raise FlightLogFormatError(path, 8, "header length", f"{h} bytes is more than {MAX_HEADER_BYTES}")
    if len(raw) < 12 + h:
        raise FlightLogFormatError(path, len(raw), "header", f"file ends inside the {h}-byte header")
    try:
        header = json.loads(bytes(raw[12:12 + h]).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise FlightLogFormatError(path, 12, "header", f"not UTF-8 JSON ({exc})") from None

    def bad(name: str, problem: str) -> FlightLogFormatError:
        return FlightLogFormatError(path, 12, f"header.{name}", problem)

    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise bad("format", f"expected {FORMAT!r}")
    if header.get("version") != VERSION:
        raise bad("version", f"{header.get('version')!r}: this reader knows version {VERSION}")
    for name in ("numeric", "text", "numeric_formats"):
        v = header.get(name)
        if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
            raise bad(name, "expected a list of strings")
    if len(header["numeric_formats"]) != len(header["numeric"]):
        raise bad("numeric_formats", f"{len(header['numeric_formats'])} formats for {len(header['numeric'])} columns")
    for f in header["numeric_formats"]:
        if not _FORMAT_RE.match(f):
            raise bad("numeric_formats", f"{f!r} is not a %.<digits>[fge] format")
    if len(header["text"]) > 0xFFFF:
        raise bad("text", "more than 65535 text columns")
    expected = record_dtype(len(header["numeric"]), len(header["text"])).itemsize
    if header.get("record_bytes") != expected:
        raise bad("record_bytes", f"{header.get('record_bytes')!r}, but the columns make {expected}-byte records")
    return header, 12 + h


def read_binlog(path: str | Path) -> BinaryLogData:
    """Read ``flight.bin`` (a directory: the one in it). A torn tail is dropped and counted; anything else
    malformed raises :class:`FlightLogFormatError` (offset and field in the message)."""
    steps = read_steps(path)
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


def read_steps(path: str | Path, chunks_per_step: int = 100) -> Generator[None, None, BinaryLogData]:
    """:func:`read_binlog` as a generator that yields every ``chunks_per_step`` chunks (~1000 rows) and returns
    the data (the file read and the final concatenation are one piece each: ~1 ms per 10 000 rows)."""
    path = Path(path)
    if path.is_dir():
        path = path / FLIGHT_BIN_NAME
    raw = memoryview(path.read_bytes())
    header, off = _read_header(path, raw)
    numeric, text = tuple(header["numeric"]), tuple(header["text"])
    dtype = record_dtype(len(numeric), len(text))
    rb = dtype.itemsize
    strings: list[list[str]] = [[""] for _ in text]
    blocks: list[np.ndarray] = []
    block_at: list[int] = []  # each row block's offset in the file
    defined: list[list[int]] = []  # per row block, the strings each text column had defined before it
    end = len(raw)
    torn_bytes = torn_rows = 0
    while off < end:
        rest = end - off
        if rest < _CHUNK.size or bytes(raw[off:off + 4]) != CHUNK_MAGIC:
            m = min(rest, 4)
            cut_head = rest < _CHUNK.size and bytes(raw[off:off + m]) == CHUNK_MAGIC[:m]
            if cut_head or not any(raw[off:]):  # a chunk head cut short, or zero fill after a power loss: torn
                torn_bytes = rest
                break
            raise FlightLogFormatError(path, off, "chunk magic", f"{bytes(raw[off:off + 4])!r} is not {CHUNK_MAGIC!r}")
        _, kind, n, crc = _CHUNK.unpack_from(raw, off)
        body = off + _CHUNK.size
        if kind not in (KIND_STRINGS, KIND_ROWS):
            raise FlightLogFormatError(path, off + 4, "chunk kind", f"{kind} is neither 'S' nor 'R'")
        if n > MAX_CHUNK_BYTES:
            raise FlightLogFormatError(path, off + 8, "chunk length", f"{n} bytes is more than {MAX_CHUNK_BYTES}")
        if kind == KIND_ROWS and n % rb:
            raise FlightLogFormatError(path, off + 8, "chunk length", f"{n} is not a multiple of the {rb}-byte record")
        if body + n > end:  # the final write was cut short
            torn_bytes, torn_rows = rest, (n // rb if kind == KIND_ROWS else 0)
            break
        payload = raw[body:body + n]
        if zlib.crc32(payload) != crc:
            if body + n == end:  # the last chunk: a torn write (power loss) is dropped
                torn_bytes, torn_rows = rest, (n // rb if kind == KIND_ROWS else 0)
                break
            raise FlightLogFormatError(path, off + 12, "chunk crc", f"CRC-32 mismatch over the {n}-byte payload at "
                                       f"byte {body}")
        if kind == KIND_STRINGS:
            _read_strings(path, payload, body, strings)
        else:
            blocks.append(np.frombuffer(payload, dtype=dtype))
            block_at.append(body)
            defined.append([len(t) for t in strings])  # the codes this block may use: those defined before it
        off = body + n
        if len(blocks) % chunks_per_step == 0 and kind == KIND_ROWS:
            yield
    recs = np.concatenate(blocks) if blocks else np.zeros(0, dtype)
    codes = np.ascontiguousarray(recs["codes"]).reshape(len(recs), len(text))
    _check_codes(path, codes, blocks, block_at, defined, text, rb)
    return BinaryLogData(path, numeric, tuple(header["numeric_formats"]), text,
                         np.ascontiguousarray(recs["values"]).reshape(len(recs), len(numeric)), codes,
                         np.ascontiguousarray(recs["flags"]), strings, torn_bytes, torn_rows, header)


def _check_codes(path: Path, codes: np.ndarray, blocks: list[np.ndarray], block_at: list[int],
                 defined: list[list[int]], text: tuple[str, ...], rb: int) -> None:
    """Every row's text codes were defined before its chunk (one comparison over all rows; the first that is
    not is refused by its byte offset)."""
    if not codes.size:
        return
    sizes = [len(b) for b in blocks]
    limit = np.repeat(np.asarray(defined, np.int64).reshape(len(blocks), len(text)), sizes, axis=0)
    bad = codes >= limit
    if not bad.any():
        return
    row, j = (int(k) for k in np.argwhere(bad)[0])
    starts = np.cumsum([0] + sizes)
    b = int(np.searchsorted(starts, row, side="right")) - 1
    raise FlightLogFormatError(path, block_at[b] + (row - int(starts[b])) * rb + 4 + 4 * j, f"row code of {text[j]!r}",
                               f"{int(codes[row, j])} is not defined (the column has {int(limit[row, j])} strings)")


def _read_strings(path: Path, payload: memoryview, base: int, strings: list[list[str]]) -> None:
    pos, n = 0, len(payload)
    while pos < n:
        if n - pos < _STRING.size:
            raise FlightLogFormatError(path, base + pos, "string entry", "cut short inside its 10-byte head")
        col, code, length = _STRING.unpack_from(payload, pos)
        if col >= len(strings):
            raise FlightLogFormatError(path, base + pos, "string column", f"{col} (the log has {len(strings)} text "
                                       "columns)")
        if code != len(strings[col]):
            raise FlightLogFormatError(path, base + pos + 2, "string code", f"{code}, expected {len(strings[col])} "
                                       "(codes are defined in order)")
        start = pos + _STRING.size
        if start + length > n:
            raise FlightLogFormatError(path, base + pos + 6, "string length", f"{length} runs past the chunk")
        try:
            strings[col].append(bytes(payload[start:start + length]).decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise FlightLogFormatError(path, base + start + exc.start, "string bytes", "not UTF-8") from None
        pos = start + length


# ---------------------------------------------------------------------- CSV export


def _csv_text(s: str) -> str:
    if "," in s or '"' in s or "\n" in s or "\r" in s:
        return '"' + s.replace('"', '""') + '"'  # CSV quoting (RFC 4180), as RowLayout.encode
    return s


def csv_lines(data: BinaryLogData, start: int = 0, stop: int | None = None) -> Iterator[tuple[bytes, bool]]:
    """The CSV line of each row in [start, stop) (what RowLayout.encode wrote for it) and whether it is a
    tracking row: one ``%`` per row, the reference the compiled export (:func:`csv_block`) is tested against."""
    fmt = ",".join([*data.numeric_formats, *["%s"] * len(data.text)]) + "\n"
    quoted = [[_csv_text(s) for s in table] for table in data.strings]
    stop = data.rows if stop is None else stop
    vals = data.values[start:stop].tolist()
    codes = data.codes[start:stop].tolist()
    track = data.tracking[start:stop].tolist()
    for row, cs, tr in zip(vals, codes, track):
        yield (fmt % (*row, *[q[c] for q, c in zip(quoted, cs)])).encode("utf-8"), tr


def row_formatter(data: BinaryLogData) -> RowFormatter:
    """The compiled formatter of this log's rows (mission.csvformat), its text tables CSV-quoted."""
    return RowFormatter(data.numeric_formats, [[_csv_text(s).encode("utf-8") for s in t] for t in data.strings])


def csv_block(data: BinaryLogData, formatter: RowFormatter, start: int, stop: int) -> tuple[bytes, bytes]:
    """The CSV text of the rows in [start, stop): all of them (flight.csv) and the tracking ones (log.csv),
    byte for byte what :func:`csv_lines` gives."""
    text, ends = formatter.lines(data.values[start:stop], data.codes[start:stop])
    tracking = data.tracking[start:stop]
    if tracking.all():
        return text, text
    starts = np.concatenate(([0], ends[:-1]))
    # contiguous runs of tracking rows, each one slice of the text
    edges = np.flatnonzero(np.diff(np.concatenate(([False], tracking, [False])).astype(np.int8)))
    view = memoryview(text)
    tracked = b"".join(view[starts[a]:ends[b - 1]] for a, b in zip(edges[0::2].tolist(), edges[1::2].tolist()))
    return text, tracked


def csv_header(columns: Sequence[str]) -> bytes:
    """The header line of the CSV logs (as mission.flightlog.FlightLog writes it)."""
    return (",".join(_csv_text(str(c)) for c in columns) + "\n").encode("utf-8")


@dataclass
class ExportResult:
    source: Path
    flight_csv: Path
    track_csv: Path | None
    rows: int
    track_rows: int
    torn_bytes: int
    torn_rows: int
    cpu_s: float = 0.0  # this thread's CPU time for the export (read + format + write)
    longest_slice_s: float = 0.0  # finish_async: the longest the export held the event loop at once
    #: the rows the export read (the mission app computes the metrics from them, instead of reading the file
    #: a second time, then drops them)
    data: BinaryLogData | None = field(default=None, repr=False)


def export_csv(source: str | Path, flight_csv: str | Path | None = None, track_csv: str | Path | None = None,
               *, batch_rows: int = 2000) -> ExportResult:
    """``flight.bin`` -> ``flight.csv`` (every row) and ``log.csv`` (the tracking rows), next to the source unless
    given; each written to a temporary file and renamed, so a reader never sees half an export."""
    steps = export_steps(source, flight_csv, track_csv, batch_rows=batch_rows)
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


def export_steps(source: str | Path, flight_csv: str | Path | None = None, track_csv: str | Path | None = None,
                 *, batch_rows: int = 50) -> Generator[None, None, ExportResult]:
    """:func:`export_csv` as a generator: it yields after every ``batch_rows`` rows (so an event loop can run
    other vehicles' ticks between them) and returns the :class:`ExportResult`. Closing it early removes the
    temporary files; the CSVs are then not replaced."""
    data = yield from read_steps(source)
    out_dir = data.path.parent
    flight = Path(flight_csv) if flight_csv is not None else out_dir / FLIGHT_LOG_NAME
    track = Path(track_csv) if track_csv is not None else out_dir / TRACK_LOG_NAME
    head = csv_header(data.columns)
    tmp_f, tmp_t = flight.with_name(flight.name + ".tmp"), track.with_name(track.name + ".tmp")
    n_track = int(np.count_nonzero(data.tracking))
    formatter = row_formatter(data)
    try:
        with open(tmp_f, "wb") as ff, open(tmp_t, "wb") as ft:
            ff.write(head)
            ft.write(head)
            for a in range(0, data.rows, batch_rows):
                every, tracked = csv_block(data, formatter, a, min(a + batch_rows, data.rows))
                ff.write(every)
                ft.write(tracked)
                yield
        os.replace(tmp_f, flight)
        os.replace(tmp_t, track)
    finally:
        for t in (tmp_f, tmp_t):
            if t.exists():
                t.unlink()
    return ExportResult(data.path, flight, track, data.rows, n_track, data.torn_bytes, data.torn_rows, data=data)


async def close_off_loop(log: BinaryFlightLog) -> None:
    """``log.close()`` in a thread of its own (mission.runctl.run_off_loop): its last write, the writer thread's
    join and the ``fsync`` take the file system's time (tens of ms on a VM disk or an SD card), and the other
    vehicles' ticks keep running on the loop meanwhile. Cancelled, it still waits for the close."""
    from mission.runctl import run_off_loop

    await run_off_loop(log.close, name=f"flightlog-close-{log.path.parent.name}")


async def finish_async(log: BinaryFlightLog | None, *, batch_rows: int = 25,
                       export: bool = True) -> tuple[ExportResult | None, str]:
    """End of a run (normal, Ctrl-C or failure): close the binary log (off the loop: :func:`close_off_loop`) and,
    with ``export``, export its CSVs (``export=False``: close only; what the mission app's runners do, the app
    exports every vehicle's CSVs once none flies: :func:`export_logs`). The export runs on the event loop and
    gives it back every
    ``batch_rows`` rows (~0.2 ms of formatting, mission.csvformat; the first slice reads the file: ~2.5 us a
    row), so a tick is held up by at most that (plus preemption on a loaded machine). Cancelled
    meanwhile, it finishes the export at once (the CSVs are written whatever happens) and re-raises."""
    if log is None:
        return None, ""
    closed = ""
    try:
        await close_off_loop(log)
    except asyncio.CancelledError:  # closed all the same (close_off_loop waited for it): export at once
        with contextlib.suppress(OSError, ValueError):
            export_csv(log.path)
        raise
    except (OSError, ValueError) as exc:  # rows were lost (counted); the file holds the others: export them
        closed = f"flight log {log.path}: {type(exc).__name__}: {exc}"
    if not export:
        return None, closed
    try:
        steps = export_steps(log.path, batch_rows=batch_rows)
    except (OSError, ValueError) as exc:
        return None, closed or f"flight log {log.path}: {type(exc).__name__}: {exc}"
    cpu = longest = 0.0  # summed over the slices only (the thread runs the other vehicles between them)
    try:
        while True:
            t0, c0 = time.perf_counter(), time.thread_time()
            try:
                next(steps)
                finished = None
            except StopIteration as done:
                finished = done.value
            cpu += time.thread_time() - c0
            longest = max(longest, time.perf_counter() - t0)
            if finished is not None:
                finished.cpu_s, finished.longest_slice_s = cpu, longest
                return finished, closed
            try:
                await asyncio.sleep(0)
            except asyncio.CancelledError:
                for _ in steps:
                    pass
                raise
    except (OSError, ValueError) as exc:
        return None, f"flight log export of {log.path}: {type(exc).__name__}: {exc}"


def export_logs(paths: Sequence[Path]) -> dict[Path, tuple[ExportResult | None, str]]:
    """:func:`export_csv` of each ``flight.bin`` (the mission app's, at the end of a mission: once no vehicle flies,
    so no tick waits for the formatting: mission.csvformat, ~6-8 us a row of ~90 columns); per path the result and "" or the problem (the file
    could not be read or written: the run's other files are still written)."""
    out: dict[Path, tuple[ExportResult | None, str]] = {}
    for path in paths:
        try:
            out[path] = (export_csv(path), "")
        except (OSError, ValueError) as exc:
            out[path] = (None, f"flight log export of {path}: {type(exc).__name__}: {exc}")
    return out


# ---------------------------------------------------------------------- `coneguard log`


def find_logs(target: Path) -> list[Path]:
    """``flight.bin`` files of a file path, a vehicle's run directory, or a mission's (one per ``<vehicle>/``)."""
    if target.is_file():
        return [target]
    found = [target / FLIGHT_BIN_NAME] if (target / FLIGHT_BIN_NAME).is_file() else []
    found += sorted(p for p in target.glob(f"*/{FLIGHT_BIN_NAME}") if p.is_file())
    return found


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="log_command", required=True, metavar="ACTION")
    exp = sub.add_parser("export", help="write flight.csv and log.csv from each flight.bin of a run directory",
                         description="write flight.csv and log.csv from each flight.bin of a run directory (a "
                                     "crashed run has only flight.bin)")
    exp.add_argument("target", type=Path, help="run directory, vehicle directory or flight.bin")
    info = sub.add_parser("info", help="check each flight.bin of a run directory: rows, columns, torn tail",
                          description="check each flight.bin of a run directory: rows, columns, torn tail")
    info.add_argument("target", type=Path, help="run directory, vehicle directory or flight.bin")


def run(args: argparse.Namespace) -> int:
    logs = find_logs(args.target)
    if not logs:
        print(f"coneguard log: {args.target}: no {FLIGHT_BIN_NAME} (nor <vehicle>/{FLIGHT_BIN_NAME})", file=sys.stderr)
        return 2
    status = 0
    for p in logs:
        try:
            if args.log_command == "export":
                r = export_csv(p)
                what = f"{r.rows} rows -> {r.flight_csv.name}, {r.track_rows} tracking rows -> {r.track_csv.name}"
            else:
                d = read_binlog(p)
                what = (f"{d.rows} rows ({int(d.tracking.sum())} tracking), {len(d.numeric)} numeric + "
                        f"{len(d.text)} text columns, {d.values.shape[0] * d.header['record_bytes']} bytes of rows")
                r = d  # type: ignore[assignment]
            torn = f"; torn tail dropped: {r.torn_bytes} bytes ({r.torn_rows} rows cut off)" if r.torn_bytes else ""
            print(f"{p}: {what}{torn}")
        except (FlightLogFormatError, OSError) as exc:
            print(f"coneguard log {args.log_command}: error: {exc}", file=sys.stderr)
            status = 2
    return status
