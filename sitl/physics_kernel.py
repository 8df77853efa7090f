"""The emulator's physics sub-step, compiled, over a whole fleet at once (the arrays of `FleetArrays`).

One call of :func:`substep_rows` runs, for every listed vehicle, what one RK4 sub-step of
:class:`sitl.vehicle.SimVehicle` does: the matched disturbance at the sub-step's start, the autopilot
inner loops (`sitl.inner_loops`, the same formulas in the same operation order) turning the active
target into the held input W, one classic RK4 step of the true native model (``control.models``:
``DoubleIntegrator`` with the acceleration lags for the quadrotor, Eq. ``eqn: sys``; ``Ackermann``,
Eq. ``eqn: ackermann drive``; ``Unicycle``, Eq. ``eqn: converted unicycle model``; the arithmetic of
``sim.physics.rk4_step``), then ground contact / actuator stops, the landed-state machine and the
finite-difference acceleration.

Why compiled: in Python each vehicle cost ~20 us of interpreter work per 200 Hz step (input cascade,
per-vehicle calls around a vectorised RK4 whose numpy calls on (N, 10) arrays are mostly call
overhead), about half of the emulator's CPU for a fleet; the same arithmetic compiled is well under
a microsecond per vehicle. Settings of `control.jit.kernel`: no fastmath, IEEE results (numba's
``math.sin``/``cos``/``tan``/``atan``/``atan2`` and ``np.hypot`` give the same doubles as numpy's
ufuncs; CPython's ``math.hypot`` may differ in the last bit, so this module uses ``np.hypot``).

Layout (one row per vehicle; "None" target fields are NaN, every real value is validated finite):
``X`` the native state padded to 10 columns (quad ``[px, py, vx, vy, ax_act, ay_act, z, vz, az_act,
yaw]``, Ackermann ``[px, py, delta1, v, delta3]``, unicycle ``[px, py, theta, v]``); ``P`` parameters
(``P_*``); ``T`` the active target (``T_*``); ``S`` the dynamic scalars (``S_*``); ``D`` the
disturbance's frequencies, phases and current noise (``D_*``).
"""

from __future__ import annotations

import math

import numpy as np

from control.jit import kernel

G_MPS2 = 9.80665  # sitl.inner_loops.G_MPS2

# vehicle kinds, target kinds, landed states (codes in P / T / S)
KIND_QUAD, KIND_ACK, KIND_UNI = 0, 1, 2
TK_IDLE, TK_ACCEL, TK_VELOCITY, TK_BODY_VELOCITY, TK_POSITION, TK_HOLD, TK_TAKEOFF, TK_LAND = range(8)
LS_ON_GROUND, LS_TAKEOFF, LS_IN_AIR, LS_LANDING = range(4)

# parameter columns
(P_KIND, P_L_R, P_KAPPA, P_TRACK, P_V_MAX, P_A_MAX, P_YAW_RATE_MAX, P_A_LIM, P_VZ_UP, P_VZ_DOWN, P_AZ_MAX,
 P_TAKEOFF_CLIMB, P_LAND_DESCENT, P_STEER_MAX, P_STEER_RATE_MAX, P_WHEEL_MAX, P_ACCEL_TAU, P_AZ_TAU, P_SPEED_TAU,
 P_STEER_TAU, P_K_POS, P_K_VEL, P_K_Z, P_K_VZ, P_K_HEADING, P_POS_ACCEPT, P_D_BAR, P_NOISE_FRACTION,
 P_NOISE_PERIOD, P_SUBSTEP_S) = range(30)
NP = 30
# target columns
T_KIND, T_A, T_V, T_P, T_Z, T_AZ, T_YAW, T_YAW_RATE, T_CAPTURED = 0, 1, 3, 6, 9, 10, 11, 12, 13
NT = 14
# dynamic scalar columns
S_ARMED, S_LANDED, S_T, S_STEPS, S_YAW_RATE, S_A, S_V_OLD, S_V_PLANAR, S_INPUT, S_DIST = 0, 1, 2, 3, 4, 5, 8, 11, 14, 16
NS = 18
# disturbance columns: frequency (Hz), phase (rad), noise of the current period, per channel
D_FREQ, D_PHASE, D_NOISE = 0, 2, 4
ND = 6
NX = 10

# sitl.vehicle's thresholds
HOLD_CAPTURE_SPEED_MPS = 0.1
TAKEOFF_DONE_M = 0.05
BRAKED_SPEED_MPS = 0.02
AIRBORNE_M = 0.02


