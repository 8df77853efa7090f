"""The flight log: round trip, strict columns, and readability after a SIGKILL of the writer."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from mission.flightlog import FlightLog, RowLayout, columns_for, read_flightlog, vehicle_layout, write_meta


def test_round_trip_types(tmp_path: Path) -> None:
    cols = ["tick", "t_s", "mode", "armed", "min_h", "note"]
    with FlightLog(tmp_path / "f.csv", cols) as log:
        log.write({"tick": 0, "t_s": 0.125, "mode": "OFFBOARD", "armed": True, "min_h": math.inf, "note": "a,b"})
        log.write({"tick": 1, "t_s": math.nan, "mode": "HOLD", "armed": False})  # missing keys -> empty
    data = read_flightlog(tmp_path / "f.csv")
    assert data.rows == 2 and not data.truncated_tail
    np.testing.assert_array_equal(data["tick"], [0, 1])
    assert data["t_s"][0] == 0.125 and math.isnan(data["t_s"][1])
    assert list(data["mode"]) == ["OFFBOARD", "HOLD"]
    np.testing.assert_array_equal(data["armed"], [1.0, 0.0])
    assert data["min_h"][0] == math.inf and math.isnan(data["min_h"][1])
    assert data["note"][0] == "a,b"  # CSV quoting survives


def test_unknown_key_and_duplicate_columns_raise(tmp_path: Path) -> None:
    with FlightLog(tmp_path / "f.csv", ["a"]) as log:
        with pytest.raises(KeyError, match="'b'"):
            log.write({"b": 1})
    with pytest.raises(ValueError, match="duplicate"):
        FlightLog(tmp_path / "g.csv", ["a", "a"])


def test_truncated_tail_is_dropped(tmp_path: Path) -> None:
    p = tmp_path / "f.csv"
    with FlightLog(p, ["tick", "v"]) as log:
        for i in range(5):
            log.write({"tick": i, "v": i * 0.5})
    with open(p, "ab") as f:
        f.write(b"5,2.")  # a write cut off by a kill
    data = read_flightlog(p)
    assert data.truncated_tail and data.rows == 5
    np.testing.assert_array_equal(data["tick"], np.arange(5))


def test_reopen_appends_without_a_second_header(tmp_path: Path) -> None:
    p = tmp_path / "f.csv"
    for start in (0, 3):
        with FlightLog(p, ["tick"], append=True) as log:
            for i in range(start, start + 3):
                log.write({"tick": i})
    np.testing.assert_array_equal(read_flightlog(p)["tick"], np.arange(6))
    with FlightLog(p, ["tick"]) as log:  # without append: a fresh log
        log.write({"tick": 9})
    np.testing.assert_array_equal(read_flightlog(p)["tick"], [9])


def test_columns_for_vehicle(tmp_path: Path) -> None:
    from control.step import record_columns

    cols = columns_for(("px", "py", "theta", "v"), ["obst1", "car"])
    step_cols = record_columns(("px", "py", "theta", "v"), ["obst1", "car"])
    assert tuple(cols[: len(step_cols)]) == step_cols  # the row starts with the control step's record
    assert "state_theta" in cols and "h_car" in cols and "obs_obst1_x_m" in cols and "clearance_car_m" in cols
    # the columns mission.plots and mission.metrics need
    for c in ("t_s", "p_x_m", "p_ref_x_m", "S_x", "e1_x_m", "e2_x_mps", "correction", "lambda", "on_obst1",
              "fallback", "slack_max", "qp_iterations", "barrier_active", "status", "phase", "tick", "jitter_s"):
        assert c in cols, c
    meta = write_meta(tmp_path, {"columns": cols, "arr": np.arange(2)})
    assert meta.read_text().count("h_car") == 1


def test_row_layout_encodes_the_buffer_and_reads_back(tmp_path: Path) -> None:
    """One preallocated buffer per tick, one format call: values, non-finite ones and quoted text survive."""
    lay = RowLayout(["tick", "t_mono_s", "x", "flag"], ["phase", "failsafe"])
    buf = lay.buffer()
    p = tmp_path / "rows.csv"
    with FlightLog(p, lay.columns) as log:
        for k in range(5):
            buf[:] = (k, 12345.000001 * (k + 1), 1.0 / 3.0 if k else np.nan, k % 2)
            log.write_line(lay.encode(buf, ["track", "brake:link_lost, hold" if k == 3 else ""]))
    d = read_flightlog(p)
    np.testing.assert_array_equal(d["tick"], np.arange(5))
    np.testing.assert_allclose(d["t_mono_s"], 12345.000001 * (np.arange(5) + 1), rtol=0, atol=1e-6)  # microseconds
    assert np.isnan(d["x"][0]) and d["x"][1] == pytest.approx(1.0 / 3.0, rel=1e-8)
    assert list(d["failsafe"])[3] == "brake:link_lost, hold" and list(d["phase"]) == ["track"] * 5
    with pytest.raises(ValueError, match="duplicate"):
        RowLayout(["a", "b"], ["a"])
    with pytest.raises(KeyError, match="numeric column"):
        vehicle_layout(("px",), ()).index("phase")


def test_log_is_readable_after_sigkill(tmp_path: Path) -> None:
    """A writer killed with SIGKILL mid-stream leaves every flushed row readable, in order."""
    p = tmp_path / "f.csv"
    child = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})
        from mission.flightlog import FlightLog
        log = FlightLog({str(p)!r}, ["tick", "t_s", "payload"])
        i = 0
        while True:
            log.write({{"tick": i, "t_s": i * 0.02, "payload": "x" * (i % 97)}})
            i += 1
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:  # wait on a condition: the file holds enough rows
            if p.exists() and p.stat().st_size > 200_000:
                break
            if proc.poll() is not None:
                pytest.fail(f"writer exited early: {proc.stderr.read().decode() if proc.stderr else ''}")
            time.sleep(0.01)
        else:
            pytest.fail("writer produced too little data in 20 s")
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
    assert data.rows > 1000
    np.testing.assert_array_equal(data["tick"], np.arange(data.rows))  # no gap, no garbled row
    np.testing.assert_allclose(data["t_s"], np.arange(data.rows) * 0.02, rtol=1e-8)
