"""The app's watchdogs as one pure state machine: inputs are ages (seconds), the output is what to do.

Conditions (the README's "Safety behaviour" summarises them for users):

* ``link_lost``: no HEARTBEAT from the vehicle for ``link_timeout_s``.
* ``telemetry_stale``: no position for ``telemetry_timeout_s``.
* ``track_stale``: an obstacle track that matters (last seen inside the sensing radius) is older than
  ``track_max_age_s``.
* ``track_untrusted``: an obstacle track that matters is untrusted: its samples keep failing the
  plausibility gate (control.obstacle_gate). Its estimate may be a lie, so it is handled like a stale one:
  brake, resume when the track is trusted again. Never dropped silently.
* ``qp_fallback``: the safety filter has been in its braking fallback for ``qp_fallback_hold_s``.

Actions, in increasing severity:

* ``track``: the controller's filtered input goes out;
* ``brake``: the adapter's brake setpoint (zero velocity) goes out, the autopilot stops with its own
  loops; the vehicle stays in OFFBOARD/GUIDED, tracking resumes when the condition clears;
* ``hold``: as brake, and the autopilot is asked for its own HOLD/BRAKE mode (the condition
  lasted ``hold_mode_after_s`` and our inputs cannot be trusted to come back);
* ``abort``: the mission of this vehicle ends (land / stop, disarm). A lost link, and a telemetry
  loss that lasted into ``hold``, latch into ``abort`` when they clear unless
  ``resume_after_link_loss`` allows resuming; a short telemetry gap (braked, never held) resumes.

The monitor never reads a clock: :meth:`FailsafeMonitor.update` gets ``now`` from the caller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Literal, Mapping

Action = Literal["track", "brake", "hold", "abort"]

LINK_LOST = "link_lost"
TELEMETRY_STALE = "telemetry_stale"
TRACK_STALE = "track_stale"
TRACK_UNTRUSTED = "track_untrusted"
QP_FALLBACK = "qp_fallback"


@dataclass(frozen=True)
class FailsafeParams:
    """Thresholds of the watchdogs (seconds) and the resume policy."""

    telemetry_timeout_s: float = 0.25
    link_timeout_s: float = 2.0
    track_max_age_s: float = 0.5
    qp_fallback_hold_s: float = 1.0
    hold_mode_after_s: float = 1.0
    resume_after_link_loss: bool = False

    def __post_init__(self) -> None:
        for name in ("telemetry_timeout_s", "link_timeout_s", "track_max_age_s", "qp_fallback_hold_s",
                     "hold_mode_after_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"FailsafeParams.{name} must be finite and > 0, got {v!r}")


@dataclass(frozen=True)
class FailsafeStatus:
    """The monitor's verdict for one tick."""

    action: Action
    conditions: frozenset[str]
    since_s: float  # when the current non-track action started (NaN while tracking)
    latched_abort: bool = False
    reason: str = ""

    @property
    def label(self) -> str:
        """Short text for the log and the live view: '' while tracking, else 'action:cond+cond'."""
        if self.action == "track" and not self.conditions:
            return ""
        return f"{self.action}:{'+'.join(sorted(self.conditions))}" if self.conditions else self.action


#: the verdict of a tick with nothing active (immutable: one instance serves every tick)
_TRACKING = FailsafeStatus("track", frozenset(), math.nan)


@dataclass
class FailsafeMonitor:
    """Evaluates the watchdogs each tick (pure apart from its own small memory)."""

    params: FailsafeParams = field(default_factory=FailsafeParams)
    _since: dict[str, float] = field(default_factory=dict)
    _held: set[str] = field(default_factory=set)
    _fallback_since: float = math.nan
    _latched: str = ""
    counts: dict[str, int] = field(default_factory=dict)

    def update(
        self,
        now_s: float,
        *,
        heartbeat_age_s: float,
        position_age_s: float,
        track_ages_s: Mapping[str, float] | None = None,
        qp_fallback: bool = False,
        untrusted_tracks: Iterable[str] = (),
    ) -> FailsafeStatus:
        """One tick. ``track_ages_s``: local ages of the tracks that matter (last seen inside the sensing radius);
        ``untrusted_tracks``: those of them whose samples fail the plausibility gate."""
        p = self.params
        if (not self._since and not self._latched and not qp_fallback and not untrusted_tracks
                and heartbeat_age_s <= p.link_timeout_s and position_age_s <= p.telemetry_timeout_s
                and (not track_ages_s or all(age <= p.track_max_age_s for age in track_ages_s.values()))):
            # the usual tick: nothing was or is active (the full path below would return exactly this)
            self._fallback_since = math.nan
            return _TRACKING
        active: set[str] = set()
        if not heartbeat_age_s <= p.link_timeout_s:  # NaN / inf count as lost
            active.add(LINK_LOST)
        if not position_age_s <= p.telemetry_timeout_s:
            active.add(TELEMETRY_STALE)
        stale_bodies = sorted(b for b, age in (track_ages_s or {}).items() if not age <= p.track_max_age_s)
        if stale_bodies:
            active.add(TRACK_STALE)
        untrusted = sorted(set(untrusted_tracks))
        if untrusted:
            active.add(TRACK_UNTRUSTED)
        if qp_fallback:
            if math.isnan(self._fallback_since):
                self._fallback_since = now_s
            if now_s - self._fallback_since >= p.qp_fallback_hold_s:
                active.add(QP_FALLBACK)
        else:
            self._fallback_since = math.nan

        for c in active:
            if c not in self._since:
                self._since[c] = now_s
                self.counts[c] = self.counts.get(c, 0) + 1
        cleared = [c for c in self._since if c not in active]
        for c in cleared:
            lasting = c == LINK_LOST or c in self._held
            if lasting and not p.resume_after_link_loss and not self._latched:
                self._latched = c
            del self._since[c]
            self._held.discard(c)

        if self._latched:
            return FailsafeStatus("abort", frozenset(active), math.nan, True,
                                  f"{self._latched} cleared but resume_after_link_loss is false")
        if not active:
            return _TRACKING
        since = min(self._since[c] for c in active)
        action: Action = "brake"
        for c in (LINK_LOST, TELEMETRY_STALE):
            if c in active and now_s - self._since[c] >= p.hold_mode_after_s:
                action = "hold"
                self._held.add(c)
        reason = ", ".join(sorted(active))
        if stale_bodies:
            reason += f" ({', '.join(stale_bodies)})"
        if untrusted:
            reason += f" (untrusted: {', '.join(untrusted)})"
        return FailsafeStatus(action, frozenset(active), since, False, reason)
