"""Pure tests of the vehicle adapters: telemetry -> native state, u* -> the flavour's setpoint.

The closed-loop checks of the same conversions against the emulator over real UDP are in
tests/test_mission_closed_loop.py; here each conversion is checked against the model equations
(control.models) and the frame rules (links.frames), never against hard-coded numbers alone.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.limits import VehicleLimits
from control.models import Ackermann, Unicycle
from links.frames import enu_to_ned, ned_to_enu, yaw_rate_ned_to_enu
from links.vehicle_link import Telemetry
from mission.vehicles import make_adapter
from mission.vehicles.ackermann import AckermannAdapter
from mission.vehicles.base import (
    FRAME_BODY_NED,
    FRAME_LOCAL_NED,
    IGNORE_ACC,
    IGNORE_AZ,
    IGNORE_POS,
    IGNORE_VEL,
    IGNORE_X,
    IGNORE_Y,
    IGNORE_YAW,
    IGNORE_YAW_RATE,
    IGNORE_Z,
    AdapterParams,
    Setpoint,
)
from mission.vehicles.diffdrive import DiffDriveAdapter
from mission.vehicles.quadrotor import QuadrotorAdapter
from mission.vehicles.rover import SpeedIntegrator, signed_speed

DT = 0.02


def tel(p=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), yaw=0.0, rate=0.0, t=1.0) -> Telemetry:
    return Telemetry(p_enu_m=tuple(map(float, p)), v_enu_mps=tuple(map(float, v)), yaw_enu_rad=float(yaw),
                     yaw_rate_enu_radps=float(rate), t_position_mono_s=t, t_attitude_mono_s=t)


def ignored(mask: int, bits: int) -> bool:
    return mask & bits == bits


# ---------------------------------------------------------------- quadrotor


def test_quad_state_is_enu_position_and_velocity() -> None:
    a = QuadrotorAdapter("px4")
    x = a.state(tel(p=(1.0, 2.0, 1.5), v=(0.3, -0.4, 0.1)), DT)
    np.testing.assert_allclose(x, [1.0, 2.0, 0.3, -0.4])
    np.testing.assert_allclose(a.model.position(x), [1.0, 2.0])
    np.testing.assert_allclose(a.model.velocity(x), [0.3, -0.4])


def test_quad_px4_setpoint_is_accel_xy_plus_position_z() -> None:
    params = AdapterParams(altitude_m=1.7)
    a = QuadrotorAdapter("px4", params)
    u = np.array([0.5, -1.25])  # ENU: east +0.5, north -1.25
    sp = a.command(u, a.state(tel(p=(0, 0, 1.7)), DT), tel(p=(0, 0, 1.7)), DT)
    assert sp.coordinate_frame == FRAME_LOCAL_NED and sp.type_mask == 0xD3B
    # position x, y, velocity, z-accel and both yaws ignored; position z and accel x, y used
    assert ignored(sp.type_mask, IGNORE_X | IGNORE_Y | IGNORE_VEL | IGNORE_AZ | IGNORE_YAW | IGNORE_YAW_RATE)
    assert not sp.type_mask & (IGNORE_Z | 64 | 128)
    np.testing.assert_allclose(ned_to_enu(sp.a_ned_mps2)[:2], u)  # the only frame change: links.frames
    assert sp.afx == pytest.approx(u[1]) and sp.afy == pytest.approx(u[0])  # NED x = north
    assert sp.z == pytest.approx(-1.7)  # NED z down
    assert a.accepts(sp)


def test_quad_ardupilot_is_accel_only_with_altitude_hold() -> None:
    params = AdapterParams(altitude_m=2.0)
    a = QuadrotorAdapter("ardupilot", params)
    u = np.array([0.2, 0.1])
    low = tel(p=(0, 0, 1.5), v=(0, 0, 0))  # 0.5 m below: must push up (NED z accel < 0)
    sp = a.command(u, a.state(low, DT), low, DT)
    assert sp.type_mask == 0xC3F and sp.coordinate_frame == FRAME_LOCAL_NED
    assert ignored(sp.type_mask, IGNORE_POS | IGNORE_VEL | IGNORE_YAW | IGNORE_YAW_RATE)
    assert not sp.type_mask & IGNORE_ACC
    assert sp.afz < 0.0
    np.testing.assert_allclose(ned_to_enu(sp.a_ned_mps2)[:2], u)
    high_rising = tel(p=(0, 0, 2.5), v=(0, 0, 0.5))
    assert a.command(u, a.state(high_rising, DT), high_rising, DT).afz > 0.0  # above and climbing: push down
    at_alt = tel(p=(0, 0, 2.0))
    assert a.command(u, a.state(at_alt, DT), at_alt, DT).afz == pytest.approx(0.0, abs=1e-12)
    assert a.accepts(sp)


def test_ardupilot_copter_rule_rejects_mixed_groups() -> None:
    copter = QuadrotorAdapter("ardupilot")
    px4 = QuadrotorAdapter("px4")
    mixed = Setpoint(FRAME_LOCAL_NED, 0xD3B)  # accel x,y + position z: fine for PX4 only
    assert px4.accepts(mixed) and not copter.accepts(mixed)
    assert copter.accepts(copter.brake(tel(p=(0, 0, 1.0))))
    assert px4.accepts(px4.brake(None))


def test_quad_brake_is_zero_velocity() -> None:
    for flavour in ("px4", "ardupilot"):
        sp = QuadrotorAdapter(flavour, AdapterParams(altitude_m=2.0)).brake(tel(p=(0, 0, 1.0)))
        assert sp.vx == 0.0 and sp.vy == 0.0
        assert ignored(sp.type_mask, IGNORE_ACC) and not sp.type_mask & (8 | 16)
        assert sp.kind == "brake"
        assert sp.type_mask == 0xDC7  # velocity in all three axes: PX4 and ArduCopter both take it
        # 1 m below the held altitude: climb back (NED vz < 0), bounded
        assert -0.5 - 1e-12 <= sp.vz < 0.0


# ---------------------------------------------------------------- rover helpers


def test_signed_speed_sign_follows_heading() -> None:
    assert signed_speed(np.array([0.0, 0.5]), math.pi / 2) == pytest.approx(0.5)
    assert signed_speed(np.array([0.0, -0.5]), math.pi / 2) == pytest.approx(-0.5)
    assert signed_speed(np.array([0.3, 0.4]), 0.1) == pytest.approx(0.5)


def test_speed_integrator_integrates_and_anchors() -> None:
    params = AdapterParams(limits=VehicleLimits(v_min_mps=0.1, v_max_mps=2.0), speed_lead_s=0.0, windup_speed_mps=0.3)
    s = SpeedIntegrator(params)
    s.reset(0.5)
    v = 0.5
    for _ in range(10):  # the vehicle follows exactly: pure integration
        v_sp = s.step(1.0, v, DT)
        v = s.v_cmd_mps
    assert v == pytest.approx(0.5 + 10 * DT * 1.0)
    assert v_sp == pytest.approx(v - 0.5 * DT)  # no lead: the mid-period value
    for _ in range(100):  # the vehicle stays at 0.7: the command may not run away beyond the windup
        s.step(1.0, 0.7, DT)
    assert s.v_cmd_mps == pytest.approx(1.0)
    for _ in range(500):
        s.step(5.0, 5.0, DT)  # never beyond v_max
    assert s.v_cmd_mps == pytest.approx(2.0)
    for _ in range(500):
        s.step(-5.0, 0.0, DT)  # and never reversing
    assert s.v_cmd_mps == 0.0


def test_speed_lead_cancels_a_first_order_speed_loop() -> None:
    """With v_sp = v_int + tau u1, a first-order loop v_dot = (v_sp - v) / tau realises v_dot = u1 exactly."""
    tau = 0.25
    params = AdapterParams(limits=VehicleLimits(v_max_mps=3.0), speed_lead_s=tau)
    s = SpeedIntegrator(params)
    s.reset(1.0)
    v = 1.0
    u1 = 0.8
    sub = 20
    for _ in range(50):
        v_sp = s.step(u1, v, DT)
        for _ in range(sub):  # the loop integrated finely over the period
            v += DT / sub * (v_sp - v) / tau
    assert v == pytest.approx(1.0 + 50 * DT * u1, abs=1e-3)  # without the lead: 0.2 behind


# ---------------------------------------------------------------- differential drive


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_diffdrive_state_and_setpoint(flavour: str) -> None:
    params = AdapterParams(limits=VehicleLimits(v_min_mps=0.05, v_max_mps=0.3, yaw_rate_max_radps=2.0),
                           speed_lead_s=0.0, heading_lead_s=0.0)
    a = DiffDriveAdapter(flavour, params)
    th = 0.7
    t0 = tel(p=(1.0, 2.0, 0.0), v=(0.2 * math.cos(th), 0.2 * math.sin(th), 0.0), yaw=th, rate=0.3)
    a.reset(t0)
    x = a.state(t0, DT)
    np.testing.assert_allclose(x, [1.0, 2.0, th, 0.2])
    np.testing.assert_allclose(Unicycle().velocity(x), t0.v_enu_mps[:2])
    u = np.array([0.5, 0.4])  # v_dot, theta_dot (ENU, CCW)
    sp = a.command(u, x, t0, DT)
    v_sp = 0.2 + 0.5 * DT / 2  # mid-period value of the integrated speed
    assert a.accepts(sp) and ignored(sp.type_mask, IGNORE_ACC | IGNORE_POS | IGNORE_YAW)
    if flavour == "ardupilot":
        assert sp.coordinate_frame == FRAME_BODY_NED and sp.type_mask == 0x5C7
        assert sp.vx == pytest.approx(v_sp) and sp.vy == 0.0
        assert yaw_rate_ned_to_enu(sp.yaw_rate) == pytest.approx(0.4)
        assert sp.yaw_rate < 0.0  # NED yaw rate is clockwise-positive
    else:
        assert sp.coordinate_frame == FRAME_LOCAL_NED and sp.type_mask == 0xDC7
        v_enu = ned_to_enu(sp.v_ned_mps)
        assert math.hypot(v_enu[0], v_enu[1]) == pytest.approx(v_sp)
        assert math.atan2(v_enu[1], v_enu[0]) == pytest.approx(th + 0.4 * DT)


def test_diffdrive_px4_heading_lead_matches_a_p_heading_loop() -> None:
    """heading_sp = heading_int + rate / k makes a P heading loop of gain k turn at the commanded rate."""
    k = 2.0
    params = AdapterParams(heading_lead_s=1.0 / k, speed_lead_s=0.0, limits=VehicleLimits(v_max_mps=1.0))
    a = DiffDriveAdapter("px4", params)
    th = 0.2
    t0 = tel(v=(0.5 * math.cos(th), 0.5 * math.sin(th), 0), yaw=th)
    a.reset(t0)
    r_cmd = 0.6
    sp = a.command(np.array([0.0, r_cmd]), a.state(t0, DT), t0, DT)
    v = ned_to_enu(sp.v_ned_mps)
    heading_sp = math.atan2(v[1], v[0])
    assert k * (heading_sp - th) == pytest.approx(r_cmd * (1 + k * DT), rel=1e-6)


# ---------------------------------------------------------------- Ackermann


def test_steer_yaw_rate_round_trip() -> None:
    m = Ackermann()
    for d3 in np.linspace(-0.4, 0.4, 17):
        for v in (0.3, 1.0, 2.5, -0.8):
            r = m.yaw_rate(v, float(d3))
            # Eq. eqn: ackermann drive: delta1_dot of the model's native dynamics
            xdot = m.native_dynamics(np.array([0, 0, 0.3, v, d3]), np.zeros(2))
            assert r == pytest.approx(float(xdot[2]))
            assert m.steer_for_yaw_rate(r, v, 0.4) == pytest.approx(float(d3), abs=1e-9)
    assert m.steer_for_yaw_rate(100.0, 0.5, 0.4) == pytest.approx(0.4)  # clipped at the stop


def test_ackermann_state_from_telemetry_of_the_true_model() -> None:
    """Telemetry generated from the native model: the adapter recovers p, delta1, v and delta3."""
    m = Ackermann()
    x_true = np.array([1.0, 2.0, 0.4, 1.2, 0.25])
    v_enu = m.velocity(x_true)
    rate = float(m.native_dynamics(x_true, np.zeros(2))[2])
    params = AdapterParams(limits=VehicleLimits(v_min_mps=0.25, v_max_mps=3.0), steer_fusion_gain=0.2)
    a = AckermannAdapter("ardupilot", params)
    t0 = tel(p=(1.0, 2.0, 0.0), v=(v_enu[0], v_enu[1], 0.0), yaw=0.4, rate=rate)
    a.reset(t0, steer_rad=0.0)
    for _ in range(80):  # the fused estimate converges to the yaw-rate measurement
        x = a.state(t0, DT)
    np.testing.assert_allclose(x[:4], x_true[:4], atol=1e-9)
    assert x[4] == pytest.approx(0.25, abs=1e-6)
    np.testing.assert_allclose(m.velocity(x), v_enu, atol=1e-9)


def test_ackermann_below_fusion_speed_trusts_the_command() -> None:
    a = AckermannAdapter("px4", AdapterParams(steer_fusion_min_speed_mps=0.2))
    t0 = tel(v=(0.05, 0, 0), rate=1.0)  # slow: the yaw rate says nothing
    a.reset(t0, steer_rad=0.1)
    assert a.state(t0, DT)[4] == pytest.approx(0.1)
    assert math.isnan(a.steer_measured_rad)


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_ackermann_command_integrates_u(flavour: str) -> None:
    m = Ackermann()
    lim = VehicleLimits(v_min_mps=0.25, v_max_mps=3.0, steer_max_rad=0.4, steer_rate_max_radps=3.0)
    params = AdapterParams(limits=lim, speed_lead_s=0.0, steer_lead_s=0.0, heading_lead_s=0.0, steer_fusion_gain=0.0)
    a = AckermannAdapter(flavour, params)
    yaw = 1.0
    t0 = tel(v=(1.0 * math.cos(yaw), 1.0 * math.sin(yaw), 0), yaw=yaw)
    a.reset(t0, steer_rad=0.0)
    u = np.array([0.5, 2.0])  # v_dot, delta3_dot
    x = a.state(t0, DT)
    sp = a.command(u, x, t0, DT)
    assert a.steer_estimate_rad == pytest.approx(2.0 * DT)
    assert a.speed_command_mps == pytest.approx(1.0 + 0.5 * DT)
    r_expected = m.yaw_rate(1.0, 2.0 * DT)  # the measured speed, as the autopilot inverts
    assert a.accepts(sp)
    if flavour == "ardupilot":
        assert (sp.coordinate_frame, sp.type_mask) == (FRAME_BODY_NED, 0x5C7)
        assert yaw_rate_ned_to_enu(sp.yaw_rate) == pytest.approx(r_expected)
        assert sp.vx == pytest.approx(1.0 + 0.5 * DT / 2)
    else:
        assert (sp.coordinate_frame, sp.type_mask) == (FRAME_LOCAL_NED, 0xDC7)
        v = ned_to_enu(sp.v_ned_mps)
        assert math.atan2(v[1], v[0]) == pytest.approx(yaw + r_expected * DT)
    for _ in range(100):  # steering saturates at the stop
        a.command(u, x, t0, DT)
    assert a.steer_estimate_rad == pytest.approx(0.4)


def test_make_adapter_and_frames_round_trip() -> None:
    for kind in ("quadrotor", "ackermann", "diffdrive"):
        for flavour in ("px4", "ardupilot"):
            assert make_adapter(kind, flavour).kind == kind
    with pytest.raises(ValueError, match="flavour"):
        make_adapter("quadrotor", "betaflight")
    with pytest.raises(ValueError, match="kind"):
        make_adapter("boat", "px4")
    np.testing.assert_allclose(ned_to_enu(enu_to_ned([1.0, 2.0, 3.0])), [1.0, 2.0, 3.0])


def test_rover_brakes_are_accepted_zero_speed() -> None:
    for cls in (AckermannAdapter, DiffDriveAdapter):
        for flavour in ("px4", "ardupilot"):
            a = cls(flavour)
            sp = a.brake(None)
            assert a.accepts(sp) and sp.kind == "brake"
            assert sp.vx == sp.vy == sp.vz == sp.yaw_rate == 0.0
    # ArduRover drops anything that does not ignore acceleration (MAVLINK.md A.4)
    assert not AckermannAdapter("ardupilot").accepts(Setpoint(FRAME_LOCAL_NED, 0xC3F))


def test_non_positive_period_is_rejected() -> None:
    a = DiffDriveAdapter("px4")
    t0 = tel(v=(0.1, 0, 0))
    with pytest.raises(ValueError, match="dt_s"):
        a.command(np.zeros(2), a.state(t0, DT), t0, 0.0)
