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
from links.frames import enu_to_ned, ned_to_enu
from links.vehicle_link import (
    AccelSetpoint,
    ModelInputSetpoint,
    SpeedYawRateSetpoint,
    Telemetry,
    VelocitySetpoint,
)
from mission.vehicles import make_adapter
from mission.vehicles.ackermann import AckermannAdapter
from mission.vehicles.base import AdapterParams
from mission.vehicles.diffdrive import DiffDriveAdapter
from mission.vehicles.quadrotor import QuadrotorAdapter
from mission.vehicles.rover import HeadingIntegrator, SpeedIntegrator, signed_speed

DT = 0.02


def tel(p=(0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), yaw=0.0, rate=0.0, t=1.0, steer=math.nan) -> Telemetry:
    return Telemetry(p_enu_m=tuple(map(float, p)), v_enu_mps=tuple(map(float, v)), yaw_enu_rad=float(yaw),
                     yaw_rate_enu_radps=float(rate), t_position_mono_s=t, t_attitude_mono_s=t, steer_rad=steer)


# ---------------------------------------------------------------- quadrotor


def test_quad_state_is_enu_position_and_velocity() -> None:
    a = QuadrotorAdapter("px4")
    x = a.state(tel(p=(1.0, 2.0, 1.5), v=(0.3, -0.4, 0.1)))
    np.testing.assert_allclose(x, [1.0, 2.0, 0.3, -0.4])
    np.testing.assert_allclose(a.model.position(x), [1.0, 2.0])
    np.testing.assert_allclose(a.model.velocity(x), [0.3, -0.4])


def test_quad_px4_setpoint_is_accel_xy_plus_altitude_in_enu() -> None:
    a = QuadrotorAdapter("px4", AdapterParams(altitude_m=1.7))
    u = np.array([0.5, -1.25])  # ENU: east +0.5, north -1.25
    t0 = tel(p=(0, 0, 1.7))
    sp = a.command(u, a.state(t0), t0, DT)
    assert sp == AccelSetpoint(0.5, -1.25, z_enu_m=1.7)  # ENU as computed: no frame change in the adapter
    assert a.accepts(sp)


@pytest.mark.parametrize("flavour,params", [("ardupilot", {}), ("px4", {"per_axis_accel": False})],
                         ids=["arducopter", "px4-over-mavsdk"])
def test_accel_only_autopilots_get_the_altitude_loop_in_enu(flavour: str, params: dict) -> None:
    a = QuadrotorAdapter(flavour, AdapterParams(altitude_m=2.0, **params))
    u = np.array([0.2, 0.1])
    low = tel(p=(0, 0, 1.5), v=(0, 0, 0))  # 0.5 m below: must push up (ENU a_up > 0)
    sp = a.command(u, a.state(low), low, DT)
    assert isinstance(sp, AccelSetpoint) and sp.z_enu_m is None
    assert (sp.ax_enu_mps2, sp.ay_enu_mps2) == (0.2, 0.1)
    assert sp.a_up_mps2 == pytest.approx(min(3.0, 4.0 * 0.5))  # kp (alt_ref - alt), clipped
    high_rising = tel(p=(0, 0, 2.5), v=(0, 0, 0.5))
    assert a.command(u, a.state(high_rising), high_rising, DT).a_up_mps2 < 0.0  # above and climbing: push down
    at_alt = tel(p=(0, 0, 2.0))
    assert a.command(u, a.state(at_alt), at_alt, DT).a_up_mps2 == pytest.approx(0.0, abs=1e-12)
    assert a.accepts(sp)


def test_ardupilot_copter_rule_rejects_mixed_groups() -> None:
    copter = QuadrotorAdapter("ardupilot")
    px4 = QuadrotorAdapter("px4")
    mixed = AccelSetpoint(0.0, 0.0, z_enu_m=1.0)  # accel x,y + position z: fine for PX4 only
    assert px4.accepts(mixed) and not copter.accepts(mixed)
    assert copter.accepts(copter.brake(tel(p=(0, 0, 1.0))))
    assert px4.accepts(px4.brake(None))
    assert not px4.accepts(ModelInputSetpoint(0.0, 0.0))


