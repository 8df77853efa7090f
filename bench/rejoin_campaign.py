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
  path points within ``window_s`` of the mission time either way, sampled every ``path_dt_s``) and the norm of the
  true tracking error e1 = p_ref - p against the reference the controller is given (re-timed by control.rejoin,
  or its bridge back to the path, which is off the path). Below 0.1 m: on the path and tracking its point again.
* recovery time: from the encounter's end (the summary also gives it from the encounter's first tick) to the first tick from which the error stays <= ``tol_m`` until the next
  encounter or the end of the run; inf when it never does. An episode passes when every encounter's recovery time
  is <= ``bound_s`` and the run goes on for at least ``bound_s`` after its last encounter (the bound is checkable).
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
    recovery_s: tuple[float, ...]  # per encounter, from its end (inf: never back)
    duration_s: tuple[float, ...]  # per encounter: first to last tick with a row on
    room_s: float               # run time after the last encounter's end
    max_error_after_s: float    # max error from recovery_s[-1] + end of the last encounter on (check)

    @property
    def passed(self) -> bool:
        return bool(self.encounters) and all(r <= 10.0 for r in self.recovery_s) and self.room_s >= 10.0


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
                   ) -> tuple[list[float], float, float]:
    """(recovery time per encounter, run time after the last encounter, max error after the last recovery)."""
    runs = encounter_runs(t, on, join_s)
    out = []
    max_after = math.nan
    for i, (_, end) in enumerate(runs):
        stop = runs[i + 1][0] if i + 1 < len(runs) else t.size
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
    room = float(t[-1] - t[runs[-1][1]]) if runs else math.nan
    return out, room, max_after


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
             batch: int = 16, rejoin: bool = True) -> list[EpisodeOutcome]:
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
    for start in range(0, episodes, batch):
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
            out.append(EpisodeOutcome(case, float(shifts[i]), float(offsets[i]), len(rec), tuple(rec), dur, room,
                                      after))
    return out


def summary(outcomes: Sequence[EpisodeOutcome]) -> dict[str, Any]:
    met = [o for o in outcomes if o.encounters]
    rec = np.array([r for o in met for r in o.recovery_s], float)
    finite = rec[np.isfinite(rec)]
    whole = np.array([r + d for o in met for r, d in zip(o.recovery_s, o.duration_s)], float)
    return {"episodes": len(outcomes), "with_encounter": len(met), "encounters": int(rec.size),
            "passed": sum(o.passed for o in met), "never_back": int((~np.isfinite(rec)).sum()),
            "recovery_median_s": float(np.median(finite)) if finite.size else math.nan,
            "recovery_max_s": float(rec.max()) if rec.size else math.nan,
            "from_start_median_s": float(np.median(whole)) if whole.size else math.nan,
            "from_start_max_s": float(whole.max()) if whole.size else math.nan,
            "failed": [(round(o.shift_s, 3), round(o.offset_m, 3), o.recovery_s) for o in met if not o.passed]}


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
        ok &= s["passed"] == s["with_encounter"]
        print(f"{case}: {s['with_encounter']} of {s['episodes']} episodes met the obstacle ({s['encounters']} "
              f"encounters); back within 0.1 m of the path within 10 s: {s['passed']} of {s['with_encounter']}; "
              f"recovery after the encounter's end median {s['recovery_median_s']:.2f} s, max "
              f"{s['recovery_max_s']:.2f} s (after its start median {s['from_start_median_s']:.2f} s, max "
              f"{s['from_start_max_s']:.2f} s); never back "
              f"{s['never_back']}; {time.perf_counter() - t0:.0f} s wall, {time.process_time() - c0:.0f} s CPU")
        for f in s["failed"]:
            print(f"  failed: shift {f[0]} s, offset {f[1]} m, recovery {f[2]}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
