"""Test support for the emulator tests: free ports and a small raw MAVLink client on loopback.

`RawClient` is an independent asyncio UDP client with its own pymavlink codec (a GCS 255/190), so
the tests check what really goes over the wire: it remembers every message it received and lets a
test wait on a condition with a timeout (never a sleep).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import struct
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, AsyncIterator, Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.emulator import Emulator, VehicleSpec
from tests.support import free_udp_port


class RawClient(asyncio.DatagramProtocol):
    """A minimal GCS: binds 127.0.0.1, sends to the vehicle, records what comes back."""

    def __init__(self, system_id: int = 255, component_id: int = 190, signing_key: bytes | None = None) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 1
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        self.transport: asyncio.DatagramTransport | None = None
        self.remote: tuple[str, int] | None = None
        self.received: dict[str, list[tuple[float, Any]]] = defaultdict(list)
        self._changed = asyncio.Event()
        self.vehicle_sysid: int | None = None

    # -- lifecycle --------------------------------------------------------------------------
    @classmethod
    async def listen(cls, port: int, **kw: Any) -> "RawClient":
        """udpin: bind ``port`` and wait for the vehicle to talk (PX4-SITL style)."""
        self = cls(**kw)
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: self, local_addr=("127.0.0.1", port))
        return self

    @classmethod
    async def connect(cls, port: int, **kw: Any) -> "RawClient":
        """udpout: bind any port and talk to the vehicle listening on ``port``."""
        self = cls(**kw)
        self.remote = ("127.0.0.1", port)
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: self, local_addr=("127.0.0.1", 0))
        return self

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    # -- receive ------------------------------------------------------------------------------
    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.remote is None:
            self.remote = addr
        try:
            msgs = self.mav.parse_buffer(data) or []
        except mavlink.MAVError:
            return
        now = time.monotonic()
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                continue
            if m.get_type() == "HEARTBEAT" and self.vehicle_sysid is None:
                self.vehicle_sysid = m.get_srcSystem()
            self.received[m.get_type()].append((now, m))
        self._changed.set()

    def last(self, msg_type: str) -> Any | None:
        lst = self.received.get(msg_type)
        return lst[-1][1] if lst else None

    def count(self, msg_type: str) -> int:
        return len(self.received.get(msg_type, ()))

    async def wait_for(self, msg_type: str, predicate: Callable[[Any], bool] = lambda m: True,
                       timeout_s: float = 3.0, since: float | None = None) -> Any:
        """The first message of a type (received after ``since``) that satisfies ``predicate``."""
        deadline = time.monotonic() + timeout_s
        checked = 0
        while True:
            lst = self.received.get(msg_type, [])
            for t, m in lst[checked:]:
                if (since is None or t >= since) and predicate(m):
                    return m
            checked = len(lst)
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"no {msg_type} matching the condition within {timeout_s} s")
            self._changed.clear()
            try:
                await asyncio.wait_for(self._changed.wait(), remaining)
            except TimeoutError:
                pass

    async def wait_stamped(self, msg_type: str, predicate: Callable[[Any], bool] = lambda m: True,
                           timeout_s: float = 3.0, since: float | None = None) -> tuple[float, Any]:
        m = await self.wait_for(msg_type, predicate, timeout_s, since)
        for t, mm in self.received[msg_type]:
            if mm is m:
                return t, m
        raise AssertionError("unreachable")

    # -- send ---------------------------------------------------------------------------------
    def send(self, msg: Any) -> None:
        assert self.transport is not None and self.remote is not None, "vehicle address unknown yet"
        self.transport.sendto(msg.pack(self.mav), self.remote)
        self.mav.seq = (self.mav.seq + 1) % 256

    def send_raw(self, data: bytes) -> None:
        assert self.transport is not None and self.remote is not None
        self.transport.sendto(data, self.remote)

    def heartbeat(self) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))

    async def command(self, command: int, *params: float, target: tuple[int, int] | None = None,
                      timeout_s: float = 1.0) -> Any:
        """COMMAND_LONG; returns the matching COMMAND_ACK (raises TimeoutError without one)."""
        p = list(params) + [0.0] * (7 - len(params))
        ts, tc = target if target is not None else (self.vehicle_sysid or 1, 1)
        since = time.monotonic()
        self.send(mavlink.MAVLink_command_long_message(ts, tc, command, 0, *p))
        return await self.wait_for("COMMAND_ACK", lambda m: m.command == command, timeout_s, since)

    async def command_int(self, command: int, frame: int, p1: float, p2: float, p3: float, p4: float,
                          x: int, y: int, z: float, timeout_s: float = 1.0) -> Any:
        since = time.monotonic()
        self.send(mavlink.MAVLink_command_int_message(self.vehicle_sysid or 1, 1, frame, command, 0, 0,
                                                      p1, p2, p3, p4, x, y, z))
        return await self.wait_for("COMMAND_ACK", lambda m: m.command == command, timeout_s, since)

    def setpoint_local(self, type_mask: int, frame: int = mavlink.MAV_FRAME_LOCAL_NED,
                       pos: tuple[float, float, float] = (0.0, 0.0, 0.0),
                       vel: tuple[float, float, float] = (0.0, 0.0, 0.0),
                       acc: tuple[float, float, float] = (0.0, 0.0, 0.0), yaw: float = 0.0, yaw_rate: float = 0.0,
                       target_system: int | None = None) -> None:
        self.send(mavlink.MAVLink_set_position_target_local_ned_message(
            0, target_system if target_system is not None else (self.vehicle_sysid or 1), 1, frame, type_mask,
            *pos, *vel, *acc, yaw, yaw_rate))


@contextlib.asynccontextmanager
async def emulated(*spec_kwargs: dict[str, Any], **emu_kwargs: Any) -> AsyncIterator[tuple[Emulator, list[RawClient]]]:
    """An emulator with one raw client per vehicle; each client listens before its vehicle talks."""
    clients, specs = [], []
    for i, kw in enumerate(spec_kwargs):
        port = free_udp_port()
        clients.append(await RawClient.listen(port))
        specs.append(VehicleSpec(instance=i, port=port, **kw))
    try:
        async with Emulator(specs, **emu_kwargs) as emu:
            for c in clients:
                await c.wait_for("HEARTBEAT", timeout_s=2.0)
            yield emu, clients
    finally:
        for c in clients:
            c.close()


def run(coro: Any, timeout_s: float = 30.0) -> Any:
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


async def set_param(c: RawClient, name: str, value: float, ptype: int) -> Any:
    since = time.monotonic()
    c.send(mavlink.MAVLink_param_set_message(c.vehicle_sysid, 1, name.encode(), value, ptype))
    return await c.wait_for("PARAM_VALUE", lambda m: m.param_id == name, 1.0, since)


def int32_as_float(v: int) -> float:
    """PX4's byte-wise encoding of an INT32 parameter value."""
    return struct.unpack("<f", struct.pack("<i", v))[0]


