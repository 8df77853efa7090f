"""The campaign on the emulator: the mission app flying real MAVLink against the emulator, real Zenoh mocap.

    python -m bench.campaign --emulator [--episodes N] [--workers W] [--quick] [--json] [--load N] [--keep DIR]
    python -m bench.campaign_emulator ...            (the same; --save FILE, --summarize FILE ... as bench.campaign)

Each episode is one short mission (``DURATION_S`` of tracking) of one vehicle kind and autopilot flavour
(cycling through PX4 / ArduPilot quadrotor, Ackermann car and diff drive), flown by mission.app.MissionApp over
MAVLink on 127.0.0.1 against the in-process emulator (mission.inprocess.emulated_mission: the flavour's inner
loops, RK4 physics at 200 Hz, the matched disturbance at the vehicle's d_bar, telemetry noise) with 1-2 scripted
obstacles published by the emulator's mocap over Zenoh at 120 Hz (5 mm noise, 5 % dropout), tracked by the
app's hub (plausibility gate, recursive estimator), in real time. Episodes are drawn from their seed:

* obstacles move at constant velocity, on a circle, or stand still, each aimed at the point the reference
  passes at a random hit time (3-9 s into tracking); the rovers' come from ahead;
* a verified collision course: the pure simulator (mission.simulate, the same vehicle, unfiltered, the
  obstacles in reference time) makes every obstacle's disk overlap the vehicle's with the tracking start
  shifted by -0.3, 0 and +0.3 s (the app starts tracking a variable time after the emulator starts: connect,
  arm, take-off); the tracking start assumed is :data:`TRACK_START_S`, and each episode reports the measured
  one (``track_start_error_s``) so an episode whose course was not the one verified is visible;
* no obstacle comes within 0.5 m of the spawn point before tracking starts.

Ground truth (the emulator's physics, not the mocap): the true clearance (centre distance minus combined radius)
is sampled after every physics step the sampler sees (``truth_coverage`` = steps sampled / steps run), from the
emulator's start to the mission's end; a collision is a true clearance < 0. Also per episode: the mission's
verdict and its reasons (mission.verdict; a "failed" verdict for tracking alone, the boundary layer not reached
or the error bound exceeded outside encounters, is counted, not a finding: a short mission whose filter holds
the car out of an obstacle's cone is safe and tracks badly), the app's fallback ticks by filter status, the control tick's jitter (the app's own statistics and the
flight log's per-tick ``jitter_s``), skipped deadlines, the emulator's real-time factor and overruns, and the
episode's wall and process CPU time. Each worker process (``--workers``, default 2) flies one episode at a time.

With --json the LAST line is one JSON object {"summary": ..., "by_flavour": ..., "episodes": [...]}.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import multiprocessing
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

FLAVOURS = (("quadrotor", "px4"), ("ackermann", "ardupilot"), ("diffdrive", "px4"),
            ("quadrotor", "ardupilot"), ("ackermann", "px4"), ("diffdrive", "ardupilot"))
SEED_BASE = 7_000_000
DURATION_S = 12.0
FULL_EPISODES = 200
QUICK_EPISODES = 6
#: emulator time (s) at which the app's tracking starts (reference time 0): connect, track wait, arm, take-off;
#: measured on the 2-core machine (the table's ``t0 s`` column; each episode reports its own, see the module doc)
TRACK_START_S = {("quadrotor", "px4"): 2.7, ("quadrotor", "ardupilot"): 2.9, ("ackermann", "px4"): 1.4,
                 ("ackermann", "ardupilot"): 1.35, ("diffdrive", "px4"): 1.4, ("diffdrive", "ardupilot"): 1.35}
START_SHIFTS_S = (-0.3, 0.0, 0.3)

REFS = {
    "quadrotor": {"type": "circle", "radius_m": 1.0, "omega_radps": 0.5},
    "ackermann": {"type": "circle", "radius_m": 1.5, "omega_radps": 0.5},
    "diffdrive": {"type": "circle", "radius_m": 0.5, "omega_radps": 0.3},
}
LIMITS = {
    "quadrotor": {"v_max_mps": 2.0, "accel_max_mps2": 3.0},
    "ackermann": {"v_min_mps": 0.25, "v_max_mps": 3.0, "accel_max_mps2": 3.0, "steer_max_rad": 0.4},
    "diffdrive": {"v_min_mps": 0.05, "v_max_mps": 0.26, "accel_max_mps2": 1.0, "yaw_rate_max_radps": 2.0},
}
CONTROLLER = {"quadrotor": {"K": 1.0}, "ackermann": {"K": 1.0}, "diffdrive": {"K": 0.3, "c": [1.0, 1.0]}}
D_BAR = {"quadrotor": 0.2, "ackermann": 0.2, "diffdrive": 0.05}
SPEED = {"quadrotor": (0.2, 0.8), "ackermann": (0.2, 0.8), "diffdrive": (0.05, 0.15)}
RADIUS = {"quadrotor": 0.2, "ackermann": 0.2, "diffdrive": 0.12}
SENSING_M = {"quadrotor": 1.0, "ackermann": 1.5, "diffdrive": 0.5}
STATE_NOISE = {"quadrotor": (0.003, 0.01), "ackermann": (0.003, 0.01), "diffdrive": (0.002, 0.005)}


# ------------------------------------------------------------------------------------------------ episodes
def flavour_of(seed: int) -> tuple[str, str]:
    return FLAVOURS[seed % len(FLAVOURS)]


def _vehicle_doc(kind: str, autopilot: str) -> dict[str, Any]:
    pos_std, vel_std = STATE_NOISE[kind]
    return {"name": "v", "kind": kind, "autopilot": autopilot, "link": "sitl", "altitude_m": 1.2,
            "radius_m": RADIUS[kind], "limits": dict(LIMITS[kind]), "controller": dict(CONTROLLER[kind]),
            "reference": dict(REFS[kind], center_enu_m=[0.0, 0.0]),
            "safety": {"d_bar": D_BAR[kind], "sensing_radius_m": SENSING_M[kind]},
            "disturbance": {"d_bar": D_BAR[kind], "position_noise_std_m": pos_std, "velocity_noise_std_mps": vel_std}}


def _mission_doc(seed: int, vehicle: dict[str, Any], obstacles: list[dict[str, Any]], log_dir: str) -> dict[str, Any]:
    return {"version": 1, "name": f"emulator-campaign-{seed}",
            "run": {"duration_s": DURATION_S, "control_rate_hz": 50.0, "seed": int(seed % 100_000), "log_dir": log_dir},
            "safety": {"max_obstacles": 8},
            "mocap": {"rate_hz": 120.0, "position_noise_std_m": 0.005, "dropout": 0.05},
            "app": {"live_view": False, "track_wait_s": 5.0, "land_timeout_s": 15.0, "hover_max_s": 3.0},
            "vehicles": [vehicle], "obstacles": obstacles}


def _obstacle(rng: np.random.Generator, kind: str, ref: Any, name: str) -> tuple[dict[str, Any], Any]:
    """One obstacle in REFERENCE time (t = 0 when tracking starts): its config table and its motion."""
    from sim.scripted import from_spec

    motion = str(rng.choice(["constant_velocity", "circle", "static"]))
    t_hit = rng.uniform(3.0, 9.0)
    s = ref(t_hit)
    p_hit = np.asarray(s.p, float)
    speed = rng.uniform(*SPEED[kind])
    if kind == "quadrotor":
        heading = rng.uniform(0.0, 2.0 * math.pi)
    else:
        heading = math.atan2(s.v[1], s.v[0]) + math.pi + rng.uniform(-math.pi / 2, math.pi / 2)
    radius = float(rng.uniform(0.15, 0.3))
    if motion == "static":
        spec = {"motion": "static", "p_enu_m": [float(p_hit[0]), float(p_hit[1])]}
    elif motion == "constant_velocity":
        v = speed * np.array([math.cos(heading), math.sin(heading)])
        p0 = p_hit - v * t_hit
        spec = {"motion": "constant_velocity", "p0_enu_m": [float(p0[0]), float(p0[1])],
                "v_enu_mps": [float(v[0]), float(v[1])]}
    else:
        R = float(rng.uniform(0.6, 1.5))
        w = speed / R * float(rng.choice([-1.0, 1.0]))
        phase = heading - math.copysign(math.pi / 2, w)
        c = p_hit - R * np.array([math.cos(phase), math.sin(phase)])
        spec = {"motion": "circle", "center_enu_m": [float(c[0]), float(c[1])], "path_radius_m": R,
                "omega_radps": w, "theta0_rad": math.remainder(float(phase - w * t_hit), 2.0 * math.pi)}
    doc = {"name": name, "radius_m": radius, "estimator": "auto", **spec}
    return doc, from_spec(spec)


def _shifted(spec: dict[str, Any], dt: float) -> dict[str, Any]:
    """The same motion in a time frame shifted by dt: motion'(t) = motion(t - dt) (dt > 0: starts later)."""
    s = dict(spec)
    if s["motion"] == "constant_velocity":
        s["p0_enu_m"] = [p - v * dt for p, v in zip(s["p0_enu_m"], s["v_enu_mps"])]
    elif s["motion"] == "circle":
        s["theta0_rad"] = math.remainder(s["theta0_rad"] - s["omega_radps"] * dt, 2.0 * math.pi)
    return s


