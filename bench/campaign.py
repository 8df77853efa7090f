"""The safety filter's Monte Carlo at scale: >= 1000 collision-course episodes per vehicle kind.

    python -m bench.campaign [--kind K ...] [--episodes N] [--workers W] [--quick] [--json] [--load N] [--save F [--resume]]
    python -m bench.campaign --summarize F [F ...]     (the table of units saved with --save, e.g. one run per kind)
    python -m bench.campaign --replay VARIANT SEED [--out DIR]
    python -m bench.campaign --emulator [...]          (the emulator campaign: bench.campaign_emulator)

Each kind runs its example (``examples/*_obstacle.toml``) in the pure simulator (mission.simulate: the app's
control step, true native dynamics, RK4 at 1 kHz) in the variants of :data:`bench.campaign_scenarios.VARIANTS`:

* ``truth``: the filter sees the true obstacle state and the exact vehicle state: the Theorem's premises, so
  forward invariance is asserted (``truth-always``: every row on from t = 0, the quadrotor; ``truth-sensing3``:
  the diff drive with a 3 m sensing radius);
* ``estimated``: the obstacles reach the filter the app's way, 120 Hz mocap samples with 5 mm noise and 5 %
  dropout through mission.tracks.ObstacleHub (plausibility gate, recursive estimator, model "auto"), and the
  measured vehicle state is noisy (position and velocity / speed);

every episode with 1-3 simultaneous obstacles of mixed motions (constant velocity, circle, waypoints, static),
each verified to collide without the filter, and the matched disturbance at the bound (bang-bang,
||d||_inf = d_bar at every instant). See bench.campaign_scenarios for the exact definitions.

Reported per variant and per kind: episodes, collisions (true clearance < 0 at any 1 kHz physics step; each
with its seed, replayable), minimum true clearance, fallback ticks by SafetyResult.fallback_reason, and the
invariance monitor over the claimed ticks (after a tick whose QP was solved and verified, rows on and not
recovering, once h >= 0): min h and violations (h < -1e-6) of the filter's own h and of the true h; with the
estimator and noisy states the Theorem's premises do not hold, so those numbers are measured, not claimed.
Also the largest ProxSuite iteration count against its documented bound, the rovers' state limits on the true
state, and the CPU (process time, summed over the workers) and wall time. Episodes run one at a time per
worker process (``--workers``, default 2), in chunks of 10, the chunks interleaved over the variants; with
``--save FILE`` every finished chunk is appended to FILE (JSON lines) at once, so a run stopped early keeps its
episodes (every variant covered) and ``--summarize`` tabulates them.

With --json the LAST line is one JSON object: {"kinds": {kind: summary}, "variants": {name: summary}, ...}.
Exit status 1 if any collision, asserted invariance violation, state-limit violation or iteration-bound
excess was found (all of them are printed with their seeds).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import subprocess
import sys
import time
from collections import Counter
from typing import Any, Iterable, Sequence

from bench.campaign_scenarios import BY_NAME, VARIANTS, Prepared, Variant, collision_courses, prepare, run_episode

KINDS = ("quadrotor", "ackermann", "diffdrive")
CHUNK = 10
QUICK_EPISODES = 30      # per kind with --quick
FULL_EPISODES = 1000     # per kind by default

_PREPARED: dict[str, Prepared] = {}


def _prep(name: str) -> Prepared:
    if name not in _PREPARED:
        _PREPARED[name] = prepare(BY_NAME[name])
    return _PREPARED[name]


def _init_worker() -> None:
    from control.safety import compile_kernels

    compile_kernels()


def run_chunk(unit: tuple[str, int, int]) -> dict[str, Any]:
    """One work unit: the first ``n`` collision courses of chunk ``chunk`` of a variant, each simulated alone."""
    name, chunk, n = unit
    c0 = time.process_time()
    prep = _prep(name)
    courses, drawn, traps = collision_courses(prep, chunk, n)
    free_cpu = time.process_time() - c0
    scores = []
    for seed, ep, free in courses:
        s = run_episode(prep, seed, ep)
        s["free_clearance_m"] = free
        scores.append(s)
    return {"variant": name, "chunk": chunk, "drawn": drawn, "traps": traps, "free_cpu_s": free_cpu, "episodes": scores,
            "cpu_s": time.process_time() - c0}


# ------------------------------------------------------------------------------------------------ plan
def plan(kinds: Sequence[str], episodes_per_kind: int) -> dict[str, list[tuple[str, int, int]]]:
    """kind -> work units; a kind's episodes are split over its variants in proportion to their full counts."""
    out: dict[str, list[tuple[str, int, int]]] = {}
    for kind in kinds:
        vs = [v for v in VARIANTS if v.kind == kind]
        total = sum(v.episodes for v in vs)
        counts = [max(1, round(episodes_per_kind * v.episodes / total)) for v in vs]
        counts[-1] = max(1, episodes_per_kind - sum(counts[:-1]))
        per_variant = [[(v.name, c, min(CHUNK, n - c * CHUNK)) for c in range(math.ceil(n / CHUNK))]
                       for v, n in zip(vs, counts)]
        # interleaved (round robin over the variants): a run stopped early has covered every variant
        units = []
        for i in range(max(len(u) for u in per_variant)):
            units.extend(u[i] for u in per_variant if i < len(u))
        out[kind] = units
    return out


