"""Is a reference trajectory feasible for a vehicle's limits, and which uniform time scale makes it so?

Used by `coneguard check` before anything runs. The reference is sampled densely over its period (or a
horizon) and, for each limit, the worst value is compared with the limit. Under uniform time scaling
t -> t / T (control.reference.TimeScaled) speed, heading rate and steering rate scale by 1/T and
accelerations by 1/T^2, while the path, its curvature and the steering angle it needs do not change, so
each limit gives a bound on T:

    v_max:          T >= v_peak / v_max                 (lower bound)
    v_min:          T <= v_low / v_min                  (UPPER bound: slowing down violates the floor)
    accel:          T >= sqrt(a_peak / a_max)           (rovers: tangential a = v.a / |v|, the input u1;
                                                         quadrotor: per-axis |a_x|, |a_y|, the box on u)
    turn rate:      T >= rate_peak / yaw_rate_max       (diff drive: u2 = theta_dot = (v x a) / |v|^2)
    steering angle: invariant                           (Ackermann: see below)
    steering rate:  T >= steer_rate_peak / steer_rate_max

Ackermann steering needed by a path of curvature kappa (kinematic bicycle, Eq. ``eqn: ackermann drive``):
the course psi = delta1 + delta2 obeys psi_dot = delta1_dot + delta2_dot = v sin(delta2) / l_r + delta2_dot;
in steady steering (delta2_dot = 0) the path curvature is kappa = psi_dot / v = sin(delta2) / l_r, so
delta2 = asin(kappa l_r) (impossible if |kappa| l_r > 1) and delta3 = atan(tan(delta2) / k), k = l_r / (l_r + l_f).
This quasi-static value is the equilibrium of the hidden steering dynamic (stable for v > 0), the limit of
the exact requirement as the reference is slowed down; the steering rate is its time derivative.

Assumption ``ass:forward_motion`` is why v_min matters for the rovers (h_v is singular at v = 0). The
quadrotor has no v_min and no turn-rate limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from control.limits import VehicleLimits
from control.models import Ackermann
from control.reference import Reference

Bound = Literal["lower", "upper", "invariant"]

DEFAULT_HORIZON_S = 120.0  # for aperiodic references when no horizon is given


@dataclass(frozen=True)
class LimitCheck:
    """One limit: the worst sampled value against the limit, ok at the given timing, and the time-scale bound.

    ``bound`` = "lower": every T >= ``scale`` satisfies it; "upper": every T <= ``scale``; "invariant": time
    scaling does not change it (``scale`` None). ``t_worst_s`` is when the worst value occurs.
    """

    name: str
    unit: str
    limit: float
    worst: float
    t_worst_s: float
    ok: bool
    bound: Bound
    scale: float | None

    def describe_scale(self) -> str:
        if self.bound == "invariant":
            return "unchanged by time scaling" + ("" if self.ok else ": no time scale helps")
        if self.scale is None:
            return "no time scale satisfies it"
        if self.bound == "lower" and self.worst <= 1e-9 * max(self.limit, 1e-300):
            return "any time_scale"  # the quantity is (numerically) zero along this reference
        op = ">=" if self.bound == "lower" else "<="
        return f"time_scale {op} {self.scale:.4g}"


@dataclass(frozen=True)
class FeasibilityReport:
    """Per-limit checks and the uniform time scales satisfying all of them.

    Scales are absolute: ``base_time_scale`` times the factor relative to the reference as given, so with
    the reference built from a config with time_scale = T0 they are directly the time_scale to write.
    ``scale_range`` = (lo, hi) of admissible scales (hi may be inf) or None when no scale satisfies all.
    """

    kind: str
    horizon_s: float
    samples: int
    base_time_scale: float
    checks: tuple[LimitCheck, ...]
    scale_range: tuple[float, float] | None
    notes: tuple[str, ...] = field(default=())

    @property
    def ok(self) -> bool:
        """Feasible as given (at the current timing)."""
        return all(c.ok for c in self.checks)

    @property
    def feasible_by_uniform_scaling(self) -> bool:
        return self.scale_range is not None

    @property
    def smallest_scale(self) -> float | None:
        """Smallest uniform time_scale that satisfies every limit (the fastest feasible timing), or None."""
        return None if self.scale_range is None else self.scale_range[0]

    def failed(self) -> tuple[LimitCheck, ...]:
        return tuple(c for c in self.checks if not c.ok)

    def __str__(self) -> str:
        lines = [f"reference feasibility ({self.kind}, {self.samples} samples over {self.horizon_s:.4g} s, "
                 f"time_scale {self.base_time_scale:.4g}):"]
        w = max(len(c.name) for c in self.checks) if self.checks else 0
        for c in self.checks:
            cmp = "<=" if c.bound != "upper" else ">="
            status = "ok  " if c.ok else "FAIL"
            lines.append(f"  {status} {c.name:<{w}}  worst {c.worst:.4g} {c.unit} (t = {c.t_worst_s:.3f} s) "
                         f"{cmp} limit {c.limit:.4g} {c.unit}; {c.describe_scale()}")
        if self.ok:
            lines.append("  feasible as given")
        elif self.scale_range is None:
            lines.append("  INFEASIBLE: no single uniform time scale satisfies all limits together"
                         + self._conflict())
            if any(c.bound == "invariant" and not c.ok for c in self.checks):
                lines.append("  (a limit that time scaling cannot change fails: no time parametrisation, uniform or not, helps)")
        else:
            lo, hi = self.scale_range
            hi_s = "inf" if math.isinf(hi) else f"{hi:.4g}"
            lines.append(f"  infeasible as given; feasible with time_scale in [{lo:.4g}, {hi_s}] "
                         f"(smallest: {lo:.4g})")
        lines.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(lines)

    def _conflict(self) -> str:
        parts = [f"{c.name}: {c.describe_scale()}" for c in self.checks
                 if (c.bound == "invariant" and not c.ok) or (c.bound != "invariant" and c.scale is None)]
        hi = min([c.scale for c in self.checks if c.bound == "upper" and c.scale is not None], default=math.inf)
        for c in self.checks:
            if c.bound == "lower" and c.scale is not None and c.scale > hi:
                parts.append(f"{c.name} needs time_scale >= {c.scale:.4g}")
        for c in self.checks:
            if c.bound == "upper" and c.scale is not None and any(
                    d.bound == "lower" and d.scale is not None and d.scale > c.scale for d in self.checks):
                parts.append(f"{c.name} needs time_scale <= {c.scale:.4g}")
        return (": " + "; ".join(parts)) if parts else ""


def _worst(values: np.ndarray, t: np.ndarray, mode: Literal["max", "min"]) -> tuple[float, float]:
    if np.any(np.isnan(values)):
        i = int(np.argmax(np.isnan(values)))
        return math.inf if mode == "max" else -math.inf, float(t[i])
    i = int(np.argmax(values) if mode == "max" else np.argmin(values))
    return float(values[i]), float(t[i])


def _metrics(ref: Reference, t: np.ndarray, kind: str, l_f_m: float, l_r_m: float) -> dict[str, np.ndarray]:
    """Per-sample quantities the limits apply to (see the module docstring)."""
    r = ref(t)
    v, a = r.v, r.a
    speed = np.linalg.norm(v, axis=1)
    safe = np.maximum(speed, 1e-12)
    cross = v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]
    out = {"speed": speed, "kappa": np.abs(cross) / safe**3}
    if kind == "quadrotor":
        out["accel"] = np.abs(a).max(axis=1)
    else:
        out["accel"] = np.abs(np.einsum("ij,ij->i", v, a)) / safe
        out["rate"] = np.abs(cross) / safe**2  # heading rate of the velocity
        if kind == "ackermann":
            delta3 = Ackermann(l_f_m=l_f_m, l_r_m=l_r_m).steer_for_curvature(cross / safe**3)
            out["steer"] = np.abs(delta3)
            out["steer_rate"] = np.abs(np.gradient(delta3, t)) if np.all(np.isfinite(delta3)) else np.full_like(t, np.nan)
    return out


def check_feasibility(ref: Reference, kind: str, limits: VehicleLimits, horizon_s: float | None = None,
                      dt_s: float | None = None, *, l_f_m: float = 0.17145, l_r_m: float = 0.15875,
                      base_time_scale: float = 1.0, max_samples: int = 200_000) -> FeasibilityReport:
    """Sample ``ref`` over ``horizon_s`` (default: its period, else 120 s) every ``dt_s`` (default: horizon /
    20000, at most 5 ms), refine each worst value on a 100x finer grid around it, and check it against
    ``limits`` for a vehicle ``kind``; see the module docstring.

    ``l_f_m``, ``l_r_m`` are the Ackermann geometry; ``base_time_scale`` only multiplies the reported scales.
    For the diff drive with v_min > 0 one more, timing-independent, check is made: the path curvature must
    stay below yaw_rate_max / v_min, or NO time parametrisation (uniform or not) can keep both the speed floor
    and the turn-rate limit.
    """
    if kind not in ("quadrotor", "ackermann", "diffdrive"):
        raise ValueError(f"unknown vehicle kind {kind!r}")
    H = float(horizon_s if horizon_s is not None else (ref.period_s or DEFAULT_HORIZON_S))
    if not (H > 0 and math.isfinite(H)):
        raise ValueError(f"horizon_s must be > 0, got {H}")
    dt = float(dt_s) if dt_s is not None else min(0.005, H / 20000.0)
    n = int(min(max_samples, math.ceil(H / dt) + 1))
    t = np.linspace(0.0, H, n)
    coarse = _metrics(ref, t, kind, l_f_m, l_r_m)
    step = t[1] - t[0]

    def worst(name: str, mode: Literal["max", "min"]) -> tuple[float, float]:
        val, tw = _worst(coarse[name], t, mode)
        if not math.isfinite(val):
            return val, tw
        tf = np.linspace(max(0.0, tw - step), min(H, tw + step), 201)
        fval, ftw = _worst(_metrics(ref, tf, kind, l_f_m, l_r_m)[name], tf, mode)
        better = (fval > val) if mode == "max" else (fval < val)
        return (fval, ftw) if better else (val, tw)

    T0 = float(base_time_scale)
    checks: list[LimitCheck] = []
    notes: list[str] = []

    def lower(label: str, name: str, unit: str, limit: float, power: float) -> None:
        w, tw = worst(name, "max")
        if not math.isfinite(w):
            scale = None
        elif limit <= 0:
            scale = None if w > 0 else T0
        else:
            scale = T0 * (w / limit) ** (1.0 / power)
        checks.append(LimitCheck(label, unit, limit, w, tw, bool(w <= limit * (1 + 1e-9)), "lower", scale))

    lower("speed v_max", "speed", "m/s", limits.v_max_mps, 1.0)
    if kind == "quadrotor":
        lower("acceleration |a_x|,|a_y|", "accel", "m/s^2", limits.accel_max_mps2, 2.0)
    else:
        if limits.v_min_mps > 0:
            w, tw = worst("speed", "min")
            scale = T0 * w / limits.v_min_mps if w > 0 else None
            checks.append(LimitCheck("speed v_min", "m/s", limits.v_min_mps, w, tw,
                                     bool(w >= limits.v_min_mps * (1 - 1e-9)), "upper", scale))
        else:
            notes.append("v_min_mps <= 0: the forward-motion floor (Assumption ass:forward_motion) is not checked; "
                         "h_v is singular at v = 0")
        lower("tangential accel (u1)", "accel", "m/s^2", limits.accel_max_mps2, 2.0)
        if kind == "diffdrive":
            lower("turn rate (u2)", "rate", "rad/s", limits.yaw_rate_max_radps, 1.0)
            if limits.v_min_mps > 0:
                w, tw = worst("kappa", "max")
                lim = limits.yaw_rate_max_radps / limits.v_min_mps
                checks.append(LimitCheck("curvature <= yaw_rate_max/v_min (any timing)", "1/m", lim, w, tw,
                                         bool(w <= lim * (1 + 1e-9)), "invariant", None))
        else:
            w, tw = worst("steer", "max")
            checks.append(LimitCheck("steering angle |delta3|", "rad", limits.steer_max_rad, w, tw,
                                     bool(w <= limits.steer_max_rad * (1 + 1e-9)), "invariant", None))
            if math.isfinite(w):
                lower("steering rate (u2)", "steer_rate", "rad/s", limits.steer_rate_max_radps, 1.0)
            else:
                notes.append(f"curvature {float(np.nanmax(coarse['kappa'])):.4g} 1/m exceeds 1/l_r = "
                             f"{1.0 / l_r_m:.4g} 1/m: no steering angle follows this path")
    lo = max([c.scale for c in checks if c.bound == "lower" and c.scale is not None], default=0.0)
    hi = min([c.scale for c in checks if c.bound == "upper" and c.scale is not None], default=math.inf)
    impossible = any((c.bound == "invariant" and not c.ok) or (c.bound != "invariant" and c.scale is None)
                     for c in checks)
    scale_range = None if impossible or lo > hi else (lo, hi)
    return FeasibilityReport(kind=kind, horizon_s=H, samples=n, base_time_scale=T0, checks=tuple(checks),
                             scale_range=scale_range, notes=tuple(notes))
