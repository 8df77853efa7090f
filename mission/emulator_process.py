"""The emulator and its mocap as a child process (as deployed: the app's loop never shares a GIL with physics).

:func:`emulator_process` writes the mission's fleet file (mission.emulator_fleet), starts
``python -m sitl.cli --fleet FILE --listen --ready-file R --control-port 0 --control-stdin --mocap-process``
(the same entry as ``coneguard sitl``) in a session of its own, waits for its ready file, and yields
an :class:`EmulatorChild`: the vehicles' links (unconnected, over real UDP), the mission with ``[zenoh]``
pointed at the child's mocap, and the fault-injection channel (sitl.control, JSON lines on loopback
TCP) with the emulator's ground truth (``status``: positions, velocities, modes, setpoint kinds,
counters, physics time).

Before the child starts, this process compiles (first run on a machine) or loads the control kernels of the
vehicles it will fly (:func:`warm_control_kernels`): the scripted obstacles move on the child's clock from
its start, so a compile after it would only delay the vehicles against them.

The child is ended by its PID whatever happens here: a ``stop`` command, then SIGTERM, then SIGKILL of
its process group (the mocap grandchild is in it). Its own session keeps a terminal's Ctrl-C away
from it (the app lands the vehicles on the first Ctrl-C: the emulator must still be there), and it
stops by itself when its stdin closes, i.e. when this process dies however it dies.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, AsyncIterator, Mapping

from mission.config import MissionConfig

#: How long the child may take to open every endpoint and publish its first mocap sample.
READY_TIMEOUT_S = 30.0
#: How long a control command may take to be answered.
COMMAND_TIMEOUT_S = 5.0
#: Grace for the child to stop after ``stop`` / SIGTERM before its process group is killed.
STOP_GRACE_S = 5.0
#: Scheduling priority (nice) of the child when the caller may raise it (root, CAP_SYS_NICE): the emulator stands
#: for the vehicles' own computers and the physical world, which load beside the app does not slow down.
EMULATOR_NICE = -10


def warm_control_kernels(vehicles: Any, control_rate_hz: float) -> float:
    """Build each vehicle's control step once (control.step.ControlStep: its filter runs every compiled kernel it
    uses, control.safety.SafetyFilter._warm_up), so that the first process on a machine compiles them (numba,
    tens of seconds, cached on disk) before the emulator and its scripted obstacles start, not while they
    already move: the vehicles' tracking then starts as soon after the emulator's start on a first run as on
    any later one. Later processes load the cache (about a second). Returns the seconds it took."""
    from control.step import ControlStep

    t0 = time.perf_counter()
    for v in vehicles:
        ControlStep(v.make_model(), v.make_reference(), v.smc_params(), v.safety_params(control_rate_hz),
                    v.vehicle_limits(), v.radius_m, geofence=v.make_geofence())
    return time.perf_counter() - t0


class EmulatorProcessError(RuntimeError):
    """The emulator child did not start, or refused a command (the message says which and why)."""


class ControlClient:
    """JSON-lines requests to the child's control socket, one at a time (sitl.control)."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer
        self._n = 0
        self._lock = asyncio.Lock()

    @classmethod
    async def connect(cls, hostport: str) -> "ControlClient":
        host, port = hostport.rsplit(":", 1)
        if host != "127.0.0.1":
            raise EmulatorProcessError(f"control endpoint {hostport!r} is not on 127.0.0.1")
        r, w = await asyncio.open_connection(host, int(port), limit=1 << 22)
        return cls(r, w)

    async def request(self, cmd: str, **kw: Any) -> dict[str, Any]:
        """The raw reply ``{"id", "ok", "result" | "error"}``."""
        async with self._lock:
            self._n += 1
            self.writer.write((json.dumps({"id": self._n, "cmd": cmd, **kw}) + "\n").encode())
            await self.writer.drain()
            while True:  # the reply of a request cancelled while in flight may come first: skipped
                # asyncio.timeout, not wait_for: Python 3.11's wait_for loses a cancellation that arrives as the
                # line does (the caller's task then never ends: a monitor cancelled at the end of a flight)
                async with asyncio.timeout(COMMAND_TIMEOUT_S):
                    line = await self.reader.readline()
                if not line:
                    raise EmulatorProcessError(f"control channel closed while waiting for {cmd!r}")
                reply = json.loads(line)
                rid = reply.get("id")
                if rid == self._n:
                    return reply
                if not (isinstance(rid, int) and rid < self._n):
                    raise EmulatorProcessError(f"control reply out of order: {reply!r}")

    async def __call__(self, cmd: str, **kw: Any) -> Any:
        """The command's result; EmulatorProcessError when the child refused it."""
        reply = await self.request(cmd, **kw)
        if not reply.get("ok"):
            raise EmulatorProcessError(f"emulator refused {cmd} {kw}: {reply.get('error')}")
        return reply.get("result")

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.writer.close()


