"""MAVProxy (1.8.70 to 1.8.74, pinned in pyproject.toml) smoke test against the emulator running as a `coneguard sitl` subprocess.

MAVProxy runs as a real ground station process (``--master udpin:127.0.0.1:PORT``): its output
goes to a file, its commands are written to its stdin once the previous step is visible (in the
emulator's event log or MAVProxy's own output), and both processes are stopped by PID.
ArduCopter: connect, download parameters, arm, GUIDED, takeoff, LAND (auto-disarm). PX4: connect,
parameters, arm, mode change by DO_SET_MODE (MAVProxy's ``mode`` cannot encode PX4 modes, pitfall 18).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import pytest

from sitl.flavours import make_flavour
from tests.sitl_support import EmulatorProcess, read_events
from tests.support import free_udp_port

MAVPROXY = Path(sys.executable).with_name("mavproxy.py")
if not MAVPROXY.exists():
    found = shutil.which("mavproxy.py")
    MAVPROXY = Path(found) if found else MAVPROXY
pytestmark = pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed")


class MavproxyProcess:
    def __init__(self, master: str, workdir: Path) -> None:
        self.workdir = workdir
        self.out_path = workdir / "mavproxy.out"
        self.master = master

    def __enter__(self) -> "MavproxyProcess":
        self._out = open(self.out_path, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, str(MAVPROXY), "--master", self.master, "--state-basedir", str(self.workdir),
             "--logfile", str(self.workdir / "mav.tlog")],
            stdin=subprocess.PIPE, stdout=self._out, stderr=subprocess.STDOUT, cwd=str(self.workdir))
        return self

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write((line + "\n").encode())
        self.proc.stdin.flush()

    def output(self) -> str:
        return self.out_path.read_text(errors="replace")

    def __exit__(self, *exc: Any) -> None:
        if self.proc.poll() is None:
            self.proc.kill()  # by PID
        self.proc.wait(10)
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        self._out.close()


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str, diag: Callable[[], str]) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not seen within {timeout_s} s\n--- diagnostics ---\n{diag()[-3000:]}")
        time.sleep(0.05)


def events_of(log: Path, event: str, **match: Any) -> list[dict[str, Any]]:
    return [e for e in read_events(log) if e["event"] == event and all(e.get(k) == v for k, v in match.items())]


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_mavproxy_connects_reads_params_arms_and_flies(tmp_path, autopilot):
    port = free_udp_port()
    log = tmp_path / "events.jsonl"
    with EmulatorProcess(["--vehicle", "quadrotor", "--autopilot", autopilot, "--port", str(port),
                          "--event-log", str(log)], tmp_path) as emu:
        ready = emu.wait_ready()
        n_params = None
        with MavproxyProcess(ready["vehicles"][0]["mavproxy"], tmp_path) as mp:
            diag = lambda: mp.output() + "\n--- emulator ---\n" + emu.out_path.read_text()  # noqa: E731
            wait_for(lambda: "Received" in mp.output() and "parameters" in mp.output(), 25.0,
                     "parameter download", diag)
            line = [ln for ln in mp.output().splitlines() if ln.startswith("Received") and "parameters" in ln][0]
            n_params = int(line.split()[1])
            assert events_of(log, "param_list", src=[255, 230])

            mp.send("arm throttle")
            wait_for(lambda: events_of(log, "command", name="MAV_CMD_COMPONENT_ARM_DISARM", result="MAV_RESULT_ACCEPTED",
                                       src=[255, 230]), 5.0, "arm ACCEPTED", diag)
            wait_for(lambda: "ARMED" in mp.output(), 5.0, "MAVProxy shows ARMED", diag)
            if autopilot == "ardupilot":
                mp.send("mode GUIDED")
                wait_for(lambda: events_of(log, "mode_change", new="GUIDED"), 5.0, "GUIDED", diag)
                mp.send("takeoff 1")
                wait_for(lambda: events_of(log, "takeoff_complete"), 8.0, "takeoff to 1 m", diag)
                mp.send("mode LAND")
                wait_for(lambda: events_of(log, "disarmed", reason="auto_land"), 10.0, "landed and disarmed", diag)
                wait_for(lambda: "DISARMED" in mp.output(), 5.0, "MAVProxy shows DISARMED", diag)
            else:
                # PX4 Hold -> Position by a raw DO_SET_MODE (main mode 3), then disarm on the ground
                mp.send("long MAV_CMD_DO_SET_MODE 1 3 0")
                wait_for(lambda: events_of(log, "mode_change", new="POSCTL"), 5.0, "POSCTL", diag)
                mp.send("disarm")
                wait_for(lambda: events_of(log, "disarmed", reason="command"), 5.0, "disarmed", diag)
        assert emu.stop() == 0
    assert n_params == len(make_flavour(autopilot, "quadrotor").param_defs(1))
    assert '"stopped"' in emu.out_path.read_text()
