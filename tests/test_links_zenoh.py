"""links.pose_codec and links.zenoh_feed: codecs, and real Zenoh sessions on loopback (scouting off)."""

from __future__ import annotations

import asyncio
import json
import math
import time

import pytest
import zenoh

from links.errors import LinkClosed, LinkConfigError, LinkTimeout, PayloadError
from links.pose_codec import (
    decode_pose,
    decode_pose_cdr,
    decode_pose_json,
    decode_state_json,
    encode_pose_cdr,
    encode_pose_json,
    encode_track_json,
)
from links.zenoh_feed import (
    DEFAULT_POSE_KEY,
    ROS_BRIDGE_POSE_KEY,
    PoseFeed,
    PosePublisher,
    StateFeed,
    StatePublisher,
    body_from_key,
    make_config,
    open_session,
)
from tests.support import WAIT_S, free_tcp_port, until


def ros_pose_stamped_cdr(t: float, p: tuple[float, float, float], q_xyzw=(0.0, 0.0, 0.0, 1.0), little_endian: bool = True) -> bytes:
    """A PoseStamped built and serialised directly with rosbags (independent of encode_pose_cdr)."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    sec = int(math.floor(t))
    msg = T["geometry_msgs/msg/PoseStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9))), frame_id="map"),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](x=q_xyzw[0], y=q_xyzw[1], z=q_xyzw[2], w=q_xyzw[3]),
        ),
    )
    return bytes(ts.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped", little_endian=little_endian))


# ---------------------------------------------------------------------------------------------
# codecs


def test_json_roundtrip_keeps_every_field():
    raw = encode_pose_json(12.5, [1.0, -2.0, 0.5], q_wxyz=[0.0, 0.0, 0.0, 1.5], radius_m=0.4)
    s = decode_pose_json(raw, "o1")
    assert (s.body, s.t_sender_s, s.p_enu_m, s.radius_m, s.fmt) == ("o1", 12.5, (1.0, -2.0, 0.5), 0.4, "json")
    assert s.q_wxyz == pytest.approx((0.0, 0.0, 0.0, 1.0))  # normalised


def test_json_planar_position_gets_zero_z_and_optional_fields_absent():
    s = decode_pose(b'{"t": 1, "p_enu_m": [3, 4]}')
    assert s.p_enu_m == (3.0, 4.0, 0.0) and s.q_wxyz is None and s.radius_m is None


def test_cdr_from_rosbags_decodes_in_both_byte_orders():
    for le in (True, False):
        raw = ros_pose_stamped_cdr(100.25, (1.5, 2.5, -0.5), q_xyzw=(0.0, 0.0, math.sin(0.3), math.cos(0.3)), little_endian=le)
        assert raw[:2] == (b"\x00\x01" if le else b"\x00\x00")
        s = decode_pose(raw, "obst1")
        assert s.fmt == "cdr" and s.body == "obst1"
        assert s.t_sender_s == pytest.approx(100.25, abs=1e-9)
        assert s.p_enu_m == (1.5, 2.5, -0.5)
        assert s.q_wxyz == pytest.approx((math.cos(0.3), 0.0, 0.0, math.sin(0.3)))


def test_encode_pose_cdr_is_what_rosbags_produces():
    ours = encode_pose_cdr(7.5, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0, 0.0), frame_id="map")
    assert ours == ros_pose_stamped_cdr(7.5, (1.0, 2.0, 3.0))


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", "empty"),
        (b"\xff\xfe{", "unknown_format"),
        (b'{"t": 1, "p_enu_m": [1, 2, 3]', "bad_json"),
        (b"{\"t\": 1, \"p_enu_m\": [1, 2, \xc3]}", "not_utf8"),
        (b"[1, 2, 3]", "not_object"),
        (b'{"p_enu_m": [1, 2, 3]}', "missing_field"),
        (b'{"t": 1}', "missing_field"),
        (b'{"t": 1, "p_enu_m": [1, 2, 3, 4]}', "wrong_shape"),
        (b'{"t": 1, "p_enu_m": [1]}', "wrong_shape"),
        (b'{"t": 1, "p_enu_m": "1,2,3"}', "wrong_type"),
        (b'{"t": 1, "p_enu_m": [1, true, 3]}', "wrong_type"),
        (b'{"t": "now", "p_enu_m": [1, 2, 3]}', "wrong_type"),
        (b'{"t": 1, "p_enu_m": [1, NaN, 3]}', "non_finite"),
        (b'{"t": Infinity, "p_enu_m": [1, 2, 3]}', "non_finite"),
        (b'{"t": 1, "p_enu_m": [1, 2, 1e999]}', "non_finite"),
        (b'{"t": 1, "p_enu_m": [1, 2, 3], "q_wxyz": [0, 0, 0, 0]}', "out_of_range"),
        (b'{"t": 1, "p_enu_m": [1, 2, 3], "q_wxyz": [1, 0, 0]}', "wrong_shape"),
        (b'{"t": 1, "p_enu_m": [1, 2, 3], "radius_m": -0.1}', "out_of_range"),
        (b"\x00\x01\x00\x00\x01\x00", "bad_cdr"),
    ],
)
def test_malformed_payloads_name_the_reason(payload: bytes, reason: str):
    with pytest.raises(PayloadError) as ei:
        decode_pose(payload, "o")
    assert ei.value.reason == reason


def test_cdr_nan_and_truncation_are_rejected():
    nan = ros_pose_stamped_cdr(1.0, (1.0, math.nan, 0.0))
    with pytest.raises(PayloadError) as ei:
        decode_pose_cdr(nan)
    assert ei.value.reason == "non_finite" and "position.y" in str(ei.value)
    good = ros_pose_stamped_cdr(1.0, (1.0, 2.0, 0.0))
    with pytest.raises(PayloadError) as ei:
        decode_pose_cdr(good[:40])
    assert ei.value.reason == "bad_cdr"


def test_encoders_refuse_what_decoders_would_drop():
    with pytest.raises(ValueError):
        encode_pose_json(1.0, [math.nan, 0.0, 0.0])
    with pytest.raises(ValueError):
        encode_pose_cdr(1.0, [0.0, math.inf, 0.0])
    with pytest.raises(ValueError):
        encode_track_json(1.0, [0, 0], [math.nan, 0], 0.3)


def test_body_from_key():
    assert body_from_key("coneguard/mocap/obst1/pose", DEFAULT_POSE_KEY) == "obst1"
    assert body_from_key("mocap/obst2/pose", ROS_BRIDGE_POSE_KEY) == "obst2"
    assert body_from_key("mocap/a/b/pose", "mocap/**/pose") == "a/b"
    assert body_from_key("other/x", DEFAULT_POSE_KEY) is None


def test_config_has_explicit_endpoints_and_no_multicast():
    def get(cfg, key):  # Config.get_json returns the JSON text
        return json.loads(cfg.get_json(key))

    cfg = make_config(["tcp/127.0.0.1:7000"])
    assert get(cfg, "scouting/multicast/enabled") is False
    assert get(cfg, "listen/endpoints") == []
    assert get(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7000"]
    assert get(make_config(), "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(make_config(multicast_scouting=True), "scouting/multicast/enabled") is True
    with pytest.raises(LinkConfigError, match="endpoint"):
        make_config(["127.0.0.1:7447"])
    with pytest.raises(LinkConfigError, match="mode"):
        make_config(mode="broker")


# ---------------------------------------------------------------------------------------------
# real sessions on loopback


@pytest.fixture(scope="module")
def sessions():
    port = free_tcp_port()
    pub = open_session(connect=[], listen=[f"tcp/127.0.0.1:{port}"])
    sub = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    yield pub, sub
    sub.close()
    pub.close()


async def publish_until(feed: PoseFeed, body: str, publish, timeout_s: float = WAIT_S):
    """Publish repeatedly until the feed delivers a sample of ``body`` (covers route set-up)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        publish()
        try:
            return await feed.wait_next(body, timeout_s=0.05)
        except LinkTimeout:
            continue
    raise AssertionError(f"no sample of {body} within {timeout_s} s")


