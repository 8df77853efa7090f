"""The one strict TOML schema of coneguard: case files (`coneguard simulate`), missions (`run`, `check`)
and the embedded demo (`coneguard demo --print-config` prints it: an annotated example to start from).

The schema IS the set of frozen dataclasses below. Every key is one line::

    duration_s: float = param(30.0, unit="s", range="(0, 3600]", doc="length of the run")

``param`` stores the default, unit, allowed range (interval notation, applied per element for
vectors), the allowed choices and the doc string in the dataclass field's metadata; the parser
(:func:`parse_config`) and the README reference (``python -m mission.config --markdown``) both read
that one table. Rules:

- unknown keys, wrong types, out-of-range values and missing required keys raise :class:`ConfigError`
  whose message names the file, the dotted key (``vehicles[0].limits.v_max_mps``) and what is allowed;
- integers are accepted where a float is expected (TOML ``1`` for ``1.0``), booleans never are;
- a section with a discriminator key (``[vehicles.reference] type``, ``[vehicles.controller] surface``,
  ``[[obstacles]] motion``) picks a variant class; keys of other variants are errors;
- cross-field rules live in each class's ``_check`` method and name the key they are about.

Extending: add a key = add one ``name: type = param(...)`` line to the right class;
add a section = a new ``@section`` class plus one field ``foo: FooConfig = param(FooConfig(), doc=...)``
in its parent. Nothing else has to change (parser, markdown and defaults follow the field).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import re
import sys
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar, Iterator, Mapping

import numpy as np

__all__ = [
    "ConfigError", "MissionConfig", "RunConfig", "SafetyConfig", "MocapConfig", "VehicleConfig",
    "InitialState", "GeometryConfig", "LimitsConfig", "ControllerConfig", "LinearControllerConfig",
    "TerminalControllerConfig", "ReferenceConfig", "CircleReferenceConfig", "LissajousReferenceConfig",
    "SplineReferenceConfig", "DisturbanceConfig", "ObstacleConfig", "load_config", "parse_config",
    "schema_markdown", "FailsafeConfig", "InnerLoopConfig", "ZenohConfig", "AppConfig",
    "SigningConfig", "TracksConfig", "RejoinConfig", "MetricsConfig", "GeofenceConfig", "SupervisionConfig",
]

VEHICLE_KINDS = ("quadrotor", "ackermann", "diffdrive")
ROVER_KINDS = ("ackermann", "diffdrive")


class ConfigError(ValueError):
    """A configuration file is invalid. ``key`` is the dotted key, ``source`` the file (or a name)."""

    def __init__(self, source: str, key: str, message: str) -> None:
        self.source = source
        self.key = key
        self.detail = message
        where = f"{source}: {key}: " if key else f"{source}: "
        super().__init__(where + message)


# --------------------------------------------------------------------------------------------------
# The declarative field table
# --------------------------------------------------------------------------------------------------

class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED: Any = _Required()

_RANGE_RE = re.compile(r"^\s*([\[(])\s*([^,]+?)\s*,\s*([^,\])]+?)\s*([\])])\s*$")


@dataclass(frozen=True)
class Interval:
    """An allowed range in interval notation, e.g. ``(0, 3600]``, ``[0, inf)``."""

    lo: float
    hi: float
    lo_closed: bool
    hi_closed: bool
    text: str

    @classmethod
    def parse(cls, text: str) -> "Interval":
        m = _RANGE_RE.match(text)
        if not m:
            raise ValueError(f"bad range {text!r}")
        lo, hi = float(m.group(2)), float(m.group(3))
        return cls(lo, hi, m.group(1) == "[", m.group(4) == "]", text)

    def __contains__(self, x: float) -> bool:
        lo_ok = x >= self.lo if self.lo_closed else x > self.lo
        hi_ok = x <= self.hi if self.hi_closed else x < self.hi
        return lo_ok and hi_ok


@dataclass(frozen=True)
class Spec:
    """What the schema knows about one key (kept in ``dataclasses.Field.metadata['spec']``)."""

    unit: str = ""
    range: Interval | None = None
    choices: tuple[str, ...] | None = None
    doc: str = ""
    length: int | None = None       # exact length of a numeric vector
    min_length: int = 0             # minimal length of a list


def param(default: Any = REQUIRED, *, unit: str = "", range: str | None = None,
          choices: tuple[str, ...] | None = None, doc: str = "", length: int | None = None,
          min_length: int = 0) -> Any:
    """Declare one config key (one line of the schema table). ``default=REQUIRED`` makes it mandatory."""
    spec = Spec(unit, Interval.parse(range) if range else None, choices, doc, length, min_length)
    meta = {"spec": spec}
    if default is REQUIRED:
        return field(default=REQUIRED, metadata=meta)
    if isinstance(default, (list, dict, set)):
        raise TypeError("use tuples / frozen sections as defaults")
    return field(default=default, metadata=meta)


def section(cls: type | None = None, *, doc: str = "") -> Any:
    """Make a frozen, keyword-only dataclass that is a schema section."""

    def wrap(c: type) -> type:
        c = dataclass(frozen=True, kw_only=True)(c)
        c.__section_doc__ = doc or (c.__doc__ or "").strip().splitlines()[0]
        return c

    return wrap(cls) if cls is not None else wrap


def variant(base: type, value: str) -> Callable[[type], type]:
    """Register a variant class of a discriminated section (``base.DISCRIMINATOR`` == value)."""

    def wrap(c: type) -> type:
        c = section(c)
        base.__dict__["VARIANTS"][value] = c
        c.VARIANT = value
        return c

    return wrap


def _spec(f: dataclasses.Field) -> Spec:
    return f.metadata.get("spec", Spec())


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    """The resolved field types of a config section (fixed per class: computed once; get_type_hints re-parses
    every annotation string per call). Callers only read the dict."""
    return typing.get_type_hints(cls, globalns=globals())


def _is_section(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0], True
    return tp, False


def _type_name(tp: Any) -> str:
    tp, optional = _unwrap_optional(tp)
    if tp is float:
        name = "float"
    elif tp is int:
        name = "int"
    elif tp is str:
        name = "string"
    elif tp is bool:
        name = "bool"
    elif _is_section(tp):
        name = "table"
    elif typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            inner = args[0]
            if _is_section(inner):
                name = "array of tables"
            elif typing.get_origin(inner) is tuple:
                name = f"array of [{', '.join('float' for _ in typing.get_args(inner))}]"
            else:
                name = f"array of {_type_name(inner)}"
        else:
            name = f"[{', '.join(_type_name(a) for a in args)}]"
    else:
        name = str(tp)
    return name


class _Ctx:
    """Where a value sits: file and dotted key, for error messages."""

    def __init__(self, source: str) -> None:
        self.source = source

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(self.source, key, message)


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _toml_type(value: Any) -> str:
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "int"
    if isinstance(value, float):
        return "float"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    if isinstance(value, dict):
        return "table"
    return type(value).__name__


def _allowed(spec: Spec) -> str:
    if spec.choices:
        return "one of " + ", ".join(repr(c) for c in spec.choices)
    if spec.range:
        return spec.range.text
    return ""


def _convert(ctx: _Ctx, key: str, tp: Any, spec: Spec, value: Any, defaults: Any) -> Any:
    """Check and convert one TOML value to the schema type ``tp``."""
    tp, optional = _unwrap_optional(tp)
    if value is None and optional:
        return None
    unit = f" {spec.unit}" if spec.unit else ""
    in_unit = f" (in {spec.unit})" if spec.unit else ""
    if tp is float or tp is int:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (tp is int and isinstance(value, float)):
            want = "an integer" if tp is int else "a number"
            raise ctx.error(key, f"expected {want}{in_unit} in {_allowed(spec) or 'any'}, got {_toml_type(value)} "
                                 f"{_describe(value)}")
        out = tp(value)
        if tp is float and not math.isfinite(out):
            raise ctx.error(key, f"expected a finite number{unit}, got {value}")
        if spec.range is not None and out not in spec.range:
            raise ctx.error(key, f"{value}{unit} is out of range: allowed {spec.range.text}")
        return out
    if tp is str:
        if not isinstance(value, str):
            raise ctx.error(key, f"expected a string{' (' + _allowed(spec) + ')' if spec.choices else ''}, "
                                 f"got {_toml_type(value)} {_describe(value)}")
        if spec.choices and value not in spec.choices:
            raise ctx.error(key, f"{value!r} is not allowed: expected {_allowed(spec)}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ctx.error(key, f"expected true or false, got {_toml_type(value)} {_describe(value)}")
        return value
    if _is_section(tp):
        if not isinstance(value, dict):
            raise ctx.error(key, f"expected a table, got {_toml_type(value)} {_describe(value)}")
        return _parse_section(ctx, tp, value, key, defaults)
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise ctx.error(key, f"expected an array ({_type_name(tp)}){in_unit}, got {_toml_type(value)} "
                                 f"{_describe(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            inner = args[0]
            if len(value) < spec.min_length:
                raise ctx.error(key, f"expected at least {spec.min_length} element(s), got {len(value)}")
            if spec.length is not None and len(value) != spec.length:
                raise ctx.error(key, f"expected exactly {spec.length} element(s), got {len(value)}")
            elem_spec = dataclasses.replace(spec, length=None, min_length=0)
            return tuple(_convert(ctx, f"{key}[{i}]", inner, elem_spec, v, None) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ctx.error(key, f"expected {len(args)} numbers ({_type_name(tp)}){in_unit}, got {len(value)} "
                                 f"element(s)")
        return tuple(_convert(ctx, f"{key}[{i}]", a, spec, v, None) for i, (a, v) in enumerate(zip(args, value)))
    raise TypeError(f"unsupported schema type {tp!r} for {key}")  # a bug in the schema, not the file


def _parse_section(ctx: _Ctx, cls: type, table: Mapping[str, Any], prefix: str, defaults: Any = None) -> Any:
    """Validate a TOML table against a section class; ``defaults`` (an instance) overrides field defaults."""
    variants = getattr(cls, "VARIANTS", None)
    if variants is not None and not hasattr(cls, "VARIANT"):
        disc = cls.DISCRIMINATOR
        fallback = getattr(defaults, disc, None) if defaults is not None else None
        if fallback is None:
            fallback = cls.DEFAULT_VARIANT
        value = table.get(disc, fallback)
        if value is REQUIRED or value is None:
            raise ctx.error(_join(prefix, disc), f"required key missing: expected one of "
                                                 f"{', '.join(repr(v) for v in variants)}")
        if not isinstance(value, str) or value not in variants:
            raise ctx.error(_join(prefix, disc), f"{_describe(value)} is not allowed: expected one of "
                                                 f"{', '.join(repr(v) for v in variants)}")
        cls = variants[value]
        if defaults is not None and type(defaults) is not cls:
            defaults = None
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in table if k not in fields]
    if unknown:
        k = unknown[0]
        what = f" for {cls.DISCRIMINATOR} = {cls.VARIANT!r}" if hasattr(cls, "VARIANT") else ""
        raise ctx.error(_join(prefix, k), f"unknown key{what} (allowed keys: {', '.join(fields)})")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = _join(prefix, name)
        sub_default = getattr(defaults, name) if defaults is not None else None
        if name in table:
            if hasattr(cls, "VARIANT") and name == cls.DISCRIMINATOR:
                kwargs[name] = table[name]
                continue
            kwargs[name] = _convert(ctx, key, hints[name], _spec(f), table[name],
                                    sub_default if _is_section(_unwrap_optional(hints[name])[0]) else None)
        elif defaults is not None:
            kwargs[name] = sub_default
        elif f.default is REQUIRED:
            spec = _spec(f)
            hint = f" ({_type_name(hints[name])}{', ' + spec.unit if spec.unit else ''}"
            hint += f", {_allowed(spec)})" if _allowed(spec) else ")"
            raise ctx.error(key, f"required key missing{hint}: {spec.doc}")
        elif hasattr(cls, "VARIANT") and name == cls.DISCRIMINATOR:
            kwargs[name] = cls.VARIANT
        elif _is_section(_unwrap_optional(hints[name])[0]) and f.default is not None:
            # A missing sub-table is an empty one: its own defaults and its REQUIRED keys apply.
            kwargs[name] = _convert(ctx, key, hints[name], _spec(f), {}, None)
        else:
            kwargs[name] = f.default
    obj = cls(**kwargs)
    for rel_key, message in obj._check() if hasattr(obj, "_check") else ():
        raise ctx.error(_join(prefix, rel_key), message)
    return obj


# --------------------------------------------------------------------------------------------------
# Defaults: one source of truth, the dataclasses the config is converted to
# --------------------------------------------------------------------------------------------------

def dataclass_defaults(cls: type) -> dict[str, Any]:
    """Field name -> default of a dataclass (default_factory called; lists as tuples): what a key of the
    schema defaults to when its section converts to that class. tests/test_config_defaults.py checks that
    every key of such a section is a field of its class with this very default."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            v = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            v = f.default_factory()  # type: ignore[misc]
        else:
            continue
        out[f.name] = tuple(v) if isinstance(v, list) else v
    return out