def make_episode(seed: int, log_dir: str = "runs") -> tuple[Any, dict[str, Any]]:
    """(mission config, description) of an episode: obstacles in EMULATOR time, verified as in the module doc."""
    from mission.config import parse_config
    from mission.simulate import Episode, ObstacleTruth, simulate_batch
    from sim.scripted import from_spec

    kind, autopilot = flavour_of(seed)
    t0 = TRACK_START_S[(kind, autopilot)]
    rng = np.random.default_rng([SEED_BASE, seed])
    vdoc = _vehicle_doc(kind, autopilot)
    # the pure simulator's vehicle: the emulator's at rest on its spawn pose (rovers at v_min, the floor of the
    # model), without measurement noise
    from mission.inprocess import spawn_pose

    spawn = parse_config(_mission_doc(seed, vdoc, [], log_dir), "emulator-campaign").vehicles[0]
    (px, py, _), yaw = spawn_pose(spawn)
    sim_v = dict(vdoc, link="sim", initial={"p_enu_m": [px, py], "yaw_rad": yaw,
                                             "speed_mps": LIMITS[kind].get("v_min_mps", 0.0)})
    sim_v["disturbance"] = dict(vdoc["disturbance"], position_noise_std_m=0.0, velocity_noise_std_mps=0.0)
    doc = _mission_doc(seed, sim_v, [], log_dir)
    doc["run"]["physics_rate_hz"] = 200.0  # the emulator's physics rate (mission.inprocess default)
    probe = parse_config(doc, "emulator-campaign")
    veh = probe.vehicles[0]
    for attempt in range(500):
        n = int(rng.integers(1, 3))
        ref = veh.make_reference()
        obs = [_obstacle(rng, kind, ref, f"ob{j}") for j in range(n)]
        # in emulator time the obstacle starts t0 earlier than in reference time: motion_emu(t) = motion_ref(t - t0)
        specs = [{k: d[k] for k in d if k not in ("name", "radius_m", "estimator")} for d, _ in obs]
        emu_specs = [_shifted(s, t0) for s in specs]
        # nothing near the spawn point before tracking starts (the quadrotor takes off there)
        x0 = veh.initial_state()
        p_spawn = veh.make_model().position(x0)
        ts = np.linspace(0.0, t0 + 0.5, 60)
        if any(min(float(np.linalg.norm(from_spec(s).state(float(t))[0] - p_spawn)) for t in ts)
               - d["radius_m"] - veh.radius_m < 0.5 for s, (d, _) in zip(emu_specs, obs)):
            continue
        # a collision course without the filter for every obstacle, with the tracking start shifted
        # (one episode per run: a batch of one integrates in floats, several times faster than a small batch)
        free_rows = []
        for dt in START_SHIFTS_S:
            ep = Episode(x0, tuple(ObstacleTruth(d["name"], d["radius_m"], from_spec(_shifted(s, dt)), "truth")
                                   for s, (d, _) in zip(specs, obs)))
            r = simulate_batch(veh, probe.run, [ep], duration_s=DURATION_S, mocap=probe.mocap, seed=seed,
                               safety_filter=False)
            free_rows.append(np.where(np.isnan(r.clearance[0]), np.inf, r.clearance[0]).min(axis=0))
            if not (free_rows[-1] < 0.0).all():
                break
        free = np.array(free_rows)  # (shifts, M)
        if len(free_rows) < len(START_SHIFTS_S) or not (free < 0.0).all():
            continue
        emu_obstacles = [{"name": d["name"], "radius_m": d["radius_m"], "estimator": d["estimator"], **s}
                         for s, (d, _) in zip(emu_specs, obs)]
        cfg = parse_config(_mission_doc(seed, vdoc, emu_obstacles, log_dir), f"emulator-campaign-{seed}")
        return cfg, {"seed": seed, "kind": kind, "autopilot": autopilot, "attempts": attempt + 1,
                     "obstacles": [d["motion"] for d in emu_obstacles],
                     "free_clearance_m": [float(c) for c in free.max(axis=0)], "track_start_assumed_s": t0}
    raise RuntimeError(f"emulator episode {seed}: no collision course in 500 draws")


