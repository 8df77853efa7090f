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

import pytest

pytestmark = pytest.mark.realtime  # flies on the wall clock: one at a time (tests/conftest.py)

REPO = Path(__file__).resolve().parents[1]
DEMO = [sys.executable, "-m", "mission.cli", "demo", "--no-live", "--no-plots", "--no-compare"]


def summary_of(log_dir: Path) -> dict:
    (path,) = log_dir.glob("*/summary_demo.json")
    return json.loads(path.read_text())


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


def test_one_ctrl_c_stops_every_vehicle_and_still_writes_everything(tmp_path: Path) -> None:
    log = open(tmp_path / "demo.log", "wb")
    proc = subprocess.Popen([*DEMO, "--duration", "60", "--log-dir", str(tmp_path / "runs")], cwd=REPO,
                            stdout=log, stderr=subprocess.STDOUT)
    try:
        def tracking() -> bool:  # every vehicle has logged tracking ticks
            logs = list((tmp_path / "runs").glob("*/*/log.csv"))
            return len(logs) == 3 and all(p.stat().st_size > 20_000 for p in logs)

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


def test_the_demo_car_keeps_clear_whatever_time_its_tracking_starts() -> None:
    """The obstacles move on the emulator's clock and the car starts tracking when it is ready (later on a slow
    or first run), so the demo must be safe for every start time: the car in the pure simulator, the obstacles
    shifted as the demo's side-by-side comparison shifts them, start times over a whole period of the circler."""
    import dataclasses
    import math

    from mission.config import load_config
    from mission.demo import embedded_config_path, shifted_obstacles
    from mission.simulate import run_case

    cfg = load_config(embedded_config_path())
    car = next(v for v in cfg.vehicles if v.name == "car")
    circler = next(o for o in cfg.obstacles if o.name == "circler")
    period_s = 2.0 * math.pi / circler.omega_radps
    worst = math.inf
    for k in range(int(period_s) + 1):
        shifted = shifted_obstacles(cfg, float(k))
        sim = dataclasses.replace(shifted, run=dataclasses.replace(shifted.run, duration_s=15.0),
                                  vehicles=tuple(dataclasses.replace(w, link="sim") for w in shifted.vehicles))
        verdict = run_case(sim, "car").verdict(0, car.metrics_params())
        worst = min(worst, verdict["min_clearance_m"])
        assert verdict["min_clearance_m"] > 0.02, (k, verdict["min_clearance_m"])
    assert math.isfinite(worst)
