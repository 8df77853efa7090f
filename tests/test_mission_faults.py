"""Faults during a real closed-loop flight (emulator over UDP, mocap over Zenoh, all on loopback).

The emulator runs in a process of its own (mission.emulator_process, as deployed), its faults injected and
its ground truth read over its control channel; the two faults that need the emulator's insides (its mocap
losing a body, a NaN position from the autopilot's own socket) use the in-process emulator.

* telemetry stops (the autopilot's position stream is switched off): the app brakes within 0.5 s and
  asks for HOLD when the loss lasts; the mission of that vehicle then ends;
* the obstacle's mocap stops: its track goes stale, the vehicle brakes, and tracking resumes when the
  samples come back;
* the QP is made infeasible (a fast obstacle against a vehicle with almost no acceleration): the
  filter's braking fallback is used and logged, the loop keeps its rate, nothing crashes;
* malformed Zenoh payloads and NaNs (and a NaN MAVLink position): counted and dropped, flight unaffected
  (that flight's mocap speaks ROS 2 PoseStamped CDR, the zenoh-bridge-ros2dds format);
* the app process is SIGKILLed mid-flight: its flight log is readable up to the last flushed tick and
  the emulator's own offboard-loss failsafe takes the vehicle to Hold;
* the radio goes out of range for 3 s (every datagram lost both ways): the app brakes, holds and declares
  the link lost, the vehicle fails safe on its own; when the link returns the app resumes only if
  ``resume_after_link_loss`` allows it, else that vehicle's mission ends (quadrotor, PX4); an ArduRover car
  is stopped by ArduPilot's guided timeout and, resumed, drives back to its path.
"""

from __future__ import annotations

import asyncio
import json
import math
import signal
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
from tests.mission_support import fly, fly_child, mission, until_status, vehicle  # noqa: E402
from tests.support import free_tcp_port, until  # noqa: E402
from tests.sitl_support import RawClient  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


async def track_phase(app, name: str, timeout_s: float = 20.0) -> float:
    return await until(lambda: any(r.v.name == name and r.phase == "track" for r in app.runners), timeout_s,
                       f"{name} tracking")


async def raw_gcs(em, name: str) -> RawClient:
    """An independent GCS on the vehicle's port (what a second ground station would be)."""
    c = await RawClient.connect(em.vehicle_info(name)["port"])
    c.heartbeat()
    await c.wait_for("HEARTBEAT", timeout_s=3.0)
    return c


def test_telemetry_stop_brakes_within_half_a_second_then_holds(tmp_path: Path) -> None:
    cfg = mission([vehicle("quad", "quadrotor", "px4", (0.0, 0.0))], duration_s=30.0, log_dir=tmp_path,
                  app={"land_timeout_s": 8.0})
    marks: dict[str, float] = {}

    async def during(em, app) -> None:
        await track_phase(app, "quad")
        runner = app.runners[0]
        await until(lambda: runner.status.t_track_s > 2.0, 10.0, "2 s of tracking")
        quad = lambda st: st["vehicles"]["quad"]  # noqa: E731
        assert quad(await em.status())["target_kind"] == "accel"  # tracking: PX4 accel x,y + position z
        gcs = await raw_gcs(em, "quad")
        ack = await gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        link = runner.link
        # the last position that reached the app: its stamp stops moving
        last = link.telemetry().t_position_mono_s
        await until(lambda: time.monotonic() - link.telemetry().t_position_mono_s > 0.1, 2.0, "position stream off")
        last = link.telemetry().t_position_mono_s
        t_brake, _ = await until_status(em, lambda st: quad(st)["target_kind"] == "velocity", 2.0,
                                        "brake setpoint executed", 0.002)
        marks["delay"] = t_brake - last
        _, st = await until_status(em, lambda st: quad(st)["mode"] == "LOITER", 5.0,
                                   "HOLD asked for after a lasting loss")
        marks["hold"] = time.monotonic() - last
        marks["speed"] = float(np.hypot(*quad(st)["v_enu_mps"][:2]))
        # the stream comes back (default rate): the loss lasted into HOLD, resume is not allowed -> mission ends
        await gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0)
        gcs.close()

    result, em, final = asyncio.run(fly_child(cfg, tmp_path / "run", during=during, timeout_s=90.0))
    assert marks["delay"] <= 0.5, f"braked {marks['delay']:.3f} s after the last position"
    assert marks["hold"] < 0.25 + 1.0 + 1.5
    assert marks["speed"] < 0.2  # the brake really stopped it (its own loops, our zero-velocity setpoint)
    r = result.vehicles[0]
    assert not r.completed and "telemetry_stale" in r.error, r.error
    q = final["vehicles"]["quad"]
    assert not q["armed"] and q["on_ground"]  # landed and disarmed afterwards
    data = read_flightlog(r.run_dir / "flight.csv")
    fs = [str(f) for f in data["failsafe"]]
    assert any(f.startswith("brake:telemetry_stale") for f in fs) and any(f.startswith("hold:telemetry_stale") for f in fs)
    assert "abort" in " ".join(fs)
    assert r.stats["tick_errors"] == 0 and r.stats["holds"] >= 1


