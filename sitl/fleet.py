"""Fleet files for the emulator (``coneguard sitl --fleet FILE``): several vehicles, scripted
obstacles and the mocap, in one strict TOML file. ``examples/sitl_fleet.toml`` documents every key.

```toml
[mocap]                         # optional; defaults: listen tcp/127.0.0.1:7447, 120 Hz, json
listen = ["tcp/127.0.0.1:7447"]  # port 0: any free port, in the emulator's ready record
rate_hz = 120.0
noise_std_m = 0.0
dropout = 0.0
format = "json"                 # or "cdr" (ROS 2 PoseStamped on mocap/<body>/pose)

[[vehicles]]
name = "quad"                   # mocap body name (unique)
kind = "quadrotor"              # quadrotor | ackermann | diffdrive
autopilot = "px4"               # px4 | ardupilot
system_id = 1                   # unique, 1..254
instance = 0                    # port = 14540 + instance unless port is given (unique; 0 with
                                # --listen: any free port, bound by the emulator and in its ready record)
p_enu_m = [0.0, 0.0, 0.0]
yaw_enu_rad = 0.0
d_bar = 0.0                     # matched disturbance bound
noise_p_std_m = 0.0
noise_v_std_mps = 0.0
[vehicles.sim]                  # optional: any other sitl.vehicle.SimVehicleParams field
[vehicles.params]               # optional: autopilot parameters at start (checked against its table)
COM_OF_LOSS_T = 1.0

[[obstacles]]
name = "obst1"
radius_m = 0.3
motion = "circle"               # + the keys of sim.scripted.from_spec for that motion
center_enu_m = [2.5, 1.75]
path_radius_m = 0.8
omega_radps = 0.2
```

Strict: an unknown key, a wrong type or a value out of range raises :class:`FleetError` (a
ValueError) naming the file and the dotted key (``vehicles[1].system_id``).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal, Mapping

from sitl.mocap import MocapObstacle, MocapPublisher, MocapSettings, check_body_name
from sim.scripted import ObstacleMotion, from_spec
from sitl.vehicle import SimVehicleParams

PX4_BASE_PORT = 14540
Autopilot = Literal["px4", "ardupilot"]

_KINDS = ("quadrotor", "ackermann", "diffdrive")
_AUTOPILOTS = ("px4", "ardupilot")
_TOP_KEYS = {"mocap", "vehicles", "obstacles", "home"}
_MOCAP_KEYS = {"listen", "connect", "rate_hz", "noise_std_m", "dropout", "format", "seed", "publish_vehicles", "key_prefix"}
_HOME_KEYS = {"lat_deg", "lon_deg", "alt_m"}
_VEHICLE_KEYS = {"name", "kind", "autopilot", "system_id", "instance", "port", "p_enu_m", "yaw_enu_rad",
                 "radius_m", "d_bar", "noise_p_std_m", "noise_v_std_mps", "seed", "sim", "params"}
# keys at vehicle level that are SimVehicleParams fields (so they may not be repeated in [vehicles.sim])
_VEHICLE_SIM_KEYS = ("d_bar", "noise_p_std_m", "noise_v_std_mps", "seed")
_SIM_FIELDS = {f.name for f in fields(SimVehicleParams)} - {"kind"}
_MOTION_KEYS: dict[str, set[str]] = {
    "constant_velocity": {"p0_enu_m", "v_enu_mps"},
    "circle": {"center_enu_m", "path_radius_m", "omega_radps", "theta0_rad"},
    "waypoints": {"points_enu_m", "speed_mps", "loop"},
    "static": {"p_enu_m"},
}
_OBSTACLE_KEYS = {"name", "radius_m", "motion", "z_m"}


class FleetError(ValueError):
    """A fleet file is invalid; the message names the file and the dotted key."""


@dataclass(frozen=True)
class FleetVehicle:
    """One emulated vehicle of a fleet (ENU, SI)."""

    name: str
    kind: Literal["quadrotor", "ackermann", "diffdrive"]
    autopilot: Autopilot
    system_id: int
    instance: int
    port: int
    p_enu_m: tuple[float, float, float]
    yaw_enu_rad: float
    radius_m: float | None
    params: SimVehicleParams
    autopilot_params: Mapping[str, float] = field(default_factory=dict)  # checked against the firmware's table


@dataclass(frozen=True)
class FleetObstacle:
    """A scripted obstacle: its motion table is kept as given (``sim.scripted.from_spec`` builds it)."""

    name: str
    radius_m: float
    z_m: float
    motion_spec: Mapping[str, Any]

    @property
    def motion(self) -> ObstacleMotion:
        return from_spec(self.motion_spec)


@dataclass(frozen=True)
class FleetSpec:
    source: str
    vehicles: tuple[FleetVehicle, ...]
    obstacles: tuple[FleetObstacle, ...]
    mocap: MocapSettings
    home: tuple[float, float, float] | None  # (lat_deg, lon_deg, alt_m) or None: the emulator's default


# ---------------------------------------------------------------------- value checks


class _Ctx:
    def __init__(self, source: str) -> None:
        self.source = source

    def err(self, key: str, msg: str) -> FleetError:
        return FleetError(f"{self.source}: {key}: {msg}")

    def table(self, key: str, value: Any) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            raise self.err(key, f"must be a table, got {type(value).__name__}")
        return value

    def no_unknown(self, key: str, table: Mapping[str, Any], allowed: set[str]) -> None:
        for k in table:
            if k not in allowed:
                where = f"{key}.{k}" if key else k
                raise self.err(where, f"unknown key; allowed: {', '.join(sorted(allowed))}")

    def number(self, key: str, value: Any, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value)):
            raise self.err(key, f"must be a finite number, got {value!r}")
        f = float(value)
        if lo is not None and (f < lo or (lo_open and f == lo)):
            raise self.err(key, f"must be {'>' if lo_open else '>='} {lo}, got {f}")
        if hi is not None and f > hi:
            raise self.err(key, f"must be <= {hi}, got {f}")
        return f

    def integer(self, key: str, value: Any, lo: int, hi: int) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.err(key, f"must be an integer, got {value!r}")
        if not lo <= value <= hi:
            raise self.err(key, f"must be within [{lo}, {hi}], got {value}")
        return value

    def string(self, key: str, value: Any, choices: tuple[str, ...] | None = None) -> str:
        if not isinstance(value, str):
            raise self.err(key, f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.err(key, f"{value!r} is invalid; allowed: {', '.join(choices)}")
        return value

    def boolean(self, key: str, value: Any) -> bool:
        if not isinstance(value, bool):
            raise self.err(key, f"must be true or false, got {value!r}")
        return value

    def vector(self, key: str, value: Any, sizes: tuple[int, ...]) -> tuple[float, ...]:
        if not isinstance(value, (list, tuple)) or len(value) not in sizes:
            raise self.err(key, f"must be a list of {' or '.join(map(str, sizes))} numbers, got {value!r}")
        return tuple(self.number(f"{key}[{i}]", c) for i, c in enumerate(value))

    def require(self, key: str, table: Mapping[str, Any], name: str) -> Any:
        if name not in table:
            raise self.err(f"{key}.{name}", "is required")
        return table[name]


# ---------------------------------------------------------------------- sections


def _parse_mocap(c: _Ctx, raw: Any) -> MocapSettings:
    t = c.table("mocap", raw)
    c.no_unknown("mocap", t, _MOCAP_KEYS)
    kw: dict[str, Any] = {}
    for ep_key in ("listen", "connect"):
        if ep_key in t:
            eps = t[ep_key]
            if not isinstance(eps, list) or not all(isinstance(e, str) for e in eps):
                raise c.err(f"mocap.{ep_key}", f"must be a list of endpoint strings, got {eps!r}")
            kw[ep_key] = tuple(eps)
    if "rate_hz" in t:
        kw["rate_hz"] = c.number("mocap.rate_hz", t["rate_hz"], 0.0, 1000.0, lo_open=True)
    if "noise_std_m" in t:
        kw["noise_std_m"] = c.number("mocap.noise_std_m", t["noise_std_m"], 0.0, 10.0)
    if "dropout" in t:
        kw["dropout"] = c.number("mocap.dropout", t["dropout"], 0.0, 0.99)
    if "format" in t:
        kw["fmt"] = c.string("mocap.format", t["format"], ("json", "cdr"))
    if "seed" in t:
        kw["seed"] = c.integer("mocap.seed", t["seed"], 0, 2**31 - 1)
    if "publish_vehicles" in t:
        kw["publish_vehicles"] = c.boolean("mocap.publish_vehicles", t["publish_vehicles"])
    if "key_prefix" in t:
        kw["key_prefix"] = c.string("mocap.key_prefix", t["key_prefix"])
    try:
        return MocapSettings(**kw)
    except ValueError as exc:
        # the endpoint checks live in MocapSettings; name the table here
        raise c.err("mocap", str(exc)) from None


def _parse_vehicle(c: _Ctx, i: int, raw: Any) -> FleetVehicle:
    key = f"vehicles[{i}]"
    t = c.table(key, raw)
    c.no_unknown(key, t, _VEHICLE_KEYS)
    kind = c.string(f"{key}.kind", c.require(key, t, "kind"), _KINDS)
    autopilot = c.string(f"{key}.autopilot", c.require(key, t, "autopilot"), _AUTOPILOTS)
    name = c.string(f"{key}.name", t.get("name", f"{kind}{i}"))
    try:
        check_body_name(name, "vehicle name")
    except ValueError as exc:
        raise c.err(f"{key}.name", str(exc)) from None
    system_id = c.integer(f"{key}.system_id", c.require(key, t, "system_id"), 1, 254)  # 255: ground stations
    instance = c.integer(f"{key}.instance", t.get("instance", i), 0, 254)
    port = c.integer(f"{key}.port", t.get("port", PX4_BASE_PORT + instance), 0, 65535)
    if 0 < port < 1024:
        raise c.err(f"{key}.port", f"must be 0 (any free port, --listen only) or within 1024..65535, got {port}")
    p = c.vector(f"{key}.p_enu_m", t.get("p_enu_m", [0.0, 0.0, 0.0]), (2, 3))
    p3 = (p[0], p[1], p[2] if len(p) == 3 else 0.0)
    if p3[2] < 0.0:
        raise c.err(f"{key}.p_enu_m[2]", f"must be >= 0 (the ground is z = 0), got {p3[2]}")
    if kind != "quadrotor" and p3[2] != 0.0:
        raise c.err(f"{key}.p_enu_m[2]", f"a {kind} is planar: z must be 0, got {p3[2]}")
    yaw = c.number(f"{key}.yaw_enu_rad", t.get("yaw_enu_rad", 0.0), -2 * math.pi, 2 * math.pi)
    radius = None
    if "radius_m" in t:
        radius = c.number(f"{key}.radius_m", t["radius_m"], 0.0, 100.0, lo_open=True)
    sim_kw: dict[str, Any] = {}
    for k in _VEHICLE_SIM_KEYS:
        if k in t:
            sim_kw[k] = (c.integer(f"{key}.{k}", t[k], 0, 2**31 - 1) if k == "seed"
                         else c.number(f"{key}.{k}", t[k], 0.0, 1e3))
    if "sim" in t:
        sim = c.table(f"{key}.sim", t["sim"])
        c.no_unknown(f"{key}.sim", sim, _SIM_FIELDS)
        for k, v in sim.items():
            if k in sim_kw:
                raise c.err(f"{key}.sim.{k}", f"is already set as {key}.{k}")
            sim_kw[k] = v
    sim_kw.setdefault("seed", system_id)  # distinct default disturbance/noise per vehicle
    try:
        params = SimVehicleParams(kind=kind, **sim_kw)  # type: ignore[arg-type]
    except ValueError as exc:
        # SimVehicleParams names its field first: "<field> must ..."
        field_name = str(exc).split(" ", 1)[0]
        where = f"{key}.{field_name}" if field_name in _VEHICLE_SIM_KEYS else f"{key}.sim.{field_name}"
        raise c.err(where, str(exc)) from None
    ap_params: dict[str, float] = {}
    if "params" in t:
        raw = c.table(f"{key}.params", t["params"])
        for pname, pval in raw.items():
            ap_params[pname] = c.number(f"{key}.params.{pname}", pval)
        _check_autopilot_params(c, key, kind, autopilot, system_id, ap_params)
    return FleetVehicle(name, kind, autopilot, system_id, instance, port, p3, yaw, radius, params,  # type: ignore[arg-type]
                        ap_params)


def _check_autopilot_params(c: _Ctx, key: str, kind: str, autopilot: str, system_id: int,
                            values: Mapping[str, float]) -> None:
    """Each name must exist in the firmware's table and each value be in its range (before anything runs)."""
    from sitl.flavours import make_flavour
    from sitl.params import ParamError, ParamStore

    flavour = make_flavour(autopilot, kind)
    store = ParamStore(flavour.param_defs(system_id), flavour.encoding)
    for name, value in values.items():
        try:
            store.set(name, value)
        except ParamError as exc:
            raise c.err(f"{key}.params.{name}", str(exc)) from None


