"""Hard state limits of the rovers as a state-dependent input box, one control period at a time.

The paper enforces v >= v_min, v <= v_max and |delta3| <= delta3_max only as SOFT barriers (Eq.
``eq:constraint_generic``, slack penalized by rho). A hard C3BF row can then buy feasibility with slack: in
the Monte Carlo (tests/test_monte_carlo.py) the Ackermann car braked through v = 0 and reversed to
-1.5 m/s with |delta3| ~ pi/2, where h_v is singular (Assumption ``ass:hv_regular``, Lemma 3.1 needs
v >= v_min > 0 and |delta3| <= delta3_max < pi/2) and the hidden steering dynamic is unstable. None of that
is possible for the real car: the servo stops at delta3_max, and Assumption ``ass:forward_motion`` rules
out reversing. These limits are therefore enforced as hard bounds on u, per tick:

With the input held over the control period T (zero-order hold) and the matched disturbance
|d_i| <= d_bar (Eq. ``eqn: ackermann drive``: v_dot = u1 + d1, delta3_dot = u2 + d2; the unicycle has
v_dot = u1 + d1 too), the state after the tick satisfies v(t + T) >= v + T (u1 - d_bar), so

    u1 >= (v_min - v) / T + d_bar          keeps v >= v_min (and v - v_min >= 0 along the whole tick,
                                            it is linear in time: a discrete-time CBF with alpha = 1/T),
    u1 <= (v_max - v) / T - d_bar          keeps v <= v_max,
    u2 in [(-delta3_max - delta3) / T + d_bar, (delta3_max - delta3) / T - d_bar]   (Ackermann),

each intersected with the actuator box. If the state is already outside a limit (a start below v_min,
noise), the bound asks for the largest correction the actuator box allows. The soft barriers stay in the
QP (they shape how the limits are approached); the box makes the limits themselves inviolable.
"""

from __future__ import annotations

import math

from control.limits import VehicleLimits


def state_input_box(kind: str, limits: VehicleLimits, box: tuple[float, float, float, float], v: float,
                    delta3: float, period_s: float, d_bar: float) -> tuple[float, float, float, float]:
    """(lo0, lo1, hi0, hi1): the actuator box (lo0, lo1, hi0, hi1) intersected with the per-tick state-limit
    bounds of the module docstring (rovers; the quadrotor's box is returned unchanged). Never empty: where
    a state bound leaves the actuator box, the bound is clamped to the nearest face."""
    lo0, lo1, hi0, hi1 = box
    if kind == "quadrotor":
        return box
    inv = 1.0 / period_s
    if math.isfinite(limits.v_min_mps):
        lo0 = min(max(lo0, (limits.v_min_mps - v) * inv + d_bar), hi0)
    if math.isfinite(limits.v_max_mps):
        hi0 = max(min(hi0, (limits.v_max_mps - v) * inv - d_bar), lo0)
    if kind == "ackermann" and math.isfinite(limits.steer_max_rad):
        sm = limits.steer_max_rad
        lo1 = min(max(lo1, (-sm - delta3) * inv + d_bar), hi1)
        hi1 = max(min(hi1, (sm - delta3) * inv - d_bar), lo1)
    return lo0, lo1, hi0, hi1