def _defaults_of() -> dict[str, dict[str, Any]]:
    from control.limits import VehicleLimits
    from control.models import Ackermann
    from control.geofence import Geofence
    from control.obstacle_gate import GateParams
    from control.rejoin import RejoinParams
    from control.safety import SafetyParams
    from control.smc import SMCParams
    from mission.failsafe import FailsafeParams
    from mission.metrics import MetricsParams
    from mission.supervision import SupervisionParams
    from mission.tracks import VERTICAL_MARGIN_M
    from mission.vehicles.base import AdapterParams

    return {"safety": dataclass_defaults(SafetyParams), "geometry": dataclass_defaults(Ackermann),
            "limits": dataclass_defaults(VehicleLimits), "smc": dataclass_defaults(SMCParams),
            "failsafe": dataclass_defaults(FailsafeParams), "inner": dataclass_defaults(AdapterParams),
            "gate": dataclass_defaults(GateParams), "hub": {"vertical_margin_m": VERTICAL_MARGIN_M},
            "rejoin": dataclass_defaults(RejoinParams), "metrics": dataclass_defaults(MetricsParams),
            "fence": dataclass_defaults(Geofence), "supervision": dataclass_defaults(SupervisionParams)}


_DEFAULTS = _defaults_of()
_SAFETY, _GEOMETRY, _LIMITS = _DEFAULTS["safety"], _DEFAULTS["geometry"], _DEFAULTS["limits"]
_SMC, _FAILSAFE, _INNER, _GATE = _DEFAULTS["smc"], _DEFAULTS["failsafe"], _DEFAULTS["inner"], _DEFAULTS["gate"]
_REJOIN, _METRICS, _FENCE, _SUPERVISION = (_DEFAULTS["rejoin"], _DEFAULTS["metrics"], _DEFAULTS["fence"],
                                           _DEFAULTS["supervision"])


# --------------------------------------------------------------------------------------------------
# The schema
# --------------------------------------------------------------------------------------------------

Vec2 = tuple[float, float]


@section(doc="Timing and bookkeeping of one run.")
class RunConfig:
    duration_s: float = param(30.0, unit="s", range="(0, 3600]", doc="length of the run (simulate, demo, mission)")
    control_rate_hz: float = param(50.0, unit="Hz", range="[1, 1000]",
                                   doc="control tick rate; the input is held between ticks (zero-order hold)")
    physics_rate_hz: float = param(1000.0, unit="Hz", range="[10, 100000]",
                                   doc="RK4 rate of the true dynamics (simulate: >= 1 kHz recommended; emulator: >= 200)")
    seed: int = param(1, range="[0, 4294967295]", doc="seed of the disturbance and noise generators")
    log_dir: str = param("runs", doc="folder for run directories (relative to the working directory)")

    def _check(self) -> Iterator[tuple[str, str]]:
        if self.physics_rate_hz < self.control_rate_hz:
            yield "physics_rate_hz", (f"{self.physics_rate_hz} Hz is below run.control_rate_hz = "
                                      f"{self.control_rate_hz} Hz: the physics must run at least as fast")


@section(doc="The C3BF-QP safety filter (Eq. eq:main_qp_tv); a vehicle may override it in [vehicles.safety].")
class SafetyConfig:
    gamma: float = param(_SAFETY['gamma'], unit="1/s", range="(0, 1000]", doc="class-K function alpha(h) = gamma h of the C3BF rows")
    gamma_soft: float = param(_SAFETY['gamma_soft'], unit="1/s", range="(0, 1000]", doc="alpha_i(h) = gamma_soft h of the soft barriers")
    rho: float = param(_SAFETY['rho'], range="(0, 1e12]", doc="weight of the squared slacks of the soft barriers")
    d_bar: float = param(_SAFETY['d_bar'], unit="input units", range="[0, 100]",
                         doc="matched disturbance bound ||d||_inf <= d_bar used in the robust margin ||L_g h||_1 d_bar")
    max_obstacles: int = param(_SAFETY['max_obstacles'], range="[1, 200]", doc="obstacle rows reserved in the QP (built once)")
    activation: str = param(_SAFETY['activation'], choices=("always", "approaching", "distance"),
                            doc="when an obstacle row is on: always; inside the sensing radius (distance); inside it "
                                "and closing or nearly violated (approaching)")
    sensing_radius_m: float = param(_SAFETY['sensing_radius_m'], unit="m", range="(0, 1000]", doc="clearance beyond which obstacles are ignored")
    hysteresis_m: float = param(_SAFETY['hysteresis_m'], unit="m", range="[0, 100]", doc="a row switches off beyond sensing radius + this")
    h_on: float = param(_SAFETY['h_on'], range="[-10, 10]", doc="approaching: a row is on when h <= h_on even if not closing")
    h_off: float = param(_SAFETY['h_off'], range="[-10, 10]", doc="approaching: a row goes off when h > h_off and receding")
    range_rate_off_mps: float = param(_SAFETY['range_rate_off_mps'], unit="m/s", range="[0, 10]",
                                      doc="approaching: receding means range rate above this")
    recovery: str = param(_SAFETY['recovery'], choices=("distance", "brake", "c3bf"),
                          doc="a row that switches on violated (h < 0): distance barrier, braking, or keep the C3BF row")
    recovery_k1: float = param(_SAFETY['recovery_k1'], unit="1/s", range="(0, 1000]", doc="gain of the second-order distance barrier")
    recovery_k2: float = param(_SAFETY['recovery_k2'], unit="1/s", range="(0, 1000]", doc="gain of the second-order distance barrier")
    speed_floor: str = param(_SAFETY['speed_floor'], choices=("signed", "paper_symmetric"),
                             doc="speed floor barrier v - v_min (signed) or the paper's v^2 - v_min^2 (demo of hazard 4)")
    margin_m: float = param(_SAFETY['margin_m'], unit="m", range="[0, 10]",
                            doc="inflation of every obstacle disk in the rows the QP enforces (clearance kept >= ~this)")
    qp_max_iter: int = param(_SAFETY['qp_max_iter'], range="[1, 100000]", doc="ProxSuite outer iteration bound per solve")
    qp_max_iter_in: int = param(_SAFETY['qp_max_iter_in'], range="[1, 100000]", doc="ProxSuite inner iteration bound per solve")
    qp_eps_abs: float = param(_SAFETY['qp_eps_abs'], range="(0, 1e-2]", doc="ProxSuite absolute tolerance")
    # (additive, control.safety owner) the rovers' hard limits, the infeasible-QP fallback, the backup check
    hard_state_limits: bool = param(_SAFETY['hard_state_limits'], doc="rovers: v in [v_min, v_max] and |steer| <= steer_max as hard per-tick "
                                              "input bounds (control.state_limits); false: soft barriers only")
    least_violation: bool = param(_SAFETY['least_violation'], doc="infeasible QP: apply the input violating the obstacle rows least "
                                            "(control.least_violation) instead of braking")
    backup_horizon_s: float = param(_SAFETY['backup_horizon_s'], unit="s", range="[0, 30]",
                                    doc="rovers: horizon of the backup-maneuver check (control.backup); 0 disables it")
    backup_range_m: float = param(_SAFETY['backup_range_m'], unit="m", range="[0, 1000]",
                                  doc="rovers: obstacles farther than this clearance are left out of the backup check")
    backup_clearance_m: float = param(_SAFETY['backup_clearance_m'], unit="m", range="[0, 10]",
                                      doc="rovers: predicted true clearance every plan the backup check accepts must keep "
                                          "(covers the prediction error of estimated obstacles and of a noisy state)")
    fence_k1: float = param(_SAFETY['fence_k1'], unit="1/s", range="(0, 1000]",
                            doc="gain k1 of the geofence walls' second-order distance barrier (control.geofence)")
    fence_k2: float = param(_SAFETY['fence_k2'], unit="1/s", range="(0, 1000]",
                            doc="gain k2 of the geofence walls' second-order distance barrier (control.geofence)")

    def _check(self) -> Iterator[tuple[str, str]]:
        if self.h_off < self.h_on:
            yield "h_off", f"{self.h_off} must be >= h_on = {self.h_on} (hysteresis)"


