"""The metrics of a run (``metrics.json``), shared by `coneguard simulate` and the mission app.

Keys (issue 2), all per vehicle:

- ``rmse_m``, ``max_error_m``: tracking error ||p_ref - p|| after the reaching phase (from ``reach_time_s``
  on), over the control ticks where no barrier row is active (no obstacle row switched on and the filter
  left u_smc unchanged, ``barrier_active`` = 0). null if there is no such tick.
- ``rmse_all_m``: the same error over every tick.
- ``reach_time_s``: first time ||S||_inf <= lambda (the boundary layer of sat(S / lambda)); null if never.
- ``min_clearance_m``: min over time and obstacles of centre distance minus combined radius; null without
  obstacles.
- ``min_h``: min over time and obstacles of the filter's C3BF value (finite values; a robot inside a disk
  has h = -inf and shows up in ``collisions``); null without obstacles.
- ``collisions``: ticks whose clearance is < 0.
- ``qp_fallbacks``: ticks where the filter returned its fallback.
- ``slack_active_steps``: ticks where a soft-barrier slack was > 0 (above 1e-6).
- ``qp_iterations_max``: largest ProxSuite iteration count of a tick.
- ``steps``: number of control ticks.

Every value is a plain JSON number, integer or null (no NaN/inf).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike

METRIC_KEYS = ("rmse_m", "max_error_m", "rmse_all_m", "reach_time_s", "min_clearance_m", "min_h", "collisions",
               "qp_fallbacks", "slack_active_steps", "qp_iterations_max", "steps")


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def compute_metrics(*, t_s: ArrayLike, e1: ArrayLike, S: ArrayLike, lambda_: float, barrier_active: ArrayLike,
                    clearance: ArrayLike | None = None, h: ArrayLike | None = None,
                    fallback: ArrayLike | None = None, slack_active: ArrayLike | None = None,
                    iterations: ArrayLike | None = None) -> dict[str, Any]:
    """metrics.json from per-tick arrays: t (T,), e1 and S (T, 2), barrier_active (T,), clearance and h (T, M)
    (NaN = obstacle absent), fallback / slack_active (T,) bool, iterations (T,) int."""
    t = np.asarray(t_s, float).reshape(-1)
    T = t.size
    e1 = np.asarray(e1, float).reshape(T, 2)
    S = np.asarray(S, float).reshape(T, 2)
    barrier = np.asarray(barrier_active, bool).reshape(T)
    err = np.linalg.norm(e1, axis=1)
    reached = np.flatnonzero(np.max(np.abs(S), axis=1) <= lambda_)
    reach_k = int(reached[0]) if reached.size else None
    if reach_k is not None:
        sel = (np.arange(T) >= reach_k) & ~barrier & np.isfinite(err)
    else:
        sel = np.zeros(T, bool)
    out: dict[str, Any] = {
        "rmse_m": _num(float(np.sqrt(np.mean(err[sel] ** 2)))) if sel.any() else None,
        "max_error_m": _num(float(err[sel].max())) if sel.any() else None,
        "rmse_all_m": _num(float(np.sqrt(np.nanmean(err ** 2)))) if T else None,
        "reach_time_s": float(t[reach_k] - t[0]) if reach_k is not None else None,
        "min_clearance_m": None,
        "min_h": None,
        "collisions": 0,
    }
    if clearance is not None:
        c = np.asarray(clearance, float).reshape(T, -1)
        if c.size and np.isfinite(c).any():
            cmin = np.where(np.isnan(c), np.inf, c).min(axis=1)
            out["min_clearance_m"] = _num(float(cmin.min()))
            out["collisions"] = int(np.count_nonzero(cmin < 0.0))
    if h is not None:
        hv = np.asarray(h, float).reshape(T, -1)
        finite = hv[np.isfinite(hv)]
        out["min_h"] = float(finite.min()) if finite.size else None
    out["qp_fallbacks"] = int(np.count_nonzero(np.asarray(fallback, bool))) if fallback is not None else 0
    out["slack_active_steps"] = int(np.count_nonzero(np.asarray(slack_active, bool))) if slack_active is not None else 0
    it = np.asarray(iterations, np.int64) if iterations is not None else np.zeros(0, np.int64)
    out["qp_iterations_max"] = int(it.max()) if it.size else 0
    out["steps"] = int(T)
    return {k: out[k] for k in METRIC_KEYS}


def read_log(path: str | Path) -> dict[str, np.ndarray]:
    """A log.csv as columns: numeric columns as float arrays, the others (``status``) as str arrays."""
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        rows = [r for r in reader if r]
    cols: dict[str, np.ndarray] = {}
    for i, name in enumerate(header):
        raw = [r[i] if i < len(r) else "" for r in rows]
        try:
            cols[name] = np.array([float(v) if v != "" else np.nan for v in raw], float)
        except ValueError:
            cols[name] = np.array(raw, dtype=str)
    return cols


def obstacle_names(columns: Sequence[str]) -> list[str]:
    """Obstacle names present in a log (from its ``clearance_<name>_m`` columns), in column order."""
    return [c[len("clearance_"):-len("_m")] for c in columns if c.startswith("clearance_") and c.endswith("_m")
            and c != "clearance_m"]


def metrics_from_log(path: str | Path) -> dict[str, Any]:
    """metrics.json recomputed from a log.csv in the vehicle log schema (mission.flightlog.vehicle_layout:
    t_s, e1_x_m, e1_y_m, S_x, S_y, lambda, barrier_active, clearance_<obs>_m, h_<obs>, fallback, slack_max,
    qp_iterations)."""
    return metrics_from_columns(read_log(path))


def metrics_from_columns(c: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """The same from a log already read (column name -> array)."""
    names = obstacle_names(list(c.keys()))
    T = c["t_s"].size
    clearance = np.stack([c[f"clearance_{n}_m"] for n in names], -1) if names else np.zeros((T, 0))
    h = np.stack([c[f"h_{n}"] for n in names], -1) if names else np.zeros((T, 0))
    lam = float(c["lambda"][0]) if T else 1.0
    return compute_metrics(
        t_s=c["t_s"], e1=np.stack([c["e1_x_m"], c["e1_y_m"]], -1), S=np.stack([c["S_x"], c["S_y"]], -1),
        lambda_=lam, barrier_active=c["barrier_active"] > 0.5, clearance=clearance if names else None,
        h=h if names else None, fallback=c["fallback"] > 0.5, slack_active=c["slack_max"] > 1e-6,
        iterations=np.nan_to_num(c["qp_iterations"]).astype(np.int64))
