"""asyncio MAVLink 2 over UDP/serial with pymavlink as codec only.

* :class:`MavlinkLink` (``links.mavlink.link``): transport, heartbeat out, telemetry cache,
  message waits, commands with ACK registration/retries, SET_MESSAGE_INTERVAL, signing.
* :class:`Vehicle` (``links.mavlink.vehicle``): one autopilot on a link: modes, arm/disarm,
  takeoff/land, ENU setpoints, ENU telemetry snapshot; implements ``links.vehicle_link.VehicleLink``.
* ``links.mavlink.modes``: PX4/ArduPilot mode tables; ``links.mavlink.masks``: type_mask constants.
"""

from links.mavlink.link import (
    COMMAND_ACK_TIMEOUT_S,
    COMMAND_ATTEMPTS,
    HEARTBEAT_LOSS_S,
    HEARTBEAT_PERIOD_S,
    HEARTBEAT_WAIT_TIMEOUT_S,
    MESSAGE_WAIT_TIMEOUT_S,
    ONBOARD_HEARTBEAT,
    HeartbeatSpec,
    MavlinkLink,
    MessageStream,
    MessageWait,
    Received,
    Signing,
    message_id,
    open_link,
)
from links.mavlink.masks import (
    MASK_ACCEL_ONLY,
    MASK_ACCEL_XY_POS_Z,
    MASK_BODY_VEL_YAWRATE,
    MASK_POS_YAW,
    MASK_VEL_ONLY,
    MASK_VEL_YAW,
    MAV_FRAME_BODY_NED,
    MAV_FRAME_LOCAL_NED,
)
from links.mavlink.modes import Flavour, decode_mode, encode_mode
from links.mavlink.transport import LinkUrl, parse_url
from links.mavlink.vehicle import DEFAULT_STREAMS, UNUSED_STREAMS, Vehicle, connect_vehicle

__all__ = [
    "COMMAND_ACK_TIMEOUT_S", "COMMAND_ATTEMPTS", "DEFAULT_STREAMS", "UNUSED_STREAMS", "HEARTBEAT_LOSS_S", "HEARTBEAT_PERIOD_S",
    "HEARTBEAT_WAIT_TIMEOUT_S", "MASK_ACCEL_ONLY", "MASK_ACCEL_XY_POS_Z", "MASK_BODY_VEL_YAWRATE", "MASK_POS_YAW",
    "MASK_VEL_ONLY", "MASK_VEL_YAW", "MAV_FRAME_BODY_NED", "MAV_FRAME_LOCAL_NED", "MESSAGE_WAIT_TIMEOUT_S",
    "ONBOARD_HEARTBEAT", "Flavour", "HeartbeatSpec", "LinkUrl", "MavlinkLink", "MessageStream", "MessageWait", "Received", "Signing",
    "Vehicle", "connect_vehicle", "decode_mode", "encode_mode", "message_id", "open_link", "parse_url",
]
