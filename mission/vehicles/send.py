"""Put an adapter's :class:`~mission.vehicles.base.Setpoint` on a vehicle link.

The MAVLink backend (``links.mavlink.Vehicle``) takes the message as is: frame, type_mask and NED
fields exactly as the adapter chose them, so what the autopilot receives is what the adapter (and
its tests) say. A backend without raw access (MAVSDK) gets the equivalent call of the
:class:`links.vehicle_link.VehicleLink` protocol, chosen by the mask (the fields go back to ENU
through :mod:`links.frames`; the backend converts them to NED again).
"""

from __future__ import annotations

import functools
import inspect
from typing import Any

from links.frames import ned_to_enu, yaw_rate_ned_to_enu
from mission.vehicles.base import (
    MASK_ACC_ONLY,
    MASK_ACC_XY_POS_Z,
    MASK_BODY_VEL_YAW_RATE,
    MASK_VEL_ONLY,
    MASK_VEL_POS_Z,
    Setpoint,
)


def has_raw_setpoints(link: Any) -> bool:
    """Whether ``link`` sends SET_POSITION_TARGET_LOCAL_NED with a caller-chosen mask (synchronously)."""
    return _raw_setpoints_type(type(link))


@functools.lru_cache(maxsize=None)
def _raw_setpoints_type(cls: type) -> bool:
    # a property of the backend class, asked on every tick: inspected once per class
    raw = getattr(cls, "send_position_target_local_ned", None)
    return raw is not None and not inspect.iscoroutinefunction(raw)


async def send_setpoint(link: Any, sp: Setpoint) -> None:
    """Send one setpoint; raises ValueError for a non-finite field or a mask no backend call expresses."""
    if not sp.is_finite():
        raise ValueError(f"refusing to send a non-finite setpoint: {sp}")
    if has_raw_setpoints(link):
        link.send_position_target_local_ned(
            sp.type_mask, sp.coordinate_frame, sp.p_ned_m, sp.v_ned_mps, sp.a_ned_mps2, sp.yaw, sp.yaw_rate
        )
        return
    mask = sp.type_mask
    if mask == MASK_ACC_XY_POS_Z:
        a = ned_to_enu(sp.a_ned_mps2)
        await link.send_accel_setpoint_enu([a[0], a[1]], z_enu_m=-sp.z)
    elif mask == MASK_ACC_ONLY:
        await link.send_accel_setpoint_enu(list(ned_to_enu(sp.a_ned_mps2)))
    elif mask in (MASK_VEL_ONLY, MASK_VEL_POS_Z) and sp.coordinate_frame == 1:
        await link.send_velocity_setpoint_enu(list(ned_to_enu(sp.v_ned_mps)))
    elif mask == MASK_BODY_VEL_YAW_RATE and sp.coordinate_frame == 8:
        await link.send_body_velocity_setpoint(sp.vx, yaw_rate_ned_to_enu(sp.yaw_rate))
    else:
        raise ValueError(f"setpoint mask 0x{mask:X} frame {sp.coordinate_frame} has no equivalent on {type(link).__name__}")
