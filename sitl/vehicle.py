"""The emulated vehicle: the paper's true native models with autopilot inner loops, a matched
disturbance and sensor noise. Everything here is ENU, SI units, radians; no MAVLink, no clock.

Models (``control.models``), integrated with classic RK4 (the arithmetic of :func:`sim.physics.rk4_step`)
at ``physics_rate_hz``, compiled over the whole fleet by :mod:`sitl.physics_kernel` (the state of each
vehicle is a row of a `FleetArrays`):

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
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.models import Ackermann, Unicycle
from sitl import inner_loops as il
from sitl import physics_kernel as pk
from sim.physics import GaussianNoise, MatchedDisturbance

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
# thresholds of the physics (sitl.physics_kernel): "hold" brakes until slower than 0.1 m/s, then holds the
# position reached; a takeoff ends (IN_AIR) within 0.05 m of its altitude; a rover slower than 0.02 m/s with a
# zero speed demand stands on its brakes; above 0.02 m a quad counts as airborne (landed-state detector)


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
    if type(value) is tuple and len(value) in sizes:  # the setpoint path's floats: no numpy reduction per call
        try:
            finite = all(map(math.isfinite, value))
        except TypeError:
            finite = False  # not plain numbers: the general check below says what is wrong
        if finite:
            return np.array(value, dtype=float)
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


_KIND_CODE = {"quadrotor": pk.KIND_QUAD, "ackermann": pk.KIND_ACK, "diffdrive": pk.KIND_UNI}
_TARGET_CODE: dict[str, int] = {"idle": pk.TK_IDLE, "accel": pk.TK_ACCEL, "velocity": pk.TK_VELOCITY,
                                "body_velocity": pk.TK_BODY_VELOCITY, "position": pk.TK_POSITION, "hold": pk.TK_HOLD,
                                "takeoff": pk.TK_TAKEOFF, "land": pk.TK_LAND}
_TARGET_NAME = {v: k for k, v in _TARGET_CODE.items()}
_LANDED_CODE: dict[str, int] = {"on_ground": pk.LS_ON_GROUND, "takeoff": pk.LS_TAKEOFF, "in_air": pk.LS_IN_AIR,
                                "landing": pk.LS_LANDING}
_LANDED_NAME = {v: k for k, v in _LANDED_CODE.items()}


class FleetArrays:
    """The physics state of n vehicles, one row each (layout: `sitl.physics_kernel`).

    A `SimVehicle` keeps its state in a row of one of these: its own one-row store when built, the
    fleet's once `step_batch` steps it with others (its row is copied over and its views re-bound),
    so the compiled sub-step runs over the whole fleet with no per-vehicle Python."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.X = np.zeros((n, pk.NX))
        self.P = np.zeros((n, pk.NP))
        self.T = np.full((n, pk.NT), np.nan)
        self.S = np.zeros((n, pk.NS))
        self.D = np.zeros((n, pk.ND))
        self.noise_k = np.full(n, -1, dtype=np.int64)  # the disturbance's current noise period per row
        self.members: list[SimVehicle | None] = [None] * n
        self.rows = np.arange(n, dtype=np.int64)
        self._plans: dict[float, list[tuple[int, float, Array]]] = {}  # dt -> (sub-steps, h, rows)
        self._disturbed = np.zeros(0, dtype=np.int64)
        self._dirty = True

    def copy_row(self, dst: int, src: "FleetArrays", row: int) -> None:
        for name in ("X", "P", "T", "S", "D", "noise_k"):
            getattr(self, name)[dst] = getattr(src, name)[row]
        self._dirty = True

    def plan(self, dt_s: float, rows: Array) -> list[tuple[int, float, Array]]:
        """The rows grouped by their number of sub-steps for dt (vehicles may run different physics rates)."""
        n_sub = np.maximum(1, np.ceil(dt_s / self.P[rows, pk.P_SUBSTEP_S] - 1e-9)).astype(np.int64)  # as substeps()
        return [(int(n), dt_s / int(n), rows[n_sub == n]) for n in np.unique(n_sub).tolist()]

    def advance(self, rows: Array, n: int, h: float) -> None:
        """n sub-steps of length h of the given rows: the disturbance noise redrawn where its period
        changed (from each vehicle's own generator, as `MatchedDisturbance` draws it), then the kernel."""
        if self._dirty:
            self._disturbed = self.rows[self.P[:, pk.P_D_BAR] > 0.0]
            self._dirty = False
        for _ in range(n):
            if self._disturbed.size:
                self._redraw_noise(rows)
            pk.substep_rows(self.X, self.P, self.T, self.S, self.D, rows, h)

    def _redraw_noise(self, rows: Array) -> None:
        d_rows = self._disturbed if rows is self.rows else rows[self.P[rows, pk.P_D_BAR] > 0.0]
        k = np.floor(self.S[d_rows, pk.S_T] / self.P[d_rows, pk.P_NOISE_PERIOD]).astype(np.int64)
        changed = k != self.noise_k[d_rows]
        if not changed.any():
            return
        for r, kk in zip(d_rows[changed].tolist(), k[changed].tolist()):
            v = self.members[r]
            assert v is not None
            dist = v.disturbance
            dist._noise_k = kk
            dist._noise = dist._rng.uniform(-1.0, 1.0, size=dist.shape + (dist.dim,))
            self.D[r, pk.D_NOISE:pk.D_NOISE + 2] = dist._noise
            self.noise_k[r] = kk


