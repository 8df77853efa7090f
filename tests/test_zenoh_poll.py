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


def test_one_key_under_two_expressions_is_two_bodies_and_malformed_polled_payloads_are_counted(sessions) -> None:
    """The polled path remembers the body of each sample key per subscriber: the same key subscribed through a
    wildcard and as an explicit key (an obstacle's ``key``) stays two bodies, as body_from_key names them; a
    malformed payload is counted by reason and dropped, a canonical one and a spaced one decode alike."""
    pub_s, sub_s = sessions
    explicit = "coneguard/mocap/chair/pose"

    async def main() -> None:
        async with PoseFeed(sub_s, [DEFAULT_POSE_KEY, explicit], poll_period_s=0.005) as feed:
            pj = PosePublisher(pub_s, block=True)
            await first_sample(feed, pj, "chair")
            deadline = time.monotonic() + WAIT_S
            while feed.latest(explicit) is None:
                assert time.monotonic() < deadline
                pj.publish("chair", -1.0, (0.0, 0.0, 0.0))
                await asyncio.sleep(0.02)
            base = dict(feed.drops)
            pj.put_raw("chair", b'{"t": 1.5, "p_enu_m": [1.0, 2.0, 3.0]}')  # white space: the general decoder
            await until(lambda: feed.latest("chair").t_sender_s == 1.5, WAIT_S)
            pj.publish("chair", 2.5, (4.0, 5.0, 6.0), (1.0, 0.0, 0.0, 0.0), 0.3)  # canonical: the one-pass decoder
            await until(lambda: feed.latest("chair").t_sender_s == 2.5, WAIT_S)
            for s in (feed.latest("chair"), feed.latest(explicit)):
                assert s.p_enu_m == (4.0, 5.0, 6.0) and s.q_wxyz == (1.0, 0.0, 0.0, 0.0) and s.radius_m == 0.3
            pj.put_raw("chair", b'{"t":3.5,"p_enu_m":[1e999,2.0,3.0]}')  # canonical layout, infinite x
            pj.put_raw("chair", b'{"t":3.5,"p_enu_m":[1.0,2.0,3.0],"q_wxyz":[0.1,0.0,0.0,0.0]}')  # not a unit quat
            await until(lambda: feed.drops["non_finite"] - base.get("non_finite", 0) == 2
                        and feed.drops["out_of_range"] - base.get("out_of_range", 0) == 2, WAIT_S)
            assert feed.latest("chair").t_sender_s == 2.5  # nothing malformed reached the loop side

    asyncio.run(main())


def test_the_fallback_drain_wakes_the_loop_only_when_nobody_polled_for_a_period(sessions) -> None:
    """Virtual time (mission.timing.VirtualTimeLoop, the feed on the loop's clock): while a tick polls every 2 ms
    the 5 ms fallback never fires (no wake-up of its own); left alone, it drains every 5 ms, and a sample
    published meanwhile is delivered without anyone calling poll()."""
    from mission.timing import VirtualTimeLoop

    pub_s, sub_s = sessions
    loop = VirtualTimeLoop(start_s=100.0)
    period = 0.005

    async def main() -> None:
        drains: list[float] = []
        async with PoseFeed(sub_s, DEFAULT_POSE_KEY, poll_period_s=period, clock=loop.time) as feed:
            real_poll = feed.poll

            def counted_poll() -> int:
                drains.append(loop.time())
                return real_poll()

            feed.poll = counted_poll  # type: ignore[method-assign]  # the fallback calls self.poll
            for _ in range(500):  # 1 s of a 500 Hz tick
                feed.poll()
                await asyncio.sleep(0.002)
            assert feed.counters["fallback_drains"] == 0
            t_alone = loop.time()
            drains.clear()
            await asyncio.sleep(0.1)
            fired = feed.counters["fallback_drains"]
            assert 18 <= fired <= 21, fired  # every 5 ms (the first within 5 ms of the last poll)
            gaps = [b - a for a, b in zip([t_alone, *drains], drains)]
            assert max(gaps) <= period + 1e-9, gaps
            pj = PosePublisher(pub_s, block=True)
            deadline = time.monotonic() + WAIT_S
            while feed.latest("alone") is None:  # nobody calls poll(): the fallback delivers
                assert time.monotonic() < deadline, "the fallback drain never delivered"
                pj.publish("alone", 1.0, (1.0, 0.0, 0.0))
                await asyncio.sleep(0.005)
                time.sleep(0.005)  # virtual time jumps: give Zenoh's threads real time to route

    loop.run_until_complete(main())
    loop.close()
