"""`coneguard demo`: the embedded default mission against the emulator in a process of its own.

Starts the emulator (a PX4 quadrotor, an ArduPilot Ackermann car, a PX4 differential-drive robot)
and its Zenoh mocap of two moving obstacles (one on a line, one on a circle) as a child process
(mission.emulator_process: ``coneguard sitl --fleet``, its mocap in a process of its own) on loopback
ports chosen at start, so the app's loop never shares a GIL with the physics, flies the mission of ``mission/embedded/demo.toml`` with the live view, writes
``runs/<timestamp>/`` (flight logs, metrics.json per vehicle, plots, summary.json) and prints a
summary with the same mission in the pure closed-loop simulator (``coneguard simulate``) beside it.

Ctrl-C once: every vehicle lands / stops and disarms, and everything is still written.
Ctrl-C twice: immediate exit (the emulator's own failsafe takes over the vehicles). The emulator child
is ended by its PID on every way out (and stops by itself if this process dies: its stdin closes).
The truth monitor reads the emulator's ground truth over its control channel (``status``).
Exit status from the vehicles' verdicts (mission.verdict): 0 all completed, 1 one failed, 3 one interrupted.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import math
import sys
from importlib import resources
from pathlib import Path
from typing import Any

from mission.config import MissionConfig, load_config
from mission.runctl import cancel_and_wait, fly_until_interrupted, override_run

#: Truth clearance sampling of the demo's monitor (Hz): the emulator's ground truth, not the mocap.
TRUTH_RATE_HZ = 50.0
#: The flight's metrics the summary keeps (mission.metrics; the same keys as `coneguard simulate`'s).
SUMMARY_KEYS = ("rmse_ss_m", "max_error_ss_m", "rmse_quiet_m", "max_error_quiet_m", "quiet_fraction", "rmse_all_m",
                "reach_time_s", "encounters", "min_clearance_m", "min_h", "collisions", "min_fence_clearance_m",
                "rejoins", "qp_fallbacks", "slack_active_steps", "steps", "min_clearance_flight_m",
                "collisions_flight", "verdict", "verdict_reasons")


def embedded_config_text() -> str:
    return resources.files("mission").joinpath("embedded/demo.toml").read_text(encoding="utf-8")


def embedded_config_path() -> Path:
    return Path(str(resources.files("mission").joinpath("embedded/demo.toml")))


def load_demo_config(duration_s: float | None = None, log_dir: str | None = None,
                     path: str | Path | None = None) -> MissionConfig:
    return override_run(load_config(path or embedded_config_path()), duration_s, log_dir)


def shifted_obstacles(cfg: MissionConfig, dt_s: float) -> MissionConfig:
    """The mission with every scripted obstacle advanced by dt_s (so that t = 0 of a simulation is the
    emulator time dt_s at which the vehicle started tracking)."""
    out = []
    for o in cfg.obstacles:
        m = o.motion
        if m == "constant_velocity":
            p0 = (o.p0_enu_m[0] + o.v_enu_mps[0] * dt_s, o.p0_enu_m[1] + o.v_enu_mps[1] * dt_s)  # type: ignore[attr-defined]
            o = dataclasses.replace(o, p0_enu_m=p0)
        elif m == "circle":
            o = dataclasses.replace(o, theta0_rad=o.theta0_rad + o.omega_radps * dt_s)  # type: ignore[attr-defined]
        elif m == "waypoints":
            continue  # no closed-form shift; left out of the comparison
        out.append(o)
    return dataclasses.replace(cfg, obstacles=tuple(out))


def simulate_side_by_side(cfg: MissionConfig, offsets_s: dict[str, float],
                          out_dir: Path | None = None) -> dict[str, dict[str, Any]]:
    """The same vehicles in `coneguard simulate` (pure closed loop, no MAVLink), obstacles time-aligned to
    the flight; written to ``out_dir/<vehicle>/`` when given. The same metrics and verdict keys as the flight's."""
    from mission.simulate import run_case, write_run

    out: dict[str, dict[str, Any]] = {}
    for v in cfg.vehicles:
        shifted = shifted_obstacles(cfg, offsets_s.get(v.name, 0.0))
        sim_cfg = dataclasses.replace(shifted, vehicles=tuple(dataclasses.replace(w, link="sim") for w in shifted.vehicles))
        try:
            result = run_case(sim_cfg, v.name)
            if out_dir is None:
                out[v.name] = result.verdict(0, v.metrics_params())
                continue
            out[v.name] = dict(write_run(out_dir / v.name, result, plots=False, params=v.metrics_params()))
        except Exception as exc:  # noqa: BLE001 - the comparison is informative, never fatal
            out[v.name] = {"error": f"{type(exc).__name__}: {exc}"}
    return out