class SimVehicle:
    """One emulated vehicle (see the module docstring for the models and sitl/SITL_INTERFACE for the contract).

    The physics state lives in a row of a `FleetArrays` (``_x`` is a view of it) and is advanced by the
    compiled sub-step of `sitl.physics_kernel`; targets, the landed state and the motors are read and
    written through that row."""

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
        self._h_s = 1.0 / params.physics_rate_hz
        self._a_lim = il.horizontal_accel_limit(params.accel_max_mps2, params.tilt_max_rad)
        s = params.seed
        self.disturbance = MatchedDisturbance(params.d_bar, dim=2, seed=s)
        self._noise_p = GaussianNoise(params.noise_p_std_m, seed=s + 1)
        self._noise_v = GaussianNoise(params.noise_v_std_mps, seed=s + 2)
        self._noise_yaw = GaussianNoise(params.noise_yaw_std_rad, seed=s + 3)
        self._bind(FleetArrays(1), 0)
        self._fill_params()
        self._store.T[0, pk.T_CAPTURED] = 0.0
        self._target = _Target()
        if self.kind == "quadrotor":
            # X = [px, py, vx, vy, ax_act, ay_act, z, vz, az_act, yaw]
            self._x[:] = [p0[0], p0[1], 0.0, 0.0, 0.0, 0.0, p0[2], 0.0, 0.0, yaw0]
            self._landed = "on_ground" if p0[2] <= 0.0 else "in_air"
            if p0[2] > 0.0:
                self._target = _Target("hold")
        elif self.kind == "ackermann":
            self._ack = Ackermann(l_f_m=params.l_f_m, l_r_m=params.l_r_m)
            self._x[:] = self._ack.state_from_pose(p0, yaw0, 0.0, 0.0)
            self._landed = "on_ground"
        else:
            self._uni = Unicycle()
            self._x[:] = self._uni.state_from_pose(p0, yaw0, 0.0)
            self._landed = "on_ground"
        if self.kind != "quadrotor":
            self._model = self._ack if self.kind == "ackermann" else self._uni
            v = self._model.velocity(self._x)
            self._s[pk.S_V_PLANAR:pk.S_V_PLANAR + 2] = v

    # ------------------------------------------------------------------ the state's row
    def _bind(self, store: FleetArrays, row: int) -> None:
        self._store, self._row = store, row
        store.members[row] = self
        nx = {"quadrotor": 10, "ackermann": 5, "diffdrive": 4}[self.kind]
        self._x: Array = store.X[row, :nx]  # views: the kernel's writes are the vehicle's state
        self._s: Array = store.S[row]
        self._t: Array = store.T[row]

    def _fill_params(self) -> None:
        p, row = self.params, self._store.P[self._row]
        ack = self.kind == "ackermann"
        vals = {
            pk.P_KIND: _KIND_CODE[self.kind], pk.P_SUBSTEP_S: self._h_s, pk.P_L_R: p.l_r_m,
            pk.P_KAPPA: Ackermann(l_f_m=p.l_f_m, l_r_m=p.l_r_m).kappa if ack else 0.0, pk.P_TRACK: p.track_m,
            pk.P_V_MAX: p.v_max_mps, pk.P_A_MAX: p.accel_max_mps2, pk.P_YAW_RATE_MAX: p.yaw_rate_max_radps,
            pk.P_A_LIM: self._a_lim, pk.P_VZ_UP: p.vz_up_max_mps, pk.P_VZ_DOWN: p.vz_down_max_mps,
            pk.P_AZ_MAX: p.az_max_mps2, pk.P_TAKEOFF_CLIMB: p.takeoff_climb_mps, pk.P_LAND_DESCENT: p.land_descent_mps,
            pk.P_STEER_MAX: p.steer_max_rad, pk.P_STEER_RATE_MAX: p.steer_rate_max_radps,
            pk.P_WHEEL_MAX: p.wheel_speed_max_mps, pk.P_ACCEL_TAU: p.accel_tau_s, pk.P_AZ_TAU: p.az_tau_s,
            pk.P_SPEED_TAU: p.speed_tau_s, pk.P_STEER_TAU: p.steer_tau_s, pk.P_K_POS: p.k_pos_per_s,
            pk.P_K_VEL: p.k_vel_per_s, pk.P_K_Z: p.k_z_per_s, pk.P_K_VZ: p.k_vz_per_s,
            pk.P_K_HEADING: p.k_heading_per_s, pk.P_POS_ACCEPT: p.position_accept_m,
            pk.P_D_BAR: self.disturbance.d_bar, pk.P_NOISE_FRACTION: self.disturbance.noise_fraction,
            pk.P_NOISE_PERIOD: self.disturbance.noise_period_s,
        }
        for col, value in vals.items():
            row[col] = value
        d = self._store.D[self._row]
        d[pk.D_FREQ:pk.D_FREQ + 2] = self.disturbance._freq
        d[pk.D_PHASE:pk.D_PHASE + 2] = self.disturbance._phase
        d[pk.D_NOISE:pk.D_NOISE + 2] = self.disturbance._noise
        self._store.noise_k[self._row] = self.disturbance._noise_k
        self._store._dirty = True

    @property
    def armed(self) -> bool:
        return bool(self._s[pk.S_ARMED])

    @armed.setter
    def armed(self, value: bool) -> None:
        self._s[pk.S_ARMED] = 1.0 if value else 0.0

    @property
    def t_s(self) -> float:
        """Physics time (s): the sum of the sub-steps taken."""
        return float(self._s[pk.S_T])

    @property
    def physics_steps(self) -> int:
        return int(self._s[pk.S_STEPS])

    @property
    def _landed(self) -> LandedState:
        return _LANDED_NAME[int(self._s[pk.S_LANDED])]  # type: ignore[return-value]

    @_landed.setter
    def _landed(self, value: LandedState) -> None:
        self._s[pk.S_LANDED] = _LANDED_CODE[value]

    @property
    def _target(self) -> _Target:
        """The active target, decoded from its row (a copy: set a new one to change it)."""
        t = self._t.tolist()

        def opt(i: int) -> float | None:
            return None if math.isnan(t[i]) else t[i]

        def vec(i: int, n: int) -> Array | None:
            return None if math.isnan(t[i]) else np.array(t[i:i + n])

        return _Target(_TARGET_NAME[int(t[pk.T_KIND])], a_xy=vec(pk.T_A, 2), v_xyz=vec(pk.T_V, 3),  # type: ignore[arg-type]
                       p_xyz=vec(pk.T_P, 3), z_m=opt(pk.T_Z), az_mps2=opt(pk.T_AZ), yaw_rad=opt(pk.T_YAW),
                       yaw_rate_radps=opt(pk.T_YAW_RATE), captured=bool(t[pk.T_CAPTURED]))

    @_target.setter
    def _target(self, tg: _Target) -> None:
        # the row built as a list and written in one assignment (one numpy call per setpoint, not one per field)
        vals = [math.nan] * len(self._t)
        vals[pk.T_KIND] = _TARGET_CODE[tg.kind]
        vals[pk.T_CAPTURED] = 1.0 if tg.captured else 0.0
        for col, n, value in ((pk.T_A, 2, tg.a_xy), (pk.T_V, 3, tg.v_xyz), (pk.T_P, 3, tg.p_xyz)):
            if value is not None:
                # floats, not numpy scalars (the row's assignment converts them faster); a wrong length changes the
                # list's, and the row's assignment refuses it
                vals[col:col + n] = value.tolist() if type(value) is np.ndarray else value
        for col, value in ((pk.T_Z, tg.z_m), (pk.T_AZ, tg.az_mps2), (pk.T_YAW, tg.yaw_rad),
                           (pk.T_YAW_RATE, tg.yaw_rate_radps)):
            if value is not None:
                vals[col] = value
        self._t[:] = vals

    @property
    def _yaw_rate(self) -> float:
        return float(self._s[pk.S_YAW_RATE])

    @property
    def _a_enu(self) -> Array:
        return self._s[pk.S_A:pk.S_A + 3]

    @property
    def _v_planar(self) -> Array:
        return self._s[pk.S_V_PLANAR:pk.S_V_PLANAR + 3]

    @property
    def last_disturbance(self) -> Array:
        """The matched disturbance d of the last sub-step (zero while a rover stands on its brakes)."""
        return self._s[pk.S_DIST:pk.S_DIST + 2].copy()

    @property
    def last_input(self) -> Array:
        """u of the model (before d) of the last sub-step: accel demand / [v_dot, delta3_dot | theta_dot]."""
        return self._s[pk.S_INPUT:pk.S_INPUT + 2].copy()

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
        self._store.advance(self._store.rows[self._row:self._row + 1], n, dt_s / n)

    def substeps(self, dt_s: float) -> int:
        return max(1, math.ceil(dt_s / self._h_s - 1e-9))

    # ------------------------------------------------------------------ truth
    @property
    def p_enu_m(self) -> Array:
        if self.kind == "quadrotor":
            return np.array([self._x[0], self._x[1], self._x[6]])
        return np.array([self._x[0], self._x[1], 0.0])

    def p_enu_xyz(self) -> tuple[float, float, float]:
        """:attr:`p_enu_m` as three floats (the per-setpoint path: no array)."""
        x = self._x.tolist()
        return (x[0], x[1], x[6]) if self.kind == "quadrotor" else (x[0], x[1], 0.0)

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
        st = self._s.tolist()  # the row's dynamic scalars at once (one read instead of a property each)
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
            v = np.array(st[pk.S_V_PLANAR:pk.S_V_PLANAR + 3])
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
        return TelemetrySample(st[pk.S_T], p, v, np.array(st[pk.S_A:pk.S_A + 3]), yaw, st[pk.S_YAW_RATE], roll, pitch,
                               speed, steer, on_ground, _LANDED_NAME[int(st[pk.S_LANDED])],  # type: ignore[arg-type]
                               st[pk.S_ARMED] != 0.0)


