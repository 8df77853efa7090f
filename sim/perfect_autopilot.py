"""A perfect autopilot beside the emulator: the app's vehicle link without MAVLink (backend = "perfect").

Like Crazyswarm2's ``none`` backend beside its physics one, :class:`PerfectAutopilot` implements
:class:`links.vehicle_link.VehicleLink` in-process: a model-input setpoint (the paper's u*) is applied
to the true native model exactly as `coneguard simulate` applies it (sim.plant.Plant: the same RK4 steps
of the same length, the same seeded matched disturbance d(t), the Ackermann steering stop), and the true
state is reported as telemetry (the steering angle included, which no MAVLink autopilot reports). The
other setpoints (the app's brakes, a velocity, a speed + turn rate) are realised by a first-order inner
loop on the model input, clipped to the input box. Modes, arming, takeoff and landing happen at once.

:class:`PerfectWorld` holds the vehicles and the scripted obstacles of a mission and feeds the app's
ObstacleHub with their mocap samples (the mission's ``[mocap]`` rate, noise and dropout), as
`coneguard simulate` feeds its estimators: a sample of time t is delivered before anything at time t reads
the hub. Everything runs on one clock: the event loop's (mission.timing.LoopClock), so on
mission.timing.VirtualTimeLoop a flight runs as fast as the CPU allows and, with the noise off, gives the
trajectory of `coneguard simulate` tick for tick (tests/test_perfect_autopilot.py).

Physics is lazy: the state is integrated when someone looks (telemetry) or the input changes (a
setpoint), from the previous setpoint's time, in whole physics steps on that setpoint's grid (the grid
`coneguard simulate` uses for the tick), so looking in between changes nothing.
"""

from __future__ import annotations

import asyncio
import math
from collections import Counter
from typing import Any, Callable, Sequence

import numpy as np

from control.limits import VehicleLimits
from links.errors import LinkError
from links.frames import wrap_pi
from links.pose_codec import PoseSample
from links.vehicle_link import (
    AccelSetpoint,
    LandedState,
    ModelInputSetpoint,
    Setpoint,
    Telemetry,
    VelocitySetpoint,
)
from sim.physics import SinusoidDisturbance
from sim.plant import Plant, scalar_dynamics, substeps

#: Gains of the inner loop that realises non-model setpoints (1/s): speed / velocity, heading, steering.
SPEED_GAIN_PER_S = 4.0
HEADING_GAIN_PER_S = 2.0
STEER_GAIN_PER_S = 10.0
#: Position stream rate of wait_telemetry (Hz) when not given.
TELEMETRY_RATE_HZ = 50.0
#: Two times closer than this are the same instant (the virtual clock's float arithmetic).
TIME_EPS_S = 1e-9


