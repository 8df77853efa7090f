"""Obstacle tracks of the mission app: Zenoh pose samples -> plausibility gate -> one tracker per body -> ObstacleSet.

Bodies are the configured ``[[obstacles]]`` and, when ``app.fleet_obstacles`` is on, the other
vehicles of the mission (their own mocap bodies); a vehicle never sees its own body. Samples of
bodies that are neither are counted (``ignored``) and dropped. Every body keeps a fixed row index
in each vehicle's ObstacleSet (the safety filter's activation memory is per row); a body with no
estimate yet is parked far away (out of every sensing radius) until it shows up.

Untrusted input. Every sample passes :class:`control.obstacle_gate.GatedTrack` (finite, in bounds, a stamp
that agrees with the local receive time, a plausible speed and acceleration) before its tracker sees it;
each rejection is counted per reason (hub-wide in ``counters`` as ``rejected_<reason>``, per body in
:meth:`ObstacleHub.body_counters`). A body whose samples keep failing is flagged untrusted in every
:class:`VehicleObstacles` row (``untrusted``); the failsafe brakes for an untrusted body that was last seen
within the sensing radius (:meth:`VehicleObstacles.watched`), the track itself is never dropped.

Height. A body may carry a vertical extent (:class:`BodySpec` ``height_m``: standing on the ground, z in
[0, height], or around its measured mocap z for a flying body); a vehicle passes its own interval to
:meth:`ObstacleHub.for_vehicle`, and a body whose interval does not overlap it (with ``vertical_margin_m``)
is not a row for that vehicle this tick: parked like an unseen body and flagged ``vertical_clear``.

Time: mocap stamps are in the *sender's* clock (the emulator's physics time, a mocap PC's clock),
which may have any epoch and may even run at a different rate than ours (an emulator that falls
behind real time). Each body's tracker therefore runs in its sender's time base (so transport
jitter does not enter the motion estimate), and is queried at the sender time that corresponds to
our ``now``: the newest accepted sample's stamp plus the local time elapsed since it arrived. Only that
short extrapolation uses our clock, so neither an offset nor a rate difference between the clocks
matters. The age of a track is local: now minus the arrival of its newest accepted sample.

Cost: the trackers are recursive (O(1) per sample), and an estimate is computed once per body per query
time: vehicles that tick at the same ``now`` share it (:meth:`ObstacleHub.estimate` caches the last one).

Runs on the asyncio loop (:meth:`ObstacleHub.on_sample` is the PoseFeed's loop-side callback).
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Iterable, Literal, Mapping, Sequence

import numpy as np

from control.cbf import ObstacleSet
from control.obstacle_gate import REASONS, GatedTrack, GateParams
from control.obstacles import NoEstimate, ObstacleEstimate, ObstacleTracker
from links.pose_codec import PoseSample

#: Where an unseen body is put: far beyond any sensing radius (metres from the vehicle).
PARK_DISTANCE_M = 1.0e5
#: for_vehicle carries a body's per-sample estimate forward at constant acceleration for at most this long (s)
SHARED_HORIZON_S = 0.05
#: Default gap between a vehicle's vertical interval and a body's below which the body is still a row (m).
VERTICAL_MARGIN_M = 0.3

VerticalMode = Literal["ground", "measured"]


@dataclass(frozen=True)
class BodySpec:
    """A body the app tracks.

    Attributes:
        name, radius_m: body name (its mocap key) and disk radius (m).
        estimator: "auto", "constant_velocity" or "circle" (control.obstacles.ObstacleTracker ``model``).
        vehicle: the fleet vehicle this body is ('' for an obstacle).
        max_speed_mps, max_accel_mps2: this body's plausibility bounds (None: the hub's GateParams).
        height_m: vertical extent (inf: a column at every height, a row for every vehicle).
        vertical: "ground": the body spans z in [0, height_m]; "measured": [z - height_m/2, z + height_m/2]
            around its newest accepted mocap z (a flying body).
    """

    name: str
    radius_m: float
    estimator: str = "auto"
    vehicle: str = ""
    max_speed_mps: float | None = None
    max_accel_mps2: float | None = None
    height_m: float = math.inf
    vertical: VerticalMode = "ground"

    def vertical_interval(self, z_meas_m: float) -> tuple[float, float]:
        """The body's z interval (ENU, m) given its measured z; (-inf, inf) without a height."""
        return vertical_interval(self.vertical, self.height_m, z_meas_m)


