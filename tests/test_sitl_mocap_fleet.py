"""The mocap at fleet scale (53 bodies: 3 obstacles + 50 vehicles) over real Zenoh on loopback: every
frame reaches a subscriber whole, with a stamp newer than the last; the frame codec is the JSON contract
byte for byte."""

from __future__ import annotations

import asyncio
import json
import math
import threading
from collections import defaultdict

import numpy as np
import pytest

from links.pose_codec import encode_pose_json, encode_pose_json_frame
from links.zenoh_feed import open_session
from sitl.mocap import (
    MocapObstacle,
    MocapPublisher,
    MocapSettings,
    quat_wxyz_from_euler_flu_enu,
    quat_wxyz_from_euler_flu_enu_rows,
)
from sim.scripted import Circle
from sitl.vehicle import SimVehicle, SimVehicleParams, step_batch
from tests.support import free_tcp_port, until

pytestmark = pytest.mark.realtime

N_VEHICLES = 50
OBSTACLES = tuple(MocapObstacle(f"obst{i}", 0.2, Circle((0.0, 0.0), 1.0 + i, 0.3)) for i in range(3))
KINDS = ("quadrotor", "ackermann", "diffdrive")


class StampSink:
    """Zenoh callback: every sample's (body, stamp), in arrival order (runs on Zenoh's thread)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: list[tuple[str, float]] = []

    def __call__(self, sample) -> None:
        body = str(sample.key_expr).split("/")[-2]
        t = json.loads(sample.payload.to_bytes())["t"]
        with self.lock:
            self.samples.append((body, t))

    def snapshot(self) -> list[tuple[str, float]]:
        with self.lock:
            return list(self.samples)

    def newest(self) -> dict[str, float]:
        """The newest stamp received per body."""
        out: dict[str, float] = {}
        for body, t in self.snapshot():
            out[body] = max(out.get(body, -math.inf), t)
        return out

    def stamps_by_body(self, t0: float, t1: float) -> dict[str, list[float]]:
        out: dict[str, list[float]] = defaultdict(list)
        for body, t in self.snapshot():
            if t0 < t <= t1:
                out[body].append(t)
        return out


def assert_whole_frames(by_body: dict[str, list[float]], bodies: list[str]) -> list[float]:
    """Every body has the same stamps, each once and in increasing order: no sample lost, no body missing
    from a frame, no repeated stamp (a client's obstacle gate would drop it as a duplicate)."""
    assert sorted(by_body) == sorted(bodies)
    ref = by_body[bodies[0]]
    for body in bodies:
        got = by_body[body]
        assert all(b > a for a, b in zip(got, got[1:])), (body, "repeated or out-of-order stamps")
        assert got == ref, (body, len(got), len(ref), sorted(set(ref) - set(got))[:5])
    return ref


def test_frame_codec_is_the_json_contract_byte_for_byte():
    rng = np.random.default_rng(7)
    specials = [0.0, -0.0, 1.0, 0.1, 1e16, 1e22, 1e300, -1e-300, 5e-324, 123456789.0]
    poses = []
    for k in range(600):
        vals = [float(v) for v in rng.normal(0.0, 10.0 ** int(rng.integers(-3, 4)), 8)]
        vals[int(rng.integers(0, 8))] = specials[k % len(specials)]
        p = vals[0:3] if k % 5 else vals[0:2]
        poses.append((p, vals[3:7] if k % 3 else None, abs(vals[7]) if k % 4 else None))
    for t in (0.0, 1234.56789, 1e-9):
        assert encode_pose_json_frame(t, poses) == [encode_pose_json(t, p, q, r) for p, q, r in poses]
    # where encode_pose_json raises, the frame has None for that pose and the others still encode
    bad = [((1.0, math.nan, 0.0), None, None), ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), None),
           ((0.0, 0.0, 0.0), None, math.inf), ((0.0, 0.0, 0.0, 0.0), None, None), ((1, 2, 3), (1, 0, 0, 0), 0.2)]
    for p, q, r in bad[:4]:
        with pytest.raises(ValueError):
            encode_pose_json(1.0, p, q, r)
    assert encode_pose_json_frame(1.0, bad) == [None] * 4 + [encode_pose_json(1.0, (1, 2, 3), (1, 0, 0, 0), 0.2)]
    assert encode_pose_json_frame(math.nan, bad[4:]) == [None]


def test_vehicle_quaternions_of_a_frame_are_the_per_body_ones():
    rpy = np.random.default_rng(3).uniform(-math.pi, math.pi, (200, 3))
    rows = quat_wxyz_from_euler_flu_enu_rows(rpy)
    for (r, p, y), q in zip(rpy, rows):
        assert q == pytest.approx(quat_wxyz_from_euler_flu_enu(r, p, y), abs=1e-15)


def _fleet_sims() -> list[tuple[str, SimVehicle, float]]:
    sims = []
    for i in range(N_VEHICLES):
        sim = SimVehicle(SimVehicleParams(KINDS[i % 3]), p_enu_m=(float(i), 0.0, 0.0))  # type: ignore[arg-type]
        sims.append((f"v{i}", sim, 0.3))
    return sims