def step_batch(vehicles: "list[SimVehicle]", dt_s: float) -> list[tuple["SimVehicle", Exception]]:
    """``v.step(dt_s)`` for every vehicle, in one compiled call per sub-step over the whole fleet
    (`sitl.physics_kernel.substep_rows`) instead of one call per vehicle: the vehicles' rows are gathered
    into one `FleetArrays` on the first call (later calls with the same vehicles reuse it). Each row gets
    exactly the arithmetic of stepping its vehicle alone (the same kernel, row by row), so the states are
    bit for bit those of stepping them one by one. A vehicle whose step yields a non-finite state does
    not move (its row is restored); the failures are returned (the caller counts them), the others go on."""
    if not dt_s > 0.0 or not math.isfinite(dt_s):
        raise ValueError(f"dt_s must be a positive finite number, got {dt_s!r}")
    if not vehicles:
        return []
    store = _fleet_of(vehicles)
    plan = store._plans.get(dt_s)
    if plan is None:
        plan = store._plans[dt_s] = store.plan(dt_s, store.rows)
    before = (store.X.copy(), store.S.copy(), store.T.copy())
    for n, h, rows in plan:
        store.advance(store.rows if rows.size == store.n else rows, n, h)
    finite = np.isfinite(store.X).all(axis=1) & np.isfinite(store.S).all(axis=1)
    if finite.all():
        return []
    errors: list[tuple[SimVehicle, Exception]] = []
    for r in np.flatnonzero(~finite).tolist():
        store.X[r], store.S[r], store.T[r] = before[0][r], before[1][r], before[2][r]
        v = store.members[r]
        assert v is not None
        errors.append((v, FloatingPointError(f"vehicle {r}: the physics step gave a non-finite state; not moved")))
    return errors


