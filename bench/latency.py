"""Latency and tick jitter of the mission app, three vehicles at 50 Hz, over real UDP and real Zenoh.

    python bench/latency.py [--duration 30] [--json]

Setup (as deployed: the autopilots and the mocap are other processes):

* the emulator in its own process (``coneguard sitl --fleet ... --listen --no-mocap``): the demo's
  PX4 quadrotor, ArduPilot Ackermann car and PX4 differential-drive robot, on free UDP ports;
* a mocap in its own process (this file with ``--mocap-child``): two moving bodies at 120 Hz on a free
  Zenoh TCP port, each sample stamped with ``time.monotonic()`` when it is published (CLOCK_MONOTONIC
  is one clock for every process of the machine);
* the mission app here (mission.app.MissionApp), the demo mission with those two bodies as obstacles.

CPU: the app process's CPU time over the flight (setup, every tick of every phase, the end-of-run metrics)
divided by the vehicle-ticks it ran (every row of every flight.csv): the all-in cost of one vehicle-tick.

Measured per control tick while tracking, from the flight logs (sample_t_s, sample_recv_s, t_mono_s,
sent_s): for the newest mocap sample the tick used,

* ``sample -> setpoint``: published -> the setpoint that used it had been sent (on the wire: a loopback
  sendto has delivered the datagram when it returns). It includes waiting for the next 50 Hz tick, which
  with a free-running 120 Hz mocap is up to one mocap period (8.3 ms): the freshest sample is used.
* ``pipeline``: what the system adds to that: Zenoh transport (published -> delivered to the loop) plus
  the tick's work (tick start -> sent): the latency of a sample that arrives as the tick starts.
* ``tick jitter``: tick start - its deadline; beside it the jitter of an empty 50 Hz asyncio loop run in
  its own process at the same time (the floor the machine imposes: scheduler, other load).

Targets (issue 4): p99 latency <= 3 ms (the pipeline; the sampling wait is set by the rates), p99 jitter
<= 2 ms. The last line with ``--json`` is one JSON object.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

MOCAP_BODIES = (("m0", (0.0, 6.0), 1.0, 0.3), ("m1", (6.0, 6.0), 1.0, -0.3))  # name, centre, radius, omega


# ------------------------------------------------------------------------------------------- mocap child

def mocap_child(endpoint: str, rate_hz: float, duration_s: float) -> int:
    """Publish the bodies at rate_hz on a deadline schedule, stamped with time.monotonic()."""
    from links.zenoh_feed import PosePublisher, open_session

    session = open_session([], [endpoint])
    pub = PosePublisher(session)
    period = 1.0 / rate_hz
    t0 = time.monotonic()
    k = 0
    try:
        while time.monotonic() - t0 < duration_s:
            for name, c, r, w in MOCAP_BODIES:
                t = time.monotonic()
                th = w * (t - t0)
                pub.publish(name, t, (c[0] + r * math.cos(th), c[1] + r * math.sin(th), 0.0), radius_m=0.2)
            k += 1
            time.sleep(max(0.0, t0 + k * period - time.monotonic()))
    finally:
        pub.close()
        session.close()
    return 0


# ------------------------------------------------------------------------------------------- baseline child

def baseline_child(duration_s: float, out_path: str) -> int:
    """The same 50 Hz deadline schedule with no work at all, in a process of its own, during the bench:
    its jitter is what the machine (scheduler, other load) imposes on any asyncio loop."""
    from mission.timing import MonotonicClock, TickSchedule

    async def run() -> list[float]:
        sched = TickSchedule(MonotonicClock(), 50.0)
        jit = []
        t_end = time.monotonic() + duration_s
        while time.monotonic() < t_end:
            jit.append((await sched.next()).jitter_s)
        return jit

    jit = np.asarray(asyncio.run(run()))
    Path(out_path).write_text(json.dumps({"jitter_p50_us": pct(jit, 50) * 1e6, "jitter_p99_us": pct(jit, 99) * 1e6,
                                          "ticks": int(jit.size)}))
    return 0


# ------------------------------------------------------------------------------------------- the bench

def fleet_toml(cfg, ports: dict[str, int]) -> str:
    from mission.inprocess import spawn_pose

    lines = []
    for i, v in enumerate(cfg.vehicles):
        p, yaw = spawn_pose(v)
        lines += ["[[vehicles]]", f'name = "{v.name}"', f'kind = "{v.kind}"', f'autopilot = "{v.autopilot}"',
                  f"system_id = {i + 1}", f"instance = {i}", f"port = {ports[v.name]}",
                  f"p_enu_m = [{p[0]}, {p[1]}, 0.0]", f"yaw_enu_rad = {yaw}", f"radius_m = {v.radius_m}", ""]
    return "\n".join(lines)


def wait_ready(path: Path, proc: subprocess.Popen, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"emulator exited with {proc.returncode}: {path.read_text()[-2000:]}")
        for line in path.read_text().splitlines():
            if line.startswith("{") and '"ready"' in line:
                return json.loads(line)
        time.sleep(0.05)
    raise TimeoutError(f"emulator not ready within {timeout_s} s")


def pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else math.nan


def run_bench(duration_s: float, mocap_rate_hz: float) -> dict:
    from mission.app import MissionApp
    from mission.config import parse_config
    from mission.demo import load_demo_config
    from mission.flightlog import read_flightlog
    from sitl.endpoint import free_loopback_port

    demo = load_demo_config(duration_s)
    tmp = Path(tempfile.mkdtemp(prefix="coneguard-bench-"))
    ports = {v.name: free_loopback_port(socket.SOCK_DGRAM) for v in demo.vehicles}
    fleet = tmp / "fleet.toml"
    fleet.write_text(fleet_toml(demo, ports))
    zport = free_loopback_port(socket.SOCK_STREAM)
    endpoint = f"tcp/127.0.0.1:{zport}"
    emu_out = tmp / "emulator.out"
    procs: list[subprocess.Popen] = []
    try:
        with open(emu_out, "wb") as fh:
            emu = subprocess.Popen([sys.executable, "-m", "sitl.cli", "--fleet", str(fleet), "--listen", "--no-mocap"],
                                   cwd=str(REPO), stdout=fh, stderr=subprocess.STDOUT)
        procs.append(emu)
        with open(tmp / "mocap.out", "wb") as fh:
            mocap = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--mocap-child", endpoint,
                                      "--mocap-rate", str(mocap_rate_hz), "--duration", str(duration_s + 60.0)],
                                     cwd=str(REPO), stdout=fh, stderr=subprocess.STDOUT)
        procs.append(mocap)
        ready = wait_ready(emu_out, emu, 30.0)
        baseline_out = tmp / "baseline.json"
        by_name = {v["name"]: v for v in ready["vehicles"]}
        # the demo mission, its vehicles on the emulator process, the two mocap bodies as obstacles
        raw = __import__("tomllib").loads(Path(demo.source).read_text())
        doc = {
            "version": 1, "name": "bench",
            "run": {"duration_s": duration_s, "control_rate_hz": 50.0, "log_dir": str(tmp / "runs")},
            "safety": raw["safety"], "mocap": {"rate_hz": mocap_rate_hz},
            "app": {"live_view": False, "track_wait_s": 10.0, "fleet_obstacles": False},
            "zenoh": {"connect": [endpoint]},
            "obstacles": [{"name": n, "radius_m": 0.2, "source": "zenoh"} for n, *_ in MOCAP_BODIES],
            "vehicles": [],
        }
        for v in raw["vehicles"]:
            ev = by_name[v["name"]]
            v.update(link=f"udpout://127.0.0.1:{ev['port']}", system_id=ev["system_id"])
            doc["vehicles"].append(v)
        cfg = parse_config(doc, "bench")
        app = MissionApp(cfg, plots=False)
        # the idle-loop baseline runs alongside for the whole flight (setup ~5 s + tracking + landing)
        procs.append(subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--baseline-child",
                                       str(baseline_out), "--duration", str(duration_s + 5.0)], cwd=str(REPO),
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        t0 = time.monotonic()
        cpu0 = time.process_time()
        result = asyncio.run(app.run())
        cpu_s = time.process_time() - cpu0  # this process: the app alone (emulator, mocap are children)
        wall = time.monotonic() - t0
        if len(procs) > 2:
            procs[2].wait(timeout=duration_s + 30.0)  # the baseline ends by itself
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGINT if p is procs[0] else signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)
    ticks = sum(read_flightlog(r.run_dir / "flight.csv").rows for r in result.vehicles)
    out: dict = {"duration_s": duration_s, "wall_s": wall, "run_dir": str(result.run_dir), "vehicles": {},
                 "app_cpu_s": cpu_s, "vehicle_ticks": ticks,
                 "cpu_per_vehicle_tick_us": cpu_s / ticks * 1e6 if ticks else math.nan,
                 "mocap_rate_hz": mocap_rate_hz, "control_rate_hz": 50.0, "cpus": os.cpu_count(),
                 "loadavg": os.getloadavg()}
    pooled = {"e2e": [], "pipe": [], "jit": [], "transport": [], "work": []}
    for r in result.vehicles:
        d = read_flightlog(r.run_dir / "log.csv")
        ok = np.isfinite(d["sample_t_s"]) & np.isfinite(d["sent_s"])
        e2e = (d["sent_s"] - d["sample_t_s"])[ok]
        transport = (d["sample_recv_s"] - d["sample_t_s"])[ok]
        work = (d["sent_s"] - d["t_mono_s"])[ok]
        pipe = transport + work
        jit = d["jitter_s"][np.isfinite(d["jitter_s"])]
        for k, arr in (("e2e", e2e), ("pipe", pipe), ("jit", jit), ("transport", transport), ("work", work)):
            pooled[k].append(arr)
        out["vehicles"][r.name] = {
            "completed": r.completed, "error": r.error, "ticks": int(d.rows),
            "sample_to_setpoint_p50_us": pct(e2e, 50) * 1e6, "sample_to_setpoint_p99_us": pct(e2e, 99) * 1e6,
            "pipeline_p50_us": pct(pipe, 50) * 1e6, "pipeline_p99_us": pct(pipe, 99) * 1e6,
            "transport_p50_us": pct(transport, 50) * 1e6, "transport_p99_us": pct(transport, 99) * 1e6,
            "tick_work_p50_us": pct(work, 50) * 1e6, "tick_work_p99_us": pct(work, 99) * 1e6,
            "jitter_p50_us": pct(jit, 50) * 1e6, "jitter_p99_us": pct(jit, 99) * 1e6,
            "rmse_ss_m": r.metrics.get("rmse_ss_m"), "skipped_deadlines": r.stats.get("skipped_deadlines"),
        }
    allv = {k: np.concatenate(v) if v else np.zeros(0) for k, v in pooled.items()}
    out["all"] = {
        "sample_to_setpoint_p50_us": pct(allv["e2e"], 50) * 1e6, "sample_to_setpoint_p99_us": pct(allv["e2e"], 99) * 1e6,
        "pipeline_p50_us": pct(allv["pipe"], 50) * 1e6, "pipeline_p99_us": pct(allv["pipe"], 99) * 1e6,
        "transport_p50_us": pct(allv["transport"], 50) * 1e6, "transport_p99_us": pct(allv["transport"], 99) * 1e6,
        "tick_work_p50_us": pct(allv["work"], 50) * 1e6, "tick_work_p99_us": pct(allv["work"], 99) * 1e6,
        "jitter_p50_us": pct(allv["jit"], 50) * 1e6, "jitter_p99_us": pct(allv["jit"], 99) * 1e6,
    }
    a = out["all"]
    try:
        out["baseline_idle_loop"] = json.loads(baseline_out.read_text())
    except (OSError, ValueError):
        out["baseline_idle_loop"] = None
    out["targets"] = {"pipeline_p99_le_3000_us": a["pipeline_p99_us"] <= 3000.0,
                      "jitter_p99_le_2000_us": a["jitter_p99_us"] <= 2000.0}
    return out


def print_table(res: dict) -> None:
    cols = [("sample->setpoint", "sample_to_setpoint"), ("pipeline", "pipeline"), ("  zenoh", "transport"),
            ("  tick work", "tick_work"), ("tick jitter", "jitter")]
    names = list(res["vehicles"]) + ["all"]
    print(f"mission app latency, 3 vehicles at 50 Hz, mocap {res['mocap_rate_hz']:g} Hz, {res['duration_s']:g} s "
          f"tracking, load average {res['loadavg'][0]:.2f} on {res['cpus']} CPUs (us, p50 / p99)")
    print(f"{'':<20}" + "".join(f"{n:>18}" for n in names))
    for label, key in cols:
        cells = []
        for n in names:
            v = res["all"] if n == "all" else res["vehicles"][n]
            cells.append(f"{v[key + '_p50_us']:8.0f} /{v[key + '_p99_us']:7.0f}")
        print(f"{label:<20}" + "".join(f"{c:>18}" for c in cells))
    b = res.get("baseline_idle_loop")
    if b:
        print(f"{'idle-loop baseline':<20}{'':>54}{b['jitter_p50_us']:8.0f} /{b['jitter_p99_us']:7.0f}   "
              "(tick jitter of an empty 50 Hz loop in its own process, same time: the machine's floor)")
    print(f"app process CPU {res['app_cpu_s']:.2f} s over {res['vehicle_ticks']} vehicle-ticks: "
          f"{res['cpu_per_vehicle_tick_us']:.0f} us per vehicle-tick all-in (telemetry parsing, mocap feed and tracks, "
          "control, logging, the end-of-run metrics; target 300 us)")
    t = res["targets"]
    print(f"targets: pipeline p99 <= 3000 us: {'ok' if t['pipeline_p99_le_3000_us'] else 'MISSED'}; "
          f"jitter p99 <= 2000 us: {'ok' if t['jitter_p99_le_2000_us'] else 'MISSED'}")
    print("sample->setpoint includes the wait for the next tick (<= one mocap period with a free-running mocap)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="tracking time (s), default 30")
    ap.add_argument("--mocap-rate", type=float, default=120.0, help="mocap sample rate (Hz), default 120")
    ap.add_argument("--json", action="store_true", help="print the result as one JSON line at the end")
    ap.add_argument("--mocap-child", default=None, metavar="ENDPOINT", help=argparse.SUPPRESS)
    ap.add_argument("--baseline-child", default=None, metavar="OUT", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.baseline_child:
        return baseline_child(args.duration, args.baseline_child)
    if args.mocap_child:
        return mocap_child(args.mocap_child, args.mocap_rate, args.duration)
    res = run_bench(args.duration, args.mocap_rate)
    print_table(res)
    if args.json:
        print(json.dumps(res, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