def _parse_motion(c: _Ctx, key: str, t: Mapping[str, Any]) -> dict[str, Any]:
    motion = c.string(f"{key}.motion", c.require(key, t, "motion"), tuple(_MOTION_KEYS))
    allowed = _MOTION_KEYS[motion]
    c.no_unknown(key, t, allowed | _OBSTACLE_KEYS)
    out: dict[str, Any] = {"motion": motion}
    optional = {"theta0_rad", "loop"}
    for k in sorted(allowed):
        if k not in t:
            if k in optional:
                continue
            raise c.err(f"{key}.{k}", f"is required for motion {motion!r}")
        v = t[k]
        kk = f"{key}.{k}"
        if k in ("p0_enu_m", "v_enu_mps", "center_enu_m", "p_enu_m"):
            out[k] = list(c.vector(kk, v, (2,)))
        elif k == "points_enu_m":
            if not isinstance(v, list) or len(v) < 2:
                raise c.err(kk, f"must be a list of at least 2 points [x, y], got {v!r}")
            out[k] = [list(c.vector(f"{kk}[{j}]", pt, (2,))) for j, pt in enumerate(v)]
        elif k == "path_radius_m":
            out[k] = c.number(kk, v, 0.0, 1e4, lo_open=True)
        elif k == "speed_mps":
            out[k] = c.number(kk, v, 0.0, 100.0)
        elif k == "omega_radps":
            out[k] = c.number(kk, v, -100.0, 100.0)
        elif k == "theta0_rad":
            out[k] = c.number(kk, v)
        elif k == "loop":
            out[k] = c.boolean(kk, v)
    return out


