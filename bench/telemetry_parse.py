"""CPU cost of receiving one MAVLink datagram in the app's link, against pymavlink's own parser, same run.

    python -m bench.telemetry_parse [--json] [--n N] [--load K]

For each message (LOCAL_POSITION_NED and ATTITUDE, the two 50 Hz streams a tick uses; SYS_STATUS, which the
vehicle handle never reads), per datagram in µs of process CPU time:

* ``pymavlink``: ``MAVLink.parse_buffer`` of the datagram (robust parsing, the previous receive path, which also
  dispatched every message);
* ``link_all``: ``MavlinkLink._on_data`` decoding everything (header peek, source lock, CRC, decode, dispatch);
* ``link_wanted``: ``MavlinkLink(wanted=VEHICLE_MESSAGES)``: SYS_STATUS is skipped after the header peek;
* ``link_signed``: signing on (HMAC verified before the timestamp is recorded), wanted filter on.
* ``link_vehicle``: as the app runs it: ``wanted=VEHICLE_MESSAGES``, the source locked by a HEARTBEAT and a
  vehicle handle attached (LOCAL_POSITION_NED / ATTITUDE take the fused hot loop into the handle);
* ``vehicle_ref``: the same with ``fused_rx = False`` (the reference parser, _parse_frames + _hot_frame), and
  ``fused/ref`` the ratio link_vehicle / vehicle_ref.

Rows: each message alone in a datagram, and ``LPN+ATT``: both in one datagram (as the emulator and PX4 send them).

``--load K`` starts K CPU-bound processes beside it. --json: the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import time
from typing import Any, Callable

from pymavlink.dialects.v20 import ardupilotmega as mav

from links.mavlink.link import VEHICLE_MESSAGES, MavlinkLink, Signing, signing_timestamp_now
from links.mavlink.vehicle import Vehicle

KEY = hashlib.sha256(b"bench").digest()


def frames(signed: bool) -> dict[str, bytes]:
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    if signed:
        enc.signing.secret_key, enc.signing.sign_outgoing = KEY, True
        enc.signing.timestamp = signing_timestamp_now()
    return {
        "LOCAL_POSITION_NED": lambda: mav.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -1.5, 0.1, 0.2, 0.0).pack(enc),
        "ATTITUDE": lambda: mav.MAVLink_attitude_message(1000, 0.01, 0.02, 1.0, 0.0, 0.0, 0.1).pack(enc),
        "SYS_STATUS": lambda: mav.MAVLink_sys_status_message(0, 0, 0, 500, 12000, -1, 90, 0, 0, 0, 0, 0, 0).pack(enc),
        "LPN+ATT": lambda: (mav.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -1.5, 0.1, 0.2, 0.0).pack(enc)
                            + mav.MAVLink_attitude_message(1000, 0.01, 0.02, 1.0, 0.0, 0.0, 0.1).pack(enc)),
    }  # type: ignore[return-value]


def cpu_per_call(fn: Callable[[bytes], Any], data: list[bytes]) -> float:
    t0 = time.process_time()
    for d in data:
        fn(d)
    return (time.process_time() - t0) / len(data) * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.telemetry_parse", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--n", type=int, default=20000, help="datagrams per message and path (default 20000)")
    ap.add_argument("--load", type=int, default=0)
    args = ap.parse_args(argv)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    addr = ("127.0.0.1", 5760)
    out: dict[str, Any] = {"n": args.n, "load": args.load, "messages": {}}
    try:
        plain, signed = frames(False), frames(True)
        for name in plain:
            row: dict[str, float] = {}
            data = [plain[name]() for _ in range(args.n)]
            pm = mav.MAVLink(None, 255, 190)
            pm.robust_parsing = True
            row["pymavlink"] = cpu_per_call(pm.parse_buffer, data)
            link_all = MavlinkLink("udpin://127.0.0.1:0")
            row["link_all"] = cpu_per_call(lambda d: link_all._on_data(d, addr), data)
            link_w = MavlinkLink("udpin://127.0.0.1:0", wanted=VEHICLE_MESSAGES)
            row["link_wanted"] = cpu_per_call(lambda d: link_w._on_data(d, addr), data)
            sdata = [signed[name]() for _ in range(args.n)]
            link_s = MavlinkLink("udpin://127.0.0.1:0", wanted=VEHICLE_MESSAGES, signing=Signing(KEY.hex()))
            row["link_signed"] = cpu_per_call(lambda d: link_s._on_data(d, addr), sdata)
            assert link_s.counters.get("bad_signature", 0) == 0 and link_all.counters["rx_messages"] == args.n * (2 if "+" in name else 1)
            lv = {}
            for fused in (True, False):
                link_v = lv[fused] = MavlinkLink("udpin://127.0.0.1:0", wanted=VEHICLE_MESSAGES, heartbeat=None)
                link_v.fused_rx = fused
                Vehicle.on(link_v, 1)
                link_v._on_data(mav.MAVLink_heartbeat_message(2, 12, 1, 0, 3, 3).pack(mav.MAVLink(None, 1, 1)), addr)
            # alternate in slices, best of each side: the same minutes for both
            fused_us, ref_us = [], []
            for k in range(0, args.n, 2000):
                part = data[k:k + 2000]
                fused_us.append(cpu_per_call(lambda d: lv[True]._on_datagram(d, addr), part))
                ref_us.append(cpu_per_call(lambda d: lv[False]._on_data(d, addr), part))
            row["link_vehicle"], row["vehicle_ref"] = min(fused_us), min(ref_us)
            row["fused_over_ref"] = row["link_vehicle"] / row["vehicle_ref"]
            assert lv[True].counters == lv[False].counters and lv[True].counters["bad_crc"] == 0
            row["ratio_pymavlink_over_link_wanted"] = row["pymavlink"] / row["link_wanted"]
            out["messages"][name] = row
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    print(f"CPU per received datagram, µs ({args.n} each, {args.load} busy process(es) beside)")
    print(f"{'message':20s} {'pymavlink':>10s} {'link_all':>10s} {'link_wanted':>12s} {'link_signed':>12s} "
          f"{'link_vehicle':>13s} {'vehicle_ref':>12s} {'fused/ref':>10s} {'ratio':>6s}")
    for name, r in out["messages"].items():
        print(f"{name:20s} {r['pymavlink']:10.1f} {r['link_all']:10.1f} {r['link_wanted']:12.1f} {r['link_signed']:12.1f} "
              f"{r['link_vehicle']:13.1f} {r['vehicle_ref']:12.1f} {r['fused_over_ref']:10.2f} "
              f"{r['ratio_pymavlink_over_link_wanted']:5.1f}x")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
