"""Autopilot supervision: does the autopilot still follow the app? One pure state machine per vehicle.

Real autopilots take control away: a pilot flips the RC mode switch, a failsafe fires (offboard loss, battery,
the autopilot's own geofence), a kill switch disarms. The app must notice, stop steering a vehicle that no longer
obeys, and never take control back on its own (the operator wins: both PX4 and ArduPilot obey a GCS request for
OFFBOARD/GUIDED even while the pilot holds the mode switch, so the app must not rely on a refusal).

Inputs each control tick (mission.tick): the newest HEARTBEAT's armed flag and mode (from the vehicle link's
telemetry), whether the position is fresh, whether the link is lost (mission.failsafe), and the STATUSTEXTs the
link delivered (:meth:`AutopilotSupervisor.statustext`). The app tells it what it asked for itself:
:meth:`engage` once its OFFBOARD/GUIDED request is confirmed, :meth:`hold_requested` while its own watchdog asks
for the autopilot's hold mode, :meth:`release` before it leaves the offboard mode itself (land, stop and hold at
the end of the mission).

States: ``idle`` (not supervising) -> ``engaged`` (OFFBOARD/GUIDED and armed expected) -> ``taken`` (the autopilot
left them on its own) -> (only with ``resume_after_takeover``) ``engaged`` again.

* Takeover: while engaged, a tick whose telemetry shows the vehicle disarmed, or in a mode other than the offboard
  mode, is a takeover, except the autopilot's hold mode while the app itself asked for it, or while the link is
  lost or has been since the last HEARTBEAT that showed the offboard mode: that is the autopilot's own
  offboard-loss failsafe during the outage, and the app's link-loss handling (mission.failsafe,
  ``resume_after_link_loss``) owns that case; the status flags it (``link_loss_hold``) so that the app treats the
  hold as its own. The mode comes with the HEARTBEAT, so the tick after the HEARTBEAT that shows it sees it: within one
  HEARTBEAT period (plus a tick) of the change. Its reason is every STATUSTEXT received since the last HEARTBEAT
  that still showed the offboard mode, up to ``reason_after_s`` after the takeover was seen.
* After a takeover the app sends no tracking setpoint to that vehicle and never asks for OFFBOARD/GUIDED.
* Resume (``resume_after_takeover``, off by default): allowed only when the operator has put the vehicle back in
  the offboard mode by their own action (the app never requests it), it is armed, its position is fresh and the
  link is up, all continuously for ``resume_after_s``. Never after a disarm (the app would have to arm it). The
  verdict stays ``interrupted`` (mission.verdict): the mission was not flown in the commanded mode throughout.

Pure: no clock, no I/O; times come from the caller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

State = Literal["idle", "engaged", "taken"]


@dataclass(frozen=True)
class SupervisionParams:
    """resume_after_takeover: allow the resume defined in the module docstring; resume_after_s: how long the
    operator's OFFBOARD/GUIDED (armed, fresh position, link up) must last before tracking resumes;
    reason_after_s: STATUSTEXTs this long after a takeover was seen still join its reason."""

    resume_after_takeover: bool = False
    resume_after_s: float = 1.0
    reason_after_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("resume_after_s", "reason_after_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"SupervisionParams.{name} must be finite and > 0, got {v!r}")


@dataclass
class Takeover:
    """One time the autopilot took control away (the flight log, metrics.json and the verdict report it)."""

    t_detected_s: float      # the tick that saw it (local monotonic clock)
    t_heartbeat_s: float     # receive time of the HEARTBEAT that showed it
    t_last_ok_s: float       # receive time of the last HEARTBEAT that still showed the offboard mode, armed
    mode: str                # the autopilot's mode then
    armed: bool
    previous_mode: str
    reasons: list[str] = field(default_factory=list)  # the autopilot's STATUSTEXTs around it
    t_resumed_s: float = math.nan

    @property
    def what(self) -> str:
        return "autopilot disarmed" if not self.armed else f"autopilot switched to {self.mode}"

    @property
    def summary(self) -> str:
        """``autopilot switched to POSCTL (RC mode switch: POSCTL)``, ``autopilot disarmed (Kill-switch engaged)``."""
        return self.what + (f" ({'; '.join(self.reasons)})" if self.reasons else "")

    def as_dict(self) -> dict[str, object]:
        """JSON-ready (times on the local monotonic clock; null where unknown)."""
        def t(v: float) -> float | None:
            return v if math.isfinite(v) else None

        return {"what": self.what, "mode": self.mode, "armed": self.armed, "previous_mode": self.previous_mode,
                "reasons": list(self.reasons), "summary": self.summary, "t_detected_s": t(self.t_detected_s),
                "t_heartbeat_s": t(self.t_heartbeat_s), "t_last_ok_s": t(self.t_last_ok_s),
                "t_resumed_s": t(self.t_resumed_s)}


@dataclass(frozen=True)
class SupervisionStatus:
    """The supervisor's verdict for one tick: the state, the takeover seen this tick (``new``), a resume now."""

    state: State
    new: Takeover | None = None
    resume: bool = False
    link_loss_hold: bool = False  # in the hold mode the app did not ask for, after a link loss (see module doc)

    @property
    def follows(self) -> bool:
        """The autopilot follows the app: tracking setpoints may go out."""
        return self.state != "taken"