def test_obstacle_mocap_stop_makes_the_track_stale_and_the_vehicle_brake(tmp_path: Path) -> None:
    # a static obstacle in the middle of the circle: always inside the sensing radius, never approached
    obstacles = [{"name": "post", "radius_m": 0.2, "motion": "static", "p_enu_m": [0.0, 0.0]}]
    cfg = mission([vehicle("quad", "quadrotor", "px4", (0.0, 0.0))], obstacles, duration_s=9.0, log_dir=tmp_path)
    marks: dict[str, float] = {}

    async def during(em, app) -> None:
        await track_phase(app, "quad")
        runner = app.runners[0]
        await until(lambda: runner.status.t_track_s > 1.5, 10.0, "tracking")
        sim = em.sim("quad")
        saved = em.mocap.obstacles
        em.mocap.obstacles = ()  # the mocap loses the body
        t_stop = time.monotonic()
        t_brake = await until(lambda: sim.target_kind == "velocity", 3.0, "brake on a stale track", 0.002)
        marks["delay"] = t_brake - t_stop
        assert "track_stale" in runner.fs.label
        await until(lambda: float(np.hypot(*sim.v_enu_mps[:2])) < 0.1, 4.0, "stopped")
        em.mocap.obstacles = saved  # samples again: fresh track, tracking resumes
        await until(lambda: sim.target_kind == "accel", 3.0, "tracking resumed")
        marks["resumed"] = time.monotonic()

    result, em = asyncio.run(fly(cfg, tmp_path / "run", during=during))
    r = result.vehicles[0]
    assert r.completed, r.error  # a stale track brakes but does not end the mission
    assert 0.5 - 0.05 <= marks["delay"] <= 0.5 + 0.3, marks["delay"]  # track_max_age_s = 0.5
    data = read_flightlog(r.run_dir / "log.csv")
    assert any(str(f).startswith("brake:track_stale") for f in data["failsafe"])
    assert np.all(np.isfinite(data["age_post_s"])) and np.nanmax(data["age_post_s"]) > 0.5


