"""The MAVLink receive path alone: CPU per vehicle-tick and event-loop iterations per vehicle-tick of N links
ticking at 50 Hz, with telemetry read per datagram (event-driven) or at the tick (MavlinkLink.tick_read), on
the stdlib loop and on uvloop; same minute, alternating.

    python -m bench.tick_read [--vehicles 10] [--duration 5] [--rounds 2] [--burst] [--loops asyncio,uvloop]

Each configuration runs twice per round, alternating: with the fused receive and send paths (``fused``:
MavlinkLink.fused_rx / fused_tx, the drain's readiness probe, the Telemetry snapshot builder) and with their
reference paths (``reference``); the last lines give the ratio fused / reference of the CPU per vehicle-tick,
median over the rounds.

A sender process (not measured) plays N autopilots: per vehicle a HEARTBEAT at 1 Hz and, at 50 Hz, one datagram
with LOCAL_POSITION_NED + ATTITUDE, each vehicle on its own phase of the period, between the ticks (independent autopilots), or all
vehicles at the same instant with ``--burst`` (one emulator process serving the fleet, as bench.fleet's). This
process: one MavlinkLink (udpin) per vehicle and one 50 Hz deadline-scheduled task per vehicle, staggered over
the period as the app's, that reads the telemetry (``telemetry()`` or ``tick_telemetry()``) and sends one
setpoint back. Measured: this process's CPU time / vehicle-ticks, the main thread's CPU time inside the tick's read and send
(``read+send``, time.thread_time around the two calls) / vehicle-ticks, and loop iterations (each select/epoll
return, counted on the stdlib loop only) / vehicle-ticks; every datagram the sender sent must have been read.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import selectors
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from mission import eventloop  # noqa: E402

PERIOD_S = 0.02

SENDER = r"""
import socket, sys, time
from pymavlink.dialects.v20 import ardupilotmega as m
ports = [int(p) for p in sys.argv[1].split(",")]
duration, burst = float(sys.argv[2]), sys.argv[3] == "1"
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); s.bind(("127.0.0.1", 0))
mavs = [m.MAVLink(None, srcSystem=i + 1, srcComponent=1) for i in range(len(ports))]
hb = [m.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(mv) for mv in mavs]
for k, p in enumerate(ports):
    s.sendto(hb[k], ("127.0.0.1", p))