class AutopilotSupervisor:
    """One vehicle's supervision (module docstring). ``offboard_mode`` / ``hold_mode``: the firmware's mode names
    as the telemetry reports them (links.mavlink.autopilots: OFFBOARD / GUIDED, HOLD / BRAKE)."""

    def __init__(self, params: SupervisionParams | None = None, *, offboard_mode: str = "OFFBOARD",
                 hold_mode: str = "HOLD") -> None:
        self.params = params or SupervisionParams()
        self.offboard_mode, self.hold_mode = offboard_mode, hold_mode
        self.state: State = "idle"
        self.takeovers: list[Takeover] = []
        self._hold_requested = False
        self._last_ok_hb = -math.inf
        self._last_mode = ""
        self._texts: list[tuple[float, str]] = []
        self._resume_since = math.nan
        self._lost_since_ok = False

    @property
    def taken(self) -> bool:
        return self.state == "taken"

    @property
    def last(self) -> Takeover | None:
        return self.takeovers[-1] if self.takeovers else None

    # ------------------------------------------------------------------ what the app did itself
    def engage(self, now_s: float) -> None:
        """The app's own OFFBOARD/GUIDED request was confirmed: supervise from now on."""
        if self.state != "taken":
            self.state = "engaged"
            self._last_ok_hb = now_s
            self._hold_requested = False
            self._lost_since_ok = False

    def release(self) -> None:
        """The app itself leaves the offboard mode (land, hold at the end): stop supervising."""
        if self.state == "engaged":
            self.state = "idle"

    def hold_requested(self, requested: bool) -> None:
        """The app's watchdog asked for the autopilot's hold mode (True) or re-entered offboard (False)."""
        self._hold_requested = requested

    def statustext(self, t_s: float, text: str) -> None:
        """A STATUSTEXT from the autopilot, received at t_s (local clock)."""
        self._texts.append((t_s, text))
        last = self.last
        if last is not None and t_s <= last.t_detected_s + self.params.reason_after_s and text not in last.reasons:
            last.reasons.append(text)
        cutoff = t_s - 30.0
        if self._texts[0][0] < cutoff:
            self._texts = [(t, x) for t, x in self._texts if t >= cutoff]

    # ------------------------------------------------------------------ each tick
    def update(self, now_s: float, *, armed: bool, mode: str, t_heartbeat_s: float, link_lost: bool = False,
               position_fresh: bool = True) -> SupervisionStatus:
        if self.state == "idle":
            self._last_mode = mode
            return SupervisionStatus("idle")
        if self.state == "engaged":
            if link_lost:
                self._lost_since_ok = True
            if armed and mode == self.offboard_mode:
                if not link_lost:  # a fresh HEARTBEAT (during an outage the telemetry shows the last one)
                    self._lost_since_ok = False
                    if math.isfinite(t_heartbeat_s):
                        self._last_ok_hb = max(self._last_ok_hb, t_heartbeat_s)
                self._last_mode = mode
                return SupervisionStatus("engaged")
            if armed and mode == self.hold_mode and (self._hold_requested or link_lost or self._lost_since_ok):
                self._last_mode = mode
                return SupervisionStatus("engaged", link_loss_hold=not self._hold_requested)
            tk = Takeover(now_s, t_heartbeat_s, self._last_ok_hb, mode, armed, self._last_mode,
                          [x for t, x in self._texts if t > self._last_ok_hb - 1e-6])
            self.takeovers.append(tk)
            self.state = "taken"
            self._resume_since = math.nan
            self._last_mode = mode
            return SupervisionStatus("taken", new=tk)
        # taken: hands off, unless the operator hands the vehicle back and a resume is allowed
        self._last_mode = mode
        last = self.last
        back = (self.params.resume_after_takeover and armed and mode == self.offboard_mode and position_fresh
                and not link_lost and last is not None and last.armed)
        if not back:
            self._resume_since = math.nan
            return SupervisionStatus("taken")
        if math.isnan(self._resume_since):
            self._resume_since = now_s
        if now_s - self._resume_since < self.params.resume_after_s:
            return SupervisionStatus("taken")
        assert last is not None
        last.t_resumed_s = now_s
        self.state = "engaged"
        self._last_ok_hb = t_heartbeat_s
        self._hold_requested = False
        return SupervisionStatus("engaged", resume=True)
