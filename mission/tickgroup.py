"""Shared deadlines for the control loops of a few vehicles: one wake-up per period for the group.

Why: a vehicle whose control loop waits on its own timer costs the process a wake-up per vehicle-tick (on a
staggered schedule the process sleeps and wakes between every two ticks: a context switch, a cold cache, the
event loop's select and timer bookkeeping each time). A :class:`TickGroup` owns one
:class:`mission.timing.TickSchedule`; at each of its deadlines it calls its members' ticks as plain
functions, in the order they joined, so up to ``app.tick_group_size`` vehicles share one wake-up. The groups
of a mission stagger their deadlines over the period (mission.app), as single vehicles did before.

Each member's tick keeps its own timing: its start is read just before its tick, so its jitter (start - the
group's deadline) includes the ticks of the members before it, and its reference, state prediction and rover
integration use that real start (mission.tick). That is the price of the shared wake-up, and why groups
stay small: ``tick_group_size`` x the work of one tick is the worst extra lateness of the last member.

Members join when their vehicle starts streaming and leave when it is done. With no member left the group's
task ends; a later join starts it again on the same grid, without counting the idle deadlines as skipped.
A member's tick that raises is that member's failure (mission.sequencer reports it to its runner): the group
drops it and goes on with the others.
"""

from __future__ import annotations

import asyncio
import math
from typing import Callable

from mission.timing import CLOCK_EPS_S, Clock, Tick, TickSchedule

Member = Callable[[Tick], None]  # called with the group's tick; builds its own with member_tick


class TickGroup:
    """One deadline schedule (``rate_hz``, grid ``t0_s + phase_s + k / rate_hz``) for several members' ticks."""

    def __init__(self, clock: Clock, rate_hz: float, *, t0_s: float, phase_s: float = 0.0) -> None:
        self.clock = clock
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.t0_s = t0_s + phase_s
        self._members: list[Member] = []
        self._task: asyncio.Task[None] | None = None
        self.wakeups = 0  # deadlines at which at least one member ticked

    @property
    def members(self) -> int:
        return len(self._members)

    def join(self, member: Member) -> Callable[[], None]:
        """Add a member (its tick is called at every deadline from the next one on); returns its ``leave``."""
        self._members.append(member)
        if self._task is None or self._task.done():
            self._task = asyncio.ensure_future(self._run())

        def leave() -> None:
            if member in self._members:
                self._members.remove(member)
            if not self._members and self._task is not None and not self._task.done():
                self._task.cancel()  # nobody left: the task would only sleep until its next deadline

        return leave

    def _schedule(self) -> TickSchedule:
        """The group's schedule from the next grid deadline ahead (idle deadlines are not skipped ones)."""
        k0 = max(0, math.ceil((self.clock.now() - self.t0_s) / self.period_s - 1e-9))
        return TickSchedule(self.clock, self.rate_hz, t0_s=self.t0_s + k0 * self.period_s)

    async def _run(self) -> None:
        schedule = self._schedule()
        while self._members:
            group_tick = await schedule.next()
            members = list(self._members)
            if not members:
                break
            self.wakeups += 1
            for member in members:
                if member not in self._members:  # left during an earlier member's tick
                    continue
                try:
                    member(group_tick)
                except Exception:  # noqa: BLE001 - the member reports its own failure; the others go on ticking
                    if member in self._members:
                        self._members.remove(member)


def member_tick(group_tick: Tick, start_s: float, last_start_s: float, nominal_period_s: float) -> Tick:
    """A member's own tick from the group's: the group's index, deadline and skipped deadlines, the member's
    start (read just before its tick), its jitter against the group's deadline and its period since its own
    previous start (the nominal period at its first tick)."""
    if abs(start_s - group_tick.deadline_s) < CLOCK_EPS_S:
        start_s = group_tick.deadline_s
    period = start_s - last_start_s if math.isfinite(last_start_s) else nominal_period_s
    return Tick(group_tick.index, group_tick.deadline_s, start_s, start_s - group_tick.deadline_s, period,
                group_tick.skipped)