def _fleet_of(vehicles: "list[SimVehicle]") -> FleetArrays:
    """The `FleetArrays` holding exactly these vehicles: the one they share, or a new one they move to."""
    store = vehicles[0]._store
    if store.n == len(vehicles) and all(v._store is store for v in vehicles):
        return store
    if len({id(v) for v in vehicles}) != len(vehicles):
        raise ValueError("step_batch: a vehicle is listed twice")
    fleet = FleetArrays(len(vehicles))
    for i, v in enumerate(vehicles):
        fleet.copy_row(i, v._store, v._row)
        v._store.members[v._row] = None
        v._bind(fleet, i)
    return fleet


def fleet_poses(sims: "list[Any]") -> Array | None:
    """The truth poses [x, y, z, roll, pitch, yaw] (ENU/FLU, one row per vehicle) of SimVehicles that share
    one `FleetArrays` (``step_batch`` stepped them together), in one compiled call; None otherwise (read
    them one by one)."""
    if not sims or not all(isinstance(s, SimVehicle) for s in sims):
        return None
    store = sims[0]._store
    if not all(s._store is store for s in sims):
        return None
    rows = np.array([s._row for s in sims], dtype=np.int64)
    out = np.empty((len(sims), 6))
    pk.poses_rows(store.X, store.P, rows, out)
    return out
