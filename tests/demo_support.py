"""The demo mission flown in the pure simulator as the app sequences it, for any time at which the app is ready.

The demo's obstacles move on the emulator's clock from its start, and a vehicle starts when the app is ready
(later on a slow machine or on a first run, which compiles the filter's kernels), so the demo must hold its
verdicts for every start time, not only for the one of the machine it was written on. ``fly_from_ready`` models
what mission.sequencer does per vehicle and ready time T:

* it waits on the ground while a tracked obstacle could reach it before the filter has it (the same
  ``arming_threat`` over the same horizon, on the true obstacle states);
* from the arm time on, the takeoff and the mode switch are the autopilot's: ``touch_on_ground`` reports any
  obstacle touching the vehicle at its spawn point over that horizon;
* then it flies in the pure simulator (the demo emulator's physics rate) from rest at its spawn point, the
  quadrotor first held there under the filter for the prestream and the mode switch (control.reference.HeldUntil),
  the rovers at rest until tracking starts (brake setpoints while nothing closes in: the arming check saw to that).

Obstacles are shifted as the demo's side-by-side comparison shifts them (mission.demo.shifted_obstacles).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import numpy as np

from control.reference import HeldUntil
from mission.config import MissionConfig, VehicleConfig
from mission.demo import shifted_obstacles
from mission.inprocess import spawn_pose
from mission.sequencer import ARM_CLEARANCE_M, TAKEOFF_CLIMB_MPS, arming_horizon_s
from mission.simulate import SimResult, episode_from_config, simulate_batch
from mission.tick import arming_threat

#: fly_demo's emulator physics rate
DEMO_PHYSICS_HZ = 200.0


@dataclasses.dataclass
class Sweep:
    """One vehicle flown from each ready time: arm times, tracking starts (emulator clock), the first ground touch
    (ready time, time, gap; None if none) and the simulation of every episode (``result``, batch index = ready
    index)."""

    vehicle: VehicleConfig
    ready_s: tuple[float, ...]
    arm_s: tuple[float, ...]
    start_s: tuple[float, ...]
    touch_on_ground: tuple[float, float, float] | None
    result: SimResult

    def verdicts(self) -> list[dict[str, Any]]:
        """metrics.json with its verdict, per ready time."""
        prm = self.vehicle.metrics_params()
        return [self.result.verdict(b, prm) for b in range(len(self.ready_s))]


def fly_from_ready(cfg: MissionConfig, vehicle: str, ready_s: Sequence[float], duration_s: float | None = None,
                   seed: int | None = None) -> Sweep:
    """Fly ``vehicle`` of ``cfg`` from each ready time (module docstring); ``duration_s``: of tracking (None: the
    mission's)."""
    v = cfg.vehicle(vehicle)
    motions = [(o.name, o.radius_m, o.make_motion()) for o in cfg.obstacles]

    def obstacles_at(t: float) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
        states = [m.state(t) for _, _, m in motions]
        return ([n for n, _, _ in motions], np.array([s[0] for s in states], float),
                np.array([s[1] for s in states], float), np.array([r for _, r, _ in motions]))

    run = dataclasses.replace(cfg.run, physics_rate_hz=DEMO_PHYSICS_HZ)
    (x, y, _), yaw = spawn_pose(v)
    p0 = np.array([x, y])
    model, reference = v.make_model(), v.make_reference()
    horizon = arming_horizon_s(v.kind, v.altitude_m, cfg.app.prestream_s)
    climb_s = v.altitude_m / TAKEOFF_CLIMB_MPS if v.kind == "quadrotor" else 0.0
    hold_s = cfg.app.prestream_s + 0.2  # the prestream and the mode switch's acknowledgement
    episodes, arms, starts = [], [], []
    touch: tuple[float, float, float] | None = None
    for ready in ready_s:
        t_arm = float(ready)
        while arming_threat(*obstacles_at(t_arm), p0, v.radius_m, horizon, ARM_CLEARANCE_M):
            t_arm += 0.05
            if t_arm - ready > cfg.app.takeoff_timeout_s:
                raise AssertionError(f"{v.name}: not arming within takeoff_timeout_s from ready time {ready} s")
        for t in np.arange(t_arm, t_arm + horizon, 0.02):  # on the ground / climbing above the spawn point
            _, p, _, r = obstacles_at(float(t))
            gap = float((np.hypot(*(p - p0).T) - r - v.radius_m).min())
            if gap <= 0.0 and touch is None:
                touch = (float(ready), float(t), gap)
        t0 = t_arm + climb_s + (0.0 if v.kind == "quadrotor" else hold_s)  # the rovers wait at rest
        ep = episode_from_config(shifted_obstacles(cfg, t0), v, model, reference)
        episodes.append(dataclasses.replace(ep, x0=model.state_from_pose(p0, yaw, 0.0, 0.0)))
        arms.append(t_arm)
        starts.append(t0)
    ref = HeldUntil(reference, p0, hold_s) if v.kind == "quadrotor" else reference
    res = simulate_batch(v, run, episodes, duration_s=duration_s, mocap=cfg.mocap, model=model, reference=ref,
                         vertical_margin_m=cfg.tracks.vertical_margin_m, seed=seed)
    return Sweep(v, tuple(float(r) for r in ready_s), tuple(arms), tuple(starts), touch, res)


def worst_clearance(sweep: Sweep) -> list[float]:
    """Per ready time, the smallest true clearance over the flight (inf without obstacles)."""
    c = np.where(np.isnan(sweep.result.clearance), np.inf, sweep.result.clearance)
    return [float(v) if math.isfinite(v) else math.inf for v in c.min(axis=(1, 2))]
