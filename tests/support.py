"""What test files share: waiting on a condition with a timeout, and free loopback ports.

Tests never sleep to synchronise: they poll a condition (cheaply, a few ms apart) up to a timeout,
and fail naming what did not happen.

Ports are picked at run time, free when picked, and never the same in two pytest-xdist workers: each
test process hands out ports from a block of its own below the kernel's ephemeral range (so no ``bind 0``
or outgoing connection anywhere can be given one of them between the pick and the bind), in turn, each
checked free by binding it. Ports the processes under test pick themselves (``port=0``, bound and kept)
come from the ephemeral range and so never meet these.
"""

from __future__ import annotations

import asyncio
import itertools
import os
import socket
import time
from typing import Callable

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


#: Test ports live in [PORT_BASE, PORT_BASE + PORT_BLOCKS * PORT_BLOCK): below Linux's default ephemeral
#: range (32768-60999, /proc/sys/net/ipv4/ip_local_port_range), which bind 0 and connect draw from.
PORT_BASE = 20000
PORT_BLOCK = 500
PORT_BLOCKS = 24


def _port_block() -> int:
    """This process's block: the xdist worker's number (gw0, gw1, ...), the last block outside xdist."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    if worker.startswith("gw") and worker[2:].isdigit():
        return int(worker[2:]) % (PORT_BLOCKS - 1)
    return PORT_BLOCKS - 1


_next_port = itertools.cycle(range(PORT_BASE + _port_block() * PORT_BLOCK,
                                   PORT_BASE + (_port_block() + 1) * PORT_BLOCK))


def _free_port(sock_type: int) -> int:
    """The next port of this process's block that binds on 127.0.0.1 now (then released for the caller)."""
    for _ in range(PORT_BLOCK):
        port = next(_next_port)
        with socket.socket(socket.AF_INET, sock_type) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue  # in use (or in TIME_WAIT): the next one
        return port
    raise RuntimeError(f"no free loopback port in this test process's block of {PORT_BLOCK}")


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1, free now and handed to no other test process."""
    return _free_port(socket.SOCK_DGRAM)


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1, free now and handed to no other test process (Zenoh listen endpoints)."""
    return _free_port(socket.SOCK_STREAM)