@dataclass
class EmulatorChild:
    """What :func:`emulator_process` yields."""

    cfg: MissionConfig                 # the mission, [zenoh] pointed at the child's mocap, system ids set
    process: subprocess.Popen[bytes]
    ready: dict[str, Any]              # the child's ready record (sitl.cli)
    control: ControlClient
    zenoh_endpoint: str
    event_log: Path
    work_dir: Path
    links: dict[str, Any] = field(default_factory=dict)  # vehicle name -> unconnected VehicleLink
    bodies: dict[str, str] = field(default_factory=dict)  # vehicle name -> emulator vehicle name (its body)
    last_status: dict[str, Any] | None = None

    @property
    def pid(self) -> int:
        return self.process.pid

    def vehicle_info(self, name: str) -> dict[str, Any]:
        """The ready record of a mission vehicle (system_id, port, url, ...)."""
        body = self.bodies[name]
        return next(v for v in self.ready["vehicles"] if v["name"] == body)

    async def command(self, cmd: str, **kw: Any) -> Any:
        """A fault-injection command (sitl.control); ``vehicle`` may be a mission vehicle name."""
        if isinstance(kw.get("vehicle"), str) and kw["vehicle"] in self.bodies:
            kw["vehicle"] = self.bodies[kw["vehicle"]]
        return await self.control(cmd, **kw)

    async def status(self) -> dict[str, Any]:
        """Ground truth now: ``{"t_s": physics time, "vehicles": {mission name: {...}}}`` (sitl.control status)."""
        res = await self.control("status")
        names = {b: n for n, b in self.bodies.items()}
        out = {"t_s": float(res["physics"]["t_s"]), "physics": res["physics"],
               "vehicles": {names.get(v["name"], v["name"]): v for v in res["vehicles"]}}
        self.last_status = out
        return out

    def events(self, name: str | None = None) -> list[dict[str, Any]]:
        """The child's event log so far (sitl.events JSON lines), of one mission vehicle or all."""
        body = self.bodies.get(name, name) if name is not None else None
        out = []
        with contextlib.suppress(OSError):
            for line in self.event_log.read_text(encoding="utf-8").splitlines():
                with contextlib.suppress(ValueError):
                    rec = json.loads(line)
                    if body is None or rec.get("vehicle") == body:
                        out.append(rec)
        return out


def truth_clearance_from_status(cfg: MissionConfig, status: Mapping[str, Any], name: str) -> float:
    """Ground-truth clearance (m) of a mission vehicle to every scripted obstacle (at the physics time of the
    status) and, with ``app.fleet_obstacles``, to every other emulated vehicle."""
    v = cfg.vehicle(name)
    rows = status["vehicles"]
    me = rows.get(name)
    if me is None:
        return math.inf
    px, py = float(me["p_enu_m"][0]), float(me["p_enu_m"][1])
    t = float(status["t_s"])
    best = math.inf
    for o in cfg.obstacles:
        if o.source != "scripted":
            continue
        po, _, _ = o.make_motion().state(t)
        best = min(best, math.hypot(float(po[0]) - px, float(po[1]) - py) - (o.radius_m + v.radius_m))
    if cfg.app.fleet_obstacles:
        for w in cfg.vehicles:
            other = rows.get(w.name)
            if w.name == name or other is None:
                continue
            best = min(best, math.hypot(float(other["p_enu_m"][0]) - px, float(other["p_enu_m"][1]) - py)
                       - (w.radius_m + v.radius_m))
    return best