def _parse_obstacle(c: _Ctx, i: int, raw: Any) -> FleetObstacle:
    key = f"obstacles[{i}]"
    t = c.table(key, raw)
    name = c.string(f"{key}.name", c.require(key, t, "name"))
    try:
        check_body_name(name, "obstacle name")
    except ValueError as exc:
        raise c.err(f"{key}.name", str(exc)) from None
    radius = c.number(f"{key}.radius_m", c.require(key, t, "radius_m"), 0.0, 100.0, lo_open=True)
    z = c.number(f"{key}.z_m", t.get("z_m", 0.0), -100.0, 1000.0)
    motion = _parse_motion(c, key, t)
    try:
        from_spec(motion)
    except ValueError as exc:
        raise c.err(key, str(exc)) from None
    return FleetObstacle(name, radius, z, motion)


def parse_fleet(data: Mapping[str, Any], source: str = "<fleet>") -> FleetSpec:
    """Validate a parsed fleet table (see the module docstring); raises FleetError naming the key."""
    c = _Ctx(source)
    c.table("", data)
    c.no_unknown("", data, _TOP_KEYS)
    raw_vehicles = data.get("vehicles", [])
    if not isinstance(raw_vehicles, list) or not raw_vehicles:
        raise c.err("vehicles", "must be a non-empty array of tables ([[vehicles]])")
    vehicles = tuple(_parse_vehicle(c, i, v) for i, v in enumerate(raw_vehicles))
    raw_obstacles = data.get("obstacles", [])
    if not isinstance(raw_obstacles, list):
        raise c.err("obstacles", "must be an array of tables ([[obstacles]])")
    obstacles = tuple(_parse_obstacle(c, i, o) for i, o in enumerate(raw_obstacles))
    mocap = _parse_mocap(c, data["mocap"]) if "mocap" in data else MocapSettings()
    home = None
    if "home" in data:
        h = c.table("home", data["home"])
        c.no_unknown("home", h, _HOME_KEYS)
        home = (c.number("home.lat_deg", c.require("home", h, "lat_deg"), -90.0, 90.0),
                c.number("home.lon_deg", c.require("home", h, "lon_deg"), -180.0, 180.0),
                c.number("home.alt_m", h.get("alt_m", 0.0), -500.0, 9000.0))
    # uniqueness across the fleet: MAVSDK merges equal system ids; equal ports cannot bind; mocap keys clash
    for attr, what in (("system_id", "system_id"), ("port", "port"), ("name", "name")):
        seen: dict[Any, int] = {}
        for i, v in enumerate(vehicles):
            val = getattr(v, attr)
            if attr == "port" and val == 0:
                continue  # any free port: the emulator binds each one itself (listen mode)
            if val in seen:
                raise c.err(f"vehicles[{i}].{what}", f"{val!r} is already used by vehicles[{seen[val]}]")
            seen[val] = i
    names = {v.name: f"vehicles[{i}]" for i, v in enumerate(vehicles)}
    for i, o in enumerate(obstacles):
        if o.name in names:
            raise c.err(f"obstacles[{i}].name", f"{o.name!r} is already used by {names[o.name]}")
        names[o.name] = f"obstacles[{i}]"
    return FleetSpec(source, vehicles, obstacles, mocap, home)


