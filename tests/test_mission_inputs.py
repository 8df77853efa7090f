"""Hostile input during a real closed-loop flight (emulator over UDP, mocap over Zenoh, all on loopback; the
emulator in a process of its own, as deployed).

* spoofed telemetry from another UDP port with the vehicle's system id: 0 frames accepted, 0 datagrams to it;
* obstacle poses with a far-future stamp (outside, then inside the sensing radius), a finite (1e200, 0) and
  +-100 m ghosts interleaved with the real samples: the track keeps following the real obstacle;
* a flood of malformed payloads (fast subset here, >= 10,000 under the campaign marker): no crash, the
  tick rate kept, every payload accounted for per reason.

Coupling to the app: MissionApp, its results, feed counters and the hub's counters and estimates only.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sitl.emulator")
pytestmark = pytest.mark.realtime  # flies on the wall clock: one at a time (tests/conftest.py)

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from mission.flightlog import read_flightlog  # noqa: E402
from tests.mission_support import ChildTruthMonitor, fly_child, mission, vehicle  # noqa: E402
from tests.support import free_tcp_port, until  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


async def tracking(app, name: str = "quad", after_s: float = 1.0) -> None:
    await until(lambda: any(r.v.name == name and r.phase == "track" for r in app.runners), 20.0, "tracking")
    runner = next(r for r in app.runners if r.v.name == name)
    await until(lambda: runner.status.t_track_s > after_s, 10.0, f"{after_s} s of tracking")


async def spoof_telemetry(em, out: dict[str, int]) -> None:
    """A sender on another UDP port with the vehicle's system id, 3 s at 100 Hz: a position 5 m off and a HOLD
    heartbeat every tenth frame, at the app's link. Records what was sent, dropped and sent back to it."""
    import socket

    link = em.links["quad"].link  # the app's MAVLink link (links.mavlink.MavlinkLink)
    codec = mavlink.MAVLink(None, int(em.vehicle_info("quad")["system_id"]), 1)
    spoof = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    spoof.bind(("127.0.0.1", 0))
    spoof.setblocking(False)
    before = link.counters["foreign_source"]
    sent = 0
    for k in range(300):
        msg = (mavlink.MAVLink_heartbeat_message(2, 12, 0x81, (4 << 16) | (3 << 24), 4, 3) if k % 10 == 0 else
               mavlink.MAVLink_local_position_ned_message(k, 5.0, 5.0, -1.2, 0.0, 0.0, 0.0))
        spoof.sendto(msg.pack(codec), ("127.0.0.1", link.local_addr[1]))
        sent += 1
        await asyncio.sleep(0.01)
    await until(lambda: link.counters["foreign_source"] - before == sent, 2.0, "spoofed frames dropped")
    received = 0
    while True:
        try:
            spoof.recv(4096)
            received += 1
        except BlockingIOError:
            break
    spoof.close()
    out.update(sent=sent, dropped=link.counters["foreign_source"] - before, to_spoofer=received)


