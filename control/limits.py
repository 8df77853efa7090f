"""Vehicle limits shared by the SMC gain check, the safety filter's input box and soft barriers,
and the reference feasibility check. SI units, radians."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VehicleLimits:
    """Actuator and operating limits of one vehicle.

    u1 is the longitudinal (rovers) or x acceleration (quadrotor) and is boxed by ``accel_max_mps2``;
    u2 is the steering rate (Ackermann, ``steer_rate_max_radps``), the turn rate (diff drive,
    ``yaw_rate_max_radps``) or the y acceleration (quadrotor, ``accel_max_mps2``).
    ``v_min_mps`` is the forward-motion floor of the rovers (Assumption ``ass:forward_motion``).
    """

    v_min_mps: float = 0.0
    v_max_mps: float = 1.0
    accel_max_mps2: float = 2.0
    steer_max_rad: float = 0.4
    steer_rate_max_radps: float = 3.0
    yaw_rate_max_radps: float = 2.0

    def input_box(self, kind: str) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) bounds of u for a vehicle kind: the set U of Eq. ``eq:main_qp_tv``."""
        if kind == "quadrotor":
            hi = np.array([self.accel_max_mps2, self.accel_max_mps2])
        elif kind == "ackermann":
            hi = np.array([self.accel_max_mps2, self.steer_rate_max_radps])
        elif kind == "diffdrive":
            hi = np.array([self.accel_max_mps2, self.yaw_rate_max_radps])
        else:
            raise ValueError(f"unknown vehicle kind {kind!r}")
        return -hi, hi
