"""The metrics of a run (``metrics.json``), shared by `coneguard simulate` and the mission app.

Every definition, per vehicle, over its tracking ticks (log.csv; e = ||p_ref - p|| with p_ref the reference
the controller was given, i.e. re-timed by control.rejoin after an avoidance):

- ``reach_time_s``: first time ||S||_inf <= lambda (the boundary layer of sat(S / lambda)), from the first
  tracking tick; null if never.
- ``rmse_all_m``: RMS of e over every tick (the reaching phase and everything else included).
- Segments: the tracking ticks in which the controller's input went out, split where they stop for more than
  ``SEGMENT_GAP_S`` (the app's watchdog braked or held the vehicle, ticks logged with a ``brake:`` / ``hold:`` /
  ``abort:`` failsafe label; an autopilot takeover handed back). Each segment has its own reach.
- ``rmse_ss_m``, ``max_error_ss_m``: RMS and max of e over the steady-state window: in each segment every tick
  from its reach + ``steady_state_after_s`` to its end; nothing else excluded (obstacle encounters included).
  null if the window is empty (never reached, or the run ends first).
- ``rmse_quiet_m``, ``max_error_quiet_m``: the same window leaving out only the ticks of obstacle encounters: a
  tick is left out when an obstacle row was on (the activation rule of the safety filter, recovery rows
  included) at that tick or at any tick up to ``encounter_window_s`` before it, for at most ``encounter_max_s``
  from the encounter's first tick (an obstacle that stays near for longer, or herds the vehicle off its path,
  excuses nothing more: those ticks count again). The soft barriers (speed floor
  and cap, steering) and the geofence never leave a tick out. Nor does anything else, except the
  ``takeover_window_s`` before an autopilot takeover was seen (mission.supervision): a mode change shows only
  in the next HEARTBEAT, and a kill switch may stop the motors seconds before it disarms, so those ticks may
  have been flown by a vehicle that no longer followed (the takeover itself is the verdict's reason). null if
  no tick is left. ``quiet_fraction``: the share of all ticks counted there. The verdict's tracking bound
  applies to ``max_error_quiet_m``.
- ``encounters``: maximal runs of ticks with an obstacle row on, joined when less than encounter_window_s
  apart; ``encounter_ticks``: ticks with a row on.
- ``min_clearance_m``: min over time and obstacles of centre distance minus combined radius; null without
  obstacles. ``collisions``: ticks whose clearance is < 0.
- ``min_h``: min over time and obstacles of the filter's C3BF value (finite values; a robot inside a disk has
  h = -inf and shows up in ``collisions``); null without obstacles.
- ``min_fence_clearance_m``: min over the ticks of the signed distance of the robot disk to the geofence (< 0:
  outside); null without a fence. ``fence_exits``: ticks with it < 0.
- ``rejoins``: bridges planned by control.rejoin; ``max_schedule_offset_s``: largest |reference time offset|;
  ``final_schedule_offset_s``: the offset at the last tick (< 0: the vehicle ends behind the mission's timing).
- ``qp_fallbacks``: ticks where the filter returned its fallback; ``slack_active_steps``: ticks where a
  soft-barrier slack was > 0 (above 1e-6); ``qp_iterations_max``: largest ProxSuite iteration count of a tick;
  ``steps``: number of control ticks.

``rmse_m`` / ``max_error_m`` (before: error after the first reach over the ticks where the filter left u_smc
unchanged) are gone on purpose: their rule dropped every tick where any barrier changed u, the soft steering
and speed barriers included (78-96 % of the ticks of an Ackermann run), and hid a car that never came back to
its path. A redefinition under the same name would silently change archived numbers; a missing key fails loudly.

The verdict (mission.verdict) is added by the app and `coneguard simulate`. Every value is a plain JSON
number, integer or null (no NaN/inf).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike

#: A gap in the tracking ticks longer than this starts a new segment (its own reach; see the module doc).
SEGMENT_GAP_S = 0.5

METRIC_KEYS = ("reach_time_s", "rmse_all_m", "rmse_ss_m", "max_error_ss_m", "rmse_quiet_m", "max_error_quiet_m",
               "quiet_fraction", "encounters", "encounter_ticks", "min_clearance_m", "min_h", "collisions",
               "min_fence_clearance_m", "fence_exits", "rejoins", "max_schedule_offset_s", "final_schedule_offset_s",
               "qp_fallbacks", "slack_active_steps", "qp_iterations_max", "steps")


@dataclass(frozen=True)
class MetricsParams:
    """How a run is scored (config ``[metrics]``; a vehicle may override it in ``[vehicles.metrics]``).

    steady_state_after_s: the steady-state window starts this long after reach_time_s.
    encounter_window_s: a tick up to this long after an obstacle row was on is part of that encounter.
    max_tracking_error_m: the tracking bound of the verdict (mission.verdict): max_error_quiet_m above it fails.
    takeover_window_s: ticks this long before an autopilot takeover was seen are left out of the quiet window.
    encounter_max_s: an encounter leaves out at most this long from its first tick.
    max_late_tick_fraction: the timing bound of the verdict: more late or skipped tracking ticks than this
      fraction (loop_timing: a tick is late when it starts more than half a period after its deadline) fails it.
    Defaults: the steady state 3 s after reach (the linear surface's c = 1.5 1/s leaves exp(-4.5) ~ 1 % of the error
    at reach), encounters 3 s past the last row on (the SMC's recovery after an avoidance, with control.rejoin).
    """

    steady_state_after_s: float = 3.0
    encounter_window_s: float = 3.0
    max_tracking_error_m: float = 0.5
    takeover_window_s: float = 3.0
    encounter_max_s: float = 10.0
    max_late_tick_fraction: float = 0.05

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_late_tick_fraction) and 0.0 <= self.max_late_tick_fraction <= 1.0):
            raise ValueError("MetricsParams.max_late_tick_fraction must be within [0, 1], got "
                             f"{self.max_late_tick_fraction!r}")
        for name in ("steady_state_after_s", "encounter_window_s", "takeover_window_s", "encounter_max_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"MetricsParams.{name} must be finite and >= 0, got {v!r}")
        if not (math.isfinite(self.max_tracking_error_m) and self.max_tracking_error_m > 0):
            raise ValueError(f"MetricsParams.max_tracking_error_m must be finite and > 0, got {self.max_tracking_error_m!r}")


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _rms_max(err: np.ndarray, sel: np.ndarray) -> tuple[float | None, float | None]:
    sel = sel & np.isfinite(err)
    if not sel.any():
        return None, None
    return _num(float(np.sqrt(np.mean(err[sel] ** 2)))), _num(float(err[sel].max()))


def encounter_mask(t: np.ndarray, on: np.ndarray, window_s: float, max_s: float = math.inf) -> tuple[np.ndarray, int]:
    """(ticks excused by an encounter: a row on now or within window_s before, at most max_s after the encounter's
    first tick; the number of encounters: runs of such ticks)."""
    T = t.size
    inside = np.zeros(T, bool)
    idx = np.flatnonzero(on)
    if not idx.size:
        return inside, 0
    last_on = np.full(T, -np.inf)
    last_on[idx] = t[idx]
    last_on = np.maximum.accumulate(last_on)
    inside = t - last_on <= window_s + 1e-9
    starts = np.flatnonzero(inside & ~np.concatenate([[False], inside[:-1]]))
    first = np.full(T, -np.inf)
    first[starts] = t[starts]
    first = np.maximum.accumulate(first)
    return inside & (t - first <= max_s + 1e-9), int(starts.size)


def compute_metrics(*, t_s: ArrayLike, e1: ArrayLike, S: ArrayLike, lambda_: float, obstacle_on: ArrayLike,
                    clearance: ArrayLike | None = None, h: ArrayLike | None = None,
                    fallback: ArrayLike | None = None, slack_active: ArrayLike | None = None,
                    iterations: ArrayLike | None = None, fence_clearance: ArrayLike | None = None,
                    schedule_offset: ArrayLike | None = None, rejoin_state: ArrayLike | None = None,
                    suspended: ArrayLike | None = None, unscored: ArrayLike | None = None,
                    params: MetricsParams | None = None) -> dict[str, Any]:
    """metrics.json from per-tick arrays: t (T,), e1 and S (T, 2), obstacle_on (T,) (an obstacle row on),
    clearance and h (T, M) (NaN = obstacle absent), fallback / slack_active (T,) bool, iterations (T,) int,
    fence_clearance (T,) (+inf / NaN: no fence), schedule_offset and rejoin_state (T,) (control.rejoin),
    suspended (T,) bool: the watchdog's brake or hold went out instead of the controller's input; unscored (T,)
    bool: ticks left out of the quiet window besides the encounters (before a takeover)."""
    prm = params or MetricsParams()
    t = np.asarray(t_s, float).reshape(-1)
    T = t.size
    e1 = np.asarray(e1, float).reshape(T, 2)
    S = np.asarray(S, float).reshape(T, 2)
    on = np.asarray(obstacle_on, bool).reshape(T)
    err = np.linalg.norm(e1, axis=1)
    in_layer = np.max(np.abs(S), axis=1) <= lambda_
    reached = np.flatnonzero(in_layer)
    reach_k = int(reached[0]) if reached.size else None
    live = ~np.asarray(suspended, bool).reshape(T) if suspended is not None else np.ones(T, bool)
    ss = np.zeros(T, bool)
    idx = np.flatnonzero(live)
    # segments of live ticks (index runs), split at gaps in time
    cuts = np.flatnonzero((np.diff(idx) > 1) | (np.diff(t[idx]) > SEGMENT_GAP_S)) + 1 if idx.size else np.zeros(0, int)
    for seg in np.split(idx, cuts) if idx.size else []:
        r = np.flatnonzero(in_layer[seg])
        if r.size:
            k = seg[int(r[0])]
            rest = seg[seg >= k]
            ss[rest] = t[rest] >= t[k] + prm.steady_state_after_s - 1e-9
    inside, n_enc = encounter_mask(t, on, prm.encounter_window_s, prm.encounter_max_s)
    quiet = ss & ~inside
    if unscored is not None:
        quiet &= ~np.asarray(unscored, bool).reshape(T)
    out: dict[str, Any] = {k: None for k in METRIC_KEYS}
    out["reach_time_s"] = float(t[reach_k] - t[0]) if reach_k is not None else None
    out["rmse_all_m"] = _num(float(np.sqrt(np.nanmean(err ** 2)))) if T and np.isfinite(err).any() else None
    out["rmse_ss_m"], out["max_error_ss_m"] = _rms_max(err, ss)
    out["rmse_quiet_m"], out["max_error_quiet_m"] = _rms_max(err, quiet)
    out["quiet_fraction"] = float(np.count_nonzero(quiet & np.isfinite(err)) / T) if T else 0.0
    out["encounters"], out["encounter_ticks"] = n_enc, int(np.count_nonzero(on))
    out["collisions"] = 0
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
    out["fence_exits"] = 0
    if fence_clearance is not None:
        fc = np.asarray(fence_clearance, float).reshape(T)
        fc = fc[np.isfinite(fc)]
        if fc.size:
            out["min_fence_clearance_m"] = float(fc.min())
            out["fence_exits"] = int(np.count_nonzero(fc < 0.0))
    out["rejoins"] = 0
    if rejoin_state is not None and T:
        st = np.nan_to_num(np.asarray(rejoin_state, float).reshape(T))
        out["rejoins"] = int(np.count_nonzero((st[1:] == 1) & (st[:-1] != 1)) + (1 if st[0] == 1 else 0))
    if schedule_offset is not None and T:
        off = np.asarray(schedule_offset, float).reshape(T)
        fin = off[np.isfinite(off)]
        out["max_schedule_offset_s"] = float(np.abs(fin).max()) if fin.size else None
        out["final_schedule_offset_s"] = _num(float(off[-1])) if np.isfinite(off[-1]) else None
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


def metrics_from_log(path: str | Path, params: MetricsParams | None = None) -> dict[str, Any]:
    """metrics.json recomputed from a log.csv in the vehicle log schema (mission.flightlog.vehicle_layout:
    t_s, e1_x_m, e1_y_m, S_x, S_y, lambda, on_<obs>, clearance_<obs>_m, h_<obs>, fallback, slack_max,
    qp_iterations, fence_clearance_m, ref_offset_s, rejoin_state)."""
    return metrics_from_columns(read_log(path), params)


def metrics_from_columns(c: Mapping[str, np.ndarray], params: MetricsParams | None = None,
                         takeovers_mono_s: Sequence[float] = ()) -> dict[str, Any]:
    """The same from a log already read (column name -> array); ``takeovers_mono_s``: when the app saw autopilot
    takeovers (local monotonic clock, the log's t_mono_s)."""
    prm = params or MetricsParams()
    names = obstacle_names(list(c.keys()))
    T = c["t_s"].size
    clearance = np.stack([c[f"clearance_{n}_m"] for n in names], -1) if names else np.zeros((T, 0))
    h = np.stack([c[f"h_{n}"] for n in names], -1) if names else np.zeros((T, 0))
    on = np.zeros(T, bool)
    for n in names:
        if f"on_{n}" in c:
            on |= np.nan_to_num(np.asarray(c[f"on_{n}"], float)) > 0.5
    lam = float(c["lambda"][0]) if T else 1.0
    return compute_metrics(
        t_s=c["t_s"], e1=np.stack([c["e1_x_m"], c["e1_y_m"]], -1), S=np.stack([c["S_x"], c["S_y"]], -1),
        lambda_=lam, obstacle_on=on, clearance=clearance if names else None,
        h=h if names else None, fallback=c["fallback"] > 0.5, slack_active=c["slack_max"] > 1e-6,
        iterations=np.nan_to_num(c["qp_iterations"]).astype(np.int64),
        fence_clearance=c.get("fence_clearance_m"), schedule_offset=c.get("ref_offset_s"),
        rejoin_state=c.get("rejoin_state"), suspended=watchdog_ticks(c),
        unscored=before_takeovers(c, takeovers_mono_s, prm.takeover_window_s), params=prm) | loop_timing(c)


#: A tick is late when it starts more than this many periods after its deadline (half of one: the setpoint it
#: sends then comes closer to the next deadline than to its own).
LATE_TICK_PERIODS = 0.5


def loop_timing(c: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """How well the control loop kept its rate over the logged ticks (the app's log: ``jitter_s``, ``period_s``,
    ``skipped``; {} for a log without them).

    late_ticks: ticks that started more than LATE_TICK_PERIODS periods (the median measured period) after their
    deadline; skipped_deadlines: deadlines with no tick at all (the tick before overran a whole period);
    late_tick_fraction: (late + skipped) / (ticks + skipped). A loop that cannot keep its rate (a machine too
    slow or too busy for its vehicles) shows here even when the tracking error stays within its bound: the
    filter's guarantee is per tick, and a tick that comes late leaves the vehicle on the previous input longer
    than the safety margins were sized for."""
    j, per = c.get("jitter_s"), c.get("period_s")
    if j is None or per is None or not np.size(j):
        return {}
    j = np.asarray(j, float)
    period = float(np.nanmedian(np.asarray(per, float))) if np.isfinite(per).any() else math.nan
    if not (math.isfinite(period) and period > 0.0):
        return {}
    late = int(np.count_nonzero(j > LATE_TICK_PERIODS * period))
    sk = c.get("skipped")
    skipped = int(np.nansum(np.asarray(sk, float))) if sk is not None else 0
    total = j.size + skipped
    return {"late_ticks": late, "skipped_deadlines": skipped,
            "late_tick_fraction": (late + skipped) / total if total else 0.0,
            "tick_jitter_p99_s": float(np.nanpercentile(j, 99)) if np.isfinite(j).any() else None}


def before_takeovers(c: Mapping[str, np.ndarray], takeovers_mono_s: Sequence[float], window_s: float
                     ) -> np.ndarray | None:
    """Ticks within window_s before a takeover was seen (by the log's t_mono_s); None without takeovers."""
    if not takeovers_mono_s or "t_mono_s" not in c:
        return None
    tm = np.asarray(c["t_mono_s"], float)
    out = np.zeros(tm.size, bool)
    for t in takeovers_mono_s:
        out |= (tm >= t - window_s) & (tm <= t)
    return out


def watchdog_ticks(c: Mapping[str, np.ndarray]) -> np.ndarray | None:
    """Ticks whose setpoint was the app's watchdog brake or hold (the ``failsafe`` text column of the app's log:
    ``brake:...``, ``hold:...``, ``abort:...``), None for a log without that column (coneguard simulate)."""
    fs = c.get("failsafe")
    if fs is None:
        return None
    return np.array([str(x).startswith(("brake", "hold", "abort")) for x in fs], bool)