n = len(ports)
t0 = time.monotonic() + 0.2
sent = n
k = 0
while True:
    for i, p in enumerate(ports):
        due = t0 + k * 0.02 + (0.0 if burst else (i + 0.5) * 0.02 / n)  # between the ticks
        d = due - time.monotonic()
        if d > 0:
            time.sleep(d)
        mv = mavs[i]
        frame = (m.MAVLink_local_position_ned_message(k * 20, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(mv)
                 + m.MAVLink_attitude_message(k * 20, 0.0, 0.0, 0.5, 0.0, 0.0, 0.1).pack(mv))
        s.sendto(frame, ("127.0.0.1", p)); sent += 1
        if k % 50 == 0:
            s.sendto(hb[i], ("127.0.0.1", p)); sent += 1
    k += 1
    if time.monotonic() - t0 > duration:
        break
print(sent, flush=True)
"""


def use_paths(fused: bool) -> None:
    """The fused receive/send paths (the default) or their references, for the links opened next."""
    from links.mavlink import link, transport, vehicle
    from links.vehicle_link import Telemetry

    if not hasattr(link.MavlinkLink, "fused_rx"):
        return  # a tree without them (this file run against another checkout): its only paths
    link.MavlinkLink.fused_rx = link.MavlinkLink.fused_tx = fused
    transport.UdpTransport.probe_reads = fused
    if not hasattr(vehicle, "_fused_builder"):
        vehicle._fused_builder = vehicle._build_telemetry  # type: ignore[attr-defined]
    vehicle._build_telemetry = vehicle._fused_builder if fused else (lambda f: Telemetry(**f))  # type: ignore[attr-defined]


async def measure(n: int, duration_s: float, tick_reads: bool, burst: bool) -> dict[str, float]:
    from links.mavlink import MavlinkLink, Vehicle
    from links.vehicle_link import VelocitySetpoint

    links = [await MavlinkLink("udpin://127.0.0.1:0", heartbeat=None).open() for _ in range(n)]
    ports = ",".join(str(lk.local_addr[1]) for lk in links)
    sender = subprocess.Popen([sys.executable, "-c", SENDER, ports, str(duration_s), "1" if burst else "0"],
                              stdout=subprocess.PIPE, text=True)
    try:
        vs = [Vehicle.on(lk, i + 1) for i, lk in enumerate(links)]
        t_wait = time.monotonic() + 5.0
        while not all(lk.counters["rx_messages"] for lk in links):  # every link has heard its heartbeat
            if time.monotonic() > t_wait:
                raise RuntimeError("the sender's heartbeats did not arrive")
            await asyncio.sleep(0.01)
        ticks = 0
        work = 0.0  # this thread's CPU time inside the tick's read and send (the paths under test)
        stop = False
        thread_time = time.thread_time

        async def ticker(i: int, v: Vehicle) -> None:
            nonlocal ticks, work
            loop = asyncio.get_running_loop()
            t = loop.time() + i * PERIOD_S / n
            read = v.tick_telemetry if tick_reads else v.telemetry
            sp = VelocitySetpoint(0.0, 0.0)
            while not stop:
                await asyncio.sleep(max(0.0, t - loop.time()))
                w0 = thread_time()
                read()
                v.send_setpoint(sp)
                work += thread_time() - w0
                ticks += 1
                t += PERIOD_S

        tasks = [asyncio.ensure_future(ticker(i, v)) for i, v in enumerate(vs)]
        await asyncio.sleep(0.5)  # settle
        sel = Counter0.value
        c0, t0, k0, w0 = time.process_time(), time.monotonic(), ticks, work
        await asyncio.sleep(duration_s - 1.5)
        c1, t1, k1, w1 = time.process_time(), time.monotonic(), ticks, work
        iters = Counter0.value - sel
        stop = True
        await asyncio.gather(*tasks)
        out, _ = await asyncio.to_thread(sender.communicate, timeout=30)
        for lk in links:
            lk.refresh()
        sent = int(out.strip())
        got = sum(lk.counters["rx_datagrams"] for lk in links)
        bad = sum(lk.counters[k] for lk in links for k in ("bad_crc", "bad_prefix", "truncated", "bad_data"))
        vt = k1 - k0
        return {"cpu_us": (c1 - c0) / vt * 1e6, "work_us": (w1 - w0) / vt * 1e6, "iters": iters / vt if iters else float("nan"), "vt": vt,
                "wall_s": t1 - t0, "lost": sent - got, "bad": bad}
    finally:
        if sender.poll() is None:
            sender.kill()
            sender.wait()
        for lk in links:
            await lk.close()


class Counter0:
    """Selector returns of the stdlib loop (uvloop's libuv loop is not counted)."""

    value = 0


def _count_selects() -> None:
    orig = selectors.EpollSelector.select

    def select(self: selectors.EpollSelector, timeout: float | None = None) -> list:
        Counter0.value += 1
        return orig(self, timeout)

    selectors.EpollSelector.select = select  # type: ignore[method-assign]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=10)
    ap.add_argument("--duration", type=float, default=5.0, help="per measurement (s), default 5")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--burst", action="store_true", help="every vehicle's telemetry at the same instant")
    ap.add_argument("--loops", default="asyncio,uvloop", help="event loops, comma-separated (default both)")
    ap.add_argument("--modes", default="events,ticks", help="events (per datagram), ticks (tick reads), or both")
    ap.add_argument("--paths", default="both", choices=("both", "fused", "reference"),
                    help="fused and reference paths alternating (default), or one of them")
    args = ap.parse_args(argv)
    _count_selects()
    loops = [x for x in args.loops.split(",") if x]
    modes = [{"events": False, "ticks": True}[x] for x in args.modes.split(",") if x]
    print(f"bench.tick_read: N={args.vehicles}, {args.duration:g} s per run, "
          f"{'burst' if args.burst else 'independent phases'}, load average {os.getloadavg()[0]:.2f}", flush=True)
    cpu: dict[tuple[str, bool, bool], list[float]] = {}
    work: dict[tuple[str, bool, bool], list[float]] = {}
    for r in range(args.rounds):
        for loop in loops:
            for tick_reads in modes:
                # alternate which goes first, so a drift in the machine's load is not always charged to one side
                sides = {"both": (True, False), "fused": (True,), "reference": (False,)}[args.paths]
                for fused in (sides if r % 2 == 0 else sides[::-1]):
                    use_paths(fused)
                    res = eventloop.run(measure(args.vehicles, args.duration, tick_reads, args.burst), loop)
                    cpu.setdefault((loop, tick_reads, fused), []).append(res["cpu_us"])
                    work.setdefault((loop, tick_reads, fused), []).append(res["work_us"])
                    print(f"round {r + 1} {loop:7s} {'tick reads' if tick_reads else 'per datagram':12s} "
                          f"{'fused' if fused else 'reference':9s} CPU/vehicle-tick {res['cpu_us']:6.1f} us  "
                          f"read+send {res['work_us']:5.1f} us  "
                          f"loop iterations/vehicle-tick {res['iters']:5.2f}  vehicle-ticks {res['vt']}  "
                          f"datagrams lost {res['lost']}  malformed {res['bad']}", flush=True)
    use_paths(True)
    for loop in loops:
        for tick_reads in modes:
            if args.paths != "both":
                c, w = (statistics.median(x[(loop, tick_reads, args.paths == "fused")]) for x in (cpu, work))
                print(f"{loop:7s} {'tick reads' if tick_reads else 'per datagram':12s} {args.paths}, median of "
                      f"{args.rounds}: CPU per vehicle-tick {c:6.1f} us; read+send {w:5.1f} us "
                      f"(load average now {os.getloadavg()[0]:.2f})", flush=True)
                continue
            new, ref = (statistics.median(cpu[(loop, tick_reads, f)]) for f in (True, False))
            wn, wr = (statistics.median(work[(loop, tick_reads, f)]) for f in (True, False))
            print(f"{loop:7s} {'tick reads' if tick_reads else 'per datagram':12s} fused/reference, median of "
                  f"{args.rounds}: CPU per vehicle-tick {new:6.1f} / {ref:6.1f} us = {new / ref:.3f}; "
                  f"read+send {wn:5.1f} / {wr:5.1f} us = {wn / wr:.3f} (load average now {os.getloadavg()[0]:.2f})",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