async def fly_demo(cfg: MissionConfig, *, live: bool = True, plots: bool = True, run_dir: Path | None = None,
                   stop: asyncio.Event | None = None, force_plain: bool = False,
                   physics_rate_hz: float = 200.0) -> dict[str, Any]:
    """Fly ``cfg`` (its sitl vehicles) against the emulator child process; returns the summary dict."""
    from mission.app import MissionApp, new_run_dir
    from mission.emulator_process import emulator_process, truth_clearance_from_status
    from mission.liveview import live_view

    stop = stop or asyncio.Event()
    run_dir = run_dir or new_run_dir(cfg.run.log_dir)
    truth_min: dict[str, float] = {}
    offsets: dict[str, float] = {}
    run_dir.mkdir(parents=True, exist_ok=True)
    async with emulator_process(cfg, physics_rate_hz=physics_rate_hz, event_log=run_dir / "emulator_events.jsonl",
                                work_dir=run_dir / "emulator") as em:
        app = MissionApp(em.cfg, links=em.links, run_dir=run_dir, stop=stop, plots=plots)

        async def truth_monitor() -> None:
            period = 1.0 / TRUTH_RATE_HZ
            while True:
                t0 = app.clock.now()
                st = await em.status()
                t_local = 0.5 * (t0 + app.clock.now())  # the status was taken about halfway through the request
                for r in app.runners:
                    name = r.v.name
                    if r.phase in ("track", "prestream", "offboard", "hover", "stop", "land", "takeoff"):
                        c = truth_clearance_from_status(em.cfg, st, name)
                        truth_min[name] = min(truth_min.get(name, math.inf), c)
                    if name not in offsets and r.phase == "track" and math.isfinite(r.t_ref0):
                        offsets[name] = st["t_s"] - (t_local - r.t_ref0)  # emulator time at mission time 0
                await asyncio.sleep(period)

        monitor = asyncio.ensure_future(truth_monitor())
        view = asyncio.ensure_future(live_view(lambda: app.statuses, force_plain=force_plain, get_inputs=app.hub.status,
                                               title=f"coneguard demo -> {run_dir}")) if live else None
        try:
            result = await app.run()
        finally:
            await cancel_and_wait(monitor, view)
        emu_stats = (await em.status())["physics"]
    summary: dict[str, Any] = {"run_dir": str(result.run_dir), "ok": result.ok, "exit_code": result.exit_code,
                               "emulator": emu_stats,
                               "feed": {"counters": result.feed_counters, "drops": result.feed_drops},
                               "track_start_emulator_time_s": offsets, "vehicles": {}}
    for r in result.vehicles:
        m = r.metrics
        summary["vehicles"][r.name] = {
            "verdict": r.verdict, "verdict_reasons": r.verdict_reasons, "completed": r.completed, "error": r.error,
            "flight": {k: m.get(k) for k in SUMMARY_KEYS},
            "truth_min_clearance_m": truth_min.get(r.name),
            "timing": {k: r.stats.get(k) for k in ("jitter_p50_us", "jitter_p99_us", "compute_p50_us",
                                                   "compute_p99_us", "skipped_deadlines")},
        }
    return summary


