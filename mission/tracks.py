"""Obstacle tracks of the mission app: Zenoh pose samples -> one ObstacleTracker per body -> ObstacleSet.

Bodies are the configured ``[[obstacles]]`` and, when ``app.fleet_obstacles`` is on, the other
vehicles of the mission (their own mocap bodies); a vehicle never sees its own body. Samples of
bodies that are neither are counted (``ignored``) and dropped. Every body keeps a fixed row index
in each vehicle's ObstacleSet (the safety filter's activation memory is per row); a body with no
estimate yet is parked far away (out of every sensing radius) until it shows up.

Time: mocap stamps are in the *sender's* clock (the emulator's physics time, a mocap PC's clock),
which may have any epoch and may even run at a different rate than ours (an emulator that falls
behind real time). Each body's tracker therefore runs in its sender's time base (so transport
jitter does not enter the motion estimate), and is queried at the sender time that corresponds to
our ``now``: the newest sample's stamp plus the local time elapsed since it arrived. Only that short
extrapolation uses our clock, so neither an offset nor a rate difference between the clocks
matters. The age of a track is local: now minus the arrival of its newest sample.

Runs on the asyncio loop (:meth:`ObstacleHub.on_sample` is the PoseFeed's loop-side callback).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

from control.cbf import ObstacleSet
from control.obstacles import NoEstimate, ObstacleEstimate, ObstacleTracker
from links.pose_codec import PoseSample

#: Where an unseen body is put: far beyond any sensing radius (metres from the vehicle).
PARK_DISTANCE_M = 1.0e5
#: Rate limit of the trackers' window fits (s).
REFIT_INTERVAL_S = 0.1


@dataclass(frozen=True)
class BodySpec:
    """A body the app tracks: name, disk radius (m), estimator choice, and the fleet vehicle it is (or '')."""

    name: str
    radius_m: float
    estimator: str = "auto"
    vehicle: str = ""


@dataclass
class _Body:
    spec: BodySpec
    tracker: ObstacleTracker
    last_recv_s: float = -math.inf
    last_sender_s: float = -math.inf
    last_p_enu_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
    samples: int = 0


@dataclass(frozen=True)
class VehicleObstacles:
    """What one vehicle's tick sees: body names (row order), the ObstacleSet, ages and raw positions."""

    names: tuple[str, ...]
    obstacles: ObstacleSet
    age_s: np.ndarray          # (N,) local seconds since the newest sample (inf if never seen)
    seen: np.ndarray           # (N,) bool
    p_meas_enu_m: np.ndarray   # (N, 2) newest raw sample (NaN if never seen), for the clearance
    estimates: tuple[ObstacleEstimate | None, ...]
    newest_sender_t_s: float   # newest sample time used (sender clock), for latency bookkeeping
    newest_recv_t_s: float     # its local receive time


@dataclass
class ObstacleHub:
    """Keeps one tracker per body, fed by :meth:`on_sample`.

    Args:
        bodies: every body to track.
        aliases: full Zenoh key -> body name, for obstacles configured with an explicit ``key``.
    """

    bodies: Sequence[BodySpec]
    aliases: Mapping[str, str] = field(default_factory=dict)
    meas_std_m: float = 0.005
    counters: Counter[str] = field(default_factory=Counter)

    def __post_init__(self) -> None:
        names = [b.name for b in self.bodies]
        if len(set(names)) != len(names):
            raise ValueError(f"body names must be unique: {names}")
        self._bodies: dict[str, _Body] = {}
        for b in self.bodies:
            kwargs = {} if b.estimator in ("auto", "truth") else {"model": b.estimator}
            # window fits at 10 Hz: the circle parameters change slowly, a fit costs ~1 ms
            self._bodies[b.name] = _Body(b, ObstacleTracker(b.radius_m, meas_std_m=self.meas_std_m,
                                                            refit_interval_s=REFIT_INTERVAL_S, **kwargs))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._bodies)

    def on_sample(self, s: PoseSample) -> None:
        """Loop-side callback of links.zenoh_feed.PoseFeed: map the stamp, update the body's tracker."""
        name = self.aliases.get(s.body, s.body)
        body = self._bodies.get(name)
        if body is None:
            self.counters["ignored"] += 1
            return
        if not body.tracker.update(s.t_sender_s, s.p_enu_m[:2]):
            self.counters["rejected"] += 1  # non-finite, duplicate or out-of-order stamp
            return
        body.last_recv_s = s.t_recv_mono_s
        body.last_sender_s = s.t_sender_s
        body.last_p_enu_m = s.p_enu_m
        body.samples += 1
        self.counters["accepted"] += 1

    def seen(self, name: str) -> bool:
        return self._bodies[name].samples > 0

    def missing(self, names: Iterable[str]) -> list[str]:
        """Bodies among ``names`` that have no sample yet."""
        return [n for n in names if n in self._bodies and self._bodies[n].samples == 0]

    def age_s(self, name: str, now_s: float) -> float:
        b = self._bodies[name]
        return now_s - b.last_recv_s if b.samples else math.inf

    def for_vehicle(self, names: Sequence[str], now_s: float, p_self_enu_m: np.ndarray) -> VehicleObstacles:
        """The obstacles of one vehicle at local time ``now_s``, in the row order of ``names``."""
        n = len(names)
        p = np.empty((n, 2))
        v = np.zeros((n, 2))
        a = np.zeros((n, 2))
        r = np.empty(n)
        age = np.full(n, math.inf)
        seen = np.zeros(n, bool)
        meas = np.full((n, 2), math.nan)
        ests: list[ObstacleEstimate | None] = []
        newest_sender, newest_recv = -math.inf, -math.inf
        park = np.asarray(p_self_enu_m, float)[:2] + PARK_DISTANCE_M
        for i, name in enumerate(names):
            b = self._bodies[name]
            r[i] = b.spec.radius_m
            e = None
            if b.samples:
                try:
                    e = b.tracker.estimate(b.last_sender_s + (now_s - b.last_recv_s))
                except NoEstimate:
                    e = None
            if e is None or not math.isfinite(float(e.p[0] + e.p[1] + e.v[0] + e.v[1] + e.a[0] + e.a[1])):
                p[i] = park + 10.0 * i  # distinct parking spots: no two rows coincide
                ests.append(None)
                continue
            p[i], v[i], a[i] = e.p, e.v, e.a
            age[i] = now_s - b.last_recv_s
            seen[i] = True
            meas[i] = b.last_p_enu_m[:2]
            ests.append(e)
            if b.last_recv_s > newest_recv:
                newest_recv, newest_sender = b.last_recv_s, b.last_sender_s
        return VehicleObstacles(tuple(names), ObstacleSet(p, v, a, r), age, seen, meas, tuple(ests),
                                newest_sender, newest_recv)


def clearance_m(p_self_enu_m: np.ndarray, robot_radius_m: float, p_obs_enu_m: np.ndarray, r_obs_m: np.ndarray) -> np.ndarray:
    """Distance between the robot disk and each obstacle disk (m); < 0 means they overlap. NaN stays NaN."""
    d = np.linalg.norm(np.asarray(p_obs_enu_m, float) - np.asarray(p_self_enu_m, float)[:2], axis=-1)
    return d - (np.asarray(r_obs_m, float) + robot_radius_m)
