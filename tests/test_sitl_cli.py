"""`coneguard sitl` as a subprocess: the ready line, listen and connect port schemes, a fleet
file, signing, clean SIGTERM shutdown, and errors that name the bad option."""

from __future__ import annotations

import asyncio
import hashlib
import subprocess
import sys

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.sitl_support import EmulatorProcess, RawClient, read_events, run
from tests.support import free_udp_port


def test_listen_mode_subprocess_answers_a_udpout_client_and_stops_cleanly(tmp_path):
    log = tmp_path / "ev.jsonl"
    key = hashlib.sha256(b"cli key").digest()
    with EmulatorProcess(["--vehicle", "diffdrive", "--autopilot", "px4", "--listen", "--port", "0",
                          "--system-id", "17", "--signing-key", key.hex(), "--event-log", str(log)], tmp_path) as emu:
        ready = emu.wait_ready()
        (veh,) = ready["vehicles"]
        assert veh["system_id"] == 17 and veh["url"] == f"udpout://127.0.0.1:{veh['port']}"

        async def main():
            c = await RawClient.connect(veh["port"], signing_key=key)
            c.heartbeat()  # a listening vehicle talks once it has been talked to
            hb = await c.wait_for("HEARTBEAT", timeout_s=3.0)
            assert hb.get_srcSystem() == 17 and hb.type == mavlink.MAV_TYPE_GROUND_ROVER and hb._signed
            ack = await c.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack.result == mavlink.MAV_RESULT_ACCEPTED
            c.close()

        run(main(), 15.0)
        assert emu.stop() == 0
    events = read_events(log)
    assert [e["event"] for e in events][:2] == ["boot", "link_open"]
    assert any(e["event"] == "armed" for e in events)
    assert '"stopped"' in emu.out_path.read_text()


def test_fleet_file_runs_several_vehicles_on_their_own_ports(tmp_path):
    p1, p2 = free_udp_port(), free_udp_port()
    fleet = tmp_path / "fleet.toml"
    fleet.write_text(f"""
[[vehicles]]
name = "quad"
kind = "quadrotor"
autopilot = "px4"
system_id = 11
port = {p1}

[[vehicles]]
name = "car"
kind = "ackermann"
autopilot = "ardupilot"
system_id = 12
port = {p2}
p_enu_m = [1.0, 2.0]

[[obstacles]]
name = "obst1"
radius_m = 0.3
motion = "circle"
center_enu_m = [2.5, 1.75]
path_radius_m = 0.8
omega_radps = 0.2
""")

    async def main():
        c1, c2 = await RawClient.listen(p1), await RawClient.listen(p2)
        with EmulatorProcess(["--fleet", str(fleet), "--no-mocap"], tmp_path) as emu:
            await asyncio.to_thread(emu.wait_ready)
            hb1 = await c1.wait_for("HEARTBEAT", timeout_s=5.0)
            hb2 = await c2.wait_for("HEARTBEAT", timeout_s=5.0)
            assert (hb1.get_srcSystem(), hb1.autopilot) == (11, mavlink.MAV_AUTOPILOT_PX4)
            assert (hb2.get_srcSystem(), hb2.autopilot) == (12, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
            lpn = await c2.wait_for("LOCAL_POSITION_NED", timeout_s=2.0)
            assert (lpn.x, lpn.y) == (2.0, 1.0)  # the fleet's p_enu_m, in NED
            assert [v["name"] for v in emu.ready["vehicles"]] == ["quad", "car"]
            assert emu.stop() == 0
        c1.close()
        c2.close()

    run(main(), 30.0)


def test_bad_options_fail_with_a_message_naming_them(tmp_path):
    def sitl(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "mission.cli", "sitl", *args], capture_output=True, text=True,
                              timeout=30)

    r = sitl("--host", "10.1.2.3")
    assert r.returncode == 2 and "not a loopback address" in r.stderr
    r = sitl("--signing-key", "abcd")
    assert r.returncode == 2 and "--signing-key" in r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text('[[vehicles]]\nkind = "quadrotor"\nautopilot = "px4"\nsystem_id = 1\nspeed = 3\n')
    r = sitl("--fleet", str(bad))
    assert r.returncode == 2 and "vehicles[0].speed" in r.stderr