def test_infeasible_qp_falls_back_logs_it_and_keeps_the_loop_running(tmp_path: Path) -> None:
    # a vehicle that can barely accelerate and a 1 m obstacle rushing at it at 2 m/s: no input satisfies the row.
    # (With a 0.3 m obstacle that held only for some phases of the vehicle's circle when the rush arrived: in the
    # simulator 18-95 fallback ticks over start phases a second apart, and flights that started tracking 0.6 s
    # later dodged it. At 1 m: 87-127 ticks at every phase.)
    quad = vehicle("quad", "quadrotor", "px4", (0.0, 0.0), limits={"accel_max_mps2": 0.2, "v_max_mps": 1.0},
                   reference={"radius_m": 0.3, "omega_radps": 0.5})
    # far enough at first that the app arms (mission.sequencer waits on the ground for a body on course to it)
    # even if its start is 8 s late, and the tracking (12 s) still covers the encounter (about 12-14 s in)
    obstacles = [{"name": "rush", "radius_m": 1.0, "motion": "constant_velocity", "p0_enu_m": [-30.0, 0.0],
                  "v_enu_mps": [2.0, 0.0]}]
    cfg = mission([quad], obstacles, duration_s=12.0, log_dir=tmp_path, safety={"sensing_radius_m": 5.0})
    result, _em, _final = asyncio.run(fly_child(cfg, tmp_path / "run"))
    r = result.vehicles[0]
    data = read_flightlog(r.run_dir / "log.csv")
    status = [str(s) for s in data["status"]]
    fb = data["fallback"] > 0.5
    assert fb.any(), f"the QP never fell back: {set(status)}"
    assert all(s.startswith("fallback") for s, f in zip(status, fb) if f)
    assert r.metrics["qp_fallbacks"] == int(fb.sum()) > 0
    # no crash, the mission went on to its end; the verdict names what the weak vehicle could not do (track its
    # circle; avoid the rush, when it did not: a collision is counted, never an app error)
    assert r.stats["tick_errors"] == 0 and r.error == "" and r.phase == "done", r.error
    assert r.verdict == "failed" and not any(s.startswith("error:") for s in r.verdict_reasons), r.verdict_reasons
    # (the verdict counts a collision anywhere in the flight: a late start can put the rush after the tracking)
    collided = max(r.metrics["collisions"], r.metrics.get("collisions_flight") or 0) > 0
    assert collided == any(s.startswith("collision:") for s in r.verdict_reasons), (r.metrics, r.verdict_reasons)
    # the loop kept its rate through the fallback ticks (no tick lost)
    ticks = data["tick"]
    assert np.all(np.diff(ticks) >= 1) and abs(np.median(data["period_s"][fb]) - 0.02) < 0.003
    # what went out during a fallback is the filter's braking input, never the nominal one
    u = np.stack([data["u_1"][fb], data["u_2"][fb]], -1)
    u_smc = np.stack([data["u_smc_1"][fb], data["u_smc_2"][fb]], -1)
    assert np.all(np.abs(u) <= 0.2 + 1e-6)
    assert np.max(np.linalg.norm(u - u_smc, axis=1)) > 0.0 or np.allclose(u_smc, 0.0)


REASONS = ("empty", "bad_json", "not_object", "missing_field", "non_finite", "wrong_shape", "wrong_type")