def vertical_interval(mode: str, height_m: float | None, z_m: float) -> tuple[float, float]:
    """z interval of a body or vehicle: ``mode`` "ground" -> [0, h]; "measured" -> z +- h/2; no height -> all z."""
    if height_m is None or not math.isfinite(height_m):
        return (-math.inf, math.inf)
    if mode == "measured":
        if not math.isfinite(z_m):
            return (-math.inf, math.inf)  # no usable z: assume it could be at any height
        return (z_m - height_m / 2.0, z_m + height_m / 2.0)
    return (0.0, height_m)


def intervals_overlap(a: tuple[float, float], b: tuple[float, float], margin_m: float) -> bool:
    """Do two z intervals come within ``margin_m`` of each other?"""
    return a[0] - margin_m <= b[1] and b[0] - margin_m <= a[1]


@dataclass
class _Body:
    spec: BodySpec
    track: GatedTrack
    samples: int = 0
    cache_t: float = math.nan
    cache_est: ObstacleEstimate | None = None
    # the estimate at the newest sample's own time, computed once per sample for every vehicle (for_vehicle)
    base_recv_t: float = math.nan
    base_row: tuple | None = None  # see ObstacleHub._base

    @property
    def tracker(self) -> ObstacleTracker:
        return self.track.tracker


@dataclass(frozen=True)
class VehicleObstacles:
    """What one vehicle's tick sees: body names (row order), the ObstacleSet, ages and raw positions.

    ``seen``: the row carries an estimate this tick (False when never seen, or vertically clear).
    ``untrusted``: the body's samples keep failing the plausibility gate (see mission.tracks).
    ``vertical_clear``: the body's vertical interval does not overlap the vehicle's: not a row this tick.
    """

    names: tuple[str, ...]
    obstacles: ObstacleSet
    age_s: np.ndarray          # (N,) local seconds since the newest accepted sample (inf if never seen)
    seen: np.ndarray           # (N,) bool
    p_meas_enu_m: np.ndarray   # (N, 2) newest accepted raw sample (NaN if not seen), for the clearance
    estimates: tuple[ObstacleEstimate | None, ...]  # each at its newest sample; ``obstacles`` carries it to now
    newest_sender_t_s: float   # newest sample time used (sender clock), for latency bookkeeping
    newest_recv_t_s: float     # its local receive time
    untrusted: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))       # (N,) bool
    vertical_clear: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # (N,) bool

    def watched(self, p_self_enu_m: np.ndarray, robot_radius_m: float,
                sensing_radius_m: float) -> tuple[dict[str, float], tuple[str, ...]]:
        """The rows that matter to the watchdogs: last seen within the sensing radius (clearance of the newest
        accepted sample). Returns (track ages by name, names of the untrusted ones) for
        :meth:`mission.failsafe.FailsafeMonitor.update` (``track_ages_s``, ``untrusted_tracks``)."""
        clear = clearance_m(p_self_enu_m, robot_radius_m, self.p_meas_enu_m, self.obstacles.radius_m)
        ages: dict[str, float] = {}
        untrusted: list[str] = []
        for i, name in enumerate(self.names):
            if self.seen[i] and clear[i] <= sensing_radius_m:
                ages[name] = float(self.age_s[i])
                if self.untrusted.size and self.untrusted[i]:
                    untrusted.append(name)
        return ages, tuple(untrusted)


