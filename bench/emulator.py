"""Emulator capacity benchmark (``python -m bench.emulator [--json] [--quick]``).

Three measurements, all in this one process:

1. **Physics alone**: SimVehicle stepping at 200 Hz (RK4 of the true native models, inner loops,
   matched disturbance, d_bar > 0) without any I/O; reports the real-time factor (simulated seconds
   per wall second) per vehicle kind, and how many vehicles one core could step in real time.
2. **Full emulator**: the protocol half's ``sitl.emulator.Emulator`` with N vehicles, physics at
   200 Hz, every telemetry stream at its nominal rate, plus the mocap publishing every body at
   120 Hz over Zenoh; a real UDP client on 127.0.0.1 per vehicle (answering the PX4-SITL style
   "vehicle sends to 14540 + i" scheme) counts received messages per id and second. N grows until a
   vehicle falls under 95 % of a nominal rate or the physics under 95 % of 200 steps/s. ``--setpoints 50``:
   the vehicles fly in their offboard mode and the client streams each one the app's setpoints at 50 Hz
   (staggered over the period as the app's ticks): the emulator's load when an app flies the fleet.
3. **Setpoint handling**: what one SET_POSITION_TARGET_LOCAL_NED costs the emulator, per vehicle kind and
   firmware with the app's type_masks: pymavlink's decode of the frame (the baseline of the same run) and the
   vehicle's handling (target check, the firmware's acceptance rules, frame and ENU conversion, the physics
   target), CPU per setpoint. A fleet of N vehicles at 50 Hz pays this 50 N times a second.

The first two report the emulator process's CPU time per vehicle and physics step (``process_time`` over the
window / (vehicles x steps)): unlike the rates, it does not depend on how much of a core the
process got. ``--load K`` starts K CPU-bound processes (``while True: pass``) beside the run, as a
busy companion computer; ``--vehicles N`` measures one fleet size instead of searching; ``--nice -10``
measures in a session of its own at that priority, as ``mission.emulator_process`` runs the emulator
child (and its mocap), the CPU-bound processes staying at the default priority.

Speeds are wall-clock and machine dependent; the numbers are reported, never asserted.
The last line with ``--json`` is one JSON object with every number.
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
from collections import Counter
from typing import Any

PHYSICS_RATE_HZ = 200.0
MOCAP_RATE_HZ = 120.0
RATE_FRACTION = 0.95


# ---------------------------------------------------------------------- physics alone


def _moving_vehicle(kind: str, i: int) -> Any:
    from sitl.vehicle import SimVehicle, SimVehicleParams

    v = SimVehicle(SimVehicleParams(kind, d_bar=0.2, noise_p_std_m=0.01, noise_v_std_mps=0.02, seed=i),  # type: ignore[arg-type]
                   p_enu_m=(float(i), 0.0, 0.0))
    v.arm()
    if kind == "quadrotor":
        v.takeoff(2.0)
        v.step(3.0)
        v.set_accel_target([0.3, 0.2])  # accelerate: every loop branch of a flying quad runs
    else:
        v.set_body_velocity_target(0.2 if kind == "diffdrive" else 1.5, 0.0, 0.0, 0.5)
    return v


def bench_physics(kinds: tuple[str, ...], n_vehicles: int, sim_s: float, batched: bool = True) -> list[dict[str, Any]]:
    """Step n vehicles of each kind by 1/200 s for sim_s (one by one, or ``step_batch`` as the
    emulator does); the RTF of the group and the CPU per vehicle-step."""
    try:
        from sitl.vehicle import step_batch
    except ImportError:  # a baseline tree without batched physics: only the one-by-one row
        if batched:
            return []
        step_batch = None  # type: ignore[assignment]

    rows = []
    dt = 1.0 / PHYSICS_RATE_HZ
    steps = int(round(sim_s * PHYSICS_RATE_HZ))
    for kind in kinds:
        fleet = [_moving_vehicle(kind, i) for i in range(n_vehicles)]
        for v in fleet:
            v.step(0.05)  # warm-up (allocations, caches)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(steps):
            if batched:
                step_batch(fleet, dt)
            else:
                for v in fleet:
                    v.step(dt)
            for v in fleet:
                v.reported()  # what a telemetry send would read
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        rtf_group = sim_s / wall
        rows.append({
            "kind": kind,
            "vehicles": n_vehicles,
            "sim_s": sim_s,
            "wall_s": wall,
            "rtf_group": rtf_group,
            "us_per_step": wall / (steps * n_vehicles) * 1e6,
            "cpu_us_per_step": cpu / (steps * n_vehicles) * 1e6,
            "batched": batched,
            "vehicles_realtime_1core": rtf_group * n_vehicles,
        })
    return rows


# ---------------------------------------------------------------------- the emulator loop in virtual time


async def _cpu_virtual(n: int, steps: int) -> dict[str, Any]:
    from sitl.emulator import Emulator, VehicleSpec

    class Clock:
        t = 1000.0

        def __call__(self) -> float:
            return self.t

    clk = Clock()
    sinks = []
    for _ in range(n):
        s_ = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s_.bind(("127.0.0.1", 0))
        s_.setblocking(False)
        sinks.append(s_)
    kinds = ("quadrotor", "ackermann", "diffdrive")
    specs = [VehicleSpec(kind=kinds[i % 3], autopilot=("px4", "ardupilot")[(i // 3) % 2], instance=i, system_id=i + 1,
                         name=f"v{i}", port=sinks[i].getsockname()[1]) for i in range(n)]
    emu = Emulator(specs, physics_rate_hz=PHYSICS_RATE_HZ, clock=clk)
    try:
        for v in emu.vehicles:
            await v.open()
            v.sim.arm()
            if v.sim.kind == "quadrotor":
                v.sim.takeoff(2.0)
            else:
                v.sim.set_body_velocity_target(0.2, 0.0, 0.0, 0.3)
        dt = 1.0 / PHYSICS_RATE_HZ

        def drain() -> None:
            for sk in sinks:
                try:
                    while True:
                        sk.recv(65536)
                except BlockingIOError:
                    pass

        cpu = 0.0
        tx0 = 0
        for k in range(steps + 200):  # 200 warm-up steps
            if k == 200:
                tx0 = sum(v.counters["tx_packets"] for v in emu.vehicles)
            clk.t += dt
            c0 = time.process_time()
            step = getattr(emu, "_step_physics", None)
            if step is not None:
                step(dt)
            else:  # an emulator without batched physics (a baseline tree): one vehicle at a time
                for v in emu.vehicles:
                    v.sim.step(dt)
            for v in emu.vehicles:
                v.tick(clk.t)
            if k >= 200:
                cpu += time.process_time() - c0
            drain()
        tx = sum(v.counters["tx_packets"] for v in emu.vehicles) - tx0
    finally:
        for v in emu.vehicles:
            v.close()
        for sk in sinks:
            sk.close()
    us = cpu / (steps * n) * 1e6
    return {"vehicles": n, "steps": steps, "cpu_us_per_vehicle_step": us, "msgs_per_vehicle_s": tx / (n * steps * dt),
            "vehicles_per_core_at_200hz": 1e6 / (us * PHYSICS_RATE_HZ)}


def bench_cpu_virtual(n: int, steps: int) -> dict[str, Any]:
    """CPU per vehicle and physics step of the emulator loop (physics + autopilot ticks + telemetry,
    real UDP sends) driven in virtual time: no sleeping, so the number does not depend on how much
    of a core the process gets; the receiving sockets are drained outside the measured time."""
    return asyncio.run(_cpu_virtual(n, steps))


# ---------------------------------------------------------------------- mocap publishing cost


#: the app's setpoints per vehicle kind and firmware (links.mavlink.masks): frame, type_mask and NED fields
#: (x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate) as mission.vehicles sends them
SETPOINT_CASES = (
    ("quadrotor", "px4", 1, 0xD3B, (0.0, 0.0, -1.5, 0.0, 0.0, 0.0, 0.3, -0.2, 0.0, 0.0, 0.0)),  # accel xy + z
    ("quadrotor", "ardupilot", 1, 0xC3F, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3, -0.2, 0.0, 0.0, 0.0)),  # accel
    ("ackermann", "px4", 1, 0xDC7, (0.0, 0.0, 0.0, 0.5, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),  # velocity
    ("ackermann", "ardupilot", 8, 0x5C7, (0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1)),  # speed + yaw rate
    ("diffdrive", "px4", 1, 0xDC7, (0.0, 0.0, 0.0, 0.5, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)),
    ("diffdrive", "ardupilot", 8, 0x5C7, (0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1)),
)


def bench_setpoints(n: int, rounds: int = 5) -> list[dict[str, Any]]:
    """CPU per SET_POSITION_TARGET_LOCAL_NED in the emulator, per vehicle kind and firmware, with the app's
    masks: ``decode`` (pymavlink's MAVLink.decode of the frame, what sitl.endpoint runs first; the baseline
    of the same run) and ``handle`` (EmulatedVehicle._on_message: target check, the firmware's acceptance
    rules, the frame and ENU conversion, the physics target). The vehicle is armed and in its offboard mode,
    so every setpoint is accepted and applied (checked). Best of ``rounds`` blocks of ``n``, process CPU time."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from sitl.emulator import VehicleSpec, default_sim_factory
    from sitl.events import EventSink
    from sitl.mavlink_vehicle import EmulatedVehicle

    def best_us(fn: Any) -> float:
        best = math.inf
        for _ in range(rounds):
            t0 = time.process_time()
            for _ in range(n):
                fn()
            best = min(best, time.process_time() - t0)
        return best / n * 1e6

    rows = []
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    for kind, ap, frame, mask, f in SETPOINT_CASES:
        spec = VehicleSpec(kind=kind, autopilot=ap, system_id=7)  # type: ignore[arg-type]
        v = EmulatedVehicle(spec, default_sim_factory(spec), EventSink(None))
        v.sim.arm()
        v.sim.step(0.05)
        v.set_mode(v.autopilot.offboard_mode, "bench")
        packet = bytes(mavlink.MAVLink_set_position_target_local_ned_message(
            0, 7, 1, frame, mask, *f).pack(gcs))
        rx = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
        msg = rx.decode(bytearray(packet))
        addr = ("127.0.0.1", 14550)
        for _ in range(200):  # warm: the first calls of a path build its caches
            rx.decode(bytearray(packet))
            v._on_message(msg, addr)
        decode_us = best_us(lambda: rx.decode(bytearray(packet)))
        before = v.counters["setpoints_accepted"]
        handle_us = best_us(lambda: v._on_message(msg, addr))
        accepted = v.counters["setpoints_accepted"] - before
        rows.append({"kind": kind, "autopilot": ap, "type_mask": f"0x{mask:03X}", "frame": frame,
                     "decode_us": decode_us, "handle_us": handle_us, "handle_per_decode": handle_us / decode_us,
                     "accepted": accepted, "sent": n * rounds, "target": v.sim.target_kind})
    return rows


