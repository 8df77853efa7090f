"""The common tick of control.step in two compiled calls: prediction, then SMC + C3BF rows + the nominal decision +
the tick record.

Why: every piece of the step was already a closed form on a handful of floats (control.smc ``_call_scalar``,
control.kinematics, control.state_limits, control.rows' kernels, control.qp ``_nominal_if_optimal``), but each ran
as its own Python function with its own tuples, lists and small arrays: the step cost ~60-100 us of interpreter
work for ~1 us of arithmetic. Here the same formulas, in the same operation order, run in one kernel over
preallocated arrays:

- :func:`predict_position`: the position carried forward over the telemetry age (control.step ``predict``);
- :func:`fused_tick`: the speed floor for the SMC (Assumption ``ass:forward_motion``), the SMC law of Eq.
  ``eqn:control_law_simplified`` (linear or terminal surface, sat(S / lambda)), the kinematics terms of Eq.
  ``eqn: sys`` at the state, the tick's input box (hard state limits), the obstacle rows with their activation
  (control.rows ``_obstacle_tick``: the robust C3BF rows of Eq. ``eq:main_qp_tv`` and the distance recovery
  rows), the soft barriers of Eq. ``eq:constraint_generic`` (control.cbf ``soft_rows``), and the exact shortcut
  of control.qp: u_smc in the box satisfying every hard row (tightened) and every soft row with zero slack is the
  unique optimum of the strictly convex QP. When it is, the kernel also writes the tick record (control.step
  FIXED_COLUMNS, state, per-obstacle h / on / recovering) and the rows binding at u.

Everything else (the closed form of the previous active set, ProxSuite, least violation, braking, the rovers'
backup check, geofence rows) stays in Python: :func:`fused_tick` returns a code saying whether the tick is
finished, needs the QP path on the rows it built, or is an invalid input (then nothing was updated).
The reference path (ControlStep with ``fused = False``) is kept, and tests/test_step_fused.py checks that the
two agree on random states, references and obstacle sets.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from control.cbf import soft_rows
from control.jit import kernel
from control.rows import _obstacle_tick

Array = NDArray[np.float64]

#: model codes of the kernels (control.models: DoubleIntegrator, Unicycle, Ackermann)
KIND_QUAD, KIND_UNICYCLE, KIND_ACKERMANN = 0, 1, 2
#: fused_tick's answer: the tick is done (nominal optimal, record written); the QP path must finish it on the
#: rows built; the input is not finite (nothing was built or updated: the filter's invalid-input path)
DONE, NEEDS_QP, INVALID = 0, 1, 2

# layout of the constant parameter vector (FusedParams.prm)
P_KIND, P_KAPPA, P_LR, P_FLOOR, P_ROVER, P_SURF, P_C0, P_C1, P_K, P_LAM = range(10)
P_TA, P_TB, P_TG, P_TR, P_TEPS = range(10, 15)           # terminal surface: a, b, g, r, epsilon
P_LO0, P_LO1, P_HI0, P_HI1 = range(15, 19)               # actuator box
P_VMIN, P_VMAX, P_STEER, P_PERIOD, P_DBAR, P_HARD = range(19, 25)
P_RTRUE, P_RENF, P_GAMMA, P_VEPS, P_K1, P_K2 = range(25, 31)
P_MODE, P_RECOVERY, P_SENS, P_SENSH, P_HON, P_HOFF, P_RROFF, P_MAXROWS = range(31, 39)
P_GSOFT, P_TIGHT, P_ACTTOL, P_RR, P_CHECK_ON, P_RHO, P_KKT, P_CORR_TOL = range(39, 47)
N_PRM = 47

# layout of the per-tick output vector (fused_tick's ``o``)
O_USMC, O_S, O_E1, O_E2 = 0, 2, 4, 6                      # (2,) each
O_KIN = 8                                                 # (12,) control.kinematics terms at x
O_BOX = 20                                                # (4,) lo0, lo1, hi0, hi1
O_K, O_DROPPED, O_MINACT, O_MINH, O_NACTIVE = 24, 25, 26, 27, 28
O_U, O_CLOSED = 29, 31                                    # (2,) u*; 1.0: u* is the closed form's
N_OUT = 32


@kernel
def _velocity(kind: int, x: Array, kappa: float) -> tuple[float, float]:
    """p_dot = upsilon of the native state (control.models ``scalar_dynamics``, first two components)."""
    if kind == KIND_QUAD:
        return x[2], x[3]
    if kind == KIND_UNICYCLE:
        th, v = x[2], x[3]
        return v * math.cos(th), v * math.sin(th)
    d2 = math.atan(kappa * math.tan(x[4]))
    psi, v = x[2] + d2, x[3]
    return v * math.cos(psi), v * math.sin(psi)


@kernel
def predict_position(kind: int, kappa: float, x: Array, h: float, xp: Array) -> None:
    """xp = x with p carried forward over h by one explicit Euler step of p_dot = upsilon (control.step
    ``predict``; h > 0 is the caller's test)."""
    vx, vy = _velocity(kind, x, kappa)
    for i in range(x.shape[0]):
        xp[i] = x[i]
    xp[0] = x[0] + h * vx
    xp[1] = x[1] + h * vy


@kernel
def _smc_terms(kind: int, x: Array, v: float, kappa: float, l_r: float
               ) -> tuple[float, float, float, float, float, float, float, float, float, float]:
    """p, upsilon, f_v and h_v^-1 (row-major) at state x with speed v (control.smc ``_terms_*``)."""
    if kind == KIND_QUAD:
        return x[0], x[1], x[2], x[3], 0.0, 0.0, 1.0, 0.0, 0.0, 1.0
    if kind == KIND_UNICYCLE:
        th = x[2]
        c, s = math.cos(th), math.sin(th)
        return x[0], x[1], v * c, v * s, 0.0, 0.0, c, s, -s / v, c / v
    k = kappa
    t = math.tan(x[4])
    d2 = math.atan(k * t)
    psi = x[2] + d2
    c, s = math.cos(psi), math.sin(psi)
    kv = k * (1.0 + t * t) / (1.0 + k * k * t * t) * v
    mag = v * v / l_r * math.sin(d2)
    return x[0], x[1], v * c, v * s, -mag * s, mag * c, c, s, -s / kv, c / kv


@kernel
def _kinematics(kind: int, x: Array, kappa: float, l_r: float, kb: Array) -> None:
    """control.kinematics' terms at x into kb (12,)."""
    if kind == KIND_QUAD:
        vx, vy = x[2], x[3]
        kb[0], kb[1], kb[2], kb[3] = x[0], x[1], vx, vy
        kb[4], kb[5], kb[6], kb[7], kb[8], kb[9] = 0.0, 0.0, 1.0, 0.0, 0.0, 1.0
        kb[10], kb[11] = math.hypot(vx, vy), 0.0
    elif kind == KIND_UNICYCLE:
        th, v = x[2], x[3]
        c, s = math.cos(th), math.sin(th)
        kb[0], kb[1], kb[2], kb[3] = x[0], x[1], v * c, v * s
        kb[4], kb[5], kb[6], kb[7], kb[8], kb[9] = 0.0, 0.0, c, -v * s, s, v * c
        kb[10], kb[11] = v, 0.0
    else:
        d1, v, d3 = x[2], x[3], x[4]
        t = math.tan(d3)
        d2 = math.atan(kappa * t)
        c, s = math.cos(d1 + d2), math.sin(d1 + d2)
        kv = kappa * (1.0 + t * t) / (1.0 + kappa * kappa * t * t) * v
        fmag = v * v / l_r * math.sin(d2)
        kb[0], kb[1], kb[2], kb[3] = x[0], x[1], v * c, v * s
        kb[4], kb[5], kb[6], kb[7], kb[8], kb[9] = -fmag * s, fmag * c, c, -kv * s, s, kv * c
        kb[10], kb[11] = v, d3


@kernel
def _surface(prm: Array, e: float) -> tuple[float, float]:
    """s(e) and ds/de of one axis (control.smc SlidingSurface; linear slopes are the caller's)."""
    eps = prm[P_TEPS]
    ae = abs(e)
    if ae < eps:
        a, b = prm[P_TA], prm[P_TB]
        return a * e + b * e * e * e, a + 3.0 * b * e * e
    pw = ae ** prm[P_TR]
    return prm[P_TG] * math.copysign(pw, e), prm[P_TG] * prm[P_TR] * pw / ae


@kernel
def fused_tick(prm: Array, x: Array, ref_p: Array, ref_v: Array, ref_a: Array, pva: Array, radius_m: Array,
               prev_on: NDArray[np.bool_], prev_rec: NDArray[np.bool_], soft_codes: NDArray[np.int64],
               soft_out: Array, rows_out: Array, on: NDArray[np.bool_], rec: NDArray[np.bool_], sel: Array,
               active: NDArray[np.bool_], o: Array, record: Array, dyn: Array, n_state: int, m_rows: int,
               guess_w: NDArray[np.int64], guess_p: NDArray[np.int64], slack: Array) -> int:
    """One tick of control.step up to the QP (module doc). Writes o (N_OUT,), the rows' buffers (as control.rows
    ``RowBuilder.build``) and, when the answer is DONE, active (rows binding at u = u_smc: obstacles, then soft) and
    the record: its fixed columns but qp_us / step_us, then the state, then h / on / recovering per row.
    ``dyn`` = [t_ref, dt_s, tel_age_s, prediction_s, tau, ref_offset_s, rejoin_state]. ``guess_w`` / ``guess_p``: the
    QP's active-set guess (control.qp FilterQP.guess: hard-row keys and box faces, soft rows with slack; more than
    two faces: no guess); when u_smc is not the optimum and the guess certifies a KKT point (control.qp
    ``_closed_form``), u* is that point, its slacks in ``slack``, and the answer is DONE too."""
    kind = int(prm[P_KIND])
    kappa, l_r = prm[P_KAPPA], prm[P_LR]
    # --- the SMC on the state with the rovers' speed floored (control.step controller_state, control.smc)
    v_c = x[3]
    floored = prm[P_ROVER] != 0.0 and x[3] < prm[P_FLOOR]
    if floored:
        v_c = prm[P_FLOOR]
    px, py, ux, uy, fx, fy, h00, h01, h10, h11 = _smc_terms(kind, x, v_c, kappa, l_r)
    e10, e11 = ref_p[0] - px, ref_p[1] - py
    e20, e21 = ref_v[0] - ux, ref_v[1] - uy
    if prm[P_SURF] == 0.0:
        s0, d0, s1, d1 = prm[P_C0] * e10, prm[P_C0], prm[P_C1] * e11, prm[P_C1]
    else:
        s0, d0 = _surface(prm, e10)
        s1, d1 = _surface(prm, e11)
    S0, S1 = s0 + e20, s1 + e21
    lam, K = prm[P_LAM], prm[P_K]
    n0 = ref_a[0] - fx + d0 * e20 + K * min(1.0, max(-1.0, S0 / lam))
    n1 = ref_a[1] - fy + d1 * e21 + K * min(1.0, max(-1.0, S1 / lam))
    un0, un1 = h00 * n0 + h01 * n1, h10 * n0 + h11 * n1
    o[O_USMC], o[O_USMC + 1], o[O_S], o[O_S + 1] = un0, un1, S0, S1
    o[O_E1], o[O_E1 + 1], o[O_E2], o[O_E2 + 1] = e10, e11, e20, e21
    # --- the filter's terms at the state as measured (control.safety build)
    kb = o[O_KIN:O_KIN + 12]
    _kinematics(kind, x, kappa, l_r, kb)
    tot = un0 + un1
    for i in range(12):
        tot += kb[i]
    if not math.isfinite(tot):
        return INVALID
    lo0, lo1, hi0, hi1 = prm[P_LO0], prm[P_LO1], prm[P_HI0], prm[P_HI1]
    if prm[P_HARD] != 0.0:  # control.state_limits.state_input_box
        inv = 1.0 / prm[P_PERIOD]
        dbar = prm[P_DBAR]
        v, d3 = kb[10], kb[11]
        if math.isfinite(prm[P_VMIN]):
            lo0 = min(max(lo0, (prm[P_VMIN] - v) * inv + dbar), hi0)
        if math.isfinite(prm[P_VMAX]):
            hi0 = max(min(hi0, (prm[P_VMAX] - v) * inv - dbar), lo0)
        if kind == KIND_ACKERMANN and math.isfinite(prm[P_STEER]):
            sm = prm[P_STEER]
            lo1 = min(max(lo1, (-sm - d3) * inv + dbar), hi1)
            hi1 = max(min(hi1, (sm - d3) * inv - dbar), lo1)
    o[O_BOX], o[O_BOX + 1], o[O_BOX + 2], o[O_BOX + 3] = lo0, lo1, hi0, hi1
    n = pva.shape[0]
    k = dropped = 0
    min_act = min_h = math.inf
    if n:
        k, dropped, min_act, min_h = _obstacle_tick(
            kb, pva, radius_m, prm[P_RTRUE], prm[P_RENF], prm[P_GAMMA], prm[P_DBAR], prm[P_VEPS], prm[P_K1],
            prm[P_K2], int(prm[P_MODE]), int(prm[P_RECOVERY]), prev_on, prev_rec, prm[P_SENS], prm[P_SENSH],
            prm[P_HON], prm[P_HOFF], prm[P_RROFF], int(prm[P_MAXROWS]), rows_out, on, rec, sel)
    o[O_K], o[O_DROPPED], o[O_MINACT], o[O_MINH] = k, dropped, min_act, min_h
    soft_rows(soft_codes, kb, prm[P_VMIN], prm[P_VMAX], prm[P_STEER], prm[P_GSOFT], prm[P_DBAR], soft_out)
    # --- the exact shortcut (control.qp _nominal_if_optimal); what else the Python side must do is its test
    if int(prm[P_RECOVERY]) == 1:  # recovery "brake": a recovering row brakes (control.safety build)
        for i in range(n):
            if rec[i]:
                return NEEDS_QP
    if prm[P_CHECK_ON] != 0.0 and k > 0:  # the rovers' backup check runs while a row is on
        return NEEDS_QP
    tight, act_tol = prm[P_TIGHT], prm[P_ACTTOL]
    ns = soft_codes.shape[0]
    nominal = lo0 <= un0 <= hi0 and lo1 <= un1 <= hi1
    if nominal:
        for j in range(k):
            if sel[j, 1] * un0 + sel[j, 2] * un1 - sel[j, 3] < tight:
                nominal = False
                break
    if nominal:
        for j in range(ns):
            if soft_out[j, 0] * un0 + soft_out[j, 1] * un1 - soft_out[j, 2] < 0.0:
                nominal = False
                break
    if nominal:
        u0, u1 = un0, un1
        for j in range(ns):
            slack[j] = 0.0
        o[O_CLOSED] = 0.0
    elif _closed_form(prm, sel, k, soft_out, ns, guess_w, guess_p, un0, un1, lo0, lo1, hi0, hi1, slack, o):
        u0, u1 = o[O_U], o[O_U + 1]
        o[O_CLOSED] = 1.0
    else:
        return NEEDS_QP
    o[O_U], o[O_U + 1] = u0, u1
    # --- done: u* = u_smc or the closed form. The rows binding at it and the slacks (control.qp _solved), then the
    # record (control.step _write)
    for i in range(active.shape[0]):
        active[i] = False
    n_active = 0
    for j in range(k):
        if sel[j, 1] * u0 + sel[j, 2] * u1 - sel[j, 3] <= act_tol:
            active[int(sel[j, 0])] = True
    slack_max = 0.0
    for j in range(ns):
        a0, a1, b = soft_out[j, 0], soft_out[j, 1], soft_out[j, 2]
        sj = max(slack[j], 0.0, b - a0 * u0 - a1 * u1) if o[O_CLOSED] != 0.0 else 0.0
        slack[j] = sj
        if sj > slack_max:
            slack_max = sj
        if a0 * u0 + a1 * u1 + sj - b <= act_tol * soft_out[j, 4]:
            active[n + j] = True
    for i in range(active.shape[0]):
        if active[i]:
            n_active += 1
    o[O_NACTIVE] = n_active
    correction = math.hypot(u0 - un0, u1 - un1)
    rp0, rp1, rv0, rv1 = ref_p[0], ref_p[1], ref_v[0], ref_v[1]
    if floored:  # the SMC saw a floored speed: the state's own velocity
        vx, vy = _velocity(kind, x, kappa)
    else:  # upsilon = p_ref_dot - e2
        vx, vy = rv0 - e20, rv1 - e21
    tau = dyn[4]
    any_on = False
    for i in range(n):
        if on[i]:
            any_on = True
    r = record
    r[0], r[1], r[2], r[3], r[4] = dyn[0], rp0 - e10, rp1 - e11, vx, vy
    r[5], r[6], r[7], r[8] = rp0, rp1, rv0, rv1
    r[9], r[10], r[11], r[12], r[13], r[14] = e10, e11, e20, e21, S0, S1
    r[15], r[16], r[17], r[18] = un0, un1, u0, u1
    r[19], r[20], r[21], r[22], r[23], r[24], r[25] = 1.0, 0.0, min_h, n_active, 0.0, correction, slack_max
    r[26] = 1.0 if (any_on or correction > prm[P_CORR_TOL]) else 0.0  # barrier_active
    r[27], r[28], r[29], r[30], r[31] = lam, prm[P_RR], dyn[1], dyn[2], dyn[3]
    r[34] = tau
    r[35] = dyn[5] if math.isfinite(tau) else math.nan
    r[36], r[37] = dyn[6], math.inf
    s_0 = 38
    for i in range(n_state):
        r[s_0 + i] = x[i]
    o0 = s_0 + n_state
    for i in range(m_rows):
        if i < n:
            r[o0 + 3 * i] = rows_out[i, 0]
            r[o0 + 3 * i + 1] = 1.0 if on[i] else 0.0
            r[o0 + 3 * i + 2] = 1.0 if rec[i] else 0.0
        else:
            r[o0 + 3 * i] = math.nan
            r[o0 + 3 * i + 1] = 0.0
            r[o0 + 3 * i + 2] = 0.0
    return DONE


@kernel
def _closed_form(prm: Array, sel: Array, k: int, soft_out: Array, ns: int, guess_w: NDArray[np.int64],
                 guess_p: NDArray[np.int64], un0: float, un1: float, lo0: float, lo1: float, hi0: float, hi1: float,
                 slack: Array, o: Array) -> bool:
    """control.qp ``FilterQP._closed_form`` (its doc: the optimum of Eq. ``eq:main_qp_tv`` with the slacks eliminated,
    for the guessed active set, certified by the KKT conditions): u* into o[O_U:O_U + 2], the slacks' values at it
    into slack; False when the guess does not certify (then ProxSuite decides)."""
    nw = guess_w.shape[0]
    if nw > 2:
        return False
    rho, tight, kkt = prm[P_RHO], prm[P_TIGHT], prm[P_KKT]
    m00 = m11 = 1.0
    m01 = 0.0
    q0, q1 = un0, un1
    for jj in range(guess_p.shape[0]):
        j = guess_p[jj]
        if j >= ns:
            return False
        a0, a1, b = soft_out[j, 0], soft_out[j, 1], soft_out[j, 2]
        m00 += rho * a0 * a0
        m01 += rho * a0 * a1
        m11 += rho * a1 * a1
        q0 += rho * b * a0
        q1 += rho * b * a1
    cons = np.empty((2, 3))
    for w in range(nw):
        key = guess_w[w]
        if key >= 0:
            found = False
            for j in range(k):
                if int(sel[j, 0]) == key:
                    cons[w, 0], cons[w, 1], cons[w, 2] = sel[j, 1], sel[j, 2], sel[j, 3] + tight
                    found = True
                    break
            if not found:
                return False  # that row is off now
        elif key == -1:
            cons[w, 0], cons[w, 1], cons[w, 2] = 1.0, 0.0, lo0
        elif key == -2:
            cons[w, 0], cons[w, 1], cons[w, 2] = -1.0, 0.0, -hi0
        elif key == -3:
            cons[w, 0], cons[w, 1], cons[w, 2] = 0.0, 1.0, lo1
        else:
            cons[w, 0], cons[w, 1], cons[w, 2] = 0.0, -1.0, -hi1
    det = m00 * m11 - m01 * m01
    i00, i01, i11 = m11 / det, -m01 / det, m00 / det
    w0, w1 = i00 * q0 + i01 * q1, i01 * q0 + i11 * q1  # M^-1 q: the optimum without constraints
    if nw == 0:
        u0, u1 = w0, w1
    elif nw == 1:
        c0, c1, L = cons[0, 0], cons[0, 1], cons[0, 2]
        v0, v1 = i00 * c0 + i01 * c1, i01 * c0 + i11 * c1  # M^-1 c
        den = c0 * v0 + c1 * v1
        if not den > 1e-12:
            return False
        lam = (L - c0 * w0 - c1 * w1) / den
        if lam < -kkt:
            return False
        u0, u1 = w0 + lam * v0, w1 + lam * v1
    else:
        c0, c1, L0 = cons[0, 0], cons[0, 1], cons[0, 2]
        d0, d1, L1 = cons[1, 0], cons[1, 1], cons[1, 2]
        det2 = c0 * d1 - c1 * d0
        if not abs(det2) > 1e-9:
            return False
        u0, u1 = (L0 * d1 - c1 * L1) / det2, (c0 * L1 - d0 * L0) / det2
        r0, r1 = m00 * u0 + m01 * u1 - q0, m01 * u0 + m11 * u1 - q1  # = lam0 c + lam1 d
        if (r0 * d1 - d0 * r1) / det2 < -kkt or (c0 * r1 - c1 * r0) / det2 < -kkt:
            return False
    if not (lo0 - kkt <= u0 <= hi0 + kkt and lo1 - kkt <= u1 <= hi1 + kkt):
        return False
    u0 = min(max(u0, lo0), hi0)
    u1 = min(max(u1, lo1), hi1)
    for j in range(k):
        if sel[j, 1] * u0 + sel[j, 2] * u1 - sel[j, 3] < tight - kkt:
            return False
    for j in range(ns):
        d = soft_out[j, 2] - soft_out[j, 0] * u0 - soft_out[j, 1] * u1
        in_p = False
        for jj in range(guess_p.shape[0]):
            if guess_p[jj] == j:
                in_p = True
        if (d < -kkt) if in_p else (d > kkt):
            return False
        slack[j] = max(d, 0.0)
    o[O_U], o[O_U + 1] = u0, u1
    return True