def test_spoofed_telemetry_and_obstacle_attacks_in_one_flight(tmp_path: Path) -> None:
    """Telemetry: a spoofer on another port with the vehicle's system id: 0 frames accepted, 0 datagrams back to it.
    Obstacle: a far-future stamp outside and then inside the sensing radius, one finite (1e200, 0) and a second of
    +-50 m ghosts between the real samples: counted per reason; the track follows the real walker throughout
    (before the gate, the first fake froze the track at its pose for the rest of the mission)."""
    from links.pose_codec import encode_pose_json
    from links.zenoh_feed import PosePublisher, open_session

    walker = {"name": "walker", "radius_m": 0.2, "motion": "constant_velocity", "p0_enu_m": [-3.0, 2.0],
              "v_enu_mps": [0.3, 0.0]}
    app_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = mission([vehicle("quad", "quadrotor", "px4", (0.0, 0.0))], [walker], duration_s=10.0, log_dir=tmp_path,
                  zenoh={"listen": [app_ep]})
    marks: dict[str, float] = {}
    spoofed: dict[str, int] = {}

    async def during(em, app) -> None:
        await tracking(app)
        spoofer = asyncio.ensure_future(spoof_telemetry(em, spoofed))
        session = await asyncio.to_thread(open_session, [app_ep], [])
        pub = PosePublisher(session, block=True)
        motion = em.cfg.obstacles[0].make_motion()
        # the emulator child's physics time, read once (its control channel) and carried on by this clock
        st = await em.status()
        t_offset = st["t_s"] - time.monotonic()

        def emulator_t_s() -> float:
            return time.monotonic() + t_offset

        def sender_now() -> float:
            return app.feed.latest("walker").t_sender_s

        async def put_until(payload_fn, reason: str, n: int = 1) -> None:
            base = app.hub.rejections()[reason]
            deadline = time.monotonic() + 3.0
            while app.hub.rejections()[reason] - base < n:  # a fresh route may lose the first puts: repeat
                assert time.monotonic() < deadline, (reason, app.hub.status())
                pub.put_raw("walker", payload_fn())
                await asyncio.sleep(0.02)

        def tracked_error() -> float:
            e = app.hub.estimate("walker", time.monotonic())
            return float(np.linalg.norm(e.p - np.asarray(motion.state(emulator_t_s())[0])))

        try:
            await put_until(lambda: encode_pose_json(sender_now() + 1e6, (20.0, 20.0, 0.0)), "future_stamp")
            await asyncio.sleep(0.5)
            marks["err_after_future_outside"] = tracked_error()
            quad = (await em.status())["vehicles"]["quad"]["p_enu_m"]
            await put_until(lambda: encode_pose_json(sender_now() + 1e6, (quad[0] + 0.3, quad[1], 0.0)), "future_stamp")
            await asyncio.sleep(0.5)
            marks["err_after_future_inside"] = tracked_error()
            await put_until(lambda: encode_pose_json(sender_now(), (1e200, 0.0, 0.0)), "out_of_bounds")
            t_end = time.monotonic() + 1.0
            k = 0
            while time.monotonic() < t_end:  # ghosts between the real 120 Hz samples
                p = np.asarray(motion.state(emulator_t_s())[0])
                pub.put_raw("walker", encode_pose_json(sender_now() + 0.001, (p[0] + (100.0 if k % 2 else -100.0) * 0.5, p[1], 0.0)))
                k += 1
                await asyncio.sleep(0.01)
            await asyncio.sleep(0.5)
            marks["err_after_ghosts"] = tracked_error()
            marks["speed"] = float(np.linalg.norm(app.hub.estimate("walker", time.monotonic()).v))
            await spoofer
        finally:
            spoofer.cancel()
            pub.close()
            session.close()

    monitor = ChildTruthMonitor()
    result, em, _final = asyncio.run(fly_child(cfg, tmp_path / "run", during=during, monitor=monitor))
    r = result.vehicles[0]
    assert r.completed, r.error
    for k in ("err_after_future_outside", "err_after_future_inside", "err_after_ghosts"):
        assert marks[k] < 0.1, marks
    assert abs(marks["speed"] - 0.3) < 0.1, marks  # before: hundreds of m/s
    data = read_flightlog(r.run_dir / "log.csv")
    stale = sum(str(f).startswith("brake:track_stale") for f in data["failsafe"])
    assert stale < 25, stale  # no lasting brake: the fake inside the radius froze nothing
    assert monitor.min_clearance["quad"] > 0.0
    assert spoofed["dropped"] == spoofed["sent"] == 300 and spoofed["to_spoofer"] == 0, spoofed
    t = data["t_s"]
    err = np.hypot(data["e1_x_m"], data["e1_y_m"])
    quiet = (t > 3.0) & np.isfinite(err) & ~(np.asarray(data["active_rows"], float) > 0.5)
    # the spoofer's 5 m offset never reached the controller (it would show as metres of error). The bound is the
    # verdict's tracking bound, not the quiet flight's 0.15 m: the fake sample inside the radius may brake the
    # vehicle for up to 25 ticks (asserted above), and the lag after such a brake reached 0.17 m on a busy machine
    assert float(np.max(err[quiet])) < 0.5


