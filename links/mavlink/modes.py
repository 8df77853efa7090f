"""Flight-mode encoding by autopilot family and MAV_TYPE, over :mod:`links.mavlink.autopilots`.

The tables live in the autopilot descriptions; this module keeps the call shape the link and its
tests use (``encode_mode(name, family, mav_type)``) and three role names understood for every
firmware: ``"OFFBOARD_ROLE"`` (PX4 OFFBOARD, ArduPilot GUIDED), ``"HOLD_ROLE"`` (PX4 AUTO.LOITER,
ArduCopter BRAKE, ArduRover HOLD) and ``"LAND_ROLE"``.
"""

from __future__ import annotations

from links.errors import LinkConfigError
from links.mavlink.autopilots import (
    COPTER_TYPES,
    ROVER_TYPES,
    Autopilot,
    AutopilotFamily,
    ModeCommand,
    autopilot_for,
    family_of,
    px4_custom_mode,
    px4_main_sub,
    vehicle_class_of,
)

#: The one autopilot-family type of the project (the enum of :mod:`links.mavlink.autopilots`).
Flavour = AutopilotFamily
flavour_of = family_of

OFFBOARD_ROLE = "OFFBOARD_ROLE"
HOLD_ROLE = "HOLD_ROLE"
LAND_ROLE = "LAND_ROLE"

__all__ = ["COPTER_TYPES", "ROVER_TYPES", "Flavour", "ModeCommand", "HOLD_ROLE", "LAND_ROLE", "OFFBOARD_ROLE",
           "describe", "decode_mode", "encode_mode", "flavour_of", "px4_custom_mode", "px4_main_sub"]


def describe(flavour: AutopilotFamily, mav_type: int) -> Autopilot:
    """The autopilot description for a family and HEARTBEAT type; LinkConfigError if there is none."""
    if flavour is AutopilotFamily.OTHER:
        raise LinkConfigError("autopilot flavour unknown (heartbeat not seen or not PX4/ArduPilot)")
    cls = vehicle_class_of(mav_type)
    if cls is None:
        if flavour is AutopilotFamily.PX4:
            cls = "copter"  # PX4 uses one mode table for every airframe
        else:
            raise LinkConfigError(f"no ArduPilot mode table for MAV_TYPE {mav_type}; supported: copters "
                                  f"{sorted(COPTER_TYPES)}, rovers {sorted(ROVER_TYPES)}")
    return autopilot_for(flavour, cls)


def _resolve_role(name: str, ap: Autopilot) -> str:
    if name == OFFBOARD_ROLE:
        return ap.offboard_mode_name
    if name == HOLD_ROLE:
        return ap.hold_mode_name
    if name == LAND_ROLE:
        return ap.land_mode_name or "LAND"
    return name


def encode_mode(name: str, flavour: AutopilotFamily, mav_type: int) -> ModeCommand:
    """Mode name (or role) -> DO_SET_MODE parameters for this autopilot and vehicle type."""
    try:
        ap = describe(flavour, mav_type)
    except LinkConfigError as exc:
        raise LinkConfigError(f"cannot encode mode {name!r}: {exc}") from None
    return ap.encode_mode(_resolve_role(name.strip().upper(), ap))


def decode_mode(custom_mode: int, flavour: AutopilotFamily, mav_type: int, base_mode: int = 1) -> str:
    """HEARTBEAT custom_mode -> mode name ("UNKNOWN(…)" if it is not in the tables)."""
    if not base_mode & 1:  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED missing: custom_mode is meaningless
        return "UNKNOWN"
    try:
        ap = describe(flavour, mav_type)
    except LinkConfigError:
        return f"UNKNOWN({custom_mode})"
    return ap.decode_mode(custom_mode, base_mode)