def test_malformed_payloads_and_nans_are_counted_and_dropped(tmp_path: Path) -> None:
    from links.pose_codec import encode_pose_json
    from links.zenoh_feed import PosePublisher, open_session

    obstacles = [{"name": "post", "radius_m": 0.2, "motion": "static", "p_enu_m": [0.0, 0.0]}]
    app_ep = f"tcp/127.0.0.1:{free_tcp_port()}"  # the app listens here too: a second (rogue) publisher
    cfg = mission([vehicle("quad", "quadrotor", "px4", (0.0, 0.0))], obstacles, duration_s=7.0, log_dir=tmp_path,
                  zenoh={"listen": [app_ep]})
    bad = [
        b"", b"not json", b"[1, 2, 3]", b'{"t": 1.0}',
        b'{"t": 1.0, "p_enu_m": [NaN, 0, 0]}', b'{"t": 1.0, "p_enu_m": [1e400, 0, 0]}',
        b'{"t": 1.0, "p_enu_m": [1, 2, 3, 4]}', b'{"t": "now", "p_enu_m": [1, 2, 3]}',
        b"\x00\x01\x00\x00garbage-cdr", bytes(range(256)) * 4,
    ]
    marks: dict[str, float] = {}

    async def during(em, app) -> None:
        await track_phase(app, "quad")
        runner = app.runners[0]
        await until(lambda: runner.status.t_track_s > 1.0, 10.0, "tracking")
        # this flight's mocap speaks ROS 2: PoseStamped CDR on mocap/<body>/pose (zenoh-bridge-ros2dds style)
        assert app.feed.latest("post") is not None and app.feed.latest("post").fmt == "cdr"
        session = await asyncio.to_thread(open_session, [app_ep], [])
        pub = PosePublisher(session)
        before = sum(app.feed.drops.values())

        def all_counted() -> bool:
            drops = app.feed.drops
            return (sum(drops.values()) - before >= 5 * len(bad) and all(drops.get(r, 0) >= 5 for r in REASONS)
                    and app.hub.counters["ignored"] >= 1)  # the unknown body: keep-latest, so coalesced

        try:
            # A fresh session's routes to the app's subscriber come up on Zenoh's schedule, so the first
            # puts may go nowhere: send batches until every reason has been counted five times.
            deadline = asyncio.get_running_loop().time() + 5.0
            while not all_counted():
                assert asyncio.get_running_loop().time() < deadline, f"drops counted: {dict(app.feed.drops)}"
                for payload in bad:
                    pub.put_raw("post", payload)
                pub.put_raw("ghost", encode_pose_json(1.0, (0.0, 0.0, 0.0)))  # valid, but no such body
                await asyncio.sleep(0.02)
        finally:
            pub.close()
            session.close()
        # a NaN position over MAVLink from the autopilot itself (an estimator glitch): sent from its own socket
        # The app samples the newest position each tick and the emulator's next good one (30 Hz) replaces a NaN
        # one, so under load a tick can miss it: repeat the glitch until a tick has seen (and dropped) one.
        ev = em.vehicle("quad")
        deadline = asyncio.get_running_loop().time() + 3.0
        while runner.counters["bad_telemetry"] < 1:
            assert asyncio.get_running_loop().time() < deadline, "NaN telemetry counted: not within 3.0 s"
            ev.send(mavlink.MAVLink_local_position_ned_message(0, math.nan, math.nan, math.nan, 0.0, 0.0, 0.0))
            await asyncio.sleep(0.005)  # pacing of the glitch stream, not synchronisation: the loop waits on the counter
        marks["err"] = runner.status.err_m
        # corrupt MAVLink from the autopilot's own socket (a position frame with a byte of its payload flipped)
        bad_crc0 = runner.link.link_counters().get("bad_crc", 0)
        frame = bytearray(ev.endpoint.pack(mavlink.MAVLink_local_position_ned_message(0, 1.0, 2.0, -1.0, 0.0, 0.0, 0.0)))
        frame[12] ^= 0x5A
        deadline = asyncio.get_running_loop().time() + 3.0
        while runner.link.link_counters().get("bad_crc", 0) - bad_crc0 < 3:
            assert asyncio.get_running_loop().time() < deadline, runner.link.link_counters()
            ev.endpoint.send_raw(bytes(frame))
            await asyncio.sleep(0.005)

    result, em = asyncio.run(fly(cfg, tmp_path / "run", during=during, mocap_format="cdr"))
    r = result.vehicles[0]
    assert r.completed, r.error
    drops = result.feed_drops
    for reason in REASONS:
        assert drops.get(reason, 0) >= 5, (reason, drops)
    assert sum(drops.values()) >= 5 * len(bad)
    assert r.stats["tick_errors"] == 0 and r.stats["bad_telemetry"] >= 1
    link = r.stats["link"]  # the wire's own counters, in the run's stats (meta.json, metrics.json)
    assert link.get("bad_crc", 0) >= 3 and link["rx_messages"] > 0 and link["tx_messages"] >= r.stats["setpoints"], link
    meta = json.loads((r.run_dir / "meta.json").read_text())
    assert meta["stats"]["link"]["bad_crc"] == link["bad_crc"]
    data = read_flightlog(r.run_dir / "log.csv")
    # Nothing tripped. The one exception is not the payloads': an emulator starved by a busy machine stalls its
    # physics clock past the gate's stamp skew (0.25 s, beyond the 0.05 s it catches up), so the genuine mocap
    # frames after the stall arrive stale and the app brakes on an untrusted track for those ticks (as it must).
    # The malformed payloads never reach the gate (dropped at decode, counted above), so they cannot cause it.
    tripped = {str(f) for f in data["failsafe"] if str(f) not in ("", "nan")}
    gate = json.loads((result.run_dir / "summary.json").read_text())["gate"]["rejected"]
    starved = gate["stale_stamp"] + gate["future_stamp"] > 0
    assert not tripped or (tripped == {"brake:track_untrusted"} and starved), (tripped, gate)
    assert np.all(np.isfinite(data["u_1"])) and np.all(np.isfinite(data["p_x_m"]))
    t = data["t_s"]
    err = np.hypot(data["e1_x_m"], data["e1_y_m"])
    assert float(np.max(err[t > 3.0])) < 0.15  # tracking unaffected