def _flood(tmp_path: Path, count: int, duration_s: float) -> tuple[dict, dict, object]:
    walker = {"name": "walker", "radius_m": 0.2, "motion": "circle", "center_enu_m": [0.0, 0.0],
              "path_radius_m": 2.5, "omega_radps": 0.2}
    app_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    cfg = mission([vehicle("quad", "quadrotor", "px4", (0.0, 0.0))], [walker], duration_s=duration_s,
                  log_dir=tmp_path, zenoh={"listen": [app_ep]})
    out: dict = {}

    async def during(em, app) -> None:
        await tracking(app, after_s=0.5)
        t0 = app.feed.latest("walker").t_sender_s
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "tests.zenoh_flood", app_ep, "walker", str(count), "7", repr(t0),
            cwd=str(REPO), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            stdout, stderr = await asyncio.wait_for(proc.communicate(), 120.0)
        finally:
            if proc.returncode is None:
                proc.kill()
        assert proc.returncode == 0, stderr.decode()[-2000:]
        out.update(json.loads(stdout.decode().strip().splitlines()[-1]))
        await asyncio.sleep(0.3)
        out["feed_counters"] = dict(app.feed.counters)
        out["feed_drops"] = dict(app.feed.drops)
        out["hub"] = app.hub.status()
        out["hub_counters"] = dict(app.hub.counters)

    result, em, _final = asyncio.run(fly_child(cfg, tmp_path / "run", during=during, timeout_s=180.0))
    return out, result, em


def _check_flood(out: dict, result, count: int) -> None:
    r = result.vehicles[0]
    assert r.completed, r.error
    assert r.stats["tick_errors"] == 0
    fc, drops, hub = out["feed_counters"], out["feed_drops"], out["hub_counters"]
    # every payload is accounted for: dropped by the decoder per reason, superseded in the keep-latest slot
    # (a newer sample of the same body arrived before the loop ran), or gated by the hub per reason
    assert fc["received"] == sum(drops.values()) + fc["accepted"]
    assert fc["accepted"] == fc["delivered"] + fc.get("superseded", 0)
    assert fc["delivered"] == hub.get("accepted", 0) + hub.get("rejected", 0) + hub.get("ignored", 0)
    assert fc["received"] >= count  # the flood (block=True) plus the mocap's own samples
    assert drops.get("internal_error", 0) == 0
    for reason in ("bad_json", "bad_cdr", "non_finite", "wrong_shape"):
        assert drops.get(reason, 0) > 0, (reason, drops)
    rej = out["hub"]["rejected"]
    assert rej["future_stamp"] > 0 and rej["stale_stamp"] > 0 and rej["out_of_bounds"] > 0, rej
    data = read_flightlog(r.run_dir / "log.csv")
    period = np.asarray(data["period_s"], float)
    assert abs(float(np.median(period)) - 0.02) < 0.003  # the tick rate kept
    assert np.all(np.isfinite(data["u_1"][np.isfinite(data["t_s"])]))


def test_a_flood_of_malformed_payloads_fast_subset(tmp_path: Path) -> None:
    count = 1800
    out, result, em = _flood(tmp_path, count, 8.0)
    _check_flood(out, result, count)


@pytest.mark.campaign
def test_a_flood_of_ten_thousand_malformed_payloads(tmp_path: Path) -> None:
    count = 10_800
    out, result, em = _flood(tmp_path, count, 16.0)
    _check_flood(out, result, count)
    print("FLOOD", json.dumps({k: out[k] for k in ("sent", "feed_counters", "feed_drops", "hub")}))
