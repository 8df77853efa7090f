"""What test files share: waiting on a condition with a timeout, and free loopback ports.

Tests never sleep to synchronise: they poll a condition (cheaply, a few ms apart) up to a timeout,
and fail naming what did not happen. Ports are picked at run time (bind 0, read back), since test
files run in parallel with each other and with other test sessions.
"""

from __future__ import annotations

import asyncio
import socket
import time
from typing import Callable

from sitl.endpoint import free_loopback_port

#: Default wait for a condition on loopback (s): generous for a loaded 2-core machine.
WAIT_S = 5.0


async def until(cond: Callable[[], bool], timeout_s: float = WAIT_S, what: str = "condition",
                period_s: float = 0.005) -> float:
    """Poll ``cond`` every ``period_s`` until it is true; returns the monotonic time it was seen true.

    Raises AssertionError naming ``what`` after ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s} s")
        await asyncio.sleep(period_s)
    return time.monotonic()


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    return free_loopback_port(socket.SOCK_DGRAM)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (Zenoh listen endpoints)."""
    return free_loopback_port(socket.SOCK_STREAM)
