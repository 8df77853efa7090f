"""A polled mocap feed subscribed to the tracked bodies only (links.zenoh_feed.PoseFeed ``only_bodies``, what the
mission app uses when the fleet's own bodies are no obstacle): real Zenoh on loopback filters the others before
any Python runs; the tracked bodies are still validated (a malformed payload counted and dropped)."""

from __future__ import annotations

import asyncio
import time

from links.zenoh_feed import DEFAULT_POSE_KEY, PoseFeed, PosePublisher, expand_key, open_session
from tests.support import free_tcp_port, until

WAIT_S = 10.0


def test_a_whole_segment_wildcard_is_expanded_per_body_and_anything_else_kept() -> None:
    assert expand_key("coneguard/mocap/*/pose", ["a", "b", "a"]) == ["coneguard/mocap/a/pose", "coneguard/mocap/b/pose"]
    assert expand_key("coneguard/mocap/*/pose", None) == ["coneguard/mocap/*/pose"]
    assert expand_key("mocap/**", ["a"]) == ["mocap/**"]
    assert expand_key("mocap/x*/pose", ["a"]) == ["mocap/x*/pose"]
    assert expand_key("mocap/*/pose", ["a/b"]) == ["mocap/*/pose"]  # not one segment: the wildcard stays
    assert expand_key("mocap/obst1/pose", ["a"]) == ["mocap/obst1/pose"]


def test_only_the_tracked_bodies_reach_the_loop() -> None:
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub_s, sub_s = open_session([], [ep]), open_session([ep], [])

    async def main() -> None:
        async with PoseFeed(sub_s, DEFAULT_POSE_KEY, poll_period_s=0.005, only_bodies=["obstacle"]) as feed:
            pj = PosePublisher(pub_s, block=True)
            deadline = time.monotonic() + WAIT_S
            while feed.latest("obstacle") is None:
                assert time.monotonic() < deadline, "no sample of the obstacle"
                pj.publish("obstacle", -1.0, (0.0, 0.0, 0.0))
                await asyncio.sleep(0.02)
            for _ in range(5):
                pj.put_raw("own_vehicle", b"not even json")  # not subscribed: never seen
                pj.publish("own_vehicle", 1.0, (1.0, 1.0, 0.0))
                pj.put_raw("obstacle", b"not json")           # tracked: validated, counted, dropped
            pj.publish("obstacle", 5.0, (5.0, 0.0, 0.0))
            await until(lambda: feed.latest("obstacle").t_sender_s == 5.0, WAIT_S, "the good sample after the bad")
            assert feed.latest("own_vehicle") is None and feed.counters["skipped"] == 0
            assert feed.drops == {"bad_json": 5}

    try:
        asyncio.run(main())
    finally:
        sub_s.close()
        pub_s.close()
