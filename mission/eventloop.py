"""Which asyncio event loop the app runs on: uvloop where it is installed (``auto``), or the standard library's.

uvloop (libuv under the asyncio API) costs the app less CPU per vehicle-tick than the stdlib selector loop and
wakes its timers closer to their deadlines (bench.fleet, same-minute A/B); everything the app uses runs on it
unchanged: UDP sockets through ``add_reader`` (links.mavlink.transport), Zenoh's callbacks through
``call_soon_threadsafe``, the emulator and mocap children, ``add_signal_handler`` (mission.runctl), the MAVSDK
backend's gRPC channel. Its ``loop.time()`` has a resolution of 1 ms (libuv's); the app's clock is
``time.monotonic`` (mission.timing.MonotonicClock) either way.

Choices (``[app] event_loop``, ``--event-loop``): ``auto`` (default: uvloop if importable, else asyncio),
``uvloop`` (an error when it is not installed), ``asyncio`` (the stdlib loop, forced).
"""

from __future__ import annotations

import asyncio
from typing import Any, Callable, Coroutine, TypeVar

T = TypeVar("T")

EVENT_LOOPS = ("auto", "uvloop", "asyncio")


def loop_factory(choice: str = "auto") -> Callable[[], asyncio.AbstractEventLoop] | None:
    """The factory of the loop ``choice`` names (None: the stdlib default). ValueError for an unknown choice or
    ``uvloop`` when it is not installed."""
    if choice not in EVENT_LOOPS:
        raise ValueError(f"event loop {choice!r} unknown; choose one of {', '.join(EVENT_LOOPS)}")
    if choice == "asyncio":
        return None
    try:
        import uvloop
    except ImportError:
        if choice == "uvloop":
            raise ValueError("event loop 'uvloop' asked for, but uvloop is not installed (pip install uvloop; "
                             "or choose 'auto' / 'asyncio')") from None
        return None
    return uvloop.new_event_loop


def run(main: Coroutine[Any, Any, T], choice: str = "auto") -> T:
    """``asyncio.run(main)`` on the loop ``choice`` names."""
    with asyncio.Runner(loop_factory=loop_factory(choice)) as runner:
        return runner.run(main)