@dataclass
class ObstacleHub:
    """Keeps one gated tracker per body, fed by :meth:`on_sample`.

    Args:
        bodies: every body to track.
        aliases: full Zenoh key -> body name, for obstacles configured with an explicit ``key``.
        meas_std_m: mocap position noise std of the trackers.
        gate: plausibility bounds shared by the bodies (a body's own speed/accel bounds override them).
        vertical_margin_m: see :func:`intervals_overlap`.

    ``counters``: ``accepted``, ``ignored`` (unknown body), ``rejected`` (all reasons) and
    ``rejected_<reason>`` per reason of :data:`control.obstacle_gate.REASONS`, ``reinit``.
    """

    bodies: Sequence[BodySpec]
    aliases: Mapping[str, str] = field(default_factory=dict)
    meas_std_m: float = 0.005
    counters: Counter[str] = field(default_factory=Counter)
    gate: GateParams = field(default_factory=GateParams)
    vertical_margin_m: float = VERTICAL_MARGIN_M

    def __post_init__(self) -> None:
        names = [b.name for b in self.bodies]
        if len(set(names)) != len(names):
            raise ValueError(f"body names must be unique: {names}")
        if not (math.isfinite(self.vertical_margin_m) and self.vertical_margin_m >= 0):
            raise ValueError(f"vertical_margin_m must be finite and >= 0, got {self.vertical_margin_m}")
        self._bodies: dict[str, _Body] = {}
        for b in self.bodies:
            kwargs = {} if b.estimator in ("auto", "truth") else {"model": b.estimator}
            gp = self.gate
            if b.max_speed_mps is not None or b.max_accel_mps2 is not None:
                gp = dataclasses.replace(gp, max_speed_mps=b.max_speed_mps or gp.max_speed_mps,
                                         max_accel_mps2=b.max_accel_mps2 or gp.max_accel_mps2)
            tracker = ObstacleTracker(b.radius_m, meas_std_m=self.meas_std_m, **kwargs)
            self._bodies[b.name] = _Body(b, GatedTrack(tracker, gp))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._bodies)

    def on_sample(self, s: PoseSample) -> None:
        """Loop-side callback of links.zenoh_feed.PoseFeed: gate the sample, update the body's tracker."""
        name = self.aliases.get(s.body, s.body)
        body = self._bodies.get(name)
        if body is None:
            self.counters["ignored"] += 1
            return
        track_counters = body.track.counters
        reinit = track_counters.get("reinit", 0)  # .get: a Counter's missing key costs a Python __missing__ call
        reason = body.track.offer(s.t_sender_s, s.t_recv_mono_s, s.p_enu_m)
        body.cache_t = body.base_recv_t = math.nan  # a new sample (or a re-initialised track) invalidates the cache
        if track_counters.get("reinit", 0) != reinit:
            self.counters["reinit"] += 1
        if reason:
            self.counters["rejected"] += 1
            self.counters[f"rejected_{reason}"] += 1
            return
        body.samples += 1
        self.counters["accepted"] += 1

    # ---- queries --------------------------------------------------------------------------------
    def seen(self, name: str) -> bool:
        return self._bodies[name].samples > 0

    def missing(self, names: Iterable[str]) -> list[str]:
        """Bodies among ``names`` that have no sample yet."""
        return [n for n in names if n in self._bodies and self._bodies[n].samples == 0]

    def untrusted(self, name: str) -> bool:
        """Are the body's samples failing the plausibility gate (see control.obstacle_gate)?"""
        return self._bodies[name].track.untrusted

    def body_counters(self, name: str) -> dict[str, int]:
        """Per-body gate counters: accepted, each drop reason, reinit, became_untrusted."""
        return dict(self._bodies[name].track.counters)

    def rejections(self) -> dict[str, int]:
        """Hub-wide drops by reason (every reason present, zeros included): what the live view shows."""
        return {r: self.counters.get(f"rejected_{r}", 0) for r in REASONS}

    def status(self) -> dict[str, object]:
        """One summary for the live view and the run summary: drops by reason, re-initialisations, untrusted, and
        the gate counters of every body that had a sample rejected (which body a flood or a broken marker hit)."""
        return {"accepted": self.counters.get("accepted", 0), "ignored": self.counters.get("ignored", 0),
                "rejected": self.rejections(), "reinit": self.counters.get("reinit", 0),
                "untrusted": [n for n, b in self._bodies.items() if b.track.untrusted],
                "bodies_with_rejections": {n: self.body_counters(n) for n, b in self._bodies.items()
                                           if any(b.track.counters.get(r, 0) for r in REASONS)}}

    def age_s(self, name: str, now_s: float) -> float:
        last = self._bodies[name].track.last_sample
        return now_s - last[1] if last is not None and self._bodies[name].samples else math.inf

    def estimate(self, name: str, now_s: float) -> ObstacleEstimate | None:
        """The body's estimate at local time ``now_s`` (None before its first sample or if not finite).

        Computed once per body per query time: the last one is cached until a new sample arrives."""
        b = self._bodies[name]
        if b.cache_t == now_s:
            return b.cache_est
        e = None
        last = b.track.last_sample
        if b.samples and last is not None:
            e = _finite_estimate(b.tracker, last[0] + (now_s - last[1]))
        b.cache_t, b.cache_est = now_s, e
        return e

    def _base(self, b: _Body) -> tuple | None:
        """The body's per-sample row, shared by every vehicle until its next sample: (receive time, sender stamp,
        p, v, a as six floats at that stamp, measured x, y, its vertical interval, the estimate), or None (no
        sample, or no finite estimate).

        The tracker is asked once per sample (at the sample's own time) and every vehicle's tick carries that
        estimate to its own time with a constant acceleration (:meth:`for_vehicle`): exact for the static and
        constant-velocity models, and within (omega^3 R) dt^3 / 6 of the circle model (3e-7 m for 0.5 rad/s on a
        2 m circle over 20 ms). Past SHARED_HORIZON_S without a sample the tracker's own prediction is used (a
        circle is not a parabola over a long gap)."""
        last = b.track.last_sample
        if not b.samples or last is None:
            return None
        if b.base_recv_t != last[1]:
            b.base_recv_t = last[1]
            e = _finite_estimate(b.tracker, last[0])
            if e is None:
                b.base_row = None
            else:
                p, v, a = e.p.tolist(), e.v.tolist(), e.a.tolist()
                lo, hi = b.spec.vertical_interval(last[2][2])
                b.base_row = (last[1], last[0], p[0], p[1], v[0], v[1], a[0], a[1], last[2][0], last[2][1], lo, hi, e)
        return b.base_row

    def for_vehicle(self, names: Sequence[str], now_s: float, p_self_enu_m: np.ndarray,
                    z_interval_m: tuple[float, float] | None = None) -> VehicleObstacles:
        """The obstacles of one vehicle at local time ``now_s``, in the row order of ``names``.

        ``z_interval_m``: the vehicle's own vertical interval (None: every body is a row, whatever its height).

        Per body: a row carries the body's per-sample estimate (:meth:`_base`) to ``now_s`` at constant acceleration
        within SHARED_HORIZON_S of its sample, else the tracker's own prediction (:meth:`estimate`); a body with no
        estimate, or whose vertical interval does not come within ``vertical_margin_m`` of the vehicle's
        (``vertical_clear``), is parked at a distinct spot PARK_DISTANCE_M away.

        Cost: plain floats in two flat lists and two numpy arrays at the end (their slices are the fields), since
        numpy's per-call overhead is most of the work for the handful of rows a vehicle has."""
        n = len(names)
        bodies = self._bodies
        fl = [0.0] * (10 * n)  # p, v, a per row (6n) | radius (n) | age (n) | measured x, y (2n)
        fg = [False] * (3 * n)  # seen | untrusted | vertical_clear
        ests: list[ObstacleEstimate | None] = [None] * n
        newest_sender = newest_recv = -math.inf
        px0 = float(p_self_enu_m[0]) + PARK_DISTANCE_M
        py0 = float(p_self_enu_m[1]) + PARK_DISTANCE_M
        check_z = z_interval_m is not None
        if check_z:
            zlo, zhi = z_interval_m  # type: ignore[misc]
            margin = self.vertical_margin_m
        ir, ia, im = 6 * n, 7 * n, 8 * n
        nan, inf, horizon = math.nan, math.inf, SHARED_HORIZON_S
        for i, name in enumerate(names):
            b = bodies[name]
            fl[ir + i] = b.spec.radius_m
            fg[n + i] = b.track.untrusted
            row = self._base(b)
            j = 6 * i
            if row is not None:
                recv = row[0]
                dt = now_s - recv
                if 0.0 <= dt <= horizon:
                    _r, _s, px, py, vx, vy, ax, ay = row[:8]
                    h = 0.5 * dt * dt
                    k = (px + vx * dt + ax * h, py + vy * dt + ay * h, vx + ax * dt, vy + ay * dt, ax, ay)
                else:  # past the horizon: the tracker's own prediction (a circle is not a parabola for long)
                    e = self.estimate(name, now_s)
                    k = None if e is None else (*e.p.tolist(), *e.v.tolist(), *e.a.tolist())
                if k is not None and check_z and not (row[10] - margin <= zhi and zlo - margin <= row[11]):
                    fg[2 * n + i] = True  # vertically clear of this vehicle: parked, not a row this tick
                    k = None
                if k is not None:
                    fl[j:j + 6] = k
                    fl[ia + i] = dt
                    fl[im + 2 * i], fl[im + 2 * i + 1] = row[8], row[9]
                    fg[i] = True
                    ests[i] = row[12]
                    if recv > newest_recv:
                        newest_recv, newest_sender = recv, row[1]
                    continue
            # no estimate (or vertically clear): distinct parking spots, so no two rows coincide
            fl[j], fl[j + 1] = px0 + 10.0 * i, py0 + 10.0 * i
            fl[ia + i] = inf
            fl[im + 2 * i] = fl[im + 2 * i + 1] = nan
        f = np.array(fl, float)
        g = np.array(fg, bool)
        vo = object.__new__(VehicleObstacles)
        # the fields as the dataclass's __init__ would set them (ten frozen-dataclass setattrs cost ~3 us a tick)
        vo.__dict__.update(names=tuple(names), obstacles=_obstacle_set(fl, f, n),
                           age_s=f[ia:im], seen=g[:n], p_meas_enu_m=f[im:].reshape(n, 2), estimates=tuple(ests),
                           newest_sender_t_s=newest_sender, newest_recv_t_s=newest_recv, untrusted=g[n:2 * n],
                           vertical_clear=g[2 * n:])
        return vo


