"""`coneguard sitl`: run the MAVLink vehicle emulator as a process.

    coneguard sitl --vehicle quadrotor --autopilot px4            # sends to udp 127.0.0.1:14540
    coneguard sitl --vehicle ackermann --autopilot ardupilot --instance 1   # 14541, system id 2
    coneguard sitl --listen --port 0 ...                          # bind a free port, answer udpout clients
    coneguard sitl --fleet examples/sitl_fleet.toml               # several vehicles + obstacles + mocap

As a child process (the demo, closed-loop tests):

    coneguard sitl --fleet FLEET.toml --ready-file ready.json --control-port 0 [--control-stdin]

Once every MAVLink endpoint is open and the mocap has published its first sample, it writes one
JSON object (atomically: a temporary file renamed into place) to ``--ready-file`` and prints the
same object as one line on stdout::

    {"event": "ready", "pid": 1234,
     "vehicles": [{"name": "quad", "system_id": 1, "kind": "quadrotor", "autopilot": "px4",
                   "port": 14540, "local_port": 40123, "url": "udpin://127.0.0.1:14540",
                   "mavproxy": "udpin:127.0.0.1:14540"}, ...],
     "mocap": {"listen": ["tcp/127.0.0.1:7447"], "connect": [], "key_prefix": "coneguard/mocap",
               "format": "json", "rate_hz": 120.0} | null,
     "control": {"tcp": "127.0.0.1:40999" | null, "stdin": true | false}}

``--control-port`` opens a loopback TCP socket and ``--control-stdin`` reads stdin for JSON-lines
fault-injection commands (:mod:`sitl.control`; with ``--control-stdin`` the emulator stops when
stdin closes, i.e. when its parent goes away). It runs until SIGINT, SIGTERM or a ``stop`` command.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import signal
import sys
from typing import Any

import os
from pathlib import Path

from sitl.control import ControlChannel
from sitl.emulator import Emulator
from sitl.mavlink_vehicle import VehicleSpec

MOCAP_READY_TIMEOUT_S = 25.0  # a mocap child spawns, imports numpy and Zenoh, opens a session: ~4 s on a busy 2-core machine, more with several emulators starting at once


def _hex_key(text: str) -> bytes:
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise argparse.ArgumentTypeError("--signing-key: expected 64 hex digits (a 32-byte key)") from None
    if len(key) != 32:
        raise argparse.ArgumentTypeError(f"--signing-key: expected 32 bytes (64 hex digits), got {len(key)} bytes")
    return key


def _home(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError("--home: expected LAT,LON,ALT in degrees and metres") from None
    if len(parts) != 3:
        raise argparse.ArgumentTypeError("--home: expected LAT,LON,ALT in degrees and metres")
    return parts[0], parts[1], parts[2]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--vehicle", choices=("quadrotor", "ackermann", "diffdrive"), default="quadrotor",
                        help="vehicle kind (default quadrotor)")
    parser.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4",
                        help="autopilot personality (ardupilot: ArduCopter for a quadrotor, ArduRover otherwise)")
    parser.add_argument("--instance", type=int, default=0, help="instance i: port 14540+i, system id i+1")
    parser.add_argument("--port", type=int, default=None,
                        help="port the client uses (default base port + instance); with --listen, 0 = any free port")
    parser.add_argument("--base-port", type=int, default=14540, help="PX4-SITL base port (default 14540)")
    parser.add_argument("--listen", action="store_true",
                        help="bind --port and answer whoever talks (clients use udpout) instead of sending to it")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind and send to (default 127.0.0.1)")
    parser.add_argument("--allow-non-loopback", action="store_true",
                        help="permit a --host outside 127.0.0.0/8 (off by default)")
    parser.add_argument("--system-id", type=int, default=None, help="MAVLink system id (default instance+1)")
    parser.add_argument("--signing-key", type=_hex_key, default=None,
                        help="MAVLink 2 signing key, 64 hex digits: unsigned commands/setpoints are then rejected")
    parser.add_argument("--event-log", default=None, help="JSON-lines event log file (appended)")
    parser.add_argument("--home", type=_home, default=None, help="LAT,LON,ALT of the local origin")
    parser.add_argument("--physics-rate", type=float, default=200.0, help="physics task rate in Hz (200..2000)")
    parser.add_argument("--no-hb-on-change", action="store_true",
                        help="no extra HEARTBEAT on arm/mode change (as real PX4)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="override an autopilot parameter at start (repeatable)")
    parser.add_argument("--fleet", default=None,
                        help="fleet TOML (sitl.fleet): several vehicles, scripted obstacles and the Zenoh mocap")
    parser.add_argument("--no-mocap", action="store_true", help="with --fleet: do not publish mocap poses")
    parser.add_argument("--mocap-process", action="store_true",
                        help="with --fleet: run the mocap in a process of its own (off the physics loop)")
    parser.add_argument("--ready-file", default=None,
                        help="write the ready JSON (vehicles, ports, URLs, mocap endpoint, control port) here once up")
    parser.add_argument("--control-port", type=int, default=None,
                        help="JSON-lines fault-injection commands on a loopback TCP port (0 = any free port)")
    parser.add_argument("--control-stdin", action="store_true",
                        help="JSON-lines fault-injection commands on stdin (replies on stdout); stop at EOF")


def _params(items: list[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--param {item!r}: expected NAME=VALUE")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise ValueError(f"--param {item!r}: VALUE must be a number") from None
    return out


def build(args: argparse.Namespace) -> tuple[list[VehicleSpec], list[Any]]:
    """The vehicle specs and extras an argument namespace asks for (raises ValueError on bad input)."""
    common: dict[str, Any] = {"host": args.host, "allow_non_loopback": args.allow_non_loopback,
                              "signing_key": args.signing_key, "hb_on_change": not args.no_hb_on_change,
                              "params": _params(args.param)}
    if args.home is not None:
        common.update(home_lat_deg=args.home[0], home_lon_deg=args.home[1], home_alt_m=args.home[2])
    if args.fleet is None:
        spec = VehicleSpec(kind=args.vehicle, autopilot=args.autopilot, instance=args.instance,
                           system_id=args.system_id, link="listen" if args.listen else "connect",
                           port=args.port, base_port=args.base_port, **common)
        return [spec], []
    from sitl import fleet as fleet_mod  # the physics half's strict loader

    fl = fleet_mod.load_fleet(args.fleet)
    # the fleet's own ports, system ids and home; the command line adds link, signing and the rest
    specs = fleet_mod.emulator_vehicle_specs(fl, link="listen" if args.listen else "connect", **common)
    if args.no_mocap:
        extras: list[Any] = []
    elif getattr(args, "mocap_process", False):
        extras = [fleet_mod.mocap_process(fl)]
    else:
        extras = [fleet_mod.mocap_publisher(fl)]
    return specs, extras


def ready_record(emu: Emulator, control_tcp: str | None, control_stdin: bool) -> dict[str, Any]:
    """What a parent process needs to talk to the running emulator (see the module docstring)."""
    mocap = None
    for extra in emu.extras:
        settings = getattr(extra, "settings", None)
        if settings is not None and hasattr(settings, "listen"):
            mocap = {"listen": list(settings.listen), "connect": list(settings.connect),
                     "key_prefix": settings.key_prefix or ("coneguard/mocap" if settings.fmt == "json" else "mocap"),
                     "format": settings.fmt, "rate_hz": settings.rate_hz}
    return {"event": "ready", "pid": os.getpid(), "vehicles": [
        {"name": v.name, "system_id": v.system_id, "kind": v.spec.kind, "autopilot": v.spec.autopilot,
         "port": v.port, "local_port": v.local_port, "url": v.client_url, "mavproxy": v.mavproxy_master}
        for v in emu.vehicles], "mocap": mocap, "control": {"tcp": control_tcp, "stdin": control_stdin}}


def write_ready_file(path: str | Path, record: dict[str, Any]) -> None:
    """Atomically: a reader sees no file or the whole object, never half of it."""
    p = Path(path)
    tmp = p.with_name(p.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(record) + "\n", encoding="utf-8")
    os.replace(tmp, p)


async def _serve(emu: Emulator, args: argparse.Namespace | None = None) -> None:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    control_port = getattr(args, "control_port", None)
    control_stdin = bool(getattr(args, "control_stdin", False))
    ready_file = getattr(args, "ready_file", None)
    async with emu:
        for extra in emu.extras:  # the mocap's first sample is out: its endpoint is up
            started = getattr(extra, "started", None)
            if isinstance(started, asyncio.Event):
                await asyncio.wait_for(started.wait(), MOCAP_READY_TIMEOUT_S)
        channel = ControlChannel(emu, stop.set)
        server = None
        tasks: list[asyncio.Task[Any]] = []
        tcp = None
        if control_port is not None:
            server, port = await channel.start_tcp(control_port)
            tcp = f"127.0.0.1:{port}"
        if control_stdin:
            async def stdin_then_stop() -> None:
                try:
                    await channel.serve_stdin(lambda text: print(text, end="", flush=True))
                finally:
                    stop.set()  # stdin closed: the parent is gone
            tasks.append(asyncio.create_task(stdin_then_stop()))
        record = ready_record(emu, tcp, control_stdin)
        # the start-up heap frozen (gc.freeze): no full collection walks it again while the fleet flies (one took
        # 40-60 ms in the app's process, mission.runctl.frozen_heap; here it would stall every vehicle's physics)
        gc.collect()
        gc.freeze()
        if ready_file:
            write_ready_file(ready_file, record)
        print(json.dumps(record), flush=True)
        try:
            await stop.wait()
        finally:
            for t in tasks:
                t.cancel()
            if server is not None:
                server.close()
    print(json.dumps({"event": "stopped", "stats": emu.stats()}), flush=True)


def run(args: argparse.Namespace) -> int:
    if args.control_port is not None and not 0 <= args.control_port <= 65535:
        raise ValueError(f"--control-port: must be within 0..65535, got {args.control_port}")
    specs, extras = build(args)
    emu = Emulator(specs, event_log=args.event_log, physics_rate_hz=args.physics_rate, extras=extras)
    asyncio.run(_serve(emu, args))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (python -m sitl.cli ...), same options as `coneguard sitl`."""
    parser = argparse.ArgumentParser(prog="coneguard sitl", description="MAVLink vehicle emulator")
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except (ValueError, OSError) as exc:
        print(f"coneguard sitl: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
