"""Rejoin campaign: after an obstacle encounter, is every rover back on its path within 10 s, with the defaults?

``python -m bench.rejoin_campaign [--episodes N] [--seed S]`` runs the Ackermann and the differential-drive
obstacle cases of examples/ (`coneguard simulate`'s closed loop: ControlStep with control.rejoin, the real
ProxSuite QP, RK4 physics, the disturbance at the case's bound) over N episodes each, varying the obstacle's
timing and path and the disturbance seed, and prints per case the recovery times (median, max) and the episodes
that miss the bound. tests/test_rejoin_campaign.py runs a few of them and, under the campaign marker, all.

Definitions (per episode):

* encounter: the ticks with an obstacle row on (the filter's activation rule, mission.metrics), runs joined when
  less than ``join_s`` apart; its end is its last such tick.
* error: the larger of the true position's distance to the path (the reference curve of the file, min over the
  path points within ``window_s`` of the mission time either way, at most ``spacing_m`` apart) and the norm of the
  true tracking error e1 = p_ref - p against the reference the controller is given (re-timed by control.rejoin,
  or its bridge back to the path, which is off the path). Below 0.1 m: on the path and tracking its point again.
* bridge error: the largest ||e1|| over the ticks on a bridge (the vehicle's distance to the bridge's point): a
  bridge the vehicle cannot drive shows here, and nowhere else (it is re-planned from wherever the vehicle is).
* recovery time: from the encounter's end (the summary also gives it from the encounter's first tick) to the
  first tick from which the error stays <= ``tol_m`` until the next encounter or the end of the run; inf when it
  never does. An encounter is 'back' when that is <= ``bound_s``; 'missed' when it is not and there were
  ``bound_s`` before the next encounter or the end of the run; else 'unchecked' (counted: it cannot be told). An
  episode passes when none missed and at least one was back.
  Episodes without an encounter (the obstacle's new timing misses the vehicle) are counted and left out.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from control.rejoin import BRIDGING
from mission.config import load_config
from mission.simulate import Episode, ObstacleTruth, episode_from_config, simulate_batch
from sim.scripted import Circle, ConstantVelocity

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
CASES = {"ackermann": EXAMPLES / "ackermann_circle_obstacle.toml",
         "diffdrive": EXAMPLES / "diffdrive_lissajous_obstacle.toml"}


@dataclasses.dataclass(frozen=True)
class EpisodeOutcome:
    case: str
    shift_s: float              # obstacle timing: positive = later than the example file
    offset_m: float             # the obstacle's path moved sideways (constant velocity) / its radius changed (circle)
    encounters: int
    recovery_s: tuple[float, ...]  # per encounter, from its end (inf: not back before the next one or the end)
    duration_s: tuple[float, ...]  # per encounter: first to last tick with a row on
    room_s: tuple[float, ...]      # per encounter: time from its end to the next one's start or the end of the run
    max_error_after_s: float       # max error after the last recovery (a check of "stays")
    max_bridge_error_m: float = 0.0  # max |e1| against the bridge while on one (0: no bridge): was it drivable?

    def outcome(self, i: int, bound_s: float = 10.0) -> str:
        """'back' within bound_s; 'missed' (not back within bound_s, with bound_s to show it); 'unchecked'."""
        if self.recovery_s[i] <= bound_s:
            return "back"
        return "missed" if self.room_s[i] >= bound_s else "unchecked"

    @property
    def passed(self) -> bool:
        """No encounter missed the bound and at least one could be checked."""
        res = [self.outcome(i) for i in range(self.encounters)]
        return "missed" not in res and "back" in res


def varied(ob: ObstacleTruth, shift_s: float, offset_m: float) -> ObstacleTruth:
    """The same obstacle ``shift_s`` later (earlier if < 0) on a path moved ``offset_m`` to its side (constant
    velocity) or on a circle ``offset_m`` wider (circle)."""
    m = ob.motion
    if isinstance(m, ConstantVelocity):
        v = np.asarray(m.v_enu_mps, float)
        side = np.array([-v[1], v[0]]) / max(float(np.linalg.norm(v)), 1e-9)
        p0 = np.asarray(m.p0_enu_m, float) - v * shift_s + side * offset_m
        motion: Any = ConstantVelocity(tuple(p0), tuple(v))
    elif isinstance(m, Circle):
        motion = dataclasses.replace(m, theta0_rad=m.theta0_rad - m.omega_radps * shift_s,
                                     radius_m=m.radius_m + offset_m)
    else:
        raise ValueError(f"obstacle {ob.name!r}: only constant_velocity and circle motions are varied")
    return dataclasses.replace(ob, motion=motion)


def encounter_runs(t: np.ndarray, on: np.ndarray, join_s: float) -> list[tuple[int, int]]:
    """(first, last) tick index of each encounter: runs of on-ticks joined when less than join_s apart."""
    idx = np.flatnonzero(on)
    if idx.size == 0:
        return []
    runs = [[int(idx[0]), int(idx[0])]]
    for k in idx[1:]:
        if t[k] - t[runs[-1][1]] < join_s:
            runs[-1][1] = int(k)
        else:
            runs.append([int(k), int(k)])
    return [(a, b) for a, b in runs]


def recovery_times(t: np.ndarray, err: np.ndarray, on: np.ndarray, *, tol_m: float = 0.1, join_s: float = 3.0
                   ) -> tuple[list[float], list[float], float]:
    """(recovery time per encounter, time from each encounter's end to the next one's start or the end of the run,
    max error after the last recovery)."""
    runs = encounter_runs(t, on, join_s)
    out: list[float] = []
    rooms: list[float] = []
    max_after = math.nan
    for i, (_, end) in enumerate(runs):
        stop = runs[i + 1][0] if i + 1 < len(runs) else t.size
        rooms.append(float(t[stop - 1] - t[end]) if i + 1 == len(runs) else float(t[stop] - t[end]))
        seg = err[end:stop]
        bad = np.flatnonzero(~(seg <= tol_m))
        if bad.size == 0:
            k = end
        elif bad[-1] + 1 < seg.size:
            k = end + int(bad[-1]) + 1
        else:
            out.append(math.inf)
            continue
        out.append(float(t[k] - t[end]))
        if i + 1 == len(runs):
            max_after = float(err[k:stop].max())
    return out, rooms, max_after


def path_distance(reference: Any, t: np.ndarray, p: np.ndarray, *, window_s: float = 30.0, spacing_m: float = 0.01,
                  chunk: int = 200) -> np.ndarray:
    """Per tick, the distance of p (T, 2) to the reference's path points p_ref(tau), |tau - t| <= window_s (or a whole
    period if shorter), sampled at most spacing_m apart (an overestimate by spacing_m / 2 at most)."""
    period = getattr(reference, "period_s", None)
    half = min(window_s, period / 2) if period else window_s
    speed = float(np.linalg.norm(np.asarray(reference(np.linspace(t[0], t[-1], 2000)).v, float), axis=-1).max())
    offs = np.arange(-half, half + 1e-9, spacing_m / max(speed, 1e-6))
    out = np.empty(t.size)
    for a in range(0, t.size, chunk):
        tau = t[a:a + chunk, None] + offs[None, :]
        q = np.asarray(reference(tau).p, float)                   # (chunk, K, 2)
        out[a:a + chunk] = np.linalg.norm(q - p[a:a + chunk, None, :], axis=-1).min(axis=-1)
    return out


def run_case(case: str, episodes: int, seed: int, *, shift_range_s: float = 1.5, offset_range_m: float = 0.2,
             batch: int = 16, rejoin: bool = True, start_at: int = 0) -> list[EpisodeOutcome]:
    """``episodes`` varied episodes of one case (batches of ``batch``), each with its own disturbance seed;
    ``rejoin=False``: the same with control.rejoin off (the paper's loop: the SMC chases the reference point)."""
    cfg = load_config(CASES[case])
    veh = cfg.vehicles[0]
    if not rejoin:
        veh = dataclasses.replace(veh, rejoin=dataclasses.replace(veh.rejoin, enabled=False))
    model, ref = veh.make_model(), veh.make_reference()
    base = episode_from_config(cfg, veh, model, ref)
    rng = np.random.default_rng(seed)
    shifts = rng.uniform(-shift_range_s, shift_range_s, episodes)
    offsets = rng.uniform(-offset_range_m, offset_range_m, episodes)
    out: list[EpisodeOutcome] = []
    for start in range(start_at, episodes, batch):  # start_at (a multiple of batch): re-run the last batches
        sl = range(start, min(start + batch, episodes))
        eps = [Episode(base.x0, tuple(varied(o, shifts[i], offsets[i]) for o in base.obstacles)) for i in sl]
        res = simulate_batch(veh, cfg.run, eps, mocap=cfg.mocap, seed=seed + start, model=model, reference=ref,
                             vertical_margin_m=cfg.tracks.vertical_margin_m)
        for b, i in enumerate(sl):
            pos = model.position(res.x[b])
            err = np.maximum(path_distance(ref, res.t, pos), np.linalg.norm(res.e1_true[b], axis=-1))
            on = res.on[b].any(axis=-1) if res.on.shape[-1] else np.zeros(res.t.size, bool)
            rec, room, after = recovery_times(res.t, err, on)
            dur = tuple(float(res.t[e] - res.t[a]) for a, e in encounter_runs(res.t, on, 3.0))
            bridging = res.col("rejoin_state")[b] == BRIDGING
            bridge_err = float(np.linalg.norm(res.e1_true[b][bridging], axis=-1).max()) if bridging.any() else 0.0
            out.append(EpisodeOutcome(case, float(shifts[i]), float(offsets[i]), len(rec), tuple(rec), dur, tuple(room),
                                      after, bridge_err))
    return out


def summary(outcomes: Sequence[EpisodeOutcome]) -> dict[str, Any]:
    met = [o for o in outcomes if o.encounters]
    outcomes_ = [o.outcome(i) for o in met for i in range(o.encounters)]
    rec = np.array([r for o in met for r in o.recovery_s], float)
    finite = rec[np.isfinite(rec)]  # the medians and maxima: over the encounters that came back
    whole = np.array([r + d for o in met for r, d in zip(o.recovery_s, o.duration_s)], float)
    return {"episodes": len(outcomes), "with_encounter": len(met), "encounters": int(rec.size),
            "passed": sum(o.passed for o in met), "missed": outcomes_.count("missed"),
            "unchecked": outcomes_.count("unchecked"),
            "recovery_median_s": float(np.median(finite)) if finite.size else math.nan,
            "recovery_max_s": float(finite.max()) if finite.size else math.nan,
            "from_start_median_s": float(np.median(whole[np.isfinite(whole)])) if np.isfinite(whole).any() else math.nan,
            "from_start_max_s": float(whole[np.isfinite(whole)].max()) if np.isfinite(whole).any() else math.nan,
            "bridge_error_max_m": max((o.max_bridge_error_m for o in outcomes), default=0.0),
            "failed": [(round(o.shift_s, 3), round(o.offset_m, 3), o.recovery_s, o.room_s) for o in met
                       if not o.passed]}


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--case", choices=sorted(CASES), action="append")
    ap.add_argument("--no-rejoin", action="store_true", help="the same episodes with control.rejoin off")
    args = ap.parse_args(argv)
    ok = True
    for case in args.case or sorted(CASES):
        t0, c0 = time.perf_counter(), time.process_time()
        s = summary(run_case(case, args.episodes, args.seed, rejoin=not args.no_rejoin))
        ok &= s["missed"] == 0
        print(f"{case}: {s['with_encounter']} of {s['episodes']} episodes met the obstacle ({s['encounters']} "
              f"encounters: {s['missed']} missed the bound, {s['unchecked']} too close to the next one or the end to "
              f"check); episodes back within 0.1 m of the path within 10 s of every encounter: {s['passed']} of "
              f"{s['with_encounter']}; "
              f"recovery after the encounter's end median {s['recovery_median_s']:.2f} s, max "
              f"{s['recovery_max_s']:.2f} s (after its start median {s['from_start_median_s']:.2f} s, max "
              f"{s['from_start_max_s']:.2f} s); farthest off a bridge {s['bridge_error_max_m']:.3f} m; "
              f"{time.perf_counter() - t0:.0f} s wall, {time.process_time() - c0:.0f} s CPU")
        for f in s["failed"]:
            print(f"  failed: shift {f[0]} s, offset {f[1]} m, recovery {f[2]}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