# ------------------------------------------------------------------------------------------------ aggregate
def _min(values: Iterable[float]) -> float:
    return min((v for v in values if v is not None), default=math.inf)


def aggregate(scores: Sequence[dict[str, Any]], variants: Sequence[Variant], extra: dict[str, Any]) -> dict[str, Any]:
    """Summary of a set of episode scores (one variant, or a kind's variants together)."""
    reasons: Counter[str] = Counter()
    actions: Counter[str] = Counter()
    for s in scores:
        reasons.update(s["fallback_reasons"])
        actions.update(s["fallback_actions"])
    asserted = [s for s in scores if BY_NAME[s["variant"]].invariance_asserted]
    collisions = [s for s in scores if s["collided"]]
    limits: Counter[str] = Counter()      # exact-state episodes: the filter keeps the true state in its limits
    noisy_excess: dict[str, float] = {}   # noisy-state episodes: it keeps the MEASURED state there; the true one
    for s in scores:                      # may be outside by about the measurement noise
        if BY_NAME[s["variant"]].state_noise == (0.0, 0.0):
            limits.update({k: v for k, v in s["limit_violations"].items() if v})
        else:
            for k, v in s["limit_excess"].items():
                noisy_excess[k] = max(noisy_excess.get(k, 0.0), v)
    over_bound = [s for s in scores if s["max_iterations"] > s["iteration_bound"]]
    return {
        "episodes": len(scores),
        "obstacles": dict(sorted(Counter(s["obstacles"] for s in scores).items())),
        "motions": dict(Counter(m for s in scores for m in s["motions"])),
        "ticks": sum(s["ticks"] for s in scores),
        "collisions": len(collisions),
        "collision_seeds": [{"variant": s["variant"], "seed": s["seed"], "min_clearance_m": s["min_clearance_m"],
                             "t_s": s["min_clearance_t_s"], "obstacle": s["min_clearance_obstacle"]}
                            for s in collisions],
        "min_clearance_m": _min(s["min_clearance_m"] for s in scores),
        "min_clearance_seed": min(scores, key=lambda s: s["min_clearance_m"])["seed"] if scores else None,
        "filter_active_episodes": sum(s["filter_active"] for s in scores),
        "fallback_ticks": sum(s["fallback_ticks"] for s in scores),
        "fallback_episodes": sum(1 for s in scores if s["fallback_ticks"]),
        "fallback_reasons": dict(reasons.most_common()),
        "fallback_actions": dict(actions.most_common()),
        "recovering_ticks": sum(s["recovering_ticks"] for s in scores),
        "claimed_ticks": sum(s["claimed_ticks"] for s in scores),
        "corner_ticks": sum(s["corner_ticks"] for s in scores),
        "min_h_claimed": _min(s["min_h_claimed"] for s in scores),
        "violations": sum(s["violations"] for s in scores),
        "violation_episodes": sum(1 for s in scores if s["violations"]),
        "min_h_true_claimed": _min(s["min_h_true_claimed"] for s in scores),
        "violations_true": sum(s["violations_true"] for s in scores),
        "invariance_asserted_episodes": len(asserted),
        "asserted_violations": sum(s["violations"] + s["violations_true"] for s in asserted),
        "asserted_violation_seeds": [{"variant": s["variant"], "seed": s["seed"], "min_h": s["min_h_claimed"]}
                                     for s in asserted if s["violations"] or s["violations_true"]],
        "max_iterations": max((s["max_iterations"] for s in scores), default=0),
        "iteration_bound": max((s["iteration_bound"] for s in scores), default=0),
        "iteration_bound_exceeded_seeds": [s["seed"] for s in over_bound],
        "limit_violations": dict(limits),
        "limit_excess_noisy_state": noisy_excess,
        "disturbance_at_bound": all(s["d_at_bound"] for s in scores),
        "track_samples_rejected": sum(s["track_rejected"] for s in scores),
        "track_samples_accepted": sum(s["track_accepted"] for s in scores),
        "episode_cpu_s": sum(s["cpu_s"] for s in scores),
        **extra,
    }


