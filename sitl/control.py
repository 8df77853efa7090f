"""Fault injection from another process: JSON-lines commands on stdin or on a loopback TCP socket.

A parent process (the demo, a closed-loop test) runs ``coneguard sitl --fleet FILE`` as a child and
drives its faults without sharing its interpreter. One command per line, one reply per line::

    {"id": 1, "cmd": "link", "vehicle": "quad", "up": false}          radio out of range / back
    {"id": 2, "cmd": "rc_mode", "vehicle": "quad", "mode": "POSCTL"}   the pilot's mode switch, held
    {"id": 3, "cmd": "kill_switch", "vehicle": "car", "engaged": true} PX4 kill switch / ArduPilot e-stop
    {"id": 4, "cmd": "rc_disarm", "vehicle": "car"}                    ArduPilot arm/disarm switch low
    {"id": 5, "cmd": "release_rc", "vehicle": "car"}                   the pilot lets go of the sticks
    {"id": 6, "cmd": "geofence_breach", "vehicle": "quad"}             the autopilot's own fence fires
    {"id": 7, "cmd": "param_set", "vehicle": "quad", "name": "COM_OF_LOSS_T", "value": 0.5}
    {"id": 8, "cmd": "status"}                                         per vehicle: mode, armed, truth
                                                                       position/velocity, target kind,
                                                                       on_ground, counters; physics time
    {"id": 9, "cmd": "stop"}                                           shut the emulator down

    -> {"id": 1, "ok": true, "result": ...}   or   {"id": 1, "ok": false, "error": "vehicle 'x': no such vehicle"}

``vehicle`` is a name or a system id. A malformed line gets ``ok: false`` naming what is wrong and
changes nothing; the emulator never stops because of a bad command. The TCP server binds
127.0.0.1 only.
"""

from __future__ import annotations

import asyncio
import json
import math
from typing import Any, Callable

MAX_LINE_BYTES = 64 * 1024


class ControlError(ValueError):
    """A refused control command; the message names the field that is wrong."""


