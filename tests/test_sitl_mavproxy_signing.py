"""MAVProxy's `signing` module against the signing emulator (`coneguard sitl --signing-key`): the key file the
mission's [vehicles.signing] reads (sha256 of a passphrase, 64 hex digits) is the key MAVProxy derives from the
same passphrase. Unsigned, MAVProxy's arm is ignored; after `signing key PASSPHRASE` it is accepted."""

from __future__ import annotations

import hashlib
import time

import pytest

from mission.config import parse_config
from tests.sitl_support import EmulatorProcess
from tests.support import free_udp_port
from tests.test_sitl_mavproxy import MAVPROXY, MavproxyProcess, events_of, wait_for

pytestmark = pytest.mark.skipif(not MAVPROXY.exists(), reason="MAVProxy is not installed")

PASSPHRASE = "coneguard-test-passphrase"


def test_mavproxy_signs_with_the_key_of_the_mission_file(tmp_path) -> None:
    key_file = tmp_path / "quad.key"
    key_file.write_text(hashlib.sha256(PASSPHRASE.encode()).hexdigest() + "\n")
    cfg = parse_config({"version": 1, "vehicles": [{
        "name": "quad", "kind": "quadrotor", "link": "udpin://127.0.0.1:14540", "signing": {"key_file": str(key_file)},
        "reference": {"type": "circle", "center_enu_m": [0.0, 0.0], "radius_m": 1.0, "omega_radps": 0.5}}]})
    key_hex = cfg.vehicles[0].signing.load_key_hex()
    port = free_udp_port()
    log = tmp_path / "events.jsonl"
    with EmulatorProcess(["--vehicle", "quadrotor", "--autopilot", "ardupilot", "--port", str(port),
                          "--signing-key", key_hex, "--event-log", str(log)], tmp_path) as emu:
        ready = emu.wait_ready()
        with MavproxyProcess(ready["vehicles"][0]["mavproxy"], tmp_path) as mp:
            diag = lambda: mp.output() + "\n--- emulator ---\n" + emu.out_path.read_text()  # noqa: E731
            wait_for(lambda: "online system" in mp.output() or "Detected vehicle" in mp.output(), 25.0,
                     "MAVProxy sees the (signed) vehicle", diag)
            mp.send("arm throttle")
            time.sleep(2.0)
            assert not events_of(log, "command", name="MAV_CMD_COMPONENT_ARM_DISARM", result="MAV_RESULT_ACCEPTED")
            mp.send("module load signing")  # loaded by default in MAVProxy 1.8: "already loaded" is fine
            wait_for(lambda: "module signing" in mp.output() or "Loaded module signing" in mp.output(), 10.0,
                     "signing module", diag)
            mp.send(f"signing key {PASSPHRASE}")
            wait_for(lambda: "Setup signing key" in mp.output(), 5.0, "MAVProxy key set", diag)
            mp.send("arm throttle")
            wait_for(lambda: events_of(log, "command", name="MAV_CMD_COMPONENT_ARM_DISARM", result="MAV_RESULT_ACCEPTED",
                                       src=[255, 230]), 10.0, "signed arm ACCEPTED", diag)
        assert emu.stop() == 0