@kernel
def _wrap_pi(a: float) -> float:
    """links.frames.wrap_pi: to (-pi, pi]."""
    r = np.fmod(a + math.pi, 2.0 * math.pi)  # C fmod (exact), as math.fmod
    if r <= 0.0:
        r += 2.0 * math.pi
    return r - math.pi


@kernel
def _clip_norm_xy(x: float, y: float, max_norm: float) -> tuple[float, float]:
    n = np.hypot(x, y)
    if n > max_norm and max_norm > 0.0:
        k = max_norm / n
        return x * k, y * k
    if max_norm <= 0.0:
        return 0.0, 0.0
    return x, y


@kernel
def _altitude_to_vz(z_target: float, z: float, k: float, up: float, down: float) -> float:
    return min(up, max(-down, k * (z_target - z)))


@kernel
def _heading_to_yaw_rate(target: float, heading: float, k: float, rate_max: float) -> float:
    return min(rate_max, max(-rate_max, k * _wrap_pi(target - heading)))


@kernel
def _ack_yaw_rate(v: float, delta3: float, l_r: float, kappa: float) -> float:
    """control.models.Ackermann.yaw_rate."""
    return v / l_r * math.sin(math.atan(kappa * math.tan(delta3)))


@kernel
def _steer_for_yaw_rate(r: float, v: float, steer_max: float, l_r: float, kappa: float) -> float:
    """control.models.Ackermann.steer_for_yaw_rate."""
    if abs(v) < 1e-3:
        return 0.0
    s2_max = math.sin(math.atan(kappa * math.tan(steer_max)))
    s2 = max(-s2_max, min(s2_max, r * l_r / v))
    delta3 = math.atan(math.tan(math.asin(s2)) / kappa)
    return max(-steer_max, min(steer_max, delta3))


@kernel
def _dynamics(kind: int, x: np.ndarray, w: np.ndarray, p: np.ndarray, out: np.ndarray) -> None:
    """x_dot of one vehicle into ``out`` (the first nx entries)."""
    if kind == KIND_QUAD:
        tau_a, tau_z = p[P_ACCEL_TAU], p[P_AZ_TAU]
        out[0] = x[2]
        out[1] = x[3]
        out[2] = x[4] + w[2]
        out[3] = x[5] + w[3]
        out[4] = (w[0] - x[4]) / tau_a
        out[5] = (w[1] - x[5]) / tau_a
        out[6] = x[7]
        out[7] = x[8]
        out[8] = (w[4] - x[8]) / tau_z
        out[9] = w[5]
    elif kind == KIND_ACK:
        slip = math.atan(p[P_KAPPA] * math.tan(x[4]))
        psi, v = x[2] + slip, x[3]
        out[0] = v * math.cos(psi)
        out[1] = v * math.sin(psi)
        out[2] = v / p[P_L_R] * math.sin(slip)
        out[3] = w[0]
        out[4] = w[1]
    else:
        th, v = x[2], x[3]
        out[0] = v * math.cos(th)
        out[1] = v * math.sin(th)
        out[2] = w[1]
        out[3] = w[0]


@kernel
def _set_target_idle(t: np.ndarray) -> None:
    t[:] = np.nan
    t[T_KIND] = TK_IDLE
    t[T_CAPTURED] = 0.0