class ControlChannel:
    """Dispatches control commands to an Emulator's vehicles (see the module docstring)."""

    def __init__(self, emulator: Any, on_stop: Callable[[], None]) -> None:
        self.emulator = emulator
        self.on_stop = on_stop
        self.counters: dict[str, int] = {"commands": 0, "errors": 0}
        self._cmds: dict[str, Callable[[dict[str, Any]], Any]] = {
            "link": self._link, "rc_mode": self._rc_mode, "kill_switch": self._kill_switch,
            "rc_disarm": self._rc_disarm, "release_rc": self._release_rc, "geofence_breach": self._geofence,
            "param_set": self._param_set, "status": self._status, "stop": self._stop,
        }

    # ----------------------------------------------------------------------------------- dispatch
    def handle_line(self, line: str | bytes) -> dict[str, Any]:
        """One command line -> its reply (never raises)."""
        self.counters["commands"] += 1
        req_id: Any = None
        try:
            if isinstance(line, bytes):
                line = line.decode("utf-8")
            try:
                req = json.loads(line)
            except ValueError as exc:
                raise ControlError(f"not valid JSON: {exc}") from None
            if not isinstance(req, dict):
                raise ControlError("a command must be a JSON object")
            req_id = req.get("id")
            cmd = req.get("cmd")
            if cmd not in self._cmds:
                raise ControlError(f"cmd: unknown command {cmd!r}; allowed: {sorted(self._cmds)}")
            result = self._cmds[cmd](req)
            return {"id": req_id, "ok": True, "result": result}
        except (ControlError, ValueError, KeyError, TypeError, UnicodeError) as exc:
            self.counters["errors"] += 1
            text = exc.args[0] if isinstance(exc, KeyError) and exc.args else str(exc)
            return {"id": req_id, "ok": False, "error": str(text)}

    def _vehicle(self, req: dict[str, Any]) -> Any:
        key = req.get("vehicle")
        if isinstance(key, bool) or not isinstance(key, (str, int)):
            raise ControlError(f"vehicle: expected a name or a system id, got {key!r}")
        try:
            return self.emulator.vehicle(key)
        except KeyError:
            raise ControlError(f"vehicle {key!r}: no such vehicle; have "
                               f"{[v.name for v in self.emulator.vehicles]}") from None

    @staticmethod
    def _bool(req: dict[str, Any], key: str, default: bool) -> bool:
        v = req.get(key, default)
        if not isinstance(v, bool):
            raise ControlError(f"{key}: expected true or false, got {v!r}")
        return v

    # ----------------------------------------------------------------------------------- commands
    def _link(self, req: dict[str, Any]) -> Any:
        v = self._vehicle(req)
        v.set_link_down(not self._bool(req, "up", True))
        return {"link_down": v.endpoint.link_down}

    def _rc_mode(self, req: dict[str, Any]) -> Any:
        v = self._vehicle(req)
        mode = req.get("mode")
        if not isinstance(mode, str):
            raise ControlError(f"mode: expected a mode name, got {mode!r}")
        try:
            pwm = v.inject_rc_mode(mode)
        except Exception as exc:  # noqa: BLE001 - an unknown mode names the allowed ones
            raise ControlError(f"mode: {exc}") from None
        return {"pwm": pwm, "mode": v.mode_name}

    def _kill_switch(self, req: dict[str, Any]) -> Any:
        v = self._vehicle(req)
        v.inject_kill_switch(self._bool(req, "engaged", True))
        return {"armed": v.armed}

    def _rc_disarm(self, req: dict[str, Any]) -> Any:
        v = self._vehicle(req)
        v.inject_rc_disarm()
        return {"armed": v.armed}

    def _release_rc(self, req: dict[str, Any]) -> Any:
        self._vehicle(req).release_rc()
        return None

    def _geofence(self, req: dict[str, Any]) -> Any:
        v = self._vehicle(req)
        v.inject_geofence_breach()
        return {"mode": v.mode_name}

    def _param_set(self, req: dict[str, Any]) -> Any:
        v = self._vehicle(req)
        name, value = req.get("name"), req.get("value")
        if not isinstance(name, str):
            raise ControlError(f"name: expected a parameter name, got {name!r}")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ControlError(f"value: expected a number, got {value!r}")
        try:
            return {"value": v.set_param(name, value, source="control")}
        except ValueError as exc:
            raise ControlError(str(exc)) from None

    def _status(self, req: dict[str, Any]) -> Any:
        out = []
        for v in self.emulator.vehicles:
            sim = v.sim
            p = sim.p_enu_m
            row = {"name": v.name, "system_id": v.system_id, "mode": v.mode_name, "armed": v.armed,
                   "link_down": v.endpoint.link_down, "p_enu_m": [float(c) for c in p]}
            # the ground truth a parent process checks a flight against (what it cannot read in-process)
            row["v_enu_mps"] = [float(c) for c in getattr(sim, "v_enu_mps", (math.nan,) * 3)]
            row["target_kind"] = str(getattr(sim, "target_kind", ""))
            row["on_ground"] = bool(getattr(sim, "on_ground", False))
            row["counters"] = {k: int(n) for k, n in v.counters.items()}
            out.append(row)
        return {"vehicles": out, "physics": self.emulator.stats()}

    def _stop(self, req: dict[str, Any]) -> Any:
        self.on_stop()
        return None

    # ----------------------------------------------------------------------------------- transports
    async def serve_stream(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter | None,
                           write: Callable[[str], None] | None = None) -> None:
        """Answer lines from ``reader`` until EOF (replies to ``writer`` or through ``write``)."""
        while True:
            try:
                line = await reader.readline()
            except ValueError:  # a line over the limit: drop what is buffered, answer, go on
                reply = {"id": None, "ok": False, "error": f"line longer than {MAX_LINE_BYTES} bytes"}
                self.counters["errors"] += 1
                line = b"\n"
            else:
                if not line:
                    return
                if not line.strip():
                    continue
                reply = self.handle_line(line)
            text = json.dumps(reply, default=float) + "\n"
            if writer is not None:
                writer.write(text.encode())
                await writer.drain()
            elif write is not None:
                write(text)

    async def start_tcp(self, port: int = 0) -> tuple[asyncio.AbstractServer, int]:
        """A loopback-only TCP server; returns it and its port."""
        async def client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            try:
                await self.serve_stream(reader, writer)
            except (ConnectionError, asyncio.IncompleteReadError):
                pass
            finally:
                writer.close()

        server = await asyncio.start_server(client, "127.0.0.1", port, limit=MAX_LINE_BYTES)
        return server, int(server.sockets[0].getsockname()[1])

    async def serve_stdin(self, write: Callable[[str], None]) -> None:
        """Commands on this process's stdin; returns at EOF (the parent went away)."""
        loop = asyncio.get_running_loop()
        reader = asyncio.StreamReader(limit=MAX_LINE_BYTES)
        import sys

        await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
        await self.serve_stream(reader, None, write)