def load_fleet(path: str | Path) -> FleetSpec:
    """Read and validate a fleet TOML file; FleetError names the file and the key."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise FleetError(f"{p}: cannot read fleet file: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FleetError(f"{p}: not valid TOML: {exc}") from None
    return parse_fleet(data, str(p))


# ---------------------------------------------------------------------- consumers


def mocap_obstacles(spec: FleetSpec) -> tuple[MocapObstacle, ...]:
    """The fleet's scripted obstacles as the mocap sees them."""
    return tuple(MocapObstacle(o.name, o.radius_m, o.motion, o.z_m) for o in spec.obstacles)


def mocap_publisher(spec: FleetSpec, include_vehicles: bool = True, session: Any = None) -> MocapPublisher:
    """A MocapPublisher for the fleet (use it as an Emulator extra; vehicles come from the emulator)."""
    settings = spec.mocap
    if not include_vehicles and settings.publish_vehicles:
        settings = MocapSettings(**{**{f.name: getattr(settings, f.name) for f in fields(MocapSettings)},
                                    "publish_vehicles": False})
    radii = {v.name: v.radius_m for v in spec.vehicles if v.radius_m is not None}
    return MocapPublisher(settings, mocap_obstacles(spec), vehicle_radii=radii, session=session)


def mocap_process(spec: FleetSpec) -> Any:
    """The fleet's mocap as a `sitl.mocap_process.MocapProcess` (its own process, off the physics GIL)."""
    from sitl.mocap_process import MocapProcess

    radii = {v.name: v.radius_m for v in spec.vehicles if v.radius_m is not None}
    return MocapProcess(spec.mocap, mocap_obstacles(spec), vehicle_radii=radii)


def emulator_vehicle_specs(spec: FleetSpec, **overrides: Any) -> list[Any]:
    """The fleet's vehicles as ``sitl.mavlink_vehicle.VehicleSpec`` for the Emulator.

    ``overrides`` are applied to every vehicle (e.g. ``link="listen", port=0`` in tests, or a
    ``signing_key``); the fleet's ``home`` becomes every vehicle's geodetic origin.
    """
    from sitl.mavlink_vehicle import VehicleSpec

    out = []
    for v in spec.vehicles:
        kw: dict[str, Any] = dict(kind=v.kind, autopilot=v.autopilot, instance=v.instance, system_id=v.system_id,
                                  name=v.name, port=v.port, p_enu_m=v.p_enu_m, yaw_enu_rad=v.yaw_enu_rad,
                                  sim_params=v.params)
        if spec.home is not None:
            kw.update(home_lat_deg=spec.home[0], home_lon_deg=spec.home[1], home_alt_m=spec.home[2])
        merged = dict(v.autopilot_params or {})
        merged.update(overrides.get("params", {}) or {})  # the command line's --param wins
        kw.update({k: val for k, val in overrides.items() if k != "params"})
        kw["params"] = merged
        out.append(VehicleSpec(**kw))
    return out
