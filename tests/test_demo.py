"""`coneguard demo` end to end (the README's first command): its own process, the emulator and its Zenoh
mocap in a child process on loopback ports picked at start, a short mission; and Ctrl-C (SIGINT) once,
which must stop / land and disarm every vehicle and still write the run, and leaves no emulator behind."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mission.flightlog import read_flightlog  # noqa: E402

#: the two tests that run the demo fly on the wall clock (a realtime lane, tests/conftest.py); the sweep of ready
#: times below is CPU-bound simulation
realtime = pytest.mark.realtime

DEMO = [sys.executable, "-m", "mission.cli", "demo", "--no-live", "--no-plots", "--no-compare"]


def summary_of(log_dir: Path) -> dict:
    (path,) = log_dir.glob("*/summary_demo.json")
    return json.loads(path.read_text())


@realtime
def test_demo_flies_every_vehicle_without_collision_and_writes_the_run(tmp_path: Path) -> None:
    """As the README runs it: from the directory the user is in, runs/ relative to it (the emulator child works
    in a directory of its own, so every path it is given must be absolute)."""
    out = subprocess.run([*DEMO, "--duration", "3"], cwd=tmp_path, capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "run written to" in out.stdout
    s = summary_of(tmp_path / "runs")
    assert s["ok"] and not s["interrupted"]
    assert set(s["vehicles"]) == {"quad", "car", "turtle"}
    for name, v in s["vehicles"].items():
        assert v["completed"], (name, v["error"])
        assert v["flight"]["collisions"] == 0 and v["flight"]["min_clearance_m"] >= 0.0, (name, v["flight"])
        assert v["truth_min_clearance_m"] >= 0.0, name
        run_dir = tmp_path / s["run_dir"]  # as the user gave it: relative to where the demo ran
        assert (run_dir / name / "flight.csv").is_file() and (run_dir / name / "metrics.json").is_file()


@realtime
def test_one_ctrl_c_stops_every_vehicle_and_still_writes_everything(tmp_path: Path) -> None:
    log = open(tmp_path / "demo.log", "wb")
    proc = subprocess.Popen([*DEMO, "--duration", "60", "--log-dir", str(tmp_path / "runs")], cwd=REPO,
                            stdout=log, stderr=subprocess.STDOUT)
    try:
        def tracking() -> bool:  # every vehicle has logged tracking ticks (flight.bin: log.csv is its export)
            logs = list((tmp_path / "runs").glob("*/*/flight.bin"))
            return len(logs) == 3 and all(np.count_nonzero(read_flightlog(p)["phase"] == "track") > 25 for p in logs)

        deadline = time.monotonic() + 60.0
        while not tracking():  # polled condition with a timeout (the demo runs in its own process)
            assert proc.poll() is None, (tmp_path / "demo.log").read_text()[-2000:]
            assert time.monotonic() < deadline, "the demo did not start tracking within 60 s"
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=60.0)
    finally:
        if proc.poll() is None:
            proc.kill()  # by PID
            proc.wait(timeout=10)
        log.close()
    text = (tmp_path / "demo.log").read_text()
    assert "stopping" in text and "run written to" in text, text[-2000:]
    assert rc == 3, text[-2000:]  # stopped early, nothing failed: interrupted (mission.verdict.EXIT_INTERRUPTED)
    s = summary_of(tmp_path / "runs")
    assert s["interrupted"] and not s["ok"]
    for name, v in s["vehicles"].items():
        assert not v["completed"] and not v["error"], (name, v["error"])  # stopped on purpose, not failed
        assert v["flight"]["collisions"] == 0, name
        assert (Path(s["run_dir"]) / name / "metrics.json").is_file(), name
    armed = [e for e in map(json.loads, (Path(s["run_dir"]) / "emulator_events.jsonl").read_text().splitlines())
             if e.get("event") in ("armed", "disarmed")]
    for name in s["vehicles"]:
        last = [e["event"] for e in armed if e["vehicle"] == name][-1:]
        assert last == ["disarmed"], (name, last)


#: Times (emulator clock) at which the app is ready to arm in the sweep below: every 2 s over 0-44 s, and every
#: 1 s over the window in which a first run's kernel compile once had the walker meet the waiting quadrotor.
READY_TIMES_S = (*range(0, 45, 2), 25.5, 26.5, 27.5, 28.5, 29.5)


def test_every_demo_vehicle_keeps_clear_whatever_time_its_tracking_starts() -> None:
    """The obstacles move on the emulator's clock and a vehicle starts when the app is ready (later on a slow or
    first run), so the demo must be safe for every start time. Per vehicle and ready time T, modelled as the app
    runs it (mission.sequencer): it waits on the ground while a tracked obstacle could reach it before the
    filter has it (the same arming_threat over the same horizon, on the true obstacle states); from the arm
    time on no obstacle may touch it at its spawn point over that horizon (takeoff and mode switch: the
    autopilot's); then it flies in the pure simulator (the demo emulator's physics rate), at rest at its spawn
    point, the quadrotor first holding it under the filter for the prestream and the mode switch
    (control.reference.HeldUntil), the rovers at rest (brake setpoints while nothing closes in: the arming
    check saw to that), then tracking. Obstacles shifted as the demo's side-by-side comparison shifts them."""
    import dataclasses
    import math

    import numpy as np

    from control.reference import HeldUntil
    from mission.config import load_config
    from mission.demo import embedded_config_path, shifted_obstacles
    from mission.inprocess import spawn_pose
    from mission.sequencer import ARM_CLEARANCE_M, TAKEOFF_CLIMB_MPS, arming_horizon_s
    from mission.simulate import episode_from_config, simulate_batch
    from mission.tick import arming_threat

    cfg = load_config(embedded_config_path())
    motions = [(o.name, o.radius_m, o.make_motion()) for o in cfg.obstacles]

    def obstacles_at(t: float) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
        states = [m.state(t) for _, _, m in motions]
        return ([n for n, _, _ in motions], np.array([s[0] for s in states], float),
                np.array([s[1] for s in states], float), np.array([r for _, r, _ in motions]))

    run = dataclasses.replace(cfg.run, physics_rate_hz=200.0)  # fly_demo's emulator rate
    worst = {}
    for v in cfg.vehicles:
        (x, y, _), yaw = spawn_pose(v)
        p0 = np.array([x, y])
        model, reference = v.make_model(), v.make_reference()
        horizon = arming_horizon_s(v.kind, v.altitude_m, cfg.app.prestream_s)
        climb_s = v.altitude_m / TAKEOFF_CLIMB_MPS if v.kind == "quadrotor" else 0.0
        hold_s = cfg.app.prestream_s + 0.2  # the prestream and the mode switch's acknowledgement
        episodes, starts = [], []
        for ready in READY_TIMES_S:
            t_arm = float(ready)
            while arming_threat(*obstacles_at(t_arm), p0, v.radius_m, horizon, ARM_CLEARANCE_M):
                t_arm += 0.05
            assert t_arm - ready <= cfg.app.takeoff_timeout_s, (v.name, ready, t_arm)  # else: not arming, no flight
            for t in np.arange(t_arm, t_arm + horizon, 0.02):  # on the ground / climbing above the spawn point
                _, p, _, r = obstacles_at(float(t))
                gap = float((np.hypot(*(p - p0).T) - r - v.radius_m).min())
                assert gap > 0.0, (v.name, ready, t_arm, float(t), gap)
            t0 = t_arm + climb_s + (0.0 if v.kind == "quadrotor" else hold_s)  # the rovers wait at rest
            ep = episode_from_config(shifted_obstacles(cfg, t0), v, model, reference)
            episodes.append(dataclasses.replace(ep, x0=model.state_from_pose(p0, yaw, 0.0, 0.0)))
            starts.append(t0)
        ref = HeldUntil(reference, p0, hold_s) if v.kind == "quadrotor" else reference
        res = simulate_batch(v, run, episodes, duration_s=12.0, mocap=cfg.mocap, model=model, reference=ref,
                             vertical_margin_m=cfg.tracks.vertical_margin_m)
        clear = np.nanmin(res.clearance, axis=(1, 2))
        worst[v.name] = float(clear.min())
        for ready, t0, c in zip(READY_TIMES_S, starts, clear.tolist()):
            assert c > 0.02, (v.name, ready, t0, c)
    assert all(math.isfinite(c) for c in worst.values()), worst
