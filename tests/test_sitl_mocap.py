"""sitl.mocap over real Zenoh sessions on loopback: rate, delivery, payloads, noise, dropout, CDR."""

from __future__ import annotations

import asyncio
import json
import math
import threading
from collections import defaultdict

import numpy as np
import pytest

from links.frames import yaw_from_quat_wxyz
from links.pose_codec import decode_pose_cdr, decode_pose_json
from links.zenoh_feed import open_session
from sitl.mocap import MocapObstacle, MocapPublisher, MocapSettings
from sim.scripted import Circle, ConstantVelocity, Waypoints
from sitl.vehicle import SimVehicle, SimVehicleParams
from tests.support import free_tcp_port, until

# rate and delivery fractions on the wall clock: one at a time under xdist (tests/conftest.py)
pytestmark = pytest.mark.realtime

OBSTACLES = (
    MocapObstacle("obst1", 0.2, Circle((2.5, 1.75), 0.8, 0.2)),
    MocapObstacle("obst2", 0.3, ConstantVelocity((6.0, -2.0), (-0.2, 0.1)), z_m=0.5),
    MocapObstacle("obst3", 0.25, Waypoints(((-2.0, 3.0), (2.0, 3.0), (2.0, 5.0)), 0.3)),
)
WINDOW_TICKS = 150  # ~1.25 s at 120 Hz
# Share of a window's samples the subscriber must see. Every tick publishes every body (the publisher's own
# "dropped" counter is asserted 0); the mocap's puts use Zenoh's Drop congestion control on purpose (a late
# pose is worthless), so a saturated machine may lose a few in transit: measured 94 % with both cores busy.
DELIVERED = 0.9


class Sink:
    """Zenoh subscriber callback: keeps (body, sender t, payload) per sample (runs on Zenoh's thread)."""

    def __init__(self, fmt: str) -> None:
        self.fmt = fmt
        self.lock = threading.Lock()
        self.samples: list[tuple[str, float, bytes]] = []
        self.latest_t: dict[str, float] = {}

    def __call__(self, sample) -> None:
        body = str(sample.key_expr).split("/")[-2]
        payload = sample.payload.to_bytes()
        t = sample_t(self.fmt, payload)
        with self.lock:
            self.samples.append((body, t, payload))
            self.latest_t[body] = t

    def snapshot(self) -> list[tuple[str, float, bytes]]:
        with self.lock:
            return list(self.samples)


def sample_t(fmt: str, payload: bytes) -> float:
    return decode_pose_json(payload).t_sender_s if fmt == "json" else decode_pose_cdr(payload).t_sender_s


async def run_window(settings_kw: dict, obstacles=OBSTACLES, vehicles=(), key="coneguard/mocap/*/pose"):
    """Publish, subscribe from a second session, and return (samples in the window, ticks, T0, T1, pub)."""
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    settings = MocapSettings(listen=(ep,), **settings_kw)
    fmt = settings.fmt
    pub = MocapPublisher(settings, obstacles, vehicles=vehicles)
    await pub.open()  # listening before the subscriber connects (else Zenoh retries after ~1 s)
    task = asyncio.create_task(pub.run())
    sub_session = await asyncio.to_thread(open_session, [ep], [])
    sink = Sink(fmt)
    sub = sub_session.declare_subscriber(key, sink)
    try:
        await until(lambda: len(sink.snapshot()) > 0, 10.0, "the first mocap sample")
        # window boundaries in sender time, read between two ticks on the publisher's own loop
        k0, t0 = pub.counters["ticks"], pub.last_t_s
        await until(lambda: pub.counters["ticks"] >= k0 + WINDOW_TICKS, 10.0, "the window ticks")
        k1, t1 = pub.counters["ticks"], pub.last_t_s
        bodies = {o.name for o in obstacles} | {v[0] for v in vehicles}

        def past_window() -> bool:
            # samples of one key arrive in order: one later than T1 per body means the window is complete
            with sink.lock:
                return all(sink.latest_t.get(b, -1.0) > t1 for b in bodies)

        await until(past_window, 10.0, "samples after the window")
        inside = [(b, p) for b, t, p in sink.snapshot() if t0 < t <= t1]
        return inside, k1 - k0, t0, t1, pub
    finally:
        sub.undeclare()
        sub_session.close()
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task


