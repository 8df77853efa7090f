"""links.frames: the one ENU<->NED conversion, checked against its definition and round trips."""

import math

import numpy as np
import pytest

from links import frames


def test_vector_swap_matches_design_definition() -> None:
    v_enu = np.array([1.0, 2.0, 3.0])  # 1 m east, 2 m north, 3 m up
    v_ned = frames.enu_to_ned(v_enu)
    assert v_ned.tolist() == [2.0, 1.0, -3.0]
    assert frames.ned_to_enu(v_ned).tolist() == v_enu.tolist()


def test_planar_and_batched_vectors() -> None:
    batch = np.arange(12.0).reshape(4, 3)
    assert np.allclose(frames.ned_to_enu(frames.enu_to_ned(batch)), batch)
    assert frames.enu_to_ned([3.0, 4.0]).tolist() == [4.0, 3.0]


@pytest.mark.parametrize(
    "yaw_enu, yaw_ned",
    [(0.0, math.pi / 2), (math.pi / 2, 0.0), (math.pi, -math.pi / 2), (-math.pi / 2, math.pi)],
)
def test_yaw_conversion(yaw_enu: float, yaw_ned: float) -> None:
    assert frames.wrap_pi(frames.yaw_enu_to_ned(yaw_enu) - yaw_ned) == pytest.approx(0.0, abs=1e-12)
    assert frames.wrap_pi(frames.yaw_ned_to_enu(yaw_ned) - yaw_enu) == pytest.approx(0.0, abs=1e-12)


def test_heading_points_along_velocity_in_both_frames() -> None:
    rng = np.random.default_rng(3)
    for yaw_enu in rng.uniform(-math.pi, math.pi, 50):
        v_enu = np.array([math.cos(yaw_enu), math.sin(yaw_enu), 0.0])
        v_ned = frames.enu_to_ned(v_enu)
        yaw_ned = frames.yaw_enu_to_ned(yaw_enu)
        assert math.atan2(v_ned[1], v_ned[0]) == pytest.approx(yaw_ned, abs=1e-9) or abs(
            frames.wrap_pi(math.atan2(v_ned[1], v_ned[0]) - yaw_ned)) < 1e-9


def test_quaternion_yaw_round_trip() -> None:
    for yaw in np.linspace(-3.0, 3.0, 13):
        assert frames.yaw_from_quat_wxyz(frames.quat_wxyz_from_yaw_enu(yaw)) == pytest.approx(yaw, abs=1e-12)
        q = frames.quat_wxyz_from_euler_ned(0.0, 0.0, yaw)
        assert frames.yaw_from_quat_wxyz(q) == pytest.approx(yaw, abs=1e-12)
        assert np.linalg.norm(q) == pytest.approx(1.0)
