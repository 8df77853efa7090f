"""The polled mocap feed (links.zenoh_feed.PoseFeed with ``poll_period_s``, what the mission app uses), over
real Zenoh on loopback: no Python runs on Zenoh's threads; the loop drains the ring channels itself."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from links.zenoh_feed import DEFAULT_POSE_KEY, PoseFeed, PosePublisher, open_session
from tests.support import free_tcp_port, until

WAIT_S = 10.0


@pytest.fixture()
def sessions():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub_s = open_session([], [ep])
    sub_s = open_session([ep], [])
    try:
        yield pub_s, sub_s
    finally:
        sub_s.close()
        pub_s.close()


async def first_sample(feed: PoseFeed, pub: PosePublisher, body: str) -> None:
    """Publish until the route is up and a sample of ``body`` reached the loop side."""
    deadline = time.monotonic() + WAIT_S
    while feed.latest(body) is None:
        assert time.monotonic() < deadline, f"no sample of {body}"
        pub.publish(body, -1.0, (0.0, 0.0, 0.0))
        await asyncio.sleep(0.02)


def test_a_burst_while_the_loop_is_blocked_is_taken_by_the_next_poll_newest_first(sessions) -> None:
    pub_s, sub_s = sessions
    n = 300

    async def main() -> None:
        delivered: list[float] = []
        threads: set[str] = set()

        def on_sample(s) -> None:
            threads.add(threading.current_thread().name)
            delivered.append(s.t_sender_s)

        async with PoseFeed(sub_s, DEFAULT_POSE_KEY, on_sample=on_sample, poll_period_s=0.005) as feed:
            pj = PosePublisher(pub_s, block=True)
            await first_sample(feed, pj, "burst")
            base = dict(feed.counters)
            # the loop is blocked: nothing is taken, whatever Zenoh's threads receive meanwhile
            for i in range(n):
                pj.publish("burst", float(i), (float(i), 0.0, 0.0))
            time.sleep(0.5)
            assert feed.counters["received"] == base.get("received", 0)
            assert feed.latest("burst").t_sender_s == -1.0
            t_before = time.monotonic()
            taken = feed.poll()  # one drain takes the whole burst and delivers the newest sample once
            assert taken >= n - 1
            assert feed.latest("burst").t_sender_s == n - 1
            assert feed.counters["superseded"] - base.get("superseded", 0) >= n - 2
            assert delivered[-1] == n - 1 and delivered.count(n - 1) == 1
            assert feed.latest("burst").t_recv_mono_s >= t_before  # stamped by the drain
            # the feed's own poll task delivers without anyone calling poll()
            pj.publish("burst", 1e3, (1.0, 0.0, 0.0))
            await until(lambda: feed.latest("burst").t_sender_s == 1e3, WAIT_S, "the poll task delivered")
        assert threads == {threading.current_thread().name}  # every delivery on the loop's thread

    asyncio.run(main())


def test_skipped_bodies_are_counted_not_decoded_and_the_others_still_validated(sessions) -> None:
    pub_s, sub_s = sessions

    async def main() -> None:
        async with PoseFeed(sub_s, DEFAULT_POSE_KEY, poll_period_s=0.005, skip_bodies=["own_vehicle"]) as feed:
            pj = PosePublisher(pub_s, block=True)
            await first_sample(feed, pj, "obstacle")
            for _ in range(5):
                pj.put_raw("own_vehicle", b"not even json")   # skipped before decoding: no drop counted
                pj.put_raw("obstacle", b"not json")            # a tracked body: validated, counted, dropped
                pj.publish("own_vehicle", 1.0, (1.0, 1.0, 0.0))
            pj.publish("obstacle", 5.0, (5.0, 0.0, 0.0))
            await until(lambda: feed.latest("obstacle").t_sender_s == 5.0, WAIT_S, "the good sample after the bad")
            await until(lambda: feed.counters["skipped"] >= 10, WAIT_S, "the skipped body counted")
            assert feed.latest("own_vehicle") is None
            assert feed.drops == {"bad_json": 5}

    asyncio.run(main())


def test_poll_period_must_be_positive(sessions) -> None:
    _pub_s, sub_s = sessions
    from links.errors import LinkConfigError

    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(LinkConfigError, match="poll_period_s"):
            PoseFeed(sub_s, DEFAULT_POSE_KEY, poll_period_s=bad)
