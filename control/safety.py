"""The safety filter of Eq. ``eq:main_qp_tv``: one entry point, ``SafetyFilter.filter(x, u_nominal, obstacles)``.

    min_{u in U, delta >= 0}  ||u - u_smc||^2 + rho ||delta||^2
    s.t.  L_g h_j u >= -L_f h_j - L_t h_j - gamma h_j + ||L_g h_j||_1 d_bar      (active obstacles j, hard)
          (geofence walls: second-order distance barriers, hard)
          L_g h_i u + delta_i >= -L_f h_i - gamma_i h_i + ||L_g h_i||_1 d_bar    (soft barriers i)

One job per module; this one validates the input, sequences the jobs and reports the result:
- control.kinematics: the terms of Eq. ``eqn: sys`` at the state;
- control.state_limits: the rovers' hard state limits as this tick's input box U;
- control.rows (with control.cbf, control.activation, control.geofence): the tick's rows;
- control.qp: the QP (ProxSuite, built once), its exact shortcuts, verification and least-violation fallback;
- control.least_violation.brake_input: the braking fallback when no input is verified;
- control.backup: the rovers' backup-maneuver check (fence-aware).

What the paper (Sawarkar, Sangeerth, Saharsh, Jagtap, "Sliding Mode Control for Safe Trajectory Tracking with
Moving Obstacles Avoidance") leaves open and these modules define:
- Activation and recovery (control.activation): "always", "distance" or "approaching" with hysteresis; rows
  that switch on already violated recover with a second-order distance barrier ("distance"), by braking
  ("brake"), or keep the C3BF row ("c3bf"); inside a disk always recovers.
- Hard state limits (``hard_state_limits``, rovers): v in [v_min, v_max] and |delta3| <= delta3_max are
  physical limits, not preferences; kept only as soft barriers, a hard C3BF row overrode them in the Monte
  Carlo (the car reversed, |delta3| -> pi/2, h_v singular). U is intersected each tick with the bounds that
  keep them over the control period under the disturbance bound (control.state_limits).
- Feasibility is not guaranteed under the input box: no verified solution gives the least-violation input,
  else braking; both flagged (ok False, fallback True, fallback_action, fallback_reason). The unfiltered
  nominal is never returned.
- Backup-maneuver check (``backup_horizon_s``, rovers): the one-step QP is myopic for a car that cannot
  stop; u is accepted only if some backup maneuver keeps the predicted true clearance (and the geofence)
  after it, otherwise the safest backup is applied (status "backup" if the QP itself was solved). It runs
  while an obstacle row is on, a backup executes, or the robot is within backup_range_m of the fence.
- Grazing: h_c3bf >= 0 still allows a tangent relative velocity, i.e. contact in finite time; the enforced
  disks are inflated by ``margin_m``; h and clearance are reported for the true disks.
- The Theorem's invariance holds for rows that are on; SafetyResult.min_h_active (rows on and not
  recovering) is the quantity to monitor, not min_h.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from control.backup import BackupParams, Gatekeeper, RoverLimits
from control.cbf import DEFAULT_VELOCITY_EPS_MPS, ObstacleSet, SpeedFloor, soft_barrier_names
from control.geofence import FenceRows, Geofence
from control.kinematics import kinematics_of
from control.least_violation import brake_input, contact_urgency
from control.limits import VehicleLimits
from control.qp import FilterQP, QPOutcome
from control.rows import FENCE_KEY, RowBuilder, TickRows
from control.state_limits import state_input_box

Array = NDArray[np.float64]
Activation = Literal["always", "approaching", "distance"]
Recovery = Literal["distance", "brake", "c3bf"]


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
    speed_floor: "signed" (v - v_min, correct) or "paper_symmetric" (v^2 - v_min^2, erratum 4 of docs/method.md, demo only).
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
    hard_state_limits: rovers only: intersect U each tick with the bounds that keep v in [v_min, v_max]
      and |delta3| <= steer_max over the next control period under |d| <= d_bar (control.state_limits).
      False leaves those limits to the soft barriers alone (the paper's formulation; tests of it only).
    least_violation: on an infeasible hard QP, apply the input that violates the hard rows least
      (control.least_violation; violation_weight is its linear penalty w) instead of braking.
    backup_horizon_s: rovers only: horizon of the backup-maneuver check (control.backup; 0 disables it);
      backup_tail_s: straight-line continuation also checked; backup_dt_s: rollout step;
      backup_clearance_m: the predicted true clearance every accepted plan must keep. 0.10 m, not the disk
      margin's 0.05: a plan is predicted from the obstacle's estimate and the measured state, and over the
      6 s the check looks ahead their errors grow; with 5 mm mocap noise and 20 mm/s of velocity noise two
      rovers in the Monte Carlo grazed their obstacle (-2.8 mm, -0.3 mm) through plans accepted at 0.05 m,
      and keep >= 0.097 m at 0.10 m (bench.campaign). backup_range_m: obstacles beyond this true clearance
      are not checked (see control.backup.BackupParams.range_m).
    fence_k1, fence_k2: gains (1/s) of the geofence walls' second-order distance barrier (control.geofence).
    Defaults equal the mission config's ([safety] section): d_bar 0.2, max_obstacles 20, sensing_radius_m 5.
    """

    gamma: float = 1.0
    gamma_soft: float = 2.0
    rho: float = 1e3
    d_bar: float = 0.2
    max_obstacles: int = 20
    activation: Activation = "approaching"
    sensing_radius_m: float = 5.0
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
    margin_m: float = 0.05
    skip_qp_if_nominal_safe: bool = True
    hard_state_limits: bool = True
    least_violation: bool = True
    violation_weight: float = 1e3
    backup_horizon_s: float = 3.0
    backup_tail_s: float = 3.0
    backup_dt_s: float = 0.05
    backup_clearance_m: float = 0.10
    backup_range_m: float = 2.0
    fence_k1: float = 2.0
    fence_k2: float = 2.0

    def __post_init__(self) -> None:
        positive = ("gamma", "gamma_soft", "rho", "recovery_k1", "recovery_k2", "qp_eps_abs", "accept_tol",
                    "control_period_s", "velocity_eps_mps", "violation_weight", "backup_dt_s", "fence_k1",
                    "fence_k2")
        for name in positive:
            val = getattr(self, name)
            if not (np.isfinite(val) and val > 0):
                raise ValueError(f"SafetyParams.{name} must be finite and > 0, got {val!r}")
        for name in ("d_bar", "hysteresis_m", "row_tighten", "stop_speed_mps", "range_rate_off_mps", "margin_m",
                     "backup_horizon_s", "backup_tail_s", "backup_clearance_m", "backup_range_m"):
            val = getattr(self, name)
            if not (np.isfinite(val) and val >= 0):
                raise ValueError(f"SafetyParams.{name} must be finite and >= 0, got {val!r}")
        if not (math.isfinite(self.sensing_radius_m) and self.sensing_radius_m > 0):
            raise ValueError(f"SafetyParams.sensing_radius_m must be > 0, got {self.sensing_radius_m!r}")
        if not (isinstance(self.max_obstacles, int) and self.max_obstacles >= 0):
            raise ValueError(f"SafetyParams.max_obstacles must be an int >= 0, got {self.max_obstacles!r}")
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
      obstacle was within reach of the check); backup_fence_m the same for the geofence.
      fallback_reason: "" when ok; otherwise what failed, e.g. "infeasible: obstacle rows", "infeasible: fence
      and obstacle rows together", "not_converged", "bound_violation", "invalid_input", "recovery_brake",
      "backup: no escape after u*" (the check replaced a solved u*), "backup: no maneuver keeps the obstacle
      clearance" / "... the fence clearance" / "... the fence and the obstacle clearance" (the applied
      backup itself is short of a requirement: the explicit fallback where both cannot hold).
      u_qp: the input before the backup check (the QP's, its least-violation or braking input).
      fence_h: per fence slot (keep-in edges, then one per keep-out polygon) the true signed distance of the
      robot disk to that wall; fence_clearance_m its min (+inf without a fence); fence_active: fence rows
      binding at u.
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
    fallback_reason: str = ""      # why u is not the verified QP solution ("" when ok), see class doc
    u_qp: Array = field(default_factory=lambda: np.zeros(0))  # the QP's input before the backup check
    fence_h: Array = field(default_factory=lambda: np.zeros(0))  # signed distance of the robot disk per fence wall
    fence_clearance_m: float = math.inf  # min of fence_h: >= 0 iff the robot disk is inside the fence
    fence_active: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))  # fence rows binding
    backup_fence_m: float = math.inf  # predicted fence clearance of the backup plan that justified u


