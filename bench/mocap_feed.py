"""CPU the mission app spends per mocap sample and per vehicle query, isolated from the control step.

    python -m bench.mocap_feed [--duration 10] [--vehicles 10] [--obstacles 2] [--rate 120] [--load 0] [--json]

Setup (as the app runs it): a mocap in a child process publishes the obstacles and ``--vehicles`` vehicle bodies
at ``--rate`` Hz as one Zenoh batch per frame (links.zenoh_feed.PosePublisher.put_frame, the emulator's way), on
real Zenoh over loopback (explicit tcp/127.0.0.1 endpoints, multicast scouting off). This process subscribes as
mission.app does (a polled PoseFeed on the obstacles' keys, the vehicles' bodies skipped) into an
mission.tracks.ObstacleHub, and runs ``--vehicles`` 50 Hz tick tasks that each poll the feed and ask
``hub.for_vehicle`` for their rows, as mission.tick does.

Measured over the run (after 1 s of warm-up), thread CPU time (``time.thread_time``) of the event loop:

* ``poll_us_per_sample``: every ``PoseFeed.poll`` (drain, decode, gate, tracker: the hub is the feed's
  ``on_sample``), empty polls included, / samples taken;
* ``zenoh_us_per_sample``: CPU of this process's other threads (Zenoh's receive and runtime threads,
  /proc/self/task) / samples taken;
* ``per_sample_us``: the two added: what one mocap sample costs the app end to end;
* ``for_vehicle_us``: per call (median and mean).

``CONEGUARD_REPO=/other/checkout`` measures that tree with this script (an A/B in the same minutes).
With --json the LAST line is one JSON object with these fields.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

# CONEGUARD_REPO: the tree to measure (an A/B against another checkout with this same script)
REPO = Path(os.environ.get("CONEGUARD_REPO") or Path(__file__).resolve().parents[1])
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

PUBLISHER = r"""
import math, sys, time
sys.path.insert(0, {repo!r})
from links.zenoh_feed import PosePublisher, open_session
port, n_obs, n_veh, rate, dur = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5])
s = open_session(connect=[], listen=[f"tcp/127.0.0.1:{{port}}"])
pub = PosePublisher(s)
names = [f"obst{{i}}" for i in range(n_obs)] + [f"veh{{i:03d}}" for i in range(n_veh)]
t0 = time.monotonic(); k = 0
while True:
    t = time.monotonic()
    if t - t0 > dur:
        break
    poses = []
    for i in range(n_obs):
        th = 0.2 * (t - t0) + i
        poses.append(((2.0 * i + 0.8 * math.cos(th), 0.8 * math.sin(th), 0.0), (math.cos(th / 2), 0.0, 0.0, math.sin(th / 2)), 0.2))
    for i in range(n_veh):
        poses.append(((10.0 * i + math.cos(t - t0), math.sin(t - t0), 1.5), (1.0, 0.0, 0.0, 0.0), None))
    pub.put_frame(list(zip(names, pub.encode_frame(t, poses))))
    k += 1
    time.sleep(max(0.0, t0 + k / rate - time.monotonic()))
