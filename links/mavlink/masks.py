"""SET_POSITION_TARGET_LOCAL_NED type_mask values, named after what they command (docs/mavlink.md, "Offboard / guided setpoints").

A set bit means "ignore this field": bits 0-2 position x/y/z, 3-5 velocity, 6-8 acceleration,
9 force, 10 yaw, 11 yaw rate.
"""

from __future__ import annotations

IGNORE_PX, IGNORE_PY, IGNORE_PZ = 1 << 0, 1 << 1, 1 << 2
IGNORE_VX, IGNORE_VY, IGNORE_VZ = 1 << 3, 1 << 4, 1 << 5
IGNORE_AX, IGNORE_AY, IGNORE_AZ = 1 << 6, 1 << 7, 1 << 8
FORCE_SET = 1 << 9
IGNORE_YAW = 1 << 10
IGNORE_YAW_RATE = 1 << 11

IGNORE_POS = IGNORE_PX | IGNORE_PY | IGNORE_PZ
IGNORE_VEL = IGNORE_VX | IGNORE_VY | IGNORE_VZ
IGNORE_ACC = IGNORE_AX | IGNORE_AY | IGNORE_AZ

#: acceleration x, y, z only (MAVSDK set_acceleration_ned; ArduCopter's accel-only branch)
MASK_ACCEL_ONLY = IGNORE_POS | IGNORE_VEL | IGNORE_YAW | IGNORE_YAW_RATE  # 0xC3F
#: acceleration x, y plus position z (PX4 per-axis; the altitude-held quadrotor, docs/mavlink.md)
MASK_ACCEL_XY_POS_Z = IGNORE_PX | IGNORE_PY | IGNORE_VEL | IGNORE_AZ | IGNORE_YAW | IGNORE_YAW_RATE  # 0xD3B
#: velocity x, y, z plus yaw (MAVSDK set_velocity_ned)
MASK_VEL_YAW = IGNORE_POS | IGNORE_ACC | IGNORE_YAW_RATE  # 0x9C7
#: velocity x, y, z only
MASK_VEL_ONLY = IGNORE_POS | IGNORE_ACC | IGNORE_YAW | IGNORE_YAW_RATE  # 0xDC7
#: velocity plus yaw rate; with frame BODY_NED (8) the "speed + turn rate" of rovers (MAVSDK set_velocity_body)
MASK_BODY_VEL_YAWRATE = IGNORE_POS | IGNORE_ACC | IGNORE_YAW  # 0x5C7
#: position plus yaw (MAVSDK set_position_ned)
MASK_POS_YAW = IGNORE_VEL | IGNORE_ACC | IGNORE_YAW_RATE  # 0x9F8

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_NED = 8

assert MASK_ACCEL_ONLY == 0xC3F and MASK_BODY_VEL_YAWRATE == 0x5C7 and MASK_VEL_YAW == 0x9C7 and MASK_POS_YAW == 0x9F8