_RESULT_FIELDS = frozenset(f.name for f in dataclasses.fields(SafetyResult))
_N_RESULT_FIELDS = len(_RESULT_FIELDS)


def _result(fields: dict) -> SafetyResult:
    """A SafetyResult made from its field dict without the frozen-dataclass __init__ (one object.__setattr__ per
    field costs more than the rest of a tick's bookkeeping). The instance is a normal frozen SafetyResult for its
    users; every field is given (tests compare the key set with the dataclass fields)."""
    if len(fields) != _N_RESULT_FIELDS:
        raise AssertionError(sorted(_RESULT_FIELDS ^ fields.keys()))
    r = object.__new__(SafetyResult)
    object.__setattr__(r, "__dict__", fields)
    return r


class Tick(NamedTuple):
    """One tick between ``SafetyFilter.build`` and ``SafetyFilter.solve``."""

    x: Array
    kin: tuple[float, ...]
    u_nom: Array
    n_obs: int
    rows: TickRows
    box: tuple[float, float, float, float]
    obstacles: ObstacleSet


#: configurations whose kernels this process has run (SafetyFilter._warm_up)
_WARMED: set[tuple[str, bool, bool]] = set()


class SafetyFilter:
    """C3BF-QP safety filter for one vehicle (Eq. ``eq:main_qp_tv``), the ProxSuite QP built once.

    ``filter(x_native, u_nominal, obstacles) -> SafetyResult`` is the single entry point; it keeps the
    activation / recovery state of each obstacle index, the warm start and the backup plan between ticks.
    ``limits`` gives the soft barriers (v_min, v_max, steering); omit it (or use infinite limits) for none.
    ``geofence``: keep-in region and keep-out polygons as hard rows (control.geofence); None: no fence.
    ``build`` / ``solve`` / ``qp_data`` expose the two halves and the QP data for the benchmark and tests.

    Input domain (what tests/test_filter_properties.py draws from): a finite native state with the rovers inside
    their state limits (v_min <= v <= v_max, |delta3| <= steer_max; outside them the state-limit box asks for the
    largest correction), any finite obstacle set (also overlapping the robot), any finite nominal input. For
    every input in it the result's u is in this tick's box U, and either ok (the verified QP solution: every hard
    row holds to accept_tol) or flagged (fallback, fallback_action, fallback_reason); ProxSuite's iterations stay
    within SafetyResult's bound. A non-finite state or nominal gives the braking fallback ("invalid_input");
    a wrongly shaped one raises ValueError naming the argument.
    """

    def __init__(self, model, box: InputBox, params: SafetyParams | None = None, robot_radius_m: float = 0.0,
                 limits: VehicleLimits | None = None, geofence: Geofence | None = None) -> None:
        if not (math.isfinite(robot_radius_m) and robot_radius_m >= 0):
            raise ValueError(f"robot_radius_m must be finite and >= 0, got {robot_radius_m!r}")
        if geofence is not None and not isinstance(geofence, Geofence):
            raise ValueError(f"geofence must be a control.geofence.Geofence or None, got {type(geofence).__name__}")
        self.model = model
        self.kind: str = model.kind
        self.box = box
        self.params = prm = params if params is not None else SafetyParams()
        self.robot_radius_m = float(robot_radius_m)
        self.limits = lim = limits if limits is not None else VehicleLimits(
            v_min_mps=-np.inf, v_max_mps=np.inf, steer_max_rad=np.inf)
        self.geofence = geofence if geofence is not None and not geofence.empty else None
        self.soft_names = soft_barrier_names(self.kind, lim.v_min_mps, lim.v_max_mps, lim.steer_max_rad)
        self.n_soft = len(self.soft_names)
        fence_rows = None
        if self.geofence is not None:
            fence_rows = FenceRows(self.geofence, self.robot_radius_m, prm.fence_k1, prm.fence_k2, prm.d_bar,
                                   prm.sensing_radius_m)
        self.n_fence = 0 if fence_rows is None else fence_rows.n_rows
        self.rows = RowBuilder(self.kind, prm, lim, self.soft_names, self.robot_radius_m, fence_rows)
        self.qp = FilterQP(self.n_soft, self.n_fence, prm)
        self._kin = kinematics_of(model)
        self._x_shape = (len(model.state_names),)
        self._box_act = (float(box.lower[0]), float(box.lower[1]), float(box.upper[0]), float(box.upper[1]))
        self._hard_limits = prm.hard_state_limits and self.kind != "quadrotor"
        self.backup: Gatekeeper | None = None
        if self.kind != "quadrotor" and prm.backup_horizon_s > 0:
            turn = lim.steer_max_rad if self.kind == "ackermann" else lim.yaw_rate_max_radps
            turn = min(turn, float(box.upper[1])) if self.kind == "diffdrive" else turn
            if math.isfinite(turn) and math.isfinite(lim.v_min_mps) and math.isfinite(lim.v_max_mps):
                self.backup = Gatekeeper(
                    self.kind, RoverLimits(lim.v_min_mps, lim.v_max_mps, float(box.upper[0]), turn,
                                           min(lim.steer_rate_max_radps, float(box.upper[1]))),
                    BackupParams(prm.backup_horizon_s, prm.backup_tail_s, prm.backup_dt_s,
                                 clearance_m=prm.backup_clearance_m, range_m=prm.backup_range_m),
                    self.robot_radius_m, getattr(model, "l_r_m", 0.0), getattr(model, "kappa", 0.0),
                    fence=None if self.geofence is None else self.geofence.halfplanes())
        self.reset()
        self._warm_up()

    def _warm_up(self) -> None:
        """Run every compiled kernel this filter uses once, here and not on the first control tick: the first
        process on a machine compiles them (tens of seconds of CPU, cached on disk for every later process, which
        only loads them, ~1 s). One scene per process and configuration: an obstacle ahead on a collision course
        (rows, activation, the backup check's both steps), then the state is reset."""
        key = (self.kind, self.backup is not None, self.geofence is not None)
        if key in _WARMED:
            return
        lim = self.limits
        v = 1.0 if not math.isfinite(lim.v_min_mps) else min(max(1.0, lim.v_min_mps), lim.v_max_mps)
        x = self.model.state_from_pose(np.zeros(2), 0.0, v, 0.0)
        if self.geofence is not None and self.geofence.keep_in is not None:
            x = self.model.state_from_pose(self.geofence.keep_in.vertices_enu_m.mean(axis=0), 0.0, v, 0.0)
        p = self.model.position(x)
        obs = ObstacleSet(p + np.array([[0.6, 0.0], [0.6, 0.4], [0.6, -0.4], [9.0, 9.0]]),
                          np.array([[-v, 0.0]] * 4), np.zeros((4, 2)), np.full(4, 0.2))
        for u in ((0.0, 0.0), (self.box.upper[0], 0.0)):
            self.filter(x, np.array(u, float), obs)
        if self.backup is not None:
            self.backup.warm_up(x, self.params.control_period_s, self.box.lower, self.box.upper)
        self.reset()
        _WARMED.add(key)

    def reset(self) -> None:
        """Forget activation/recovery state, the warm start and the backup plan (e.g. after a teleport)."""
        self.rows.reset()
        self.qp.reset()
        if self.backup is not None:
            self.backup.reset()

    # ------------------------------------------------------------------ the entry point
    def filter(self, x_native: ArrayLike, u_nominal: ArrayLike, obstacles: ObstacleSet) -> SafetyResult:
        """One tick of Eq. ``eq:main_qp_tv`` at native state x for the nominal (SMC) input u_nominal."""
        tick = self.build(x_native, u_nominal, obstacles)
        if isinstance(tick, SafetyResult):
            return tick
        return self.solve(tick)

    def build(self, x_native: ArrayLike, u_nominal: ArrayLike, obstacles: ObstacleSet) -> Tick | SafetyResult:
        """First half of ``filter``: validate, update the activation state, build and load this tick's QP.
        Returns a SafetyResult directly when no QP is to be solved (invalid input, recovery by braking)."""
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
            ups = kin[2:4] if math.isfinite(sum(kin)) else (0.0, 0.0)
            return self._braking(x, ups, u_nom, self._box_act, "fallback_invalid_input", "invalid_input", n_obs)
        box = self._tick_box(kin) if self._hard_limits else self._box_act
        rows = self.rows.build(kin, obstacles)
        if self.params.recovery == "brake" and rows.rec.any():
            return self._braking(x, kin[2:4], u_nom, box, "recovery_brake", "recovery_brake", n_obs, rows)
        self.qp.load(rows, (un0, un1), box)
        return Tick(x, kin, u_nom, n_obs, rows, box, obstacles)

    def solve(self, tick: Tick) -> SafetyResult:
        """Second half of ``filter``: the QP (control.qp), then for the rovers the backup-maneuver check."""
        un0, un1 = tick.u_nom.tolist()
        obs, kin = tick.obstacles, tick.kin
        out = self.qp.solve(tick.rows, (un0, un1), tick.box, urgency=lambda: contact_urgency(
            (kin[0], kin[1]), (kin[2], kin[3]), obs.pva, obs.radius_m + self.rows.robot_radius_m))
        f = self._outcome_fields(tick, out) if out.u is not None else self._braking_fields(
            tick.x, tick.kin[2:4], tick.u_nom, tick.box, out.status, out.reason, tick.n_obs, tick.rows,
            out.iterations, out.outer_iterations, out.retried)
        gate = self.backup
        rows = tick.rows
        if gate is None or not (gate.executing or rows.n_on or rows.fence_clearance <= self.params.backup_range_m):
            return _result(f)
        lo0, lo1, hi0, hi1 = tick.box
        d = gate.check(tick.x, f["u"], self.params.control_period_s, (lo0, lo1), (hi0, hi1), obs.pva, obs.radius_m)
        f["backup_clearance_m"], f["backup_fence_m"] = d.clearance_m, d.fence_m
        if d.override:
            cm = self.params.backup_clearance_m
            short = [n for n, bad in (("fence", d.fence_m < cm), ("obstacle", d.clearance_m < cm)) if bad]
            reason = ("backup: no maneuver keeps the " + " and the ".join(short) + " clearance" if short
                      else "backup: no escape after u*")
            f.update(u=d.u, ok=False, fallback=True, fallback_action="backup", fallback_reason=reason,
                     status="backup" if f["status"] == "solved" else f["status"],
                     correction=math.hypot(float(d.u[0]) - un0, float(d.u[1]) - un1),
                     fence_active=np.zeros(self.n_fence, bool))
            self.qp.reset_guess()
        return _result(f)

    # ------------------------------------------------------------------ results
    def _outcome_fields(self, tick: Tick, out: QPOutcome) -> dict:
        """The result's fields for the QP's answer (verified, or its least-violation input)."""
        rows, n_obs = tick.rows, tick.n_obs
        active = np.zeros(n_obs + self.n_soft, bool)
        fence_active = np.zeros(self.n_fence, bool)
        for key in out.active:
            if key >= FENCE_KEY:
                fence_active[key - FENCE_KEY] = True
            else:
                active[key] = True
        for j, a in enumerate(out.soft_active):
            if a:
                active[n_obs + j] = True
        un0, un1 = tick.u_nom.tolist()
        u0, u1 = out.u
        h = rows.h
        u = np.array(out.u)
        ok = out.status == "solved"
        return dict(
            u=u, u_nominal=tick.u_nom, ok=ok, status=out.status, fallback=not ok, iterations=out.iterations,
            slack=np.array(out.slack), active_obstacles=rows.on, active_rows=active, h=h,
            min_h=rows.min_h, correction=math.hypot(u0 - un0, u1 - un1),
            recovering=rows.rec, clearance_m=rows.clearance, soft_h=rows.soft_h,
            fallback_action=out.fallback_action, dropped_obstacles=rows.dropped, retried=out.retried,
            outer_iterations=out.outer_iterations, min_h_active=rows.min_h_active, qp_called=out.qp_called,
            violation=out.violation, backup_clearance_m=math.inf, fallback_reason=out.reason, u_qp=u,
            fence_h=rows.fence_h, fence_clearance_m=rows.fence_clearance, fence_active=fence_active,
            backup_fence_m=math.inf)

    def _braking(self, *args) -> SafetyResult:
        """The braking fallback's result (control.least_violation.brake_input)."""
        return _result(self._braking_fields(*args))

    def _braking_fields(self, x: Array, ups, u_nom: Array, box: tuple[float, float, float, float], status: str,
                        reason: str, n_obs: int, rows: TickRows | None = None, iters: int = 0, outer: int = 0,
                        retried: bool = False) -> dict:
        """The result's fields of the braking fallback."""
        prm = self.params
        self.qp.reset_guess()
        u, action = brake_input(self.kind, x, (float(ups[0]), float(ups[1])), box, prm.control_period_s,
                                prm.stop_speed_mps)
        finite_nom = bool(np.isfinite(u_nom).all())
        if rows is None:
            h = clearance = np.full(n_obs, np.nan)
            on = rec = np.zeros(n_obs, bool)
            min_act, dropped, soft_h, fence_h, fence_c = math.inf, 0, np.zeros(self.n_soft), np.zeros(0), math.nan
        else:
            h, clearance, on, rec = rows.h, rows.clearance, rows.on, rows.rec
            min_act, dropped, soft_h = rows.min_h_active, rows.dropped, rows.soft_h
            fence_h, fence_c = rows.fence_h, rows.fence_clearance
        return dict(
            u=u, u_nominal=u_nom, ok=False, status=status, fallback=True, iterations=iters,
            slack=np.zeros(self.n_soft), active_obstacles=on, active_rows=np.zeros(n_obs + self.n_soft, bool), h=h,
            min_h=float(np.min(h)) if n_obs else math.inf,
            correction=float(math.hypot(*(u - u_nom))) if finite_nom else math.inf, recovering=rec,
            clearance_m=clearance, soft_h=soft_h, fallback_action=action, dropped_obstacles=dropped,
            retried=retried, outer_iterations=outer, min_h_active=min_act, qp_called=iters > 0 or outer > 0,
            violation=0.0, backup_clearance_m=math.inf, fallback_reason=reason, u_qp=u, fence_h=fence_h,
            fence_clearance_m=fence_c, fence_active=np.zeros(self.n_fence, bool), backup_fence_m=math.inf)

    # ------------------------------------------------------------------ inspection
    def qp_data(self) -> tuple[Array, Array, Array, Array, Array, Array, Array]:
        """(H, g, C, l, u, l_box, u_box) of the QP as last built (control.qp.FilterQP.qp_data)."""
        return self.qp.qp_data()

    def _tick_box(self, kin: tuple[float, ...]) -> tuple[float, float, float, float]:
        prm = self.params
        return state_input_box(self.kind, self.limits, self._box_act, kin[10], kin[11], prm.control_period_s,
                               prm.d_bar)

    def tick_box(self, x_native: ArrayLike) -> InputBox:
        """The input set U the QP uses at native state x: the actuator box, intersected for the rovers (with
        hard_state_limits) with the per-tick state-limit bounds of control.state_limits."""
        if not self._hard_limits:
            return self.box
        lo0, lo1, hi0, hi1 = self._tick_box(self._kin(np.asarray(x_native, float)))
        return InputBox(np.array([lo0, lo1]), np.array([hi0, hi1]))


def compile_kernels() -> float:
    """Compile (first process on a machine, ~20-30 s of CPU) or load (later, ~1 s) every compiled kernel the
    filter can use: one warm-up per vehicle kind, with and without a geofence. For a process that must not pay it
    later, e.g. a test session or a service before it starts its control loops. Returns the seconds it took."""
    import time

    from control.geofence import Box
    from control.models import make_model

    t0 = time.perf_counter()
    limits = VehicleLimits(v_min_mps=0.1, v_max_mps=1.0, steer_max_rad=0.4)
    for kind in ("quadrotor", "diffdrive", "ackermann"):
        for fence in (None, Geofence(Box([-10.0, -10.0], [10.0, 10.0]))):
            SafetyFilter(make_model(kind), InputBox.from_limits(limits, kind), SafetyParams(), 0.1, limits, fence)
    return time.perf_counter() - t0
