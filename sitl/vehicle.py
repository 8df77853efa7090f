"""The emulated vehicle: the paper's true native models with autopilot inner loops, a matched
disturbance and sensor noise. Everything here is ENU, SI units, radians; no MAVLink, no clock.

Models (``control.models``), integrated with :func:`sim.physics.rk4_step` at ``physics_rate_hz``:

- quadrotor in altitude hold: ``DoubleIntegrator`` in xy (Eq. ``eqn: sys`` with f_v = 0, h_v = I)
  driven by the *achieved* acceleration a_act plus the matched disturbance d, where a_act follows
  the commanded acceleration with a first-order lag (tau = ``accel_tau_s``); a vertical channel
  z_ddot = az_act (lagged, no disturbance) added by the emulator; yaw integrates the yaw-rate demand.
- Ackermann: ``Ackermann.native_dynamics`` (Eq. ``eqn: ackermann drive``), w = u + d with
  u = [v_dot, delta3_dot] from the speed loop and the steering servo.
- differential drive: ``Unicycle.native_dynamics`` (Eq. ``eqn: converted unicycle model``),
  w = u + d with u = [v_dot, theta_dot].

The disturbance is :class:`sim.physics.MatchedDisturbance` (||d||_inf <= d_bar, seeded) on the two
u channels. Physical actuator limits (steering rate and angle stop, wheel speeds) saturate the
*total* input u + d: a servo cannot slew faster because of a model error.

Target semantics follow PX4/ArduPilot: each ``set_*`` replaces the active target, which persists until
replaced; timeouts are the protocol layer's job (``sitl.emulator``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.models import Ackermann, DoubleIntegrator, Unicycle
from sitl import inner_loops as il
from sim.physics import GaussianNoise, MatchedDisturbance, rk4_step

Array = NDArray[np.float64]
VehicleKind = Literal["quadrotor", "ackermann", "diffdrive"]
LandedState = Literal["on_ground", "takeoff", "in_air", "landing"]
TargetKind = Literal["idle", "accel", "velocity", "body_velocity", "position", "hold", "takeoff", "land"]

_KINDS = ("quadrotor", "ackermann", "diffdrive")
# Per-kind defaults of the limits that differ between airframes (None in SimVehicleParams = use these).
# Quadrotor: PX4 MPC_XY_CRUISE-like 5 m/s; F1Tenth 3 m/s (the paper's case study); TurtleBot3 Burger 0.22 m/s.
_KIND_DEFAULTS: dict[str, dict[str, float]] = {
    "quadrotor": {"v_max_mps": 5.0, "accel_max_mps2": 4.0, "yaw_rate_max_radps": 1.5},
    "ackermann": {"v_max_mps": 3.0, "accel_max_mps2": 3.0, "yaw_rate_max_radps": 4.0},
    "diffdrive": {"v_max_mps": 0.26, "accel_max_mps2": 1.0, "yaw_rate_max_radps": 2.84},
}
_HOLD_CAPTURE_SPEED_MPS = 0.1  # "hold": brake until slower than this, then hold the position reached
_TAKEOFF_DONE_M = 0.05  # takeoff ends (IN_AIR) within this of the target altitude
_BRAKED_SPEED_MPS = 0.02  # a rover slower than this with a zero speed demand stands on its brakes
_AIRBORNE_M = 0.02  # above this height a quad counts as airborne (landed-state detector)


@dataclass(frozen=True)
class SimVehicleParams:
    """Parameters of one emulated vehicle (ENU, SI, radians).

    ``None`` limits take the airframe default of ``kind`` (quadrotor 5 m/s, 4 m/s^2; F1Tenth 3 m/s,
    3 m/s^2; TurtleBot3 0.26 m/s wheels, 1 m/s^2). Every value is checked; a bad one raises
    ValueError naming the field.
    """

    kind: VehicleKind
    physics_rate_hz: float = 200.0
    # geometry
    l_f_m: float = 0.17145  # Ackermann front axle to CoG (F1Tenth)
    l_r_m: float = 0.15875  # Ackermann rear axle to CoG
    track_m: float = 0.16  # diff-drive wheel separation (TurtleBot3 Burger)
    # limits
    v_max_mps: float | None = None
    accel_max_mps2: float | None = None
    yaw_rate_max_radps: float | None = None
    tilt_max_rad: float = 0.6  # quad: ~35 deg, caps |a_xy| at g tan(tilt)
    vz_up_max_mps: float = 2.0
    vz_down_max_mps: float = 1.5
    az_max_mps2: float = 4.0
    takeoff_climb_mps: float = 1.0
    land_descent_mps: float = 0.7
    steer_max_rad: float = 0.4  # Ackermann |delta3| stop
    steer_rate_max_radps: float = 3.0  # Ackermann |delta3_dot| servo slew
    wheel_speed_max_mps: float = 0.26  # diff-drive |v +- omega track/2|
    # inner loops
    accel_tau_s: float = 0.08  # quad horizontal acceleration lag
    az_tau_s: float = 0.08  # quad vertical acceleration lag
    speed_tau_s: float = 0.25  # rover speed loop time constant
    steer_tau_s: float = 0.05  # Ackermann servo time constant (before the slew limit)
    k_pos_per_s: float = 1.0  # position -> velocity gain
    k_vel_per_s: float = 3.0  # velocity -> acceleration gain
    k_z_per_s: float = 1.5  # altitude -> vertical speed gain
    k_vz_per_s: float = 4.0  # vertical speed -> vertical acceleration gain
    k_heading_per_s: float = 2.0  # heading -> yaw-rate gain
    position_accept_m: float = 0.1  # rover position target reached within this distance
    # disturbance and noise
    d_bar: float = 0.0  # matched disturbance bound, ||d||_inf <= d_bar (units of u)
    noise_p_std_m: float = 0.0
    noise_v_std_mps: float = 0.0
    noise_yaw_std_rad: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"kind {self.kind!r} is invalid: expected one of {', '.join(_KINDS)}")
        for name, value in _KIND_DEFAULTS[self.kind].items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)
        for f in fields(self):
            if f.name in ("kind", "seed"):
                continue
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"{f.name} must be a finite number, got {v!r}")
            object.__setattr__(self, f.name, float(v))
            if f.name in ("d_bar",) or f.name.startswith("noise_"):
                if v < 0:
                    raise ValueError(f"{f.name} must be >= 0, got {v}")
            elif v <= 0:
                raise ValueError(f"{f.name} must be > 0, got {v}")
        if not 200.0 <= self.physics_rate_hz <= 5000.0:
            raise ValueError(f"physics_rate_hz must be within [200, 5000], got {self.physics_rate_hz}")
        if not self.steer_max_rad < math.pi / 2:
            raise ValueError(f"steer_max_rad must be < pi/2, got {self.steer_max_rad}")
        if not self.tilt_max_rad < math.pi / 2:
            raise ValueError(f"tilt_max_rad must be < pi/2, got {self.tilt_max_rad}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")


class TelemetrySample(NamedTuple):
    """What the vehicle reports (truth + configured noise on position, velocity and yaw).

    Immutable; a named tuple rather than a frozen dataclass because the emulator builds one per
    vehicle and telemetry tick (~100 a second per vehicle) and a frozen dataclass's ``__init__``
    costs a few microseconds of it."""

    t_s: float
    p_enu_m: Array
    v_enu_mps: Array
    a_enu_mps2: Array
    yaw_enu_rad: float
    yaw_rate_enu_radps: float
    roll_rad: float
    pitch_rad: float
    speed_mps: float
    steer_rad: float
    on_ground: bool
    landed_state: LandedState
    armed: bool


@dataclass
class _Target:
    kind: TargetKind = "idle"
    a_xy: Array | None = None
    v_xyz: Array | None = None  # world-frame velocity (or body FLU for body_velocity)
    p_xyz: Array | None = None
    z_m: float | None = None
    az_mps2: float | None = None
    yaw_rad: float | None = None
    yaw_rate_radps: float | None = None
    captured: bool = False  # hold: the braking phase is over and p_xyz holds the stop point


def _vec(name: str, value: ArrayLike, sizes: tuple[int, ...]) -> Array:
    a = np.asarray(value, dtype=float).reshape(-1)
    if a.size not in sizes:
        raise ValueError(f"{name} must have {' or '.join(map(str, sizes))} components, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return a


def _opt_scalar(name: str, value: float | None) -> float | None:
    if value is None:
        return None
    f = float(value)
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return f


class SimVehicle:
    """One emulated vehicle (see the module docstring for the models and sitl/SITL_INTERFACE for the contract)."""

    def __init__(self, params: SimVehicleParams, p_enu_m: ArrayLike = (0.0, 0.0, 0.0), yaw_enu_rad: float = 0.0) -> None:
        self.params = params
        p0 = _vec("p_enu_m", p_enu_m, (2, 3))
        p0 = np.append(p0, 0.0) if p0.size == 2 else p0
        yaw0 = _opt_scalar("yaw_enu_rad", yaw_enu_rad)
        assert yaw0 is not None
        if params.kind != "quadrotor":
            p0[2] = 0.0  # rovers are planar
        if p0[2] < 0:
            raise ValueError(f"p_enu_m z must be >= 0 (the ground is z = 0), got {p0[2]}")
        self.kind: VehicleKind = params.kind
        self.home_p_enu_m = p0.copy()
        self.armed = False
        self.t_s = 0.0
        self.physics_steps = 0
        self._h_s = 1.0 / params.physics_rate_hz
        self._a_lim = il.horizontal_accel_limit(params.accel_max_mps2, params.tilt_max_rad)
        s = params.seed
        self.disturbance = MatchedDisturbance(params.d_bar, dim=2, seed=s)
        self._noise_p = GaussianNoise(params.noise_p_std_m, seed=s + 1)
        self._noise_v = GaussianNoise(params.noise_v_std_mps, seed=s + 2)
        self._noise_yaw = GaussianNoise(params.noise_yaw_std_rad, seed=s + 3)
        self.last_disturbance = np.zeros(2)
        self.last_input = np.zeros(2)  # u of the model (before d): accel demand / [v_dot, delta3_dot | theta_dot]
        self._target = _Target()
        self._a_enu = np.zeros(3)
        self._yaw_rate = 0.0
        if self.kind == "quadrotor":
            self._di = DoubleIntegrator()
            # X = [px, py, vx, vy, ax_act, ay_act, z, vz, az_act, yaw]
            self._x = np.array([p0[0], p0[1], 0.0, 0.0, 0.0, 0.0, p0[2], 0.0, 0.0, yaw0])
            self._landed: LandedState = "on_ground" if p0[2] <= 0.0 else "in_air"
            if p0[2] > 0.0:
                self._target = _Target("hold")
        elif self.kind == "ackermann":
            self._ack = Ackermann(l_f_m=params.l_f_m, l_r_m=params.l_r_m)
            self._x = self._ack.state_from_pose(p0, yaw0, 0.0, 0.0)
            self._landed = "on_ground"
        else:
            self._uni = Unicycle()
            self._x = self._uni.state_from_pose(p0, yaw0, 0.0)
            self._landed = "on_ground"
        if self.kind != "quadrotor":
            self._model = self._ack if self.kind == "ackermann" else self._uni
            self._v_planar = self._planar_velocity()
        self._v_old = np.zeros(3)

    # ------------------------------------------------------------------ motors
    def arm(self) -> None:
        """Motors on. A quad on the ground idles there until a takeoff or a climbing setpoint."""
        self.armed = True
        if self.kind == "quadrotor" and self.on_ground:
            self._target = _Target("idle")

    def disarm(self) -> None:
        """Motors off: a quad loses thrust (falls to the ground or stays there), a rover coasts to a stop."""
        self.armed = False
        self._target = _Target("idle")

    # ------------------------------------------------------------------ setpoints
    def set_accel_target(self, a_enu_mps2_xy: ArrayLike, z_enu_m: float | None = None, az_enu_mps2: float | None = None) -> None:
        """Horizontal acceleration target (the paper's quad input u = a); z either held at ``z_enu_m``
        (PX4 accel x,y + position z), driven by ``az_enu_mps2`` (ArduCopter accel-only), or, with
        neither, held at the current altitude. Rovers: the component along the heading drives v_dot,
        the lateral one turns (yaw rate = a_lat / v)."""
        a = _vec("a_enu_mps2_xy", a_enu_mps2_xy, (2, 3))[:2]
        z = _opt_scalar("z_enu_m", z_enu_m)
        az = _opt_scalar("az_enu_mps2", az_enu_mps2)
        if z is not None and az is not None:
            raise ValueError("set_accel_target: give z_enu_m or az_enu_mps2, not both")
        if z is None and az is None:
            z = float(self._x[6]) if self.kind == "quadrotor" else 0.0
        self._target = _Target("accel", a_xy=a, z_m=z, az_mps2=az)

    def set_velocity_target(self, v_enu_mps_xyz: ArrayLike, yaw_enu_rad: float | None = None,
                            yaw_rate_enu_radps: float | None = None) -> None:
        """World-frame velocity target. Rovers: speed = ||v_xy|| toward the direction of v (PX4), or
        toward ``yaw_enu_rad`` when given (ArduRover vel + yaw), or turning at ``yaw_rate_enu_radps``."""
        v = _vec("v_enu_mps_xyz", v_enu_mps_xyz, (2, 3))
        v = np.append(v, 0.0) if v.size == 2 else v
        self._target = _Target("velocity", v_xyz=v, yaw_rad=_opt_scalar("yaw_enu_rad", yaw_enu_rad),
                               yaw_rate_radps=_opt_scalar("yaw_rate_enu_radps", yaw_rate_enu_radps))

    def set_body_velocity_target(self, forward_mps: float, left_mps: float, up_mps: float,
                                 yaw_rate_enu_radps: float | None) -> None:
        """Body-frame (FLU) velocity target, rotated by the current yaw every step; rovers use
        forward as speed and ignore left/up."""
        v = _vec("forward/left/up", (forward_mps, left_mps, up_mps), (3,))
        self._target = _Target("body_velocity", v_xyz=v, yaw_rate_radps=_opt_scalar("yaw_rate_enu_radps", yaw_rate_enu_radps))

    def set_position_target(self, p_enu_m_xyz: ArrayLike, yaw_enu_rad: float | None = None) -> None:
        """Go to a point (quad: xy and z; rovers: xy, drive toward it and stop within ``position_accept_m``)."""
        p = _vec("p_enu_m_xyz", p_enu_m_xyz, (2, 3))
        if p.size == 2:
            p = np.append(p, self._x[6] if self.kind == "quadrotor" else 0.0)
        self._target = _Target("position", p_xyz=p, yaw_rad=_opt_scalar("yaw_enu_rad", yaw_enu_rad))

    def hold(self) -> None:
        """Brake to zero velocity, then hold the position reached (quad: and the current altitude)."""
        z = float(self._x[6]) if self.kind == "quadrotor" else 0.0
        self._target = _Target("hold", z_m=z, yaw_rad=self.yaw_enu_rad)

    def takeoff(self, altitude_m: float) -> None:
        """Quad: climb at ``takeoff_climb_mps`` to ``altitude_m`` above home, then hold there."""
        if self.kind != "quadrotor":
            raise ValueError(f"takeoff is a quadrotor behaviour, this vehicle is a {self.kind}")
        alt = _opt_scalar("altitude_m", altitude_m)
        if alt is None or alt <= 0:
            raise ValueError(f"altitude_m must be > 0, got {altitude_m!r}")
        if not self.armed:
            raise RuntimeError("takeoff while disarmed (the protocol layer refuses it first)")
        p = np.array([self._x[0], self._x[1], self.home_p_enu_m[2] + alt])
        self._target = _Target("takeoff", p_xyz=p, yaw_rad=self.yaw_enu_rad)
        if self.on_ground or self._landed == "landing":
            self._landed = "takeoff"

    def land(self) -> None:
        """Quad: hold xy and descend at ``land_descent_mps`` to the ground (then idle, armed)."""
        if self.kind != "quadrotor":
            raise ValueError(f"land is a quadrotor behaviour, this vehicle is a {self.kind}")
        p = np.array([self._x[0], self._x[1], 0.0])
        self._target = _Target("land", p_xyz=p, yaw_rad=self.yaw_enu_rad)
        if not self.on_ground:
            self._landed = "landing"

    @property
    def target_kind(self) -> TargetKind:
        """The active target type (idle, accel, velocity, body_velocity, position, hold, takeoff, land)."""
        return self._target.kind

    # ------------------------------------------------------------------ physics
    def step(self, dt_s: float) -> None:
        """Advance by dt_s with RK4 sub-steps of at most 1/physics_rate_hz (inputs held per sub-step)."""
        if not dt_s > 0.0 or not math.isfinite(dt_s):
            raise ValueError(f"dt_s must be a positive finite number, got {dt_s!r}")
        n = self.substeps(dt_s)
        h = dt_s / n
        for _ in range(n):
            self._substep(h)

    def _substep(self, h: float) -> None:
        w = self._pre_substep(h)
        self._post_substep(rk4_step(self._dynamics, self._x, w, h), h)
        self._finish_substep(self._velocity_after(), h)

    # The three phases of a sub-step, so that `step_batch` can integrate many vehicles in one RK4 call
    # with exactly the arithmetic of `_substep` (the dynamics are elementwise over the batch axis).
    def _pre_substep(self, h: float) -> Array:
        """Disturbance and inputs W held over the sub-step (zero-order hold); remembers v before."""
        d = self.disturbance(self.t_s)
        self.last_disturbance = d
        if self.kind == "quadrotor":
            self._v_old = np.array([self._x[2], self._x[3], self._x[7]])
            return self._quad_inputs(d)
        self._v_old = self._v_planar  # cached from the previous sub-step (one model.velocity call per step)
        return self._rover_inputs(d, h)

    def _post_substep(self, x_new: Array, h: float) -> None:
        """The integrated state, then ground contact / actuator stops."""
        self._x = x_new
        if self.kind == "quadrotor":
            self._quad_ground_and_state()
        else:
            self._rover_limits()

    def _velocity_after(self) -> Array:
        if self.kind == "quadrotor":
            return np.array([self._x[2], self._x[3], self._x[7]])
        return self._planar_velocity()

    def _finish_substep(self, v_new: Array, h: float, a_new: Array | None = None) -> None:
        if self.kind != "quadrotor":
            self._v_planar = v_new
        self._a_enu = (v_new - self._v_old) / h if a_new is None else a_new
        self.t_s += h
        self.physics_steps += 1

    def _dynamics(self, x: Array, w: Array) -> Array:
        if self.kind == "quadrotor":
            return quad_dynamics(self._di, x, w, self.params.accel_tau_s, self.params.az_tau_s)
        return self._model.native_dynamics(x, w)

    def batch_key(self) -> tuple:
        """Vehicles with equal keys share one dynamics function (kind and model geometry)."""
        if self.kind == "ackermann":
            return (self.kind, self._ack.l_f_m, self._ack.l_r_m)
        return (self.kind,)

    def substeps(self, dt_s: float) -> int:
        return max(1, math.ceil(dt_s / self._h_s - 1e-9))

    # quadrotor ---------------------------------------------------------
    def _quad_inputs(self, d: Array) -> Array:
        """W = [ax_cmd, ay_cmd, dx, dy, az_cmd, yaw_rate_cmd] from the active target.

        The cascade of `sitl.inner_loops` (position -> velocity -> acceleration, clipped in norm) on
        Python floats (`clip_norm_xy`): the same operations as the array functions, so the same numbers."""
        p, t = self.params, self._target
        pos_x, pos_y, vel_x, vel_y, _, _, z, vz, _, yaw = self._x.tolist()
        a_lim = self._a_lim
        ax = ay = 0.0
        r_cmd = 0.0
        clip = il.clip_norm_xy
        if not self.armed:
            az_cmd = -il.G_MPS2  # no thrust
        else:
            vz_des: float | None = None
            az_cmd = -il.G_MPS2  # idle: motors spinning below hover thrust, the quad sits on the ground
            k = t.kind
            if k == "accel":
                assert t.a_xy is not None
                ax, ay = clip(float(t.a_xy[0]), float(t.a_xy[1]), a_lim)
                if t.az_mps2 is not None:
                    az_cmd = max(-p.az_max_mps2, min(p.az_max_mps2, t.az_mps2))
                else:
                    vz_des = il.altitude_to_vz(float(t.z_m), z, p.k_z_per_s, p.vz_up_max_mps, p.vz_down_max_mps)
            elif k in ("velocity", "body_velocity"):
                assert t.v_xyz is not None
                v_t = t.v_xyz if k == "velocity" else self._body_to_world(t.v_xyz)
                vtx, vty = clip(float(v_t[0]), float(v_t[1]), p.v_max_mps)
                kv = p.k_vel_per_s
                ax, ay = clip(kv * (vtx - vel_x), kv * (vty - vel_y), a_lim)
                vz_des = max(-p.vz_down_max_mps, min(p.vz_up_max_mps, float(v_t[2])))
            elif k == "hold" and not t.captured:
                kv = p.k_vel_per_s
                ax, ay = clip(kv * (0.0 - vel_x), kv * (0.0 - vel_y), a_lim)
                vz_des = il.altitude_to_vz(float(t.z_m), z, p.k_z_per_s, p.vz_up_max_mps, p.vz_down_max_mps)
                if math.hypot(vel_x, vel_y) < _HOLD_CAPTURE_SPEED_MPS:
                    t.captured = True
                    t.p_xyz = np.array([pos_x, pos_y, float(t.z_m)])
            elif k in ("position", "hold", "takeoff", "land"):
                assert t.p_xyz is not None
                kp, kv = p.k_pos_per_s, p.k_vel_per_s
                vdx, vdy = clip(kp * (float(t.p_xyz[0]) - pos_x), kp * (float(t.p_xyz[1]) - pos_y), p.v_max_mps)
                ax, ay = clip(kv * (vdx - vel_x), kv * (vdy - vel_y), a_lim)
                if k == "land":
                    vz_des = -p.land_descent_mps
                else:
                    up = p.takeoff_climb_mps if k == "takeoff" else p.vz_up_max_mps
                    vz_des = il.altitude_to_vz(float(t.p_xyz[2]), z, p.k_z_per_s, up, p.vz_down_max_mps)
            if vz_des is not None:
                az_cmd = il.vz_to_az(vz_des, vz, p.k_vz_per_s, p.az_max_mps2)
            if t.yaw_rad is not None:
                r_cmd = il.heading_to_yaw_rate(t.yaw_rad, yaw, p.k_heading_per_s, p.yaw_rate_max_radps)
            elif t.yaw_rate_radps is not None:
                r_cmd = max(-p.yaw_rate_max_radps, min(p.yaw_rate_max_radps, t.yaw_rate_radps))
        if z <= 0.0 and vz <= 0.0:  # on_ground
            # on the ground: no horizontal motion, no yawing, and lift-off only with thrust above weight
            self.last_input = np.zeros(2)
            self._yaw_rate = 0.0
            return np.array([0.0, 0.0, 0.0, 0.0, az_cmd, 0.0])
        self.last_input = np.array([ax, ay])
        self._yaw_rate = r_cmd
        return np.array([ax, ay, d[0], d[1], az_cmd, r_cmd])

    def _body_to_world(self, v_flu: Array) -> Array:
        yaw = self.yaw_enu_rad
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([c * v_flu[0] - s * v_flu[1], s * v_flu[0] + c * v_flu[1], v_flu[2]])

    def _quad_ground_and_state(self) -> None:
        """Ground contact (z >= 0, no sinking, no sliding) and the landed-state machine."""
        x = self._x
        x[9] = il.wrap_pi(float(x[9]))
        if x[6] <= 0.0:
            # the ground pushes back: no sinking, no net downward acceleration while standing
            x[6] = 0.0
            x[7] = max(0.0, float(x[7]))
            x[8] = max(0.0, float(x[8]))
            if x[7] <= 0.0:
                x[2:6] = 0.0  # friction: a quad standing on the ground does not slide
            if self._landed in ("in_air", "landing"):
                self._landed = "on_ground"
                if self._target.kind == "land" or not self.armed:
                    self._target = _Target("idle")
        elif x[6] > _AIRBORNE_M and (self._landed == "on_ground"
                                     or (self._landed == "takeoff" and self._target.kind != "takeoff")):
            # a takeoff interrupted by another target (offboard started before the takeoff
            # altitude): airborne is airborne, as PX4's land detector sees it
            self._landed = "in_air"
        if self._target.kind == "takeoff" and self._target.p_xyz is not None and x[6] >= self._target.p_xyz[2] - _TAKEOFF_DONE_M:
            self._landed = "in_air"
            self._target = _Target("position", p_xyz=self._target.p_xyz, yaw_rad=self._target.yaw_rad)

    # rovers ------------------------------------------------------------
    def _rover_inputs(self, d: Array, h: float) -> Array:
        """Total input w = sat(u + d) of the native rover model from the active target."""
        p, t = self.params, self._target
        xs = self._x.tolist()  # Python floats (exact): scalar arithmetic without numpy scalars
        heading, v = xs[2], xs[3]
        v_des, r_des = 0.0, 0.0
        u1: float | None = None  # set directly by an acceleration target (no speed loop)
        if self.armed:
            k = t.kind
            if k == "velocity":
                assert t.v_xyz is not None
                v_des = math.hypot(t.v_xyz[0], t.v_xyz[1])
                if t.yaw_rate_radps is not None:
                    r_des = t.yaw_rate_radps
                elif t.yaw_rad is not None:
                    r_des = il.heading_to_yaw_rate(t.yaw_rad, heading, p.k_heading_per_s, p.yaw_rate_max_radps)
                elif v_des > 1e-3:
                    r_des = il.heading_to_yaw_rate(math.atan2(t.v_xyz[1], t.v_xyz[0]), heading, p.k_heading_per_s, p.yaw_rate_max_radps)
            elif k == "body_velocity":
                assert t.v_xyz is not None
                v_des = float(t.v_xyz[0])
                r_des = t.yaw_rate_radps or 0.0
            elif k == "position":
                assert t.p_xyz is not None
                ex, ey = float(t.p_xyz[0]) - xs[0], float(t.p_xyz[1]) - xs[1]
                dist = math.hypot(ex, ey)
                if dist > p.position_accept_m:
                    v_des = min(p.v_max_mps, p.k_pos_per_s * dist)
                    r_des = il.heading_to_yaw_rate(math.atan2(ey, ex), heading, p.k_heading_per_s, p.yaw_rate_max_radps)
            elif k == "accel":
                assert t.a_xy is not None
                c, s = math.cos(heading), math.sin(heading)
                u1 = c * t.a_xy[0] + s * t.a_xy[1]
                a_lat = -s * t.a_xy[0] + c * t.a_xy[1]
                r_des = a_lat / v if abs(v) > 0.1 else 0.0
            # idle / hold: stop, wheels straight
        v_des = max(-p.v_max_mps, min(p.v_max_mps, v_des))
        r_des = max(-p.yaw_rate_max_radps, min(p.yaw_rate_max_radps, r_des))
        if u1 is None and v_des == 0.0 and abs(v) < _BRAKED_SPEED_MPS:
            # stopped and told to stay stopped (disarmed, hold, idle): the brakes / static friction
            # hold the rover, a disturbance does not creep it away
            d = np.zeros(2)
            self.last_disturbance = d
        if self.kind == "diffdrive":
            v_des, r_des = il.diffdrive_wheel_limit(v_des, r_des, p.track_m, p.wheel_speed_max_mps)
        if u1 is None:
            u1 = il.speed_loop(v_des, v, p.speed_tau_s, p.accel_max_mps2)
        u1 = max(-p.accel_max_mps2, min(p.accel_max_mps2, u1))
        if self.kind == "ackermann":
            delta3 = xs[4]
            # steer for the speed we are about to have when (nearly) stopped: a car can steer standing
            v_steer = v if abs(v) > 0.1 or abs(v_des) < 0.1 else v_des
            target = self._ack.steer_for_yaw_rate(r_des, v_steer, p.steer_max_rad)
            if not self.armed:
                target = delta3  # servo unpowered: steering stays where it is
            u2 = il.steering_servo(target, delta3, p.steer_tau_s, p.steer_rate_max_radps)
            w2 = max(-p.steer_rate_max_radps, min(p.steer_rate_max_radps, u2 + d[1]))
            if (delta3 >= p.steer_max_rad and w2 > 0) or (delta3 <= -p.steer_max_rad and w2 < 0):
                w2 = 0.0  # against the mechanical stop
            self._yaw_rate = self._ack.yaw_rate(v, delta3)
            w1 = u1 + d[0]
        else:
            # wheels saturate the total motion: the speed at the end of the sub-step (v_dot is held
            # over it) must stay within the wheel limit, and the turn rate within what is left
            u2 = r_des
            wmax = p.wheel_speed_max_mps
            v_end = max(-wmax, min(wmax, v + (u1 + d[0]) * h))
            w1 = (v_end - v) / h
            lim = il.diffdrive_yaw_rate_limit(max(abs(v), abs(v_end)), p.track_m, wmax)
            w2 = max(-lim, min(lim, u2 + d[1]))
            self._yaw_rate = w2
        self.last_input = np.array([u1, u2])
        return np.array([w1, w2])

    def _rover_limits(self) -> None:
        p, x = self.params, self._x
        xs = x.tolist()  # Python floats (exact), written back where a limit acts
        x[2] = il.wrap_pi(xs[2])
        speed = xs[3]
        if self.kind == "ackermann":
            x[4] = steer = max(-p.steer_max_rad, min(p.steer_max_rad, xs[4]))
            self._yaw_rate = self._ack.yaw_rate(speed, steer)
        else:
            # the wheels cannot exceed their top speed whatever the disturbance
            lim = p.wheel_speed_max_mps
            x[3] = speed = max(-lim, min(lim, speed))
        if not self.armed and abs(speed) < 1e-3:
            x[3] = 0.0

    def _planar_velocity(self) -> Array:
        v = self._model.velocity(self._x)
        return np.array([v[0], v[1], 0.0])

    # ------------------------------------------------------------------ truth
    @property
    def p_enu_m(self) -> Array:
        if self.kind == "quadrotor":
            return np.array([self._x[0], self._x[1], self._x[6]])
        return np.array([self._x[0], self._x[1], 0.0])

    @property
    def v_enu_mps(self) -> Array:
        if self.kind == "quadrotor":
            return np.array([self._x[2], self._x[3], self._x[7]])
        return self._v_planar.copy()

    @property
    def a_enu_mps2(self) -> Array:
        """Acceleration over the last physics sub-step (finite difference of the velocity)."""
        return self._a_enu.copy()

    @property
    def yaw_enu_rad(self) -> float:
        return float(self._x[9] if self.kind == "quadrotor" else self._x[2])

    @property
    def yaw_rate_enu_radps(self) -> float:
        return float(self._yaw_rate)

    @property
    def roll_rad(self) -> float:
        """Roll of FLU in ENU (quad: from the achieved horizontal acceleration, tan(tilt) = a/g)."""
        return self.roll_pitch_rad()[0]

    def roll_pitch_rad(self) -> tuple[float, float]:
        """(roll, pitch) of FLU in ENU at once (one tilt computation)."""
        if self.kind != "quadrotor" or self.on_ground:
            return 0.0, 0.0
        return il.tilt_from_accel(self._x[4:6], float(self._x[9]))

    @property
    def pitch_rad(self) -> float:
        """Pitch of FLU in ENU, positive nose down (quad: from the achieved horizontal acceleration)."""
        return self.roll_pitch_rad()[1]

    @property
    def speed_mps(self) -> float:
        """Signed forward speed (rovers: the model's v; quad: horizontal velocity along the heading)."""
        if self.kind == "quadrotor":
            yaw = float(self._x[9])
            return float(math.cos(yaw) * self._x[2] + math.sin(yaw) * self._x[3])
        return float(self._x[3])

    @property
    def steer_rad(self) -> float:
        """Ackermann front-wheel angle delta3 (0 for the other kinds)."""
        return float(self._x[4]) if self.kind == "ackermann" else 0.0

    @property
    def on_ground(self) -> bool:
        if self.kind != "quadrotor":
            return True
        return bool(self._x[6] <= 0.0 and self._x[7] <= 0.0)

    @property
    def landed_state(self) -> LandedState:
        return self._landed

    @property
    def wheel_speeds_mps(self) -> tuple[float, float]:
        """Diff drive (left, right) wheel speeds v -/+ omega track/2 of the last step."""
        half = 0.5 * self.params.track_m
        v = float(self._x[3]) if self.kind != "quadrotor" else 0.0
        return v - self._yaw_rate * half, v + self._yaw_rate * half

    def reported(self) -> TelemetrySample:
        """Telemetry as the autopilot would report it: truth plus the configured Gaussian noise."""
        # The truth read once as Python floats (``tolist`` is exact): the same values and arithmetic as the
        # properties (p_enu_m, speed_mps, roll_pitch_rad, ...), without a numpy scalar per field.
        pr = self.params  # a zero standard deviation draws nothing: skip the call (the result is the same)
        x = self._x.tolist()
        quad = self.kind == "quadrotor"
        if quad:
            p = np.array([x[0], x[1], x[6]])
            v = np.array([x[2], x[3], x[7]])
            yaw = x[9]
            speed = math.cos(yaw) * x[2] + math.sin(yaw) * x[3]
            on_ground = x[6] <= 0.0 and x[7] <= 0.0
            roll, pitch = (0.0, 0.0) if on_ground else il.tilt_from_accel(x[4:6], yaw)
            steer = 0.0
        else:
            p = np.array([x[0], x[1], 0.0])
            v = self._v_planar.copy()
            yaw = x[2]
            speed = x[3]
            on_ground = True
            roll = pitch = 0.0
            steer = x[4] if self.kind == "ackermann" else 0.0
        if pr.noise_p_std_m > 0.0:
            p = self._noise_p(p)
        if pr.noise_v_std_mps > 0.0:
            v = self._noise_v(v)
        if not quad:
            p[2] = 0.0
            v[2] = 0.0
        if pr.noise_yaw_std_rad > 0.0:
            yaw = float(self._noise_yaw(np.array([yaw]))[0])
        yaw = il.wrap_pi(yaw)
        return TelemetrySample(self.t_s, p, v, self._a_enu.copy(), yaw, float(self._yaw_rate), roll, pitch,
                               speed, steer, on_ground, self._landed, self.armed)


def quad_dynamics(di: DoubleIntegrator, x: Array, w: Array, accel_tau_s: float | Array, az_tau_s: float | Array) -> Array:
    """X_dot of the altitude-held quadrotor, broadcast over leading axes (a batch of vehicles):
    DoubleIntegrator in xy driven by w = a_act + d (Eq. ``eqn: sys`` with f_v = 0, h_v = I), first-order
    lags of the achieved accelerations (tau: scalars, or one per vehicle), a vertical double
    integrator and the yaw rate. X = [px, py, vx, vy, ax_act, ay_act, z, vz, az_act, yaw],
    W = [ax_cmd, ay_cmd, dx, dy, az_cmd, yaw_rate_cmd]."""
    xy_dot = di.native_dynamics(x[..., 0:4], x[..., 4:6] + w[..., 2:4])
    tau_a = np.asarray(accel_tau_s, float)[..., None]
    return np.concatenate([
        xy_dot,
        (w[..., 0:2] - x[..., 4:6]) / tau_a,
        np.stack([x[..., 7], x[..., 8], (w[..., 4] - x[..., 8]) / az_tau_s, w[..., 5]], -1),
    ], -1)


def step_batch(vehicles: "list[SimVehicle]", dt_s: float) -> list[tuple["SimVehicle", Exception]]:
    """``v.step(dt_s)`` for every vehicle, with one vectorised RK4 call per sub-step for each group of
    vehicles of the same kind and geometry instead of one call per vehicle. Each vehicle gets exactly
    the arithmetic of its own ``step`` (the dynamics are elementwise over the batch axis), so the
    states are bit for bit those of stepping them one by one. A vehicle whose input computation
    fails does not move; the failures are returned (the caller counts them), the others go on."""
    if not dt_s > 0.0 or not math.isfinite(dt_s):
        raise ValueError(f"dt_s must be a positive finite number, got {dt_s!r}")
    groups: dict[tuple, list[SimVehicle]] = {}
    for v in vehicles:
        groups.setdefault((v.batch_key(), v.substeps(dt_s)), []).append(v)
    errors: list[tuple[SimVehicle, Exception]] = []
    for (key, n), group in groups.items():
        h = dt_s / n
        for _ in range(n):
            ok, ws = [], []
            for v in group:
                try:
                    ws.append(v._pre_substep(h))
                    ok.append(v)
                except Exception as exc:  # noqa: BLE001 - reported to the caller, the others move
                    errors.append((v, exc))
            if not ok:
                break
            x_new = rk4_step(_group_dynamics(ok), np.stack([v._x for v in ok]), np.stack(ws), h)
            # each vehicle's state becomes its row of x_new (a view: the rows are disjoint and x_new is
            # fresh every sub-step, so no copy), which _post_substep edits in place (ground, stops)
            for v, row in zip(ok, x_new):
                v._post_substep(row, h)
            if key[0] == "quadrotor":
                v_new = x_new[:, _QUAD_VEL]  # what _velocity_after reads, after the ground contact
            else:
                v_new = np.zeros((len(ok), 3))
                v_new[:, :2] = ok[0]._model.velocity(x_new)
            # a = (v_new - v_old) / h of _finish_substep, for the group at once (elementwise: the same numbers)
            a_new = (v_new - np.stack([v._v_old for v in ok])) / h
            for v, vn, a in zip(ok, v_new, a_new):
                v._finish_substep(vn, h, a)
            group = ok
    return errors


_QUAD_VEL = [2, 3, 7]  # vx, vy, vz in the quadrotor state


def _group_dynamics(group: "list[SimVehicle]"):
    v0 = group[0]
    if v0.kind != "quadrotor":
        return v0._model.native_dynamics
    tau_a = np.array([v.params.accel_tau_s for v in group])
    tau_z = np.array([v.params.az_tau_s for v in group])
    return lambda x, w: quad_dynamics(v0._di, x, w, tau_a, tau_z)
