"""CPU cost of the flight log's CSV export (``flight.bin`` -> ``flight.csv`` + ``log.csv``), per row, against the
same rows formatted by Python's ``%`` (the previous export, kept as ``mission.binlog.csv_lines``), same run.

    python -m bench.log_export [--rows N] [--log PATH] [--json]

Rows: a vehicle's log schema (``mission.flightlog.vehicle_layout``, a rover with three obstacle bodies: ~100
numeric columns at ``%.9g``, the clocks at ``%.6f``) filled as a flight fills it (positions of metres, small
errors, NaN where a column is idle, monotonic clocks at nanosecond steps), or a real ``flight.bin`` (``--log``).
Per row, in µs of this thread's CPU time (best of 5): ``read`` (read_binlog), ``format`` (the compiled
formatter, mission.csvformat), ``format_percent`` (one ``%`` per row), ``export`` (the whole export_csv: read,
format, both files written) and the ratio format_percent / format. The bytes of both formatters are compared.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from mission import binlog
from mission.binlog import BinaryFlightLog, FLAG_TRACKING, csv_lines, export_csv, read_binlog, row_formatter
from mission.flightlog import vehicle_layout


def synthetic_log(path: Path, rows: int, seed: int = 1) -> Path:
    layout = vehicle_layout(("x", "y", "psi", "v"), ["b0", "b1", "b2"])
    rng = np.random.default_rng(seed)
    clocks = [layout.index(c) for c in ("t_mono_s", "sent_s", "sample_t_s", "sample_recv_s")]
    idle = rng.random(len(layout.numeric)) < 0.2  # columns a rover's tick leaves NaN
    t0 = 15850.0 + rng.integers(0, 10 ** 9) * 1e-9
    with BinaryFlightLog(path, layout) as log:
        for k in range(rows):
            v = rng.standard_normal(len(layout.numeric)) * 10.0 ** rng.uniform(-3, 1, len(layout.numeric))
            v[idle] = np.nan
            t = t0 + 0.02 * k + rng.integers(0, 200_000) * 1e-9
            v[clocks] = np.round([t, t + 3e-4, t - 0.01, t - 0.008], 9)
            texts = ["solved", "track", "accel/track", "OFFBOARD", "", "b1"]
            log.append(v, texts, FLAG_TRACKING if k > rows // 10 else 0)
    return path


def _best(fn: Callable[[], Any], reps: int = 5) -> float:
    best = float("inf")
    for _ in range(reps):
        c = time.thread_time()
        fn()
        best = min(best, time.thread_time() - c)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=3000)
    ap.add_argument("--log", type=Path, default=None, help="a flight.bin to export instead of the synthetic one")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="coneguard-export-") as tmp:
        src = args.log if args.log is not None else synthetic_log(Path(tmp) / binlog.FLIGHT_BIN_NAME, args.rows)
        data = read_binlog(src)
        fm = row_formatter(data)
        compiled, _ = fm.lines(data.values, data.codes)  # (numba loads the kernels once per process)
        reference = b"".join(line for line, _ in csv_lines(data))
        same = compiled == reference
        n = max(data.rows, 1)
        out = Path(tmp) / "out"
        out.mkdir()
        res = {
            "rows": data.rows, "columns": len(data.numeric) + len(data.text), "same_bytes": same,
            "read_us_per_row": _best(lambda: read_binlog(src)) / n * 1e6,
            "format_us_per_row": _best(lambda: fm.lines(data.values, data.codes)) / n * 1e6,
            "format_percent_us_per_row": _best(lambda: b"".join(x for x, _ in csv_lines(data)), 3) / n * 1e6,
            "export_us_per_row": _best(lambda: export_csv(src, out / "flight.csv", out / "log.csv")) / n * 1e6,
        }
    res["percent_over_compiled"] = res["format_percent_us_per_row"] / res["format_us_per_row"]
    print(f"bench.log_export: {res['rows']} rows x {res['columns']} columns"
          f"{' (' + str(args.log) + ')' if args.log else ' (synthetic rover log, 3 bodies)'}; byte-identical: {same}")
    print(f"  per row (us of CPU, best of 5): read {res['read_us_per_row']:.1f}, format {res['format_us_per_row']:.1f}"
          f" (the % reference {res['format_percent_us_per_row']:.1f}: x{res['percent_over_compiled']:.1f}),"
          f" whole export {res['export_us_per_row']:.1f}")
    if args.json:
        print(json.dumps(res))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
