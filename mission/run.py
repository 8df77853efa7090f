"""`coneguard run MISSION.toml`: fly a mission against external vehicles (or the in-process emulator).

Vehicles with a MAVLink URL (``udpin://127.0.0.1:14540`` for PX4 SITL, ``udpout://127.0.0.1:14550`` /
``serial:///dev/ttyACM0:57600`` for ArduPilot, ...) are flown over that link with the configured
backend; vehicles with ``link = "sitl"`` are started on the emulator in a child process (together with
its mocap: mission.emulator_process); vehicles with ``backend = "perfect"`` fly the in-process perfect autopilot (sim.perfect_autopilot:
u* applied to the true model, the file's scripted obstacles as mocap), in real time. Obstacle tracks come from Zenoh (``[zenoh]``: JSON on ``coneguard/mocap/<body>/pose`` or ROS 2
PoseStamped CDR from zenoh-bridge-ros2dds on ``mocap/<body>/pose``).

Before anything arms the mission is checked (`coneguard check`: reference feasibility, SMC gain,
links, rates, watchdogs); a failing check refuses to fly unless ``--no-check``.
Ctrl-C once: land / stop and disarm every vehicle, write everything. The exit code follows the vehicles'
verdicts (mission.verdict): 0 every vehicle completed, 1 one failed, 3 one was interrupted (the autopilot took
control, or a stop request), 2 nothing flew.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import sys
from pathlib import Path
from typing import Any

from mission.config import MissionConfig, load_config
from mission.runctl import cancel_and_wait, fly_until_interrupted, override_run


def preflight(cfg: MissionConfig) -> tuple[bool, str]:
    """coneguard check's verdict and report for a loaded mission."""
    from mission.check import check_config, format_report
    from mission.preflight import check_links, format_findings

    checks = check_config(cfg)
    findings = check_links(cfg)
    ok = all(c.ok for c in checks) and not any(f.level == "error" for f in findings)
    return ok, format_report(cfg.source, checks) + "\n" + format_findings(findings)


async def fly_mission(cfg: MissionConfig, *, live: bool = True, plots: bool = True, stop: asyncio.Event | None = None,
                      force_plain: bool = False, run_dir: Path | None = None) -> Any:
    """Fly every vehicle of ``cfg``; the sitl ones on an emulator child process. Returns the MissionResult."""
    from mission.app import MissionApp, new_run_dir
    from mission.emulator_process import emulator_process
    from mission.liveview import live_view

    bad = [v.name for v in cfg.vehicles if v.link == "sim" and v.backend != "perfect"]
    if bad:
        raise ValueError(f"{cfg.source}: vehicle(s) {', '.join(bad)} have link = 'sim': use `coneguard simulate` "
                         "for them, or give a MAVLink URL / 'sitl'")
    stop = stop or asyncio.Event()
    run_dir = run_dir or new_run_dir(cfg.run.log_dir)
    async with contextlib.AsyncExitStack() as stack:
        links: dict[str, Any] = {}
        if any(v.link == "sitl" for v in cfg.vehicles):
            run_dir.mkdir(parents=True, exist_ok=True)
            em = await stack.enter_async_context(emulator_process(cfg, event_log=run_dir / "emulator_events.jsonl",
                                                                  work_dir=run_dir / "emulator"))
            links.update(em.links)
            # the emulated vehicles' mocap joins the configured Zenoh session: connect to both
            z = dataclasses.replace(cfg.zenoh, connect=tuple(dict.fromkeys((*cfg.zenoh.connect, em.zenoh_endpoint))))
            cfg = dataclasses.replace(cfg, zenoh=z, vehicles=tuple(
                em.cfg.vehicle(v.name) if v.link == "sitl" else v for v in cfg.vehicles))
        world = None
        if any(v.backend == "perfect" for v in cfg.vehicles):
            # the perfect autopilot in this process, on the loop's clock (time.monotonic here: real time)
            from mission.timing import LoopClock
            from sim.perfect_autopilot import PerfectWorld

            world = PerfectWorld(cfg, LoopClock())
            links.update(world.links)
        app = MissionApp(cfg, links=links, run_dir=run_dir, stop=stop, plots=plots)
        if world is not None:
            world.attach(app.hub.on_sample)  # the scripted obstacles' mocap, beside any Zenoh feed
        view = asyncio.ensure_future(live_view(lambda: app.statuses, force_plain=force_plain, get_inputs=app.hub.status,
                                               title=f"coneguard run -> {run_dir}")) if live else None
        try:
            return await app.run()
        finally:
            await cancel_and_wait(view)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mission", type=Path, metavar="MISSION.toml", help="the mission file")
    parser.add_argument("--duration", type=float, default=None, metavar="S", help="override run.duration_s")
    parser.add_argument("--log-dir", default=None, metavar="DIR", help="override run.log_dir")
    parser.add_argument("--no-check", action="store_true", help="fly even if `coneguard check` fails (not advised)")
    parser.add_argument("--no-live", action="store_true", help="no live view")
    parser.add_argument("--plain", action="store_true", help="plain status lines even on a terminal")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    parser.add_argument("--event-loop", choices=("auto", "uvloop", "asyncio"), default=None,
                        help="override app.event_loop (auto: uvloop where installed, else the stdlib loop)")


def run(args: argparse.Namespace) -> int:
    cfg = override_run(load_config(args.mission), args.duration, args.log_dir)
    ok, report = preflight(cfg)
    if not ok:
        print(report, file=sys.stderr)
        if not args.no_check:
            print("coneguard run: the mission does not pass `coneguard check`; not arming (--no-check overrides)",
                  file=sys.stderr)
            return 1
    from links.errors import LinkError
    from mission import eventloop
    from mission.app import MissionError

    try:
        factory = eventloop.loop_factory(args.event_loop or cfg.app.event_loop)
    except ValueError as exc:
        print(f"coneguard run: error: {exc}", file=sys.stderr)
        return 2
    try:
        with asyncio.Runner(loop_factory=factory) as runner:
            result = runner.run(_main(cfg, args))
    except (MissionError, LinkError) as exc:  # nothing armed: a link could not be opened, a vehicle is missing
        print(f"coneguard run: error: {exc}", file=sys.stderr)
        return 2
    for v in result.vehicles:
        m = v.metrics
        print(f"{v.name}: {v.verdict}{': ' + '; '.join(v.verdict_reasons) if v.verdict_reasons else ''} "
              f"rmse_ss_m={m.get('rmse_ss_m')} max_error_quiet_m={m.get('max_error_quiet_m')} "
              f"min_clearance_m={m.get('min_clearance_m')} collisions={m.get('collisions')} "
              f"qp_fallbacks={m.get('qp_fallbacks')} jitter_p99_us={v.stats.get('jitter_p99_us')}")
    print(f"run written to {result.run_dir}")
    return result.exit_code


async def _main(cfg: MissionConfig, args: argparse.Namespace) -> Any:
    def notice() -> None:
        print("\nconeguard run: stopping: landing / stopping every vehicle (Ctrl-C again to quit now)",
              file=sys.stderr, flush=True)

    result, _ = await fly_until_interrupted(
        lambda stop: fly_mission(cfg, live=not args.no_live and cfg.app.live_view, plots=not args.no_plots,
                                 stop=stop, force_plain=args.plain), notice)
    return result