def _fmt(v: Any, nd: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def print_summary(summary: dict[str, Any], sim: dict[str, dict[str, Any]] | None, stream: Any = None) -> None:
    stream = stream or sys.stdout
    w = lambda s: print(s, file=stream)  # noqa: E731
    w("")
    w(f"{'vehicle':<8} {'verdict':<11} {'rmse_ss':>8} {'(sim)':>8} {'rmse_qt':>8} {'(sim)':>8} {'max_qt':>8} {'(sim)':>8} "
      f"{'min_clear':>9} {'(truth)':>8} {'(sim)':>8} {'coll':>4} {'fallbk':>6} {'jit p99 ms':>10} {'cpu p99 ms':>10}")
    for name, v in summary["vehicles"].items():
        f, s = v["flight"], (sim or {}).get(name, {})
        t = v["timing"]
        w(f"{name:<8} {v.get('verdict') or '-':<11} {_fmt(f['rmse_ss_m']):>8} {_fmt(s.get('rmse_ss_m')):>8} "
          f"{_fmt(f['rmse_quiet_m']):>8} {_fmt(s.get('rmse_quiet_m')):>8} "
          f"{_fmt(f['max_error_quiet_m']):>8} {_fmt(s.get('max_error_quiet_m')):>8} {_fmt(f['min_clearance_m']):>9} "
          f"{_fmt(v['truth_min_clearance_m']):>8} {_fmt(s.get('min_clearance_m')):>8} {_fmt(f['collisions']):>4} "
          f"{_fmt(f['qp_fallbacks']):>6} {_fmt((t['jitter_p99_us'] or math.nan) / 1e3, 2):>10} "
          f"{_fmt((t['compute_p99_us'] or math.nan) / 1e3, 2):>10}")
        for reason in v.get("verdict_reasons") or []:
            w(f"  {name}: {reason}")
    w("rmse_ss: RMS tracking error from 3 s after the first reach of the boundary layer to the end, every tick; "
      "rmse_qt / max_qt: the same window without the ticks within 3 s of an obstacle row being on (at most 10 s "
      "per encounter) and the 3 s before an autopilot takeover was seen (the soft speed / steering barriers and the "
      "geofence never excluded; [metrics] sets the times); (sim): coneguard simulate, same mission; "
      "min_clear: measured (mocap + telemetry), (truth): emulator ground truth")
    w("")
    w(f"run written to {summary['run_dir']} (flight.bin, its export flight.csv/log.csv, metrics.json, xy.png/surface.png/barrier.png per "
      "vehicle; summary.json)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="tracking time per vehicle (default: the embedded mission's 40 s)")
    parser.add_argument("--log-dir", default=None, metavar="DIR", help="parent of the run directory (default runs/)")
    parser.add_argument("--config", type=Path, default=None, metavar="TOML",
                        help="fly this mission instead of the embedded one (its vehicles need link = 'sitl')")
    parser.add_argument("--print-config", action="store_true", help="print the embedded mission TOML and exit")
    parser.add_argument("--no-live", action="store_true", help="no live view (status lines are still printed at the end)")
    parser.add_argument("--plain", action="store_true", help="plain status lines even on a terminal")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    parser.add_argument("--no-compare", action="store_true", help="skip the side-by-side pure simulation")
    parser.add_argument("--event-loop", choices=("auto", "uvloop", "asyncio"), default=None,
                        help="override app.event_loop (auto: uvloop where installed, else the stdlib loop)")


def run(args: argparse.Namespace) -> int:
    if args.print_config:
        sys.stdout.write(embedded_config_text())
        return 0
    from mission import eventloop

    cfg = load_demo_config(args.duration, args.log_dir, args.config)
    try:
        factory = eventloop.loop_factory(args.event_loop or cfg.app.event_loop)
    except ValueError as exc:
        print(f"coneguard demo: error: {exc}", file=sys.stderr)
        return 2
    with asyncio.Runner(loop_factory=factory) as runner:
        summary = runner.run(_main(cfg, args))
    sim = None
    if not args.no_compare:
        print("simulating the same mission without MAVLink for comparison ...", flush=True)
        sim = simulate_side_by_side(cfg, summary.get("track_start_emulator_time_s", {}),
                                    Path(summary["run_dir"]) / "simulate")
        summary["simulate"] = sim
        Path(summary["run_dir"], "summary_demo.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    print_summary(summary, sim)
    return int(summary["exit_code"])


async def _main(cfg: MissionConfig, args: argparse.Namespace) -> dict[str, Any]:
    def notice() -> None:
        print("\nconeguard demo: stopping: landing / stopping every vehicle (Ctrl-C again to quit now)",
              file=sys.stderr, flush=True)

    summary, interrupted = await fly_until_interrupted(
        lambda stop: fly_demo(cfg, live=not args.no_live and cfg.app.live_view, plots=not args.no_plots,
                              stop=stop, force_plain=args.plain), notice)
    summary["interrupted"] = interrupted
    Path(summary["run_dir"], "summary_demo.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return summary