def test_quad_brake_is_zero_velocity() -> None:
    for flavour in ("px4", "ardupilot", "model"):
        sp = QuadrotorAdapter(flavour, AdapterParams(altitude_m=2.0)).brake(tel(p=(0, 0, 1.0)))
        assert isinstance(sp, VelocitySetpoint) and sp.purpose == "brake"
        assert sp.vx_enu_mps == 0.0 and sp.vy_enu_mps == 0.0
        assert 0.0 < sp.vz_enu_mps <= 0.5 + 1e-12  # 1 m below the held altitude: climb back (ENU up), bounded


def test_model_flavour_sends_u_as_it_is() -> None:
    """The perfect autopilot's flavour: u* goes out unchanged, nothing integrated, for every kind."""
    u = np.array([0.3, -0.2])
    t0 = tel(v=(0.5, 0.0, 0.0), steer=0.1)
    for kind in ("quadrotor", "ackermann", "diffdrive"):
        a = make_adapter(kind, "model")
        a.reset(t0)
        sp = a.command(u, a.state(t0), t0, DT)
        assert sp == ModelInputSetpoint(0.3, -0.2) and a.accepts(sp)


def test_setpoints_refuse_non_finite_values() -> None:
    for make in (lambda: AccelSetpoint(math.nan, 0.0), lambda: AccelSetpoint(0.0, 0.0, z_enu_m=math.inf),
                 lambda: VelocitySetpoint(0.0, 0.0, yaw_enu_rad=math.nan), lambda: SpeedYawRateSetpoint(1.0, math.inf),
                 lambda: ModelInputSetpoint(math.nan, 0.0)):
        with pytest.raises(ValueError, match="not finite"):
            make()
    with pytest.raises(ValueError, match="not both"):
        AccelSetpoint(0.0, 0.0, z_enu_m=1.0, a_up_mps2=0.0)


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
    x = a.state(t0)
    np.testing.assert_allclose(x, [1.0, 2.0, th, 0.2])
    np.testing.assert_allclose(Unicycle().velocity(x), t0.v_enu_mps[:2])
    u = np.array([0.5, 0.4])  # v_dot, theta_dot (ENU, CCW)
    sp = a.command(u, x, t0, DT)
    v_sp = 0.2 + 0.5 * DT / 2  # mid-period value of the integrated speed
    assert a.accepts(sp)
    if flavour == "ardupilot":
        assert isinstance(sp, SpeedYawRateSetpoint)
        assert sp.speed_mps == pytest.approx(v_sp) and sp.yaw_rate_enu_radps == pytest.approx(0.4)  # ENU, CCW
    else:
        assert isinstance(sp, VelocitySetpoint) and sp.vz_enu_mps == 0.0
        assert math.hypot(sp.vx_enu_mps, sp.vy_enu_mps) == pytest.approx(v_sp)
        assert math.atan2(sp.vy_enu_mps, sp.vx_enu_mps) == pytest.approx(th + 0.4 * DT)


def test_diffdrive_px4_heading_lead_matches_a_p_heading_loop() -> None:
    """heading_sp = heading_int + rate / k makes a P heading loop of gain k turn at the commanded rate."""
    k = 2.0
    params = AdapterParams(heading_lead_s=1.0 / k, speed_lead_s=0.0, limits=VehicleLimits(v_max_mps=1.0))
    a = DiffDriveAdapter("px4", params)
    th = 0.2
    t0 = tel(v=(0.5 * math.cos(th), 0.5 * math.sin(th), 0), yaw=th)
    a.reset(t0)
    r_cmd = 0.6
    sp = a.command(np.array([0.0, r_cmd]), a.state(t0), t0, DT)
    heading_sp = math.atan2(sp.vy_enu_mps, sp.vx_enu_mps)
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
        x = a.state(t0)
    np.testing.assert_allclose(x[:4], x_true[:4], atol=1e-9)
    assert x[4] == pytest.approx(0.25, abs=1e-6)
    np.testing.assert_allclose(m.velocity(x), v_enu, atol=1e-9)