def bench_mocap(n_bodies: int, ticks: int) -> dict[str, Any]:
    """Cost of one MocapPublisher tick on the loop that also steps the physics (JSON, a live subscriber)."""
    from links.zenoh_feed import open_session
    from sitl.endpoint import free_loopback_port
    from sitl.mocap import MocapObstacle, MocapPublisher, MocapSettings
    from sim.scripted import Circle

    ep = f"tcp/127.0.0.1:{free_loopback_port(socket.SOCK_STREAM)}"
    obstacles = [MocapObstacle(f"b{i}", 0.2, Circle((0.0, 0.0), 1.0 + i, 0.3)) for i in range(n_bodies)]
    pub = MocapPublisher(MocapSettings(listen=(ep,), noise_std_m=0.01), obstacles)
    received = Counter()

    async def run() -> None:
        await pub.open()
        sub_session = await asyncio.to_thread(open_session, [ep], [])
        sub = sub_session.declare_subscriber("coneguard/mocap/*/pose", lambda _s: received.update(("n",)))
        try:
            deadline = time.monotonic() + 5.0
            while received["n"] == 0 and time.monotonic() < deadline:
                pub.publish_tick(0.0)
                await asyncio.sleep(0.01)
            pub.counters.clear()
            t0 = time.perf_counter()
            worst = 0.0
            for k in range(ticks):
                a = time.perf_counter()
                pub.publish_tick(k / MOCAP_RATE_HZ)
                worst = max(worst, time.perf_counter() - a)
            wall = time.perf_counter() - t0
            pub.counters["wall_us"] = int(wall * 1e6)
            pub.counters["worst_tick_us"] = int(worst * 1e6)
        finally:
            sub.undeclare()
            sub_session.close()
            pub.close()

    asyncio.run(run())
    c = pub.counters
    us_per_sample = c["wall_us"] / max(1, c["sent"])
    return {
        "bodies": n_bodies,
        "ticks": ticks,
        "us_per_sample": us_per_sample,
        "worst_tick_us": c["worst_tick_us"],
        "core_fraction_at_120hz": us_per_sample * n_bodies * MOCAP_RATE_HZ * 1e-6,
    }


