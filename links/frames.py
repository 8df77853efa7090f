"""ENU <-> NED frame conversion: the only place in coneguard where frames change.

The control core, the mocap and the emulator physics use a planar world frame ENU
(x east, y north, z up, yaw counter-clockwise from +x; ROS REP 103). MAVLink local
frames are NED (x north, y east, z down, yaw clockwise from north).

    x_ned = y_enu,  y_ned = x_enu,  z_ned = -z_enu,  yaw_ned = pi/2 - yaw_enu

Body-frame quantities (FRD for MAVLink BODY_NED, FLU for ROS) map as
forward = forward, right = -left, down = -up, and rates about z change sign.
All functions accept array-likes with the 3 (or 2) components in the last axis.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Vec = NDArray[np.float64]

_SWAP3 = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def enu_to_ned(v_enu: ArrayLike) -> Vec:
    """Vector (position, velocity or acceleration) from ENU to NED; 2- or 3-vectors."""
    v = np.asarray(v_enu, dtype=float)
    if v.shape[-1] == 2:
        return v[..., ::-1].copy()
    return v @ _SWAP3.T


def ned_to_enu(v_ned: ArrayLike) -> Vec:
    """Vector from NED to ENU; the map is its own inverse."""
    return enu_to_ned(v_ned)


def enu_to_ned_xyz(x: float, y: float, z: float) -> tuple[float, float, float]:
    """One 3-vector ENU -> NED as floats (the per-message path: no array allocated)."""
    return (float(y), float(x), -float(z))


def ned_to_enu_xyz(x: float, y: float, z: float) -> tuple[float, float, float]:
    """One 3-vector NED -> ENU as floats (the map is its own inverse)."""
    return (float(y), float(x), -float(z))


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """Heading: ENU yaw (CCW from east) to NED yaw (CW from north), wrapped to (-pi, pi]."""
    return wrap_pi(math.pi / 2.0 - yaw_enu_rad)


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """Heading: NED yaw to ENU yaw, wrapped to (-pi, pi]."""
    return wrap_pi(math.pi / 2.0 - yaw_ned_rad)


def yaw_rate_enu_to_ned(yaw_rate_enu_radps: float) -> float:
    """Yaw rate about up (ENU, CCW positive) to yaw rate about down (NED, CW positive)."""
    return -yaw_rate_enu_radps


def yaw_rate_ned_to_enu(yaw_rate_ned_radps: float) -> float:
    """Yaw rate about down (NED) to yaw rate about up (ENU)."""
    return -yaw_rate_ned_radps


def quat_wxyz_from_yaw_enu(yaw_enu_rad: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a pure yaw rotation in ENU (body FLU to world ENU)."""
    half = 0.5 * yaw_enu_rad
    return (math.cos(half), 0.0, 0.0, math.sin(half))


def quat_wxyz_from_euler_ned(roll_rad: float, pitch_rad: float, yaw_ned_rad: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of body FRD to world NED, ZYX Euler (the MAVLink ATTITUDE_QUATERNION convention)."""
    cr, sr = math.cos(0.5 * roll_rad), math.sin(0.5 * roll_rad)
    cp, sp = math.cos(0.5 * pitch_rad), math.sin(0.5 * pitch_rad)
    cy, sy = math.cos(0.5 * yaw_ned_rad), math.sin(0.5 * yaw_ned_rad)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def yaw_from_quat_wxyz(q_wxyz: ArrayLike) -> float:
    """Yaw about z of a quaternion (w, x, y, z), in the frame the quaternion maps into."""
    w, x, y, z = (float(c) for c in q_wxyz)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def euler_flu_enu_to_frd_ned(roll_rad: float, pitch_rad: float, yaw_enu_rad: float) -> tuple[float, float, float]:
    """Attitude (roll, pitch, yaw) of a FLU body in ENU to the same attitude of the FRD body in NED.

    Roll keeps its sign (both rotate about forward, right wing down positive), pitch changes sign
    (nose-up is positive in FRD, negative about FLU's left axis), yaw is `yaw_enu_to_ned`.
    """
    return roll_rad, -pitch_rad, yaw_enu_to_ned(yaw_enu_rad)


def body_flu_to_frd(v_flu: ArrayLike) -> Vec:
    """Body vector FLU (forward, left, up) to FRD (forward, right, down); its own inverse."""
    v = np.asarray(v_flu, dtype=float)
    return v * np.array([1.0, -1.0, -1.0])


def body_frd_to_flu(v_frd: ArrayLike) -> Vec:
    """Body vector FRD to FLU (same map as `body_flu_to_frd`)."""
    return body_flu_to_frd(v_frd)


# ---- the 50 Hz telemetry path: several conversions in one call (the same operations as the functions above,
# in the same order, so the same floats; tests compare them)
_TWO_PI = 2.0 * math.pi
_HALF_PI = math.pi / 2.0


def ned_to_enu_position_velocity(x: float, y: float, z: float, vx: float, vy: float, vz: float
                                 ) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """:func:`ned_to_enu_xyz` of a position and of a velocity (LOCAL_POSITION_NED), in one call."""
    return (float(y), float(x), -float(z)), (float(vy), float(vx), -float(vz))


def yaw_and_rate_ned_to_enu(yaw_ned_rad: float, yaw_rate_ned_radps: float) -> tuple[float, float]:
    """(:func:`yaw_ned_to_enu`, :func:`yaw_rate_ned_to_enu`) of an ATTITUDE's yaw and yaw rate, in one call."""
    a = math.fmod(_HALF_PI - yaw_ned_rad + math.pi, _TWO_PI)
    if a <= 0.0:
        a += _TWO_PI
    return a - math.pi, -yaw_rate_ned_radps
