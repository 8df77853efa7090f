"""Autopilot inner loops of the emulator: pure functions from a target and the true state to the
inputs of the paper's models (Eq. ``eqn: sys``), with the limits a real autopilot applies.

Nothing here keeps state or reads a clock; :mod:`sitl.vehicle` calls these once per physics
sub-step (zero-order hold over the sub-step) and integrates the result with RK4.

- Multicopter: a cascaded P (position) -> P (velocity) -> acceleration demand, limited in norm by
  the tilt limit (tan(tilt) = |a_xy| / g) and the acceleration limit; a vertical P-P altitude loop.
- Ackermann: the steering angle delta3 that yields a commanded yaw rate (control.models.Ackermann.steer_for_yaw_rate, the kinematic
  bicycle of Eq. ``eqn: ackermann drive`` (delta1_dot = v sin(delta2) / l_r,
  delta2 = atan(kappa tan delta3)), inverted for delta3; a slew-limited steering servo.
- Differential drive: wheel-speed limits |v +- omega track/2| <= wheel_speed_max.
- Rovers: a first-order speed loop with an acceleration limit (u1 = v_dot of the models).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from links.frames import wrap_pi

__all__ = ["G_MPS2", "wrap_pi", "clip_norm", "clip_norm_xy", "horizontal_accel_limit", "velocity_to_accel", "position_to_velocity",
           "tilt_from_accel", "altitude_to_vz", "vz_to_az", "speed_loop", "heading_to_yaw_rate", "steering_servo",
           "diffdrive_wheel_limit", "diffdrive_yaw_rate_limit"]

Array = NDArray[np.float64]
G_MPS2 = 9.80665


def clip_norm(v: Array, max_norm: float) -> Array:
    """Scale v down to norm max_norm if it is longer, keeping its direction."""
    n = float(np.hypot(v[0], v[1])) if v.shape[-1] == 2 else float(np.linalg.norm(v))
    if n > max_norm > 0.0:
        return v * (max_norm / n)
    if max_norm <= 0.0:
        return np.zeros_like(v)
    return v


def clip_norm_xy(x: float, y: float, max_norm: float) -> tuple[float, float]:
    """`clip_norm` of the 2-vector (x, y) on Python floats: the same operations (np.hypot, one scale
    factor), so the same numbers, without a numpy array per call (the emulator's per-vehicle hot path)."""
    n = float(np.hypot(x, y))
    if n > max_norm > 0.0:
        k = max_norm / n
        return x * k, y * k
    if max_norm <= 0.0:
        return 0.0, 0.0
    return x, y


def horizontal_accel_limit(accel_max_mps2: float, tilt_max_rad: float) -> float:
    """Largest horizontal acceleration a multicopter can command: min(a_max, g tan(tilt_max))."""
    return min(accel_max_mps2, G_MPS2 * math.tan(tilt_max_rad))


def velocity_to_accel(v_target: Array, v: Array, k_v_per_s: float, a_max: float) -> Array:
    """Velocity P loop: a = k_v (v_target - v), limited in norm to a_max (the tilt/accel limit)."""
    return clip_norm(k_v_per_s * (np.asarray(v_target, float) - v), a_max)


def position_to_velocity(p_target: Array, p: Array, k_p_per_s: float, v_max: float) -> Array:
    """Position P loop: v = k_p (p_target - p), limited in norm to the cruise speed v_max."""
    return clip_norm(k_p_per_s * (np.asarray(p_target, float) - p), v_max)


def tilt_from_accel(a_enu_xy: Array, yaw_enu_rad: float) -> tuple[float, float]:
    """(roll, pitch) of a multicopter producing horizontal acceleration a, FLU body in ENU.

    The thrust vector is (a_fwd, a_left, g) in the yawed frame, so tan(tilt) = |a| / g. FLU signs:
    pitch > 0 is nose down (accelerates forward), roll > 0 is right side down (accelerates right).
    NED/FRD (MAVLink ATTITUDE) uses roll_frd = roll_flu and pitch_frd = -pitch_flu.
    """
    c, s = math.cos(yaw_enu_rad), math.sin(yaw_enu_rad)
    a_fwd = c * float(a_enu_xy[0]) + s * float(a_enu_xy[1])
    a_left = -s * float(a_enu_xy[0]) + c * float(a_enu_xy[1])
    pitch = math.atan2(a_fwd, G_MPS2)
    roll = math.atan2(-a_left, math.hypot(a_fwd, G_MPS2))
    return roll, pitch


def altitude_to_vz(z_target_m: float, z_m: float, k_z_per_s: float, vz_up_max: float, vz_down_max: float) -> float:
    """Altitude P loop: vz = k_z (z_target - z), within [-vz_down_max, vz_up_max]."""
    return min(vz_up_max, max(-vz_down_max, k_z_per_s * (z_target_m - z_m)))


def vz_to_az(vz_target: float, vz: float, k_vz_per_s: float, az_max: float) -> float:
    """Vertical velocity P loop: az = k_vz (vz_target - vz) within +-az_max."""
    return min(az_max, max(-az_max, k_vz_per_s * (vz_target - vz)))


def speed_loop(v_target_mps: float, v_mps: float, tau_s: float, accel_max_mps2: float) -> float:
    """Rover speed loop, u1 = v_dot: first-order lag (v_target - v) / tau, limited to +-accel_max."""
    return min(accel_max_mps2, max(-accel_max_mps2, (v_target_mps - v_mps) / tau_s))


def heading_to_yaw_rate(heading_target_rad: float, heading_rad: float, k_per_s: float, yaw_rate_max: float) -> float:
    """Heading P loop: r = k wrap(psi_target - psi), within +-yaw_rate_max."""
    return min(yaw_rate_max, max(-yaw_rate_max, k_per_s * wrap_pi(heading_target_rad - heading_rad)))


def steering_servo(delta3_target_rad: float, delta3_rad: float, tau_s: float, rate_max_radps: float) -> float:
    """Steering servo, u2 = delta3_dot: (target - delta3) / tau within the slew limit +-rate_max."""
    return min(rate_max_radps, max(-rate_max_radps, (delta3_target_rad - delta3_rad) / tau_s))


def diffdrive_wheel_limit(v_mps: float, omega_radps: float, track_m: float, wheel_speed_max_mps: float) -> tuple[float, float]:
    """Scale (v, omega) so both wheel speeds v +- omega track/2 stay within +-wheel_speed_max.

    Both are scaled by the same factor, so the path curvature omega / v is kept (what a
    differential-drive controller such as PX4's does when a wheel saturates).
    """
    half = 0.5 * track_m
    peak = abs(v_mps) + abs(omega_radps) * half
    if peak <= wheel_speed_max_mps or peak == 0.0:
        return v_mps, omega_radps
    k = wheel_speed_max_mps / peak
    return v_mps * k, omega_radps * k


def diffdrive_yaw_rate_limit(v_mps: float, track_m: float, wheel_speed_max_mps: float) -> float:
    """Largest |omega| the wheels allow at the current speed v: (wheel_max - |v|) / (track/2), >= 0."""
    return max(0.0, (wheel_speed_max_mps - abs(v_mps)) / (0.5 * track_m))