def test_feed_receives_json_and_bridge_cdr_over_real_zenoh(sessions):
    pub_s, sub_s = sessions

    async def main():
        async with PoseFeed(sub_s, [DEFAULT_POSE_KEY, ROS_BRIDGE_POSE_KEY]) as feed:
            pj, pc = PosePublisher(pub_s), PosePublisher(pub_s, fmt="cdr")
            assert pc.key_for("obst2") == "mocap/obst2/pose"
            t_before = time.monotonic()
            s1 = await publish_until(feed, "obst1", lambda: pj.publish("obst1", 3.0, (1.0, 2.0, 0.0), radius_m=0.35))
            s2 = await publish_until(feed, "obst2", lambda: pc.put_raw("obst2", ros_pose_stamped_cdr(4.5, (5.0, 6.0, 1.0))))
            t_after = time.monotonic()
            assert (s1.fmt, s1.p_enu_m, s1.radius_m, s1.t_sender_s) == ("json", (1.0, 2.0, 0.0), 0.35, 3.0)
            assert (s2.fmt, s2.p_enu_m, s2.t_sender_s) == ("cdr", (5.0, 6.0, 1.0), 4.5)
            for s in (s1, s2):
                assert t_before <= s.t_recv_mono_s <= t_after
            assert set(feed.snapshot()) == {"obst1", "obst2"}
            assert feed.age_s("obst1") >= 0.0 and feed.age_s("nobody") == math.inf
            assert not feed.drops

    asyncio.run(main())


