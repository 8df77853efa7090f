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
Each body's per-sample row lives in one hub-wide array, refreshed for the bodies that had a sample since the last
query; a vehicle's rows are one compiled pass over it (:func:`_vehicle_rows`).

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
from control.jit import kernel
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
        # the per-sample rows of every body (see _base), as the compiled pass of for_vehicle reads them
        self._index = {name: j for j, name in enumerate(self._bodies)}
        self._rows = np.zeros((len(self._bodies), _B_COLS))
        self._rows[:, _B_R] = [b.spec.radius_m for b in self._bodies.values()]
        self._untrusted = np.zeros(len(self._bodies), np.bool_)
        self._row_est: list[ObstacleEstimate | None] = [None] * len(self._bodies)
        # past the horizon: [query time, has an estimate, p, v, a] of the tracker's prediction (estimate), per body
        self._late = np.full((len(self._bodies), 8), np.nan)
        self._dirty: set[int] = set()
        self._order: dict[tuple[str, ...], tuple[np.ndarray, list[int]]] = {}
        self.for_vehicle((), 0.0, np.zeros(2), (0.0, 1.0))  # compiles / loads _vehicle_rows at start-up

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
        j = self._index[name]
        self._dirty.add(j)
        self._untrusted[j] = body.track.untrusted
        self._late[j, 0] = math.nan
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

        Cost: one compiled pass (:func:`_vehicle_rows`) over the hub's per-sample rows into two flat arrays whose
        slices are the fields; Python only for the bodies that had a sample since the last query (their row) and
        for rows past the horizon (the tracker's prediction)."""
        n = len(names)
        key = names if type(names) is tuple else tuple(names)
        order = self._order.get(key)
        if order is None:
            ix = [self._index[name] for name in key]  # KeyError for a body the hub does not track
            order = self._order[key] = (np.array(ix, np.int64), ix)
        if self._dirty:
            self._refresh()
        f = np.empty(10 * n)  # p, v, a per row (6n) | radius (n) | age (n) | measured x, y (2n)
        g = np.empty(4 * n, np.bool_)  # seen | untrusted | vertical_clear | past the shared horizon
        check_z = z_interval_m is not None
        zlo, zhi = (float(z_interval_m[0]), float(z_interval_m[1])) if check_z else (0.0, 0.0)  # type: ignore[index]
        args = (order[0], self._rows, self._untrusted, self._late, float(now_s), float(p_self_enu_m[0]),
                float(p_self_enu_m[1]), check_z, zlo, zhi, float(self.vertical_margin_m), SHARED_HORIZON_S, f, g)
        newest_recv, newest_sender, n_late, finite = _vehicle_rows(*args)
        if n_late:  # past the horizon: the tracker's own prediction at now (a circle is not a parabola for long),
            # computed once per body and query time (every vehicle at this now shares it), then the pass again
            late = self._late
            for i in np.flatnonzero(g[3 * n:]).tolist():
                e = self.estimate(key[i], now_s)
                j = order[1][i]
                late[j, 0] = now_s
                late[j, 1] = 0.0 if e is None else 1.0
                if e is not None:
                    late[j, 2:8] = (*e.p.tolist(), *e.v.tolist(), *e.a.tolist())
            newest_recv, newest_sender, n_late, finite = _vehicle_rows(*args)
        seen = g[:n]
        ests = self._row_est
        vo = object.__new__(VehicleObstacles)
        # the fields as the dataclass's __init__ would set them (ten frozen-dataclass setattrs cost ~3 us a tick)
        vo.__dict__.update(names=key, obstacles=_obstacle_set_of(finite, f, n),
                           age_s=f[7 * n:8 * n], seen=seen, p_meas_enu_m=f[8 * n:].reshape(n, 2),
                           estimates=tuple([ests[j] if s else None for j, s in zip(order[1], seen.tolist())]),
                           newest_sender_t_s=newest_sender, newest_recv_t_s=newest_recv, untrusted=g[n:2 * n],
                           vertical_clear=g[2 * n:3 * n])
        return vo

    def _refresh(self) -> None:
        """The per-sample rows of the bodies that had a sample since the last query (see _base)."""
        rows, bodies = self._rows, list(self._bodies.values())
        for j in self._dirty:
            b = bodies[j]
            row = self._base(b)
            if row is None:
                rows[j, _B_HAS] = 0.0
                self._row_est[j] = None
            else:
                rows[j, _B_HAS] = 1.0
                rows[j, _B_RECV:_B_R] = row[:12]
                self._row_est[j] = row[12]
        self._dirty.clear()


#: columns of ObstacleHub._rows: has a row, receive time, sender stamp, p, v, a (at the stamp), measured x, y,
#: the vertical interval, radius
_B_HAS, _B_RECV, _B_SENDER, _B_PX, _B_MX, _B_MY, _B_ZLO, _B_ZHI, _B_R = 0, 1, 2, 3, 9, 10, 11, 12, 13
_B_COLS = 14


@kernel
def _vehicle_rows(ix: np.ndarray, rows: np.ndarray, untrusted: np.ndarray, late: np.ndarray, now_s: float, px_self: float,
                  py_self: float, check_z: bool, zlo: float, zhi: float, margin: float, horizon: float,
                  f: np.ndarray, g: np.ndarray) -> tuple[float, float, int, bool]:
    """ObstacleHub.for_vehicle's rows (its doc) in one pass over the bodies ix: f = p, v, a per row (6n) | radius
    (n) | age (n) | measured x, y (2n); g = seen | untrusted | vertical_clear | past the horizon (n each). A row
    whose sample is older than ``horizon`` (or newer than now) takes the tracker's prediction at now from ``late``
    (ObstacleHub._late); where that is not there for this now, the row is parked and flagged for the caller, who
    computes it (Python) and runs the pass again. Returns (newest receive time, its sender stamp, rows flagged,
    every p, v, a and radius finite)."""
    n = ix.shape[0]
    newest_recv = newest_sender = -math.inf
    n_late = 0
    finite = True
    for i in range(n):
        j = ix[i]
        f[6 * n + i] = rows[j, 13]
        g[n + i] = untrusted[j]
        g[2 * n + i] = False
        g[3 * n + i] = False
        seen = False
        if rows[j, 0] != 0.0:
            recv = rows[j, 1]
            dt = now_s - recv
            fresh = 0.0 <= dt <= horizon
            known = fresh or late[j, 0] == now_s
            if not known:
                g[3 * n + i] = True  # the caller computes the prediction at now
                n_late += 1
            elif fresh or late[j, 1] != 0.0:
                if check_z and not (rows[j, 11] - margin <= zhi and zlo - margin <= rows[j, 12]):
                    g[2 * n + i] = True  # vertically clear of this vehicle: parked, not a row this tick
                else:
                    if fresh:  # the per-sample estimate carried to now at constant acceleration
                        px, py, vx, vy, ax, ay = rows[j, 3], rows[j, 4], rows[j, 5], rows[j, 6], rows[j, 7], rows[j, 8]
                        h = 0.5 * dt * dt
                        f[6 * i] = px + vx * dt + ax * h
                        f[6 * i + 1] = py + vy * dt + ay * h
                        f[6 * i + 2] = vx + ax * dt
                        f[6 * i + 3] = vy + ay * dt
                        f[6 * i + 4] = ax
                        f[6 * i + 5] = ay
                    else:  # the tracker's own prediction at now
                        for c in range(6):
                            f[6 * i + c] = late[j, 2 + c]
                    f[7 * n + i] = dt
                    f[8 * n + 2 * i] = rows[j, 9]
                    f[8 * n + 2 * i + 1] = rows[j, 10]
                    seen = True
                    if recv > newest_recv:
                        newest_recv, newest_sender = recv, rows[j, 2]
        g[i] = seen
        if not seen:  # no estimate (or vertically clear): distinct parking spots, so no two rows coincide
            f[6 * i] = px_self + PARK_DISTANCE_M + 10.0 * i
            f[6 * i + 1] = py_self + PARK_DISTANCE_M + 10.0 * i
            f[6 * i + 2] = f[6 * i + 3] = f[6 * i + 4] = f[6 * i + 5] = 0.0
            f[7 * n + i] = math.inf
            f[8 * n + 2 * i] = f[8 * n + 2 * i + 1] = math.nan
        for c in range(6):
            if not math.isfinite(f[6 * i + c]):
                finite = False
        if not math.isfinite(f[6 * n + i]):
            finite = False
    return newest_recv, newest_sender, n_late, finite


def _obstacle_set(values: list[float], packed: np.ndarray, n: int) -> ObstacleSet:
    """``ObstacleSet.from_packed(packed[:6n].reshape(n, 3, 2), packed[6n:7n])`` for for_vehicle's flat arrays.

    When every p, v, a and radius is finite (their sum is: one float sum over the list ``values`` that ``packed``
    was built from), the set is assembled as ``from_packed`` assembles it (``pva`` a contiguous float64 view,
    ``p``/``v``/``a`` its views, ``radius_m``), without its compiled validation call, whose dispatch is the
    larger part of its cost at a few rows; the radii are >= 0 by construction (ObstacleTracker refuses others).
    Anything else (a non-finite park spot from a non-finite vehicle position, or a sum that overflows) goes
    through ``from_packed``, which raises the error naming the field or accepts the values. A test checks the
    two are the same object."""
    return _obstacle_set_of(_isfinite(sum(values[:7 * n])), packed, n)


def _obstacle_set_of(finite: bool, packed: np.ndarray, n: int) -> ObstacleSet:
    """_obstacle_set given whether every p, v, a and radius in ``packed`` is finite."""
    m = 7 * n
    if not finite:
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
