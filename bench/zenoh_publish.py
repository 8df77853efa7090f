"""CPU cost of one Zenoh publication, by path, in the same run (two sessions on loopback, a subscriber counting).

    python -m bench.zenoh_publish [--json] [--n N]

Rows (µs of process CPU time and wall time per call):

* ``track``: ``StatePublisher.publish_track`` (the app's 10 Hz tracks: JSON encode + put on a declared publisher);
* ``encode_track``: the JSON encoding alone;
* ``declared_put``: ``Publisher.put`` of ready bytes on a declared publisher (what the app's publishers do);
* ``session_put``: ``Session.put`` (no declared publisher: the key is resolved on every call);
* ``express_put``: a declared publisher with ``express=True`` (no batching: one write per put), as the mocap's
  ``PosePublisher`` uses for latency;
* ``pose_json`` / ``pose_cdr``: ``PosePublisher.publish`` (express), JSON and ROS 2 CDR encoding included.

The subscriber's count is printed: a row whose puts did not arrive would be a lie.
"""

from __future__ import annotations

import argparse
import json
import socket
import time
from typing import Any, Callable

from links.pose_codec import encode_track_json
from links.zenoh_feed import PosePublisher, StatePublisher, open_session


def cost(fn: Callable[[int], Any], n: int) -> dict[str, float]:
    c0, w0 = time.process_time(), time.perf_counter()
    for i in range(n):
        fn(i)
    return {"cpu_us": (time.process_time() - c0) / n * 1e6, "wall_us": (time.perf_counter() - w0) / n * 1e6}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.zenoh_publish", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--n", type=int, default=5000)
    args = ap.parse_args(argv)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    a, b = open_session([], [ep]), open_session([ep], [])
    got = [0]
    sub = b.declare_subscriber("bench/**", lambda _s: got.__setitem__(0, got[0] + 1))
    sub2 = b.declare_subscriber("coneguard/**", lambda _s: got.__setitem__(0, got[0] + 1))
    sub3 = b.declare_subscriber("mocap/**", lambda _s: got.__setitem__(0, got[0] + 1))
    time.sleep(0.5)
    n = args.n
    payload = encode_track_json(1.0, (1.0, 2.0), (0.1, 0.2), 0.2, (0.0, 0.0), "circle", {"age_s": 0.01})
    rows: dict[str, dict[str, float]] = {}
    try:
        sp = StatePublisher(a)
        rows["track"] = cost(lambda i: sp.publish_track("walker", 1.0 + i, (1.0, 2.0), (0.1, 0.2), 0.2, (0.0, 0.0),
                                                        "circle", {"age_s": 0.01}), n)
        rows["encode_track"] = cost(lambda i: encode_track_json(1.0 + i, (1.0, 2.0), (0.1, 0.2), 0.2, (0.0, 0.0),
                                                                "circle", {"age_s": 0.01}), n)
        pub = a.declare_publisher("bench/declared")
        rows["declared_put"] = cost(lambda i: pub.put(payload), n)
        rows["session_put"] = cost(lambda i: a.put("bench/session", payload), n)
        pubx = a.declare_publisher("bench/express", express=True)
        rows["express_put"] = cost(lambda i: pubx.put(payload), n)
        pj, pc = PosePublisher(a, "json", block=True), PosePublisher(a, "cdr", block=True)
        rows["pose_json"] = cost(lambda i: pj.publish("walker", 1.0 + i, (1.0, 2.0, 0.0)), n)
        rows["pose_cdr"] = cost(lambda i: pc.publish("walker", 1.0 + i, (1.0, 2.0, 0.0)), n)
        time.sleep(0.5)
        for p in (sp, pj, pc):
            p.close()
        pub.undeclare()
        pubx.undeclare()
    finally:
        for x in (sub, sub2, sub3):
            x.undeclare()
        a.close()
        b.close()
    print(f"Zenoh publication cost per call ({n} calls per row; {got[0]} of {6 * n} puts received)")
    for k, r in rows.items():
        print(f"  {k:14s} cpu {r['cpu_us']:7.1f} us   wall {r['wall_us']:7.1f} us")
    if args.json:
        print(json.dumps({"n": n, "received": got[0], "rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
