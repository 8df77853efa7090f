"""sitl.vehicle / sitl.inner_loops: the emulator's physics and autopilot inner loops (no I/O)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control.models import Ackermann
from sitl import inner_loops as il
from sitl.vehicle import SimVehicle, SimVehicleParams

ACK = Ackermann(l_f_m=0.17145, l_r_m=0.15875)

DT = 0.005  # one physics period at the default 200 Hz


def run(v: SimVehicle, duration_s: float, record=None) -> list:
    out = []
    for _ in range(int(round(duration_s / DT))):
        v.step(DT)
        if record is not None:
            out.append(record(v))
    return out


def hovering_quad(**kw) -> SimVehicle:
    q = SimVehicle(SimVehicleParams("quadrotor", **kw))
    q.arm()
    q.takeoff(2.0)
    run(q, 4.0)
    q.hold()
    run(q, 1.0)
    assert q.landed_state == "in_air"
    return q


# ---------------------------------------------------------------- quadrotor


def test_accel_step_follows_first_order_lag():
    q = hovering_quad()
    tau = q.params.accel_tau_s
    q.set_accel_target([0.0, 1.0])
    ay = run(q, 6 * tau, record=lambda v: v.a_enu_mps2[1])
    t = DT * np.arange(1, len(ay) + 1)
    expected = 1.0 - np.exp(-t / tau)
    # RK4 on the augmented state integrates the lag exactly enough to match the analytic response
    assert np.max(np.abs(np.array(ay) - expected)) < 0.03
    t63 = t[np.argmax(np.array(ay) >= 1.0 - math.exp(-1.0))]
    assert abs(t63 - tau) <= 2 * DT


def test_plus_minus_one_mps2_north_ends_near_4m_north():
    q = hovering_quad()
    p0 = q.p_enu_m
    q.set_accel_target([0.0, 1.0])
    run(q, 2.0)
    q.set_accel_target([0.0, -1.0])
    run(q, 2.0)
    d = q.p_enu_m - p0
    assert abs(d[1] - 4.0) < 0.05  # ENU y is north
    assert abs(d[0]) < 1e-6 and abs(d[2]) < 0.01  # altitude held while accelerating
    assert abs(q.v_enu_mps[1]) < 0.1  # the lag leaves only tau * 1 m/s^2 of residual speed


def test_tilt_reported_from_horizontal_accel_and_limited():
    q = hovering_quad()
    # yaw 0 faces east, so north is the body's left: accelerating left is a negative FLU roll
    q.set_accel_target([0.0, 1.5])
    run(q, 1.0)
    assert math.tan(-q.roll_rad) * il.G_MPS2 == pytest.approx(1.5, rel=0.02)
    assert abs(q.pitch_rad) < 1e-3
    q.set_accel_target([30.0, 0.0])  # far beyond the limits
    a = run(q, 1.0, record=lambda v: (np.hypot(*v.a_enu_mps2[:2]), v.pitch_rad))
    a_lim = il.horizontal_accel_limit(q.params.accel_max_mps2, q.params.tilt_max_rad)
    assert max(x[0] for x in a) <= a_lim + 1e-6
    assert max(x[0] for x in a) > 0.95 * a_lim
    assert max(abs(x[1]) for x in a) <= q.params.tilt_max_rad + 1e-9


def test_accel_target_with_z_and_az_channels():
    q = hovering_quad()
    q.set_accel_target([0.0, 0.0], z_enu_m=3.0)
    run(q, 4.0)
    assert q.p_enu_m[2] == pytest.approx(3.0, abs=0.02)
    q.set_accel_target([0.0, 0.0], az_enu_mps2=-0.5)  # ArduCopter accel-only: z accel from the app
    vz = run(q, 1.0, record=lambda v: v.v_enu_mps[2])
    assert vz[-1] == pytest.approx(-0.5 * (1.0 - q.params.az_tau_s), abs=0.03)
    with pytest.raises(ValueError, match="not both"):
        q.set_accel_target([0, 0], z_enu_m=1.0, az_enu_mps2=0.0)


def test_takeoff_climbs_at_1mps_then_holds():
    q = SimVehicle(SimVehicleParams("quadrotor"))
    q.arm()
    assert q.landed_state == "on_ground"
    q.takeoff(3.0)
    rec = run(q, 6.0, record=lambda v: (v.v_enu_mps[2], v.landed_state, v.p_enu_m[2]))
    vz = np.array([r[0] for r in rec])
    assert vz.max() <= 1.02 * q.params.takeoff_climb_mps  # the accel lag overshoots a hair
    assert np.mean(vz[(vz > 0.5)]) > 0.9  # climbs at ~1 m/s most of the way
    states = [r[1] for r in rec]
    assert states[0] == "takeoff" and states[-1] == "in_air"
    assert "on_ground" not in states[states.index("in_air"):]
    assert q.p_enu_m[2] == pytest.approx(3.0, abs=0.03)
    assert q.target_kind == "position"


def test_land_descends_at_0p7_and_stays_on_ground():
    q = hovering_quad()
    xy0 = q.p_enu_m[:2]
    q.land()
    assert q.landed_state == "landing"
    rec = run(q, 5.0, record=lambda v: (v.v_enu_mps[2], v.p_enu_m[2], v.landed_state))
    vz = np.array([r[0] for r in rec])
    z = np.array([r[1] for r in rec])
    assert vz.min() >= -1.02 * q.params.land_descent_mps
    assert np.median(vz[z > 0.2]) == pytest.approx(-q.params.land_descent_mps, abs=0.02)
    assert z.min() >= 0.0
    assert q.landed_state == "on_ground" and q.on_ground and q.target_kind == "idle"
    assert np.allclose(q.p_enu_m[:2], xy0, atol=1e-3)
    assert q.armed  # disarming after landing is the protocol layer's (auto-disarm) job


def test_ground_contact_no_sinking_no_sliding():
    q = SimVehicle(SimVehicleParams("quadrotor", d_bar=1.0))
    q.arm()
    q.set_velocity_target([1.0, 0.0, -2.0])  # push down and sideways while standing
    z = run(q, 1.0, record=lambda v: v.p_enu_m[2])
    assert min(z) == 0.0 and q.on_ground
    assert np.allclose(q.p_enu_m, 0.0)
    q.disarm()
    q.set_accel_target([2.0, 2.0], z_enu_m=5.0)  # disarmed: no thrust, it stays put
    run(q, 1.0)
    assert np.allclose(q.p_enu_m, 0.0) and q.on_ground


def test_force_disarm_in_air_drops_to_ground():
    q = hovering_quad()
    q.disarm()
    z = run(q, 2.0, record=lambda v: v.p_enu_m[2])
    assert min(z) >= 0.0
    assert q.on_ground and q.landed_state == "on_ground"


def test_hold_brakes_then_holds_position():
    q = hovering_quad()
    q.set_velocity_target([2.0, 0.0, 0.0])
    run(q, 3.0)
    x_at_hold = q.p_enu_m[0]
    q.hold()
    run(q, 4.0)
    assert np.linalg.norm(q.v_enu_mps) < 0.02
    # stops within the braking distance v^2 / (2 a_lim) plus the lag, and stays there
    assert 0.3 < q.p_enu_m[0] - x_at_hold < 2.0**2 / (2 * 1.0)
    x_hold = q.p_enu_m.copy()
    run(q, 2.0)
    assert np.linalg.norm(q.p_enu_m - x_hold) < 0.01


def test_quad_position_and_velocity_and_yaw_targets():
    q = hovering_quad()
    q.set_position_target([3.0, -2.0, 2.5], yaw_enu_rad=1.0)
    run(q, 10.0)
    assert np.allclose(q.p_enu_m, [3.0, -2.0, 2.5], atol=0.03)
    assert q.yaw_enu_rad == pytest.approx(1.0, abs=0.01)
    q.set_body_velocity_target(1.0, 0.0, 0.0, 0.0)  # forward along yaw = 1 rad
    run(q, 3.0)
    assert np.allclose(q.v_enu_mps[:2], [math.cos(1.0), math.sin(1.0)], atol=0.02)


def test_disturbance_bounded_seeded_and_felt():
    kw = dict(d_bar=0.5, seed=7)
    q1, q2, q0 = hovering_quad(**kw), hovering_quad(**kw), hovering_quad()
    ds = []
    for _ in range(1000):
        for q in (q1, q2, q0):
            q.step(DT)
        ds.append(q1.last_disturbance.copy())
    ds = np.array(ds)
    assert np.abs(ds).max() <= 0.5 + 1e-12
    assert np.abs(ds).max() > 0.35  # the bound is approached, not trivially zero
    assert np.array_equal(q1.p_enu_m, q2.p_enu_m)  # same seed, same run
    assert np.linalg.norm(q1.p_enu_m[:2] - q0.p_enu_m[:2]) > 1e-3  # it does push the vehicle


def test_reported_noise_matches_configured_std_truth_clean():
    q = hovering_quad(noise_p_std_m=0.02, noise_v_std_mps=0.05)
    truth = q.p_enu_m
    ps = np.array([q.reported().p_enu_m for _ in range(3000)])
    vs = np.array([q.reported().v_enu_mps for _ in range(3000)])
    assert np.std(ps - truth, axis=0) == pytest.approx([0.02] * 3, rel=0.1)
    assert np.std(vs, axis=0) == pytest.approx([0.05] * 3, rel=0.1)
    assert np.array_equal(q.p_enu_m, truth)
    r = q.reported()
    assert r.landed_state == "in_air" and r.armed and not r.on_ground


@pytest.mark.parametrize("rate_hz", [200.0, 1000.0])
def test_physics_rate_substeps(rate_hz):
    q = SimVehicle(SimVehicleParams("quadrotor", physics_rate_hz=rate_hz))
    q.step(0.1)
    assert q.physics_steps == round(0.1 * rate_hz)
    assert q.t_s == pytest.approx(0.1)


def test_params_errors_name_the_field():
    with pytest.raises(ValueError, match="accel_tau_s"):
        SimVehicleParams("quadrotor", accel_tau_s=0.0)
    with pytest.raises(ValueError, match="physics_rate_hz"):
        SimVehicleParams("quadrotor", physics_rate_hz=50.0)
    with pytest.raises(ValueError, match="kind"):
        SimVehicleParams("boat")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="d_bar"):
        SimVehicleParams("ackermann", d_bar=-1.0)
    with pytest.raises(ValueError, match="v_enu_mps_xyz"):
        SimVehicle(SimVehicleParams("diffdrive")).set_velocity_target([float("nan"), 0.0])
    assert SimVehicleParams("diffdrive").v_max_mps == pytest.approx(0.26)  # airframe default


# ---------------------------------------------------------------- Ackermann


def test_ackermann_steering_angle_and_slew_limits_with_disturbance():
    car = SimVehicle(SimVehicleParams("ackermann", d_bar=0.8, seed=3))
    car.arm()
    p = car.params
    steer = [car.steer_rad]
    for cmd in (6.0, -6.0, 6.0):  # yaw rates far beyond what 0.4 rad gives: bang-bang steering
        car.set_body_velocity_target(1.5, 0.0, 0.0, cmd)
        steer += run(car, 1.0, record=lambda v: v.steer_rad)
    steer = np.array(steer)
    assert np.abs(steer).max() <= p.steer_max_rad + 1e-12
    assert np.abs(steer).max() > p.steer_max_rad - 1e-3  # it reaches the stop
    slew = np.abs(np.diff(steer)) / DT
    assert slew.max() <= p.steer_rate_max_radps * (1 + 1e-9)
    assert slew.max() > 0.9 * p.steer_rate_max_radps  # and is slew-limited on the way


def test_ackermann_commanded_yaw_rate_reached_in_steady_state():
    car = SimVehicle(SimVehicleParams("ackermann"))
    car.arm()
    car.set_body_velocity_target(2.0, 0.0, 0.0, 1.0)
    run(car, 3.0)
    assert car.speed_mps == pytest.approx(2.0, rel=0.01)
    yaw0 = car.yaw_enu_rad
    run(car, 1.0)
    assert il.wrap_pi(car.yaw_enu_rad - yaw0) == pytest.approx(1.0, rel=0.01)  # measured, not reported
    assert car.yaw_rate_enu_radps == pytest.approx(1.0, rel=0.01)
    # the bicycle inverse: the steering angle that gives 1 rad/s at 2 m/s
    k = car.params.l_r_m / (car.params.l_r_m + car.params.l_f_m)
    expected = math.atan(math.tan(math.asin(1.0 * car.params.l_r_m / 2.0)) / k)
    assert car.steer_rad == pytest.approx(expected, rel=1e-3)
    assert car.p_enu_m[2] == 0.0 and car.on_ground


def test_ackermann_speed_loop_lag_and_accel_limit():
    car = SimVehicle(SimVehicleParams("ackermann"))
    car.arm()
    car.set_body_velocity_target(2.0, 0.0, 0.0, 0.0)
    v = np.array(run(car, 2.0, record=lambda c: c.speed_mps))
    dv = np.diff(v) / DT
    assert dv.max() <= car.params.accel_max_mps2 + 1e-9
    assert v[-1] == pytest.approx(2.0, abs=0.01)
    # the first-order tail: time from 1.5 to 2 - 0.5/e is tau
    i0 = np.argmax(v >= 1.5)
    i1 = np.argmax(v >= 2.0 - 0.5 / math.e)
    assert (i1 - i0) * DT == pytest.approx(car.params.speed_tau_s, abs=2 * DT)


def test_rover_velocity_vector_px4_and_vel_yaw_ardurover():
    car = SimVehicle(SimVehicleParams("ackermann"))
    car.arm()
    car.set_velocity_target([0.0, 1.0, 0.0])  # north, starting east: steer to the velocity direction
    run(car, 6.0)
    assert car.yaw_enu_rad == pytest.approx(math.pi / 2, abs=0.02)
    assert car.speed_mps == pytest.approx(1.0, abs=0.01)
    car.set_velocity_target([0.0, 1.0, 0.0], yaw_enu_rad=0.0)  # ArduRover vel + yaw: the yaw field wins
    run(car, 6.0)
    assert car.yaw_enu_rad == pytest.approx(0.0, abs=0.02)


def test_rover_position_target_and_hold_and_disarm_coast():
    bot = SimVehicle(SimVehicleParams("diffdrive"))
    bot.arm()
    bot.set_position_target([1.0, 1.0])
    run(bot, 15.0)
    assert np.linalg.norm(bot.p_enu_m[:2] - [1.0, 1.0]) <= bot.params.position_accept_m + 0.02
    bot.set_body_velocity_target(0.2, 0.0, 0.0, 0.0)
    run(bot, 2.0)
    bot.disarm()
    v = run(bot, 2.0, record=lambda b: b.speed_mps)
    assert all(b <= a + 1e-12 for a, b in zip(v, v[1:]))  # coasts down, never re-accelerates
    assert v[-1] == 0.0


# ---------------------------------------------------------------- differential drive


def test_diffdrive_wheel_speed_limits_even_with_disturbance():
    bot = SimVehicle(SimVehicleParams("diffdrive", d_bar=0.5, seed=1))
    bot.arm()
    p = bot.params
    bot.set_body_velocity_target(1.0, 0.0, 0.0, 3.0)  # both beyond the wheels
    wheels = np.array(run(bot, 3.0, record=lambda b: b.wheel_speeds_mps))
    assert np.abs(wheels).max() <= p.wheel_speed_max_mps + 1e-9
    assert np.abs(wheels).max() > 0.95 * p.wheel_speed_max_mps


def test_diffdrive_feasible_yaw_rate_reached():
    bot = SimVehicle(SimVehicleParams("diffdrive"))
    bot.arm()
    bot.set_body_velocity_target(0.1, 0.0, 0.0, 1.0)  # 0.1 + 1.0 * 0.08 < 0.26: feasible
    run(bot, 2.0)
    yaw0 = bot.yaw_enu_rad
    run(bot, 0.5)
    assert il.wrap_pi(bot.yaw_enu_rad - yaw0) == pytest.approx(0.5, rel=0.01)
    assert bot.speed_mps == pytest.approx(0.1, rel=0.01)


def test_ackermann_steer_inverse_roundtrip():
    for r in (-2.0, -0.3, 0.0, 0.7, 2.5):
        for v in (-1.0, 0.5, 3.0):
            d3 = ACK.steer_for_yaw_rate(r, v, 0.4)
            r_back = ACK.yaw_rate(v, d3)
            r_max = abs(ACK.yaw_rate(v, 0.4))
            assert abs(d3) <= 0.4
            assert r_back == pytest.approx(max(-r_max, min(r_max, r)), abs=1e-9)


@pytest.mark.parametrize("kind", ["ackermann", "diffdrive"])
def test_stopped_rover_stays_put_under_disturbance(kind):
    rover = SimVehicle(SimVehicleParams(kind, d_bar=0.5, seed=5), p_enu_m=(1.0, -2.0))
    run(rover, 2.0)  # disarmed
    assert np.array_equal(rover.p_enu_m, [1.0, -2.0, 0.0])
    rover.arm()
    rover.hold()
    run(rover, 2.0)  # armed, holding
    assert np.array_equal(rover.p_enu_m, [1.0, -2.0, 0.0])
    rover.set_body_velocity_target(0.2, 0.0, 0.0, 0.0)
    run(rover, 2.0)
    assert rover.p_enu_m[0] > 1.2  # and the disturbance is back once it drives
    assert np.abs(rover.last_disturbance).max() > 0.0


def test_batched_physics_is_bit_for_bit_the_per_vehicle_physics():
    """step_batch integrates a fleet with one RK4 call per kind and sub-step; every vehicle ends
    exactly where stepping it alone puts it (same targets, disturbance, noise seeds)."""
    from sitl.vehicle import step_batch

    def fleet():
        out = []
        for i, kind in enumerate(("quadrotor", "ackermann", "diffdrive") * 3):
            v = SimVehicle(SimVehicleParams(kind, d_bar=0.2, seed=i, accel_tau_s=0.05 + 0.01 * i,
                                            l_f_m=0.17145 if i < 6 else 0.2),  # type: ignore[arg-type]
                           p_enu_m=(float(i), 0.5 * i, 0.0), yaw_enu_rad=0.1 * i)
            v.arm()
            if kind == "quadrotor":
                v.takeoff(1.0 + 0.2 * i)
            else:
                v.set_body_velocity_target(0.2 + 0.1 * i, 0.0, 0.0, 0.3 - 0.1 * i)
            out.append(v)
        return out

    alone, batched = fleet(), fleet()
    for k in range(600):
        if k == 300:  # mid-flight target changes hit both copies
            for a, b in zip(alone, batched):
                for v in (a, b):
                    if v.kind == "quadrotor":
                        v.set_accel_target([0.4, -0.3])
                    else:
                        v.set_velocity_target([0.3, 0.2])
        for v in alone:
            v.step(1 / 200)
        assert step_batch(batched, 1 / 200) == []
    for a, b in zip(alone, batched):
        assert np.array_equal(a._x, b._x), (a.kind, a._x - b._x)
        assert np.array_equal(a.a_enu_mps2, b.a_enu_mps2) and a.t_s == b.t_s and a.landed_state == b.landed_state


def test_vehicles_moving_between_batches_keep_their_state():
    """A vehicle's state follows it when step_batch gathers it into a fleet, when it steps alone inside
    one and when another batch takes it over: the trajectories equal those of vehicles always stepped alone."""
    from sitl.vehicle import step_batch

    def make():
        out = []
        for i, kind in enumerate(("quadrotor", "ackermann", "diffdrive", "quadrotor")):
            v = SimVehicle(SimVehicleParams(kind, d_bar=0.3, seed=10 + i), p_enu_m=(float(i), 0.0, 0.0))  # type: ignore[arg-type]
            v.arm()
            if kind == "quadrotor":
                v.takeoff(1.0)
            else:
                v.set_body_velocity_target(0.2, 0.0, 0.0, 0.2)
            out.append(v)
        return out

    alone, moved = make(), make()
    for k in range(400):
        for v in alone:
            v.step(1 / 200)
        if k < 100:
            assert step_batch(moved, 1 / 200) == []
        elif k < 200:  # inside the fleet, stepped one by one
            for v in moved:
                v.step(1 / 200)
        elif k < 300:  # a new batch of a subset; the rest steps alone
            assert step_batch(moved[1:3], 1 / 200) == []
            moved[0].step(1 / 200)
            moved[3].step(1 / 200)
        else:
            assert step_batch(moved[::-1], 1 / 200) == []
        if k == 250:
            for a in (alone[1], moved[1]):
                a.set_velocity_target([0.1, 0.3])
    for a, b in zip(alone, moved):
        assert np.array_equal(a._x, b._x) and np.array_equal(a.last_disturbance, b.last_disturbance)
        assert np.array_equal(a.last_input, b.last_input) and np.abs(a.last_input).max() > 0.0
        assert a.t_s == b.t_s and a.target_kind == b.target_kind and a.landed_state == b.landed_state


@pytest.mark.parametrize("kind", ["quadrotor", "ackermann"])
def test_setpoint_vectors_as_float_tuples_set_the_same_target_and_refuse_the_same_values(kind):
    """The emulator hands each setpoint's vectors to the physics as float tuples (the per-message path, no
    arrays); the target row they set, and what they refuse (non-finite, wrong size, not numbers) with which
    message, are those of the same vectors given as arrays or lists."""
    calls = [
        ("set_accel_target", ((0.3, -0.2),), {"z_enu_m": 1.5}),
        ("set_accel_target", ((0.3, -0.2, 0.1),), {"az_enu_mps2": 0.5}),
        ("set_velocity_target", ((0.5, 0.2, -0.1),), {"yaw_enu_rad": 0.3}),
        ("set_velocity_target", ((0.5, 0.2),), {"yaw_rate_enu_radps": 0.1}),
        ("set_position_target", ((1.0, 2.0, 1.5),), {"yaw_enu_rad": -0.4}),
        ("set_position_target", ((1.0, 2.0),), {}),
    ]
    for name, (vec,), kw in calls:
        rows = []
        for form in (tuple, list, np.array):
            v = SimVehicle(SimVehicleParams(kind))
            getattr(v, name)(form(vec), **kw)
            rows.append(v._t.copy())
        for row in rows[1:]:
            np.testing.assert_array_equal(row, rows[0], err_msg=f"{name}{vec}")
        for bad in ((math.nan,) + vec[1:], vec[:-1] + (math.inf,), vec + (0.0, 0.0), ("x",) + vec[1:]):
            messages = []
            for form in (tuple, list):
                v = SimVehicle(SimVehicleParams(kind))
                before = v._t.copy()
                with pytest.raises(ValueError) as err:
                    getattr(v, name)(form(bad), **kw)
                np.testing.assert_array_equal(v._t, before)  # a refused target leaves the old one
                messages.append(str(err.value))
            assert messages[0] == messages[1], (name, bad, messages)
    v = SimVehicle(SimVehicleParams(kind))
    v.set_body_velocity_target(0.4, 0.0, 0.0, 0.2)
    w = SimVehicle(SimVehicleParams(kind))
    w.set_body_velocity_target(np.float64(0.4), 0.0, 0.0, np.float64(0.2))
    np.testing.assert_array_equal(v._t, w._t)
    with pytest.raises(ValueError, match="forward/left/up must be finite"):
        v.set_body_velocity_target(math.nan, 0.0, 0.0, 0.2)


@pytest.mark.parametrize("kind", ["quadrotor", "ackermann", "diffdrive"])
def test_position_as_floats_is_the_truth_position(kind):
    """SimVehicle.p_enu_xyz (the per-setpoint path's floats) is p_enu_m, component for component, in flight."""
    v = SimVehicle(SimVehicleParams(kind), p_enu_m=(1.25, -0.5, 0.0))
    v.arm()
    if kind == "quadrotor":
        v.takeoff(1.5)
    else:
        v.set_body_velocity_target(0.4, 0.0, 0.0, 0.3)
    run(v, 1.0)
    assert v.p_enu_xyz() == tuple(v.p_enu_m.tolist())
    assert all(type(c) is float for c in v.p_enu_xyz())
