"""Cost and accuracy of the obstacle estimator per mocap sample: the recursive tracker against the window-refit one.

    python -m bench.tracks [--json] [--duration S] [--load N]

Scenes (each 30 s by default, mocap at irregular 100-140 Hz, sigma = 5 mm, seeded): the paper's TurtleBot
obstacle circle (R 0.8 m, 0.2 rad/s), a faster circle (R 1 m, 0.6 rad/s, the demo's circling walker), a
constant-velocity walker (0.3, -0.2) m/s and a static body. The app queries at 50 Hz.

Per tracker and scene, in the same run:

* ``update`` (µs): ``tracker.update`` per sample; ``estimate`` (µs): ``tracker.estimate`` per 50 Hz query;
* ``per_sample`` (µs): what one mocap sample costs all-in: its update plus the queries that follow it
  (median, p99, mean); the window-refit tracker re-fits inside ``estimate`` at most every 0.1 s (the hub's
  rate limit of today), so its median hides the fits and its mean does not: both are printed;
* ``gated`` (µs): the hub's path (plausibility gate + recursive tracker, control.obstacle_gate.GatedTrack);
* ``cpu_per_sample_us``: process CPU time spent in the tracker's calls (updates and queries) / samples;
* accuracy after 5 s of warm-up: RMS and max error of position, velocity, acceleration against the truth.

``ratio`` = window-refit median per_sample / recursive median per_sample (and the same for means).
``--load N`` starts N CPU-bound processes (``python -c "while True: pass"``) for the run and stops them.
With --json the LAST line is one JSON object {"scenes": {scene: {tracker: {...}}}, "ratio_median": ...}.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from typing import Any, Callable

import numpy as np

from control.obstacle_gate import GatedTrack
from control.obstacles import ObstacleTracker, WindowFitTracker
from sim.scripted import Circle, ConstantVelocity, Static

NOISE_M = 0.005
SCENES: dict[str, Any] = {
    "paper_circle": Circle((2.5, 1.75), 0.8, 0.2, theta0_rad=0.7),
    "fast_circle": Circle((0.0, 0.0), 1.0, 0.6),
    "constant_velocity": ConstantVelocity((0.0, 1.0), (0.3, -0.2)),
    "static": Static((1.0, -2.0)),
}
QUERY_PERIOD_S = 0.02


def _stats(x: list[float]) -> dict[str, float]:
    a = np.asarray(x) * 1e6
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "mean_us": float(a.mean())}


def run_scene(motion: Any, make: Callable[[], Any], duration_s: float, seed: int, gated: bool = False) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    obj = make()
    tracker = obj.tracker if gated else obj
    t, next_q = 0.0, 0.0
    upd, est, per = [], [], []
    errs: list[list[float]] = []
    cpu = 0.0
    n = 0
    while t < duration_s:
        t += rng.uniform(1 / 140, 1 / 100)
        p = np.asarray(motion.state(t)[0], float) + rng.normal(0, NOISE_M, 2)
        c0, a = time.process_time(), time.perf_counter()
        if gated:
            obj.offer(t, t, (float(p[0]), float(p[1]), 0.0))
        else:
            obj.update(t, p)
        cost = time.perf_counter() - a
        cpu += time.process_time() - c0
        upd.append(cost)
        n += 1
        while next_q <= t:
            c1, b = time.process_time(), time.perf_counter()
            e = tracker.estimate(t + 0.005)
            dq = time.perf_counter() - b
            cpu += time.process_time() - c1
            est.append(dq)
            cost += dq
            if t > 5.0:
                pt, vt, at = motion.state(t + 0.005)
                errs.append([float(np.linalg.norm(e.p - pt)), float(np.linalg.norm(e.v - vt)),
                             float(np.linalg.norm(e.a - at))])
            next_q += QUERY_PERIOD_S
        per.append(cost)
    E = np.asarray(errs)
    acc = {f"{k}_{s}": float(f(E[:, i])) for i, k in enumerate(("pos_m", "vel_mps", "acc_mps2"))
           for s, f in (("rms", lambda c: np.sqrt(np.mean(c**2))), ("max", np.max))}
    return {"update": _stats(upd), "estimate": _stats(est), "per_sample": _stats(per),
            "cpu_per_sample_us": cpu / n * 1e6, "samples": n, "accuracy": acc}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.tracks", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of mocap per scene (default 30)")
    ap.add_argument("--load", type=int, default=0, help="CPU-bound processes beside the bench (default 0)")
    args = ap.parse_args(argv)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    try:
        trackers: dict[str, tuple[Callable[[], Any], bool]] = {
            "window_refit": (lambda: WindowFitTracker(0.2, meas_std_m=NOISE_M, refit_interval_s=0.1), False),
            "recursive": (lambda: ObstacleTracker(0.2, meas_std_m=NOISE_M), False),
            "gated": (lambda: GatedTrack(ObstacleTracker(0.2, meas_std_m=NOISE_M)), True),
        }
        out: dict[str, Any] = {"duration_s": args.duration, "load": args.load, "scenes": {}}
        for k, (scene, motion) in enumerate(SCENES.items()):
            res = {name: run_scene(motion, make, args.duration, seed=100 + k, gated=g)
                   for name, (make, g) in trackers.items()}
            res["ratio_median"] = res["window_refit"]["per_sample"]["median_us"] / res["recursive"]["per_sample"]["median_us"]
            res["ratio_mean"] = res["window_refit"]["per_sample"]["mean_us"] / res["recursive"]["per_sample"]["mean_us"]
            out["scenes"][scene] = res
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    print(f"obstacle estimator per mocap sample ({args.duration:g} s per scene, {args.load} busy process(es) beside)")
    head = (f"{'scene':18s} {'tracker':13s} {'upd p50':>8s} {'est p50':>8s} {'smp p50':>8s} {'smp p99':>8s} "
            f"{'smp mean':>8s} {'cpu/smp':>8s} {'pos rms':>8s} {'pos max':>8s} {'vel rms':>8s} {'vel max':>8s} "
            f"{'acc rms':>8s} {'acc max':>8s}")
    print(head)
    for scene, res in out["scenes"].items():
        for name in ("window_refit", "recursive", "gated"):
            r = res[name]
            a = r["accuracy"]
            print(f"{scene:18s} {name:13s} {r['update']['median_us']:8.1f} {r['estimate']['median_us']:8.1f} "
                  f"{r['per_sample']['median_us']:8.1f} {r['per_sample']['p99_us']:8.1f} {r['per_sample']['mean_us']:8.1f} "
                  f"{r['cpu_per_sample_us']:8.1f} {a['pos_m_rms']*1e3:7.2f}m {a['pos_m_max']*1e3:7.2f}m "
                  f"{a['vel_mps_rms']*1e3:7.2f}m {a['vel_mps_max']*1e3:7.2f}m {a['acc_mps2_rms']*1e3:7.2f}m "
                  f"{a['acc_mps2_max']*1e3:7.2f}m")
        print(f"{'':18s} ratio window/recursive per sample: median {res['ratio_median']:.1f}x, mean {res['ratio_mean']:.1f}x")
    print("(times in µs; errors in mm, mm/s, mm/s^2)")
    if args.json:
        print(json.dumps(out, allow_nan=False))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
