"""The emulator fleet file of a mission: what ``coneguard sitl --fleet FILE`` needs to emulate its vehicles.

The emulator (sitl/) does not know missions; a child-process emulator (mission.emulator_process) gets a
fleet file (``sitl.fleet``: vehicles, scripted obstacles, the mocap) written from the mission here, the
same physics the in-process emulator (mission.inprocess) gives each vehicle: its kind and flavour, its
spawn pose, limits, geometry, disturbance and noise (mission.inprocess.sim_params), its autopilot
parameters, and the mission's scripted obstacles and mocap settings.
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Mapping, Sequence

from mission.config import MissionConfig, VehicleConfig

#: The fields of a fleet vehicle table given at vehicle level (sitl.fleet); the rest go in [vehicles.sim].
_VEHICLE_LEVEL_SIM = ("d_bar", "noise_p_std_m", "noise_v_std_mps", "seed")


def assign_system_ids(vehicles: Sequence[VehicleConfig]) -> dict[str, int]:
    """Mission vehicle name -> system id: its configured one, else the lowest free id (as the in-process emulator)."""
    used = {v.system_id for v in vehicles if v.system_id}
    out: dict[str, int] = {}
    next_id = 1
    for v in vehicles:
        sysid = v.system_id
        if not sysid:
            while next_id in used:
                next_id += 1
            sysid = next_id
            used.add(sysid)
        out[v.name] = sysid
    return out


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string (JSON's escapes are TOML's)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} {value!r} to a fleet file")


def _table(lines: list[str], header: str, items: Mapping[str, Any]) -> None:
    lines.append(header)
    for k, v in items.items():
        if v is None:
            continue
        lines.append(f"{k} = {_toml_value(v)}")
    lines.append("")


def obstacle_motion_spec(o: Any) -> dict[str, Any] | None:
    """A mission obstacle's scripted motion as a fleet ``[[obstacles]]`` motion table (None: not scripted)."""
    if o.source != "scripted":
        return None
    spec = dict(o.motion_spec())
    if spec.get("motion") == "waypoints" and len(spec.get("points_enu_m", ())) < 2:
        spec = {"motion": "static", "p_enu_m": list(spec["points_enu_m"][0])}  # one waypoint: it stands there
    return {k: (list(map(list, v)) if k == "points_enu_m" else list(v) if isinstance(v, tuple) else v)
            for k, v in spec.items()}


def fleet_toml(cfg: MissionConfig, vehicles: Sequence[VehicleConfig], ports: Mapping[str, int],
               system_ids: Mapping[str, int], *, mocap_listen: str, physics_rate_hz: float = 200.0,
               mocap_format: str = "json", sim_overrides: Mapping[str, Mapping[str, Any]] | None = None,
               vehicle_params: Mapping[str, Mapping[str, float]] | None = None, mocap: bool = True,
               obstacles: bool = True) -> str:
    """The fleet TOML (sitl.fleet) for ``vehicles`` of ``cfg``: ports and system ids by mission vehicle name
    (port 0: the emulator binds any free port and reports it), the mocap listening on ``mocap_listen`` (a
    ``tcp/127.0.0.1:PORT`` endpoint, port 0 likewise); ``obstacles``: its mocap
    publishes the scripted obstacles too (one emulator of several does)."""
    from mission.inprocess import sim_params, spawn_pose
    from sitl.vehicle import SimVehicleParams

    defaults = {f.name: f.default for f in dataclasses.fields(SimVehicleParams)}
    lines = ["# written by mission.emulator_fleet from the mission " + json.dumps(cfg.source), ""]
    m = cfg.mocap
    if mocap:
        _table(lines, "[mocap]", {"listen": [mocap_listen], "rate_hz": float(m.rate_hz),
                                  "noise_std_m": float(m.position_noise_std_m), "dropout": float(m.dropout),
                                  "format": mocap_format, "seed": int(cfg.run.seed)})
    index = {v.name: i for i, v in enumerate(cfg.vehicles)}
    for v in vehicles:
        i = index[v.name]
        params = sim_params(v, cfg.run.seed + i, max(physics_rate_hz, 200.0), (sim_overrides or {}).get(v.name))
        p0, yaw0 = spawn_pose(v)
        top: dict[str, Any] = {"name": v.body, "kind": v.kind, "autopilot": v.autopilot,
                               "system_id": int(system_ids[v.name]), "instance": i, "port": int(ports[v.name]),
                               "p_enu_m": [float(c) for c in p0], "yaw_enu_rad": float(yaw0)}
        if v.radius_m > 0:
            top["radius_m"] = float(v.radius_m)
        for k in _VEHICLE_LEVEL_SIM:
            top[k] = getattr(params, k)
        _table(lines, "[[vehicles]]", top)
        sim = {f: getattr(params, f) for f in defaults
               if f not in ("kind", *_VEHICLE_LEVEL_SIM) and getattr(params, f) != defaults[f]}
        if sim:
            _table(lines, "[vehicles.sim]", sim)
        ap = dict((vehicle_params or {}).get(v.name, {}))
        if ap:
            _table(lines, "[vehicles.params]", {k: float(x) for k, x in ap.items()})
    for o in cfg.obstacles if obstacles else ():
        spec = obstacle_motion_spec(o)
        if spec is None:
            continue
        _table(lines, "[[obstacles]]", {"name": o.name, "radius_m": float(o.radius_m), **spec})
    return "\n".join(lines) + "\n"
