"""Every key of the schema, walked from the dataclasses rather than listed by hand.

Starting from the embedded demo mission (valid), for every section the parsed config contains (vehicles,
their references and controllers in the variant they use, obstacles of every motion, sub-tables), a key
the schema does not know, and for every leaf key a value of the wrong type and, where the schema declares
a range, a value just outside it, must each be refused with a ConfigError naming that dotted key and the
file. A new section or key is covered without touching this file.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
import typing
from importlib.resources import files
from typing import Any, Iterator

import pytest

from mission import config as C

SOURCE = "walk.toml"
BASE = tomllib.loads((files("mission") / "embedded" / "demo.toml").read_text())
# every obstacle motion and reference variant, so that their own keys are walked too
BASE["vehicles"][0]["initial"] = {"p_enu_m": [1.5, 0.0]}  # the quadrotor: the optional [initial] table walked
_turtle = next(v for v in BASE["vehicles"] if v["kind"] == "diffdrive")
BASE["vehicles"] += [  # the other controller surface and reference families
    {**copy.deepcopy(_turtle), "name": "w_liss", "controller": {"surface": "terminal", "K": 0.3},
     "reference": {"type": "lissajous", "center_enu_m": [3.5, 3.0], "amplitude_m": [0.3, 0.3],
                   "omega_radps": [0.1, 0.2]}},
    {**copy.deepcopy(_turtle), "name": "w_spline",
     "reference": {"type": "spline", "waypoints_enu_m": [[3.0, -3.0], [4.0, -3.0], [4.0, -4.0]], "speed_mps": 0.1}},
]
BASE["obstacles"] = BASE.get("obstacles", []) + [
    {"name": "w_static", "radius_m": 0.2, "motion": "static", "p_enu_m": [9.0, 9.0]},
    {"name": "w_wp", "radius_m": 0.2, "motion": "waypoints", "points_enu_m": [[9.0, -9.0], [8.0, -9.0]],
     "speed_mps": 0.2},
    {"name": "w_zenoh", "radius_m": 0.2, "source": "zenoh"},
]


def _unwrap(tp: Any) -> Any:
    return C._unwrap_optional(tp)[0]


def walk(obj: Any, path: tuple[Any, ...], key: str, cls: type | None = None
         ) -> Iterator[tuple[str, tuple[Any, ...], Any, C.Spec, Any]]:
    """(kind, doc path, type, spec, field) for every section ("section") and leaf ("leaf") of a parsed config
    (``obj``; None for a section left at its defaults that has no instance: then its class ``cls``)."""
    cls = type(obj) if obj is not None else cls
    yield "section", path, cls, C.Spec(), None
    hints = C._hints(cls)
    for f in dataclasses.fields(cls):
        if f.metadata.get("internal"):
            continue
        tp, val = _unwrap(hints[f.name]), getattr(obj, f.name, None)
        sub = C._join(key, f.name)
        if C._is_section(tp):
            if val is None and C._unwrap_optional(hints[f.name])[1]:
                continue  # an optional table this entry leaves out (it may have required keys): walked where set
            yield from walk(val, path + (f.name,), sub, tp)
        elif typing.get_origin(tp) is tuple and typing.get_args(tp) and C._is_section(typing.get_args(tp)[0]):
            for i, item in enumerate(val):
                yield from walk(item, path + (f.name, i), f"{sub}[{i}]")
        else:
            yield "leaf", path + (f.name,), hints[f.name], C._spec(f), f


def dotted(path: tuple[Any, ...]) -> str:
    out = ""
    for p in path:
        out = f"{out}[{p}]" if isinstance(p, int) else C._join(out, p)
    return out


def set_at(doc: dict[str, Any], path: tuple[Any, ...], value: Any) -> None:
    node: Any = doc
    for p in path[:-1]:
        if isinstance(p, int):
            node = node[p]
        else:
            node = node.setdefault(p, {})
    node[path[-1]] = value


def wrong_type(tp: Any) -> Any:
    tp = _unwrap(tp)
    if tp in (float, int):
        return "fast"
    if tp is bool:
        return "yes"
    if tp is str:
        return 12
    return {"not": "a list"}  # tuples / arrays


def out_of_range(spec: C.Spec, tp: Any) -> Any | None:
    r = spec.range
    if r is None or _unwrap(tp) not in (float, int):
        return None
    if math.isfinite(r.lo):
        return r.lo - 1 if _unwrap(tp) is int else (r.lo - 1.0 if r.lo_closed else r.lo)
    if math.isfinite(r.hi):
        return r.hi + 1 if _unwrap(tp) is int else (r.hi + 1.0 if r.hi_closed else r.hi)
    return None


CFG = C.parse_config(copy.deepcopy(BASE), SOURCE)
ITEMS = list(walk(CFG, (), ""))
CASES: list[tuple[str, tuple[Any, ...], Any]] = []
for kind, path, tp, spec, _f in ITEMS:
    if kind == "section":
        CASES.append(("unknown key", path + ("no_such_key",), 1.0))
    else:
        CASES.append(("wrong type", path, wrong_type(tp)))
        bad = out_of_range(spec, tp)
        if bad is not None:
            CASES.append(("out of range", path, bad))


def test_the_walk_reaches_every_section_kind() -> None:
    sections = {tp for kind, _p, tp, _s, _f in ITEMS if kind == "section"}
    for cls in (C.RunConfig, C.SafetyConfig, C.AppConfig, C.ZenohConfig, C.VehicleConfig, C.LimitsConfig, C.InitialState,
                C.FailsafeConfig, C.InnerLoopConfig, C.DisturbanceConfig, C.StaticObstacleConfig,
                C.WaypointsObstacleConfig, C.ZenohOnlyObstacleConfig, C.CircleObstacleConfig,
                C.ConstantVelocityObstacleConfig, C.CircleReferenceConfig, C.LissajousReferenceConfig,
                C.SplineReferenceConfig, C.LinearControllerConfig, C.TerminalControllerConfig):
        assert cls in sections, cls.__name__
    assert len(CASES) > 150


@pytest.mark.parametrize("what,path,value", CASES, ids=[f"{w}:{dotted(p)}" for w, p, _ in CASES])
def test_bad_value_is_refused_naming_the_key(what: str, path: tuple[Any, ...], value: Any) -> None:
    doc = copy.deepcopy(BASE)
    set_at(doc, path, value)
    with pytest.raises(C.ConfigError) as ei:
        C.parse_config(doc, SOURCE)
    key = dotted(path)
    assert ei.value.key == key, str(ei.value)
    assert str(ei.value).startswith(f"{SOURCE}: {key}: "), str(ei.value)