def findings(summary: dict[str, Any]) -> list[str]:
    """What a campaign must not find (non-empty: exit status 1, the tests fail)."""
    out = []
    if summary["collisions"]:
        out.append(f"{summary['collisions']} collisions: {summary['collision_seeds'][:10]}")
    if summary["asserted_violations"]:
        out.append(f"{summary['asserted_violations']} invariance violations where the Theorem's premises hold: "
                   f"{summary['asserted_violation_seeds'][:10]}")
    if summary["limit_violations"]:
        out.append(f"state limits violated (ticks): {summary['limit_violations']}")
    if summary["iteration_bound_exceeded_seeds"]:
        out.append(f"ProxSuite iterations above the bound in seeds {summary['iteration_bound_exceeded_seeds'][:10]}")
    if not summary["disturbance_at_bound"]:
        out.append("the disturbance was not at the bound at every tick")
    return out


# ------------------------------------------------------------------------------------------------ run
def run_campaign(kinds: Sequence[str] = KINDS, episodes_per_kind: int = FULL_EPISODES, workers: int = 2,
                 progress: bool = False, save: str | None = None, resume: bool = False) -> dict[str, Any]:
    """Run the campaign; returns {"kinds": {kind: summary}, "variants": {name: summary}, "machine": ...}.

    ``save``: append every finished work unit (its episode scores) to this JSON-lines file as it arrives, so a
    run that is stopped keeps what it did (``--summarize FILE`` tabulates it). ``resume``: skip the units already in
    ``save`` (a stopped run continued; the returned summary covers the new units, ``--summarize`` all of them)."""
    units = plan(kinds, episodes_per_kind)
    if resume and save and os.path.exists(save):
        with open(save, encoding="utf-8") as f:
            done_units = {(r["variant"], r["chunk"]) for r in map(json.loads, filter(str.strip, f))}
        units = {k: [u for u in us if (u[0], u[1]) not in done_units] for k, us in units.items()}
    sink = open(save, "a", encoding="utf-8") if save else None
    load0 = os.getloadavg()
    pool = None
    if workers > 1:
        pool = multiprocessing.get_context("spawn").Pool(workers, initializer=_init_worker)
    else:
        _init_worker()
    by_variant: dict[str, list[dict[str, Any]]] = {}
    variant_extra: dict[str, Counter[str]] = {}
    kinds_out: dict[str, Any] = {}
    t_all = time.perf_counter()
    try:
        for kind in kinds:
            if not units[kind]:  # resumed: every unit of this kind is already saved
                continue
            w0 = time.perf_counter()
            w0_unix = time.time()
            mapper = pool.imap_unordered(run_chunk, units[kind]) if pool is not None else map(run_chunk, units[kind])
            kind_scores: list[dict[str, Any]] = []
            kind_cpu = 0.0
            done = 0
            for res in mapper:
                if sink is not None:
                    sink.write(json.dumps(_finite({"kind": kind, "kind_start_unix": w0_unix, "unix": time.time(),
                                                   **res}), allow_nan=False) + "\n")
                    sink.flush()
                by_variant.setdefault(res["variant"], []).extend(res["episodes"])
                ex = variant_extra.setdefault(res["variant"], Counter())
                ex.update({"candidates": res["drawn"], "traps": res["traps"]})
                ex["free_cpu_s"] += res["free_cpu_s"]
                ex["cpu_s"] += res["cpu_s"]
                kind_cpu += res["cpu_s"]
                kind_scores.extend(res["episodes"])
                done += len(res["episodes"])
                if progress:
                    print(f"  {kind}: {done} episodes, {sum(s['collided'] for s in kind_scores)} collisions "
                          f"({time.perf_counter() - w0:.0f} s)", file=sys.stderr, flush=True)
            wall = time.perf_counter() - w0
            kv = [v for v in VARIANTS if v.kind == kind]
            cand = sum(variant_extra[v.name]["candidates"] for v in kv if v.name in variant_extra)
            traps = sum(variant_extra[v.name]["traps"] for v in kv if v.name in variant_extra)
            kinds_out[kind] = aggregate(kind_scores, kv, {"candidates": cand, "traps": traps, "cpu_s": kind_cpu,
                                                          "wall_s": wall})
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        if sink is not None:
            sink.close()
    return summarize(by_variant, variant_extra, kinds_out, workers, load0, time.perf_counter() - t_all)