class EmulatorProcess:
    """`coneguard sitl ...` as a subprocess: stdout/stderr to a file (never a PIPE nobody reads),
    the ready line parsed, and stopped by PID at exit (SIGTERM, then SIGKILL)."""

    def __init__(self, args: list[str], workdir: Path, name: str = "sitl") -> None:
        self.args = args
        self.out_path = workdir / f"{name}.out"
        self.proc: subprocess.Popen[bytes] | None = None
        self.ready: dict[str, Any] | None = None
        self.returncode: int | None = None

    def __enter__(self) -> "EmulatorProcess":
        cmd = [sys.executable, "-m", "mission.cli", "sitl", *self.args]
        self._out = open(self.out_path, "wb")
        self.proc = subprocess.Popen(cmd, stdout=self._out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     cwd=str(Path(__file__).resolve().parents[1]))
        return self

    def wait_ready(self, timeout_s: float = 15.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in self.out_path.read_text(errors="replace").splitlines():
                if line.startswith("{") and '"ready"' in line:
                    self.ready = json.loads(line)
                    return self.ready
            assert self.proc is not None
            if self.proc.poll() is not None:
                raise AssertionError(f"emulator exited with {self.proc.returncode}: {self.out_path.read_text()}")
            time.sleep(0.05)
        raise TimeoutError(f"emulator not ready within {timeout_s} s: {self.out_path.read_text()}")

    def stop(self, timeout_s: float = 5.0) -> int:
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        self.returncode = self.proc.returncode
        return self.returncode

    def __exit__(self, *exc: Any) -> None:
        try:
            self.stop()
        finally:
            self._out.close()


def read_events(path: Path) -> list[dict[str, Any]]:
    """The JSON-lines event log written so far (a torn last line is skipped)."""
    out = []
    if not path.exists():
        return out
    for line in path.read_text(errors="replace").splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            pass
    return out