MISSION_TOML = """
version = 1
[run]
duration_s = 60.0
log_dir = "{log_dir}"
[app]
live_view = false
track_wait_s = 5.0
[zenoh]
connect = ["{endpoint}"]
[safety]
sensing_radius_m = 1.5
[[vehicles]]
name = "quad"
kind = "quadrotor"
autopilot = "px4"
link = "{url}"
system_id = {sysid}
altitude_m = 1.2
[vehicles.limits]
v_max_mps = 2.0
accel_max_mps2 = 3.0
[vehicles.reference]
type = "circle"
center_enu_m = [0.0, 0.0]
radius_m = 1.0
omega_radps = 0.5
[[obstacles]]
name = "post"
radius_m = 0.2
source = "zenoh"
"""


def test_sigkill_mid_flight_leaves_a_readable_log_and_the_emulator_holds(tmp_path: Path) -> None:
    """`coneguard run` in its own process against the emulator in another; SIGKILL the app while it tracks."""
    from mission.emulator_process import emulator_process

    obstacles = [{"name": "post", "radius_m": 0.2, "motion": "static", "p_enu_m": [0.0, 0.0]}]
    cfg = mission([vehicle("quad", "quadrotor", "px4", (0.0, 0.0))], obstacles, log_dir=tmp_path)
    out: dict[str, object] = {}

    async def mode(em) -> str:
        return (await em.status())["vehicles"]["quad"]["mode"]

    async def main() -> None:
        async with emulator_process(cfg, work_dir=tmp_path / "sitl", open_links=False) as em:
            ev = em.vehicle_info("quad")  # the app in the subprocess brings its own link
            toml = MISSION_TOML.format(log_dir=tmp_path / "runs", endpoint=em.zenoh_endpoint,
                                       url=f"udpout://127.0.0.1:{ev['port']}", sysid=ev["system_id"])
            path = tmp_path / "mission.toml"
            path.write_text(toml)
            log = open(tmp_path / "app.log", "wb")
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "mission.cli", "run", str(path), "--no-live", "--no-plots",
                cwd=str(REPO), stdout=log, stderr=subprocess.STDOUT)
            try:
                def flight_bin() -> Path | None:  # the binary log the app writes while it flies (mission.binlog)
                    found = list((tmp_path / "runs").glob("*/quad/flight.bin"))
                    return found[0] if found else None

                def tracked_rows() -> int:
                    p = flight_bin()
                    return 0 if p is None else int(np.count_nonzero(read_flightlog(p)["phase"] == "track"))

                await until(lambda: tracked_rows() > 100, 40.0, "two seconds of tracking in the app's log", 0.05)
                assert await mode(em) == "OFFBOARD"
                proc.send_signal(signal.SIGKILL)
                t_kill = time.monotonic()
                await asyncio.wait_for(proc.wait(), 10.0)
                out["rc"] = proc.returncode
                _, st = await until_status(em, lambda st: st["vehicles"]["quad"]["mode"] == "LOITER", 5.0,
                                           "the emulator's offboard-loss failsafe")
                out["failsafe_after_s"] = time.monotonic() - t_kill
                out["log"] = flight_bin()
                out["failsafes"] = st["vehicles"]["quad"]["counters"].get("failsafes", 0)
            finally:
                if proc.returncode is None:
                    proc.kill()
                    await proc.wait()
                log.close()

    asyncio.run(asyncio.wait_for(main(), 90.0))
    assert out["rc"] == -signal.SIGKILL
    # PX4 COM_OF_LOSS_T = 1 s (emulator default), then COM_OBL_RC_ACT -> Hold
    assert out["failsafe_after_s"] < 1.0 + 1.5 and out["failsafes"] >= 1
    data = read_flightlog(out["log"])
    assert data.rows > 100
    assert np.all(np.diff(data["tick"]) >= 1)  # every row intact and in order, up to the last flush
    phases = [str(p) for p in data["phase"]]
    assert phases[-1] == "track"
    assert np.all(np.isfinite(data["t_mono_s"]))
    meta = json.loads((Path(out["log"]).parent / "meta.json").read_text())
    assert meta["vehicle"] == "quad"
    # no export ran (killed): `coneguard log export` writes the CSVs from what survived, row for row
    vehicle_dir = Path(out["log"]).parent
    assert not (vehicle_dir / "flight.csv").exists()
    p = subprocess.run([sys.executable, "-m", "mission.cli", "log", "export", str(vehicle_dir.parent)], cwd=str(REPO),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    csv = read_flightlog(vehicle_dir / "flight.csv")
    assert csv.rows == data.rows and csv["phase"].tolist() == data["phase"].tolist()
    np.testing.assert_array_equal(csv["tick"], data["tick"])


async def cut_the_link(em, app, name: str, after_tracking_s: float):
    """Once ``name`` has tracked for ``after_tracking_s``, put its radio out of range (the emulator child's control
    channel); returns the runner."""
    await track_phase(app, name)
    runner = next(r for r in app.runners if r.v.name == name)
    await until(lambda: runner.status.t_track_s > after_tracking_s, 10.0, f"{after_tracking_s} s of tracking")
    await em.command("link", vehicle=name, up=False)
    return runner


@pytest.mark.parametrize("resume", [True, False], ids=["resume-allowed", "resume-refused"])
def test_link_outage_holds_then_resumes_only_if_allowed(tmp_path: Path, resume: bool) -> None:
    """The radio goes out of range for 3 s (every datagram lost both ways), then comes back.

    During the outage the app brakes, then asks for HOLD (the command is lost) and declares the link lost;
    the vehicle's own offboard-loss failsafe (PX4 COM_OF_LOSS_T = 1 s) takes it to Hold. When the link
    returns: with ``resume_after_link_loss`` the app re-enters OFFBOARD and tracks to the end; without it
    the mission of that vehicle ends (land, disarm)."""
    cfg = mission([vehicle("quad", "quadrotor", "px4", (0.0, 0.0), failsafe={"resume_after_link_loss": resume})],
                  duration_s=14.0, log_dir=tmp_path, app={"land_timeout_s": 8.0})
    marks: dict[str, float] = {}

    async def during(em, app) -> None:
        runner = await cut_the_link(em, app, "quad", after_tracking_s=2.0)
        t_down = time.monotonic()  # the command's reply: the outage began at most its round trip earlier
        quad = lambda st: st["vehicles"]["quad"]  # noqa: E731
        while len(marks) < 2:
            assert time.monotonic() - t_down < 4.0, f"not within 4 s of the outage: {marks}"
            t = time.monotonic()
            if "lost_after_s" not in marks and "link_lost" in runner.fs.conditions:  # the app's watchdog
                marks["lost_after_s"] = t - t_down
            st = await em.status()
            if "vehicle_hold_after_s" not in marks and quad(st)["mode"] == "LOITER":  # the vehicle's own failsafe
                marks["vehicle_hold_after_s"] = t - t_down
            await asyncio.sleep(0.005)
        await asyncio.sleep(max(0.0, 3.0 - (time.monotonic() - t_down)))
        marks["rx_lost"] = quad(await em.status())["counters"].get("rx_link_down", 0)
        await em.command("link", vehicle="quad", up=True)
        t_up = time.monotonic()
        if resume:
            await until_status(em, lambda st: quad(st)["mode"] == "OFFBOARD", 5.0, "OFFBOARD entered again")
            marks["resumed_after_s"] = time.monotonic() - t_up

    result, em, final = asyncio.run(fly_child(cfg, tmp_path / "run", during=during, timeout_s=90.0))
    r = result.vehicles[0]
    # link_timeout_s = 2 s without a HEARTBEAT; they come at 1 Hz, so the last one came up to 1 s before the outage
    assert 1.0 <= marks["lost_after_s"] <= 2.0 + 0.3, marks
    # COM_OF_LOSS_T = 1 s after the last setpoint, which left the app up to one 20 ms tick before the outage
    assert 1.0 - 0.05 <= marks["vehicle_hold_after_s"] <= 1.0 + 0.5, marks
    assert marks["rx_lost"] > 100  # the app kept streaming (its setpoints at 50 Hz) into the outage
    data = read_flightlog(r.run_dir / "flight.csv")
    fs = [str(f) for f in data["failsafe"]]
    assert any(f.startswith("brake:") for f in fs) and any(f.startswith("hold:") and "link_lost" in f for f in fs)
    assert r.stats["tick_errors"] == 0 and r.stats["holds"] >= 1
    events = [e["event"] for e in em.events("quad")]
    assert events.index("link_down") < events.index("failsafe") < events.index("link_up")
    if resume:
        # flown to its end, but not all of it in OFFBOARD: the verdict says so (mission.verdict)
        assert r.error == "" and r.phase == "done" and r.verdict == "interrupted", (r.error, r.verdict)
        assert any("then tracking resumed" in s and "link_lost" in s for s in r.verdict_reasons), r.verdict_reasons
        assert r.stats["offboard_entries"] == 2 and marks["resumed_after_s"] < 2.0, marks
        # tracking after the return: the flight log's last seconds are back on the circle
        t, err = data["t_s"], np.hypot(data["e1_x_m"], data["e1_y_m"])
        assert float(np.max(err[t > t[-1] - 2.0])) < 0.15
    else:
        assert not r.completed and "cleared but resume_after_link_loss is false" in r.error, r.error
        assert r.stats["offboard_entries"] == 1
    assert not final["vehicles"]["quad"]["armed"] and final["vehicles"]["quad"]["on_ground"]  # landed, disarmed


def test_rover_link_outage_stops_it_and_tracking_resumes_from_where_it_is(tmp_path: Path) -> None:
    """ArduRover car, radio out for 4 s: the car runs on its last GUIDED target (along its circle) until
    ArduPilot's own 3 s guided timeout stops it, and stands while the reference moves on; the app resumes
    (allowed) from where the car really is (control.rejoin bridges it back onto the moving reference) and
    tracks as before."""
    cfg = mission([vehicle("car", "ackermann", "ardupilot", (0.0, 0.0), failsafe={"resume_after_link_loss": True})],
                  duration_s=20.0, log_dir=tmp_path)
    marks: dict[str, float] = {}

    async def during(em, app) -> None:
        runner = await cut_the_link(em, app, "car", after_tracking_s=3.0)
        await asyncio.sleep(4.0)
        car = (await em.status())["vehicles"]["car"]
        marks["speed_at_return"] = float(np.hypot(*car["v_enu_mps"][:2]))
        marks["t_up"] = runner.status.t_track_s
        marks["x_return"], marks["y_return"] = car["p_enu_m"][:2]  # the truth, not the app's stale telemetry
        await em.command("link", vehicle="car", up=True)

    result, em, _final = asyncio.run(fly_child(cfg, tmp_path / "run", during=during, timeout_s=90.0))
    r = result.vehicles[0]
    assert r.error == "" and r.phase == "done" and r.verdict == "interrupted", (r.error, r.verdict)
    assert any("then tracking resumed" in s for s in r.verdict_reasons), r.verdict_reasons
    assert r.stats["offboard_entries"] == 2 and r.stats["tick_errors"] == 0
    assert marks["speed_at_return"] < 0.02, marks  # stopped by the autopilot's guided timeout, not by us
    events = [e["event"] for e in em.events("car")]
    assert events.index("link_down") < events.index("guided_timeout") < events.index("link_up")
    data = read_flightlog(r.run_dir / "flight.csv")
    t, err = data["t_s"], np.hypot(data["e1_x_m"], data["e1_y_m"])
    # it really was behind its reference when the link came back (it stood for the last ~1 s of the outage at
    # 0.63 m/s of reference speed): measured on the truth, since the app's own error then is against stale
    # telemetry before the return and against the rejoin's bridge after it
    ref = cfg.vehicles[0].make_reference()(marks["t_up"])
    behind = math.hypot(float(ref.p[0]) - marks["x_return"], float(ref.p[1]) - marks["y_return"])
    assert behind > 0.4, (behind, marks)
    end = t > np.nanmax(t) - 5.0
    assert float(np.nanmax(err[end])) < 0.05, float(np.nanmax(err[end]))  # and tracks as before the outage