def test_every_frame_of_a_53_body_mocap_reaches_a_subscriber_whole():
    """One Zenoh put per body, the puts of a frame flushed together: over ~1.25 s at 120 Hz every body's
    sample of every frame arrives (one express put per body overran Zenoh's two transmit batches and lost
    some with Drop congestion control: 91-97 % delivered)."""
    async def main():
        ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        fleet = _fleet_sims()
        pub = MocapPublisher(MocapSettings(listen=(ep,), rate_hz=120.0), OBSTACLES, vehicles=fleet)
        bodies = [o.name for o in OBSTACLES] + [name for name, _sim, _r in fleet]
        sims = [sim for _name, sim, _r in fleet]

        async def physics() -> None:  # the vehicles' time is the sender clock: it moves at 200 Hz
            while True:
                step_batch(sims, 0.005)
                await asyncio.sleep(0.005)

        await pub.open()  # listening before the subscriber connects
        stepping = asyncio.create_task(physics())
        task = asyncio.create_task(pub.run())
        session = await asyncio.to_thread(open_session, [ep], [])
        sink = StampSink()
        sub = session.declare_subscriber("coneguard/mocap/*/pose", sink)
        try:
            await until(lambda: {b for b, _ in sink.snapshot()} >= set(bodies), 10.0, "a sample of every body")
            k0, t0 = pub.counters["ticks"], pub.last_t_s
            await until(lambda: pub.counters["ticks"] >= k0 + 150, 10.0, "150 frames")
            k1, t1 = pub.counters["ticks"], pub.last_t_s
            await until(lambda: all(t > t1 for _b, t in sink.snapshot()[-len(bodies):]), 10.0, "a frame past the window")
            stamps = assert_whole_frames(sink.stamps_by_body(t0, t1), bodies)
            assert len(stamps) == k1 - k0  # every frame published in the window, each with every body
            assert stamps == sorted(set(stamps))
            assert pub.counters["errors"] == 0 and pub.counters["dropped"] == 0
        finally:
            sub.undeclare()
            session.close()
            for t in (task, stepping):
                t.cancel()
                with pytest.raises(asyncio.CancelledError):
                    await t

    asyncio.run(asyncio.wait_for(main(), 60.0))


def test_mocap_process_publishes_every_body_of_a_50_vehicle_fleet_with_a_new_stamp_per_frame():
    """MocapProcess beside a real Emulator of 50 moving vehicles: each frame has every body, a physics
    stamp newer than the frame before (the child skips a frame rather than repeat a snapshot the
    physics has not moved since: a repeated stamp is dropped by a client as a duplicate), and the
    subscriber gets every frame the child published between two of its counter readings."""
    from sitl.emulator import Emulator, VehicleSpec
    from sitl.mocap_process import MocapProcess

    async def main():
        ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        mocap = MocapProcess(MocapSettings(listen=(ep,), rate_hz=120.0), OBSTACLES)
        specs = [VehicleSpec(kind=KINDS[i % 3], autopilot="px4", instance=i, system_id=i + 1, name=f"v{i}",
                             link="listen", port=0) for i in range(N_VEHICLES)]
        bodies = [o.name for o in OBSTACLES] + [s.name for s in specs]
        async with Emulator(specs, extras=[mocap]) as emu:
            await asyncio.wait_for(mocap.started.wait(), 25.0)
            for v in emu.vehicles:
                v.sim.arm()
                if v.sim.kind == "quadrotor":
                    v.sim.takeoff(1.0)
                else:
                    v.sim.set_body_velocity_target(0.3, 0.0, 0.0, 0.3)
            session = await asyncio.to_thread(open_session, [ep], [])
            sink = StampSink()
            sub = session.declare_subscriber("coneguard/mocap/*/pose", sink)
            try:
                await until(lambda: {b for b, _ in sink.snapshot()} >= set(bodies), 10.0, "a sample of every body")
                await asyncio.sleep(0.1)
                c0 = mocap.publisher_counters()
                # a window of frames, not of wall time: on a starved machine the physics (and so the frames) slows
                await until(lambda: mocap.publisher_counters()["ticks"] >= c0["ticks"] + 150, 30.0, "150 frames")
                c1 = mocap.publisher_counters()
                # the window is the publisher's own: the frames it published after c0's and up to c1's last stamp
                # (a subscriber's newest stamp would lag behind on a starved machine, and shorten the window)
                t0, t1 = c0["last_stamp_us"] * 1e-6, c1["last_stamp_us"] * 1e-6
                # every body's sample of the window's last frame (a frame is one put per body: its first sample
                # can arrive while the others are still in flight, and a body then looked one frame short)
                await until(lambda: min(sink.newest().get(b, -math.inf) for b in bodies) >= t1 - 1e-6, 10.0,
                            "the window's last frame from every body")
                stamps = assert_whole_frames(sink.stamps_by_body(t0 + 1e-6, t1 + 1e-6), bodies)
                published = c1["ticks"] - c0["ticks"]  # frames published (a skipped stale one is no tick)
                # counters and stamp are one shared-memory snapshot each; a read can tear by one frame
                assert abs(len(stamps) - published) <= 1, (len(stamps), published, c0, c1)
                assert c1["errors"] == 0 and c1["sent"] > c0["sent"]
                assert mocap.process.is_alive()
            finally:
                sub.undeclare()
                session.close()
        assert not mocap.process.is_alive()

    asyncio.run(asyncio.wait_for(main(), 90.0))