@kernel
def _quad_inputs(x: np.ndarray, p: np.ndarray, t: np.ndarray, s: np.ndarray, d0: float, d1: float,
                 w: np.ndarray) -> None:
    """W = [ax_cmd, ay_cmd, dx, dy, az_cmd, yaw_rate_cmd] from the active target (the cascade of
    sitl.inner_loops: position -> velocity -> acceleration, clipped in norm; the altitude loop)."""
    pos_x, pos_y, vel_x, vel_y, z, vz, yaw = x[0], x[1], x[2], x[3], x[6], x[7], x[9]
    a_lim = p[P_A_LIM]
    ax = 0.0
    ay = 0.0
    r_cmd = 0.0
    if s[S_ARMED] == 0.0:
        az_cmd = -G_MPS2  # no thrust
    else:
        has_vz = False
        vz_des = 0.0
        az_cmd = -G_MPS2  # idle: motors below hover thrust, the quad sits on the ground
        k = int(t[T_KIND])
        if k == TK_ACCEL:
            ax, ay = _clip_norm_xy(t[T_A], t[T_A + 1], a_lim)
            if not math.isnan(t[T_AZ]):
                az_cmd = max(-p[P_AZ_MAX], min(p[P_AZ_MAX], t[T_AZ]))
            else:
                vz_des = _altitude_to_vz(t[T_Z], z, p[P_K_Z], p[P_VZ_UP], p[P_VZ_DOWN])
                has_vz = True
        elif k == TK_VELOCITY or k == TK_BODY_VELOCITY:
            if k == TK_VELOCITY:
                vt0, vt1, vt2 = t[T_V], t[T_V + 1], t[T_V + 2]
            else:  # body FLU rotated by the current yaw
                c, sn = math.cos(yaw), math.sin(yaw)
                f, l_ = t[T_V], t[T_V + 1]
                vt0, vt1, vt2 = c * f - sn * l_, sn * f + c * l_, t[T_V + 2]
            vtx, vty = _clip_norm_xy(vt0, vt1, p[P_V_MAX])
            kv = p[P_K_VEL]
            ax, ay = _clip_norm_xy(kv * (vtx - vel_x), kv * (vty - vel_y), a_lim)
            vz_des = max(-p[P_VZ_DOWN], min(p[P_VZ_UP], vt2))
            has_vz = True
        elif k == TK_HOLD and t[T_CAPTURED] == 0.0:
            kv = p[P_K_VEL]
            ax, ay = _clip_norm_xy(kv * (0.0 - vel_x), kv * (0.0 - vel_y), a_lim)
            vz_des = _altitude_to_vz(t[T_Z], z, p[P_K_Z], p[P_VZ_UP], p[P_VZ_DOWN])
            has_vz = True
            if np.hypot(vel_x, vel_y) < HOLD_CAPTURE_SPEED_MPS:  # braked: hold the point reached
                t[T_CAPTURED] = 1.0
                t[T_P] = pos_x
                t[T_P + 1] = pos_y
                t[T_P + 2] = t[T_Z]
        elif k == TK_POSITION or k == TK_HOLD or k == TK_TAKEOFF or k == TK_LAND:
            kp, kv = p[P_K_POS], p[P_K_VEL]
            vdx, vdy = _clip_norm_xy(kp * (t[T_P] - pos_x), kp * (t[T_P + 1] - pos_y), p[P_V_MAX])
            ax, ay = _clip_norm_xy(kv * (vdx - vel_x), kv * (vdy - vel_y), a_lim)
            if k == TK_LAND:
                vz_des = -p[P_LAND_DESCENT]
            else:
                up = p[P_TAKEOFF_CLIMB] if k == TK_TAKEOFF else p[P_VZ_UP]
                vz_des = _altitude_to_vz(t[T_P + 2], z, p[P_K_Z], up, p[P_VZ_DOWN])
            has_vz = True
        if has_vz:
            az_cmd = min(p[P_AZ_MAX], max(-p[P_AZ_MAX], p[P_K_VZ] * (vz_des - vz)))
        if not math.isnan(t[T_YAW]):
            r_cmd = _heading_to_yaw_rate(t[T_YAW], yaw, p[P_K_HEADING], p[P_YAW_RATE_MAX])
        elif not math.isnan(t[T_YAW_RATE]):
            r_cmd = max(-p[P_YAW_RATE_MAX], min(p[P_YAW_RATE_MAX], t[T_YAW_RATE]))
    if z <= 0.0 and vz <= 0.0:
        # on the ground: no horizontal motion, no yawing, lift-off only with thrust above weight
        s[S_INPUT] = 0.0
        s[S_INPUT + 1] = 0.0
        s[S_YAW_RATE] = 0.0
        w[0] = 0.0
        w[1] = 0.0
        w[2] = 0.0
        w[3] = 0.0
        w[4] = az_cmd
        w[5] = 0.0
        return
    s[S_INPUT] = ax
    s[S_INPUT + 1] = ay
    s[S_YAW_RATE] = r_cmd
    w[0] = ax
    w[1] = ay
    w[2] = d0
    w[3] = d1
    w[4] = az_cmd
    w[5] = r_cmd