def test_malformed_and_nan_payloads_are_counted_and_dropped(sessions):
    pub_s, sub_s = sessions

    async def main():
        async with PoseFeed(sub_s, DEFAULT_POSE_KEY) as feed:
            pj = PosePublisher(pub_s, block=True)  # every payload counts: none may be dropped by a full queue
            await publish_until(feed, "m1", lambda: pj.publish("m1", 0.0, (0.0, 0.0, 0.0)))
            bad = [
                b"not json",
                b'{"t": 1, "p_enu_m": [NaN, 0, 0]}',
                b'{"t": 1, "p_enu_m": [1, 2, 3, 4]}',
                b"\x00\x01\x00\x00garbage",
                ros_pose_stamped_cdr(1.0, (math.inf, 0.0, 0.0)),
            ]
            for b in bad:
                pj.put_raw("m1", b)
            pj.publish("m1", 9.0, (9.0, 9.0, 0.0))  # the good one after the bad ones still arrives
            await until(lambda: feed.latest("m1").t_sender_s == 9.0, what="good sample after bad ones")
            assert feed.drops == {"bad_json": 1, "non_finite": 2, "wrong_shape": 1, "bad_cdr": 1}
            assert feed.latest("m1").p_enu_m == (9.0, 9.0, 0.0)

    asyncio.run(main())


