"""One adapter per vehicle kind: telemetry -> model state, filtered u* -> the flavour's typed ENU setpoint."""

from __future__ import annotations

from mission.vehicles.base import AdapterParams, Telemetry, VehicleAdapter


def make_adapter(kind: str, flavour: str, params: AdapterParams | None = None,
                 l_f_m: float = 0.17145, l_r_m: float = 0.15875) -> VehicleAdapter:
    """The adapter of a vehicle kind ('quadrotor', 'ackermann', 'diffdrive') for an autopilot flavour
    ('px4', 'ardupilot', or 'model' for the perfect autopilot)."""
    if kind == "quadrotor":
        from mission.vehicles.quadrotor import QuadrotorAdapter

        return QuadrotorAdapter(flavour, params)
    if kind == "ackermann":
        from mission.vehicles.ackermann import AckermannAdapter

        return AckermannAdapter(flavour, params, l_f_m=l_f_m, l_r_m=l_r_m)
    if kind == "diffdrive":
        from mission.vehicles.diffdrive import DiffDriveAdapter

        return DiffDriveAdapter(flavour, params)
    raise ValueError(f"unknown vehicle kind {kind!r}: expected 'quadrotor', 'ackermann' or 'diffdrive'")


__all__ = ["AdapterParams", "Telemetry", "VehicleAdapter", "make_adapter"]