@kernel
def _rover_inputs(kind: int, x: np.ndarray, p: np.ndarray, t: np.ndarray, s: np.ndarray, d0: float, d1: float,
                  h: float, w: np.ndarray) -> None:
    """Total input w = sat(u + d) of the native rover model from the active target."""
    heading, v = x[2], x[3]
    v_des = 0.0
    r_des = 0.0
    u1 = 0.0
    has_u1 = False  # set directly by an acceleration target (no speed loop)
    armed = s[S_ARMED] != 0.0
    rmax = p[P_YAW_RATE_MAX]
    if armed:
        k = int(t[T_KIND])
        if k == TK_VELOCITY:
            v_des = np.hypot(t[T_V], t[T_V + 1])
            if not math.isnan(t[T_YAW_RATE]):
                r_des = t[T_YAW_RATE]
            elif not math.isnan(t[T_YAW]):
                r_des = _heading_to_yaw_rate(t[T_YAW], heading, p[P_K_HEADING], rmax)
            elif v_des > 1e-3:
                r_des = _heading_to_yaw_rate(math.atan2(t[T_V + 1], t[T_V]), heading, p[P_K_HEADING], rmax)
        elif k == TK_BODY_VELOCITY:
            v_des = t[T_V]
            r_des = 0.0 if math.isnan(t[T_YAW_RATE]) else t[T_YAW_RATE]
        elif k == TK_POSITION:
            ex, ey = t[T_P] - x[0], t[T_P + 1] - x[1]
            dist = np.hypot(ex, ey)
            if dist > p[P_POS_ACCEPT]:
                v_des = min(p[P_V_MAX], p[P_K_POS] * dist)
                r_des = _heading_to_yaw_rate(math.atan2(ey, ex), heading, p[P_K_HEADING], rmax)
        elif k == TK_ACCEL:
            c, sn = math.cos(heading), math.sin(heading)
            a0, a1 = t[T_A], t[T_A + 1]
            u1 = c * a0 + sn * a1
            has_u1 = True
            a_lat = -sn * a0 + c * a1
            r_des = a_lat / v if abs(v) > 0.1 else 0.0
        # idle / hold: stop, wheels straight
    v_des = max(-p[P_V_MAX], min(p[P_V_MAX], v_des))
    r_des = max(-rmax, min(rmax, r_des))
    if not has_u1 and v_des == 0.0 and abs(v) < BRAKED_SPEED_MPS:
        # stopped and told to stay stopped: the brakes / static friction hold the rover against d
        d0 = 0.0
        d1 = 0.0
        s[S_DIST] = 0.0
        s[S_DIST + 1] = 0.0
    track, wmax, amax = p[P_TRACK], p[P_WHEEL_MAX], p[P_A_MAX]
    if kind == KIND_UNI:  # both wheels within the limit, curvature kept (sitl.inner_loops.diffdrive_wheel_limit)
        peak = abs(v_des) + abs(r_des) * (0.5 * track)
        if not (peak <= wmax or peak == 0.0):
            kw = wmax / peak
            v_des, r_des = v_des * kw, r_des * kw
    if not has_u1:
        u1 = min(amax, max(-amax, (v_des - v) / p[P_SPEED_TAU]))
    u1 = max(-amax, min(amax, u1))
    if kind == KIND_ACK:
        delta3 = x[4]
        smax, srate = p[P_STEER_MAX], p[P_STEER_RATE_MAX]
        # steer for the speed we are about to have when (nearly) stopped: a car can steer standing
        v_steer = v if abs(v) > 0.1 or abs(v_des) < 0.1 else v_des
        target = _steer_for_yaw_rate(r_des, v_steer, smax, p[P_L_R], p[P_KAPPA])
        if not armed:
            target = delta3  # servo unpowered: steering stays where it is
        u2 = min(srate, max(-srate, (target - delta3) / p[P_STEER_TAU]))
        w2 = max(-srate, min(srate, u2 + d1))
        if (delta3 >= smax and w2 > 0) or (delta3 <= -smax and w2 < 0):
            w2 = 0.0  # against the mechanical stop
        s[S_YAW_RATE] = _ack_yaw_rate(v, delta3, p[P_L_R], p[P_KAPPA])
        w1 = u1 + d0
    else:
        # wheels saturate the total motion: the speed at the end of the sub-step must stay within the
        # wheel limit, and the turn rate within what is left
        u2 = r_des
        v_end = max(-wmax, min(wmax, v + (u1 + d0) * h))
        w1 = (v_end - v) / h
        lim = max(0.0, (wmax - max(abs(v), abs(v_end))) / (0.5 * track))
        w2 = max(-lim, min(lim, u2 + d1))
        s[S_YAW_RATE] = w2
    s[S_INPUT] = u1
    s[S_INPUT + 1] = u2
    w[0] = w1
    w[1] = w2


