"""Flight-mode encodings of PX4 and ArduPilot (MAVLINK.md A.3).

PX4: ``custom_mode = main_mode << 16 | sub_mode << 24``; DO_SET_MODE carries (flags, main, sub).
ArduPilot: ``custom_mode`` is the mode number of the vehicle type (Copter vs Rover tables);
DO_SET_MODE carries (flags, number, 0).

Names are upper-case strings. Besides the autopilots' own names, three role names are
understood by :func:`encode_mode` for every flavour: ``"OFFBOARD_ROLE"`` (PX4 OFFBOARD, ArduPilot
GUIDED), ``"HOLD_ROLE"`` (PX4 AUTO.LOITER, ArduCopter BRAKE, ArduRover HOLD) and ``"LAND_ROLE"``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from links.errors import LinkConfigError


class Flavour(str, Enum):
    """Autopilot family, from HEARTBEAT.autopilot."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"
    OTHER = "other"


MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12


def flavour_of(autopilot: int) -> Flavour:
    if autopilot == MAV_AUTOPILOT_PX4:
        return Flavour.PX4
    if autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return Flavour.ARDUPILOT
    return Flavour.OTHER


COPTER_TYPES = frozenset({2, 3, 4, 13, 14, 15, 29, 35})
ROVER_TYPES = frozenset({10, 11})

# PX4 (main, sub) -> name.  AUTO.LOITER is what MAVSDK calls HOLD; both names are accepted.
PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0),
    "ALTCTL": (2, 0),
    "POSCTL": (3, 0),
    "READY": (4, 1),
    "TAKEOFF": (4, 2),
    "HOLD": (4, 3),
    "MISSION": (4, 4),
    "RTL": (4, 5),
    "LAND": (4, 6),
    "FOLLOW_TARGET": (4, 8),
    "ACRO": (5, 0),
    "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
}
_PX4_ALIASES = {"LOITER": "HOLD", "AUTO.LOITER": "HOLD", "AUTO.LAND": "LAND", "AUTO.TAKEOFF": "TAKEOFF",
                "AUTO.RTL": "RTL", "AUTO.MISSION": "MISSION", "AUTO.READY": "READY", "POSITION": "POSCTL"}

ARDUCOPTER_MODES: dict[str, int] = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
    "CIRCLE": 7, "LAND": 9, "POSHOLD": 16, "BRAKE": 17, "GUIDED_NOGPS": 20, "SMART_RTL": 21,
    "FOLLOW": 23, "AUTO_RTL": 27,
}
ARDUROVER_MODES: dict[str, int] = {
    "MANUAL": 0, "ACRO": 1, "STEERING": 3, "HOLD": 4, "LOITER": 5, "FOLLOW": 6, "SIMPLE": 7,
    "AUTO": 10, "RTL": 11, "SMART_RTL": 12, "GUIDED": 15, "INITIALISING": 16,
}

OFFBOARD_ROLE = "OFFBOARD_ROLE"
HOLD_ROLE = "HOLD_ROLE"
LAND_ROLE = "LAND_ROLE"


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


def px4_main_sub(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def ardupilot_table(mav_type: int) -> dict[str, int]:
    if mav_type in ROVER_TYPES:
        return ARDUROVER_MODES
    if mav_type in COPTER_TYPES:
        return ARDUCOPTER_MODES
    raise LinkConfigError(f"no ArduPilot mode table for MAV_TYPE {mav_type}; supported: copters {sorted(COPTER_TYPES)}, rovers {sorted(ROVER_TYPES)}")


@dataclass(frozen=True, slots=True)
class ModeCommand:
    """Parameters of MAV_CMD_DO_SET_MODE (param1 flags are added by the caller: 1 | 128 if armed)."""

    name: str
    param2: float
    param3: float
    custom_mode: int


def _resolve_role(name: str, flavour: Flavour, mav_type: int) -> str:
    if name == OFFBOARD_ROLE:
        return "OFFBOARD" if flavour is Flavour.PX4 else "GUIDED"
    if name == HOLD_ROLE:
        if flavour is Flavour.PX4:
            return "HOLD"
        # MAVSDK 4.1.0 sends BRAKE for ArduCopter Hold (MAVLINK.md pitfall 9); rovers have HOLD.
        return "HOLD" if mav_type in ROVER_TYPES else "BRAKE"
    if name == LAND_ROLE:
        return "LAND"
    return name


def encode_mode(name: str, flavour: Flavour, mav_type: int) -> ModeCommand:
    """Mode name (or role) -> DO_SET_MODE parameters for this autopilot and vehicle type."""
    n = _resolve_role(name.strip().upper(), flavour, mav_type)
    if flavour is Flavour.PX4:
        n = _PX4_ALIASES.get(n, n)
        if n not in PX4_MODES:
            raise LinkConfigError(f"unknown PX4 mode {name!r}; allowed: {sorted(PX4_MODES)}")
        main, sub = PX4_MODES[n]
        return ModeCommand(n, float(main), float(sub), px4_custom_mode(main, sub))
    if flavour is Flavour.ARDUPILOT:
        table = ardupilot_table(mav_type)
        if n not in table:
            raise LinkConfigError(f"unknown ArduPilot mode {name!r} for MAV_TYPE {mav_type}; allowed: {sorted(table)}")
        return ModeCommand(n, float(table[n]), 0.0, table[n])
    raise LinkConfigError(f"cannot encode mode {name!r}: autopilot flavour unknown (heartbeat not seen or not PX4/ArduPilot)")


def decode_mode(custom_mode: int, flavour: Flavour, mav_type: int, base_mode: int = 1) -> str:
    """HEARTBEAT custom_mode -> mode name ("UNKNOWN(…)" if it is not in the tables)."""
    if not base_mode & 1:  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED missing: custom_mode is meaningless
        return "UNKNOWN"
    if flavour is Flavour.PX4:
        ms = px4_main_sub(custom_mode)
        for n, v in PX4_MODES.items():
            if v == ms or (ms[0] != 4 and v == (ms[0], 0)):
                return n
        return f"UNKNOWN({custom_mode})"
    if flavour is Flavour.ARDUPILOT:
        try:
            table = ardupilot_table(mav_type)
        except LinkConfigError:
            return f"UNKNOWN({custom_mode})"
        for n, v in table.items():
            if v == custom_mode:
                return n
    return f"UNKNOWN({custom_mode})"


def is_offboard(mode_name: str, flavour: Flavour) -> bool:
    """True when the mode accepts our setpoints (PX4 OFFBOARD, ArduPilot GUIDED)."""
    return mode_name == ("OFFBOARD" if flavour is Flavour.PX4 else "GUIDED")
