"""The geofence in a mission: config ([geofence] per mission, [vehicles.geofence] per vehicle), the load-time check
that the fence holds the reference, and `coneguard simulate` with the fence rows in the filter.

The scene is the control-level fence campaign's (tests/test_geofence.py) in a case file: a vehicle on a straight
lane along +x, its disk 0.15 m from the keep-in box's upper wall, and an obstacle from below heading up (and against
the car, along the quadrotor's motion) that crosses the lane where the vehicle is at T_HIT_S. Without the fence rows the dodge
leaves the region; with them the true disk never does (checked at every physics step), and the obstacle is never
touched outside a flagged fallback.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mission.cli import main
from mission.config import ConfigError, parse_config
from mission.simulate import fence_clearance_of, run_case
from tests.mission_support import mission, vehicle

LANE_CLEAR_M, T_HIT_S = 0.15, 4.0
SPEED = {"quadrotor": 0.8, "ackermann": 1.0}
#: the obstacle's heading: the holonomic quadrotor lets an obstacle from ahead pass by braking, so its obstacle comes
#: from behind (45 deg, up and along); the car's from ahead (135 deg, up and against), as in the control campaign
HEADING = {"quadrotor": 45.0, "ackermann": 135.0}


def lane_case(kind: str, *, fence: bool = True, obstacle_speed_mps: float = 0.6, hit_dy_m: float = -0.05,
              heading_deg: float | None = None) -> dict[str, Any]:
    """A case file (as a dict) of the lane scene for one vehicle kind."""
    v = SPEED[kind]
    heading_deg = HEADING[kind] if heading_deg is None else heading_deg
    radius = 0.2
    hit = np.array([v * T_HIT_S, hit_dy_m])
    d = np.array([math.cos(math.radians(heading_deg)), math.sin(math.radians(heading_deg))])
    doc: dict[str, Any] = {
        "version": 1, "name": f"fence_lane_{kind}",
        "run": {"duration_s": 9.0, "control_rate_hz": 50.0, "physics_rate_hz": 1000.0, "seed": 5},
        "safety": {"d_bar": 0.1, "sensing_radius_m": 1.5},
        "vehicles": [{
            "name": "v", "kind": kind, "radius_m": radius,
            "limits": ({"v_max_mps": 2.0, "accel_max_mps2": 3.0} if kind == "quadrotor" else
                       {"v_min_mps": 0.25, "v_max_mps": 3.0, "accel_max_mps2": 3.0, "steer_max_rad": 0.4}),
            "controller": {"K": 1.0},
            "reference": {"type": "spline", "waypoints_enu_m": [[0.0, 0.0], [8.0, 0.0], [16.0, 0.0]],
                          "speed_mps": v, "loop": False},
            "disturbance": {"d_bar": 0.1},
        }],
        "obstacles": [{"name": "walker", "radius_m": 0.3, "motion": "constant_velocity",
                       "p0_enu_m": list(hit - obstacle_speed_mps * T_HIT_S * d),
                       "v_enu_mps": list(obstacle_speed_mps * d), "estimator": "truth"}],
    }
    if fence:
        doc["geofence"] = {"keep_in_box_min_enu_m": [-2.0, -2.5], "keep_in_box_max_enu_m": [18.0, radius + LANE_CLEAR_M]}
    return doc


def test_a_fence_that_does_not_hold_the_reference_is_refused_naming_the_key(tmp_path: Path) -> None:
    box = {"keep_in_box_min_enu_m": [-1.1, -1.1], "keep_in_box_max_enu_m": [1.1, 1.1]}   # the circle's disk: 0.1 m
    with pytest.raises(ConfigError, match=r"vehicles\[0\]\.geofence\.keep_in_box_min_enu_m: does not contain "
                                          r"vehicle 'q''s reference"):
        mission([vehicle("q", "quadrotor", "px4", (0.0, 0.0), geofence=box)], log_dir=tmp_path)
    poly = {"keep_in_polygon_enu_m": [[-1.1, -1.1], [1.1, -1.1], [1.1, 1.1], [-1.1, 1.1]]}
    with pytest.raises(ConfigError, match=r"^.*: geofence\.keep_in_polygon_enu_m: does not contain"):
        mission([vehicle("q", "quadrotor", "px4", (0.0, 0.0))], log_dir=tmp_path, geofence=poly)
    keep_out = {"keep_in_box_min_enu_m": [-3, -3], "keep_in_box_max_enu_m": [3, 3],
                "keep_out_polygons_enu_m": [[[0.9, -0.2], [1.5, -0.2], [1.5, 0.2]]]}
    with pytest.raises(ConfigError, match=r"geofence\.keep_out_polygons_enu_m: a keep-out polygon is on"):
        mission([vehicle("q", "quadrotor", "px4", (0.0, 0.0))], log_dir=tmp_path, geofence=keep_out)
    with pytest.raises(ConfigError, match=r"vehicles\[0\]\.initial\.p_enu_m"):
        mission([vehicle("q", "quadrotor", "px4", (0.0, 0.0), initial={"p_enu_m": [2.9, 0.0]})], log_dir=tmp_path,
                geofence={"keep_in_box_min_enu_m": [-3, -3], "keep_in_box_max_enu_m": [3, 3]})
    # a vehicle's own table replaces the mission's: the mission's too-small box does not apply to it
    ok = mission([vehicle("q", "quadrotor", "px4", (0.0, 0.0), geofence={"keep_in_box_min_enu_m": [-2, -2],
                                                                          "keep_in_box_max_enu_m": [2, 2]})],
                 log_dir=tmp_path, geofence=box)
    assert ok.vehicles[0].make_geofence().contains([1.0, 0.0], 0.25)
    # `coneguard check` refuses the file (exit 2, a file that does not load) and names the key
    bad = tmp_path / "bad.toml"
    bad.write_text(_toml(lane_case("quadrotor", fence=False) | {
        "geofence": {"keep_in_box_min_enu_m": [-2.0, -2.5], "keep_in_box_max_enu_m": [18.0, 0.2]}}))
    assert main(["check", str(bad)]) == 2
    good = tmp_path / "good.toml"
    good.write_text(_toml(lane_case("quadrotor")))
    assert main(["check", str(good)]) == 0


def _toml(doc: dict[str, Any]) -> str:
    """A minimal TOML writer for the case dicts above (tables, arrays of tables, numbers, strings, lists)."""
    def val(x: Any) -> str:
        if isinstance(x, bool):
            return "true" if x else "false"
        if isinstance(x, str):
            return f'"{x}"'
        if isinstance(x, (list, tuple, np.ndarray)):
            return "[" + ", ".join(val(y) for y in x) + "]"
        return repr(float(x)) if isinstance(x, (float, np.floating)) else str(x)

    def inline(d: dict[str, Any]) -> str:
        return "{ " + ", ".join(f"{k} = {inline(v) if isinstance(v, dict) else val(v)}" for k, v in d.items()) + " }"

    lines = [f"{k} = {val(v)}" for k, v in doc.items() if not isinstance(v, (dict, list))]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            lines += [f"{a} = {inline(b) if isinstance(b, dict) else val(b)}" for a, b in v.items()]
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines.append(f"[[{k}]]")
                lines += [f"{a} = {inline(b) if isinstance(b, dict) else val(b)}" for a, b in item.items()]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("kind", ["quadrotor", "ackermann"])
def test_simulate_keeps_the_vehicle_inside_while_an_obstacle_pushes_it_toward_the_fence(kind: str) -> None:
    cfg = parse_config(lane_case(kind), "lane")
    res = run_case(cfg)
    fence = cfg.vehicles[0].make_geofence()
    m = res.metrics()
    assert res.fence_clearance is not None
    fence_min = float(np.nanmin(res.fence_clearance[0]))          # the true disk at every physics step
    print(f"\n{kind}: min distance to the fence {fence_min:.3f} m, min clearance {m['min_clearance_m']:.3f} m, "
          f"fallback ticks {int(res.fallback[0].sum())}")
    assert fence_min >= 0.0 and m["fence_exits"] == 0 and m["min_fence_clearance_m"] >= 0.0
    contact = res.min_clearance[0] < 0.0
    assert not (contact & ~res.fallback[0]).any()                             # 0 collisions, or a flagged fallback
    # the scene is genuine: the same case without the fence rows leaves the region
    free = run_case(parse_config(lane_case(kind, fence=False), "lane-free"))
    free_min = float(fence_clearance_of(fence, cfg.vehicles[0].make_model().position(free.x[0]), 0.2).min())
    print(f"{kind} without the fence rows: min distance to the fence {free_min:.3f} m")
    assert free_min < 0.0