# ------------------------------------------------------------------------------------------------ one flight
async def _fly(cfg: Any, run_dir: Path, timeout_s: float) -> dict[str, Any]:
    from mission.app import MissionApp
    from mission.inprocess import emulated_mission, truth_clearance

    out: dict[str, Any] = {"truth_min_m": math.inf, "truth_min_tracking_m": math.inf, "samples": 0, "steps": 0,
                           "track_start_s": None}
    async with emulated_mission(cfg) as em:
        emu = em.emulator
        app = MissionApp(em.cfg, links=em.links, run_dir=run_dir, plots=False)
        name = cfg.vehicles[0].name

        def on_tick(runner: Any, rec: Any) -> None:
            if out["track_start_s"] is None and rec.get("phase") == "track" and math.isfinite(rec.get("t_s", math.nan)):
                out["track_start_s"] = float(emu.t_s) - float(rec["t_s"])

        app.on_tick = on_tick

        def sample(t_s: float) -> None:
            out["samples"] += 1
            c = truth_clearance(em, name, t_s)
            out["truth_min_m"] = min(out["truth_min_m"], c)
            if app.runners and app.runners[0].phase == "track":
                out["truth_min_tracking_m"] = min(out["truth_min_tracking_m"], c)

        # Ground truth after EVERY physics step: the emulator has no step hook, so its step method is wrapped on
        # this instance (instrumentation only: the step itself runs unchanged). The physics loop counts the step
        # after calling it, so the new state is at (physics_steps + 1) * dt.
        step = emu._step_physics

        def step_and_sample(dt: float) -> None:
            step(dt)
            sample((emu.physics_steps + 1) * emu.dt_s)

        emu._step_physics = step_and_sample
        steps0 = emu.physics_steps
        samples0 = out["samples"]
        try:
            result = await asyncio.wait_for(app.run(), timeout_s)
        finally:
            emu._step_physics = step
        out["steps"] = emu.physics_steps - steps0
        out["samples"] -= samples0
        out["emulator"] = emu.stats()
        out["result"] = result
    return out