@kernel
def _quad_ground_and_state(x: np.ndarray, t: np.ndarray, s: np.ndarray) -> None:
    """Ground contact (z >= 0, no sinking, no sliding) and the landed-state machine."""
    x[9] = _wrap_pi(x[9])
    landed = int(s[S_LANDED])
    if x[6] <= 0.0:
        # the ground pushes back: no sinking, no net downward acceleration while standing
        x[6] = 0.0
        x[7] = max(0.0, x[7])
        x[8] = max(0.0, x[8])
        if x[7] <= 0.0:
            x[2] = 0.0  # friction: a quad standing on the ground does not slide
            x[3] = 0.0
            x[4] = 0.0
            x[5] = 0.0
        if landed == LS_IN_AIR or landed == LS_LANDING:
            s[S_LANDED] = LS_ON_GROUND
            if int(t[T_KIND]) == TK_LAND or s[S_ARMED] == 0.0:
                _set_target_idle(t)
    elif x[6] > AIRBORNE_M and (landed == LS_ON_GROUND or (landed == LS_TAKEOFF and int(t[T_KIND]) != TK_TAKEOFF)):
        # a takeoff interrupted by another target: airborne is airborne, as PX4's land detector sees it
        s[S_LANDED] = LS_IN_AIR
    if int(t[T_KIND]) == TK_TAKEOFF and not math.isnan(t[T_P + 2]) and x[6] >= t[T_P + 2] - TAKEOFF_DONE_M:
        s[S_LANDED] = LS_IN_AIR
        # the takeoff becomes a position target at the same point and yaw
        yaw = t[T_YAW]
        p0, p1, p2 = t[T_P], t[T_P + 1], t[T_P + 2]
        _set_target_idle(t)
        t[T_KIND] = TK_POSITION
        t[T_P] = p0
        t[T_P + 1] = p1
        t[T_P + 2] = p2
        t[T_YAW] = yaw


@kernel
def _rover_limits(kind: int, x: np.ndarray, p: np.ndarray, s: np.ndarray) -> None:
    x[2] = _wrap_pi(x[2])
    speed = x[3]
    if kind == KIND_ACK:
        steer = max(-p[P_STEER_MAX], min(p[P_STEER_MAX], x[4]))
        x[4] = steer
        s[S_YAW_RATE] = _ack_yaw_rate(speed, steer, p[P_L_R], p[P_KAPPA])
    else:  # the wheels cannot exceed their top speed whatever the disturbance
        lim = p[P_WHEEL_MAX]
        speed = max(-lim, min(lim, speed))
        x[3] = speed
    if s[S_ARMED] == 0.0 and abs(speed) < 1e-3:
        x[3] = 0.0


@kernel
def substep_rows(X: np.ndarray, P: np.ndarray, T: np.ndarray, S: np.ndarray, D: np.ndarray,
                 rows: np.ndarray, h: float) -> None:
    """One physics sub-step of length h for each vehicle in ``rows`` (see the module docstring)."""
    w = np.zeros(6)
    k1 = np.zeros(NX)
    k2 = np.zeros(NX)
    k3 = np.zeros(NX)
    k4 = np.zeros(NX)
    xs = np.zeros(NX)
    h2 = 0.5 * h
    h6 = h / 6.0
    for r in rows:
        x, p, t, s, dd = X[r], P[r], T[r], S[r], D[r]
        kind = int(p[P_KIND])
        nx = 10 if kind == KIND_QUAD else (5 if kind == KIND_ACK else 4)
        # matched disturbance d(t) at the sub-step's start (sim.physics.MatchedDisturbance, noise given)
        tt = s[S_T]
        d_bar = p[P_D_BAR]
        if d_bar == 0.0:
            d0 = 0.0
            d1 = 0.0
        else:
            nf = p[P_NOISE_FRACTION]
            a = 1.0 - nf
            raw0 = a * math.sin(2.0 * np.pi * dd[D_FREQ] * tt + dd[D_PHASE]) + nf * dd[D_NOISE]
            raw1 = a * math.sin(2.0 * np.pi * dd[D_FREQ + 1] * tt + dd[D_PHASE + 1]) + nf * dd[D_NOISE + 1]
            d0 = d_bar * min(max(raw0, -1.0), 1.0)
            d1 = d_bar * min(max(raw1, -1.0), 1.0)
        s[S_DIST] = d0
        s[S_DIST + 1] = d1
        # inputs held over the sub-step; the velocity before
        if kind == KIND_QUAD:
            s[S_V_OLD] = x[2]
            s[S_V_OLD + 1] = x[3]
            s[S_V_OLD + 2] = x[7]
            _quad_inputs(x, p, t, s, d0, d1, w)
        else:
            s[S_V_OLD] = s[S_V_PLANAR]
            s[S_V_OLD + 1] = s[S_V_PLANAR + 1]
            s[S_V_OLD + 2] = s[S_V_PLANAR + 2]
            _rover_inputs(kind, x, p, t, s, d0, d1, h, w)
        # classic RK4 (sim.physics.rk4_step's operation order)
        _dynamics(kind, x, w, p, k1)
        for i in range(nx):
            xs[i] = x[i] + h2 * k1[i]
        _dynamics(kind, xs, w, p, k2)
        for i in range(nx):
            xs[i] = x[i] + h2 * k2[i]
        _dynamics(kind, xs, w, p, k3)
        for i in range(nx):
            xs[i] = x[i] + h * k3[i]
        _dynamics(kind, xs, w, p, k4)
        for i in range(nx):
            x[i] = x[i] + h6 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        # ground contact / actuator stops, then the velocity after and a = (v_new - v_old) / h
        if kind == KIND_QUAD:
            _quad_ground_and_state(x, t, s)
            v0, v1, v2 = x[2], x[3], x[7]
        else:
            _rover_limits(kind, x, p, s)
            if kind == KIND_ACK:
                psi = x[2] + math.atan(p[P_KAPPA] * math.tan(x[4]))
            else:
                psi = x[2]
            v0, v1, v2 = x[3] * math.cos(psi), x[3] * math.sin(psi), 0.0
            s[S_V_PLANAR] = v0
            s[S_V_PLANAR + 1] = v1
            s[S_V_PLANAR + 2] = v2
        s[S_A] = (v0 - s[S_V_OLD]) / h
        s[S_A + 1] = (v1 - s[S_V_OLD + 1]) / h
        s[S_A + 2] = (v2 - s[S_V_OLD + 2]) / h
        s[S_T] = tt + h
        s[S_STEPS] += 1.0