def _obstacle_set(values: list[float], packed: np.ndarray, n: int) -> ObstacleSet:
    """``ObstacleSet.from_packed(packed[:6n].reshape(n, 3, 2), packed[6n:7n])`` for for_vehicle's flat arrays.

    When every p, v, a and radius is finite (their sum is: one float sum over the list ``values`` that ``packed``
    was built from), the set is assembled as ``from_packed`` assembles it (``pva`` a contiguous float64 view,
    ``p``/``v``/``a`` its views, ``radius_m``), without its compiled validation call, whose dispatch is the
    larger part of its cost at a few rows; the radii are >= 0 by construction (ObstacleTracker refuses others).
    Anything else (a non-finite park spot from a non-finite vehicle position, or a sum that overflows) goes
    through ``from_packed``, which raises the error naming the field or accepts the values. A test checks the
    two are the same object."""
    m = 7 * n
    if not _isfinite(sum(values[:m])):
        return ObstacleSet.from_packed(packed[:6 * n].reshape(n, 3, 2), packed[6 * n:m])
    pva = packed[:6 * n].reshape(n, 3, 2)
    obs = object.__new__(ObstacleSet)
    obs.__dict__.update(pva=pva, p=pva[:, 0, :], v=pva[:, 1, :], a=pva[:, 2, :], radius_m=packed[6 * n:m])
    return obs


_isfinite = math.isfinite


def _finite_estimate(tracker: ObstacleTracker, t_s: float) -> ObstacleEstimate | None:
    """The tracker's estimate at its time ``t_s``; None before a sample or when any of p, v, a is not finite."""
    try:
        e = tracker.estimate(t_s)
    except NoEstimate:
        return None
    if not math.isfinite(float(e.p[0] + e.p[1] + e.v[0] + e.v[1] + e.a[0] + e.a[1])):
        return None
    return e


def clearance_m(p_self_enu_m: np.ndarray, robot_radius_m: float, p_obs_enu_m: np.ndarray, r_obs_m: np.ndarray) -> np.ndarray:
    """Distance between the robot disk and each obstacle disk (m); < 0 means they overlap. NaN stays NaN."""
    d = np.linalg.norm(np.asarray(p_obs_enu_m, float) - np.asarray(p_self_enu_m, float)[:2], axis=-1)
    return d - (np.asarray(r_obs_m, float) + robot_radius_m)
