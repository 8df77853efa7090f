"""The binary flight log (mission.binlog): byte-exact CSV export, crash survival, malformed input refused by offset."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mission import binlog  # noqa: E402
from mission.binlog import BinaryFlightLog, FlightLogFormatError, export_csv, read_binlog  # noqa: E402
from mission.flightlog import FlightLog, read_flightlog, vehicle_layout  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TEXTS = ["", "solved", "fallback_brake", "track", "accel/track", "OFFBOARD", "brake:link_lost, hold",
         'say "hi"', "two\nlines", "créneau ✓", "takeover:POSCTL", "b0"]


def _records(layout, n: int, seed: int = 3):
    """Rows as the tick fills them: clocks, NaN/inf/-0.0, huge and tiny values, CSV-hostile and unicode text."""
    rng = np.random.default_rng(seed)
    specials = np.array([np.nan, np.inf, -np.inf, -0.0, 0.0, 1e300, -1e-300, 5e-324, 123456789.123456789, 1.0])
    t = layout.index("t_mono_s")
    for k in range(n):
        v = rng.standard_normal(len(layout.numeric)) * 10.0 ** rng.integers(-8, 9, len(layout.numeric))
        mask = rng.random(v.size) < 0.2
        v[mask] = rng.choice(specials, int(mask.sum()))
        v[t] = 12345.678901 + 0.02 * k
        texts = [TEXTS[i] for i in rng.integers(0, len(TEXTS), len(layout.text))]
        if k % 7 == 0:
            texts[4] = f"send_error:E{k}"  # strings that keep appearing
        yield v, texts, k % 3 != 0, k % 5 != 0


def _write_both(tmp_path: Path, layout, records) -> tuple[Path, Path, Path]:
    """The same rows through the CSV writer the app used (RowLayout.encode, both files) and through flight.bin."""
    ref_flight, ref_track = tmp_path / "ref_flight.csv", tmp_path / "ref_log.csv"
    out = tmp_path / "run"
    with FlightLog(ref_flight, layout.columns) as f, FlightLog(ref_track, layout.columns) as t, \
            BinaryFlightLog(out / binlog.FLIGHT_BIN_NAME, layout, rows_per_flush=7) as b:
        for v, texts, tracking, filtered in records:
            line = layout.encode(v, texts)
            f.write_line(line)
            if tracking:
                t.write_line(line)
            b.append(v, texts, (binlog.FLAG_TRACKING if tracking else 0) | (binlog.FLAG_FILTERED if filtered else 0))
    return ref_flight, ref_track, out


def test_export_is_byte_exact_with_the_row_per_tick_csv(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(binlog, "MAX_TABLE", 5)  # the writer forgets strings: codes must still resolve
    layout = vehicle_layout(("x", "y", "psi", "v"), ["post", "ped"])
    ref_flight, ref_track, out = _write_both(tmp_path, layout, _records(layout, 700))
    r = export_csv(out / binlog.FLIGHT_BIN_NAME, batch_rows=64)
    assert (r.rows, r.torn_bytes) == (700, 0) and r.track_rows == sum(k % 3 != 0 for k in range(700))
    assert (out / "flight.csv").read_bytes() == ref_flight.read_bytes()
    assert (out / "log.csv").read_bytes() == ref_track.read_bytes()
    # and the reader gives what reading the CSV gives (same columns, same types; full precision, not 9 digits)
    a, b = read_flightlog(out / binlog.FLIGHT_BIN_NAME), read_flightlog(out / "flight.csv")
    assert list(a.columns) == list(b.columns) and a.rows == b.rows == 700
    for name in a.columns:
        x, y = a[name], b[name]
        if x.dtype.kind == "f":
            clock = name in layout.numeric and layout.numeric_formats[layout.index(name)] == "%.6f"
            np.testing.assert_allclose(x, y, rtol=6e-9, atol=5.1e-7 if clock else 1e-300, err_msg=name)
        else:
            assert x.tolist() == y.tolist(), name


def test_an_empty_log_exports_the_header(tmp_path: Path) -> None:
    layout = vehicle_layout(("x", "y"), [])
    BinaryFlightLog(tmp_path / "flight.bin", layout).close()
    export_csv(tmp_path / "flight.bin")
    with FlightLog(tmp_path / "ref.csv", layout.columns):
        pass
    assert (tmp_path / "flight.csv").read_bytes() == (tmp_path / "ref.csv").read_bytes()
    assert read_flightlog(tmp_path).rows == 0


def test_every_truncation_reads_back_the_rows_before_it(tmp_path: Path) -> None:
    """A file cut at any byte (a torn final write) reads back every whole chunk before the cut, never raises."""
    layout = vehicle_layout(("x", "y"), ["post"])
    _, _, out = _write_both(tmp_path, layout, _records(layout, 40))
    full = (out / "flight.bin").read_bytes()
    whole = read_binlog(out / "flight.bin")
    cut = tmp_path / "cut.bin"
    header_end = 12 + int.from_bytes(full[8:12], "little")
    seen_rows = set()
    for n in [*range(header_end, len(full), 7), len(full) - 1, len(full)]:
        cut.write_bytes(full[:n])
        d = read_binlog(cut)
        assert d.rows <= whole.rows
        if n == len(full):
            assert d.rows == whole.rows and d.torn_bytes == 0
        np.testing.assert_array_equal(d.values, whole.values[: d.rows])
        assert d.rows + d.torn_rows <= whole.rows
        seen_rows.add(d.rows)
    assert len(seen_rows) > 4  # rows appear chunk by chunk as the cut moves on
    # zero fill after the last chunk (a power loss on some file systems) is a torn tail too
    cut.write_bytes(full + bytes(4096))
    d = read_binlog(cut)
    assert d.rows == whole.rows and d.torn_bytes == 4096
    # a cut inside the header is an error that says so
    cut.write_bytes(full[: header_end - 5])
    with pytest.raises(FlightLogFormatError, match=r"byte \d+: header"):
        read_binlog(cut)


@pytest.mark.parametrize("where, field", [
    ("magic", "magic"), ("json", "header"), ("chunk_magic", "chunk magic"), ("crc", "chunk crc"),
    ("kind", "chunk kind"), ("length", "chunk length"), ("code", "row code"), ("code_later", "row code"),
])
def test_malformed_logs_are_refused_naming_the_byte_and_field(tmp_path: Path, where: str, field: str) -> None:
    layout = vehicle_layout(("x", "y"), ["post"])
    _, _, out = _write_both(tmp_path, layout, _records(layout, 30))
    raw = bytearray((out / "flight.bin").read_bytes())
    h_end = 12 + int.from_bytes(raw[8:12], "little")
    first = h_end  # the first chunk (strings), then rows
    n_first = int.from_bytes(raw[first + 8:first + 12], "little")
    second = first + 16 + n_first  # a rows chunk, not the last one
    rb = read_binlog(out / "flight.bin").header["record_bytes"]
    if where == "magic":
        raw[0:4] = b"RIFF"
    elif where == "json":
        raw[12] = ord("[")
    elif where == "chunk_magic":
        raw[second:second + 4] = b"XXXX"
    elif where == "crc":
        raw[second + 16 + 20] ^= 0xFF
    elif where == "kind":
        raw[second + 4] = ord("Q")
    elif where == "length":
        raw[second + 8:second + 12] = (rb * 3 + 1).to_bytes(4, "little")
    elif where in ("code", "code_later"):
        # a row code no string defines (or one defined only in a later chunk), with a CRC that matches (a writer
        # bug, not a torn write): text column 4 of the chunk's first row
        import zlib

        n = int.from_bytes(raw[second + 8:second + 12], "little")
        code = 10_000 if where == "code" else len(read_binlog(out / "flight.bin").strings[4]) - 1
        at = second + 16 + 4 + 4 * 4
        raw[at:at + 4] = code.to_bytes(4, "little")
        raw[second + 12:second + 16] = zlib.crc32(bytes(raw[second + 16:second + 16 + n])).to_bytes(4, "little")
    bad = tmp_path / "bad.bin"
    bad.write_bytes(bytes(raw))
    with pytest.raises(FlightLogFormatError, match=rf"byte \d+: {field}") as info:
        read_binlog(bad)
    assert info.value.offset >= 0
    if where.startswith("code"):
        assert info.value.offset == second + 16 + 4 + 4 * 4, info.value
    # the CLI says the same in one line, exit 2, no traceback
    p = subprocess.run([sys.executable, "-m", "mission.cli", "log", "export", str(bad)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr and f"byte {info.value.offset}: {field}" in p.stderr


def test_cli_exports_a_run_directory(tmp_path: Path) -> None:
    layout = vehicle_layout(("x", "y"), ["post"])
    ref_flight, ref_track, out = _write_both(tmp_path, layout, _records(layout, 50))
    mission_dir = tmp_path / "mission"
    (mission_dir / "quad").mkdir(parents=True)
    os.replace(out / "flight.bin", mission_dir / "quad" / "flight.bin")
    p = subprocess.run([sys.executable, "-m", "mission.cli", "log", "export", str(mission_dir)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "50 rows" in p.stdout
    assert (mission_dir / "quad" / "flight.csv").read_bytes() == ref_flight.read_bytes()
    assert (mission_dir / "quad" / "log.csv").read_bytes() == ref_track.read_bytes()
    p = subprocess.run([sys.executable, "-m", "mission.cli", "log", "info", str(tmp_path / "nothing")], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "no flight.bin" in p.stderr


@pytest.mark.parametrize("writer", ["inline", "thread"])
def test_binary_log_is_readable_after_sigkill(tmp_path: Path, writer: str) -> None:
    """A writer killed with SIGKILL mid-stream: every flushed row readable, in order, at most a batch lost (with
    the writer thread: what it had written; a chunk it was writing is a torn tail, dropped)."""
    p = tmp_path / "flight.bin"
    child = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(REPO)!r})
        import numpy as np
        from mission.binlog import BinaryFlightLog
        from mission.flightlog import vehicle_layout
        lay = vehicle_layout(("x", "y"), ["post"])
        import time
        log = BinaryFlightLog({str(p)!r}, lay, rows_per_flush=10, writer={writer!r})
        v = lay.buffer()
        i = 0
        while True:
            v[lay.index("tick")] = i
            v[lay.index("t_mono_s")] = i * 1e-6  # never the time bound: batches of 10
            log.append(v, ["solved", "track", "accel/track", "OFFBOARD", "x" * (i % 97), ""], 1)
            i += 1
            if {writer!r} == "thread" and i % 10 == 0:
                time.sleep(0)  # the GIL to the writer thread once a batch (the app's ticks wait between rows)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            if p.exists() and p.stat().st_size > 2_000_000:
                break
            if proc.poll() is not None:
                pytest.fail(f"writer exited early: {proc.stderr.read().decode() if proc.stderr else ''}")
            time.sleep(0.01)
        else:
            pytest.fail("writer produced too little data in 30 s")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        if proc.stderr:
            proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    data = read_flightlog(p)
    assert data.rows > 1000 and data.rows % 10 == 0  # whole batches only
    np.testing.assert_array_equal(data["tick"], np.arange(data.rows))  # no gap, no garbled row
    assert [len(s) for s in data["failsafe"][:200]] == [i % 97 for i in range(200)]


def test_the_sliced_export_finishes_when_cancelled(tmp_path: Path) -> None:
    """finish_async gives the loop back between slices; cancelled meanwhile, it still writes both CSVs whole."""
    import asyncio

    layout = vehicle_layout(("x", "y"), ["post"])
    ref_flight, ref_track, out = _write_both(tmp_path, layout, _records(layout, 300))
    log = BinaryFlightLog(out / "again.bin", layout, rows_per_flush=10)
    for v, texts, tracking, filtered in _records(layout, 300):
        log.append(v, texts, (binlog.FLAG_TRACKING if tracking else 0) | (binlog.FLAG_FILTERED if filtered else 0))
    ticks = []

    async def other_vehicle() -> None:
        while True:
            ticks.append(1)
            await asyncio.sleep(0)

    async def main() -> None:
        other = asyncio.ensure_future(other_vehicle())
        task = asyncio.ensure_future(binlog.finish_async(log, batch_rows=10))
        for _ in range(5):
            await asyncio.sleep(0)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        other.cancel()

    asyncio.run(main())
    assert len(ticks) >= 3  # the other task ran between the slices
    assert log.closed
    assert (out / "flight.csv").read_bytes() == ref_flight.read_bytes()
    assert (out / "log.csv").read_bytes() == ref_track.read_bytes()
    assert not list(out.glob("*.tmp"))


def test_a_failed_write_leaves_no_partial_chunk(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A batch whose write fails part way (a full disk) is cut off again and counted; later rows stay readable."""
    layout = vehicle_layout(("x", "y"), ["post"])
    log = BinaryFlightLog(tmp_path / "flight.bin", layout, rows_per_flush=4)
    recs = list(_records(layout, 12))
    real_write = os.write
    calls = {"n": 0}

    def flaky_write(fd: int, data) -> int:  # the second batch: half of it lands, then ENOSPC
        calls["n"] += 1
        if calls["n"] == 2:
            real_write(fd, bytes(data)[: len(data) // 2])
            raise OSError(28, "No space left on device")
        return real_write(fd, data)

    monkeypatch.setattr(binlog.os, "write", flaky_write)  # a full disk is not at hand: inject its error
    for i, (v, texts, tracking, _) in enumerate(recs):
        try:
            log.append(v, texts, int(tracking))
        except OSError:
            assert i == 7
    monkeypatch.undo()
    log.close()
    d = read_binlog(tmp_path / "flight.bin")
    assert log.lost_rows == 4 and d.rows == 8 and d.torn_bytes == 0
    expected = np.array([r[0] for k, r in enumerate(recs) if not 4 <= k < 8])
    np.testing.assert_array_equal(d.values, expected)


def _flags(tracking: bool, filtered: bool) -> int:
    return (binlog.FLAG_TRACKING if tracking else 0) | (binlog.FLAG_FILTERED if filtered else 0)


def test_the_writer_thread_writes_the_same_file_as_the_inline_writer(tmp_path: Path) -> None:
    """writer="thread" (the app's) puts the same chunks in the same order: the files are equal byte for byte."""
    layout = vehicle_layout(("x", "y"), ["post"])
    paths = {}
    for writer, fsync in (("inline", False), ("thread", False), ("thread", True)):  # fsync: [app] log_fsync
        paths[writer, fsync] = tmp_path / f"{writer}-{fsync}.bin"
        with BinaryFlightLog(paths[writer, fsync], layout, rows_per_flush=7, writer=writer, fsync=fsync) as log:
            for v, texts, tracking, filtered in _records(layout, 500):
                log.append(v, texts, _flags(tracking, filtered))
        assert log.rows == 500 and log.lost_rows == 0
    inline = paths["inline", False].read_bytes()
    assert paths["thread", False].read_bytes() == inline and paths["thread", True].read_bytes() == inline


def test_a_stalled_disk_does_not_hold_up_the_appends(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """While the writer thread is stuck in a write (a stalled file system), the tick's appends and flushes still
    return; once the disk moves again every row is in the file, in order."""
    import threading

    layout = vehicle_layout(("x", "y"), ["post"])
    released = threading.Event()
    entered = threading.Event()
    real_write = os.write
    main = threading.get_ident()

    def stalled_write(fd: int, data) -> int:
        if threading.get_ident() != main:  # the writer thread's writes wait for the disk
            entered.set()
            assert released.wait(timeout=30.0), "the test never released the disk"
        return real_write(fd, data)

    log = BinaryFlightLog(tmp_path / "flight.bin", layout, rows_per_flush=5, writer="thread")
    monkeypatch.setattr(binlog.os, "write", stalled_write)
    recs = list(_records(layout, 60))
    for v, texts, tracking, filtered in recs:
        log.append(v, texts, _flags(tracking, filtered))  # 12 batches handed over
    assert entered.wait(timeout=30.0)
    assert log.rows == 0  # nothing is in the file yet: the appends did not wait for it
    released.set()
    log.close()
    monkeypatch.undo()
    d = read_binlog(tmp_path / "flight.bin")
    assert d.rows == 60 and log.rows == 60
    np.testing.assert_array_equal(d.values, np.array([r[0] for r in recs]))


def test_a_failed_write_in_the_writer_thread_is_reported_and_the_file_stays_valid(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The writer thread's failed write (a full disk, half a chunk written) comes back as the OSError from a later
    flush; that batch and those queued behind it are counted lost and their strings' codes taken back, and the
    rows before and after read back exactly, their text included."""
    import threading

    layout = vehicle_layout(("x", "y"), ["post"])
    real_write = os.write
    calls = {"n": 0}
    failed = threading.Event()

    def flaky_write(fd: int, data) -> int:  # the writer's third batch: half of it lands, then ENOSPC
        calls["n"] += 1
        if calls["n"] == 3:
            real_write(fd, bytes(data)[: len(data) // 2])
            failed.set()
            raise OSError(28, "No space left on device")
        return real_write(fd, data)

    log = BinaryFlightLog(tmp_path / "flight.bin", layout, rows_per_flush=4, writer="thread")
    monkeypatch.setattr(binlog.os, "write", flaky_write)
    written = []
    raised = 0
    k = 0
    for v, texts, tracking, filtered in _records(layout, 80):
        texts = [*texts[:4], f"new{k}", texts[5]]  # a new string in every row: codes that must stay in order
        k += 1
        try:
            log.append(v, texts, _flags(tracking, filtered))
        except OSError as exc:
            assert exc.errno == 28
            raised += 1
        written.append((v, texts))
        if k == 12:  # the third batch is handed over: wait for the writer to fail it; the next flush reports it
            deadline = time.monotonic() + 30.0
            while log.failed_write is None and time.monotonic() < deadline:
                time.sleep(0.001)
            assert failed.is_set() and log.failed_write is not None
    log.close()
    monkeypatch.undo()
    assert raised == 1
    d = read_binlog(tmp_path / "flight.bin")
    assert d.torn_bytes == 0 and d.rows + log.lost_rows == 80 and log.lost_rows >= 8
    kept = {round(float(t), 6) for t in d.values[:, layout.index("t_mono_s")]}
    expected = [(v, t) for v, t in written if round(float(v[layout.index("t_mono_s")]), 6) in kept]
    assert len(expected) == d.rows
    np.testing.assert_array_equal(d.values, np.array([v for v, _ in expected]))
    col = layout.text.index("failsafe")
    got = [d.strings[col][c] for c in d.codes[:, col].tolist()]
    assert got == [t[col] for _, t in expected]
    assert log.lost_rows == 8  # the failed batch and the one in hand when it was reported
    np.testing.assert_array_equal(d.values[:8], np.array([v for v, _ in written[:8]]))  # the batches before it


def test_closing_a_log_leaves_the_loop_running(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """finish_async closes the log (its fsync) in a thread: another vehicle's task runs while the sync is under
    way (here the sync waits for that task, which could not run if the close held the loop)."""
    import asyncio
    import threading

    layout = vehicle_layout(("x", "y"), ["post"])
    log = BinaryFlightLog(tmp_path / "flight.bin", layout, rows_per_flush=10, writer="thread")
    for v, texts, tracking, filtered in _records(layout, 50):
        log.append(v, texts, _flags(tracking, filtered))
    other_ran = threading.Event()
    real_fsync = os.fsync
    waited = {}

    def slow_fsync(fd: int) -> None:
        waited["ok"] = other_ran.wait(timeout=10.0)
        real_fsync(fd)

    monkeypatch.setattr(binlog.os, "fsync", slow_fsync)

    async def other_vehicle() -> None:
        await asyncio.sleep(0.01)
        other_ran.set()

    async def main():
        other = asyncio.ensure_future(other_vehicle())
        result = await binlog.finish_async(log)
        await other
        return result

    result, problem = asyncio.run(main())
    assert waited == {"ok": True} and problem == "" and result is not None and result.rows == 50
    assert log.closed and (tmp_path / "flight.csv").is_file()