def fly_episode(seed: int, keep_dir: str | None = None, timeout_s: float = 120.0) -> dict[str, Any]:
    """Fly one episode in this process; its score."""
    from mission.flightlog import read_flightlog

    tmp = Path(tempfile.mkdtemp(prefix=f"cg-emu-{seed}-"))
    c0, w0 = time.process_time(), time.perf_counter()
    desc: dict[str, Any] = {"seed": seed}
    try:
        cfg, desc = make_episode(seed, str(tmp))
        c1 = time.process_time()
        fl = asyncio.run(_fly(cfg, tmp / "run", timeout_s))
        r = fl.pop("result").vehicles[0]
        m = r.metrics
        data = read_flightlog(r.run_dir / "flight.csv")
        status = Counter(str(s) for s in data["status"] if str(s))
        fb = np.asarray(data["fallback"], float) > 0.5
        fb_status = Counter(str(s) for s, f in zip(data["status"], fb) if f)
        jit = np.asarray(data["jitter_s"], float)
        jit = jit[np.isfinite(jit)]
        ts = fl["track_start_s"]
        score = {
            **desc, "completed": r.completed, "verdict": r.verdict, "verdict_reasons": list(r.verdict_reasons),
            "error": r.error, "phase": r.phase,
            "collided": bool(fl["truth_min_m"] < 0.0), "truth_min_clearance_m": fl["truth_min_m"],
            "truth_min_clearance_tracking_m": fl["truth_min_tracking_m"],
            "truth_coverage": fl["samples"] / max(fl["steps"], 1),
            "app_min_clearance_m": m.get("min_clearance_flight_m"), "app_collisions": m.get("collisions_flight"),
            "filter_active": any(bool(np.any(np.asarray(data[c], float) > 0.5))
                                 for c in data.columns if c.startswith("on_")),
            "fallback_ticks": int(fb.sum()), "fallback_status": dict(fb_status), "status_counts": dict(status),
            "ticks": int(data.rows),
            "jitter_p50_us": r.stats.get("jitter_p50_us"), "jitter_p99_us": r.stats.get("jitter_p99_us"),
            "jitter_max_us": r.stats.get("jitter_max_us"), "skipped_deadlines": r.stats.get("skipped_deadlines", 0),
            "jitter_samples_s": jit.tolist(),
            "compute_p99_us": r.stats.get("compute_p99_us"),
            "track_start_s": ts, "track_start_error_s": None if ts is None else ts - desc["track_start_assumed_s"],
            "emulator_rtf": fl["emulator"]["real_time_factor"], "emulator_overruns": fl["emulator"]["overruns"],
            "setup_cpu_s": c1 - c0,
        }
        if keep_dir:
            dst = Path(keep_dir) / f"episode-{seed}"
            shutil.rmtree(dst, ignore_errors=True)
            shutil.copytree(tmp / "run", dst)
    except Exception as exc:  # noqa: BLE001 - an episode that breaks is a finding, reported with its seed
        score = {**desc, "completed": False, "error": f"{type(exc).__name__}: {exc}", "collided": None}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    score.update(cpu_s=time.process_time() - c0, wall_s=time.perf_counter() - w0)
    return score