s.close()
"""


def free_port() -> int:
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        return int(sk.getsockname()[1])


def other_threads_cpu_s() -> float:
    """CPU seconds of every thread of this process but the main one (/proc/self/task)."""
    hz = os.sysconf("SC_CLK_TCK")
    main, total = str(os.getpid()), 0.0
    for tid in os.listdir("/proc/self/task"):
        if tid == main:
            continue
        try:
            stat = Path(f"/proc/self/task/{tid}/stat").read_text()
        except OSError:
            continue
        f = stat[stat.rindex(")") + 2:].split()
        total += (int(f[11]) + int(f[12])) / hz
    return total


async def consume(port: int, n_obs: int, n_veh: int, duration_s: float) -> dict[str, Any]:
    from links.zenoh_feed import POLL_PERIOD_S, PoseFeed, open_session
    from mission.tracks import BodySpec, ObstacleHub

    session = await asyncio.to_thread(open_session, [f"tcp/127.0.0.1:{port}"], [])
    obs = [f"obst{i}" for i in range(n_obs)]
    hub = ObstacleHub([BodySpec(n, 0.2, height_m=1.8 if i == 0 else math.inf) for i, n in enumerate(obs)])
    feed = PoseFeed(session, ["coneguard/mocap/*/pose"], on_sample=hub.on_sample, poll_period_s=POLL_PERIOD_S,
                    skip_bodies=[f"veh{i:03d}" for i in range(n_veh)], only_bodies=hub.names)
    tt = time.thread_time
    acc = {"poll_s": 0.0, "samples": 0, "polls": 0, "fv": []}
    measuring = False
    poll_raw = feed.poll

    def poll() -> int:
        t = tt()
        n = poll_raw()
        if measuring:
            acc["poll_s"] += tt() - t
            acc["samples"] += n
            acc["polls"] += 1
        return n

    feed.poll = poll  # type: ignore[method-assign]  # the feed's own 5 ms drain goes through it too
    names = tuple(obs)
    stop = asyncio.Event()

    async def vehicle(i: int) -> None:
        period = 0.02
        nxt = time.monotonic() + period * i / max(n_veh, 1)
        p = np.array([10.0 * i, 0.0])
        while not stop.is_set():
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))
            nxt += period
            feed.poll()
            t = tt()
            hub.for_vehicle(names, time.monotonic(), p, z_interval_m=(1.0, 2.0) if i % 3 == 0 else (0.0, 0.3))
            if measuring:
                acc["fv"].append(tt() - t)

    feed.start()
    tasks = [asyncio.create_task(vehicle(i)) for i in range(n_veh)]
    try:
        await asyncio.sleep(1.0)
        measuring = True
        z0, w0 = other_threads_cpu_s(), time.monotonic()
        await asyncio.sleep(duration_s)
        measuring = False
        z1, w1 = other_threads_cpu_s(), time.monotonic()
    finally:
        stop.set()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        feed.close()
        session.close()
    n = max(acc["samples"], 1)
    fv = np.asarray(acc["fv"]) * 1e6
    out = {"samples": acc["samples"], "samples_per_s": acc["samples"] / (w1 - w0), "polls": acc["polls"],
           "poll_us_per_sample": acc["poll_s"] / n * 1e6, "zenoh_us_per_sample": (z1 - z0) / n * 1e6,
           "for_vehicle_median_us": float(np.median(fv)) if fv.size else math.nan,
           "for_vehicle_mean_us": float(fv.mean()) if fv.size else math.nan,
           "hub": {k: v for k, v in hub.counters.items()}, "feed": dict(feed.counters), "drops": dict(feed.drops)}
    out["per_sample_us"] = out["poll_us_per_sample"] + out["zenoh_us_per_sample"]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--vehicles", type=int, default=10)
    ap.add_argument("--obstacles", type=int, default=2)
    ap.add_argument("--rate", type=float, default=120.0)
    ap.add_argument("--load", type=int, default=0, help="CPU-bound processes beside the run")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    port = free_port()
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    pub = subprocess.Popen([sys.executable, "-c", PUBLISHER.format(repo=str(REPO)), str(port), str(args.obstacles),
                            str(args.vehicles), str(args.rate), str(args.duration + 5.0)])
    try:
        r = asyncio.run(consume(port, args.obstacles, args.vehicles, args.duration))
    finally:
        for p in [pub, *busy]:
            p.kill()
            p.wait(timeout=5.0)
    print(f"mocap feed: {args.obstacles} obstacles + {args.vehicles} vehicle bodies at {args.rate:g} Hz, "
          f"{args.vehicles} vehicles querying at 50 Hz, {args.load} busy process(es) beside, {os.getloadavg()[0]:.2f} load")
    print(f"  samples {r['samples']} ({r['samples_per_s']:.0f}/s) in {r['polls']} polls; per sample: loop "
          f"{r['poll_us_per_sample']:.1f} us + Zenoh threads {r['zenoh_us_per_sample']:.1f} us = "
          f"{r['per_sample_us']:.1f} us; for_vehicle median {r['for_vehicle_median_us']:.1f} us, "
          f"mean {r['for_vehicle_mean_us']:.1f} us")
    print(f"  hub {r['hub']} feed {r['feed']} drops {r['drops']}")
    if args.json:
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
