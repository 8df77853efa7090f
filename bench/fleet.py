"""One app process flying N vehicles at 50 Hz: CPU per vehicle-tick, tick jitter beside the machine's floor,
skipped deadlines, sample -> setpoint latency.

    python -m bench.fleet [--vehicles 1,10,25,50] [--duration 20] [--backend emulator|perfect]
                          [--per-emulator 25] [--load 0] [--fleet-obstacles] [--event-loop auto|uvloop|asyncio]
                          [--arm-loop-check 0] [--stalls] [--json]

Setup per N (as deployed: the autopilots and the mocap are other processes):

* the vehicles: the demo's quadrotor (PX4), Ackermann car (ArduPilot) and differential-drive robot (PX4)
  in turn, each on its own circle on a 10 m grid; the demo's two moving obstacles beside the first cell;
* ``--backend emulator`` (default): the emulator in ``ceil(N / --per-emulator)`` child processes
  (mission.emulator_process: ``coneguard sitl --fleet``, the mocap of each in a process of its own;
  the first publishes the obstacles), real MAVLink over UDP and real Zenoh on loopback;
  ``--backend perfect``: the perfect autopilot (sim.perfect_autopilot) in the app process, real time, no
  MAVLink, no Zenoh: the floor of the app's own work (its physics included);
* the mission app (mission.app.MissionApp) in this process, the flight logs on disk as in a real run;
* an idle 50 Hz asyncio loop in its own process at the same time: the jitter floor the machine imposes;
* ``--load K``: K CPU-bound processes (``python -c "while True: pass"``) beside everything.
* ``--event-loop``: the app's event loop (mission.eventloop; ``auto``: uvloop where installed, as ``coneguard
  run``); the idle loop beside runs on the same kind.

Measured (the app process only; every tick of every phase counts, none is dropped):

* CPU per vehicle-tick all-in: this process's CPU time over ``app.run()`` (connect, takeoff, every tick,
  landing, the end-of-run metrics; every thread: the loop, Zenoh's, the executor's) / the vehicle-ticks that
  streamed a setpoint (the arming loop check's dry ticks before the stream are not counted, their CPU is);
  and steady: the same over the window in which every vehicle was tracking; the all-in CPU is also split into
  before the first tick, while any vehicle ticked (takeoffs, landings and the telemetry of vehicles not yet or
  no longer ticking included) and after the last tick (the flight logs' export, the metrics);
* per thread: CPU seconds of each thread over the tracking window (/proc/self/task), by thread name;
* cores busy over the tracking window: the app's, and its child processes' by role (emulators, their mocap
  processes, the idle loop, the load): whether the machine itself was full;
* tick jitter (tick start - deadline) p50/p99/max of every tick, beside the idle loop's; and by span of the
  fleet's flight (from the flight logs): before every vehicle tracked, while all tracked, after the first
  stopped tracking;
* skipped deadlines (ticks that overran a whole period), tick work (tick start -> setpoint sent) p50/p99;
* sample -> setpoint: the newest mocap sample's arrival in this process -> the setpoint that used it left,
  tracking ticks (it includes the wait for the tick: up to one 50 Hz period);
* machine speed: the idle loop beside also times a fixed piece of interpreter-bound work once a tick
  (:func:`reference_work`, thread CPU, p50); the app's CPU per vehicle-tick is also given in its units
  (``cpu_per_vehicle_tick_ref``). On a shared VM the speed drifts by more than most changes: compare those;
* ``--stalls``: every time the app's event loop did not run for 10 ms, and where its thread was
  (:class:`LoopStallSampler`): what a late tick's jitter does not say. Off by default: its thread takes the
  GIL every 2 ms, and in same-minute pairs at N = 25 the runs with it skipped more deadlines (36-47 against
  0-14): it finds where stalls come from, the runs without it measure them.

Targets: <= 300 us CPU per vehicle-tick; jitter p99 <= floor + 2 ms with no skipped deadline. The largest
N that holds both is reported. ``--json``: the last line is one JSON object (the summary).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from mission import eventloop  # noqa: E402 - after the path fix (run as a script)

TARGET_CPU_US = 300.0
TARGET_JITTER_OVER_FLOOR_US = 2000.0
GRID_M = 10.0


def pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if x.size else math.nan


# ------------------------------------------------------------------------------------------- helpers

def thread_cpu() -> dict[str, float]:
    """CPU seconds per thread of this process, summed by thread name (/proc/self/task/*/stat)."""
    hz = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    main = str(os.getpid())
    for tid in os.listdir("/proc/self/task"):
        try:
            stat = Path(f"/proc/self/task/{tid}/stat").read_text()
        except OSError:
            continue
        name = stat[stat.index("(") + 1:stat.rindex(")")]
        f = stat[stat.rindex(")") + 2:].split()
        key = "main (event loop)" if tid == main else name
        out[key] = out.get(key, 0.0) + (int(f[11]) + int(f[12])) / hz
    return out


#: what a process beside the app is, by its command line (process_tree_cpu)
_ROLES = (("sitl.cli", "emulator"), ("multiprocessing.spawn", "mocap"), ("--baseline-child", "idle loop"),
          ("while True", "load"))


def process_tree_cpu() -> dict[str, float]:
    """CPU seconds of every live descendant of this process, summed by role (the emulator children, their mocap
    processes, the idle loop, the CPU-bound load; /proc/*/stat and cmdline): with the app's own, where the
    machine's cores went."""
    hz = os.sysconf("SC_CLK_TCK")
    procs: dict[int, tuple[int, float]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
        except OSError:
            continue
        f = stat[stat.rindex(")") + 2:].split()
        procs[int(d)] = (int(f[1]), (int(f[11]) + int(f[12])) / hz)
    me = os.getpid()
    out: dict[str, float] = {}
    for pid, (_ppid, cpu) in procs.items():
        q, depth = pid, 0
        while q in procs and q != me and depth < 16:
            q, depth = procs[q][0], depth + 1
        if q != me or pid == me:
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        role = next((r for key, r in _ROLES if key in cmd), "other")
        out[role] = out.get(role, 0.0) + cpu
    return out


class LoopStallSampler:
    """Where the app's event loop was whenever it had not run for ``stall_s``.

    A callback on the loop every 2 ms is the heartbeat; a thread of its own reads the loop thread's stack
    (``sys._current_frames``) every 2 ms while the heartbeat is older than ``stall_s``. Consecutive stale samples
    are one stall; each is named by the innermost frame of this repository's code on the stack when it was
    first seen (or the innermost frame at all). A stall the sampler sees while the loop thread sits in a system
    call may be the process waiting for a CPU, not the call itself (another process ran), which the floor's
    loop in its own process then shows too."""

    def __init__(self, stall_s: float = 0.010, period_s: float = 0.002) -> None:
        self.stall_s, self.period_s = stall_s, period_s
        self.stalls: list[tuple[float, str, float]] = []  # (longest staleness seen, where, when it began)
        self._beat = 0.0
        self._running = False

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        import threading

        self._loop_thread = threading.get_ident()
        self._running = True
        self._beat = time.monotonic()

        def beat() -> None:
            self._beat = time.monotonic()
            if self._running:
                loop.call_later(self.period_s, beat)

        beat()
        threading.Thread(target=self._sample, name="stall-sampler", daemon=True).start()

    def stop(self) -> None:
        self._running = False

    def _sample(self) -> None:
        repo = str(REPO)
        current: list[Any] | None = None
        while self._running:
            time.sleep(self.period_s)
            stale = time.monotonic() - self._beat
            if stale < self.stall_s:
                current = None
                continue
            if current is None:  # a new stall: where is the loop thread (frames walked by hand: no source lines
                # read, the GIL held for microseconds; traceback.extract_stack's line cache made stalls of its own)
                frame = sys._current_frames().get(self._loop_thread)
                where, first = "", ""
                while frame is not None:
                    code = frame.f_code
                    name = code.co_filename
                    if not first:
                        first = f"{Path(name).name}:{frame.f_lineno} {code.co_name}"
                    if name.startswith(repo) and "site-packages" not in name and "/bench/" not in name:
                        where = f"{name[len(repo) + 1:]}:{frame.f_lineno} {code.co_name}"
                        break
                    frame = frame.f_back
                current = [stale, where or first or "?"]
                self.stalls.append((stale, current[1], time.monotonic()))
            else:
                current[0] = stale
                self.stalls[-1] = (stale, current[1], self.stalls[-1][2])

    def summary(self, t0: float = -math.inf, t1: float = math.inf) -> dict[str, Any]:
        """The stalls that began within [t0, t1] (local monotonic time)."""
        by: dict[str, list[float]] = {}
        inside = [(s, w) for s, w, t in self.stalls if t0 <= t <= t1]
        for s, where in inside:
            by.setdefault(where, []).append(s)
        top = sorted(by.items(), key=lambda kv: -max(kv[1]))[:5]
        return {"stalls": len(inside), "stall_max_ms": max((s for s, _ in inside), default=0.0) * 1e3,
                "stall_where": [{"where": w, "n": len(v), "max_ms": round(max(v) * 1e3, 1)} for w, v in top]}


def early_starts(jitter_s: np.ndarray, prefix: str = "") -> dict[str, float]:
    """The ticks that started before their deadline (negative jitter): their share and the earliest, in us.
    uvloop's timers are libuv's, in whole milliseconds from a time cached at the start of each loop iteration,
    so a tick can wake up to ~1.5 ms early (asyncio's own loop does not); the jitter is signed, so these pull
    its p50 down and leave its p99 alone. Shown so that a p50 under the floor's is read for what it is."""
    j = jitter_s[np.isfinite(jitter_s)]
    if not j.size:
        return {f"{prefix}early_fraction": math.nan, f"{prefix}earliest_us": math.nan}
    return {f"{prefix}early_fraction": float((j < 0).mean()), f"{prefix}earliest_us": float(min(0.0, j.min())) * 1e6}


def loop_kind(choice: str) -> str:
    """What ``--event-loop`` resolves to here: uvloop or asyncio."""
    return "asyncio" if eventloop.loop_factory(choice) is None else "uvloop"


def reference_work() -> float:
    """A fixed piece of interpreter-bound work (float arithmetic, a dict and a list, builtin calls: what a Python
    tick is made of; ~50 us on this 2-core VM); returns a value so nothing is skipped.

    The idle loop beside the app runs it once a tick and times it (thread CPU): the machine's speed over the very
    minutes of the measurement. A shared VM's speed drifts by more than the differences a change makes (the
    same tree gave 341-538 us per vehicle-tick within ten minutes); the app's CPU per vehicle-tick divided by this
    (``cpu_per_vehicle_tick_ref``) is what compares across runs and machines."""
    acc: dict[int, float] = {}
    xs: list[float] = []
    s = 0.0
    for i in range(100):
        s = s * 0.999 + i * 1e-3
        acc[i & 7] = acc.get(i & 7, 0.0) + math.hypot(s, i)
        xs.append(s)
    return s + sum(acc.values()) + max(xs)


def baseline_child(duration_s: float, out_path: str, event_loop: str = "auto") -> int:
    """An empty 50 Hz deadline schedule in a process of its own: the jitter the machine imposes on any loop, and
    the CPU time of :func:`reference_work` run once a tick after the jitter is taken (the machine's speed)."""
    from mission.config import AppConfig
    from mission.timing import MonotonicClock, TickSchedule

    # at the app's priority (app.nice; their session's scheduling group is the app's, which raises it while it
    # flies): the floor of a loop run as the app is, not of one the app's own priority pushes aside
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, AppConfig().nice)

    ref: list[float] = []

    async def run() -> list[float]:
        sched = TickSchedule(MonotonicClock(), 50.0)
        jit = []
        t_end = time.monotonic() + duration_s
        clock = time.thread_time
        while time.monotonic() < t_end and not Path(out_path + ".stop").exists():
            jit.append((await sched.next()).jitter_s)
            c0 = clock()
            reference_work()
            ref.append(clock() - c0)
        return jit

    jit = np.asarray(eventloop.run(run(), event_loop))  # the app's loop kind: its floor
    ref_s = np.asarray(ref[50:] or ref)  # the first second out (imports settling, the app's start-up beside)
    Path(out_path).write_text(json.dumps({"jitter_p50_us": pct(jit, 50) * 1e6, "jitter_p99_us": pct(jit, 99) * 1e6,
                                          "jitter_max_us": float(jit.max()) * 1e6 if jit.size else math.nan,
                                          "ticks": int(jit.size), "ref_work_p50_us": pct(ref_s, 50) * 1e6,
                                          **early_starts(jit, "floor_")}))
    return 0