def _worker(args: tuple[int, str | None]) -> dict[str, Any]:
    return fly_episode(*args)


def _init_worker() -> None:
    from control.safety import compile_kernels

    compile_kernels()


# ------------------------------------------------------------------------------------------------ campaign
def _pct(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def _tracking_reason(reason: str) -> bool:
    """A verdict reason about tracking quality (mission.verdict: the boundary layer never reached, the error
    bound exceeded outside encounters): reported, not a finding of the safety campaign (a filter that keeps the
    car out of a far obstacle's cone for the whole short mission tracks badly and is safe)."""
    return reason.startswith(("never reached the sliding surface", "tracking error"))


def _reason_kind(reason: str) -> str:
    """A verdict reason without its numbers (mission.verdict), to count episodes by reason."""
    return re.sub(r"-?\d+(\.\d+)?", "#", reason)


def summarize(scores: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [s for s in scores if s.get("collided") is not None]
    jit = [j for s in ok for j in s.get("jitter_samples_s", [])]
    fb: Counter[str] = Counter()
    for s in ok:
        fb.update(s["fallback_status"])
    ts_err = [abs(s["track_start_error_s"]) for s in ok if s.get("track_start_error_s") is not None]
    return {
        "episodes": len(scores), "flown": len(ok), "broken": [s["seed"] for s in scores if s.get("collided") is None],
        "completed": sum(1 for s in ok if s["completed"]),
        "not_completed": [{"seed": s["seed"], "error": s["error"], "phase": s.get("phase"),
                           "verdict": s.get("verdict"), "reasons": s.get("verdict_reasons", [])}
                          for s in ok if not s["completed"]],
        "verdicts": dict(Counter(str(s.get("verdict")) for s in ok).most_common()),
        "verdict_reasons": dict(Counter(_reason_kind(r) for s in ok for r in s.get("verdict_reasons", [])).most_common()),
        "collisions": sum(1 for s in ok if s["collided"]),
        "collision_seeds": [s["seed"] for s in ok if s["collided"]],
        "min_truth_clearance_m": min((s["truth_min_clearance_m"] for s in ok), default=math.inf),
        "min_app_clearance_m": min((s["app_min_clearance_m"] for s in ok if s["app_min_clearance_m"] is not None),
                                   default=math.inf),
        "filter_active_episodes": sum(1 for s in ok if s["filter_active"]),
        "fallback_ticks": sum(s["fallback_ticks"] for s in ok),
        "fallback_episodes": sum(1 for s in ok if s["fallback_ticks"]),
        "fallback_by_status": dict(fb.most_common()),
        "ticks": sum(s["ticks"] for s in ok),
        "jitter_p50_ms": None if not jit else 1e3 * _pct(jit, 50), "jitter_p99_ms": None if not jit else 1e3 * _pct(jit, 99),
        "jitter_max_ms": None if not jit else 1e3 * max(jit),
        "skipped_deadlines": sum(s["skipped_deadlines"] or 0 for s in ok),
        "truth_coverage_min": min((s["truth_coverage"] for s in ok), default=None),
        "track_start_error_max_s": max(ts_err, default=None),
        "track_start_mean_s": None if not ok or any(s.get("track_start_s") is None for s in ok) else
        float(np.mean([s["track_start_s"] for s in ok])),
        "course_unverified": [s["seed"] for s in ok if s.get("track_start_error_s") is not None
                              and abs(s["track_start_error_s"]) > max(START_SHIFTS_S)],
        "emulator_rtf_min": min((s["emulator_rtf"] for s in ok), default=None),
        "emulator_overruns": sum(s["emulator_overruns"] for s in ok),
        "cpu_s": sum(s["cpu_s"] for s in scores), "episode_wall_s": sum(s["wall_s"] for s in scores),
        "real_time_bands": {label: _band([s for s in ok if lo <= s["emulator_rtf"] < hi])
                            for label, lo, hi in RTF_BANDS},
    }


#: the emulator's real-time factor splits the episodes: below about 0.9 the machine starved the emulator (its
#: physics ran slower than the app's wall clock) and the app (skipped deadlines), so the app's timing premises
#: did not hold; the table counts collisions and failures per band so a result is never hidden in the total
RTF_BANDS = (("rtf >= 0.9", 0.9, math.inf), ("0.7 <= rtf < 0.9", 0.7, 0.9), ("rtf < 0.7", -math.inf, 0.7))


def _band(ok: list[dict[str, Any]]) -> dict[str, Any]:
    return {"episodes": len(ok), "collisions": sum(1 for s in ok if s["collided"]),
            "collision_seeds": [s["seed"] for s in ok if s["collided"]],
            "not_completed": sum(1 for s in ok if not s["completed"]),
            "min_truth_clearance_m": min((s["truth_min_clearance_m"] for s in ok), default=math.inf),
            "skipped_deadlines": sum(s["skipped_deadlines"] or 0 for s in ok)}


def run_campaign(episodes: int = FULL_EPISODES, workers: int = 2, keep_dir: str | None = None,
                 progress: bool = False, first_seed: int = 0, save: str | None = None) -> dict[str, Any]:
    """Fly seeds first_seed .. first_seed + episodes - 1; ``save``: append each episode's score to this
    JSON-lines file as it lands (a stopped run keeps what it flew; ``--summarize FILE`` tabulates it)."""
    seeds = list(range(first_seed, first_seed + episodes))
    load0 = os.getloadavg()
    w0 = time.perf_counter()
    scores: list[dict[str, Any]] = []
    sink = open(save, "a", encoding="utf-8") if save else None
    run_start = time.time()

    def landed(s: dict[str, Any]) -> None:
        scores.append(s)
        if sink is not None:
            sink.write(json.dumps(_finite({"run_start_unix": run_start, "unix": time.time(), **s}),
                                  allow_nan=False) + "\n")
            sink.flush()
        if progress:
            _progress(scores, w0)

    try:
        if workers > 1:
            with multiprocessing.get_context("spawn").Pool(workers, initializer=_init_worker,
                                                           maxtasksperchild=20) as pool:
                for s in pool.imap_unordered(_worker, [(sd, keep_dir) for sd in seeds]):
                    landed(s)
        else:
            _init_worker()
            for sd in seeds:
                landed(fly_episode(sd, keep_dir))
    finally:
        if sink is not None:
            sink.close()
    return result_of(scores, workers, load0, time.perf_counter() - w0)


def load_saved(paths: list[str]) -> dict[str, Any]:
    """The result of the episodes saved by ``run_campaign(save=...)`` in these files (a seed saved twice counts
    once); the wall time is the sum over the runs of the span from a run's start to its last saved episode."""
    by_seed: dict[int, dict[str, Any]] = {}
    span: dict[tuple[str, float], float] = {}
    for path in paths:
        with open(path, encoding="utf-8") as f:
            for line in f:
                if line.strip():
                    s = json.loads(line)
                    key = (path, s.pop("run_start_unix"))
                    span[key] = max(span.get(key, 0.0), s.pop("unix"))
                    for k in ("truth_min_clearance_m", "app_min_clearance_m"):
                        if k in s and s[k] is None:
                            s[k] = math.inf
                    by_seed.setdefault(s["seed"], s)
    return result_of(list(by_seed.values()), 0, os.getloadavg(), sum(end - k[1] for k, end in span.items()))


def result_of(scores: list[dict[str, Any]], workers: int, load0: Any, wall_s: float) -> dict[str, Any]:
    scores.sort(key=lambda s: s["seed"])
    by_flavour = {f"{k}/{a}": summarize([s for s in scores if (s.get("kind"), s.get("autopilot")) == (k, a)])
                  for k, a in FLAVOURS}
    return {"summary": summarize(scores), "by_flavour": by_flavour,
            "machine": {"cpus": os.cpu_count(), "workers": workers, "loadavg_start": list(load0),
                        "loadavg_end": list(os.getloadavg()), "wall_s": wall_s},
            "episodes": [{k: v for k, v in s.items() if k != "jitter_samples_s"} for s in scores]}


def _progress(scores: list[dict[str, Any]], w0: float) -> None:
    s = scores[-1]
    print(f"  emulator episode {s['seed']} ({s.get('kind')}/{s.get('autopilot')}): completed {s.get('completed')}, "
          f"collided {s.get('collided')}, truth min {s.get('truth_min_clearance_m', math.nan):.3f} m, "
          f"{s['wall_s']:.1f} s; {len(scores)} done in {time.perf_counter() - w0:.0f} s"
          + (f"; ERROR {s['error']}" if s.get("error") else ""), file=sys.stderr, flush=True)


def _f(x: Any, nd: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{nd}f}" if isinstance(x, float) else str(x)


def table(result: dict[str, Any]) -> str:
    head = (f"{'flavour':<22} {'eps':>4} {'done':>4} {'coll':>4} {'min truth m':>11} {'min app m':>9} "
            f"{'fallbk ticks (eps)':>18} {'jit p50 ms':>10} {'jit p99 ms':>10} {'jit max ms':>10} {'skipped':>7} "
            f"{'cpu s':>6} {'t0 s':>8}")
    lines = [head, "-" * len(head)]
    rows = list(result["by_flavour"].items()) + [("all", result["summary"])]
    for name, s in rows:
        lines.append(f"{name:<22} {s['episodes']:>4} {s['completed']:>4} {s['collisions']:>4} "
                     f"{_f(s['min_truth_clearance_m']):>11} {_f(s['min_app_clearance_m']):>9} "
                     f"{str(s['fallback_ticks']) + ' (' + str(s['fallback_episodes']) + ')':>18} "
                     f"{_f(s['jitter_p50_ms'], 2):>10} {_f(s['jitter_p99_ms'], 2):>10} {_f(s['jitter_max_ms'], 1):>10} "
                     f"{s['skipped_deadlines']:>7} {s['cpu_s']:>6.0f} {_f(s['track_start_mean_s'], 2):>8}")
    s, m = result["summary"], result["machine"]
    lines.append("")
    lines.append(f"{s['flown']} episodes flown of {s['episodes']} ({len(s['broken'])} broke: {s['broken'][:10]}); "
                 f"filter active in {s['filter_active_episodes']}; fallback ticks by status: {s['fallback_by_status']}")
    lines.append(f"truth sampled at >= {_f(s['truth_coverage_min'], 3)} of the physics steps; tracking start off the "
                 f"assumed one by <= {_f(s['track_start_error_max_s'], 2)} s (course not the verified one: "
                 f"{s['course_unverified'][:10]}); emulator real-time factor >= {_f(s['emulator_rtf_min'], 3)}, "
                 f"overruns {s['emulator_overruns']}")
    lines.append(f"verdicts: {s['verdicts']}; reasons: {s['verdict_reasons']}")
    for label, b in s["real_time_bands"].items():
        lines.append(f"  emulator {label}: {b['episodes']} episodes, {b['collisions']} collisions "
                     f"{b['collision_seeds'][:10]}, {b['not_completed']} not completed, min truth clearance "
                     f"{_f(b['min_truth_clearance_m'])} m, skipped deadlines {b['skipped_deadlines']}")
    for ep in s["not_completed"][:10]:
        lines.append(f"  NOT COMPLETED seed {ep['seed']}: {ep.get('verdict')} {ep.get('reasons')} {ep['error']} "
                     f"(phase {ep['phase']})")
    for sd in s["collision_seeds"]:
        lines.append(f"  COLLISION seed {sd}: python -m bench.campaign_emulator --seed {sd} --keep DIR")
    lines.append(f"machine: {m['cpus']} CPUs, {m['workers']} workers, load average {m['loadavg_start'][0]:.2f} at start, "
                 f"{m['loadavg_end'][0]:.2f} at end; wall {m['wall_s']:.0f} s, CPU {s['cpu_s']:.0f} s "
                 f"(episodes' wall summed {s['episode_wall_s']:.0f} s)")
    return "\n".join(lines)


def findings(result: dict[str, Any]) -> list[str]:
    s = result["summary"]
    out = []
    if s["collisions"]:
        out.append(f"collisions in seeds {s['collision_seeds']}")
    if s["broken"]:
        out.append(f"episodes that broke: {s['broken']}")
    bad = [ep for ep in s["not_completed"] if not all(_tracking_reason(r) for r in ep.get("reasons") or ["?"])]
    if bad:
        out.append(f"missions not completed (other than tracking): {bad[:10]}")
    return out


def _finite(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.campaign_emulator", description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=None, metavar="N",
                    help=f"episodes (default {FULL_EPISODES}; --quick: {QUICK_EPISODES})")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), metavar="W")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", action="store_true", help="one JSON object on the last line")
    ap.add_argument("--load", type=int, default=0, metavar="N", help="run N CPU-bound processes beside the campaign")
    ap.add_argument("--keep", default=None, metavar="DIR", help="keep each episode's run directory under DIR")
    ap.add_argument("--seed", type=int, default=None, help="fly this one episode (in this process)")
    ap.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. first-seed + episodes - 1")
    ap.add_argument("--save", default=None, metavar="FILE",
                    help="append each episode's score to this JSON-lines file as it lands")
    ap.add_argument("--summarize", nargs="+", default=None, metavar="FILE",
                    help="print the result of the episodes saved with --save in these files (no new flights)")
    args = ap.parse_args(argv)
    if args.summarize:
        result = load_saved(args.summarize)
        print(table(result))
        bad = findings(result)
        for b in bad:
            print("FOUND", b)
        if args.json:
            print(json.dumps(_finite(result), allow_nan=False))
        return 1 if bad else 0
    if args.seed is not None:
        _init_worker()
        s = fly_episode(args.seed, args.keep)
        print(json.dumps(_finite({k: v for k, v in s.items() if k != "jitter_samples_s"}), indent=1))
        return 1 if s.get("collided") or not s.get("completed") else 0
    n = args.episodes if args.episodes is not None else (QUICK_EPISODES if args.quick else FULL_EPISODES)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    try:
        result = run_campaign(n, args.workers, args.keep, progress=True, first_seed=args.first_seed,
                              save=args.save)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    result["machine"]["load_processes"] = args.load
    print(table(result))
    bad = findings(result)
    for b in bad:
        print("FOUND", b)
    if args.json:
        print(json.dumps(_finite(result), allow_nan=False))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