def summarize(by_variant: dict[str, list[dict[str, Any]]], variant_extra: dict[str, Counter[str]],
              kinds_out: dict[str, Any], workers: int, load0: Sequence[float], wall_s: float) -> dict[str, Any]:
    variants_out = {}
    for name, scores in by_variant.items():
        scores.sort(key=lambda s: s["seed"])
        ex = variant_extra[name]
        variants_out[name] = aggregate(scores, [BY_NAME[name]], {
            "candidates": int(ex["candidates"]), "traps": int(ex["traps"]), "free_cpu_s": float(ex["free_cpu_s"]), "cpu_s": float(ex["cpu_s"]),
            "description": BY_NAME[name].describe(), "invariance_asserted": BY_NAME[name].invariance_asserted})
    return {"kinds": kinds_out, "variants": dict(sorted(variants_out.items(), key=lambda kv: _order(kv[0]))),
            "machine": {"cpus": os.cpu_count(), "workers": workers, "loadavg_start": list(load0),
                        "loadavg_end": list(os.getloadavg()), "wall_s": wall_s}}


def _unfinite(o: Any, key: str = "") -> Any:
    """Inverse of _finite for the minima a saved score carries (None was +inf: no value)."""
    if isinstance(o, dict):
        return {k: _unfinite(v, k) for k, v in o.items()}
    if o is None and key.startswith("min_"):
        return math.inf
    return o


def load_saved(paths: Sequence[str]) -> dict[str, Any]:
    """The summary of the work units saved by ``run_campaign(save=...)`` in one or more JSON-lines files
    (several runs, e.g. one process per kind; a unit saved twice counts once). A kind's wall time is the span
    from the start of its first run to its last saved unit (summed over runs of it in different files)."""
    seen: set[tuple[str, int]] = set()
    by_variant: dict[str, list[dict[str, Any]]] = {}
    variant_extra: dict[str, Counter[str]] = {}
    by_kind: dict[str, list[dict[str, Any]]] = {}
    kind_cpu: Counter[str] = Counter()
    span: dict[tuple[str, str, float], float] = {}   # (file, kind, run start) -> last unit's time
    for path in paths:
        with open(path, encoding="utf-8") as f:
            for line in f:
                if not line.strip():
                    continue
                res = _unfinite(json.loads(line))
                if (res["variant"], res["chunk"]) in seen:
                    continue
                seen.add((res["variant"], res["chunk"]))
                by_variant.setdefault(res["variant"], []).extend(res["episodes"])
                ex = variant_extra.setdefault(res["variant"], Counter())
                ex.update({"candidates": res["drawn"], "traps": res["traps"]})
                ex["free_cpu_s"] += res["free_cpu_s"]
                ex["cpu_s"] += res["cpu_s"]
                by_kind.setdefault(res["kind"], []).extend(res["episodes"])
                kind_cpu[res["kind"]] += res["cpu_s"]
                key = (path, res["kind"], res["kind_start_unix"])
                span[key] = max(span.get(key, 0.0), res["unix"])
    kinds_out = {}
    for kind in (k for k in KINDS if k in by_kind):
        kv = [v for v in VARIANTS if v.kind == kind]
        ex = [variant_extra[v.name] for v in kv if v.name in variant_extra]
        kinds_out[kind] = aggregate(by_kind[kind], kv, {"candidates": sum(e["candidates"] for e in ex),
                                                        "traps": sum(e["traps"] for e in ex),
                                                        "cpu_s": kind_cpu[kind],
                                                        "wall_s": sum(end - k[2] for k, end in span.items()
                                                                      if k[1] == kind)})
    return summarize(by_variant, variant_extra, kinds_out, 0, os.getloadavg(),
                     sum(end - k[2] for k, end in span.items()))