def test_ackermann_below_fusion_speed_trusts_the_command() -> None:
    a = AckermannAdapter("px4", AdapterParams(steer_fusion_min_speed_mps=0.2))
    t0 = tel(v=(0.05, 0, 0), rate=1.0)  # slow: the yaw rate says nothing
    a.reset(t0, steer_rad=0.1)
    assert a.state(t0)[4] == pytest.approx(0.1)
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
    x = a.state(t0)
    sp = a.command(u, x, t0, DT)
    assert a.steer_estimate_rad == pytest.approx(2.0 * DT)
    assert a.speed_command_mps == pytest.approx(1.0 + 0.5 * DT)
    r_expected = m.yaw_rate(1.0, 2.0 * DT)  # the measured speed, as the autopilot inverts
    assert a.accepts(sp)
    if flavour == "ardupilot":
        assert isinstance(sp, SpeedYawRateSetpoint)
        assert sp.yaw_rate_enu_radps == pytest.approx(r_expected)
        assert sp.speed_mps == pytest.approx(1.0 + 0.5 * DT / 2)
    else:
        assert isinstance(sp, VelocitySetpoint)
        assert math.atan2(sp.vy_enu_mps, sp.vx_enu_mps) == pytest.approx(yaw + r_expected * DT)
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
        for flavour in ("px4", "ardupilot", "model"):
            a = cls(flavour)
            sp = a.brake(None)
            assert a.accepts(sp) and sp.purpose == "brake"
            assert isinstance(sp, (VelocitySetpoint, SpeedYawRateSetpoint))
            assert all(getattr(sp, f) == 0.0 for f in sp.__slots__ if f != "purpose" and getattr(sp, f) is not None)
    # no ground autopilot executes acceleration (ArduRover drops it)
    assert not AckermannAdapter("ardupilot").accepts(AccelSetpoint(0.0, 0.0))
    assert not DiffDriveAdapter("px4").accepts(ModelInputSetpoint(0.0, 0.0))


def test_non_positive_period_is_rejected() -> None:
    with pytest.raises(ValueError, match="dt_s"):
        AdapterParams(period_s=0.0)


def test_ackermann_uses_a_reported_steering_angle_as_the_measurement() -> None:
    a = AckermannAdapter("ardupilot", AdapterParams(steer_fusion_gain=0.1))
    t0 = tel(v=(1.0, 0.0, 0.0), rate=5.0, steer=0.123)  # the yaw rate disagrees: the measured angle wins
    a.reset(t0)
    assert a.state(t0)[4] == 0.123 and a.keep_indices == ()
    t1 = tel(v=(1.0, 0.0, 0.0), rate=0.0)
    a.state(t1)
    assert a.keep_indices == (4,)  # estimated from here on: integrated up to now, not predicted again


# ---------------------------------------------------------------- measured time since the previous setpoint


def test_late_tick_integrates_the_previous_input_over_the_time_it_was_held() -> None:
    """Nominal period 20 ms; the second tick comes 15 ms late. The speed command ends where v0 + u1 t puts it
    at the real time, whatever the tick times were (on-time ticks give the old integrator exactly)."""
    params = AdapterParams(limits=VehicleLimits(v_max_mps=3.0), speed_lead_s=0.0, windup_speed_mps=10.0)
    on_time, late = SpeedIntegrator(params), SpeedIntegrator(params)
    on_time.reset(1.0)
    late.reset(1.0)
    u1 = 0.5
    on_time.step(u1, 1.0, DT, DT)
    late.step(u1, 1.0, DT, DT)
    on_time.step(u1, 1.0, DT, DT)
    late.step(u1, 1.0, DT + 0.015, DT)  # the previous u1 was held 35 ms, not 20
    assert on_time.v_cmd_mps == pytest.approx(1.0 + u1 * 2 * DT)
    assert late.v_cmd_mps == pytest.approx(1.0 + u1 * (2 * DT + 0.015))  # end of the coming period, real time
    h = HeadingIntegrator(AdapterParams(windup_heading_rad=3.0))
    h.reset(0.0)
    h.step(0.4, 0.0, DT, DT)
    h.step(0.4, 0.0, 2 * DT, DT)  # a skipped tick: the previous rate was held two periods
    assert h.angle_rad == pytest.approx(0.4 * (DT + 2 * DT))