def test_keep_latest_under_a_burst_while_the_loop_is_busy(sessions):
    """500 samples arrive while the loop is blocked: Zenoh's thread is never held up, the loop gets
    one wake-up, and the slot holds the newest sample."""
    pub_s, sub_s = sessions
    n = 500

    async def main():
        async with PoseFeed(sub_s, DEFAULT_POSE_KEY) as feed:
            pj = PosePublisher(pub_s)
            await publish_until(feed, "burst", lambda: pj.publish("burst", -1.0, (0.0, 0.0, 0.0)))
            base_acc, base_del = feed.counters["accepted"], feed.counters["delivered"]
            # Block the loop thread: publish the burst reliably and wait (polling, bounded) until
            # Zenoh's threads have ingested all of it. No loop iteration runs in between.
            for i in range(n):
                pub_s.put("coneguard/mocap/burst/pose", encode_pose_json(float(i), (float(i), 0.0, 0.0)),
                          congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + WAIT_S
            while feed.counters["accepted"] - base_acc < n:
                assert time.monotonic() < deadline, "Zenoh thread did not ingest the burst while the loop was busy"
                time.sleep(0.001)
            assert feed.latest("burst").t_sender_s == -1.0  # nothing reached the loop yet
            await until(lambda: feed.latest("burst").t_sender_s == n - 1, what="latest sample delivered")
            assert feed.counters["delivered"] - base_del == 1
            assert feed.counters["superseded"] >= n - 1
            assert feed.latest("burst").p_enu_m[0] == n - 1

    asyncio.run(main())


def test_wait_next_times_out_and_close_fails_waiters(sessions):
    _pub_s, sub_s = sessions

    async def main():
        feed = PoseFeed(sub_s, "coneguard/mocap/*/pose", bodies={"known"})
        feed.start()
        with pytest.raises(LinkTimeout, match="ghost"):
            await feed.wait_next("ghost", timeout_s=0.05)
        waiter = asyncio.ensure_future(feed.wait_next("known", timeout_s=5.0))
        await asyncio.sleep(0)
        feed.close()
        with pytest.raises(LinkClosed):
            await waiter
        with pytest.raises(LinkClosed):
            await feed.wait_next()

    asyncio.run(main())


def test_unconfigured_bodies_are_dropped(sessions):
    pub_s, sub_s = sessions

    async def main():
        async with PoseFeed(sub_s, DEFAULT_POSE_KEY, bodies={"only"}) as feed:
            pj = PosePublisher(pub_s)
            await publish_until(feed, "only", lambda: pj.publish("only", 1.0, (0, 0, 0)))
            # Each key has its own lazily declared publisher, so the stranger's route is set up on its
            # own schedule: keep putting until its first sample reaches (and is refused by) the feed.
            deadline = time.monotonic() + WAIT_S
            while feed.drops["bad_key"] == 0:
                assert time.monotonic() < deadline, "no sample of the stranger reached the feed"
                pj.publish("stranger", 1.0, (0, 0, 0))
                await asyncio.sleep(0.02)
            assert feed.counters["received"] > feed.counters["accepted"]
            assert "stranger" not in feed.snapshot()

    asyncio.run(main())


def test_tracks_and_vehicle_states_roundtrip(sessions):
    pub_s, sub_s = sessions

    async def main():
        tracks = StateFeed(sub_s, "coneguard/tracks/*")
        states = StateFeed(sub_s, "coneguard/vehicles/*/state")
        async with tracks, states:
            sp = StatePublisher(pub_s)
            deadline = time.monotonic() + WAIT_S
            while tracks.latest("o1") is None or states.latest("quad") is None:
                assert time.monotonic() < deadline
                sp.publish_track("o1", 2.0, (1.0, 2.0), (0.5, 0.0), 0.3, model="circle", extra={"omega_radps": 0.2})
                sp.publish_vehicle_state("quad", 2.0, (0.0, 1.0, 1.5), (0.1, 0.0, 0.0), 0.5, kind="quadrotor", armed=True)
                await asyncio.sleep(0.02)
            tr, t_recv = tracks.latest("o1")
            assert tr["model"] == "circle" and tr["v_enu_mps"] == [0.5, 0.0] and tr["omega_radps"] == 0.2
            assert t_recv <= time.monotonic()
            st, _ = states.latest("quad")
            assert st["kind"] == "quadrotor" and st["armed"] is True and st["yaw_enu_rad"] == 0.5
            # a plain session put takes its own route (no declared publisher): repeat until one arrives
            deadline = time.monotonic() + WAIT_S
            while tracks.drops["non_finite"] == 0:
                assert time.monotonic() < deadline, "NaN track dropped: not within the wait"
                pub_s.put("coneguard/tracks/o1", b'{"t": 1, "p_enu_m": [0, 0], "v_enu_mps": [NaN, 0]}')
                await asyncio.sleep(0.02)
            assert tracks.latest("o1")[0]["model"] == "circle"
            sp.close()

    asyncio.run(main())
    assert decode_state_json(encode_track_json(1.0, (0, 0), (1, 1), 0.2))["radius_m"] == 0.2
    with pytest.raises(PayloadError):
        decode_state_json(json.dumps({"t": 1, "p_enu_m": [0, 0]}).encode())


def test_encoders_name_the_non_finite_field():
    for args, field in (((1.0, (0.0, math.nan, 0.0)), "p_enu_m"), ((math.inf, (0.0, 0.0)), "t_s"),
                        ((1.0, (0.0, 0.0, 0.0), (math.nan, 0.0, 0.0, 1.0)), "q_wxyz")):
        with pytest.raises(ValueError, match=field):
            encode_pose_cdr(*args)