class PerfectAutopilot:
    """One vehicle of a :class:`PerfectWorld` behind the VehicleLink protocol (ENU, SI)."""

    def __init__(self, world: "PerfectWorld", vehicle: Any, x0: np.ndarray, *, seed: int) -> None:
        self.world = world
        self.v = vehicle
        self.name = vehicle.name
        self.model = vehicle.make_model()
        self.limits: VehicleLimits = vehicle.vehicle_limits()
        lo, hi = self.limits.input_box(self.model.kind)
        self._lo, self._hi = lo.tolist(), hi.tolist()
        run = world.cfg.run
        self.n_sub, self.step_s = substeps(run.control_rate_hz, run.physics_rate_hz)
        d_bar = float(vehicle.disturbance.d_bar or 0.0)
        smax = self.limits.steer_max_rad if math.isfinite(self.limits.steer_max_rad) else None
        self.plant = Plant(self.model, np.asarray(x0, float), SinusoidDisturbance(d_bar, 1, seed=seed), self.step_s,
                           smax)
        self._f = scalar_dynamics(self.model)
        self._rng = np.random.default_rng([seed, 0xA11])
        self._pos_std = vehicle.disturbance.position_noise_std_m
        self._vel_std = vehicle.disturbance.velocity_noise_std_mps
        t0 = world.now()
        self._t_commit = t0            # time of the committed state (the last setpoint, or the start)
        self._t_state = t0             # time of the state reported
        self._x_look: tuple[float, np.ndarray] | None = None  # (time, state) of the last look ahead
        self._sp: Setpoint | None = None
        self._u = np.zeros((1, 2))     # the model input held since _t_commit
        self.armed = False
        self.mode = "HOLD"
        self.offboard = False
        self.altitude_m = 0.0
        self.landed = LandedState.ON_GROUND
        self.setpoints_sent = 0
        self.counters: Counter[str] = Counter()
        self.closed = False
        self.position_stream = True  # False: the position stops updating (its stamp ages), like a stream switched off
        self._frozen: Telemetry | None = None
        self._text_handlers: list[Callable[[float, str], None]] = []
        self.mode_changes: list[dict[str, Any]] = []  # every mode / armed change the app did not ask for (injected)

    # ------------------------------------------------------------------ physics
    def _state_at(self, t: float) -> tuple[float, np.ndarray]:
        """The state after the whole physics steps from the committed time up to t (not committed)."""
        n = int(math.floor((t - self._t_commit) / self.step_s + TIME_EPS_S / self.step_s))
        if n <= 0:
            return self._t_commit, self.plant.x
        look = self._x_look
        t_n = self._t_commit + n * self.step_s
        if look is not None and abs(look[0] - t_n) < TIME_EPS_S:
            return look
        x, _ = self.plant.integrate(self.plant.x, self._u, self._t_commit, n)
        self._x_look = (t_n, x)
        return t_n, x

    def _commit(self, t: float) -> None:
        """Integrate up to t with the held input and start a new input interval there."""
        t_n, x = self._state_at(t)
        rest = t - t_n
        if rest > TIME_EPS_S:  # a setpoint between physics steps (real time): the partial step too
            x, _ = self.plant.integrate(x, self._u, t_n, 1) if abs(rest - self.step_s) < TIME_EPS_S else \
                Plant(self.model, x, self.plant.disturbance, rest, self.plant.steer_max_rad).integrate(x, self._u, t_n, 1)
            t_n = t
        self.plant.x = x
        self._t_commit = t_n if rest > TIME_EPS_S else t
        self._x_look = None

    def last_state(self) -> np.ndarray:
        """The latest state computed (no integration: up to one control tick old), for the mocap bodies."""
        look = self._x_look
        return (look[1] if look is not None else self.plant.x)[0]

    def true_state(self) -> np.ndarray:
        """The true native state now (one vehicle, (n,))."""
        return self._state_at(self.world.now())[1][0].copy()

    def _input_for(self, sp: Setpoint | None, x: np.ndarray) -> np.ndarray:
        """The model input that realises a setpoint (model input: itself; others: the inner loop)."""
        if not (self.offboard and self.armed) or sp is None:
            sp = VelocitySetpoint(0.0, 0.0, purpose="hold")  # not following us: the autopilot holds
        kind = self.model.kind
        t = type(sp)
        if t is ModelInputSetpoint:
            return np.array([[sp.u1, sp.u2]])
        if t is AccelSetpoint:
            u = [sp.ax_enu_mps2, sp.ay_enu_mps2] if kind == "quadrotor" else [0.0, 0.0]
        elif kind == "quadrotor":
            vx, vy = (sp.vx_enu_mps, sp.vy_enu_mps) if t is VelocitySetpoint else (0.0, 0.0)
            u = [SPEED_GAIN_PER_S * (vx - x[2]), SPEED_GAIN_PER_S * (vy - x[3])]
        else:
            v, head = float(x[3]), float(x[2])
            if t is VelocitySetpoint:
                speed = math.hypot(sp.vx_enu_mps, sp.vy_enu_mps)
                rate = HEADING_GAIN_PER_S * wrap_pi(math.atan2(sp.vy_enu_mps, sp.vx_enu_mps) - head) if speed > 0 else 0.0
            else:  # SpeedYawRateSetpoint
                speed, rate = sp.speed_mps, sp.yaw_rate_enu_radps
            u1 = SPEED_GAIN_PER_S * (speed - v)
            if kind == "diffdrive":
                u2 = rate
            else:
                steer = self.model.steer_for_yaw_rate(rate, v, self.limits.steer_max_rad) if abs(v) > 1e-3 else 0.0
                u2 = STEER_GAIN_PER_S * (steer - float(x[4]))
            u = [u1, u2]
        return np.array([[min(self._hi[0], max(self._lo[0], u[0])), min(self._hi[1], max(self._lo[1], u[1]))]])

    def _reinput(self) -> None:
        now = self.world.now()
        self._commit(now)
        self._u = self._input_for(self._sp, self.plant.x[0])

    # ------------------------------------------------------------------ VehicleLink
    async def connect(self) -> None:
        if self.closed:
            raise LinkError(f"perfect autopilot {self.name!r} is closed")

    async def wait_ready(self) -> None:
        return None

    def telemetry(self) -> Telemetry:
        now = self.world.now()
        self.world.deliver(now)
        if not self.position_stream:  # the position stream is off (a fault to test the watchdogs): it ages
            if self._frozen is None:
                self._frozen = self._telemetry_at(now)
            f = self._frozen
            return Telemetry(p_enu_m=f.p_enu_m, v_enu_mps=f.v_enu_mps, yaw_enu_rad=f.yaw_enu_rad,
                             yaw_rate_enu_radps=f.yaw_rate_enu_radps, armed=self.armed, mode=self.mode,
                             offboard=self.offboard, landed_state=self.landed, t_position_mono_s=f.t_position_mono_s,
                             t_attitude_mono_s=f.t_attitude_mono_s, t_heartbeat_mono_s=now, t_landed_mono_s=now,
                             steer_rad=f.steer_rad)
        self._frozen = None
        return self._telemetry_at(now)

    def _telemetry_at(self, now: float) -> Telemetry:
        t, xb = self._state_at(now)
        x = xb[0]
        p = self.model.position(x)
        ups = self.model.velocity(x)
        px, py, vx, vy = float(p[0]), float(p[1]), float(ups[0]), float(ups[1])
        if self._pos_std > 0:
            px, py = (px, py) + self._rng.normal(scale=self._pos_std, size=2)
        if self._vel_std > 0:
            vx, vy = (vx, vy) + self._rng.normal(scale=self._vel_std, size=2)
        kind = self.model.kind
        yaw = float(x[2]) if kind != "quadrotor" else math.atan2(vy, vx) if (vx or vy) else 0.0
        rate = self._f(tuple(x.tolist()), float(self._u[0, 0]), float(self._u[0, 1]))[2] if kind != "quadrotor" else 0.0
        stamp = now if abs(now - t) < TIME_EPS_S else t
        return Telemetry(p_enu_m=(px, py, self.altitude_m), v_enu_mps=(vx, vy, 0.0), yaw_enu_rad=yaw,
                         yaw_rate_enu_radps=float(rate), armed=self.armed, mode=self.mode, offboard=self.offboard,
                         landed_state=self.landed, t_position_mono_s=stamp, t_attitude_mono_s=stamp,
                         t_heartbeat_mono_s=now, t_landed_mono_s=now,
                         steer_rad=float(x[4]) if kind == "ackermann" else math.nan)

    async def wait_telemetry(self, timeout_s: float = 2.0) -> Telemetry:
        """The next position of the stream (at ``world.telemetry_rate_hz`` on the world's grid)."""
        period = 1.0 / self.world.telemetry_rate_hz
        now = self.world.now()
        k = math.floor((now - self.world.t0) / period + TIME_EPS_S) + 1  # the stream's next instant after now
        await self.world.clock.sleep_until(self.world.t0 + k * period)
        return self.telemetry()

    def send_setpoint(self, sp: Setpoint) -> None:
        if self.closed:
            raise LinkError(f"perfect autopilot {self.name!r} is closed")
        if type(sp) is ModelInputSetpoint and not all(map(math.isfinite, (sp.u1, sp.u2))):
            raise ValueError("non-finite model input")
        self._sp = sp
        self.setpoints_sent += 1
        self.counters[type(sp).__name__] += 1
        self._reinput()

    async def arm(self) -> None:
        self.armed = True

    async def disarm(self, force: bool = False) -> None:
        self._reinput()
        self.armed = False

    async def takeoff(self, alt_m: float) -> None:
        self.altitude_m, self.landed, self.mode = float(alt_m), LandedState.IN_AIR, "LOITER"

    async def start_offboard(self) -> None:
        self.mode, self.offboard = "OFFBOARD", True
        self._reinput()

    async def hold(self) -> None:
        self.mode, self.offboard = "HOLD", False
        self._reinput()

    async def land(self) -> None:
        self.mode, self.offboard = "LAND", False
        self._reinput()
        self.altitude_m, self.landed = 0.0, LandedState.ON_GROUND

    async def close(self) -> None:
        self.closed = True

    # ------------------------------------------------------------------ fault injection (tests)
    def add_statustext_handler(self, handler: Callable[[float, str], None]) -> Callable[[], None]:
        """Call ``handler(t, text)`` for every STATUSTEXT this autopilot emits; returns a remover."""
        self._text_handlers.append(handler)
        return lambda: self._text_handlers.remove(handler) if handler in self._text_handlers else None

    def statustext(self, text: str) -> None:
        now = self.world.now()
        for h in list(self._text_handlers):
            h(now, text)

    def inject_mode(self, mode: str, reason: str = "", *, armed: bool | None = None) -> None:
        """The autopilot changes mode (and / or disarms) on its own, like a pilot's switch or a failsafe: seen in
        the next telemetry, announced by a STATUSTEXT ``reason``."""
        self._reinput()
        self.mode, self.offboard = mode, mode == "OFFBOARD"
        if armed is not None:
            self.armed = armed
        self.mode_changes.append({"t_s": self.world.now(), "mode": mode, "armed": self.armed, "reason": reason})
        self._reinput()
        if reason:
            self.statustext(reason)