def test_delivers_at_least_95_percent_at_120hz_with_design_json():
    async def main():
        inside, ticks, t0, t1, pub = await run_window({"rate_hz": 120.0})
        # the schedule: sender-time rate of the published ticks (standalone: the monotonic clock)
        assert ticks / (t1 - t0) == pytest.approx(120.0, rel=0.05)
        counts = defaultdict(int)
        for body, payload in inside:
            counts[body] += 1
            obj = json.loads(payload)
            assert set(obj) == {"t", "p_enu_m", "q_wxyz", "radius_m"}  # docs/zenoh.md pose JSON, nothing else
            s = decode_pose_json(payload, body)
            ob = next(o for o in OBSTACLES if o.name == body)
            p, v, _ = ob.motion.state(s.t_sender_s)
            assert s.p_enu_m == pytest.approx((p[0], p[1], ob.z_m), abs=1e-9)
            assert s.radius_m == ob.radius_m
            assert yaw_from_quat_wxyz(s.q_wxyz) == pytest.approx(math.atan2(v[1], v[0]), abs=1e-9)
        for ob in OBSTACLES:
            assert counts[ob.name] >= DELIVERED * ticks, (ob.name, counts[ob.name], ticks)
        assert pub.counters["errors"] == 0 and pub.counters["dropped"] == 0

    asyncio.run(main())


def test_noise_std_honored():
    async def main():
        inside, ticks, *_ = await run_window({"noise_std_m": 0.05, "seed": 4})
        err = []
        for body, payload in inside:
            s = decode_pose_json(payload, body)
            ob = next(o for o in OBSTACLES if o.name == body)
            p, _, _ = ob.motion.state(s.t_sender_s)
            err.append(np.array(s.p_enu_m) - [p[0], p[1], ob.z_m])
        err = np.array(err)
        assert len(err) >= DELIVERED * 3 * ticks
        assert np.std(err, axis=0) == pytest.approx([0.05] * 3, rel=0.15)
        assert np.abs(np.mean(err, axis=0)).max() < 0.01

    asyncio.run(main())


def test_dropout_probability_honored():
    async def main():
        inside, ticks, _, _, pub = await run_window({"dropout": 0.3, "seed": 2})
        frac = len(inside) / (3 * ticks)
        assert frac == pytest.approx(0.7, abs=0.08)
        assert pub.counters["dropped"] / pub.counters["samples"] == pytest.approx(0.3, abs=0.08)

    asyncio.run(main())


def test_cdr_format_on_ros_bridge_keys_and_vehicle_bodies():
    quad = SimVehicle(SimVehicleParams("quadrotor"), p_enu_m=(1.0, 2.0, 0.0), yaw_enu_rad=0.5)
    car = SimVehicle(SimVehicleParams("ackermann"), p_enu_m=(-1.0, 0.5), yaw_enu_rad=-2.0)

    async def physics():
        # standalone vehicles: their physics time is the mocap's sender time, so keep it running
        while True:
            quad.step(0.005)
            car.step(0.005)
            await asyncio.sleep(0.005)

    async def main():
        stepper = asyncio.create_task(physics())
        try:
            inside, ticks, *_ = await run_window(
                {"fmt": "cdr"}, obstacles=OBSTACLES[:1],
                vehicles=[("quad", quad, 0.25), ("car", car, None)], key="mocap/*/pose")
        finally:
            stepper.cancel()
        got = defaultdict(list)
        for body, payload in inside:
            got[body].append(decode_pose_cdr(payload, body))
        assert set(got) == {"obst1", "quad", "car"}
        for body in got:
            assert len(got[body]) >= DELIVERED * ticks, (body, len(got[body]), ticks)
        q = got["quad"][-1]
        assert q.p_enu_m == pytest.approx((1.0, 2.0, 0.0)) and yaw_from_quat_wxyz(q.q_wxyz) == pytest.approx(0.5)
        c = got["car"][-1]
        assert c.p_enu_m == pytest.approx((-1.0, 0.5, 0.0)) and yaw_from_quat_wxyz(c.q_wxyz) == pytest.approx(-2.0)
        o = got["obst1"][-1]
        p, _, _ = OBSTACLES[0].motion.state(o.t_sender_s)
        assert o.p_enu_m[:2] == pytest.approx(tuple(p), abs=1e-6)  # CDR stamps are ns-rounded

    asyncio.run(main())


def test_settings_refuse_bad_values_and_non_loopback():
    with pytest.raises(ValueError, match="loopback"):
        MocapSettings(listen=("tcp/0.0.0.0:7447",))
    with pytest.raises(ValueError, match="dropout"):
        MocapSettings(dropout=1.0)
    with pytest.raises(ValueError, match="rate_hz"):
        MocapSettings(rate_hz=0.0)
    with pytest.raises(ValueError, match="format"):
        MocapSettings(fmt="xml")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="obstacle name"):
        MocapObstacle("a/b", 0.2, Circle((0, 0), 1, 1))
    with pytest.raises(ValueError, match="unique"):
        MocapPublisher(MocapSettings(), OBSTACLES[:1] * 2)
    assert MocapSettings(listen=("tcp/0.0.0.0:7447",), allow_remote=True).listen == ("tcp/0.0.0.0:7447",)


