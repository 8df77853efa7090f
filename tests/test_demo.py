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


#: Times (emulator clock) at which the app is ready to arm in the sweeps below: every 2 s over 0-44 s, every 0.5 s
#: over 0-6 s (where this machine's demo starts: 0.9-2.1 s for the rovers, 1.7 s later for the quadrotor; the
#: layout before failed the turtle's verdict for 1.25-2.5 s), and every 1 s over the window in which a first run's
#: kernel compile once had the walker meet the waiting quadrotor.
READY_TIMES_S = tuple(sorted({*range(0, 45, 2), *np.arange(0.5, 6.0, 0.5).round(2).tolist(),
                              25.5, 26.5, 27.5, 28.5, 29.5}))


@pytest.mark.parametrize("vehicle", ["quad", "car", "turtle"])
def test_every_demo_vehicle_keeps_clear_and_completes_whatever_time_its_tracking_starts(vehicle: str) -> None:
    """The obstacles move on the emulator's clock and a vehicle starts when the app is ready (later on a slow or
    first run), so the demo must be safe and hold its verdict for every start time: per ready time, the vehicle
    flown as the app sequences it (tests/demo_support.py: the arming wait, the ground phase, the whole mission
    in the pure simulator) touches nothing on the ground, keeps 2 cm of true clearance in flight, and completes
    (the verdict of its metrics: the tracking bound outside encounters included, which is what the first layout of
    the scenario failed for some start times while keeping clear at all of them)."""
    from mission.config import load_config
    from mission.demo import embedded_config_path
    from tests.demo_support import fly_from_ready, worst_clearance

    sweep = fly_from_ready(load_config(embedded_config_path()), vehicle, READY_TIMES_S)
    assert sweep.touch_on_ground is None, sweep.touch_on_ground  # (ready time, time, gap)
    clear = worst_clearance(sweep)
    verdicts = sweep.verdicts()
    bad = [(ready, t0, round(c, 3), v["verdict"], v["verdict_reasons"])
           for ready, t0, c, v in zip(READY_TIMES_S, sweep.start_s, clear, verdicts)
           if not c > 0.02 or v["verdict"] != "completed"]
    assert not bad, bad
    assert max(v["encounters"] for v in verdicts) >= 1  # the sweep meets the obstacles