def _order(name: str) -> int:
    return [v.name for v in VARIANTS].index(name)


# ------------------------------------------------------------------------------------------------ output
def _f(x: float, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and math.isinf(x)):
        return "-"
    return f"{x:.{digits}f}" if abs(x) >= 1e-3 or x == 0 else f"{x:.2e}"


def table(result: dict[str, Any]) -> str:
    head = (f"{'variant':<26} {'eps':>5} {'obst 1/2/3':>12} {'ticks':>8} {'coll':>4} {'min clr m':>9} "
            f"{'fallbk ticks (eps)':>18} {'claimed':>8} {'min h':>9} {'viol':>5} {'min h true':>10} "
            f"{'viol':>5} {'cpu s':>7}")
    lines = [head, "-" * len(head)]

    def row(label: str, s: dict[str, Any]) -> str:
        o = s["obstacles"]
        obst = "/".join(str(o.get(i, o.get(str(i), 0))) for i in (1, 2, 3))
        fb = f"{s['fallback_ticks']} ({s['fallback_episodes']})"
        return (f"{label:<26} {s['episodes']:>5} {obst:>12} {s['ticks']:>8} {s['collisions']:>4} "
                f"{_f(s['min_clearance_m']):>9} {fb:>18} {s['claimed_ticks']:>8} {_f(s['min_h_claimed']):>9} "
                f"{s['violations']:>5} {_f(s['min_h_true_claimed']):>10} {s['violations_true']:>5} "
                f"{s['cpu_s']:>7.0f}")

    for kind, ks in result["kinds"].items():
        for name, vs in result["variants"].items():
            if BY_NAME[name].kind == kind:
                mark = "" if vs["invariance_asserted"] else " *"
                lines.append(row(name + mark, vs))
        lines.append(row(f"{kind} (all)", ks))
        lines.append("")
    lines.append("* the Theorem's premises do not hold (estimated obstacles, noisy state): h is measured, not claimed")
    lines.append("")
    for kind, ks in result["kinds"].items():
        lines.append(f"{kind}: {ks['episodes']} episodes from {ks['candidates']} candidates ({ks['traps']} "
                     f"collision courses without an escape maneuver left out), "
                     f"wall {ks['wall_s']:.0f} s, CPU {ks['cpu_s']:.0f} s (episodes {ks['episode_cpu_s']:.0f} s, "
                     f"{1e3 * ks['episode_cpu_s'] / max(ks['ticks'], 1):.2f} ms per tick); max ProxSuite "
                     f"iterations {ks['max_iterations']} (bound {ks['iteration_bound']}); waypoint-corner ticks "
                     f"not claimed {ks['corner_ticks']}; recovering ticks {ks['recovering_ticks']}; "
                     f"mocap samples rejected by the gate {ks['track_samples_rejected']} of "
                     f"{ks['track_samples_rejected'] + ks['track_samples_accepted']}")
        if ks["limit_excess_noisy_state"]:
            lines.append("  noisy-state variants, largest true excursion beyond a state limit (the filter holds the "
                         "measured state): " + ", ".join(f"{k} {v:.4f}" for k, v in ks["limit_excess_noisy_state"].items()))
        if ks["fallback_reasons"]:
            lines.append("  fallback ticks by reason: " + "; ".join(f"{r}: {n}" for r, n in ks["fallback_reasons"].items()))
            lines.append("  by action: " + "; ".join(f"{a}: {n}" for a, n in ks["fallback_actions"].items()))
        for s in ks["collision_seeds"]:
            lines.append(f"  COLLISION {s['variant']} seed {s['seed']}: clearance {s['min_clearance_m']:.4f} m at "
                         f"t = {s['t_s']:.2f} s ({s['obstacle']}); replay: python -m bench.campaign --replay "
                         f"{s['variant']} {s['seed']}")
        for s in ks["asserted_violation_seeds"]:
            lines.append(f"  INVARIANCE {s['variant']} seed {s['seed']}: min h {s['min_h']:.3g}")
    m = result["machine"]
    lines.append(f"machine: {m['cpus']} CPUs, {m['workers']} workers, load average {m['loadavg_start'][0]:.2f} at "
                 f"start, {m['loadavg_end'][0]:.2f} at end; total wall {m['wall_s']:.0f} s")
    return "\n".join(lines)


