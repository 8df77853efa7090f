"""Rejoin the path after an avoidance: a drivable bridge to the nearest path point the vehicle can reach, then
the reference re-timed from there (catching up with the mission's schedule or dropping behind it).

Beyond the paper (Sawarkar, Sangeerth, Saharsh, Jagtap, "Sliding Mode Control for Safe Trajectory Tracking with
Moving Obstacles Avoidance"): the SMC of Eq. ``eqn:control_law_simplified`` tracks a *point* p_ref(t) that moves
on regardless of the vehicle. After the safety filter has pushed a rover off its path, that point may lie where
the rover cannot go: behind it (a rover has a forward-motion floor v_min > 0, Assumption ``ass:forward_motion``,
so it cannot stop and back up) or to the side of a turn tighter than its minimum turning radius (an Ackermann car
at steer_max). The SMC then saturates the steering and the car circles at its tightest radius while the point
runs round the reference: on the Ackermann obstacle case with the obstacle 0.6 s later than in the example file
the error stayed at 1.6-2.5 m for the rest of the run (measured before this module).

What :class:`Rejoin` does, per vehicle (the mission app and `coneguard simulate` call it from control.step):

1. Trigger: within ``window_s`` after an encounter (an obstacle row on; the app also signals a hand-back after
   an autopilot takeover), with no row on now, and the error to the reference point above ``trigger_m``.
2. Plan: candidate path points q = p_ref(tau) for tau within ``search_s`` of the current reference time either way
   (half a period at most for a periodic reference, ``search_points`` of them). For each, the bridge is the
   shortest forward path of bounded curvature from the vehicle's pose (position, velocity direction) to q along
   the path tangent (a Dubins CSC word, control.dubins) with the turning radius 1 / (``curvature_margin`` x the
   vehicle's tightest curvature at the faster end speed: Ackermann sin(delta2_max) / l_r with delta2 =
   atan(kappa tan delta3_hold), delta3_hold the steering its robust soft barrier lets it hold without slack
   (control.cbf.held_steer_rad: 0.312 rad of 0.4 at gamma_soft 2, d_bar 0.2; planned at steer_max, the bridges
   of the demo's car asked for a turn the filter would not give, and the car ended them up to 1.7 m off; planned
   at 0.234 rad, where the barrier still lets the steering turn in at 0.25 rad/s, the example car's wider
   bridges took it more than 10 s back to its path in 2 of 100 campaign episodes); differential drive
   yaw_rate_max / v), flown with the speed going linearly in time
   from the vehicle's speed v0 (at least v_min) to the path speed |p_ref_dot(tau)|. Such a path exists to every
   q; the chosen q is the one reached soonest (the nearest reachable point; 1 cm per second of re-timing breaks
   ties toward the schedule).
3. Bridge: the reference is the bridge (p, its velocity, its acceleration: tangential plus v^2 kappa normal), the
   SMC tracks it from zero error; it ends on the path at q with the path's velocity, where the reference resumes
   at tau_q: the schedule offset is tau_q minus the bridge's end time (< 0: behind the mission's timing). An
   obstacle row that comes on during the bridge ends it there (the filter takes the vehicle off it; with the
   same offset), and step 1 plans a new one from wherever the encounter leaves the vehicle.
4. Then ``policy``: ``"drop_behind"`` keeps the offset; ``"catch_up"`` returns it to 0 (modulo the period of a
   periodic reference): the reference runs at the rate r = 1 - clip(catch_up_gain_per_s offset, +-catch_up_rate),
   further limited so that r |p_ref_dot| stays within [v_min / speed_margin, speed_margin v_max], with r moving by
   at most ``rate_ramp_per_s`` per second, so the reference's velocity r p_ref_dot(tau) and acceleration
   r^2 p_ref_ddot(tau) + r_dot p_ref_dot(tau) stay continuous.

The quadrotor (a double integrator with no speed floor) can always stop and fly back to its point: it never
re-times. Pure: no clock; :meth:`Rejoin.sample` gets the mission time and the state from the caller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from control.dubins import DubinsPath, shortest_csc
from control.limits import VehicleLimits
from control.reference import RefSample

Array = NDArray[np.float64]
Policy = Literal["catch_up", "drop_behind"]

#: Rejoin states (the ``rejoin_state`` log column).
TRACKING, BRIDGING, CATCHING_UP = 0, 1, 2


@dataclass(frozen=True)
class RejoinParams:
    """See the module docstring. Times in seconds, distances in metres, the rates dimensionless (s/s)."""

    enabled: bool = True
    policy: Policy = "catch_up"
    trigger_m: float = 0.15
    window_s: float = 10.0
    search_s: float = 10.0
    search_points: int = 200
    curvature_margin: float = 0.9
    speed_margin: float = 0.9
    catch_up_rate: float = 0.2
    catch_up_gain_per_s: float = 0.5
    rate_ramp_per_s: float = 0.2

    def __post_init__(self) -> None:
        if self.policy not in ("catch_up", "drop_behind"):
            raise ValueError(f"RejoinParams.policy must be 'catch_up' or 'drop_behind', got {self.policy!r}")
        for name in ("trigger_m", "window_s", "search_s", "curvature_margin", "speed_margin",
                     "catch_up_gain_per_s", "rate_ramp_per_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"RejoinParams.{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(self.catch_up_rate) and 0.0 <= self.catch_up_rate < 1.0):
            raise ValueError(f"RejoinParams.catch_up_rate must be in [0, 1), got {self.catch_up_rate!r}")
        if self.curvature_margin > 1.0 or self.speed_margin > 1.0:
            raise ValueError("RejoinParams.curvature_margin and speed_margin must be <= 1")
        if self.search_points < 2:
            raise ValueError(f"RejoinParams.search_points must be >= 2, got {self.search_points!r}")


def max_curvature(model: Any, limits: VehicleLimits, speed_mps: float | Array,
                  steer_hold_rad: float | None = None) -> float | Array:
    """The tightest path curvature (1/m) the vehicle can drive at this speed (inf for the quadrotor).
    ``steer_hold_rad``: Ackermann, the largest steering angle the car can hold under its safety filter
    (control.cbf.held_steer_rad; None: steer_max)."""
    kind = model.kind
    if kind == "ackermann":
        steer = limits.steer_max_rad if steer_hold_rad is None else min(limits.steer_max_rad, steer_hold_rad)
        d2 = math.atan(model.kappa * math.tan(min(steer, 1.5)))
        return math.sin(d2) / model.l_r_m + 0.0 * np.asarray(speed_mps)
    if kind == "diffdrive":
        return limits.yaw_rate_max_radps / np.maximum(np.abs(speed_mps), max(limits.v_min_mps, 1e-6))
    return math.inf + 0.0 * np.asarray(speed_mps)


@dataclass
class Bridge:
    """One planned bridge (module docstring, step 3): a Dubins path flown from mission time t0_s with the speed
    going linearly in time from v0 to v1."""

    t0_s: float
    duration_s: float
    tau_end: float        # reference time at which the path resumes
    path: DubinsPath
    v0: float
    v1: float

    def sample(self, t_s: float) -> RefSample:
        e = min(max(t_s - self.t0_s, 0.0), self.duration_s)
        T, v0, v1 = self.duration_s, self.v0, self.v1
        acc = (v1 - v0) / T if T > 0 else 0.0
        x, y, th, kappa = self.path.at(v0 * e + 0.5 * acc * e * e)
        speed = v0 + acc * e
        c, s = math.cos(th), math.sin(th)
        return RefSample(np.array([x, y]), np.array([speed * c, speed * s]),
                         np.array([acc * c - speed * speed * kappa * s, acc * s + speed * speed * kappa * c]))


class Rejoin:
    """The reference of one vehicle with its rejoin logic (module docstring). One instance per control step."""

    def __init__(self, model: Any, reference: Any, limits: VehicleLimits, params: RejoinParams | None = None,
                 steer_hold_rad: float | None = None) -> None:
        self.model, self.reference, self.limits = model, reference, limits
        self.steer_hold_rad = steer_hold_rad  # Ackermann: the steering its filter lets it hold (max_curvature)
        self.params = params or RejoinParams()
        self.active = self.params.enabled and model.kind != "quadrotor"
        self.period_s: float | None = getattr(reference, "period_s", None)
        self.reset()

    def reset(self) -> None:
        """Back on the schedule (offset 0, rate 1), no bridge, no encounter remembered."""
        self.offset_s = 0.0
        self.rate = 1.0
        self.state = TRACKING
        self.bridge: Bridge | None = None
        self.rejoins = 0
        self._rate_dot = 0.0
        self._last_encounter_s = -math.inf
        self._t_prev = math.nan

    def encounter(self, t_s: float) -> None:
        """An obstacle row was on at mission time t (or the vehicle was handed back after a takeover)."""
        self._last_encounter_s = t_s

    # ------------------------------------------------------------------------------------------
    def sample(self, t_s: float, x: Array, encounter: bool) -> tuple[RefSample, float]:
        """The reference sample at mission time t for native state x, and the path's clock tau = t + offset (while
        bridging: the time the path resumes at, minus the bridge time left). ``encounter``: an obstacle row is on
        (the last filter result)."""
        if not self.active or not math.isfinite(t_s):
            return self.reference(t_s), t_s
        p = self.params
        dt = t_s - self._t_prev if math.isfinite(self._t_prev) else 0.0
        dt = dt if 0.0 <= dt < 1.0 else 0.0
        self._t_prev = t_s
        if encounter:
            self._last_encounter_s = t_s
        if self.state == BRIDGING:
            b = self.bridge
            assert b is not None
            if t_s < b.t0_s + b.duration_s and not encounter:
                return b.sample(t_s), t_s + self.offset_s
            self._end_bridge(b)  # at its end, or void: the filter turns the vehicle off it (planned anew after)
        if self.state == CATCHING_UP:
            self._catch_up(t_s, dt)
        tau = t_s + self.offset_s
        ref = self._retimed(tau)
        if not encounter and t_s - self._last_encounter_s <= p.window_s:
            q = np.asarray(ref.p, float)
            pos = self.model.position(x)
            if math.hypot(float(q[0] - pos[0]), float(q[1] - pos[1])) > p.trigger_m:
                b = self._plan(t_s, tau, x)
                if b is not None:
                    self.bridge, self.state, self.rate, self._rate_dot = b, BRIDGING, 1.0, 0.0
                    self.offset_s = b.tau_end - (b.t0_s + b.duration_s)
                    self.rejoins += 1
                    return b.sample(t_s), t_s + self.offset_s
        return ref, tau

    # ------------------------------------------------------------------------------------------
    def _retimed(self, tau: float) -> RefSample:
        """p_ref(tau) with the velocity and acceleration of the re-timed clock (rate r, r_dot)."""
        s = self.reference(tau)
        if self.rate == 1.0 and self._rate_dot == 0.0:
            return s
        r = self.rate
        return RefSample(s.p, r * np.asarray(s.v), r * r * np.asarray(s.a) + self._rate_dot * np.asarray(s.v))

    def _end_bridge(self, b: Bridge) -> None:
        self.offset_s = b.tau_end - (b.t0_s + b.duration_s)
        self.bridge = None
        if self.params.policy == "catch_up" and self.offset_s != 0.0:
            if self.period_s:
                P = float(self.period_s)
                self.offset_s = (self.offset_s + 0.5 * P) % P - 0.5 * P  # the nearest equivalent lag
            self.state = CATCHING_UP
        else:
            self.state = TRACKING

    def _catch_up(self, t_s: float, dt: float) -> None:
        p = self.params
        off = self.offset_s
        if abs(off) < 1e-4 and abs(self.rate - 1.0) < 1e-3:
            self.offset_s, self.rate, self._rate_dot, self.state = 0.0, 1.0, 0.0, TRACKING
            return
        speed_ref = float(np.hypot(*np.asarray(self.reference(t_s + off).v)))
        r_hi, r_lo = 1.0 + p.catch_up_rate, 1.0 - p.catch_up_rate
        if speed_ref > 1e-9:
            r_hi = min(r_hi, p.speed_margin * self.limits.v_max_mps / speed_ref)
            r_lo = max(r_lo, self.limits.v_min_mps / (p.speed_margin * speed_ref))
        r_hi, r_lo = max(r_hi, 1.0), min(r_lo, 1.0)
        target = min(r_hi, max(r_lo, 1.0 - p.catch_up_gain_per_s * off))
        step = p.rate_ramp_per_s * dt
        new = min(self.rate + step, max(self.rate - step, target))
        self._rate_dot = (new - self.rate) / dt if dt > 0 else 0.0
        self.rate = new
        new_off = off + (new - 1.0) * dt
        if new_off * off <= 0.0:  # crossed the schedule: on time again
            new_off = 0.0
        self.offset_s = new_off

    def _plan(self, t_s: float, tau: float, x: Array) -> Bridge | None:
        """The bridge to the path point reached soonest (module docstring, step 2), or None (no usable point)."""
        prm, lim = self.params, self.limits
        w = prm.search_s if not self.period_s else min(prm.search_s, 0.5 * float(self.period_s))
        taus = np.linspace(tau - w, tau + w, prm.search_points)
        s = self.reference(taus)
        q, vq = np.asarray(s.p, float), np.asarray(s.v, float)
        pos = np.asarray(self.model.position(x), float)
        vel = np.asarray(self.model.velocity(x), float)
        speed = float(math.hypot(vel[0], vel[1]))
        v0 = max(speed, lim.v_min_mps, 1e-3)
        heading = math.atan2(vel[1], vel[0]) if speed > 1e-3 else float(self.model.heading(x))
        v1 = np.hypot(vq[:, 0], vq[:, 1])
        ok = v1 > 1e-6
        if not ok.any():
            return None
        # one radius for every candidate: the tightest turn at the fastest end speed, with the margin
        k = float(np.asarray(max_curvature(self.model, lim, max(v0, float(v1[ok].max())), self.steer_hold_rad)))
        rho = 1.0 / (prm.curvature_margin * k)
        goals = np.stack([q[:, 0], q[:, 1], np.arctan2(vq[:, 1], vq[:, 0])], -1)
        length, word, seg = shortest_csc((float(pos[0]), float(pos[1]), heading), goals, rho)
        T = 2.0 * length / (v0 + np.maximum(v1, 1e-6))
        cost = T + 0.01 * np.abs(taus - tau)
        cost[~ok | ~np.isfinite(length)] = np.inf
        i = int(np.argmin(cost))
        if not math.isfinite(cost[i]):
            return None
        path = DubinsPath((float(pos[0]), float(pos[1]), heading), rho, int(word[i]), tuple(float(v) for v in seg[i]))
        return Bridge(t_s, float(T[i]), float(taus[i]), path, v0, float(v1[i]))