# ---------------------------------------------------------------------- full emulator
#
# The UDP clients and the mocap subscriber run in a child process (``--receiver``), so the emulator
# process measured here does nothing but emulate. The child binds one UDP port per vehicle (the
# PX4-SITL "vehicle sends to 14540 + i" scheme, with free ports), counts MAVLink packets per
# (system id, message id) from their headers (cheap: no decoding), and counts Zenoh pose samples
# per body, between a "start" and a "stop" line on its stdin.


def emulator_available() -> bool:
    try:
        import sitl.emulator  # noqa: F401
    except ImportError:
        return False
    return True


def _mavlink_packets(data: bytes):
    """(sysid, msgid) of every MAVLink 1/2 packet in a datagram, from the headers only."""
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic == 0xFD and i + 10 <= n:
            length, incompat = data[i + 1], data[i + 2]
            yield data[i + 5], data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            i += 12 + length + (13 if incompat & 0x01 else 0)
        elif magic == 0xFE and i + 6 <= n:
            length = data[i + 1]
            yield data[i + 3], data[i + 5]
            i += 8 + length
        else:
            return


class SetpointStream:
    """The receiver's setpoint stream (``--setpoints HZ``): per vehicle, SET_POSITION_TARGET_LOCAL_NED at ``hz``
    with the app's mask for its kind and firmware (SETPOINT_CASES; vehicle i is the kind and firmware
    bench_emulator_n gives it), each vehicle on its own phase of the period as the app staggers its ticks, to the
    address its telemetry comes from. Quadrotors hold 1.5 m with zero acceleration, rovers drive a slow circle."""

    def __init__(self, n: int, hz: float) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.cls = mavlink.MAVLink_set_position_target_local_ned_message
        cases = {(k, a): (frame, mask, f) for k, a, frame, mask, f in SETPOINT_CASES}
        kinds = ("quadrotor", "ackermann", "diffdrive")
        self.case = [cases[(kinds[i % 3], ("px4", "ardupilot")[(i // 3) % 2])] for i in range(n)]
        self.period = 1.0 / hz
        t0 = time.monotonic()
        self.due = [t0 + self.period * i / n for i in range(n)]
        self.t0 = t0
        self.sent = 0

    def next_due(self) -> float:
        return min(self.due)

    def send_due(self, socks: list[socket.socket], peers: list[Any]) -> None:
        now = time.monotonic()
        for i, due in enumerate(self.due):
            if now < due or peers[i] is None:
                continue
            self.due[i] = due + self.period if now - due < self.period else now + self.period
            frame, mask, f = self.case[i]
            x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate = f
            if mask == 0xDC7:  # a velocity: turn it slowly (a circle, not a straight line out of any fence)
                w = 0.2 * (now - self.t0)
                vx, vy = 0.5 * math.cos(w), 0.5 * math.sin(w)
            elif mask in (0xD3B, 0xC3F):
                afx = afy = 0.0
            msg = self.cls(0, i + 1, 1, frame, mask, x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate)
            try:
                socks[i].sendto(msg.pack(self.mav), peers[i])
                self.sent += 1
            except OSError:
                pass


def receiver_main(n_ports: int, zenoh_endpoint: str | None, setpoint_hz: float = 0.0) -> int:  # the child process
    import selectors

    socks = []
    for _ in range(n_ports):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.setblocking(False)
        socks.append(s)
    import threading

    mocap: Counter[str] = Counter()
    mocap_new: Counter[str] = Counter()
    last_t: dict[str, float] = {}
    lock = threading.Lock()
    counting = [False]
    session = sub = None
    if zenoh_endpoint:
        from links.zenoh_feed import open_session

        session = open_session([zenoh_endpoint], [])

        def on_sample(sample: Any) -> None:
            # per body: every sample, and the samples with a newer stamp than the body's last one (a client's
            # obstacle gate drops a repeated or older stamp: those count as received, not as new)
            body = str(sample.key_expr).split("/")[-2]
            payload = sample.payload.to_bytes()
            try:  # the JSON contract puts "t" first: {"t":<float>,...}
                t = float(payload[5:payload.index(b",")])
            except ValueError:
                t = math.nan
            with lock:
                newer = t > last_t.get(body, -math.inf)
                if newer:
                    last_t[body] = t
                if counting[0]:
                    mocap[body] += 1
                    if newer:
                        mocap_new[body] += 1

        sub = session.declare_subscriber("coneguard/mocap/*/pose", on_sample)
    print(json.dumps({"ports": [s.getsockname()[1] for s in socks]}), flush=True)
    sel = selectors.DefaultSelector()
    for s in socks:
        sel.register(s, selectors.EVENT_READ)
    sel.register(sys.stdin, selectors.EVENT_READ)
    stream = SetpointStream(n_ports, setpoint_hz) if setpoint_hz > 0 else None
    peers: list[Any] = [None] * n_ports  # the vehicle's address, from its telemetry
    index = {s.fileno(): i for i, s in enumerate(socks)}
    counts: Counter[str] = Counter()
    first: dict[str, float] = {}  # per stream: arrival of its first and last message in the window
    last: dict[str, float] = {}
    t_start = t_stop = c_start = c_stop = 0.0
    done = False
    wait_bodies, wait_until = 0, 0.0  # "ready K": answer once samples of K bodies arrived (the route is up)
    while not done:
        if wait_bodies:
            with lock:
                seen = len(last_t)
            if seen >= wait_bodies or time.monotonic() > wait_until:
                print(json.dumps({"mocap_bodies": seen}), flush=True)
                wait_bodies = 0
        timeout = 0.02 if wait_bodies else 1.0
        if stream is not None:
            stream.send_due(socks, peers)
            timeout = min(timeout, max(0.0, stream.next_due() - time.monotonic()))
        for key, _ in sel.select(timeout):
            if key.fileobj is sys.stdin:
                line = sys.stdin.readline().strip()
                if line.startswith("ready "):
                    wait_bodies, wait_until = max(1, int(line.split()[1])), time.monotonic() + 30.0
                elif line == "start":
                    counts.clear()
                    first.clear()
                    last.clear()
                    mocap.clear()
                    mocap_new.clear()
                    counting[0] = True
                    if stream is not None:
                        stream.sent = 0
                    t_start, c_start = time.monotonic(), time.process_time()
                elif line in ("stop", ""):
                    counting[0] = False
                    t_stop, c_stop = time.monotonic(), time.process_time()
                    done = True
                continue
            sock = key.fileobj
            while True:
                try:
                    data, addr = sock.recvfrom(65536)  # type: ignore[union-attr]
                except BlockingIOError:
                    break
                peers[index[sock.fileno()]] = addr  # type: ignore[union-attr]
                if counting[0]:
                    t_rx = time.monotonic()
                    for sysid, msgid in _mavlink_packets(data):
                        key = f"{sysid}:{msgid}"
                        counts[key] += 1
                        first.setdefault(key, t_rx)
                        last[key] = t_rx
    if sub is not None:
        sub.undeclare()
        session.close()
    sent = stream.sent if stream is not None else 0  # (the last sends after "stop": at most one period's)
    print(json.dumps({"window_s": t_stop - t_start, "cpu_s": c_stop - c_start, "mavlink": counts,
                      "setpoints_sent": sent,
                      "first_s": {k: t - t_start for k, t in first.items()},
                      "last_s": {k: t - t_start for k, t in last.items()}, "mocap": dict(mocap),
                      "mocap_new": dict(mocap_new)}), flush=True)
    return 0


def stream_fraction(count: int, first_s: float | None, last_s: float | None, hz: float, window_s: float) -> float:
    """A stream's rate as a fraction of ``hz`` over a window: (count - 1) / (last - first), the rate between its
    first and last message, when those lie within 1.5 periods of the window's edges (it ran through the whole
    window); else count / (hz * window). Why not the count alone: a periodic stream delivers floor or ceil of
    hz * window messages depending on where the window's edges fall between two messages, so a 4 Hz stream
    at exactly its rate counts 19 in a 5.02 s window (94.6 %) as often as 20 or 21; at the 95 % verdict that
    failed a fleet whose every stream kept its rate."""
    period = 1.0 / hz
    if (count >= 2 and first_s is not None and last_s is not None and last_s > first_s
            and first_s <= 1.5 * period and window_s - last_s <= 1.5 * period):
        return (count - 1) / (last_s - first_s) / hz
    return count / (hz * window_s)


async def bench_emulator_n(n: int, window_s: float, warmup_s: float = 1.0, mocap_process: bool = True,
                           setpoint_hz: float = 0.0) -> dict[str, Any]:
    """N vehicles (kinds and flavours mixed) in one Emulator + the mocap (in its own process, as
    ``coneguard sitl --mocap-process`` runs it, or on the physics loop); rates at the child's clients.
    ``setpoint_hz`` > 0: the vehicles fly in their offboard mode (OFFBOARD / GUIDED) and the child streams
    each one the app's setpoints at that rate (SetpointStream), as an app flying the fleet does."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from sitl.emulator import Emulator, VehicleSpec
    from sitl.endpoint import free_loopback_port
    from sitl.flavours import StreamDefaults
    from sitl.mocap import MocapObstacle, MocapPublisher, MocapSettings
    from sim.scripted import Circle

    zep = f"tcp/127.0.0.1:{free_loopback_port(socket.SOCK_STREAM)}"
    obstacles = [MocapObstacle(f"obst{i}", 0.2, Circle((0.0, 0.0), 1.0 + i, 0.3)) for i in range(3)]
    settings = MocapSettings(listen=(zep,), rate_hz=MOCAP_RATE_HZ)
    if mocap_process:
        from sitl.mocap_process import MocapProcess
        mocap: Any = MocapProcess(settings, obstacles)
    else:
        mocap = MocapPublisher(settings, obstacles)
        await mocap.open()  # listening before the child connects
    child = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "bench.emulator", "--receiver", str(n), "--zenoh", zep, "--setpoints", str(setpoint_hz),
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE)
    try:
        assert child.stdout is not None and child.stdin is not None
        ports = json.loads(await asyncio.wait_for(child.stdout.readline(), 30.0))["ports"]
        kinds = ("quadrotor", "ackermann", "diffdrive")
        specs = [VehicleSpec(kind=kinds[i % 3], autopilot=("px4", "ardupilot")[(i // 3) % 2], instance=i,
                             system_id=i + 1, name=f"v{i}", port=ports[i]) for i in range(n)]
        async with Emulator(specs, physics_rate_hz=PHYSICS_RATE_HZ, extras=[mocap]) as emu:
            await asyncio.wait_for(mocap.started.wait(), 30.0)
            for v in emu.vehicles:  # keep the physics busy: flying / driving vehicles
                v.sim.arm()
                if v.sim.kind == "quadrotor":
                    v.sim.takeoff(2.0)
                else:
                    v.sim.set_body_velocity_target(0.2, 0.0, 0.0, 0.3)
                if setpoint_hz > 0:
                    v.set_mode(v.autopilot.offboard_mode, "bench")  # the setpoints then drive the physics
            # the receiver has samples of every body: the Zenoh route is up (a connect that raced the mocap's
            # listen is retried after 1-4 s; a window opened before would count the route's start-up as losses)
            child.stdin.write(f"ready {len(obstacles) + n}\n".encode())
            await child.stdin.drain()
            seen = json.loads(await asyncio.wait_for(child.stdout.readline(), 40.0))["mocap_bodies"]
            if seen < len(obstacles) + n:
                raise RuntimeError(f"the receiver got samples of {seen} of {len(obstacles) + n} mocap bodies in 30 s")
            await asyncio.sleep(warmup_s)  # streams settle (a measurement window, not sync)
            child.stdin.write(b"start\n")
            await child.stdin.drain()
            accepted0 = sum(v.counters["setpoints_accepted"] for v in emu.vehicles)
            steps0, t0, c0, m0 = emu.physics_steps, time.monotonic(), time.process_time(), _mocap_counters(mocap)
            await asyncio.sleep(window_s)
            child.stdin.write(b"stop\n")
            await child.stdin.drain()
            steps1, t1, c1, m1 = emu.physics_steps, time.monotonic(), time.process_time(), _mocap_counters(mocap)
            stats = emu.stats()
            accepted = sum(v.counters["setpoints_accepted"] for v in emu.vehicles) - accepted0
        report = json.loads(await asyncio.wait_for(child.stdout.readline(), 30.0))
    finally:
        if child.returncode is None:
            child.kill()
        await child.wait()
    win = report["window_s"]
    nominal = {k: v for k, v in StreamDefaults().rates_hz.items() if v > 0}
    names = {k: mavlink.mavlink_map[k].msgname if k in mavlink.mavlink_map else str(k) for k in nominal}
    worst_fraction, worst_stream, total = math.inf, "-", 0
    for i in range(n):
        for msg_id, hz in nominal.items():
            key = f"{i + 1}:{msg_id}"
            got = report["mavlink"].get(key, 0)
            total += got
            if hz * win < 20:  # fewer than 20 expected messages: too coarse for a 95 % verdict
                continue
            frac = stream_fraction(got, report.get("first_s", {}).get(key), report.get("last_s", {}).get(key),
                                   hz, win)
            if frac < worst_fraction:
                worst_fraction, worst_stream = frac, f"v{i}:{names[msg_id]}@{hz:g}Hz"
    bodies = [o.name for o in obstacles] + [f"v{i}" for i in range(n)]
    # the verdict counts, per body, the samples a client accepts: received, with a stamp newer than the last
    mocap_min = min(report["mocap_new"].get(b, 0) for b in bodies) / (MOCAP_RATE_HZ * win)
    mocap_rx_min = min(report["mocap"].get(b, 0) for b in bodies) / (MOCAP_RATE_HZ * win)
    mocap_rx_mean = sum(report["mocap"].get(b, 0) for b in bodies) / (len(bodies) * MOCAP_RATE_HZ * win)
    pub = {k: m1.get(k, 0) - m0.get(k, 0) for k in m1}
    physics_hz = (steps1 - steps0) / (t1 - t0)
    ok = worst_fraction >= RATE_FRACTION and physics_hz >= RATE_FRACTION * PHYSICS_RATE_HZ and mocap_min >= RATE_FRACTION
    return {
        "vehicles": n, "window_s": win, "physics_rate_min_hz": physics_hz, "worst_stream": worst_stream,
        "worst_fraction": worst_fraction, "rx_msgs_per_s": total / win, "mocap_fraction_min": mocap_min,
        "mocap_rx_fraction_min": mocap_rx_min, "mocap_rx_fraction_mean": mocap_rx_mean,
        # the publisher's own account over the parent's window: frames it published and skipped (late), samples
        # it handed to Zenoh, and (own process) its CPU per body-sample
        "mocap_pub_frames_hz": pub.get("ticks", 0) / (t1 - t0),
        "mocap_pub_late_frames": pub.get("late_ticks", 0),
        "mocap_pub_stale_frames": pub.get("stale_ticks", 0),
        "mocap_pub_sent_per_body_hz": pub.get("sent", 0) / (len(bodies) * (t1 - t0)),
        # per sample the publisher handed to Zenoh; a tree that does not count them: per sample received
        "mocap_cpu_us_per_sample": (pub["cpu_us"] / max(1, pub.get("sent") or sum(report["mocap"].values()))
                                    if "cpu_us" in pub else float("nan")),
        "mocap_cpu_fraction": pub.get("cpu_us", math.nan) * 1e-6 / (t1 - t0),
        "receiver_cpu_fraction": report.get("cpu_s", math.nan) / win,
        "physics_overruns": stats["overruns"], "max_step_gap_ms": 1e3 * stats["max_step_gap_s"],
        "cpu_fraction": (c1 - c0) / (t1 - t0),
        "setpoint_hz": setpoint_hz, "setpoints_sent_per_s": report.get("setpoints_sent", 0) / win,
        "setpoints_accepted_per_s": accepted / (t1 - t0),
        "cpu_us_per_vehicle_step": (c1 - c0) / max(1, (steps1 - steps0) * n) * 1e6,
        "mocap_publish_us_per_sample": (mocap.counters["publish_us"] / max(1, mocap.counters["sent"])
                                        if not mocap_process else float("nan")),
        "mocap_process": mocap_process,
        "ok": ok,
    }


def _mocap_counters(mocap: Any) -> dict[str, int]:
    """The mocap publisher's own counters: the child's (MocapProcess), or the in-loop publisher's; with a
    child process, ``cpu_us`` its CPU time (every thread) read from /proc here, so a tree whose MocapProcess
    reports no counters (a baseline) is measured the same way."""
    read = getattr(mocap, "publisher_counters", None)
    out = dict(read()) if read is not None else dict(getattr(mocap, "counters", {}))
    proc = getattr(mocap, "process", None)
    if proc is not None and proc.pid:
        try:
            with open(f"/proc/{proc.pid}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
            out["cpu_us"] = int((int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK") * 1e6)
        except (OSError, ValueError, IndexError):
            pass
    return out


def bench_emulator(max_n: int, window_s: float, start_n: int = 1, mocap_process: bool = True,
                   setpoint_hz: float = 0.0) -> tuple[list[dict[str, Any]], int | None]:
    """Grow N (1, 2, 4, ...) until a rate falls under 95 % of nominal, then bisect; returns rows and the largest passing N."""
    rows: list[dict[str, Any]] = []
    best: int | None = None
    n = start_n
    while n <= max_n:
        row = asyncio.run(bench_emulator_n(n, window_s, mocap_process=mocap_process, setpoint_hz=setpoint_hz))
        rows.append(row)
        if not row["ok"]:
            break
        best = n
        n *= 2
    if best is not None and rows and not rows[-1]["ok"] and rows[-1]["vehicles"] > best + 1:
        lo, hi = best, rows[-1]["vehicles"]
        while hi - lo > 1:
            mid = (lo + hi) // 2
            row = asyncio.run(bench_emulator_n(mid, window_s, mocap_process=mocap_process, setpoint_hz=setpoint_hz))
            rows.append(row)
            if row["ok"]:
                lo = best = mid
            else:
                hi = mid
    return rows, best


# ---------------------------------------------------------------------- report


def _table(headers: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    line = "  ".join(h.rjust(w) for h, w in zip(headers, widths))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(c.rjust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.emulator", description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object with every number on the last line")
    ap.add_argument("--quick", action="store_true", help="short windows (a smoke run, noisier numbers)")
    ap.add_argument("--physics-vehicles", type=int, default=10, help="vehicles per kind in the physics-only run")
    ap.add_argument("--max-vehicles", type=int, default=64, help="largest fleet tried in the emulator run")
    ap.add_argument("--no-emulator", action="store_true", help="physics only")
    ap.add_argument("--vehicles", type=int, default=None, help="measure this one fleet size (no search)")
    ap.add_argument("--load", type=int, default=0, help="CPU-bound processes to run beside the benchmark")
    ap.add_argument("--no-physics", action="store_true", help="skip the physics-only and mocap tables")
    ap.add_argument("--mocap-in-process", action="store_true",
                    help="publish the mocap on the emulator's loop (default: in its own process)")
    ap.add_argument("--nice", type=int, default=None,
                    help="run the measurement in a session of its own at this nice, as mission.emulator_process runs "
                         "the emulator child (-10); the --load processes stay at the default priority")
    ap.add_argument("--load-outside", type=int, default=0, help=argparse.SUPPRESS)  # internal: burners of the parent
    ap.add_argument("--setpoints", type=float, default=0.0, metavar="HZ",
                    help="full emulator: fly the vehicles in their offboard mode with the app's setpoints at HZ "
                         "(e.g. 50, the app's control rate) from the client process; 0 (default): telemetry only")
    ap.add_argument("--receiver", type=int, default=None, help=argparse.SUPPRESS)  # internal: the child process
    ap.add_argument("--zenoh", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.receiver is not None:
        return receiver_main(args.receiver, args.zenoh, args.setpoints)
    sim_s = 2.0 if args.quick else 10.0
    window_s = 2.0 if args.quick else 5.0

    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    try:
        if args.nice is not None:
            return _run_at_priority(args, argv if argv is not None else sys.argv[1:])
        return _run(args, sim_s, window_s)
    finally:
        for h in hogs:
            h.kill()
            h.wait()


def _run_at_priority(args: argparse.Namespace, argv: list[str]) -> int:
    """The measurement in a child process of its own session at ``args.nice`` (process and autogroup nice,
    where permitted: mission.runctl), as the deployed emulator child runs; its receiver and mocap children
    inherit it, the CPU-bound processes of ``--load`` (started here) do not."""
    from mission.runctl import set_autogroup_nice

    child_argv: list[str] = []
    skip = False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in ("--nice", "--load"):
            skip = True
            continue
        if a.startswith(("--nice=", "--load=")):
            continue
        child_argv.append(a)
    proc = subprocess.Popen([sys.executable, "-m", "bench.emulator", *child_argv, "--load-outside", str(args.load)],
                            start_new_session=True)
    why = ""
    try:
        os.setpriority(os.PRIO_PROCESS, proc.pid, args.nice)
    except OSError as exc:
        why = f"process nice kept: {exc.strerror or exc}"
    why = why or set_autogroup_nice(args.nice, proc.pid)
    print(f"priority: measurement at nice {args.nice} in its own session" + (f" ({why})" if why else ""), flush=True)
    return proc.wait()


def _run(args: argparse.Namespace, sim_s: float, window_s: float) -> int:
    load = args.load + args.load_outside
    result: dict[str, Any] = {"cpu_count": os.cpu_count(), "python": sys.version.split()[0],
                              "physics_rate_hz": PHYSICS_RATE_HZ, "load_processes": load,
                              "loadavg_1min": os.getloadavg()[0], "nice": os.getpriority(os.PRIO_PROCESS, 0)}
    print(f"load: {load} CPU-bound processes beside the run; 1-min load average {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} cores; nice {result['nice']}")
    if not args.no_physics:
        phys = [r for b in (False, True) for r in bench_physics(("quadrotor", "ackermann", "diffdrive"),
                                                                 args.physics_vehicles, sim_s, batched=b)]
        result["physics"] = phys
        print("Physics alone (200 Hz + reported(), d_bar = 0.2, no I/O): one by one, then step_batch")
        print(_table(["kind", "batched", "vehicles", "sim s", "wall s", "RTF (group)", "us/step/vehicle",
                      "CPU us/step/vehicle", "vehicles @ real time"],
                     [[r["kind"], "yes" if r["batched"] else "no", str(r["vehicles"]), f"{r['sim_s']:.1f}",
                       f"{r['wall_s']:.2f}", f"{r['rtf_group']:.1f}", f"{r['us_per_step']:.1f}",
                       f"{r['cpu_us_per_step']:.1f}", f"{r['vehicles_realtime_1core']:.0f}"] for r in phys]))
        print()

        moc = bench_mocap(10, 300 if args.quick else 2000)
        result["mocap"] = moc
        print("Mocap publishing on the physics loop (JSON, noise on, one live subscriber session)")
        print(_table(["bodies", "us/sample", "worst tick us", "share of one core at 120 Hz"],
                     [[str(moc["bodies"]), f"{moc['us_per_sample']:.1f}", str(moc["worst_tick_us"]),
                       f"{100 * moc['core_fraction_at_120hz']:.2f} %"]]))
        print()

        sps = bench_setpoints(500 if args.quick else 3000)
        result["setpoints"] = sps
        print("Setpoint handling (SET_POSITION_TARGET_LOCAL_NED with the app's masks, accepted and applied; "
              "CPU us per setpoint, best of 5)")
        print(_table(["kind", "autopilot", "frame", "type_mask", "decode (pymavlink)", "handle", "handle / decode",
                      "accepted"],
                     [[r["kind"], r["autopilot"], str(r["frame"]), r["type_mask"], f"{r['decode_us']:.1f}",
                       f"{r['handle_us']:.1f}", f"{r['handle_per_decode']:.2f}", f"{r['accepted']}/{r['sent']}"]
                      for r in sps]))
        print()

    virt = [bench_cpu_virtual(n, 300 if args.quick else 1000) for n in (10, 50)]
    result["virtual_time"] = virt
    print("Emulator loop in virtual time (physics + autopilot + telemetry, UDP sends; CPU, not wall time)")
    print(_table(["vehicles", "CPU us/vehicle-step", "msgs/vehicle/s", "vehicles per core at 200 Hz"],
                 [[str(r["vehicles"]), f"{r['cpu_us_per_vehicle_step']:.1f}", f"{r['msgs_per_vehicle_s']:.0f}",
                   f"{r['vehicles_per_core_at_200hz']:.0f}"] for r in virt]))
    print()

    if args.no_emulator:
        result["emulator"] = None
    elif not emulator_available():
        print("Full emulator: sitl.emulator is not available in this tree; skipped")
        result["emulator"] = None
    else:
        if args.vehicles is not None:
            row = asyncio.run(bench_emulator_n(args.vehicles, window_s, mocap_process=not args.mocap_in_process,
                                               setpoint_hz=args.setpoints))
            rows, best = [row], (args.vehicles if row["ok"] else None)
        else:
            rows, best = bench_emulator(args.max_vehicles, window_s, mocap_process=not args.mocap_in_process,
                                        setpoint_hz=args.setpoints)
        result["emulator"] = {"rows": rows, "max_vehicles_at_95pct": best, "window_s": window_s}
        where = "on the physics loop" if args.mocap_in_process else "in its own process"
        flying = (f"offboard, the app's setpoints at {args.setpoints:g} Hz per vehicle" if args.setpoints > 0
                  else "no setpoints")
        print(f"Full emulator (physics {PHYSICS_RATE_HZ:.0f} Hz, full telemetry, mocap {MOCAP_RATE_HZ:.0f} Hz {where}, "
              f"{flying}; window {window_s:.0f} s; ok = every stream >= {RATE_FRACTION:.0%} of nominal)")
        print(_table(
            ["vehicles", "physics steps/s", "max step gap ms", "worst stream", "worst % nominal", "rx msgs/s",
             "setpoints/s in", "accepted/s", "mocap % (worst body)", "mocap us/sample", "CPU %", "CPU us/vehicle-step",
             "ok"],
            [[str(r["vehicles"]), f"{r['physics_rate_min_hz']:.1f}", f"{r['max_step_gap_ms']:.1f}", r["worst_stream"],
              f"{100 * r['worst_fraction']:.1f}", f"{r['rx_msgs_per_s']:.0f}", f"{r['setpoints_sent_per_s']:.0f}",
              f"{r['setpoints_accepted_per_s']:.0f}", f"{100 * r['mocap_fraction_min']:.1f}",
              f"{r['mocap_publish_us_per_sample']:.0f}", f"{100 * r['cpu_fraction']:.0f}",
              f"{r['cpu_us_per_vehicle_step']:.0f}", "yes" if r["ok"] else "no"] for r in rows]))
        print(f"largest fleet at >= {RATE_FRACTION:.0%} of every nominal rate: {best}")
        print()
        print(f"Mocap, publisher and client side ({MOCAP_RATE_HZ:.0f} Hz nominal; 'new' = a stamp newer than the body's "
              "last, what a client's gate accepts; 'late' = frames skipped because the publisher woke a period late; "
              "'stale' = frames skipped because the physics had not stepped since the last one)")
        print(_table(
            ["vehicles", "pub frames/s", "late frames", "stale frames", "pub samples/body/s", "rx % worst body", "rx % mean",
             "new % worst body", "mocap CPU us/sample", "mocap CPU %", "receiver CPU %"],
            [[str(r["vehicles"]), f"{r['mocap_pub_frames_hz']:.1f}", str(r["mocap_pub_late_frames"]),
              str(r["mocap_pub_stale_frames"]),
              f"{r['mocap_pub_sent_per_body_hz']:.1f}", f"{100 * r['mocap_rx_fraction_min']:.1f}",
              f"{100 * r['mocap_rx_fraction_mean']:.1f}", f"{100 * r['mocap_fraction_min']:.1f}",
              f"{r['mocap_cpu_us_per_sample']:.1f}", f"{100 * r['mocap_cpu_fraction']:.0f}",
              f"{100 * r['receiver_cpu_fraction']:.0f}"] for r in rows]))
    if args.json:
        print(json.dumps(result, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