@section(doc="Motion capture of the obstacles (the simulator's estimator input and the emulator's Zenoh mocap).")
class MocapConfig:
    rate_hz: float = param(120.0, unit="Hz", range="(0, 2000]", doc="pose sample rate")
    position_noise_std_m: float = param(0.0, unit="m", range="[0, 1]", doc="Gaussian noise on each sampled position")
    dropout: float = param(0.0, range="[0, 1)", doc="probability that a sample is lost")


@section(doc="Initial pose of a vehicle (inline table); omitted: start on the reference at t = 0.")
class InitialState:
    p_enu_m: Vec2 = param(REQUIRED, unit="m", doc="position, ENU")
    yaw_rad: float = param(0.0, unit="rad", range="[-7, 7]", doc="heading (Ackermann: body heading delta1), ENU")
    speed_mps: float = param(0.0, unit="m/s", range="[-100, 100]", doc="speed along the heading")
    steer_rad: float = param(0.0, unit="rad", range="[-1.5, 1.5]", doc="Ackermann steering angle delta3")


@section(doc="Ackermann geometry (Eq. eqn: ackermann drive); ignored by the other kinds.")
class GeometryConfig:
    l_f_m: float = param(_GEOMETRY['l_f_m'], unit="m", range="(0, 10]", doc="centre of mass to front axle")
    l_r_m: float = param(_GEOMETRY['l_r_m'], unit="m", range="(0, 10]", doc="centre of mass to rear axle")


@section(doc="Actuator and operating limits: the input box U and the soft barriers (Eq. eq:constraint_generic).")
class LimitsConfig:
    v_min_mps: float = param(_LIMITS['v_min_mps'], unit="m/s", range="[0, 100]",
                             doc="forward-motion floor, must be > 0 for rovers (Assumption ass:forward_motion)")
    v_max_mps: float = param(_LIMITS['v_max_mps'], unit="m/s", range="(0, 100]", doc="speed ceiling")
    accel_max_mps2: float = param(_LIMITS['accel_max_mps2'], unit="m/s^2", range="(0, 100]", doc="|u1| (and quadrotor |u2|) box")
    steer_max_rad: float = param(_LIMITS['steer_max_rad'], unit="rad", range="(0, 1.5]", doc="Ackermann |delta3|")
    steer_rate_max_radps: float = param(_LIMITS['steer_rate_max_radps'], unit="rad/s", range="(0, 100]", doc="Ackermann |u2| box")
    yaw_rate_max_radps: float = param(_LIMITS['yaw_rate_max_radps'], unit="rad/s", range="(0, 100]", doc="differential drive |u2| box")

    def _check(self) -> Iterator[tuple[str, str]]:
        if self.v_min_mps >= self.v_max_mps:
            yield "v_min_mps", f"{self.v_min_mps} m/s must be below v_max_mps = {self.v_max_mps} m/s"


@section(doc="Sliding-mode tracking controller (Eq. eqn:control_law_simplified).")
class ControllerConfig:
    DISCRIMINATOR: ClassVar[str] = "surface"
    DEFAULT_VARIANT: ClassVar[str] = "linear"
    VARIANTS: ClassVar[dict[str, type]] = {}

    surface: str = param("linear", choices=("linear", "terminal"),
                         doc="sliding surface: linear s = c e1, or nonsingular terminal (Feng et al. 2013)")
    c: Vec2 = param(_SMC['c'], unit="1/s", range="(0, 1000]", doc="per-axis slope of s(e1)")
    K: float = param(_SMC['K'], range="(0, 1000]", doc="switching gain (eqn: bounded_k)")
    lambda_: float = param(_SMC['lambda_'], range="(0, 100]", doc="boundary layer of sat(S / lambda)")
    eta: float = param(_SMC['eta'], range="(0, 100]", doc="reaching margin in the gain check K > sqrt(2) sigma_max d_bar + eta")


@variant(ControllerConfig, "linear")
class LinearControllerConfig(ControllerConfig):
    """S = c e1 + e2."""


@variant(ControllerConfig, "terminal")
class TerminalControllerConfig(ControllerConfig):
    """Nonsingular terminal surface with exponent p/q."""

    beta: float = param(_SMC['beta'], range="(0, 1000]", doc="terminal surface gain")
    p: int = param(_SMC['p'], range="[1, 99]", doc="odd numerator of the exponent p/q, 1 < p/q < 2")
    q: int = param(_SMC['q'], range="[1, 99]", doc="odd denominator of the exponent p/q")
    epsilon_m: float = param(_SMC['epsilon_m'], unit="m", range="(0, 10]",
                             doc="radius of the C1 cubic core that replaces the singular power near e1 = 0")

    def _check(self) -> Iterator[tuple[str, str]]:
        if self.p % 2 == 0:
            yield "p", f"{self.p} must be odd"
        elif self.q % 2 == 0:
            yield "q", f"{self.q} must be odd"
        elif not 1.0 < self.p / self.q < 2.0:
            yield "p", f"p/q = {self.p}/{self.q} must lie in (1, 2)"


