"""Plausibility gate in front of an obstacle tracker: a mocap sample is evidence only if it could be true.

Every pose sample of a body passes, in this order (the first failure is its drop reason):

* ``non_finite``: the stamp, the receive time or a coordinate is NaN/inf;
* ``out_of_bounds``: the position lies outside the bounds box (the mission's keep-in region plus a margin
  when one is configured, else the workspace box);
* ``future_stamp`` / ``stale_stamp``: the sender stamp disagrees with the local receive time by more than
  ``max_stamp_skew_s``. The sender's clock has its own epoch (a mocap PC, the emulator's physics time), so
  what is checked is the *offset* t_sender - t_recv against the track's running offset (an exponential
  average of the accepted samples' offsets, which follows a sender clock that runs at another rate). A
  future stamp is therefore never adopted as the track's clock: before this gate, one sample at
  t + 1e6 s made every later genuine sample "out of order" and froze the track for good;
* ``duplicate`` / ``out_of_order``: the stamp equals / precedes the newest accepted one;
* ``speed``: the displacement from the newest accepted sample needs more than ``max_speed_mps`` (3-D, plus a
  noise allowance ``position_tolerance_m``), and so does the displacement from a baseline sample renewed every
  ``speed_baseline_s`` (the per-sample check alone is dominated by the noise allowance: a track dragged away by
  a few centimetres per sample would pass it at any speed);
* ``accel``: the sample departs from the constant-velocity prediction (newest sample + estimated velocity x dt)
  by more than an obstacle with ``max_accel_mps2`` can (0.5 a dt^2, plus ``velocity_tolerance_mps`` x dt for
  the velocity estimate's error, plus the noise allowance); checked once the track has ``min_track_samples``.

Outliers and re-initialisation. A sample that fails a *consistency* test (stamp offset, order, speed, accel)
is also offered to one candidate hypothesis: the candidate collects samples that are consistent with each
other by the same tests; a sample that is not starts a new candidate, and any sample the main track accepts
discards the candidate. When the candidate holds ``reinit_samples`` samples, the track re-initialises on it
(counted ``reinit``): a body that really jumped (a mocap re-identification, a track first seeded by a bogus
sample) is followed after that many samples, while an alternating or interleaved outlier pattern never
builds a candidate and never moves a genuine track. Bounds and non-finite failures never enter a candidate.

Trust. A track is **untrusted** while at least ``untrusted_share`` of its last ``trust_window`` samples
failed the gate, and trusted again once at most half that share fail (hysteresis). Untrusted is a flag for the
failsafe (an untrusted obstacle near the vehicle makes it brake and hold), never a reason to drop the track.

Pure: no clock is read; times come with the samples.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass
from typing import Sequence

from control.obstacles import ObstacleTracker

#: Drop reasons (stable strings: counters, logs and the live view use them).
NON_FINITE = "non_finite"
OUT_OF_BOUNDS = "out_of_bounds"
FUTURE_STAMP = "future_stamp"
STALE_STAMP = "stale_stamp"
DUPLICATE = "duplicate"
OUT_OF_ORDER = "out_of_order"
SPEED = "speed"
ACCEL = "accel"
REASONS = (NON_FINITE, OUT_OF_BOUNDS, FUTURE_STAMP, STALE_STAMP, DUPLICATE, OUT_OF_ORDER, SPEED, ACCEL)
_CONSISTENCY = frozenset((FUTURE_STAMP, STALE_STAMP, DUPLICATE, OUT_OF_ORDER, SPEED, ACCEL))

Vec3 = tuple[float, float, float]
_finite = math.isfinite


@dataclass(frozen=True)
class GateParams:
    """Bounds of a plausible sample (SI units) and the trust / re-initialisation rules."""

    max_speed_mps: float = 10.0
    max_accel_mps2: float = 20.0
    max_stamp_skew_s: float = 0.25
    bounds_min_enu_m: Vec3 = (-100.0, -100.0, -10.0)
    bounds_max_enu_m: Vec3 = (100.0, 100.0, 100.0)
    position_tolerance_m: float = 0.05
    speed_baseline_s: float = 0.5
    velocity_tolerance_mps: float = 0.5
    min_track_samples: int = 10
    trust_window: int = 20
    untrusted_share: float = 0.5
    reinit_samples: int = 10
    offset_gain: float = 0.05

    def __post_init__(self) -> None:
        for name in ("max_speed_mps", "max_accel_mps2", "max_stamp_skew_s", "position_tolerance_m", "speed_baseline_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"GateParams.{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.velocity_tolerance_mps) and self.velocity_tolerance_mps >= 0):
            raise ValueError(f"GateParams.velocity_tolerance_mps must be finite and >= 0, got {self.velocity_tolerance_mps!r}")
        lo, hi = self.bounds_min_enu_m, self.bounds_max_enu_m
        if len(lo) != 3 or len(hi) != 3 or not all(math.isfinite(a) and math.isfinite(b) and a < b for a, b in zip(lo, hi)):
            raise ValueError(f"GateParams bounds must be finite 3-vectors with min < max, got {lo} .. {hi}")
        if not (self.trust_window >= 1 and 0 < self.untrusted_share <= 1 and self.reinit_samples >= 2
                and self.min_track_samples >= 2 and 0 < self.offset_gain <= 1):
            raise ValueError("GateParams: trust_window >= 1, 0 < untrusted_share <= 1, reinit_samples >= 2, "
                             "min_track_samples >= 2 and 0 < offset_gain <= 1")


@dataclass(slots=True)
class _Hypothesis:
    """The last accepted sample of a track hypothesis and its running clock offset."""

    t_sender_s: float
    t_recv_s: float
    p: Vec3
    offset_s: float
    n: int = 1
    base_t_s: float = math.nan
    base_p: Vec3 = (math.nan, math.nan, math.nan)

    def __post_init__(self) -> None:
        self.base_t_s, self.base_p = self.t_sender_s, self.p


class GatedTrack:
    """One body: the gate, its candidate hypothesis, the trust flag and the tracker behind them.

    :meth:`offer` returns ``""`` for an accepted sample, else the drop reason; ``counters`` counts
    ``accepted``, every reason in :data:`REASONS`, ``reinit`` and ``became_untrusted``.
    """

    def __init__(self, tracker: ObstacleTracker, params: GateParams | None = None) -> None:
        self.tracker = tracker
        self.params = params or GateParams()
        self.counters: Counter[str] = Counter()
        self._main: _Hypothesis | None = None
        self._cand: list[tuple[float, float, Vec3]] = []
        self._cand_h: _Hypothesis | None = None
        self._window: deque[bool] = deque(maxlen=self.params.trust_window)
        self._failed = 0
        self.untrusted = False
        self.last_reason = ""
        self._lo, self._hi = self.params.bounds_min_enu_m, self.params.bounds_max_enu_m
        self._min_n = self.params.min_track_samples

    # ---- the tests -------------------------------------------------------------------------------
    def _consistency(self, h: _Hypothesis, t: float, t_recv: float, p: Vec3, with_accel: bool) -> str:
        g = self.params
        d = (t - t_recv) - h.offset_s
        if d > g.max_stamp_skew_s:
            return FUTURE_STAMP
        if d < -g.max_stamp_skew_s:
            return STALE_STAMP
        if t == h.t_sender_s:
            return DUPLICATE
        if t < h.t_sender_s:
            return OUT_OF_ORDER
        dt = t - h.t_sender_s
        dx, dy, dz = p[0] - h.p[0], p[1] - h.p[1], p[2] - h.p[2]
        if math.sqrt(dx * dx + dy * dy + dz * dz) > g.max_speed_mps * dt + g.position_tolerance_m:
            return SPEED
        bx, by, bz = p[0] - h.base_p[0], p[1] - h.base_p[1], p[2] - h.base_p[2]
        if math.sqrt(bx * bx + by * by + bz * bz) > g.max_speed_mps * (t - h.base_t_s) + g.position_tolerance_m:
            return SPEED
        if with_accel:
            tr = self.tracker
            ex, ey = dx - tr._kvx * dt, dy - tr._kvy * dt  # the constant-velocity filter's velocity
            if math.hypot(ex, ey) > 0.5 * g.max_accel_mps2 * dt * dt + g.velocity_tolerance_mps * dt + g.position_tolerance_m:
                return ACCEL
        return ""

    def _follow(self, h: _Hypothesis, t: float, t_recv: float, p: Vec3) -> None:
        h.offset_s += self.params.offset_gain * ((t - t_recv) - h.offset_s)
        h.t_sender_s, h.t_recv_s, h.p = t, t_recv, p
        h.n += 1
        if t - h.base_t_s >= self.params.speed_baseline_s:
            h.base_t_s, h.base_p = t, p

    # ---- one sample ------------------------------------------------------------------------------
    def offer(self, t_sender_s: float, t_recv_s: float, p_enu_m: Sequence[float]) -> str:
        """Gate one sample and, if it passes, feed it to the tracker. Never raises on bad data."""
        try:
            t, tr_ = float(t_sender_s), float(t_recv_s)
            p: Vec3 = (float(p_enu_m[0]), float(p_enu_m[1]), float(p_enu_m[2]) if len(p_enu_m) > 2 else 0.0)
        except (TypeError, ValueError, IndexError, OverflowError):
            return self._reject(NON_FINITE)
        if not (_finite(t) and _finite(tr_) and _finite(p[0]) and _finite(p[1]) and _finite(p[2])):
            return self._reject(NON_FINITE)
        lo, hi = self._lo, self._hi
        if not (lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1] and lo[2] <= p[2] <= hi[2]):
            return self._reject(OUT_OF_BOUNDS)
        h = self._main
        if h is None:
            self._start(t, tr_, p)
            return ""
        if tr_ - h.t_recv_s > self.tracker.max_gap_s:
            # the track had gone quiet longer than the tracker bridges: a fresh start, not a jump
            self._start(t, tr_, p)
            return ""
        reason = self._consistency(h, t, tr_, p, len(self.tracker._buf) >= self._min_n)
        if not reason:
            self.tracker.add_checked(t, p[0], p[1])  # finite and newer than the track's last: checked above
            self._follow(h, t, tr_, p)
            self._cand.clear()
            self._cand_h = None
            self._accept()
            return ""
        self._offer_candidate(t, tr_, p)
        return self._reject(reason)

    def _start(self, t: float, t_recv: float, p: Vec3) -> None:
        self.tracker.reset()
        self.tracker.update(t, p[:2])
        self._main = _Hypothesis(t, t_recv, p, t - t_recv)
        self._cand.clear()
        self._cand_h = None
        self._accept()

    def _offer_candidate(self, t: float, t_recv: float, p: Vec3) -> None:
        c = self._cand_h
        if c is not None and not self._consistency(c, t, t_recv, p, False):
            self._follow(c, t, t_recv, p)
            self._cand.append((t, t_recv, p))
        else:
            self._cand = [(t, t_recv, p)]
            self._cand_h = _Hypothesis(t, t_recv, p, t - t_recv)
        if len(self._cand) >= self.params.reinit_samples:
            samples, offset = self._cand, self._cand_h.offset_s if self._cand_h else t - t_recv
            self.tracker.reset()
            for ts, _tr, ps in samples:
                self.tracker.update(ts, ps[:2])
            last_t, last_recv, last_p = samples[-1]
            self._main = _Hypothesis(last_t, last_recv, last_p, offset, len(samples))
            self._cand = []
            self._cand_h = None
            self.counters["reinit"] += 1

    # ---- trust -----------------------------------------------------------------------------------
    def _push(self, failed: bool) -> None:
        w = self._window
        if len(w) == w.maxlen and w[0]:
            self._failed -= 1
        w.append(failed)
        self._failed += failed
        g = self.params
        threshold = g.untrusted_share * g.trust_window
        if not self.untrusted and self._failed >= threshold:
            self.untrusted = True
            self.counters["became_untrusted"] += 1
        elif self.untrusted and self._failed <= threshold / 2.0:
            self.untrusted = False

    def _accept(self) -> None:
        self.counters["accepted"] += 1
        self.last_reason = ""
        self._push(False)

    def _reject(self, reason: str) -> str:
        self.counters[reason] += 1
        self.last_reason = reason
        self._push(True)
        return reason

    @property
    def last_sample(self) -> tuple[float, float, Vec3] | None:
        """(sender stamp, local receive time, position) of the newest accepted sample, or None."""
        h = self._main
        return None if h is None else (h.t_sender_s, h.t_recv_s, h.p)