def fleet_mission(n: int, duration_s: float, log_dir: Path, backend: str, fleet_obstacles: bool,
                  arm_loop_check_s: float = 0.0) -> Any:
    """N vehicles (the demo's three kinds in turn), each on its own circle on a GRID_M grid. The app's arming loop
    check is off unless ``arm_loop_check_s`` > 0: the bench measures a loop that does not keep its rate too (the app
    would refuse to arm there: ``--arm-loop-check 1`` shows it)."""
    from mission.config import parse_config
    from mission.demo import embedded_config_path

    raw = tomllib.loads(embedded_config_path().read_text(encoding="utf-8"))
    kinds = raw["vehicles"]
    side = max(1, math.ceil(math.sqrt(n)))
    vehicles = []
    for i in range(n):
        v = json.loads(json.dumps(kinds[i % len(kinds)]))
        v["name"] = f"v{i:03d}"
        cx, cy = GRID_M * (i % side), GRID_M * (i // side)
        v["reference"]["center_enu_m"] = [cx, cy]
        if backend == "perfect":
            v.update(link="sim", backend="perfect")
        vehicles.append(v)
    doc = {"version": 1, "name": f"bench.fleet N={n}",
           "run": {**raw["run"], "duration_s": duration_s, "log_dir": str(log_dir)},
           "safety": raw["safety"], "mocap": raw["mocap"],
           "app": {"live_view": False, "track_wait_s": 20.0, "fleet_obstacles": fleet_obstacles,
                   "connect_timeout_s": 30.0, "ready_timeout_s": 30.0, "arm_loop_check_s": arm_loop_check_s},
           "obstacles": raw["obstacles"], "vehicles": vehicles}
    return parse_config(doc, f"bench.fleet N={n}")


class Sampler:
    """Process CPU, thread CPU and vehicle-ticks while the app runs; marks the window where all vehicles track."""

    def __init__(self, app: Any) -> None:
        self.app = app
        self.window: dict[str, Any] = {}

    def ticks(self) -> int:
        """The ticks that streamed a setpoint (or were meant to): the arming loop check's dry ticks are not counted,
        their CPU is (the all-in figure is the higher for it)."""
        return sum(r.counters["ticks"] - r.counters.get("dry_ticks", 0) for r in self.app.runners)

    def dry_ticks(self) -> int:
        return sum(r.counters.get("dry_ticks", 0) for r in self.app.runners)

    async def run(self) -> None:
        n = len(self.app.cfg.vehicles)
        while True:
            runners = self.app.runners
            tracking = len(runners) == n and all(r.phase == "track" for r in runners)
            if tracking and "cpu0" not in self.window:
                self.window.update(cpu0=time.process_time(), ticks0=self.ticks(), t0=time.monotonic(),
                                   threads0=thread_cpu(), tree0=process_tree_cpu())
            elif not tracking and "cpu0" in self.window and "cpu1" not in self.window:
                self.window.update(cpu1=time.process_time(), ticks1=self.ticks(), t1=time.monotonic(),
                                   threads1=thread_cpu(), tree1=process_tree_cpu())
            ticks = self.ticks() + self.dry_ticks()
            if ticks and "cpu_first_tick" not in self.window:  # the split of the all-in CPU (to 50 ms)
                self.window["cpu_first_tick"] = time.process_time()
            if ticks != self.window.get("last_ticks", 0):
                self.window.update(last_ticks=ticks, cpu_last_tick=time.process_time())
            await asyncio.sleep(0.05)


#: the CPUs this process may run on at start (what --pin splits, and what the idle loop keeps)
ALL_CPUS: set[int] = set(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else set()


def pin_threads(pid: int, cpus: set[int], *, descendants: bool = False) -> int:
    """Every thread of process ``pid`` (and, with ``descendants``, of its children, their children...) onto
    ``cpus`` (Linux sched_setaffinity per thread: a process's existing threads keep their own mask, threads
    created later inherit their creator's). Returns the threads pinned; a thread gone meanwhile is skipped."""
    n = 0
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return 0
    kids: list[int] = []
    for tid in tids:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(int(tid), cpus)
            n += 1
        if descendants:
            with contextlib.suppress(OSError, ValueError):
                kids += [int(c) for c in Path(f"/proc/{pid}/task/{tid}/children").read_text().split()]
    for kid in kids:
        n += pin_threads(kid, cpus, descendants=True)
    return n


async def fly(cfg: Any, backend: str, per_emulator: int, work: Path, stall_sampler: bool = False,
              pin: bool = False) -> tuple[Any, dict[str, Any], dict[str, Any], Any]:
    """Fly cfg; returns (result, all-in numbers, tracking-window numbers, the app). ``pin``: the app on the first
    CPU, the emulators and the mocap on the last (``--pin``)."""
    from mission.app import MissionApp
    from mission.runctl import cancel_and_wait

    cpus = sorted(ALL_CPUS)
    pin = pin and len(cpus) >= 2
    if pin:  # before any thread of the app exists (the Zenoh session's, the flight logs' writers inherit it)
        pin_threads(os.getpid(), {cpus[0]})
    async with contextlib.AsyncExitStack() as stack:
        links: dict[str, Any] = {}
        world = None
        if backend == "emulator":
            names = [v.name for v in cfg.vehicles]
            from mission.emulator_process import emulator_process

            endpoints = []
            groups = [names[i:i + per_emulator] for i in range(0, len(names), per_emulator)]
            children = await asyncio.gather(*(stack.enter_async_context(
                emulator_process(cfg, vehicles=g, obstacles=(k == 0), work_dir=work / f"sitl{k}"))
                for k, g in enumerate(groups)))
            for em in children:
                links.update(em.links)
                endpoints.append(em.zenoh_endpoint)
                if pin:  # the emulator, its mocap child and every thread of theirs
                    pin_threads(em.process.pid, {cpus[-1]}, descendants=True)
            import dataclasses

            sysids = {}
            for em in children:
                sysids.update({v.name: v.system_id for v in em.cfg.vehicles if v.name in em.links})
            cfg = dataclasses.replace(cfg, zenoh=dataclasses.replace(children[0].cfg.zenoh, connect=tuple(endpoints)),
                                      vehicles=tuple(dataclasses.replace(v, system_id=sysids.get(v.name, v.system_id))
                                                     for v in cfg.vehicles))
        else:
            from mission.timing import LoopClock
            from sim.perfect_autopilot import PerfectWorld

            world = PerfectWorld(cfg, LoopClock())
            links.update(world.links)
        app = MissionApp(cfg, links=links, run_dir=work / "run", plots=False,
                         feed=world if world is not None else None)
        if world is not None:
            world.attach(app.hub.on_sample)
        sampler = Sampler(app)
        watch = asyncio.ensure_future(sampler.run())
        stalls = LoopStallSampler()
        cpu0, t0 = time.process_time(), time.monotonic()
        try:
            if stall_sampler:
                stalls.start(asyncio.get_running_loop())
            result = await app.run()
        finally:
            stalls.stop()
            await cancel_and_wait(watch)
        allin = {"cpu_s": time.process_time() - cpu0, "cpu0": cpu0, "wall_s": time.monotonic() - t0,
                 "ticks": sampler.ticks(),
                 "dry_ticks": sampler.dry_ticks(), "stalls": stalls.summary(),
                 "stalls_tracking": stalls.summary(sampler.window.get("t0", math.inf), sampler.window.get("t1", -math.inf)),
                 # from the end of the all-tracking window on (landings, stops; the CSV export at the very end too)
                 "stalls_after": stalls.summary(sampler.window.get("t1", math.inf), math.inf)}
        return result, allin, sampler.window, app


def jitter_by_fleet_phase(run_dir: Path) -> dict[str, dict[str, float]]:
    """Tick jitter p50/p99/max and the ticks over 10 ms late, from every vehicle's flight.bin, in three spans of
    the fleet's flight: before every vehicle tracked (takeoffs), while every vehicle tracked, and after the first
    one stopped tracking (landings, and what the first to finish do while the others still fly)."""
    from mission.binlog import read_binlog

    logs = []
    for path in sorted(run_dir.glob("*/flight.bin")):
        d = read_binlog(path)
        cols = list(d.numeric)
        k = d.text.index("phase")
        track_code = [i for i, t in enumerate(d.strings[k]) if t == "track"]
        tracking = np.isin(d.codes[:, k], track_code)
        t = d.values[:, cols.index("t_mono_s")]
        logs.append((t, d.values[:, cols.index("jitter_s")], tracking))
    if not logs or not all(tr.any() for _, _, tr in logs):
        return {}
    w0 = max(float(t[tr].min()) for t, _, tr in logs)
    w1 = min(float(t[tr].max()) for t, _, tr in logs)
    spans = {"before all tracked": lambda t: t < w0, "all tracking": lambda t: (t >= w0) & (t <= w1),
             "after the first finished": lambda t: t > w1}
    out: dict[str, dict[str, float]] = {}
    for name, sel in spans.items():
        j = np.concatenate([jit[sel(t) & np.isfinite(jit)] for t, jit, _ in logs])
        if j.size:
            out[name] = {"ticks": int(j.size), "p50_us": pct(j, 50) * 1e6, "p99_us": pct(j, 99) * 1e6,
                         "max_us": float(j.max()) * 1e6, "late_10ms": int((j > 0.010).sum())}
    return out


def run_one(n: int, args: argparse.Namespace) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix=f"coneguard-fleet{n}-"))
    cfg = fleet_mission(n, args.duration, work / "runs", args.backend, args.fleet_obstacles, args.arm_loop_check)
    base_out = work / "baseline.json"
    base = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--baseline-child", str(base_out),
                             "--duration", str(args.duration + 120.0), "--event-loop", args.event_loop], cwd=str(REPO),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if hasattr(os, "sched_getaffinity"):  # the floor's loop free on every CPU (a --pin run before left us on one)
        pin_threads(base.pid, ALL_CPUS)
    try:
        result, allin, win, app = eventloop.run(fly(cfg, args.backend, args.per_emulator, work, args.stalls, args.pin),
                                                  args.event_loop)
    finally:
        Path(str(base_out) + ".stop").write_text("")
        try:
            base.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            base.kill()
            base.wait(timeout=5.0)
    floor = json.loads(base_out.read_text()) if base_out.exists() else {}
    by_phase = jitter_by_fleet_phase(work / "run")
    if not args.keep:  # the flight logs of 50 vehicles are ~100 MB
        shutil.rmtree(work, ignore_errors=True)
    jit = np.concatenate([r.jitter.values() for r in app.runners]) if app.runners else np.zeros(0)
    work_s = np.concatenate([r.compute.values() for r in app.runners]) if app.runners else np.zeros(0)
    lat = np.concatenate([r.latency.values() for r in app.runners]) if app.runners else np.zeros(0)
    skipped = sum(r.counters["skipped_deadlines"] for r in app.runners)
    completed = sum(1 for v in result.vehicles if v.completed)
    out: dict[str, Any] = {
        "vehicles": n, "backend": args.backend, "completed": completed, "vehicle_ticks": allin["ticks"],
        "dry_ticks": allin["dry_ticks"],
        "cpu_per_vehicle_tick_us": allin["cpu_s"] / allin["ticks"] * 1e6 if allin["ticks"] else math.nan,
        "app_cpu_s": allin["cpu_s"], "wall_s": allin["wall_s"],
        "jitter_p50_us": pct(jit, 50) * 1e6, "jitter_p99_us": pct(jit, 99) * 1e6,
        "jitter_max_us": float(jit.max()) * 1e6 if jit.size else math.nan, **early_starts(jit),
        "floor_early_fraction": floor.get("floor_early_fraction", math.nan),
        "floor_earliest_us": floor.get("floor_earliest_us", math.nan),
        "floor_p50_us": floor.get("jitter_p50_us", math.nan), "floor_p99_us": floor.get("jitter_p99_us", math.nan),
        "ref_work_p50_us": floor.get("ref_work_p50_us", math.nan),
        "skipped_deadlines": skipped,
        "tick_work_p50_us": pct(work_s, 50) * 1e6, "tick_work_p99_us": pct(work_s, 99) * 1e6,
        "sample_to_setpoint_p50_us": pct(lat, 50) * 1e6, "sample_to_setpoint_p99_us": pct(lat, 99) * 1e6,
        "errors": sorted({v.error for v in result.vehicles if v.error})[:3],
        "loop_stalls": allin["stalls"], "loop_stalls_tracking": allin["stalls_tracking"],
        "loop_stalls_after": allin["stalls_after"],
        "jitter_by_fleet_phase": by_phase,
    }
    if "cpu_first_tick" in win:  # where the all-in CPU went: before the first tick, while any ticked, after
        out["cpu_split_s"] = {"before_first_tick": win["cpu_first_tick"] - allin["cpu0"],
                              "ticking": win["cpu_last_tick"] - win["cpu_first_tick"],
                              "after_last_tick": allin["cpu0"] + allin["cpu_s"] - win["cpu_last_tick"],
                              "tracking_window": win.get("cpu1", math.nan) - win.get("cpu0", math.nan)}
    if "cpu1" in win:
        dt = win["ticks1"] - win["ticks0"]
        out["steady_cpu_per_vehicle_tick_us"] = (win["cpu1"] - win["cpu0"]) / dt * 1e6 if dt else math.nan
        out["steady_window_s"] = win["t1"] - win["t0"]
        span = win["t1"] - win["t0"]
        if span > 0:  # cores busy over the window: the app's and its children's, by role
            cores = {"app": (win["cpu1"] - win["cpu0"]) / span}
            for k in sorted(win["tree1"]):
                cores[k] = (win["tree1"][k] - win["tree0"].get(k, 0.0)) / span
            out["cores_busy_tracking"] = cores
        th = {k: win["threads1"].get(k, 0.0) - win["threads0"].get(k, 0.0) for k in win["threads1"]}
        out["threads_cpu_per_vehicle_tick_us"] = {k: v / dt * 1e6 for k, v in sorted(th.items(), key=lambda kv: -kv[1])
                                                  if v > 0} if dt else {}
    ref_us = out["ref_work_p50_us"]
    out["cpu_per_vehicle_tick_ref"] = out["cpu_per_vehicle_tick_us"] / ref_us if ref_us > 0 else math.nan
    out["steady_cpu_per_vehicle_tick_ref"] = (out.get("steady_cpu_per_vehicle_tick_us", math.nan) / ref_us
                                              if ref_us > 0 else math.nan)
    out["cpu_holds"] = bool(out["cpu_per_vehicle_tick_us"] <= TARGET_CPU_US)
    out["timing_holds"] = bool(skipped == 0 and out["jitter_p99_us"] <= out["floor_p99_us"] + TARGET_JITTER_OVER_FLOOR_US)
    out["holds"] = out["cpu_holds"] and out["timing_holds"]
    return out


