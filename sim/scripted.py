"""Scripted obstacle motion: the ground truth of the moving obstacles (Assumption ``ass:obstacle_motion``).

Used by `coneguard simulate` and by the emulator's mocap. Each motion gives position, velocity and
acceleration (ENU, m, m/s, m/s^2) at time t; `from_spec` builds one from a config table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Protocol

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


class ObstacleMotion(Protocol):
    def state(self, t_s: float) -> tuple[Array, Array, Array]:
        """(p_enu_m, v_enu_mps, a_enu_mps2), each shape (2,)."""
        ...


@dataclass(frozen=True)
class ConstantVelocity:
    """p(t) = p0 + v t (linear motion, obstacle acceleration 0)."""

    p0_enu_m: tuple[float, float]
    v_enu_mps: tuple[float, float]

    def state(self, t_s: float) -> tuple[Array, Array, Array]:
        p0, v = np.asarray(self.p0_enu_m, float), np.asarray(self.v_enu_mps, float)
        return p0 + v * t_s, v.copy(), np.zeros(2)


@dataclass(frozen=True)
class Circle:
    """p(t) = c + R [cos(omega t + theta0), sin(omega t + theta0)]; speed |omega| R.

    The paper's TurtleBot obstacle: c = (2.5, 1.75), R = 0.8 m, omega = 0.2 rad/s (v_obs = 0.16 m/s).
    """

    center_enu_m: tuple[float, float]
    radius_m: float
    omega_radps: float
    theta0_rad: float = 0.0

    def state(self, t_s: float) -> tuple[Array, Array, Array]:
        c = np.asarray(self.center_enu_m, float)
        th = self.omega_radps * t_s + self.theta0_rad
        e = np.array([math.cos(th), math.sin(th)])
        de = np.array([-math.sin(th), math.cos(th)])
        w = self.omega_radps
        return c + self.radius_m * e, self.radius_m * w * de, -self.radius_m * w * w * e


@dataclass(frozen=True)
class Waypoints:
    """Piecewise-linear motion through waypoints at constant speed, looping if ``loop``; a = 0 on segments."""

    points_enu_m: tuple[tuple[float, float], ...]
    speed_mps: float
    loop: bool = True

    def state(self, t_s: float) -> tuple[Array, Array, Array]:
        pts = np.asarray(self.points_enu_m, float)
        if self.loop:
            pts = np.vstack([pts, pts[:1]])
        seg = np.diff(pts, axis=0)
        lengths = np.linalg.norm(seg, axis=1)
        total = float(lengths.sum())
        if total == 0.0 or self.speed_mps == 0.0:
            return pts[0].copy(), np.zeros(2), np.zeros(2)
        s = self.speed_mps * t_s
        s = s % total if self.loop else min(s, total)
        cum = np.concatenate([[0.0], np.cumsum(lengths)])
        i = int(min(np.searchsorted(cum, s, side="right") - 1, len(lengths) - 1))
        u = seg[i] / lengths[i] if lengths[i] > 0 else np.zeros(2)
        p = pts[i] + u * (s - cum[i])
        moving = self.loop or s < total
        return p, (u * self.speed_mps if moving else np.zeros(2)), np.zeros(2)


@dataclass(frozen=True)
class Static:
    p_enu_m: tuple[float, float]

    def state(self, t_s: float) -> tuple[Array, Array, Array]:
        return np.asarray(self.p_enu_m, float), np.zeros(2), np.zeros(2)


def from_spec(spec: Mapping[str, Any]) -> ObstacleMotion:
    """Build a motion from a config table: {"motion": "constant_velocity"|"circle"|"waypoints"|"static", ...}.

    Keys: constant_velocity: p0_enu_m, v_enu_mps; circle: center_enu_m, path_radius_m, omega_radps, theta0_rad;
    waypoints: points_enu_m, speed_mps, loop; static: p_enu_m. Config validation happens in mission.config;
    this raises ValueError naming the key if something is missing.
    """
    kind = spec.get("motion")
    try:
        if kind == "constant_velocity":
            return ConstantVelocity(tuple(spec["p0_enu_m"]), tuple(spec["v_enu_mps"]))
        if kind == "circle":
            return Circle(tuple(spec["center_enu_m"]), float(spec["path_radius_m"]), float(spec["omega_radps"]),
                          float(spec.get("theta0_rad", 0.0)))
        if kind == "waypoints":
            return Waypoints(tuple(tuple(p) for p in spec["points_enu_m"]), float(spec["speed_mps"]),
                             bool(spec.get("loop", True)))
        if kind == "static":
            return Static(tuple(spec["p_enu_m"]))
    except KeyError as exc:
        raise ValueError(f"obstacle motion {kind!r} needs key {exc.args[0]!r}") from None
    raise ValueError(f"unknown obstacle motion {kind!r}: expected constant_velocity, circle, waypoints or static")


def motion_states(motion: ObstacleMotion, t_s: Array) -> tuple[Array, Array, Array]:
    """(p, v, a) of a scripted motion at an array of times, each (K, 2); closed forms where known."""
    t = np.asarray(t_s, float)
    if isinstance(motion, Circle):
        th = motion.omega_radps * t + motion.theta0_rad
        e = np.stack([np.cos(th), np.sin(th)], -1)
        de = np.stack([-np.sin(th), np.cos(th)], -1)
        c = np.asarray(motion.center_enu_m, float)
        w, r = motion.omega_radps, motion.radius_m
        return c + r * e, r * w * de, -r * w * w * e
    if isinstance(motion, ConstantVelocity):
        p0, v = np.asarray(motion.p0_enu_m, float), np.asarray(motion.v_enu_mps, float)
        return p0 + v * t[:, None], np.broadcast_to(v, (t.size, 2)).copy(), np.zeros((t.size, 2))
    if isinstance(motion, Static):
        p = np.asarray(motion.p_enu_m, float)
        return np.broadcast_to(p, (t.size, 2)).copy(), np.zeros((t.size, 2)), np.zeros((t.size, 2))
    states = [motion.state(float(tk)) for tk in t]
    return tuple(np.array([s[i] for s in states]).reshape(t.size, 2) for i in range(3))  # type: ignore[return-value]
