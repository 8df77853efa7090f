"""The safety filter of Eq. ``eq:main_qp_tv``: a QP over robust C3BF rows and soft barrier rows, ProxSuite dense.

    min_{u in U, delta >= 0}  ||u - u_smc||^2 + rho ||delta||^2
    s.t.  L_g h_j u >= -L_f h_j - L_t h_j - gamma h_j + ||L_g h_j||_1 d_bar      (active obstacles j, hard)
          L_g h_i u + delta_i >= -L_f h_i - gamma_i h_i + ||L_g h_i||_1 d_bar    (soft barriers i)

Decision vector z = [u1, u2, delta_1..delta_ns]; the QP has n = 2 + ns variables and
m = max_obstacles + ns inequality rows. It is built ONCE per vehicle; each tick only g, C and l change
(``qp.update``; for the rovers also the box on u, see hard_state_limits) and the solve is warm-started from
the previous result. The ProxSuite problem holds the
rows that are on at the top and only as many obstacle rows as have been needed so far (at least 4; grown,
with a cold solve, when more switch on; ProxSuite's dense cost grows with its row count even for rows
that are off). Cold solves start from ProxSuite's equality-constrained guess (here the unconstrained
optimum u_smc), which converges where a start at 0 hits max_iter. Two exact shortcuts skip the
solver (``SafetyParams.skip_qp_if_nominal_safe``): a tick whose nominal input is already feasible with
zero slack is its own optimum, and a tick whose optimum has the previous tick's active set is solved in
closed form and certified by its KKT conditions (``SafetyFilter._closed_form``). Unused obstacle rows are
0 z >= -inf. U is a ProxSuite box constraint (slacks boxed to [0, inf)).

What the paper leaves open and this module defines (issue 2 hazards):
- Activation (``SafetyParams.activation``): "always", "distance" or "approaching" with hysteresis.
- Rows that switch on already violated (h < 0) or a robot inside the obstacle disk: ``recovery`` =
  "distance" (second-order distance CBF until h_c3bf >= 0 again), "brake" (fallback braking) or "c3bf"
  (keep the C3BF row; its extended class-K alpha pulls h back up; distance barrier only inside the disk).
- Hard state limits (``hard_state_limits``, rovers): v in [v_min, v_max] and |delta3| <= delta3_max are
  physical limits, not preferences; kept only as soft barriers, a hard C3BF row overrode them in the Monte
  Carlo (the car reversed, |delta3| -> pi/2, h_v singular). The input box U is therefore intersected each
  tick with the bounds that keep them over the control period under the disturbance bound
  (control.state_limits); the soft rows stay as the paper has them.
- Feasibility is not guaranteed under the input box (and with the hard limits it fails more often): on
  an infeasible / not converged / bound-violating solve the QP is re-initialised cold and retried once
  (ProxSuite is not even called when the exact 2-D test of control.least_violation proves the hard rows
  infeasible: it would run to max_iter and poison its warm start), then
  the result is the least-violation input (``least_violation``: the hard rows relaxed by heavily weighted
  slacks, control.least_violation), or, if that fails too, the braking fallback (maximal deceleration
  within this tick's box, then hold). Both are flagged (ok False, fallback True, fallback_action). The
  unfiltered nominal is never returned.
- Backup-maneuver check (``backup_horizon_s``, rovers; control.backup): the C3BF-QP is myopic and a car
  that cannot stop gets trapped by it (it brakes in front of an obstacle that keeps coming). Each tick the
  input is accepted only if some backup maneuver (hard turn / straight, full / no / negative acceleration)
  keeps the predicted true clearance >= ``backup_clearance_m`` after it; otherwise the safest backup is
  applied (status "backup" if the QP itself was solved, fallback_action "backup"). The check runs while
  an obstacle row is on or a backup executes, against every obstacle within ``backup_range_m``.
- ProxSuite can report "solved" while violating a row by ~1e-5 at default tolerances: eps_abs is tight,
  eps_rel = 0, the duality gap is checked, hard rows are tightened by ``row_tighten`` and the returned u
  is clipped into the box and re-verified against every hard row with ``accept_tol``. It does not detect
  the infeasibility of these small QPs (it runs to max_iter, "fallback_not_converged"), so the outer
  iterations are capped (``qp_max_iter``) to bound a failing tick (< 1 ms at 20 obstacles here), and a
  cold retry is skipped when the first attempt already was cold (it would repeat the same computation).
- Grazing: h_c3bf >= 0 keeps the relative velocity outside the cone, but h = 0 is a tangent, so the disk
  can be reached in finite time while h >= 0 (approach speed ~ sqrt(clearance)); any numerical or
  sampling error then penetrates it. The enforced disks are inflated by ``margin_m`` (default 5 cm);
  h and clearance are reported for the true disks (h decreases with r, so it stays > 0).
- The Theorem's invariance holds for rows that are on. Rows that are off can have h < 0 legitimately, so
  SafetyResult.min_h_active (rows on and not recovering) is the quantity to monitor, not min_h.

Rows are normalized (||A_i|| = 1) before they enter the QP, so tolerances are in units of u and the
solver needs no preconditioner. Implementation: see SafetyFilter (floats for few obstacles, vectorized
with a sensing-range pre-filter for many).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
import proxsuite
from numpy.typing import ArrayLike, NDArray

from control.cbf import (
    DEFAULT_VELOCITY_EPS_MPS,
    INSIDE_TOL_M,
    ObstacleSet,
    SpeedFloor,
    c3bf_row_scalar,
    c3bf_rows,
    distance_row_scalar,
    distance_rows,
    soft_barrier_names,
)
from control.backup import BackupParams, Gatekeeper, RoverLimits
from control.least_violation import LeastViolation, hard_rows_feasible
from control.limits import VehicleLimits
from control.models import Ackermann, DoubleIntegrator, Unicycle
from control.qp_settings import apply_tight_settings
from control.state_limits import state_input_box

Array = NDArray[np.float64]
_min_reduce = np.minimum.reduce  # ndarray.min without its Python wrapper
Activation = Literal["always", "approaching", "distance"]
Recovery = Literal["distance", "brake", "c3bf"]

_pq = proxsuite.proxqp
_SOLVED = _pq.QPSolverOutput.PROXQP_SOLVED
_INFEASIBLE = (_pq.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE, _pq.QPSolverOutput.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE)
_WARM = _pq.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
_COLD = _pq.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS


@dataclass(frozen=True)
class SafetyParams:
    """Parameters of the safety filter (SI units). Validated at construction; errors name the field.

    gamma: alpha(h) = gamma h of the C3BF rows (1/s).  gamma_soft: alpha_i of the soft barriers (1/s).
    rho: slack weight of Eq. ``eq:main_qp_tv``.  d_bar: disturbance bound ||d||_inf <= d_bar.
    max_obstacles: obstacle rows reserved in the QP (the most critical by clearance are kept beyond it).
    activation: "always" | "distance" (clearance <= sensing_radius_m, off beyond + hysteresis_m) |
      "approaching" (clearance <= sensing_radius_m AND (range rate < 0 OR h <= h_on); off when beyond
      sensing_radius_m + hysteresis_m OR (h > h_off AND range rate > range_rate_off_mps)).
    recovery: what a row that switches on with h < 0 (or a robot inside the disk) does, see module doc.
    recovery_k1, recovery_k2: gains (1/s) of the second-order distance barrier.
    qp_max_iter: ProxSuite outer iterations per solve (``max_iter``); qp_max_iter_in caps the inner ones
      per outer iteration (``max_iter_in``). Feasible warm-started solves here take 2-4 (p99 ~ 20); ProxSuite does not detect
      infeasibility of these small QPs and runs to the cap, so the cap bounds the time of a failing tick
      (about 1 ms at 50 obstacles on this machine).
    speed_floor: "signed" (v - v_min, correct) or "paper_symmetric" (v^2 - v_min^2, hazard 4 demo only).
    control_period_s: the tick length, used by the braking fallback so it does not reverse within a tick.
    stop_speed_mps: at or below this speed the fallback holds (zero acceleration) instead of braking.
    margin_m: inflation of every obstacle disk in the rows the QP enforces (r = r_obs + r_robot + margin_m).
      Why: h_c3bf >= 0 does not keep the clearance away from 0. h = 0 is a tangent relative velocity,
      and near the disk h >= 0 only bounds the approach speed by ~ sqrt(clearance), so the disk can be
      reached (grazed) in finite time, and any numerical or sampling error then penetrates it (seen in
      closed loop with a pursuing nominal and a circling obstacle). With the inflated disk enforced, the
      true clearance stays >= ~margin_m and the C3BF of the true disk, which is what SafetyResult.h and
      clearance_m report, stays strictly positive (h is decreasing in r). 0 gives the paper's barrier.
    skip_qp_if_nominal_safe: when u_nominal is in the box and satisfies every hard row (as tightened)
      and every soft row with zero slack, (u_nominal, 0) is feasible with objective 0, hence the unique
      optimum of the strictly convex QP: it is returned without calling ProxSuite (SafetyResult.qp_called
      is False). Exact, and the common case away from obstacles. Also, when the previous tick's active
      set (binding hard rows and box faces, at most 2, and the soft rows with slack) gives a KKT point,
      that point is the unique optimum: it is returned in closed form (qp_called True, iterations 0;
      within ProxSuite's eps_abs of its answer, tested). The common case near obstacles, where the
      binding set changes on a few % of the ticks. False calls ProxSuite every tick.
    scalar_max_obstacles: up to this many obstacles the rows are built in plain floats (cheaper than
      numpy's per-call overhead). Above it, a vectorized pre-pass computes h and the clearance of all
      obstacles and keeps those within sensing_radius_m + hysteresis_m (no other row can be on); if at
      most this many remain their rows are built in floats, otherwise all rows are built vectorized.
      All paths give the same QP (tested).
    hard_state_limits: rovers only: intersect U each tick with the bounds that keep v in [v_min, v_max]
      and |delta3| <= steer_max over the next control period under |d| <= d_bar (control.state_limits).
      False leaves those limits to the soft barriers alone (the paper's formulation; tests of it only).
    least_violation: on an infeasible hard QP, apply the input that violates the hard rows least
      (control.least_violation; violation_weight is its linear penalty w) instead of braking.
    backup_horizon_s: rovers only: horizon of the backup-maneuver check (control.backup; 0 disables it);
      backup_tail_s: straight-line continuation also checked; backup_dt_s: rollout step;
      backup_clearance_m: the predicted true clearance every accepted plan must keep; backup_range_m:
      obstacles beyond this true clearance are not checked (see control.backup.BackupParams.range_m).
    """

    gamma: float = 1.0
    gamma_soft: float = 2.0
    rho: float = 1e3
    d_bar: float = 0.0
    max_obstacles: int = 8
    activation: Activation = "approaching"
    sensing_radius_m: float = 3.0
    hysteresis_m: float = 0.25
    h_on: float = 0.05
    h_off: float = 0.2
    range_rate_off_mps: float = 0.02
    recovery: Recovery = "distance"
    recovery_k1: float = 2.0
    recovery_k2: float = 2.0
    speed_floor: SpeedFloor = "signed"
    velocity_eps_mps: float = DEFAULT_VELOCITY_EPS_MPS
    qp_max_iter: int = 50
    qp_max_iter_in: int = 50
    qp_eps_abs: float = 1e-9
    row_tighten: float = 1e-9
    accept_tol: float = 1e-7
    control_period_s: float = 0.02
    stop_speed_mps: float = 0.02
    scalar_max_obstacles: int = 8
    margin_m: float = 0.05
    skip_qp_if_nominal_safe: bool = True
    hard_state_limits: bool = True
    least_violation: bool = True
    violation_weight: float = 1e3
    backup_horizon_s: float = 3.0
    backup_tail_s: float = 3.0
    backup_dt_s: float = 0.05
    backup_clearance_m: float = 0.05
    backup_range_m: float = 2.0

    def __post_init__(self) -> None:
        positive = ("gamma", "gamma_soft", "rho", "recovery_k1", "recovery_k2", "qp_eps_abs", "accept_tol",
                    "control_period_s", "velocity_eps_mps", "violation_weight", "backup_dt_s")
        for name in positive:
            val = getattr(self, name)
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"SafetyParams.{name} must be finite and > 0, got {val!r}")
        for name in ("d_bar", "hysteresis_m", "row_tighten", "stop_speed_mps", "range_rate_off_mps", "margin_m",
                     "backup_horizon_s", "backup_tail_s", "backup_clearance_m", "backup_range_m"):
            val = getattr(self, name)
            if not (np.isfinite(val) and val >= 0):
                raise ValueError(f"SafetyParams.{name} must be finite and >= 0, got {val!r}")
        if not self.sensing_radius_m > 0:
            raise ValueError(f"SafetyParams.sensing_radius_m must be > 0, got {self.sensing_radius_m!r}")
        if not (isinstance(self.max_obstacles, int) and self.max_obstacles >= 0):
            raise ValueError(f"SafetyParams.max_obstacles must be an int >= 0, got {self.max_obstacles!r}")
        if not (isinstance(self.scalar_max_obstacles, int) and self.scalar_max_obstacles >= 0):
            raise ValueError(f"SafetyParams.scalar_max_obstacles must be an int >= 0, got {self.scalar_max_obstacles!r}")
        for name in ("qp_max_iter", "qp_max_iter_in"):
            val = getattr(self, name)
            if not (isinstance(val, int) and val >= 1):
                raise ValueError(f"SafetyParams.{name} must be an int >= 1, got {val!r}")
        if self.activation not in ("always", "approaching", "distance"):
            raise ValueError(f"SafetyParams.activation must be 'always', 'approaching' or 'distance', "
                             f"got {self.activation!r}")
        if self.recovery not in ("distance", "brake", "c3bf"):
            raise ValueError(f"SafetyParams.recovery must be 'distance', 'brake' or 'c3bf', got {self.recovery!r}")
        if self.speed_floor not in ("signed", "paper_symmetric"):
            raise ValueError(f"SafetyParams.speed_floor must be 'signed' or 'paper_symmetric', "
                             f"got {self.speed_floor!r}")
        if not self.h_off >= self.h_on:
            raise ValueError(f"SafetyParams.h_off ({self.h_off}) must be >= h_on ({self.h_on}) for hysteresis")


@dataclass(frozen=True)
class InputBox:
    """The input set U of Eq. ``eq:main_qp_tv``: lower <= u <= upper, each (2,)."""

    lower: Array
    upper: Array

    def __post_init__(self) -> None:
        lo = np.asarray(self.lower, float).reshape(2)
        hi = np.asarray(self.upper, float).reshape(2)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
            raise ValueError(f"InputBox needs finite lower <= upper, got lower={lo}, upper={hi}")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @classmethod
    def from_limits(cls, limits: VehicleLimits, kind: str) -> "InputBox":
        lo, hi = limits.input_box(kind)
        return cls(lo, hi)


@dataclass(frozen=True)
class SafetyResult:
    """The outcome of one filter tick.

    status: what the QP gave: "solved" | "fallback_infeasible" | "fallback_not_converged" |
      "fallback_bound_violation" | "fallback_invalid_input" | "recovery_brake" | "backup" (solved, but
      the backup-maneuver check replaced u*). ok is True only when u is the verified QP solution ("solved":
      status, box and every hard row verified). fallback_action says what was applied instead:
      "least_violation" (violation: its largest hard-row violation, normalized rows, units of u), "brake",
      "hold" or "backup". iterations: ProxSuite inner iterations, outer_iterations: its outer (proximal)
      iterations, both summed over every ProxSuite solve of the tick (at most three: warm, cold retry,
      least violation, each capped at qp_max_iter outer iterations), so outer <= 3 qp_max_iter and inner
      <= (qp_max_iter_in + 1) x outer (ProxSuite's inner loop runs up to max_iter_in + 1 times). 0 with
      qp_called: the tick was solved in closed form (or proved infeasible and its single row relaxed in
      closed form).
      backup_clearance_m: the predicted min true clearance of the plan that justified u (+inf when no
      obstacle was within reach of the check).
      active_obstacles: rows switched on by the activation rule (N,). active_rows:
      rows binding at the solution, obstacles first then soft barriers (N + n_soft,). recovering: obstacles
      handled by the recovery barrier (N,). h: C3BF value per obstacle of the true disk (-inf inside it),
      min_h its minimum over all obstacles (+inf without). Rows that are off may have h < 0 legitimately
      (an obstacle beyond the sensing radius on a collision course; rows in recovery start with h < 0),
      so forward invariance is monitored by min_h_active: the min over rows on and not recovering.
    """

    u: Array
    u_nominal: Array
    ok: bool
    status: str
    fallback: bool
    iterations: int
    slack: Array
    active_obstacles: NDArray[np.bool_]
    active_rows: NDArray[np.bool_]
    h: Array
    min_h: float
    correction: float
    recovering: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))
    clearance_m: Array = field(default_factory=lambda: np.zeros(0))
    soft_h: Array = field(default_factory=lambda: np.zeros(0))
    fallback_action: str = ""      # "", "least_violation", "backup", "brake" or "hold"
    dropped_obstacles: int = 0     # active obstacles beyond max_obstacles (least critical dropped)
    retried: bool = False          # a cold re-initialisation was needed
    outer_iterations: int = 0      # ProxSuite outer (proximal) iterations, <= qp_max_iter per attempt
    min_h_active: float = math.inf  # min h over rows that are on and not recovering: the invariance monitor
    qp_called: bool = True         # False when the nominal was already the optimum (skip_qp_if_nominal_safe);
    #                                iterations == 0 with qp_called: solved in closed form, ProxSuite not run
    violation: float = 0.0         # least-violation fallback: largest normalized hard-row violation
    backup_clearance_m: float = math.inf  # predicted clearance of the backup plan that justified u


_RESULT_FIELDS = frozenset(f.name for f in dataclasses.fields(SafetyResult))


_N_RESULT_FIELDS = len(_RESULT_FIELDS)


def _result(**fields) -> SafetyResult:
    """A SafetyResult without the frozen-dataclass __init__ (one object.__setattr__ per field: ~4.5 us of
    a ~50 us tick). The instance is a normal frozen SafetyResult for its users; every field is given
    (the keyword dict becomes its __dict__; tests compare the key set with the dataclass fields)."""
    if len(fields) != _N_RESULT_FIELDS:
        raise AssertionError(sorted(_RESULT_FIELDS ^ fields.keys()))
    r = object.__new__(SafetyResult)
    object.__setattr__(r, "__dict__", fields)
    return r


class SafetyFilter:
    """C3BF-QP safety filter for one vehicle (Eq. ``eq:main_qp_tv``), the ProxSuite QP built once.

    ``filter(x_native, u_nominal, obstacles)`` is the single entry point; it keeps the activation /
    recovery state of each obstacle index and the warm start between ticks.
    ``limits`` gives the soft barriers (v_min, v_max, steering); omit it (or use infinite limits) for none.

    Implementation note: at 50-100 Hz in Python the cost is dominated by the number of small numpy calls,
    not by arithmetic. The few-obstacle path therefore works in plain floats end to end (kinematics,
    rows, activation, verification), and the many-obstacle path is vectorized over N. Tests check that
    both paths give the same QP and that the scalar kinematics equal control.models.
    """

    def __init__(self, model, box: InputBox, params: SafetyParams | None = None, robot_radius_m: float = 0.0,
                 limits: VehicleLimits | None = None) -> None:
        if not (math.isfinite(robot_radius_m) and robot_radius_m >= 0):
            raise ValueError(f"robot_radius_m must be finite and >= 0, got {robot_radius_m!r}")
        self.model = model
        self.kind: str = model.kind
        self.box = box
        self.params = prm = params if params is not None else SafetyParams()
        self.robot_radius_m = float(robot_radius_m)
        self._r_enf = self.robot_radius_m + prm.margin_m  # radius added to each obstacle in the enforced rows
        # beyond this true clearance no activation rule can switch a row on (and the robot is outside the
        # enforced disk, so no recovery either): see _prefilter
        self._reach = max(prm.sensing_radius_m + prm.hysteresis_m, prm.margin_m) + 1e-9
        self._sens_h = prm.sensing_radius_m + prm.hysteresis_m
        self._act_mode = {"always": _ACT_ALWAYS, "distance": _ACT_DISTANCE, "approaching": _ACT_APPROACHING}[prm.activation]
        self.limits = lim = limits if limits is not None else VehicleLimits(
            v_min_mps=-np.inf, v_max_mps=np.inf, steer_max_rad=np.inf)
        self.soft_names = soft_barrier_names(self.kind, lim.v_min_mps, lim.v_max_mps, lim.steer_max_rad)
        ns = len(self.soft_names)
        mo = prm.max_obstacles
        self.n_soft, self.n, self.m = ns, 2 + ns, mo + ns
        self._H = np.diag(np.concatenate([[1.0, 1.0], np.full(ns, prm.rho)]))
        self._g = np.zeros(self.n)
        # ProxSuite's dense cost grows with its row count even for rows that are off (0 z >= -inf), and
        # few rows are on at a time: the solver's problem has `_cap` obstacle rows (grown on demand, see
        # _grow, never shrunk) followed by the soft rows; qp_data() shows the full max_obstacles layout.
        self._cap = min(mo, _INITIAL_CAPACITY)
        self._C = np.zeros((self._cap + ns, self.n))
        self._l = np.full(self._cap + ns, -np.inf)
        self._u = np.full(self._cap + ns, np.inf)
        self._lbox = np.concatenate([box.lower, np.zeros(ns)])
        self._ubox = np.concatenate([box.upper, np.full(ns, np.inf)])
        self._box_f = (float(box.lower[0]), float(box.lower[1]), float(box.upper[0]), float(box.upper[1]))
        self._box_act = self._box_f  # the actuator box; _box_f is this tick's box (see _set_box)
        self._hard_limits = prm.hard_state_limits and self.kind != "quadrotor"
        self._x_shape = (len(model.state_names),)
        self._soft_rows: list[tuple[float, float, float, float, float]] = []  # (a0, a1, b, h, norm)
        self._soft_codes = [_soft_code(name, self.kind, prm.speed_floor) for name in self.soft_names]
        for i, code in enumerate(self._soft_codes):
            if code <= _SOFT_VMAX_ROVER:  # A = [+-1, 0]: the normalized C row never changes
                sn = math.sqrt(2.0)
                self._C[self._cap + i, 0] = (1.0 if code == _SOFT_VMIN_SIGNED else -1.0) / sn
                self._C[self._cap + i, 2 + i] = 1.0 / sn
        self._n_rows_prev = 0
        # the linear-algebra backend ProxSuite picks for the full max_obstacles problem ("Automatic"
        # depends on the row count): kept for every capacity, so growing changes the size, not the method
        self._backend = _pq.dense.QP(self.n, 0, mo + ns, True).which_dense_backend()
        self._qp = self._new_qp()
        self._init_qp()
        self._needs_cold = True
        self._lv = LeastViolation(prm.violation_weight, max_iter=prm.qp_max_iter, max_iter_in=prm.qp_max_iter_in)
        self._gate: Gatekeeper | None = None
        if self.kind != "quadrotor" and prm.backup_horizon_s > 0:
            turn = lim.steer_max_rad if self.kind == "ackermann" else lim.yaw_rate_max_radps
            turn = min(turn, float(box.upper[1])) if self.kind == "diffdrive" else turn
            if math.isfinite(turn) and math.isfinite(lim.v_min_mps) and math.isfinite(lim.v_max_mps):
                self._gate = Gatekeeper(
                    self.kind, RoverLimits(lim.v_min_mps, lim.v_max_mps, float(box.upper[0]), turn,
                                           min(lim.steer_rate_max_radps, float(box.upper[1]))),
                    BackupParams(prm.backup_horizon_s, prm.backup_tail_s, prm.backup_dt_s,
                                 clearance_m=prm.backup_clearance_m, range_m=prm.backup_range_m),
                    self.robot_radius_m, getattr(model, "l_r_m", 0.0), getattr(model, "kappa", 0.0))
        self._obs: ObstacleSet | None = None
        self.reset()
        if isinstance(model, DoubleIntegrator):
            self._kin = self._kin_quad
        elif isinstance(model, Unicycle):
            self._kin = self._kin_unicycle
        elif isinstance(model, Ackermann):
            self._kin = self._kin_ackermann
        else:
            self._kin = self._kin_generic

    def reset(self) -> None:
        """Forget activation/recovery state and the warm start (e.g. after a teleport or a new mission)."""
        # obstacle indices whose row was on / recovering at the last tick (the hysteresis state)
        self._prev_on: set[int] = set()
        self._prev_rec: set[int] = set()
        self._needs_cold = True
        self._guess = _NO_GUESS  # active set of the last solution (see _closed_form)
        if getattr(self, "_gate", None) is not None:
            self._gate.reset()

    # ------------------------------------------------------------------ kinematics (Eq. eqn: sys terms)
    # Scalar closed forms of control.models (the same formulas; tests check them against the models).
    # Each returns (px, py, vx, vy, fx, fy, h00, h01, h10, h11, v, delta3): p, upsilon, f_v, h_v, the
    # longitudinal speed (rovers; ||upsilon|| for the quadrotor) and the steering angle (Ackermann).
    def _kin_generic(self, x: Array) -> tuple[float, ...]:
        m = self.model
        (px, py), (vx, vy), (fx, fy) = m.position(x).tolist(), m.velocity(x).tolist(), m.f_v(x).tolist()
        (h00, h01), (h10, h11) = np.asarray(m.h_v(x), float).tolist()
        d3 = float(x[4]) if x.shape[0] > 4 else 0.0
        return px, py, vx, vy, fx, fy, h00, h01, h10, h11, float(m.speed(x)), d3

    @staticmethod
    def _kin_quad(x: Array) -> tuple[float, ...]:
        px, py, vx, vy = x.tolist()
        return px, py, vx, vy, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, math.hypot(vx, vy), 0.0

    @staticmethod
    def _kin_unicycle(x: Array) -> tuple[float, ...]:
        px, py, th, v = x.tolist()
        c, s = math.cos(th), math.sin(th)
        return px, py, v * c, v * s, 0.0, 0.0, c, -v * s, s, v * c, v, 0.0

    def _kin_ackermann(self, x: Array) -> tuple[float, ...]:
        px, py, d1, v, d3 = x.tolist()
        m = self.model
        kap = m.kappa
        t = math.tan(d3)
        d2 = math.atan(kap * t)
        c, s = math.cos(d1 + d2), math.sin(d1 + d2)
        kv = kap * (1.0 + t * t) / (1.0 + kap * kap * t * t) * v
        fmag = v * v / m.l_r_m * math.sin(d2)
        return px, py, v * c, v * s, -fmag * s, fmag * c, c, -kv * s, s, kv * c, v, d3

    # ------------------------------------------------------------------ QP plumbing
    def _new_qp(self):
        """A ProxSuite dense QP with the current capacity and the filter's settings."""
        prm = self.params
        qp = _pq.dense.QP(self.n, 0, self._cap + self.n_soft, True, _pq.dense.HessianType.Dense, self._backend)
        apply_tight_settings(qp, prm.qp_eps_abs, prm.qp_max_iter, prm.qp_max_iter_in, _WARM)
        return qp

    def _grow(self, k: int) -> None:
        """Make room for k obstacle rows (k <= max_obstacles): a larger ProxSuite problem, solved cold next."""
        if k <= self._cap:
            return
        old_cap, ns = self._cap, self.n_soft
        cap = min(self.params.max_obstacles, max(k, 2 * old_cap))
        C = np.zeros((cap + ns, self.n))
        l = np.full(cap + ns, -np.inf)
        C[:old_cap] = self._C[:old_cap]
        l[:old_cap] = self._l[:old_cap]
        C[cap:] = self._C[old_cap:]
        l[cap:] = self._l[old_cap:]
        self._cap, self._C, self._l, self._u = cap, C, l, np.full(cap + ns, np.inf)
        self._qp = self._new_qp()
        self._init_qp()
        self._needs_cold = True

    def _init_qp(self) -> None:
        # The preconditioner would be computed on whatever rows exist at init and then frozen (update()
        # does not recompute it); every row is normalized by hand instead, so equilibration is disabled.
        self._qp.init(self._H, self._g, None, None, self._C, self._l, self._u,
                      l_box=self._lbox, u_box=self._ubox, compute_preconditioner=False)

    def _solve(self, cold: bool) -> tuple[object, Array, int, int]:
        qp = self._qp
        if cold:
            qp.settings.initial_guess = _COLD
            self._init_qp()
            qp.solve()
            qp.settings.initial_guess = _WARM
        else:
            if self._hard_limits:  # this tick's box (control.state_limits)
                qp.update(g=self._g, C=self._C, l=self._l, l_box=self._lbox, u_box=self._ubox,
                          update_preconditioner=False)
            else:
                qp.update(g=self._g, C=self._C, l=self._l, update_preconditioner=False)
            qp.solve()
        res = qp.results
        info = res.info
        return info.status, res.x, int(info.iter), int(info.iter_ext)

    def _duals_ok(self) -> bool:
        """Every row and every slack has an infinite upper bound, so at a KKT point their ProxSuite
        multipliers (z < 0: lower bound active, z > 0: upper bound active) are <= 0. ProxSuite 0.8 can
        report PROXQP_SOLVED after a warm start with z > 0 on a row whose lower bound is the active one
        (its residuals and duality gap do not see it), at a point that is not the optimum."""
        z = self._qp.results.z.tolist()
        m = self._cap + self.n_soft
        return max(z[:m] + z[m + 2:], default=0.0) <= _DUAL_TOL

    # ------------------------------------------------------------------ activation (hazard 3)
    def _prev_state(self, n: int) -> tuple[Array, Array]:
        """The last tick's on / recovering state as (n,) arrays (indices >= n: tracks that are gone)."""
        prev_on = np.zeros(n, bool)
        prev_rec = np.zeros(n, bool)
        for i in self._prev_on:
            if i < n:
                prev_on[i] = True
        for i in self._prev_rec:
            if i < n:
                prev_rec[i] = True
        return prev_on, prev_rec

    def _activate(self, h: Array, clearance: Array, dist: Array, ab: Array, inside: Array) -> tuple[Array, Array]:
        """Which obstacle rows are on, and which of them use the recovery barrier (vectorized).

        A row that switches on with h < 0 (possible when it enters the sensing radius already inside the
        cone, or after a discrete-time jump) starts in recovery; recovery ends once h_c3bf >= 0 and the
        robot is outside the disk. A row already on whose h dips slightly below 0 (sampling) stays a C3BF
        row: its extended class-K alpha pulls h back. With "approaching", a row switches on in continuous
        time only when the range starts closing (a.b < 0) or h <= h_on, and at a.b = 0 we have
        h = ||b|| s >= 0: along a continuous motion inside the sensing radius it switches on with h >= 0.
        """
        p = self.params
        prev_on, prev_rec = self._prev_state(h.shape[0])
        if p.activation == "always":
            on = np.ones(h.shape[0], bool)
        elif p.activation == "distance":
            on = np.where(prev_on, clearance <= p.sensing_radius_m + p.hysteresis_m, clearance <= p.sensing_radius_m)
        else:
            want_on = (clearance <= p.sensing_radius_m) & ((ab < 0.0) | (h <= p.h_on))
            keep = (clearance <= p.sensing_radius_m + p.hysteresis_m) & (
                (h <= p.h_off) | (ab <= p.range_rate_off_mps * dist))
            on = np.where(prev_on, keep, want_on)
        on |= inside  # a robot inside a disk always has that row on (it must get out)
        if p.recovery == "c3bf":
            rec = on & inside
        else:
            rec = on & (h < 0.0) & (prev_rec | ~prev_on)
            rec |= inside
        self._prev_on, self._prev_rec = set(np.flatnonzero(on).tolist()), set(np.flatnonzero(rec).tolist())
        return on, rec

    # ------------------------------------------------------------------ soft barriers (eq:constraint_generic)
    def _soft(self, kin: tuple[float, ...]) -> None:
        """Soft rows A u + delta >= b, written into C (the formulas of control.cbf.soft_barrier_rows)."""
        prm, lim = self.params, self.limits
        _, _, vx, vy, fx, fy, h00, h01, h10, h11, v, d3 = kin
        gam, db = prm.gamma_soft, prm.d_bar
        C, l = self._C, self._l
        r0 = self._cap
        rows = []
        for i, code in enumerate(self._soft_codes):
            lf = 0.0
            if code == _SOFT_VMIN_SIGNED:
                h, a0, a1 = v - lim.v_min_mps, 1.0, 0.0
            elif code == _SOFT_VMAX_ROVER:
                h, a0, a1 = lim.v_max_mps - v, -1.0, 0.0
            elif code == _SOFT_STEER:
                h, a0, a1 = lim.steer_max_rad**2 - d3 * d3, 0.0, -2.0 * d3
            elif code == _SOFT_VMAX_QUAD:  # v_max^2 - ||upsilon||^2
                h = lim.v_max_mps**2 - vx * vx - vy * vy
                lf = -2.0 * (vx * fx + vy * fy)
                a0 = -2.0 * (vx * h00 + vy * h10)
                a1 = -2.0 * (vx * h01 + vy * h11)
            else:  # _SOFT_VMIN_SYMMETRIC
                h, a0, a1 = v * v - lim.v_min_mps**2, 2.0 * v, 0.0
            b = -lf - gam * h + (abs(a0) + abs(a1)) * db
            sn = math.sqrt(a0 * a0 + a1 * a1 + 1.0)
            rows.append((a0, a1, b, h, sn))
            if code > _SOFT_VMAX_ROVER:  # the rovers' speed rows have a constant C row (written at init)
                C[r0 + i, 0] = a0 / sn
                C[r0 + i, 1] = a1 / sn
                C[r0 + i, 2 + i] = 1.0 / sn
            l[r0 + i] = b / sn
        self._soft_rows = rows

    # ------------------------------------------------------------------ obstacle rows
    def _rows_scalar(self, kin: tuple[float, ...], obstacles: ObstacleSet, sub: NDArray[np.intp] | None = None,
                     h_all: Array | None = None, clr_all: Array | None = None):
        """Obstacle rows in plain floats. Writes C[:k], l[:k].

        ``sub``: only these obstacle indices can be on (the others are beyond the sensing radius, see
        ``_prefilter``, which also gives their h and clearance); None: all obstacles.
        The activation rule is ``_activate``'s, per obstacle (tests check both paths agree).
        """
        prm = self.params
        px, py, vx, vy, fx, fy, h00, h01, h10, h11, _, _ = kin
        R = self._r_enf
        R_true = self.robot_radius_m
        n = obstacles.pva.shape[0]
        gam, db, eps = prm.gamma, prm.d_bar, prm.velocity_eps_mps
        mode = self._act_mode
        sens, sens_h = prm.sensing_radius_m, self._sens_h
        h_on, h_off, rr_off = prm.h_on, prm.h_off, prm.range_rate_off_mps
        rec_c3bf = prm.recovery == "c3bf"
        rec_dist = prm.recovery == "distance"
        prev_on, prev_rec = self._prev_on, self._prev_rec  # sets of obstacle indices of the last tick
        # An obstacle whose true clearance is beyond the reach of the activation rule (see _prefilter) is
        # off whatever its history: only its h and clearance are computed, not its row.
        far = self._reach if mode != _ACT_ALWAYS else math.inf
        if sub is None:
            idx_list = range(n)
            pva_l, rad_l = obstacles.pva.tolist(), obstacles.radius_m.tolist()
            hs, clr = [], []
        else:
            idx_list = sub.tolist()
            pva_l, rad_l = obstacles.pva.take(sub, 0).tolist(), obstacles.radius_m.take(sub).tolist()
            hs = clr = None
        on_idx, rec_idx, cand, act = [], [], [], []
        eps2 = eps * eps
        for i, ((ox, oy), (ovx, ovy), (oax, oay)), rad in zip(idx_list, pva_l, rad_l):
            r_true = rad + R_true
            if hs is not None:
                ax, ay = ox - px, oy - py
                dist = math.sqrt(ax * ax + ay * ay)  # the same operations as in c3bf_row_scalar
                clr_true = dist - r_true
                if clr_true > far:
                    bx, by = ovx - vx, ovy - vy
                    hs.append(ax * bx + ay * by + (math.sqrt(bx * bx + by * by + eps2) - eps)
                              * math.sqrt(dist * dist - r_true * r_true))
                    clr.append(clr_true)
                    continue
            r = rad + R
            a0, a1, b, h, dist, ab, inside = c3bf_row_scalar(px, py, vx, vy, fx, fy, h00, h01, h10, h11,
                                                             ox, oy, ovx, ovy, oax, oay, r, gam, db, eps)
            clr_true = dist - r_true
            # activation (hazard 3): the rule of _activate for one obstacle
            was_on = i in prev_on
            if mode == _ACT_APPROACHING:
                if was_on:
                    on = clr_true <= sens_h and (h <= h_off or ab <= rr_off * dist)
                else:
                    on = clr_true <= sens and (ab < 0.0 or h <= h_on)
            elif mode == _ACT_DISTANCE:
                on = clr_true <= (sens_h if was_on else sens)
            else:
                on = True
            if inside:
                on = rec = True  # a robot inside a disk always has that row on, recovering
            elif rec_c3bf:
                rec = False
            else:
                rec = on and h < 0.0 and (i in prev_rec or not was_on)
            if on:
                if rec and rec_dist:
                    a0, a1, b = distance_row_scalar(px, py, vx, vy, fx, fy, h00, h01, h10, h11,
                                                    ox, oy, ovx, ovy, oax, oay, r, prm.recovery_k1,
                                                    prm.recovery_k2, db)
                cand.append((clr_true, i, a0, a1, b))
                on_idx.append(i)
                if rec:
                    rec_idx.append(i)
                else:
                    act.append(i)
            if hs is not None:
                # report the C3BF of the true disk (>= the enforced one, see SafetyParams.margin_m)
                s2t = dist * dist - r_true * r_true
                if s2t <= INSIDE_TOL_M * INSIDE_TOL_M:
                    hs.append(-math.inf)
                else:
                    bx, by = ovx - vx, ovy - vy
                    hs.append(ab + (math.sqrt(bx * bx + by * by + eps * eps) - eps) * math.sqrt(s2t))
                clr.append(clr_true)
        on_arr = np.zeros(n, bool)
        rec_arr = np.zeros(n, bool)
        for i in on_idx:
            on_arr[i] = True
        for i in rec_idx:
            rec_arr[i] = True
        self._prev_on, self._prev_rec = set(on_idx), set(rec_idx)
        mo = prm.max_obstacles
        dropped = 0
        if len(cand) > mo:
            dropped = len(cand) - mo
            cand = sorted(sorted(cand)[:mo], key=lambda c: c[1])
        if len(cand) > self._cap:
            self._grow(len(cand))
        C, l = self._C, self._l
        hard = []
        tight = prm.row_tighten
        for j, (_, i, a0, a1, b) in enumerate(cand):
            nrm = math.hypot(a0, a1)
            if nrm < 1e-12:
                nrm = 1.0  # 0 u >= b: left as is, the solver then reports infeasible if b > 0
            c0, c1, bn = a0 / nrm, a1 / nrm, b / nrm
            C[j, 0] = c0
            C[j, 1] = c1
            l[j] = bn + tight
            hard.append((i, c0, c1, bn))
        if hs is not None:
            min_act = min([hs[i] for i in act], default=math.inf)
            h_all, clr_all = np.array(hs), np.array(clr)
        else:
            min_act = min([float(h_all[i]) for i in act], default=math.inf)
        return hard, None, None, h_all, clr_all, on_arr, rec_arr, dropped, bool(rec_idx), min_act

    def _prefilter(self, kin: tuple[float, ...], obstacles: ObstacleSet) -> tuple[Array, Array, Array]:
        """For every obstacle, vectorized and cheap: h of the true disk, the clearance, and the indices that
        the activation rule can switch on at all (clearance <= sensing radius + hysteresis, or inside the
        enforced disk). Every other row is off whatever its history, so its row need not be built."""
        px, py, vx, vy = kin[:4]
        # p and v of every obstacle as complex numbers (a view of the packed (N, 3, 2) array): a and b in
        # two subtractions, ||a|| and ||b|| by abs (hypot), a.b = Re(conj(a) b): fewer numpy calls
        Z = obstacles.pva.view(np.complex128)
        A = Z[:, 0, 0] - complex(px, py)
        B = Z[:, 1, 0] - complex(vx, vy)
        dist = np.abs(A)
        r_true = obstacles.radius_m + self.robot_radius_m
        clearance = dist - r_true
        s2t = clearance * (dist + r_true)  # ||a||^2 - r^2
        inside = s2t <= INSIDE_TOL_M**2
        eps = self.params.velocity_eps_mps
        np.conjugate(A, out=A)
        A *= B
        phi = np.hypot(np.abs(B), eps)
        phi -= eps
        np.maximum(s2t, 0.0, out=s2t)
        np.sqrt(s2t, out=s2t)
        phi *= s2t
        h = np.add(A.real, phi)  # a.b + phi s, a contiguous float array
        h[inside] = -np.inf
        return h, clearance, (clearance <= self._reach).nonzero()[0]

    def _rows_vector(self, kin: tuple[float, ...], obstacles: ObstacleSet):
        """Obstacle rows vectorized over N (many obstacles). Same contract as ``_rows_scalar``."""
        prm = self.params
        px, py, vx, vy, fx, fy, h00, h01, h10, h11, _, _ = kin
        state = np.array([[px, py], [vx, vy], [fx, fy]])
        h_v = np.array([[h00, h01], [h10, h11]])
        n = len(obstacles)
        rows = c3bf_rows(state, h_v, obstacles, self._r_enf, prm.gamma, prm.d_bar, prm.velocity_eps_mps)
        clearance = rows.clearance_m + prm.margin_m  # w.r.t. the true disk
        on, rec = self._activate(rows.h, clearance, rows.dist_m, rows.ab, rows.inside)
        any_rec = bool(rec.any())
        A, b = rows.A, rows.b
        if any_rec and prm.recovery == "distance":
            Ad, bd, _ = distance_rows(state, h_v, obstacles, self._r_enf, prm.recovery_k1,
                                      prm.recovery_k2, prm.d_bar)
            A = np.where(rec[:, None], Ad, A)
            b = np.where(rec, bd, b)
        idx = np.flatnonzero(on)
        k = idx.shape[0]
        mo = prm.max_obstacles
        dropped = 0
        if k > mo:  # keep the most critical (smallest clearance) rows
            dropped = k - mo
            keep = np.argpartition(clearance[idx], mo - 1)[:mo] if mo > 0 else np.zeros(0, int)
            idx = np.sort(idx[keep])
            k = mo
        if k < n:
            A = A[idx]
            b = b[idx]
        norm = np.hypot(A[:, 0], A[:, 1])
        norm[norm < 1e-12] = 1.0  # 0 u >= b: left as is, the solver then reports infeasible if b > 0
        b_sel = b / norm
        self._grow(k)
        self._C[:k, :2] = A / norm[:, None]
        self._l[:k] = b_sel + prm.row_tighten
        # report the C3BF of the true disk (>= the enforced one, see SafetyParams.margin_m)
        r_true = obstacles.radius_m + self.robot_radius_m
        s2t = rows.dist_m * rows.dist_m - r_true * r_true
        with np.errstate(invalid="ignore"):
            h = np.where(s2t <= INSIDE_TOL_M**2, -np.inf, rows.ab + rows.phi * np.sqrt(np.maximum(s2t, 0.0)))
        act = on & ~rec
        min_act = float(h[act].min()) if act.any() else math.inf
        return None, idx, b_sel, h, clearance, on, rec, dropped, any_rec, min_act

    # ------------------------------------------------------------------ the entry point
    def filter(self, x_native: ArrayLike, u_nominal: ArrayLike, obstacles: ObstacleSet) -> SafetyResult:
        """One tick of Eq. ``eq:main_qp_tv`` at native state x for the nominal (SMC) input u_nominal."""
        tick = self.build(x_native, u_nominal, obstacles)
        if isinstance(tick, SafetyResult):
            return tick
        return self.solve(tick)

    def build(self, x_native: ArrayLike, u_nominal: ArrayLike, obstacles: ObstacleSet) -> "_Tick | SafetyResult":
        """First half of ``filter``: update the activation state and write this tick's QP data (g, C, l).

        Returns a SafetyResult directly when no QP is to be solved (invalid input, recovery by braking).
        Exposed for the benchmark and the tests, which solve the very same data with other solvers
        (``qp_data``); ``filter`` is the entry point everybody else uses.
        """
        prm = self.params
        x = np.asarray(x_native, float)
        u_nom = np.asarray(u_nominal, float)
        if x.shape != self._x_shape:
            raise ValueError(f"x_native must have shape {self._x_shape} ({', '.join(self.model.state_names)}) "
                             f"for a {self.kind}, got {x.shape}")
        if u_nom.shape != (2,):
            raise ValueError(f"u_nominal must have shape (2,), got {u_nom.shape}")
        n_obs = obstacles.pva.shape[0]
        un0, un1 = u_nom.tolist()
        kin = self._kin(x)
        if not math.isfinite(sum(kin) + un0 + un1):
            self._box_f = self._box_act
            if math.isfinite(sum(kin)):
                ups = np.array(kin[2:4])
            else:
                ups = np.zeros(2)
            return self._fallback_result(x, ups, u_nom, "fallback_invalid_input", n_obs, 0)
        if self._hard_limits:
            self._set_box(kin[10], kin[11])
        self._obs = obstacles
        self._soft(kin)
        hard = idx = b_sel = None
        k = dropped = 0
        if n_obs:
            if n_obs <= prm.scalar_max_obstacles:
                out = self._rows_scalar(kin, obstacles)
            else:
                cand = None
                if prm.activation != "always":
                    h_all, clr_all, cand = self._prefilter(kin, obstacles)
                if cand is not None and cand.shape[0] <= prm.scalar_max_obstacles:
                    out = self._rows_scalar(kin, obstacles, cand, h_all, clr_all)
                else:
                    out = self._rows_vector(kin, obstacles)
            hard, idx, b_sel, h, clearance, on, rec, dropped, any_rec, min_act = out
            k = len(hard) if hard is not None else idx.shape[0]
            if any_rec and prm.recovery == "brake":
                self._n_rows_prev = max(self._n_rows_prev, k)  # rows were written; cleared next tick
                return self._fallback_result(x, np.array(kin[2:4]), u_nom, "recovery_brake", n_obs, 0, h,
                                             clearance, on, rec, dropped)
        else:
            h = clearance = _EMPTY
            on = rec = _EMPTY_BOOL
            min_act = math.inf
        if self._n_rows_prev > k:
            self._C[k:self._n_rows_prev, :] = 0.0
            self._l[k:self._n_rows_prev] = -np.inf
        self._n_rows_prev = k
        g = self._g
        g[0] = -un0
        g[1] = -un1
        # tuple.__new__: the NamedTuple's own __new__ is a Python-level wrapper (~0.7 us)
        return _tuple_new(_Tick, (x, kin, u_nom, n_obs, k, hard, idx, b_sel, h, clearance, on, rec, dropped, min_act))

    def qp_data(self) -> tuple[Array, Array, Array, Array, Array, Array, Array]:
        """(H, g, C, l, u, l_box, u_box) of the QP as last built: min 1/2 z'Hz + g'z s.t. l <= Cz <= u,
        l_box <= z <= u_box, z = [u1, u2, slacks]. Rows: max_obstacles obstacle rows (the k on first, the
        others 0 z >= -inf), then the soft rows; hard rows are tightened by ``row_tighten``. H, g and the
        boxes are read-only views of the filter's buffers, C, l, u fresh arrays."""
        mo, cap, ns = self.params.max_obstacles, self._cap, self.n_soft
        C = np.zeros((mo + ns, self.n))
        l = np.full(mo + ns, -np.inf)
        C[:cap] = self._C[:cap]
        l[:cap] = self._l[:cap]
        C[mo:] = self._C[cap:]
        l[mo:] = self._l[cap:]
        return self._H, self._g, C, l, np.full(mo + ns, np.inf), self._lbox, self._ubox

    def solve(self, tick: "_Tick") -> SafetyResult:
        """Second half of ``filter``: the QP written by ``build`` (``_solve_qp``: shortcuts, ProxSuite,
        verification, cold retry, fallbacks), then for the rovers the backup-maneuver check (control.backup)."""
        res = self._solve_qp(tick)
        gate = self._gate
        # the check runs while some obstacle row is on (the activation rule's relevant obstacles: every
        # override in the Monte Carlo happened then) or a backup is executing; it rolls out against every
        # obstacle within backup_range_m
        if (gate is None or not tick.n_obs or res.status == "fallback_invalid_input"
                or not (gate.executing or tick.on.any())):
            return res
        lo0, lo1, hi0, hi1 = self._box_f
        obs = self._obs
        u, clr, override = gate.check(tick.x, res.u, self.params.control_period_s, (lo0, lo1), (hi0, hi1),
                                      obs.pva, obs.radius_m)
        if clr == math.inf and not override:
            return res
        d = dict(res.__dict__)
        d["backup_clearance_m"] = clr
        if override:
            un0, un1 = tick.u_nom.tolist()
            d.update(u=u, ok=False, fallback=True, fallback_action="backup",
                     status="backup" if res.status == "solved" else res.status,
                     correction=math.hypot(float(u[0]) - un0, float(u[1]) - un1))
            self._guess = _NO_GUESS  # the applied u is not the QP's: its active set is no guess
        return _result(**d)

    def _solve_qp(self, tick: "_Tick") -> SafetyResult:
        """The QP of the tick: exact shortcuts, ProxSuite, verification, cold retry, fallbacks."""
        prm = self.params
        hard = tick.hard
        lo0, lo1, hi0, hi1 = self._box_f
        tol = -prm.accept_tol
        iters = outer = 0
        retried = False
        status = "solved"
        if prm.skip_qp_if_nominal_safe:
            done = self._nominal_if_optimal(tick)
            if done is not None:
                self._guess = _NO_GUESS
                return done
            if self._guess is not _NO_GUESS:
                done = self._closed_form(tick)
                if done is not None:
                    return done
        if hard is None:
            hard = self._hard_list(tick)
        if hard and not hard_rows_feasible([(c0, c1, bn + prm.row_tighten) for _, c0, c1, bn in hard],
                                           lo0, lo1, hi0, hi1):
            # infeasible (exact 2-D test, a few us): ProxSuite would only run to max_iter on it and poison
            # its warm start
            return self._infeasible(tick, hard, "fallback_infeasible", 0, 0, False, proved=True)
        first_cold = self._needs_cold
        for attempt in range(1 if first_cold else 2):
            # A retry is a cold re-initialisation; when the first attempt already was one (first tick, or
            # after a failure) a second cold solve of the same data is deterministic and would only
            # double the time spent on an infeasible instance, so it is skipped.
            cold = first_cold or attempt == 1
            retried = attempt == 1
            st, z, it, it_ext = self._solve(cold)
            iters += it
            outer += it_ext
            self._needs_cold = False
            zl = z.tolist()
            if st in _INFEASIBLE:
                status = "fallback_infeasible"
            elif st != _SOLVED or not math.isfinite(sum(zl)):
                status = "fallback_not_converged"
            elif not self._duals_ok():
                # "solved" with a multiplier of the wrong sign: not a KKT point, u is suboptimal (seen
                # after warm starts: 4e-3 off in u); a cold retry finds the optimum
                status = "fallback_not_converged"
            else:
                # the box is exact after clipping; every hard row is re-verified at the clipped u
                u0 = min(max(zl[0], lo0), hi0)
                u1 = min(max(zl[1], lo1), hi1)
                resid = [c0 * u0 + c1 * u1 - bn for (_, c0, c1, bn) in hard]
                if not resid or min(resid) >= tol:
                    status = "solved"
                    break
                status = "fallback_bound_violation"
            # a failed solve poisons the warm start: the next attempt (and the next tick) start cold
            self._needs_cold = True
        else:
            return self._infeasible(tick, hard, status, iters, outer, retried)
        if prm.skip_qp_if_nominal_safe:
            self._guess = self._guess_from_duals(hard, u0, u1)
        return self._solved(tick, hard, resid, u0, u1, zl[2:], iters, outer, retried)

    def _infeasible(self, tick: "_Tick", hard: list, status: str, iters: int, outer: int, retried: bool,
                    proved: bool = False) -> SafetyResult:
        """No verified QP solution this tick: the least-violation input (control.least_violation), else the
        braking fallback. ``status`` says why; either way ok is False and fallback True. ``proved``: the
        exact 2-D test showed the hard rows infeasible in the box."""
        prm = self.params
        self._guess = _NO_GUESS
        if prm.least_violation and hard:
            lo0, lo1, hi0, hi1 = self._box_f
            rows = [(c0, c1, bn) for _, c0, c1, bn in hard]
            solved, (u0, u1), sigma, it, it_ext = self._lv.solve(tick.u_nom.tolist(), rows, lo0, lo1, hi0, hi1,
                                                                 proved_infeasible=proved)
            iters += it
            outer += it_ext
            if solved:
                n_obs = tick.n_obs
                active = [False] * (n_obs + self.n_soft)
                for i, c0, c1, bn in hard:  # binding or violated at u
                    active[i] = c0 * u0 + c1 * u1 - bn <= _ACTIVE_TOL
                slack = [max(0.0, b - a0 * u0 - a1 * u1) for (a0, a1, b, _, _) in self._soft_rows]
                un0, un1 = tick.u_nom.tolist()
                h = tick.h
                return _result(
                    u=np.array([u0, u1]), u_nominal=tick.u_nom, ok=False, status=status, fallback=True,
                    iterations=iters, slack=np.array(slack), active_obstacles=tick.on,
                    active_rows=np.array(active, bool), h=h, min_h=float(_min_reduce(h)) if n_obs else math.inf,
                    correction=math.hypot(u0 - un0, u1 - un1), recovering=tick.rec, clearance_m=tick.clearance,
                    soft_h=np.array([r[3] for r in self._soft_rows]), fallback_action="least_violation",
                    dropped_obstacles=tick.dropped, retried=retried, outer_iterations=outer,
                    min_h_active=tick.min_h_active, qp_called=True, violation=max(sigma),
                    backup_clearance_m=math.inf)
        return self._fallback_result(tick.x, np.array(tick.kin[2:4]), tick.u_nom, status, tick.n_obs, iters,
                                     tick.h, tick.clearance, tick.on, tick.rec, tick.dropped, retried, outer)

    def tick_box(self, x_native: ArrayLike) -> InputBox:
        """The input set U the QP uses at native state x: the actuator box, intersected for the rovers (with
        hard_state_limits) with the per-tick state-limit bounds of control.state_limits."""
        if not self._hard_limits:
            return self.box
        kin = self._kin(np.asarray(x_native, float))
        prm = self.params
        lo0, lo1, hi0, hi1 = state_input_box(self.kind, self.limits, self._box_act, kin[10], kin[11],
                                             prm.control_period_s, prm.d_bar)
        return InputBox(np.array([lo0, lo1]), np.array([hi0, hi1]))

    def _set_box(self, v: float, delta3: float) -> None:
        """This tick's input box: the actuator box intersected with the hard state limits (control.state_limits),
        written into the QP's box bounds (ProxSuite gets them with the tick's update)."""
        prm = self.params
        b = state_input_box(self.kind, self.limits, self._box_act, v, delta3, prm.control_period_s, prm.d_bar)
        self._box_f = b
        lb, ub = self._lbox, self._ubox
        lb[0], lb[1], ub[0], ub[1] = b

    def _hard_list(self, tick: "_Tick") -> list[tuple[int, float, float, float]]:
        """The vector path's hard rows as the scalar path's list [(obstacle index, c0, c1, b)]."""
        if not tick.k:
            return []
        C = self._C[:tick.k, :2].tolist()
        return [(i, c0, c1, bn) for i, (c0, c1), bn in zip(tick.idx.tolist(), C, tick.b_sel.tolist())]

    def _solved(self, tick: "_Tick", hard: list, resid: list[float], u0: float, u1: float, slack_z: list[float],
                iters: int, outer: int, retried: bool) -> SafetyResult:
        """The result of a verified solution u = (u0, u1) in the box; resid[j] = hard[j] residual at u."""
        n_obs = tick.n_obs
        active = np.zeros(n_obs + self.n_soft, bool)
        for (i, _, _, _), r in zip(hard, resid):
            if r <= _ACTIVE_TOL:
                active[i] = True
        slack = []
        soft_h = []
        for j, (a0, a1, b, hj, sn) in enumerate(self._soft_rows):
            # slack >= 0, and it absorbs the tiny change from clipping u into the box
            sj = max(slack_z[j], 0.0, b - a0 * u0 - a1 * u1)
            slack.append(sj)
            soft_h.append(hj)
            if (a0 * u0 + a1 * u1 + sj - b) <= _ACTIVE_TOL * sn:
                active[n_obs + j] = True
        un0, un1 = tick.u_nom.tolist()
        h = tick.h
        return _result(
            u=np.array([u0, u1]), u_nominal=tick.u_nom, ok=True, status="solved", fallback=False, iterations=iters,
            slack=np.array(slack), active_obstacles=tick.on, active_rows=active, h=h,
            min_h=float(_min_reduce(h)) if n_obs else math.inf, correction=math.hypot(u0 - un0, u1 - un1),
            recovering=tick.rec, clearance_m=tick.clearance, soft_h=np.array(soft_h), fallback_action="",
            dropped_obstacles=tick.dropped, retried=retried, outer_iterations=outer,
            min_h_active=tick.min_h_active, qp_called=True, violation=0.0, backup_clearance_m=math.inf,
        )

    # ------------------------------------------------------------------ closed-form certificate
    def _guess_from_duals(self, hard: list, u0: float, u1: float) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """The active set of ProxSuite's solution, as the next tick's guess for ``_closed_form``: hard rows
        (by obstacle index) and box faces with a nonzero multiplier, soft rows with a positive slack."""
        z = self._qp.results.z.tolist()
        m = self._cap + self.n_soft
        W = [i for (i, _, _, _), zj in zip(hard, z) if zj < -_GUESS_Z]
        for c in range(2):
            zb = z[m + c]
            if zb < -_GUESS_Z:
                W.append(-1 - 2 * c)   # u_c >= lower_c
            elif zb > _GUESS_Z:
                W.append(-2 - 2 * c)   # u_c <= upper_c
        P = tuple(j for j, (a0, a1, b, _, _) in enumerate(self._soft_rows) if b - a0 * u0 - a1 * u1 > _GUESS_Z)
        return tuple(W), P

    def _closed_form(self, tick: "_Tick") -> SafetyResult | None:
        """The QP's optimum in closed form when the previous tick's active set is still the optimal one.

        With the slacks eliminated (delta_i = max(0, b_i - a_i u) at the optimum), Eq. ``eq:main_qp_tv`` is
        min_u 1/2 ||u - u_smc||^2 + rho/2 sum_i max(0, b_i - a_i u)^2 over the hard rows and the box: strictly
        convex in u in R^2. For a guessed set W of active constraints (|W| <= 2: hard rows c u >= l, box
        faces) and P of soft rows with positive slack, the stationarity and W's equalities give u and the
        multipliers by 2x2 solves. If every multiplier is >= 0, every other constraint holds and P is
        consistent with u, u is a KKT point, hence THE optimum (to rounding, where ProxSuite is within its
        eps_abs): ProxSuite is not called (iterations 0). Otherwise None and ProxSuite solves the tick.
        """
        W, P = self._guess
        if len(W) > 2:
            return None
        prm = self.params
        rho, tight = prm.rho, prm.row_tighten
        lo0, lo1, hi0, hi1 = self._box_f
        hard = tick.hard if tick.hard is not None else self._hard_list(tick)
        un0, un1 = tick.u_nom.tolist()
        # M = I + rho sum_P a'a,  q = u_smc + rho sum_P b a:  gradient of the objective = M u - q
        m00 = m11 = 1.0
        m01 = 0.0
        q0, q1 = un0, un1
        soft = self._soft_rows
        for j in P:
            a0, a1, b, _, _ = soft[j]
            m00 += rho * a0 * a0
            m01 += rho * a0 * a1
            m11 += rho * a1 * a1
            q0 += rho * b * a0
            q1 += rho * b * a1
        cons = []
        for key in W:
            if key >= 0:
                for i, c0, c1, bn in hard:
                    if i == key:
                        cons.append((c0, c1, bn + tight))
                        break
                else:
                    return None  # that obstacle's row is off now
            else:
                cons.append(_BOX_FACES[key](lo0, lo1, hi0, hi1))
        det = m00 * m11 - m01 * m01
        i00, i01, i11 = m11 / det, -m01 / det, m00 / det
        w0, w1 = i00 * q0 + i01 * q1, i01 * q0 + i11 * q1  # M^-1 q: the optimum without constraints
        if not cons:
            u0, u1 = w0, w1
        elif len(cons) == 1:
            c0, c1, L = cons[0]
            v0, v1 = i00 * c0 + i01 * c1, i01 * c0 + i11 * c1  # M^-1 c
            den = c0 * v0 + c1 * v1
            if not den > 1e-12:
                return None
            lam = (L - c0 * w0 - c1 * w1) / den
            if lam < -_KKT_TOL:
                return None
            u0, u1 = w0 + lam * v0, w1 + lam * v1
        else:
            (c0, c1, L0), (d0, d1, L1) = cons
            det2 = c0 * d1 - c1 * d0
            if not abs(det2) > 1e-9:
                return None
            u0, u1 = (L0 * d1 - c1 * L1) / det2, (c0 * L1 - d0 * L0) / det2
            r0, r1 = m00 * u0 + m01 * u1 - q0, m01 * u0 + m11 * u1 - q1  # = lam0 c + lam1 d
            if (r0 * d1 - d0 * r1) / det2 < -_KKT_TOL or (c0 * r1 - c1 * r0) / det2 < -_KKT_TOL:
                return None
        if not (lo0 - _KKT_TOL <= u0 <= hi0 + _KKT_TOL and lo1 - _KKT_TOL <= u1 <= hi1 + _KKT_TOL):
            return None
        u0 = min(max(u0, lo0), hi0)
        u1 = min(max(u1, lo1), hi1)
        resid = [c0 * u0 + c1 * u1 - bn for (_, c0, c1, bn) in hard]
        for r in resid:
            if r < tight - _KKT_TOL:
                return None
        slack_z = []
        for j, (a0, a1, b, _, _) in enumerate(soft):
            d = b - a0 * u0 - a1 * u1
            if (d < -_KKT_TOL) if j in P else (d > _KKT_TOL):
                return None
            slack_z.append(max(d, 0.0))
        return self._solved(tick, hard, resid, u0, u1, slack_z, 0, 0, False)

    def _nominal_if_optimal(self, tick: "_Tick") -> SafetyResult | None:
        """The result u = u_nominal when it is feasible with zero slack (then it is the QP's optimum)."""
        un0, un1 = tick.u_nom.tolist()
        lo0, lo1, hi0, hi1 = self._box_f
        if not (lo0 <= un0 <= hi0 and lo1 <= un1 <= hi1):
            return None
        tight = self.params.row_tighten
        n_obs, ns = tick.n_obs, self.n_soft
        act_idx = []
        if tick.hard is not None:
            for i, c0, c1, bn in tick.hard:
                r = c0 * un0 + c1 * un1 - bn
                if r < tight:
                    return None
                if r <= _ACTIVE_TOL:
                    act_idx.append(i)
        elif tick.k:
            resid = self._C[:tick.k, :2] @ tick.u_nom - tick.b_sel
            if float(resid.min()) < tight:
                return None
            for i, r in zip(tick.idx.tolist(), resid.tolist()):
                if r <= _ACTIVE_TOL:
                    act_idx.append(i)
        soft_h = []
        for j, (a0, a1, b, hj, sn) in enumerate(self._soft_rows):
            r = a0 * un0 + a1 * un1 - b
            if r < 0.0:
                return None
            if r <= _ACTIVE_TOL * sn:
                act_idx.append(n_obs + j)
            soft_h.append(hj)
        active = np.zeros(n_obs + ns, bool)
        for i in act_idx:
            active[i] = True
        h = tick.h
        return _result(
            u=np.array([un0, un1]), u_nominal=tick.u_nom, ok=True, status="solved", fallback=False, iterations=0,
            slack=np.zeros(ns), active_obstacles=tick.on, active_rows=active, h=h,
            min_h=float(_min_reduce(h)) if n_obs else math.inf, correction=0.0, recovering=tick.rec,
            clearance_m=tick.clearance, soft_h=np.array(soft_h), fallback_action="",
            dropped_obstacles=tick.dropped, retried=False, outer_iterations=0,
            min_h_active=tick.min_h_active, qp_called=False, violation=0.0, backup_clearance_m=math.inf,
        )

    # ------------------------------------------------------------------ fallback
    def _brake(self, x: Array, upsilon: Array) -> tuple[Array, str]:
        """Maximal braking within U that does not reverse within one control period; hold when stopped.

        Rovers: u1 = clip(-v / dt, U) (at most the box's deceleration, never more than stops the car in one
        tick, so v does not cross zero, where h_v is singular; with hard_state_limits U is this tick's box,
        so braking ends at v_min), u2 = 0 projected into U (keep the steering angle / no turn).
        Quadrotor: u = -k upsilon / ||upsilon|| with the largest k <= ||upsilon|| / dt that stays in the box.
        At or below stop_speed_mps (or with a non-finite state): hold (u = 0 projected into the box).
        """
        lo0, lo1, hi0, hi1 = self._box_f  # this tick's box: braking stops at v_min (control.state_limits)
        lo, hi = np.array([lo0, lo1]), np.array([hi0, hi1])
        dt = self.params.control_period_s
        stop = self.params.stop_speed_mps
        u = np.clip(np.zeros(2), lo, hi)
        if self.kind == "quadrotor":
            ups = np.asarray(upsilon, float)
            speed = float(math.hypot(ups[0], ups[1]))
            if not math.isfinite(speed) or speed <= stop:
                return u, "hold"
            dirn = -ups / speed
            k = speed / dt
            for i in range(2):  # largest k with k*dirn inside the box
                if dirn[i] > 0:
                    k = min(k, hi[i] / dirn[i])
                elif dirn[i] < 0:
                    k = min(k, lo[i] / dirn[i])
            return np.clip(max(k, 0.0) * dirn, lo, hi), "brake"
        v = float(x[3]) if x.shape[0] > 3 else math.nan
        if not math.isfinite(v) or abs(v) <= stop:
            return u, "hold"
        u[0] = float(np.clip(-v / dt, lo[0], hi[0]))
        return u, "brake"

    def _fallback_result(self, x: Array, ups: Array, u_nom: Array, status: str, n_obs: int, iters: int,
                         h: Array | None = None, clearance: Array | None = None, on: Array | None = None,
                         rec: Array | None = None, dropped: int = 0, retried: bool = False,
                         outer: int = 0) -> SafetyResult:
        u, action = self._brake(x, ups)
        min_act = math.inf
        if h is not None and on is not None and rec is not None and n_obs:
            act = on & ~rec
            min_act = float(h[act].min()) if act.any() else math.inf
        if h is None:
            h = np.full(n_obs, np.nan)
            clearance = np.full(n_obs, np.nan)
        finite_nom = bool(np.isfinite(u_nom).all())
        return SafetyResult(
            u=u, u_nominal=u_nom, ok=False, status=status, fallback=True, iterations=iters,
            slack=np.zeros(self.n_soft),
            active_obstacles=on if on is not None else np.zeros(n_obs, bool),
            active_rows=np.zeros(n_obs + self.n_soft, bool), h=h,
            min_h=float(np.min(h)) if n_obs else math.inf,
            correction=float(math.hypot(*(u - u_nom))) if finite_nom else math.inf,
            recovering=rec if rec is not None else np.zeros(n_obs, bool),
            clearance_m=clearance, soft_h=np.array([r[3] for r in self._soft_rows]) if self._soft_rows
            else np.zeros(self.n_soft),
            fallback_action=action, dropped_obstacles=dropped, retried=retried, outer_iterations=outer,
            min_h_active=min_act, qp_called=iters > 0 or outer > 0,
        )


class _Tick(NamedTuple):
    """What ``SafetyFilter.solve`` needs from ``build`` (one control tick)."""

    x: Array
    kin: tuple[float, ...]
    u_nom: Array
    n_obs: int
    k: int                 # hard rows written (C[:k])
    hard: list | None      # scalar path: [(obstacle index, c0, c1, b)] normalized, untightened
    idx: Array | None      # vector path: obstacle index of each hard row
    b_sel: Array | None    # vector path: untightened normalized right-hand sides
    h: Array
    clearance: Array
    on: Array
    rec: Array
    dropped: int
    min_h_active: float


_ACT_ALWAYS, _ACT_DISTANCE, _ACT_APPROACHING = range(3)
_SOFT_VMIN_SIGNED, _SOFT_VMAX_ROVER, _SOFT_STEER, _SOFT_VMAX_QUAD, _SOFT_VMIN_SYMMETRIC = range(5)


def _soft_code(name: str, kind: str, speed_floor: str) -> int:
    """Which formula of ``SafetyFilter._soft`` a soft barrier uses (decided once, not per tick)."""
    if name == "v_min":
        return _SOFT_VMIN_SIGNED if speed_floor == "signed" else _SOFT_VMIN_SYMMETRIC
    if name == "steer":
        return _SOFT_STEER
    return _SOFT_VMAX_QUAD if kind == "quadrotor" else _SOFT_VMAX_ROVER


#: obstacle rows of the ProxSuite problem before it first grows (SafetyFilter._grow)
_INITIAL_CAPACITY = 4
#: no active-set guess (first tick, after a reset or a fallback); more than 2 faces: never certified
_NO_GUESS: tuple[tuple[int, ...], tuple[int, ...]] = ((-99, -99, -99), ())
#: box faces as rows c u >= l: -1 u0 >= lo0, -2 -u0 >= -hi0, -3 u1 >= lo1, -4 -u1 >= -hi1
_BOX_FACES = {
    -1: lambda lo0, lo1, hi0, hi1: (1.0, 0.0, lo0),
    -2: lambda lo0, lo1, hi0, hi1: (-1.0, 0.0, -hi0),
    -3: lambda lo0, lo1, hi0, hi1: (0.0, 1.0, lo1),
    -4: lambda lo0, lo1, hi0, hi1: (0.0, -1.0, -hi1),
}
#: ProxSuite multipliers (and slacks) beyond this magnitude mark an active constraint in the next guess
_GUESS_Z = 1e-10
#: rounding allowance of the closed-form KKT certificate (multiplier signs, feasibility, slack signs)
_KKT_TOL = 1e-12

_tuple_new = tuple.__new__
_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)
_EMPTY_BOOL = np.zeros(0, bool)
_EMPTY_BOOL.setflags(write=False)
#: a row is reported active (binding) when its normalized residual is below this (units of u)
_ACTIVE_TOL = 1e-6
#: largest ProxSuite multiplier of a lower-bounded-only row accepted as >= 0 rounding (see _duals_ok)
_DUAL_TOL = 1e-7