class PerfectWorld:
    """The vehicles (one :class:`PerfectAutopilot` each) and scripted obstacles of a mission on one clock.

    Args:
        cfg: the mission (its vehicles start at their configured / reference initial state, as in simulate).
        clock: a mission.timing clock (``now()``, ``sleep_until``); LoopClock on a VirtualTimeLoop for tests.
        vehicles: names to put in the world (default: those with backend = "perfect").
        on_sample: where mocap samples go (``MissionApp.hub.on_sample``); may be set later (:meth:`attach`).
    """

    def __init__(self, cfg: Any, clock: Any, *, vehicles: Sequence[str] | None = None,
                 on_sample: Callable[[PoseSample], None] | None = None,
                 telemetry_rate_hz: float = TELEMETRY_RATE_HZ) -> None:
        self.cfg = cfg
        self.clock = clock
        self.t0 = clock.now()
        self._rate_hz = cfg.run.control_rate_hz
        self._period_s = 1.0 / cfg.run.control_rate_hz
        self.telemetry_rate_hz = telemetry_rate_hz
        names = list(vehicles) if vehicles is not None else [v.name for v in cfg.vehicles if v.backend == "perfect"]
        self.links: dict[str, PerfectAutopilot] = {}
        for i, name in enumerate(names):
            v = cfg.vehicle(name)
            self.links[name] = PerfectAutopilot(self, v, v.initial_state(), seed=cfg.run.seed + i)
        self.obstacles = [(o.name, o.make_motion()) for o in cfg.obstacles if o.source == "scripted"]
        self.counters: Counter[str] = Counter()
        self.drops: Counter[str] = Counter()
        self._on_sample = on_sample
        self._k = 0
        m = cfg.mocap
        self._rate, self._noise, self._dropout = m.rate_hz, m.position_noise_std_m, m.dropout
        self._rng = np.random.default_rng([cfg.run.seed, 0x30CA])

    def now(self) -> float:
        """The clock, on the control grid t0 + k / run.control_rate_hz when within TIME_EPS_S of it (float sums of
        other timers' periods land an ulp off; `coneguard simulate` integrates from exactly k / rate)."""
        t = self.clock.now()
        k = round((t - self.t0) * self._rate_hz)
        on_grid = self.t0 + k * self._period_s
        return on_grid if abs(t - on_grid) < TIME_EPS_S else t

    def attach(self, on_sample: Callable[[PoseSample], None]) -> None:
        self._on_sample = on_sample
        self.deliver(self.now())

    def deliver(self, t: float) -> None:
        """Every mocap sample up to time t (world time t - t0 on the [mocap] grid) to the hub."""
        if self._on_sample is None:
            return
        while True:
            tm = self._k / self._rate
            if tm > t - self.t0 + 1e-12:
                return
            self._k += 1
            for name, motion in self.obstacles:
                if self._dropout > 0 and self._rng.random() < self._dropout:
                    self.drops["dropout"] += 1
                    continue
                p = np.asarray(motion.state(tm)[0], float)
                if self._noise > 0:
                    p = p + self._rng.normal(scale=self._noise, size=2)
                self._on_sample(PoseSample(name, self.t0 + tm, (float(p[0]), float(p[1]), 0.0), None, None,
                                           self.t0 + tm, "perfect"))
                self.counters["samples"] += 1
            for name, ap in self.links.items():  # the vehicles' own mocap bodies (fleet obstacles)
                x = ap.last_state()
                body = ap.v.body
                self._on_sample(PoseSample(body, self.t0 + tm, (float(x[0]), float(x[1]), ap.altitude_m), None, None,
                                           self.t0 + tm, "perfect"))

    async def __aenter__(self) -> "PerfectWorld":
        return self

    async def __aexit__(self, *exc: object) -> None:
        for ap in self.links.values():
            await ap.close()


__all__ = ["PerfectAutopilot", "PerfectWorld"]
_ = asyncio  # the protocol's coroutines run on the caller's loop