def print_row(r: dict[str, Any]) -> None:
    print(f"N={r['vehicles']:<3d} {r['backend']:<8} done {r['completed']:>3d}/{r['vehicles']:<3d} "
          f"CPU/vehicle-tick all-in {r['cpu_per_vehicle_tick_us']:7.0f} us, steady "
          f"{r.get('steady_cpu_per_vehicle_tick_us', math.nan):7.0f} us | jitter p50/p99/max "
          f"{r['jitter_p50_us']:6.0f}/{r['jitter_p99_us']:6.0f}/{r['jitter_max_us']:6.0f} us "
          f"(floor {r['floor_p50_us']:5.0f}/{r['floor_p99_us']:6.0f}) | skipped {r['skipped_deadlines']:4d} | "
          f"tick work p50/p99 {r['tick_work_p50_us']:5.0f}/{r['tick_work_p99_us']:6.0f} us | sample->setpoint "
          f"p50/p99 {r['sample_to_setpoint_p50_us']:6.0f}/{r['sample_to_setpoint_p99_us']:6.0f} us | "
          f"{'HOLDS' if r['holds'] else 'misses'}", flush=True)
    if r.get("early_fraction", 0) > 0 or r.get("floor_early_fraction", 0) > 0:
        print(f"       ticks started before their deadline (signed jitter): {r['early_fraction']:.0%}, up to "
              f"{-r['earliest_us']:.0f} us early (floor: {r['floor_early_fraction']:.0%}, up to "
              f"{-r['floor_earliest_us']:.0f} us)", flush=True)
    sp = r.get("cpu_split_s")
    if sp:
        print(f"       all-in CPU split (s): before the first tick {sp['before_first_tick']:.2f}, while ticking "
              f"{sp['ticking']:.2f} (of which every vehicle tracking {sp['tracking_window']:.2f}), after the last "
              f"tick {sp['after_last_tick']:.2f}", flush=True)
    if math.isfinite(r.get("ref_work_p50_us", math.nan)):
        print(f"       machine speed: the reference work took {r['ref_work_p50_us']:.1f} us (p50, beside); CPU per "
              f"vehicle-tick in its units: all-in {r['cpu_per_vehicle_tick_ref']:.1f}, steady "
              f"{r['steady_cpu_per_vehicle_tick_ref']:.1f}", flush=True)
    spans = r.get("jitter_by_fleet_phase")
    if spans:
        print("       jitter p50/p99/max us (ticks > 10 ms late) by span: " + "; ".join(
            f"{k} {v['p50_us']:.0f}/{v['p99_us']:.0f}/{v['max_us']:.0f} ({v['late_10ms']} of {v['ticks']})"
            for k, v in spans.items()), flush=True)
    cores = r.get("cores_busy_tracking")
    if cores:
        print(f"       cores busy while all tracked (of {os.cpu_count()}): "
              + ", ".join(f"{k} {v:.2f}" for k, v in cores.items()) + f"; in all {sum(cores.values()):.2f}", flush=True)
    th = r.get("threads_cpu_per_vehicle_tick_us")
    if th:
        print("       per thread (us per vehicle-tick, tracking window): "
              + ", ".join(f"{k} {v:.0f}" for k, v in list(th.items())[:6]), flush=True)
    for label, key in (("the whole run", "loop_stalls"), ("while all tracked", "loop_stalls_tracking"),
                       ("after the first finished", "loop_stalls_after")):
        st = r.get(key) or {}
        if st.get("stalls"):
            print(f"       loop stalls > 10 ms, {label}: {st['stalls']}, longest {st['stall_max_ms']:.0f} ms; where "
                  "(longest first): " + "; ".join(f"{w['where']} x{w['n']} (max {w['max_ms']:.0f} ms)"
                                                 for w in st["stall_where"][:5]), flush=True)
    if r["errors"]:
        print(f"       errors: {r['errors']}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", default="1,10,25,50", help="comma-separated fleet sizes (default 1,10,25,50)")
    ap.add_argument("--duration", type=float, default=20.0, help="tracking time per vehicle (s), default 20")
    ap.add_argument("--backend", choices=("emulator", "perfect"), default="emulator")
    ap.add_argument("--per-emulator", type=int, default=25, help="vehicles per emulator child (default 25)")
    ap.add_argument("--load", type=int, default=0, help="CPU-bound processes beside the bench (default 0)")
    ap.add_argument("--fleet-obstacles", action="store_true",
                    help="every vehicle is an obstacle row of every other (app.fleet_obstacles); default off")
    ap.add_argument("--event-loop", choices=eventloop.EVENT_LOOPS, default="auto",
                    help="the app's event loop (auto: uvloop where installed, else asyncio; mission.eventloop)")
    ap.add_argument("--arm-loop-check", type=float, default=0.0, metavar="S",
                    help="the app's arming loop check window (app.arm_loop_check_s; default 0 here: off)")
    ap.add_argument("--stalls", action="store_true",
                    help="sample where the app's loop was whenever it did not run for 10 ms (LoopStallSampler; its "
                         "thread takes the GIL every 2 ms, which itself delays the loop on a loaded machine: a "
                         "diagnosis, not a measurement)")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON line at the end")
    ap.add_argument("--keep", action="store_true", help="keep each run's work directory (flight logs, emulator "
                                                         "output) under the temporary directory; default: removed")
    ap.add_argument("--pin", action="store_true",
                    help="the app's process on the first CPU, the emulators and the mocap on the last (Linux; the "
                         "idle loop is left free): the layout as deployed, where the autopilots and the mocap are "
                         "other computers, and a companion computer gives its control process a core of its own "
                         "(taskset, systemd CPUAffinity=); default off")
    ap.add_argument("--baseline-child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.baseline_child:
        return baseline_child(args.duration, args.baseline_child, args.event_loop)
    sizes = [int(s) for s in args.vehicles.split(",") if s.strip()]
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    rows = []
    try:
        print(f"bench.fleet: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}, {args.load} CPU-bound "
              f"process(es) beside, backend {args.backend}, {args.duration:g} s tracking, fleet obstacles "
              f"{'on' if args.fleet_obstacles else 'off'}, event loop {loop_kind(args.event_loop)}"
              + (f", pinned: app on CPU {min(ALL_CPUS)}, emulators and mocap on CPU {max(ALL_CPUS)}"
                 if args.pin and len(ALL_CPUS) >= 2 else ""), flush=True)
        for n in sizes:
            r = run_one(n, args)
            rows.append(r)
            print_row(r)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    held = [r["vehicles"] for r in rows if r["holds"]]
    # each half on its own too: "None" for both together must not hide that one of them holds (or which)
    timing_held = [r["vehicles"] for r in rows if r["timing_holds"]]
    cpu_held = [r["vehicles"] for r in rows if r["cpu_holds"]]
    summary = {"bench": "fleet", "cpus": os.cpu_count(), "load": args.load, "backend": args.backend,
               "duration_s": args.duration, "fleet_obstacles": args.fleet_obstacles, "rows": rows,
               "pinned": bool(args.pin and len(ALL_CPUS) >= 2),
               "largest_n_that_holds": max(held) if held else None,
               "largest_n_timing_holds": max(timing_held) if timing_held else None,
               "largest_n_cpu_holds": max(cpu_held) if cpu_held else None,
               "targets": {"cpu_per_vehicle_tick_us": TARGET_CPU_US,
                           "jitter_p99_over_floor_us": TARGET_JITTER_OVER_FLOOR_US, "skipped_deadlines": 0}}
    print(f"largest N that holds (<= {TARGET_CPU_US:g} us CPU per vehicle-tick all-in, jitter p99 <= floor + "
          f"{TARGET_JITTER_OVER_FLOOR_US / 1e3:g} ms, no skipped deadline): {summary['largest_n_that_holds']}")
    print(f"  each half alone: timing (jitter and no skipped deadline) holds up to N = "
          f"{summary['largest_n_timing_holds']}; CPU holds up to N = {summary['largest_n_cpu_holds']} "
          f"(of the sizes run: {', '.join(str(r['vehicles']) for r in rows)})")
    if args.json:
        print(json.dumps(summary, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
