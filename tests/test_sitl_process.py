"""`coneguard sitl --fleet` as a child process: the ready file and the fault-injection channel.

The parent (this test) reads every vehicle's system id, port and URL and the Zenoh mocap endpoint
from the ready file, then drives faults over the loopback TCP control socket and over stdin, and
checks their effect on the wire with its own MAVLink clients and Zenoh subscriber.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.sitl_support import RawClient, run
from tests.support import free_tcp_port, free_udp_port

ROOT = Path(__file__).resolve().parents[1]


def _fleet(tmp_path: Path, p1: int, p2: int, zport: int) -> Path:
    fleet = tmp_path / "fleet.toml"
    fleet.write_text(f"""
[mocap]
listen = ["tcp/127.0.0.1:{zport}"]
rate_hz = 50.0

[[vehicles]]
name = "quad"
kind = "quadrotor"
autopilot = "px4"
system_id = 21
port = {p1}

[[vehicles]]
name = "car"
kind = "ackermann"
autopilot = "ardupilot"
system_id = 22
port = {p2}

[[obstacles]]
name = "walker"
radius_m = 0.3
motion = "static"
p_enu_m = [2.0, 1.0]
""")
    return fleet


def _spawn(args: list[str], out: Path, stdin: Any = subprocess.DEVNULL) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "mission.cli", "sitl", *args], stdout=open(out, "wb"),
                            stderr=subprocess.STDOUT, stdin=stdin, cwd=str(ROOT))


def _wait_file(path: Path, proc: subprocess.Popen[bytes], out: Path, timeout_s: float = 20.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists():
            return json.loads(path.read_text())
        if proc.poll() is not None:
            raise AssertionError(f"emulator exited with {proc.returncode}: {out.read_text()}")
        time.sleep(0.05)
    raise TimeoutError(f"no ready file within {timeout_s} s: {out.read_text()}")


def _stop(proc: subprocess.Popen[bytes]) -> int:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
    return proc.returncode


class Control:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer, self.n = reader, writer, 0

    @classmethod
    async def connect(cls, hostport: str) -> "Control":
        host, port = hostport.rsplit(":", 1)
        r, w = await asyncio.open_connection(host, int(port))
        return cls(r, w)

    async def __call__(self, cmd: str, **kw: Any) -> dict[str, Any]:
        self.n += 1
        self.writer.write((json.dumps({"id": self.n, "cmd": cmd, **kw}) + "\n").encode())
        await self.writer.drain()
        reply = json.loads(await asyncio.wait_for(self.reader.readline(), 5.0))
        assert reply["id"] == self.n
        return reply


def test_child_process_ready_file_mocap_and_tcp_fault_injection(tmp_path):
    p1, p2, zport = free_udp_port(), free_udp_port(), free_tcp_port()
    fleet = _fleet(tmp_path, p1, p2, zport)
    ready_path = tmp_path / "ready.json"
    out = tmp_path / "sitl.out"

    async def main() -> None:
        quad_c, car_c = await RawClient.listen(p1), await RawClient.listen(p2)
        proc = _spawn(["--fleet", str(fleet), "--ready-file", str(ready_path), "--control-port", "0",
                       "--no-hb-on-change"], out)
        try:
            ready = await asyncio.to_thread(_wait_file, ready_path, proc, out)
            assert ready["event"] == "ready" and ready["pid"] == proc.pid
            by_name = {v["name"]: v for v in ready["vehicles"]}
            assert by_name["quad"]["system_id"] == 21 and by_name["quad"]["port"] == p1
            assert by_name["car"]["url"] == f"udpin://127.0.0.1:{p2}" and by_name["car"]["autopilot"] == "ardupilot"
            assert ready["mocap"]["listen"] == [f"tcp/127.0.0.1:{zport}"]
            assert ready["mocap"]["key_prefix"] == "coneguard/mocap" and ready["control"]["stdin"] is False
            host, _port = ready["control"]["tcp"].rsplit(":", 1)
            assert host == "127.0.0.1"

            # the mocap endpoint of the ready file works: a Zenoh subscriber gets the walker
            from links.zenoh_feed import open_session
            got: list[str] = []
            session = await asyncio.to_thread(open_session, ready["mocap"]["listen"], [])
            sub = session.declare_subscriber(f"{ready['mocap']['key_prefix']}/walker/pose",
                                             lambda s: got.append(str(s.key_expr)))
            try:
                t_end = time.monotonic() + 5.0
                while not got and time.monotonic() < t_end:
                    await asyncio.sleep(0.05)
                assert got, "no mocap sample from the child's endpoint"
            finally:
                sub.undeclare()
                session.close()

            await quad_c.wait_for("HEARTBEAT", timeout_s=5.0)
            await car_c.wait_for("HEARTBEAT", timeout_s=5.0)
            ctl = await Control.connect(ready["control"]["tcp"])
            st = await ctl("status")
            assert st["ok"] and [v["name"] for v in st["result"]["vehicles"]] == ["quad", "car"]

            # link down / up: the quad's datagrams stop, then come back
            assert (await ctl("link", vehicle="quad", up=False))["result"] == {"link_down": True}
            await asyncio.sleep(0.3)
            n = quad_c.count("HEARTBEAT") + quad_c.count("ATTITUDE")
            await asyncio.sleep(1.2)
            assert quad_c.count("HEARTBEAT") + quad_c.count("ATTITUDE") == n
            assert (await ctl("link", vehicle=21, up=True))["ok"]
            await quad_c.wait_for("ATTITUDE", timeout_s=2.0, since=time.monotonic())

            # the pilot's RC mode switch on the ArduRover: HOLD in the next HEARTBEAT, with a STATUSTEXT
            since = time.monotonic()
            r = await ctl("rc_mode", vehicle="car", mode="HOLD")
            assert r["ok"], r
            await car_c.wait_for("HEARTBEAT", lambda m: m.custom_mode == 4, 2.0, since)
            await car_c.wait_for("STATUSTEXT", lambda m: "RC mode switch" in m.text, 2.0, since)

            # a parameter, a kill switch on the PX4 quad (armed first over MAVLink), a fence breach
            assert (await ctl("param_set", vehicle="quad", name="COM_KILL_DISARM", value=0.5))["ok"]
            ack = await quad_c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED
            since = time.monotonic()
            assert (await ctl("kill_switch", vehicle="quad", engaged=True))["ok"]
            await quad_c.wait_for("STATUSTEXT", lambda m: m.text == "Kill-switch engaged", 2.0, since)
            await quad_c.wait_for("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED,
                                  3.0, since)
            r = await ctl("geofence_breach", vehicle="car")
            assert r["ok"]  # FENCE_ACTION 1 = RTL on ArduRover
            await car_c.wait_for("HEARTBEAT", lambda m: m.custom_mode == 11, 2.0, since)

            # bad commands are refused naming the field, and change nothing
            for bad, word in (({"cmd": "rc_mode", "vehicle": "nobody", "mode": "HOLD"}, "nobody"),
                              ({"cmd": "rc_mode", "vehicle": "car", "mode": "WARP"}, "WARP"),
                              ({"cmd": "param_set", "vehicle": "quad", "name": "COM_OF_LOSS_T", "value": 1e9},
                               "COM_OF_LOSS_T"),
                              ({"cmd": "link", "vehicle": "quad", "up": "yes"}, "up"),
                              ({"cmd": "fly"}, "fly")):
                r = await ctl(**bad)
                assert not r["ok"] and word in r["error"], (bad, r)
            ctl.writer.write(b"{not json\n")
            await ctl.writer.drain()
            r = json.loads(await asyncio.wait_for(ctl.reader.readline(), 5.0))
            assert not r["ok"] and "JSON" in r["error"]

            assert (await ctl("stop"))["ok"]
            ctl.writer.close()
            rc = await asyncio.to_thread(proc.wait, 10.0)
            assert rc == 0
        finally:
            _stop(proc)
            quad_c.close()
            car_c.close()

    run(main(), 60.0)
    assert '"stopped"' in out.read_text()


def test_stdin_control_answers_on_stdout_and_eof_stops_the_emulator(tmp_path):
    port = free_udp_port()
    out = tmp_path / "sitl.out"
    proc = _spawn(["--vehicle", "diffdrive", "--autopilot", "px4", "--port", str(port), "--control-stdin",
                   "--ready-file", str(tmp_path / "ready.json")], out, stdin=subprocess.PIPE)
    try:
        ready = _wait_file(tmp_path / "ready.json", proc, out)
        assert ready["control"] == {"tcp": None, "stdin": True} and ready["mocap"] is None
        assert proc.stdin is not None
        proc.stdin.write(b'{"id": 7, "cmd": "rc_mode", "vehicle": 1, "mode": "MANUAL"}\n')
        proc.stdin.flush()
        deadline = time.monotonic() + 10.0
        reply = None
        while reply is None and time.monotonic() < deadline:
            for line in out.read_text().splitlines():
                if line.startswith('{"id": 7'):
                    reply = json.loads(line)
            time.sleep(0.05)
        assert reply is not None and reply["ok"] and reply["result"]["mode"] == "MANUAL", out.read_text()
        proc.stdin.close()  # the parent goes away: the emulator stops on its own
        assert proc.wait(10.0) == 0
    finally:
        _stop(proc)


class _PortSquatter:
    """A hostile neighbour: binds every port a fleet file under ``root`` names as soon as the file
    appears, before the emulator child could. A parent that picks ports and writes them for the
    child to bind later loses them to it (the race of several fleets starting at once); a child
    that binds its own ports (port 0) and reports them leaves it nothing to take."""

    def __init__(self, root: Path) -> None:
        import socket
        import threading

        self._socket = socket
        self.root = root
        self.taken: list[tuple[str, int]] = []
        self._held: list[Any] = []
        self._seen: set[Path] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _take(self, kind: int, port: int) -> None:
        s = self._socket.socket(self._socket.AF_INET, kind)
        try:
            s.bind(("127.0.0.1", port))
            if kind == self._socket.SOCK_STREAM:
                s.listen()
        except OSError:
            s.close()
            return
        self._held.append(s)
        self.taken.append(("udp" if kind == self._socket.SOCK_DGRAM else "tcp", port))

    def _run(self) -> None:
        import tomllib

        while not self._stop.is_set():
            for f in self.root.glob("*/fleet.toml"):
                if f in self._seen:
                    continue
                try:
                    doc = tomllib.loads(f.read_text(encoding="utf-8"))
                except (OSError, ValueError):
                    continue  # being written: next round
                self._seen.add(f)
                for v in doc.get("vehicles", []):
                    if int(v.get("port", 0)):
                        self._take(self._socket.SOCK_DGRAM, int(v["port"]))
                for e in doc.get("mocap", {}).get("listen", []):
                    if int(e.rsplit(":", 1)[1]):
                        self._take(self._socket.SOCK_STREAM, int(e.rsplit(":", 1)[1]))
            time.sleep(0.001)

    def __enter__(self) -> "_PortSquatter":
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join(5.0)
        for s in self._held:
            s.close()


def test_fleets_started_at_once_bind_their_own_ports(tmp_path):
    """Three emulator children started at the same moment (as ``bench.fleet`` starts one per group of
    vehicles), beside a neighbour that grabs every port named before it is bound: each child binds
    its MAVLink and Zenoh ports itself, reports them, and every vehicle answers on the port reported."""
    import contextlib
    import socket
    import tomllib

    from mission.config import parse_config
    from mission.demo import embedded_config_path
    from mission.emulator_process import emulator_process

    raw = tomllib.loads(embedded_config_path().read_text(encoding="utf-8"))
    vehicles = []
    for i in range(6):
        v = json.loads(json.dumps(raw["vehicles"][i % len(raw["vehicles"])]))
        v["name"] = f"v{i}"
        v["reference"]["center_enu_m"] = [4.0 * i, 0.0]
        vehicles.append(v)
    cfg = parse_config({"version": 1, "name": "fleets at once", "run": raw["run"], "safety": raw["safety"],
                        "mocap": raw["mocap"], "obstacles": raw["obstacles"], "vehicles": vehicles}, "fleets at once")
    groups = [[f"v{i}", f"v{i + 1}"] for i in (0, 2, 4)]

    async def body() -> tuple[list[int], list[str], dict[str, bool]]:
        async with contextlib.AsyncExitStack() as stack:
            children = await asyncio.gather(*(stack.enter_async_context(emulator_process(
                cfg, vehicles=g, obstacles=(k == 0), work_dir=tmp_path / f"sitl{k}", open_links=False, nice=None))
                for k, g in enumerate(groups)))
            ports = [int(v["port"]) for c in children for v in c.ready["vehicles"]]
            endpoints = [c.zenoh_endpoint for c in children]
            answered: dict[str, bool] = {}
            for c in children:
                for v in c.ready["vehicles"]:
                    cl = await RawClient.connect(int(v["port"]))
                    try:
                        cl.heartbeat()
                        hb = await cl.wait_for("HEARTBEAT", timeout_s=10.0)
                        answered[v["name"]] = hb.get_srcSystem() == int(v["system_id"])
                    finally:
                        cl.close()
            for e in endpoints:  # held by the mocap child: nobody else can bind it
                with socket.socket() as s, pytest.raises(OSError):
                    s.bind(("127.0.0.1", int(e.rsplit(":", 1)[1])))
            return ports, endpoints, answered

    with _PortSquatter(tmp_path) as squatter:
        ports, endpoints, answered = run(body(), timeout_s=120.0)
    assert squatter.taken == []  # nothing was named before it was held
    assert len(set(ports)) == 6 and all(p > 0 for p in ports)
    assert len(set(endpoints)) == 3
    assert answered == {f"v{i}": True for i in range(6)}