def _wait_ready(path: Path, proc: subprocess.Popen[bytes], out: Path, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists():
            return json.loads(path.read_text(encoding="utf-8"))
        if proc.poll() is not None:
            raise EmulatorProcessError(f"the emulator exited with {proc.returncode} before it was ready: "
                                       f"{out.read_text(errors='replace')[-3000:]}")
        time.sleep(0.02)
    raise EmulatorProcessError(f"the emulator was not ready within {timeout_s} s: "
                               f"{out.read_text(errors='replace')[-3000:]}")


def _mocap_endpoint(ready: Mapping[str, Any]) -> str:
    """The Zenoh endpoint the child's mocap listens on (its ready record: the port it bound)."""
    mocap = ready.get("mocap") or {}
    listen = [e for e in mocap.get("listen") or () if isinstance(e, str) and e.startswith("tcp/127.0.0.1:")]
    if not listen or listen[0].endswith(":0"):
        raise EmulatorProcessError(f"the emulator's ready record names no bound mocap endpoint: {mocap!r}")
    return listen[0]


def end_process(proc: subprocess.Popen[bytes], grace_s: float = STOP_GRACE_S) -> int | None:
    """End the child by its PID: close its stdin (it stops at EOF), SIGTERM after ``grace_s``, then SIGKILL
    of its process group (its mocap grandchild with it). Returns its exit code."""
    with contextlib.suppress(Exception):
        if proc.stdin is not None:
            proc.stdin.close()
    for sig in (None, signal.SIGTERM, signal.SIGKILL):
        if sig is not None and proc.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                if sig is signal.SIGKILL:
                    os.killpg(proc.pid, sig)  # its own session: the group id is its PID
                else:
                    proc.send_signal(sig)
        try:
            proc.wait(grace_s)
            break
        except subprocess.TimeoutExpired:
            continue
    # the mocap grandchild may outlive a killed child: its group goes too
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    return proc.poll()


@contextlib.asynccontextmanager
async def emulator_process(
    cfg: MissionConfig,
    *,
    vehicles: list[str] | None = None,
    physics_rate_hz: float = 200.0,
    event_log: str | Path | None = None,
    mocap_format: str = "json",
    sim_overrides: Mapping[str, Mapping[str, Any]] | None = None,
    vehicle_params: Mapping[str, Mapping[str, float]] | None = None,
    mocap_process: bool = True,
    work_dir: str | Path | None = None,
    ready_timeout_s: float = READY_TIMEOUT_S,
    open_links: bool = True,
    obstacles: bool = True,
    nice: int | None = EMULATOR_NICE,
) -> AsyncIterator[EmulatorChild]:
    """Run the emulator for the ``sitl`` vehicles of ``cfg`` (or the named ``vehicles``) and its mocap in a
    child process (see the module docstring); the same arguments as mission.inprocess.emulated_mission, and
    ``obstacles``: its mocap publishes the scripted obstacles (False for all but one of several children);
    ``nice``: the child's scheduling priority where this process may set it (None: inherited)."""
    from mission.emulator_fleet import assign_system_ids, fleet_toml

    chosen = [v for v in cfg.vehicles if (v.link == "sitl" if vehicles is None else v.name in vehicles)]
    if not chosen:
        raise ValueError(f"{cfg.source}: no vehicle with link = 'sitl' to emulate")
    keys = {v.signing.load_key_hex() if v.signing is not None else None for v in chosen}
    if len(keys) > 1:
        raise ValueError(f"{cfg.source}: the emulator process signs every vehicle with one key; "
                         "these vehicles have different [vehicles.signing] keys")
    key_hex = keys.pop()
    # compile (first run) / load the control kernels before the scripted obstacles start moving (see the function)
    await asyncio.to_thread(warm_control_kernels, chosen, cfg.run.control_rate_hz)
    # absolute: the child runs in wd, so a relative run directory (the demo's runs/...) would resolve twice
    wd = (Path(work_dir) if work_dir is not None else Path(tempfile.mkdtemp(prefix="coneguard-sitl-"))).resolve()
    wd.mkdir(parents=True, exist_ok=True)
    sysids = assign_system_ids(chosen)
    # port 0 everywhere: the child binds its MAVLink and Zenoh ports itself and names them in its ready record.
    # A port picked here and bound there later could be taken in between (by another child started at the
    # same time, or any process): "Address already in use" at scale.
    ports = {v.name: 0 for v in chosen}
    fleet = wd / "fleet.toml"
    fleet.write_text(fleet_toml(cfg, chosen, ports, sysids, mocap_listen="tcp/127.0.0.1:0", physics_rate_hz=physics_rate_hz,
                                mocap_format=mocap_format, sim_overrides=sim_overrides,
                                vehicle_params=vehicle_params, obstacles=obstacles), encoding="utf-8")
    ready_path = wd / "ready.json"
    ready_path.unlink(missing_ok=True)
    log_path = Path(event_log).resolve() if event_log is not None else wd / "emulator_events.jsonl"
    out = wd / "emulator.out"
    args = [sys.executable, "-m", "sitl.cli", "--fleet", str(fleet), "--listen", "--ready-file", str(ready_path),
            "--control-port", "0", "--control-stdin", "--event-log", str(log_path),
            "--physics-rate", str(float(physics_rate_hz))]
    if mocap_process:
        args.append("--mocap-process")
    if key_hex is not None:
        args += ["--signing-key", key_hex]
    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(repo), *filter(None, [env.get("PYTHONPATH")])])
    with open(out, "wb") as fh:
        proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=fh, stderr=subprocess.STDOUT, cwd=str(wd),
                                env=env, start_new_session=True)
    if nice is not None:
        # before the child spawns its mocap (which inherits it); not permitted (no root / CAP_SYS_NICE): unchanged.
        # Its own session is its own autogroup (mission.runctl.set_autogroup_nice): that group's nice is what
        # weighs against load in other sessions
        from mission.runctl import set_autogroup_nice

        with contextlib.suppress(PermissionError, OSError):
            os.setpriority(os.PRIO_PROCESS, proc.pid, nice)
        set_autogroup_nice(nice, proc.pid)
    control: ControlClient | None = None
    links: dict[str, Any] = {}
    try:
        ready = await asyncio.to_thread(_wait_ready, ready_path, proc, out, ready_timeout_s)
        control = await ControlClient.connect(ready["control"]["tcp"])
        endpoint = _mocap_endpoint(ready)
        zcfg = dataclasses.replace(cfg.zenoh, connect=(endpoint,), mode="peer", multicast_scouting=False)
        cfg2 = dataclasses.replace(cfg, zenoh=zcfg, vehicles=tuple(
            dataclasses.replace(v, system_id=sysids[v.name]) if v.name in sysids else v for v in cfg.vehicles))
        bodies = {v.name: v.body for v in chosen}
        child = EmulatorChild(cfg2, proc, ready, control, endpoint, log_path, wd, links, bodies)
        if open_links:
            from links.mavlink import MavlinkLink, Vehicle
            from mission.app import mavlink_options

            for v in chosen:
                info = child.vehicle_info(v.name)
                v2 = cfg2.vehicle(v.name)
                if v2.backend == "mavsdk":
                    from links.mavsdk_backend import MavsdkVehicle

                    links[v.name] = MavsdkVehicle(info["url"])
                else:
                    link = await MavlinkLink(info["url"], **mavlink_options(v2)).open()
                    veh = Vehicle.on(link, int(info["system_id"]))
                    veh.owns_link = True
                    links[v.name] = veh
        yield child
    finally:
        for link in links.values():
            with contextlib.suppress(Exception):
                await link.close()
        if control is not None and proc.poll() is None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(control.request("stop"), 2.0)
            control.close()
        end_process(proc)  # blocking (at most a few seconds), so that it runs even while the loop winds down