@section(doc="Reference trajectory p_ref(t) (control.reference).")
class ReferenceConfig:
    DISCRIMINATOR: ClassVar[str] = "type"
    DEFAULT_VARIANT: ClassVar[Any] = REQUIRED
    VARIANTS: ClassVar[dict[str, type]] = {}

    type: str = param(REQUIRED, choices=("circle", "lissajous", "spline"), doc="trajectory family")
    time_scale: float = param(1.0, range="(0, 1000]", doc="t -> t / time_scale (> 1 slows the reference down)")
    time_warp: str = param("none", choices=("none", "limits"),
                           doc="'limits': re-time the (scaled) reference non-uniformly to the vehicle limits "
                               "(control.reference.speed_limited_warp); the path is unchanged")
    time_warp_margin: float = param(0.9, range="(0, 1]", doc="time_warp = 'limits': fraction of each limit used")
    time_warp_horizon_s: float | None = param(None, unit="s", range="(0, 1e6]",
                                              doc="time_warp = 'limits', aperiodic reference: horizon of the warp")

    def spec(self) -> dict[str, Any]:
        """The table as a plain dict for ``control.reference.reference_from_spec`` (unset keys left out)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if getattr(self, f.name) is not None}


@variant(ReferenceConfig, "circle")
class CircleReferenceConfig(ReferenceConfig):
    """p_ref = c + R [cos(omega t + phase), sin(omega t + phase)]."""

    center_enu_m: Vec2 = param(REQUIRED, unit="m", doc="circle centre")
    radius_m: float = param(REQUIRED, unit="m", range="(0, 10000]", doc="circle radius")
    omega_radps: float = param(REQUIRED, unit="rad/s", range="[-100, 100]", doc="angular rate (sign = direction)")
    phase_rad: float = param(0.0, unit="rad", range="[-7, 7]", doc="angle at t = 0")

    def _check(self) -> Iterator[tuple[str, str]]:
        if self.omega_radps == 0.0:
            yield "omega_radps", "must be non-zero (a circle reference must move)"


@variant(ReferenceConfig, "lissajous")
class LissajousReferenceConfig(ReferenceConfig):
    """p_ref,i = c_i + A_i sin(omega_i t + phase_i) (phase pi/2 gives the paper's cos)."""

    center_enu_m: Vec2 = param(REQUIRED, unit="m", doc="centre")
    amplitude_m: Vec2 = param(REQUIRED, unit="m", range="[0, 10000]", doc="per-axis amplitude")
    omega_radps: Vec2 = param(REQUIRED, unit="rad/s", range="[-100, 100]", doc="per-axis angular rate")
    phase_rad: Vec2 = param((0.0, 0.0), unit="rad", range="[-7, 7]", doc="per-axis phase")


@variant(ReferenceConfig, "spline")
class SplineReferenceConfig(ReferenceConfig):
    """C2 cubic spline through waypoints, travelled at constant speed (periodic if loop)."""

    waypoints_enu_m: tuple[Vec2, ...] = param(REQUIRED, unit="m", min_length=2, doc="waypoints [[x, y], ...]")
    speed_mps: float = param(REQUIRED, unit="m/s", range="(0, 100]", doc="nominal path speed")
    loop: bool = param(True, doc="closed periodic spline")

    def _check(self) -> Iterator[tuple[str, str]]:
        if self.loop and len(self.waypoints_enu_m) < 3:
            yield "waypoints_enu_m", f"a loop needs at least 3 waypoints, got {len(self.waypoints_enu_m)}"


@section(doc="Truth disturbance and sensor noise of the simulator and the emulator.")
class DisturbanceConfig:
    d_bar: float | None = param(None, unit="input units", range="[0, 100]",
                                doc="bound of the matched disturbance d(t) (default: the vehicle's safety.d_bar)")
    position_noise_std_m: float = param(0.0, unit="m", range="[0, 1]", doc="Gaussian noise on the measured position")
    velocity_noise_std_mps: float = param(0.0, unit="m/s", range="[0, 10]", doc="Gaussian noise on the measured velocity")


# ---- mission app keys (links, failsafes, inner-loop compensation, Zenoh, flight sequence) ----------------

_ZENOH_SCHEMES = ("tcp/", "udp/", "tls/", "quic/", "unixsock-stream/", "ws/")


@section(doc="Watchdogs of the mission app (mission.failsafe): what is stale when, and whether to resume.")
class FailsafeConfig:
    telemetry_timeout_s: float = param(_FAILSAFE['telemetry_timeout_s'], unit="s", range="(0, 10]",
                                       doc="no position for this long: brake (zero-velocity setpoints)")
    link_timeout_s: float = param(_FAILSAFE['link_timeout_s'], unit="s", range="(0, 30]", doc="no HEARTBEAT for this long: link lost, brake")
    track_max_age_s: float = param(_FAILSAFE['track_max_age_s'], unit="s", range="(0, 30]",
                                   doc="an obstacle track (last seen inside the sensing radius) older than this: brake")
    qp_fallback_hold_s: float = param(_FAILSAFE['qp_fallback_hold_s'], unit="s", range="(0, 60]",
                                      doc="safety filter in its braking fallback for this long: brake setpoints")
    hold_mode_after_s: float = param(_FAILSAFE['hold_mode_after_s'], unit="s", range="(0, 60]",
                                     doc="link/telemetry loss lasting this long: also ask the autopilot for HOLD")
    resume_after_link_loss: bool = param(_FAILSAFE['resume_after_link_loss'], doc="resume tracking when the link/telemetry comes back "
                                                    "(false: the mission of that vehicle ends: land/stop)")


@section(doc="MAVLink 2 signing of one vehicle's link: the key from a file or an environment variable, never inline.")
class SigningConfig:
    key_file: str = param("", doc="file holding the 32-byte secret key as 64 hex digits (e.g. sha256 of a passphrase)")
    key_env: str = param("", doc="environment variable holding the key as 64 hex digits")
    link_id: int = param(0, range="[0, 255]", doc="our link id in outgoing signatures")
    allow_unsigned: bool = param(False, doc="accept unsigned incoming frames (false: counted and dropped)")
    key: str = param("", doc="refused: a key must not sit in the mission file (use key_file or key_env)")
    key_hex: str = param("", doc="refused: a key must not sit in the mission file (use key_file or key_env)")

    def _check(self) -> Iterator[tuple[str, str]]:
        for name in ("key", "key_hex"):
            if getattr(self, name):
                yield name, ("an inline signing key is refused (anyone who reads the mission file could fly the "
                             "vehicle): put it in a file (key_file) or an environment variable (key_env)")
        if bool(self.key_file) == bool(self.key_env):
            yield "key_file", "give exactly one of key_file and key_env"

    def load_key_hex(self) -> str:
        """The key as 64 hex digits, read now; ConfigError naming the key (key_file / key_env) when missing or malformed."""
        import os

        if self.key_file:
            where, key = "key_file", "key_file"
            try:
                text = Path(self.key_file).expanduser().read_text(encoding="ascii").strip()
            except (OSError, UnicodeDecodeError) as exc:
                raise ConfigError("<signing>", key, f"cannot read {self.key_file!r}: {exc}") from None
        else:
            where, key = f"${self.key_env}", "key_env"
            text = os.environ.get(self.key_env, "").strip()
            if not text:
                raise ConfigError("<signing>", key, f"environment variable {self.key_env!r} is not set or empty")
        if len(text) != 64 or any(c not in "0123456789abcdefABCDEF" for c in text):
            raise ConfigError("<signing>", key, f"{where} must hold 64 hexadecimal digits (32 bytes), got {len(text)} "
                                                "characters")
        return text.lower()

    def link_signing(self) -> Any:
        """The ``links.mavlink.Signing`` of this table (reads the key now)."""
        from links.mavlink.link import Signing

        return Signing(self.load_key_hex(), link_id=self.link_id, allow_unsigned=self.allow_unsigned)


@section(doc="Plausibility gate of the obstacle tracks (control.obstacle_gate): what a mocap sample may claim.")
class TracksConfig:
    max_speed_mps: float = param(_GATE['max_speed_mps'], unit="m/s", range="(0, 1000]",
                                 doc="fastest plausible body (per obstacle: obstacles.max_speed_mps)")
    max_accel_mps2: float = param(_GATE['max_accel_mps2'], unit="m/s^2", range="(0, 10000]",
                                  doc="largest plausible acceleration (per obstacle: obstacles.max_accel_mps2)")
    max_stamp_skew_s: float = param(_GATE['max_stamp_skew_s'], unit="s", range="(0, 60]",
                                    doc="a sample's stamp may disagree with its receive time by this much (offset-corrected)")
    workspace_min_enu_m: tuple[float, float, float] = param(_GATE['bounds_min_enu_m'], unit="m",
                                                            doc="lower corner of the box a sample must lie in")
    workspace_max_enu_m: tuple[float, float, float] = param(_GATE['bounds_max_enu_m'], unit="m",
                                                            doc="upper corner of that box")
    keep_in_margin_m: float = param(2.0, unit="m", range="[0, 1000]",
                                    doc="with a keep-in region: the box is its bounding box grown by this")
    position_tolerance_m: float = param(_GATE['position_tolerance_m'], unit="m", range="(0, 10]", doc="noise allowance of the speed/accel tests")
    trust_window: int = param(_GATE['trust_window'], range="[1, 10000]", doc="samples over which the failure share is counted")
    untrusted_share: float = param(_GATE['untrusted_share'], range="(0, 1]", doc="failing share that makes a track untrusted (brake)")
    reinit_samples: int = param(_GATE['reinit_samples'], range="[2, 10000]",
                                doc="consistent samples at a new place that re-initialise a track")
    vertical_margin_m: float = param(_DEFAULTS["hub"]["vertical_margin_m"], unit="m", range="[0, 100]",
                                     doc="bodies whose height interval misses the vehicle's by more are not rows")

    def _check(self) -> Iterator[tuple[str, str]]:
        for i, (lo, hi) in enumerate(zip(self.workspace_min_enu_m, self.workspace_max_enu_m)):
            if not lo < hi:
                yield f"workspace_max_enu_m[{i}]", f"{hi} must be above workspace_min_enu_m[{i}] = {lo}"

    def gate_params(self, keep_in_min_max: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None) -> Any:
        """``control.obstacle_gate.GateParams``: the bounds are ``keep_in_min_max`` (the mission's keep-in region's
        bounding box, if it has one) grown by keep_in_margin_m, else the workspace box."""
        from control.obstacle_gate import GateParams

        lo, hi = self.workspace_min_enu_m, self.workspace_max_enu_m
        if keep_in_min_max is not None:
            m = self.keep_in_margin_m
            lo = tuple(float(v) - m for v in keep_in_min_max[0])  # type: ignore[assignment]
            hi = tuple(float(v) + m for v in keep_in_min_max[1])  # type: ignore[assignment]
        return GateParams(max_speed_mps=self.max_speed_mps, max_accel_mps2=self.max_accel_mps2,
                          max_stamp_skew_s=self.max_stamp_skew_s, bounds_min_enu_m=lo, bounds_max_enu_m=hi,
                          position_tolerance_m=self.position_tolerance_m, trust_window=self.trust_window,
                          untrusted_share=self.untrusted_share, reinit_samples=self.reinit_samples)


@section(doc="Compensation of the autopilot's inner loops by the vehicle adapter (mission.vehicles).")
class InnerLoopConfig:
    speed_lead_s: float = param(_INNER['speed_lead_s'], unit="s", range="[0, 5]",
                                doc="rovers: speed setpoint lead = time constant of the autopilot speed loop")
    heading_lead_s: float = param(_INNER['heading_lead_s'], unit="s", range="[0, 5]",
                                  doc="PX4 rovers: heading setpoint lead = 1 / gain of the autopilot heading loop")
    steer_lead_s: float = param(_INNER['steer_lead_s'], unit="s", range="[0, 1]", doc="Ackermann: steering lead = servo time constant")
    steer_fusion_gain: float = param(_INNER['steer_fusion_gain'], range="[0, 1]",
                                     doc="Ackermann steering estimate: weight of the yaw-rate measurement per tick")
    steer_fusion_min_speed_mps: float = param(_INNER['steer_fusion_min_speed_mps'], unit="m/s", range="(0, 100]",
                                              doc="Ackermann: the yaw rate is used for the steering estimate above this speed")
    windup_speed_mps: float = param(_INNER['windup_speed_mps'], unit="m/s", range="(0, 100]",
                                    doc="rovers: how far the integrated speed may lead the measured one")
    windup_heading_rad: float = param(_INNER['windup_heading_rad'], unit="rad", range="(0, 3.15]",
                                      doc="PX4 rovers: how far the integrated heading may lead the measured one")
    alt_kp_per_s2: float = param(_INNER['alt_kp_per_s2'], unit="1/s^2", range="(0, 100]",
                                 doc="ArduCopter: altitude-hold P gain of the app (accel-only setpoints)")
    alt_kd_per_s: float = param(_INNER['alt_kd_per_s'], unit="1/s", range="[0, 100]", doc="ArduCopter: altitude-hold D gain")
    alt_accel_max_mps2: float = param(_INNER['alt_accel_max_mps2'], unit="m/s^2", range="(0, 20]", doc="ArduCopter: |z acceleration| limit")


@section(doc="Zenoh session of the app: the obstacle feed (mocap poses) and the published tracks/states.")
class ZenohConfig:
    connect: tuple[str, ...] = param(("tcp/127.0.0.1:7447",), doc="endpoints to connect to (e.g. a zenohd or the mocap)")
    listen: tuple[str, ...] = param((), doc="endpoints to listen on (none by default)")
    mode: str = param("peer", choices=("peer", "client"), doc="Zenoh session mode")
    multicast_scouting: bool = param(False, doc="opt-in multicast scouting (off: explicit endpoints only)")
    pose_keys: tuple[str, ...] = param(("coneguard/mocap/*/pose", "mocap/*/pose"), min_length=1,
                                       doc="key expressions of the pose samples (JSON or ROS 2 PoseStamped CDR)")
    publish_tracks: bool = param(True, doc="publish estimated tracks (coneguard/tracks/<body>) and vehicle states")
    publish_rate_hz: float = param(10.0, unit="Hz", range="(0, 1000]", doc="rate of those publications")

    def _check(self) -> Iterator[tuple[str, str]]:
        for name in ("connect", "listen"):
            for i, e in enumerate(getattr(self, name)):
                if not e.startswith(_ZENOH_SCHEMES) or len(e.split("/", 1)[1]) == 0:
                    yield f"{name}[{i}]", f"{e!r} is not a Zenoh endpoint: expected e.g. 'tcp/127.0.0.1:7447'"
        if self.mode == "client" and not self.connect:
            yield "connect", "a client session needs at least one connect endpoint"
        for i, k in enumerate(self.pose_keys):
            if not k or k.startswith("/") or k.endswith("/") or "//" in k:
                yield f"pose_keys[{i}]", f"{k!r} is not a Zenoh key expression (no leading/trailing or double '/')"


@section(doc="Flight sequence of the mission app: timeouts and the start/stop behaviour.")
class AppConfig:
    connect_timeout_s: float = param(10.0, unit="s", range="(0, 600]", doc="wait for the first HEARTBEAT")
    ready_timeout_s: float = param(10.0, unit="s", range="(0, 600]", doc="wait for a streaming position estimate")
    track_wait_s: float = param(5.0, unit="s", range="[0, 600]",
                                doc="wait before arming until every configured obstacle has a track")
    takeoff_timeout_s: float = param(30.0, unit="s", range="(0, 600]", doc="quadrotor: climb to altitude_m")
    land_timeout_s: float = param(30.0, unit="s", range="(0, 600]", doc="quadrotor: land; rovers: come to a stop")
    prestream_s: float = param(0.3, unit="s", range="[0, 10]",
                               doc="stream setpoints this long before asking for OFFBOARD/GUIDED (PX4 needs them)")
    arm_loop_check_s: float = param(0.5, unit="s", range="[0, 60]",
                                    doc="before arming, the control tick runs in full (nothing sent) and the vehicle "
                                        "arms only once its last arm_loop_check_s of ticks kept the rate: at most "
                                        "max_late_tick_fraction of them late (more than half a period) or skipped, "
                                        "as the verdict counts them; the same on the setpoint stream before the "
                                        "switch to OFFBOARD/GUIDED (0: no check)")
    arm_loop_wait_s: float = param(10.0, unit="s", range="(0, 600]",
                                   doc="... at most this long each; a loop that never keeps its rate fails the "
                                       "mission without arming, or without the switch (the vehicle lands or stops)")
    stop_speed_mps: float = param(0.05, unit="m/s", range="(0, 10]", doc="rovers count as stopped below this speed")
    hover_max_s: float = param(10.0, unit="s", range="[0, 600]",
                               doc="quadrotor: before LAND, hold the point under the safety filter at most this long "
                                   "(0: land at once)")
    hover_clear_s: float = param(1.0, unit="s", range="(0, 60]",
                                 doc="quadrotor: ... until no obstacle in the sensing radius has been closing in for "
                                     "this long; rovers: their final stop ends once slow and clear this long")
    fleet_obstacles: bool = param(True, doc="the other vehicles of the mission are obstacles (their mocap bodies)")
    log_fsync: bool = param(False, doc="fsync each flight-log batch (every 0.2 s; power-loss safety; in the log's writer thread, not the control loop)")
    live_view: bool = param(True, doc="show the live terminal view (plain lines when stdout is not a terminal)")
    nice: int = param(-10, range="[-20, 19]",
                      doc="scheduling priority (Unix nice) of the app while it flies, so that other load on the "
                          "computer does not delay the control ticks; raising it needs root or CAP_SYS_NICE, "
                          "without which the current one is kept (the run summary says which)")
    event_loop: str = param("auto", choices=("auto", "uvloop", "asyncio"),
                            doc="the asyncio event loop the app runs on (mission.eventloop): auto = uvloop where "
                                "it is installed (less CPU per tick, tighter timer wake-ups), else the standard "
                                "library's; asyncio forces the standard one; --event-loop overrides")


@section(doc="Autopilot supervision (mission.supervision): the autopilot left OFFBOARD/GUIDED or disarmed without the app asking.")
class SupervisionConfig:
    resume_after_takeover: bool = param(_SUPERVISION['resume_after_takeover'],
                                        doc="resume tracking when the operator puts the vehicle back in OFFBOARD/GUIDED "
                                            "(the app never asks for it; never after a disarm); false: the mission of "
                                            "that vehicle ends, hands off")
    resume_after_s: float = param(_SUPERVISION['resume_after_s'], unit="s", range="(0, 60]",
                                  doc="resume_after_takeover: the operator's OFFBOARD/GUIDED, armed, with a fresh "
                                      "position and the link up, must have lasted this long")
    reason_after_s: float = param(_SUPERVISION['reason_after_s'], unit="s", range="(0, 60]",
                                  doc="STATUSTEXTs up to this long after a takeover join its logged reason")
    motor_stop_texts: tuple[str, ...] = param(_SUPERVISION['motor_stop_texts'],
                                              doc="STATUSTEXTs (case-insensitive substrings) saying the autopilot "
                                                  "stopped the motors, armed in OFFBOARD/GUIDED (a kill switch's "
                                                  "lockdown, a motor emergency stop): a takeover too")

    def _check(self) -> Iterator[tuple[str, str]]:
        for i, x in enumerate(self.motor_stop_texts):
            if not x.strip():
                yield f"motor_stop_texts[{i}]", "an empty text would match every STATUSTEXT"


@section(doc="Rejoin after an avoidance (control.rejoin): a drivable bridge to the nearest reachable path point, then the reference re-timed.")
class RejoinConfig:
    enabled: bool = param(_REJOIN['enabled'], doc="rovers: re-time the reference after an encounter they cannot "
                                                  "recover from (the quadrotor never needs it)")
    policy: str = param(_REJOIN['policy'], choices=("catch_up", "drop_behind"),
                        doc="after the bridge: return to the mission's timing (catch_up) or keep the offset (drop_behind)")
    trigger_m: float = param(_REJOIN['trigger_m'], unit="m", range="(0, 100]",
                             doc="a bridge is planned when the error to the reference point exceeds this after an encounter")
    window_s: float = param(_REJOIN['window_s'], unit="s", range="(0, 3600]",
                            doc="how long after an encounter (or a hand-back) a bridge may be planned")
    search_s: float = param(_REJOIN['search_s'], unit="s", range="(0, 3600]",
                            doc="reference time searched either way for the rejoin point (half a period at most)")
    search_points: int = param(_REJOIN['search_points'], range="[2, 10000]", doc="candidate rejoin points")
    curvature_margin: float = param(_REJOIN['curvature_margin'], range="(0, 1]",
                                    doc="fraction of the tightest curvature the bridge may use")
    speed_margin: float = param(_REJOIN['speed_margin'], range="(0, 1]",
                                doc="catch_up: the re-timed reference's speed stays within [v_min / this, this v_max]")
    catch_up_rate: float = param(_REJOIN['catch_up_rate'], range="[0, 1)",
                                 doc="catch_up: the reference runs at most this fraction faster or slower")
    catch_up_gain_per_s: float = param(_REJOIN['catch_up_gain_per_s'], unit="1/s", range="(0, 100]",
                                       doc="catch_up: rate 1 - gain x offset, clipped")
    rate_ramp_per_s: float = param(_REJOIN['rate_ramp_per_s'], unit="1/s", range="(0, 100]",
                                   doc="catch_up: how fast the reference's rate may change")


@section(doc="How a run is scored (mission.metrics) and the tracking bound of its verdict (mission.verdict).")
class MetricsConfig:
    steady_state_after_s: float = param(_METRICS['steady_state_after_s'], unit="s", range="[0, 3600]",
                                        doc="rmse_ss_m / max_error_ss_m: the window starts this long after reach_time_s")
    encounter_window_s: float = param(_METRICS['encounter_window_s'], unit="s", range="[0, 3600]",
                                      doc="rmse_quiet_m: ticks up to this long after an obstacle row was on are left out")
    max_tracking_error_m: float = param(_METRICS['max_tracking_error_m'], unit="m", range="(0, 1000]",
                                        doc="verdict: max_error_quiet_m above this fails the vehicle")
    encounter_max_s: float = param(_METRICS['encounter_max_s'], unit="s", range="[0, 3600]",
                                   doc="rmse_quiet_m: an encounter leaves out at most this long from its first tick")
    takeover_window_s: float = param(_METRICS['takeover_window_s'], unit="s", range="[0, 3600]",
                                     doc="rmse_quiet_m: ticks up to this long before an autopilot takeover was seen "
                                         "are left out")
    max_late_tick_fraction: float = param(_METRICS['max_late_tick_fraction'], range="[0, 1]",
                                          doc="verdict: more tracking ticks than this fraction late (started more "
                                              "than half a period after their deadline) or skipped fails the "
                                              "vehicle: the control loop did not keep its rate")


@section(doc="Geofence (control.geofence): a keep-in region (a convex polygon or a box) and keep-out polygons, hard rows of the filter.")
class GeofenceConfig:
    keep_in_polygon_enu_m: tuple[Vec2, ...] = param((), unit="m",
                                                    doc="keep-in region: convex polygon, vertices counter-clockwise "
                                                        "[[x, y], ...] (none: see the box)")
    keep_in_box_min_enu_m: Vec2 | None = param(None, unit="m", doc="keep-in region as a box: lower corner [x, y] "
                                                                    "(e.g. the mocap volume)")
    keep_in_box_max_enu_m: Vec2 | None = param(None, unit="m", doc="keep-in box: upper corner [x, y]")
    keep_out_polygons_enu_m: tuple[tuple[Vec2, ...], ...] = param((), unit="m",
                                                                  doc="convex keep-out polygons, each counter-clockwise "
                                                                      "[[[x, y], ...], ...]")
    margin_m: float = param(_FENCE['margin_m'], unit="m", range="[0, 10]",
                            doc="distance the filter keeps the robot disk from every wall")

    def _check(self) -> Iterator[tuple[str, str]]:
        from control.geofence import Box, ConvexPolygon

        box = (self.keep_in_box_min_enu_m, self.keep_in_box_max_enu_m)
        if (box[0] is None) != (box[1] is None):
            yield ("keep_in_box_max_enu_m" if box[1] is None else "keep_in_box_min_enu_m",
                   "a keep-in box needs both keep_in_box_min_enu_m and keep_in_box_max_enu_m")
        if box[0] is not None and self.keep_in_polygon_enu_m:
            yield "keep_in_polygon_enu_m", "give a keep-in polygon or a keep-in box, not both"
        if box[0] is not None and box[1] is not None:
            for i in range(2):
                if not box[0][i] < box[1][i]:
                    yield f"keep_in_box_max_enu_m[{i}]", f"{box[1][i]} must be above keep_in_box_min_enu_m[{i}] = {box[0][i]}"
            try:
                Box(box[0], box[1])
            except ValueError as exc:
                yield "keep_in_box_min_enu_m", str(exc)
        polys = [("keep_in_polygon_enu_m", self.keep_in_polygon_enu_m)] if self.keep_in_polygon_enu_m else []
        polys += [(f"keep_out_polygons_enu_m[{i}]", q) for i, q in enumerate(self.keep_out_polygons_enu_m)]
        for key, verts in polys:
            if len(verts) < 3:
                yield key, f"a polygon needs at least 3 vertices, got {len(verts)}"
                continue
            try:
                ConvexPolygon(np.asarray(verts, float))
            except ValueError as exc:
                yield key, str(exc).replace("ConvexPolygon.vertices_enu_m: ", "")

    @property
    def empty(self) -> bool:
        return not self.keep_in_polygon_enu_m and self.keep_in_box_min_enu_m is None and not self.keep_out_polygons_enu_m

    @property
    def keep_in_key(self) -> str:
        """The key that holds the keep-in region (for messages)."""
        return "keep_in_polygon_enu_m" if self.keep_in_polygon_enu_m else "keep_in_box_min_enu_m"

    def make(self) -> Any:
        """The control.geofence.Geofence of this table, or None when it has no region."""
        if self.empty:
            return None
        from control.geofence import Box, ConvexPolygon, Geofence

        keep_in = None
        if self.keep_in_polygon_enu_m:
            keep_in = ConvexPolygon(np.asarray(self.keep_in_polygon_enu_m, float))
        elif self.keep_in_box_min_enu_m is not None and self.keep_in_box_max_enu_m is not None:
            keep_in = Box(self.keep_in_box_min_enu_m, self.keep_in_box_max_enu_m)
        return Geofence(keep_in, tuple(ConvexPolygon(np.asarray(q, float)) for q in self.keep_out_polygons_enu_m),
                        self.margin_m)


@section(doc="One vehicle.")
class VehicleConfig:
    name: str = param(REQUIRED, doc="unique name (also its mocap body and log folder)")
    kind: str = param(REQUIRED, choices=VEHICLE_KINDS, doc="model: double integrator, kinematic bicycle, unicycle")
    link: str = param("sim", doc="'sim' (coneguard simulate), 'sitl' (in-process emulator) or a MAVLink URL")
    autopilot: str = param("px4", choices=("px4", "ardupilot"), doc="autopilot flavour (ignored for sim)")
    radius_m: float = param(0.2, unit="m", range="[0, 100]", doc="robot radius; C3BF r = obstacle + robot radius")
    altitude_m: float = param(2.0, unit="m", range="[0, 1000]", doc="quadrotor only: held altitude (ENU up)")
    initial: InitialState | None = param(None, doc="initial pose (inline table); omitted: on the reference at t = 0")
    geometry: GeometryConfig = param(GeometryConfig(), doc="Ackermann geometry")
    limits: LimitsConfig = param(LimitsConfig(), doc="limits")
    controller: ControllerConfig = param(LinearControllerConfig(), doc="SMC")
    reference: ReferenceConfig = param(REQUIRED, doc="reference trajectory")
    disturbance: DisturbanceConfig = param(DisturbanceConfig(), doc="truth disturbance and noise")
    safety: SafetyConfig | None = param(None, doc="per-vehicle override of [safety] (keys not given inherit it)")
    backend: str = param("mavlink", choices=("mavlink", "mavsdk", "perfect"),
                         doc="vehicle link backend: coneguard's asyncio MAVLink, MAVSDK (PX4 quadrotors), or the "
                             "in-process perfect autopilot (u* applied to the true model; tests, dry runs)")
    system_id: int = param(0, range="[0, 255]", doc="autopilot system id on the link (0: the first autopilot heard)")
    stop_unused_streams: bool = param(True, doc="turn off the autopilot's streams this app never reads on its link "
                                                "(SET_MESSAGE_INTERVAL -1, best effort; PX4 and ArduPilot apply it "
                                                "per channel, a GCS on another link keeps them); false on a link "
                                                "shared with a ground station behind a router")
    mocap_body: str = param("", doc="own mocap body: excluded from its obstacles, an obstacle for the others "
                                    "(default: name)")
    failsafe: FailsafeConfig = param(FailsafeConfig(), doc="watchdogs")
    inner_loop: InnerLoopConfig = param(InnerLoopConfig(), doc="inner-loop compensation of the adapter")
    signing: SigningConfig | None = param(None, doc="MAVLink 2 signing of this vehicle's link ([vehicles.signing])")
    height_m: float | None = param(None, unit="m", range="(0, 100]",
                                   doc="vertical extent (quadrotor: centred on its altitude; rovers: from the ground); "
                                       "none: every obstacle is a row whatever its height")
    source_change_after_s: float | None = param(None, unit="s", range="(0, 3600]",
                                                doc="let the link's source address change after the locked one was "
                                                    "silent this long (radios that re-enumerate); none: never")
    rejoin: RejoinConfig = param(RejoinConfig(), doc="rejoin after an avoidance")
    supervision: SupervisionConfig = param(SupervisionConfig(), doc="autopilot supervision")
    metrics: MetricsConfig | None = param(None, doc="per-vehicle override of [metrics] (keys not given inherit it)")
    geofence: GeofenceConfig | None = param(None, doc="this vehicle's geofence: replaces the mission's [geofence] "
                                                      "as a whole (an empty table: no fence)")

    @property
    def body(self) -> str:
        """The vehicle's own mocap body name."""
        return self.mocap_body or self.name

    def _check(self) -> Iterator[tuple[str, str]]:
        if self.backend == "mavsdk" and self.link == "sim":
            yield "backend", "'mavsdk' needs a MAVLink link ('sitl' or a URL), not link = 'sim'"
        if self.signing is not None and self.backend == "mavsdk":
            yield "signing", ("MAVLink signing is not available with backend = 'mavsdk' (the MAVSDK 4.x binding has "
                              "no signing API): use backend = 'mavlink'")
        lim = self.limits
        if self.kind in ROVER_KINDS:
            if lim.v_min_mps <= 0.0:
                yield "limits.v_min_mps", (f"must be > 0 for a {self.kind} (h_v is singular at v = 0, "
                                           "Assumption ass:forward_motion)")
            if self.initial is not None and not lim.v_min_mps <= self.initial.speed_mps <= lim.v_max_mps:
                yield "initial.speed_mps", (f"{self.initial.speed_mps} m/s must lie in [limits.v_min_mps, "
                                            f"limits.v_max_mps] = [{lim.v_min_mps}, {lim.v_max_mps}] for a rover")
        if self.kind == "ackermann" and self.initial is not None and abs(self.initial.steer_rad) > lim.steer_max_rad:
            yield "initial.steer_rad", (f"|{self.initial.steer_rad}| rad exceeds limits.steer_max_rad = "
                                        f"{lim.steer_max_rad} rad")
        if self.kind != "ackermann" and self.initial is not None and self.initial.steer_rad != 0.0:
            yield "initial.steer_rad", f"only an ackermann has a steering angle (kind = {self.kind!r})"
        if self.kind == "quadrotor" and self.initial is not None and self.initial.speed_mps < 0:
            yield "initial.speed_mps", "use yaw_rad to point the initial velocity; speed must be >= 0"

    # converters to the control/ objects ------------------------------------------------------------
    def make_model(self) -> Any:
        """The control.models model of this vehicle."""
        from control.models import make_model

        return make_model(self.kind, self.geometry.l_f_m, self.geometry.l_r_m)  # type: ignore[arg-type]

    def vehicle_limits(self) -> Any:
        """``control.limits.VehicleLimits`` of this vehicle."""
        from control.limits import VehicleLimits

        return VehicleLimits(**dataclasses.asdict(self.limits))

    def smc_params(self) -> Any:
        """``control.smc.SMCParams`` of this vehicle's controller."""
        from control.smc import SMCParams

        return _build(SMCParams, _controller_fields(self.controller))

    def safety_params(self, control_rate_hz: float | None = None) -> Any:
        """``control.safety.SafetyParams`` from the effective safety section (global merged with the override);
        ``control_rate_hz`` (run.control_rate_hz) sets the tick length the braking fallback plans over."""
        from control.safety import SafetyParams

        assert self.safety is not None  # resolved by parse_config
        values = dataclasses.asdict(self.safety)
        if control_rate_hz is not None:
            values["control_period_s"] = 1.0 / control_rate_hz
        return _build(SafetyParams, values)

    def rejoin_params(self) -> Any:
        """``control.rejoin.RejoinParams`` of this vehicle."""
        from control.rejoin import RejoinParams

        return _build(RejoinParams, dataclasses.asdict(self.rejoin))

    def metrics_params(self) -> Any:
        """``mission.metrics.MetricsParams`` of this vehicle (its override merged with [metrics] by parse_config)."""
        from mission.metrics import MetricsParams

        return _build(MetricsParams, dataclasses.asdict(self.metrics or MetricsConfig()))

    def supervision_params(self) -> Any:
        """``mission.supervision.SupervisionParams`` of this vehicle."""
        from mission.supervision import SupervisionParams

        return _build(SupervisionParams, dataclasses.asdict(self.supervision))

    def make_geofence(self) -> Any:
        """The control.geofence.Geofence of this vehicle (its own table, else the mission's), or None."""
        return self.geofence.make() if self.geofence is not None else None

    def reference_spec(self) -> dict[str, Any]:
        return self.reference.spec()

    def make_reference(self) -> Any:
        """The control.reference Reference of this vehicle."""
        from control.reference import reference_from_spec

        return reference_from_spec(self.reference_spec(), kind=self.kind, limits=self.vehicle_limits(),
                                   l_f_m=self.geometry.l_f_m, l_r_m=self.geometry.l_r_m)

    def initial_state(self, model: Any = None, reference: Any = None) -> np.ndarray:
        """Native initial state; without ``initial`` it starts on the reference at t = 0 with its velocity."""
        model = model if model is not None else self.make_model()
        if self.initial is not None:
            i = self.initial
            return model.state_from_pose(np.array(i.p_enu_m), i.yaw_rad, i.speed_mps, i.steer_rad)
        ref = reference if reference is not None else self.make_reference()
        r0 = ref(0.0)
        v = np.asarray(r0.v, float)
        speed = float(np.hypot(*v))
        yaw = float(np.arctan2(v[1], v[0])) if speed > 0 else 0.0
        if self.kind in ROVER_KINDS:
            speed = min(max(speed, self.limits.v_min_mps), self.limits.v_max_mps)
        steer = 0.0
        if self.kind == "ackermann":
            # Steering that matches the reference curvature, so the course psi = delta1 + delta2 equals yaw.
            a = np.asarray(r0.a, float)
            speed_ref = max(float(np.hypot(*v)), 1e-9)
            curvature = float(v[0] * a[1] - v[1] * a[0]) / speed_ref ** 3
            ack = model  # control.models.Ackermann with this vehicle's geometry
            lim = self.limits.steer_max_rad
            # beyond the reachable curvature the steering stops at its limit
            wanted = float(ack.steer_for_curvature(np.clip(curvature, -1.0 / ack.l_r_m, 1.0 / ack.l_r_m)))
            steer = float(np.clip(wanted, -lim, lim))
            yaw -= float(ack.slip(steer))
        return model.state_from_pose(np.asarray(r0.p, float), yaw, speed, steer)


def _controller_fields(c: ControllerConfig) -> dict[str, Any]:
    return {f.name: getattr(c, f.name) for f in dataclasses.fields(c)}


def _build(cls: type, values: Mapping[str, Any]) -> Any:
    """Construct a control/ dataclass from config values. A key the class does not know is refused (a
    schema key that reached nothing would be a setting silently ignored); the class's fields the config
    does not set keep their defaults (not every parameter is a config key)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(k for k in values if k not in names)
    if unknown:
        raise TypeError(f"{cls.__name__} has no field(s) {', '.join(unknown)}: the config schema and "
                        f"{cls.__module__}.{cls.__name__} disagree")
    return cls(**values)


@section(doc="One obstacle: scripted motion (simulate, emulator mocap) or a Zenoh mocap track.")
class ObstacleConfig:
    DISCRIMINATOR: ClassVar[str] = "motion"
    DEFAULT_VARIANT: ClassVar[str] = "none"
    VARIANTS: ClassVar[dict[str, type]] = {}

    name: str = param(REQUIRED, doc="unique body name (mocap key coneguard/mocap/<name>/pose)")
    radius_m: float = param(REQUIRED, unit="m", range="(0, 100]", doc="obstacle disk radius")
    source: str = param("scripted", choices=("scripted", "zenoh"), doc="scripted motion, or a track from Zenoh")
    key: str = param("", doc="Zenoh key of the pose samples (default coneguard/mocap/<name>/pose)")
    motion: str = param("none", choices=("constant_velocity", "circle", "waypoints", "static", "none"),
                        doc="scripted motion (sim.scripted.from_spec); 'none' only with source = 'zenoh'")
    estimator: str = param("auto", choices=("auto", "constant_velocity", "circle", "truth"),
                           doc="obstacle motion model of the tracker; truth (simulate only) bypasses the estimator")
    max_speed_mps: float | None = param(None, unit="m/s", range="(0, 1000]",
                                        doc="plausibility bound of this body's samples (none: tracks.max_speed_mps)")
    max_accel_mps2: float | None = param(None, unit="m/s^2", range="(0, 10000]",
                                         doc="plausibility bound (none: tracks.max_accel_mps2)")
    height_m: float | None = param(None, unit="m", range="(0, 1000]",
                                   doc="vertical extent (none: a column at every height, a row for every vehicle)")
    vertical: str = param("ground", choices=("ground", "measured"),
                          doc="ground: z in [0, height_m]; measured: the mocap z +- height_m / 2 (a flying body)")

    def _check(self) -> Iterator[tuple[str, str]]:
        if self.source == "scripted" and self.motion == "none":
            yield "motion", "a scripted obstacle needs a motion: constant_velocity, circle, waypoints or static"
        if self.estimator == "truth" and self.source == "zenoh":
            yield "estimator", "'truth' needs a scripted obstacle (there is no ground truth for a Zenoh track)"

    @property
    def zenoh_key(self) -> str:
        return self.key or f"coneguard/mocap/{self.name}/pose"

    def motion_spec(self) -> dict[str, Any]:
        """The table for ``sim.scripted.from_spec``."""
        common = {f.name for f in dataclasses.fields(ObstacleConfig)} - {"motion"}
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in common}

    def make_motion(self) -> Any:
        from sim.scripted import from_spec

        return from_spec(self.motion_spec())


@variant(ObstacleConfig, "none")
class ZenohOnlyObstacleConfig(ObstacleConfig):
    """No scripted motion: the track comes from Zenoh."""


@variant(ObstacleConfig, "constant_velocity")
class ConstantVelocityObstacleConfig(ObstacleConfig):
    """p(t) = p0 + v t."""

    p0_enu_m: Vec2 = param(REQUIRED, unit="m", doc="position at t = 0")
    v_enu_mps: Vec2 = param(REQUIRED, unit="m/s", range="[-100, 100]", doc="velocity")


@variant(ObstacleConfig, "circle")
class CircleObstacleConfig(ObstacleConfig):
    """p(t) = c + R [cos(omega t + theta0), sin(omega t + theta0)]."""

    center_enu_m: Vec2 = param(REQUIRED, unit="m", doc="centre of the circular path")
    path_radius_m: float = param(REQUIRED, unit="m", range="[0, 10000]", doc="path radius (radius_m is the body)")
    omega_radps: float = param(REQUIRED, unit="rad/s", range="[-100, 100]", doc="angular rate")
    theta0_rad: float = param(0.0, unit="rad", range="[-7, 7]", doc="angle at t = 0")


@variant(ObstacleConfig, "waypoints")
class WaypointsObstacleConfig(ObstacleConfig):
    """Piecewise-linear motion at constant speed."""

    points_enu_m: tuple[Vec2, ...] = param(REQUIRED, unit="m", min_length=1, doc="waypoints [[x, y], ...]")
    speed_mps: float = param(REQUIRED, unit="m/s", range="[0, 100]", doc="speed along the segments")
    loop: bool = param(True, doc="return to the first waypoint and repeat")


@variant(ObstacleConfig, "static")
class StaticObstacleConfig(ObstacleConfig):
    """A fixed obstacle."""

    p_enu_m: Vec2 = param(REQUIRED, unit="m", doc="position")


@section(doc="A mission or case file (top level).")
class MissionConfig:
    version: int = param(REQUIRED, range="[1, 1]", doc="schema version, must be 1")
    name: str = param("", doc="free text")
    run: RunConfig = param(RunConfig(), doc="timing")
    safety: SafetyConfig = param(SafetyConfig(), doc="safety filter, shared by all vehicles")
    mocap: MocapConfig = param(MocapConfig(), doc="motion capture of the obstacles")
    vehicles: tuple[VehicleConfig, ...] = param(REQUIRED, min_length=1, doc="[[vehicles]] array of tables")
    obstacles: tuple[ObstacleConfig, ...] = param((), doc="[[obstacles]] array of tables")
    zenoh: ZenohConfig = param(ZenohConfig(), doc="Zenoh session of the mission app")
    app: AppConfig = param(AppConfig(), doc="flight sequence of the mission app")
    tracks: TracksConfig = param(TracksConfig(), doc="plausibility gate of the obstacle tracks")
    metrics: MetricsConfig = param(MetricsConfig(), doc="how a run is scored, the verdict's tracking bound")
    geofence: GeofenceConfig = param(GeofenceConfig(), doc="the mission's geofence (every vehicle without its own)")
    source: str = field(default="<config>", compare=False, metadata={"internal": True})

    def _check(self) -> Iterator[tuple[str, str]]:
        seen: dict[str, str] = {}
        for i, v in enumerate(self.vehicles):
            if v.name in seen:
                yield f"vehicles[{i}].name", f"{v.name!r} is already used by {seen[v.name]}"
            seen[v.name] = f"vehicles[{[w.name for w in self.vehicles].index(v.name)}]"
        for j, o in enumerate(self.obstacles):
            if o.name in seen:
                yield f"obstacles[{j}].name", f"{o.name!r} is already used by {seen[o.name]}"
            seen[o.name] = f"obstacles[{j}]"
        for i, v in enumerate(self.vehicles):
            assert v.safety is not None
            if len(self.obstacles) > v.safety.max_obstacles:
                yield (f"vehicles[{i}].safety.max_obstacles" if v.safety != self.safety else "safety.max_obstacles",
                       f"{v.safety.max_obstacles} is fewer than the {len(self.obstacles)} obstacles of the file")
        for i, v in enumerate(self.vehicles):
            yield from self._fence_contains(i, v)

    def _fence_contains(self, i: int, v: VehicleConfig) -> Iterator[tuple[str, str]]:
        """A vehicle's fence must hold its reference (sampled every 0.05 s over what is flown: a period at most) and
        its initial position, each with the robot disk plus the fence's margin: the filter could not keep the
        vehicle inside and on the path both, and a start outside has no safe input at all."""
        g = v.geofence
        fence = g.make() if g is not None else None
        if fence is None:
            return
        own = g is not self.geofence and g != self.geofence
        prefix = f"vehicles[{i}].geofence." if own else "geofence."
        need = v.radius_m + fence.margin_m
        try:
            ref = v.make_reference()
        except ValueError:
            return  # the reference's own error is reported where it is checked
        period = getattr(ref, "period_s", None)
        horizon = min(period, self.run.duration_s) if period else self.run.duration_s
        t = np.linspace(0.0, horizon, max(2, int(math.ceil(horizon / 0.05)) + 1))
        p = np.asarray(ref(t).p, float).reshape(-1, 2)
        clear = np.array([fence.clearance(q) for q in p])
        k = int(np.argmin(clear))
        d_in = fence.keep_in.signed_distance(p[k]) if fence.keep_in is not None else math.inf
        key = g.keep_in_key if d_in <= clear[k] + 1e-12 else "keep_out_polygons_enu_m"  # the nearest wall's key
        if clear[k] < need:
            what = "does not contain" if key != "keep_out_polygons_enu_m" else "a keep-out polygon is on"
            yield (prefix + key, f"{what} vehicle {v.name!r}'s reference: at t = {t[k]:.2f} s it is at "
                                 f"[{p[k, 0]:.3f}, {p[k, 1]:.3f}], {clear[k]:.3f} m from the fence, less than radius_m "
                                 f"+ margin_m = {need:.3f} m")
            return
        if v.initial is not None:
            q0 = np.asarray(v.initial.p_enu_m, float)
            c0 = fence.clearance(q0)
            if c0 < need:
                yield (f"vehicles[{i}].initial.p_enu_m", f"[{q0[0]:.3f}, {q0[1]:.3f}] is {c0:.3f} m from the "
                                                         f"{prefix.rstrip('.')} fence, less than radius_m + margin_m = {need:.3f} m")

    def keep_in_bounds(self) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
        """The bounding box (with the workspace's z) of every vehicle's keep-in region, None if a vehicle has none
        (the obstacle gate's position bounds: TracksConfig.gate_params)."""
        boxes = []
        for v in self.vehicles:
            fence = v.make_geofence()
            if fence is None or fence.keep_in is None:
                return None
            boxes.append(fence.keep_in.vertices_enu_m)
        if not boxes:
            return None
        pts = np.concatenate(boxes)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        z0, z1 = self.tracks.workspace_min_enu_m[2], self.tracks.workspace_max_enu_m[2]
        return (float(lo[0]), float(lo[1]), z0), (float(hi[0]), float(hi[1]), z1)

    def vehicle(self, name: str) -> VehicleConfig:
        for v in self.vehicles:
            if v.name == name:
                return v
        raise KeyError(f"no vehicle named {name!r} in {self.source} (have: {', '.join(v.name for v in self.vehicles)})")


# --------------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------------

def parse_config(data: Mapping[str, Any], source: str = "<config>") -> MissionConfig:
    """Validate a parsed TOML document (a dict) into a :class:`MissionConfig`; raises :class:`ConfigError`."""
    ctx = _Ctx(source)
    if not isinstance(data, Mapping):
        raise ctx.error("", f"expected a table at the top level, got {_toml_type(data)}")
    data = dict(data)
    top_fields = [f.name for f in dataclasses.fields(MissionConfig) if not f.metadata.get("internal")]
    unknown = [k for k in data if k not in top_fields]
    if unknown:
        raise ctx.error(unknown[0], f"unknown key (allowed keys: {', '.join(top_fields)})")
    safety = _convert(ctx, "safety", SafetyConfig, Spec(), data.get("safety", {}), None)
    metrics = _convert(ctx, "metrics", MetricsConfig, Spec(), data.get("metrics", {}), None)
    fence = _convert(ctx, "geofence", GeofenceConfig, Spec(), data.get("geofence", {}), None)
    raw_vehicles = data.get("vehicles", REQUIRED)
    if raw_vehicles is REQUIRED:
        raise ctx.error("vehicles", "required: at least one [[vehicles]] table")
    if not isinstance(raw_vehicles, list) or not all(isinstance(v, dict) for v in raw_vehicles):
        raise ctx.error("vehicles", f"expected an array of tables ([[vehicles]]), got {_toml_type(raw_vehicles)}")
    if not raw_vehicles:
        raise ctx.error("vehicles", "expected at least 1 [[vehicles]] table, got 0")
    vehicles = []
    for i, raw in enumerate(raw_vehicles):
        raw = dict(raw)
        override = raw.pop("safety", None)
        m_override = raw.pop("metrics", None)
        veh = _parse_section(ctx, VehicleConfig, raw, f"vehicles[{i}]")
        if m_override is None:
            veh_metrics = metrics
        elif not isinstance(m_override, dict):
            raise ctx.error(f"vehicles[{i}].metrics", f"expected a table, got {_toml_type(m_override)}")
        else:
            veh_metrics = _parse_section(ctx, MetricsConfig, m_override, f"vehicles[{i}].metrics", defaults=metrics)
        if override is None:
            eff = safety
        elif not isinstance(override, dict):
            raise ctx.error(f"vehicles[{i}].safety", f"expected a table, got {_toml_type(override)}")
        else:
            eff = _parse_section(ctx, SafetyConfig, override, f"vehicles[{i}].safety", defaults=safety)
        dist = veh.disturbance
        if dist.d_bar is None:
            dist = dataclasses.replace(dist, d_bar=eff.d_bar)
        vehicles.append(dataclasses.replace(veh, safety=eff, disturbance=dist, metrics=veh_metrics,
                                            geofence=veh.geofence if veh.geofence is not None else fence))
    hints = _hints(MissionConfig)
    kwargs: dict[str, Any] = {"safety": safety, "vehicles": tuple(vehicles), "metrics": metrics, "geofence": fence}
    for f in dataclasses.fields(MissionConfig):
        if f.name in kwargs or f.metadata.get("internal"):
            continue
        if f.name in data:
            kwargs[f.name] = _convert(ctx, f.name, hints[f.name], _spec(f), data[f.name], None)
        elif f.default is REQUIRED:
            raise ctx.error(f.name, f"required key missing ({_type_name(hints[f.name])}, "
                                    f"{_allowed(_spec(f)) or 'any'}): {_spec(f).doc}")
        elif _is_section(hints[f.name]):
            kwargs[f.name] = _convert(ctx, f.name, hints[f.name], _spec(f), {}, None)
        else:
            kwargs[f.name] = f.default
    cfg = MissionConfig(**kwargs, source=source)
    for key, message in cfg._check():
        raise ctx.error(key, message)
    return cfg


def load_config(path: str | Path) -> MissionConfig:
    """Read and validate a TOML mission/case file; every error names the file and the dotted key."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot read the file: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ConfigError(str(path), "", f"not UTF-8 text (byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        key = _toml_error_key(raw.decode("utf-8"), exc)
        what = str(exc)
        if key and ("overwrite" in what or "twice" in what or "Duplicate" in what):
            raise ConfigError(str(path), key, f"duplicate key {key!r} ({what})") from None
        raise ConfigError(str(path), key, f"TOML syntax error: {exc}") from None
    return parse_config(data, source=str(path))


_TOML_AT = re.compile(r"\(at line (\d+), column (\d+)\)")
_TOML_TABLE = re.compile(r"^\s*\[\[?\s*([^\]]+?)\s*\]\]?")


def _toml_error_key(text: str, exc: Exception) -> str:
    """The dotted key a TOML error is about (tomllib names the line and column only): the key on that line,
    prefixed by the table header above it; '' when the line holds no key (a syntax error elsewhere)."""
    m = _TOML_AT.search(str(exc))
    if m is None:
        return ""
    lines = text.splitlines()
    n = int(m.group(1))
    if not 1 <= n <= len(lines):
        return ""
    line = lines[n - 1]
    head = _TOML_TABLE.match(line)
    if head:
        return head.group(1).replace(" ", "")  # "Cannot declare ('x',) twice": the table itself
    key = line.split("=", 1)[0].strip() if "=" in line else ""
    if not key or key.startswith("#"):
        return ""
    table = ""
    for prev in reversed(lines[: n - 1]):
        h = _TOML_TABLE.match(prev)
        if h:
            table = h.group(1).replace(" ", "")
            break
    return f"{table}.{key}" if table else key


# --------------------------------------------------------------------------------------------------
# Reference documentation
# --------------------------------------------------------------------------------------------------

def _fmt_default(value: Any) -> str:
    if value is REQUIRED:
        return "**required**"
    if value is None:
        return "—"
    if dataclasses.is_dataclass(value):
        return "(table)"
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, tuple):
        return "`[" + ", ".join(str(v) for v in value) + "]`"
    return f"`{value}`"


def _md_escape(text: str) -> str:
    return text.replace("|", "\\|")


def _section_rows(cls: type, skip: set[str] = frozenset()) -> list[str]:
    hints = _hints(cls)
    rows = []
    for f in dataclasses.fields(cls):
        if f.name in skip or f.metadata.get("internal"):
            continue
        tp = _unwrap_optional(hints[f.name])[0]
        if _is_section(tp) or (typing.get_origin(tp) is tuple and typing.get_args(tp)
                               and _is_section(typing.get_args(tp)[0])):
            continue  # sub-sections get their own heading
        s = _spec(f)
        rows.append(f"| `{f.name}` | {_type_name(hints[f.name])} | {_fmt_default(f.default)} | {s.unit} | "
                    f"{_allowed(s)} | {_md_escape(s.doc)} |")
    return rows


def schema_markdown() -> str:
    """The configuration reference as Markdown tables, generated from the schema."""
    head = "| key | type | default | unit | allowed | description |\n| --- | --- | --- | --- | --- | --- |"
    out: list[str] = []

    def emit(title: str, cls: type, skip: set[str] = frozenset()) -> None:
        rows = _section_rows(cls, skip)
        out.append(f"### `{title}`\n\n{cls.__section_doc__}\n")
        if rows:
            out.append(head + "\n" + "\n".join(rows) + "\n")

    def walk(title: str, cls: type, array: bool = False) -> None:
        variants = getattr(cls, "VARIANTS", None)
        emit(f"[[{title}]]" if array else (f"[{title}]" if title else "top level"), cls)
        if variants:
            for value, var in variants.items():
                own = {f.name for f in dataclasses.fields(cls)}
                rows = _section_rows(var, own)
                if rows:
                    doc = (var.__doc__ or "").strip().splitlines()[0] if var.__doc__ else ""
                    out.append(f"#### `{title}` with `{cls.DISCRIMINATOR} = \"{value}\"`\n\n{doc}\n\n"
                               + head + "\n" + "\n".join(rows) + "\n")
        hints = _hints(cls)
        for f in dataclasses.fields(cls):
            tp = _unwrap_optional(hints[f.name])[0]
            sub = _join(title, f.name)
            if _is_section(tp):
                walk(sub, tp)
            elif typing.get_origin(tp) is tuple and typing.get_args(tp) and _is_section(typing.get_args(tp)[0]):
                walk(sub, typing.get_args(tp)[0], array=True)

    walk("", MissionConfig)
    out.append("Integers are accepted for floats; unknown keys, wrong types and out-of-range values are errors "
               "that name the file and the dotted key. `[vehicles.safety]` takes the keys of `[safety]`; keys it "
               "omits inherit `[safety]`.\n")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mission.config", description=__doc__.splitlines()[0])
    parser.add_argument("--markdown", action="store_true", help="print the configuration reference (Markdown)")
    parser.add_argument("files", nargs="*", help="validate these TOML files")
    args = parser.parse_args(argv)
    if args.markdown:
        sys.stdout.write(schema_markdown())
    status = 0
    for name in args.files:
        try:
            cfg = load_config(name)
            print(f"{name}: ok ({len(cfg.vehicles)} vehicle(s), {len(cfg.obstacles)} obstacle(s))")
        except ConfigError as exc:
            print(exc, file=sys.stderr)
            status = 2
    if not args.markdown and not args.files:
        parser.print_help()
    return status


if __name__ == "__main__":
    sys.exit(main())