def _finite(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    return o


def replay(name: str, seed: int, out: str | None = None) -> dict[str, Any]:
    """One episode of a campaign again, by its seed; with ``out`` its log.csv, metrics.json and plots."""
    from bench.campaign_scenarios import free_clearance, make_episode

    prep = _prep(name)
    ep = make_episode(prep, seed)
    free = free_clearance(prep, [seed], [ep])[0]
    score = run_episode(prep, seed, ep, keep=out is not None)
    score["free_clearance_m"] = [float(c) for c in free[:len(ep.obstacles)]]
    score["obstacle_motions"] = [repr(o.motion) for o in ep.obstacles]
    if out is not None:
        from pathlib import Path

        from mission.simulate import write_run

        write_run(Path(out), score.pop("result"), extra={"variant": name, "seed": seed})
    return score


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.campaign", description=__doc__.splitlines()[0])
    ap.add_argument("--kind", action="append", choices=KINDS, help="only this vehicle kind (repeatable)")
    ap.add_argument("--episodes", type=int, default=None, metavar="N",
                    help=f"episodes per kind (default {FULL_EPISODES}; --quick: {QUICK_EPISODES})")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), metavar="W",
                    help="worker processes (default: 2, the cores of this machine)")
    ap.add_argument("--quick", action="store_true", help=f"{QUICK_EPISODES} episodes per kind")
    ap.add_argument("--json", action="store_true", help="print the summary as one JSON object on the last line")
    ap.add_argument("--load", type=int, default=0, metavar="N", help="run N CPU-bound processes beside the campaign")
    ap.add_argument("--replay", nargs=2, metavar=("VARIANT", "SEED"), help="run one episode again by its seed")
    ap.add_argument("--out", default=None, metavar="DIR", help="with --replay: write log.csv, metrics.json, plots")
    ap.add_argument("--save", default=None, metavar="FILE",
                    help="append each finished work unit's episode scores to this JSON-lines file as it arrives")
    ap.add_argument("--resume", action="store_true",
                    help="with --save: skip the work units already saved in FILE (continue a stopped run)")
    ap.add_argument("--summarize", nargs="+", default=None, metavar="FILE",
                    help="print the summary of the units saved with --save in these files (no new episodes)")
    ap.add_argument("--emulator", action="store_true",
                    help="the emulator campaign instead (bench.campaign_emulator; its own options follow)")
    args, rest = ap.parse_known_args(argv)
    if args.emulator:
        from bench import campaign_emulator

        passthrough = [*rest, *(["--json"] if args.json else []), *(["--quick"] if args.quick else []),
                       *(["--workers", str(args.workers)]), *(["--episodes", str(args.episodes)] if args.episodes else []),
                       *(["--load", str(args.load)] if args.load else []),
                       *(["--save", args.save] if args.save else []),
                       *(["--summarize", *args.summarize] if args.summarize else [])]
        return campaign_emulator.main(passthrough)
    if rest:
        ap.error(f"unrecognized arguments: {' '.join(rest)}")
    if args.replay:
        name, seed = args.replay
        if name not in BY_NAME:
            ap.error(f"--replay: unknown variant {name!r}; known: {', '.join(BY_NAME)}")
        score = replay(name, int(seed), args.out)
        print(json.dumps(_finite(score), indent=1))
        return 1 if score["collided"] else 0
    if args.summarize:
        result = load_saved(args.summarize)
        print(table(result))
        bad = [f"{k}: {f}" for k, s in result["kinds"].items() for f in findings(s)]
        for b in bad:
            print("FOUND", b)
        if args.json:
            print(json.dumps(_finite(result), allow_nan=False))
        return 1 if bad else 0
    n = args.episodes if args.episodes is not None else (QUICK_EPISODES if args.quick else FULL_EPISODES)
    if n < 1 or args.workers < 1:
        ap.error("--episodes and --workers must be >= 1")
    kinds = tuple(args.kind) if args.kind else KINDS
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.load)]
    try:
        result = run_campaign(kinds, n, args.workers, progress=True, save=args.save, resume=args.resume)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    result["machine"]["load_processes"] = args.load
    print(table(result))
    bad = [f"{k}: {f}" for k, s in result["kinds"].items() for f in findings(s)]
    for b in bad:
        print("FOUND", b)
    if args.json:
        print(json.dumps(_finite(result), allow_nan=False))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
