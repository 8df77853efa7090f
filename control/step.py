"""One control step of the closed loop, shared by the mission app, `coneguard simulate`, the Monte Carlo
and the benchmarks: measured native state, reference time, obstacle set -> filtered input u* and one
tick record.

The step (paper: Section ``sec:sliding`` and the C3BF-QP ``eq:main_qp_tv``):

1. prediction: the measured state is ``tel_age_s`` old (telemetry travels, ticks wake late); its position
   is carried forward to the tick with its own velocity (one explicit Euler step of p_dot = upsilon: the
   ages are a few ms, the error O(age^2)); the other components are left as measured (see predict).
2. the rovers' speed floor: h_v is singular at v = 0 (Assumption ``ass:forward_motion``), so the
   SMC sees v >= max(v_min, ``min_control_speed_mps``). The filter sees the state as measured: its rows
   need h_v, not its inverse, and its speed limits must act on the true speed (a floored speed would let
   it brake a slower vehicle through v = 0);
3. the reference sample: p_ref at the mission time, re-timed after an avoidance the vehicle cannot recover
   from on its own (control.rejoin: the same in the app and in `coneguard simulate`);
4. SMC: u_smc of Eq. ``eqn:control_law_simplified`` (control.smc);
5. safety filter: u* of Eq. ``eq:main_qp_tv`` (control.safety), with the geofence rows when a fence is given
   (control.geofence);
6. the tick record: one float64 vector with a fixed column layout (:attr:`ControlStep.columns`) written
   in place, so observers (flight log, live view, publishers) read it without building a dict.

Pure: no clock, no I/O. ``timer`` (e.g. ``time.perf_counter``), when given, is only read to fill the
``qp_us`` / ``step_us`` columns.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np
from numpy.typing import NDArray

from control import step_kernel as sk
from control.cbf import N_ROW_COLS, ObstacleSet, held_steer_rad
from control.geofence import Geofence
from control.limits import VehicleLimits
from control.models import Ackermann, DoubleIntegrator, PlanarModel, Unicycle, scalar_dynamics
from control.qp import _KKT_TOL, ACTIVE_TOL, NO_GUESS
from control.reference import RefSample
from control.rejoin import Rejoin, RejoinParams
from control.rows import TickRows
from control.safety import InputBox, SafetyFilter, SafetyParams, SafetyResult, Tick, _result
from control.smc import SlidingModeController, SMCOutput, SMCParams

Array = NDArray[np.float64]

#: Correction ||u* - u_smc|| above which the filter counts as not transparent (barrier_active).
CORRECTION_TOL = 1e-6
#: A soft-barrier slack above this counts as active (slack_active_steps of mission.metrics).
SLACK_TOL = 1e-6


@dataclass(frozen=True)
class StepParams:
    """What the step adds to the controller and the filter.

    min_control_speed_mps: rovers: the SMC's speed floor besides limits.v_min_mps (the larger wins). 0: the floor
      is v_min itself (> 0 for rovers, mission.config refuses less), which keeps h_v^-1 finite; a larger one
      would change the nominal input of every vehicle flying between v_min and it.
    max_prediction_s: the state is predicted forward over at most this age (older telemetry is the
      watchdogs' business: mission.failsafe brakes on it).
    """

    min_control_speed_mps: float = 0.0
    max_prediction_s: float = 0.1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min_control_speed_mps) and self.min_control_speed_mps >= 0.0):
            raise ValueError(f"StepParams.min_control_speed_mps must be >= 0, got {self.min_control_speed_mps!r}")
        if not (math.isfinite(self.max_prediction_s) and self.max_prediction_s >= 0.0):
            raise ValueError(f"StepParams.max_prediction_s must be >= 0, got {self.max_prediction_s!r}")


#: The fixed part of the record, in order (ENU, SI). Then ``state_<name>`` per native state component,
#: then ``h_<body>``, ``on_<body>``, ``recovering_<body>`` per obstacle row.
FIXED_COLUMNS: tuple[str, ...] = (
    "t_s",                        # reference time of the tick
    "p_x_m", "p_y_m",             # p of the state used (Eq. eqn: sys)
    "v_x_mps", "v_y_mps",         # upsilon of the state used
    "p_ref_x_m", "p_ref_y_m", "v_ref_x_mps", "v_ref_y_mps",
    "e1_x_m", "e1_y_m",           # e1 = p_ref - p
    "e2_x_mps", "e2_y_mps",       # e2 = p_ref_dot - upsilon
    "S_x", "S_y",                 # sliding variable
    "u_smc_1", "u_smc_2",         # nominal input (eqn:control_law_simplified)
    "u_1", "u_2",                 # filtered input u* (eq:main_qp_tv)
    "ok", "fallback", "min_h", "active_rows", "qp_iterations", "correction", "slack_max", "barrier_active",
    "lambda", "robot_radius_m",
    "dt_s",                       # measured time since the previous setpoint
    "tel_age_s",                  # age of the measurement the step used
    "prediction_s",               # how far the state was predicted forward (min(age, max_prediction_s))
    "qp_us", "step_us",           # filter time, whole step time (NaN without a timer)
    "t_ref_s",                    # reference time sampled: t_s + ref_offset_s (control.rejoin)
    "ref_offset_s",               # schedule offset of the reference (< 0: behind the mission's timing)
    "rejoin_state",               # 0 on schedule, 1 rejoining the path, 2 catching up (control.rejoin)
    "fence_clearance_m",          # signed distance of the robot disk to the geofence (+inf: no fence)
)
_IX = {name: i for i, name in enumerate(FIXED_COLUMNS)}
#: the fixed columns written in one call (struct.pack_into into the record's memory: a tuple of floats into a
#: numpy slice converts element by element at several times the cost)
_PACK_FIXED = struct.Struct(f"={len(FIXED_COLUMNS)}d")


def record_columns(state_names: Sequence[str], obstacle_names: Sequence[str]) -> tuple[str, ...]:
    """The record layout of a vehicle with these native states and obstacle rows."""
    cols = list(FIXED_COLUMNS)
    cols += [f"state_{s}" for s in state_names]
    for b in obstacle_names:
        cols += [f"h_{b}", f"on_{b}", f"recovering_{b}"]
    return tuple(cols)


class StepOutput(NamedTuple):
    """What one step returns: u* (2,), the SMC output, the filter's full result, the reference sample and
    the (predicted) state the filter used; the record itself is :attr:`ControlStep.record` (overwritten
    every step)."""

    u: Array
    smc: SMCOutput
    safety: SafetyResult
    ref: RefSample
    x: Array


class ControlStep:
    """The SMC + C3BF-QP step of one vehicle, with its tick record.

    Args:
        model, reference: the native model (control.models) and p_ref(t) (control.reference).
        smc_params, safety_params, limits, robot_radius_m: controller, filter (built once), input box.
        obstacle_names: the fixed row order of the ObstacleSets passed to :meth:`__call__`.
        record: a float64 buffer of ``len(columns)`` to write the record into (a slice of a log row, so
            the log encodes it without a copy); None allocates one.
        timer: a seconds counter read only for the ``qp_us`` / ``step_us`` columns.
        keep_indices: state components not to predict (estimated up to now by the caller).
        rejoin: the re-timing of the reference after an avoidance (control.rejoin); None: its defaults.
        geofence: keep-in region / keep-out polygons as hard rows of the filter (control.geofence); None: none.
    """

    def __init__(self, model: PlanarModel, reference: Any, smc_params: SMCParams, safety_params: SafetyParams,
                 limits: VehicleLimits, robot_radius_m: float, obstacle_names: Sequence[str] = (), *,
                 params: StepParams | None = None, record: Array | None = None,
                 timer: Callable[[], float] | None = None, keep_indices: Sequence[int] = (),
                 rejoin: RejoinParams | None = None, geofence: Geofence | None = None) -> None:
        self.model = model
        self.reference = reference
        self.limits = limits
        self.params = params or StepParams()
        self.smc = SlidingModeController(model, smc_params)
        self.box = InputBox.from_limits(limits, model.kind)
        self.safety = SafetyFilter(model, self.box, safety_params, robot_radius_m, limits, geofence)
        self.rejoin = Rejoin(model, reference, limits, rejoin,
                             steer_hold_rad=held_steer_rad(limits.steer_max_rad, safety_params.gamma_soft,
                                                           safety_params.d_bar))
        self._encounter = False  # an obstacle row was on at the previous tick (the rejoin waits for the end)
        self.robot_radius_m = float(robot_radius_m)
        self.obstacle_names = tuple(obstacle_names)
        self.columns = record_columns(model.state_names, self.obstacle_names)
        n = len(self.columns)
        if record is None:
            record = np.full(n, np.nan)
        elif record.shape != (n,) or record.dtype != np.float64 or not record.flags.c_contiguous:
            raise ValueError(f"record buffer must be contiguous float64 of shape ({n},), got {record.dtype} "
                             f"{record.shape}{'' if record.flags.c_contiguous else ' (strided)'}")
        self.record = record
        self.status = ""
        self.timer = timer
        self._n_state = len(model.state_names)
        self._state0 = len(FIXED_COLUMNS)
        self._obs0 = self._state0 + self._n_state
        self._rover = model.kind != "quadrotor"
        self._speed_floor = max(limits.v_min_mps, self.params.min_control_speed_mps)
        self.keep = tuple(int(i) for i in keep_indices)
        self._u_applied: tuple[float, float] = (0.0, 0.0)  # held since the previous setpoint (for prediction)
        self._f = scalar_dynamics(model)
        self.lambda_ = float(smc_params.lambda_)
        self.filtered = True
        #: the fused path (control.step_kernel) where it applies; False runs the reference path every tick
        self.fused = True
        self._prm = _fused_params(self)
        self._dyn = np.empty(7)
        #: the last tick was answered in the fused kernel (u_smc or the closed form; False: Python's QP path)
        self.kernel_answered = False
        self._guess_of: Any = None
        self._guess_w = self._guess_p = np.zeros(0, np.int64)
        if self._prm is not None:
            self._warm_up()

    def _warm_up(self) -> None:
        """Run the fused kernels once per process and model kind (compiled on a machine's first process, cached on
        disk for the later ones, as control.safety's), here and not on the first control tick: on a copy of this
        step (so no state of this one is touched), a scene with the nominal optimal and one with a row on."""
        if self._kind_code in _WARMED:
            return
        _WARMED.add(self._kind_code)
        twin = ControlStep(self.model, self.reference, self.smc.params, self.safety.params, self.limits,
                           self.robot_radius_m, self.obstacle_names, params=self.params, rejoin=self.rejoin.params)
        v = max(1.0, self._speed_floor)
        x = self.model.state_from_pose(np.zeros(2), 0.0, v, 0.0)
        far = ObstacleSet(np.array([[50.0, 50.0], [60.0, 60.0]]), np.zeros((2, 2)), np.zeros((2, 2)), np.full(2, 0.2))
        near = ObstacleSet(np.array([[0.5, 0.0], [60.0, 60.0]]), np.array([[-v, 0.0], [0.0, 0.0]]), np.zeros((2, 2)),
                           np.full(2, 0.2))
        for obs in (far, near):
            twin(x, 0.0, obs, dt_s=0.02, tel_age_s=0.01)

    # ------------------------------------------------------------------------------------------
    def applied(self, u: Array | None) -> None:
        """Tell the step what the vehicle executes until the next setpoint: u* (tracking) or None (a brake,
        a hold: the autopilot's own loops, so the prediction assumes no input)."""
        self._u_applied = (0.0, 0.0) if u is None else (float(u[0]), float(u[1]))

    def predict(self, x: Array, age_s: float) -> tuple[Array, float]:
        """The position carried forward over min(age, max_prediction_s) with the measured velocity.

        Only p: p_dot = upsilon is kinematics, exact whatever the autopilot does; the rest of the state
        (velocity, heading, speed) moves through the autopilot's inner loops, which the model does not know.
        Predicting it too with the commanded input tracked no better against the emulator (rovers at ~10 ms
        median jitter: car rmse 0.20-0.25 m, against 0.07-0.60 m without any prediction and 0.12-0.38 m with
        p alone, run to run), so the step does not claim what it cannot model.
        """
        h = min(max(age_s, 0.0), self.params.max_prediction_s) if math.isfinite(age_s) else 0.0
        if h <= 0.0:
            return x, 0.0
        xs = x.tolist()
        dx = self._f(xs, *self._u_applied)
        xp = x.copy()
        xp[0] = xs[0] + h * dx[0]
        xp[1] = xs[1] + h * dx[1]
        return xp, h

    def controller_state(self, x: Array) -> Array:
        """The state the SMC sees: rovers keep v above the floor (ass:forward_motion)."""
        if self._rover and x[3] < self._speed_floor:
            x = x.copy()
            x[3] = self._speed_floor
        return x

    def __call__(self, x_meas: Array, t_ref: float, obstacles: ObstacleSet, *, dt_s: float = math.nan,
                 tel_age_s: float = 0.0, ref: RefSample | None = None) -> StepOutput:
        """One tick at reference time ``t_ref`` (``ref`` overrides the reference sample, e.g. a held point)."""
        timer = self.timer
        t0 = timer() if timer is not None else math.nan
        prm = self._prm
        fused = prm is not None and self.fused and self.filtered
        if fused:
            x = np.ascontiguousarray(x_meas, float)
            h = min(max(tel_age_s, 0.0), self.params.max_prediction_s) if math.isfinite(tel_age_s) else 0.0
            if h > 0.0:
                xp = np.empty(self._n_state)
                sk.predict_position(self._kind_code, self._kappa, x, h, xp)
                x, pred = xp, h
            else:
                pred = 0.0
        else:
            x, pred = self.predict(np.asarray(x_meas, float), tel_age_s)
        if ref is None:
            ref, tau = self.rejoin.sample(t_ref, x, self._encounter)
        else:
            tau = math.nan  # a held point, not the reference
        if fused:
            gate = self.safety.backup
            if gate is None or not gate.executing:
                done = self._fused(x, ref, obstacles, t_ref, dt_s, tel_age_s, pred, tau, t0)
                if done is not None:
                    return done
        xc = self.controller_state(x)
        out = self.smc(xc, ref)
        t1 = timer() if timer is not None else math.nan
        res = self.safety.filter(x, out.u, obstacles) if self.filtered else self._unfiltered(out.u, obstacles)
        t2 = timer() if timer is not None else math.nan
        act = res.active_obstacles
        self._encounter = encounter = act.size > 0 and np.count_nonzero(act) > 0
        self._write(t_ref, x, xc is not x, ref, out, res, dt_s, tel_age_s, pred, (t2 - t1) * 1e6, (t2 - t0) * 1e6,
                    tau, encounter)
        self.status = res.status
        return StepOutput(res.u, out, res, ref, x)

    def _fused(self, x: Array, ref: RefSample, obstacles: ObstacleSet, t_ref: float, dt_s: float, age_s: float,
               pred: float, tau: float, t0: float) -> StepOutput | None:
        """The SMC and the filter through control.step_kernel.fused_tick; the QP path of control.safety on the rows
        it built when u_smc is not the optimum. None: the input is not finite (nothing was updated; the reference
        path's filter gives its invalid-input fallback)."""
        timer = self.timer
        safety = self.safety
        rb = safety.rows
        n = obstacles.pva.shape[0]
        if rb._sel.shape[0] < n:
            rb._sel = np.empty((n, 4))
        on = np.empty(n, np.bool_)
        rec = np.empty(n, np.bool_)
        rows_out = np.empty((n, N_ROW_COLS))   # fresh: the result keeps views of it
        o = np.empty(sk.N_OUT)
        active = np.empty(n + safety.n_soft, np.bool_)
        dyn = self._dyn
        rj = self.rejoin
        dyn[0], dyn[1], dyn[2], dyn[3], dyn[4], dyn[5], dyn[6] = t_ref, dt_s, age_s, pred, tau, rj.offset_s, rj.state
        act = rb.activation
        t1 = timer() if timer is not None else math.nan
        f64 = np.ascontiguousarray
        qp = safety.qp
        if qp.guess is not self._guess_of:  # the QP's active-set guess as the kernel takes it (re-encoded on change)
            W, P = qp.guess
            self._guess_of, self._guess_w, self._guess_p = qp.guess, np.array(W, np.int64), np.array(P, np.int64)
        slack = np.empty(safety.n_soft)
        code = sk.fused_tick(self._prm, x, f64(ref.p, float), f64(ref.v, float), f64(ref.a, float), obstacles.pva,
                             obstacles.radius_m, act._on, act._rec, rb._soft_codes, rb._soft_out, rows_out, on, rec,
                             rb._sel, active, o, self.record, dyn, self._n_state, len(self.obstacle_names),
                             self._guess_w, self._guess_p, slack)
        self.kernel_answered = False
        if code == sk.INVALID:
            return None
        act.commit(on, rec)
        u_smc = o[0:2]
        out = object.__new__(SMCOutput)  # the frozen dataclass's fields without its __init__'s four setattrs
        object.__setattr__(out, "__dict__", {"u": u_smc, "S": o[2:4], "e1": o[4:6], "e2": o[6:8]})
        if code == sk.DONE:
            t2 = timer() if timer is not None else math.nan
            r = self.record
            r[32], r[33] = (t2 - t1) * 1e6, (t2 - t0) * 1e6
            closed = o[sk.O_CLOSED] != 0.0
            if not closed:  # u_smc itself: no guess for the next tick (control.qp solve)
                qp.guess = NO_GUESS
            u = o[sk.O_U:sk.O_U + 2].copy()
            soft_out = rb._soft_out
            h_true = rows_out[:, 0] if n else _EMPTY
            res = _result(dict(
                u=u, u_nominal=u_smc, ok=True, status="solved", fallback=False, iterations=0,
                slack=slack, active_obstacles=on, active_rows=active, h=h_true,
                min_h=float(o[sk.O_MINH]), correction=float(r[24]), recovering=rec,
                clearance_m=rows_out[:, 1] if n else _EMPTY, soft_h=soft_out[:, 3].copy(), fallback_action="",
                dropped_obstacles=int(o[sk.O_DROPPED]), retried=False, outer_iterations=0,
                min_h_active=float(o[sk.O_MINACT]), qp_called=closed, violation=0.0, backup_clearance_m=math.inf,
                fallback_reason="", u_qp=u, fence_h=_EMPTY, fence_clearance_m=math.inf, fence_active=_EMPTY_BOOL,
                backup_fence_m=math.inf))
            self._encounter = bool(n) and bool(on.any())
            self.status = "solved"
            self.kernel_answered = True
            return StepOutput(u, out, res, ref, x)
        # NEEDS_QP: the rest of control.safety's build on these rows, then its solve (closed form, ProxSuite, ...)
        k = int(o[sk.O_K])
        sel = rb._sel
        obstacle_list = [(int(i), c0, c1, b) for i, c0, c1, b in sel[:k].tolist()] if k else []
        if not n:
            rows_out = np.empty((0, N_ROW_COLS))
        rows = TickRows(obstacle_list, [], rb._soft_out.tolist(), rows_out[:, 0], rows_out[:, 1], on, rec,
                        int(o[sk.O_DROPPED]), float(o[sk.O_MINACT]), _EMPTY, math.inf, k, float(o[sk.O_MINH]),
                        rb._soft_out[:, 3].copy())
        kin = tuple(o[sk.O_KIN:sk.O_KIN + 12].tolist())
        box = tuple(o[sk.O_BOX:sk.O_BOX + 4].tolist())
        un0, un1 = u_smc.tolist()
        if safety.params.recovery == "brake" and rec.any():
            res = safety._braking(x, kin[2:4], u_smc, box, "recovery_brake", "recovery_brake", n, rows)
        else:
            safety.qp.load(rows, (un0, un1), box)
            res = safety.solve(Tick(x, kin, u_smc, n, rows, box, obstacles))  # type: ignore[arg-type]
        t2 = timer() if timer is not None else math.nan
        actv = res.active_obstacles
        self._encounter = encounter = actv.size > 0 and np.count_nonzero(actv) > 0
        floored = self._rover and x[3] < self._speed_floor
        self._write(t_ref, x, floored, ref, out, res, dt_s, age_s, pred, (t2 - t1) * 1e6, (t2 - t0) * 1e6, tau,
                    encounter)
        self.status = res.status
        return StepOutput(res.u, out, res, ref, x)

    def _unfiltered(self, u_smc: Array, obstacles: ObstacleSet) -> SafetyResult:
        """No filter (``filtered = False``: shows that a scenario is a genuine collision course): u_smc
        clipped to the input box, no QP built or called."""
        box = self.box
        u = np.clip(u_smc, box.lower, box.upper)
        n = obstacles.p.shape[0]
        return SafetyResult(u=u, u_nominal=np.asarray(u_smc, float), ok=False, status="unfiltered", fallback=False,
                            iterations=0, slack=np.zeros(0), active_obstacles=np.zeros(n, bool),
                            active_rows=np.zeros(n, bool), h=np.full(n, np.nan), min_h=math.inf,
                            correction=float(np.linalg.norm(u - u_smc)), qp_called=False)

    # ------------------------------------------------------------------------------------------
    def _write(self, t_ref: float, x: Array, floored: bool, ref: RefSample, out: SMCOutput, res: SafetyResult,
               dt_s: float, age_s: float, pred_s: float, qp_us: float, step_us: float, tau: float,
               encounter: bool) -> None:
        r = self.record
        rp, rv = ref.p, ref.v
        rp0, rp1 = float(rp[0]), float(rp[1])
        rv0, rv1 = float(rv[0]), float(rv[1])
        e10, e11 = out.e1.tolist()
        e20, e21 = out.e2.tolist()
        S0, S1 = out.S.tolist()
        us0, us1 = out.u.tolist()
        uu0, uu1 = res.u.tolist()
        px, py = rp0 - e10, rp1 - e11
        if not floored:  # the SMC saw the state itself: upsilon = p_ref_dot - e2
            vx, vy = rv0 - e20, rv1 - e21
        else:  # the speed was floored for the SMC: the state's own velocity
            vx, vy = self.model.velocity(x).tolist()
        slack = res.slack
        rj = self.rejoin
        timed = math.isfinite(tau)
        _PACK_FIXED.pack_into(
            r.data, 0, t_ref, px, py, vx, vy, rp0, rp1, rv0, rv1, e10, e11, e20, e21, S0, S1, us0, us1, uu0, uu1,
            1.0 if res.ok else 0.0, 1.0 if res.fallback else 0.0, res.min_h,
            float(np.count_nonzero(res.active_rows)), float(res.iterations), res.correction,
            max(slack.tolist(), default=0.0),
            1.0 if (encounter or res.correction > CORRECTION_TOL) else 0.0,
            self.lambda_, self.robot_radius_m, dt_s, age_s, pred_s, qp_us, step_us,
            tau, rj.offset_s if timed else math.nan, float(rj.state), res.fence_clearance_m)
        s0 = self._state0
        r[s0:s0 + self._n_state] = x
        m = len(self.obstacle_names)
        if m:
            o0, o1 = self._obs0, self._obs0 + 3 * m
            h, on, rec = res.h, res.active_obstacles, res.recovering
            if len(h) == m and len(on) == m and np.size(rec) == m:  # the usual case: one entry per row
                r[o0:o1:3] = h
                r[o0 + 1:o1:3] = on
                r[o0 + 2:o1:3] = rec
                return
            o = r[o0:o1].reshape(m, 3)
            n_h = min(len(h), m)
            o[:, 0] = np.nan
            o[:n_h, 0] = h[:n_h]
            o[:, 1] = 0.0
            n_on = min(len(on), m)
            o[:n_on, 1] = on[:n_on]
            o[:, 2] = 0.0
            n_rec = min(np.size(rec), m)
            if n_rec:
                o[:n_rec, 2] = rec[:n_rec]


_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)
_EMPTY_BOOL = np.zeros(0, bool)
_EMPTY_BOOL.setflags(write=False)
#: model kinds whose fused kernels this process has run (ControlStep._warm_up)
_WARMED: set[int] = set()
_KIND_CODES = {DoubleIntegrator: sk.KIND_QUAD, Unicycle: sk.KIND_UNICYCLE, Ackermann: sk.KIND_ACKERMANN}


def _fused_params(step: ControlStep) -> Array | None:
    """control.step_kernel's constant vector of this step, or None where the fused path does not apply: a model it
    has no closed forms for, a geofence (its rows are built in Python), or a filter that calls the QP every tick."""
    model, safety = step.model, step.safety
    code = _KIND_CODES.get(type(model))
    sp = safety.params
    if code is None or safety.geofence is not None or not sp.skip_qp_if_nominal_safe:
        return None
    step._kind_code = code
    step._kappa = float(getattr(model, "kappa", 0.0))
    smc = step.smc
    surf = smc.surface
    mp = smc.params
    lim = safety.limits
    act = safety.rows.activation
    mode, recovery, _, _, sens, sens_h, h_on, h_off, rr_off = act.state
    lo0, lo1, hi0, hi1 = safety._box_act
    prm = np.zeros(sk.N_PRM)
    vals = {
        sk.P_KIND: code, sk.P_KAPPA: step._kappa, sk.P_LR: float(getattr(model, "l_r_m", 1.0)),
        sk.P_FLOOR: step._speed_floor, sk.P_ROVER: 1.0 if step._rover else 0.0,
        sk.P_SURF: 0.0 if mp.surface == "linear" else 1.0, sk.P_C0: mp.c[0], sk.P_C1: mp.c[1], sk.P_K: mp.K,
        sk.P_LAM: mp.lambda_, sk.P_TA: surf._a, sk.P_TB: surf._b, sk.P_TG: surf._g, sk.P_TR: surf._r,
        sk.P_TEPS: mp.epsilon_m, sk.P_LO0: lo0, sk.P_LO1: lo1, sk.P_HI0: hi0, sk.P_HI1: hi1,
        sk.P_VMIN: lim.v_min_mps, sk.P_VMAX: lim.v_max_mps, sk.P_STEER: lim.steer_max_rad,
        sk.P_PERIOD: sp.control_period_s, sk.P_DBAR: sp.d_bar, sk.P_HARD: 1.0 if safety._hard_limits else 0.0,
        sk.P_RTRUE: safety.rows._r_true, sk.P_RENF: safety.rows._r_enf, sk.P_GAMMA: sp.gamma,
        sk.P_VEPS: sp.velocity_eps_mps, sk.P_K1: sp.recovery_k1, sk.P_K2: sp.recovery_k2, sk.P_MODE: mode,
        sk.P_RECOVERY: recovery, sk.P_SENS: sens, sk.P_SENSH: sens_h, sk.P_HON: h_on, sk.P_HOFF: h_off,
        sk.P_RROFF: rr_off, sk.P_MAXROWS: sp.max_obstacles, sk.P_GSOFT: sp.gamma_soft, sk.P_TIGHT: sp.row_tighten,
        sk.P_ACTTOL: ACTIVE_TOL, sk.P_RR: step.robot_radius_m, sk.P_CHECK_ON: 1.0 if safety.backup is not None else 0.0,
        sk.P_RHO: sp.rho, sk.P_KKT: _KKT_TOL, sk.P_CORR_TOL: CORRECTION_TOL,
    }
    for i, v in vals.items():
        prm[i] = v
    if len(FIXED_COLUMNS) != 38:  # the kernel writes the record by these positions
        raise AssertionError("control.step_kernel.fused_tick's record layout is out of date")
    return prm