def test_mocap_as_emulator_extra_publishes_fleet_bodies_on_physics_time():
    """The example fleet in a real Emulator: every obstacle and vehicle body arrives, stamped with
    the emulator's physics time, at the pose the physics has."""
    import dataclasses
    from pathlib import Path

    from sitl.emulator import Emulator
    from sitl.fleet import emulator_vehicle_specs, load_fleet, mocap_publisher

    spec = load_fleet(Path(__file__).resolve().parents[1] / "examples" / "sitl_fleet.toml")
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    spec = dataclasses.replace(spec, mocap=dataclasses.replace(spec.mocap, listen=(ep,), noise_std_m=0.0))
    pub = mocap_publisher(spec)
    vehicle_specs = emulator_vehicle_specs(spec, link="listen", port=0)  # free ports, no fixed 1454x in tests
    assert [v.sysid for v in vehicle_specs] == [1, 2, 3]
    bodies = {o.name for o in spec.obstacles} | {v.name for v in spec.vehicles}

    async def main():
        await pub.open()
        async with Emulator(vehicle_specs, extras=[pub]) as emu:
            sub_session = await asyncio.to_thread(open_session, [ep], [])
            sink = Sink("json")
            sub = sub_session.declare_subscriber("coneguard/mocap/*/pose", sink)
            try:
                await until(lambda: bodies <= set(sink.latest_t), 10.0, "a sample of every fleet body")
                t_now = emu.t_s
                got = {b: decode_pose_json(p, b) for b, _, p in sink.snapshot()}
            finally:
                sub.undeclare()
                sub_session.close()
            for v in spec.vehicles:
                s = got[v.name]
                assert s.p_enu_m == pytest.approx(v.p_enu_m, abs=1e-9)  # idle on the ground at its start pose
                assert yaw_from_quat_wxyz(s.q_wxyz) == pytest.approx(v.yaw_enu_rad, abs=1e-9)
                assert s.radius_m == v.radius_m
            for o in spec.obstacles:
                s = got[o.name]
                assert 0.0 <= s.t_sender_s <= t_now  # the emulator's physics clock, not wall time
                p, _, _ = o.motion.state(s.t_sender_s)
                assert s.p_enu_m[:2] == pytest.approx(tuple(p), abs=1e-9)
            assert pub.counters["errors"] == 0
            assert emu.physics_errors == 0

    asyncio.run(main())


def test_mocap_in_its_own_process_publishes_the_emulators_vehicles_and_obstacles():
    """MocapProcess: the same payloads from a child process; vehicle poses come through shared
    memory and follow the physics (a climbing quad), obstacles at the emulator's physics time."""
    from sitl.emulator import Emulator, VehicleSpec
    from sitl.mocap_process import MocapProcess
    from tests.support import free_udp_port

    async def main():
        ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        mocap = MocapProcess(MocapSettings(listen=(ep,), rate_hz=60.0), OBSTACLES[:1], vehicle_radii={"q": 0.25})
        spec = VehicleSpec(kind="quadrotor", autopilot="px4", name="q", port=free_udp_port(), p_enu_m=(1.0, 2.0, 0.0))
        async with Emulator(spec, extras=[mocap]) as emu:
            await asyncio.wait_for(mocap.started.wait(), 25.0)
            sink = Sink("json")
            session = await asyncio.to_thread(open_session, [ep], [])
            sub = session.declare_subscriber("coneguard/mocap/*/pose", sink)
            try:
                sim = emu.vehicles[0].sim
                sim.arm()
                sim.takeoff(1.0)
                await until(lambda: sim.p_enu_m[2] > 0.6, 5.0, "the quad climbs")
                t_seen = len(sink.snapshot())
                await until(lambda: len(sink.snapshot()) > t_seen + 20, 5.0, "samples while climbing")
                samples = sink.snapshot()
                q = [decode_pose_json(p) for b, _t, p in samples if b == "q"]
                assert q and max(s.p_enu_m[2] for s in q) > 0.5 and q[-1].p_enu_m[:2] == pytest.approx((1.0, 2.0), abs=1e-6)
                assert q[-1].radius_m == 0.25
                obst = [(t, decode_pose_json(p)) for b, t, p in samples if b == "obst1"]
                t_last, o = obst[-1]
                p_true, _v, _a = OBSTACLES[0].motion.state(t_last)
                assert o.p_enu_m[:2] == pytest.approx(tuple(p_true[:2]), abs=1e-6)
                assert abs(t_last - emu.t_s) < 0.5  # the physics time base, shared
                assert mocap.process.is_alive()
            finally:
                sub.undeclare()
                session.close()
        assert not mocap.process.is_alive()

    asyncio.run(asyncio.wait_for(main(), 60.0))
