"""Clocks, virtual time and the fixed-rate control schedule (injected everywhere a time is read or waited for).

Clocks: MonotonicClock (``time.monotonic``, the clock real links stamp telemetry with), LoopClock (the
running event loop's clock: the same in production, virtual on a VirtualTimeLoop), ManualClock (moves
only when told to; unit tests).

Virtual time (VirtualTimeLoop, run_virtual): an asyncio event loop whose clock jumps to the next timer
whenever nothing is ready to run, i.e. when every task waits. Every timer of the program becomes virtual
(sleeps, ``asyncio.wait_for`` timeouts, the tick schedule) without passing a clock to each, and a timer set
for t fires at exactly t (a float), so a tick due at k T runs at k T: the times `coneguard simulate` uses.
For in-process flights only (the perfect autopilot): real sockets and other threads would see virtual
time race past them.

The control tick runs on a monotonic *deadline* schedule: tick k is due at t0 + k T. Waking late
does not shift later deadlines (no drift); a tick that overruns a whole period skips the missed
deadlines instead of bursting to catch up (each skipped deadline is counted). The jitter of a tick
is its start time minus its deadline.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np


#: Two instants closer than this are one (asyncio's own clock resolution for time.monotonic).
CLOCK_EPS_S = 1e-9


class Clock(Protocol):
    """A monotonic clock that can be waited on."""

    def now(self) -> float: ...

    async def sleep_until(self, t_s: float) -> None: ...


class MonotonicClock:
    """``time.monotonic`` and ``asyncio.sleep`` (the loop's own clock is the same monotonic clock)."""

    @staticmethod
    def now() -> float:
        return time.monotonic()

    async def sleep_until(self, t_s: float) -> None:
        delay = t_s - time.monotonic()
        if delay > 0.0:
            await asyncio.sleep(delay)


class LoopClock:
    """The running event loop's clock (``loop.time()``); a wait ends at exactly its time (``call_at``).

    On the default loop this is ``time.monotonic``; on a :class:`VirtualTimeLoop` it is virtual.
    """

    @staticmethod
    def now() -> float:
        return asyncio.get_running_loop().time()

    async def sleep_until(self, t_s: float) -> None:
        loop = asyncio.get_running_loop()
        if t_s <= loop.time():
            return
        fut: asyncio.Future[None] = loop.create_future()
        handle = loop.call_at(t_s, _set_done, fut)
        try:
            await fut
        finally:
            handle.cancel()


def _set_done(fut: "asyncio.Future[None]") -> None:
    if not fut.done():
        fut.set_result(None)


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An event loop on virtual time: when no callback is ready and no I/O is pending, the clock jumps
    to the earliest timer (exactly its ``when``) instead of sleeping.

    Idle means what asyncio's own ``_run_once`` means by it: it asks the selector to wait because its
    ready queue is empty, so every task waits on a timer or on I/O; I/O is polled first (a non-blocking
    select) and served if any. With no timer left the loop waits for real I/O as usual. Relies on
    ``BaseEventLoop._scheduled`` (the timer heap) and ``_selector`` (tests/test_virtual_time.py checks it).
    """

    def __init__(self, start_s: float = 0.0) -> None:
        super().__init__()
        self._vnow = float(start_s)
        self._real_select = self._selector.select
        self._selector.select = self._select  # type: ignore[method-assign]
        self.jumps = 0
        self._holds = 0  # real work in progress outside the loop (hold_time)

    def time(self) -> float:
        return self._vnow

    def stall(self, dt_s: float) -> None:
        """The loop was busy for dt_s (a slow callback, another process on the core): its clock moves on and
        every timer due meanwhile fires late (for tests of late and skipped ticks)."""
        self._vnow += float(dt_s)

    def hold_time(self) -> Callable[[], None]:
        """Real work outside the loop has begun (mission.runctl.run_off_loop: a file closed by a worker thread):
        until the returned release is called (on the loop's thread), an idle loop waits for real I/O instead of
        moving its clock on, so the work takes no virtual time. Without it, virtual time would run through
        seconds of the other vehicles' flight while the worker needs real milliseconds, and what happened first
        would depend on the machine's load. The release may be called more than once."""
        self._holds += 1
        released = False

        def release() -> None:
            nonlocal released
            if not released:
                released = True
                self._holds -= 1

        return release

    def _select(self, timeout: float | None = None) -> list:
        events = self._real_select(0)
        if events or timeout == 0:
            return events
        if timeout is None or self._holds:  # nothing scheduled at all, or real work pending: only I/O or another
            return self._real_select(None)  # thread (its call_soon_threadsafe) can wake us
        timers = self._scheduled  # asyncio's timer heap, earliest first
        if timers:
            when = timers[0]._when
            if when > self._vnow:
                self._vnow = when
                self.jumps += 1
        return []


def run_virtual(main: Any, *, start_s: float = 0.0) -> Any:
    """``asyncio.run`` on a :class:`VirtualTimeLoop` (a coroutine in, its result out)."""
    loop = VirtualTimeLoop(start_s)
    try:
        asyncio.set_event_loop(loop)
        return loop.run_until_complete(main)
    finally:
        try:
            loop.run_until_complete(loop.shutdown_asyncgens())
        finally:
            asyncio.set_event_loop(None)
            loop.close()


class ManualClock:
    """A clock that moves only when told to (:meth:`advance`); waiters wake when their time comes.

    For tests of schedules and watchdogs without real time passing.
    """

    def __init__(self, t0_s: float = 0.0) -> None:
        self._t = t0_s
        self._waiters: list[tuple[float, asyncio.Future[None]]] = []

    def now(self) -> float:
        return self._t

    async def sleep_until(self, t_s: float) -> None:
        if t_s <= self._t:
            await asyncio.sleep(0)
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._waiters.append((t_s, fut))
        await fut

    def advance(self, dt_s: float) -> None:
        """Move time forward and release every waiter whose time has come."""
        self._t += dt_s
        ready = [w for w in self._waiters if w[0] <= self._t]
        self._waiters = [w for w in self._waiters if w[0] > self._t]
        for _, fut in ready:
            if not fut.done():
                fut.set_result(None)


@dataclass(frozen=True, slots=True)
class Tick:
    """One control tick: its index, deadline, actual start, jitter (start - deadline) and period."""

    index: int
    deadline_s: float
    start_s: float
    jitter_s: float
    period_s: float
    skipped: int  # deadlines missed just before this tick


class TickSchedule:
    """Fixed-rate deadlines t0 + k / rate_hz on an injected clock.

    ``phase_s`` offsets t0 (several vehicles in one process stagger their ticks so they do not all
    compete for the loop at the same instant).
    """

    def __init__(self, clock: Clock, rate_hz: float, *, t0_s: float | None = None, phase_s: float = 0.0) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"control rate must be a positive number of Hz, got {rate_hz!r}")
        self.clock = clock
        self.period_s = 1.0 / rate_hz
        self.t0_s = (clock.now() if t0_s is None else t0_s) + phase_s
        self._k = 0
        self._last_start = math.nan

    async def next(self) -> Tick:
        """Wait for the next deadline and return the tick."""
        deadline = self.t0_s + self._k * self.period_s
        now = self.clock.now()
        skipped = 0
        if now > deadline + self.period_s:
            # overran by more than a period: jump to the next deadline still ahead
            k_new = math.ceil((now - self.t0_s) / self.period_s)
            skipped = k_new - self._k
            self._k = k_new
            deadline = self.t0_s + self._k * self.period_s
        await self.clock.sleep_until(deadline)
        # asyncio fires a timer up to its clock resolution early (and a float sum of periods lands an ulp off
        # the grid): a tick that wakes within CLOCK_EPS_S of its deadline starts at its deadline
        start = self.clock.now()
        if abs(start - deadline) < CLOCK_EPS_S:
            start = deadline
        period = start - self._last_start if math.isfinite(self._last_start) else self.period_s
        self._last_start = start
        tick = Tick(self._k, deadline, start, start - deadline, period, skipped)
        self._k += 1
        return tick


class RunningStats:
    """Bounded sample keeper for percentiles (keeps the last ``maxlen`` values; O(1) append)."""

    def __init__(self, maxlen: int = 200_000) -> None:
        self._buf = np.empty(maxlen)
        self._n = 0  # values added so far (the buffer keeps the last maxlen)

    def add(self, value: float) -> None:
        self._buf[self._n % self._buf.size] = value
        self._n += 1

    def values(self) -> np.ndarray:
        n = min(self._n, self._buf.size)
        return self._buf[:n].copy()

    def percentiles(self, qs: tuple[float, ...] = (50.0, 99.0)) -> tuple[float, ...]:
        v = self.values()
        if v.size == 0:
            return tuple(math.nan for _ in qs)
        return tuple(float(x) for x in np.percentile(v, qs))

    def max(self) -> float:
        v = self.values()
        return float(v.max()) if v.size else math.nan