@kernel
def poses_rows(X: np.ndarray, P: np.ndarray, rows: np.ndarray, out: np.ndarray) -> None:
    """Truth pose [x, y, z, roll, pitch, yaw] (ENU, FLU) of each row into ``out`` (len(rows), 6): what
    ``SimVehicle.p_enu_m``, ``roll_pitch_rad`` (``sitl.inner_loops.tilt_from_accel`` of the achieved
    acceleration, zero on the ground) and ``yaw_enu_rad`` read, for a fleet in one call."""
    for i in range(rows.size):
        x = X[rows[i]]
        if int(P[rows[i], P_KIND]) == KIND_QUAD:
            yaw = x[9]
            out[i, 0], out[i, 1], out[i, 2], out[i, 5] = x[0], x[1], x[6], yaw
            if x[6] <= 0.0 and x[7] <= 0.0:
                out[i, 3] = 0.0
                out[i, 4] = 0.0
            else:
                c, s = math.cos(yaw), math.sin(yaw)
                a_fwd = c * x[4] + s * x[5]
                a_left = -s * x[4] + c * x[5]
                out[i, 4] = math.atan2(a_fwd, G_MPS2)
                out[i, 3] = math.atan2(-a_left, np.hypot(a_fwd, G_MPS2))
        else:
            out[i, 0], out[i, 1], out[i, 2], out[i, 5] = x[0], x[1], 0.0, x[2]
            out[i, 3] = 0.0
            out[i, 4] = 0.0


def compile_kernels() -> None:
    """Compile (first process on a machine, a few seconds of CPU) or load from the cache (later) the
    kernels above, on a dummy row: for a process that must not pay it inside its physics loop (the
    emulator before its first step, a test session before its timed tests)."""
    X, P, T, S, D = (np.zeros((1, n)) for n in (NX, NP, NT, NS, ND))
    T[0, :] = np.nan
    T[0, T_KIND] = TK_IDLE
    P[0, P_L_R], P[0, P_KAPPA], P[0, P_TRACK] = 0.15875, 0.48, 0.16
    for col in (P_ACCEL_TAU, P_AZ_TAU, P_SPEED_TAU, P_STEER_TAU, P_NOISE_PERIOD):
        P[0, col] = 0.1
    rows = np.zeros(1, dtype=np.int64)
    for kind in (KIND_QUAD, KIND_ACK, KIND_UNI):
        P[0, P_KIND] = kind
        substep_rows(X, P, T, S, D, rows, 0.005)
        poses_rows(X, P, rows, np.empty((1, 6)))
